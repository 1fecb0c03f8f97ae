"""The router's count of what Zenoh's access control refused (security on).

Zenoh's ACL drops a refused message silently and keeps no counter. What it does log (target
`zenoh::net::routing::interceptor::access_control`, trace level) is each decision as it makes it:
once per (client session, key expression), then cached. The router reads those lines from its own
stdout (where Zenoh's Rust logger writes) and counts, per role and key, each refused put or delete:
`acl_denied` and `acl_denied:<role>:<key>` in its health (`exo status`), plus one warning each.
So 100 refused puts of one key by one session count once: a decision, not a message
(docs/security.md).
"""

from __future__ import annotations

import contextlib
import os
import re
import threading
from typing import Any

from shared.security import is_attempt

ACL_TARGET = "zenoh::net::routing::interceptor::access_control"
_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_DENIED = re.compile(r"(?P<zid>[0-9a-f]+) on .*(?:CertCommonName|Username)\((?P<role>[^)]*)\).* is unauthorized to"
                     r" (?P<action>Put|Delete) \(ingress\) on (?P<key>\S+)")


class AclDenials:
    """Start before the router's session opens (Zenoh logs only from then); `attach` the node after."""

    def __init__(self) -> None:
        import zenoh

        self._node: Any = None
        self._pending: list[tuple[str, str, str]] = []
        self._seen: set[tuple[str, ...]] = set()
        self._lock = threading.Lock()
        self._out = os.dup(1)
        read_fd, write_fd = os.pipe()
        os.dup2(write_fd, 1)  # Zenoh's logger (and print) write to fd 1: through us, to the real stdout
        os.close(write_fd)
        # Buffered, and never stops draining: a full pipe would block Zenoh's routing threads mid-log.
        self._reader = os.fdopen(read_fd, "rb", buffering=1 << 16)
        threading.Thread(target=self._pump, name="acl-log", daemon=True).start()
        zenoh.init_log_from_env_or(f"error,{ACL_TARGET}=trace")

    def attach(self, node: Any) -> None:
        with self._lock:
            self._node = node
            pending, self._pending = self._pending, []
        for denial in pending:
            self._record(*denial)

    def _pump(self) -> None:
        for raw in iter(self._reader.readline, b""):
            with contextlib.suppress(Exception):  # keep draining whatever one line did
                self._line(raw)

    def _line(self, raw: bytes) -> None:
        if ACL_TARGET.encode() not in raw:
            os.write(self._out, raw)  # anything else on stdout goes on as it was
            return
        if b"unauthorized" not in raw:
            return
        m = _DENIED.search(_ANSI.sub("", raw.decode(errors="replace")))
        # Zenoh decides a session's rights on a key when the key first comes in, with any message
        # (a subscription too): is_attempt tells a put from the role's own subscriptions.
        if not m or (m["zid"], m["key"]) in self._seen or not is_attempt(m["role"], m["key"]):
            return
        self._seen.add((m["zid"], m["key"]))
        denial = (m["role"], m["action"].lower(), m["key"])
        with self._lock:
            if self._node is None:
                self._pending.append(denial)
                return
        self._record(*denial)

    def _record(self, role: str, action: str, key: str) -> None:
        self._node.count("acl_denied")
        self._node.count(f"acl_denied:{role}:{key}")
        self._node.log.warning("access denied", role=role, action=action, key=key)
