"""The python-can Bus from the `[can]` config section: the code above it never knows the transport."""

from __future__ import annotations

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


def open_bus(can_cfg: CanConfig) -> can.BusABC:
    """Open the configured bus; raises can.CanError / OSError when the interface is unavailable."""
    return can.Bus(**bus_kwargs(can_cfg))
