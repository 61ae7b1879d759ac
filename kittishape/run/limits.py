"""What this machine can take: the upper bounds of the options that size memory and processes.

``--batch-size`` and ``--points`` are bounded by the machine's memory (``--help`` shows the
bounds; a larger value is a usage error before any work), ``--workers`` is capped by its cores
and memory (with one line saying what was used). The per-unit costs are peak-memory
measurements of ``kittishape complete`` (docs/batch.md, *Limits*); memory is the machine's (or
its control group's) total, not what happens to be free, so the bounds do not change from one
run to the next.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

MIB, GIB = 2**20, 2**30
BASE_BYTES = GIB  # one process: Python, torch, the network, scans and their crops in flight
ROW_BYTES = 12 * MIB  # the shipped network's peak per batch row (10.4 MB measured)
POINT_BYTES = 400  # per input point of one box in flight (raw, the heaviest method per point)
BOXES_IN_FLIGHT = 64  # a frame's boxes (KITTI has up to ~30 cars) x the frames in flight
MAX_BATCH = 4096
MAX_POINTS = 2**20


@dataclass(frozen=True)
class Machine:
    cores: int
    memory: int  # bytes

    def describe(self) -> str:
        return f"{self.cores} core(s), {self.memory / GIB:.1f} GiB of memory"


def machine() -> Machine:
    """This machine's usable cores (affinity, CPU quota) and total memory (cgroup limit)."""
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    quota = _read("/sys/fs/cgroup/cpu.max").split()
    if len(quota) == 2 and quota[0].isdigit() and quota[1].isdigit() and int(quota[1]):
        cores = min(cores, max(1, math.ceil(int(quota[0]) / int(quota[1]))))
    memory = _total_memory()
    for p in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        v = _read(p).strip()
        if v.isdigit() and 0 < int(v) < memory:
            memory = int(v)
    return Machine(max(cores, 1), memory)


def max_batch_size(m: Machine | None = None) -> int:
    """The largest ``--batch-size``: a frame's batches run side by side, one per core, each at
    the full row count, beside one process's base."""
    m = m or machine()
    return int(min(MAX_BATCH, max(1, (m.memory - BASE_BYTES) // (ROW_BYTES * m.cores))))


def max_points(m: Machine | None = None) -> int:
    """The largest ``--points`` (input points per box)."""
    m = m or machine()
    return int(min(MAX_POINTS, max(16, (m.memory - BASE_BYTES)
                                   // (POINT_BYTES * BOXES_IN_FLIGHT))))


def worker_bytes(batch_size: int) -> int:
    """Peak memory of one Dask worker process (one torch thread: one batch at a time)."""
    return BASE_BYTES + batch_size * ROW_BYTES


def cap_workers(requested: int, batch_size: int, m: Machine | None = None
                ) -> tuple[int, str | None]:
    """The worker processes to start for ``--workers requested``: at most one per core and
    as many as the memory holds; with the line that says so when that is fewer."""
    m = m or machine()
    per = worker_bytes(batch_size)
    fit = max(1, min(m.cores, m.memory // per))
    if requested <= fit:
        return requested, None
    return fit, (f"--workers {requested}: using {fit} worker process(es) ({m.describe()}, "
                 f"{per / GIB:.1f} GiB per worker)")


def _total_memory() -> int:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 8 * GIB


def _read(path: str) -> str:
    try:
        with open(path) as f:
            return f.read()
    except OSError:
        return ""
