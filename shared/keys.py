"""The Zenoh key space: every key expression of the system is written here and nowhere else."""

from __future__ import annotations

from typing import Literal, get_args

Leg = Literal["left", "right"]
JointName = Literal["hip_flexion", "hip_abduction", "knee_flexion"]
LEGS: tuple[Leg, ...] = get_args(Leg)
JOINTS: tuple[JointName, ...] = get_args(JointName)
ALL_JOINTS: tuple[tuple[Leg, JointName], ...] = tuple((leg, joint) for leg in LEGS for joint in JOINTS)

ROOT = "exo"
EVERYTHING = "exo/**"
ALIVE_PREFIX = "exo/alive"


def joint_state(leg: Leg, joint: JointName) -> str:
    return f"exo/joint/{leg}/{joint}/state"


def joint_setpoint(leg: Leg, joint: JointName) -> str:
    return f"exo/joint/{leg}/{joint}/setpoint"


def gait_phase(leg: Leg) -> str:
    return f"exo/gait/{leg}/phase"


def trajectory(leg: Leg, joint: JointName) -> str:
    return f"exo/trajectory/{leg}/{joint}"


def health(service: str) -> str:
    return f"exo/health/{service}"


def sim_phase(leg: Leg) -> str:
    """Ground-truth phase published by the joint-PCB simulator in replay mode."""
    return f"exo/sim/{leg}/phase"


def alive(service: str) -> str:
    """Liveliness token of a running process."""
    return f"{ALIVE_PREFIX}/{service}"


GAIT_PERIOD = "exo/gait/period"
PILOT_PROFILE = "exo/pilot/profile"
PILOT_COMMAND = "exo/pilot/command"
CAN_RX = "exo/can/rx"
CAN_TX = "exo/can/tx"
FAULT = "exo/fault"

# State, not streams: the router keeps the newest message of each (exo/bus_memory.py) and answers
# Zenoh queries with it, so a process that starts or restarts later learns the pilot's current
# command and profile (`Node.latest`; publishers announce each once) and the current gait period
# (published at 1 Hz: without it a restarted trajectory held for up to a second, and whether it had
# heard the last one depended on the moment it subscribed, which an offline re-run cannot know).
LATCHED = (PILOT_COMMAND, PILOT_PROFILE, GAIT_PERIOD)
ALL_PILOT = "exo/pilot/*"

# What moves the joints: never replayed into a loop whose bridge is alive (exo replay).
CONTROL = ("exo/pilot/*", "exo/joint/*/*/setpoint")
REPLAY_PREFIX = "replay"  # where `exo replay` publishes by default, out of every live subscriber's way

# Wildcard forms, for subscribers that want a family of keys.
ALL_JOINT_STATES = "exo/joint/*/*/state"
ALL_JOINT_SETPOINTS = "exo/joint/*/*/setpoint"
ALL_GAIT_PHASES = "exo/gait/*/phase"
ALL_TRAJECTORIES = "exo/trajectory/*/*"
ALL_HEALTH = "exo/health/*"
ALL_SIM_PHASES = "exo/sim/*/phase"
ALL_ALIVE = "exo/alive/*"
ALL_CAN = "exo/can/*"


def parse_joint_key(key: str) -> tuple[Leg, JointName]:
    """(leg, joint) of a key under `exo/joint/...` or `exo/trajectory/...`; ValueError otherwise."""
    parts = key.split("/")
    if len(parts) >= 4 and parts[0] == ROOT and parts[1] in ("joint", "trajectory"):
        leg, joint = parts[2], parts[3]
        if leg in LEGS and joint in JOINTS:
            return leg, joint  # type: ignore[return-value]
    raise ValueError(f"not a joint key: {key!r}")


def parse_leg_key(key: str) -> Leg:
    """Leg of `exo/gait/{leg}/phase` or `exo/sim/{leg}/phase`; ValueError otherwise."""
    parts = key.split("/")
    if len(parts) == 4 and parts[0] == ROOT and parts[2] in LEGS:
        return parts[2]  # type: ignore[return-value]
    raise ValueError(f"not a per-leg key: {key!r}")


def recovered_keys() -> tuple[str, ...]:
    """What a recording must never miss (docs/recording.md, "Nothing lost"): the publisher of each of
    these keeps a bounded cache (`record.cache_s`) that a recorder which restarts or starts late
    queries: joint states and setpoints, gait phases and period, trajectories, pilot command and
    profile, faults. Raw CAN frames (which repeat the states and setpoints), health and simulator
    truth are not cached. Concrete keys: the recorder asks each cache on its own (one query for many
    caches of one process came back with whole caches missing, zenoh-ext 1.10)."""
    return (*(k(*lj) for lj in ALL_JOINTS for k in (joint_state, joint_setpoint, trajectory)),
            *(gait_phase(leg) for leg in LEGS), GAIT_PERIOD, PILOT_PROFILE, PILOT_COMMAND, FAULT)


RECOVERED = frozenset(recovered_keys())


def matches(pattern: str, key: str) -> bool:
    """Whether `key` matches a pattern of single-chunk wildcards (`*`)."""
    p, k = pattern.split("/"), key.split("/")
    return len(p) == len(k) and all(a == "*" or a == b for a, b in zip(p, k, strict=True))
