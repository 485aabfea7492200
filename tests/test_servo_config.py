"""Offline parts of the servo controller: rig file, design file, mapping, trajectory, guard."""

from __future__ import annotations

import dataclasses
import math
import pathlib

import numpy as np
import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st

from characterdesign.hardware.bus import GoalGuard
from characterdesign.hardware.controller import PlaybackOptions, eeprom_settings, plan_playback
from characterdesign.hardware.design import load_string_design
from characterdesign.hardware.errors import DesignRefused
from characterdesign.hardware.mapping import check_design, goal_ticks, lengths_from_ticks
from characterdesign.hardware.rig import load_rig, rig_from_dict, rig_to_toml, with_zero_offsets
from characterdesign.hardware.trajectory import (PROFILE_PEAKS, Waypoint, check_bounds, plan_trajectory,
                                                  profile_shape)
from test_servo_support import expected_ticks, make_rig, write_design

ROOT = pathlib.Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "hardware" / "toureiffel_rig.toml"


# --- rig file ---------------------------------------------------------------------------------

def test_shipped_rig_loads_with_five_strings():
    rig = load_rig(SHIPPED)
    assert rig.servo_ids == (1, 2, 3, 4, 5)
    assert rig.servo.operating_mode == 5
    assert rig.servo.table.model_number == 1020
    assert rig.servo.table.addr_goal_position == 116 and rig.servo.table.addr_bus_watchdog == 98
    # 60 mm of winding on a 20 mm spool = 3 rad = 1956 ticks either side of the zero at 2048
    assert rig.tick_limits(0) == (2048 - round(60 / 20 * 4096 / (2 * math.pi)), 2048 + round(60 / 20 * 4096 / (2 * math.pi)))


def test_rig_roundtrips_through_toml(tmp_path):
    rig = load_rig(SHIPPED)
    out = tmp_path / "rig.toml"
    out.write_text(rig_to_toml(with_zero_offsets(rig, {3: 1500})))
    again = load_rig(out)
    assert dataclasses.replace(again, source="") == dataclasses.replace(with_zero_offsets(rig, {3: 1500}), source="")
    assert again.strings[2].zero_offset == 1500


def _rig_dict():
    import tomllib

    return tomllib.loads(SHIPPED.read_text())


@pytest.mark.parametrize("edit, words", [
    (lambda d: d["strings"][1].__setitem__("spool_radius_mm", -2.0), ["#2", "servo_id 2", "spool_radius_mm", "-2.0"]),
    (lambda d: d["strings"][0].__setitem__("direction", 2), ["direction", "2"]),
    (lambda d: d["strings"][0].__setitem__("spool_radius", 12.0), ["unknown key", "spool_radius"]),
    (lambda d: d["strings"][4].__setitem__("servo_id", 1), ["servo_id", "[1]", "more than once"]),
    (lambda d: d["strings"][2].__setitem__("travel_mm", [5.0, 50.0]), ["travel_mm", "rest pose"]),
    (lambda d: d["strings"][2].__setitem__("max_tension_n", 500.0), ["max_tension_n", "current_limit_ma"]),
    (lambda d: d["bus"].__setitem__("baud_rate", 12345), ["baud_rate", "12345"]),
    (lambda d: d["bus"].__setitem__("baud_rate", 19200), ["baud_rate", "19200", "X series"]),  # SDK yes, servo no
    (lambda d: d["bus"].__setitem__("baud_rate", 4500000), ["baud_rate", "4500000"]),  # servo yes, SDK no
    (lambda d: d["servo"].__setitem__("operating_mode", 1), ["operating_mode", "current-based position"]),
    (lambda d: d["servo"].__setitem__("operating_mode", 3), ["operating_mode = 3 (position)", "ignores Goal Current",
                                                             "stall torque"]),
    (lambda d: d["servo"].__setitem__("operating_mode", 4), ["operating_mode = 4 (extended position)",
                                                             "ignores Goal Current"]),
    (lambda d: d["motion"].__setitem__("max_tracking_error_mm", 0.0), ["max_tracking_error_mm", "> 0"]),
    (lambda d: d["motion"].__setitem__("max_approach_mm", -1.0), ["max_approach_mm", "> 0"]),
    (lambda d: d.__setitem__("calibrated", "yes"), ["calibrated", "true or false"]),
    (lambda d: d["servo"].__setitem__("table", "AX-12"), ["table", "AX-12"]),
    (lambda d: d["servo"].__setitem__("table_overrides", {"goal_position": 5000}), ["goal_position", "5000"]),
    (lambda d: d["strings"][0].__setitem__("travel_mm", [-5.0, 500.0]), ["travel_mm", "full turn"]),
    (lambda d: d["motion"].__setitem__("max_speed_mm_s", 500.0), ["max_speed_mm_s", "velocity_limit_rpm"]),
])
def test_rig_errors_name_the_field(edit, words):
    data = _rig_dict()
    edit(data)
    with pytest.raises(ValueError) as info:
        rig_from_dict(data, source="rig.toml")
    message = str(info.value)
    assert message.startswith("rig.toml: ")
    for w in words:
        assert w in message, message


def test_frame_time_check_applies_to_playback_only(tmp_path):
    """57600 baud is too slow for a 50 Hz frame of 5 servos, and so is the FTDI's default 16 ms
    latency timer at 1 Mbps: such a rig still loads (scan and calibrate work with it), and
    playback, dry run included, refuses it with the reason."""
    design = _design(tmp_path, [("p", (99.0,) * 5, (0.5,) * 5)])
    for key, value, words in (("baud_rate", 57600, ["57600", "on the wire", "more than 80% of the 20 ms period"]),
                              ("latency_timer_ms", 16.0, ["2.1 ms on the wire", "16 ms of USB latency",
                                                          "= 18.1 ms", "latency timer to 1 ms"])):
        data = _rig_dict()
        data["bus"][key] = value
        rig = rig_from_dict(data, source="rig.toml")
        with pytest.raises(ValueError) as info:
            plan_playback(design, rig, PlaybackOptions())
        assert str(info.value).startswith("bus.update_rate_hz = 50 does not fit the rig rig.toml")
        for w in words:
            assert w in str(info.value), str(info.value)
        if key == "latency_timer_ms":  # 18.1 ms of a 50 ms period
            assert plan_playback(design, rig, PlaybackOptions(rate_hz=20.0)).rate_hz == 20.0
    shipped = load_rig(SHIPPED)  # 1 Mbps and 4 ms: 6.1 ms of 20
    assert shipped.bus.frame_time_s(5) == pytest.approx(0.0021 + 0.004, abs=1e-4)
    shipped.check_update_rate(50.0)


def test_shutdown_without_overload_or_overheat_protection_warns(caplog):
    data = _rig_dict()
    rig_from_dict(data)
    assert "shutdown" not in caplog.text
    data["servo"]["shutdown"] = 0
    rig_from_dict(data)
    assert "shutdown = 0: torque stays on after overheating and overload errors" in caplog.text


def test_calibrated_flag_roundtrips_and_is_set_by_calibration(tmp_path):
    rig = load_rig(SHIPPED)
    assert not rig.calibrated and not rig.is_calibrated  # placeholder zero offsets
    cal = with_zero_offsets(rig, {1: 2000})
    assert cal.calibrated and cal.is_calibrated
    out = tmp_path / "rig.toml"
    out.write_text(rig_to_toml(cal))
    assert "calibrated = true" in out.read_text() and load_rig(out).calibrated
    # a rig calibrated with a design before the flag existed: its record counts
    old = dataclasses.replace(cal, calibrated=False, strings=tuple(
        dataclasses.replace(s, calibrated_rest_length_mm=100.0) for s in cal.strings))
    assert old.is_calibrated


def test_table_overrides_apply():
    data = _rig_dict()
    data["servo"]["table_overrides"] = {"goal_position": 120, "current_unit_ma": 1.34}
    rig = rig_from_dict(data)
    assert rig.servo.table.register("goal_position").address == 120
    assert rig.servo.table.current_unit_ma == 1.34
    assert rig.servo.table.register("present_position").address == 132


def test_missing_rig_file_is_a_value_error(tmp_path):
    with pytest.raises(ValueError, match="not found"):
        load_rig(tmp_path / "nope.toml")


# --- design file ------------------------------------------------------------------------------

@pytest.mark.parametrize("unit, scale", [("mm", 1.0), ("cm", 10.0), ("m", 1000.0)])
def test_design_units_are_converted_to_mm(tmp_path, unit, scale):
    write_design(tmp_path, [10.0, 20.0], [("p", [9.0, 19.5], [1.0, 2.0])], unit=unit)
    d = load_string_design(tmp_path)
    assert d.rest_length_mm == (10.0 * scale, 20.0 * scale)
    assert d.poses[0].length_mm == (9.0 * scale, 19.5 * scale)
    assert d.poses[0].tension_n == (1.0, 2.0)  # newtons are not scaled


def test_design_without_strings_is_refused_clearly(tmp_path):
    write_design(tmp_path, [1.0], [], with_strings=False)
    with pytest.raises(ValueError, match="this design has no string actuators"):
        load_string_design(tmp_path)


@pytest.mark.parametrize("mutate, words", [
    (lambda d: d.__setitem__("unit", "inch"), ["unit", "inch"]),
    (lambda d: d.__setitem__("schema", "other/2"), ["schema", "other/2"]),
    (lambda d: d["strings"]["poses"][0].__setitem__("length", [1.0]), ["poses[0]", "2 lengths"]),
    (lambda d: d["strings"].__setitem__("rest_length", [1.0, -1.0]), ["rest_length[1]", "-1.0"]),
    (lambda d: d["strings"]["poses"][0].pop("tension"), ["tension"]),
])
def test_design_errors_name_the_field(tmp_path, mutate, words):
    import json

    write_design(tmp_path, [10.0, 20.0], [("p", [9.0, 19.5], [1.0, 2.0])])
    data = json.loads((tmp_path / "design.json").read_text())
    mutate(data)
    (tmp_path / "design.json").write_text(json.dumps(data))
    with pytest.raises(ValueError) as info:
        load_string_design(tmp_path)
    for w in words + ["design.json"]:
        assert w in str(info.value), str(info.value)


# --- mapping and limits -----------------------------------------------------------------------

def test_goal_ticks_match_the_formula_and_rest_is_zero():
    rig = make_rig(zero=(100, 2000, 3000, 1500, 2500), directions=(1, -1, 1, -1, 1))
    rest = np.array([100.0, 120.0, 90.0, 110.0, 105.0])
    pose = rest - np.array([10.0, 5.0, -3.0, 0.0, 30.0])
    assert goal_ticks(rig, rest, rest).tolist() == [100, 2000, 3000, 1500, 2500]
    assert goal_ticks(rig, rest, pose).tolist() == expected_ticks(rig, rest, pose)
    # shortening winds the spool: +direction ticks
    assert goal_ticks(rig, rest, pose)[0] > 100 and goal_ticks(rig, rest, pose)[1] < 2000
    back = lengths_from_ticks(rig, rest, goal_ticks(rig, rest, pose))
    assert np.allclose(back, pose, atol=10 * 2 * math.pi / 4096)  # within half a tick of string


def _design(tmp_path, poses, rest=(100.0,) * 5):
    return load_string_design(write_design(tmp_path, list(rest), poses))


def test_check_design_names_string_pose_and_limit(tmp_path):
    rig = make_rig()  # travel (-10, 40) mm, max tension 20 N
    d = _design(tmp_path, [
        ("ok", [90, 95, 100, 70, 61], [1, 1, 1, 1, 1]),
        ("reach", [90, 95, 55, 100, 100], [1, 1, 1, 1, 1]),      # string 3 winds 45 mm > 40
        ("slack", [100, 100, 100, 100, 115], [1, 1, 1, 1, 1]),   # string 5 pays out 15 mm > 10
        ("pull", [100, 100, 100, 100, 100], [1, 25, 1, 1, 1]),   # string 2 tension 25 N > 20
        ("push", [100, 100, 100, 100, 100], [1, 1, 1, -2, 1]),   # string 4 negative tension
    ])
    v = check_design(d, rig)
    assert len(v) == 4, v
    assert "pose 'reach'" in v[0] and "string3 (servo 3)" in v[0] and "travel_mm" in v[0] and "45.000" in v[0]
    assert "pose 'slack'" in v[1] and "string5 (servo 5)" in v[1] and "lengthens" in v[1]
    assert "pose 'pull'" in v[2] and "string2 (servo 2)" in v[2] and "max_tension_n = 20" in v[2]
    assert "pose 'push'" in v[3] and "string4 (servo 4)" in v[3] and "negative" in v[3]
    with pytest.raises(DesignRefused) as info:
        plan_playback(d, rig, PlaybackOptions())
    assert info.value.violations == v and "nothing was moved" in str(info.value)


def test_tension_above_the_rounded_goal_current_is_refused(tmp_path):
    """The Goal Current register holds whole units (rounded down), so the servo cannot pull
    quite max_tension_n: a tension between that cap and max_tension_n is refused, naming
    both (a gravity design of the tower needed 1.955 N under a 2 N cap that wrote 1.915 N)."""
    rig = make_rig()
    s = rig.strings[1]
    cap = rig.goal_current_units(1) * rig.servo.table.current_unit_ma / s.current_ma(1.0)
    assert cap == pytest.approx(rig.tension_cap_n(1), rel=1e-15) and cap < s.max_tension_n
    between = 0.5 * (cap + s.max_tension_n)
    d = _design(tmp_path, [("ok", [100] * 5, [1, cap * 0.999, 1, 1, 1]),
                           ("near", [100] * 5, [1, between, 1, 1, 1])])
    v = check_design(d, rig)
    assert len(v) == 1 and "pose 'near'" in v[0] and "goal current cap" in v[0], v
    assert f"{cap:.3f} N" in v[0] and "rounded down" in v[0]


def test_a_cap_of_an_exact_number_of_current_units_keeps_them(tmp_path):
    """max_tension_n whose current is exactly 57 units at a 20 mm spool: 57 units are
    written (int() of the rounded quotient gave 56), and a tension at that cap passes."""
    rig = make_rig(radius=20.0, max_tension=13.64637)
    s = rig.strings[0]
    assert s.current_ma(s.max_tension_n) / rig.servo.table.current_unit_ma == pytest.approx(
        57.0, abs=1e-6)
    assert rig.goal_current_units(0) == 57
    d = _design(tmp_path, [("p", [100] * 5, [13.5, 1, 1, 1, 1])])
    assert check_design(d, rig) == []


def test_pose_exactly_at_the_travel_limit_is_accepted(tmp_path):
    rig = make_rig()
    # The tension at its cap: the Goal Current written, whole units.
    d = _design(tmp_path, [("edge", [60, 110, 60, 110, 100], [rig.tension_cap_n(0), 0, 0, 0, 0])])
    assert check_design(d, rig) == []
    plan = plan_playback(d, rig, PlaybackOptions(seconds_per_pose=0.5, hold_s=0.1))
    for k in range(5):
        lo, hi = rig.tick_limits(k)
        assert lo <= plan.ticks[:, k].min() and plan.ticks[:, k].max() <= hi


def test_string_count_mismatch_is_refused(tmp_path):
    d = load_string_design(write_design(tmp_path, [100.0] * 4, [("p", [99.0] * 4, [1.0] * 4)]))
    assert "4 strings" in check_design(d, make_rig())[0]


def test_eeprom_settings_follow_the_rig():
    rig = make_rig(zero=(1000, 3000, 2048, 2048, 2048))
    s0 = eeprom_settings(rig, 0)
    lo, hi = rig.tick_limits(0)
    assert s0 == {"operating_mode": 5, "current_limit": int(1000 / 2.69), "velocity_limit": int(220 / 0.229),
                  "max_position_limit": hi, "min_position_limit": lo, "shutdown": 52, "return_delay_time": 0}


# --- trajectory -------------------------------------------------------------------------------

@pytest.mark.parametrize("profile", ["linear", "trapezoid", "minjerk"])
def test_profiles_are_monotone_from_0_to_1(profile):
    tau = np.linspace(0, 1, 1001)
    s = profile_shape(profile, tau)
    assert s[0] == 0.0 and s[-1] == pytest.approx(1.0)
    assert np.all(np.diff(s) >= -1e-15)
    # the documented peak speed is the real one
    v = np.diff(s) / np.diff(tau)
    assert v.max() == pytest.approx(PROFILE_PEAKS[profile][0], rel=1e-2)


@pytest.mark.parametrize("profile", ["trapezoid", "minjerk"])
def test_segments_are_slowed_to_respect_speed_and_accel(profile):
    start = (100.0, 100.0)
    wps = [Waypoint("a", (60.0, 100.0), 0.1), Waypoint("b", (60.0, 100.0), 0.3), Waypoint("rest", start, 0.1)]
    traj = plan_trajectory(start, wps, profile, max_speed_mm_s=50.0, max_accel_mm_s2=300.0)
    assert traj.segments[0].duration > 0.1 and traj.segments[1].duration == pytest.approx(0.3)
    times, lengths = traj.sample(500.0)
    peak_v, peak_a = check_bounds(times, lengths, 50.0, 300.0)
    # tight: one of the bounds is active
    assert max(peak_v / 50.0, peak_a / 300.0) > 0.95
    # hold is held, end is rest
    assert np.allclose(traj.at(traj.segments[1].t0 + 0.15), (60.0, 100.0))
    assert np.allclose(lengths[-1], start)


def test_check_bounds_catches_a_jump():
    times = np.arange(5) / 50.0
    lengths = np.array([[0.0], [0.0], [10.0], [10.0], [10.0]])
    with pytest.raises(ValueError, match="speed"):
        check_bounds(times, lengths, max_speed_mm_s=100.0, max_accel_mm_s2=1e9)


def test_keyframes_start_and_end_at_rest_with_holds(tmp_path):
    rig = make_rig()
    d = _design(tmp_path, [("a", [90, 95, 100, 100, 100], [1] * 5), ("b", [95, 90, 100, 100, 100], [1] * 5)])
    plan = plan_playback(d, rig, PlaybackOptions(seconds_per_pose=0.4, hold_s=0.2, rate_hz=50))
    names = [s.name for s in plan.trajectory.segments]
    assert names == ["a", "a (hold)", "b", "b (hold)", "rest"]
    assert plan.trajectory.duration == pytest.approx(3 * 0.4 + 2 * 0.2)
    assert plan.ticks[0].tolist() == [2048] * 5 and plan.ticks[-1].tolist() == [2048] * 5
    assert np.all(np.diff(plan.times) == pytest.approx(0.02))


# --- the guard and the property over random rigs and designs -------------------------------------

def test_guard_clamps_and_rejects_nonsense():
    g = GoalGuard({1: (100, 200)}, {1: 50})
    assert g.position(1, 150.4) == 150 and g.clamped == 0
    assert g.position(1, 10_000) == 200 and g.position(1, -5) == 100 and g.clamped == 2
    assert g.current(1, 80) == 50 and g.current(1, -3) == 1
    with pytest.raises(ValueError, match="not finite"):
        g.position(1, float("nan"))
    with pytest.raises(ValueError, match="not part of the rig"):
        g.position(7, 150)


rigs = st.builds(
    lambda n, radius, zeros, dirs, lo, hi, tmax: make_rig(n=n, radius=radius, zero=tuple(zeros[:n]),
                                                          directions=tuple(dirs[:n]), travel=(-lo, hi),
                                                          max_tension=tmax),
    n=st.integers(1, 5), radius=st.floats(10.0, 30.0),
    zeros=st.lists(st.integers(1500, 2600), min_size=5, max_size=5),
    dirs=st.lists(st.sampled_from([1, -1]), min_size=5, max_size=5),
    lo=st.floats(0.5, 10.0), hi=st.floats(5.0, 40.0), tmax=st.floats(5.0, 30.0))


@settings(max_examples=60, deadline=None)
@given(rig=rigs, data=st.data())
def test_property_every_planned_goal_is_inside_the_limits(tmp_path_factory, rig, data):
    """Random rigs and designs: a design is refused iff a pose breaks a limit; if accepted, every
    frame's goal lies inside the tick limits, and the guard never has to clamp."""
    n = len(rig.strings)
    rest = data.draw(st.lists(st.floats(50.0, 200.0), min_size=n, max_size=n))
    n_poses = data.draw(st.integers(1, 3))
    inside = data.draw(st.booleans())  # half the designs are inside the limits by construction
    # The tension cap is the Goal Current actually written: whole register units, rounded down.
    caps = [min(s.max_tension_n, rig.tension_cap_n(k)) for k, s in enumerate(rig.strings)]
    poses = []
    for j in range(n_poses):
        if inside:
            winding = [data.draw(st.floats(*s.travel_mm)) for s in rig.strings]
            tension = [data.draw(st.floats(0.0, cap)) for cap in caps]
        else:
            winding = data.draw(st.lists(st.floats(-15.0, 45.0), min_size=n, max_size=n))
            tension = data.draw(st.lists(st.floats(0.0, 35.0), min_size=n, max_size=n))
        poses.append((f"p{j}", [r - w for r, w in zip(rest, winding)], tension))
    folder = tmp_path_factory.mktemp("design")
    design = load_string_design(write_design(folder, rest, poses))
    breaks = any(not (s.travel_mm[0] - 1e-9 <= r - L <= s.travel_mm[1] + 1e-9) or T > cap
                 for _, lengths, tensions in poses
                 for s, cap, r, L, T in zip(rig.strings, caps, rest, lengths, tensions))
    options = PlaybackOptions(seconds_per_pose=0.3, hold_s=0.1, rate_hz=50)
    assert not (inside and breaks)
    event("refused" if breaks else "accepted")
    if breaks:
        with pytest.raises(DesignRefused):
            plan_playback(design, rig, options)
        return
    plan = plan_playback(design, rig, options)
    assert len(plan.times) > 1
    guard = GoalGuard.from_rig(rig)
    for k, s in enumerate(rig.strings):
        lo, hi = rig.tick_limits(k)
        assert lo <= plan.ticks[:, k].min() and plan.ticks[:, k].max() <= hi
        for value in plan.ticks[:, k]:
            assert guard.position(s.servo_id, value) == value
    assert guard.clamped == 0


@settings(max_examples=200, deadline=None)
@given(rig=rigs, goals=st.lists(st.floats(-1e7, 1e7), min_size=5, max_size=5))
def test_property_guard_output_is_always_inside(rig, goals):
    guard = GoalGuard.from_rig(rig)
    for k, s in enumerate(rig.strings):
        lo, hi = rig.tick_limits(k)
        out = guard.position(s.servo_id, goals[k])
        assert lo <= out <= hi
        assert out == min(max(round(goals[k]), lo), hi)
