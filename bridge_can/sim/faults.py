"""Fault injection for the simulated PCBs, from CLI strings or Python: `KIND[:key=value,...]`.

    silence:node=4,start=1.5,for=0.5   node 4 sends nothing from 1.5 s to 2.0 s after start
    drop:p=0.3                         every node drops 30 % of its frames, forever
    delay:node=2,ms=200                node 2's frames arrive 200 ms late
    corrupt_bytes / corrupt_length / corrupt_counter / duplicate / status:flags=1

Keys: node (default: all nodes), start and for (seconds, relative to when it is injected),
p (fraction of frames affected, default 1), ms (delay), flags (status bits, default overcurrent).
"""

from __future__ import annotations

import random
from dataclasses import dataclass, replace

from shared.messages import STATUS_OVERCURRENT

KINDS = ("drop", "delay", "corrupt_bytes", "corrupt_length", "corrupt_counter", "duplicate", "silence", "status")


@dataclass(frozen=True)
class FaultSpec:
    kind: str
    node: int | None = None
    start_s: float = 0.0
    duration_s: float | None = None
    probability: float = 1.0
    delay_ms: float = 0.0
    flags: int = STATUS_OVERCURRENT

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"unknown fault {self.kind!r}; one of {', '.join(KINDS)}")
        if not 0.0 <= self.probability <= 1.0:
            raise ValueError(f"fault {self.kind}: p must be in [0, 1]")

    @classmethod
    def parse(cls, text: str) -> FaultSpec:
        kind, _, rest = text.partition(":")
        names = {"node": ("node", int), "start": ("start_s", float), "for": ("duration_s", float),
                 "p": ("probability", float), "ms": ("delay_ms", float), "flags": ("flags", lambda v: int(v, 0))}
        fields: dict[str, object] = {}
        for item in filter(None, rest.split(",")):
            key, sep, value = item.partition("=")
            if not sep or key not in names:
                raise ValueError(f"fault {text!r}: bad option {item!r} (keys: {', '.join(names)})")
            attr, conv = names[key]
            fields[attr] = conv(value)
        return cls(kind.strip(), **fields)  # type: ignore[arg-type]

    def applies(self, node: int, t_s: float) -> bool:
        if self.node is not None and self.node != node:
            return False
        return self.start_s <= t_s and (self.duration_s is None or t_s < self.start_s + self.duration_s)


class FaultInjector:
    """The active faults; `at_s` makes a spec's start relative to the moment it is injected."""

    def __init__(self, specs: list[FaultSpec] | tuple[FaultSpec, ...] = (), seed: int = 0) -> None:
        self.specs = list(specs)
        self.rng = random.Random(seed)

    def inject(self, spec: FaultSpec, at_s: float = 0.0) -> None:
        self.specs.append(replace(spec, start_s=spec.start_s + at_s))

    def clear(self) -> None:
        self.specs = []

    def active(self, kind: str, node: int, t_s: float) -> FaultSpec | None:
        for spec in self.specs:
            if spec.kind == kind and spec.applies(node, t_s) and (
                spec.probability >= 1.0 or self.rng.random() < spec.probability
            ):
                return spec
        return None
