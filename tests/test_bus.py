"""The bus layer's small pieces that run anywhere: `--can` specs, the full-queue classification, the HIL
runner's choice where neither vcan0 nor user-mode Linux exists."""

import errno
import subprocess
import sys

import can
import pytest
from helpers.can_rig import free_udp_port

from bridge_can.bus import can_overrides, tx_queue_full
from shared.config import ConfigError, load_config


def test_can_spec_becomes_config_overrides():
    udp = load_config(environ={}).sim.udp_channel
    assert can_overrides("socketcan:vcan0", udp) == {"can.interface": "socketcan", "can.channel": "vcan0"}
    assert can_overrides("socketcan:can0", udp)["can.channel"] == "can0"
    assert can_overrides("udp_multicast", udp)["can.channel"] == udp
    assert can_overrides(f"udp_multicast:{udp}", udp)["can.channel"] == udp  # colons kept
    for bad in ("", ":vcan0", "socketcan"):
        with pytest.raises(ConfigError):
            can_overrides(bad, udp)


def test_can_options_pass_through_to_the_bus_and_the_bitrate_only_where_taken():
    """Issue 21: `[can.options]` reaches `can.Bus` as it is (a CAN FD adapter needs no code), and a
    real python-can bus opens with them (udp_multicast's own `port`)."""
    from bridge_can.bus import bus_kwargs, open_bus

    fd = load_config(overrides={"can.interface": "pcan", "can.channel": "PCAN_USBBUS1",
                                "can.options": {"fd": True, "data_bitrate": 2_000_000}}, environ={}).can
    assert bus_kwargs(fd) == {"interface": "pcan", "channel": "PCAN_USBBUS1", "bitrate": 1_000_000, "fd": True,
                              "data_bitrate": 2_000_000}
    port = free_udp_port()
    udp = load_config(environ={}).sim.udp_channel
    cfg = load_config(overrides={"can.interface": "udp_multicast", "can.channel": udp, "can.options.port": port},
                      environ={})
    assert bus_kwargs(cfg.can) == {"interface": "udp_multicast", "channel": cfg.sim.udp_channel, "port": port}
    bus = open_bus(cfg.can)
    try:
        assert bus._multicast._socket.getsockname()[1] == port  # the option reached python-can
    finally:
        bus.shutdown()


def test_only_a_full_transmit_queue_counts_as_one():
    assert tx_queue_full(can.CanOperationError("Failed to transmit: No buffer space available", errno.ENOBUFS))
    assert tx_queue_full(can.CanOperationError("Transmit buffer full"))
    assert not tx_queue_full(can.CanOperationError("Failed to transmit: Network is down", errno.ENETDOWN))
    assert not tx_queue_full(OSError(errno.ENODEV, "No such device"))


def test_exo_up_rejects_a_bad_can_spec():
    result = subprocess.run([sys.executable, "-m", "exo", "up", "--sim", "--can", "socketcan", "--duration", "0.1"],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "name the channel" in result.stderr
