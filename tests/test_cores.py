"""Every core the processes run, through one conformance check (scikit-learn's `check_estimator`
idea, issue 21): driven offline on a synthetic walk, each output is a key of the contract whose
message type accepts it, and the same inputs give the same outputs."""

from __future__ import annotations

import pytest

from bench.bench_recorder import SINE_GAIT_PERIOD_S, sine_gait
from bridge_can import protocol
from bridge_can.offline import OfflineBridge
from shared import keys, processes
from shared.config import load_config
from shared.messages import (
    CanFrames,
    GaitPeriod,
    GaitPhase,
    JointSetpoint,
    JointState,
    PilotProfile,
    WalkCommand,
    decode,
    encode,
    matches,
    message_type,
)
from shared.service import drive_offline

T0 = 10_000_000_000
SECONDS, HZ = 4.0, 200.0


def synthetic_walk(cfg) -> list:
    """A pilot told to walk; joint states (and the same as CAN frames) of 1.1 s cycles, their phases and
    period, setpoints: every core's inputs."""
    out: list = [(T0, keys.PILOT_PROFILE, PilotProfile(stamp_ns=T0, source="t", seq=0, age_years=30, sex="F",
                                                       height_m=1.7, mass_kg=65)),
                 (T0, keys.PILOT_COMMAND, WalkCommand(stamp_ns=T0, source="t", seq=0, mode="walk", speed_m_s=1.0))]
    for i in range(int(SECONDS * HZ)):
        t = T0 + 1_000_000 + int(i * 1e9 / HZ)
        frames = []
        for leg, joint in keys.ALL_JOINTS:
            pos, vel = sine_gait(leg, joint, i / HZ)
            out.append((t, keys.joint_state(leg, joint), JointState(stamp_ns=t, source="bridge", seq=i, leg=leg,
                                                                    joint=joint, position_rad=pos, velocity_rad_s=vel)))
            state = protocol.encode_state(cfg.node_id(leg, joint), pos, vel, 0, i % 16)
            frames.append(protocol.to_raw(state, t, protocol.frame_name(state.arbitration_id)))
            out.append((t + 500_000, keys.joint_setpoint(leg, joint), JointSetpoint(
                stamp_ns=t + 500_000, source="trajectory", seq=i, leg=leg, joint=joint, position_rad=pos,
                velocity_rad_s=vel)))
        out.append((t, keys.CAN_RX, CanFrames(stamp_ns=t, source="bridge", seq=i, frames=frames)))
        for leg in keys.LEGS:  # what the phase and period services would say of it
            cycle = (i / HZ / SINE_GAIT_PERIOD_S + (0.5 if leg == "right" else 0.0)) % 1.0
            out.append((t + 300_000, keys.gait_phase(leg), GaitPhase(
                stamp_ns=t + 300_000, source="phase", seq=i, leg=leg, phase=cycle, uncertainty=0.01, valid=True,
                input_stamp_ns=t)))
        if i % int(HZ / 2) == 0:
            out.append((t, keys.GAIT_PERIOD, GaitPeriod(stamp_ns=t, source="period", seq=i, period_s=1.1, std_s=0.05,
                                                        prior_s=1.1, prior_std_s=0.05, speed_m_s=1.0)))
    return sorted(out, key=lambda item: item[0])


def cores(cfg):
    """Each process's core: the model services on the shipped models, and the bridge's."""
    made = [(p.name, lambda p=p: p.core_class()(cfg, cfg.resolve(cfg.models.dir))) for p in processes.model_services()]
    return [*made, ("bridge", lambda: OfflineBridge(cfg, T0))]


CFG = load_config(environ={})
# What each core must produce on a walk (a core may add health-like outputs; these are its job).
MAIN_OUTPUTS = {"phase": (keys.ALL_GAIT_PHASES,), "period": (keys.GAIT_PERIOD,),
                "trajectory": (keys.ALL_TRAJECTORIES, keys.ALL_JOINT_SETPOINTS),
                "bridge": (keys.ALL_JOINT_STATES, keys.CAN_TX)}


@pytest.mark.parametrize("name,make", cores(CFG), ids=[n for n, _ in cores(CFG)])
def test_core_conforms(name, make):
    cfg = CFG
    if not cfg.resolve(cfg.models.dir).exists():
        pytest.skip("no shipped models here")
    core = make()
    assert core.name == name and core.inputs and isinstance(core.health(), dict)
    walk = synthetic_walk(cfg)
    outputs = list(drive_offline(core, walk))
    assert outputs, f"{name} produced nothing on a synthetic walk"
    for seq, (t_ns, key, fields) in enumerate(outputs):
        cls = message_type(key)
        assert cls is not None, f"{name} produced {key!r}, a key outside the contract"
        msg = cls(stamp_ns=t_ns, source=name, seq=seq, **fields)
        assert decode(cls, encode(msg)) == msg, f"{name}: {key} does not survive its own codec"
    made = {key for _t, key, _f in outputs}
    for pattern in MAIN_OUTPUTS.get(name, ()):
        assert any(matches(pattern, k) for k in made), f"{name} never produced {pattern} on a walk"
    again = list(drive_offline(make(), walk))
    assert again == outputs, f"{name} is not deterministic"
    assert isinstance(core.health(), dict)
