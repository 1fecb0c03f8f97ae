"""Nothing lost from the recording (docs/recording.md, "Nothing lost"), with real processes: a recorder
killed with SIGKILL and restarted fetches what it missed from the publishers' caches (no `seq` gap
within the cache horizon, the gap reported exactly beyond it), and a disk that fails for 5 s loses
nothing: the buffered messages land in the next file, in receive order."""

from __future__ import annotations

import calendar
import collections
import json
import re
import resource
import signal
import subprocess
import time
from pathlib import Path

import pytest
from conftest import exo_cmd, set_args, wait_for
from helpers.can_rig import free_udp_port
from helpers.recording import Alive, expected_counts, last_health, series, start_publisher, start_recorder
from helpers.stderr_log import StderrLog

from recorder.reader import read_all, read_series, scan, wall_minus_monotonic_ns
from recorder.report import load_recording, summarize
from shared import keys
from shared.config import load_config
from shared.messages import Fault, Health
from shared.node import Node

STARTED = re.compile(r'event="process started" process=(\w+) pid=(\d+)')
JOINT_KEYS = [k(*lj) for lj in keys.ALL_JOINTS for k in (keys.joint_state, keys.joint_setpoint)]


def _seqs(paths: list[Path], key: str) -> list[int]:
    messages, _check = read_series(paths)
    return sorted(json.loads(m.data)["seq"] for m in messages if m.key == key)


@pytest.mark.slow
def test_killed_recorder_leaves_no_gap_in_the_joint_streams_of_exo_up(overrides, tmp_path):
    # A horizon above the restart time on a loaded 2-core machine (measured 1-13 s).
    overrides = {**overrides, "can.options.port": free_udp_port(), "live.enabled": False, "record.cache_s": 20.0}
    out = tmp_path / "walk.mcap"
    up = subprocess.Popen(exo_cmd(*set_args(overrides), "up", "--sim", "--record", str(out)),
                          stderr=subprocess.PIPE, text=True)
    log = StderrLog(up)
    setpoints: collections.Counter[str] = collections.Counter()
    try:
        log.wait_for("all processes alive", timeout_s=180)
        with Node("observer", load_config(overrides=overrides, environ={})) as node:
            node.subscribe(keys.ALL_JOINT_SETPOINTS, lambda _m, k: setpoints.update([k]))
            assert wait_for(lambda: len(setpoints) == 6 and min(setpoints.values()) > 200, 90), setpoints
        recorder_pid = int(dict(STARTED.findall(log.text))["recorder"])
        subprocess.run(["kill", "-9", str(recorder_pid)], check=True)
        log.wait_for('event="process started" process=recorder', count=2, timeout_s=60)
        log.wait_for("history fetched", count=2, timeout_s=120)
        time.sleep(2.0)  # the new recorder records live for a while
    finally:
        up.send_signal(signal.SIGINT)
        up.wait(120)
    assert up.returncode == 0, log.text[-3000:]

    paths = series(out)
    assert [p.name for p in paths] == ["walk.mcap", "walk-001.mcap"], paths
    # What the caches must cover: from the last message the killed recorder got to disk to the end of
    # its successor's history fetch (before its first health message).
    state = keys.joint_state("left", "knee_flexion")
    last_written = max(json.loads(m.data)["stamp_ns"] for ch, m in scan(paths[0]) if ch.topic == state)
    fetched = re.findall(r'^(\S+) .*event="history fetched"', log.text, re.M)[-1]
    fetched_s = calendar.timegm(time.strptime(fetched[:19], "%Y-%m-%dT%H:%M:%S")) + float(fetched[19:23])
    down_s = fetched_s - (last_written + wall_minus_monotonic_ns(read_all(paths[0])[1])) / 1e9
    if down_s > 0.9 * overrides["record.cache_s"]:
        # Beyond the caches' horizon (a loaded machine: the killed recorder had fallen behind its
        # queue by more than the caches keep): the design then guarantees the gap is reported exactly,
        # and that is asserted instead of its absence (issue 38: a skip is not a pass).
        _assert_gaps_reported_exactly(paths)
        return
    rec = load_recording(paths)
    summary = summarize(rec)
    gaps = collections.defaultdict(list)
    for gap in summary["seq_gaps"]:
        gaps[gap["key"]].append(gap)
    for key in JOINT_KEYS:
        assert summary["keys"][key]["messages"] > 200, key
        assert not gaps[key], f"{key}: {gaps[key]} missing after the recorder's restart"
    # The restarted recorder fetched what its predecessor had already written too (counted once) ...
    assert sum(summary["keys"][k]["copies"] for k in JOINT_KEYS) > 0
    # ... and the report does see a gap where there is one: health is not cached.
    assert gaps[keys.health("router")], "the recorder was down for a while: uncached health must show a gap"


def _assert_gaps_reported_exactly(paths: list[Path]) -> None:
    """Per joint stream: what is recorded and what the seq check reports missing are disjoint and make
    up every seq from the first recorded to the last, each recorded once."""
    _messages, check = read_series(paths)
    for key in JOINT_KEYS:
        seqs = _seqs(paths, key)
        missing = {s for g in check.gaps if g.key == key for s in range(g.first, g.last + 1)}
        assert seqs and not missing & set(seqs), key
        assert sorted(missing | set(seqs)) == list(range(seqs[0], seqs[-1] + 1)), key
        assert len(seqs) == len(set(seqs)), f"{key}: copies are counted once"


@pytest.mark.slow
def test_a_restart_beyond_the_cache_horizon_leaves_a_gap_that_is_reported_exactly(router, overrides, tmp_path):
    out = tmp_path / "short.mcap"
    alive, cache_s, rate_hz = Alive(router), 0.25, 200.0
    rec = start_recorder(overrides, out)
    try:
        assert alive.wait("recorder")
        pub = start_publisher(overrides["zenoh.connect"][0], "pubH", 10.0, rate_hz, cache_s=cache_s)
        time.sleep(2.5)
        rec.send_signal(signal.SIGKILL)
        rec.wait(10)
        assert alive.wait_gone("recorder")
        time.sleep(4.0)  # dead for far longer than the 0.25 s the publisher keeps
        rec = start_recorder(overrides, out)
        assert alive.wait("recorder")
        assert pub.wait(60) == 0
        time.sleep(0.5)
    finally:
        rec.send_signal(signal.SIGTERM)
        rec.communicate(timeout=30)
    paths = series(out)
    assert len(paths) == 2, paths
    sent = expected_counts(last_health(paths, "pubH"))
    _messages, check = read_series(paths)
    second = [json.loads(m.data) for ch, m in scan(paths[1]) if ch.topic == keys.health("recorder")]
    subscribed_ns = min(h["stamp_ns"] for h in second)  # its first health: after it subscribed
    for leg, joint in keys.ALL_JOINTS:
        key = keys.joint_state(leg, joint)
        seqs = _seqs(paths, key)
        gaps = [g for g in check.gaps if g.key == key]
        missing = {s for g in gaps for s in range(g.first, g.last + 1)}
        assert gaps and len(gaps) == 1, f"{key}: one gap expected, got {gaps}"
        # Exactly: what is recorded and what is reported missing are disjoint and make up every seq sent.
        assert not missing & set(seqs) and sorted(missing | set(seqs)) == list(range(sent[key]))
        assert len(seqs) == len(set(seqs)), "copies are counted once"
        # The restarted recorder began with the publisher's cache: samples from before it subscribed.
        early = [json.loads(m.data) for ch, m in scan(paths[1]) if ch.topic == key]
        assert sum(1 for b in early if b["stamp_ns"] < subscribed_ns) >= 0.5 * cache_s * rate_hz


def test_a_disk_full_for_5_s_loses_nothing_and_the_buffer_lands_in_the_next_file_in_order(router, overrides,
                                                                                            tmp_path):
    """A real write failure: the recorder's file-size limit (RLIMIT_FSIZE, as the drills set it) lowered
    to 1 byte for 5 s: every write and every new file fails with EFBIG (a full disk), then works."""
    out = tmp_path / "full.mcap"
    faults: list[Fault] = []
    healths: list[Health] = []
    router.subscribe(keys.FAULT, lambda m, _k: faults.append(m))
    router.subscribe(keys.health("recorder"), lambda m, _k: healths.append(m))
    alive = Alive(router)
    rec = start_recorder(overrides, out, "record.chunk_size_kb=16")
    try:
        assert alive.wait("recorder")
        pub = start_publisher(overrides["zenoh.connect"][0], "pubF", 9.0)
        time.sleep(1.5)
        _soft, hard = resource.prlimit(rec.pid, resource.RLIMIT_FSIZE)
        resource.prlimit(rec.pid, resource.RLIMIT_FSIZE, (1, hard))
        t_full = time.time_ns()
        assert wait_for(lambda: any(f.code == "record_write_failed" and f.active for f in faults), 20)
        time.sleep(5.0)
        t_lifted = time.time_ns()
        resource.prlimit(rec.pid, resource.RLIMIT_FSIZE, (hard, hard))
        assert wait_for(lambda: any(f.code == "record_write_failed" and not f.active for f in faults), 20)
        assert pub.wait(60) == 0
        time.sleep(0.5)
    finally:
        rec.send_signal(signal.SIGTERM)
        _, err = rec.communicate(timeout=30)
    assert rec.returncode == 0, err[-3000:]
    failure = next(f for f in faults if f.code == "record_write_failed")
    assert "File too large" in failure.message and "buffering" in failure.message
    assert healths[-1].counters["lost"] == 0 and healths[-1].counters["drops"] == 0
    assert healths[-1].counters["io_errors"] >= 1
    assert not any(f.code in ("record_lost", "record_drops") for f in faults)

    paths = series(out)
    assert len(paths) == 2, paths
    sent = expected_counts(last_health(paths, "pubF"))
    messages, check = read_series(paths)
    counts = collections.Counter(m.key for m in messages)
    for key, n in sent.items():
        assert counts[key] == n, f"{key}: {counts[key]} recorded of {n} sent"
    assert not [g for g in check.gaps if g.key.startswith("exo/joint/") or "pubF" in g.key]
    # Receive order: per key, the files one after the other never go back in time; and the next file
    # holds what was received while the disk was full.
    by_key: dict[str, list[int]] = collections.defaultdict(list)
    for path in paths:
        for ch, m in scan(path):
            by_key[ch.topic].append(m.log_time)
    for key, times in by_key.items():
        assert times == sorted(times), f"{key}: out of receive order across the files"
    assert any(t_full < m.log_time < t_lifted for _ch, m in scan(paths[1])), (
        "the messages received during the outage are in the next file")
    assert not any(m.log_time > t_lifted for _ch, m in scan(paths[0]))
