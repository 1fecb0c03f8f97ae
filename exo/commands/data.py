"""`exo data import FORMAT PATH -o OUT.parquet`, `exo data info FILE...`, `exo data synth -o OUT.parquet`.

Every table written here goes through strict validation first (`write_table`): a bad table is
refused with the rows and columns at fault, and nothing is written.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

IMPORT_FORMATS = ("fukuchi", "embry", "c3d")


# Beyond the exit statuses every command shares (exo/cli.py: EXIT_STATUS); README agrees (a test checks).
EXIT_STATUS = {1: "`import`: the table does not validate (nothing written)"}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("data", help="gait data: import public datasets, inspect tables, synthesize gait")
    dsub = p.add_subparsers(dest="data_command", required=True, metavar="ACTION")
    imp = dsub.add_parser("import", help="convert a public dataset in its native format to a stride table")
    imp.add_argument("format", choices=IMPORT_FORMATS)
    imp.add_argument("path", type=Path, help="fukuchi: WBDS folder; embry: InclineExperiment.mat; c3d: file/folder")
    imp.add_argument("-o", "--out", type=Path, required=True, help="standard stride table (.parquet)")
    imp.add_argument("--check", type=Path, default=None,
                     help="c3d only: compare subjects and events with this standard table")
    imp.set_defaults(func=run_import)
    info = dsub.add_parser("info", help="subjects, speeds, cycles and joints of stride tables")
    info.add_argument("files", nargs="+", type=Path)
    info.add_argument("--json", action="store_true", help="print JSON instead of text")
    info.set_defaults(func=run_info)
    syn = dsub.add_parser("synth", help="write a synthetic stride table (tests and simulator, never accuracy)")
    syn.add_argument("-o", "--out", type=Path, required=True)
    syn.add_argument("--seed", type=int, default=0)
    syn.add_argument("--subjects", type=int, default=8)
    syn.add_argument("--speeds", type=float, nargs="+", default=[0.4, 0.8, 1.2])
    syn.add_argument("--cycles", type=int, default=5, help="cycles per subject and speed")
    syn.set_defaults(func=run_synth)


def _write(df, out: Path) -> int:
    from shared.gaitdata import TableValidationError, write_table

    try:
        write_table(df, out)
    except TableValidationError as err:
        print(f"exo data: refusing to write {out}:\n{err}")
        return 1
    print(f"wrote {out}: {len(df)} cycles, {df['subject_id'].nunique()} subjects")
    return 0


def _import_source(fmt: str, path: Path) -> Path:
    """fukuchi reads a folder, embry a file, c3d either."""
    from exo import boundary

    if fmt == "fukuchi" or (fmt == "c3d" and path.is_dir()):
        return boundary.input_dir(path, f"{fmt} source")
    return boundary.input_file(path, "any", f"{fmt} source")


def run_import(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from exo import boundary
    from exo.cli import config_from_args
    from shared.gaitdata.importers import formats

    config_from_args(args)
    boundary.output_file(args.out, "-o")
    if args.check is not None:
        if args.format != "c3d":
            raise boundary.UserError("--check applies to c3d only", args.check)
        boundary.stride_tables([args.check])
    source = _import_source(args.format, args.path)
    try:
        df = formats()[args.format](source, progress=lambda it: tqdm(list(it), desc=args.format, unit="item"))
    except (ValueError, OSError) as err:  # the importers' word for a file of the wrong layout
        raise boundary.UserError(f"cannot import as {args.format}: {err}", source) from err
    if "fukuchi" in df.attrs:
        choice = df.attrs["fukuchi"]
        print(f"fukuchi: hip abduction from HipAngle{choice['axis']}, sign per leg {choice['sign']}, "
              f"template correlations {json.dumps(choice['scores'])}")
    rc = 0
    if args.check is not None:
        import pandas as pd

        from shared.gaitdata.importers.c3d import check_against_table

        problems = check_against_table(df, pd.read_parquet(args.check))
        print(f"check against {args.check}: {len(problems)} mismatches")
        for line in problems[:50]:
            print("  " + line)
        rc = 1 if problems else 0
    return _write(df, args.out) or rc


def run_info(args: argparse.Namespace) -> int:
    from exo.boundary import stride_tables
    from shared.gaitdata import load_tables, summarize_table, validate_table

    for path in stride_tables(args.files):  # every file checked before the first is summarized
        df = load_tables([path])
        info = summarize_table(df)
        report = validate_table(df)
        info["valid"] = report.ok
        info["problems"] = len(report.issues)
        if args.json:
            print(json.dumps({"file": str(path), **info}, indent=2))
            continue
        joints = ", ".join(f"{j} {n}" for j, n in info["joints_present"].items())
        speeds = info["speed_m_s"]
        print(f"{path}{'  [SYNTHETIC]' if info['synthetic'] else ''}")
        print(f"  cycles {info['cycles']}, subjects {info['subjects']}, "
              + ", ".join(f"{k}: {v['subjects']} subjects/{v['cycles']} cycles" for k, v in info["datasets"].items()))
        print(f"  speed {speeds['min']:.2f}..{speeds['max']:.2f} m/s (median {speeds['median']:.2f}); classes "
              + ", ".join(f"{k}: {n}" for k, n in info["speed_classes_m_s"].items()))
        print(f"  joints present (cycles): {joints}; stride time known: {info['stride_time_known']}")
        print(f"  validation: {report}")
    return 0


def run_synth(args: argparse.Namespace) -> int:
    from exo.boundary import UserError, output_file
    from exo.cli import config_from_args
    from shared.gaitdata.synth import synthesize

    config_from_args(args)
    output_file(args.out, "-o")
    try:
        df = synthesize(n_subjects=args.subjects, speeds=tuple(args.speeds), cycles_per_speed=args.cycles,
                        seed=args.seed)
    except ValueError as err:  # an out-of-range option
        raise UserError(str(err)) from err
    return _write(df, args.out)
