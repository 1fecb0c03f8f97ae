"""Two real processes exchange typed messages through a real router on loopback."""

import subprocess
import sys
import threading
import time
from pathlib import Path

from conftest import wait_for

from shared import keys
from shared.config import load_config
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


def test_inbox_hands_messages_to_the_readers_thread_in_order_and_counts_what_the_ring_dropped(router, cfg):
    with Node("sender", cfg) as sender, Node("receiver", cfg) as receiver:
        inbox = receiver.inbox(keys.GAIT_PERIOD, capacity=3)
        pub = sender.publisher(keys.GAIT_PERIOD)
        raw = sender.session.declare_publisher(keys.GAIT_PERIOD)
        assert pub.wait_matched(5)
        for i in range(8):
            pub.put(period_s=1.0 + i / 10, std_s=0.05, prior_s=1.0, prior_std_s=0.05, speed_m_s=0.5)
            if i == 0:
                assert [msg.seq for _, msg in inbox.take()] == [0]
        time.sleep(0.3)  # nobody read meanwhile: the ring kept the newest 3 of seq 1..7
        taken = [msg.seq for _ in range(3) for _, msg in inbox.take()]
        assert taken == [5, 6, 7]
        assert receiver.counters[f"lost:{keys.GAIT_PERIOD}"] == 4
        raw.put(b"{not json")
        pub.put(period_s=2.0, std_s=0.05, prior_s=1.0, prior_std_s=0.05, speed_m_s=0.5)
        assert [(key, msg.period_s) for key, msg in inbox.take()] == []  # the malformed one: dropped, counted
        assert receiver.counters[f"malformed:{keys.GAIT_PERIOD}"] == 1
        assert [msg.seq for _, msg in inbox.take()] == [8]
        with Node("sender", cfg) as restarted:  # same source, seq from 0 again: a restart, not a loss
            again = restarted.publisher(keys.GAIT_PERIOD)
            assert again.wait_matched(5)
            again.put(period_s=2.0, std_s=0.05, prior_s=1.0, prior_std_s=0.05, speed_m_s=0.5)
            assert [msg.seq for _, msg in inbox.take()] == [0]
        assert receiver.counters[f"lost:{keys.GAIT_PERIOD}"] == 4


def test_inbox_newest_only_reduces_a_backlog_to_the_newest_message_per_key(router, cfg):
    with Node("sender", cfg) as sender, Node("receiver", cfg) as receiver:
        inbox = receiver.inbox(keys.ALL_JOINT_STATES)
        pubs = {j: sender.publisher(keys.joint_state("left", j)) for j in ("knee_flexion", "hip_flexion")}
        assert all(p.wait_matched(5) for p in pubs.values())
        for i in range(5):
            for joint, pub in pubs.items():
                pub.put(leg="left", joint=joint, position_rad=i / 10, velocity_rad_s=0.0)
        time.sleep(0.3)
        newest = inbox.take(newest_only=True)
        assert sorted((key, msg.position_rad) for key, msg in newest) == [
            (keys.joint_state("left", "hip_flexion"), 0.4), (keys.joint_state("left", "knee_flexion"), 0.4)]


def test_a_reader_waiting_in_an_inbox_returns_when_its_session_closes(router, cfg):
    from shared.node import InboxClosedError

    ended = threading.Event()
    with Node("receiver", cfg) as receiver:
        inbox = receiver.inbox(keys.GAIT_PERIOD)

        def read() -> None:
            try:
                inbox.take()
            except InboxClosedError:
                ended.set()

        reader = threading.Thread(target=read, daemon=True)
        reader.start()
        time.sleep(0.2)
        assert not ended.is_set()
    reader.join(5)
    assert ended.is_set()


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


def test_the_final_health_is_the_last_and_counts_every_health_before_it(router, overrides):
    """A periodic health in flight when the node closes goes out before the final one, not after
    it: the recorder checks a recording against the final counters (test_nothing_lost)."""
    cfg = load_config(overrides={**overrides, "rates.health_hz": 50.0}, environ={})
    received: list[Health] = []
    in_flight, release = threading.Event(), threading.Event()
    with Node("watcher", cfg) as watcher, Node("slowhealth", cfg) as node:
        watcher.subscribe(keys.health("slowhealth"), lambda m, k: received.append(m))

        def slow_extra() -> dict:
            # Runs after the counters were read: this periodic health is now between read and put.
            if node.state != "stopping" and not in_flight.is_set():
                in_flight.set()
                release.wait(0.3)
            return {}

        node.health_extra.append(slow_extra)
        node.start_health()
        assert in_flight.wait(5), "no periodic health started"
        node.close()
        release.set()
        assert wait_for(lambda: received and received[-1].state == "stopping")
    final = received[-1]
    assert final.seq == max(m.seq for m in received)
    assert final.counters.get(f"pub:{keys.health('slowhealth')}") == final.seq == len(received) - 1
