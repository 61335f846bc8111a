"""Giving freed heap memory back to the operating system during a long replay (glibc only).

glibc keeps freed memory in its arenas (one per thread that allocates: decode, network, the per-frame work and
Rerun's writers), and a long replay's resident size creeps up as they fragment. ``malloc_trim`` returns every
free page of every arena; the replay calls it every few dozen frames (its effect is in the README's
"Benchmarks"). Elsewhere (macOS, musl, Windows) it does nothing.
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
