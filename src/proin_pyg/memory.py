"""glibc allocator tuning for processes that allocate large, short-lived tensors."""
from __future__ import annotations

import ctypes
import ctypes.util
import os

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3


def keep_freed_memory(threshold: int = 1 << 30) -> bool:
    """Let glibc reuse freed blocks up to ``threshold`` bytes instead of unmapping them.

    A batch allocates many tensors of tens to hundreds of MB (per-edge activations, collated
    scenes); glibc serves those with mmap by default and unmaps them on free, so each one is
    page-faulted in again on every use, which costs about as much as the operation itself.
    Raising the mmap threshold (and the trim threshold to twice it) keeps that memory reused; the
    price is a higher resident set. Returns False, changing nothing, where ``mallopt`` is missing
    or where the user set glibc's mmap threshold: the ``MALLOC_MMAP_THRESHOLD_`` environment
    variable (``MALLOC_MMAP_THRESHOLD_=131072`` restores glibc's default behaviour) or
    ``glibc.malloc.mmap_threshold`` in ``GLIBC_TUNABLES`` (the lean recipe of docs/choices.md).
    """
    if "MALLOC_MMAP_THRESHOLD_" in os.environ or \
            "glibc.malloc.mmap_threshold" in os.environ.get("GLIBC_TUNABLES", ""):
        return False
    try:
        mallopt = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").mallopt
    except (OSError, AttributeError):
        return False
    return bool(mallopt(M_MMAP_THRESHOLD, threshold)) and bool(mallopt(M_TRIM_THRESHOLD, 2 * threshold))
