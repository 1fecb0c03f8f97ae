"""Every process of exo-hlc in one table (issues 21, 36), where every layer can read it: what `exo up`
starts and in which order, what `exo service NAME` runs, which cores `exo replay --offline` re-runs,
the systemd units, each process's CPU scheduling (shared/scheduling.py), what its role may put on
the bus (shared/security.py), the message type on each of its keys (shared/messages.py), what the
recorder keeps under load (recorder/queue.py) and how `exo replay --offline` compares a re-run with
the recording (exo/offline.py) all derive from `PROCESSES`. A new model service is one row here (and its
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
class Comparison:
    """How `exo replay --offline` scores a re-run's output against the recorded one: `field` by
    `metric`, over the samples valid on both sides (`valid`: a field and the value that makes a sample
    valid; None: every sample)."""

    field: str
    metric: Literal["circular_mae", "rms", "mae"]
    label: str  # as the report names it
    valid: tuple[str, Any] | None = None


@dataclass(frozen=True)
class Output:
    """A key expression a process puts, the message it carries and how the other layers treat it."""

    key: str
    message: str | None  # "module:Class" of its message type; None where the key carries several
    kept: bool = True  # never thinned by the recorder under load (only its hard bounds refuse it)
    compared: Comparison | None = None  # re-run offline and compared with the recording


PHASE = Comparison("phase", "circular_mae", "circular MAE (cycles)", valid=("valid", True))
SETPOINT = Comparison("position_rad", "rms", "RMS position (rad)", valid=("mode", "track"))
PERIOD = Comparison("period_s", "mae", "MAE period (s)")


def _msg(name: str) -> str:
    return f"shared.messages:{name}"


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
    # A core that runs a trained artifact: [models].<name> names its file (installed with the units,
    # checked by `exo systemd check`), trained by `<package>.train`, evaluated by `<package>.evaluate`.
    trained: bool = True
    unit: bool = True  # a systemd unit (not the simulated PCBs: on the exoskeleton the PCBs are real)
    watchdog_s: int = 5  # systemd WatchdogSec
    # What it puts: its role may put these and nothing else (the router drops the rest,
    # shared/security.py) besides its own health, exo/fault and its liveliness token. And the keys it
    # subscribes to one by one but may not put (Zenoh's log of a refusal on them may be the
    # subscription's, exo/acl_log.py).
    outputs: tuple[Output, ...] = ()
    subscribes: tuple[str, ...] = ()

    @property
    def puts(self) -> tuple[str, ...]:
        return tuple(o.key for o in self.outputs)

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
                 unit=False, outputs=(Output(keys.ALL_SIM_PHASES, _msg("GaitPhase"), kept=False),
                                      Output(keys.ALL_PILOT, None))),
    ProcessEntry("bridge", "CAN bridge to the joint PCBs", ("bridge",), "bridge_can.bridge",
                 scheduling=Scheduling(nice=-10, realtime=True),
                 # Raw frames repeat the states and setpoints: thinned first.
                 outputs=(Output(keys.ALL_JOINT_STATES, _msg("JointState")),
                          Output(keys.ALL_CAN, _msg("CanFrames"), kept=False)),
                 subscribes=(keys.PILOT_COMMAND,)),
    ProcessEntry("phase", "gait phase service", ("service", "phase"), "services.phase.core",
                 after=("router", "bridge"), scheduling=CONTROL, core="services.phase.core:PhaseCore",
                 outputs=(Output(keys.ALL_GAIT_PHASES, _msg("GaitPhase"), compared=PHASE),),
                 subscribes=(keys.ALL_PILOT, keys.GAIT_PERIOD)),
    # Changes with the speed command only.
    ProcessEntry("period", "gait period service", ("service", "period"), "services.period.core",
                 after=("router", "bridge"), scheduling=Scheduling(nice=5), core="services.period.core:PeriodCore",
                 outputs=(Output(keys.GAIT_PERIOD, _msg("GaitPeriod"), compared=PERIOD),),
                 subscribes=(keys.ALL_PILOT,)),
    ProcessEntry("trajectory", "trajectory service", ("service", "trajectory"), "services.trajectory.core",
                 after=("router", "bridge", "period", "phase"), scheduling=CONTROL,
                 core="services.trajectory.core:TrajectoryCore",
                 outputs=(Output(keys.ALL_JOINT_SETPOINTS, _msg("JointSetpoint"), compared=SETPOINT),
                          Output(keys.ALL_TRAJECTORIES, _msg("Trajectory"))),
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


def trained_services() -> tuple[ProcessEntry, ...]:
    """The model services that ship a trained artifact, in table order."""
    return tuple(p for p in model_services() if p.trained)


def units() -> tuple[ProcessEntry, ...]:
    return tuple(p for p in PROCESSES if p.unit)


# Keys without a row: every process's health and faults, the operator's tools' pilot keys.
COMMON_OUTPUTS: tuple[Output, ...] = (
    Output(keys.PILOT_PROFILE, _msg("PilotProfile")),
    Output(keys.PILOT_COMMAND, _msg("WalkCommand")),
    Output(keys.ALL_HEALTH, _msg("Health"), kept=False),
    Output(keys.FAULT, _msg("Fault")),
)


def outputs() -> tuple[Output, ...]:
    """Every declared output, the processes' in table order, then the common keys."""
    return (*(o for p in PROCESSES for o in p.outputs), *COMMON_OUTPUTS)


def output_of(key: str) -> Output | None:
    """The declared output a concrete key belongs to (a typed one first), or None."""
    found = [o for o in outputs() if keys.matches(o.key, key)]
    return next((o for o in found if o.message is not None), found[0] if found else None)
