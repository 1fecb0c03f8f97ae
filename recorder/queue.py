"""The recorder's queue between Zenoh's callback thread and the writer: bounded in messages and
in bytes, with a drop policy by key.

Entries are `(receive wall time ns, key, payload bytes)`: the payload is copied out of the Zenoh
sample inside the callback, so nothing Zenoh owns (its receive buffers) outlives the callback. A
queued `zenoh.Sample` pinned a whole receive batch (~25 kB each over a loaded run: 2.5 GB of RSS
for a backlog of 100 000) and let payload bytes change after the callback returned (issue #23).

Policy when the writer falls behind (docs/recording.md, "Bounded memory"):
- keys that record what was commanded and why (the outputs the process table declares `kept`:
  faults, pilot commands and profile, setpoints, trajectories, gait phase and period, joint states)
  are admitted up to the full bounds;
- everything else (raw CAN frames, which repeat the states and setpoints, health, simulator
  truth, keys outside the contract) is *thinned*: admitted only while the queue is below
  `thin_fraction` of either bound. The room above it is kept for the keys that matter.
Every refused message is counted per key; nothing is dropped silently.

One producer thread (`offer`) and one consumer thread (`take`): each byte counter is written by
one thread only, so no lock is needed (deque append / popleft are atomic).
"""

from __future__ import annotations

import collections
import functools

from shared import processes

Entry = tuple[int, str, bytes]


@functools.cache  # one lookup per key the recorder ever sees: a few dozen
def is_kept(key: str) -> bool:
    """Whether `key` is never thinned (only the hard bounds can refuse it): a declared output kept
    under load (`Output.kept`, shared/processes.py); keys outside the contract are thinned."""
    output = processes.output_of(key)
    return output is not None and output.kept


class RecordQueue:
    def __init__(self, max_messages: int, max_bytes: int, thin_fraction: float = 0.5) -> None:
        if max_messages <= 0 or max_bytes <= 0 or not 0.0 < thin_fraction <= 1.0:
            raise ValueError("queue bounds must be > 0 and thin_fraction in (0, 1]")
        self.max_messages, self.max_bytes = max_messages, max_bytes
        self._thin_messages = int(max_messages * thin_fraction)
        self._thin_bytes = int(max_bytes * thin_fraction)
        self._entries: collections.deque[Entry] = collections.deque()
        self._bytes_in = 0  # producer only
        self._bytes_out = 0  # consumer only
        self.refused: collections.Counter[str] = collections.Counter()  # producer only
        self.high_water_messages = 0
        self.high_water_bytes = 0

    def __len__(self) -> int:
        return len(self._entries)

    @property
    def bytes(self) -> int:
        return self._bytes_in - self._bytes_out

    def offer(self, log_time_ns: int, key: str, payload: bytes) -> bool:
        """Queue one message, or refuse it (counted per key) when the policy says so."""
        n, size = len(self._entries), self._bytes_in - self._bytes_out
        if n >= self._thin_messages or size >= self._thin_bytes:
            full = n >= self.max_messages or size + len(payload) > self.max_bytes
            if full or not is_kept(key):
                self.refused[key] += 1
                return False
        self._entries.append((log_time_ns, key, payload))
        self._bytes_in += len(payload)
        if n + 1 > self.high_water_messages:
            self.high_water_messages = n + 1
        if size + len(payload) > self.high_water_bytes:
            self.high_water_bytes = size + len(payload)
        return True

    def take(self, limit: int) -> list[Entry]:
        """Up to `limit` queued messages, oldest first (empty when there are none)."""
        out: list[Entry] = []
        entries = self._entries
        try:
            for _ in range(limit):
                out.append(entries.popleft())
        except IndexError:
            pass
        self._bytes_out += sum(len(e[2]) for e in out)
        return out

    def refused_by_key(self) -> dict[str, int]:
        """A snapshot (safe from the consumer thread: one C-level dict copy)."""
        return dict(sorted(dict(self.refused).items()))
