"""An independent client of the Foxglove WebSocket protocol, written from the protocol's specification
on the `websockets` package: nothing of foxglove-sdk, so a test checks what any Foxglove client sees.

It offers both subprotocol names, as the Foxglove app does: `foxglove.websocket.v1` (the protocol's
original name) and `foxglove.sdk.v1`, the only one foxglove-sdk 0.30's server accepts (it rejects a
handshake offering `foxglove.websocket.v1` alone with HTTP 400). The messages are the same."""

from __future__ import annotations

import json
import struct
import time
from typing import Any

from websockets.sync.client import ClientConnection, connect
from websockets.typing import Subprotocol

SUBPROTOCOLS = [Subprotocol("foxglove.sdk.v1"), Subprotocol("foxglove.websocket.v1")]
MESSAGE_DATA = 0x01  # binary opcode of server → client message data and client → server message data


def connect_when_listening(url: str, timeout: float = 30.0, **kw: Any) -> FoxgloveClient:
    """A client of a server that may still be starting: retried until `timeout`."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return FoxgloveClient(url, **kw)
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


class FoxgloveClient:
    def __init__(self, url: str, max_queue: int | None = 1024, timeout: float = 10.0) -> None:
        self.ws: ClientConnection = connect(url, subprotocols=SUBPROTOCOLS, max_size=None, max_queue=max_queue,
                                            open_timeout=timeout, legacy=True)
        self.server_info: dict[str, Any] | None = None
        self.channels: dict[int, dict[str, Any]] = {}  # advertised, by id
        self.statuses: list[dict[str, Any]] = []
        self.messages: list[tuple[int, int, bytes]] = []  # (subscription id, log time ns, payload)
        self._next_sub = 1

    def close(self) -> None:
        self.ws.close()

    def __enter__(self) -> FoxgloveClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- receiving -------------------------------------------------------------------------------
    def pump(self, seconds: float) -> None:
        """Read and sort everything the server sends for `seconds`."""
        deadline = time.monotonic() + seconds
        while (left := deadline - time.monotonic()) > 0:
            try:
                frame = self.ws.recv(timeout=left)
            except TimeoutError:
                return
            self._handle(frame)

    def pump_until(self, predicate, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return True
            self.pump(0.05)
        return predicate()

    def _handle(self, frame: str | bytes) -> None:
        if isinstance(frame, bytes):
            if frame and frame[0] == MESSAGE_DATA:
                sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
                self.messages.append((sub_id, log_time, frame[13:]))
            return
        msg = json.loads(frame)
        op = msg.get("op")
        if op == "serverInfo":
            self.server_info = msg
        elif op == "advertise":
            for ch in msg["channels"]:
                self.channels[ch["id"]] = ch
        elif op == "unadvertise":
            for cid in msg["channelIds"]:
                self.channels.pop(cid, None)
        elif op == "status":
            self.statuses.append(msg)

    def topics(self) -> dict[str, dict[str, Any]]:
        return {ch["topic"]: ch for ch in self.channels.values()}

    # -- sending ---------------------------------------------------------------------------------
    def subscribe(self, channel_ids: list[int]) -> dict[int, int]:
        """{subscription id: channel id}."""
        subs = {}
        for cid in channel_ids:
            subs[self._next_sub] = cid
            self._next_sub += 1
        self.ws.send(json.dumps({"op": "subscribe",
                                 "subscriptions": [{"id": s, "channelId": c} for s, c in subs.items()]}))
        return subs

    def advertise(self, channel_id: int, topic: str, schema_name: str = "exo.console") -> None:
        self.ws.send(json.dumps({"op": "advertise", "channels": [
            {"id": channel_id, "topic": topic, "encoding": "json", "schemaName": schema_name}]}))

    def publish(self, channel_id: int, message: dict[str, Any] | bytes) -> None:
        payload = message if isinstance(message, bytes) else json.dumps(message).encode()
        self.ws.send(struct.pack("<BI", MESSAGE_DATA, channel_id) + payload)
