"""How many threads the DEM runs on, and how they wait (no numba import: read before it loads).

A step has two parallel passes (``kernels.pair_forces``, ``kernels.advance``), each ending at
a barrier that waits for the slowest thread. On cores shared with other work one of the
threads is often off its core, and every other thread then waits for it, a step at a time.
Threads that spin at the barrier make it worse: they take the core from the thread they wait
for. So the threads sleep at a barrier (GNU OpenMP, ``OMP_WAIT_POLICY=passive``), and the
default count is the cores this process may use less the load already on them, at least one:
on a busy machine that is one thread, which has no barrier to wait at.

Measured with ``labflux bench dem throughput --busy N`` (docs/dem.md).
"""

from __future__ import annotations

import math
import os
import sys
from dataclasses import dataclass

#: numba's threading layer: GNU OpenMP (TBB's pool stalled 7x under shared cores; see docs/dem.md)
LAYER = "omp"
#: what an OpenMP thread does at a barrier: sleep at once (spinning takes the core from the
#: thread it waits for when another process shares the cores)
WAIT_POLICY = "passive"


def configure_layer() -> None:
    """Set numba's threading layer and OpenMP's waiting policy unless the environment sets
    them; both are read when numba starts its pool (its first parallel call), so this runs on
    import of ``labflux.sim.dem``, before any kernel."""
    if "NUMBA_THREADING_LAYER" not in os.environ:
        if "numba" in sys.modules:
            sys.modules["numba"].config.THREADING_LAYER = LAYER
        else:
            os.environ["NUMBA_THREADING_LAYER"] = LAYER
    os.environ.setdefault("OMP_WAIT_POLICY", WAIT_POLICY)


def usable_cores() -> int:
    """The cores this process may run on (its affinity), not all the machine's."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        return os.cpu_count() or 1


def others_load(cores: int) -> float:
    """The load of other work on this process's cores: the larger of the 1-minute load
    average and the tasks running now (less this one), scaled to our share of the machine's
    cores (a process pinned to 2 of 8 cores sees a quarter of the machine's load)."""
    try:
        avg = os.getloadavg()[0]
    except OSError:  # not available
        return 0.0
    share = cores / max(os.cpu_count() or cores, cores)
    return max(avg, running_now()) * share


def running_now() -> float:
    """Tasks running or ready to run on the machine now, less this one (``/proc/loadavg``;
    0 where there is none): the load average lags a minute behind work that just started."""
    try:
        with open("/proc/loadavg", encoding="ascii") as fh:
            return max(0.0, float(fh.read().split()[3].split("/")[0]) - 1.0)
    except (OSError, ValueError, IndexError):
        return 0.0


@dataclass(frozen=True)
class ThreadChoice:
    threads: int
    cores: int
    load: float
    given: bool = False  #: asked for (--threads, the scene's [run] threads), not chosen here

    def describe(self) -> str:
        how = "as asked" if self.given else f"of {self.cores} cores, load {self.load:.1f} on them"
        return (
            f"{self.threads} thread{'s' if self.threads != 1 else ''} ({how}; numba "
            f"{os.environ.get('NUMBA_THREADING_LAYER', LAYER)}, threads "
            f"{os.environ.get('OMP_WAIT_POLICY', WAIT_POLICY).lower()} at barriers)"
        )


def choose_threads(asked: int | None = None, limit: int | None = None) -> ThreadChoice:
    """``asked`` when given; else the usable cores less the others' load (rounded to the
    nearest whole core), at least 1 and at most ``limit`` (numba's pool size)."""
    cores = usable_cores()
    if asked:
        return ThreadChoice(int(asked), cores, math.nan, given=True)
    load = others_load(cores)
    free = int(math.floor(cores - load + 0.5))
    threads = max(1, min(cores, free, limit or cores))
    return ThreadChoice(threads, cores, load)
