"""`exo router`: the embedded Zenoh router (a Python session in router mode)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("router", help="run the embedded Zenoh router on the configured endpoints")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.set_defaults(func=run, loop_process="router")


def run(args: argparse.Namespace) -> int:
    from exo.acl_log import AclDenials
    from exo.bus_memory import BusMemory
    from exo.cli import config_from_args
    from shared.node import Node
    from shared.security import secure_endpoints

    cfg = config_from_args(args)
    denials = AclDenials() if cfg.security.enabled else None
    with Node("router", cfg, mode="router") as node:
        if denials is not None:
            denials.attach(node)
        _memory = BusMemory(node)
        node.install_signal_handlers()
        listen = secure_endpoints(cfg.zenoh.router_listen) if denials else cfg.zenoh.router_listen
        node.log.info("router listening", endpoints=",".join(listen), secure=cfg.security.enabled)
        node.run_until_stopped(args.duration)
    return 0
