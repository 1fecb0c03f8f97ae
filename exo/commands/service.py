"""`exo service NAME`: run one model service (a row of shared/processes.py with a core) alone."""

from __future__ import annotations

import argparse
import logging
import os
import sys

from shared import processes


def register(sub: argparse._SubParsersAction) -> None:
    names = [p.name for p in processes.model_services()]
    p = sub.add_parser("service", help="run one service process: " + ", ".join(names))
    p.add_argument("name", choices=names)
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.set_defaults(func=run, loop_process=lambda a: a.name)


def run(args: argparse.Namespace) -> int:
    from exo.boundary import input_dir
    from exo.cli import config_from_args
    from shared.service import run_core

    cfg = config_from_args(args)
    input_dir(cfg.resolve(cfg.models.dir), "models.dir")  # each service names its own model file's faults
    code = run_core(processes.entry(args.name).core_class(), cfg, duration_s=args.duration)
    # Its session closed and its last outputs sent, the process leaves without the interpreter's
    # teardown: there, a native (Zenoh) thread still calling into Python was ended mid-call and the
    # process aborted ("FATAL: exception not rethrown", SIGABRT) after a clean stop, which systemd and
    # the supervisor took for a crash (seen twice in full test runs, under load).
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
