"""Two hosts (issue 18, docs/security.md): the exoskeleton's computer and a remote station as two
network namespaces joined by a veth pair, the router listening on the veth address over mutual TLS.
The remote station runs the pilot interface and a recorder; its link is cut for 2 s and restored.
Needs root and `ip netns` (skips with the reason otherwise); every address lives inside the two
namespaces, which the test deletes."""

from __future__ import annotations

import itertools
import json
import os
import random
import shutil
import signal
import subprocess
import time
from collections.abc import Iterator

import pytest
from conftest import PROJECT_ROOT, TEST_RATES, exo_cmd, run_exo, set_args, wait_for
from helpers.continuity import unexplained_timeouts
from helpers.stderr_log import StderrLog

from recorder.reader import read_all
from shared import keys
from shared.config import load_config

pytestmark = pytest.mark.slow
CUT_S = 2.0


def _ip(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10)


def _netns_refusal() -> str | None:
    if shutil.which("ip") is None:
        return "no `ip` (iproute2)"
    if os.geteuid() != 0:
        return "network namespaces need root"
    probe = f"exoprobe{os.getpid()}"
    done = _ip("netns", "add", probe)
    if done.returncode != 0:
        return f"`ip netns add` not permitted here: {done.stderr.strip()}"
    _ip("netns", "del", probe)
    return None


class Hosts:
    """Namespaces `main` and `remote`, a veth pair between them, 10.77.N.1 and 10.77.N.2 on it."""

    def __init__(self) -> None:
        tag = f"{os.getpid() % 100000}"
        self.main, self.remote = f"exo{tag}m", f"exo{tag}r"
        self.veth_main, self.veth_remote = f"ve{tag}m", f"ve{tag}r"
        net = random.randint(1, 250)
        self.main_ip, self.remote_ip = f"10.77.{net}.1", f"10.77.{net}.2"

    def up(self) -> None:
        for ns in (self.main, self.remote):
            self._ok("netns", "add", ns)
            self._ok("-n", ns, "link", "set", "lo", "up")
        self._ok("-n", self.main, "link", "add", self.veth_main, "type", "veth", "peer", "name", self.veth_remote,
                 "netns", self.remote)
        self._ok("-n", self.main, "addr", "add", f"{self.main_ip}/30", "dev", self.veth_main)
        self._ok("-n", self.remote, "addr", "add", f"{self.remote_ip}/30", "dev", self.veth_remote)
        self._ok("-n", self.main, "link", "set", self.veth_main, "up")
        self._ok("-n", self.remote, "link", "set", self.veth_remote, "up")

    def link(self, up: bool) -> None:
        self._ok("-n", self.main, "link", "set", self.veth_main, "up" if up else "down")

    def down(self) -> None:
        for ns in (self.main, self.remote):
            _ip("netns", "del", ns)  # takes the veth pair with it

    def _ok(self, *args: str) -> None:
        done = _ip(*args)
        assert done.returncode == 0, f"ip {' '.join(args)}: {done.stderr}"

    def cmd(self, ns: str, *argv: str) -> list[str]:
        return ["ip", "netns", "exec", ns, *argv]


@pytest.fixture
def hosts() -> Iterator[Hosts]:
    reason = _netns_refusal()
    if reason:
        pytest.skip(reason)
    h = Hosts()
    try:
        h.up()
        yield h
    finally:
        h.down()


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)


def test_remote_station_commands_records_and_survives_a_cut_link(hosts, tmp_path, port):
    certs = tmp_path / "pki"
    done = run_exo("certs", "init", str(certs), "--host", hosts.main_ip, timeout=60)
    assert done.returncode == 0, done.stderr
    common = {"security.dir": str(certs), "pilot.state_file": str(tmp_path / "pilot.toml"), "live.enabled": False,
              "log.dir": str(tmp_path / "logs"),
              "rates.health_hz": 4.0, **TEST_RATES}
    main = set_args({**common, "zenoh.router_listen": [f"tcp/127.0.0.1:{port}", f"tcp/{hosts.main_ip}:{port}"],
                     "zenoh.connect": [f"tcp/127.0.0.1:{port}"]})
    remote = set_args({**common, "security.enabled": True, "zenoh.connect": [f"tls/{hosts.main_ip}:{port}"]})
    main_mcap, remote_mcap = tmp_path / "main.mcap", tmp_path / "remote.mcap"
    up = subprocess.Popen(hosts.cmd(hosts.main, *exo_cmd(*main, "up", "--sim", "--secure", "--no-announce",
                                                          "--record", str(main_mcap))),
                          stderr=subprocess.PIPE, text=True, cwd=PROJECT_ROOT)
    log = StderrLog(up)
    rec = None

    def remote_exo(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(hosts.cmd(hosts.remote, *exo_cmd(*remote, *args)), capture_output=True, text=True,
                              timeout=60, cwd=PROJECT_ROOT)

    def mode() -> str | None:
        done = subprocess.run(hosts.cmd(hosts.main, *exo_cmd(*main, "--set", "security.enabled=true", "status",
                                                              "--window", "0.5", "--json")),
                              capture_output=True, text=True, timeout=60, cwd=PROJECT_ROOT)
        return (json.loads(done.stdout).get("command") or {}).get("mode") if done.stdout else None

    try:
        assert wait_for(lambda: "all processes alive" in log.text, 180), log.text[-3000:]
        rec = subprocess.Popen(hosts.cmd(hosts.remote, *exo_cmd(*remote, "record", "--out", str(remote_mcap))),
                               stderr=subprocess.PIPE, text=True, cwd=PROJECT_ROOT)
        rec_log = StderrLog(rec)
        assert wait_for(lambda: "node started" in rec_log.text, 60), rec_log.text[-2000:]
        done = remote_exo("pilot", "command", "--mode", "walk", "--speed", "0.8")
        assert done.returncode == 0, done.stderr[-1000:]
        assert wait_for(lambda: mode() == "walk", 30), "the remote walk never reached the loop"
        time.sleep(2.0)
        t_cut = time.time_ns()
        hosts.link(up=False)
        time.sleep(CUT_S)
        hosts.link(up=True)
        t_back = time.time_ns()
        time.sleep(1.0)
        assert mode() == "walk", "the loop must keep its last command while the station is away"
        done = remote_exo("pilot", "command", "--mode", "stand")  # the station is back, by itself
        assert done.returncode == 0, done.stderr[-1000:]
        assert wait_for(lambda: mode() == "stand", 30), "the remote stand never reached the loop"
        time.sleep(1.0)
    finally:
        if rec is not None:
            _stop(rec)
        _stop(up)
    assert up.returncode == 0, log.text[-3000:]
    main_msgs, _ = read_all(main_mcap)
    remote_msgs, _ = read_all(remote_mcap)
    commands = [(json.loads(m.data)["mode"], json.loads(m.data)["source"]) for m in main_msgs
                if m.key == keys.PILOT_COMMAND]
    assert commands == [("walk", "pilot"), ("stand", "pilot")], commands
    # The remote recorder got every key the main one did (the loop's whole key space).
    main_keys, remote_keys = {m.key for m in main_msgs}, {m.key for m in remote_msgs}
    assert main_keys - remote_keys == set(), main_keys - remote_keys
    after = [m for m in remote_msgs if m.key == keys.joint_state("left", "knee_flexion") and m.log_time_ns > t_back]
    assert after, "the remote recorder received nothing after the link came back"
    # Nothing lost on the exoskeleton's side: the bridge's and the trajectory's streams have no
    # sequence gap across the cut.
    for key in (keys.joint_state("left", "knee_flexion"), keys.joint_setpoint("right", "hip_flexion")):
        seqs = [json.loads(m.data)["seq"] for m in main_msgs
                if m.key == key and t_cut - 1e9 < m.log_time_ns < t_back + 1e9]
        assert seqs and all(b == a + 1 for a, b in itertools.pairwise(seqs)), (key, len(seqs))
    # A stalled remote link must not stall the exoskeleton's own streams (it did for 3.9 s before the
    # router's drop wait was cut to 50 us: shared/zenoh_session.py): the router carried every setpoint
    # to the bridge in time, so no timeout across the cut that a stall of the loop's own processes
    # does not explain. (Not the recorder's arrival times: the recorder runs at nice +5 and a slow
    # machine pauses it for seconds, with nothing lost, the seq check above.)
    window = [m for m in main_msgs if t_cut - 1e9 < m.log_time_ns < t_back + 1e9]
    stamps = [m.log_time_ns for m in window if m.key == keys.CAN_TX]
    pause = max(b - a for a, b in itertools.pairwise(stamps)) / 1e9
    timeouts = unexplained_timeouts(window, load_config(environ={}), None)
    assert not timeouts, (f"setpoints held up across the cut (recorder's CAN tx pause {pause:.2f} s)", timeouts)
