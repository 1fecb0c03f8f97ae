"""Render the systemd units of `deploy/systemd/` for this install (venv, config, data paths).

One unit per process, `Type=notify` (each process sends READY=1 after loading its models and pings
WATCHDOG=1 from its main loop, see `shared/sdnotify.py`), all grouped by `exo.target`.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from shared import scheduling
from shared.config import PROJECT_ROOT, Config

TEMPLATES = PROJECT_ROOT / "deploy" / "systemd"
SYSTEM_STATE_DIR = Path("/var/lib/exo-hlc")
# System units run as the dedicated user `exo` (deploy/systemd/exo-hlc.sysusers creates it); its
# recordings and pilot state live in the state directory systemd creates and owns for it.
SYSTEM_USER_LINES = (
    "User=exo\nGroup=exo\nSupplementaryGroups=dialout\n"
    "StateDirectory=exo-hlc\n"
    f"Environment=EXO__RECORD__DIR={SYSTEM_STATE_DIR}/recordings\n"
    f"Environment=EXO__PILOT__STATE_FILE={SYSTEM_STATE_DIR}/pilot.toml\n"
)


@dataclass(frozen=True)
class UnitSpec:
    name: str
    description: str
    exec_args: str
    after: tuple[str, ...]
    watchdog_s: int = 5


UNITS = (
    UnitSpec("router", "Zenoh router", "router", ()),
    UnitSpec("bridge", "CAN bridge to the joint PCBs", "bridge", ("router",)),
    UnitSpec("recorder", "MCAP recorder", "record", ("router",), watchdog_s=10),
    UnitSpec("period", "gait period service", "service period", ("router", "bridge")),
    UnitSpec("phase", "gait phase service", "service phase", ("router", "bridge")),
    UnitSpec("trajectory", "trajectory service", "service trajectory", ("router", "bridge", "period", "phase")),
)


def unit_file(name: str) -> str:
    return f"exo-{name}.service"


def _ordering(spec: UnitSpec) -> str:
    if not spec.after:
        return "After=network.target"
    deps = " ".join(unit_file(a) for a in spec.after)
    # Requires the router (nothing works without it); only ordered after the others, so that one
    # service's restart does not stop the rest.
    lines = [f"After=network.target {deps}", f"Requires={unit_file('router')}"]
    if "bridge" in spec.after:
        lines.append(f"Wants={unit_file('bridge')}")
    return "\n".join(lines)


def _scheduling_lines(name: str, rt_priority: int) -> str:
    """The same policy as under `exo up` (shared/scheduling.py); system units only (a user manager may
    not raise priority). The process turns real-time itself once ready: the unit only permits it
    (LimitRTPRIO, no capability needed)."""
    sched = scheduling.for_process(name)
    lines = f"Nice={sched.nice}\n" if sched.nice else ""
    if sched.realtime and rt_priority > 0:
        lines += (f"LimitRTPRIO={rt_priority}\n"
                  f"LimitRTTIME={scheduling.RTTIME_SOFT_US}:{scheduling.RTTIME_HARD_US}\n")
    return lines


def render_units(cfg: Config, config_path: Path, user: bool, exo_bin: Path | None = None) -> dict[str, str]:
    """{file name: text} for every unit and the target."""
    template = (TEMPLATES / "exo-service.template").read_text()
    exo_bin = exo_bin or Path(sys.executable).with_name("exo")
    if user:
        rw_paths = f"-{cfg.resolve(cfg.record.dir)} -{Path(cfg.pilot.state_file).expanduser().parent}"
    else:
        rw_paths = f"-{SYSTEM_STATE_DIR}"
    units = {}
    for spec in UNITS:
        user_lines = "" if user else SYSTEM_USER_LINES
        units[unit_file(spec.name)] = template.format(
            description=spec.description,
            name=spec.name,
            ordering=_ordering(spec),
            exo=exo_bin,
            exec_args=spec.exec_args,
            config=config_path,
            env_file=config_path.with_suffix(".env"),
            workdir=PROJECT_ROOT,
            user_lines=user_lines,
            watchdog_s=spec.watchdog_s,
            scheduling_lines="" if user else _scheduling_lines(spec.name, cfg.scheduling.realtime_priority),
            rw_paths=rw_paths,
        )
    wants = " ".join(unit_file(s.name) for s in UNITS)
    target = (TEMPLATES / "exo.target").read_text().format(units=wants)
    if user:
        target = target.replace("WantedBy=multi-user.target", "WantedBy=default.target")
    units["exo.target"] = target
    return units


def unit_dir(prefix: Path, user: bool) -> Path:
    if user:
        return Path.home() / ".config" / "systemd" / "user" if prefix == Path("/") else prefix
    return prefix / "etc" / "systemd" / "system"


def install(cfg: Config, config_path: Path, prefix: Path, user: bool, reload: bool = True) -> list[Path]:
    target_dir = unit_dir(prefix, user)
    target_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for name, text in render_units(cfg, config_path, user).items():
        path = target_dir / name
        path.write_text(text)
        written.append(path)
    if not user:
        sysusers = prefix / "usr" / "lib" / "sysusers.d" / "exo-hlc.conf"
        sysusers.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(TEMPLATES / "exo-hlc.sysusers", sysusers)
        written.append(sysusers)
    if reload and prefix == Path("/"):
        _daemon_reload(user)
    return written


def uninstall(prefix: Path, user: bool, reload: bool = True) -> list[Path]:
    target_dir = unit_dir(prefix, user)
    removed = []
    for name in [unit_file(s.name) for s in UNITS] + ["exo.target"]:
        path = target_dir / name
        if path.exists():
            path.unlink()
            removed.append(path)
    if reload and prefix == Path("/"):
        _daemon_reload(user)
    return removed


def _daemon_reload(user: bool) -> None:
    if shutil.which("systemctl"):
        subprocess.run(["systemctl", *(["--user"] if user else []), "daemon-reload"], check=False)
