"""Mutual TLS and access control on the bus (issue 18, docs/security.md): identities from
`exo certs`, start-up refusals naming the file and role, and a real router that lets no one in
without a certificate and drops what a role may not put."""

from __future__ import annotations

import datetime
import json
import os
import signal
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh
from conftest import PROJECT_ROOT, exo_cmd, free_port, run_exo, set_args, wait_for
from helpers.can_rig import free_udp_port
from helpers.continuity import load_explains
from helpers.foxglove_client import connect_when_listening
from helpers.stderr_log import StderrLog

from shared import keys
from shared.config import load_config
from shared.node import Node
from shared.security import ROLES, SecurityError, access_control, check_credentials, may_put

INTRUDER = str(Path(__file__).parent / "helpers" / "intruder.py")


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    directory = tmp_path_factory.mktemp("certs") / "pki"
    done = run_exo("certs", "init", str(directory), timeout=60)
    assert done.returncode == 0, done.stderr
    return directory


def _secure(overrides: dict, certs: Path) -> dict:
    return {**overrides, "security.enabled": True, "security.dir": str(certs)}


def test_certs_init_writes_a_ca_and_one_private_key_per_role(certs):
    secrets = [certs / "ca.key", certs / "users.txt", *(certs / f"{r}.password" for r in ROLES if r != "router")]
    for path in [*secrets, *(certs / f"{r}.key" for r in ROLES)]:
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path
    for role in ROLES:
        assert check_credentials(certs, role) > datetime.datetime.now(datetime.UTC) + datetime.timedelta(days=360)
    shown = run_exo("certs", "show", str(certs), timeout=60)
    assert shown.returncode == 0 and shown.stdout.count(" ok") == len(ROLES), shown.stdout
    again = run_exo("certs", "init", str(certs), timeout=60)
    assert again.returncode == 2 and "--force" in again.stderr  # never replaces a CA silently


def test_unusable_credentials_fail_at_start_naming_the_file_and_role(certs, tmp_path, overrides):
    bad = tmp_path / "bad"
    bad.mkdir()
    for f in certs.iterdir():
        (bad / f.name).write_bytes(f.read_bytes())
        os.chmod(bad / f.name, 0o600)
    (bad / "bridge.pem").write_bytes((certs / "recorder.pem").read_bytes())  # a copy of the wrong role's
    os.chmod(bad / "phase.key", 0o644)
    (bad / "period.pem").unlink()
    with pytest.raises(SecurityError, match=r"role 'bridge' names role 'recorder'.*bridge\.pem"):
        check_credentials(bad, "bridge")
    with pytest.raises(SecurityError, match=r"role 'phase' is readable by others.*phase\.key"):
        check_credentials(bad, "phase")
    with pytest.raises(SecurityError, match=r"role 'period': no such file.*period\.pem"):
        check_credentials(bad, "period")
    later = datetime.datetime.now(datetime.UTC) + datetime.timedelta(days=400)
    with pytest.raises(SecurityError, match=r"role 'sim' expired .*sim\.pem"):
        check_credentials(certs, "sim", now=later)
    # `exo up --secure` checks every identity before it starts anything: one line, exit 2.
    done = run_exo(*set_args({**overrides, "security.dir": str(bad)}), "up", "--sim", "--secure", "--no-record",
                   "--duration", "1", timeout=60)
    assert done.returncode == 2, done.stderr[-2000:]
    assert "role 'bridge' names role 'recorder'" in done.stderr and str(bad / "bridge.pem") in done.stderr
    assert "process started" not in done.stderr


def test_rules_table_default_deny():
    acl = access_control()
    assert acl["default_permission"] == "deny" and acl["enabled"]
    assert may_put("bridge", "exo/joint/left/knee_flexion/state")
    assert may_put("trajectory", "exo/joint/left/knee_flexion/setpoint")
    assert may_put("pilot", keys.PILOT_COMMAND) and may_put("phase", "exo/gait/left/phase")
    for role in ROLES:
        client = role != "router"  # the router's own session is inside it: no rule, no need
        assert may_put(role, f"exo/health/{role}") == client and may_put(role, keys.FAULT) == client
    for role in ("recorder", "live", "bridge", "phase", "period", "supervisor"):
        assert not may_put(role, keys.PILOT_COMMAND), role
        assert not may_put(role, "exo/joint/left/knee_flexion/setpoint"), role
    assert may_put("live", keys.PILOT_COMMAND, live_commands=True)
    assert not may_put("recorder", "exo/health/bridge")
    assert not may_put("trajectory", "exo/joint/left/hip_flexion/state")


def _router(overrides: dict) -> tuple[subprocess.Popen, StderrLog]:
    proc = subprocess.Popen(exo_cmd(*set_args(overrides), "router"), stderr=subprocess.PIPE, text=True)
    log = StderrLog(proc)
    assert wait_for(lambda: "router listening" in log.text, 30), log.text
    return proc, log


def _plain_tls_client(endpoint: str, ca: Path) -> zenoh.Config:
    """A TLS client that trusts the CA but shows no certificate of its own."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("connect/timeout_ms", "1500")
    conf.insert_json5("transport/link/tls", json.dumps({"root_ca_certificate": str(ca)}))
    return conf


def test_router_lets_no_one_in_without_credentials_and_drops_wrong_role_puts(certs, overrides, port):
    tls = f"tls/127.0.0.1:{free_port()}"  # as a remote station reaches it (loopback stands in for the network)
    secure = _secure({**overrides, "rates.health_hz": 10.0,
                      "zenoh.router_listen": [f"tcp/127.0.0.1:{port}", tls]}, certs)
    proc, log = _router(secure)
    cfg = load_config(overrides=secure, environ={})
    try:
        plain = load_config(overrides=overrides, environ={})  # security off: TCP without a password
        with pytest.raises(ConnectionError):
            Node("nobody", plain, connect_timeout_ms=1500)
        with pytest.raises(zenoh.ZError):
            zenoh.open(_plain_tls_client(tls, certs / "ca.pem"))
        got: list[str] = []
        lock = threading.Lock()
        health: dict = {}
        with Node("bridge", cfg) as bridge:
            def on(sample: zenoh.Sample) -> None:
                with lock:
                    got.append(str(sample.key_expr))
            bridge.subscribe_raw(keys.ALL_PILOT, on)
            bridge.subscribe_raw(keys.ALL_JOINT_SETPOINTS, on)
            bridge.subscribe(keys.health("router"), lambda m, _k: health.update(m.counters))
            time.sleep(0.3)
            over_tls = set_args({**secure, "zenoh.connect": [tls]})  # its certificate says recorder
            done = subprocess.run([sys.executable, INTRUDER, "recorder", "100", *over_tls],
                                  capture_output=True, text=True, timeout=60, cwd=PROJECT_ROOT)
            assert done.returncode == 0 and "sent 100" in done.stdout, done.stderr[-2000:]
            assert got == [], f"the router let a recorder's puts through: {got[:5]}"
            with Node("pilot", cfg) as pilot:  # the pilot interface's role may
                pilot.publisher(keys.PILOT_COMMAND).put(mode="stand", speed_m_s=0.0)
                assert wait_for(lambda: got == [keys.PILOT_COMMAND], 5), got
            assert wait_for(lambda: health.get("acl_denied", 0) >= 7, 5), health
            assert health.get(f"acl_denied:recorder:{keys.PILOT_COMMAND}") == 1, health
            assert health.get("acl_denied:recorder:exo/joint/left/knee_flexion/setpoint") == 1, health
            assert not [k for k in health if k.startswith(("acl_denied:bridge", "acl_denied:pilot"))], health
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(30)
    assert "access denied" in log.text and "role=recorder" in log.text


def _site_env(settings: dict, tmp_path: Path) -> dict[str, str]:
    """The environment of an operator whose site config (EXO_CONFIG) holds `settings`: no flags."""
    from shared.config import dump_toml_value

    site = tmp_path / "site.toml"
    site.write_text("".join(f"{k} = {dump_toml_value(v)}\n" for k, v in settings.items()))
    return {**os.environ, "EXO_CONFIG": str(site)}


def _status(env: dict[str, str]) -> dict:
    done = run_exo("status", "--window", "1.5", "--json", timeout=60, env=env)
    return json.loads(done.stdout)


@pytest.mark.slow
def test_secure_loop_walks_refuses_an_intruder_and_obeys_the_pilot(certs, overrides, tmp_path):
    """Issue 35: security is the site setting; `exo up`, `exo status`, `exo pilot` and `exo live` read it
    from the site config and connect as their roles with no security flag on any command line."""
    from recorder.reader import read_all

    secure = {**_secure(overrides, certs), "can.options.port": free_udp_port(), "rates.health_hz": 4.0,
              "live.enabled": False}  # `exo live` is started below, as the operator would
    env = _site_env(secure, tmp_path)
    argv = set_args(secure)  # the intruder's: a helper script, not an exo command
    out = tmp_path / "secure.mcap"
    up = subprocess.Popen(exo_cmd("up", "--sim", "--record", str(out)), stderr=subprocess.PIPE, text=True, env=env)
    log = StderrLog(up)
    live = None
    try:
        assert wait_for(lambda: "all processes alive" in log.text, 180), log.text[-3000:]
        last: dict = {}

        def walking() -> bool:
            last.update(_status(env))
            return last["ok"] and (last["command"] or {}).get("mode") == "walk"
        assert wait_for(walking, 90), {k: last.get(k) for k in ("command", "missing", "in_fault", "alive")}
        live = subprocess.Popen(exo_cmd("live", "--duration", "60"), stderr=subprocess.PIPE, text=True, env=env)
        live_log = StderrLog(live)
        with connect_when_listening(f"ws://127.0.0.1:{secure['live.port']}") as client:
            setpoint = keys.joint_setpoint("left", "knee_flexion")
            assert client.pump_until(lambda: setpoint in client.topics(), 30), (sorted(client.topics()),
                                                                                live_log.text[-2000:])
            client.subscribe([client.topics()[setpoint]["id"]])
            assert client.pump_until(lambda: len(client.messages) >= 10, 15), "exo live passed on no setpoint"
        t0, m0 = time.time_ns(), time.monotonic_ns()
        done = subprocess.run([sys.executable, INTRUDER, "recorder", "100", *argv], capture_output=True, text=True,
                              timeout=60, cwd=PROJECT_ROOT)
        assert done.returncode == 0 and "sent 100" in done.stdout, done.stderr[-2000:]
        t1, m1 = time.time_ns(), time.monotonic_ns()
        seen: dict = {}

        def refused_and_walking() -> bool:
            st = _status(env)
            seen.update(st)
            router = st["health"].get("router", {}).get("counters", {})
            return (st["estop_latched"] is False and (st["command"] or {}).get("source") == "sim"
                    and router.get(f"acl_denied:recorder:{keys.PILOT_COMMAND}") == 1
                    and router.get("acl_denied") == 7)  # the command and six setpoint keys, none of the loop's own
        refused = wait_for(refused_and_walking, 40)
        router = seen.get("health", {}).get("router", {}).get("counters", {})
        assert refused, (seen.get("estop_latched"), seen.get("command"),
                         {k: v for k, v in router.items() if k.startswith("acl")})
        done = run_exo("pilot", "command", "--mode", "stand", timeout=60, env=env)
        assert done.returncode == 0, done.stderr[-1000:]
        assert wait_for(lambda: (_status(env)["command"] or {}).get("mode") == "stand", 20)
    finally:
        if live is not None:
            live.send_signal(signal.SIGINT)
            live.wait(60)
        up.send_signal(signal.SIGINT)
        up.wait(120)
    assert up.returncode == 0, log.text[-3000:]
    messages, _ = read_all(out)
    intruded = [m for m in messages if json.loads(m.data).get("source") == "intruder"]
    assert not intruded, f"{len(intruded)} intruder messages reached the recorder"
    modes = [json.loads(m.data)["mode"] for m in messages if m.key == keys.PILOT_COMMAND]
    assert modes == ["walk", "stand"], modes
    # The walk's frames on the bus went on as before: as many CAN tx frames per second while the
    # intruder tried as in the seconds before, unless the machine's load held the loop meanwhile (a CI
    # run: setpoints held stale and the tx rate swung 30-1300 frames/s, intruder or not).
    def tx_rate(a: int, b: int) -> float:
        return sum(len(json.loads(m.data)["frames"]) for m in messages
                   if m.key == keys.CAN_TX and a <= m.log_time_ns < b) / ((b - a) / 1e9)
    during, before = tx_rate(t0, t1), tx_rate(t0 - (t1 - t0), t0)
    held_by_load = load_explains(messages, m1, before_s=(m1 - m0) / 1e9 + 0.25)
    assert during > 0.8 * before > 0 or (during > 0 and held_by_load), (during, before)


def test_a_plain_tool_at_a_secure_router_is_told_so_and_its_hint_turns_security_on(certs, overrides, tmp_path):
    """Issue 35: `exo status` without security at a secure loop said "no Zenoh router". It names the
    cause and a command; that command, run, makes security the site setting the tool then connects with."""
    import shlex

    secure = _secure({**overrides, "rates.health_hz": 10.0}, certs)
    proc, _log = _router(secure)
    try:
        env = _site_env(overrides, tmp_path)  # the operator's site config: security off
        done = run_exo("status", "--window", "0.5", timeout=60, env=env)
        assert done.returncode == 1 and "refused a session without credentials: it runs secure" in done.stdout, (
            done.stdout, done.stderr[-1000:])
        hint = shlex.split(done.stdout.split("`", 1)[1].split("`", 1)[0])
        assert hint[:3] == ["exo", "certs", "enable"]
        hint[3] = str(certs)  # the hint names the default folder; this operator's certificates are here
        enabled = run_exo(*hint[1:], timeout=60, env=env)
        assert enabled.returncode == 0 and "security on in" in enabled.stdout, enabled.stderr
        again = run_exo("certs", "enable", str(certs), timeout=60, env=env)
        assert again.returncode == 0 and "already on" in again.stdout, again.stderr
        done = run_exo("status", "--window", "0.5", "--json", timeout=60, env=env)
        assert "router" in json.loads(done.stdout)["alive"], done.stdout[-2000:]
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(30)


def test_systemd_check_reports_every_units_certificate(certs, tmp_path):
    from exo.systemd_check import check_security

    cfg = load_config(overrides={"security.enabled": True, "security.dir": str(certs)}, environ={})
    found = check_security(cfg)
    assert found and all(f.level == "OK" for f in found), [f.line() for f in found]
    cfg = load_config(overrides={"security.enabled": True, "security.dir": str(tmp_path / "none")}, environ={})
    assert all(f.level == "FAIL" and "no such file" in f.message for f in check_security(cfg))


def test_the_hint_certs_init_prints_is_a_command_that_works(tmp_path):
    """Issue 35: it printed `exo up --secure --set security.dir=…`, which failed (`--set` is global);
    now the hint makes security the site setting, and running it does."""
    import shlex

    done = run_exo("certs", "init", str(tmp_path / "pki"), timeout=60)
    assert done.returncode == 0, done.stderr
    argv = shlex.split(done.stdout.split("for every exo command with `", 1)[1].split("`", 1)[0])
    assert argv[:3] == ["exo", "certs", "enable"]
    site = tmp_path / "exo.toml"
    site.write_text("[log]\nlevel = \"INFO\"\n")  # a site file of the operator's: kept as it was
    enabled = run_exo("--config", str(site), *argv[1:], timeout=60)
    assert enabled.returncode == 0, enabled.stderr
    cfg = load_config(site, environ={})
    assert cfg.security.enabled and Path(cfg.security.dir) == tmp_path / "pki" and cfg.log.level == "INFO"
    site.write_text("[security]\nenabled = false\n")
    refused = run_exo("--config", str(site), *argv[1:], timeout=60)
    assert refused.returncode == 2 and "already has a [security] section" in refused.stderr, refused.stderr
    assert site.read_text() == "[security]\nenabled = false\n"
