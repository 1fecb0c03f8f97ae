"""`exo replay FILE.mcap`: publish a recording back into Zenoh with its original timing.

Each payload goes out verbatim on its key, paced by the recorded receive times (log_time) divided
by `rate`. The messages keep their recorded headers (`stamp_ns`, `source`, `seq`): a tool such as
Foxglove or `exo report` sees exactly what was recorded, while a live service that checks
freshness will (rightly) find them stale. With `restamp`, `stamp_ns` is set to the moment of
publication (everything else unchanged), so live services accept the replayed inputs.
"""

from __future__ import annotations

import collections
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import msgspec
import zenoh
from tqdm import tqdm

from recorder.reader import RecordedMessage, read_series
from shared import keys
from shared.keys import matches
from shared.messages import now_ns


def select(messages: Iterable[RecordedMessage], pattern: str | None) -> list[RecordedMessage]:
    """Messages whose key matches a Zenoh key expression (`exo/joint/**`, `exo/gait/*/phase`)."""
    if not pattern:
        return list(messages)
    wanted = zenoh.KeyExpr(pattern)
    keep: dict[str, bool] = {}
    out = []
    for m in messages:
        if m.key not in keep:
            keep[m.key] = wanted.includes(zenoh.KeyExpr(m.key))
        if keep[m.key]:
            out.append(m)
    return out


def load(paths: Iterable[str | Path]) -> list[RecordedMessage]:
    """The messages of one or more files (a series: rotations, restarts), in receive-time order; a
    message written twice by a restarted recorder once (`reader.read_series`)."""
    return read_series(list(paths))[0]


def restamped(payload: bytes) -> bytes:
    """The payload with `stamp_ns` = now (CLOCK_MONOTONIC); untouched if it has no stamp."""
    try:
        body = msgspec.json.decode(payload)
    except msgspec.DecodeError:
        return payload
    if not isinstance(body, dict) or not isinstance(body.get("stamp_ns"), int):
        return payload
    body["stamp_ns"] = now_ns()
    return msgspec.json.encode(body)


def without_control(messages: list[RecordedMessage]) -> tuple[list[RecordedMessage], int]:
    """`messages` less pilot commands and setpoints (keys.CONTROL), and how many were left out."""
    kept = [m for m in messages if not any(matches(p, m.key) for p in keys.CONTROL)]
    return kept, len(messages) - len(kept)


def replay(session: zenoh.Session, messages: list[RecordedMessage], rate: float = 1.0, loop: bool = False,
           should_stop=lambda: False, progress: bool = True, restamp: bool = False,
           prefix: str = "") -> collections.Counter[str]:
    """Publish `messages` with their recorded spacing / `rate` (rate <= 0: as fast as possible), each
    on `prefix` + its key. Returns the number of messages published per key."""
    sent: collections.Counter[str] = collections.Counter()
    if not messages:
        return sent
    publishers: dict[str, Any] = {}
    for key in {m.key for m in messages}:
        # BLOCK: a replay must not lose what it replays; it is not on the control path.
        publishers[key] = session.declare_publisher(prefix + key, congestion_control=zenoh.CongestionControl.BLOCK)
    time.sleep(0.3)  # let routes to the subscribers settle before the first sample
    first = messages[0].log_time_ns
    while True:
        start = time.monotonic()
        for m in tqdm(messages, desc="replay", unit="msg", disable=not progress, mininterval=1.0):
            if should_stop():
                return sent
            if rate > 0:
                delay = start + (m.log_time_ns - first) / 1e9 / rate - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            publishers[m.key].put(restamped(m.data) if restamp else m.data)
            sent[m.key] += 1
        if not loop:
            return sent
