"""The simulator process (`exo sim pcb`): PCBs on the configured bus, the simulated pilot announced.

In both modes the simulated pilot is a subject of the stride tables (a synthetic walker where none
exist); replay plays its gait, track only takes its profile and speed.

Its profile and speed are announced ONCE, at start (the router keeps them for the
services that start later: keys.LATCHED). A pilot command or profile given afterwards wins and stays
until the next one; `--no-announce` leaves the pilot to the operator (the loop starts standing)."""

from __future__ import annotations

import math

from bridge_can.bus import open_bus
from bridge_can.sim.faults import FaultSpec
from bridge_can.sim.motion import ReplayMotion, load_replay_table, select_cycle
from bridge_can.sim.pcb import PcbSimulator
from shared import keys
from shared.config import Config
from shared.node import Node

ANNOUNCE_MATCH_S = 3.0  # wait for the router's route before the one announcement


def run(cfg: Config, duration_s: float | None = None, mode: str | None = None, subject: str | None = None,
        speed_m_s: float | None = None, faults: list[str] | None = None, announce: bool = True,
        profile: dict[str, object] | None = None) -> int:
    mode = mode or cfg.sim.mode
    specs = [FaultSpec.parse(f) for f in faults or []]
    with Node("sim", cfg) as node:
        node.install_signal_handlers()
        df, synthetic = load_replay_table(cfg)
        cycle = select_cycle(df, subject if subject is not None else cfg.sim.subject,
                             speed_m_s if speed_m_s is not None else cfg.sim.speed_m_s, synthetic)
        replay = ReplayMotion(cycle) if mode == "replay" else None
        node.log.info("replaying" if replay else "tracking setpoints", subject=cycle.subject_key,
                      speed_m_s=round(cycle.speed_m_s, 3), stride_time_s=cycle.stride_time_s, synthetic=synthetic)
        profile = profile or cycle.profile
        bus = open_bus(cfg.can)
        sim = PcbSimulator(cfg, bus, mode, replay, specs, node)
        node.health_extra.append(sim.health)
        profile_pub = node.publisher(keys.PILOT_PROFILE)
        command_pub = node.publisher(keys.PILOT_COMMAND)

        def announce_pilot() -> None:
            if profile is not None and profile_pub.wait_matched(ANNOUNCE_MATCH_S):
                profile_pub.put(**profile)
            walk = math.isfinite(cycle.speed_m_s)
            if walk and command_pub.wait_matched(ANNOUNCE_MATCH_S):
                command_pub.put(mode="walk", speed_m_s=min(max(cycle.speed_m_s, 0.0), 3.0))
            node.log.info("pilot announced once", profile=profile is not None, walk=walk)

        sim.start()
        try:
            if announce:
                announce_pilot()
            node.run_until_stopped(duration_s)
        finally:
            sim.stop()
            bus.shutdown()
    return 0
