"""From string lengths to servo goals, and the limit check that runs before anything moves.

String length ``L`` [mm] -> winding ``w = L_rest - L`` [mm] -> spool angle ``w / r`` [rad] ->
goal position ``zero_offset + direction * angle * ticks_per_rev / (2 pi)`` [ticks].

Tension ``T`` [N] -> torque ``T r`` [N m] -> current ``T r / k_t`` [A], compared with the
string's ``max_tension_n`` and the rig's current limit.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from .design import StringDesign
from .errors import DesignRefused
from .rig import Rig

__all__ = ["check_design", "goal_ticks", "lengths_from_ticks", "validate_design"]

TENSION_TOLERANCE_N = 1e-6
"""Tensions down to minus this are treated as zero (solver round-off) [N]."""
TRAVEL_TOLERANCE_MM = 1e-9
# How far a design's rest length may be from the one the rig was calibrated for [mm]: the
# strings are tied for one design; another one's lengths would all be off by the difference.
CALIBRATION_TOLERANCE_MM = 0.1


def goal_ticks(rig: Rig, rest_length_mm: Sequence[float], length_mm: np.ndarray) -> np.ndarray:
    """Goal positions for string lengths.

    Parameters
    ----------
    rig : Rig
    rest_length_mm : sequence of float, (n,)
        Rest lengths [mm] (the calibrated zero).
    length_mm : array, (n,) or (k, n)
        String lengths [mm].

    Returns
    -------
    ndarray of int64, same shape as ``length_mm``
        Goal positions [ticks], rounded to the nearest tick.
    """
    length = np.asarray(length_mm, dtype=float)
    rest = np.asarray(rest_length_mm, dtype=float)
    n = len(rig.strings)
    if length.shape[-1] != n or rest.shape != (n,):
        raise ValueError(f"goal_ticks: expected {n} strings, got lengths {length.shape} and rest {rest.shape}")
    table = rig.servo.table
    zero = np.array([s.zero_offset for s in rig.strings], dtype=float)
    scale = np.array([s.direction * table.ticks_per_mm(s.spool_radius_mm) for s in rig.strings])
    return np.rint(zero + (rest - length) * scale).astype(np.int64)


def lengths_from_ticks(rig: Rig, rest_length_mm: Sequence[float], ticks: Sequence[float]) -> np.ndarray:
    """String lengths [mm] at servo positions [ticks] (inverse of :func:`goal_ticks`)."""
    rest = np.asarray(rest_length_mm, dtype=float)
    winding = np.array([rig.ticks_to_winding(k, t) for k, t in enumerate(ticks)])
    return rest - winding


def check_design(design: StringDesign, rig: Rig) -> list[str]:
    """Every way the design's poses break the rig's limits, one message each.

    Checks, per string, that the design's rest length is the one the rig was calibrated for
    (if ``calibrated_rest_length_mm`` records it), and per pose and string: the winding is
    inside ``travel_mm``, the goal is inside the
    tick limits, the tension is not negative, not above ``max_tension_n`` nor the Goal Current
    cap it is rounded to (the rig allows only operating mode 5, where Goal Current caps the
    tension), and the motor current it needs (``T r / k_t``) is below the servo current limit.
    Returns an empty list if the design can be played.
    """
    if design.count != len(rig.strings):
        return [f"the design has {design.count} strings, the rig {rig.source or rig.name!r} has "
                f"{len(rig.strings)} [[strings]] entries"]
    out: list[str] = []
    rest = design.rest_length_mm
    for k, s in enumerate(rig.strings):
        cal = s.calibrated_rest_length_mm
        if cal is not None and abs(rest[k] - cal) > CALIBRATION_TOLERANCE_MM:
            out.append(f"{rig.label(k)}: the rig was calibrated for rest length {cal:.3f} mm, "
                       f"this design's is {rest[k]:.3f} mm: the strings are tied for another "
                       "design; tie them for this one and run `servo calibrate` with it")
    for pose in design.poses:
        ticks = goal_ticks(rig, rest, np.asarray(pose.length_mm))
        for k, s in enumerate(rig.strings):
            where = f"pose {pose.name!r}, {rig.label(k)}"
            winding = rest[k] - pose.length_mm[k]
            lo_mm, hi_mm = s.travel_mm
            if winding < lo_mm - TRAVEL_TOLERANCE_MM or winding > hi_mm + TRAVEL_TOLERANCE_MM:
                verb = "shortens" if winding > 0 else "lengthens"
                out.append(f"{where}: length {pose.length_mm[k]:.3f} mm {verb} the string by "
                           f"{abs(winding):.3f} mm; travel_mm limit is [{lo_mm}, {hi_mm}] "
                           f"(winding {winding:+.3f} mm)")
            else:
                lo, hi = rig.tick_limits(k)
                if not lo <= ticks[k] <= hi:  # pragma: no cover - guaranteed by the rounding rule
                    out.append(f"{where}: goal {ticks[k]} ticks outside tick limits [{lo}, {hi}]")
            tension = pose.tension_n[k]
            if tension < -TENSION_TOLERANCE_N:
                out.append(f"{where}: tension {tension:.3g} N is negative; a string can only pull")
            elif tension > s.max_tension_n:
                out.append(f"{where}: tension {tension:.3f} N exceeds max_tension_n = {s.max_tension_n} N "
                           f"(needs {s.current_ma(tension):.0f} mA, goal current cap "
                           f"{s.current_ma(s.max_tension_n):.0f} mA)")
            elif tension > rig.tension_cap_n(k) * (1 + 1e-12):  # a tie is no excess
                units = rig.goal_current_units(k)
                unit_ma = rig.servo.table.current_unit_ma
                out.append(f"{where}: tension {tension:.3f} N exceeds the goal current cap "
                           f"{rig.tension_cap_n(k):.3f} N ({units} units of {unit_ma:g} mA = "
                           f"{units * unit_ma:.1f} mA: max_tension_n = {s.max_tension_n} N "
                           "rounded down to whole units); raise max_tension_n")
            current = s.current_ma(max(tension, 0.0))
            if current > rig.servo.current_limit_ma:
                out.append(f"{where}: tension {tension:.3f} N needs {current:.0f} mA, above "
                           f"servo.current_limit_ma = {rig.servo.current_limit_ma} mA")
    return out


def validate_design(design: StringDesign, rig: Rig) -> None:
    """Raise :class:`DesignRefused` if :func:`check_design` finds any violation."""
    violations = check_design(design, rig)
    if violations:
        raise DesignRefused(violations, source=design.source)
