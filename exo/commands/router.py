"""`exo router`: the embedded Zenoh router (a Python session in router mode)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("router", help="run the embedded Zenoh router on the configured endpoints")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.set_defaults(func=run)


def remember_last_fault(node):
    """Answer Zenoh queries on `exo/fault` with the newest fault (what `exo status` shows). The
    router runs in every deployment (`exo up` and systemd alike), so the answer is always there."""
    from shared import keys
    from shared.messages import encode

    last: list[bytes] = []

    def on_fault(fault, _key: str) -> None:
        last[:] = [encode(fault)]

    def answer(query) -> None:  # zenoh.Query
        if last:
            query.reply(keys.FAULT, last[0])

    node.subscribe(keys.FAULT, on_fault)
    return node.session.declare_queryable(keys.FAULT, answer)  # undeclared with the session


def run(args: argparse.Namespace) -> int:
    from exo.cli import config_from_args
    from shared.node import Node

    cfg = config_from_args(args)
    with Node("router", cfg, mode="router") as node:
        _queryable = remember_last_fault(node)
        node.install_signal_handlers()
        node.log.info("router listening", endpoints=",".join(cfg.zenoh.router_listen))
        node.run_until_stopped(args.duration)
    return 0
