"""`exo record`: the recorder process, and `exo record --recover FILE` to salvage a crashed recording."""

from __future__ import annotations

import argparse

# Beyond the exit statuses every command shares (exo/cli.py: EXIT_STATUS); README agrees (a test checks).
EXIT_STATUS = {1: "some messages could not be recorded"}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("record", help="record every message to MCAP (or --recover a truncated file)")
    p.add_argument("--out", metavar="PATH.mcap",
                   help="first file of the recording (default: <record.dir>/exo-<start time>.mcap); "
                        "rotated files get -001, -002, ... suffixes")
    p.add_argument("--duration", type=float, metavar="SECONDS", help="stop after this many seconds")
    p.add_argument("--recover", metavar="FILE.mcap", help="salvage a truncated recording into a valid file")
    p.add_argument("-o", "--output", metavar="OUT.mcap", help="(--recover) output file (default: FILE-recovered.mcap)")
    p.set_defaults(func=run, loop_process=lambda a: None if a.recover else "recorder")


def run(args: argparse.Namespace) -> int:
    from exo import boundary
    from exo.cli import config_from_args

    cfg = config_from_args(args)
    if args.recover:
        from recorder.recover import NothingToRecoverError, default_output, recover

        source = boundary.input_file(args.recover, "mcap", "--recover")
        output = boundary.output_file(args.output or default_output(source), "-o")
        if output.resolve() == source.resolve():
            raise boundary.UserError("--recover needs an output different from the damaged file", output)
        try:
            summary = recover(source, output)
        except NothingToRecoverError as exc:
            raise boundary.UserError(f"--recover: {exc}") from exc
        print(summary.describe())
        return 0
    from exo.supervisor import default_recording_path
    from recorder.recorder import run as run_recorder

    # Not checked: the recorder runs on without a writable folder, as a fault (docs/recording.md).
    return run_recorder(cfg, args.out or default_recording_path(cfg), duration_s=args.duration)
