"""`exo live` (started by `exo up`): the live bus in Foxglove, and the console's gated commands.

Foxglove's own WebSocket server (foxglove-sdk; protocol `foxglove.websocket.v1`) serves every key
under `exo/**` as a channel named like the key, with the JSON Schema the recorder writes for it
(`exo.<Type>` from shared.messages.json_schema, `exo.untyped` outside the contract): one Foxglove
layout (deploy/foxglove/exo-hlc.json) fits a live session and a recording alike.

It never slows the control path. It is one more Zenoh subscriber, in normal scheduling, in its own
process; the streams reach it with congestion control DROP. Zenoh's callback only hands the payload
bytes to the SDK, which queues them per client, bounded (`live.backlog` messages): a client that
reads too slowly loses the oldest messages (and one whose control queue fills is disconnected), so a
stalled client costs a bounded amount of memory and nothing upstream waits for it.

Commands (docs/live.md): a client may advertise `exo/pilot/command` or `exo/pilot/profile` (the
server has the client-publish capability). What it sends is validated exactly as `exo pilot` does
(exo/commands/pilot.py) and published with source "live", so the recorder keeps its origin. `estop`
is always accepted; anything else only with `live.allow_commands = true`. A client that disconnects
changes nothing: the console is no dead-man switch.
"""

from __future__ import annotations

import json
import math
import threading
import time
from pathlib import Path
from typing import Any

from exo.commands.pilot import estop_refusal
from shared import keys
from shared.config import Config
from shared.errors import ExoError
from shared.messages import PilotProfile, WalkCommand, json_schema, message_type
from shared.node import Node

RETRY_S = 2.0  # the port is taken: try again this often (the loop runs on without the viewer)
COMMAND_TYPES = {keys.PILOT_COMMAND: WalkCommand, keys.PILOT_PROFILE: PilotProfile}
HEADER_FIELDS = ("stamp_ns", "source", "seq")
UNTYPED_SCHEMA = {"$schema": "https://json-schema.org/draft/2020-12/schema", "type": "object", "title": "untyped",
                  "description": "payload outside the message contract, stored verbatim"}


class ConsoleInputError(ExoError, ValueError):
    """A console message that must not reach the bus; the text goes back to the client."""


def schema_of(key: str) -> tuple[str, bytes]:
    """(schema name, JSON Schema bytes) of `key`: the recorder's (recorder/writer.py)."""
    cls = message_type(key)
    if cls is None:
        return "exo.untyped", json.dumps(UNTYPED_SCHEMA, separators=(",", ":")).encode()
    return f"exo.{cls.__name__}", json.dumps(json_schema(cls), separators=(",", ":")).encode()


def console_message(topic: str | None, data: bytes, allow_commands: bool, default_speed: float) -> dict[str, Any]:
    """The fields of a command or profile a console client sent, checked as `exo pilot` checks them;
    ConsoleInputError (with the reason) for anything that must not be published."""
    from exo.commands.pilot import PilotInputError, _validated
    from shared.pilot_state import PROFILE_FIELDS, PilotStateError, validate_profile

    if topic not in COMMAND_TYPES:
        raise ConsoleInputError(f"only {keys.PILOT_COMMAND} and {keys.PILOT_PROFILE} are accepted, not {topic!r}")
    try:
        fields = json.loads(data)
    except (ValueError, UnicodeDecodeError) as exc:
        raise ConsoleInputError(f"{topic}: not JSON: {exc}") from exc
    if not isinstance(fields, dict):
        raise ConsoleInputError(f"{topic}: expected a JSON object, got {type(fields).__name__}")
    if header := [f for f in HEADER_FIELDS if f in fields]:
        raise ConsoleInputError(f"{topic}: {', '.join(header)} are set by the server, leave them out")
    for name, value in fields.items():
        if isinstance(value, float) and not math.isfinite(value):
            raise ConsoleInputError(f"{topic}: {name} must be a finite number, got {value}")
    if topic == keys.PILOT_COMMAND:
        fields.setdefault("speed_m_s", default_speed)
        try:
            fields = _validated(WalkCommand, fields)
        except PilotInputError as exc:
            raise ConsoleInputError(f"{topic}: {exc}") from exc
        fields["speed_m_s"] = float(fields["speed_m_s"])
        if fields["mode"] != "estop" and not allow_commands:
            raise ConsoleInputError(f"{topic}: commands from the console are off (live.allow_commands = false);"
                                    " only estop is accepted")
        return fields
    if unknown := sorted(set(fields) - set(PROFILE_FIELDS)):
        raise ConsoleInputError(f"{topic}: unknown fields {unknown}; expected {list(PROFILE_FIELDS)}")
    try:
        fields = validate_profile(fields)
    except PilotStateError as exc:
        raise ConsoleInputError(f"{topic}: {exc}") from exc
    if not allow_commands:
        raise ConsoleInputError(f"{topic}: commands from the console are off (live.allow_commands = false)")
    return fields


def established_connections(port: int, proc: Path = Path("/proc/net")) -> int:
    """TCP connections established to local `port` (every client, whether it subscribed or not)."""
    n = 0
    for name in ("tcp", "tcp6"):
        try:
            lines = (proc / name).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            parts = line.split()
            if len(parts) > 3 and parts[3] == "01" and int(parts[1].rsplit(":", 1)[1], 16) == port:
                n += 1
    return n


class LiveServer:
    """The bus → Foxglove channels, and the client → bus gate (Foxglove's ServerListener)."""

    def __init__(self, node: Node, cfg: Config) -> None:
        import foxglove

        self.node, self.cfg = node, cfg
        self.context = foxglove.Context()
        self.server: Any = None
        self._channels: dict[str, Any] = {}
        self._lock = threading.Lock()
        self._advertised: dict[tuple[int, int], str] = {}  # (client id, client channel id) → topic
        self._subscriptions: set[tuple[int, int]] = set()  # (client id, channel id)
        self.forwarded = 0
        self._next_try = 0.0

    # -- the server ------------------------------------------------------------------------------
    def try_start(self) -> bool:
        """Start listening; False (a warning fault, retried by `tick`) when the port is not free."""
        import foxglove
        from foxglove.websocket import Capability

        if self.server is not None or time.monotonic() < self._next_try:
            return self.server is not None
        live = self.cfg.live
        try:
            self.server = foxglove.start_server(
                name="exo-hlc", host=live.host, port=live.port, capabilities=[Capability.ClientPublish],
                server_listener=self, supported_encodings=["json"], context=self.context,
                message_backlog_size=live.backlog)
        except Exception as exc:  # the SDK raises its own error type for a taken port
            self._next_try = time.monotonic() + RETRY_S
            self.node.fault("live_unavailable", f"cannot listen on {live.host}:{live.port}: {exc}; retrying"
                            f" every {RETRY_S:.0f} s (the loop runs on)", severity="info")
            return False
        self.node.log.info("live server listening", url=f"ws://{live.host}:{live.port}",
                           allow_commands=live.allow_commands)
        return True

    def tick(self) -> None:
        if self.server is None and self.try_start():
            self.node.fault("live_unavailable", f"listening on {self.cfg.live.host}:{self.cfg.live.port}",
                            severity="info", active=False)

    def stop(self) -> None:
        if self.server is not None:
            self.server.stop()
            self.server = None

    # -- Zenoh's thread: keep it short --------------------------------------------------------
    def on_sample(self, sample: Any) -> None:
        key = str(sample.key_expr)
        channel = self._channels.get(key)
        if channel is None:
            channel = self._channel(key)
        channel.log(sample.payload.to_bytes(), log_time=time.time_ns())
        self.forwarded += 1

    def _channel(self, key: str) -> Any:
        import foxglove

        with self._lock:
            if key not in self._channels:
                name, data = schema_of(key)
                self._channels[key] = foxglove.Channel(
                    key, message_encoding="json", context=self.context,
                    schema=foxglove.Schema(name=name, encoding="jsonschema", data=data))
            return self._channels[key]

    # -- ServerListener: the SDK's threads -----------------------------------------------------
    def on_subscribe(self, client: Any, channel: Any) -> None:
        with self._lock:
            self._subscriptions.add((client.id, channel.id))

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        with self._lock:
            self._subscriptions.discard((client.id, channel.id))

    def on_client_advertise(self, client: Any, channel: Any) -> None:
        with self._lock:
            self._advertised[(client.id, channel.id)] = channel.topic
        self.node.log.info("console channel advertised", client=client.id, topic=channel.topic)
        if channel.topic not in COMMAND_TYPES:
            self._status(f"{channel.topic}: not accepted; a console may send {keys.PILOT_COMMAND} and"
                         f" {keys.PILOT_PROFILE}", "Warning")
        elif not self.cfg.live.allow_commands:
            self._status(f"{channel.topic}: commands from the console are off (live.allow_commands = false);"
                         " only estop is accepted", "Warning")

    def on_client_unadvertise(self, client: Any, client_channel_id: int) -> None:
        with self._lock:
            self._advertised.pop((client.id, client_channel_id), None)

    def on_message_data(self, client: Any, client_channel_id: int, data: bytes) -> None:
        with self._lock:
            topic = self._advertised.get((client.id, client_channel_id))
        try:
            fields = console_message(topic, data, self.cfg.live.allow_commands, self.cfg.pilot.speed_m_s)
            refused = estop_refusal(self.node.session, fields["mode"]) if topic == keys.PILOT_COMMAND else None
            if refused:
                raise ConsoleInputError(refused)
        except ConsoleInputError as exc:
            self.node.count("commands_refused")
            self.node.log.warning("console message refused", client=client.id, reason=str(exc)[:300])
            self._status(f"refused: {exc}", "Error")
            return
        assert topic is not None
        self.node.publisher(topic).put(**fields)
        self.node.count("commands_accepted")
        self.node.log.info("console message published", client=client.id, key=topic, fields=json.dumps(fields))
        if topic == keys.PILOT_PROFILE:
            self._persist(fields)
        self._status(f"sent {topic}: {json.dumps(fields)}", "Info")

    def _persist(self, profile: dict[str, Any]) -> None:
        """As `exo pilot profile` does: the next start begins from this profile."""
        from shared.pilot_state import write_profile

        try:
            write_profile(self.cfg, profile)
        except OSError as exc:
            self._status(f"profile published but not saved: {exc}", "Warning")

    def _status(self, message: str, level: str) -> None:
        from foxglove.websocket import StatusLevel

        if self.server is not None:
            self.server.publish_status(message, getattr(StatusLevel, level))

    # -- health ----------------------------------------------------------------------------------
    def health(self) -> dict[str, Any]:
        with self._lock:
            subscribers = {c for c, _ in self._subscriptions}
            counters = {"channels": len(self._channels), "subscriptions": len(self._subscriptions),
                        "clients_subscribed": len(subscribers), "client_channels": len(self._advertised)}
        listening = self.server is not None
        counters |= {"listening": int(listening), "port": self.cfg.live.port, "forwarded": self.forwarded,
                     "allow_commands": int(self.cfg.live.allow_commands),
                     "clients": established_connections(self.cfg.live.port) if listening else 0}
        return {"counters": counters, "state": "ok" if listening else "degraded"}


def run(cfg: Config, duration_s: float | None = None) -> int:
    with Node("live", cfg) as node:
        live = LiveServer(node, cfg)
        node.health_extra.append(live.health)
        node.install_signal_handlers()
        live.try_start()
        node.subscribe_raw(keys.EVERYTHING, live.on_sample)
        try:
            node.run_until_stopped(duration_s, tick=live.tick)
        finally:
            live.stop()
    return 0
