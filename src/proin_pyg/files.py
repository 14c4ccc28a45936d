"""Safe file output, in one place: atomic writes, stale temporaries, file names built from data.

Every file the project writes (processed scenes, leaderboard files, JSON, generated datasets,
metrics, markers) goes through :func:`atomic_path` (or its byte/text shorthands):

- the content goes to a temporary file in the destination folder, named
  ``.tmp-<name>.<host>.<pid>.<random>`` (:data:`TEMP_PREFIX`), created with mode ``0o666`` so
  the process umask (and a folder's default ACL) decides its permissions, as for any file the
  user creates (``tempfile.mkstemp`` would force ``0o600``);
- it is flushed to disk (``fsync``) and only then renamed onto the destination (``os.replace``),
  so a crash, a kill or a power loss never leaves a partial or empty file under the final name;
- on any exception the temporary file is removed and the destination is left untouched.

:func:`remove_stale_temporaries` deletes only temporaries whose name proves this program wrote them
(``.tmp-<name>.<host>.<pid>.<hex8>``) and whose writer is gone (same host, pid no longer alive;
another host's after an hour without change): regular files, and folders only of the name parts a
caller makes as folders; never a running process's in-flight file, never a ``.tmp-*`` of the user.
:func:`plain_name` / :func:`output_file` keep a file name built from data (an AV2 ``scenario_id``,
an AV1 stem) inside its folder.
"""
from __future__ import annotations

import contextlib
import os
import re
import secrets
import shutil
import socket
import stat
import time
from pathlib import Path
from typing import Callable, Collection, Iterable, Iterator

TEMP_PREFIX = ".tmp-"
#: a temporary of another host (shared file system) counts as stale after this long unchanged
FOREIGN_STALE_S = 3600.0
_HOST = re.sub(r"[^A-Za-z0-9-]", "-", socket.gethostname())[:40] or "host"
_TEMP_RE = re.compile(r"^\.tmp-(?P<name>.*)\.(?P<host>[A-Za-z0-9-]+)\.(?P<pid>\d+)\.[0-9a-f]{8}$")


def temporary_name(dest: Path) -> Path:
    """A fresh temporary name beside ``dest``, tagged with this host and process (the name part
    is cut to 100 characters so the temporary's name stays within file-system limits)."""
    return dest.with_name(f"{TEMP_PREFIX}{dest.name[:100]}.{_HOST}.{os.getpid()}.{secrets.token_hex(4)}")


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path next to ``path`` (an empty file); on success fsync it and rename it
    onto ``path``. The parent folder is created if needed."""
    dest = Path(path)
    dest.parent.mkdir(parents=True, exist_ok=True)
    while True:
        tmp = temporary_name(dest)
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
            break
        except FileExistsError:
            continue
    try:
        yield tmp
        _fsync(tmp)
        os.replace(tmp, dest)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


def atomic_write_with(path: str | os.PathLike[str], writer: Callable[[Path], object]) -> None:
    """Call ``writer(tmp_path)`` to produce the file, then fsync and rename it onto ``path``."""
    with atomic_path(path) as tmp:
        writer(tmp)


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (readers never see a partial file)."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def is_temporary(name: str) -> bool:
    """Whether a file name is one of :func:`temporary_name`'s: ``.tmp-<name>.<host>.<pid>.<hex8>``
    (a name that merely starts with ``.tmp-`` may be the user's)."""
    return _TEMP_RE.match(name) is not None


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # exists, owned by someone else
    return True


def temporary_is_stale(path: Path, now: float | None = None) -> bool:
    """Whether ``path`` is a temporary of :func:`temporary_name` whose writer is gone (see the
    module docstring); False for any other name."""
    match = _TEMP_RE.match(path.name)
    if match is None:
        return False
    if match["host"] == _HOST:
        return not _pid_alive(int(match["pid"]))
    try:
        age = (time.time() if now is None else now) - path.lstat().st_mtime
    except FileNotFoundError:
        return False
    return age > FOREIGN_STALE_S  # another host's


def remove_stale_temporaries(folder: str | os.PathLike[str], folders: Collection[str] = (),
                             names: Iterable[str] | None = None) -> int:
    """Delete the temporaries of dead writers in ``folder`` (:func:`temporary_is_stale`): regular
    files, and folders whose name part (``.tmp-<name>...``) is in ``folders`` (the temporary
    folders the caller makes, e.g. generation's ``generating``); never a link, never any other
    folder. ``names``: the folder's entries when the caller listed it already (a large folder is
    then not listed again). Returns how many were removed."""
    removed = 0
    found = (Path(folder).glob(TEMP_PREFIX + "*") if names is None else
             [Path(folder, name) for name in names if name.startswith(TEMP_PREFIX)])
    for path in found:
        if not temporary_is_stale(path):
            continue
        try:
            mode = path.lstat().st_mode
            if stat.S_ISREG(mode):
                path.unlink()
            elif stat.S_ISDIR(mode) and _TEMP_RE.match(path.name)["name"] in folders:
                shutil.rmtree(path)
            else:
                continue
        except FileNotFoundError:
            continue
        removed += 1
    return removed


def remove_dead_temporaries_of(dest: str | os.PathLike[str]) -> int:
    """Delete the temporaries of ``dest`` (beside it) that this program provably left: plain files
    named as :func:`temporary_name` names them for ``dest``, with this host and a pid that is no
    longer alive (a writer killed mid-write). Temporaries of other files, of other hosts or of
    running processes, and anything else, are left alone; returns how many were removed."""
    dest = Path(dest)
    removed = 0
    for path in (dest.parent.glob(TEMP_PREFIX + "*") if dest.parent.is_dir() else ()):
        match = _TEMP_RE.match(path.name)
        if (match and match["name"] == dest.name[:100] and match["host"] == _HOST
                and stat.S_ISREG(path.lstat().st_mode) and not _pid_alive(int(match["pid"]))):
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
                removed += 1
    return removed


# ---------------------------------------------------------------------------------------------
# file names built from data


def plain_name(name: str, source: str | os.PathLike[str] | None = None) -> str:
    """``name`` if it is a plain file name (no folder part, not ``.``/``..``, not hidden, no
    control characters); otherwise ``ValueError`` naming ``source`` (the scenario file)."""
    text = str(name)
    bad = (not text or text in (".", "..") or text.startswith(".") or "/" in text or "\\" in text
           or any(ord(c) < 32 or ord(c) == 127 for c in text) or len(text.encode()) > 150)
    if bad:
        where = f"{source}: " if source is not None else ""
        raise ValueError(f"{where}scenario id {text!r} is not a plain file name (it would be used "
                         "as a file name in the output folder); refusing to write outside it")
    return text


def output_file(folder: str | os.PathLike[str], name: str, suffix: str = "",
                source: str | os.PathLike[str] | None = None) -> Path:
    """``folder / (name + suffix)`` with ``name`` checked by :func:`plain_name`."""
    return Path(folder) / (plain_name(name, source) + suffix)
