"""Command line: ``characterdesign validate|design|simulate|servo ...``.

A thin layer: it parses arguments, configures logging for progress, calls the library and prints
a summary. Exit codes: 0 success, 1 the job ran but did not succeed (e.g. solver did not
converge), 2 bad input.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

from .solvers import PIPELINE_SOLVERS

__all__ = ["main"]


class _DefaultView(logging.Filter):
    """What the default verbosity shows of the logs: warnings and errors, and the notes a long
    sub-solve logs while it runs (records with ``extra={"progress": True}``). The stages'
    progress lines are printed by the CLI itself (their INFO records say the same), and
    ``-v`` shows every INFO record."""

    def filter(self, record: logging.LogRecord) -> bool:
        return record.levelno >= logging.WARNING or getattr(record, "progress", False)


def _setup_logging(verbose: int) -> None:
    """-q: warnings; default: warnings and long solves' notes (progress is printed); -v: INFO
    of this package and WARNING of other libraries; -vv: DEBUG. Only if logging is not set up
    yet (a caller's own configuration, e.g. a notebook's or pytest's, is left as it is)."""
    root = logging.getLogger()
    if root.handlers:
        return
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(levelname)-7s %(name)s: %(message)s"))
    if verbose < 0:
        level = logging.WARNING
    elif verbose == 0:
        level = logging.INFO
        handler.addFilter(_DefaultView())
    else:
        level = logging.DEBUG if verbose > 1 else logging.INFO
    root.addHandler(handler)
    root.setLevel(logging.WARNING if verbose < 2 else logging.DEBUG)
    logging.getLogger("characterdesign").setLevel(level)
    if verbose > 1:  # -vv: this package's debug output, not the plotting libraries' internals
        for name in ("matplotlib", "PIL", "fontTools"):
            logging.getLogger(name).setLevel(logging.INFO)


def _overrides(args) -> dict | None:
    """``--set KEY=VALUE`` options as load_model's overrides (None after printing a
    malformed one to stderr)."""
    from .io import ModelError, parse_override
    from .sweep import check_override_keys

    out = {}
    for text in getattr(args, "set", None) or []:
        try:
            key, value = parse_override(text)
        except ValueError as exc:
            print(str(exc), file=sys.stderr)
            return None
        out[key] = value
    try:  # the stage tables' keys too, before anything runs
        check_override_keys(out, args.model_dir)
    except ModelError as exc:
        print(str(exc), file=sys.stderr)
        return None
    return out


def _cmd_validate(args) -> int:
    from .io import validate_model

    overrides = _overrides(args)
    if overrides is None:
        return 2
    rep = validate_model(args.model_dir, overrides)
    for line in rep.found:
        print(f"  found: {line}")
    for line in rep.problems:
        print(f"  PROBLEM: {line}")
    print(f"{args.model_dir}: {'valid' if rep.ok else f'{len(rep.problems)} problem(s)'}")
    return 0 if rep.ok else 2


def _load(args):
    """The model (with the ``--set`` overrides), or None after printing every problem in it
    to stderr."""
    from .io import ModelError, load_model

    overrides = _overrides(args)
    if overrides is None:
        return None
    try:
        return load_model(args.model_dir, overrides)
    except ModelError as exc:
        print(str(exc), file=sys.stderr)
        return None


def _os_error(exc: OSError) -> str:
    """An OSError as a user reads it: what failed, on which file."""
    what = exc.strerror or str(exc)
    return f"{what}: {exc.filename}" if exc.filename else what


def _cmd_design(args) -> int:
    from .pipeline import (ResultsFolderError, UnsupportedModelError, check_results_folder,
                           design_model, write_results)

    model = _load(args)
    if model is None:
        return 2

    def say(*a, **kw):  # -q: warnings (logging) and the last line only
        if not args.quiet:
            print(*a, **kw)

    say(f"model {model.name}: {model.mesh}, {model.n_poses} poses, "
        f"{model.actuator_kind} actuators", flush=True)
    if model.overrides:
        say("settings overridden: " + ", ".join(f"{k} = {v!r}"
                                                for k, v in model.overrides.items()),
            flush=True)
    out = Path(args.out) if args.out else Path("results") / model.name
    if args.stages is not None:
        stages = [s.strip() for s in args.stages.split(",")]
        if not any(stages):
            print("error: --stages is empty (give e.g. actuation,materials)", file=sys.stderr)
            return 2
    else:
        stages = None
    try:  # the stages before any folder is made
        from .pipeline import model_stages

        model_stages(model, stages)
    except (UnsupportedModelError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:  # the results folder must be writable, and ours to fill, before anything is computed
        check_results_folder(out)
        out.mkdir(parents=True, exist_ok=True)
        # The folder and the sub-folders an earlier run left (written into or replaced).
        for folder in (out, out / "checkpoints", out / "fabrication"):
            if folder.is_dir():
                probe = folder / f".write-test-{os.getpid()}"
                probe.touch()
                probe.unlink()
    except ResultsFolderError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"error: results folder {out}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    try:
        run = design_model(model, solver=args.solver, stages=stages,
                           progress=None if args.quiet else (lambda msg: print(msg,
                                                                              flush=True)),
                           checkpoint_dir=out, restart=args.restart)
    except (UnsupportedModelError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\ninterrupted; finished stages are checkpointed in {out}/checkpoints/ and a "
              "rerun of the same command resumes after them", file=sys.stderr)
        return 130
    except OSError as exc:  # e.g. a checkpoint could not be written (the folder changed since)
        print(f"error: {_os_error(exc)}; the stages finished before are checkpointed in "
              f"{out}/checkpoints/", file=sys.stderr)
        return 2
    try:
        write_results(run, out)
    except KeyboardInterrupt:  # design.json goes last: the folder has none of this run
        print(f"\ninterrupted while writing the results; the stages are checkpointed in "
              f"{out}/checkpoints/ and a rerun of the same command writes the results folder "
              "without recomputing them", file=sys.stderr)
        return 130
    except OSError as exc:
        print(f"error: writing the results: {_os_error(exc)}; {out} has no design.json of "
              f"this run. The stages are checkpointed in {out}/checkpoints/: rerun the same "
              "command once the folder is writable, and it writes the results without "
              "recomputing them", file=sys.stderr)
        return 2
    say()
    for st in run.stages:
        r = st.result
        how = (" (restored from checkpoint)" if st.restored
               else f"; build {st.build_seconds:.2f} s")
        (say if r.success else print)(f"[{st.name}] {r.summary()}{how}, stage "
                                      f"{st.seconds:.1f} s")  # -q too, if it failed
        if st.name == "locations":
            status = getattr(st.details, "status", "")
            if status and status != "converged":  # e.g. which round was kept, and why
                say(f"[{st.name}] {status}")
        elif st.name == "materials":  # which layout won, and what ended the continuation
            det = st.details
            say(f"[{st.name}] layout from {getattr(det, 'chosen', '') or '?'}"
                + (f"; {det.stopped}" if getattr(det, "stopped", "") else ""))
    names = [st.name for st in run.stages]
    say(f"\n{'pose':<14}" + "".join(f"{n:>24}" for n in names)
        + f"   max/mean error [{model.unit}], size {model.size:.4g}")
    for i, pose in enumerate(model.pose_names):
        cells = "".join(f"{st.errors[i]['max']:>12.4g}/{st.errors[i]['mean']:<11.4g}"
                        for st in run.stages)
        say(f"{pose:<14}{cells}")
    for st in run.stages:
        rs = st.resim
        unstable = [p["pose"] for p in rs.get("poses", ()) if p.get("stable") is False]
        (say if rs["ok"] else print)(
            f"re-simulation [{st.name}]: max distance to the optimizer's poses "
            f"{rs['max_distance']:.3g} {model.unit} ({rs['relative']:.2e} of size)"
            + (f"; unstable equilibrium: {', '.join(unstable)}" if unstable else "")
            + f"{'' if rs['ok'] else ' FAILED'}")
    print(f"total {run.seconds:.1f} s; results written to {out}/")
    final = run.stages[-1]
    if not run.ok and final.result.success and final.resim["ok"]:
        # Exit status 1 although the design written is sound: say which stage failed.
        resim = [st.name for st in run.stages[:-1] if not st.resim["ok"]]
        solve = [st.name for st in run.stages[:-1] if not st.result.success]
        why = " and ".join(
            [f"{', '.join(resim)} failed {'its' if len(resim) == 1 else 'their'} "
             "re-simulation"] * bool(resim)
            + [f"{', '.join(solve)} did not converge"] * bool(solve))
        n = len(set(resim) | set(solve))
        print(f"exit status 1: the earlier stage{'s' if n > 1 else ''} {why}, but the final "
              f"stage ({final.name}) converged and re-simulated fine: its design is the one "
              "written")
    return 0 if run.ok else 1


def _simulate_design(model, result_dir) -> int:
    """``simulate --design``: the final stage of a finished design, forward-simulated under
    this model's settings (e.g. ``--set gravity.acceleration=...``), against its targets."""
    import numpy as np

    from .fem import FemModel
    from .pipeline import _stability, final_checkpoint, pose_errors, resimulate

    try:
        rec = final_checkpoint(result_dir, model.name)
    except (OSError, ValueError) as exc:
        print(f"error: --design {result_dir}: {exc}", file=sys.stderr)
        return 2
    want = (model.n_poses, model.mesh.n_vertices, model.mesh.dim)
    if rec.result.x.shape != want:
        print(f"error: --design {result_dir}: its design has poses of shape "
              f"{rec.result.x.shape}, this model {want}: another model's results?",
              file=sys.stderr)
        return 2
    fem = FemModel(model.mesh, model.soft, model.stiff, unit=model.unit,
                   thickness=model.thickness, gravity=model.gravity)
    xs: list = []
    rs = resimulate(fem, model, None, rec.result, rec.terms, rho=rec.rho, positions=xs)
    physics = ("gravity " + str(model.gravity.tolist()) + " m/s^2" if model.gravity is not None
               else "no gravity")
    print(f"{model.name}: the {rec.name} design of {result_dir}, forward-simulated with "
          f"{physics}")
    print(f"{'pose':<14}{'designed':>24}{'simulated':>24}   max/mean error [{model.unit}]"
          f"; moved [{model.unit}]; the simulated state's stability")
    # Errors of every pose at once (each against its own target); a failed pose's slot holds
    # the design's positions and is not printed.
    errs = pose_errors(model, np.asarray([rec.result.x[i] if x is None else x
                                          for i, x in enumerate(xs)]))
    status = 0
    for i, pose in enumerate(model.pose_names):
        e0, e1 = rec.errors[i], errs[i]
        if xs[i] is None:
            print(f"{pose:<14}{e0['max']:>12.4g}/{e0['mean']:<11.4g}{'FAILED':>24}   "
                  f"{rs['poses'][i].get('error', '')}")
            status = 1
            continue
        # The simulated state, actuator points held (the design's own pose is in resim's
        # record): a fabricated character keeps only a stable equilibrium.
        st = _stability(fem, rec.terms, rec.result.values, model.n_poses, i, xs[i], rec.rho)
        if st is None:
            stab = "stability unknown"
        elif st.stable:
            stab = "stable"
        else:
            stab = (f"UNSTABLE (lowest stiffness eigenvalue {st.lowest_eigenvalue:.3g} "
                    f"N/{model.unit})")
            status = 1
        print(f"{pose:<14}{e0['max']:>12.4g}/{e0['mean']:<11.4g}{e1['max']:>12.4g}/"
              f"{e1['mean']:<11.4g}   {rs['poses'][i]['distance']:.4g}   {stab}")
    return status


def _cmd_simulate(args) -> int:
    """Forward simulation of a model with its target poses' pins/clamps held in place, or
    (``--design RESULT_DIR``) of a finished design under the model's settings."""
    import numpy as np

    from .fem import FemModel
    from .forward import ForwardSolveError, Loading, simulate

    model = _load(args)
    if model is None:
        return 2
    if args.design is not None:
        return _simulate_design(model, args.design)
    if model.full_targets is None:
        print("error: simulate needs poses given for every rest vertex", file=sys.stderr)
        return 2
    if model.actuator_kind == "string":
        print("error: simulate holds a model's pin or clamp vertices at the targets; strings "
              "pull through a ring and hold no vertex (run `characterdesign design`, which "
              "re-simulates the string design)", file=sys.stderr)
        return 2
    held = (model.actuator_vertices if model.actuator_kind == "pin"
            else np.concatenate(model.clamp_groups))
    if held is None:
        print("error: simulate holds user-selected actuator vertices at the targets; this "
              "model lets stage 1 choose its actuators ([actuators].count): give them as "
              "[actuators].vertices in model.toml instead of count, or run `characterdesign "
              "design`", file=sys.stderr)
        return 2
    # A fixed base ([actuators].fixed_boxes) stays at rest, as in the design problem.
    base = (np.setdiff1d(np.concatenate(model.fixed_groups), held) if model.fixed_groups
            else np.zeros(0, np.int64))
    fem = FemModel(model.mesh, model.soft, model.stiff, unit=model.unit,
                   thickness=model.thickness, gravity=model.gravity)
    status = 0
    for i, name in enumerate(model.pose_names):
        try:
            r = simulate(fem, Loading(
                prescribed_vertices=np.concatenate([held, base]),
                prescribed_positions=np.vstack([model.full_targets[i][held],
                                                model.mesh.vertices[base]])))
        except ForwardSolveError as exc:
            print(f"{name}: {exc}")
            status = 1
            continue
        err = np.linalg.norm(r.x - model.full_targets[i], axis=1)
        print(f"{name}: {r.iterations} Newton iterations, {r.load_steps} load steps, residual "
              f"{r.residual:.2e} N; distance to target max {err.max():.4g} mean "
              f"{err.mean():.4g} {model.unit}")
    return status


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="characterdesign",
                                description="Computational design of actuated deformable "
                                            "characters (Skouras et al. 2013).")
    p.add_argument("-v", "--verbose", action="count", default=0, help=VERBOSE_HELP)
    p.add_argument("-q", "--quiet", action="store_true", default=False, help=QUIET_HELP)
    sub = p.add_subparsers(dest="command", required=True)
    set_help = ("set a model.toml key for this run, e.g. --set stage3.k_smooth=0.1 or "
                "--set solver.name=alm (dotted: [table].key; repeatable; the value as TOML "
                "reads it, a bare word as a string). The checkpoints' keys include it.")
    v = sub.add_parser("validate", help="check a model folder")
    v.add_argument("model_dir")
    v.add_argument("--set", action="append", metavar="KEY=VALUE", help=set_help)
    v.set_defaults(func=_cmd_validate)
    d = sub.add_parser("design", help="optimize a model's actuation and write results")
    d.add_argument("model_dir")
    d.add_argument("--out", help="results folder (default results/MODEL)")
    d.add_argument("--solver", choices=list(PIPELINE_SOLVERS),
                   help="solver of stages 1 and 2 (default: their [stage1]/[stage2] "
                        "solver keys, else the model's [solver].name, else ipopt-gn; strings "
                        "use their string_solver keys, stage 3 [stage3].solver; both default "
                        "ipopt)")
    d.add_argument("--stages", help="comma-separated stages, of actuation (stage 1, or the "
                                    "user's layout), locations, materials; e.g. "
                                    "actuation,materials (default: the model's 'stages', "
                                    "else actuation)")
    d.add_argument("--set", action="append", metavar="KEY=VALUE", help=set_help)
    d.add_argument("--restart", action="store_true",
                   help="recompute every stage instead of resuming from the checkpoints in "
                        "the results folder")
    d.set_defaults(func=_cmd_design)
    s = sub.add_parser("simulate", help="forward-simulate a model with its actuated vertices "
                                        "held at the target positions, or a finished design "
                                        "(--design) under the model's settings")
    s.add_argument("model_dir")
    s.add_argument("--design", metavar="RESULT_DIR", default=None,
                   help="a results folder of `design` on this model: its final stage's "
                        "actuation forward-simulated with this model's settings (e.g. --set "
                        "gravity.acceleration=[0.0,-9.81] for a weightless design's sag), "
                        "its Table-1 errors beside the design's and whether each simulated "
                        "state is a stable equilibrium (exit status 1 if one is not, or a "
                        "pose failed)")
    s.add_argument("--set", action="append", metavar="KEY=VALUE", help=set_help)
    s.set_defaults(func=_cmd_simulate)
    try:
        from .hardware.cli import add_servo_parser
    except ImportError:  # dynamixel-sdk missing: the servo commands are optional
        pass
    else:
        add_servo_parser(sub)
    from .bench import add_bench_parser  # bench (solver comparison)

    add_bench_parser(sub)
    from .sweep import add_sweep_parsers  # sweep, sweep-plot (dask imported when run)

    add_sweep_parsers(sub)
    for sp in sub.choices.values():
        _verbosity_flags(sp)
    return p


VERBOSE_HELP = "more log output (-v: every step's log, -vv: debug)"
QUIET_HELP = ("less output: warnings only in the log (design: no progress lines or summary, "
              "only a failed stage's or re-simulation's line and the last line)")


def _verbosity_flags(parser: argparse.ArgumentParser) -> None:
    """-v/-q after a subcommand too (``characterdesign design MODEL -v``); given there they
    replace the top-level ones (``-vv design M -v`` is -v; SUPPRESS: absent unless given)."""
    names = {s for a in parser._actions for s in a.option_strings}
    if "-v" not in names:
        parser.add_argument("-v", "--verbose", action="count", default=argparse.SUPPRESS,
                            help=VERBOSE_HELP)
    if "-q" not in names:
        parser.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS,
                            help=QUIET_HELP)
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for sp in a.choices.values():
                _verbosity_flags(sp)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _setup_logging(-1 if args.quiet else args.verbose)
    if args.command == "servo":
        from .hardware.cli import run

        return run(args)
    return int(args.func(args))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
