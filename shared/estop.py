"""The e-stop latch, one rule for the whole loop (issue 33, item 4).

`estop` latches; while latched every command but the release (`stand`) is refused; the release
ends it and leads to standing from the pose the drives are held in, never straight to walking.
The bridge, which holds the drives, and the trajectory service, which must not plan a walk the
drives never make, apply this same rule to the same command stream; the bridge's `estop` fault
(active while latched, remembered by the router) is the latch as every tool reads it
(`latched_fault`): `exo pilot`, the console and the live view refuse before sending anything.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Literal

from shared.messages import Fault

RELEASE = "stand"
FAULT_CODE = "estop"  # the bridge's fault: active while latched
HOW_TO_RELEASE = "release it first with `exo pilot command --mode stand` (console: stand)"

Verdict = Literal["latch", "release", "refused", "accepted"]


class EstopLatch:
    def __init__(self) -> None:
        self.latched = False

    def on_command(self, mode: str) -> Verdict:
        """What a command does to the latch: `latch` (an e-stop, also a repeated one), `release`
        (a stand while latched), `refused` (anything else while latched) or `accepted`."""
        if mode == "estop":
            self.latched = True
            return "latch"
        if not self.latched:
            return "accepted"
        if mode == RELEASE:
            self.latched = False
            return "release"
        return "refused"


def latched_fault(faults: Iterable[Fault]) -> Fault | None:
    """The active e-stop among the faults the router remembers (the bridge's), None when clear."""
    found = [f for f in faults if f.code == FAULT_CODE and f.service == "bridge"]
    return found[-1] if found and found[-1].active else None


def always_sent(mode: str) -> bool:
    """A stop is always sent, and the release is what a latch waits for: neither needs the latch."""
    return mode in ("estop", RELEASE)


def refusal(mode: str, fault: Fault | None) -> str | None:
    """The one line a tool prints instead of sending `mode` while the e-stop is latched; None: send."""
    if fault is None or always_sent(mode):
        return None
    return f"{mode} refused: the e-stop is latched ({fault.message}); {HOW_TO_RELEASE}"
