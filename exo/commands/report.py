"""`exo report FILE.mcap ... --out DIR`: HTML page with PNG plots per run (several runs: one report
each in DIR/<run>/ and an index of them in DIR/index.html)."""

from __future__ import annotations

import argparse
import json
import sys

# Beyond the exit statuses every command shares (exo/cli.py: EXIT_STATUS); README agrees (a test checks).
EXIT_STATUS = {2: "a truncated recording (reported up to its last readable chunk)"}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("report", help="plots and summary of a recording as an HTML page")
    p.add_argument("files", nargs="+", metavar="FILE.mcap",
                   help="recordings: grouped into runs by the run id in their metadata (a rotated series is one run)")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (index.html + PNGs)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from exo import boundary
    from exo.cli import config_from_args

    config_from_args(args)  # logging level and config errors, as for every command
    files = boundary.recordings(args.files)
    boundary.output_dir(args.out, "--out")
    from recorder.report import report  # matplotlib: only once the input is known to be good

    summary = report(files, args.out)
    runs = summary.get("runs", [summary])
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        for run in runs:
            print(f"{run['index']}: {len(run['files'])} file(s), {run['messages']} messages, {run['duration_s']:.1f} s,"
                  f" {len(run['plots'])} plots")
        if "runs" in summary:
            print(f"{summary['index']}: index of {len(summary['runs'])} runs"
                  " (files of different runs are never merged)")
    for run in runs:
        if run.get("record_unheard"):  # a warning, not an error: what was recorded is reported
            print(f"exo report: the recorder finished without the last words of {', '.join(run['record_unheard'])}"
                  f" ({run['index']}): their last second may be missing", file=sys.stderr)
    truncated = [f for run in runs if not run["complete"] for f in run["files"]]
    if truncated:  # reported on what could be read; a truncated file is a user error, exit 2 (README)
        cut = ", ".join(map(str, truncated))
        print(f"exo report: truncated recording, reported up to its last readable chunk ({cut});"
              " recover it with `exo record --recover FILE`", file=sys.stderr)
        return 2
    return 0
