"""Process scheduling (shared/scheduling.py) in real processes: real-time once ready, every thread."""

import os
import subprocess
import sys

import pytest
from helpers.sched import thread_policies

from shared import processes, scheduling
from shared.config import PROJECT_ROOT
from shared.scheduling import realtime_permitted

# A child that starts threads (as Zenoh and the worker do), turns real-time like a ready process, then
# starts one more; it prints the policy and stays up for inspection.
CHILD = """
import sys, threading, time
from shared import scheduling
from shared.config import PROJECT_ROOT
threads = [threading.Thread(target=time.sleep, args=(5,), daemon=True) for _ in range(3)]
[t.start() for t in threads]
policy = scheduling.enter_realtime(sys.argv[1], int(sys.argv[2]))
threading.Thread(target=time.sleep, args=(5,), daemon=True).start()
print(policy, flush=True)
time.sleep(5)
"""


def run_child(name: str, rt_priority: int) -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen([sys.executable, "-c", CHILD, name, str(rt_priority)], stdout=subprocess.PIPE,
                            text=True, preexec_fn=lambda: scheduling.apply_nice(name), cwd=PROJECT_ROOT)
    return proc, proc.stdout.readline().strip()


@pytest.mark.skipif(sys.platform != "linux", reason="Linux scheduling API")
def test_control_path_process_turns_fifo_with_a_cpu_time_guard_where_permitted():
    proc, policy = run_child("trajectory", 20)
    try:
        if not realtime_permitted():
            assert policy.startswith("refused")  # nice level only, the process keeps running
            assert thread_policies(proc.pid) == {os.SCHED_OTHER}
            return
        assert policy == "fifo:20"
        assert thread_policies(proc.pid) == {os.SCHED_FIFO}  # the old threads and the new one
        assert os.sched_getparam(proc.pid).sched_priority == 20
        with open(f"/proc/{proc.pid}/limits") as f:
            line = next(ln for ln in f if ln.startswith("Max realtime timeout"))
        assert line.split()[3:5] == [str(scheduling.RTTIME_SOFT_US), str(scheduling.RTTIME_HARD_US)]
    finally:
        proc.kill()
        proc.wait()


@pytest.mark.parametrize(("name", "rt_priority"), [("recorder", 20), ("period", 20), ("bridge", 0)])
def test_other_processes_and_priority_zero_stay_normal(name, rt_priority):
    proc, policy = run_child(name, rt_priority)
    try:
        assert policy == "normal" and thread_policies(proc.pid) == {os.SCHED_OTHER}
        assert os.getpriority(os.PRIO_PROCESS, proc.pid) - os.nice(0) in (scheduling.for_process(name).nice, 0)
    finally:
        proc.kill()
        proc.wait()


def test_the_policies_are_the_process_tables():
    """One table (shared/processes.py): the processes look their policy up by name, the control path is
    real-time, a name the table lacks is normal."""
    assert {n: scheduling.for_process(n) for n in (p.name for p in processes.PROCESSES)} == {
        p.name: p.scheduling for p in processes.PROCESSES}
    assert {p.name for p in processes.PROCESSES if p.scheduling.realtime} == {"router", "bridge", "phase",
                                                                             "trajectory", "sim"}
    assert scheduling.for_process("a test's own node") == scheduling.Scheduling()


@pytest.mark.skipif(sys.platform != "linux", reason="Linux scheduling API")
@pytest.mark.parametrize(("argv", "priority"), [(["pilot", "command", "--mode", "estop"], 21),
                                                (["pilot", "command", "--mode", "stand"], 19),
                                                (["pilot", "console"], None)])
def test_the_pilots_one_shot_commands_start_real_time_around_the_control_path(argv, priority, port):
    """The e-stop one step ahead of the control path (20), the pilot's other commands one step behind
    it, ahead of normal jobs (a `stand` waited seconds behind them, issue 35); the console is normal."""
    import time

    from conftest import exo_cmd, overrides_for_port, set_args

    proc = subprocess.Popen(exo_cmd(*set_args(overrides_for_port(port)), *argv), stdin=subprocess.PIPE,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=PROJECT_ROOT)
    try:
        time.sleep(0.8)  # no router on this port: it waits for one, 1.5 s
        if priority is None or not realtime_permitted():
            assert thread_policies(proc.pid) == {os.SCHED_OTHER}
        else:
            assert thread_policies(proc.pid) == {os.SCHED_FIFO}
            assert os.sched_getparam(proc.pid).sched_priority == priority
    finally:
        proc.kill()
        proc.wait()
