"""CPU scheduling of each process, the one table `exo up` and the systemd units both apply.

The control path (router, bridge, phase, trajectory, and in simulation the PCBs that stand in for
hardware) runs under SCHED_FIFO at one priority where the OS permits it (root, CAP_SYS_NICE or an
RLIMIT_RTPRIO): a frame's way bridge → router → phase → router → trajectory → router → bridge is then
never queued behind the recorder, the period service or anything else on the machine. One priority
for all, not a ladder: each stage waits for the one before it, so ranking them only made a
higher-ranked stage's unrelated work delay the lower ones (measured, docs/benchmarks.md).

Where real-time scheduling is refused, the nice levels apply instead. RLIMIT_RTTIME bounds how long a
real-time process may run without blocking: a runaway loop is killed (and restarted by the
supervisor or systemd) instead of starving the machine.
"""

from __future__ import annotations

import contextlib
import os
import resource
from dataclasses import dataclass

# CPU time a real-time process may use without blocking: SIGXCPU at the soft limit, SIGKILL at the
# hard one. A control step takes milliseconds, but start-up runs real-time too and reading imports and
# models from the page cache does not block: 0.3-0.6 s of CPU per process here, so the limit leaves
# room for a computer several times slower.
RTTIME_SOFT_US = 10_000_000
RTTIME_HARD_US = 20_000_000


@dataclass(frozen=True)
class Scheduling:
    nice: int = 0  # where the CPU is short the control path is served first
    realtime: bool = False  # SCHED_FIFO at `scheduling.realtime_priority` where permitted


SCHEDULING: dict[str, Scheduling] = {
    "router": Scheduling(realtime=True),
    "bridge": Scheduling(nice=-10, realtime=True),
    "phase": Scheduling(nice=-5, realtime=True),
    "trajectory": Scheduling(nice=-5, realtime=True),
    "sim": Scheduling(nice=-5, realtime=True),  # stands in for hardware that keeps its own time
    "recorder": Scheduling(nice=5),
    "period": Scheduling(nice=5),  # changes with the speed command only; a restart takes seconds anyway
}


def for_process(name: str) -> Scheduling:
    return SCHEDULING.get(name, Scheduling())


def apply(sched: Scheduling, rt_priority: int) -> None:
    """In the child before exec (threads created later, Zenoh's included, inherit the policy)."""
    if sched.realtime and rt_priority > 0:
        with contextlib.suppress(OSError, ValueError):  # not permitted: the nice level below applies
            resource.setrlimit(resource.RLIMIT_RTTIME, (RTTIME_SOFT_US, RTTIME_HARD_US))
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority))
    if sched.nice:
        with contextlib.suppress(OSError):  # raising priority needs privileges: default then
            os.nice(sched.nice)


def policy_of(pid: int) -> str:
    """'fifo:<priority>' or 'normal', for the supervisor's log."""
    try:
        if os.sched_getscheduler(pid) == os.SCHED_FIFO:
            return f"fifo:{os.sched_getparam(pid).sched_priority}"
    except OSError:
        return "unknown"
    return "normal"
