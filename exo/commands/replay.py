"""`exo replay FILE.mcap`: publish a recording into Zenoh with its original timing, or with
`--offline` re-run phase, period and trajectory on its inputs, and the bridge on its CAN frames and
setpoints (unless `--no-bridge`), and write their outputs to a new file."""

from __future__ import annotations

import argparse
import json

# Beyond the exit statuses every command shares (exo/cli.py: EXIT_STATUS); README agrees (a test checks).
EXIT_STATUS = {1: "no router reachable, or nothing matches --keys"}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", help="replay a recording into Zenoh, or --offline re-run the models on it")
    p.add_argument("files", nargs="+", metavar="FILE.mcap", help="recording (several: a rotated series)")
    p.add_argument("--rate", type=float, default=1.0, help="speed factor (2 = twice as fast; 0 = as fast as possible)")
    p.add_argument("--keys", metavar="PATTERN", help="only keys matching this key expression, e.g. 'exo/joint/**'")
    p.add_argument("--loop", action="store_true", help="start again at the end (until Ctrl-C)")
    p.add_argument("--restamp", action="store_true",
                   help="set stamp_ns to the time of publication, so live services accept the messages as fresh")
    p.add_argument("--live", action="store_true",
                   help="publish on the recorded keys, into the running loop (default: under replay/...,"
                        " where no live service listens); pilot commands and setpoints are left out while a"
                        " bridge is alive")
    p.add_argument("--allow-control", action="store_true",
                   help="(--live) replay pilot commands and setpoints even with a bridge alive; refused unless"
                        " the simulated PCBs run (exo up --sim)")
    p.add_argument("--offline", action="store_true", help="re-run the services on the recorded inputs (no Zenoh)")
    p.add_argument("--models", metavar="DIR", help="(--offline) model directory (default: the configured one)")
    p.add_argument("--out", metavar="NEW.mcap", help="(--offline) where to write the re-run outputs")
    p.add_argument("--json", metavar="PATH", help="(--offline) also write the comparison summary as JSON")
    p.add_argument("--no-bridge", action="store_true",
                   help="(--offline) re-run the models only, not the bridge on the recorded CAN frames (faster)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from exo import boundary
    from exo.cli import config_from_args

    cfg = config_from_args(args)
    files = boundary.recordings(args.files)
    if args.offline:
        import sys
        from pathlib import Path

        from exo.offline import OfflineError, rerun

        if not args.out:
            print("exo replay --offline needs --out NEW.mcap", file=sys.stderr)
            return 2
        boundary.output_file(args.out, "--out")
        if args.json:
            boundary.output_file(args.json, "--json")
        models = boundary.input_dir(Path(args.models) if args.models else cfg.resolve(cfg.models.dir), "--models")
        try:
            result = rerun(cfg, files, models, Path(args.out), with_bridge=not args.no_bridge)
        except OfflineError as exc:
            print(f"exo replay --offline: {exc}", file=sys.stderr)
            return 2
        print(result.describe())
        if args.json:
            boundary.write_text(args.json, json.dumps(result.to_dict(), indent=2))
        return 0
    import sys

    from recorder.replay import load, replay, select, without_control
    from shared import keys
    from shared.node import Node
    from shared.zenoh_session import TOOL_CONNECT_TIMEOUT_MS, unreachable

    messages = select(load(files), args.keys)
    if not messages:
        print(f"nothing to replay matching {args.keys!r}")
        return 1
    try:
        node = Node("replay", cfg, connect_timeout_ms=TOOL_CONNECT_TIMEOUT_MS)
    except ConnectionError:
        print(f"exo replay: {unreachable(cfg.zenoh, cfg.security, 'replay')}", file=sys.stderr)
        return 1
    with node:
        prefix = ""
        if not args.live:
            prefix = keys.REPLAY_PREFIX + "/"
        else:
            alive = node.alive()
            if "bridge" in alive and not (args.allow_control and "sim" in alive):
                if args.allow_control:
                    print("exo replay: --allow-control refused: a bridge is alive and no simulated PCBs run"
                          " (the joints may be real)", file=sys.stderr)
                    return 2
                messages, left_out = without_control(messages)
                if left_out:
                    print(f"exo replay: a bridge is alive: {left_out} pilot commands and setpoints left out",
                          file=sys.stderr)
        node.install_signal_handlers()
        node.start_health()
        sent = replay(node.session, messages, args.rate, args.loop, should_stop=lambda: node.stopping,
                      restamp=args.restamp, prefix=prefix)
        for key, n in sent.items():
            node.count(f"replayed:{key}", n)
    print(f"replayed {sum(sent.values())} messages on {len(sent)} keys" + (f" under {prefix}" if prefix else ""))
    return 0
