"""The operator's pilot interface: the console keeps one session and sends each line at once, the
one-shot commands say in one line and within seconds that no loop runs, `exo pilot show` reads the
bus."""

from __future__ import annotations

import subprocess
import time

import pytest
from conftest import exo_cmd, run_exo, set_args, wait_for

from exo.bus_memory import BusMemory
from exo.commands.pilot import PilotInputError, parse_console_line
from shared import keys


def test_console_lines_parse_to_walk_commands_and_bad_ones_are_refused():
    assert parse_console_line("walk 0.8", 0.6) == {"mode": "walk", "speed_m_s": 0.8}
    assert parse_console_line("e", 0.6) == {"mode": "estop", "speed_m_s": 0.6}
    assert parse_console_line("  STAND ", 0.4) == {"mode": "stand", "speed_m_s": 0.4}
    assert parse_console_line("\n", 0.6) is None
    for bad in ("fly", "walk fast", "walk 9", "stand 0.5", "walk nan"):
        with pytest.raises(PilotInputError):
            parse_console_line(bad, 0.6)


def test_console_sends_each_line_at_once_through_one_session(router, cfg, overrides):
    got = []
    router.subscribe(keys.PILOT_COMMAND, lambda m, _k: got.append((time.monotonic(), m)))
    console = subprocess.Popen(exo_cmd(*set_args(overrides), "pilot", "console"), stdin=subprocess.PIPE,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert "pilot console" in console.stdout.readline()
        sent = []
        for line in ("walk 0.4", "bogus", "e", "stand"):
            sent.append(time.monotonic())
            console.stdin.write(line + "\n")
            console.stdin.flush()
            console.stdout.readline()  # its echo: sent / refused
        assert wait_for(lambda: len(got) == 3, timeout=5)
        console.stdin.close()
        assert console.wait(10) == 0
    finally:
        if console.poll() is None:
            console.kill()
    assert [(m.mode, m.speed_m_s) for _t, m in got] == [("walk", 0.4), ("estop", 0.4), ("stand", 0.4)]
    assert len({m.source for _t, m in got}) == 1 and got[1][0] - sent[2] < 0.5  # one session; at once


def test_one_shot_commands_without_a_router_fail_in_one_line_within_seconds(overrides):
    for argv in (("pilot", "command", "--mode", "estop"), ("pilot", "console")):
        started = time.monotonic()
        done = run_exo(*set_args(overrides), *argv, timeout=30, input="")
        assert done.returncode == 1 and time.monotonic() - started < 6, done.stderr
        assert len(done.stderr.strip().splitlines()) == 1 and "no Zenoh router" in done.stderr


def test_pilot_show_reports_what_the_running_loop_was_given_and_the_difference(router, cfg, overrides):
    BusMemory(router)
    done = run_exo(*set_args(overrides), "pilot", "profile", "--age", "30", "--sex", "F", "--height", "1.70",
                   "--mass", "62")
    assert done.returncode == 0, done.stderr
    assert run_exo(*set_args(overrides), "pilot", "command", "--mode", "walk", "--speed", "0.4").returncode == 0
    shown = run_exo(*set_args(overrides), "pilot", "show")
    assert shown.returncode == 0, shown.stderr
    lines = shown.stdout.splitlines()
    assert lines[0] == "running loop, command: mode=walk speed_m_s=0.4 (from pilot)"
    assert lines[1].startswith("running loop, profile: age_years=30.0 sex=F height_m=1.7 mass_kg=62.0")
    assert "differs" not in shown.stdout  # what was sent is what was saved


def test_while_the_estop_is_latched_only_the_release_is_sent(overrides, cfg):
    """Issue 33: the latch is the bridge's `estop` fault as the router remembers it; `exo pilot
    command` and the console refuse every command but the release (and a stop) in one line, exit 1."""
    from exo.bus_memory import remembered_faults
    from shared.estop import latched_fault
    from shared.node import Node

    def remembered(session) -> bool:  # what the tools ask the router before a command
        return latched_fault(remembered_faults(session)) is not None

    router = subprocess.Popen(exo_cmd(*set_args(overrides), "router", "--duration", "60"))
    try:
        with Node("bridge", cfg) as bridge, Node("observer", cfg) as observer:
            got = []
            observer.subscribe(keys.PILOT_COMMAND, lambda m, _k: got.append(m.mode))
            bridge.fault("estop", "e-stop (pilot): stop frame broadcast", severity="stop")
            assert wait_for(lambda: remembered(observer.session), 10)  # a loaded router took 0.3 s and more
            walk = run_exo(*set_args(overrides), "pilot", "command", "--mode", "walk", "--speed", "0.8", timeout=60)
            assert walk.returncode == 1, walk.stderr[-1000:]
            lines = walk.stderr.strip().splitlines()
            assert "walk refused: the e-stop is latched" in lines[-1] and "--mode stand" in lines[-1], lines
            console = subprocess.run(exo_cmd(*set_args(overrides), "pilot", "console"), input="walk 0.8\nstop\n",
                                     capture_output=True, text=True, timeout=60)
            assert console.returncode == 0, console.stderr[-1000:]
            assert console.stdout.count("refused: the e-stop is latched") == 2, console.stdout
            release = run_exo(*set_args(overrides), "pilot", "command", "--mode", "stand", timeout=60)
            assert release.returncode == 0, release.stderr[-1000:]
            bridge.fault("estop", "e-stop released by a stand command", severity="stop", active=False)
            assert wait_for(lambda: not remembered(observer.session), 10)
            again = run_exo(*set_args(overrides), "pilot", "command", "--mode", "walk", "--speed", "0.8", timeout=60)
            assert again.returncode == 0, again.stderr[-1000:]
            assert wait_for(lambda: got == ["stand", "walk"], 5), got
    finally:
        router.terminate()
        router.wait(15)
