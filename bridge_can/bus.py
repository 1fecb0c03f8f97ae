"""The python-can Bus from the `[can]` config section: the code above it never knows the transport."""

from __future__ import annotations

import errno
import socket
from pathlib import Path
from typing import Any

import can

from shared.config import CanConfig, ConfigError
from shared.log import get_logger

_log = get_logger("can")


# Interfaces that take no bitrate: socketcan's is set with `ip link` (checked by `exo systemd check`).
NO_BITRATE = ("virtual", "socketcan", "udp_multicast")


def bus_kwargs(can_cfg: CanConfig) -> dict[str, Any]:
    """`can.Bus` arguments: interface, channel, the bitrate where the interface takes one, and the
    `[can.options]` table as it is (an option there wins)."""
    kwargs: dict[str, Any] = {"interface": can_cfg.interface, "channel": can_cfg.channel}
    if can_cfg.interface not in NO_BITRATE:
        kwargs["bitrate"] = can_cfg.bitrate
    return {**kwargs, **can_cfg.options}


def can_overrides(spec: str, udp_channel: str) -> dict[str, Any]:
    """`--can INTERFACE[:CHANNEL]` (socketcan:vcan0, socketcan:can0, udp_multicast) as config overrides;
    udp_multicast without a channel takes `udp_channel` (the simulator's, `sim.udp_channel`)."""
    interface, _, channel = spec.partition(":")
    interface, channel = interface.strip(), channel.strip()
    if not interface:
        raise ConfigError(f"--can expects INTERFACE[:CHANNEL], e.g. socketcan:vcan0, got {spec!r}")
    if not channel:
        if interface != "udp_multicast":
            raise ConfigError(f"--can {spec!r}: name the channel, e.g. {interface}:vcan0")
        channel = udp_channel
    return {"can.interface": interface, "can.channel": channel}


# A receive buffer (UDP, or the CAN socket's) that holds ~1 s of a saturated bus: a reader descheduled
# for a while (two cores shared by the whole loop) then gets its frames late instead of losing them.
UDP_RCVBUF_BYTES = 8 * 1024 * 1024


def open_bus(can_cfg: CanConfig, can_filters: list[dict[str, Any]] | None = None) -> can.BusABC:
    """Open the configured bus; raises can.CanError / OSError when the interface is unavailable.

    `can_filters` (protocol.receive_filters) run in the kernel on socketcan, so the reader is never
    woken for other frames; python-can applies them in user space elsewhere."""
    if can_cfg.interface == "socketcan":
        _require_up(can_cfg.channel)
    bus = can.Bus(**bus_kwargs(can_cfg), can_filters=can_filters)
    if can_cfg.interface in ("udp_multicast", "socketcan"):
        _enlarge_receive_buffer(bus)
    return bus


def _require_up(channel: str) -> None:
    """A SocketCAN interface that is down opens and binds, yet carries nothing: refuse it, so the
    bridge keeps retrying (and holding) until `ip link set CHANNEL up`."""
    try:
        flags = int(Path(f"/sys/class/net/{channel}/flags").read_text(), 16)
    except (OSError, ValueError):
        return  # no such interface: python-can raises its own error
    if not flags & 0x1:  # IFF_UP
        raise OSError(errno.ENETDOWN, f"CAN interface {channel} is down")


def tx_queue_full(exc: BaseException) -> bool:
    """A send refused because the transmit queue is full (ENOBUFS, or python-can's own timeout
    waiting for the socket): the frame is lost, the bus itself is fine."""
    code = getattr(exc, "error_code", None) or getattr(exc, "errno", None)
    cause = exc.__cause__
    if code is None and isinstance(cause, OSError):
        code = cause.errno
    return code == errno.ENOBUFS or "Transmit buffer full" in str(exc)


def _enlarge_receive_buffer(bus: can.BusABC) -> None:
    """python-can has no option for it: its socket (socketcan's public `socket`; udp_multicast's
    private one) gets the larger buffer where found, and a warning where it cannot."""
    sock = getattr(bus, "socket", None) or getattr(getattr(bus, "_multicast", None), "_socket", None)
    if sock is None:
        _log.warning("receive buffer left as it is: no socket found on this python-can bus",
                     bus=type(bus).__name__)
        return
    for option in (getattr(socket, "SO_RCVBUFFORCE", None), socket.SO_RCVBUF):  # FORCE needs CAP_NET_ADMIN
        if option is None:
            continue
        try:
            sock.setsockopt(socket.SOL_SOCKET, option, UDP_RCVBUF_BYTES)
            return
        except OSError:
            continue
    _log.warning("receive buffer left as it is: the socket refused a larger one", bytes=UDP_RCVBUF_BYTES)
