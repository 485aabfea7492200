"""Playback with the real dynamixel-sdk client against the emulator process over a pty."""

from __future__ import annotations

import csv
import io
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from characterdesign.hardware.bus import DryRunBus, DynamixelBus, GoalGuard, bus_for_rig
from characterdesign.hardware.cli import build_parser, run
from characterdesign.hardware.controller import (PlaybackOptions, ServoSession, calibrate, eeprom_settings, play,
                                                 plan_playback, run_playback)
from characterdesign.hardware.design import load_string_design
from characterdesign.hardware.errors import DesignRefused, ServoAlarm, ServoCommError, ServoStateError
from characterdesign.hardware.rig import load_rig, rig_to_toml
from test_servo_support import (WATCHDOG_MS, emulator, expected_ticks, make_rig, rig, start_emulator,  # noqa: F401
                                write_design)

REST = [100.0, 110.0, 120.0, 105.0, 95.0]
POSES = [
    ("lean", [90.0, 112.0, 100.0, 105.0, 80.0], [3.0, 1.0, 6.0, 0.5, 9.0]),
    ("bow", [80.0, 104.0, 118.0, 96.0, 95.0], [7.0, 4.0, 1.0, 5.0, 0.0]),
]
FAST = PlaybackOptions(seconds_per_pose=0.3, hold_s=0.2, rate_hz=50)


def _bus(rig, emu) -> DynamixelBus:
    return bus_for_rig(rig, port=emu.port)


def _design(tmp_path, poses=POSES, rest=REST):
    return load_string_design(write_design(tmp_path / "result", rest, poses))


def _read_csv(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_keyframes_play_and_goals_match_expected_ticks(tmp_path, rig, emulator):
    design = _design(tmp_path)
    log = tmp_path / "log.csv"
    report = run_playback(design, rig, _bus(rig, emulator), FAST, log_path=log)
    assert report.frames_sent == report.frames_planned > 50
    assert report.clamped_goals == 0 and report.retries == 0

    goals = emulator.goal_log()
    per_servo = {sid: [e["value"] for e in goals if e["id"] == sid and e["instruction"] == "sync write"]
                 for sid in rig.servo_ids}
    assert all(e["accepted"] for e in goals)
    for k, sid in enumerate(rig.servo_ids):
        seq = per_servo[sid]
        assert len(seq) == report.frames_sent
        assert seq[0] == seq[-1] == rig.strings[k].zero_offset  # starts and ends at rest = calibrated zero
    # each pose is held: hold frames equal the formula's ticks exactly
    for name, lengths, _ in POSES:
        want = expected_ticks(rig, REST, lengths)
        frames = [tuple(per_servo[sid][j] for sid in rig.servo_ids) for j in range(report.frames_sent)]
        assert frames.count(tuple(want)) >= int(FAST.hold_s * FAST.rate_hz), (name, want)

    # the servos followed (simulated motion) and everything was logged
    rows = _read_csv(log)
    assert len(rows) == report.frames_sent
    held = [r for r in rows if r["segment"] == "lean (hold)"]
    want = expected_ticks(rig, REST, POSES[0][1])
    last = held[-1]
    for k, sid in enumerate(rig.servo_ids):
        assert int(last[f"goal_{sid}"]) == want[k]
        assert abs(int(last[f"position_{sid}"]) - want[k]) <= 3
    assert float(rows[-1]["wall_s"]) == pytest.approx(float(rows[-1]["t_s"]), abs=0.1)  # real time

    # the EEPROM holds the rig's limits, torque is off, watchdog disarmed
    state = emulator.state()
    for k, sid in enumerate(rig.servo_ids):
        settings_ = eeprom_settings(rig, k)
        s = state[sid]
        assert s["torque_enable"] == 0 and s["bus_watchdog"] == 0
        assert s["operating_mode"] == 5
        assert (s["min_position_limit"], s["max_position_limit"]) == (settings_["min_position_limit"],
                                                                      settings_["max_position_limit"])
        assert s["current_limit"] == settings_["current_limit"]
        assert s["goal_current"] == rig.goal_current_units(k)
    assert emulator.torque_log()[-1]["value"] == 0


def test_watchdog_is_armed_during_playback_and_stops_a_silent_controller(tmp_path, rig, emulator):
    """The controller stalls longer than the watchdog: the servos stop and refuse goals, and the
    controller notices (the goal it sends is not taken), stops and switches torque off."""
    design = _design(tmp_path)
    bus = _bus(rig, emulator)
    seen = {}

    def sleep(dt):
        frame = len(emulator.goal_log()) // 5
        if frame == 10 and "state" not in seen:
            seen["state"] = emulator.state()
            time.sleep(2 * WATCHDOG_MS / 1e3)  # the controller "hangs"
            seen["after"] = emulator.state()
        time.sleep(dt)

    with pytest.raises(ServoStateError) as info:
        with ServoSession(bus, rig) as session:
            positions = session.present_positions()
            plan = plan_playback(design, rig, FAST)
            session.arm(positions)
            play(bus, rig, plan, sleep=sleep)
    assert "bus watchdog expired" in str(info.value) and "string1 (servo 1)" in str(info.value)
    during = seen["state"]
    units = round(WATCHDOG_MS / 20)
    assert all(during[sid]["torque_enable"] == 1 and during[sid]["bus_watchdog"] == units for sid in rig.servo_ids)
    assert all(seen["after"][sid]["watchdog_error"] for sid in rig.servo_ids)
    refused = [e for e in emulator.goal_log() if not e["accepted"]]
    assert len(refused) == 2 * len(rig.servo_ids)  # the frame and its one resend
    assert all(emulator.state()[sid]["torque_enable"] == 0 for sid in rig.servo_ids)


def test_a_lost_goal_packet_is_sent_again(tmp_path, rig, emulator):
    emulator.inject(kind="lose", servo_id=2, instruction="sync write", skip=10, count=1)
    report = run_playback(_design(tmp_path), rig, _bus(rig, emulator), FAST)
    assert report.frames_sent == report.frames_planned and report.retries == 1
    assert emulator.stats()["lost"] == 1
    goals2 = [e["value"] for e in emulator.goal_log() if e["id"] == 2 and e["instruction"] == "sync write"]
    assert len(goals2) == report.frames_sent  # one lost, one resent


def test_goals_that_never_arrive_stop_playback(tmp_path, rig, emulator):
    emulator.inject(kind="lose", servo_id=2, instruction="sync write", skip=10)
    with pytest.raises(ServoStateError, match=r"string2 \(servo 2\) holds goal .* refused or lost"):
        run_playback(_design(tmp_path), rig, _bus(rig, emulator), FAST)
    assert all(s["torque_enable"] == 0 for s in emulator.state().values())


def test_design_beyond_limits_is_refused_before_any_motion(tmp_path, rig, emulator):
    design = _design(tmp_path, poses=POSES + [("reach", [100.0, 110.0, 70.0, 105.0, 95.0], [1.0] * 5)])
    with pytest.raises(DesignRefused) as info:
        run_playback(design, rig, _bus(rig, emulator), FAST)
    msg = str(info.value)
    assert "pose 'reach'" in msg and "string3 (servo 3)" in msg and "travel_mm limit is [-10.0, 40.0]" in msg
    stats = emulator.stats()
    assert stats["goal_writes"] == 0 and stats["counts"] == {}  # not a single packet
    assert emulator.goal_log() == [] and emulator.torque_log() == []


def test_cli_refuses_an_over_tension_design(tmp_path, rig, emulator):
    folder = write_design(tmp_path / "result", REST, [("pull", REST, [1.0, 1.0, 1.0, 1.0, 25.0])])
    rig_file = tmp_path / "rig.toml"
    rig_file.write_text(rig_to_toml(rig))
    args = build_parser().parse_args(["servo", "play", str(folder), "--rig", str(rig_file), "--port", emulator.port])
    out, err = io.StringIO(), io.StringIO()
    assert run(args, stdout=out, stderr=err) == 1
    assert "pose 'pull'" in err.getvalue() and "string5 (servo 5)" in err.getvalue()
    assert "max_tension_n = 20" in err.getvalue()
    assert emulator.stats()["counts"] == {}


def test_start_outside_travel_is_refused_with_torque_off(tmp_path, rig):
    positions = tuple(s.zero_offset for s in rig.strings)
    emu = start_emulator(rig, positions=(positions[0], positions[1] + 2000) + positions[2:])
    try:
        with pytest.raises(ServoStateError, match=r"string2 \(servo 2\) is at 4048 ticks, outside its travel"):
            run_playback(_design(tmp_path), rig, _bus(rig, emu), FAST)
        assert emu.goal_log() == [] and not any(e["value"] for e in emu.torque_log())
    finally:
        emu.stop()


def test_configures_a_servo_left_with_torque_on(tmp_path, rig, emulator):
    emulator.poke(1, "torque_enable", 1)  # EEPROM writes would be refused: the controller must switch off first
    report = run_playback(_design(tmp_path), rig, _bus(rig, emulator), FAST)
    assert report.frames_sent == report.frames_planned
    assert emulator.state()[1]["operating_mode"] == 5


# --- communication faults -----------------------------------------------------------------------

@pytest.mark.parametrize("kind, text", [("drop", "no status packet"), ("corrupt", "corrupt status packet")])
def test_transient_bad_reply_is_retried(rig, emulator, kind, text, caplog):
    bus = _bus(rig, emulator)
    bus.open()
    try:
        emulator.clear_logs()
        emulator.inject(kind=kind, servo_id=2, count=1, instruction="read")
        assert bus.read(2, "present_position") == rig.strings[1].zero_offset
        assert bus.retry_count == 1
        assert emulator.stats()["counts"]["read"] == 2
        assert text in caplog.text and "retrying" in caplog.text
    finally:
        bus.close()


@pytest.mark.parametrize("kind, result, text", [("drop", -3001, "no status packet (timeout)"),
                                                ("corrupt", -3002, "corrupt status packet")])
def test_persistent_bad_reply_is_reported_after_retries(rig, emulator, kind, result, text):
    bus = _bus(rig, emulator)
    bus.open()
    try:
        emulator.clear_logs()
        emulator.inject(kind=kind, servo_id=4, instruction="read")
        with pytest.raises(ServoCommError) as info:
            bus.read(4, "present_position")
        e = info.value
        assert e.servo_id == 4 and e.result == result and e.attempts == rig.bus.retries + 1
        assert "string4 (servo 4)" in str(e) and text in str(e) and "3 attempts" in str(e)
        assert emulator.stats()["counts"]["read"] == rig.bus.retries + 1
    finally:
        bus.close()


def test_lost_servo_during_playback_stops_and_turns_torque_off(tmp_path, rig, emulator):
    log = tmp_path / "log.csv"
    emulator.inject(kind="drop", servo_id=4, instruction="sync read", skip=20)
    with pytest.raises(ServoCommError) as info:
        run_playback(_design(tmp_path), rig, _bus(rig, emulator), FAST, log_path=log)
    assert info.value.servo_id == 4 and "sync read" in str(info.value)
    assert len(_read_csv(log)) == 20 - 1  # the first 20 sync reads went through (one was at start-up)
    assert all(s["torque_enable"] == 0 for s in emulator.state().values())


# --- hardware error -------------------------------------------------------------------------------

def test_hardware_alert_stops_playback_and_turns_torque_off(tmp_path, rig):
    emu = start_emulator(rig, faults=({"kind": "hardware_error", "servo_id": 3, "bits": 0x20,
                                       "after_goal_writes": 30},))
    log = tmp_path / "log.csv"
    try:
        plan = plan_playback(_design(tmp_path), rig, FAST)
        with pytest.raises(ServoAlarm) as info:
            run_playback(_design(tmp_path), rig, _bus(rig, emu), FAST, log_path=log)
        e = info.value
        assert e.servo_id == 3 and e.status == 0x20
        assert "string3 (servo 3)" in str(e) and "overload" in str(e)
        goals3 = [g for g in emu.goal_log() if g["id"] == 3]
        # servo 3 got its 30th goal (the set-up write counts as one), then at most one more frame went out
        assert 30 <= len(goals3) <= 31 and len(goals3) < len(plan.times)
        assert len(_read_csv(log)) <= 30
        state = emu.state()
        assert all(s["torque_enable"] == 0 for s in state.values())
        assert state[3]["hardware_error_status"] == 0x20
        last_torque = {}
        for t in emu.torque_log():
            last_torque[t["id"]] = t["value"]
        assert last_torque == {sid: 0 for sid in rig.servo_ids}
    finally:
        emu.stop()


def test_latched_hardware_error_refuses_to_start(tmp_path, rig, emulator):
    emulator.inject(kind="hardware_error", servo_id=5, bits=0x04)
    with pytest.raises(ServoStateError, match=r"string5 \(servo 5\): hardware error 0x04 \(overheating error\)"):
        run_playback(_design(tmp_path), rig, _bus(rig, emulator), FAST)
    assert emulator.goal_log() == []


# --- the choke point, property-tested on the wire ---------------------------------------------------

@pytest.fixture(scope="module")
def wire():
    base = make_rig()
    emu = start_emulator(base)
    yield emu
    emu.stop()


rigs = st.builds(
    lambda zeros, dirs, lo, hi, radius: make_rig(zero=tuple(zeros), directions=tuple(dirs), travel=(-lo, hi),
                                                 radius=radius),
    zeros=st.lists(st.integers(1000, 3000), min_size=5, max_size=5),
    dirs=st.lists(st.sampled_from([1, -1]), min_size=5, max_size=5),
    lo=st.floats(0.5, 10.0), hi=st.floats(1.0, 40.0), radius=st.floats(10.0, 25.0))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(rig=rigs, goals=st.lists(st.lists(st.floats(-5e6, 5e6) | st.integers(-10_000, 10_000), min_size=5, max_size=5),
                                min_size=1, max_size=4), single=st.integers(-10_000, 10_000))
def test_property_no_goal_outside_the_limits_reaches_the_wire(wire, rig, goals, single):
    """Any goal a caller hands the bus (sync or single write) arrives clamped inside the limits."""
    wire.clear_logs()
    bus = DynamixelBus(wire.port, 1000000, rig.servo.table, GoalGuard.from_rig(rig), labels=None)
    bus.open()
    try:
        for frame in goals:
            sent = bus.send_goal_positions(dict(zip(rig.servo_ids, frame)))
            for k, sid in enumerate(rig.servo_ids):
                lo, hi = rig.tick_limits(k)
                assert sent[sid] == min(max(round(frame[k]), lo), hi)
        try:
            bus.set_goal_position(3, single)
        except Exception:  # noqa: BLE001 - the emulator may refuse it; what matters is what arrived
            pass
    finally:
        bus.close()
    received = wire.goal_log()
    assert len(received) == 5 * len(goals) + 1
    for e in received:
        lo, hi = rig.tick_limits(e["id"] - 1)
        assert lo <= e["value"] <= hi, e


def test_guarded_bus_refuses_raw_goal_writes(rig):
    bus = bus_for_rig(rig, dry_run=True)
    with pytest.raises(ValueError, match="goal guard"):
        bus.write(1, "goal_position", 10_000)
    with pytest.raises(ValueError, match="goal guard"):
        bus.write(1, "goal_current", 10_000)


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(rig=rigs, data=st.data())
def test_property_played_designs_never_put_an_out_of_range_goal_on_the_wire(wire, tmp_path_factory, rig, data):
    """Random rigs and designs, played for real against the emulator."""
    rest = data.draw(st.lists(st.floats(60.0, 150.0), min_size=5, max_size=5))
    inside = data.draw(st.booleans())
    poses = []
    for j in range(data.draw(st.integers(1, 2))):
        if inside:
            winding = [data.draw(st.floats(*s.travel_mm)) for s in rig.strings]
        else:
            winding = [data.draw(st.floats(-12.0, 45.0)) for _ in range(5)]
        poses.append((f"p{j}", [r - w for r, w in zip(rest, winding)], [1.0] * 5))
    design = load_string_design(write_design(tmp_path_factory.mktemp("d"), rest, poses))
    for k, s in enumerate(rig.strings):  # servos start at their zero
        wire.poke(s.servo_id, "torque_enable", 0)
        wire.poke(s.servo_id, "present_position", s.zero_offset)
    wire.clear_logs()
    options = PlaybackOptions(seconds_per_pose=0.1, hold_s=0.0, rate_hz=50, realtime=False)
    try:
        run_playback(design, rig, bus_for_rig(rig, port=wire.port), options)
        played = True
    except DesignRefused:
        played = False
    received = wire.goal_log()
    event("played" if played else "refused")
    assert played or not inside
    if not played:
        assert received == []
        return
    assert len(received) > 5
    for e in received:
        lo, hi = rig.tick_limits(e["id"] - 1)
        assert lo <= e["value"] <= hi, e


# --- calibrate, scan, dry run -------------------------------------------------------------------------

def test_calibrate_takes_present_positions_as_zero(tmp_path, rig):
    positions = (1500, 2200, 1900, 2600, 2048)
    emu = start_emulator(rig, positions=positions)
    try:
        new_rig, notes = calibrate(_bus(rig, emu), rig)
        assert [s.zero_offset for s in new_rig.strings] == list(positions)
        state = emu.state()
        for k, sid in enumerate(rig.servo_ids):
            want = eeprom_settings(new_rig, k)
            assert (state[sid]["min_position_limit"], state[sid]["max_position_limit"]) == (
                want["min_position_limit"], want["max_position_limit"])
            assert state[sid]["torque_enable"] == 0
        assert emu.goal_log() == []  # nothing moved
        # the CLI writes a rig file that loads and plays from the new zero
        rig_file = tmp_path / "rig.toml"
        rig_file.write_text(rig_to_toml(rig))
        out_file = tmp_path / "calibrated.toml"
        args = build_parser().parse_args(["servo", "calibrate", "--rig", str(rig_file), "--port", emu.port, "--yes",
                                          "--output", str(out_file)])
        assert run(args, stdout=io.StringIO(), stderr=io.StringIO()) == 0
        assert [s.zero_offset for s in load_rig(out_file).strings] == list(positions)
    finally:
        emu.stop()


def test_calibration_records_the_design_and_play_refuses_another(tmp_path, rig):
    """`servo calibrate RESULT_DIR` records the design's rest lengths in the calibrated rig;
    a design whose rest lengths differ (strings tied for another design: every length would be
    off by the difference) is then refused before anything moves, the recorded one plays."""
    emu = start_emulator(rig, positions=(1500, 2200, 1900, 2600, 2048))
    try:
        folder = write_design(tmp_path / "result", REST, POSES)
        rig_file = tmp_path / "rig.toml"
        rig_file.write_text(rig_to_toml(rig))
        cal = tmp_path / "calibrated.toml"
        args = build_parser().parse_args(["servo", "calibrate", str(folder), "--rig", str(rig_file), "--port",
                                          emu.port, "--yes", "--output", str(cal)])
        assert run(args, stdout=io.StringIO(), stderr=io.StringIO()) == 0
        assert [s.calibrated_rest_length_mm for s in load_rig(cal).strings] == REST
    finally:
        emu.stop()
    other = write_design(tmp_path / "other", [r + 0.5 for r in REST], POSES)
    for design, code in ((folder, 0), (other, 1)):
        out, err = io.StringIO(), io.StringIO()
        args = build_parser().parse_args(["servo", "play", str(design), "--rig", str(cal), "--port",
                                          str(tmp_path / "no-such-device"), "--dry-run", "--seconds-per-pose", "0.3"])
        assert run(args, stdout=out, stderr=err) == code, err.getvalue()
    assert "calibrated for rest length 100.000 mm, this design's is 100.500 mm" in err.getvalue()
    # Calibrating without a design records nothing (and says so): nothing is checked.
    emu = start_emulator(rig)
    try:
        out = io.StringIO()
        args = build_parser().parse_args(["servo", "calibrate", "--rig", str(cal), "--port", emu.port, "--yes",
                                          "--output", str(tmp_path / "plain.toml")])
        assert run(args, stdout=out, stderr=io.StringIO()) == 0
        assert "records no design" in out.getvalue()
        assert all(s.calibrated_rest_length_mm is None for s in load_rig(tmp_path / "plain.toml").strings)
    finally:
        emu.stop()


def test_cli_scan_reports_missing_servo(tmp_path, rig):
    emu = start_emulator(make_rig(n=4))  # servo 5 is not on the bus
    try:
        rig_file = tmp_path / "rig.toml"
        rig_file.write_text(rig_to_toml(rig))
        out = io.StringIO()
        args = build_parser().parse_args(["servo", "scan", "--rig", str(rig_file), "--port", emu.port,
                                          "--no-broadcast"])
        assert run(args, stdout=out, stderr=io.StringIO()) == 1
        lines = out.getvalue().splitlines()
        assert any(line.strip().startswith("1 ") and "1020" in line for line in lines)
        assert any(line.strip().startswith("5 ") and "NOT FOUND" in line for line in lines)
        assert emu.goal_log() == []
    finally:
        emu.stop()


def test_cli_dry_run_opens_no_port(tmp_path, rig):
    folder = write_design(tmp_path / "result", REST, POSES)
    rig_file = tmp_path / "rig.toml"
    rig_file.write_text(rig_to_toml(rig))
    out = io.StringIO()
    args = build_parser().parse_args(["servo", "play", str(folder), "--rig", str(rig_file), "--port",
                                      str(tmp_path / "no-such-device"), "--dry-run", "--seconds-per-pose", "0.3"])
    t0 = time.perf_counter()
    assert run(args, stdout=out, stderr=io.StringIO()) == 0
    assert time.perf_counter() - t0 < 1.0  # not paced in real time
    text = out.getvalue()
    assert "dry run" in text and "ff ff fd 00" in text and "sync write goal_position" in text
    rows = _read_csv(folder / "servo_dryrun.csv")
    want = expected_ticks(rig, REST, POSES[1][1])
    assert any([int(r[f"goal_{sid}"]) for sid in rig.servo_ids] == want for r in rows)


# --- signals: playback in a subprocess ------------------------------------------------------------------

@pytest.mark.parametrize("signum, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signal_during_playback_leaves_every_servo_torque_off(tmp_path, rig, emulator, signum, code):
    folder = write_design(tmp_path / "result", REST, POSES)
    rig_file = tmp_path / "rig.toml"
    rig_file.write_text(rig_to_toml(rig))
    proc = subprocess.Popen(
        [sys.executable, "-m", "characterdesign.hardware", "servo", "play", str(folder), "--rig", str(rig_file),
         "--port", emulator.port, "--seconds-per-pose", "2", "--hold", "1"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            if len(emulator.goal_log()) >= 5 * 15 and all(s["torque_enable"] for s in emulator.state().values()):
                break
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.05)
        else:
            pytest.fail("playback did not start")
        os.kill(proc.pid, signum)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == code, err
    assert f"interrupted by {signal.Signals(signum).name}" in err
    state = emulator.state()
    assert all(s["torque_enable"] == 0 for s in state.values()), state
    last = emulator.torque_log()[-len(rig.servo_ids):]
    assert {t["id"] for t in last} == set(rig.servo_ids) and all(t["value"] == 0 for t in last)
    n_goals = len(emulator.goal_log())
    assert n_goals < 5 * len(plan_playback(load_string_design(folder), rig, PlaybackOptions(2.0, 1.0)).times)
    time.sleep(0.1)
    assert len(emulator.goal_log()) == n_goals  # nothing after the stop


def test_eeprom_value_that_does_not_read_back_is_caught(rig):
    from characterdesign.hardware.bus import DryRunBus
    from characterdesign.hardware.controller import configure_eeprom
    from characterdesign.hardware.errors import ConfigMismatch

    class StubbornBus(DryRunBus):
        """Acknowledges every write, but servo 4 keeps its old current limit."""

        def _write_raw(self, servo_id, reg, value):
            if servo_id == 4 and reg.name == "current_limit":
                return 0, 0
            return super()._write_raw(servo_id, reg, value)

    bus = StubbornBus(rig.servo.table, GoalGuard.from_rig(rig), {s.servo_id: s.zero_offset for s in rig.strings})
    with pytest.raises(ConfigMismatch, match=r"servo 4: current_limit reads back 0, expected 371"):
        configure_eeprom(bus, rig)


def test_emulator_launcher_script(rig):
    import json
    import pathlib

    script = pathlib.Path(__file__).resolve().parents[1] / "hardware" / "emulator.py"
    proc = subprocess.Popen([sys.executable, str(script), "--ids", "3,4", "--positions", "100,200"],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        port = proc.stdout.readline().strip()
        assert port.startswith("/dev/")
        bus = DynamixelBus(port, 1000000, rig.servo.table, GoalGuard({3: (0, 4095)}, {3: 10}))
        bus.open()
        try:
            assert bus.ping(3) == 1020 and bus.read(4, "present_position") == 200
        finally:
            bus.close()
        proc.stdin.write(json.dumps({"cmd": "stats"}) + "\n")
        proc.stdin.flush()
        reply = json.loads(proc.stdout.readline())
        assert reply["ok"] and reply["result"]["counts"] == {"ping": 1, "read": 1}
        proc.stdin.write('{"cmd": "stop"}\n')
        proc.stdin.flush()
        assert proc.wait(5) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


# --- torque off that is not confirmed ---------------------------------------------------------------

def _cli_play(tmp_path, rig, emu, *extra):
    folder = write_design(tmp_path / "result", REST, POSES)
    rig_file = tmp_path / "rig.toml"
    rig_file.write_text(rig_to_toml(rig))
    args = build_parser().parse_args(["servo", "play", str(folder), "--rig", str(rig_file), "--port", emu.port,
                                      "--seconds-per-pose", "0.3", "--hold", "0.2", *extra])
    out, err = io.StringIO(), io.StringIO()
    return run(args, stdout=out, stderr=err), out.getvalue(), err.getvalue()


def test_torque_off_not_confirmed_after_playback_is_reported(tmp_path, rig, emulator, monkeypatch):
    """Servo 3 stops hearing the bus at the end (cable fault): it keeps its torque, and the CLI
    must say so and exit 1 instead of reporting success."""
    from characterdesign.hardware import controller

    real_play = controller.play

    def play_then_cable_fault(*args, **kwargs):
        report = real_play(*args, **kwargs)
        emulator.inject(kind="lose", servo_id=3)
        return report

    monkeypatch.setattr(controller, "play", play_then_cable_fault)
    code, out, err = _cli_play(tmp_path, rig, emulator)
    assert emulator.state()[3]["torque_enable"] == 1  # really still on
    assert code == 1
    assert "torque off NOT confirmed" in out.splitlines()[-1]
    assert "servo(s) 3" in err and "Switch the servo power off" in err

    emulator.clear_faults()
    emulator.poke(3, "torque_enable", 0)
    monkeypatch.setattr(controller, "play", play_then_cable_fault)
    report = run_playback(_design(tmp_path), rig, _bus(rig, emulator), FAST)
    assert report.frames_sent == report.frames_planned and report.torque_unconfirmed == (3,)


def test_torque_off_not_confirmed_after_an_error_is_reported(tmp_path, rig, emulator, monkeypatch):
    from characterdesign.hardware import controller

    real_play = controller.play

    def cable_fault_then_play(*args, **kwargs):
        emulator.inject(kind="lose", servo_id=3)  # servo 3 hears nothing: playback stops
        return real_play(*args, **kwargs)

    monkeypatch.setattr(controller, "play", cable_fault_then_play)
    code, out, err = _cli_play(tmp_path, rig, emulator)
    assert code == 1
    assert "error: string3 (servo 3): sync read of present state: no status packet" in err
    assert "torque was switched off on every servo" not in err
    assert "servo(s) 3" in err and "Switch the servo power off" in err
    assert emulator.state()[3]["torque_enable"] == 1
    assert all(emulator.state()[sid]["torque_enable"] == 0 for sid in (1, 2, 4, 5))


# --- a second signal during the cleanup ---------------------------------------------------------------

def test_signal_guard_raises_only_for_the_first_signal():
    from characterdesign.hardware.controller import signal_guard
    from characterdesign.hardware.errors import PlaybackInterrupted

    with signal_guard():
        with pytest.raises(PlaybackInterrupted) as info:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(1.0)  # the handler runs here
        assert info.value.signum == signal.SIGINT
        os.kill(os.getpid(), signal.SIGTERM)  # recorded, not raised
        time.sleep(0.05)


def test_second_ctrl_c_while_stopping_still_switches_torque_off(tmp_path, rig, emulator, monkeypatch):
    """The second Ctrl-C arrives while ServoSession.__exit__ logs why it stops, before it starts
    switching off: torque must still be switched off on every servo."""
    import logging

    from characterdesign.hardware import controller
    from characterdesign.hardware.errors import PlaybackInterrupted

    fired = []

    class SecondCtrlC(logging.Handler):
        def emit(self, record):
            if record.getMessage().startswith("stopping") and not fired:
                fired.append(record.getMessage())
                os.kill(os.getpid(), signal.SIGINT)

    def ctrl_c_during_play(*args, **kwargs):
        assert all(s["torque_enable"] == 1 for s in emulator.state().values())
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(1.0)
        pytest.fail("SIGINT did not interrupt playback")

    monkeypatch.setattr(controller, "play", ctrl_c_during_play)
    handler = SecondCtrlC()
    log = logging.getLogger("characterdesign.hardware.controller")
    log.addHandler(handler)
    try:
        with pytest.raises(PlaybackInterrupted):
            run_playback(_design(tmp_path), rig, _bus(rig, emulator), FAST)
    finally:
        log.removeHandler(handler)
    assert fired
    state = emulator.state()
    assert all(s["torque_enable"] == 0 and s["bus_watchdog"] == 0 for s in state.values()), state


# --- checked before the servos move ------------------------------------------------------------------

@pytest.mark.parametrize("rate, text", [(5.0, "watchdog_ms = 300.0: shorter than two update periods"),
                                        (500.0, "12 ms of USB latency (bus.latency_timer_ms) = 14.1 ms, "
                                                 "more than 80% of the 2 ms period")])
def test_rate_option_gets_the_rigs_watchdog_and_wire_time_checks(tmp_path, rig, emulator, rate, text):
    options = PlaybackOptions(seconds_per_pose=0.3, hold_s=0.2, rate_hz=rate)
    with pytest.raises(ValueError, match="rate_hz = ") as info:
        run_playback(_design(tmp_path), rig, _bus(rig, emulator), options)
    assert text in str(info.value)
    assert emulator.stats()["counts"] == {}  # no port traffic at all
    code, _, err = _cli_play(tmp_path, rig, emulator, "--rate", f"{rate:g}")
    assert code == 2 and text in err
    assert emulator.stats()["counts"] == {}


def test_watchdog_error_latched_by_a_crashed_run_does_not_block_the_next(tmp_path, rig, emulator):
    """A controller armed the servos and died without its cleanup (SIGKILL, USB unplugged): the
    watchdog trips and latches. The next playback clears it before writing any goal."""
    bus = _bus(rig, emulator)
    crashed = ServoSession(bus, rig)
    crashed.__enter__()
    crashed.arm(crashed.present_positions())
    bus.close()  # no __exit__
    time.sleep(3 * WATCHDOG_MS / 1e3)
    assert all(s["watchdog_error"] and s["torque_enable"] == 1 for s in emulator.state().values())
    report = run_playback(_design(tmp_path), rig, _bus(rig, emulator), FAST)
    assert report.frames_sent == report.frames_planned
    state = emulator.state()
    assert all(not s["watchdog_error"] and s["torque_enable"] == 0 for s in state.values())
    assert emulator.rejected() == []


def test_unwritable_log_is_refused_before_the_port_is_opened(tmp_path, rig, emulator):
    in_the_way = tmp_path / "a_file"
    in_the_way.write_text("not a folder")
    for log in (in_the_way / "log.csv", tmp_path):  # a file where a folder should be; a folder
        with pytest.raises(ValueError, match="cannot write"):
            run_playback(_design(tmp_path), rig, _bus(rig, emulator), FAST, log_path=log)
        assert emulator.stats()["counts"] == {} and emulator.torque_log() == []
    code, _, err = _cli_play(tmp_path, rig, emulator, "--log", str(in_the_way / "log.csv"))
    assert code == 2 and "cannot write" in err and "Traceback" not in err
    assert emulator.stats()["counts"] == {}


def test_cli_messages_for_a_port_that_does_not_open_and_a_design_of_other_size(tmp_path, rig):
    """A port that never opens: no "torque was switched off" claim (nothing was sent). A design
    with another string count than the rig: refused like other unplayable designs (exit 1),
    not an internal error of the key-pose table. A design in inches is read (every model unit)."""
    rig_file = tmp_path / "rig.toml"
    rig_file.write_text(rig_to_toml(rig))
    folder = write_design(tmp_path / "result", REST, POSES)
    args = build_parser().parse_args(["servo", "play", str(folder), "--rig", str(rig_file), "--port",
                                      str(tmp_path / "no-such-device")])
    err = io.StringIO()
    assert run(args, stdout=io.StringIO(), stderr=err) == 1
    assert "this command switched no torque on" in err.getvalue(), err.getvalue()
    assert "torque was switched off" not in err.getvalue()
    four = write_design(tmp_path / "four", REST[:4], [(n, L[:4], T[:4]) for n, L, T in POSES])
    args = build_parser().parse_args(["servo", "play", str(four), "--rig", str(rig_file), "--dry-run"])
    err = io.StringIO()
    assert run(args, stdout=io.StringIO(), stderr=err) == 1
    assert "4 strings" in err.getvalue() and "5" in err.getvalue(), err.getvalue()
    inch = write_design(tmp_path / "inch", [v / 25.4 for v in REST],
                        [(n, [v / 25.4 for v in L], T) for n, L, T in POSES], unit="in")
    d = load_string_design(inch)
    assert d.rest_length_mm == pytest.approx(REST, rel=1e-12)


class _TorqueStuckBus(DryRunBus):
    """Every servo answers, but torque_enable reads back 1: torque off is never confirmed."""

    def _read_raw(self, sid, reg):
        v, c, e = super()._read_raw(sid, reg)
        return (1, c, e) if reg.name == "torque_enable" else (v, c, e)


class _DeadBus(DryRunBus):
    """Nothing answers (a wrong port or baud rate)."""

    def _read_raw(self, sid, reg):
        return 0, -3001, 0

    def _write_raw(self, sid, reg, v):
        return -3001, 0

    def _ping_raw(self, sid):
        return 0, -3001, 0


@pytest.mark.parametrize("cls, says, not_says", [
    (_TorqueStuckBus, "Switch the servo power off now", "no servo answered"),
    (_DeadBus, "no servo answered", "Switch the servo power off now"),
])
def test_cli_tells_servos_left_on_from_servos_that_never_answered(tmp_path, rig, monkeypatch, cls,
                                                                  says, not_says):
    import characterdesign.hardware.cli as hcli
    from characterdesign.hardware.bus import GoalGuard

    rig_file = tmp_path / "rig.toml"
    rig_file.write_text(rig_to_toml(rig))
    folder = write_design(tmp_path / "result", REST, POSES)
    monkeypatch.setattr(hcli, "_bus", lambda r, args: cls(
        r.servo.table, GoalGuard.from_rig(r), {s.servo_id: s.zero_offset for s in r.strings},
        model_number=r.servo.table.model_number))
    args = build_parser().parse_args(["servo", "play", str(folder), "--rig", str(rig_file)])
    err = io.StringIO()
    assert run(args, stdout=io.StringIO(), stderr=err) == 1
    assert says in err.getvalue() and not_says not in err.getvalue(), err.getvalue()


# --- late frames: the motion slows down, it never bursts to catch up --------------------------------

def _ticks_per_s_bound(rig):
    """The string speed bound in goal ticks per second (same spool radius on every string)."""
    return rig.motion.max_speed_mm_s * rig.servo.table.ticks_per_mm(rig.strings[0].spool_radius_mm)


def test_a_late_frame_delays_the_plan_instead_of_bursting(tmp_path, rig, caplog):
    """The bus stalls 150 ms during frame 20 (a retried reply, a busy PC). The frames after it
    must not go out back to back to catch up with the schedule (the goals would move many times
    faster than max_speed_mm_s): the rest of the plan waits, so every goal step, over the time
    since the previous goal, stays within the speed bound."""
    now = [0.0]
    sends = []

    class StallingBus(DryRunBus):
        def _sync_write_raw(self, reg, values):
            sends.append((now[0], dict(values)))
            if len(sends) == 20:
                now[0] += 0.150
            return super()._sync_write_raw(reg, values)

    def sleep(dt):
        now[0] += dt

    bus = StallingBus(rig.servo.table, GoalGuard.from_rig(rig), {s.servo_id: s.zero_offset for s in rig.strings},
                      model_number=rig.servo.table.model_number)
    plan = plan_playback(_design(tmp_path), rig, FAST)
    with ServoSession(bus, rig) as session:
        session.arm(session.present_positions())
        report = play(bus, rig, plan, clock=lambda: now[0], sleep=sleep)
    assert report.frames_sent == report.frames_planned == len(sends)
    bound = _ticks_per_s_bound(rig)
    moving = 0
    for (t0, g0), (t1, g1) in zip(sends, sends[1:]):
        step = max(abs(g1[sid] - g0[sid]) for sid in rig.servo_ids)
        moving += step > 0
        assert t1 - t0 >= 1 / FAST.rate_hz - 1e-9
        assert step <= bound * (t1 - t0) + 1, (t0, t1, step)  # + 1: two roundings
    assert moving > 20
    assert report.late_frames == 1 and report.total_late_ms == pytest.approx(130.0, abs=1.0)
    assert sends[-1][0] == pytest.approx(plan.times[-1] + 0.130, abs=1e-6)  # the end is 130 ms later
    assert "playback fell 130 ms behind its plan" in caplog.text


def _play_on_a_fake_clock(tmp_path, rig, now, sleep):
    """Play the test design on a dry-run bus with the clock ``now[0]`` that ``sleep`` advances:
    (plan, report, the clock at each Sync Write of goals)."""
    sends = []

    class RecordingBus(DryRunBus):
        def _sync_write_raw(self, reg, values):
            sends.append(now[0])
            return super()._sync_write_raw(reg, values)

    bus = RecordingBus(rig.servo.table, GoalGuard.from_rig(rig),
                       {s.servo_id: s.zero_offset for s in rig.strings},
                       model_number=rig.servo.table.model_number)
    plan = plan_playback(_design(tmp_path), rig, FAST)
    with ServoSession(bus, rig) as session:
        session.arm(session.present_positions())
        report = play(bus, rig, plan, clock=lambda: now[0], sleep=sleep)
    return plan, report, sends


def test_a_sleep_that_wakes_a_little_late_does_not_delay_the_plan(tmp_path, rig, caplog):
    """time.sleep overshoots by a fraction of a millisecond on every frame: absorbed by the next
    sleep, not added up into a drift (25 ms on a 4 s plan) and a "fell behind" warning."""
    from characterdesign.hardware.controller import _STALL_FRACTION

    now = [0.0]

    def sleep(dt):  # 0.5 ms late on every frame, 2.5 % of the 50 Hz period
        now[0] += dt + 0.0005

    plan, report, sends = _play_on_a_fake_clock(tmp_path, rig, now, sleep)
    assert report.frames_sent == report.frames_planned and report.late_frames == 0
    assert report.total_late_ms == 0.0 and "behind its plan" not in caplog.text
    assert now[0] == pytest.approx(plan.times[-1] + 0.0005, abs=1e-9)  # no drift
    # and goals never come closer than (1 - _STALL_FRACTION) periods: the speed bound holds
    period = 1 / FAST.rate_hz
    assert min(np.diff(sends)) >= (1 - _STALL_FRACTION) * period - 1e-12


def test_lateness_just_below_the_stall_threshold_keeps_goals_apart(tmp_path, rig):
    """Every other frame wakes just under the threshold late: the frame after it keeps its
    time, and no two goals are closer than (1 - _STALL_FRACTION) periods."""
    from characterdesign.hardware.controller import _STALL_FRACTION

    now, k = [0.0], [0]
    period = 1 / FAST.rate_hz

    def sleep(dt):
        k[0] += 1
        now[0] += dt + (0.99 * _STALL_FRACTION * period if k[0] % 2 else 0.0)

    _, report, sends = _play_on_a_fake_clock(tmp_path, rig, now, sleep)
    assert report.total_late_ms == 0.0
    gaps = np.diff(sends)
    assert gaps.min() >= (1 - _STALL_FRACTION) * period - 1e-12
    assert gaps.min() < period - 1e-6  # the case happened: a shorter gap than a period


def test_dropped_replies_do_not_speed_up_the_goals_on_the_wire(tmp_path, rig, emulator):
    """5 % of servo 2's replies lost, each costs a reply timeout (more than
    a period). Measured on the emulator's clock, no goal moves faster than the bound."""
    emulator.inject(kind="drop", servo_id=2, probability=0.05, instruction="sync read")
    report = run_playback(_design(tmp_path), rig, _bus(rig, emulator), FAST)
    assert report.frames_sent == report.frames_planned and report.retries >= 1
    # each lost reply's timeout delayed the plan (by more than _STALL_FRACTION of a period)
    assert emulator.stats()["dropped"] >= 1 and report.total_late_ms > 0.1 * 1e3 / FAST.rate_hz
    bound = _ticks_per_s_bound(rig)
    for sid in rig.servo_ids:
        seq = [(e["t"], e["value"]) for e in emulator.goal_log() if e["id"] == sid and e["instruction"] == "sync write"]
        for (t0, g0), (t1, g1) in zip(seq, seq[1:]):
            # 5 ms for the pty and a loaded machine; a catch-up burst sends frames 0.3 ms apart
            assert abs(g1 - g0) <= bound * (t1 - t0 + 0.005) + 1, (sid, t0, t1, g0, g1)


# --- a servo that does not follow its goals -----------------------------------------------------------

def test_a_servo_that_does_not_follow_stops_playback(tmp_path, rig, emulator, monkeypatch):
    """Servo 3 crawls (Profile Velocity 1 = 0.229 rpm, as a servo stalled at its tension cap or
    a snagged string): its goals are taken but it stays behind. Playback stops with torque off
    and the CLI exits 1 naming the servo, instead of reporting success."""
    from characterdesign.hardware import controller

    real_play = controller.play

    def crawl_then_play(bus, rig_, plan, *args, **kwargs):
        emulator.poke(3, "profile_velocity", 1)
        return real_play(bus, rig_, plan, *args, **kwargs)

    monkeypatch.setattr(controller, "play", crawl_then_play)
    log = tmp_path / "log.csv"
    code, out, err = _cli_play(tmp_path, rig, emulator, "--log", str(log))
    assert code == 1, err
    assert re.search(r"error: string3 \(servo 3\) is 1\d\.\d mm from its goal \(present position \d+, goal \d+ ticks\)",
                     err), err
    assert "more than motion.max_tracking_error_mm = 10: it does not follow" in err
    assert "torque was switched off on every servo" in err
    assert all(s["torque_enable"] == 0 for s in emulator.state().values())
    rows = _read_csv(log)
    n_planned = len(plan_playback(_design(tmp_path), rig, PlaybackOptions(0.3, 0.2)).times)
    assert 3 < len(rows) < n_planned
    last = rows[-1]
    assert abs(int(last["goal_3"]) - int(last["position_3"])) > 10 * rig.servo.table.ticks_per_mm(10.0)
    assert all(abs(int(last[f"goal_{sid}"]) - int(last[f"position_{sid}"])) < 400 for sid in (1, 2, 4, 5))


# --- the port vanishes during playback -----------------------------------------------------------------

def test_losing_the_port_during_playback_ends_with_the_power_warning(tmp_path, rig, emulator, monkeypatch):
    """The adapter disappears after 10 frames (here: the emulator's pseudo-terminal closes). No
    traceback: a ServoCommError naming the port, the port closed, and the warning to switch the
    power off as the last line (nothing could be confirmed)."""
    from characterdesign.hardware import controller

    real_play = controller.play
    buses = []

    def unplug_during_play(bus, rig_, plan, *args, **kwargs):
        buses.append(bus)
        frames = [0]

        def sleep(dt):
            frames[0] += 1
            if frames[0] == 10:
                emulator.stop()
            time.sleep(dt)

        return real_play(bus, rig_, plan, *args, sleep=sleep, **kwargs)

    monkeypatch.setattr(controller, "play", unplug_during_play)
    port = emulator.port
    code, out, err = _cli_play(tmp_path, rig, emulator)
    assert code == 1
    assert "Traceback" not in err
    assert f"error: port {port} failed" in err and "unplugged" in err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert lines[-1].startswith("WARNING: torque off could NOT be confirmed on servo(s) 1, 2, 3, 4, 5")
    assert lines[-1].endswith("Switch the servo power off now.")
    assert buses[0]._port is None  # closed


# --- calibration and the first move ------------------------------------------------------------------

def test_play_refuses_a_rig_that_was_never_calibrated(tmp_path, emulator):
    rig = make_rig(calibrated=False)
    code, out, err = _cli_play(tmp_path, rig, emulator)
    assert code == 2
    assert "was never calibrated" in err and "characterdesign servo calibrate" in err and "--uncalibrated" in err
    assert emulator.stats()["counts"] == {}  # the port was not even opened
    code, out, err = _cli_play(tmp_path, rig, emulator, "--dry-run")  # a dry run says so, and runs
    assert code == 0 and "note: rig" in out and "never calibrated" in out
    code, out, err = _cli_play(tmp_path, rig, emulator, "--uncalibrated")
    assert code == 0, err
    assert emulator.stats()["goal_writes"] > 0


def test_run_playback_refuses_a_never_calibrated_rig_unless_allowed(tmp_path, emulator):
    """The Python API refuses it as the CLI does, before the port is opened."""
    import dataclasses

    rig = make_rig(calibrated=False)
    with pytest.raises(ValueError, match="was never calibrated") as info:
        run_playback(_design(tmp_path), rig, _bus(rig, emulator), FAST)
    assert "allow_uncalibrated" in str(info.value)
    assert emulator.stats()["counts"] == {}  # the port was not even opened
    report = run_playback(_design(tmp_path), rig, _bus(rig, emulator),
                          dataclasses.replace(FAST, allow_uncalibrated=True))
    assert report.frames_sent == report.frames_planned > 0


def test_a_profile_acceleration_left_by_another_program_is_reset(tmp_path, rig, emulator):
    """Profile Acceleration 1 (214.6 rev/min^2) makes the emulated servo lag the streamed
    goals (it ramps its speed as a real one does); arming writes 0 (no limit of the servo's
    own), so the design plays and tracks."""
    from characterdesign.hardware.emulator import ACCELERATION_UNIT_TICKS_S2

    for sid in rig.servo_ids:
        emulator.poke(sid, "profile_acceleration", 1)
    report = run_playback(_design(tmp_path), rig, _bus(rig, emulator), FAST)
    assert report.frames_sent == report.frames_planned
    assert all(emulator.read(sid, "profile_acceleration") == 0 for sid in rig.servo_ids)
    assert 240 < ACCELERATION_UNIT_TICKS_S2 < 250  # 214.577 rev/min^2 in ticks/s^2


def test_the_emulated_servo_ramps_its_speed_by_profile_acceleration():
    from characterdesign.hardware.emulator import ACCELERATION_UNIT_TICKS_S2, EmulatorConfig, _Servo

    servo = _Servo(1, EmulatorConfig(servo_ids=(1,), positions=(0,)), 0)
    servo.set("operating_mode", 5)
    servo.set("profile_acceleration", 2)
    servo.set("torque_enable", 1)
    servo.set("goal_position", 100_000)
    servo.step(0.1, 0.0, watchdog=False)
    assert servo.vel == pytest.approx(2 * ACCELERATION_UNIT_TICKS_S2 * 0.1)
    servo.set("profile_acceleration", 0)  # no limit: the first-order move (velocity-capped)
    servo.step(0.1, 0.1, watchdog=False)
    assert servo.vel > 10 * 2 * ACCELERATION_UNIT_TICKS_S2 * 0.1


def test_a_long_first_move_is_logged_and_refused_unless_confirmed(tmp_path, rig, caplog):
    """Servo 2 starts 15 mm (978 ticks) of winding away from its zero: the approach to rest is
    logged for every string and refused before torque is switched on; --allow-approach plays it."""
    import logging

    far = round(15.0 * rig.servo.table.ticks_per_mm(10.0))
    zeros = [s.zero_offset for s in rig.strings]
    positions = (zeros[0] + 30, zeros[1] - far) + tuple(zeros[2:])  # servo 2's direction is -1: +15 mm
    emu = start_emulator(rig, positions=positions)
    try:
        caplog.set_level(logging.INFO, logger="characterdesign.hardware.controller")
        with pytest.raises(ServoStateError) as info:
            run_playback(_design(tmp_path), rig, _bus(rig, emu), FAST)
        msg = str(info.value)
        assert "longer than motion.max_approach_mm = 10: string2 (servo 2) 15.0 mm" in msg
        assert "--allow-approach" in msg and "string1" not in msg
        assert "string1 (servo 1): approach to rest 0.5 mm" in caplog.text
        assert "string2 (servo 2): approach to rest 15.0 mm" in caplog.text
        assert emu.goal_log() == [] and not any(t["value"] for t in emu.torque_log())
        code, out, err = _cli_play(tmp_path, rig, emu)
        assert code == 1 and "max_approach_mm" in err and emu.goal_log() == []
        code, out, err = _cli_play(tmp_path, rig, emu, "--allow-approach")
        assert code == 0, err
        first = [e["value"] for e in emu.goal_log() if e["id"] == 2 and e["instruction"] == "sync write"]
        assert first[0] == zeros[1] - far and first[-1] == zeros[1]  # from where it was, to rest
    finally:
        emu.stop()


def test_a_missing_servo_at_start_says_no_torque_was_switched_on(tmp_path, rig):
    emu = start_emulator(make_rig(n=4))  # servo 5 is not on the bus; 1-4 answer
    try:
        code, out, err = _cli_play(tmp_path, rig, emu)
    finally:
        emu.stop()
    assert code == 1
    assert "string5 (servo 5) does not answer" in err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert lines[-1] == ("WARNING: torque off could NOT be confirmed on servo(s) 5. This command switched no torque "
                         "on, but an earlier run may have left them holding their strings. Switch the servo power "
                         "off now.")


def test_scan_is_not_refused_by_the_playback_frame_check(tmp_path, rig, emulator):
    """A rig at the factory 57600 baud with the FTDI's default 16 ms latency cannot play at
    50 Hz, but scan (a few packets) works with it."""
    import dataclasses

    slow = dataclasses.replace(rig, bus=dataclasses.replace(rig.bus, baud_rate=57600, latency_timer_ms=16.0))
    rig_file = tmp_path / "rig.toml"
    rig_file.write_text(rig_to_toml(slow))
    out = io.StringIO()
    args = build_parser().parse_args(["servo", "scan", "--rig", str(rig_file), "--port", emulator.port,
                                      "--no-broadcast"])
    assert run(args, stdout=out, stderr=io.StringIO()) == 0, out.getvalue()
    assert out.getvalue().count(" ok") == 5
    code, _, err = _cli_play(tmp_path, slow, emulator)
    assert code == 2 and "on the wire at bus.baud_rate = 57600" in err
