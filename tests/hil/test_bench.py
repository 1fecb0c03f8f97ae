"""`exo bench`'s bridge run on socketcan (bench/bench_bridge.py with --can socketcan:vcan0): it runs and
reports; the figures themselves go to docs/benchmarks.md, not into assertions."""

from __future__ import annotations

import json

from bench.bench_bridge import bench_bridge
from hil.conftest import GUEST_TIME_TRAVEL


def test_bench_bridge_on_socketcan_reports_throughput_loss_and_cpu(vcan0, capsys):
    # Production rates (6 x 500 Hz state frames). In the guest the figures are virtual time's: CPU
    # work costs no guest time there, so its frames/s and CPU share are not the machine's.
    result = bench_bridge(5.0, f"socketcan:{vcan0}")
    where = f"user-mode Linux, time-travel={GUEST_TIME_TRAVEL}: not real timing" if GUEST_TIME_TRAVEL else "native"
    with capsys.disabled():
        print(f"\nbench_bridge on socketcan:{vcan0} ({where}): "
              f"{json.dumps(result)}")
    assert result["can"] == f"socketcan:{vcan0}"
    assert result["bridge_frames_in"] > 0 and result["frames_per_s"] > 0
    assert result["setpoints_published"] > 0
    if GUEST_TIME_TRAVEL == "inf-cpu":
        # CPU work costs no virtual time: nothing can fall behind. Its CPU share is no figure of the
        # bridge there: the guest charges CPU time by ticks that the host's scheduling places (0.0 on
        # an idle machine, 0.936 beside two busy processes, all else identical), so it is not asserted.
        nonzero = {k: result[k] for k in ("lost", "stale") if result[k] != 0}
        assert not nonzero, f"must be 0 on virtual time: {nonzero} (whole result above)"
        assert result["setpoints_sent"] == result["setpoints_published"], result
    else:
        assert 0.0 < result["cpu_share"] <= 1.5
        assert result["lost"] >= 0
