"""`exo bench --json OUT`: every benchmark in one run, with the environment recorded."""

from __future__ import annotations

import argparse
import time
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="latency, inference, bridge and recorder benchmarks in one run")
    p.add_argument("--json", type=Path, required=True, help="write the results here")
    p.add_argument("--models", type=Path, default=None, help="model folder (default: models.dir)")
    p.add_argument("--e2e-seconds", type=float, default=30.0, help="end-to-end latency run (default 30)")
    p.add_argument("--bridge-seconds", type=float, default=60.0, help="bridge throughput run (default 60)")
    p.add_argument("--can", metavar="INTERFACE:CHANNEL",
                   help="bridge run on this bus, e.g. socketcan:vcan0 (default: udp_multicast)")
    p.add_argument("--recorder-seconds", type=float, default=10.0, help="recorder throughput run (default 10)")
    p.add_argument("--soak", type=float, metavar="MINUTES",
                   help="instead: the whole simulated loop with recording for MINUTES, one core kept busy"
                        " (drops, gaps, malformed, RSS over time as a PNG beside --json, latency per minute)")
    p.add_argument("--no-busy-core", action="store_true", help="(--soak) without the second busy process")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from bench.bench_bridge import bench_bridge
    from bench.bench_e2e import bench_cache_cost, bench_e2e
    from bench.bench_models import bench_models
    from bench.bench_recorder import bench_recorder
    from bench.bench_secure import bench_secure
    from bench.env import environment, print_and_save
    from exo import boundary
    from exo.cli import config_from_args

    cfg = config_from_args(args)  # validates the config and sets the log level
    boundary.output_file(args.json, "--json")
    if args.soak is not None:
        from bench.bench_soak import bench_soak

        files = args.json.parent / f"{args.json.stem}-files"
        print_and_save({"soak": bench_soak(args.soak, not args.no_busy_core, files)}, args.json)
        return 0
    boundary.input_dir(args.models or cfg.resolve(cfg.models.dir), "--models")
    started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    t0 = time.monotonic()
    result: dict = {"env": environment(), "started": started}
    steps = (
        ("models", lambda: bench_models(args.models)),
        ("latency", lambda: bench_e2e(args.e2e_seconds)),
        ("latency_secure", lambda: bench_e2e(args.e2e_seconds, live_client=False, secure=True)),
        ("auth_round_trip", lambda: bench_secure()),
        ("cache_cost", lambda: bench_cache_cost(args.e2e_seconds)),
        ("bridge", lambda: bench_bridge(args.bridge_seconds, args.can)),
        ("recorder", lambda: bench_recorder(args.recorder_seconds)),
    )
    for name, step in steps:
        print(f"exo bench: {name} ...", flush=True)
        out = step()
        if name == "models":
            result.update(out)
        else:
            result[name] = out
    result["wall_s"] = round(time.monotonic() - t0, 1)
    print_and_save(result, args.json)
    return 0
