"""`exo systemd check`: a test per failure it reports, and a fresh install that passes."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import free_port, overrides_for_port

from exo import systemd
from exo import systemd_check as check
from shared.config import PROJECT_ROOT, load_config


def quiet(*_: object) -> None:
    pass


def levels(findings: list[check.Finding], name: str) -> list[str]:
    return [f.level for f in findings if f.check == name]


def fails(findings: list[check.Finding]) -> str:
    return "\n".join(f.line() for f in findings if f.level == "FAIL")


@pytest.fixture
def layout(tmp_path) -> systemd.Layout:
    """An install's config, units and state directories, without the venv (cheap)."""
    lay = systemd.Layout(tmp_path / "root")
    cfg = load_config(overrides=overrides_for_port(free_port()), environ={})
    manifest = systemd.Manifest(prefix=str(lay.prefix))
    manifest.write(lay.config, systemd.site_config_text(cfg, lay))
    for name, text in systemd.render_units(cfg, systemd.system_paths(lay)).items():
        manifest.write(lay.units / name, text)
    systemd.make_state_dirs(lay, manifest)
    shutil.copytree(PROJECT_ROOT / "models", lay.models)
    return lay


def site_cfg(layout: systemd.Layout, **overrides: object):
    return load_config(layout.config, overrides=overrides, environ={})


def test_a_fresh_install_is_ready(tmp_path):
    """The installed `exo systemd check` on an untouched install: only the virtual bus is flagged."""
    cfg = load_config(overrides={**overrides_for_port(free_port()), "scheduling.realtime_priority": 0}, environ={})
    lay = systemd.install(cfg, tmp_path / "root", reuse_env=True, reload=False, log=quiet)
    env = {k: v for k, v in os.environ.items() if not k.startswith("EXO")}
    proc = subprocess.run([str(lay.wrapper), "systemd", "check", "--prefix", str(lay.prefix)], capture_output=True,
                          text=True, env=env, cwd="/", timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "ready to start" in proc.stdout and "FAIL" not in proc.stdout
    assert 'WARN  can       can.interface = "virtual"' in proc.stdout
    for name in ("config", "units", "models", "state", "realtime", "router"):
        assert f"OK    {name}" in proc.stdout, (name, proc.stdout)


def test_config_missing(layout):
    layout.config.unlink()
    findings = check.run_checks(layout)
    assert levels(findings, "config") == ["FAIL"] and "missing" in fails(findings)
    assert check.exit_code(findings) == 1


def test_config_invalid(layout):
    layout.config.write_text(layout.config.read_text() + "\n[canbus]\nbitrate = 1\n")
    findings = check.run_checks(layout)
    assert levels(findings, "config") == ["FAIL"] and "unknown config key 'canbus'" in fails(findings)
    assert not levels(findings, "models")  # no later check runs on a config that does not load
    layout.config.write_text("[can\n")
    assert "not valid TOML" in fails(check.run_checks(layout))


def test_units_missing_and_paths_absent(layout):
    (layout.units / "exo-phase.service").unlink()
    findings = check.check_units(layout)
    text = fails(findings)
    assert "exo-phase.service missing" in text
    assert f"ExecStart {layout.exo} does not exist" in text  # no venv in this tree
    layout.exo.parent.mkdir(parents=True)
    layout.exo.write_text("")
    assert "ExecStart" not in fails(check.check_units(layout))


def test_can_virtual_is_flagged(layout):
    assert levels(check.check_can(site_cfg(layout)), "can") == ["WARN"]


@pytest.mark.skipif(shutil.which("ip") is None, reason="iproute2 not installed")
def test_can_interface_missing(layout):
    cfg = site_cfg(layout, **{"can.interface": "socketcan", "can.channel": "exonocan9"})
    assert "no network interface 'exonocan9'" in fails(check.check_can(cfg))


@pytest.mark.skipif(shutil.which("ip") is None, reason="iproute2 not installed")
def test_can_interface_not_can(layout):
    cfg = site_cfg(layout, **{"can.interface": "socketcan", "can.channel": "lo"})
    assert "lo is not a CAN interface (link type loopback)" in fails(check.check_can(cfg))


def _can0(flags: list[str], bitrate: int = 1000000, state: str = "ERROR-ACTIVE") -> dict:
    """can0 as `ip -details -json link show dev can0` describes a SocketCAN adapter (iproute2 6.1)."""
    return {"ifindex": 3, "ifname": "can0", "flags": flags, "mtu": 16, "qdisc": "pfifo_fast", "operstate": "UP",
            "link_type": "can", "linkinfo": {"info_kind": "can", "info_data": {
                "ctrlmode": [], "state": state, "berr_counter": {"tx": 0, "rx": 0}, "restart_ms": 100,
                "bittiming": {"bitrate": bitrate, "sample_point": "0.875", "tq": 12, "prop_seg": 34,
                              "phase_seg1": 35, "phase_seg2": 10, "sjw": 1, "brp": 1}}}}


def test_can_link_down_bitrate_and_bus_off():
    assert check.can_link_findings("can0", _can0(["NOARP", "UP", "LOWER_UP", "ECHO"]), 1000000)[0].level == "OK"
    down = check.can_link_findings("can0", _can0(["NOARP", "ECHO"]), 1000000)[0]
    assert down.level == "FAIL" and "can0 is down" in down.message and "bitrate 1000000" in down.message
    slow = check.can_link_findings("can0", _can0(["NOARP", "UP", "LOWER_UP"], bitrate=500000), 1000000)[0]
    assert slow.level == "FAIL" and "500000 bit/s" in slow.message
    off = check.can_link_findings("can0", _can0(["NOARP", "UP"], state="BUS-OFF"), 1000000)[0]
    assert off.level == "FAIL" and "BUS-OFF" in off.message


def test_models_absent_or_corrupt(layout):
    assert levels(check.check_models(site_cfg(layout)), "models") == ["OK"] * 3
    (layout.models / "phase.pt").write_bytes(b"not a model")
    findings = check.check_models(site_cfg(layout))
    assert levels(findings, "models") == ["FAIL", "OK", "OK"] and "phase.pt" in fails(findings)
    shutil.rmtree(layout.models)
    assert levels(check.check_models(site_cfg(layout)), "models") == ["FAIL"] * 3


def test_state_dir_missing(layout):
    shutil.rmtree(layout.recordings)
    assert f"{layout.recordings} missing" in fails(check.check_state(site_cfg(layout)))


def test_state_dir_not_group_writable(layout):
    layout.state.chmod(0o755)
    assert "not group-writable" in fails(check.check_state(site_cfg(layout)))


def test_pilot_state_corrupt(layout):
    layout.pilot_state.write_text("[profile]\nage_years = 900\n")
    assert "invalid pilot profile" in fails(check.check_state(site_cfg(layout)))


def test_pilot_state_corrupt_calibration(layout):
    layout.pilot_state.write_text("[calibration.zero_offset_deg]\nleft_knee_flexion = 90.0\n")
    assert "invalid calibration" in fails(check.check_state(site_cfg(layout)))


def test_realtime_grant_below_the_config(layout):
    cfg = site_cfg(layout, **{"scheduling.realtime_priority": 30})
    findings = check.check_realtime(cfg, layout)
    assert "grants LimitRTPRIO=20 < scheduling.realtime_priority 30" in fails(findings)
    assert levels(check.check_realtime(site_cfg(layout, **{"scheduling.realtime_priority": 0}), layout),
                  "realtime") == ["OK"]


def test_realtime_throttled_to_nothing(layout, tmp_path):
    runtime = tmp_path / "sched_rt_runtime_us"
    runtime.write_text("0\n")  # what /proc/sys/kernel/sched_rt_runtime_us reads when RT is off
    assert "is 0" in fails(check.check_realtime(site_cfg(layout), layout, rt_runtime=runtime))


@pytest.mark.skipif(not (shutil.which("prlimit") and shutil.which("setpriv")), reason="util-linux tools missing")
def test_realtime_limit_cannot_be_granted(layout):
    """Where no RLIMIT_RTPRIO can be raised (no CAP_SYS_RESOURCE: a container), the check says so."""
    code = ("from pathlib import Path; from exo import systemd, systemd_check as c; from shared.config import "
            f"load_config; lay = systemd.Layout(Path({str(layout.prefix)!r})); "
            "[print(f.line()) for f in c.check_realtime(load_config(lay.config, environ={}), lay)]")
    drop = ["setpriv", "--bounding-set=-sys_resource"] if os.geteuid() == 0 else []
    proc = subprocess.run(["prlimit", "--rtprio=0:0", *drop, sys.executable, "-c", code], capture_output=True,
                          text=True, cwd=PROJECT_ROOT, timeout=60)
    assert "FAIL  realtime  this system cannot grant LimitRTPRIO=20" in proc.stdout, proc.stdout + proc.stderr


def test_router_endpoint_in_use(layout):
    cfg = site_cfg(layout)
    assert levels(check.check_router(cfg), "router") == ["OK"]
    host, port = cfg.zenoh.router_listen[0].removeprefix("tcp/").rsplit(":", 1)
    with socket.socket() as listener:
        listener.bind((host, int(port)))
        listener.listen()
        assert "not free" in fails(check.check_router(cfg))


def test_cli_exit_code_and_output(layout):
    from conftest import run_exo

    layout.config.unlink()
    proc = run_exo("systemd", "check", "--prefix", str(layout.prefix))
    assert proc.returncode == 1 and "FAIL  config" in proc.stdout and "not ready" in proc.stdout
    assert Path(layout.prefix).exists()


def test_no_service_user_on_the_system():
    import pwd

    try:
        pwd.getpwnam("exo")
        pytest.skip("this machine has a user exo")
    except KeyError:
        pass
    assert "no user exo: `systemd-sysusers /usr/lib/sysusers.d/exo-hlc.conf`" in fails(
        check.check_units(systemd.Layout(Path("/"))))  # only reads


def test_can_without_iproute2(layout, tmp_path, monkeypatch):
    cfg = site_cfg(layout, **{"can.interface": "socketcan", "can.channel": "can0"})
    monkeypatch.setenv("PATH", str(tmp_path))
    assert "cannot inspect can0: `ip` (iproute2) not installed" in fails(check.check_can(cfg))
