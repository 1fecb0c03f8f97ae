"""Two real processes exchange typed messages through a real router on loopback."""

import subprocess
import sys
import threading
import time
from pathlib import Path

from conftest import wait_for

from shared import keys
from shared.messages import GaitPeriod, Health
from shared.node import Node

ECHO = Path(__file__).parent / "helpers" / "echo_node.py"




def test_typed_messages_between_processes_and_malformed_payloads_dropped(router, cfg):
    endpoint = cfg.zenoh.connect[0]
    child = subprocess.Popen([sys.executable, str(ECHO), endpoint, "30"])
    try:
        with Node("tester", cfg) as node:
            periods: list[GaitPeriod] = []
            healths: list[Health] = []
            node.subscribe(keys.GAIT_PERIOD, lambda m, k: periods.append(m))
            node.subscribe(keys.health("echo"), lambda m, k: healths.append(m))
            alive = set()
            node.session.liveliness().declare_subscriber(
                keys.ALL_ALIVE, lambda s: alive.add(str(s.key_expr)), history=True
            )
            assert wait_for(lambda: keys.alive("echo") in alive), "echo never announced liveliness"
            command = node.publisher(keys.PILOT_COMMAND)
            raw = node.session.declare_publisher(keys.PILOT_COMMAND)
            time.sleep(0.3)
            command.put(mode="walk", speed_m_s=0.5)
            raw.put(b"{not json")
            raw.put(b'{"stamp_ns":1,"source":"x","seq":0,"mode":"fly","speed_m_s":0.5}')
            raw.put(b'{"stamp_ns":1,"source":"x","seq":0,"mode":"walk","speed_m_s":null}')
            command.put(mode="walk", speed_m_s=0.7)
            assert wait_for(lambda: len(periods) >= 2)
            assert [p.speed_m_s for p in periods] == [0.5, 0.7]
            assert all(isinstance(p, GaitPeriod) and p.source == "echo" for p in periods)
            assert [p.seq for p in periods] == [0, 1]

            def counted():
                return healths and healths[-1].counters.get(f"malformed:{keys.PILOT_COMMAND}") == 3

            assert wait_for(counted), healths[-1].counters if healths else "no health"
            assert healths[-1].counters[f"rx:{keys.PILOT_COMMAND}"] == 2
            assert child.poll() is None, "a malformed payload killed the service"
    finally:
        child.terminate()
        assert child.wait(10) == 0


def test_worker_keeps_callbacks_short_and_drops_oldest_when_full(router, cfg):
    with Node("tester", cfg) as node:
        from shared.node import Worker

        release = threading.Event()
        done: list[int] = []
        worker = Worker(node, "slow", maxsize=2)
        worker.submit(lambda: release.wait(5))
        time.sleep(0.05)
        for i in range(5):
            worker.submit(done.append, i)
        release.set()
        assert wait_for(lambda: len(done) == 2)
        assert done == [3, 4]
        assert node.counters["dropped:slow"] == 3
        worker.stop()


def test_start_up_objects_are_frozen_out_of_the_collector_when_the_process_is_ready(router, cfg):
    import gc

    gc.unfreeze()
    with Node("gc-probe", cfg) as node:
        models = [[float(i)] for i in range(10_000)]  # stands in for what start-up loaded
        node.run_until_stopped(0.01)
        try:
            assert gc.get_freeze_count() >= len(models)
            assert not any(obj is models for obj in gc.get_objects())  # a full collection skips them
        finally:
            gc.unfreeze()
