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


# The simulator's fallback group where the loopback is the only interface (a container, a private
# network namespace): IPv4 multicast can then go nowhere but lo. Never chosen where another interface
# exists, so sim traffic never reaches a network.
LOOPBACK_ONLY_GROUP = "239.74.163.2"
PROBE_TIMEOUT_S = 0.5


def udp_multicast_probe(channel: str) -> tuple[bool, str | None]:
    """Two udp_multicast buses on `channel` (a free port of their own): (whether they could open,
    i.e. join the group; None where a frame sent on one arrived on the other, else why not)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    buses: list[can.BusABC] = []
    try:
        buses = [can.Bus(interface="udp_multicast", channel=channel, port=port) for _ in range(2)]
    except (can.CanError, OSError) as exc:
        for bus in buses:
            bus.shutdown()
        return False, str(exc) or type(exc).__name__
    try:
        buses[0].send(can.Message(arbitration_id=0x7FF, data=b"probe", is_extended_id=False))
        got = buses[1].recv(PROBE_TIMEOUT_S)
        return True, None if got is not None else "a frame sent on it never arrived"
    except (can.CanError, OSError) as exc:  # a send can fail for a moment (an address not yet ready)
        return True, str(exc) or type(exc).__name__
    finally:
        for bus in buses:
            bus.shutdown()


def loopback_only() -> bool:
    return [name for _i, name in socket.if_nameindex()] == ["lo"]


def simulated_bus(udp_channel: str) -> tuple[str, str]:
    """The udp_multicast group `exo up --sim` runs its PCBs and bridge on, and a line for the log:
    `sim.udp_channel` where it carries a frame here; on a loopback-only host where it does not, an
    IPv4 group on lo where that does; `sim.udp_channel` still where it opens (a frame that did not
    arrive at once is named in the line, the loop's own faults tell the rest). Raises ConfigError
    with the cause and the fix where no group can even be joined (issue 35)."""
    opened, why = udp_multicast_probe(udp_channel)
    if opened and why is None:
        return udp_channel, f"simulated CAN bus: udp_multicast {udp_channel}"
    if loopback_only():
        fallback_opened, fallback_why = udp_multicast_probe(LOOPBACK_ONLY_GROUP)
        if fallback_opened and fallback_why is None:
            return LOOPBACK_ONLY_GROUP, (f"simulated CAN bus: udp_multicast {LOOPBACK_ONLY_GROUP} on lo "
                                         f"({udp_channel} cannot be used here: {why})")
    if opened:
        return udp_channel, f"simulated CAN bus: udp_multicast {udp_channel} (its probe: {why})"
    if loopback_only():
        fix = ("loopback-only here: enable multicast on it (`ip link set lo multicast on && ip route add "
               "239.0.0.0/8 dev lo`), or give a SocketCAN bus (`--can socketcan:vcan0`)")
    else:
        fix = "give a SocketCAN bus (`--can socketcan:vcan0`) or another sim.udp_channel"
    raise ConfigError(f"the simulated CAN bus cannot be opened (udp_multicast {udp_channel}: {why}); {fix}")
