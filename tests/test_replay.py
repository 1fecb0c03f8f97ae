"""Replay: a recording of real publisher processes is replayed into a router while a second recorder
records; key set, message counts and payloads come out the same."""

from __future__ import annotations

import collections
import signal
import time

from conftest import run_exo, set_args
from helpers.recording import Alive, series, start_publisher, start_recorder

from recorder.reader import read_all
from shared import keys


def _record(overrides, out, alive, *publishers: str, seconds: float = 1.5):
    rec = start_recorder(overrides, out)
    try:
        assert alive.wait("recorder")
        pubs = [start_publisher(overrides["zenoh.connect"][0], name, seconds) for name in publishers]
        assert [p.wait(30) for p in pubs] == [0] * len(pubs)
        time.sleep(0.5)
    finally:
        rec.send_signal(signal.SIGTERM)
        _, err = rec.communicate(timeout=30)
    assert rec.returncode == 0, err[-2000:]
    assert alive.wait_gone("recorder")


def _by_key(path):
    messages, _ = read_all(path)
    out = collections.defaultdict(list)
    for m in messages:
        out[m.key].append(m.data)
    return out


def test_replay_reproduces_key_set_and_counts(router, overrides, tmp_path):
    alive = Alive(router)
    first, second = tmp_path / "first.mcap", tmp_path / "second.mcap"
    _record(overrides, first, alive, "pubA", "pubB")

    rec = start_recorder(overrides, second)
    try:
        assert alive.wait("recorder")
        done = run_exo(*set_args(overrides), "replay", str(first), "--rate", "3")
        assert done.returncode == 0, done.stderr[-2000:]
        time.sleep(0.5)
    finally:
        rec.send_signal(signal.SIGTERM)
        rec.communicate(timeout=30)
    assert series(second) == [second]

    original, replayed = _by_key(first), _by_key(second)
    # Live traffic of the second run besides the replay: the replayer's and this recorder's health.
    own = {keys.health("replay"), keys.health("recorder")}
    assert set(replayed) - set(original) <= own
    compared = set(original) - own
    assert keys.joint_state("right", "hip_abduction") in compared and keys.CAN_RX in compared
    assert {k: len(original[k]) for k in compared} == {k: len(replayed[k]) for k in compared}
    # Verbatim payloads, in their original order per key.
    for key in compared:
        assert replayed[key] == original[key], key
    assert f"replayed {sum(len(original[k]) for k in original)} messages" in done.stdout


def test_replay_filters_keys(router, overrides, tmp_path):
    alive = Alive(router)
    first, second = tmp_path / "first.mcap", tmp_path / "second.mcap"
    _record(overrides, first, alive, "pubC", seconds=0.5)
    rec = start_recorder(overrides, second)
    try:
        assert alive.wait("recorder")
        done = run_exo(*set_args(overrides), "replay", str(first), "--rate", "0", "--keys", "exo/gait/*/phase")
        assert done.returncode == 0, done.stderr[-2000:]
        time.sleep(0.5)
    finally:
        rec.send_signal(signal.SIGTERM)
        rec.communicate(timeout=30)
    original, replayed = _by_key(first), _by_key(second)
    phases = {keys.gait_phase(leg) for leg in keys.LEGS}
    assert set(replayed) - {keys.health("replay"), keys.health("recorder")} == phases
    assert all(replayed[k] == original[k] for k in phases)
