"""`exo status` against a real router process: mode and e-stop first, faults by severity, alive
processes, rates, and an exit code that says whether everything expected is running and not in fault."""

import json
import shlex
import subprocess
import time

from conftest import exo_cmd, run_exo, set_args, wait_for

from exo.bus_memory import remembered_faults
from shared import keys
from shared.node import Node


def _memory_listens(node: Node) -> bool:
    """The router's memory subscribes to faults a moment after the router accepts clients (on a loaded
    machine, after a client's first put: that fault was never remembered)."""
    return node.publisher(keys.FAULT).wait_matched(10)


def _remembered_active(node: Node) -> list[bool]:
    return [f.active for f in remembered_faults(node.session)]


def test_status_ranks_faults_by_severity_names_the_mode_and_fails_while_processes_are_missing(overrides, cfg):
    router = subprocess.Popen(exo_cmd(*set_args(overrides), "router", "--duration", "60"))
    try:
        with Node("tester", cfg) as node:
            alive = set()
            node.session.liveliness().declare_subscriber(keys.ALL_ALIVE, lambda s: alive.add(str(s.key_expr)),
                                                         history=True)
            assert wait_for(lambda: keys.alive("router") in alive, 20)
            command = node.publisher(keys.PILOT_COMMAND)
            assert command.wait_matched(10) and _memory_listens(node)
            node.fault("estop", "e-stop latched", severity="stop")
            node.fault("test_fault", "injected by the test", severity="hold", leg="left")
            node.fault("setpoint_step_limited", "a later warning", severity="warning")
            assert wait_for(lambda: len(remembered_faults(node.session)) == 3, 10)
            command.put(mode="walk", speed_m_s=0.4)
            time.sleep(0.3)
            proc = run_exo(*set_args(overrides), "status", "--window", "3", "--json", timeout=60)
            text = run_exo(*set_args(overrides), "status", "--window", "0.5", timeout=60)
            # A reader that is gone before status writes (`| true`): a closed pipe ends it quietly.
            piped = subprocess.run(shlex.join([*exo_cmd(*set_args(overrides)), "status", "--window", "0.5"])
                                   + " | true", shell=True, capture_output=True, text=True, timeout=60)
        assert proc.returncode == 1, "only a router runs: the deployment's other processes are missing"
        status = json.loads(proc.stdout)
        assert "router" in status["alive"] and "bridge" in status["missing"] and not status["ok"]
        assert [f["code"] for f in status["faults"]] == ["estop", "test_fault", "setpoint_step_limited"]
        assert status["last_fault"]["code"] == "setpoint_step_limited"
        assert status["command"]["mode"] == "walk" and status["command"]["source"] == "tester"
        # Ages from the moment status asked, not from after its 3 s rate window (issue 33); the
        # command went out 0.3 s before status started, which itself starts in about a second.
        assert status["command"]["age_s"] < 2.5, status["command"]
        assert "Traceback" not in piped.stderr and "BrokenPipe" not in piped.stderr, piped.stderr[-2000:]
        assert status["rates_hz"].get(keys.health("router"), 0) > 0
        first, *rest = text.stdout.splitlines()
        assert text.returncode == 1 and first.startswith("mode: walk 0.40 m/s (from tester") and "NOT OK" in first
        assert rest[1].strip() == "active faults, most severe first:" and rest[2].split()[:2] == ["stop", "estop"]
    finally:
        router.terminate()
        assert router.wait(15) == 0


def test_status_names_a_leg_held_against_the_pilots_walk_in_its_first_line(overrides, cfg):
    """Issue 33: a loop that holds while the pilot walks is not ok, and the first line says what
    holds, since when and why (the trajectory service's `held_against_mode` fault)."""
    router = subprocess.Popen(exo_cmd(*set_args(overrides), "router", "--duration", "60"))
    try:
        with Node("trajectory", cfg) as node:
            command = node.publisher(keys.PILOT_COMMAND)
            assert command.wait_matched(10) and _memory_listens(node)
            command.put(mode="walk", speed_m_s=0.8)
            node.fault("held_against_mode", "left leg held for 1.0 s while walking: phase estimates stale",
                       severity="hold", leg="left")
            assert wait_for(lambda: _remembered_active(node) == [True], 10)
            held = run_exo(*set_args(overrides), "status", "--window", "0.5", timeout=60)
            node.fault("held_against_mode", "left leg no longer held against walk (tracking again)",
                       severity="hold", leg="left", active=False)
            assert wait_for(lambda: _remembered_active(node) == [False], 10)
            cleared = run_exo(*set_args(overrides), "status", "--window", "0.5", "--json", timeout=60)
        first = held.stdout.splitlines()[0]
        assert held.returncode == 1 and "left leg held for 1.0 s while walking: phase estimates stale" in first, first
        assert json.loads(cleared.stdout)["held"] == []
    finally:
        router.terminate()
        assert router.wait(15) == 0
