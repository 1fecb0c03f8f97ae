"""The one way every process opens Zenoh: from `[zenoh]` config, multicast scouting off by default."""

from __future__ import annotations

import json

import zenoh

from shared.config import ZenohConfig

# A client keeps retrying the router this long at start-up instead of failing at once: systemd and
# the supervisor may start a service a moment before the router listens.
CONNECT_TIMEOUT_MS = 10_000
# An operator's one-shot tool (`exo pilot`, `exo status`) must say at once that no loop is running.
TOOL_CONNECT_TIMEOUT_MS = 1_500


def zenoh_config(cfg: ZenohConfig, mode: str = "client", connect_timeout_ms: int = CONNECT_TIMEOUT_MS) -> zenoh.Config:
    """A Zenoh config for `mode` ("router" or "client") on the configured endpoints."""
    zc = zenoh.Config()
    zc.insert_json5("mode", json.dumps(mode))
    zc.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
    if mode == "router":
        zc.insert_json5("listen/endpoints", json.dumps(cfg.router_listen))
    else:
        zc.insert_json5("connect/endpoints", json.dumps(cfg.connect))
        zc.insert_json5("connect/timeout_ms", json.dumps(connect_timeout_ms))
    return zc


def open_session(cfg: ZenohConfig, mode: str = "client", connect_timeout_ms: int = CONNECT_TIMEOUT_MS) -> zenoh.Session:
    try:
        return zenoh.open(zenoh_config(cfg, mode, connect_timeout_ms))
    except zenoh.ZError as exc:
        where = cfg.router_listen if mode == "router" else cfg.connect
        raise ConnectionError(f"cannot open Zenoh {mode} session on {where}: {exc}") from exc
