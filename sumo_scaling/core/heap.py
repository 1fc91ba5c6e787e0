"""The C heap: freed memory handed back to the system."""

from __future__ import annotations

import ctypes
import ctypes.util
from collections.abc import Callable
from functools import cache


@cache
def _malloc_trim() -> Callable[[int], int] | None:
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim
    except (OSError, AttributeError):  # a C library without it (not glibc)
        return None


def trim_heap() -> None:
    """Hand the C heap's free pages back to the system (glibc's ``malloc_trim``; elsewhere
    nothing). Arrays that pool and Dask threads receive live in per-thread heaps, which keep
    their pages once the arrays are freed."""
    trim = _malloc_trim()
    if trim is not None:
        trim(0)
