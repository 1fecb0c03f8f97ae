"""`exo eval --data FILE... --json OUT [--models DIR] [--plots DIR]`: evaluate shipped models.

Each model service of the process table (shared/processes.py) owns its evaluation in
`<its package>.evaluate` (services/<name>/evaluate.py), exposing
`evaluate(df, model_dir, cfg, plots_dir) -> dict`; the JSON holds one section per service.
"""

from __future__ import annotations

import argparse
import importlib
import json
from pathlib import Path

from shared.processes import entry, trained_services

SECTIONS = tuple(p.name for p in trained_services())


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="evaluate the models on standard stride tables")
    p.add_argument("--data", nargs="+", type=Path, required=True, help="standard stride tables")
    p.add_argument("--json", type=Path, required=True, help="write the metrics here")
    p.add_argument("--models", type=Path, default=None, help="model folder (default: models.dir)")
    p.add_argument("--plots", type=Path, default=None, help="write PNG plots here")
    p.add_argument("--only", choices=SECTIONS, action="append", help="evaluate only these parts")
    p.add_argument("--robustness", action="store_true",
                   help="also re-run phase and trajectory under domain shifts (offsets, gains, noise, period error)")
    p.add_argument("--robustness-persons", type=int, default=8, metavar="N",
                   help="persons in the robustness runs (default 8: the ones with the most joints)")
    p.add_argument("--robustness-cycles", type=int, default=6, metavar="M",
                   help="cycles per person and joint set in the robustness runs (default 6)")
    p.add_argument("--cross-pipeline", action="store_true",
                   help="also train the knee models on one Rehazenter pipeline and score the persons in both"
                        " tables on each (needs moissenet2019 and schreiber2019 among --data)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from exo import boundary
    from exo.cli import config_from_args

    cfg = config_from_args(args)
    boundary.output_file(args.json, "--json")
    if args.plots:
        boundary.output_dir(args.plots, "--plots")
    model_dir = boundary.input_dir(args.models or cfg.resolve(cfg.models.dir),
                                   "--models" if args.models else "models.dir")
    sections = args.only or SECTIONS
    if args.robustness and min(args.robustness_persons, args.robustness_cycles) < 1:
        raise boundary.UserError("--robustness-persons and --robustness-cycles must be >= 1",
                                 f"{args.robustness_persons}, {args.robustness_cycles}")
    for name in sections:
        boundary.input_file(model_dir / getattr(cfg.models, name), "artifact", f"{name} model")
    boundary.stride_tables(args.data)
    result = evaluate(args, cfg, model_dir, sections)
    text = json.dumps(result, indent=2)
    boundary.write_text(args.json, text)
    print(text)
    return 0


def evaluate(args: argparse.Namespace, cfg, model_dir: Path, sections) -> dict:
    from exo.boundary import UserError
    from shared.artifact import ModelLoadError
    from shared.gaitdata import load_tables

    df = load_tables(args.data)
    df = df[~df["is_group_mean"]].reset_index(drop=True)  # group means are never an accuracy test set
    result: dict = {
        "data": {"files": [str(p) for p in args.data], "cycles": len(df),
                 "subjects": int(df["subject_key"].nunique()),
                 "synthetic": bool((df["dataset"] == "synthetic").any())},
        "models": str(model_dir),
    }
    for name in sections:
        module = importlib.import_module(f"{entry(name).package}.evaluate")
        plots = args.plots / name if args.plots else None
        try:
            result[name] = module.evaluate(df, model_dir, cfg, plots, data_paths=tuple(args.data))
        except ModelLoadError as exc:  # the message names the file
            raise UserError(f"{name} model: {exc}") from exc
    if getattr(args, "robustness", False):
        from exo.robustness import robustness

        result["robustness"] = robustness(df, model_dir, cfg, sections, args.robustness_persons,
                                          args.robustness_cycles, args.plots / "robustness" if args.plots else None)
    if getattr(args, "cross_pipeline", False):
        from exo.cross_pipeline import cross_pipeline
        from services.trajectory.generator import TrajectoryModel

        knee = TrajectoryModel.load(model_dir / cfg.models.trajectory, cfg).joints.get("knee_flexion")
        result["cross_pipeline"] = cross_pipeline(df, cfg, sections, knee.anchor_gain if knee else 1.0)
    return result
