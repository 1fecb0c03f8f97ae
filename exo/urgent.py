"""An e-stop given from a shell runs ahead of the loop it stops.

`exo pilot command --mode estop` is a new process: interpreter start, imports and the Zenoh
connection take ~0.3 s of a quiet machine, and on a loaded one it waited seconds behind the
real-time control path (p99 8.2 s over 50 runs, docs/benchmarks.md). So before anything else is
imported it asks for SCHED_FIFO one step above the control path, guarded by RLIMIT_RTTIME like every
real-time thread here; where that is refused it runs as it is (the console, `exo pilot console`, is
the way that needs no privilege).
"""

from __future__ import annotations

import contextlib
import os
import resource

PRIORITY = 21  # the control path's default (scheduling.realtime_priority = 20) + 1
# The pilot's other one-shot commands (walk, stand, a profile) go ahead of everything on the machine
# but the control path: behind it, so that their start-up (~0.3 s of CPU) never delays a setpoint;
# ahead of the recorder, the viewers and other users' jobs, which had held a `stand` for seconds.
COMMAND_PRIORITY = PRIORITY - 2
RTTIME_US = (1_000_000, 2_000_000)  # as shared.scheduling; start-up reads from the page cache without blocking


def is_estop(argv: list[str]) -> bool:
    return "pilot" in argv and "estop" in argv


def priority_of(argv: list[str]) -> int | None:
    """The real-time priority a command line starts at: an e-stop ahead of the loop, the pilot's other
    one-shot commands just behind it; None: normal scheduling."""
    if is_estop(argv):
        return PRIORITY
    if "pilot" in argv and ("command" in argv or "profile" in argv):
        return COMMAND_PRIORITY
    return None


def run_ahead(priority: int = PRIORITY) -> bool:
    """Switch this process to SCHED_FIFO at `priority`; whether it worked."""
    with contextlib.suppress(OSError, ValueError):
        resource.setrlimit(resource.RLIMIT_RTTIME, RTTIME_US)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return True
    return False
