"""The one way every process opens Zenoh: from `[zenoh]` config, multicast scouting off by default;
with `[security]` on, mutual TLS as the process's role and, on the router, the access rules."""

from __future__ import annotations

import json

import zenoh

from shared.config import SecurityConfig, ZenohConfig

# A client keeps retrying the router this long at start-up instead of failing at once: systemd and
# the supervisor may start a service a moment before the router listens.
CONNECT_TIMEOUT_MS = 10_000
# An operator's one-shot tool (`exo pilot`, `exo status`) must say at once that no loop is running.
TOOL_CONNECT_TIMEOUT_MS = 1_500
ROUTER_DROP_WAIT_US = 50


def zenoh_config(cfg: ZenohConfig, mode: str = "client", connect_timeout_ms: int = CONNECT_TIMEOUT_MS,
                 security: SecurityConfig | None = None, role: str = "", live_commands: bool = False) -> zenoh.Config:
    """A Zenoh config for `mode` ("router" or "client") on the configured endpoints."""
    zc = zenoh.Config()
    zc.insert_json5("mode", json.dumps(mode))
    zc.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
    listen, connect = cfg.router_listen, cfg.connect
    if security is not None and security.enabled:
        from shared import security as sec

        directory = sec.security_dir(security.dir)
        role = "router" if mode == "router" else sec.role_of(role, security.role)
        sec.check_credentials(directory, role)
        listen, connect = sec.secure_endpoints(listen), sec.secure_endpoints(connect)
        zc.insert_json5("transport/link/protocols", json.dumps(["tls", "tcp"]))  # tcp: loopback only
        zc.insert_json5("transport/link/tls", json.dumps(sec.tls_config(directory, role, mode == "router")))
        zc.insert_json5("transport/auth/usrpwd", json.dumps(sec.usrpwd_config(directory, role, mode == "router")))
        if mode == "router":
            zc.insert_json5("access_control", json.dumps(sec.access_control(live_commands)))
            # A remote station's stalled link fills its queue; each dropped sample for it then waits
            # this long (default 1 ms) in the thread routing the publisher's samples to everyone:
            # at the loop's ~2 kHz that stalled the local streams for seconds (docs/security.md).
            zc.insert_json5("transport/link/tx/queue/congestion_control/drop/wait_before_drop",
                            json.dumps(ROUTER_DROP_WAIT_US))
    if mode == "router":
        zc.insert_json5("listen/endpoints", json.dumps(listen))
    else:
        zc.insert_json5("connect/endpoints", json.dumps(connect))
        zc.insert_json5("connect/timeout_ms", json.dumps(connect_timeout_ms))
    return zc


def open_session(cfg: ZenohConfig, mode: str = "client", connect_timeout_ms: int = CONNECT_TIMEOUT_MS,
                 security: SecurityConfig | None = None, role: str = "", live_commands: bool = False) -> zenoh.Session:
    """`role`: the process name (its certificate's role, shared/security.py) when security is on."""
    conf = zenoh_config(cfg, mode, connect_timeout_ms, security, role, live_commands)
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        where = cfg.router_listen if mode == "router" else cfg.connect
        if security is not None and security.enabled:
            from shared.security import secure_endpoints

            where = secure_endpoints(where)
        raise ConnectionError(f"cannot open Zenoh {mode} session on {where}: {exc}") from exc


def unreachable(cfg: ZenohConfig, security: SecurityConfig, role: str) -> str:
    """Why a tool's client session did not open, in one line: nobody listens on the endpoints, or a
    router listens and refused the session (a secure loop and a plain tool, or the other way round)."""
    import socket

    from shared.security import endpoint_address, role_of, secure_endpoints, security_dir

    endpoints = secure_endpoints(cfg.connect) if security.enabled else cfg.connect
    for endpoint in endpoints:
        proto, host, port = endpoint_address(endpoint)
        if proto not in ("tcp", "tls") or not port.isdigit():
            continue
        try:
            socket.create_connection((host, int(port)), timeout=0.5).close()
        except OSError:
            continue
        if not security.enabled:
            return (f"the router at {endpoint} refused a session without credentials: it runs secure; make"
                    f" security this site's setting: `exo certs enable {security_dir(security.dir)}`")
        return (f"the router at {endpoint} refused this command's credentials (role"
                f" {role_of(role, security.role)}, {security_dir(security.dir)}), or it runs without security:"
                f" `exo certs show {security_dir(security.dir)}`; the loop must use the same certs folder")
    return f"no Zenoh router at {', '.join(endpoints)} (is `exo up` running?)"
