"""glibc malloc's settings reach glibc: the arena limit holds for threads that start later, a
user's MALLOC_ARENA_MAX stands, and the free pages inside the heap go back to the system. Each
probe runs in a fresh interpreter (glibc fixes its arena limit once a process has more than 8)."""

from __future__ import annotations

import json
import mmap
import os
import platform
import subprocess
import sys

import pytest

from hsm_ros import allocator

pytestmark = pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="needs glibc's malloc (malloc_info, mallopt)")

# Six threads that each allocate and stay alive together, then the arena count.
THREADS = """
import ctypes, json, sys, threading
from hsm_ros import allocator
limited = allocator.limit_arenas(int(sys.argv[1])) if sys.argv[1] != "none" else None
libc = ctypes.CDLL(None)
libc.malloc.restype = ctypes.c_void_p
barrier = threading.Barrier(7)
def allocate():
    libc.malloc(64)
    barrier.wait()
    barrier.wait()
threads = [threading.Thread(target=allocate) for _ in range(6)]
for thread in threads:
    thread.start()
barrier.wait()
print(json.dumps({"limited": limited, "arenas": allocator.arena_count()}))
barrier.wait()
"""

# 64 MB in 64 KB blocks (under glibc's mmap threshold, so inside the heap), written to, all freed
# but the last (which pins the heap's top), then the resident set before and after the release.
RELEASE = """
import ctypes, json, sys
from hsm_ros import allocator
libc = ctypes.CDLL(None)
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = [ctypes.c_void_p]
blocks = [libc.malloc(64 * 1024) for _ in range(1024)]
for block in blocks:
    ctypes.memset(block, 1, 64 * 1024)
for block in blocks[:-1]:
    libc.free(block)
before = allocator.resident_mb()
released = allocator.release_free_memory() if sys.argv[1] == "release" else None
print(json.dumps({"released": released, "freed_mb": before - allocator.resident_mb()}))
"""


def _probe(program: str, argument: str, **environment: str) -> dict:
    clean = {name: value for name, value in os.environ.items() if name != "MALLOC_ARENA_MAX"}
    output = subprocess.run([sys.executable, "-c", program, argument], env={**clean, **environment},
                            check=True, capture_output=True, text=True).stdout
    return json.loads(output)


def test_the_arena_limit_holds_for_threads_started_after_it():
    """Bug caught: limit_arenas that does not reach mallopt (or passes the wrong parameter)."""
    assert _probe(THREADS, "none")["arenas"] == 7, "without a limit each thread has an arena of its own"
    assert _probe(THREADS, "2") == {"limited": True, "arenas": 2}


def test_the_users_malloc_arena_max_stands():
    """Bug caught: limit_arenas overriding MALLOC_ARENA_MAX=3 with its own 2."""
    assert _probe(THREADS, "2", MALLOC_ARENA_MAX="3") == {"limited": False, "arenas": 3}


def test_a_limit_below_one_is_refused():
    with pytest.raises(ValueError, match="got 0"):
        allocator.limit_arenas(0)


def test_free_pages_inside_the_heap_go_back_to_the_system():
    """Bug caught: release_free_memory that does not call malloc_trim: 64 MB freed stays resident."""
    assert _probe(RELEASE, "keep")["freed_mb"] < 5, "glibc gave the middle of the heap back by itself"
    result = _probe(RELEASE, "release")
    assert result["released"] is True and result["freed_mb"] > 55, result


def test_the_resident_set_counts_what_this_process_touches():
    """Bug caught: resident_mb reading the virtual size (statm's first field) or the wrong unit."""
    size = 64 * 1024 * 1024
    # A mapping of its own: fresh pages whatever the heap already holds; a page is resident once written.
    with mmap.mmap(-1, size) as block:
        before = allocator.resident_mb()
        for offset in range(0, size, mmap.PAGESIZE):
            block[offset] = 1
        assert 60 < allocator.resident_mb() - before < 70
