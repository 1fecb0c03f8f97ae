"""The shared service runtime, with a real child process and the offline driver on the same core."""

import signal
import subprocess
import sys
import time
from pathlib import Path

from helpers.toy_service import SLOW_S, SLOW_SPEED, ToyCore
from test_node import wait_for

from shared import keys
from shared.messages import WalkCommand
from shared.node import Node
from shared.service import drive_offline

TOY = Path(__file__).parent / "helpers" / "toy_service.py"


def test_runner_handles_inputs_ticks_and_reports_health(router, cfg):
    child = subprocess.Popen([sys.executable, str(TOY), cfg.zenoh.connect[0], "20"])
    try:
        with Node("tester", cfg) as node:
            periods, healths = [], []
            node.subscribe(keys.GAIT_PERIOD, lambda m, k: periods.append(m))
            node.subscribe(keys.health("toy"), lambda m, k: healths.append(m))
            assert wait_for(lambda: len(healths) > 0, 20)
            cmd = node.publisher(keys.PILOT_COMMAND)
            cmd.put(mode="walk", speed_m_s=0.5)
            assert wait_for(lambda: len(periods) > 0)
            time.sleep(1.0)
            n = len(periods)
            assert 30 <= n <= 70, n  # ~50 Hz ticks for ~1 s after the first command
            assert all(p.period_s == 1.5 for p in periods)
            assert wait_for(lambda: healths[-1].counters.get("ticks", 0) > 40)
            assert "input_to_output_p99" in healths[-1].latency_us
    finally:
        child.terminate()
        assert child.wait(10) == 0


def test_an_output_carries_the_time_it_was_computed_for_not_when_it_left(router, cfg):
    """A core held up between computing an output and its publication (here 150 ms in `handle`): the
    output arrives with its true age, so a consumer's freshness check (the bridge's setpoint age)
    sees how old its data is, as it would offline (where outputs carry the core's time)."""
    child = subprocess.Popen([sys.executable, str(TOY), cfg.zenoh.connect[0], "20"])
    try:
        with Node("tester", cfg) as node:
            arrived, healths = [], []
            node.subscribe(keys.GAIT_PERIOD, lambda m, k: arrived.append((time.monotonic_ns(), m)))
            node.subscribe(keys.health("toy"), lambda m, k: healths.append(m))
            assert wait_for(lambda: len(healths) > 0, 20)
            node.publisher(keys.PILOT_COMMAND).put(mode="walk", speed_m_s=SLOW_SPEED)
            assert wait_for(lambda: any(m.speed_m_s == SLOW_SPEED for _t, m in arrived))
            t_arrival, first = next((t, m) for t, m in arrived if m.speed_m_s == SLOW_SPEED)
            assert t_arrival - first.stamp_ns >= SLOW_S * 1e9, (t_arrival - first.stamp_ns) / 1e6
    finally:
        child.terminate()
        assert child.wait(10) == 0


def test_a_stalled_service_reports_the_stall_in_its_health(router, cfg):
    """`exo replay --offline` holds a re-run core still where its live service could not run: the
    service itself reports those windows (a tick that ran late), here a real process stopped 150 ms."""
    child = subprocess.Popen([sys.executable, str(TOY), cfg.zenoh.connect[0], "20"])
    try:
        with Node("tester", cfg) as node:
            healths = []
            node.subscribe(keys.health("toy"), lambda m, k: healths.append(m))
            assert wait_for(lambda: any(h.state == "ok" for h in healths), 20)  # up: its start-up reported
            stopped = time.monotonic_ns()
            child.send_signal(signal.SIGSTOP)
            time.sleep(0.15)
            child.send_signal(signal.SIGCONT)
            resumed = time.monotonic_ns()

            def since_stopped():
                return [w for h in healths for w in h.stalls_ns if w[1] > stopped]

            assert wait_for(lambda: since_stopped(), 5)
            windows = since_stopped()
            longest = max(windows, key=lambda w: w[1] - w[0])
            assert stopped - 25_000_000 <= longest[0] and longest[1] <= resumed + 200_000_000
            assert longest[1] - longest[0] >= 100_000_000, windows
    finally:
        child.terminate()
        assert child.wait(10) == 0


def test_offline_driver_ticks_in_recorded_time():
    def cmd(t_s, speed):
        return int(t_s * 1e9), keys.PILOT_COMMAND, WalkCommand(stamp_ns=int(t_s * 1e9), source="t", seq=0,
                                                               mode="walk", speed_m_s=speed)

    outputs = list(drive_offline(ToyCore(), [cmd(0.0, 0.5), cmd(1.0, 1.0)]))
    times = [t for t, _k, _f in outputs]
    assert times == sorted(times)
    assert len(outputs) == 1 + 50 + 1  # the first command, 50 ticks over 1 s, the second command
    assert outputs[-1][2]["period_s"] == 2.0


def test_control_path_services_start_without_training_libraries():
    """Phase, trajectory and period load their shipped models with numpy alone: scikit-learn, scipy,
    torch and pandas would add seconds to every start and to every restart after a crash (measured
    ~1.2 s idle, > 5 s on the loaded 2-core machine, 11-20 s for the period service there)."""
    probe = ("import sys\n"
             "from services.period.core import PeriodCore\n"
             "from services.phase.core import PhaseCore\n"
             "from services.trajectory.core import TrajectoryCore\n"
             "from shared.config import load_config\n"
             "cfg = load_config(environ={})\n"
             "PhaseCore(cfg); TrajectoryCore(cfg); PeriodCore(cfg)\n"
             "print(','.join(m for m in ('sklearn', 'scipy', 'torch', 'pandas') if m in sys.modules))\n")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120,
                         cwd=Path(__file__).parents[1])
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "", f"imported on the control path: {out.stdout.strip()}"
