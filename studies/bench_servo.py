"""Achieved goal-update rate of the servo controller for the TourEiffel rig on the emulator.

Two measurements, both through the real dynamixel-sdk client over a pseudo-terminal:

* free-running: Sync Write of 5 goals + Sync Read of goal and present state, back to back, as fast as
  the bus allows (the ceiling of the rate);
* paced: a full ``run_playback`` of a small design at the rig's 50 Hz (set-up, arming, CSV
  log), reporting the achieved rate and the worst lateness of a frame.

The emulator has no wire time: on a real bus at 1 Mbps add about 2.1 ms per frame for 5
servos (:meth:`BusConfig.frame_wire_time_s`) plus the USB adapter's latency.

    python studies/bench_servo.py [--cycles 2000] [--seconds 4]
"""

from __future__ import annotations

import argparse
import pathlib
import statistics
import tempfile
import time

from characterdesign.hardware.bus import bus_for_rig
from characterdesign.hardware.controller import PlaybackOptions, run_playback
from characterdesign.hardware.design import string_design_from_dict
from characterdesign.hardware.emulator import EmulatorConfig, EmulatorProcess
from characterdesign.hardware.rig import load_rig

RIG = pathlib.Path(__file__).resolve().parents[1] / "hardware" / "toureiffel_rig.toml"


def measure(cycles: int = 2000, seconds: float = 4.0, rig_path: pathlib.Path = RIG) -> dict[str, float]:
    """Run both measurements; returns rates [Hz] and times [ms]."""
    rig = load_rig(rig_path)
    zeros = tuple(s.zero_offset for s in rig.strings)
    with EmulatorProcess(EmulatorConfig(servo_ids=rig.servo_ids, positions=zeros)) as emu:
        bus = bus_for_rig(rig, port=emu.port)
        bus.open()
        try:
            ids = rig.servo_ids
            times = []
            t_start = time.perf_counter()
            for i in range(cycles):
                t0 = time.perf_counter()
                bus.send_goal_positions({sid: z + (i % 50) for sid, z in zip(ids, zeros)})
                bus.read_state(ids)
                times.append(time.perf_counter() - t0)
            total = time.perf_counter() - t_start
        finally:
            bus.close()
        times.sort()
        result = {
            "servos": float(len(ids)),
            "free_running_hz": cycles / total,
            "cycle_ms_median": statistics.median(times) * 1e3,
            "cycle_ms_p99": times[int(0.99 * (len(times) - 1))] * 1e3,
            "cycle_ms_max": times[-1] * 1e3,
        }
        rest = [200.0] * len(ids)
        design = string_design_from_dict({
            "schema": "characterdesign.design/1", "unit": "mm",
            "strings": {"count": len(ids), "rest_length": rest,
                        "poses": [{"name": "wind", "length": [r - 10.0 for r in rest], "tension": [1.0] * len(ids)}]}})
        # The emulator's servos sit at the shipped rig's placeholder zero offsets: nothing to
        # calibrate, so the bench plays the uncalibrated rig (as `--uncalibrated` does).
        options = PlaybackOptions(seconds_per_pose=seconds / 2, hold_s=0.0,
                                  allow_uncalibrated=True)
        with tempfile.TemporaryDirectory() as tmp:
            report = run_playback(design, rig, bus_for_rig(rig, port=emu.port), options,
                                  log_path=pathlib.Path(tmp) / "log.csv")
        result.update({
            "paced_target_hz": rig.bus.update_rate_hz,
            "paced_achieved_hz": report.achieved_rate_hz,
            "paced_frames": float(report.frames_sent),
            "paced_max_late_ms": report.max_late_ms,
            "paced_late_frames": float(report.late_frames),
        })
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cycles", type=int, default=2000,
                        help="free-running cycles (default %(default)s)")
    parser.add_argument("--seconds", type=float, default=4.0,
                        help="length of the paced playback [s] (default %(default)s)")
    args = parser.parse_args(argv)
    result = measure(args.cycles, args.seconds)
    n = int(result["servos"])
    print(f"free-running, {n} servos: {result['free_running_hz']:.0f} Hz "
          f"(cycle median {result['cycle_ms_median']:.2f} ms, p99 {result['cycle_ms_p99']:.2f} ms, "
          f"max {result['cycle_ms_max']:.2f} ms)")
    print(f"paced playback: {result['paced_achieved_hz']:.2f} Hz achieved for {result['paced_target_hz']:.0f} Hz "
          f"target over {int(result['paced_frames'])} frames, max lateness {result['paced_max_late_ms']:.2f} ms, "
          f"{int(result['paced_late_frames'])} late frames")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
