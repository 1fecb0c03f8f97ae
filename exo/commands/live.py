"""`exo live`: the live bus as a Foxglove WebSocket server, with gated console commands (docs/live.md)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("live", help="serve the live bus to Foxglove on ws://live.host:live.port (docs/live.md)")
    p.add_argument("--duration", type=float, metavar="SECONDS", help="stop after this many seconds")
    p.set_defaults(func=run, loop_process="live")


def run(args: argparse.Namespace) -> int:
    from exo.cli import config_from_args
    from exo.live import run as run_live

    return run_live(config_from_args(args), duration_s=args.duration)
