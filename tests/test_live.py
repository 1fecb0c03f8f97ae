"""`exo live`: the bus in Foxglove over the Foxglove WebSocket protocol, seen by an independent client
(tests/helpers/foxglove_client.py), and the console's gated commands."""

from __future__ import annotations

import itertools
import json
import os
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import jsonschema
import pytest
from conftest import exo_cmd, run_exo, set_args, wait_for
from helpers.can_rig import free_udp_port
from helpers.continuity import jumps, stall_windows, stalls
from helpers.foxglove_client import connect_when_listening
from helpers.stderr_log import StderrLog

from exo.live import ConsoleInputError, console_message, established_connections, schema_of
from recorder.reader import read_all
from shared import keys
from shared.config import load_config
from shared.messages import Health, JointSetpoint, WalkCommand, json_schema
from shared.node import Node

SETPOINT = keys.joint_setpoint("left", "knee_flexion")
WINDOW_S = 3.0


# -- the gate, alone -----------------------------------------------------------------------------
def test_console_messages_are_validated_as_the_pilot_interface_does():
    cmd = keys.PILOT_COMMAND
    assert console_message(cmd, b'{"mode": "stand"}', True, 0.6) == {"mode": "stand", "speed_m_s": 0.6}
    assert console_message(cmd, b'{"mode": "walk", "speed_m_s": 1}', True, 0.6)["speed_m_s"] == 1.0
    assert console_message(cmd, b'{"mode": "estop"}', False, 0.6)["mode"] == "estop", "estop: always"
    profile = b'{"age_years": 30, "sex": "F", "height_m": 1.7, "mass_kg": 62}'
    assert console_message(keys.PILOT_PROFILE, profile, True, 0.6)["sex"] == "F"
    refused = [
        (cmd, b'{"mode": "stand"}', False, "allow_commands"),
        (keys.PILOT_PROFILE, profile, False, "allow_commands"),
        (cmd, b'{"mode": "walk", "speed_m_s": 9.0}', True, "speed_m_s"),
        (cmd, b'{"mode": "walk", "speed_m_s": NaN}', True, "finite"),
        (cmd, b'{"mode": "run"}', True, "mode"),
        (cmd, b'{"mode": "stand", "extra": 1}', True, "extra"),
        (cmd, b'{"mode": "stand", "source": "pilot"}', True, "set by the server"),
        (cmd, b'{"mode": "st', True, "not JSON"),
        (cmd, b'["stand"]', True, "JSON object"),
        (keys.PILOT_PROFILE, b'{"age_years": 300, "sex": "F", "height_m": 1.7, "mass_kg": 62}', True, "age_years"),
        (keys.PILOT_PROFILE, b'{"sex": "F"}', True, "age_years"),
        ("exo/joint/left/knee_flexion/setpoint", b'{}', True, "only"),
        (None, b'{"mode": "stand"}', True, "only"),
    ]
    for topic, data, allow, why in refused:
        with pytest.raises(ConsoleInputError, match=why):
            console_message(topic, data, allow, 0.6)


def test_channel_schemas_are_the_recorders():
    name, data = schema_of(SETPOINT)
    assert name == "exo.JointSetpoint" and json.loads(data) == json_schema(JointSetpoint)
    assert schema_of("exo/somewhere/else")[0] == "exo.untyped"


def test_shipped_layout_is_the_builders_and_reads_only_the_contract():
    import re

    from exo import live_layout
    from shared.messages import message_type

    shipped = live_layout.LAYOUT_PATH.read_text()
    assert shipped == live_layout.render(), "deploy/foxglove/exo-hlc.json is stale: python -m exo.live_layout"
    paths = re.findall(r'\\"(exo/[^"\\]+)\\"(?:\.(\w+))?', shipped)
    topics = {t for t, _f in paths}
    assert {keys.FAULT, keys.GAIT_PERIOD, keys.PILOT_COMMAND, keys.sim_phase("left"), keys.gait_phase("right"),
            keys.health("bridge")} <= topics
    assert {keys.joint_setpoint(leg, j) for leg, j in keys.ALL_JOINTS} <= topics
    assert {keys.joint_state(leg, j) for leg, j in keys.ALL_JOINTS} <= topics
    for topic, field in paths:
        cls = message_type(topic)
        assert cls is not None, f"{topic} is outside the message contract"
        assert not field or field in cls.__struct_fields__, f"{topic} has no field {field!r}"
    assert shipped.count('"panelType": "Publish"') == 2 and shipped.count(f'"topicName": "{keys.PILOT_COMMAND}"') == 2


def test_established_connections_counts_only_the_port(tmp_path):
    header = "  sl  local_address rem_address   st tx_queue rx_queue tr tm->when retrnsmt   uid  timeout inode\n"
    rows = ["   0: 0100007F:223D 00000000:0000 0A 0 0 0 0 0 0\n",  # listening on 8765
            "   1: 0100007F:223D 0100007F:A000 01 0 0 0 0 0 0\n",  # established to 8765
            "   2: 0100007F:A000 0100007F:223D 01 0 0 0 0 0 0\n"]  # the client's end
    (tmp_path / "tcp").write_text(header + "".join(rows))
    assert established_connections(8765, tmp_path) == 1


# -- the whole loop ------------------------------------------------------------------------------
class _Observer:
    """Every key on the bus, and the setpoints' arrival times, seen by a plain Zenoh subscriber."""

    def __init__(self, node: Node) -> None:
        self.keys: set[str] = set()
        self.setpoints: list[tuple[int, str, str, int]] = []  # (arrival ns, key, mode, the sender's stamp_ns)
        self.raw_setpoints: list[SimpleNamespace] = []  # as recorded messages (key, data): for continuity
        self.faults: list[dict] = []
        self.health: list[SimpleNamespace] = []  # as recorded messages: the processes' reported stalls
        self._lock = threading.Lock()
        node.subscribe_raw(keys.EVERYTHING, self._on)

    def _on(self, sample) -> None:
        key = str(sample.key_expr)
        with self._lock:
            self.keys.add(key)
            if key.endswith("/setpoint"):
                data = sample.payload.to_bytes()
                msg = json.loads(data)
                self.setpoints.append((time.monotonic_ns(), key, msg["mode"], msg["stamp_ns"]))
                self.raw_setpoints.append(SimpleNamespace(key=key, data=data))
            elif key == keys.FAULT:
                self.faults.append(json.loads(sample.payload.to_bytes()))
            elif key.startswith("exo/health/"):
                self.health.append(SimpleNamespace(key=key, data=sample.payload.to_bytes()))


def _up(overrides: dict, *extra: str) -> tuple[subprocess.Popen, StderrLog]:
    up = subprocess.Popen(exo_cmd(*set_args(overrides), "up", "--sim", "--no-record", *extra),
                          stderr=subprocess.PIPE, text=True)
    return up, StderrLog(up)


def _down(up: subprocess.Popen, log: StderrLog) -> str:
    up.send_signal(signal.SIGINT)
    up.wait(90)
    text = log.finish()
    assert up.returncode == 0, text[-3000:]
    return text


@pytest.mark.slow
def test_up_sim_serves_every_key_and_survives_a_killed_server(overrides):
    overrides = {**overrides, "can.options.port": free_udp_port(), "rates.health_hz": 4.0}
    url = f"ws://127.0.0.1:{overrides['live.port']}"
    up, log = _up(overrides)
    try:
        log.wait_for("all processes alive")
        with Node("observer", load_config(overrides=overrides, environ={})) as node:
            seen = _Observer(node)
            with connect_when_listening(url) as client:
                assert wait_for(lambda: len(seen.setpoints) > 2000, 30), "the loop does not walk"
                client.pump(2.0)
                assert client.server_info is not None and "clientPublish" in client.server_info["capabilities"]
                on_bus = set(seen.keys)
                assert client.pump_until(lambda: on_bus <= set(client.topics()), 10), (
                    f"not advertised: {sorted(on_bus - set(client.topics()))}")
                channel = client.topics()[SETPOINT]
                assert channel["encoding"] == "json" and channel["schemaName"] == "exo.JointSetpoint"
                assert channel["schemaEncoding"] == "jsonschema"
                validator = jsonschema.Draft202012Validator(json.loads(channel["schema"]))
                client.subscribe([channel["id"]])
                client.pump(0.5)
                client.messages.clear()
                t0 = time.monotonic_ns()
                client.pump(WINDOW_S)
                got = [json.loads(p) for _s, _t, p in client.messages]
                on_key = sum(1 for t, k, _m, _s in list(seen.setpoints) if k == SETPOINT and t >= t0) / WINDOW_S
                # >= 150/s of a 200 Hz stream; where the shared machine holds the loop itself below 190 Hz,
                # the server must pass on what the bus carries (a starved loop is not the server's doing).
                need = 150.0 if on_key >= 190 else 0.75 * on_key
                assert len(got) / WINDOW_S >= need, f"{len(got) / WINDOW_S:.0f}/s on {SETPOINT}, bus {on_key:.0f}/s"
                for msg in got:
                    validator.validate(msg)
                assert {m["leg"] for m in got} == {"left"} and {m["source"] for m in got} == {"trajectory"}
                done = run_exo(*set_args(overrides), "status", "--window", "1.5", "--json", timeout=60)
                live = json.loads(done.stdout)["live"]
                assert live["listening"] and live["clients"] >= 1 and live["clients_subscribed"] >= 1, live
                assert live["url"] == url and live["allow_commands"] is False

            pid = int(log.text.split("process=live pid=")[1].split()[0])
            before = len(seen.setpoints)
            killed = time.monotonic_ns()
            os.kill(pid, signal.SIGKILL)
            log.wait_for("process=live pid=", count=2, timeout_s=30)
            with connect_when_listening(url) as again:  # a reconnecting client sees the channels again
                assert again.pump_until(lambda: SETPOINT in again.topics(), 15), sorted(again.topics())
            time.sleep(1.0)
            window = [(stamp, k, m) for _t, k, m, stamp in seen.setpoints[before:] if stamp > killed]
        # The walk never noticed: every joint kept tracking, and the trajectory service kept its rate (the
        # senders' stamps: this observer's own arrival times wander with the shared machine). A hold is
        # excused only where a process of the loop reported a stall that made its inputs stale (issue 38).
        cfg = load_config(overrides=overrides, environ={})
        stale_ns = int((cfg.trajectory.stale_after_ms + 50.0) * 1e6)
        windows = stall_windows(seen.health)
        for leg, joint in keys.ALL_JOINTS:
            mine = [(t, m) for t, k, m in window if k == keys.joint_setpoint(leg, joint)]
            unexplained = [t for t, m in mine if m != "track" and not any(
                a <= t <= b + stale_ns for a, b in windows)]
            assert len(mine) > 100 and not unexplained, (leg, joint, len(mine), unexplained[:5], windows[-5:])
            gap_ms = max(b - a for (a, _), (b, _) in itertools.pairwise(mine)) / 1e6
            assert gap_ms < 150, f"{leg} {joint}: {gap_ms:.0f} ms between setpoints after the kill"
        # Nor did the bridge: no fault, but for one told apart by the setpoints themselves — a step
        # the bridge limited after a stall of the stream (> its step window: the machine busy with
        # the restarted server), never a jump of the trajectory (tests/helpers/continuity.py).
        assert not jumps(seen.raw_setpoints, cfg)
        excused = {"setpoint_step_limited"} if stalls(seen.raw_setpoints, cfg) else set()
        assert not [f for f in seen.faults if f["source"] == "bridge" and f["stamp_ns"] > killed
                    and f["code"] not in excused], seen.faults
    finally:
        text = _down(up, log)
    assert 'process exited, restarting" process=live' in text


def _rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError(f"no VmRSS for {pid}")


class _SetpointLatency:
    """The bridge's CAN frame → setpoint p99 (its last 2000 setpoints), from each of its health messages."""

    def __init__(self, node: Node) -> None:
        self.p99_ms: list[tuple[int, float]] = []
        node.subscribe(keys.health("bridge"), self._on)

    def _on(self, msg: Health, _key: str) -> None:
        if "can_to_setpoint_p99" in msg.latency_us:
            self.p99_ms.append((time.monotonic_ns(), msg.latency_us["can_to_setpoint_p99"] / 1e3))

    def median_since(self, t_ns: int) -> float:
        values = sorted(v for t, v in self.p99_ms if t >= t_ns)
        assert values, "no bridge health in the window"
        return values[len(values) // 2]


@pytest.mark.slow
def test_a_stalled_client_neither_slows_the_loop_nor_grows_the_server(overrides):
    overrides = {**overrides, "can.options.port": free_udp_port(), "rates.health_hz": 4.0}
    url = f"ws://127.0.0.1:{overrides['live.port']}"
    up, log = _up(overrides)
    stalled = None
    try:
        log.wait_for("all processes alive")
        pid = int(log.text.split("process=live pid=")[1].split()[0])
        with Node("observer", load_config(overrides=overrides, environ={})) as node:
            seen = _Observer(node)
            latency = _SetpointLatency(node)
            assert wait_for(lambda: len(seen.setpoints) > 2000, 30), "the loop does not walk"
            t_base = time.monotonic_ns()
            time.sleep(5.0)
            before = latency.median_since(t_base)
            # Subscribes to everything, then never reads again: its socket and its queue fill up.
            stalled = connect_when_listening(url, max_queue=1)
            stalled.pump(1.0)
            stalled.subscribe(list(stalled.channels))
            t_stall = time.monotonic_ns() + int(2e9)  # once the bridge's window holds only stalled time
            rss = []
            for _ in range(14):
                time.sleep(0.5)
                rss.append(_rss_kb(pid))
            during = latency.median_since(t_stall)
            stalled.ws.socket.shutdown(socket.SHUT_RDWR)  # gone without a goodbye
            t_after = time.monotonic_ns() + int(2e9)
            time.sleep(6.0)
            after = latency.median_since(t_after)
    finally:
        _down(up, log)
        if stalled is not None:
            stalled.close()
    base = max(before, after)  # the machine's own drift over the run is noise, not the server's doing
    print(f"setpoint p99 median {before:.1f} / {during:.1f} / {after:.1f} ms before / with / after a stalled"
          f" client; live RSS {rss} kB")
    # Beyond the noise: the median p99 may wander with the shared machine, not double.
    assert during < max(2.0 * base, base + 10.0), f"setpoint p99 {base:.1f} ms → {during:.1f} ms, stalled client"
    growth_mb = (max(rss[4:]) - rss[4]) / 1024
    assert growth_mb < 20, f"the live server grew {growth_mb:.1f} MB with a stalled client: {rss} kB"


# -- the console's commands ----------------------------------------------------------------------
def _start(argv: list[str], *args: str) -> tuple[subprocess.Popen, StderrLog]:
    proc = subprocess.Popen(exo_cmd(*argv, *args), stderr=subprocess.PIPE, text=True)
    return proc, StderrLog(proc)


def _stop(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGINT)
    proc.wait(30)


@pytest.mark.slow
def test_console_commands_are_gated_validated_and_recorded(overrides, tmp_path):
    out = tmp_path / "console.mcap"
    argv = set_args(overrides)
    router, _ = _start(argv, "router")
    procs = [router]
    try:
        cfg = load_config(overrides=overrides, environ={})
        with Node("observer", cfg) as node:
            commands: list[WalkCommand] = []
            node.subscribe(keys.PILOT_COMMAND, lambda m, _k: commands.append(m))
            recorder, rec_log = _start(argv, "record", "--out", str(out))
            procs.append(recorder)
            rec_log.wait_for("recording")

            # allow_commands off: stand is refused, nothing on the bus; estop still goes through.
            live, live_log = _start(argv, "--set", "live.allow_commands=false", "live")
            procs.append(live)
            live_log.wait_for("live server listening")
            with connect_when_listening(f"ws://127.0.0.1:{overrides['live.port']}") as client:
                client.advertise(7, keys.PILOT_COMMAND)
                assert client.pump_until(lambda: any("allow_commands" in s["message"] for s in client.statuses), 5)
                client.publish(7, {"mode": "stand"})
                assert client.pump_until(lambda: any(s["message"].startswith("refused") for s in client.statuses), 5)
                time.sleep(0.5)
                assert commands == [], "a refused command reached the bus"
                client.publish(7, {"mode": "estop"})
                assert wait_for(lambda: len(commands) == 1, 5) and commands[0].mode == "estop"
            _stop(live)

            # allow_commands on: stand reaches the bus with source "live"; bad input is refused.
            live, live_log = _start(argv, "--set", "live.allow_commands=true", "live")
            procs.append(live)
            live_log.wait_for("live server listening")
            with connect_when_listening(f"ws://127.0.0.1:{overrides['live.port']}") as client:
                client.advertise(3, keys.PILOT_COMMAND)
                client.pump(0.3)
                client.publish(3, {"mode": "stand"})
                assert wait_for(lambda: len(commands) == 2, 5), commands
                assert commands[1].mode == "stand" and commands[1].source == "live"
                for bad in ({"mode": "walk", "speed_m_s": 7.5}, b"{not json", {"mode": "fly"}):
                    n = len(client.statuses)
                    client.publish(3, bad)
                    assert client.pump_until(lambda n=n: any(s["message"].startswith("refused") and s["level"] == 2
                                                             for s in client.statuses[n:]), 5), client.statuses
                time.sleep(0.5)
                assert len(commands) == 2, f"a refused command reached the bus: {commands[2:]}"
            _stop(live)
            _stop(recorder)
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                _stop(p)
    recorded = [json.loads(m.data) for m in read_all(out)[0] if m.key == keys.PILOT_COMMAND]
    assert [(c["mode"], c["source"]) for c in recorded] == [("estop", "live"), ("stand", "live")]
