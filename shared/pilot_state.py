"""The pilot's state, persisted in `cfg.pilot.state_file` (TOML): the last announced profile and the
calibration of the joint encoders.

`exo pilot profile` writes `[profile]`; services read it at start as their default pilot, falling back
to the `[pilot]` section of the config. `exo calibrate` writes `[calibration]` (per-joint zero offsets,
docs/calibration.md), which the bridge reads at its start. Each writer keeps the other's table. A
corrupt or out-of-range file is reported, never trusted.
"""

from __future__ import annotations

import math
import os
import tomllib
from pathlib import Path
from typing import Any

import msgspec

from shared.config import Config, dump_toml_value
from shared.errors import ExoError
from shared.keys import ALL_JOINTS
from shared.messages import PilotProfile

PROFILE_FIELDS = ("age_years", "sex", "height_m", "mass_kg")
# One zero offset per joint, named as in `sim.zero_offset_deg`: encoder reading = models' angle + offset.
CALIBRATION_JOINTS = tuple(f"{leg}_{joint}" for leg, joint in ALL_JOINTS)
CALIBRATION_META = ("source", "calibrated_at")


class PilotStateError(ExoError, ValueError):
    pass


def validate_profile(fields: dict[str, Any]) -> dict[str, Any]:
    """The four profile fields, checked against the `PilotProfile` schema; PilotStateError otherwise."""
    values = {k: fields.get(k) for k in PROFILE_FIELDS}
    try:
        msgspec.convert({"stamp_ns": 0, "source": "pilot", "seq": 0, **values}, PilotProfile)
    except msgspec.ValidationError as exc:
        raise PilotStateError(str(exc)) from exc
    for key in ("age_years", "height_m", "mass_kg"):
        values[key] = float(values[key])
    return values


def state_path(cfg: Config) -> Path:
    return cfg.resolve(cfg.pilot.state_file)


def config_profile(cfg: Config) -> dict[str, Any]:
    return {k: getattr(cfg.pilot, k) for k in PROFILE_FIELDS}


def _load(cfg: Config) -> dict[str, Any] | None:
    """The state file's TOML, None when there is none; PilotStateError when it cannot be read."""
    path = state_path(cfg)
    if not path.exists():
        return None
    try:
        return tomllib.loads(path.read_text())
    except OSError as exc:
        raise PilotStateError(f"{path}: unreadable pilot state: {(exc.strerror or str(exc)).lower()}") from exc
    except UnicodeDecodeError as exc:
        raise PilotStateError(f"{path}: unreadable pilot state: not UTF-8 text") from exc
    except tomllib.TOMLDecodeError as exc:
        raise PilotStateError(f"{path}: unreadable pilot state: {exc}") from exc


def read_profile(cfg: Config) -> tuple[dict[str, Any], str]:
    """(profile, source): the state file's profile if present, else the config's. PilotStateError
    when the file exists but cannot be used."""
    data = _load(cfg)
    if data is None or ("profile" not in data and "calibration" in data):  # calibrated, no profile announced
        return config_profile(cfg), "config"
    path = state_path(cfg)
    try:
        return validate_profile(data.get("profile", {})), str(path)
    except PilotStateError as exc:
        raise PilotStateError(f"{path}: invalid pilot profile: {exc}") from exc


def validate_calibration(table: Any, max_deg: float) -> dict[str, Any]:
    """`{"zero_offset_deg": {joint: deg, ...}, "source": str, "calibrated_at": str}`: every joint, finite,
    within ±max_deg; PilotStateError otherwise."""
    if not isinstance(table, dict) or not isinstance(table.get("zero_offset_deg"), dict):
        raise PilotStateError("no zero_offset_deg table")
    offsets = table["zero_offset_deg"]
    unknown, missing = set(offsets) - set(CALIBRATION_JOINTS), [j for j in CALIBRATION_JOINTS if j not in offsets]
    if unknown or missing:
        raise PilotStateError(f"zero_offset_deg: unknown joints {sorted(unknown)}, missing {missing}")
    out: dict[str, float] = {}
    for joint in CALIBRATION_JOINTS:
        value = offsets[joint]
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise PilotStateError(f"zero_offset_deg.{joint} = {value!r}: not a finite number")
        if abs(value) > max_deg:
            raise PilotStateError(f"zero_offset_deg.{joint} = {value:+.2f} deg beyond ±{max_deg:g} deg "
                                  "(pilot.calibration_max_deg)")
        out[joint] = float(value)
    return {"zero_offset_deg": out, **{k: str(table.get(k, "")) for k in CALIBRATION_META}}


def read_calibration(cfg: Config) -> dict[str, Any] | None:
    """The stored calibration (see `validate_calibration`), None when there is none; PilotStateError
    when the file or its calibration cannot be used."""
    data = _load(cfg)
    if data is None or "calibration" not in data:
        return None
    try:
        return validate_calibration(data["calibration"], cfg.pilot.calibration_max_deg)
    except PilotStateError as exc:
        raise PilotStateError(f"{state_path(cfg)}: invalid calibration: {exc}") from exc


def _existing(cfg: Config) -> dict[str, Any]:
    """The tables already in the state file, to keep them; none of an unreadable file (it is replaced)."""
    try:
        return _load(cfg) or {}
    except PilotStateError:
        return {}


def _toml(value: Any) -> str:
    """A kept value as TOML; one that is no scalar (a corrupt table kept as found) as its text."""
    try:
        return dump_toml_value(value)
    except TypeError:
        return dump_toml_value(str(value))


def _write(cfg: Config, profile: dict[str, Any] | None, calibration: dict[str, Any] | None) -> Path:
    """The whole file, atomically (temp file + rename)."""
    path = state_path(cfg)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = "# written by `exo pilot profile` (the last announced pilot) and `exo calibrate`\n"
    if isinstance(profile, dict):
        text += "[profile]\n" + "".join(f"{k} = {_toml(profile[k])}\n" for k in PROFILE_FIELDS if k in profile)
    if isinstance(calibration, dict):  # a corrupt one stays corrupt (still reported), never healed
        text += "[calibration]\n# encoder reading = models' angle + zero offset, per joint (docs/calibration.md)\n"
        text += "".join(f"{k} = {_toml(calibration[k])}\n" for k in CALIBRATION_META if k in calibration)
        offsets = calibration.get("zero_offset_deg")
        if isinstance(offsets, dict):
            text += "[calibration.zero_offset_deg]\n" + "".join(f"{k} = {_toml(v)}\n" for k, v in offsets.items())
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
    return path


def write_profile(cfg: Config, profile: dict[str, Any]) -> Path:
    """Validate and write; the stored calibration stays."""
    return _write(cfg, validate_profile(profile), _existing(cfg).get("calibration"))


def write_calibration(cfg: Config, calibration: dict[str, Any]) -> Path:
    """Validate and write; the stored profile stays."""
    return _write(cfg, _existing(cfg).get("profile"), validate_calibration(calibration, cfg.pilot.calibration_max_deg))
