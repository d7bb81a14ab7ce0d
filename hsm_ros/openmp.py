"""How long torch's OpenMP threads spin before they sleep: set before torch loads libgomp.

libgomp (the OpenMP runtime of torch's Linux wheels) reads ``GOMP_SPINCOUNT`` once, when it is
loaded. A thread that reaches the end of a parallel region spins that many times waiting for
the next one before it sleeps. libgomp's default (300,000 spins, a few milliseconds) suits a
machine with a core for every thread. On a computer whose other processes want the cores too, a
spinning thread holds a core that the thread it waits for needs, and every parallel region waits
for its slowest thread. :data:`SPIN_COUNT` is chosen from a sweep under one competing busy process
on 2 cores (docs/performance.md, "The node's overhead, and where it goes").
"""

from __future__ import annotations

import os

#: Spins before an idle OpenMP thread sleeps (libgomp estimates about 100,000 per millisecond).
SPIN_COUNT = 3000


def set_spin_default() -> bool:
    """Set ``GOMP_SPINCOUNT`` to :data:`SPIN_COUNT` unless the user chose it or
    ``OMP_WAIT_POLICY``. It takes effect only if torch is not loaded yet; hence ``hsm_ros``
    calls this first thing. True if it set it."""
    if "GOMP_SPINCOUNT" in os.environ or "OMP_WAIT_POLICY" in os.environ:
        return False
    os.environ["GOMP_SPINCOUNT"] = str(SPIN_COUNT)
    return True
