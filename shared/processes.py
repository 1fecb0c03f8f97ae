"""Every process of exo-hlc in one table (issues 21, 36), where every layer can read it: what `exo up`
starts and in which order, what `exo service NAME` runs, which cores `exo replay --offline` re-runs,
the systemd units, each process's CPU scheduling (shared/scheduling.py) and what its role may put on
the bus (shared/security.py) all derive from `PROCESSES`. A new model service is one row here (and its
package with a `ServiceCore`, see shared/service.py); nothing else needs to name it. Modules are named
as strings: this table imports none of them.

The order of the rows is the start order (the stop order is its reverse, see exo/supervisor.py):
the router first, then what must see everything from the start (the recorder, the live viewer), the
simulated PCBs, the bridge, the model services, the trajectory last. Among the model services it
also breaks ties between events at the same instant in an offline re-run.
"""

from __future__ import annotations

import importlib
import importlib.util
from dataclasses import dataclass
from typing import Any, Literal

from shared import keys
from shared.scheduling import Scheduling

# When `exo up` starts the process: always, or only with the embedded router, a recording, the live
# viewer enabled, or `--sim`.
Start = Literal["always", "embedded_router", "record", "live", "sim"]
NORMAL = Scheduling()
CONTROL = Scheduling(nice=-5, realtime=True)


@dataclass(frozen=True)
class ProcessEntry:
    name: str  # its liveliness name, security role, log `service` and unit `exo-<name>.service`
    description: str
    argv: tuple[str, ...]  # after `exo [global options]`
    module: str  # what implements it: a row whose module is absent (a partial checkout) is skipped
    start: Start = "always"
    after: tuple[str, ...] = ("router",)  # ordered after these at boot (systemd); the router is required
    scheduling: Scheduling = NORMAL
    core: str | None = None  # "module:Class" of a model service's ServiceCore (`exo service`, offline)
    unit: bool = True  # a systemd unit (not the simulated PCBs: on the exoskeleton the PCBs are real)
    watchdog_s: int = 5  # systemd WatchdogSec
    # The key expressions its role may put (the router drops the rest, shared/security.py), besides its
    # own health, exo/fault and its liveliness token; and those it subscribes to one by one but may not
    # put (Zenoh's log of a refusal on them may be the subscription's, exo/acl_log.py).
    puts: tuple[str, ...] = ()
    subscribes: tuple[str, ...] = ()

    @property
    def available(self) -> bool:
        try:
            return importlib.util.find_spec(self.module) is not None
        except ModuleNotFoundError:  # its package is absent too
            return False

    @property
    def package(self) -> str:
        """A model service's package: its model, `<package>.train` and `<package>.evaluate`."""
        assert self.core is not None, f"{self.name} has no core"
        return self.core.split(":")[0].rsplit(".", 1)[0]

    def core_class(self) -> Any:
        """The ServiceCore class of a model service (ImportError where its module is absent)."""
        assert self.core is not None, f"{self.name} has no core"
        module, cls = self.core.split(":")
        return getattr(importlib.import_module(module), cls)


PROCESSES: tuple[ProcessEntry, ...] = (
    # Its own session is inside the router: no rule applies to it.
    ProcessEntry("router", "Zenoh router", ("router",), "exo.commands.router", start="embedded_router", after=(),
                 scheduling=Scheduling(realtime=True)),
    # Normal priority, not +5: beside one busy process at nice 0, +5 left it a quarter of a core.
    ProcessEntry("recorder", "MCAP recorder", ("record",), "recorder.recorder", start="record", watchdog_s=10),
    # A viewer: normal scheduling, it drops for slow clients (exo/live.py). It puts the pilot's keys
    # only with live.allow_commands (shared/security.py).
    ProcessEntry("live", "Foxglove live server", ("live",), "exo.live", start="live", watchdog_s=10),
    # Stands in for hardware that keeps its own time; announces the replayed subject as the pilot.
    ProcessEntry("sim", "simulated joint PCBs", ("sim", "pcb"), "bridge_can.sim", start="sim", scheduling=CONTROL,
                 unit=False, puts=(keys.ALL_SIM_PHASES, keys.ALL_PILOT)),
    ProcessEntry("bridge", "CAN bridge to the joint PCBs", ("bridge",), "bridge_can.bridge",
                 scheduling=Scheduling(nice=-10, realtime=True), puts=(keys.ALL_JOINT_STATES, keys.ALL_CAN),
                 subscribes=(keys.PILOT_COMMAND,)),
    ProcessEntry("phase", "gait phase service", ("service", "phase"), "services.phase.core",
                 after=("router", "bridge"), scheduling=CONTROL, core="services.phase.core:PhaseCore",
                 puts=(keys.ALL_GAIT_PHASES,), subscribes=(keys.ALL_PILOT, keys.GAIT_PERIOD)),
    # Changes with the speed command only.
    ProcessEntry("period", "gait period service", ("service", "period"), "services.period.core",
                 after=("router", "bridge"), scheduling=Scheduling(nice=5), core="services.period.core:PeriodCore",
                 puts=(keys.GAIT_PERIOD,), subscribes=(keys.ALL_PILOT,)),
    ProcessEntry("trajectory", "trajectory service", ("service", "trajectory"), "services.trajectory.core",
                 after=("router", "bridge", "period", "phase"), scheduling=CONTROL,
                 core="services.trajectory.core:TrajectoryCore",
                 puts=(keys.ALL_JOINT_SETPOINTS, keys.ALL_TRAJECTORIES),
                 subscribes=(keys.ALL_PILOT, keys.GAIT_PERIOD)),
)


def entry(name: str) -> ProcessEntry:
    found = [p for p in PROCESSES if p.name == name]
    if not found:
        raise KeyError(f"no process {name!r} (shared/processes.py)")
    return found[0]


def model_services() -> tuple[ProcessEntry, ...]:
    """The processes that run a model's core, in table order."""
    return tuple(p for p in PROCESSES if p.core is not None)


def units() -> tuple[ProcessEntry, ...]:
    return tuple(p for p in PROCESSES if p.unit)
