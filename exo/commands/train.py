"""`exo train phase|period|trajectory|all`: train shipped models from standard stride tables.

Each model service of the process table (shared/processes.py) owns its training in
`<its package>.train` (services/<name>/train.py), exposing
`train(paths, out_dir, report_dir, cfg, seed) -> dict` (a summary; the artifact goes to
`out_dir / cfg.models.<name>`).
"""

from __future__ import annotations

import argparse
import importlib
import json
from pathlib import Path

from shared.processes import entry, trained_services

MODELS = tuple(p.name for p in trained_services())


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train models: " + ", ".join(MODELS) + ", or all")
    p.add_argument("model", choices=(*MODELS, "all"))
    p.add_argument("--data", nargs="+", type=Path, help="standard stride tables (default: data.dir's tables)")
    p.add_argument("--out", type=Path, default=None, help="artifact folder (default: models.dir)")
    p.add_argument("--report", type=Path, default=None, help="write a JSON + PNG training report here")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from exo import boundary
    from exo.cli import config_from_args
    from shared.gaitdata import standard_table_paths

    cfg = config_from_args(args)
    out_dir = boundary.output_dir(args.out or cfg.resolve(cfg.models.dir), "--out" if args.out else "models.dir")
    if args.report:
        boundary.output_dir(args.report, "--report")
    if args.data:
        paths = boundary.stride_tables(args.data)
    else:
        paths = boundary.stride_tables(standard_table_paths(boundary.input_dir(cfg.data_dir, "data.dir")))
        if not paths:
            raise boundary.UserError("no stride tables in data.dir; pass --data", cfg.data_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    summaries = {}
    for name in MODELS if args.model == "all" else (args.model,):
        module = importlib.import_module(f"{entry(name).package}.train")
        report = args.report / name if args.report else None
        summaries[name] = module.train(list(paths), out_dir, report, cfg, seed=args.seed)
    print(json.dumps(summaries, indent=2, default=str))
    return 0
