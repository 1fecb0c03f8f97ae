"""`exo pilot command|profile|show`: the stand-in for the handles' buttons and the pilot's status display.

    exo pilot command --mode walk --speed 0.6
    exo pilot profile --age 30 --sex F --height 1.70 --mass 62     # also persisted in pilot.state_file
    exo pilot show
    exo pilot console          # a session kept open: one line per command, e-stop at once

Each publish is ONE message: the command waits until a subscriber's route exists (so the message is
not lost) and lingers briefly so the session flushes it before closing; it never re-sends.
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import msgspec

from shared.errors import ExoError

MATCH_TIMEOUT_S = 3.0
FLUSH_S = 0.2


# Beyond the exit statuses every command shares (exo/cli.py: EXIT_STATUS); README agrees (a test checks).
EXIT_STATUS = {1: "no router reachable, or a command refused while the e-stop is latched"}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("pilot", help="announce the pilot's walk command or profile; show the pilot")
    actions = p.add_subparsers(dest="pilot_action", metavar="ACTION", required=True)
    c = actions.add_parser("command", help="publish a walk command on exo/pilot/command")
    c.add_argument("--mode", required=True, choices=["stand", "walk", "stop", "hold", "estop"],
                   help="stand/stop: to the upright standing pose; hold: freeze where commanded; estop: latched stop")
    c.add_argument("--speed", type=float, default=None, help="m/s, 0..3 (default: pilot.speed_m_s)")
    c.add_argument("--wait", type=float, default=MATCH_TIMEOUT_S, help="seconds to wait for a subscriber")
    c.set_defaults(func=run_command)
    f = actions.add_parser("profile", help="publish and persist the pilot profile on exo/pilot/profile")
    f.add_argument("--age", type=float, required=True, help="years, 5..100")
    f.add_argument("--sex", required=True, choices=["F", "M"])
    f.add_argument("--height", type=float, required=True, help="metres, 1.0..2.3")
    f.add_argument("--mass", type=float, required=True, help="kg, 20..200")
    f.add_argument("--wait", type=float, default=MATCH_TIMEOUT_S, help="seconds to wait for a subscriber")
    f.set_defaults(func=run_profile)
    s = actions.add_parser("show", help="what the running loop was last given, and the saved profile")
    s.set_defaults(func=run_show)
    k = actions.add_parser("console", help="keep a session open: type walk [SPEED] | stand | stop | hold | estop"
                                           " (or w/s/x/h/e), one per line; the message leaves at once")
    k.set_defaults(func=run_console)


class PilotInputError(ExoError, ValueError):
    pass


def _validated(cls: type, fields: dict) -> dict:
    """Check `fields` against the message schema; PilotInputError names the offending option."""
    for name, value in fields.items():
        if isinstance(value, float) and not math.isfinite(value):
            raise PilotInputError(f"{name} must be a finite number, got {value}")
    try:
        msgspec.convert({"stamp_ns": 0, "source": "pilot", "seq": 0, **fields}, cls)
    except msgspec.ValidationError as exc:
        raise PilotInputError(str(exc)) from exc
    return fields


class NoRouterError(ExoError, ConnectionError):
    pass


def connect(cfg, name: str):
    from shared.node import Node
    from shared.zenoh_session import TOOL_CONNECT_TIMEOUT_MS, unreachable

    try:
        return Node(name, cfg, connect_timeout_ms=TOOL_CONNECT_TIMEOUT_MS)
    except ConnectionError as exc:
        raise NoRouterError(unreachable(cfg.zenoh, cfg.security, name)) from exc


class EstopLatchedError(ExoError, RuntimeError):
    """A command other than the release while the e-stop is latched (shared/estop.py)."""


def estop_refusal(session, mode: str) -> str | None:
    """The line that refuses `mode` while the router remembers the bridge's e-stop active; None: send."""
    from exo.bus_memory import remembered_faults
    from shared.estop import always_sent, latched_fault, refusal

    if always_sent(mode):
        return None  # no query of the router: an e-stop leaves without it
    return refusal(mode, latched_fault(remembered_faults(session)))


def publish_once(cfg, key: str, fields: dict, wait_s: float) -> bool:
    """Publish one message on `key`; True when a subscriber was matched before sending. A walk
    command while the e-stop is latched is not sent (EstopLatchedError)."""
    with connect(cfg, "pilot") as node:
        refused = estop_refusal(node.session, fields["mode"]) if key.endswith("/command") else None
        if refused:
            raise EstopLatchedError(refused)
        pub = node.publisher(key)
        matched = pub.wait_matched(wait_s)
        if not matched:
            node.log.warning("no subscriber matched; publishing anyway", key=key, waited_s=wait_s)
        pub.put(**fields)
        time.sleep(FLUSH_S)
    return matched


def _fail(exc: Exception) -> int:
    print(f"exo pilot: invalid input: {exc}", file=sys.stderr)
    return 2


def run_command(args: argparse.Namespace) -> int:
    from exo.cli import config_from_args
    from shared import keys
    from shared.messages import WalkCommand

    cfg = config_from_args(args)
    speed = cfg.pilot.speed_m_s if args.speed is None else args.speed
    try:
        fields = _validated(WalkCommand, {"mode": args.mode, "speed_m_s": float(speed)})
    except PilotInputError as exc:
        return _fail(exc)
    line = fields["mode"] == "estop" and _estop_line(cfg)
    try:
        matched = publish_once(cfg, keys.PILOT_COMMAND, fields, args.wait)
    except NoRouterError as exc:
        told = "; the bridge got the e-stop on its line, the other services did not" if line else ""
        print(f"exo pilot: {exc}{told}", file=sys.stderr)
        return 1
    except EstopLatchedError as exc:
        print(f"exo pilot: {exc}", file=sys.stderr)
        return 1
    print(f"published {keys.PILOT_COMMAND}: mode={fields['mode']} speed_m_s={fields['speed_m_s']}"
          + ("" if matched else " (no subscriber was listening)")
          + (" (and on the bridge's e-stop line)" if line else ""))
    return 0


def _estop_line(cfg) -> bool:
    """First the bridge's own line (shared/estop_line.py): no Zenoh start-up between a shell and the stop."""
    from shared.estop_line import send_estop, socket_path

    return send_estop(socket_path(cfg.bridge.estop_socket, cfg.zenoh.connect))


def run_profile(args: argparse.Namespace) -> int:
    from exo.cli import config_from_args
    from shared import keys
    from shared.pilot_state import PilotStateError, validate_profile, write_profile

    cfg = config_from_args(args)
    raw = {"age_years": args.age, "sex": args.sex, "height_m": args.height, "mass_kg": args.mass}
    try:
        if any(not math.isfinite(v) for k, v in raw.items() if k != "sex"):
            raise PilotStateError("age, height and mass must be finite numbers")
        fields = validate_profile(raw)
    except PilotStateError as exc:
        return _fail(exc)
    from exo.boundary import output_file
    from shared.pilot_state import state_path

    output_file(state_path(cfg), "pilot.state_file")
    path = write_profile(cfg, fields)
    try:
        matched = publish_once(cfg, keys.PILOT_PROFILE, fields, args.wait)
    except NoRouterError as exc:
        print(f"exo pilot: {exc} (the profile was saved to {path})", file=sys.stderr)
        return 1
    print(f"published {keys.PILOT_PROFILE}: " + " ".join(f"{k}={v}" for k, v in fields.items())
          + ("" if matched else " (no subscriber was listening)") + f"; saved to {path}")
    return 0


def on_the_bus(cfg) -> dict[str, dict] | None:
    """The newest command and profile the router holds (what the running services were last given,
    keys.LATCHED); None without a router."""
    from shared import keys

    try:
        node = connect(cfg, "pilot-show")
    except NoRouterError:
        return None
    with node:
        return {key: {f: getattr(msg, f) for f in msg.__struct_fields__ if f not in ("stamp_ns", "seq")}
                for key, msg in node.latest(keys.ALL_PILOT)}


def run_show(args: argparse.Namespace) -> int:
    from exo.cli import config_from_args
    from shared import keys
    from shared.pilot_state import PROFILE_FIELDS, PilotStateError, read_profile

    cfg = config_from_args(args)
    try:
        saved, source = read_profile(cfg)
    except PilotStateError as exc:
        print(f"exo pilot: {exc}", file=sys.stderr)
        return 2
    live = on_the_bus(cfg)
    if live is None:
        print("running loop: no router reachable")
    else:
        command, profile = live.get(keys.PILOT_COMMAND), live.get(keys.PILOT_PROFILE)
        print("running loop, command: " + ("none yet (the services start in `stand`)" if command is None else
                                           f"mode={command['mode']} speed_m_s={command['speed_m_s']}"
                                           f" (from {command['source']})"))
        print("running loop, profile: " + ("none announced (the services use the saved one below)"
                                           if profile is None else " ".join(f"{k}={profile[k]}" for k in PROFILE_FIELDS)
                                           + f" (from {profile['source']})"))
        if profile is not None and any(profile[k] != saved[k] for k in PROFILE_FIELDS):
            print("  differs from the saved profile: `exo pilot profile ...` sends and saves a new one")
    print(f"saved profile ({source}): " + " ".join(f"{k}={v}" for k, v in saved.items()))
    print(f"default command (config): mode={cfg.pilot.mode} speed_m_s={cfg.pilot.speed_m_s}")
    return _show_calibration(cfg)


def _show_calibration(cfg) -> int:
    """The stored calibration, one joint a line; a corrupt one is reported (exit 2), as the bridge does."""
    from shared.pilot_state import PilotStateError, read_calibration, state_path

    try:
        cal = read_calibration(cfg)
    except PilotStateError as exc:
        print(f"exo pilot: {exc} (the bridge does not apply it)", file=sys.stderr)
        return 2
    if cal is None:
        print("calibration: none stored (the bridge takes the encoders' readings as the models' angles)")
        return 0
    print(f"calibration ({state_path(cfg)}; from {cal['source']} at {cal['calibrated_at']}; applied by the bridge "
          "from its start): zero offsets, encoder = model + offset")
    for name, offset in cal["zero_offset_deg"].items():
        print(f"  {name:<21} {offset:+7.2f} deg")
    return 0


CONSOLE_WORDS = {"w": "walk", "s": "stand", "x": "stop", "h": "hold", "e": "estop"}


def parse_console_line(line: str, default_speed: float) -> dict | None:
    """`walk 0.8`, `stand`, `e`, ... as WalkCommand fields; None for a blank line; PilotInputError else."""
    from shared.messages import WalkCommand

    words = line.split()
    if not words:
        return None
    mode = CONSOLE_WORDS.get(words[0].lower(), words[0].lower())
    speed = default_speed
    if len(words) > 2 or (len(words) == 2 and mode != "walk"):
        raise PilotInputError(f"expected walk [SPEED] | stand | stop | hold | estop, got {line.strip()!r}")
    if len(words) == 2:
        try:
            speed = float(words[1])
        except ValueError as exc:
            raise PilotInputError(f"speed must be a number, got {words[1]!r}") from exc
    return _validated(WalkCommand, {"mode": mode, "speed_m_s": float(speed)})


def run_console(args: argparse.Namespace) -> int:
    """One session for the whole sitting: each line is one WalkCommand, published the moment it is
    read (no start-up, no route to wait for). End with Ctrl-D or Ctrl-C."""
    from exo.cli import config_from_args
    from shared import keys

    cfg = config_from_args(args)
    try:
        node = connect(cfg, "pilot")
    except NoRouterError as exc:
        print(f"exo pilot console: {exc}", file=sys.stderr)
        return 1
    speed = cfg.pilot.speed_m_s
    with node:
        pub = node.publisher(keys.PILOT_COMMAND)
        if not pub.wait_matched(MATCH_TIMEOUT_S):
            print("exo pilot console: no subscriber on exo/pilot/command yet; commands are sent anyway",
                  file=sys.stderr)
        print("pilot console: walk [SPEED] | stand | stop | hold | estop (w/s/x/h/e), one per line; Ctrl-D ends",
              flush=True)
        try:
            for line in sys.stdin:
                try:
                    fields = parse_console_line(line, speed)
                except PilotInputError as exc:
                    print(f"  refused: {exc}", flush=True)
                    continue
                if fields is None:
                    continue
                if fields["mode"] == "estop":
                    _estop_line(cfg)  # also on the line: it stops even when the router does not answer
                refused = estop_refusal(node.session, fields["mode"])
                if refused:
                    print(f"  {refused}", flush=True)
                    continue
                pub.put(**fields)
                speed = fields["speed_m_s"] if fields["mode"] == "walk" else speed
                print(f"  sent {fields['mode']}" + (f" {fields['speed_m_s']:.2f} m/s" if fields["mode"] == "walk"
                                                     else ""), flush=True)
        except KeyboardInterrupt:
            pass
        time.sleep(FLUSH_S)
    return 0
