"""`exo up` as users run it: real processes, real router, clean stop, restarts after a crash."""

import json
import os
import re
import signal
import subprocess
import time
from pathlib import Path

import pytest
from conftest import exo_cmd, set_args, wait_for
from helpers.continuity import LOAD_FAULTS, jumps, unexplained_load_faults
from helpers.recording import series
from helpers.sched import thread_policies
from helpers.stderr_log import StderrLog

from exo.supervised import PROCESS_NAME_ENV
from recorder.reader import read_all
from shared import processes
from shared.config import load_config
from shared.scheduling import realtime_permitted

STARTED = re.compile(r'event="process started" process=(\w+) pid=(\d+)')


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie is gone for every purpose but the process table.
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def started_pids(log: str) -> list[tuple[str, int]]:
    return [(name, int(pid)) for name, pid in STARTED.findall(log)]


def test_up_sim_duration_exits_zero_and_leaves_no_process(overrides, tmp_path):
    rec = tmp_path / "run.mcap"
    proc = subprocess.run(
        exo_cmd(*set_args(overrides), "up", "--sim", "--duration", "3", "--record", str(rec)),
        capture_output=True, text=True, timeout=180,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    # A nominal run (the closed loop, walking from rest, a clean stop) is silent: a warning here would
    # teach the team to ignore warnings (issue 20). One exception, told apart by the recording: what a
    # loaded machine does to a loop whose processes could not run (late, stale or step-limited
    # setpoints, a silent simulator), excused only where a process recorded the stall that explains
    # it (issue 38), and the trajectory itself never jumped (tests/helpers/continuity.py).
    messages = [m for path in series(rec) for m in read_all(path)[0]]
    assert not jumps(messages, load_config(overrides=overrides, environ={}))
    unexplained = unexplained_load_faults(messages)
    assert not unexplained, unexplained[:5]
    excused = [f"code={code}" for code in LOAD_FAULTS]
    loud = [line for line in proc.stderr.splitlines()
            if ("level=WARNING" in line or "level=ERROR" in line) and not any(e in line for e in excused)]
    assert not loud, "\n".join(loud[:10])
    pids = started_pids(proc.stderr)
    assert pids and pids[0][0] == "router"
    time.sleep(0.2)
    assert [p for p in pids if pid_alive(p[1])] == []
    # The recording ends with every process's last words: each one stopped before the recorder sent
    # a final health ("stopping") and it is in the file (recorder.Recorder.drain).
    finals = {json.loads(m.data)["service"] for m in messages
              if m.key.startswith("exo/health/") and json.loads(m.data)["state"] == "stopping"}
    stopped_first = {name for name, _pid in pids} - {"router", "recorder"}
    assert stopped_first <= finals, stopped_first - finals


def test_killed_process_is_restarted(overrides):
    proc = subprocess.Popen(
        exo_cmd(*set_args(overrides), "up", "--sim", "--no-record"),
        stderr=subprocess.PIPE, text=True,
    )
    reader = StderrLog(proc)
    try:
        reader.wait_for("all processes alive", timeout_s=120)
        pids = dict(started_pids(reader.text))
        realtime = realtime_permitted()
        for name, pid in pids.items():  # the control path on SCHED_FIFO once ready, every thread
            fifo = processes.entry(name).scheduling.realtime and realtime
            expected = {os.SCHED_FIFO if fifo else os.SCHED_OTHER}
            assert wait_for(lambda pid=pid, expected=expected: thread_policies(pid) == expected, 20), name
        if not realtime:  # each control-path process says so once it is ready
            reader.wait_for("real-time scheduling refused", timeout_s=60)
        assert ("real-time scheduling refused" in reader.text) is not realtime
        victim = "phase" if "phase" in pids else "router"
        os.kill(pids[victim], signal.SIGKILL)
        reader.wait_for(f'event="process started" process={victim} ', count=2, timeout_s=120)
        log = reader.text
        assert re.search(rf'event="process exited, restarting" process={victim} exit_code=-9', log), log[-3000:]
        new_pid = [p for n, p in started_pids(log) if n == victim][-1]
        assert new_pid != pids[victim]
        time.sleep(1.0)
        assert pid_alive(new_pid)
        bridge_policy = thread_policies(pids["bridge"])  # a restart gets its policy back
        assert wait_for(lambda: thread_policies(new_pid) == bridge_policy, 20)
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=60)
    log = reader.finish()
    assert proc.returncode == 0
    time.sleep(0.2)
    assert [p for _n, p in started_pids(log) if pid_alive(p)] == []


FAILING_IMPORT = """\
import os, sys

class _FailPeriod:  # a test's fault: the period service raises while it starts, while TRIGGER exists
    def find_spec(self, name, path=None, target=None):
        if (name == "services.period.core" and os.environ.get({process_env!r}) == "period"
                and os.path.exists({trigger!r})):
            raise RuntimeError("injected: the period service cannot import its core")
        return None

sys.meta_path.insert(0, _FailPeriod())
"""


@pytest.fixture
def failing_period(tmp_path):
    """An environment in which `exo service period` raises at start-up (a traceback) while the
    returned trigger file exists: a sitecustomize on PYTHONPATH adds an import hook (test-only code)."""
    inject, trigger = tmp_path / "inject", tmp_path / "period-fails"
    inject.mkdir()
    (inject / "sitecustomize.py").write_text(FAILING_IMPORT.format(trigger=str(trigger), process_env=PROCESS_NAME_ENV))
    return dict(os.environ, PYTHONPATH=str(inject)), trigger


def run_logs(overrides) -> Path:
    (run,) = Path(overrides["log.dir"]).glob("exo-up-*")
    return run


@pytest.mark.slow
def test_a_crash_looping_process_stays_down_past_its_budget_and_exo_up_exits_1(overrides, failing_period):
    """Issue 35: a process that keeps failing was restarted forever (every 8 s, a traceback each
    time). Past RESTART_BUDGET exits within RESTART_WINDOW_S it stays down: one error line, a `stop`
    fault, `exo status` not ok (it is missing), and `exo up` exits 1 when it ends. Its traceback goes to
    its log file; the terminal gets one line naming the error, not a traceback per restart."""
    from exo.supervisor import RESTART_BUDGET

    env, trigger = failing_period
    proc = subprocess.Popen(exo_cmd(*set_args(overrides), "up", "--sim", "--no-record"), stderr=subprocess.PIPE,
                            text=True, env=env)
    reader = StderrLog(proc)
    try:
        reader.wait_for("all processes alive", timeout_s=120)
        trigger.touch()  # from now on the period service fails at every start
        pid = [p for name, p in started_pids(reader.text) if name == "period"][-1]
        os.kill(pid, signal.SIGKILL)
        reader.wait_for('event="process given up" process=period', timeout_s=90)
        time.sleep(2.0)
        assert reader.text.count('event="process started" process=period ') == RESTART_BUDGET + 1
        status = subprocess.run(exo_cmd(*set_args(overrides), "status", "--window", "0.5", "--json"),
                                capture_output=True, text=True, timeout=60)
        got = json.loads(status.stdout)
        assert status.returncode == 1 and "period" in got["missing"], got["missing"]
        given_up = [f for f in got["faults"] if f["code"] == "process_given_up" and f["severity"] == "stop"]
        assert given_up and "injected: the period service cannot import its core" in given_up[0]["message"]
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=60)
    text = reader.finish()
    assert proc.returncode == 1, text[-2000:]
    error = "RuntimeError: injected: the period service cannot import its core"
    assert "Traceback" not in text, text[-3000:]
    assert text.count('event="process raised" process=period') == 1, text[-3000:]
    period_log = run_logs(overrides) / "period.log"
    assert f"log={period_log}" in text and f'error="{error}"' in text
    assert period_log.read_text().count(error) == RESTART_BUDGET, "a traceback per failed start, in the file"
    assert 'event="process given up"' in (run_logs(overrides) / "supervisor.log").read_text()


@pytest.mark.slow
def test_a_process_that_fails_at_the_first_start_ends_exo_up_with_its_error_in_one_line(overrides, failing_period):
    env, trigger = failing_period
    trigger.touch()
    done = subprocess.run(exo_cmd(*set_args({**overrides, "live.enabled": False}), "up", "--sim", "--no-record"),
                          capture_output=True, text=True, timeout=180, env=env)
    assert done.returncode == 1, done.stderr[-3000:]
    assert "Traceback" not in done.stderr, done.stderr[-3000:]
    failed = [line for line in done.stderr.splitlines() if 'event="process failed to start" process=period' in line]
    assert len(failed) == 1 and "error=\"RuntimeError: injected" in failed[0], done.stderr[-3000:]
    assert "Traceback (most recent call last):" in (run_logs(overrides) / "period.log").read_text()
    assert not [p for _n, p in started_pids(done.stderr) if pid_alive(p)]
