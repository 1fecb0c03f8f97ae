"""One configuration for every process: embedded defaults, a site TOML file, env overrides.

Precedence (last wins): `shared/default_config.toml` → the site file (`--config`, else `$EXO_CONFIG`,
else `./exo.toml` or the user's `$XDG_CONFIG_HOME/exo-hlc/exo.toml`, the first that exists) →
environment variables `EXO__SECTION__KEY=value` → explicit overrides from CLI flags.
Invalid configuration raises `ConfigError` naming the offending key.
"""

from __future__ import annotations

import math
import os
import tomllib
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

import msgspec

from shared.errors import ExoError
from shared.keys import ALL_JOINTS, JOINTS, JointName, Leg
from shared.messages import Sex, WalkMode

PROJECT_ROOT = Path(__file__).resolve().parent.parent
ENV_CONFIG = "EXO_CONFIG"
ENV_PREFIX = "EXO__"


class ConfigError(ExoError, ValueError):
    pass


class _Section(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    pass


class ZenohConfig(_Section):
    router_listen: list[str]
    connect: list[str]
    multicast_scouting: bool = False
    embedded_router: bool = True
    # Where the one-loop-per-machine locks live (shared/loop_lock.py); empty: /run/exo-hlc, else the
    # temporary folder.
    lock_dir: str = ""


class PilotConfig(_Section):
    age_years: float
    sex: Sex
    height_m: float
    mass_kg: float
    speed_m_s: float
    mode: WalkMode = "stand"
    state_file: str = "~/.local/state/exo-hlc/pilot.toml"
    calibration_max_deg: Annotated[float, msgspec.Meta(gt=0.0, le=45.0)] = 20.0


class RatesConfig(_Section):
    control_hz: float
    health_hz: float
    period_publish_hz: float
    sim_joint_hz: float


class TrajectoryConfig(_Section):
    lookahead_s: float
    blend_s: float
    samples: int
    stale_after_ms: float = 50.0
    phase_deadband: Annotated[float, msgspec.Meta(ge=0.0, le=0.25)] = 0.08
    phase_correction_per_s: Annotated[float, msgspec.Meta(ge=0.0, le=0.5)] = 0.1
    unlocked_max_periods: Annotated[float, msgspec.Meta(gt=0.0)] = 4.0
    held_fault_s: Annotated[float, msgspec.Meta(gt=0.0)] = 1.0


class PhaseConfig(_Section):
    stale_after_ms: float
    min_motion_deg_s: float
    default_period_s: float = 1.1
    range_margin_deg: float = 15.0


class PeriodConfig(_Section):
    min_s: float
    max_s: float


class BridgeConfig(_Section):
    setpoint_timeout_ms: float
    setpoint_max_age_ms: float
    heartbeat_timeout_ms: float
    max_step_deg: float
    reconnect_backoff_s: list[float]
    state_publish_hz: float = 200.0
    estop_socket: str = ""


class CanConfig(_Section):
    interface: str
    channel: str
    bitrate: int
    # Passed to `can.Bus` as they are: the interface's own options (CAN FD's `fd`, `data_bitrate`,
    # udp_multicast's `port`, a vendor adapter's settings) need no code here.
    options: dict[str, Any] = {}


class JointSection(_Section):
    """`[joints.<joint>]`: a joint type's limits as people write them (both legs share them)."""

    position_min_deg: float
    position_max_deg: float
    velocity_max_deg_s: float
    acceleration_max_deg_s2: float


class JointLimits(msgspec.Struct, frozen=True):
    """A joint's limits in SI units (rad, rad/s, rad/s²): the one limits type of every part, from
    `Config.limits`."""

    position_min: float
    position_max: float
    velocity_max: float
    acceleration_max: float

    @classmethod
    def from_section(cls, s: JointSection) -> JointLimits:
        return cls(math.radians(s.position_min_deg), math.radians(s.position_max_deg),
                   math.radians(s.velocity_max_deg_s), math.radians(s.acceleration_max_deg_s2))

    def clamp(self, angle: float, margin: float = 0.0) -> float:
        """`angle`, kept `margin` inside the position limits."""
        return min(max(angle, self.position_min + margin), self.position_max - margin)


class ModelsConfig(_Section):
    dir: str
    phase: str
    period: str
    trajectory: str


class DataConfig(_Section):
    dir: str


class SimConfig(_Section):
    # The bus of `exo up --sim` (separate processes cannot share python-can's in-process `virtual`):
    # udp_multicast on an interface-local IPv6 group (ff11::/16), so traffic never leaves the host.
    udp_channel: str
    mode: Literal["replay", "track"]
    subject: str
    speed_m_s: float
    seed: int
    drive_tau_s: Annotated[float, msgspec.Meta(gt=0.0, le=1.0)] = 0.03
    encoder_noise_deg: Annotated[float, msgspec.Meta(ge=0.0)] = 0.02
    encoder_resolution_deg: Annotated[float, msgspec.Meta(ge=0.0)] = 0.022
    zero_offset_deg: dict[str, float] = {}


class RecordConfig(_Section):
    dir: str
    compression: Literal["zstd", "lz4", "none"]
    chunk_size_kb: int
    rotate_size_mb: float
    rotate_minutes: float
    queue_size: int
    queue_mb: float
    # Seconds of the recorded keys each publisher keeps for a (re)starting recorder; 0 = plain publishers.
    cache_s: Annotated[float, msgspec.Meta(ge=0.0, le=600.0)] = 10.0


class LiveConfig(_Section):
    enabled: bool = True
    host: str = "127.0.0.1"
    port: Annotated[int, msgspec.Meta(ge=1, le=65535)] = 8765
    allow_commands: bool = False
    backlog: Annotated[int, msgspec.Meta(ge=16, le=1_000_000)] = 1024


class SecurityConfig(_Section):
    enabled: bool = False
    dir: str = "~/.config/exo-hlc/certs"
    role: str = ""


class LogConfig(_Section):
    level: Literal["DEBUG", "INFO", "WARNING", "ERROR"]
    dir: str = "logs"  # exo up's run folders (exo/run_logs.py); relative paths resolve against the project root


class SchedulingConfig(_Section):
    realtime_priority: Annotated[int, msgspec.Meta(ge=0, le=99)]


class Config(_Section):
    zenoh: ZenohConfig
    pilot: PilotConfig
    rates: RatesConfig
    trajectory: TrajectoryConfig
    phase: PhaseConfig
    period: PeriodConfig
    bridge: BridgeConfig
    can: CanConfig
    joints: dict[JointName, JointSection]
    nodes: dict[str, int]  # `<leg>_<joint>` → its PCB's CAN node id
    models: ModelsConfig
    data: DataConfig
    sim: SimConfig
    record: RecordConfig
    live: LiveConfig
    security: SecurityConfig
    log: LogConfig
    scheduling: SchedulingConfig
    source_files: list[str] = []

    def limits(self, joint: JointName) -> JointLimits:
        return JointLimits.from_section(self.joints[joint])

    def node_id(self, leg: Leg, joint: JointName) -> int:
        """The CAN node id of the PCB of `leg`'s `joint` (`[nodes]`)."""
        return self.nodes[f"{leg}_{joint}"]

    def resolve(self, path: str) -> Path:
        """A configured path: `~` expanded, relative paths against the project root."""
        p = Path(path).expanduser()
        return p if p.is_absolute() else PROJECT_ROOT / p

    def model_path(self, name: Literal["phase", "period", "trajectory"]) -> Path:
        return self.resolve(self.models.dir) / getattr(self.models, name)

    @property
    def data_dir(self) -> Path:
        env = os.environ.get("EXO_DATA_DIR")
        return Path(env) if env else self.resolve(self.data.dir)


def default_config_text() -> str:
    return resources.files("shared").joinpath("default_config.toml").read_text()


# Tables whose keys are the user's (joint types; the CAN interface's own options), not this schema's.
OPEN_TABLES = ("joints.", "can.options.")


# Keys that moved (issue 21): a site file or flag that still names the old place is told the new one.
MOVED = {"can.udp_port": "can.options.port", "can.udp_channel": "sim.udp_channel"}


def _moved(where: str) -> str | None:
    if where in MOVED:
        return MOVED[where]
    parts = where.split(".")
    if len(parts) == 3 and parts[0] == "joints" and parts[2] in ("node_id_left", "node_id_right"):
        return f"nodes.{parts[2].removeprefix('node_id_')}_{parts[1]}"
    return None


def _merge(base: dict[str, Any], override: Mapping[str, Any], path: str = "") -> dict[str, Any]:
    out = dict(base)
    for key, value in override.items():
        where = f"{path}{key}"
        if (new := _moved(where)) is not None:
            raise ConfigError(f"config key {where!r} has moved: it is {new!r} now")
        if key not in base and not path.startswith(OPEN_TABLES):
            raise ConfigError(f"unknown config key {where!r}")
        if isinstance(value, Mapping) and isinstance(base.get(key), dict):
            out[key] = _merge(base[key], value, f"{where}.")
        else:
            out[key] = value
    return out


def _parse_value(text: str) -> Any:
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text  # a bare word: take it as a string


def _nested(dotted: str, value: Any) -> dict[str, Any]:
    parts = dotted.split(".")
    out: dict[str, Any] = {parts[-1]: value}
    for part in reversed(parts[:-1]):
        out = {part: out}
    return out


def env_overrides(environ: Mapping[str, str]) -> list[tuple[str, Any]]:
    found = []
    for name, text in sorted(environ.items()):
        if name.startswith(ENV_PREFIX):
            dotted = name[len(ENV_PREFIX):].lower().replace("__", ".")
            found.append((dotted, _parse_value(text)))
    return found


def user_config_path() -> Path:
    """The operator's own site file (`exo certs enable`, `exo systemd install --user` write it)."""
    base = os.environ.get("XDG_CONFIG_HOME") or os.path.expanduser("~/.config")
    return Path(base) / "exo-hlc" / "exo.toml"


def site_file(explicit: str | os.PathLike[str] | None = None) -> Path | None:
    """The site file every `exo` command reads (module docstring: the order); None: defaults only."""
    if explicit:
        return Path(explicit)
    if os.environ.get(ENV_CONFIG):
        return Path(os.environ[ENV_CONFIG])
    return next((p for p in (Path.cwd() / "exo.toml", user_config_path()) if p.exists()), None)


def read_site(site: Path) -> dict[str, Any]:
    """The site file's TOML; ConfigError (naming the file) when it is missing, unreadable or not TOML."""
    try:
        text = site.read_bytes().decode()
    except FileNotFoundError as exc:
        raise ConfigError(f"config file: no such file ({site})") from exc
    except IsADirectoryError as exc:
        raise ConfigError(f"config file: a folder, expected a file ({site})") from exc
    except OSError as exc:
        raise ConfigError(f"config file: cannot read: {(exc.strerror or str(exc)).lower()} ({site})") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"config file: not UTF-8 text, expected TOML ({site})") from exc
    if not text:
        raise ConfigError(f"config file: empty file ({site})")  # a 0-byte file is a failed copy, not "no settings"
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file: not valid TOML: {exc} ({site})") from exc


def load_config(
    path: str | os.PathLike[str] | None = None,
    overrides: Mapping[str, Any] | None = None,
    environ: Mapping[str, str] | None = None,
) -> Config:
    """Load and validate the configuration. `overrides` maps dotted keys to values (CLI flags)."""
    raw = tomllib.loads(default_config_text())
    sources = ["<embedded defaults>"]
    site = site_file(path)
    if site is not None:
        raw = _merge(raw, read_site(site))
        sources.append(str(site))
    pairs = env_overrides(os.environ if environ is None else environ) + list((overrides or {}).items())
    for dotted, value in pairs:
        raw = _merge(raw, _nested(dotted, value))
    raw["source_files"] = sources
    try:
        cfg = msgspec.convert(raw, Config, strict=False)
    except msgspec.ValidationError as exc:
        raise ConfigError(f"invalid config: {exc}") from exc
    _check(cfg)
    return cfg


def _check(cfg: Config) -> None:
    missing = [j for j in JOINTS if j not in cfg.joints]
    if missing:
        raise ConfigError(f"config key 'joints' lacks {missing}")
    for joint, lim in cfg.joints.items():
        if not lim.position_min_deg < lim.position_max_deg:
            raise ConfigError(f"config key 'joints.{joint}': position_min_deg must be < position_max_deg")
        for field in ("velocity_max_deg_s", "acceleration_max_deg_s2"):
            if getattr(lim, field) <= 0:
                raise ConfigError(f"config key 'joints.{joint}.{field}' must be > 0")
    names = {f"{leg}_{joint}" for leg, joint in ALL_JOINTS}
    if set(cfg.nodes) != names:
        raise ConfigError(f"config key 'nodes' must name exactly {sorted(names)}, got {sorted(cfg.nodes)}")
    node_ids: dict[int, str] = {}
    for name, nid in cfg.nodes.items():
        if not 0 < nid < 0x20:
            raise ConfigError(f"config key 'nodes.{name}' must be in 1..31")
        if nid in node_ids:
            raise ConfigError(f"config key 'nodes.{name}' duplicates nodes.{node_ids[nid]}")
        node_ids[nid] = name
    positive = {
        "rates.control_hz": cfg.rates.control_hz,
        "rates.health_hz": cfg.rates.health_hz,
        "rates.period_publish_hz": cfg.rates.period_publish_hz,
        "rates.sim_joint_hz": cfg.rates.sim_joint_hz,
        "bridge.setpoint_timeout_ms": cfg.bridge.setpoint_timeout_ms,
        "bridge.heartbeat_timeout_ms": cfg.bridge.heartbeat_timeout_ms,
        "bridge.max_step_deg": cfg.bridge.max_step_deg,
        "record.queue_size": cfg.record.queue_size,
        "record.queue_mb": cfg.record.queue_mb,
    }
    for key, value in positive.items():
        if not value > 0:
            raise ConfigError(f"config key {key!r} must be > 0 (got {value})")
    if not 0 < cfg.period.min_s < cfg.period.max_s:
        raise ConfigError("config keys 'period.min_s' < 'period.max_s' required, both > 0")
    if not cfg.zenoh.connect:
        raise ConfigError("config key 'zenoh.connect' must name at least one endpoint")


def dump_toml_value(value: Any) -> str:
    """TOML literal for a scalar or list (enough for the files this project writes)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list):
        return "[" + ", ".join(dump_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} as TOML")
