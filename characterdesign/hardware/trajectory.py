"""Keyframes and the interpolation between them, with bounded string speed and acceleration.

Interpolation is in string length. Within a segment every string follows the same normalized
profile ``s(tau)``, ``tau = (t - t0) / T`` in [0, 1], so all strings arrive together:

========== ============================== ================ ====================
profile    ``s(tau)``                     peak speed       peak acceleration
========== ============================== ================ ====================
linear     ``tau``                        ``D / T``        unbounded (corners)
trapezoid  1/3 accelerate, cruise, brake  ``1.5 D / T``    ``4.5 D / T^2``
minjerk    ``10 tau^3 - 15 tau^4 + 6 tau^5`` ``1.875 D / T`` ``5.774 D / T^2``
========== ============================== ================ ====================

where ``D`` is the largest length change of the segment. A segment whose requested duration
would break ``max_speed_mm_s`` or ``max_accel_mm_s2`` is slowed down (and a warning logged).
Every profile is monotone within a segment, so the interpolated lengths never leave the range
spanned by the keyframes: if the keyframes are inside the travel limits, so is every frame.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from typing import Sequence

import numpy as np

from .design import StringDesign

__all__ = ["PROFILE_PEAKS", "Segment", "Trajectory", "Waypoint", "check_bounds", "min_duration",
           "plan_trajectory", "waypoints_from_design"]

logger = logging.getLogger(__name__)

PROFILE_PEAKS: dict[str, tuple[float, float]] = {
    "linear": (1.0, math.inf),
    "trapezoid": (1.5, 4.5),
    "minjerk": (1.875, 10.0 / math.sqrt(3.0)),
}
"""Peak speed and acceleration of each profile for a unit move in unit time."""


def profile_shape(profile: str, tau: np.ndarray) -> np.ndarray:
    """Normalized position ``s(tau)`` in [0, 1] of a profile, for ``tau`` in [0, 1]."""
    tau = np.clip(np.asarray(tau, dtype=float), 0.0, 1.0)
    if profile == "linear":
        return tau
    if profile == "minjerk":
        return tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)
    if profile == "trapezoid":
        a = 4.5
        return np.where(tau < 1 / 3, 0.5 * a * tau**2,
                        np.where(tau <= 2 / 3, 0.25 + 1.5 * (tau - 1 / 3), 1.0 - 0.5 * a * (1.0 - tau) ** 2))
    raise ValueError(f"profile = {profile!r}: must be one of {sorted(PROFILE_PEAKS)}")


def min_duration(distance_mm: float, profile: str, max_speed_mm_s: float, max_accel_mm_s2: float) -> float:
    """Shortest segment duration [s] that moves ``distance_mm`` within the speed and accel bounds."""
    if distance_mm <= 0:
        return 0.0
    v_coef, a_coef = PROFILE_PEAKS[profile]
    t = v_coef * distance_mm / max_speed_mm_s
    if math.isfinite(a_coef):
        t = max(t, math.sqrt(a_coef * distance_mm / max_accel_mm_s2))
    return t


@dataclasses.dataclass(frozen=True)
class Waypoint:
    """A target of the playback: reach ``length_mm`` in ``duration_s`` after the previous one."""

    name: str
    """Label (pose name, ``rest``, ``pose1 (hold)``)."""
    length_mm: tuple[float, ...]
    """String lengths to reach [mm]."""
    duration_s: float
    """Requested time from the previous waypoint [s]; 0 means as fast as the bounds allow."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.duration_s) and self.duration_s >= 0):
            raise ValueError(f"waypoint {self.name!r}: duration_s = {self.duration_s!r} must be >= 0")


@dataclasses.dataclass(frozen=True)
class Segment:
    """One interpolated move (or hold) between two sets of lengths."""

    name: str
    """Name of the waypoint this segment reaches."""
    t0: float
    """Start time [s]."""
    duration: float
    """Duration [s] (after slowing down for the bounds)."""
    start_mm: tuple[float, ...]
    """Lengths at the start [mm]."""
    end_mm: tuple[float, ...]
    """Lengths at the end [mm]."""
    requested: float
    """Duration that was asked for [s]."""


@dataclasses.dataclass(frozen=True)
class Trajectory:
    """Piecewise string-length trajectory."""

    segments: tuple[Segment, ...]
    """Segments in time order, back to back."""
    profile: str
    """Interpolation profile (``linear``, ``trapezoid``, ``minjerk``)."""
    start_mm: tuple[float, ...]
    """Lengths at t = 0 [mm]."""

    @property
    def duration(self) -> float:
        """Total duration [s]."""
        return self.segments[-1].t0 + self.segments[-1].duration if self.segments else 0.0

    @property
    def end_mm(self) -> tuple[float, ...]:
        """Lengths at the end [mm]."""
        return self.segments[-1].end_mm if self.segments else self.start_mm

    def segment_index(self, t: np.ndarray) -> np.ndarray:
        """Index of the segment active at each time (clamped to the first/last)."""
        starts = np.array([s.t0 for s in self.segments]) if self.segments else np.zeros(1)
        return np.clip(np.searchsorted(starts, np.asarray(t, dtype=float), side="right") - 1, 0,
                       max(len(self.segments) - 1, 0))

    def at(self, t: float | np.ndarray) -> np.ndarray:
        """String lengths [mm] at time(s) ``t`` [s]; shape (n,) or (k, n). Constant outside [0, duration]."""
        t_arr = np.atleast_1d(np.asarray(t, dtype=float))
        out = np.empty((t_arr.size, len(self.start_mm)))
        if not self.segments:
            out[:] = self.start_mm
        else:
            idx = self.segment_index(t_arr)
            for j, seg in enumerate(self.segments):
                mask = idx == j
                if not mask.any():
                    continue
                a = np.asarray(seg.start_mm)
                b = np.asarray(seg.end_mm)
                tau = (t_arr[mask] - seg.t0) / seg.duration if seg.duration > 0 else np.ones(mask.sum())
                s = profile_shape(self.profile, tau)  # (m,)
                out[mask] = a + s[:, None] * (b - a)
        return out[0] if np.ndim(t) == 0 else out

    def sample(self, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
        """Frames at a fixed rate: times (k,) [s] from 0 to the first tick at or after the end, lengths (k, n) [mm]."""
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz = {rate_hz!r}: must be > 0")
        k = int(math.ceil(self.duration * rate_hz - 1e-9)) + 1
        times = np.arange(k) / rate_hz
        return times, self.at(times).reshape(k, -1)


def waypoints_from_design(design: StringDesign, seconds_per_pose: float, hold_s: float,
                          poses: Sequence[str] | None = None) -> list[Waypoint]:
    """Rest, then each pose (reached in ``seconds_per_pose``, held ``hold_s``), then rest again.

    The first waypoint (rest, duration 0) is the approach from wherever the servos are.
    """
    if not (math.isfinite(seconds_per_pose) and seconds_per_pose > 0):
        raise ValueError(f"seconds_per_pose = {seconds_per_pose!r}: must be > 0")
    if not (math.isfinite(hold_s) and hold_s >= 0):
        raise ValueError(f"hold = {hold_s!r}: must be >= 0")
    selected = [design.pose(name) for name in poses] if poses else list(design.poses)
    rest = design.rest_length_mm
    out = [Waypoint("rest", rest, 0.0)]
    for p in selected:
        out.append(Waypoint(p.name, p.length_mm, seconds_per_pose))
        if hold_s > 0:
            out.append(Waypoint(f"{p.name} (hold)", p.length_mm, hold_s))
    out.append(Waypoint("rest", rest, seconds_per_pose))
    return out


def plan_trajectory(start_mm: Sequence[float], waypoints: Sequence[Waypoint], profile: str,
                    max_speed_mm_s: float, max_accel_mm_s2: float) -> Trajectory:
    """Time the waypoints, slowing down any segment that would break the bounds.

    Parameters
    ----------
    start_mm : sequence of float, (n,)
        Lengths at t = 0 [mm] (where the servos are).
    waypoints : sequence of Waypoint
    profile : str
        ``linear``, ``trapezoid`` or ``minjerk``.
    max_speed_mm_s, max_accel_mm_s2 : float
        Bounds on every string's speed [mm/s] and acceleration [mm/s^2].
    """
    if profile not in PROFILE_PEAKS:
        raise ValueError(f"profile = {profile!r}: must be one of {sorted(PROFILE_PEAKS)}")
    current = tuple(float(v) for v in start_mm)
    t = 0.0
    segments = []
    for wp in waypoints:
        if len(wp.length_mm) != len(current):
            raise ValueError(f"waypoint {wp.name!r}: {len(wp.length_mm)} lengths, expected {len(current)}")
        distance = float(np.max(np.abs(np.asarray(wp.length_mm) - np.asarray(current))))
        needed = min_duration(distance, profile, max_speed_mm_s, max_accel_mm_s2)
        duration = max(wp.duration_s, needed)
        if duration <= 0:
            current = tuple(wp.length_mm)
            continue
        if needed > wp.duration_s and wp.duration_s > 0:
            logger.warning("segment to %r slowed from %.3f s to %.3f s to keep string speed <= %g mm/s and "
                           "acceleration <= %g mm/s^2 (largest change %.2f mm)", wp.name, wp.duration_s,
                           needed, max_speed_mm_s, max_accel_mm_s2, distance)
        segments.append(Segment(wp.name, t, duration, current, tuple(wp.length_mm), wp.duration_s))
        t += duration
        current = tuple(wp.length_mm)
    return Trajectory(tuple(segments), profile, tuple(float(v) for v in start_mm))


def check_bounds(times: np.ndarray, lengths_mm: np.ndarray, max_speed_mm_s: float, max_accel_mm_s2: float,
                 check_accel: bool = True, rtol: float = 1e-6) -> tuple[float, float]:
    """Measure peak speed and acceleration of sampled frames and check them against the bounds.

    Finite differences over uniform samples; each is an average of the continuous quantity, so
    a trajectory within the bounds passes.

    Returns
    -------
    (float, float)
        Peak speed [mm/s] and peak acceleration [mm/s^2] over all strings.

    Raises
    ------
    ValueError
        If a bound is exceeded (acceleration only when ``check_accel``).
    """
    times = np.asarray(times, dtype=float)
    lengths = np.asarray(lengths_mm, dtype=float).reshape(len(times), -1)
    if len(times) < 2:
        return 0.0, 0.0
    dt = np.diff(times)  # (k-1,)
    vel = np.diff(lengths, axis=0) / dt[:, None]  # (k-1, n)
    peak_v = float(np.max(np.abs(vel)))
    peak_a = 0.0
    if len(times) >= 3:
        acc = np.diff(vel, axis=0) / (0.5 * (dt[1:] + dt[:-1]))[:, None]  # (k-2, n)
        peak_a = float(np.max(np.abs(acc)))
    if peak_v > max_speed_mm_s * (1 + rtol) + 1e-9:
        raise ValueError(f"string speed {peak_v:.3f} mm/s exceeds max_speed_mm_s = {max_speed_mm_s}")
    if check_accel and peak_a > max_accel_mm_s2 * (1 + rtol) + 1e-9:
        raise ValueError(f"string acceleration {peak_a:.3f} mm/s^2 exceeds max_accel_mm_s2 = {max_accel_mm_s2}")
    return peak_v, peak_a
