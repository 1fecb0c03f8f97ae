"""`exo eval --data FILE... --json OUT [--models DIR] [--plots DIR]`: evaluate shipped models.

`--fit-offset TABLE... --fit-offset-out FILE`: re-reference the phase model to a site's gait events
(its `phase_offset`, docs/phase.md) on tables that are never among the scored `--data`, then score.

Each model service of the process table (shared/processes.py) owns its evaluation in
`<its package>.evaluate` (services/<name>/evaluate.py), exposing
`evaluate(df, model_dir, cfg, plots_dir) -> dict`; the JSON holds one section per service.
"""

from __future__ import annotations

import argparse
import importlib
import json
import tempfile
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
    p.add_argument("--fit-offset", nargs="+", type=Path, metavar="TABLE",
                   help="fit the phase model's phase_offset on these tables (a site's own gait events: where its"
                        " cycles start), write the re-referenced model to --fit-offset-out and score --data with it;"
                        " a table among --data is refused (docs/phase.md, the phase convention)")
    p.add_argument("--fit-offset-out", type=Path, metavar="FILE",
                   help="the re-referenced phase model (with --fit-offset)")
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
    with tempfile.TemporaryDirectory(prefix="exo-eval-models-") as scoring:
        fit = None
        if args.fit_offset or args.fit_offset_out:
            fit = fit_offset(args, cfg, model_dir)
            model_dir = models_with(model_dir, Path(scoring), cfg.models.phase, args.fit_offset_out)
        result = evaluate(args, cfg, model_dir, sections)
    if fit is not None:
        result["phase_offset_fit"] = fit
        if isinstance(result.get("phase"), dict) and "model" in result["phase"]:
            result["phase"]["model"] = fit["model"]  # not the scoring folder's link, gone by now
    text = json.dumps(result, indent=2)
    boundary.write_text(args.json, text)
    print(text)
    return 0


def fit_offset(args: argparse.Namespace, cfg, model_dir: Path) -> dict:
    """`--fit-offset`: the phase model re-referenced to the tables' events, written to `--fit-offset-out`."""
    from exo import boundary
    from services.phase.evaluate import fit_phase_offset
    from services.phase.model import save_with_phase_offset
    from services.phase.net import load_model_set

    if not (args.fit_offset and args.fit_offset_out):
        raise boundary.UserError("--fit-offset and --fit-offset-out go together", "--fit-offset")
    scored = {p.resolve() for p in args.data}
    if reused := [str(p) for p in args.fit_offset if p.resolve() in scored]:
        raise boundary.UserError("an offset is never fitted on data used to score it: a --fit-offset table is"
                                 " also in --data", ", ".join(reused))
    boundary.stride_tables(args.fit_offset)
    boundary.output_file(args.fit_offset_out, "--fit-offset-out")
    df = scored_cycles(args.fit_offset)
    source = model_dir / cfg.models.phase
    models, _ = load_model_set(source)
    try:
        fit = fit_phase_offset(df, models, cfg)
    except ValueError as exc:
        raise boundary.UserError(f"--fit-offset: {exc}", ", ".join(map(str, args.fit_offset))) from exc
    fit["tables"] = [str(p) for p in args.fit_offset]
    save_with_phase_offset(source, args.fit_offset_out, fit["phase_offset"], fit)
    fit["model"] = str(args.fit_offset_out)
    return fit


def scored_cycles(paths):
    """The tables' individual cycles: group means are never an accuracy test set, nor a fit."""
    from shared.gaitdata import load_tables

    df = load_tables(paths)
    return df[~df["is_group_mean"]].reset_index(drop=True)


def models_with(model_dir: Path, scoring: Path, name: str, artifact: Path) -> Path:
    """`scoring`: `model_dir`'s artifacts, but `name` is `artifact` (links, nothing copied)."""
    for item in model_dir.iterdir():
        if item.name != name:
            (scoring / item.name).symlink_to(item.resolve())
    (scoring / name).symlink_to(Path(artifact).resolve())
    return scoring


def evaluate(args: argparse.Namespace, cfg, model_dir: Path, sections) -> dict:
    from exo.boundary import UserError
    from shared.artifact import ModelLoadError

    df = scored_cycles(args.data)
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
