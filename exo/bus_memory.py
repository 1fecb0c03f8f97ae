"""What the router remembers for processes and tools that arrive later: the newest message of each
latched key (the pilot's command and profile, the gait period) and the faults, newest per (service,
code, leg, joint).

The router runs in every deployment (`exo up` and systemd alike), so the answers are always there:
- a query on `exo/pilot/*` (or one of its keys) or on `exo/gait/period` gets the newest message of
  each latched key it names: a service that (re)starts takes the pilot's current command and
  profile and the current period from it (`Node.latest`);
- a query on `exo/fault` gets every remembered fault, so `exo status` can rank them by severity:
  an e-stop is never hidden behind a later warning. Bounded: the oldest cleared ones go first.
"""

from __future__ import annotations

import threading
from typing import Any

import zenoh

from shared import keys
from shared.messages import Fault, encode

MAX_FAULTS = 256


class BusMemory:
    def __init__(self, node: Any) -> None:
        self._latched: dict[str, bytes] = {}
        self._faults: dict[tuple[str, str, str | None, str | None], tuple[int, bool, bytes]] = {}
        self._order = 0
        self._lock = threading.Lock()
        for key in keys.LATCHED:
            node.subscribe_raw(key, self._on_latched)
        node.subscribe(keys.FAULT, self._on_fault)
        # Undeclared with the session.
        self._queryables = [node.session.declare_queryable(keys.ALL_PILOT, self._answer_latched),
                            node.session.declare_queryable(keys.GAIT_PERIOD, self._answer_latched),
                            node.session.declare_queryable(keys.FAULT, self._answer_faults)]

    def _on_latched(self, sample: Any) -> None:
        with self._lock:
            self._latched[str(sample.key_expr)] = sample.payload.to_bytes()

    def _on_fault(self, fault: Fault, _key: str) -> None:
        with self._lock:
            self._order += 1
            self._faults[(fault.service, fault.code, fault.leg, fault.joint)] = (self._order, fault.active,
                                                                                  encode(fault))
            if len(self._faults) > MAX_FAULTS:
                # Evict the oldest cleared fault (or the oldest of all when every one is active).
                victim = min(self._faults, key=lambda k: (self._faults[k][1], self._faults[k][0]))
                del self._faults[victim]

    def _answer_latched(self, query: Any) -> None:
        selector = query.key_expr
        with self._lock:
            found = [(k, v) for k, v in self._latched.items() if selector.intersects(zenoh.KeyExpr(k))]
        for key, payload in found:
            query.reply(key, payload)

    def _answer_faults(self, query: Any) -> None:
        with self._lock:
            faults = sorted(self._faults.values())
        for _order, _active, payload in faults:  # oldest first: the last reply is the newest fault
            query.reply(keys.FAULT, payload)


def remembered_faults(session: Any, timeout_s: float = 1.0) -> list[Fault]:
    """Every fault the router remembers, oldest first (no consolidation: they share one key)."""
    from shared.messages import PayloadError, decode

    out = []
    for reply in session.get(keys.FAULT, timeout=timeout_s, consolidation=zenoh.ConsolidationMode.NONE):
        if reply.ok is not None:
            try:
                out.append(decode(Fault, reply.ok.payload.to_bytes()))
            except PayloadError:
                continue
    return out
