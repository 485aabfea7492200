"""Scan, calibrate and play a design on a rig, with the servos switched off however it ends.

Order of a playback (:func:`run_playback`):

1. the design is checked against the rig (:func:`~.mapping.validate_design`); a design that
   breaks a limit is refused before the port is even opened;
2. :class:`ServoSession` opens the bus, pings every servo, checks model and Hardware Error
   Status, switches torque off and writes the EEPROM limits (only those that differ), reading
   every value back;
3. present positions are read and must lie inside the travel limits, and within
   ``max_approach_mm`` of rest unless that is confirmed; the trajectory starts there (an
   approach to rest, within the speed and acceleration bounds, its length logged);
4. Goal Current (tension cap), Profile Velocity, Profile Acceleration 0 (none: the plan
   bounds the acceleration) and goal = present are written, the bus
   watchdog is armed and torque switched on;
5. :func:`play` sends goals with Sync Write at a fixed rate, reads goal and present state with
   Sync Read, checks every reply, checks that every servo holds the goal just sent (a Sync
   Write has no reply; a refused or lost goal is sent once more, then playback stops) and
   follows it (present position within ``max_tracking_error_mm``, or playback stops), and logs
   a CSV row per frame; a late frame delays the rest of the plan, so the motion slows down and
   never catches up faster than planned;
6. whatever happens (end, exception, Ctrl-C, SIGTERM) torque is switched off on every servo
   and the watchdog disarmed; a second signal during that is ignored.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import logging
import math
import pathlib
import signal
import threading
import time
from typing import Callable, Iterator, Sequence, TextIO

import numpy as np

from .bus import ServoBus
from .design import StringDesign
from .errors import PlaybackInterrupted, ServoCommError, ServoError, ServoStateError
from .mapping import goal_ticks, lengths_from_ticks, validate_design
from .rig import Rig, with_zero_offsets
from .trajectory import Trajectory, check_bounds, plan_trajectory, waypoints_from_design

__all__ = [
    "PlaybackOptions",
    "PlaybackPlan",
    "PlaybackReport",
    "ScanEntry",
    "ServoSession",
    "calibrate",
    "configure_eeprom",
    "defer_signals",
    "eeprom_settings",
    "open_log",
    "play",
    "plan_playback",
    "run_playback",
    "scan",
    "signal_guard",
]

logger = logging.getLogger(__name__)


@contextlib.contextmanager
def _muted(name: str):
    """Drop the records of logger ``name`` inside the block (a pre-check whose warnings the
    real step repeats)."""
    lg = logging.getLogger(name)

    def drop(record):
        return False

    lg.addFilter(drop)
    try:
        yield
    finally:
        lg.removeFilter(drop)


# ---------------------------------------------------------------------------------------------
# signals

def _in_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


@contextlib.contextmanager
def signal_guard() -> Iterator[None]:
    """Turn the first SIGINT or SIGTERM into :class:`PlaybackInterrupted` inside the block.

    Without this, SIGTERM would kill the process without running ``finally`` blocks, and the
    servos would keep their torque. Only the first signal raises: later ones are logged and
    ignored, so a second Ctrl-C cannot cut short the cleanup the first one started (before it
    reaches :func:`defer_signals`). Does nothing outside the main thread.
    """
    if not _in_main_thread():
        yield
        return
    raised: list[int] = []

    def handler(signum, frame):  # noqa: ARG001
        if raised:
            logger.warning("signal %d received again; switching the servos off first", signum)
            return
        raised.append(signum)
        raise PlaybackInterrupted(signum)

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


@contextlib.contextmanager
def defer_signals() -> Iterator[list[int]]:
    """Ignore (but record) SIGINT and SIGTERM inside the block, so cleanup cannot be cut short."""
    received: list[int] = []
    if not _in_main_thread():
        yield received
        return

    def handler(signum, frame):  # noqa: ARG001
        received.append(signum)
        logger.warning("signal %d received while switching the servos off; finishing that first", signum)

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield received
    finally:
        for s, h in old.items():
            signal.signal(s, h)


# ---------------------------------------------------------------------------------------------
# servo configuration

def eeprom_settings(rig: Rig, k: int) -> dict[str, int]:
    """EEPROM values of string ``k``'s servo, in register units, in write order.

    Position limits are written too, but in mode 5 the servo ignores them (the controller's
    clamping is what bounds the travel), and values are clipped to the register's
    0..ticks_per_rev-1 range.
    """
    table = rig.servo.table
    lo, hi = rig.tick_limits(k)
    top = table.ticks_per_rev - 1
    return {
        "operating_mode": rig.servo.operating_mode,
        "current_limit": rig.servo.current_limit_units,
        "velocity_limit": rig.servo.velocity_limit_units,
        "max_position_limit": min(max(hi, 0), top),
        "min_position_limit": min(max(lo, 0), top),
        "shutdown": rig.servo.shutdown,
        "return_delay_time": int(round(rig.servo.return_delay_us / 2.0)),
    }


def configure_eeprom(bus: ServoBus, rig: Rig) -> list[str]:
    """Write the rig's limits to every servo's EEPROM (torque must be off) and read them back.

    Only values that differ are written (EEPROM wears). Returns one line per change.

    Raises
    ------
    ConfigMismatch
        If a value does not read back as written.
    """
    changes = []
    for k, s in enumerate(rig.strings):
        wanted = eeprom_settings(rig, k)
        for name, value in wanted.items():
            current = bus.read(s.servo_id, name)
            if current != value:
                bus.write(s.servo_id, name, value)
                changes.append(f"{rig.label(k)}: {name} {current} -> {value}")
                logger.info("%s: EEPROM %s %d -> %d", rig.label(k), name, current, value)
        for name, value in wanted.items():
            bus.verify(s.servo_id, name, value)
    return changes


def _check_servos(bus: ServoBus, rig: Rig) -> None:
    """Ping every servo, check model number and Hardware Error Status."""
    expected = rig.servo.table.model_number
    for k, s in enumerate(rig.strings):
        try:
            model = bus.ping(s.servo_id, allow_alert=True)  # a latched error is reported below
        except ServoCommError as exc:
            err = ServoCommError(f"{rig.label(k)} does not answer on {bus.port_name} ({exc}); check ID, baud rate "
                                 "and wiring with `servo scan`", servo_id=s.servo_id, result=exc.result)
            err.no_answer = True  # a ping, not a servo that answered and stays on
            raise err from None
        if expected is not None and model != expected:
            raise ServoStateError(f"{rig.label(k)}: model number {model}, the rig's table "
                                  f"{rig.servo.table.name!r} expects {expected}", s.servo_id)
        status = bus.read(s.servo_id, "hardware_error_status", allow_alert=True)
        if status:
            from .protocol import describe_hardware_error

            raise ServoStateError(f"{rig.label(k)}: hardware error 0x{status:02X} ({describe_hardware_error(status)}) "
                                  "is latched; fix the cause, then reboot or power-cycle the servo", s.servo_id)


class ServoSession:
    """Context manager: open, check and configure the servos; always switch them off on exit.

    ``with ServoSession(bus, rig) as session:`` opens the bus, checks every servo, switches
    torque off (verified) and writes the EEPROM limits. :meth:`arm` then enables motion. On
    exit, for any reason, torque is switched off on every servo (broadcast + per servo with
    read-back), the watchdog is disarmed and the port closed, with signals deferred.
    """

    def __init__(self, bus: ServoBus, rig: Rig, configure: bool = True) -> None:
        self.bus = bus
        self.rig = rig
        self.configure = configure
        self.changes: list[str] = []
        self.armed = False
        self.unconfirmed: list[int] = []
        """Servos whose torque could not be confirmed off at exit."""

    def __enter__(self) -> "ServoSession":
        self.bus.open()
        try:
            _check_servos(self.bus, self.rig)
            unconfirmed = self.bus.torque_off(self.rig.servo_ids)
            if unconfirmed:
                raise ServoCommError(f"could not switch torque off on servo(s) {unconfirmed} before configuring")
            if self.configure:
                self.changes = configure_eeprom(self.bus, self.rig)
        except BaseException as exc:
            with defer_signals():
                self._shutdown()
                self._mark(exc, before_torque_on=True)  # this session switched no torque on
            raise
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        with defer_signals():  # first: a second signal must not skip the torque off
            if exc is not None and not isinstance(exc, Exception):
                logger.warning("stopping: %s", exc or exc_type.__name__)
            elif exc is not None:
                logger.error("stopping after error: %s", exc)
            armed = self.armed  # whether this session switched torque on
            self._shutdown()
            if exc is not None:
                self._mark(exc, before_torque_on=not armed)

    def _mark(self, exc: BaseException, before_torque_on: bool = False) -> None:
        """Record on a propagating exception that torque off was sent to every servo, which
        servos may still have torque (and whether that is all of them), and whether the
        session had switched any torque on."""
        marks = {"torque_off_sent": True, "before_torque_on": before_torque_on,
                 "none_confirmed": set(self.unconfirmed) >= set(self.rig.servo_ids)}
        if self.unconfirmed:
            marks["torque_unconfirmed"] = tuple(self.unconfirmed)
        try:
            for name, value in marks.items():
                setattr(exc, name, value)
        except AttributeError:  # pragma: no cover - an exception type without a __dict__
            pass

    def _shutdown(self) -> None:
        """Torque off, watchdog disarmed, port closed; never raises (a dead port included)."""
        with defer_signals():
            self.unconfirmed = self.bus.torque_off(self.rig.servo_ids)
            if self.armed:
                # a servo whose torque may still be on keeps its watchdog: it stops if nothing comes
                for sid in (i for i in self.rig.servo_ids if i not in self.unconfirmed):
                    try:
                        self.bus.write(sid, "bus_watchdog", 0)
                    except Exception as exc:  # noqa: BLE001 - cleanup must go on, servo by servo
                        logger.warning("%s: could not disarm the watchdog: %s", self.bus.name(sid), exc)
            self.armed = False
            try:
                self.bus.close()
            except Exception as exc:  # noqa: BLE001
                logger.warning("closing the port: %s", exc)

    def present_positions(self) -> dict[int, int]:
        """Present positions [ticks]; refuses to start if a servo is outside its travel."""
        state = self.bus.read_state(self.rig.servo_ids)
        out = {}
        for k, s in enumerate(self.rig.strings):
            pos = state[s.servo_id].position
            lo, hi = self.rig.tick_limits(k)
            if not lo <= pos <= hi:
                raise ServoStateError(
                    f"{self.rig.label(k)} is at {pos} ticks, outside its travel [{lo}, {hi}] "
                    f"(zero_offset {s.zero_offset}, travel_mm {list(s.travel_mm)}); wind the spool back by hand "
                    "with torque off or recalibrate (`servo calibrate`)", s.servo_id)
            out[s.servo_id] = pos
        return out

    def arm(self, positions: dict[int, int]) -> None:
        """Clear the watchdog, tension cap, profile velocity and acceleration, goal = present, watchdog, torque
        on (verified).

        The watchdog is cleared first: while a watchdog error is latched (a previous controller
        died with the servos armed), the servos refuse every goal write.
        """
        rig, bus = self.rig, self.bus
        self.armed = True
        for s in rig.strings:
            bus.write(s.servo_id, "bus_watchdog", 0)  # clears a latched watchdog error
        for k, s in enumerate(rig.strings):
            bus.set_goal_current(s.servo_id, rig.goal_current_units(k))
            bus.write_verified(s.servo_id, "profile_velocity", rig.servo.velocity_limit_units)
            # 0 = no acceleration limit of the servo's own: the plan already bounds the
            # acceleration, and a value left by another program would make the servo lag
            # the streamed goals (then playback stops on the tracking check)
            bus.write_verified(s.servo_id, "profile_acceleration", 0)
            bus.set_goal_position(s.servo_id, positions[s.servo_id])
        watchdog = int(math.ceil(rig.bus.watchdog_ms / rig.servo.table.watchdog_unit_ms))
        for s in rig.strings:
            if watchdog:
                bus.write_verified(s.servo_id, "bus_watchdog", watchdog)
        for s in rig.strings:
            bus.write_verified(s.servo_id, "torque_enable", 1)
        logger.info("torque on, watchdog %d ms", watchdog * rig.servo.table.watchdog_unit_ms)


# ---------------------------------------------------------------------------------------------
# playback

@dataclasses.dataclass(frozen=True)
class PlaybackOptions:
    """How to play a design."""

    seconds_per_pose: float = 2.0
    """Time to move from one keyframe to the next [s] (longer if the speed bounds need it)."""
    hold_s: float = 1.0
    """Time to hold each pose [s]."""
    rate_hz: float | None = None
    """Goal update rate [Hz]; ``None`` uses the rig's ``bus.update_rate_hz``."""
    profile: str | None = None
    """Interpolation profile; ``None`` uses the rig's ``motion.profile``."""
    poses: tuple[str, ...] | None = None
    """Poses to play, in order; ``None`` plays all of them in the design's order."""
    realtime: bool = True
    """Pace frames at ``rate_hz`` (False: as fast as possible, for dry runs)."""
    allow_long_approach: bool = False
    """Start even if a string is more than the rig's ``motion.max_approach_mm`` from rest
    (the first move, to rest, is then that long)."""
    allow_uncalibrated: bool = False
    """Play on a rig that was never calibrated (no ``calibrated = true``: its ``zero_offset``
    values are placeholders, so every goal could be far off); refused otherwise."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.seconds_per_pose) and self.seconds_per_pose > 0):
            raise ValueError(f"seconds_per_pose = {self.seconds_per_pose!r}: must be > 0")
        if not (math.isfinite(self.hold_s) and self.hold_s >= 0):
            raise ValueError(f"hold = {self.hold_s!r}: must be >= 0")
        if self.rate_hz is not None and not (math.isfinite(self.rate_hz) and 1 <= self.rate_hz <= 1000):
            raise ValueError(f"rate_hz = {self.rate_hz!r}: must be in [1, 1000]")
        if self.profile is not None and self.profile not in ("linear", "trapezoid", "minjerk"):
            raise ValueError(f"profile = {self.profile!r}: must be 'linear', 'trapezoid' or 'minjerk'")


@dataclasses.dataclass(frozen=True)
class PlaybackPlan:
    """Everything that will be sent, computed before the servos move."""

    trajectory: Trajectory
    """String-length trajectory [mm]."""
    rate_hz: float
    """Frame rate [Hz]."""
    times: np.ndarray
    """Frame times (k,) [s]."""
    lengths_mm: np.ndarray
    """String lengths per frame (k, n) [mm]."""
    ticks: np.ndarray
    """Goal positions per frame (k, n) [ticks], int64."""
    segment: np.ndarray
    """Index of the trajectory segment of each frame (k,)."""
    servo_ids: tuple[int, ...]
    """Servo of each column."""
    peak_speed_mm_s: float
    """Largest sampled string speed [mm/s]."""
    peak_accel_mm_s2: float
    """Largest sampled string acceleration [mm/s^2]."""


def plan_playback(design: StringDesign, rig: Rig, options: PlaybackOptions,
                  start_mm: Sequence[float] | None = None) -> PlaybackPlan:
    """Check the design against the rig and compute every frame.

    Parameters
    ----------
    start_mm : sequence of float, optional
        Where the strings are at t = 0 [mm] (from the present positions); default: rest.

    Raises
    ------
    DesignRefused
        If a pose breaks a travel, tension or current limit.
    ValueError
        If the rate (``options.rate_hz``, default the rig's ``update_rate_hz``) does not fit the
        rig: watchdog shorter than two periods, or a frame's wire time plus USB latency above
        80 % of the period (:meth:`~.rig.Rig.check_update_rate`).
    """
    validate_design(design, rig)
    profile = options.profile or rig.motion.profile
    rate = options.rate_hz or rig.bus.update_rate_hz
    try:  # the rig's checks of bus.update_rate_hz, at the rate actually used
        if rate != rig.bus.update_rate_hz:
            dataclasses.replace(rig, bus=dataclasses.replace(rig.bus, update_rate_hz=rate))
        rig.check_update_rate(rate)
    except ValueError as exc:
        what = f"rate_hz = {rate:g} (--rate)" if rate != rig.bus.update_rate_hz else \
            f"bus.update_rate_hz = {rate:g}"
        raise ValueError(f"{what} does not fit the rig {rig.source or rig.name}: {exc}") from None
    waypoints = waypoints_from_design(design, options.seconds_per_pose, options.hold_s, options.poses)
    start = tuple(start_mm) if start_mm is not None else design.rest_length_mm
    traj = plan_trajectory(start, waypoints, profile, rig.motion.max_speed_mm_s, rig.motion.max_accel_mm_s2)
    times, lengths = traj.sample(rate)
    peak_v, peak_a = check_bounds(times, lengths, rig.motion.max_speed_mm_s, rig.motion.max_accel_mm_s2,
                                  check_accel=profile != "linear")
    ticks = goal_ticks(rig, design.rest_length_mm, lengths)
    for k in range(len(rig.strings)):
        lo, hi = rig.tick_limits(k)
        if ticks[:, k].min() < lo or ticks[:, k].max() > hi:  # pragma: no cover - keyframes were checked
            raise ValueError(f"{rig.label(k)}: planned goals leave the travel [{lo}, {hi}]")
    return PlaybackPlan(traj, rate, times, lengths, ticks, traj.segment_index(times), rig.servo_ids, peak_v, peak_a)


@dataclasses.dataclass(frozen=True)
class PlaybackReport:
    """What happened during a playback."""

    frames_sent: int
    """Frames whose goals went on the bus."""
    frames_planned: int
    """Frames in the plan."""
    duration_s: float
    """Wall-clock time of the loop [s]."""
    achieved_rate_hz: float
    """Frames per second actually achieved [Hz]."""
    max_late_ms: float
    """Largest delay of a frame behind its schedule [ms]."""
    late_frames: int
    """Frames sent more than one period late."""
    total_late_ms: float
    """How far the playback fell behind its plan in all [ms]: each late frame delays the rest
    of the plan (the motion slows down; it never catches up faster than planned)."""
    clamped_goals: int
    """Goals the guard had to clamp (0 for a checked plan)."""
    retries: int
    """Bus transactions that needed another attempt."""
    log_path: str | None
    """CSV log written."""
    torque_unconfirmed: tuple[int, ...] = ()
    """Servos whose torque could not be confirmed off at the end (see :meth:`ServoSession.__exit__`);
    non-empty means: switch the servo power off."""


def open_log(log_path: str | pathlib.Path) -> TextIO:
    """Create the CSV log file (and its folder) for writing.

    Raises
    ------
    ValueError
        If the path cannot be written (a missing permission, a folder in the way, ...).
    """
    path = pathlib.Path(log_path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        return path.open("w", newline="", encoding="utf-8")
    except OSError as exc:
        where = f": {exc.filename}" if exc.filename and str(exc.filename) != str(path) else ""
        raise ValueError(f"log {path}: cannot write it ({exc.strerror or exc}{where})") from None


# A frame later than this fraction of the period delays the rest of the plan (lateness below
# it, e.g. a sleep's overshoot of ~0.1 ms, would otherwise add up to a drift and a false
# "behind" warning on every playback: 25 ms on a 4 s plan). Below it the next frame keeps its
# time, so two goals are at least (1 - _STALL_FRACTION) periods apart: the string speed stays
# within 1 / (1 - _STALL_FRACTION) = 1.05 x the plan's.
_STALL_FRACTION = 0.05


def play(bus: ServoBus, rig: Rig, plan: PlaybackPlan, log_path: str | pathlib.Path | None = None,
         realtime: bool = True, clock: Callable[[], float] = time.perf_counter,
         sleep: Callable[[float], None] = time.sleep, log_file: TextIO | None = None) -> PlaybackReport:
    """Send the plan's frames: Sync Write goals, Sync Read state, check, log, keep the rate.

    The servos must be armed (see :class:`ServoSession`). Frames are never skipped: a frame
    later than 5 % of a period (``_STALL_FRACTION``) delays the rest of the plan by its
    lateness, so the next goal comes a full period after it; a smaller delay is absorbed by
    the next sleep. Two goals are thus at least 0.95 periods apart, and the string speed stays
    within 1.05 x the plan's (the motion slows down, it never catches up). The total delay
    is reported (and logged as a warning if it exceeds a period). Every paced frame
    (``realtime``) checks that each servo follows: a present position more than the rig's
    ``motion.max_tracking_error_mm`` from the goal of the frame before stops playback.

    Parameters
    ----------
    log_path : str or Path, optional
        CSV log; opened here with :func:`open_log` unless ``log_file`` is given.
    log_file : text file, optional
        The log already opened by the caller (who closes it), so that a bad path is found
        before the servos are armed.

    Raises
    ------
    ServoStateError
        If a servo does not hold the goal just sent, or does not follow it.
    ServoError
        On any other bus or servo failure.
    """
    ids = plan.servo_ids
    period = 1.0 / plan.rate_hz
    names = [seg.name for seg in plan.trajectory.segments] or ["rest"]
    table = rig.servo.table
    fh = log_file
    own = False
    writer = None
    if fh is None and log_path is not None:
        fh = open_log(log_path)
        own = True
    if fh is not None:
        writer = csv.writer(fh)
        header = ["t_s", "wall_s", "segment"]
        for sid in ids:
            header += [f"length_mm_{sid}", f"goal_{sid}", f"position_{sid}", f"velocity_rpm_{sid}", f"current_ma_{sid}"]
        writer.writerow(header)
    clamped0 = bus.guard.clamped
    retries0 = bus.retry_count
    sent = 0
    max_late = 0.0
    late = 0
    behind = 0.0  # how far the plan has been pushed back by late frames [s]
    previous = None  # the goals of the frame before: the servos have had a period for them
    t_start = clock()
    try:
        for k in range(len(plan.times)):
            due = t_start + behind + plan.times[k]
            if realtime:
                now = clock()
                if now < due:
                    sleep(due - now)
                lateness = clock() - due
                max_late = max(max_late, lateness)
                if lateness > period:
                    late += 1
                if lateness > _STALL_FRACTION * period:
                    # the rest of the plan waits: no burst of catch-up frames (a sleep's
                    # usual overshoot, well below this, is absorbed by the next sleep)
                    behind += lateness
            sent_goals = bus.send_goal_positions(dict(zip(ids, plan.ticks[k].tolist())))
            sent += 1
            state = bus.read_state(ids)
            if any(state[sid].goal != sent_goals[sid] for sid in ids):
                state = _resend_goals(bus, rig, sent_goals, ids, state)
            if writer is not None:
                row = [f"{plan.times[k]:.4f}", f"{clock() - t_start:.4f}", names[int(plan.segment[k])]]
                for j, sid in enumerate(ids):
                    st = state[sid]
                    row += [f"{plan.lengths_mm[k, j]:.4f}", sent_goals[sid], st.position,
                            f"{st.velocity * table.velocity_unit_rpm:.3f}", f"{st.current * table.current_unit_ma:.1f}"]
                writer.writerow(row)
                if k % 25 == 0:
                    fh.flush()
            if realtime and previous is not None:  # unpaced frames outrun any servo
                _check_tracking(bus, rig, previous, state)
            previous = sent_goals
    finally:
        if own:
            fh.close()
        elif fh is not None:
            fh.flush()
    if behind > period:
        logger.warning("playback fell %.0f ms behind its plan in all (%d frame(s) more than one period late, "
                       "worst %.0f ms); the motion was slowed down by as much, never sped up", behind * 1e3,
                       late, max_late * 1e3)
    elapsed = clock() - t_start
    rate = (sent - 1) / elapsed if sent > 1 and elapsed > 0 else 0.0
    return PlaybackReport(sent, len(plan.times), elapsed, rate, max_late * 1e3, late, behind * 1e3,
                          bus.guard.clamped - clamped0, bus.retry_count - retries0,
                          str(log_path) if log_path is not None else None)


def _check_tracking(bus: ServoBus, rig: Rig, goals: dict[int, int], state) -> None:
    """Stop if a servo's present position is more than ``max_tracking_error_mm`` from its goal
    of the frame before (the one it has had a period to reach)."""
    limit = rig.motion.max_tracking_error_mm
    for k, s in enumerate(rig.strings):
        sid = s.servo_id
        error_mm = abs(state[sid].position - goals[sid]) / rig.servo.table.ticks_per_mm(s.spool_radius_mm)
        if error_mm > limit:
            raise ServoStateError(
                f"{rig.label(k)} is {error_mm:.1f} mm from its goal (present position {state[sid].position}, goal "
                f"{goals[sid]} ticks), more than motion.max_tracking_error_mm = {limit:g}: it does not follow "
                "(stalled at its tension cap, string snagged, or direction wrong); playback stopped", sid)


def _resend_goals(bus: ServoBus, rig: Rig, goals: dict[int, int], ids: tuple[int, ...], state):
    """A servo does not hold the goal just sent (Sync Write has no reply): send it once more, then stop."""
    missed = [sid for sid in ids if state[sid].goal != goals[sid]]
    bus.retry_count += 1
    logger.warning("goal not taken by %s; sending it again", ", ".join(bus.name(sid) for sid in missed))
    bus.send_goal_positions(goals)
    state = bus.read_state(ids)
    missed = [sid for sid in ids if state[sid].goal != goals[sid]]
    if not missed:
        return state
    sid = missed[0]
    reason = "the goal write was refused or lost"
    try:
        if bus.read(sid, "bus_watchdog", allow_alert=True) == -1:
            reason = (f"its bus watchdog expired (no packet for more than {rig.bus.watchdog_ms:g} ms: the controller "
                      "stalled), so it stopped and refuses goals")
    except ServoError:
        pass
    raise ServoStateError(f"{bus.name(sid)} holds goal {state[sid].goal}, not the {goals[sid]} just sent: {reason}; "
                          "playback stopped", sid)


def uncalibrated_message(rig: Rig, result_dir: str = "RESULT_DIR", rig_path: str | None = None) -> str:
    """Why a never-calibrated rig is not played, and how to calibrate it."""
    return (f"rig {rig.source or rig.name} was never calibrated (no `calibrated = true`): its zero_offset values are "
            "placeholders, so every goal, and the first move, could be far off. Put the character at rest and run "
            f"`characterdesign servo calibrate {result_dir} --rig {rig_path or rig.source or 'RIG'} --port PORT`, then "
            "play with the calibrated rig it writes (allow_uncalibrated / --uncalibrated plays this one anyway)")


def run_playback(design: StringDesign, rig: Rig, bus: ServoBus, options: PlaybackOptions,
                 log_path: str | pathlib.Path | None = None,
                 on_plan: Callable[[PlaybackPlan], None] | None = None) -> PlaybackReport:
    """Check, configure, arm, play, and switch off (see the module docstring for the order).

    Raises
    ------
    DesignRefused
        Before the port is opened, if the design breaks a limit.
    ValueError
        Before the port is opened, if ``options.rate_hz`` does not fit the rig, the log
        cannot be written, or the rig was never calibrated (unless
        ``options.allow_uncalibrated``).
    ServoError
        On a bus or servo failure (torque has been switched off when it propagates, except on
        the servos in its ``torque_unconfirmed``).
    PlaybackInterrupted
        On SIGINT/SIGTERM (as for ServoError).

    The report's ``torque_unconfirmed`` lists the servos whose torque could not be confirmed
    off at the end. The first move, from where the servos are to rest, is logged per string
    and refused (:class:`ServoStateError`, nothing moved) if longer than the rig's
    ``motion.max_approach_mm``, unless ``options.allow_long_approach``.
    """
    if not rig.is_calibrated and not options.allow_uncalibrated:
        raise ValueError(uncalibrated_message(rig))
    with _muted("characterdesign.hardware.trajectory"):  # its notes come with the real plan
        plan_playback(design, rig, options)  # refuse before touching the bus
    log_file = open_log(log_path) if log_path is not None else None  # a bad path, before any torque
    try:
        with signal_guard():
            with ServoSession(bus, rig) as session:
                positions = session.present_positions()
                start = lengths_from_ticks(rig, design.rest_length_mm, [positions[sid] for sid in rig.servo_ids])
                _check_approach(rig, design.rest_length_mm, start, positions, options.allow_long_approach)
                plan = plan_playback(design, rig, options, start_mm=start)
                if on_plan is not None:
                    on_plan(plan)
                session.arm(positions)
                report = play(bus, rig, plan, log_path, realtime=options.realtime, log_file=log_file)
    finally:
        if log_file is not None:
            log_file.close()
    if session.unconfirmed:
        report = dataclasses.replace(report, torque_unconfirmed=tuple(session.unconfirmed))
    return report


def _check_approach(rig: Rig, rest_mm: Sequence[float], start_mm: Sequence[float], positions: dict[int, int],
                    allow: bool) -> None:
    """Log the first move (present -> rest) per string; refuse one above ``max_approach_mm``."""
    limit = rig.motion.max_approach_mm
    too_far = []
    for k, s in enumerate(rig.strings):
        distance = abs(start_mm[k] - rest_mm[k])
        logger.info("%s: approach to rest %.1f mm (present position %d, zero_offset %d ticks)", rig.label(k),
                    distance, positions[s.servo_id], s.zero_offset)
        if distance > limit:
            too_far.append(f"{rig.label(k)} {distance:.1f} mm")
    if too_far and not allow:
        raise ServoStateError(
            f"the first move, to rest, would be longer than motion.max_approach_mm = {limit:g}: "
            f"{', '.join(too_far)}; the servos are far from their calibrated zero (check the calibration with "
            "`servo scan` / `servo calibrate`), or confirm the move with --allow-approach; nothing was moved")
    if too_far:
        logger.warning("long approach to rest confirmed: %s", ", ".join(too_far))


# ---------------------------------------------------------------------------------------------
# scan and calibrate

@dataclasses.dataclass(frozen=True)
class ScanEntry:
    """What ``servo scan`` found for one servo."""

    servo_id: int
    """Servo ID."""
    label: str
    """String label from the rig, or ``"not in rig"``."""
    found: bool
    """Whether the servo answered a ping."""
    model_number: int | None = None
    """Model Number."""
    operating_mode: int | None = None
    """Operating Mode register."""
    torque_enable: int | None = None
    """Torque Enable register."""
    hardware_error: int | None = None
    """Hardware Error Status register."""
    position: int | None = None
    """Present Position [ticks]."""
    in_travel: bool | None = None
    """Whether the position is inside the rig's travel."""
    problem: str = ""
    """What is wrong with this servo, if anything."""
    note: str = ""
    """What calibrate or play will change, not a fault (e.g. the operating mode of a new
    servo: factory mode 3, which they write)."""


def scan(bus: ServoBus, rig: Rig, broadcast: bool = True) -> list[ScanEntry]:
    """Ping the rig's servos (and broadcast-ping for others) and read their state; moves nothing."""
    entries = []
    others: dict[int, int] = {}
    if broadcast:
        try:
            others = {k: v for k, v in bus.broadcast_ping().items() if k not in rig.servo_ids}
        except ServoError as exc:
            logger.warning("broadcast ping: %s", exc)
    for k, s in enumerate(rig.strings):
        sid = s.servo_id
        try:
            model = bus.ping(sid, allow_alert=True)
        except ServoError as exc:
            entries.append(ScanEntry(sid, rig.label(k), False, problem=str(exc)))
            continue
        problems = []
        expected = rig.servo.table.model_number
        if expected is not None and model != expected:
            problems.append(f"model {model}, expected {expected}")
        try:
            hw = bus.read(sid, "hardware_error_status", allow_alert=True)
            mode = bus.read(sid, "operating_mode", allow_alert=True)
            torque = bus.read(sid, "torque_enable", allow_alert=True)
            pos = bus.read(sid, "present_position", allow_alert=True)
        except ServoError as exc:
            entries.append(ScanEntry(sid, rig.label(k), True, model, problem=str(exc)))
            continue
        lo, hi = rig.tick_limits(k)
        if hw:
            from .protocol import describe_hardware_error

            problems.append(f"hardware error 0x{hw:02X} ({describe_hardware_error(hw)})")
        note = ""
        if mode != rig.servo.operating_mode:  # new servos (factory mode 3): configured later
            note = f"operating mode {mode}, rig wants {rig.servo.operating_mode} (calibrate and play write it)"
        if not lo <= pos <= hi:
            problems.append(f"position {pos} outside travel [{lo}, {hi}]")
        entries.append(ScanEntry(sid, rig.label(k), True, model, mode, torque, hw, pos, lo <= pos <= hi,
                                 "; ".join(problems), note))
    for sid, model in sorted(others.items()):
        entries.append(ScanEntry(sid, "not in rig", True, model, problem="answers but is not in the rig file"))
    return entries


def calibrate(bus: ServoBus, rig: Rig, rest_length_mm=None) -> tuple[Rig, list[str]]:
    """Take the present positions (character at rest, torque off) as the new zero offsets.

    ``rest_length_mm``: the rest lengths of the design the strings are tied for (one per
    string), recorded in the calibrated rig so that playing another design is refused; None:
    no record. Writes the EEPROM limits for the new zeros and verifies them. Returns the
    calibrated rig and notes for the user. Nothing moves: torque stays off.
    """
    notes: list[str] = []
    with signal_guard(), ServoSession(bus, rig, configure=False) as session:
        state = bus.read_state(rig.servo_ids)
        zeros = {sid: state[sid].position for sid in rig.servo_ids}
        new_rig = with_zero_offsets(rig, zeros, rest_length_mm)
        table = rig.servo.table
        for k, s in enumerate(new_rig.strings):
            old = rig.strings[k].zero_offset
            notes.append(f"{new_rig.label(k)}: zero_offset {old} -> {s.zero_offset}")
            lo, hi = new_rig.tick_limits(k)
            if lo < 0 or hi > table.ticks_per_rev - 1:
                notes.append(f"  warning: travel [{lo}, {hi}] ticks crosses 0..{table.ticks_per_rev - 1}; after a power "
                             "cycle the servo reports its position modulo one turn and playback will refuse to start. "
                             "Turn the spool horn on its spline (or the string on the spool) so the zero sits nearer "
                             "the middle of the turn, then calibrate again")
        session.rig = new_rig
        session.changes = configure_eeprom(bus, new_rig)
        notes.extend(session.changes)
    return new_rig, notes
