"""``servo scan|calibrate|play`` command line, to be mounted in the main CLI.

The main CLI calls :func:`add_servo_parser` on its subparsers and :func:`run` with the parsed
arguments (the parser also sets ``func=run``). This module imports nothing heavy at import
time: dynamixel-sdk is loaded only when a command talks to a real bus.

Exit codes: 0 success, 1 refused design / servo or bus error (a servo that does not follow,
a first move longer than the rig's ``max_approach_mm``, a lost port) / torque off not confirmed
on some servo, 2 bad arguments or files (rig, design, ``--rate``, ``--log``, a rig never
calibrated without ``--uncalibrated``), 128 + signal number when interrupted (130 for Ctrl-C,
143 for SIGTERM).
"""

from __future__ import annotations

import argparse
import logging
import pathlib
import sys
from typing import TextIO

__all__ = ["add_servo_parser", "build_parser", "run"]

logger = logging.getLogger(__name__)

DEFAULT_RIG = "hardware/toureiffel_rig.toml"


def add_servo_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``servo scan|calibrate|play`` on an argparse subparsers object.

    Returns the ``servo`` parser. Every leaf parser gets ``func=run``.
    """
    servo = subparsers.add_parser(
        "servo", help="replay a string-actuated design on Dynamixel servos",
        description="Scan, calibrate and drive a rig of Dynamixel servos that wind the strings of a design.")
    sub = servo.add_subparsers(dest="servo_command", metavar="{scan,calibrate,play}")
    sub.required = True

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("--rig", default=DEFAULT_RIG, help=f"rig description (TOML; default {DEFAULT_RIG})")
        p.add_argument("--port", default=None, help="serial device (default: the rig's bus.port), e.g. /dev/ttyUSB0")
        p.add_argument("--baud", type=int, default=None, help="baud rate (default: the rig's bus.baud_rate)")
        p.add_argument("--dry-run", action="store_true",
                       help="open no port; show what would be sent")
        p.add_argument("--packets", action="store_true", help="with --dry-run: show every packet, not a summary")
        p.set_defaults(func=run)

    p = sub.add_parser("scan", help="ping the rig's servos and report their state (moves nothing)")
    p.add_argument("result_dir", nargs="?", default=None, metavar="RESULT_DIR",
                   help="optional: also check the design in RESULT_DIR against the rig")
    common(p)
    p.add_argument("--no-broadcast", action="store_true", help="skip the broadcast ping for unknown IDs")

    p = sub.add_parser("calibrate", help="take the present positions (character at rest) as zero; write limits")
    p.add_argument("result_dir", nargs="?", default=None, metavar="RESULT_DIR",
                   help="optional, recommended: the design the strings are tied for; checked against the rig, "
                        "and its rest lengths recorded in the calibrated rig (`servo play` then refuses a design "
                        "with other rest lengths)")
    common(p)
    p.add_argument("--output", default=None,
                   help="calibrated rig file to write (default: <rig>_calibrated.toml beside the rig)")
    p.add_argument("--yes", action="store_true", help="do not ask for confirmation")

    p = sub.add_parser("play", help="play the design's key poses (rest -> poses -> rest)")
    p.add_argument("result_dir", metavar="RESULT_DIR", help="result folder with design.json")
    common(p)
    p.add_argument("--seconds-per-pose", type=float, default=2.0, help="time from one key pose to the next [s]")
    p.add_argument("--hold", type=float, default=1.0, help="time to hold each pose [s]")
    p.add_argument("--rate", type=float, default=None, help="goal update rate [Hz] (default: the rig's)")
    p.add_argument("--profile", choices=("linear", "trapezoid", "minjerk"), default=None,
                   help="interpolation (default: the rig's motion.profile)")
    p.add_argument("--poses", default=None, help="comma-separated pose names to play, in order (default: all)")
    p.add_argument("--log", default=None,
                   help="CSV log path (default: RESULT_DIR/servo_playback.csv, or servo_dryrun.csv)")
    p.add_argument("--uncalibrated", action="store_true",
                   help="play a rig that `servo calibrate` never wrote (its zero_offset values are placeholders)")
    p.add_argument("--allow-approach", action="store_true",
                   help="start even if a string is more than the rig's motion.max_approach_mm from rest")
    return servo


def build_parser() -> argparse.ArgumentParser:
    """A stand-alone parser (``python -m characterdesign.hardware``)."""
    parser = argparse.ArgumentParser(prog="python -m characterdesign.hardware")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="servo")
    sub.required = True
    add_servo_parser(sub)
    return parser


def _err(out: TextIO, text: str) -> None:
    print(f"error: {text}", file=out)


def _power_warning(out: TextIO, unconfirmed, switched_on: bool = True) -> None:
    ids = ", ".join(str(i) for i in unconfirmed)
    if switched_on:
        print(f"WARNING: torque off could NOT be confirmed on servo(s) {ids}: they may still hold or pull their "
              "strings. Switch the servo power off now.", file=out)
    else:
        print(f"WARNING: torque off could NOT be confirmed on servo(s) {ids}. This command switched no torque "
              "on, but an earlier run may have left them holding their strings. Switch the servo power off now.",
              file=out)


def run(args: argparse.Namespace, stdout: TextIO | None = None, stderr: TextIO | None = None) -> int:
    """Execute a parsed ``servo`` command; returns the exit code."""
    from .errors import DesignRefused, PlaybackInterrupted, ServoError

    out = stdout or sys.stdout
    err = stderr or sys.stderr
    try:
        if args.servo_command == "scan":
            return _scan(args, out)
        if args.servo_command == "calibrate":
            return _calibrate(args, out)
        if args.servo_command == "play":
            return _play(args, out, err)
        _err(err, f"unknown servo command {args.servo_command!r}")
        return 2
    except DesignRefused as exc:
        _err(err, str(exc))
        return 1
    except ValueError as exc:
        _err(err, str(exc))
        unconfirmed = getattr(exc, "torque_unconfirmed", ())
        if unconfirmed:
            _power_warning(err, unconfirmed)
            return 1
        return 2
    except ServoError as exc:
        if exc.no_answer and exc.before_torque_on and exc.none_confirmed:
            # Nothing answered at the session's start: most likely the wrong port, baud
            # rate or IDs, not servos left holding.
            _err(err, f"{exc}\nno servo answered: check --port, the baud rate and the servo "
                      "IDs (`servo scan`). This command switched no torque on; if servos are "
                      "powered and an earlier run left them holding, switch their power off.")
        elif exc.torque_unconfirmed:
            _err(err, str(exc))
            _power_warning(err, exc.torque_unconfirmed, switched_on=not exc.before_torque_on)
        elif exc.torque_off_sent:
            _err(err, f"{exc}\ntorque was switched off on every servo that answered.")
        else:
            _err(err, f"{exc}\nthis command switched no torque on.")
        return 1
    except PlaybackInterrupted as exc:
        if exc.torque_unconfirmed:
            print(f"{exc}.", file=err)
            _power_warning(err, exc.torque_unconfirmed)
        else:
            print(f"{exc}; torque switched off on every servo.", file=err)
        return 128 + exc.signum
    except KeyboardInterrupt:
        print("interrupted", file=err)
        return 130


def _load(args: argparse.Namespace):
    from .rig import load_rig

    rig = load_rig(args.rig)
    if args.port:
        import dataclasses

        rig = dataclasses.replace(rig, bus=dataclasses.replace(rig.bus, port=args.port))
    if args.baud:
        import dataclasses

        rig = dataclasses.replace(rig, bus=dataclasses.replace(rig.bus, baud_rate=args.baud))
    return rig


def _bus(rig, args):
    from .bus import bus_for_rig

    return bus_for_rig(rig, port=rig.bus.port, baud_rate=rig.bus.baud_rate, dry_run=args.dry_run)


def _print_packets(bus, out: TextIO, verbose: bool, limit: int = 12) -> None:
    packets = getattr(bus, "packets", None)
    if packets is None:
        return
    setup = [(t, p) for t, p in packets if not t.startswith(("sync", "read", "ping"))]
    print(f"dry run: {len(packets)} packets would be sent ({len(setup)} writes, the rest sync writes/reads, "
          "reads and pings)", file=out)
    shown = packets if verbose else setup[:limit]
    for text, packet in shown:
        print(f"  {text:<48} {packet.hex(' ')}", file=out)
    if not verbose and len(setup) > limit:
        print(f"  ... {len(setup) - limit} more writes (--packets shows every packet)", file=out)
    sync = [(t, p) for t, p in packets if t.startswith("sync write")]
    if sync and not verbose:
        print(f"  first goal packet: {sync[0][0]}\n    {sync[0][1].hex(' ')}", file=out)
        print(f"  last goal packet:  {sync[-1][0]}\n    {sync[-1][1].hex(' ')}", file=out)


def _keyframe_table(design, rig, out: TextIO) -> None:
    import numpy as np

    from .mapping import goal_ticks

    ids = rig.servo_ids
    print(f"{'pose':<16}" + "".join(f"{'servo ' + str(i):>12}" for i in ids), file=out)
    rows = [("rest", design.rest_length_mm, [0.0] * design.count)]
    rows += [(p.name, p.length_mm, p.tension_n) for p in design.poses]
    for name, length, tension in rows:
        ticks = goal_ticks(rig, design.rest_length_mm, np.asarray(length))
        print(f"{name:<16}" + "".join(f"{t:>12d}" for t in ticks), file=out)
        print(f"{'  tension [N]':<16}" + "".join(f"{x:>12.2f}" for x in tension), file=out)


def _check_result_dir(args, rig, out: TextIO) -> None:
    if args.result_dir is None:
        return
    from .design import load_string_design
    from .mapping import validate_design

    design = load_string_design(args.result_dir)
    validate_design(design, rig)
    print(f"design {design.source}: {len(design.poses)} poses fit the rig's limits", file=out)


def _scan(args, out: TextIO) -> int:
    from .controller import scan

    rig = _load(args)
    bus = _bus(rig, args)
    bus.open()
    try:
        entries = scan(bus, rig, broadcast=not args.no_broadcast and not args.dry_run)
    finally:
        bus.close()
    print(f"rig {rig.source}: {len(rig.strings)} servos on {bus.port_name}", file=out)
    print(f"{'id':>4} {'string':<26} {'model':>6} {'mode':>5} {'torque':>6} {'hw err':>7} {'position':>9}  problem",
          file=out)
    bad = 0
    for e in entries:
        if not e.found:
            bad += 1
            print(f"{e.servo_id:>4} {e.label:<26} {'-':>6} {'-':>5} {'-':>6} {'-':>7} {'-':>9}  NOT FOUND: {e.problem}",
                  file=out)
            continue
        if e.problem:
            bad += 1

        def fmt(v):
            return "-" if v is None else str(v)

        hw = "-" if e.hardware_error is None else f"0x{e.hardware_error:02X}"
        print(f"{e.servo_id:>4} {e.label:<26} {fmt(e.model_number):>6} {fmt(e.operating_mode):>5} "
              f"{fmt(e.torque_enable):>6} {hw:>7} {fmt(e.position):>9}  {e.problem or 'ok'}"
              + (f" (note: {e.note})" if e.note else ""), file=out)
    for k in range(len(rig.strings)):
        lo, hi = rig.tick_limits(k)
        print(f"  {rig.label(k)}: travel {list(rig.strings[k].travel_mm)} mm = ticks [{lo}, {hi}], "
              f"goal current {rig.goal_current_units(k)} units "
              f"({rig.goal_current_units(k) * rig.servo.table.current_unit_ma:.0f} mA)", file=out)
    _check_result_dir(args, rig, out)
    if args.dry_run:
        _print_packets(bus, out, args.packets)
    return 1 if bad else 0


def _calibrate(args, out: TextIO) -> int:
    from .controller import calibrate
    from .rig import rig_to_toml

    rig = _load(args)
    rest = None
    if args.result_dir is not None:  # the design the strings are tied for: checked, recorded
        from .design import load_string_design
        from .mapping import validate_design
        from .rig import with_zero_offsets

        design = load_string_design(args.result_dir)
        validate_design(design, with_zero_offsets(rig, {}))  # an earlier record cleared
        rest = list(design.rest_length_mm)
    if not args.yes and not args.dry_run:
        print("Calibration: switch on the servo power, put the character in its REST pose with every string just "
              "taut (torque stays off; turn the spools by hand), then press Enter (Ctrl-C to abort).", file=out)
        try:
            input()
        except EOFError:
            print("no confirmation on stdin; use --yes to calibrate without asking", file=out)
            return 2
    bus = _bus(rig, args)
    new_rig, notes = calibrate(bus, rig, rest)
    if rest is None:
        notes.append("no RESULT_DIR given: the calibrated rig records no design, so `servo play` cannot check "
                     "that a design's rest lengths are the ones the strings were tied for")
    for line in notes:
        print(line, file=out)
    output = pathlib.Path(args.output) if args.output else \
        pathlib.Path(args.rig).with_name(pathlib.Path(args.rig).stem + "_calibrated.toml")
    if args.dry_run:
        print(f"dry run: would write {output}", file=out)
        _print_packets(bus, out, args.packets)
    else:
        output.write_text(rig_to_toml(new_rig, header=f"calibrated from {args.rig} by `servo calibrate`"),
                          encoding="utf-8")
        print(f"wrote {output}; play with --rig {output}", file=out)
    _check_result_dir(args, new_rig, out)
    return 0


def _play(args, out: TextIO, err: TextIO) -> int:
    from .controller import PlaybackOptions, run_playback, uncalibrated_message
    from .design import load_string_design

    rig = _load(args)
    design = load_string_design(args.result_dir)
    if not rig.is_calibrated and not args.uncalibrated:  # refused before anything is printed
        if not args.dry_run:                              # (run_playback refuses it too)
            raise ValueError(uncalibrated_message(rig, args.result_dir, args.rig))
        print(f"note: {uncalibrated_message(rig, args.result_dir, args.rig)}", file=out)
    poses = tuple(p.strip() for p in args.poses.split(",") if p.strip()) if args.poses else None
    options = PlaybackOptions(seconds_per_pose=args.seconds_per_pose, hold_s=args.hold, rate_hz=args.rate,
                              profile=args.profile, poses=poses, realtime=not args.dry_run,
                              allow_long_approach=args.allow_approach,
                              allow_uncalibrated=args.uncalibrated or args.dry_run)
    log = pathlib.Path(args.log) if args.log else \
        pathlib.Path(args.result_dir) / ("servo_dryrun.csv" if args.dry_run else "servo_playback.csv")
    bus = _bus(rig, args)
    print(f"design {design.source} ({design.model or 'unnamed'}): {len(design.poses)} poses; rig {rig.source}; "
          f"port {bus.port_name}", file=out)
    from .mapping import validate_design

    validate_design(design, rig)  # a design the rig cannot play is refused before the table
    _keyframe_table(design, rig, out)

    def on_plan(plan) -> None:
        print(f"plan: {len(plan.times)} frames at {plan.rate_hz:g} Hz, {plan.trajectory.duration:.2f} s, "
              f"{plan.trajectory.profile} profile, peak string speed {plan.peak_speed_mm_s:.1f} mm/s, "
              f"peak acceleration {plan.peak_accel_mm_s2:.1f} mm/s^2", file=out, flush=True)

    report = run_playback(design, rig, bus, options, log_path=log, on_plan=on_plan)
    if args.dry_run:
        _print_packets(bus, out, args.packets)
        print(f"dry run: nothing was sent; goals logged to {report.log_path}", file=out)
    else:
        torque = "torque off NOT confirmed" if report.torque_unconfirmed else "torque off"
        print(f"played {report.frames_sent}/{report.frames_planned} frames in {report.duration_s:.2f} s "
              f"({report.achieved_rate_hz:.1f} Hz achieved, max lateness {report.max_late_ms:.1f} ms, "
              f"{report.late_frames} late frames, {report.total_late_ms:.0f} ms behind the plan in all, "
              f"{report.retries} retries, {report.clamped_goals} clamped goals); "
              f"log {report.log_path}; {torque}", file=out)
    if report.torque_unconfirmed:
        _power_warning(err, report.torque_unconfirmed)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m characterdesign.hardware``."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    return run(args)
