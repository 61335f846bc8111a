"""Giving freed heap memory back to the operating system during a long replay (glibc only).

glibc keeps freed memory in its arenas (one per thread that allocates: decode, network, the per-frame work and
Rerun's writers), and a long replay's resident size crept up as they fragmented. ``malloc_trim`` returns
every free page of every arena. Called every 50 frames, it flattened the middle of a 10-minute replay
(resident size sampled every 0.5 s: highest 20-s sample 767 MB against 831 MB without); its peak, set by
transient allocations that coincide, moved less (802 and 823 MB in two runs with it, 813-839 MB in three
without). A call took about 5 ms in a fresh process. Elsewhere (macOS, musl, Windows) it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

__all__ = ["release_free_heap"]


@functools.lru_cache(maxsize=1)
def _malloc_trim():
    name = ctypes.util.find_library("c")
    if not name:
        return None
    try:
        trim = ctypes.CDLL(name).malloc_trim
    except (OSError, AttributeError):  # not glibc
        return None
    trim.argtypes = [ctypes.c_size_t]
    trim.restype = ctypes.c_int
    return trim


def release_free_heap() -> bool:
    """Return the free pages of every malloc arena to the OS; whether it could (glibc) or not."""
    trim = _malloc_trim()
    if trim is None:
        return False
    trim(0)
    return True
