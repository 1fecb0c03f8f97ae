"""Test helpers for recordings: start real `exo record` and publisher processes, read files back."""

from __future__ import annotations

import collections
import json
import subprocess
import sys
import threading
from pathlib import Path

from conftest import exo_cmd, set_args, wait_for

from recorder.reader import scan
from shared import keys

PUBLISHER = Path(__file__).parent / "publish_node.py"




class Alive:
    """Liveliness tokens seen by a node (e.g. the in-process router of the test)."""

    def __init__(self, node) -> None:
        self.names: set[str] = set()
        self._lock = threading.Lock()
        node.session.liveliness().declare_subscriber(keys.ALL_ALIVE, self._on, history=True)

    def _on(self, sample) -> None:
        import zenoh

        name = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            (self.names.add if sample.kind == zenoh.SampleKind.PUT else self.names.discard)(name)

    def wait(self, name: str, timeout: float = 30.0) -> bool:
        return wait_for(lambda: name in self.names, timeout)

    def wait_gone(self, name: str, timeout: float = 30.0) -> bool:
        return wait_for(lambda: name not in self.names, timeout)


def start_recorder(overrides: dict, out: Path, *extra_set: str, **popen) -> subprocess.Popen:
    argv = [*set_args(overrides)]
    for item in extra_set:
        argv += ["--set", item]
    return subprocess.Popen(exo_cmd(*argv, "record", "--out", str(out)), stderr=subprocess.PIPE, text=True, **popen)


def start_publisher(endpoint: str, name: str, seconds: float, rate_hz: float = 200.0,
                    cache_s: float | None = None) -> subprocess.Popen:
    extra = [] if cache_s is None else [str(cache_s)]
    return subprocess.Popen([sys.executable, str(PUBLISHER), endpoint, name, str(seconds), str(rate_hz), *extra])


def series(first: Path) -> list[Path]:
    """The first file and its rotated successors, in order."""
    rotated = sorted(first.parent.glob(f"{first.stem}-[0-9][0-9][0-9]{first.suffix}"))
    return [first, *rotated] if first.exists() else rotated


def counts_by_key(paths: list[Path]) -> collections.Counter:
    counts: collections.Counter = collections.Counter()
    for path in paths:
        for channel, _message in scan(path):
            counts[channel.topic] += 1
    return counts


def last_health(paths: list[Path], name: str) -> dict:
    """The final `exo/health/<name>` message (highest seq) of a recording."""
    best: dict = {}
    for path in paths:
        for channel, message in scan(path):
            if channel.topic == keys.health(name):
                msg = json.loads(message.data)
                if not best or msg["seq"] > best["seq"]:
                    best = msg
    return best


def expected_counts(health: dict) -> dict[str, int]:
    """Per key, what the publisher says it sent; its own health key also counts the final message."""
    out = {k.removeprefix("pub:"): v for k, v in health["counters"].items() if k.startswith("pub:")}
    key = keys.health(health["service"])
    out[key] = out.get(key, 0) + 1
    return out
