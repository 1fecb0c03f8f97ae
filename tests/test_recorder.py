"""The recorder as it runs: a real `exo record` process, real publisher processes, a real router,
MCAP files read back with the mcap reader."""

from __future__ import annotations

import json
import os
import resource
import signal
import time

import jsonschema
import msgspec
import pytest
from conftest import run_exo, set_args
from helpers.recording import (
    Alive,
    counts_by_key,
    expected_counts,
    last_health,
    series,
    start_publisher,
    start_recorder,
    wait_for,
)
from mcap.exceptions import McapError
from mcap.reader import make_reader

from recorder.reader import channel_schema, read_all, scan, wall_minus_monotonic_ns
from shared import keys
from shared.messages import Fault, Health


def test_recorded_run_matches_publisher_counters_and_every_message_its_schema(router, overrides, tmp_path):
    out = tmp_path / "run.mcap"
    healths: list[Health] = []
    router.subscribe(keys.health("recorder"), lambda m, _k: healths.append(m))
    alive = Alive(router)
    # Small chunks and files, so that this short run exercises chunking and rotation.
    rec = start_recorder(overrides, out, "record.chunk_size_kb=16", "record.rotate_size_mb=0.12")
    try:
        assert alive.wait("recorder"), "recorder never announced liveliness"
        pubs = [start_publisher(overrides["zenoh.connect"][0], name, 2.0) for name in ("pubA", "pubB")]
        assert [p.wait(30) for p in pubs] == [0, 0]
        time.sleep(0.5)  # the last samples are in flight
    finally:
        rec.send_signal(signal.SIGTERM)
        _, err = rec.communicate(timeout=30)
    assert rec.returncode == 0, err[-3000:]

    paths = series(out)
    assert len(paths) >= 2, f"expected rotation into several files, got {paths}"
    assert paths[1].name == "run-001.mcap"
    counts = counts_by_key(paths)
    expected = {name: expected_counts(last_health(paths, name)) for name in ("pubA", "pubB")}
    own = {name: {keys.health(name), f"exo/debug/{name}"} for name in expected}
    for name, sent in expected.items():  # keys of one publisher
        assert own[name] <= set(sent)
        assert {k: counts[k] for k in own[name]} == {k: sent[k] for k in own[name]}
    shared_keys = (set(expected["pubA"]) | set(expected["pubB"])) - own["pubA"] - own["pubB"]
    totals = {k: expected["pubA"].get(k, 0) + expected["pubB"].get(k, 0) for k in shared_keys}
    assert totals == {k: counts[k] for k in shared_keys}
    assert len([k for k in shared_keys if k.startswith("exo/joint/")]) == 6 and keys.CAN_RX in shared_keys
    assert set(counts) == shared_keys | own["pubA"] | own["pubB"] | {keys.health("recorder")}

    # Every file is finished (summary + footer), compressed, carries metadata and the config file.
    total_messages = 0
    for path in paths:
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            assert summary is not None and summary.statistics.message_count > 0
            assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
            total_messages += summary.statistics.message_count
            meta = {m.name: m.metadata for m in reader.iter_metadata()}
            assert {s.name for s in summary.schemas.values()} >= {"exo.JointState", "exo.CanFrames", "exo.Health"}
            assert meta["software"]["version"] and len(meta["software"]["git_commit"]) >= 7
            assert json.loads(meta["config"]["json"])["record"]["chunk_size_kb"] == 16
            assert set(meta["models"]) == {"phase", "period", "trajectory"}
            assert int(meta["recording"]["wall_minus_monotonic_ns"]) > 0
            assert "default_config.toml" in {a.name for a in reader.iter_attachments()}

    # Every message: verbatim JSON that validates against its channel's JSON Schema, times and seq
    # in the MCAP record match the message's own header, log time is the wall clock of reception.
    for path in paths:
        messages, found = read_all(path)
        offset = wall_minus_monotonic_ns(found)
        validators = {}
        by_topic = {c.topic: c for c in found.channels.values()}
        for m in messages:
            channel = by_topic[m.key]
            schema = channel_schema(found, channel)
            if m.key == keys.PILOT_COMMAND:  # only malformed ones were sent: kept, on a marked channel
                assert channel.metadata == {"malformed": "true"} and "type" not in schema
                continue
            assert schema.get("type") == "object" or m.key.startswith("exo/debug/")
            validator = validators.get(m.key) or validators.setdefault(m.key, jsonschema.Draft202012Validator(schema))
            body = json.loads(m.data)
            validator.validate(body)
            if not m.key.startswith("exo/debug/"):
                assert (m.publish_time_ns, m.sequence) == (body["stamp_ns"], body["seq"])
                assert 0 <= m.log_time_ns - (body["stamp_ns"] + offset) < 2e9

    assert wait_for(lambda: healths and healths[-1].state == "stopping")
    final = healths[-1].counters
    assert final["written"] == total_messages and final["files"] == len(paths)
    assert final["drops"] == 0 and final["lost"] == 0 and final["gaps"] == 0
    assert final["outside_contract"] == counts["exo/debug/pubA"] + counts["exo/debug/pubB"]
    assert final["malformed"] == counts[keys.PILOT_COMMAND] > 0


def test_a_recorder_behind_when_told_to_stop_still_records_the_last_words(router, overrides, tmp_path):
    """Issue 38: a recorder 1.3 s behind on a loaded machine, stopped by `exo up` after the other
    processes, finished its file before their last messages (the holds, every final health) reached
    it. Here it is frozen (SIGSTOP) while a publisher sends its last second and stops, then resumed
    and told to stop at once: it waits for the publisher's final health, and every message is there."""
    out = tmp_path / "late.mcap"
    alive = Alive(router)
    rec = start_recorder(overrides, out)
    try:
        assert alive.wait("recorder")
        pub = start_publisher(overrides["zenoh.connect"][0], "pubL", 1.5)
        assert wait_for(lambda: "pubL" in alive.names, 20)
        time.sleep(0.5)
        rec.send_signal(signal.SIGSTOP)  # behind from here on
        assert pub.wait(30) == 0
        assert wait_for(lambda: "pubL" not in alive.names, 20)
        rec.send_signal(signal.SIGCONT)
        rec.send_signal(signal.SIGTERM)
        _, err = rec.communicate(timeout=60)
    finally:
        if rec.poll() is None:
            rec.send_signal(signal.SIGCONT)
            rec.kill()
            rec.communicate()
    assert rec.returncode == 0, err[-3000:]
    final = last_health([out], "pubL")
    assert final.get("state") == "stopping", "the publisher's last words were not recorded"
    sent = expected_counts(final)
    counts = counts_by_key([out])
    assert {k: counts[k] for k in sent} == sent
    assert "without the last words" not in err


def test_sigkill_leaves_a_readable_file_and_recover_salvages_it(router, overrides, tmp_path):
    out = tmp_path / "crash.mcap"
    alive = Alive(router)
    rec = start_recorder(overrides, out)
    pub = None
    try:
        assert alive.wait("recorder")
        pub = start_publisher(overrides["zenoh.connect"][0], "pubK", 4.0)
        time.sleep(2.5)
        rec.send_signal(signal.SIGKILL)
        rec.wait(10)
    finally:
        rec.kill()
        rec.communicate()
        if pub is not None:
            assert pub.wait(30) == 0, "the publisher must keep running when the recorder dies"

    with open(out, "rb") as f, pytest.raises(McapError):
        make_reader(f).get_summary()  # no footer: the crash really cut the file short
    messages, found = read_all(out)
    assert not found.complete
    per_key = {m.key for m in messages}
    assert keys.joint_state("left", "knee_flexion") in per_key and keys.CAN_RX in per_key
    assert len(messages) > 1000, "the chunks flushed every second must survive a SIGKILL"

    fixed = tmp_path / "fixed.mcap"
    done = run_exo(*set_args(overrides), "record", "--recover", str(out), "-o", str(fixed))
    assert done.returncode == 0, done.stderr[-2000:]
    assert f"recovered {len(messages)} messages" in done.stdout
    with open(fixed, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary.statistics.message_count == len(messages)
        assert {c.topic for c in summary.channels.values()} == {c.topic for c in found.channels.values()}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert meta["recovered"]["complete"] == "false" and "software" in meta
        assert [a.name for a in reader.iter_attachments()] == ["default_config.toml"]
        recovered = [(m.log_time, m.data) for _s, _c, m in reader.iter_messages(log_time_order=False)]
    assert sorted(recovered) == sorted((m.log_time_ns, m.data) for m in messages)


def _faults(router) -> list[Fault]:
    found: list[Fault] = []
    router.subscribe(keys.FAULT, lambda m, _k: found.append(m))
    return found


def _healths(router) -> list[Health]:
    found: list[Health] = []
    router.subscribe(keys.health("recorder"), lambda m, _k: found.append(m))
    return found


def test_unwritable_directory_is_a_fault_and_the_recorder_keeps_running(router, overrides, tmp_path):
    blocker = tmp_path / "not-a-directory"
    blocker.write_text("a file where the recording directory should be")  # fails even for root
    faults, healths, alive = _faults(router), _healths(router), Alive(router)
    rec = start_recorder(overrides, blocker / "run.mcap")
    try:
        assert alive.wait("recorder"), "the recorder must run without a writable directory"
        pub = start_publisher(overrides["zenoh.connect"][0], "pubU", 1.5)
        assert wait_for(lambda: any(f.code == "record_write_failed" for f in faults))
        fault = next(f for f in faults if f.code == "record_write_failed")
        assert fault.severity == "warning" and fault.service == "recorder" and "not-a-directory" in fault.message
        assert pub.wait(30) == 0
        # Nothing can be written: everything waits in the queue (the buffer), nothing is lost yet.
        assert wait_for(lambda: healths and healths[-1].counters.get("queued", 0) > 500)
        assert healths[-1].state == "degraded" and rec.poll() is None and healths[-1].counters["lost"] == 0
    finally:
        rec.send_signal(signal.SIGTERM)
        _, err = rec.communicate(timeout=30)
    assert rec.returncode == 1, "messages were lost (still buffered at the stop): the exit code says so"
    assert wait_for(lambda: any(f.code == "record_lost" for f in faults))
    assert healths[-1].counters["lost"] > 500
    assert 'event=fault code=record_write_failed' in err and "Not a directory" in err


def test_file_size_limit_is_a_fault_and_every_file_stays_readable(router, overrides, tmp_path):
    """A real write failure: the child's file-size limit (RLIMIT_FSIZE) makes write() fail with EFBIG;
    each time, the recorder goes on in a new file with the chunk that failed: nothing is lost."""
    limit = 96 * 1024

    def limit_file_size() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    out = tmp_path / "full.mcap"
    faults, healths, alive = _faults(router), _healths(router), Alive(router)
    rec = start_recorder(overrides, out, "record.chunk_size_kb=16", preexec_fn=limit_file_size)
    try:
        assert alive.wait("recorder")
        pub = start_publisher(overrides["zenoh.connect"][0], "pubF", 2.5)
        assert wait_for(lambda: any(f.code == "record_write_failed" for f in faults), 20)
        fault = next(f for f in faults if f.code == "record_write_failed")
        assert fault.severity == "warning" and "File too large" in fault.message
        n_before = len(healths)
        assert wait_for(lambda: len(healths) > n_before + 2), "health stopped after the write failure"
        assert rec.poll() is None and pub.wait(30) == 0
    finally:
        rec.send_signal(signal.SIGTERM)
        _, err = rec.communicate(timeout=30)
    assert rec.returncode == 0, err[-3000:]
    paths = series(out)
    assert len(paths) >= 2 and all(os.path.getsize(p) <= limit for p in paths)
    messages, found = read_all(out)
    assert not found.complete and len(messages) > 100
    assert healths[-1].counters["lost"] == 0 and healths[-1].counters["io_errors"] >= 1
    assert "record_write_failed" in err
    # What reached the disk is intact: every message decodes and belongs to a known channel.
    assert all(json.loads(m.data)["source"] == "pubF" for m in messages if m.key.startswith("exo/joint/"))
    assert sum(1 for _ in scan(out)) == len(messages)


def test_writer_rotates_on_time_and_compresses_with_lz4(cfg, tmp_path):
    from recorder.writer import RecordingWriter
    from shared.messages import GaitPeriod, encode

    record = msgspec.structs.replace(cfg.record, compression="lz4", rotate_minutes=0.5 / 60)
    writer = RecordingWriter(tmp_path / "t.mcap", record, {"software": {"version": "x"}}, [])
    writer.open_next()
    for i in range(3):
        msg = GaitPeriod(stamp_ns=i, source="period", seq=i, period_s=1.0, std_s=0.1, prior_s=1.0, prior_std_s=0.1,
                         speed_m_s=1.0)
        if writer.rotate_due():
            writer.rotate()
        writer.write(1_000 + i, keys.GAIT_PERIOD, encode(msg))
        time.sleep(0.6)
    writer.close()
    assert [p.name for p in writer.paths] == ["t.mcap", "t-001.mcap", "t-002.mcap"]
    for i, path in enumerate(writer.paths):
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            assert {c.compression for c in summary.chunk_indexes} == {"lz4"}
            assert [m.sequence for _s, _c, m in reader.iter_messages()] == [i]
            meta = {m.name: m.metadata for m in reader.iter_metadata()}
            assert meta["recording"]["file_index"] == str(i) and meta["recording"]["first_file"] == "t.mcap"


def test_a_series_that_rotated_on_its_last_message_ends_without_an_empty_file(cfg, tmp_path):
    """The recorder rotates right after the message that fills a file; stopped then, the new file
    would hold only the series' metadata (seen once in a rehearsal). It is removed at close, unless
    a note went into it (a loss record); an empty first file (a run that recorded nothing) stays."""
    from recorder.writer import RecordingWriter
    from shared.messages import GaitPeriod, encode

    def period(i: int) -> bytes:
        return encode(GaitPeriod(stamp_ns=i, source="period", seq=i, period_s=1.0, std_s=0.1, prior_s=1.0,
                                 prior_std_s=0.1, speed_m_s=1.0))

    record = msgspec.structs.replace(cfg.record, rotate_minutes=0.2 / 60)
    for noted in (False, True):
        out = tmp_path / f"noted{noted}" / "t.mcap"
        writer = RecordingWriter(out, record, {"software": {"version": "x"}}, [])
        writer.open_next()
        writer.write(1_000, keys.GAIT_PERIOD, period(0))
        time.sleep(0.25)
        assert writer.rotate_due()
        writer.rotate()  # as the recorder does after the message that made the file due
        if noted:
            writer.add_metadata("record_lost", {"exo/gait/period": "3"})
        writer.close()
        names = ["t.mcap", "t-001.mcap"] if noted else ["t.mcap"]
        assert [p.name for p in writer.paths] == names
        assert sorted(p.name for p in out.parent.iterdir()) == sorted(names)
    nothing = RecordingWriter(tmp_path / "nothing" / "t.mcap", record, {}, [])
    nothing.open_next()
    nothing.close()
    assert [p.name for p in nothing.paths] == ["t.mcap"] and nothing.paths[0].exists()


def _write_chunks(writer, channels: int, chunks: int, pack) -> None:
    """`chunks` chunks of one message on each of `channels` channels (a chunk per flush)."""
    schema = writer.register_schema("s", "jsonschema", b"{}")
    ids = [writer.register_channel(f"k{i}", "json", schema) for i in range(channels)]
    for c in range(chunks):
        for i in ids:
            writer.add_message(i, log_time=c * 1000 + i, data=b'{"x":1}', publish_time=c, sequence=c)
        writer.flush()
        pack()


def test_the_writer_keeps_its_chunk_index_packed_and_the_file_is_byte_identical():
    """Issue 23: the mcap Writer's per-chunk index objects were the recorder's slow RSS creep; packed
    into their summary bytes they cost a fraction, and the file does not change by one byte."""
    import io
    import tracemalloc

    from mcap.writer import Writer

    from recorder.writer import _CompactIndexWriter

    class Sink:  # a file that keeps nothing: only the writer's memory is measured
        def __init__(self) -> None:
            self.n = 0

        def write(self, data) -> int:
            self.n += len(data)
            return len(data)

        def tell(self) -> int:
            return self.n

        def flush(self) -> None:
            pass

    def kept(cls, pack: bool, chunks: int = 50) -> float:
        writer = cls(Sink())
        writer.start(profile="", library="t")
        tracemalloc.start()
        before = tracemalloc.get_traced_memory()[0]
        _write_chunks(writer, 60, chunks, writer.pack_chunk_indexes if pack else lambda: None)
        per_chunk = (tracemalloc.get_traced_memory()[0] - before) / chunks
        tracemalloc.stop()
        return per_chunk

    def written(cls, pack: bool, chunks: int = 50) -> bytes:
        stream = io.BytesIO()
        writer = cls(stream)
        writer.start(profile="", library="t")
        _write_chunks(writer, 60, chunks, writer.pack_chunk_indexes if pack else lambda: None)
        writer.finish()
        return stream.getvalue()

    plain, packed = written(Writer, pack=False), written(_CompactIndexWriter, pack=True)
    assert packed == plain
    assert _CompactIndexWriter(io.BytesIO())._indexes is not None, "this mcap version hides its chunk index"
    per_chunk_plain, per_chunk_packed = kept(Writer, pack=False), kept(_CompactIndexWriter, pack=True)
    assert per_chunk_packed < 1500 and per_chunk_plain > 3 * per_chunk_packed, (per_chunk_plain, per_chunk_packed)
    reader = make_reader(io.BytesIO(packed))
    assert len(reader.get_summary().chunk_indexes) == 50
    assert sum(1 for _ in reader.iter_messages()) == 50 * 60


def test_queue_overflow_is_counted_reported_and_accounted(router, overrides, tmp_path):
    """A one-slot queue must overflow: every sample is either written or counted as a drop."""
    out = tmp_path / "tiny.mcap"
    faults, healths, alive = _faults(router), _healths(router), Alive(router)
    publisher_health: list[Health] = []
    router.subscribe(keys.health("pubQ"), lambda m, _k: publisher_health.append(m))
    rec = start_recorder(overrides, out, "record.queue_size=1")
    try:
        assert alive.wait("recorder")
        pub = start_publisher(overrides["zenoh.connect"][0], "pubQ", 1.0)
        assert pub.wait(30) == 0
        assert wait_for(lambda: any(f.code == "record_drops" for f in faults))
        time.sleep(0.5)
    finally:
        rec.send_signal(signal.SIGTERM)
        _, err = rec.communicate(timeout=30)
    assert rec.returncode == 1, "drops: the exit code says so"
    fault = next(f for f in faults if f.code == "record_drops")
    assert fault.severity == "warning" and "queue full" in fault.message and "record_drops" in err
    assert wait_for(lambda: healths and healths[-1].state == "stopping")
    assert wait_for(lambda: publisher_health and publisher_health[-1].state == "stopping")
    final = healths[-1].counters
    counts = counts_by_key([out])
    assert final["drops"] > 0 and final["written"] == sum(counts.values())
    # The transport is lossless here: what the publisher sent and is missing from the file was
    # dropped by the recorder's queue; the only other drops can be the recorder's own messages.
    sent = expected_counts(msgspec.to_builtins(publisher_health[-1]))
    missing = sum(n - counts[k] for k, n in sent.items())
    own = final.get(f"pub:{keys.health('recorder')}", 0) + final.get(f"pub:{keys.FAULT}", 0)
    assert missing <= final["drops"] <= missing + own


def _publish_digests(cfg, name: str, count: int, digests_path) -> dict:
    """Run tests/helpers/digest_publisher.py (a real process) to its end; what it says it published."""
    import subprocess
    import sys
    from pathlib import Path

    publisher = Path(__file__).parent / "helpers" / "digest_publisher.py"
    done = subprocess.run([sys.executable, str(publisher), cfg.zenoh.connect[0], name, str(count), str(digests_path)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(digests_path.read_text())


def test_every_recorded_payload_is_the_published_bytes_while_the_writer_is_held_back(router, cfg, tmp_path):
    """The recorder owns each payload before Zenoh's callback returns: with the writer stalled
    while a publisher streams (the backlog of a starved recorder), every recorded payload still
    equals, byte for byte, what was published under its seq, and the backlog's memory is the
    payloads' own size (no receive buffers pinned)."""
    import hashlib
    import threading

    from recorder.recorder import BATCH, Recorder
    from shared.node import Node

    count, out, digests_path = 4000, tmp_path / "held.mcap", tmp_path / "digests.json"
    node = Node("recorder", cfg)
    recorder = Recorder(node, cfg, out)
    release = threading.Event()
    write = recorder.writer.write

    def held_write(*args):
        release.wait(120)
        write(*args)

    recorder.writer.write = held_write  # the writer thread stalls on its first message
    recorder.start()
    try:
        published = _publish_digests(cfg, "pubD", count, digests_path)
        # Everything is queued but the writer's first batch (taken before it stalled).
        assert wait_for(lambda: len(recorder._queue) >= 2 * count - BATCH, timeout=20), len(recorder._queue)
        backlog = recorder._queue.bytes
    finally:
        release.set()
        recorder.stop()
        node.close()

    sent = published["digests"]
    recorded: dict[str, dict[str, str]] = {key: {} for key in sent}
    for channel, message in (item for path in series(out) for item in scan(path)):
        if channel.topic in sent:
            body = json.loads(message.data)
            assert body["source"] == "pubD"
            recorded[channel.topic][str(body["seq"])] = hashlib.sha256(message.data).hexdigest()
    for key in sent:
        assert len(sent[key]) == count
        mismatched = [seq for seq, digest in sent[key].items() if recorded[key].get(seq) != digest]
        assert not mismatched, f"{key}: {len(mismatched)} payloads differ or are missing, e.g. seq {mismatched[:5]}"
    assert recorder.written >= 2 * count and node.counters["drops"] == 0
    # The backlog was the payloads themselves, accounted in bytes (all but that first batch).
    assert 0.8 * published["bytes"] <= backlog <= published["bytes"]


def test_a_new_file_that_cannot_be_opened_at_rotation_loses_nothing(router, overrides, tmp_path):
    """The disk fills exactly when the series rotates (the next file cannot be started): the rest of
    the batch waits for the next file instead of meeting a closed writer, and every published
    payload is recorded once."""
    import errno

    from recorder.recorder import Recorder
    from shared.config import load_config
    from shared.node import Node

    cfg = load_config(overrides={**overrides, "record.rotate_size_mb": 0.1, "record.chunk_size_kb": 16}, environ={})
    count, out, digests_path = 1500, tmp_path / "full.mcap", tmp_path / "digests.json"
    node = Node("recorder", cfg)
    recorder = Recorder(node, cfg, out)
    open_next, calls = recorder.writer.open_next, []

    def full_at_first_rotation():
        calls.append(1)
        if len(calls) == 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        return open_next()

    recorder.writer.open_next = full_at_first_rotation
    recorder.start()
    try:
        sent = _publish_digests(cfg, "pubR", count, digests_path)["digests"]
        time.sleep(0.5)
        assert recorder._thread.is_alive(), "the writer thread died"
    finally:
        recorder.stop()
        node.close()
    assert len(calls) >= 3, "no rotation failed and recovered"
    recorded: dict[str, list[int]] = {key: [] for key in sent}
    for channel, message in (item for path in series(out) for item in scan(path)):
        if channel.topic in sent:
            recorded[channel.topic].append(json.loads(message.data)["seq"])
    for key in sent:
        assert sorted(recorded[key]) == list(range(count)), f"{key}: {len(recorded[key])} of {count} recorded"
    assert recorder.lost == 0 and node.counters["io_errors"] == 1
