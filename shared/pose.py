"""Upright standing in the models' convention: where the encoders' zeros are calibrated to (the
bridge, bridge_can/calibration.py), where the simulated pilot stands (bridge_can/sim), and where a
`stand` brings the legs (services/trajectory/standing.py). Once `exo calibrate` ran, this pose in the
models' frame is this pilot's own upright stance; before, the cohort's mean one."""

from __future__ import annotations

import math

from shared.keys import JointName

# Degrees: the mean static pose of the people the models learnt from (13 people, 26 legs;
# `python -m shared.gaitdata.static_pose`, docs/calibration.md).
REFERENCE_POSE_DEG: dict[str, float] = {"hip_flexion": 5.41, "hip_abduction": 3.05, "knee_flexion": 0.39}
# How far one person's upright stance lies from it (SD over those legs): a calibration makes this
# pilot's stance the cohort's mean one, so the models' view of the pilot is no truer than this.
REFERENCE_SD_DEG: dict[str, float] = {"hip_flexion": 6.79, "hip_abduction": 3.63, "knee_flexion": 4.09}


def standing_rad(joint: JointName) -> float:
    return math.radians(REFERENCE_POSE_DEG[joint])
