"""CPU scheduling of each process (the policies are rows of shared/processes.py), for `exo up`, the
systemd units and the processes themselves.

The control path (router, bridge, phase, trajectory, and in simulation the PCBs that stand in for
hardware) runs under SCHED_FIFO at one priority where the OS permits it (root, CAP_SYS_NICE or an
RLIMIT_RTPRIO, which the systemd units grant): a frame's way bridge → router → phase → router →
trajectory → router → bridge is then never queued behind the recorder, the period service or anything
else on the machine. One priority for all, not a ladder: each stage waits for the one before it, so
ranking them only made a higher-ranked stage's unrelated work delay the lower ones (measured,
docs/benchmarks.md).

A process turns real-time itself, every thread of it, when it is ready (`Node.run_until_stopped`),
not at exec: its start-up (imports, model loading: 0.3-0.6 s of CPU here) runs in normal scheduling,
so a restarted service never holds a core ahead of the running control path. RLIMIT_RTTIME then
bounds how long a real-time thread may run without blocking: a runaway loop is killed (and restarted
by the supervisor or systemd). A thread that is busy but blocks now and then (a message storm) is not
caught by it; the kernel's real-time throttling (kernel.sched_rt_runtime_us, 95 % by default) still
leaves the rest of the machine a share, and the services' own counters and health show the storm.
Where real-time is refused, the nice levels (set by `exo up` at spawn and by the units) apply.
"""

from __future__ import annotations

import contextlib
import os
import resource
import subprocess
import sys
from dataclasses import dataclass

# CPU time a real-time thread may use without blocking: SIGXCPU at the soft limit, SIGKILL at the hard
# one. A control step takes milliseconds; start-up is not counted (it runs before the switch).
RTTIME_SOFT_US = 1_000_000
RTTIME_HARD_US = 2_000_000


@dataclass(frozen=True)
class Scheduling:
    nice: int = 0  # where the CPU is short the control path is served first
    realtime: bool = False  # SCHED_FIFO at `scheduling.realtime_priority` once ready, where permitted


def for_process(name: str) -> Scheduling:
    """The process table's policy of `name`; a name it does not list (a test's own node): normal."""
    from shared.processes import PROCESSES  # the table's rows are built of this module's Scheduling

    return next((p.scheduling for p in PROCESSES if p.name == name), Scheduling())


def apply_nice(name: str) -> None:
    """At spawn (before exec): the process's nice level; raising priority needs privileges."""
    nice = for_process(name).nice
    if nice:
        with contextlib.suppress(OSError):
            os.nice(nice)


def enter_realtime(name: str, rt_priority: int) -> str:
    """Every thread of this process to SCHED_FIFO at `rt_priority` (threads started later inherit it
    from their creator). Returns 'fifo:<priority>', 'normal' (not a real-time process, or priority 0)
    or 'refused: <reason>'."""
    if not for_process(name).realtime or rt_priority <= 0:
        return "normal"
    try:
        limit_rttime()
        param = os.sched_param(rt_priority)
        done: set[int] = set()
        while todo := {int(t) for t in os.listdir("/proc/self/task")} - done:  # until no new thread appears
            for tid in sorted(todo):
                with contextlib.suppress(ProcessLookupError):  # a thread that just ended
                    os.sched_setscheduler(tid, os.SCHED_FIFO, param)
            done |= todo
    except (OSError, ValueError) as exc:
        return f"refused: {exc}"
    return f"fifo:{rt_priority}"


def limit_rttime() -> None:
    """RLIMIT_RTTIME at RTTIME_SOFT/HARD_US, or tighter where an inherited hard limit is lower."""
    _soft, hard = resource.getrlimit(resource.RLIMIT_RTTIME)
    cap = hard if hard != resource.RLIM_INFINITY else RTTIME_HARD_US
    resource.setrlimit(resource.RLIMIT_RTTIME, (min(RTTIME_SOFT_US, cap), min(RTTIME_HARD_US, cap)))


def realtime_permitted() -> bool:
    """Whether a process started here may turn SCHED_FIFO (probed in a child, nothing changes here)."""
    probe = "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))"
    try:
        return subprocess.run([sys.executable, "-c", probe], capture_output=True, timeout=10).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False
