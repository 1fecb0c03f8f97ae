"""Process scheduling (exo/scheduling.py) applied to real child processes, as `exo up` does."""

import os
import subprocess
import sys

import pytest
from helpers.sched import rt_permitted, thread_policies

from exo import scheduling


def spawn(sched: scheduling.Scheduling, rt_priority: int) -> subprocess.Popen:
    # Threads started after exec must inherit the policy (Zenoh's runtime threads do the same).
    code = "import threading, time; [threading.Thread(target=time.sleep, args=(5,)).start() for _ in range(3)]"
    return subprocess.Popen([sys.executable, "-c", code], preexec_fn=lambda: scheduling.apply(sched, rt_priority))


@pytest.mark.skipif(sys.platform != "linux", reason="Linux scheduling API")
def test_control_path_runs_fifo_with_a_cpu_time_guard_where_permitted():
    proc = spawn(scheduling.for_process("trajectory"), 20)
    try:
        if not rt_permitted():
            assert scheduling.policy_of(proc.pid) == "normal"  # refused: nice levels only, still starts
            return
        assert scheduling.policy_of(proc.pid) == "fifo:20"
        import time

        time.sleep(0.3)  # the threads exist
        assert thread_policies(proc.pid) == {os.SCHED_FIFO}
        with open(f"/proc/{proc.pid}/limits") as f:
            line = next(ln for ln in f if ln.startswith("Max realtime timeout"))
        assert line.split()[3:5] == [str(scheduling.RTTIME_SOFT_US), str(scheduling.RTTIME_HARD_US)]
    finally:
        proc.kill()
        proc.wait()


@pytest.mark.parametrize(("name", "rt_priority"), [("recorder", 20), ("period", 20), ("bridge", 0)])
def test_other_processes_and_priority_zero_stay_normal(name, rt_priority):
    proc = spawn(scheduling.for_process(name), rt_priority)
    try:
        assert scheduling.policy_of(proc.pid) == "normal"
        assert os.getpriority(os.PRIO_PROCESS, proc.pid) - os.nice(0) in (scheduling.for_process(name).nice, 0)
    finally:
        proc.kill()
        proc.wait()


def test_every_managed_process_has_an_entry():
    from exo.supervisor import process_specs
    from shared.config import load_config

    names = {s.name for s in process_specs(load_config(environ={}), sim=True, record="x.mcap")}
    assert names <= set(scheduling.SCHEDULING)
    assert {n for n, s in scheduling.SCHEDULING.items() if s.realtime} == {"router", "bridge", "phase",
                                                                           "trajectory", "sim"}
