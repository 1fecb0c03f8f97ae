"""`exo bridge`: the CAN bridge between the joint PCBs and Zenoh."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bridge", help="CAN bridge: joint states to Zenoh, checked setpoints to the PCBs")
    p.add_argument("--duration", type=float, metavar="SECONDS", help="stop after this many seconds")
    p.set_defaults(func=run, loop_process="bridge")


def run(args: argparse.Namespace) -> int:
    from bridge_can.bridge import run as run_bridge
    from exo.cli import config_from_args

    return run_bridge(config_from_args(args), duration_s=args.duration)
