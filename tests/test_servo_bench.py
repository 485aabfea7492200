"""Coarse run of studies/bench_servo.py: the controller keeps 50 Hz for 5 servos on the emulator."""

import pathlib
import runpy

import pytest

BENCH = pathlib.Path(__file__).resolve().parents[1] / "studies" / "bench_servo.py"


# Timing-dependent (a loaded 2-core machine misses 50 Hz frames): not in the default suite.
@pytest.mark.slow
def test_bench_servo_coarse():
    measure = runpy.run_path(str(BENCH))["measure"]
    result = measure(cycles=200, seconds=1.0)
    assert result["servos"] == 5
    # a frame (sync write + sync read of 5 servos) is far shorter than the 20 ms period
    assert result["free_running_hz"] > 100
    assert result["paced_achieved_hz"] == pytest.approx(50.0, rel=0.05)
    assert result["paced_frames"] >= 50
    assert result["paced_late_frames"] <= 2
