"""`exo systemd check`: what is wrong with an installed deployment, said before anything starts.

Each check returns Findings (OK, WARN or FAIL, one line each); the command exits 1 on any FAIL. The
checks read the installed files and the running system only: nothing is started, nothing is sent.
"""

from __future__ import annotations

import grp
import json
import os
import re
import shutil
import socket
import stat
import subprocess
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from exo.systemd import SERVICE_USER, Layout, unit_file, unit_names
from shared import processes
from shared.config import Config, ConfigError, load_config

Level = Literal["OK", "WARN", "FAIL"]
RT_RUNTIME = Path("/proc/sys/kernel/sched_rt_runtime_us")


@dataclass(frozen=True)
class Finding:
    level: Level
    check: str
    message: str

    def line(self) -> str:
        return f"{self.level:<4}  {self.check:<9} {self.message}"


def check_config(path: Path) -> tuple[list[Finding], Config | None]:
    if not path.exists():
        return [Finding("FAIL", "config", f"{path} missing: run `exo systemd install`")], None
    try:
        cfg = load_config(path, environ={})
    except ConfigError as exc:
        return [Finding("FAIL", "config", str(exc))], None
    return [Finding("OK", "config", f"{path} loads")], cfg


def _ip_link(channel: str) -> dict | None:
    """`ip -details -json link show dev CHANNEL` (netlink: the current network namespace), or None."""
    ip = shutil.which("ip")
    if ip is None:
        raise FileNotFoundError("`ip` (iproute2) not installed")
    proc = subprocess.run([ip, "-details", "-json", "link", "show", "dev", channel], capture_output=True, text=True)
    if proc.returncode != 0 or not proc.stdout.strip():
        return None
    links = json.loads(proc.stdout)
    return links[0] if links else None


def can_link_findings(channel: str, link: dict | None, bitrate: int) -> list[Finding]:
    """Findings for a SocketCAN link as iproute2 describes it (`_ip_link`)."""
    if link is None:
        return [Finding("FAIL", "can", f"no network interface {channel!r} (can.channel): is the CAN adapter "
                                       "plugged in and its driver loaded?")]
    if link.get("link_type") != "can":
        return [Finding("FAIL", "can", f"{channel} is not a CAN interface (link type {link.get('link_type')})")]
    if "UP" not in link.get("flags", []):
        return [Finding("FAIL", "can", f"{channel} is down: `ip link set {channel} up type can bitrate {bitrate}` "
                                       "or a systemd-networkd .network file (docs/deploy.md)")]
    timing = link.get("linkinfo", {}).get("info_data", {}).get("bittiming", {})
    if timing.get("bitrate") not in (None, bitrate):
        return [Finding("FAIL", "can", f"{channel} runs at {timing['bitrate']} bit/s, can.bitrate is {bitrate}")]
    state = link.get("linkinfo", {}).get("info_data", {}).get("state", "")
    if state in ("BUS-OFF", "STOPPED"):
        return [Finding("FAIL", "can", f"{channel} is up but its controller is {state}")]
    return [Finding("OK", "can", f"{channel} is up" + (f", {timing['bitrate']} bit/s" if timing else ""))]


def check_can(cfg: Config) -> list[Finding]:
    iface, channel = cfg.can.interface, cfg.can.channel
    if iface == "virtual":
        return [Finding("WARN", "can", 'can.interface = "virtual": the bridge talks to nobody '
                                       '(set "socketcan" and channel "can0" for the exoskeleton)')]
    if iface != "socketcan":
        return [Finding("WARN", "can", f"can.interface = {iface!r}: not checked (only socketcan is)")]
    try:
        link = _ip_link(channel)
    except (FileNotFoundError, json.JSONDecodeError) as exc:
        return [Finding("FAIL", "can", f"cannot inspect {channel}: {exc}")]
    return can_link_findings(channel, link, cfg.can.bitrate)


def check_models(cfg: Config) -> list[Finding]:
    """Each model service's model, loaded the way the service loads it."""
    out = []
    for service in processes.trained_services():
        name = service.name
        path = cfg.model_path(name)  # type: ignore[arg-type]
        try:
            service.core_class()(cfg)
        except Exception as exc:  # any load failure is the finding
            out.append(Finding("FAIL", "models", f"{name}: {path}: {type(exc).__name__}: {exc}"))
        else:
            out.append(Finding("OK", "models", f"{name}: {path} loads"))
    return out


def _group_gid(name: str) -> int | None:
    try:
        return grp.getgrnam(name).gr_gid
    except KeyError:
        return None


def _user_exists(name: str) -> bool:
    import pwd

    try:
        pwd.getpwnam(name)
    except KeyError:
        return False
    return True


def check_state(cfg: Config) -> list[Finding]:
    """The pilot state's and the recordings' directories: present, and writable by the service user
    and by the operators of its group (group-writable, setgid)."""
    from shared.pilot_state import PilotStateError, read_profile, state_path

    out = []
    dirs = dict.fromkeys([state_path(cfg).parent, cfg.resolve(cfg.record.dir)])
    gid = _group_gid(SERVICE_USER)
    for d in dirs:
        if not d.is_dir():
            out.append(Finding("FAIL", "state", f"{d} missing (systemd-tmpfiles --create creates it)"))
            continue
        st = d.stat()
        if not st.st_mode & stat.S_IWGRP or not st.st_mode & stat.S_ISGID:
            out.append(Finding("FAIL", "state", f"{d} is mode {stat.S_IMODE(st.st_mode):o}, not group-writable "
                                                "and setgid (2775): operators of group exo cannot save the pilot"))
        elif gid is not None and st.st_gid != gid:
            out.append(Finding("FAIL", "state", f"{d} is not group {SERVICE_USER}"))
        else:
            out.append(Finding("OK", "state", f"{d} writable by group {SERVICE_USER}"))
    try:
        _, source = read_profile(cfg)
        out.append(Finding("OK", "state", f"pilot profile from {source}"))
    except PilotStateError as exc:
        out.append(Finding("FAIL", "state", str(exc)))
    return [*out, _check_calibration(cfg)]


def _check_calibration(cfg: Config) -> Finding:
    """A corrupt calibration fails (the bridge would run uncalibrated); none stored is a warning."""
    from shared.pilot_state import PilotStateError, read_calibration

    try:
        cal = read_calibration(cfg)
    except PilotStateError as exc:
        return Finding("FAIL", "state", f"{exc}: the bridge would not apply it (`exo calibrate`)")
    if cal is None:
        return Finding("WARN", "state", "no calibration stored: encoders taken as the models' angles (`exo calibrate`)")
    return Finding("OK", "state", f"calibration from {cal['source']} at {cal['calibrated_at']}")


def _granted_rtprio(unit_text: str) -> int:
    match = re.search(r"^LimitRTPRIO=(\d+)$", unit_text, re.MULTILINE)
    return int(match.group(1)) if match else 0


# A process with the unit's limits, as the service user where this runs as root: may it turn SCHED_FIFO?
RT_PROBE = """
import os, resource, sys
prio, uid, gid = (int(a) for a in sys.argv[1:4])
try:
    resource.setrlimit(resource.RLIMIT_RTPRIO, (prio, prio))
except (ValueError, OSError) as exc:
    sys.exit(f"this system cannot grant LimitRTPRIO={prio} ({exc}; raising it needs CAP_SYS_RESOURCE, "
             "which a container may lack)")
if uid >= 0:
    os.setgid(gid)
    os.setuid(uid)
try:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
except OSError as exc:
    sys.exit(f"SCHED_FIFO {prio} refused with RLIMIT_RTPRIO {prio}: {exc}")
"""


def _probe_realtime(prio: int) -> str | None:
    """None where a unit's process could turn real-time, else why not."""
    import pwd

    uid = gid = -1
    if os.geteuid() == 0:
        try:
            entry = pwd.getpwnam(SERVICE_USER)
            uid, gid = entry.pw_uid, entry.pw_gid
        except KeyError:
            pass  # no service user (a --prefix tree): probed as this user
    proc = subprocess.run([sys.executable, "-c", RT_PROBE, str(prio), str(uid), str(gid)], capture_output=True,
                          text=True, timeout=30)
    return None if proc.returncode == 0 else (proc.stderr.strip().splitlines() or ["probe failed"])[-1]


def check_realtime(cfg: Config, layout: Layout, rt_runtime: Path = RT_RUNTIME) -> list[Finding]:
    prio = cfg.scheduling.realtime_priority
    if prio <= 0:
        return [Finding("OK", "realtime", "scheduling.realtime_priority = 0: normal scheduling, nice levels")]
    out = []
    for spec in processes.units():
        path = layout.units / unit_file(spec.name)
        if not spec.scheduling.realtime or not path.exists():
            continue
        granted = _granted_rtprio(path.read_text())
        if granted < prio:
            out.append(Finding("FAIL", "realtime", f"{path.name} grants LimitRTPRIO={granted} < "
                                                   f"scheduling.realtime_priority {prio}: re-run install"))
    try:
        runtime = int(rt_runtime.read_text().split()[0])
    except (OSError, ValueError, IndexError):
        runtime = None
    if runtime == 0:
        out.append(Finding("FAIL", "realtime", f"{rt_runtime} is 0: the kernel gives real-time threads no time"))
    elif (refused := _probe_realtime(prio)) is not None:
        out.append(Finding("FAIL", "realtime", f"{refused}: the control path would run in normal scheduling"))
    if not out:
        out.append(Finding("OK", "realtime", f"SCHED_FIFO {prio} with LimitRTPRIO={prio}, as the units grant it"))
    return out


def _tcp_endpoints(endpoints: list[str]) -> Iterator[tuple[str, str, int]]:
    for ep in endpoints:
        match = re.fullmatch(r"tcp/\[?([^\]]+?)\]?:(\d+)", ep)
        if match:
            yield ep, match.group(1), int(match.group(2))


def check_router(cfg: Config) -> list[Finding]:
    """The router's listen endpoints must be free: something else there would take the bus."""
    out = []
    for ep, host, port in _tcp_endpoints(cfg.zenoh.router_listen):
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        with socket.socket(family, socket.SOCK_STREAM) as sock:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as a server binds: only a listener conflicts
            try:
                sock.bind((host, port))
            except OSError as exc:
                out.append(Finding("FAIL", "router", f"{ep} not free ({exc.strerror}): is exo.target or "
                                                     "`exo up` already running?"))
                continue
        out.append(Finding("OK", "router", f"{ep} free"))
    return out


def check_security(cfg: Config) -> list[Finding]:
    """With security on, every unit's role has a usable certificate in security.dir (readable by the
    service user through file ownership: `chown -R exo: DIR`, keys 0600)."""
    from shared.security import SecurityError, check_credentials, role_of, security_dir

    if not cfg.security.enabled:
        return [Finding("OK", "security", "off: the bus is loopback only (docs/security.md)")]
    out, directory = [], security_dir(cfg.security.dir)
    for spec in processes.units():
        try:
            expires = check_credentials(directory, role_of(spec.name))
        except SecurityError as exc:
            out.append(Finding("FAIL", "security", str(exc)))
        else:
            out.append(Finding("OK", "security", f"{spec.name}: certificate valid until {expires:%Y-%m-%d}"))
    return out


def _unit_paths(text: str) -> Iterator[tuple[str, Path]]:
    for key in ("ExecStart", "WorkingDirectory", "Environment=EXO_CONFIG"):
        match = re.search(rf"^{key}=(\S+)", text, re.MULTILINE)
        if match:
            yield key, Path(match.group(1))


def check_units(layout: Layout) -> list[Finding]:
    """Every unit present, every path it names there; the service user known to the system."""
    out = []
    for name in unit_names():
        path = layout.units / name
        if not path.exists():
            out.append(Finding("FAIL", "units", f"{path} missing: run `exo systemd install`"))
            continue
        for key, target in _unit_paths(path.read_text()):
            if not target.exists():
                out.append(Finding("FAIL", "units", f"{name}: {key} {target} does not exist"))
    if layout.is_root_fs and not _user_exists(SERVICE_USER):
        out.append(Finding("FAIL", "units", f"no user {SERVICE_USER}: `systemd-sysusers {layout.sysusers}`"))
    if not out:
        out.append(Finding("OK", "units", f"{len(unit_names())} units in {layout.units}, every path present"))
    return out


def run_checks(layout: Layout, config_path: Path | None = None) -> list[Finding]:
    findings, cfg = check_config(config_path or layout.config)
    findings += check_units(layout)
    if cfg is None:
        return findings
    checks: list[Callable[[], list[Finding]]] = [
        lambda: check_can(cfg), lambda: check_models(cfg), lambda: check_state(cfg),
        lambda: check_realtime(cfg, layout), lambda: check_router(cfg), lambda: check_security(cfg),
    ]
    for check in checks:
        findings += check()
    return findings


def exit_code(findings: list[Finding]) -> int:
    return 1 if any(f.level == "FAIL" for f in findings) else 0
