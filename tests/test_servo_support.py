"""Helpers shared by the servo tests (no tests here).

``write_design`` writes a ``design.json`` in the optimizer's contract format, so the servo
tests do not depend on the optimizer. ``make_rig`` builds a small, fast rig; ``expected_ticks``
recomputes goal positions from the formula, independently of the library's mapping code.
"""

from __future__ import annotations

import json
import math
import pathlib

import pytest

from characterdesign.hardware.emulator import EmulatorConfig, EmulatorProcess
from characterdesign.hardware.rig import (CONTROL_TABLES, BusConfig, MotionConfig, Rig, ServoConfig, StringServo)


LATENCY_TIMER_MS = 12.0
"""As generous reply timeouts as 50 Hz allows (about 2 x 12 + 2 ms): on a loaded 2-core machine a
woken emulator process may wait ms for a CPU. Playback refuses a frame whose wire time plus this
latency exceeds 80 % of the period (2.1 + 12 ms of 16 ms here)."""


WATCHDOG_MS = 300.0
"""Bus watchdog of the test rigs: long enough that a loaded machine does not trip it."""


def write_design(folder: pathlib.Path, rest, poses, unit: str = "mm", with_strings: bool = True,
                 model: str = "toureiffel") -> pathlib.Path:
    """Write ``folder/design.json``; ``poses`` is a list of (name, lengths, tensions)."""
    folder.mkdir(parents=True, exist_ok=True)
    data = {"schema": "characterdesign.design/1", "model": model, "unit": unit}
    if with_strings:
        data["strings"] = {
            "count": len(rest),
            "anchors": [[float(i), 0.0, 1.0] for i in range(len(rest))],
            "rest_length": list(rest),
            "poses": [{"name": n, "length": list(L), "tension": list(T)} for n, L, T in poses],
        }
    (folder / "design.json").write_text(json.dumps(data), encoding="utf-8")
    return folder


def make_rig(n: int = 5, radius: float = 10.0, zero: int | tuple[int, ...] = 2048,
             directions: tuple[int, ...] = (1, -1, 1, -1, 1), travel=(-10.0, 40.0), max_tension: float = 20.0,
             speed: float = 200.0, accel: float = 5000.0, profile: str = "minjerk", watchdog_ms: float = WATCHDOG_MS,
             retries: int = 2, latency_timer_ms: float = LATENCY_TIMER_MS, calibrated: bool = True) -> Rig:
    """A rig of ``n`` strings on servo IDs 1..n with fast motion bounds (tests stay short)."""
    zeros = zero if isinstance(zero, tuple) else tuple(zero for _ in range(n))
    strings = tuple(
        StringServo(servo_id=k + 1, spool_radius_mm=radius, zero_offset=zeros[k], direction=directions[k % len(directions)],
                    travel_mm=tuple(travel), max_tension_n=max_tension, torque_constant_nm_per_a=1.78,
                    name=f"string{k + 1}")
        for k in range(n))
    return Rig(name="test", bus=BusConfig(port="/dev/null", baud_rate=1000000, retries=retries,
                                          watchdog_ms=watchdog_ms, latency_timer_ms=latency_timer_ms),
               servo=ServoConfig(table=CONTROL_TABLES["XM430-W350"], operating_mode=5, current_limit_ma=1000.0,
                                 velocity_limit_rpm=220.0),
               motion=MotionConfig(max_speed_mm_s=speed, max_accel_mm_s2=accel, profile=profile),
               strings=strings, source="test-rig", calibrated=calibrated)


def expected_ticks(rig: Rig, rest, lengths) -> list[int]:
    """Goal ticks from the formula zero + dir * (L0 - L) / r * 4096 / (2 pi), rounded."""
    out = []
    for s, L0, L in zip(rig.strings, rest, lengths):
        out.append(round(s.zero_offset + s.direction * (L0 - L) / s.spool_radius_mm * 4096 / (2 * math.pi)))
    return out


def start_emulator(rig: Rig, **kwargs) -> EmulatorProcess:
    """An emulator with the rig's servo IDs, each at its zero offset unless ``positions`` is given."""
    kwargs.setdefault("positions", tuple(s.zero_offset for s in rig.strings))
    return EmulatorProcess(EmulatorConfig(servo_ids=rig.servo_ids, **kwargs)).start()


@pytest.fixture
def rig() -> Rig:
    return make_rig()


@pytest.fixture
def emulator(rig):
    emu = start_emulator(rig)
    try:
        yield emu
    finally:
        emu.stop()
