"""`exo sim pcb`: the six simulated joint PCBs on the configured CAN bus."""

from __future__ import annotations

import argparse

from shared.config import ConfigError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="simulators (pcb: the six joint PCBs on the CAN bus)")
    what = p.add_subparsers(dest="sim_target", metavar="TARGET", required=True)
    pcb = what.add_parser("pcb", help="emulate the joint PCBs: replay real gait cycles or track setpoints")
    pcb.add_argument("--mode", choices=["replay", "track"], help="default: config sim.mode")
    pcb.add_argument("--subject", help="replayed subject (id or dataset/id); default: config sim.subject")
    pcb.add_argument("--speed", type=float, help="replay the trial nearest this speed, m/s")
    pcb.add_argument("--duration", type=float, metavar="SECONDS", help="stop after this many seconds")
    pcb.add_argument("--fault", action="append", metavar="SPEC",
                     help="inject a fault, e.g. silence:node=4,start=2,for=1 (see docs/can_protocol.md)")
    pcb.add_argument("--no-announce", action="store_true",
                     help="do not announce the replayed subject's profile and speed as the pilot's")
    pcb.add_argument("--profile", metavar="AGE,SEX,HEIGHT_M,MASS_KG",
                     help="announce this pilot profile instead of the replayed subject's")
    pcb.set_defaults(func=run, loop_process="sim")


def parse_profile(text: str) -> dict[str, object]:
    try:
        age, sex, height, mass = (part.strip() for part in text.split(","))
        return {"age_years": float(age), "sex": sex.upper(), "height_m": float(height), "mass_kg": float(mass)}
    except ValueError as exc:
        raise ConfigError(f"--profile expects AGE,SEX,HEIGHT_M,MASS_KG, got {text!r}") from exc


def run(args: argparse.Namespace) -> int:
    from bridge_can.sim.process import run as run_sim
    from exo.cli import config_from_args

    cfg = config_from_args(args)
    profile = parse_profile(args.profile) if args.profile else None
    try:
        return run_sim(cfg, args.duration, args.mode, args.subject, args.speed, args.fault,
                       announce=not args.no_announce, profile=profile)
    except ValueError as exc:  # bad fault spec, unknown subject
        raise ConfigError(str(exc)) from exc

