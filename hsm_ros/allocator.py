"""glibc malloc's settings for a process that runs for days: few arenas, free pages given back.

glibc gives each thread that allocates a heap of its own (an arena), up to 8 per core.
hsm_node's threads (the executor, the worker, torch's OpenMP threads, the DDS threads) each
allocate and free camera-sized buffers at every frame; spread over many arenas the freed space
fragments, and the resident set climbs in steps of a few MB that it never gives back.
:func:`limit_arenas` caps the arenas as ``MALLOC_ARENA_MAX`` would (glibc reads that variable
once, at the first allocation, so a running program must call ``mallopt``), and
:func:`release_free_memory` returns the free pages inside the heaps to the system
(``malloc_trim``), as the node does every 30 s. ``benchmarks/soak_bench.py`` measures the
effect (docs/performance.md, "Memory over a long run").

Where the C library is not glibc, each function does nothing and says so by its result.
"""

from __future__ import annotations

import ctypes
import os
import platform
from collections.abc import Mapping
from functools import cache

#: The arenas hsm_node allows itself unless ``MALLOC_ARENA_MAX`` says otherwise.
ARENA_LIMIT = 2
#: mallopt's parameter number for the arena limit (glibc's malloc.h).
_M_ARENA_MAX = -8


@cache
def _glibc() -> ctypes.CDLL | None:
    """The process's C library if it is glibc (whose malloc these settings are for)."""
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return None
    libc = ctypes.CDLL(None)
    libc.open_memstream.restype = ctypes.c_void_p
    libc.open_memstream.argtypes = [ctypes.POINTER(ctypes.c_void_p), ctypes.POINTER(ctypes.c_size_t)]
    libc.malloc_info.argtypes = [ctypes.c_int, ctypes.c_void_p]
    libc.fclose.argtypes = [ctypes.c_void_p]
    libc.free.argtypes = [ctypes.c_void_p]
    libc.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    libc.malloc_trim.argtypes = [ctypes.c_size_t]
    return libc


def limit_arenas(limit: int = ARENA_LIMIT, *, environ: Mapping[str, str] = os.environ) -> bool:
    """Allow malloc at most ``limit`` arenas from now on, unless the user set
    ``MALLOC_ARENA_MAX`` (glibc has applied theirs). Call it first thing, before the threads
    start: an arena a thread already has stays, and glibc fixes its own limit for good once the
    process has more than 8 arenas. True if it set the limit."""
    if limit < 1:
        raise ValueError(f"limit_arenas: limit must be at least 1, got {limit}")
    libc = _glibc()
    if libc is None or "MALLOC_ARENA_MAX" in environ:
        return False
    return bool(libc.mallopt(_M_ARENA_MAX, limit))


def release_free_memory() -> bool:
    """Give the free pages in every arena back to the system (the resident set shrinks by them;
    the address space stays). True if glibc released any."""
    libc = _glibc()
    return libc is not None and bool(libc.malloc_trim(0))


def arena_count() -> int | None:
    """How many arenas malloc has (``malloc_info``'s heaps); None where the C library is not glibc."""
    libc = _glibc()
    if libc is None:
        return None
    buffer, size = ctypes.c_void_p(), ctypes.c_size_t()
    stream = libc.open_memstream(ctypes.byref(buffer), ctypes.byref(size))
    if not stream:
        raise OSError(ctypes.get_errno(), "open_memstream failed")
    try:
        libc.malloc_info(0, stream)
    finally:
        libc.fclose(stream)  # sets buffer and size
    try:
        text = ctypes.string_at(buffer, size.value).decode()
    finally:
        libc.free(buffer)
    return text.count("<heap nr=")


def resident_mb() -> float | None:
    """This process's resident set in MB (``/proc/self/statm``); None where there is no /proc."""
    try:
        with open("/proc/self/statm") as statm:
            pages = int(statm.read().split()[1])
    except OSError:
        return None
    return pages * os.sysconf("SC_PAGE_SIZE") / 1e6
