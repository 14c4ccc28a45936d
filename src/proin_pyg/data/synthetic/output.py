"""Where generated files go: never over files generation did not write, never through a link,
never deleting what it did not write.

A generated dataset root holds :data:`MARKER` (``GENERATED.json``): the generation arguments and
the exact list of files generated there. :func:`replace_generated` installs a freshly generated
tree (written beside it, in a temporary folder of the root) into the root:

1. it refuses a root that holds a symbolic link anywhere under it (a folder like
   ``train -> /real/av1/train``, ``map_files``, ``processed``, or a file: :class:`LinkedPathError`
   naming the link; the root's own path may be a link), or any file the marker does not list (real
   data, the user's files: ``FileExistsError`` naming one), except the dataset's ``processed/``
   cache and this program's temporaries (:func:`proin_pyg.files.is_temporary`);
2. it marks the root incomplete, listing old and new files (a crash leaves a marker that covers
   everything present, so the next run may replace it all);
3. it moves the new files in, deletes old files that are not generated again (a rerun with fewer
   scenes leaves no stale scenes), and writes the final marker listing exactly the new files;
4. after a rerun with other arguments, it deletes from ``processed/`` only what processing wrote
   (:func:`remove_processed`): files of the user there are kept.
"""
from __future__ import annotations

import errno
import json
import logging
import os
import re
import shutil
import stat
from pathlib import Path
from typing import Any

from proin_pyg.files import atomic_write_bytes, atomic_write_text, is_temporary, remove_stale_temporaries

log = logging.getLogger(__name__)

MARKER = "GENERATED.json"
#: a dataset's processed cache (proin_pyg.data.datasets), allowed beside generated files
PROCESSED = "processed"
#: name part of the temporary folder a generation writes into (``.tmp-generating.<host>.<pid>...``)
STAGING = "generating"
#: a processed folder of :class:`~proin_pyg.data.datasets.ScenarioDataset`: ``<split>-<hash>``
_PROCESSED_DIR = re.compile(r"^.+-[0-9a-f]{10}$")
#: the files processing writes in it besides ``<name>.scene`` (its args and skips records)
_PROCESSED_RECORDS = ("args.json", "skipped.json", "inputs.json")


def read_marker(root: Path) -> dict[str, Any] | None:
    """The marker of ``root``, or None when there is none."""
    path = root / MARKER
    if not path.is_file():
        return None
    try:
        marker = json.loads(path.read_text())
    except ValueError as err:
        raise ValueError(f"{path}: unreadable generation marker ({err}); delete it only if every "
                         "file under the folder was generated") from err
    if not isinstance(marker, dict) or not isinstance(marker.get("files"), list):
        raise ValueError(f"{path}: a generation marker without a file list (written by an older "
                         f"version, which could mark real data as generated): if {root} holds only "
                         "generated data, delete the folder and generate it again")
    return marker


class LinkedPathError(OSError):
    """A generation root holding a symbolic link: generation never writes through one."""


class NoSpaceError(OSError):
    """ENOSPC while writing a generated file: ``filename`` is the file, ``nbytes`` its size."""

    nbytes: int = 0


def write_file(path: Path, data: bytes | str) -> None:
    """Write one generated file atomically; a full disk raises :class:`NoSpaceError` naming it."""
    payload = data.encode("utf-8") if isinstance(data, str) else data
    try:
        atomic_write_bytes(path, payload)
    except OSError as err:
        if err.errno != errno.ENOSPC:
            raise
        full = NoSpaceError(errno.ENOSPC, f"no space left on the device for {len(payload):,} bytes",
                            str(path))
        full.nbytes = len(payload)
        raise full from err


def disk_full_error(root: Path, staged: Path, err: OSError, done: int, num_scenes: int,
                    written: int, map_bytes: int) -> NoSpaceError:
    """The one-line error of a generation that filled the disk after ``done`` of ``num_scenes``
    scenes (``written`` bytes in all under ``staged``, ``map_bytes`` of them the shared map): names
    ``root``, the file (by its final name, not the temporary folder's) and the bytes the whole generation needs (estimated from the scenes written, else from
    the file that failed), and the bytes free there now (the partial output already removed)."""
    failed = getattr(err, "nbytes", 0)
    per_scene = (written - map_bytes) / done if done else failed
    need = int(map_bytes + per_scene * num_scenes) if done else written + failed * num_scenes
    free = shutil.disk_usage(root if root.exists() else root.parent).free
    name = err.filename and os.fspath(err.filename)
    if name and Path(name).is_relative_to(staged):
        name = str(root / Path(name).relative_to(staged))
    where = f" (writing {name})" if name else ""
    full = NoSpaceError(errno.ENOSPC, (
        f"{root}: no space left on the device{where} after {done} of {num_scenes} scenes: they need "
        f"about {need:,} bytes, {free:,} are free there; free space or generate into another folder "
        "(nothing was written)"))
    full.nbytes = need
    return full


def tree_bytes(folder: Path) -> int:
    """Bytes in the regular files under ``folder`` (links not followed; 0 when it is missing)."""
    total = 0
    for base, _, names in os.walk(folder):
        for name in names:
            st = os.lstat(os.path.join(base, name))
            total += st.st_size if stat.S_ISREG(st.st_mode) else 0
    return total


def _scan(root: Path) -> tuple[list[str], Path | None]:
    """(files under ``root`` as sorted relative POSIX paths, without the marker, the processed
    cache and temporaries; the first symbolic link found anywhere under ``root``, or None).

    Links are never followed: every entry is checked with its own ``lstat`` (``os.scandir``).
    """
    files: list[str] = []
    stack: list[tuple[Path, bool]] = [(Path(), True)]  # (relative folder, its files are listed)
    while stack:
        rel, listed = stack.pop()
        with os.scandir(root / rel) as entries:
            for entry in entries:
                if entry.is_symlink():
                    return sorted(files), root / rel / entry.name
                top = rel == Path()
                own = is_temporary(entry.name) or (top and entry.name in (PROCESSED, MARKER))
                if entry.is_dir(follow_symlinks=False):
                    stack.append((rel / entry.name, listed and not own))
                elif listed and not own:
                    files.append((rel / entry.name).as_posix())
    return sorted(files), None


def list_files(root: Path) -> list[str]:
    """Files under ``root`` (relative POSIX paths, sorted), without the marker, the processed
    cache and temporaries; links are not followed."""
    return _scan(root)[0]


def check_owned(root: Path) -> dict[str, Any] | None:
    """The marker of ``root`` after checking that every file under it was generated and that
    nothing under it is a link.

    Raises:
        LinkedPathError: naming a symbolic link under ``root`` (nothing is written through it).
        FileExistsError: naming one file of ``root`` that generation did not write.
    """
    if not root.exists():
        return None
    files, link = _scan(root) if root.is_dir() else ([], None)
    if link is not None:
        raise LinkedPathError(
            f"{link} is a symbolic link (to {os.readlink(link)}); generation never writes or deletes "
            f"through links: refusing to generate into {root} (remove the link, or choose a new folder)")
    marker = read_marker(root)
    owned = set(marker["files"]) if marker else set()
    foreign = [f for f in files if f not in owned]
    if foreign:
        raise FileExistsError(
            f"{root} holds {len(foreign)} file(s) that generation did not write, e.g. {root / foreign[0]}; "
            "refusing to generate into it (choose an empty or new folder)")
    return marker


def write_marker(root: Path, args: dict[str, Any], files: list[str], complete: bool) -> None:
    atomic_write_text(root / MARKER, json.dumps({**args, "complete": complete, "files": sorted(files)},
                                                indent=1))


def replace_generated(root: Path, staged: Path, args: dict[str, Any]) -> list[str]:
    """Move the tree ``staged`` into ``root`` (see the module docstring); returns the new files."""
    old = check_owned(root)
    new = list_files(staged)
    old_files = set(old["files"]) if old else set()
    write_marker(root, args, sorted(old_files | set(new)), complete=False)
    if old is not None and {k: v for k, v in old.items() if k not in ("files", "complete")} != args:
        remove_processed(root / PROCESSED)  # graphs of the files being replaced
    for rel in new:
        dest = root / rel
        dest.parent.mkdir(parents=True, exist_ok=True)
        os.replace(staged / rel, dest)
    for rel in sorted(old_files - set(new)):
        (root / rel).unlink(missing_ok=True)
        _remove_empty_parents(root, (root / rel).parent)
    write_marker(root, args, new, complete=True)
    shutil.rmtree(staged, ignore_errors=True)
    remove_stale_temporaries(root, folders=(STAGING,))
    return new


def _remove_empty_parents(root: Path, folder: Path) -> None:
    while folder != root and folder.is_dir() and not any(folder.iterdir()):
        folder.rmdir()
        folder = folder.parent


def remove_processed(processed: Path) -> None:
    """Delete what dataset processing wrote under ``processed`` (``root/processed``), nothing else.

    Processing (:meth:`~proin_pyg.data.datasets.ScenarioDataset._prepare`) writes folders
    ``<split>-<hash>`` holding ``args.json``, ``skipped.json`` or ``inputs.json``; in those, this
    deletes those records, the ``<name>.scene`` files that start with the storage format's magic
    bytes and dead writers' temporaries, then the folders left empty. Links are not followed; other files and
    folders (the user's) are kept, and named in a warning.
    """
    from proin_pyg.data.storage import MAGIC, OLD_MAGICS, SUFFIX

    if not stat.S_ISDIR(_lstat_mode(processed)):
        return
    kept = []
    for folder in sorted(processed.iterdir()):
        if not (stat.S_ISDIR(_lstat_mode(folder)) and _PROCESSED_DIR.match(folder.name)
                and any(stat.S_ISREG(_lstat_mode(folder / n)) for n in _PROCESSED_RECORDS)):
            kept.append(folder)
            continue
        remove_stale_temporaries(folder)
        for path in sorted(folder.iterdir()):
            if stat.S_ISREG(_lstat_mode(path)) and (
                    path.name in _PROCESSED_RECORDS
                    or (path.name.endswith(SUFFIX) and _starts_with(path, (MAGIC, *OLD_MAGICS)))):
                path.unlink()
            elif not is_temporary(path.name):  # a live writer's temporary is its own
                kept.append(path)
        _remove_empty_parents(processed, folder)
    _remove_empty_parents(processed.parent, processed)
    if kept:
        log.warning("%s: kept %d entries that processing did not write, e.g. %s", processed,
                    len(kept), kept[0])


def _lstat_mode(path: Path) -> int:
    """``st_mode`` of ``path`` itself (a link is not followed), 0 when it does not exist."""
    try:
        return path.lstat().st_mode
    except (FileNotFoundError, NotADirectoryError):
        return 0


def _starts_with(path: Path, prefixes: tuple[bytes, ...]) -> bool:
    with open(path, "rb") as f:
        head = f.read(max(len(p) for p in prefixes))
    return head.startswith(prefixes)
