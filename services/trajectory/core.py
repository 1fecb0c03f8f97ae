"""TrajectoryCore: pilot, command, period, phase and joint states in; 200 Hz setpoints and cycles out.

Work split: the network and the safety filter run only when a trajectory must change (a leg starts a
new cycle, the speed / profile / period changes, walking resumes), inside `handle`; the 200 Hz `tick`
only evaluates splines. Every change cross-fades from what was being commanded to the new curve over
`trajectory.blend_s` (smoothstep weight, its derivative enters the velocity), so nothing jumps.

Modes: `walk` tracks; `stand` / `stop` bring both legs to the upright standing pose (`shared.pose`)
along one smooth path from what each joint was commanded (services/trajectory/standing.py: within the
velocity and acceleration limits, at most 1.5 cycles from walking), then hold there; `hold` freezes
the pose latched when the hold began (what the joint was commanded then, no step; see Freshness;
setpoint mode "hold", velocity 0); `estop` streams nothing (the bridge holds)
and latches as the bridge does (shared/estop.py): until a `stand` releases it every other command is
refused (`estop_refused`), and the release goes to standing from where the drives were held.
Freshness: a joint whose newest state is older than `trajectory.stale_after_ms` gets no setpoint at all
(we no longer know where it is); a leg whose phase messages are stale, or no period yet, holds. Each case
is counted. A stream that paused on stale states resumes from its last setpoint while the bridge
still holds the joint to it (`bridge.setpoint_timeout_ms`), else from where the joint is (the bridge
held it there); a hold that outlived the timeout (this process stalled) re-latches where the joint is
(`_expire_command`). A phase sample stale on arrival, or older
than the newest, is ignored (`phase_late`).

The last cycle's offset: while a leg walks on cycles anchored where its joints are, each joint's
measured angle and its tracking setpoint are averaged over the leg's clock cycle, sampled together
with each setpoint (`CycleTally`); at the wrap, a whole cycle they covered (`MIN_CYCLE_COVERAGE`) gives
the joint's first offset against the population at that speed (`generator.history_offset`), and later
ones move it by the measured minus the commanded mean, at most `REFINE_MAX` from the first
(`_close_cycle`: in a closed loop the joints follow the setpoints, and nothing drifts). The next
cycles are conditioned on it before the anchor (`anchor.py`): a constant offset of the encoders or of
the pilot then moves the whole cycle instead of bending it near the current phase. A start or a
change of gait is not measured, nor a cycle a walk began in; a hold, stale states or a non-finite
sample interrupt a cycle (none from it); a new pilot profile or an e-stop forgets the offsets. Each
trajectory message carries the offset it was conditioned on (`last_cycle_offset_rad`, None before one
is known).

Phase clock: while walking, each leg's setpoints follow its own clock, which advances at 1 / period and
starts at the walk command from the estimate where that is valid, else — only where the leg is at rest
— at 0 (left) / 0.5 (right): a pilot standing still gives the estimator nothing (invalid), so walking
must begin without it; a leg that moves without a valid estimate holds (its phase is not ours to guess). A valid
estimate corrects the clock only by what lies beyond `trajectory.phase_deadband` of it, at most
`trajectory.phase_correction_per_s` cycles per second, never backwards: the clock follows a pilot who
walks out of step, and never jumps. Inside the deadband it runs free. This is what keeps a closed loop
(joints that follow the setpoints) stable: the joints lag the setpoints, so the estimate of the joints
lags the clock; a clock pulled fully onto that estimate would slow down cycle after cycle. A leg whose
estimate has not been valid for `trajectory.unlocked_max_periods` periods since the walk began (or since
it was last valid) holds until it is valid again, the next walk command (a new speed too), or its
joints are at rest (the hold stopped them): then it starts again as from a walk command.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from services.trajectory import standing
from services.trajectory.generator import OFFSET_MAX, TrajectoryModel, history_offset
from services.trajectory.net import make_inputs
from services.trajectory.safety import target
from services.trajectory.spline import PeriodicSpline
from services.trajectory.standing import Start, ToStand
from shared import keys
from shared.artifact import ModelLoadError
from shared.config import Config
from shared.estop import EstopLatch
from shared.keys import ALL_JOINTS, JOINTS, LEGS, JointName, Leg
from shared.messages import GaitPeriod, GaitPhase, JointState, Message, PilotProfile, WalkCommand
from shared.pose import standing_rad
from shared.service import Output

PERIOD_CHANGE = 0.02  # relative period change that regenerates (the safety check depends on it)
MAX_BLEND_DEPTH = 3
SLOT_LOCK_GAIN = 0.2  # share of a phase sample's offset from its slot's due time the slot grid follows
MAX_SAMPLE_GAP_S = 0.2  # setpoints further apart than this do not enter a cycle's means (a hole)
MIN_CYCLE_COVERAGE = 0.8  # share of a cycle its samples must cover for its means to count
# Later cycles refine the first offset by at most this: a pilot (or encoder) beyond a joint limit the
# setpoints are held at would otherwise wind the offset up, cycle after cycle, to OFFSET_MAX.
REFINE_MAX = math.radians(3.0)
STANDING_MODES = ("stand", "stop")  # go to the standing pose; `hold` freezes where commanded
HELD_FAULT = "held_against_mode"  # a leg held while the pilot's mode is walk (trajectory.held_fault_s)


class Flat:
    """A constant reference (the pose held before walking)."""

    def __init__(self, angle: float) -> None:
        self.angle = angle

    def at(self, phase: float, t_ns: int) -> tuple[float, float]:
        return self.angle, 0.0

    def settled(self, t_ns: int) -> Flat:
        return self


class Cycle:
    """One generated cycle: spline over phase, the period turns d/dphase into d/dt."""

    def __init__(self, keypoints: np.ndarray, period_s: float) -> None:
        self.spline = PeriodicSpline(keypoints)  # = KeypointSpline(keypoints), cheaper to build
        self.period_s = period_s

    def at(self, phase: float, t_ns: int) -> tuple[float, float]:
        angle, slope = self.spline.at(phase)
        return angle, slope / self.period_s

    def settled(self, t_ns: int) -> Cycle:
        return self


class Blend:
    """Cross-fade from `old` to `new` starting at t0: w = smoothstep((t - t0) / duration)."""

    def __init__(self, old: Any, new: Cycle, t0_ns: int, duration_s: float) -> None:
        self.old, self.new, self.t0_ns, self.duration_s = old, new, t0_ns, duration_s

    def depth(self) -> int:
        return 1 + (self.old.depth() if isinstance(self.old, Blend) else 0)

    def at(self, phase: float, t_ns: int) -> tuple[float, float]:
        u = (t_ns - self.t0_ns) / 1e9 / self.duration_s if self.duration_s > 0 else 1.0
        if u >= 1.0:
            return self.new.at(phase, t_ns)
        u = max(u, 0.0)
        w, dw = u * u * (3 - 2 * u), 6 * u * (1 - u) / self.duration_s
        p0, v0 = self.old.at(phase, t_ns)
        p1, v1 = self.new.at(phase, t_ns)
        return (1 - w) * p0 + w * p1, (1 - w) * v0 + w * v1 + dw * (p1 - p0)

    def settled(self, t_ns: int) -> Any:
        """The blend itself while it runs (finished inner blends replaced by their targets, which
        they equal by then), its target once done: keeps the chain short."""
        if t_ns - self.t0_ns >= self.duration_s * 1e9:
            return self.new
        self.old = self.old.settled(t_ns)
        return self


@dataclass
class CycleTally:
    """One joint's measured angle and tracking setpoint averaged over its leg's clock cycle, both
    sampled when a setpoint goes out (one window for both; trapezoid, gaps longer than
    MAX_SAMPLE_GAP_S left out). `whole`: the cycle began at a clock wrap, not at a start or a break."""

    measured: float = 0.0  # time integrals
    commanded: float = 0.0
    covered_s: float = 0.0
    last: tuple[int, float, float] | None = None  # the previous sample (t_ns, measured, commanded)
    whole: bool = False

    def add(self, t_ns: int, measured: float, commanded: float) -> None:
        if not (math.isfinite(measured) and math.isfinite(commanded)):
            self.reset()  # a cycle with a bad sample gives no offset
            return
        if self.last is not None:
            dt = (t_ns - self.last[0]) / 1e9
            if 0.0 < dt <= MAX_SAMPLE_GAP_S:
                self.measured += 0.5 * (measured + self.last[1]) * dt
                self.commanded += 0.5 * (commanded + self.last[2]) * dt
                self.covered_s += dt
        self.last = (t_ns, measured, commanded)

    def means(self, period_s: float) -> tuple[float, float] | None:
        """(measured, commanded) mean of a whole cycle its samples covered, else None."""
        if not self.whole or self.covered_s < MIN_CYCLE_COVERAGE * period_s:
            return None
        return self.measured / self.covered_s, self.commanded / self.covered_s

    def next_cycle(self) -> None:
        """At the clock's wrap: the sample there starts the next cycle."""
        self.measured, self.commanded, self.covered_s, self.whole = 0.0, 0.0, 0.0, True

    def reset(self) -> None:
        """A break (a hold, stale states, a start or a change of gait): nothing from this cycle."""
        self.measured, self.commanded, self.covered_s, self.last, self.whole = 0.0, 0.0, 0.0, None, False


@dataclass
class JointTrack:
    reference: Any = None  # Flat | Cycle | Blend, or None: not walking
    hold_rad: float | None = None  # latched hold position
    last_rad: float | None = None  # the last setpoint sent (track or hold) and when: a hold, or a stream that
    last_ns: int = 0  # paused on stale states, continues from it while the bridge holds the joint to it
    last_vel: float = 0.0  # the last setpoint's velocity (a stand from walking starts with it)
    stood: bool = True  # reached the standing pose since the last stand command (or none was given)
    state: JointState | None = None
    state_t_ns: int = 0
    fallback: bool = False
    tally: CycleTally = field(default_factory=CycleTally)  # this clock cycle's measured and commanded angle
    first_offset_rad: float | None = None  # the pilot's first measured offset ...
    last_cycle_offset_rad: float | None = None  # ... and the one the next cycles are conditioned on

    def forget_offset(self) -> None:
        self.first_offset_rad, self.last_cycle_offset_rad = None, None
        self.tally.reset()


@dataclass
class LegPhase:
    msg: GaitPhase | None = None
    t_ns: int = 0
    dirty: set[str] = field(default_factory=lambda: set(JOINTS))  # joints to regenerate at the next phase sample
    slot_ns: int = 0  # centre of this leg's next control slot, on a grid at the control rate ...
    lock_ns: float = 0.0  # ... shifted by this (within half a slot) towards the phase samples' arrivals
    clock: float | None = None  # the phase setpoints follow while walking (see the module docstring) ...
    clock_ns: int = 0  # ... at this time
    valid_ns: int | None = None  # last valid estimate while walking, or the clock's start
    unlocked: bool = False  # no valid estimate for too long: hold until one comes (or a walk command)
    gait_anchor: bool = False  # until the clock wraps, cycles anchor to the gait, not the pose (see _generate)
    held_since_ns: int | None = None  # held (no track setpoint) while the mode is walk, since ...
    held_reported: bool = False  # ... and `held_against_mode` raised for it

    def due_ns(self) -> float:
        return self.slot_ns + self.lock_ns


class TrajectoryCore:
    name = "trajectory"
    inputs = (keys.PILOT_PROFILE, keys.PILOT_COMMAND, keys.GAIT_PERIOD, keys.ALL_GAIT_PHASES, keys.ALL_JOINT_STATES)
    latest_only = (keys.ALL_JOINT_STATES,)  # only where each joint is now matters here

    def __init__(self, cfg: Config, model_dir: Path | None = None) -> None:
        path = Path(model_dir) / cfg.models.trajectory if model_dir is not None else cfg.model_path("trajectory")
        self.model = TrajectoryModel.load(path, cfg)
        missing = [j for j in JOINTS if j not in self.model.joints]
        if missing:
            raise ModelLoadError(f"{path}: the trajectory model lacks {missing} — retrain with `exo train trajectory`"
                                 " on tables that hold every joint")
        self.cfg = cfg
        # Setpoints go out on the first phase sample of each control slot, so a fresh phase reaches
        # the bus without waiting for a timer; the timer (at twice the rate) covers the slots no phase
        # sample reached (standing, holding, stale inputs). See `_on_phase` for the slot lock.
        self.control_ns = int(1e9 / cfg.rates.control_hz)
        self.tick_hz = 2 * cfg.rates.control_hz
        self.stale_ns = int(cfg.trajectory.stale_after_ms * 1e6)
        self.bridge_timeout_ns = int(cfg.bridge.setpoint_timeout_ms * 1e6)
        tc = cfg.trajectory
        self.deadband, self.correction_per_s = tc.phase_deadband, tc.phase_correction_per_s
        self.unlocked_max_periods = tc.unlocked_max_periods
        self.held_fault_ns = int(tc.held_fault_s * 1e9)
        self.limits = {j: cfg.limits(j) for j in JOINTS}
        p = cfg.pilot
        self.profile = (p.age_years, p.sex, p.height_m, p.mass_kg)
        self.mode = p.mode
        self.speed = p.speed_m_s
        self.estop = EstopLatch()
        self.period: GaitPeriod | None = None
        self.legs: dict[Leg, LegPhase] = {leg: LegPhase() for leg in LEGS}
        self.tracks: dict[tuple[Leg, JointName], JointTrack] = {lj: JointTrack() for lj in ALL_JOINTS}
        self.counters: Counter[str] = Counter()
        grid = self.model.joints[JOINTS[0]].population.speed_grid_
        self.speed_range = (float(grid[0]), float(grid[-1]))

    # --- inputs ---------------------------------------------------------------------------------
    def handle(self, key: str, msg: Message, t_ns: int) -> list[Output]:
        if isinstance(msg, JointState):
            track = self.tracks[(msg.leg, msg.joint)]
            track.state, track.state_t_ns = msg, msg.stamp_ns
            return []
        if isinstance(msg, GaitPhase):
            return self._on_phase(msg, t_ns)
        if isinstance(msg, GaitPeriod):
            old = self.period
            self.period = msg
            if old is None or abs(msg.period_s - old.period_s) > PERIOD_CHANGE * old.period_s:
                self._mark_dirty()
        elif isinstance(msg, PilotProfile):
            profile = (msg.age_years, msg.sex, msg.height_m, msg.mass_kg)
            if profile != self.profile:
                self.profile = profile
                for track in self.tracks.values():  # another pilot: the last one's offsets are not theirs
                    track.forget_offset()
                self._mark_dirty(gait_anchor=True)
        elif isinstance(msg, WalkCommand):
            self._on_command(msg, t_ns)
        return []

    def _on_command(self, msg: WalkCommand, t_ns: int) -> None:
        # The loop's one latch rule (shared/estop.py), as the bridge applies it: a walk accepted while
        # the drives are e-stopped would be tracked, and the release would start from its setpoints,
        # not from where the drives were held (a 15° move on release, issue 33).
        if self.estop.on_command(msg.mode) == "refused":
            self.counters["estop_refused"] += 1
            return
        if msg.mode != self.mode or msg.speed_m_s != self.speed:
            self.counters[f"mode:{msg.mode}"] += msg.mode != self.mode
            if msg.mode != self.mode:
                for leg in self.legs.values():  # a new walk starts new clocks (and lifts an unlocked hold)
                    leg.clock, leg.valid_ns, leg.unlocked = None, None, False
                if msg.mode == "estop":  # something went wrong: what was learnt of the joints is not trusted
                    for track in self.tracks.values():  # (and what they were commanded: the bridge holds)
                        track.forget_offset()
                        track.reference, track.hold_rad, track.last_rad = None, None, None
            elif msg.mode == "walk":
                for leg in self.legs.values():  # a new speed is a walk command too: it lifts an unlocked hold
                    if leg.unlocked:
                        leg.valid_ns, leg.unlocked = None, False
            speed_change = msg.mode == self.mode
            was = self.mode
            self.mode, self.speed = msg.mode, msg.speed_m_s
            self._mark_dirty(gait_anchor=speed_change)
            if self.mode in STANDING_MODES and was != self.mode and was not in STANDING_MODES:
                self._go_standing(t_ns, from_walking=was == "walk")

    def _go_standing(self, t_ns: int, from_walking: bool) -> None:
        """Every joint whose state is fresh goes to the standing pose (services/trajectory/standing.py)
        from what it is commanded: from walking, the last setpoint and its velocity; from a hold or
        the release of an e-stop, where it is held, at rest. A joint whose state is stale now (a
        loaded machine) starts at rest once its states return (`_setpoint`): it froze mid-gait."""
        for (_leg, joint), track in self.tracks.items():
            track.stood = False
            if track.state is None or t_ns - track.state_t_ns > self.stale_ns:
                continue
            self._expire_command(track, t_ns)
            walking = from_walking and track.last_rad is not None
            self._stand_up(joint, track, t_ns, walking)
        self.counters["to_standing"] += 1

    def _stand_up(self, joint: JointName, track: JointTrack, t_ns: int, from_walking: bool) -> None:
        if from_walking:
            position, velocity = track.last_rad, track.last_vel
        else:
            position, velocity = track.hold_rad if track.hold_rad is not None else self._commanded(track, t_ns), 0.0
        lim = self.limits[joint]
        start = Start(position, velocity, target(lim, standing_rad(joint)), lim)  # type: ignore[arg-type]
        period = self.period.period_s if self.period is not None else self.cfg.phase.default_period_s
        track.reference = ToStand(start, t_ns, standing.duration_s(start, period, from_walking))
        track.hold_rad = None
        track.tally.reset()

    def _mark_dirty(self, gait_anchor: bool = False) -> None:
        for leg in self.legs.values():
            leg.dirty = set(JOINTS)
            leg.gait_anchor |= gait_anchor

    # --- the last cycle's offset (anchor.py: what one anchor cannot tell from this cycle's shape) ---
    def _close_cycle(self, leg: Leg) -> None:
        """At the leg's clock wrap, per joint whose whole cycle was sampled: the first offset is the
        measured mean against the population's (`history_offset`); after it, the offset moves by what
        the joint did beyond what was commanded (measured − commanded mean), at most REFINE_MAX from
        the first. A joint that follows its setpoints (a closed loop: an actuator's lag keeps a cycle's
        mean) tells nothing new, and the offset stays: taken afresh each cycle, it integrated the
        anchor's pull on the command (14° of drift in 40 cycles of `exo up --sim`). A pilot or encoder
        the setpoints do not move makes the commanded mean meet the measured one."""
        assert self.period is not None
        speed = self._model_speed()
        for joint in JOINTS:
            track = self.tracks[(leg, joint)]
            means = track.tally.means(self.period.period_s)
            if means is not None:
                measured, commanded = means
                if track.first_offset_rad is None or track.last_cycle_offset_rad is None:
                    first = history_offset(self.model.joints[joint], measured, speed)
                    track.first_offset_rad = track.last_cycle_offset_rad = first
                else:
                    moved = track.last_cycle_offset_rad + measured - commanded
                    low, high = track.first_offset_rad - REFINE_MAX, track.first_offset_rad + REFINE_MAX
                    track.last_cycle_offset_rad = max(-OFFSET_MAX, low, min(OFFSET_MAX, high, moved))
            track.tally.next_cycle()

    def _on_phase(self, msg: GaitPhase, t_ns: int) -> list[Output]:
        leg = self.legs[msg.leg]
        # The estimate is the phase at its input sample's arrival (`input_stamp_ns`), not at its own
        # publication: extrapolating from there covers the phase service's latency, and staleness
        # counts the age of what was measured.
        measured_ns = msg.input_stamp_ns if msg.input_stamp_ns is not None else msg.stamp_ns
        if t_ns - measured_ns > self.stale_ns or (leg.msg is not None and measured_ns < leg.t_ns):
            # A backlog after a stall of the phase service, or a sample overtaken by a newer one: it
            # says nothing the newest does not; taken, it would stop the clock (see `_stop_clock`).
            self.counters["phase_late"] += 1
            return []
        leg.msg, leg.t_ns = msg, measured_ns
        if self.mode != "walk" or self.period is None:
            return []
        if self._phase_now(msg.leg, t_ns) is None:  # steps the clock; holding: the timer sends the holds
            return []
        cycles = []
        # Only the joints that need a new cycle: a joint without one (a stale state) must not make
        # its leg's other joints regenerate on every sample (each a new blend: a chain of blends).
        for joint in JOINTS:
            if joint in leg.dirty or self.tracks[(msg.leg, joint)].reference is None:
                generated = self._generate(msg.leg, joint, t_ns)
                if generated:
                    leg.dirty.discard(joint)
                cycles += generated
        setpoints = []
        # A slot spans half a control period either side of its due time. The slot grid runs at the
        # control rate; its offset drifts towards where phase samples arrive, so that with samples
        # at about the control rate (the bridge's state grid) each slot's first sample is the one
        # sent, instead of a timer re-sending a sample several ms old whenever the two grids beat
        # against each other.
        due = leg.due_ns()
        if t_ns >= due - self.control_ns / 2:
            self._lock_slots(leg, t_ns - due)
            setpoints = self._leg_setpoints(msg.leg, t_ns)
        return setpoints + cycles  # the setpoints first: the published cycles can wait a moment

    def _lock_slots(self, leg: LegPhase, error_ns: float) -> None:
        """Move the slot grid towards where this sample arrived. Samples slower than the control rate
        (a PCB clock running slow) are followed: the grid slows with them (the offset wraps by a whole
        slot, the due time stays put), instead of sliding off them until a timer re-send and the next
        sample go out back to back. Faster ones are not: the offset stops half a slot early, so
        setpoints never exceed the control rate. The error is clamped: a first sample, or one after a
        pause, says nothing about the samples' spacing."""
        half = self.control_ns / 2
        lock = leg.lock_ns + SLOT_LOCK_GAIN * min(max(error_ns, -half), half)
        if lock > half:
            lock -= self.control_ns
            leg.slot_ns += self.control_ns
        leg.lock_ns = max(lock, -half)

    # --- generation (cycle boundaries and changes only) -----------------------------------------
    def _estimate_now(self, leg: Leg, t_ns: int) -> float | None:
        """The newest valid, fresh estimate, extrapolated to t_ns with the period."""
        lp = self.legs[leg]
        if lp.msg is None or not lp.msg.valid or self.period is None or t_ns - lp.t_ns > self.stale_ns:
            return None
        # In the models' convention: a re-referenced phase model says how far its 0 % is from theirs.
        return (lp.msg.phase - lp.msg.phase_offset + (t_ns - lp.t_ns) / 1e9 / self.period.period_s) % 1.0

    def _phase_now(self, leg: Leg, t_ns: int) -> float | None:
        """The leg's clock at t_ns (stepped there), None where the leg must hold: not walking, no
        period, phase messages stale (the phase service is gone), or no valid estimate for too long."""
        lp = self.legs[leg]
        if self.mode != "walk" or lp.msg is None or self.period is None or t_ns - lp.t_ns > self.stale_ns:
            self._stop_clock(leg, t_ns)
            return None
        estimate = self._estimate_now(leg, t_ns)
        if estimate is not None:
            lp.valid_ns, lp.unlocked = t_ns, False
        if lp.unlocked:
            # The hold made the joints stop, and a standing leg gives the estimator nothing: waiting
            # for a valid estimate there held the leg for good (issue 33: a minute of holds on a
            # crowded machine, `walk` reported). A leg at rest starts walking again as from a walk
            # command; one that moves without a valid estimate (the pilot's own motion) still holds.
            if not self._at_rest(leg, t_ns):
                return None
            self.counters["resumed_from_rest"] += 1
            lp.unlocked = False
        if lp.clock is None:
            if estimate is None and not self._at_rest(leg, t_ns):
                self.counters["hold:moving_without_phase"] += 1  # a moving leg's phase is not ours to guess
                return None
            lp.clock, lp.clock_ns = self._clock_start(leg, estimate), t_ns
            lp.gait_anchor = estimate is None
            lp.valid_ns = lp.valid_ns if estimate is not None else t_ns
            return lp.clock
        period = self.period.period_s
        if lp.valid_ns is not None and t_ns - lp.valid_ns > self.unlocked_max_periods * period * 1e9:
            self.counters["hold:unlocked"] += 1
            self._stop_clock(leg, t_ns)
            lp.unlocked = True
            return None
        dt = max(t_ns - lp.clock_ns, 0) / 1e9
        advance = dt / period
        if estimate is not None:
            error = ((estimate - lp.clock - advance + 0.5) % 1.0) - 0.5
            beyond = math.copysign(max(abs(error) - self.deadband, 0.0), error)
            bound = self.correction_per_s * dt
            advance += min(max(beyond, -bound), bound)
        ahead = lp.clock + max(advance, 0.0)  # never backwards
        if ahead >= 1.0:  # a new cycle: regenerate at the next phase sample, anchored where the joints are
            self._close_cycle(leg)  # (a start's or a change of gait's cycle is not whole: no offset from it)
            lp.dirty, lp.gait_anchor = set(JOINTS), False
        lp.clock = ahead % 1.0
        lp.clock_ns = max(lp.clock_ns, t_ns)
        return lp.clock

    def _stop_clock(self, leg: Leg, t_ns: int) -> None:
        """The leg's clock stops: its joints hold where they were commanded, now. A clock restarts at
        the estimate, which a closed loop's lag puts behind it; a cycle kept across the restart would
        jump back by the difference. Walking resumes with fresh cycles, blended from the holds."""
        lp = self.legs[leg]
        if lp.clock is None:
            return
        lp.clock = None
        for joint in JOINTS:
            track = self.tracks[(leg, joint)]
            if track.reference is not None and track.state is not None:  # (the hold voids the cycle's tally)
                self._hold(leg, joint, track, t_ns)

    def _at_rest(self, leg: Leg, t_ns: int) -> bool:
        """Every joint of the leg measured fresh and slower than the phase service's standing threshold."""
        rest = math.radians(self.cfg.phase.min_motion_deg_s)
        tracks = [self.tracks[(leg, j)] for j in JOINTS]
        return all(t.state is not None and t_ns - t.state_t_ns <= self.stale_ns and abs(t.state.velocity_rad_s) < rest
                   for t in tracks)

    def _clock_start(self, leg: Leg, estimate: float | None) -> float:
        """The estimate where valid, else half a cycle from the other leg's clock, else 0 / 0.5."""
        if estimate is not None:
            return estimate
        other = self.legs["right" if leg == "left" else "left"].clock
        if other is not None:
            return (other + 0.5) % 1.0
        return 0.5 if leg == "right" else 0.0

    def _generate(self, leg: Leg, joint: JointName, t_ns: int) -> list[Output]:
        track = self.tracks[(leg, joint)]
        phase = self._phase_now(leg, t_ns)
        if phase is None or track.state is None or t_ns - track.state_t_ns > self.stale_ns:
            return []
        self._expire_command(track, t_ns)
        old = track.reference.settled(t_ns) if track.reference is not None else None
        if isinstance(old, Blend) and old.depth() >= MAX_BLEND_DEPTH:
            # Changes faster than blends settle: cutting the chain would jump by the unfinished
            # blend's remainder; wait (the joint stays dirty) until its oldest blend has settled.
            self.counters["regenerate_deferred"] += 1
            return []
        assert self.period is not None
        period = self.period.period_s
        speed = self._model_speed()
        current = track.state.position_rad
        # The measured angle pairs with the clock at its sample's time, not now: a sample that reached
        # this process late (a loaded machine) would otherwise bend the cycle through the angle the
        # joint had then, at the phase it has now (knee: ~0.04 rad per 10 ms of delay).
        measured_phase = (phase - (t_ns - track.state_t_ns) / 1e9 / period) % 1.0
        # Starting from rest, the held pose is not a point of the gait: a cycle anchored to it would
        # carry the pose's offset into every following cycle. Likewise, after a speed or profile
        # change, the old gait's position is not a point of the new one: forced through it, the new
        # cycle is bent until the safety filter falls back. Until the clock's next wrap those cycles
        # (and any a period change regenerates meanwhile) anchor to the population's gait at the
        # clock's phase (moved by the joint's offset where one is known); the blend from what was
        # commanded connects them. At the wrap the joints are on the new gait, and cycles anchor where
        # the joints are again.
        offset = track.last_cycle_offset_rad
        if self.legs[leg].gait_anchor:
            gait = self._gait_angle(joint, speed, phase) + (offset if offset is not None else 0.0)
            x = make_inputs(*self.profile, speed, phase, gait)
        else:
            x = make_inputs(*self.profile, speed, measured_phase, current)
        result = self.model.generate(joint, x, period, offset)
        self.counters["generated"] += 1
        self.counters["repaired"] += result.repaired
        self.counters["fallbacks"] += result.fallback
        track.fallback = result.fallback
        cycle = Cycle(result.keypoints, period)
        if old is None:
            old = Flat(track.hold_rad if track.hold_rad is not None else self._commanded(track, t_ns))
        track.reference = Blend(old, cycle, t_ns, self.cfg.trajectory.blend_s)
        track.hold_rad = None
        return [(keys.trajectory(leg, joint), self._trajectory_fields(leg, joint, cycle, result, speed, offset))]

    def _model_speed(self) -> float:
        """The commanded speed within the models' speed range."""
        return min(max(float(self.speed), self.speed_range[0]), self.speed_range[1])

    def _gait_angle(self, joint: JointName, speed: float, phase: float) -> float:
        curve = self.model.joints[joint].population.curve(speed)
        return float(np.interp(phase, np.linspace(0.0, 1.0, len(curve)), curve))

    def _trajectory_fields(self, leg: Leg, joint: JointName, cycle: Cycle, result: Any, speed: float,
                           offset: float | None) -> dict:
        grid = np.linspace(0.0, 1.0, self.cfg.trajectory.samples)
        lp = self.legs[leg].msg
        return {
            "leg": leg, "joint": joint,
            "knot_phase": result.keypoints[:, 0].tolist(), "knot_angle_rad": result.keypoints[:, 1].tolist(),
            "phase": grid.tolist(), "position_rad": cycle.spline(grid).tolist(),
            "velocity_rad_s": (cycle.spline.derivative(grid) / cycle.period_s).tolist(),
            "period_s": cycle.period_s, "speed_m_s": speed, "cycle": lp.cycle if lp else 0,
            "fallback": bool(result.fallback), "repaired": bool(result.repaired), "last_cycle_offset_rad": offset,
        }

    # --- 200 Hz stream --------------------------------------------------------------------------
    def tick(self, t_ns: int) -> list[Output]:
        if self.mode == "estop":
            self.counters["estop_ticks"] += 1
            for track in self.tracks.values():
                track.reference, track.hold_rad, track.last_rad = None, None, None
            return [o for leg in LEGS for o in self._held_check(leg, [], t_ns)]  # clears a held fault
        out = []
        for leg, lp in self.legs.items():
            if t_ns >= lp.due_ns() + self.control_ns / 2:  # no phase sample reached this slot
                out += self._leg_setpoints(leg, t_ns)
        return out

    def _leg_setpoints(self, leg: Leg, t_ns: int) -> list[Output]:
        lp = self.legs[leg]
        lp.slot_ns += self.control_ns
        if lp.due_ns() + self.control_ns / 2 <= t_ns:  # fell a slot behind (or first call): restart, no burst
            lp.slot_ns = int(t_ns + self.control_ns - lp.lock_ns)
        out = []
        for joint in JOINTS:
            sp = self._setpoint(leg, joint, self.tracks[(leg, joint)], t_ns)
            if sp is not None:
                out.append((keys.joint_setpoint(leg, joint), sp))
        self.counters["setpoints"] += len(out)
        return out + self._held_check(leg, out, t_ns)

    def _held_check(self, leg: Leg, out: list[Output], t_ns: int) -> list[Output]:
        """A leg held while the pilot's mode is `walk` for longer than `trajectory.held_fault_s`
        raises `held_against_mode` (what holds, since when, why), cleared once it tracks again or
        the mode changes: a lock-up is never silent (issue 33)."""
        lp = self.legs[leg]
        tracking = any(f["mode"] == "track" for _k, f in out)
        if self.mode != "walk" or tracking:
            lp.held_since_ns = None
            if not lp.held_reported:
                return []
            lp.held_reported = False
            why = "tracking again" if tracking else f"mode {self.mode}"
            return [self._fault(leg, f"{leg} leg no longer held against walk ({why})", active=False)]
        if lp.held_since_ns is None:
            lp.held_since_ns = t_ns
        if lp.held_reported or t_ns - lp.held_since_ns < self.held_fault_ns:
            return []
        lp.held_reported = True
        self.counters["held_against_mode"] += 1
        held_s = (t_ns - lp.held_since_ns) / 1e9
        return [self._fault(leg, f"{leg} leg held for {held_s:.1f} s while walking: {self._why_held(leg, t_ns)}")]

    def _why_held(self, leg: Leg, t_ns: int) -> str:
        lp = self.legs[leg]
        if self.period is None:
            return "no gait period yet"
        if lp.msg is None or t_ns - lp.t_ns > self.stale_ns:
            return "phase estimates stale (the phase service is late or gone)"
        if any(t.state is None or t_ns - t.state_t_ns > self.stale_ns for (lg, _j), t in self.tracks.items()
               if lg == leg):
            return "joint states stale (the bridge or the PCBs are late)"
        if lp.unlocked or lp.clock is None:
            return "no valid phase estimate while the joints move"
        return "waiting for a new cycle"

    def _fault(self, leg: Leg, message: str, active: bool = True) -> Output:
        return (keys.FAULT, {"service": self.name, "code": HELD_FAULT, "severity": "hold", "message": message,
                             "active": active, "leg": leg, "joint": None})

    def _setpoint(self, leg: Leg, joint: JointName, track: JointTrack, t_ns: int) -> dict | None:
        if track.state is None or t_ns - track.state_t_ns > self.stale_ns:
            self.counters["stale_state"] += 1
            # Where it is now is unknown: no setpoint, and the walk's reference goes (`last_rad` stays:
            # the bridge holds the joint to it until its setpoint timeout, see `_commanded`); a path
            # to standing pauses (`ToStand.resume`).
            if not isinstance(track.reference, ToStand):
                track.reference = None
            track.hold_rad = None
            track.tally.reset()
            return None
        self._expire_command(track, t_ns)
        if self.mode in STANDING_MODES and not track.stood:
            if not isinstance(track.reference, ToStand):  # its state was stale at the command
                self._stand_up(joint, track, t_ns, from_walking=False)
            path = track.reference
            assert isinstance(path, ToStand)
            path.resume(t_ns, self.control_ns)
            if not path.done(t_ns):
                pos, vel = path.at(0.0, t_ns)
                path.sent_ns = t_ns
                return self._sent(track, t_ns, self._fields(leg, joint, pos, vel, "track"))
            track.hold_rad, track.reference, track.stood = track.reference.target, None, True  # standing: hold
        phase = self._phase_now(leg, t_ns) if self.mode == "walk" else None
        if self.mode == "walk" and phase is None:
            self.counters["hold:no_period" if self.period is None else "hold:stale_phase"] += 1
        if phase is None or track.reference is None:
            return self._sent(track, t_ns, self._hold(leg, joint, track, t_ns))
        assert self.period is not None
        ahead = (phase + self.cfg.trajectory.lookahead_s / self.period.period_s) % 1.0
        pos, vel = track.reference.at(ahead, t_ns)
        track.reference = track.reference.settled(t_ns)
        fields = self._sent(track, t_ns, self._fields(leg, joint, pos, vel, "track"))
        if self.legs[leg].gait_anchor:
            track.tally.reset()  # a start or a change of gait: the joints are between two gaits
        else:
            track.tally.add(t_ns, track.state.position_rad, fields["position_rad"])
        fields["input_stamp_ns"] = self.legs[leg].msg.input_stamp_ns  # type: ignore[union-attr]
        return fields

    @staticmethod
    def _sent(track: JointTrack, t_ns: int, fields: dict) -> dict:
        track.last_rad, track.last_vel, track.last_ns = fields["position_rad"], fields["velocity_rad_s"], t_ns
        return fields

    def _commanded(self, track: JointTrack, t_ns: int) -> float:
        """What the joint is commanded now: the last setpoint sent, until the bridge's setpoint timeout
        has run out since; after that the bridge holds the joint where it is. (The bridge notices the
        timeout at its next watchdog tick, up to 10 ms later: a stream resuming inside that window
        steps by what the joint lags its last setpoint, which the bridge's step bound limits.)"""
        if self._bridge_holds_last(track, t_ns):
            return track.last_rad  # type: ignore[return-value]
        assert track.state is not None
        return track.state.position_rad

    def _bridge_holds_last(self, track: JointTrack, t_ns: int) -> bool:
        """A setpoint went out within the bridge's setpoint timeout: the bridge holds the joint to it."""
        return track.last_rad is not None and t_ns - track.last_ns <= self.bridge_timeout_ns

    def _expire_command(self, track: JointTrack, t_ns: int) -> None:
        """Nothing went out for longer than the bridge's setpoint timeout (this process stalled, or the
        joint's states were stale): the bridge has held the joint where it was, and a hold re-latches
        there (not at its old latch, a step away). A walk goes on along its cycle, the bridge's step
        bound limiting the catch-up: restarted from the held pose instead, the blend dragged a swing
        towards that pose for half a second, and the next cycle, anchored off the gait, fell back (12 of
        30 stalls of 80 ms at 1.2 m/s, the shipped model in a closed loop; none along the cycle)."""
        if track.last_rad is None or self._bridge_holds_last(track, t_ns):
            return
        self.counters["resumed_after_timeout"] += 1
        track.last_rad, track.hold_rad = None, None

    def _hold(self, leg: Leg, joint: JointName, track: JointTrack, t_ns: int) -> dict:
        """Hold where the joint is commanded (no step), latched until walking resumes."""
        track.tally.reset()  # a hold interrupts the cycle: no offset from it
        if track.reference is not None:
            track.reference = None
            self.legs[leg].dirty.add(joint)  # walking resumes with a fresh, blended cycle
        if track.hold_rad is None:
            track.hold_rad = target(self.limits[joint], self._commanded(track, t_ns))
        return self._fields(leg, joint, track.hold_rad, 0.0, "hold")

    def _fields(self, leg: Leg, joint: JointName, pos: float, vel: float, mode: str) -> dict:
        lim = self.limits[joint]
        safe_pos = lim.clamp(pos)
        safe_vel = min(max(vel, -lim.velocity_max), lim.velocity_max)
        if safe_pos != pos or safe_vel != vel or not (math.isfinite(pos) and math.isfinite(vel)):
            self.counters["clamped"] += 1  # last line of defence; the safety filter should make it 0
            if not (math.isfinite(pos) and math.isfinite(vel)):
                safe_pos, safe_vel = target(lim, self.tracks[(leg, joint)].state.position_rad), 0.0  # type: ignore[union-attr]
        return {"leg": leg, "joint": joint, "position_rad": safe_pos, "velocity_rad_s": safe_vel, "mode": mode}

    def stop(self, t_ns: int) -> list[Output]:
        """A clean stop ends every stream on a hold at the last setpoint sent (not where the joint lags
        behind it): the bridge then holds on purpose (no setpoint timeout)."""
        if self.mode == "estop":
            return []
        out = []
        for (leg, joint), track in self.tracks.items():
            if track.state is None or t_ns - track.state_t_ns > self.stale_ns:
                continue
            out.append((keys.joint_setpoint(leg, joint), self._sent(track, t_ns, self._hold(leg, joint, track, t_ns))))
        return out

    def health(self) -> dict[str, Any]:
        counters = dict(self.counters)
        counters.update({f"safety:{k}": v for k, v in self.model.safety.counters.items()})
        degraded = any(t.fallback for t in self.tracks.values()) or self.counters["clamped"] > 0
        return {"counters": counters, "state": "degraded" if degraded else "ok"}
