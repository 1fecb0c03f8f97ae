"""The python-can Bus from the `[can]` config section: the code above it never knows the transport."""

from __future__ import annotations

import socket
from typing import Any

import can

from shared.config import CanConfig


def bus_kwargs(can_cfg: CanConfig) -> dict[str, Any]:
    kwargs: dict[str, Any] = {"interface": can_cfg.interface, "channel": can_cfg.channel}
    if can_cfg.interface == "udp_multicast":
        kwargs["port"] = can_cfg.udp_port  # a private port per test run keeps parallel runs apart
    elif can_cfg.interface not in ("virtual", "socketcan"):
        kwargs["bitrate"] = can_cfg.bitrate  # socketcan's bitrate is set with `ip link`, not here
    return kwargs


# A UDP receive buffer that holds ~1 s of a saturated bus: a reader descheduled for a while (two
# cores shared by the whole loop) then gets its frames late instead of losing them.
UDP_RCVBUF_BYTES = 8 * 1024 * 1024


def open_bus(can_cfg: CanConfig) -> can.BusABC:
    """Open the configured bus; raises can.CanError / OSError when the interface is unavailable."""
    bus = can.Bus(**bus_kwargs(can_cfg))
    if can_cfg.interface == "udp_multicast":
        _enlarge_receive_buffer(bus)
    return bus


def _enlarge_receive_buffer(bus: can.BusABC) -> None:
    sock = getattr(getattr(bus, "_multicast", None), "_socket", None)
    if sock is None:
        return
    for option in (getattr(socket, "SO_RCVBUFFORCE", None), socket.SO_RCVBUF):  # FORCE needs CAP_NET_ADMIN
        if option is None:
            continue
        try:
            sock.setsockopt(socket.SOL_SOCKET, option, UDP_RCVBUF_BYTES)
            return
        except OSError:
            continue
