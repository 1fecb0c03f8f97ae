import math

import jsonschema
import msgspec
import pytest

from shared import keys
from shared.messages import (
    GaitPhase,
    JointState,
    PayloadError,
    Trajectory,
    decode,
    encode,
    json_schema,
    key_patterns,
    message_type,
)


def header(**kw):
    return {"stamp_ns": 1, "source": "test", "seq": 0, **kw}


def test_round_trip_and_schema_for_every_type():
    samples = {
        JointState: JointState(**header(), leg="left", joint="knee_flexion", position_rad=0.3, velocity_rad_s=-1.0),
        GaitPhase: GaitPhase(**header(), leg="right", phase=0.99, uncertainty=0.01, valid=True),
    }
    for cls, msg in samples.items():
        payload = encode(msg)
        assert decode(cls, payload) == msg
        jsonschema.validate(msgspec.json.decode(payload), json_schema(cls))
    for _pattern, cls in key_patterns():
        schema = json_schema(cls)
        assert schema["type"] == "object" and "stamp_ns" in schema["required"]
        jsonschema.Draft202012Validator.check_schema(schema)


def test_nan_never_crosses_the_wire():
    msg = JointState(**header(), leg="left", joint="knee_flexion", position_rad=math.nan, velocity_rad_s=0.0)
    with pytest.raises(PayloadError, match="position_rad"):
        decode(JointState, encode(msg))


@pytest.mark.parametrize(
    "payload, where",
    [
        (b"not json", "malformed"),
        (b'{"stamp_ns":1,"source":"t","seq":0,"leg":"left","phase":1.0,"uncertainty":0,"valid":true}', "phase"),
        (b'{"stamp_ns":1,"source":"t","seq":0,"leg":"middle","phase":0.1,"uncertainty":0,"valid":true}', "leg"),
        (b'{"stamp_ns":1,"source":"t","seq":0,"leg":"left","phase":0.1,"uncertainty":0}', "valid"),
        (b'{"stamp_ns":1,"source":"t","seq":0,"leg":"left","phase":0.1,"uncertainty":0,"valid":true,"x":1}', "x"),
    ],
)
def test_schema_violations_are_rejected_with_the_field(payload, where):
    with pytest.raises(PayloadError, match=where):
        decode(GaitPhase, payload)


def test_every_contract_key_has_a_type():
    for leg, joint in keys.ALL_JOINTS:
        assert message_type(keys.joint_state(leg, joint)) is JointState
        assert message_type(keys.trajectory(leg, joint)) is Trajectory
        assert keys.parse_joint_key(keys.joint_setpoint(leg, joint)) == (leg, joint)
    for leg in keys.LEGS:
        assert message_type(keys.gait_phase(leg)) is GaitPhase
        assert keys.parse_leg_key(keys.gait_phase(leg)) == leg
    for key in (keys.GAIT_PERIOD, keys.PILOT_PROFILE, keys.PILOT_COMMAND, keys.CAN_RX, keys.CAN_TX, keys.FAULT,
                keys.health("phase")):
        assert message_type(key) is not None
    assert message_type("exo/unknown") is None
    assert keys.joint_state("left", "hip_flexion") == "exo/joint/left/hip_flexion/state"
    assert keys.gait_phase("right") == "exo/gait/right/phase"
