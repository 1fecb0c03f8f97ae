"""`exo up`: the whole controller, every part its own process."""

from __future__ import annotations

import argparse

from shared.loop_lock import LoopBusyError, LoopLock

# Beyond the exit statuses every command shares (exo/cli.py: EXIT_STATUS); README agrees (a test checks).
EXIT_STATUS = {1: "a process failed past its restart budget",
               2: "a loop already runs on these endpoints in this network namespace (its PID named)"}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("up", help="start the router and every process; Ctrl-C stops all")
    p.add_argument("--sim", action="store_true", help="simulated joint PCBs on the CAN bus")
    p.add_argument("--can", metavar="INTERFACE:CHANNEL",
                   help="the CAN bus, e.g. socketcan:vcan0 or socketcan:can0 (default: config can.interface/"
                        "channel; --sim on the in-process `virtual` bus uses udp_multicast)")
    p.add_argument("--duration", type=float, metavar="SECONDS", help="run this long, then stop cleanly")
    p.add_argument("--record", metavar="PATH.mcap", help="record every message to this MCAP file")
    p.add_argument("--no-record", action="store_true", help="do not start the recorder")
    p.add_argument("--sim-mode", choices=["track", "replay"],
                   help="(--sim) track: closed loop, the joints follow the setpoints (default: config sim.mode);"
                        " replay: they play the subject's recorded gait whatever is commanded (estimator evaluation)")
    p.add_argument("--subject", help="(--sim) simulate this subject of the standard stride table")
    p.add_argument("--speed", type=float, help="(--sim) replay cycles at about this speed, m/s")
    p.add_argument("--no-announce", action="store_true",
                   help="(--sim) do not announce the simulated subject as the pilot: the loop starts standing"
                        " until `exo pilot command --mode walk`")
    p.add_argument("--secure", action="store_true",
                   help="mutual TLS and the access rules on the bus (security.enabled; docs/security.md)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from bridge_can.bus import can_overrides, simulated_bus
    from exo.boundary import output_file
    from exo.cli import config_from_args, global_argv
    from exo.supervisor import Supervisor, default_recording_path, process_specs
    from shared.log import get_logger

    secure = {"security.enabled": True} if args.secure else {}
    cfg = config_from_args(args, secure)
    if args.record and not args.no_record:  # an explicit path must be writable; record.dir may appear later
        output_file(args.record, "--record")
    can = can_overrides(args.can, cfg.sim.udp_channel) if args.can else {}
    if args.sim and not can and cfg.can.interface == "virtual":
        # Separate processes cannot share python-can's in-process `virtual` bus: the simulated PCBs
        # and the bridge meet on an interface-local IPv6 multicast group that never leaves the host.
        channel, line = simulated_bus(cfg.sim.udp_channel)  # where none works: one line, exit 2, nothing started
        get_logger("supervisor").info(line)
        can = {"can.interface": "udp_multicast", "can.channel": channel}
    cfg = config_from_args(args, {**secure, **can})
    record = None if args.no_record else (args.record or default_recording_path(cfg))
    sim_args = []
    if args.subject:
        sim_args += ["--subject", args.subject]
    if args.speed is not None:
        sim_args += ["--speed", str(args.speed)]
    if args.no_announce:
        sim_args.append("--no-announce")
    if args.sim_mode:
        sim_args += ["--mode", args.sim_mode]
    child_argv = global_argv(args) + [a for key, value in can.items() for a in ("--set", f"{key}={value}")]
    if args.secure:
        child_argv += ["--set", "security.enabled=true"]
    specs = process_specs(cfg, args.sim, record, sim_args)
    if cfg.security.enabled:  # every identity checked before anything starts: one clear line, exit 2
        from shared.security import check_credentials, role_of, security_dir

        for name in ["supervisor", *(s.name for s in specs)]:
            check_credentials(security_dir(cfg.security.dir), role_of(name, cfg.security.role))
        if args.secure and not config_from_args(args).security.enabled:
            # The operator's tools read the site config, not this flag: without it they cannot connect.
            get_logger("supervisor").warning(
                "security is on for this loop only: exo pilot, exo status and exo live connect to it once it"
                f" is the site setting: `exo certs enable {security_dir(cfg.security.dir)}`")
    with hold_loop(cfg, specs):
        return Supervisor(cfg, specs, child_argv).run(args.duration)


def hold_loop(cfg, specs) -> LoopLock:
    """The loop's lock, taken before anything starts (issue 33): a second `exo up` on these endpoints,
    or one beside processes of this loop that systemd or a shell started, exits 2 naming what runs."""
    lock = LoopLock(cfg.zenoh, "supervisor").acquire()
    for spec in specs:
        other = LoopLock(cfg.zenoh, spec.name)
        if other.is_held():
            lock.release()
            raise LoopBusyError(other.busy_message())
    return lock
