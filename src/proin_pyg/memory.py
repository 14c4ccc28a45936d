"""Allocator tuning for processes that allocate large, short-lived tensors.

Two levers, both measured in bench/README.md ("Allocators"; the figures are there, not here):

- :func:`keep_freed_memory` (asked for with ``keep_freed_memory: true``, which ``conf/lean.yaml``
  sets; applied on CPU jobs only, see :func:`tune_cpu_allocator`): glibc keeps freed blocks for
  reuse instead of unmapping them, so big tensors are not page-faulted in again on every step.
  Fast, but glibc's heap fragments and the resident set grows well beyond the live tensors.
- jemalloc or tcmalloc preloaded (``env $(proin malloc jemalloc) proin fit ...``): just as fast
  and smaller (size-class allocators do not fragment the way glibc's heap does).
  :func:`malloc_env` gives the environment; the libraries are system packages (Debian/Ubuntu
  ``libjemalloc2`` / ``libtcmalloc-minimal4``, conda-forge ``jemalloc`` / ``gperftools``), not
  Python ones, and must be loaded at process start.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Callable, NamedTuple, Optional, Sequence

if TYPE_CHECKING:
    import torch

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3

class _Allocator(NamedTuple):
    names: tuple[str, ...]  # for ``ctypes.util.find_library``
    globs: tuple[str, ...]  # file names in the library folders
    env: dict[str, str]  # settings besides LD_PRELOAD
    apt: str  # Debian/Ubuntu package
    conda: str  # conda-forge package


MALLOC_LIBRARIES: dict[str, _Allocator] = {
    # decay off: freed pages stay for reuse (jemalloc's default purging re-faults them: slower;
    # bench/README.md, "Allocators")
    "jemalloc": _Allocator(("jemalloc",), ("libjemalloc.so*",),
                           {"MALLOC_CONF": "dirty_decay_ms:-1,muzzy_decay_ms:-1"}, "libjemalloc2", "jemalloc"),
    "tcmalloc": _Allocator(("tcmalloc_minimal", "tcmalloc"), ("libtcmalloc_minimal.so*", "libtcmalloc.so*"),
                           {}, "libtcmalloc-minimal4", "gperftools"),
}


def malloc_in_use() -> str:
    """Which allocator serves ``malloc`` in this process: ``"jemalloc"``, ``"tcmalloc"``,
    ``"glibc"`` or ``"unknown"`` (told apart by the symbols each one exports)."""
    try:
        lib = ctypes.CDLL(None)
    except OSError:
        return "unknown"
    if hasattr(lib, "mallctl"):
        return "jemalloc"
    if hasattr(lib, "tc_malloc"):
        return "tcmalloc"
    return "glibc" if hasattr(lib, "gnu_get_libc_version") else "unknown"


def keep_freed_memory(threshold: int = 1 << 30) -> bool:
    """Let glibc reuse freed blocks up to ``threshold`` bytes instead of unmapping them.

    A batch allocates many tensors of tens to hundreds of MB (per-edge activations, collated
    scenes); glibc serves those with mmap by default and unmaps them on free, so each one is
    page-faulted in again on every use, which costs about as much as the operation itself.
    Raising the mmap threshold (and the trim threshold to twice it) keeps that memory reused; the
    price is a higher resident set. Returns False, changing nothing, where glibc's malloc is not the
    allocator (jemalloc or tcmalloc preloaded: they reuse freed memory themselves), where
    ``mallopt`` is missing, or where the user set glibc's mmap threshold: the
    ``MALLOC_MMAP_THRESHOLD_`` environment variable (``MALLOC_MMAP_THRESHOLD_=131072`` restores
    glibc's default behaviour) or ``glibc.malloc.mmap_threshold`` in ``GLIBC_TUNABLES``.
    """
    if "MALLOC_MMAP_THRESHOLD_" in os.environ or \
            "glibc.malloc.mmap_threshold" in os.environ.get("GLIBC_TUNABLES", ""):
        return False
    mallopt = _glibc_function("mallopt")
    if mallopt is None:
        return False
    return bool(mallopt(M_MMAP_THRESHOLD, threshold)) and bool(mallopt(M_TRIM_THRESHOLD, 2 * threshold))


def release_free_heap() -> bool:
    """Hand the free blocks of glibc's heap back to the system (``malloc_trim(0)``).

    A forked loader worker shares its parent's heap, freed activations included (gigabytes on a
    CPU job, more with :func:`keep_freed_memory`). Each page the parent writes again (the next
    step's activations) is copied for the parent, and the worker is left holding the old copy,
    so without this the worker soon owns a private copy of the parent's heap. Called at worker
    start, it drops the free pages from the worker's view (the parent keeps its own, and then
    writes them in place); the worker's resident set is what it uses. Nothing is computed
    differently. Returns False, changing nothing, where glibc's malloc is not the allocator or
    ``malloc_trim`` is missing.
    """
    malloc_trim = _glibc_function("malloc_trim")
    if malloc_trim is None:
        return False
    malloc_trim(0)
    return True


def _glibc_function(name: str) -> Optional[Callable[..., int]]:
    """glibc's ``name`` (``mallopt``, ``malloc_trim``) where glibc's malloc serves this process, else None."""
    if malloc_in_use() != "glibc":
        return None
    try:
        return getattr(ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6"), name)
    except (OSError, AttributeError):
        return None


def tune_cpu_allocator(device: torch.device) -> bool:
    """What ``keep_freed_memory: true`` does once the trainer is built: on a CPU job,
    :func:`keep_freed_memory` (inherited by the forked loader workers) and, where jemalloc or
    tcmalloc is installed but unused, :func:`allocator_hint` on stderr. A GPU job's host memory
    holds batches, not activations: nothing is changed there. Returns whether glibc was tuned."""
    if device.type != "cpu":
        print(f"keep_freed_memory: not applied on a {device.type} job (CPU jobs only)", file=sys.stderr)
        return False
    hint = allocator_hint()
    if hint:
        print(hint, file=sys.stderr)
    return keep_freed_memory()


def _search_dirs() -> list[Path]:
    """Environment prefixes first (conda-forge / a venv's lib), then the system library folders."""
    dirs = [Path(os.environ[v]) / "lib" for v in ("CONDA_PREFIX", "VIRTUAL_ENV") if v in os.environ]
    dirs += [Path(sys.prefix) / "lib", Path.home() / ".local" / "lib"]
    for base in ("/usr/local/lib", "/usr/lib", "/lib", "/usr/lib64", "/lib64"):
        dirs += [Path(base)] + sorted(Path(base).glob("*-linux-gnu"))
    return dirs


def find_malloc_library(name: str) -> Optional[str]:
    """The shared library of allocator ``name`` (``"jemalloc"`` or ``"tcmalloc"``) for
    ``LD_PRELOAD``: a path found in the environment's or the system's library folders, else the
    name the dynamic loader resolves (``ctypes.util.find_library``); None when not installed."""
    if name not in MALLOC_LIBRARIES:
        raise ValueError(f"unknown allocator {name!r}; choose from {sorted(MALLOC_LIBRARIES)}")
    lib = MALLOC_LIBRARIES[name]
    for folder in _search_dirs():
        for pattern in lib.globs:
            hits = sorted(p for p in folder.glob(pattern) if "debug" not in p.name) if folder.is_dir() else []
            if hits:
                return str(hits[0])
    for short in lib.names:
        found = ctypes.util.find_library(short)
        if found:
            return found
    return None


def malloc_env(name: str, environ: Optional[dict[str, str]] = None) -> dict[str, str]:
    """The environment variables that make a new process use allocator ``name``: ``LD_PRELOAD``
    (the library in front of any already preloaded) and its settings (jemalloc: ``MALLOC_CONF``).

    Raises:
        FileNotFoundError: the library is not installed (the message says how to install it).
    """
    path = find_malloc_library(name)
    lib = MALLOC_LIBRARIES[name]
    if path is None:
        raise FileNotFoundError(f"{name} is not installed: `apt install {lib.apt}` (Debian/Ubuntu) or "
                                f"`conda install -c conda-forge {lib.conda}`")
    env = os.environ if environ is None else environ
    preload = [path] + [p for p in env.get("LD_PRELOAD", "").split(":") if p and p != path]
    return {"LD_PRELOAD": ":".join(preload), **lib.env}


def allocator_hint() -> Optional[str]:
    """A one-line tip for a training run on glibc's malloc where jemalloc or tcmalloc is installed
    (None otherwise, or when the user already chose an allocator through ``LD_PRELOAD``)."""
    if malloc_in_use() != "glibc" or os.environ.get("LD_PRELOAD"):
        return None
    for name in MALLOC_LIBRARIES:
        if find_malloc_library(name):
            return (f"tip: {name} is installed; `env $(proin malloc {name}) proin fit ...` trains in less "
                    "memory at the same speed (docs/choices.md, 'lean CPU training'; bench/README.md, "
                    "'Allocators')")
    return None


def main_malloc(argv: Sequence[str]) -> int:
    """``proin malloc jemalloc|tcmalloc``: print ``NAME=value`` lines for ``env $(...) command``."""
    import argparse

    ap = argparse.ArgumentParser(
        prog="proin malloc",
        description="Print the environment that runs a command with jemalloc or tcmalloc, e.g. "
                    "`env $(proin malloc jemalloc) proin fit -c conf/av1.yaml -c conf/lean.yaml`.")
    ap.add_argument("allocator", choices=sorted(MALLOC_LIBRARIES))
    args = ap.parse_args(list(argv))
    try:
        env = malloc_env(args.allocator)
    except FileNotFoundError as err:
        print(f"proin malloc: {err}", file=sys.stderr)
        return 1
    for key, value in env.items():
        print(f"{key}={value}")
    return 0
