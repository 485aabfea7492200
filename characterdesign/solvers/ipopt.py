"""IPOPT (through casadi ``nlpsol``) on a design problem, with the problem's exact sparse
Jacobian and either its exact Lagrangian Hessian or a Gauss-Newton Hessian."""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import numbers
import signal
import tempfile
import threading
import time
from pathlib import Path

import casadi as ca
import numpy as np

from .result import SolveResult

log = logging.getLogger(__name__)

__all__ = ["solve_ipopt", "solve_ipopt_gn_exact", "IPOPT_DEFAULTS", "DIVERGED_STATUS",
           "SWITCH_RESIDUAL", "SWITCH_MIN_ITERATIONS"]


# The status of a solve stopped by ``stop_diverged``.
DIVERGED_STATUS = "Stopped_Diverging"

# A solve that runs longer than this logs its iteration, objective and residual every
# PROGRESS_SECONDS (INFO), so the CLI's progress does not freeze during a long sub-solve.
PROGRESS_SECONDS = 10.0


class _IterationClock(ca.Callback):
    """IPOPT iteration callback: notes the wall time of every iteration (for the per-iteration
    history; IPOPT's own statistics have no per-iteration times) and logs progress every
    ``PROGRESS_SECONDS``."""

    def __init__(self, nx: int, ng: int, t0: float, stop_below=None, stop_diverged=None):
        ca.Callback.__init__(self)
        self.nx, self.ng, self.t0 = nx, ng, t0
        self.times: list[float] = []
        self.last_note = 0.0
        # (min_iterations, max_residual): stop IPOPT at the first iterate from
        # ``min_iterations`` on whose max |g| is below ``max_residual``.
        self.stop_below = stop_below
        # (iterations, residual): stop IPOPT once max |g| has been above ``residual`` for
        # ``iterations`` iterations in a row (``diverged_at``: that iteration).
        self.stop_diverged = stop_diverged
        self.above = 0
        self.diverged_at = None
        self.construct("iteration_clock", {})

    def get_n_in(self):
        return ca.nlpsol_n_out()

    def get_n_out(self):
        return 1

    def get_name_in(self, i):
        return ca.nlpsol_out(i)

    def get_name_out(self, i):
        return "ret"

    def get_sparsity_in(self, i):
        name = ca.nlpsol_out(i)
        if name == "f":
            return ca.Sparsity.scalar()
        if name in ("x", "lam_x"):
            return ca.Sparsity.dense(self.nx)
        if name in ("g", "lam_g"):
            return ca.Sparsity.dense(self.ng)
        return ca.Sparsity(0, 0)

    def eval(self, arg):
        now = time.perf_counter() - self.t0
        self.times.append(now)
        names = ca.nlpsol_out()

        def max_g():
            g = np.asarray(arg[names.index("g")]).ravel()
            return float(np.max(np.abs(g))) if g.size else 0.0

        k = len(self.times) - 1
        if now - self.last_note >= PROGRESS_SECONDS:  # a long solve shows that it moves
            self.last_note = now
            log.info("ipopt iteration %d: objective %.6g, max residual %.2e, %.0f s",
                     k, float(arg[names.index("f")]), max_g(), now,
                     extra={"progress": True})  # shown by the CLI at its default verbosity
        if self.stop_below is not None:
            min_iterations, max_residual = self.stop_below
            if k >= min_iterations and max_g() < max_residual:
                return [1]  # IPOPT stops: User_Requested_Stop
        if self.stop_diverged is not None:
            iterations, residual = self.stop_diverged
            self.above = self.above + 1 if not max_g() <= residual else 0  # NaN counts
            if self.above >= iterations:
                self.diverged_at = k
                return [1]
        return [0]

IPOPT_DEFAULTS = {
    "tol": 1e-9,
    "constr_viol_tol": 1e-9,
    "dual_inf_tol": 1e-9,
    "acceptable_iter": 0,
    "max_iter": 500,
    "mu_strategy": "adaptive",
    "linear_solver": "mumps",
    "mumps_pivot_order": 5,
    # MUMPS' workspace: 5 % above its estimate instead of IPOPT's 1000 %. When MUMPS reports
    # too little (INFO(1) -8/-9), IPOPT doubles the percentage (10, 20, 40 ... %) and
    # factorizes again, silently at print level 0; each solve starts at 5 % again. The
    # default's 11x workspace (~280 MB on questionmark3d's stage-3 KKT system) is above
    # glibc's largest mmap threshold (32 MB), so each factorization mapped it anew and
    # faulted its pages in: the same iterates, about 10-12 % less wall time (7 % on
    # grampolo3d's user layout, one run; studies/PERFORMANCE.md).
    "mumps_mem_percent": 5,
    "nlp_scaling_method": "none",
    "bound_relax_factor": 0.0,  # bounds hold exactly (tensions >= 0, 0 <= rho <= 1)
    "print_level": 0,
    "sb": "yes",
}


def solve_ipopt(problem, *, hessian: str = "exact", z0: np.ndarray | None = None,
                warm_start=None, tol: float | None = None, max_iter: int | None = None,
                options: dict | None = None, shift_always: bool = False,
                stop_diverged: tuple[int, float] | None = None,
                constr_tol: float | None = None, _stop_below=None) -> SolveResult:
    """Solve ``problem`` with IPOPT.

    Parameters
    ----------
    problem : DesignProblem
    hessian : ``"exact"`` (Lagrangian Hessian with constraint curvature) or
        ``"gauss-newton"`` (objective and regularizer curvature only).
    z0 : scaled initial point (default ``problem.z0``).
    warm_start : a previous SolveResult of a problem with the same variables: its point and
        multipliers are used with IPOPT's warm-start options.
    tol : overall tolerance on the scaled NLP (stationarity and constraint violation).
    constr_tol : tolerance on the constraint violation alone (IPOPT's ``constr_viol_tol``;
        default ``tol``). IPOPT's overall ``tol`` bounds the violation too, so this can only
        tighten the test, not loosen it (unlike ALM's and L-BFGS-B's).
    max_iter : iteration limit.
    options : further IPOPT options (override the defaults and the warm-start settings). A
        setting that an argument also gives must have the argument's value: ``tol`` and
        ``options["tol"]``, ``constr_tol`` and ``options["constr_viol_tol"]``, ``max_iter``
        and ``options["max_iter"]`` (ValueError otherwise). ``options`` may set
        ``constr_viol_tol`` and ``dual_inf_tol`` next to ``tol``, as ``constr_tol`` does.
    shift_always : factorize only shifted KKT matrices (W + delta I, delta > 0: IPOPT's
        ``first_hessian_perturbation``, 1e-4, in the first shifted iteration of a solve, then
        the last iteration's shift times ``perturb_dec_fact``, 1/3 by default, raised when the
        inertia is wrong). IPOPT factorizes the unshifted matrix first in every
        iteration unless it has classified the Hessian as degenerate, which it does when that
        matrix is singular in its first three iterations; an indefinite Hessian (wrong inertia)
        then costs one wasted factorization per iteration. This option appends one free
        variable that appears in no function (zero row and column: the unshifted matrix is
        singular), so IPOPT makes that classification. Meant for problems whose exact Hessian
        is indefinite at most iterates (stage 3's rho-x coupling).
    stop_diverged : (iterations, residual): stop once the max scaled equilibrium residual
        has been above ``residual`` (or NaN) for ``iterations`` iterations in a row; the
        result is not a success and its status is :data:`DIVERGED_STATUS`. For solves
        warm-started next to a solution (stage 3's k_mat steps), where such a run means the
        iterates left it: on palmy2d a k_mat step stayed at residual 20-225 from iteration 40
        on, went through IPOPT's restoration phase, and from iteration ~90 its iterations
        took 10-30 s each (Hessian shifts up to 10^3.4); it was still running after 11
        minutes.

    Returns
    -------
    SolveResult
        ``iterations`` counts IPOPT's iterations; ``history`` is empty if IPOPT stopped
        before its first iterate (e.g. Invalid_Number_Detected at a start with an inverted
        element), and then ``objective`` and ``max_residual`` are evaluated at the returned
        point (``problem.objective``, ``problem.max_residual``; NaN where it has no finite
        value), as they are whenever IPOPT's final objective is not finite.

    Raises
    ------
    ValueError
        If IPOPT refuses an option: an unknown name or an invalid value (when it is set) or
        a setting it cannot use (status Invalid_Option, e.g. a ``linear_solver`` whose
        library this IPOPT cannot load; the message gives IPOPT's reason), or an option that
        conflicts with an argument (see ``options``).
    """
    if hessian not in ("exact", "gauss-newton"):
        raise ValueError(f"hessian must be 'exact' or 'gauss-newton', got {hessian!r}")
    _check_option_conflicts(options, tol=tol, constr_tol=constr_tol, max_iter=max_iter)
    fns = problem.functions
    zs, f, g = fns["symbols"]
    ipopt = dict(IPOPT_DEFAULTS)
    if tol is not None:
        ipopt.update(tol=tol, constr_viol_tol=tol, dual_inf_tol=tol)
    if constr_tol is not None:
        ipopt["constr_viol_tol"] = constr_tol
    if max_iter is not None:
        ipopt["max_iter"] = int(max_iter)
    args = {"lbx": problem.lbz, "ubx": problem.ubz, "lbg": 0.0, "ubg": 0.0}
    if warm_start is not None:
        args["x0"] = warm_start.z
        if warm_start.multipliers is not None:
            args["lam_g0"] = warm_start.multipliers
        if warm_start.bound_multipliers is not None:
            args["lam_x0"] = warm_start.bound_multipliers
        ipopt.update(warm_start_init_point="yes", warm_start_bound_push=1e-9,
                     warm_start_mult_bound_push=1e-9, mu_init=1e-6)
    else:
        args["x0"] = problem.z0 if z0 is None else z0
    if options:
        ipopt.update(options)
    hess = fns["ipopt_hess_lag"] if hessian == "exact" else fns["ipopt_hess_lag_gn"]
    grad_f, jac_g = fns["ipopt_grad_f"], fns["ipopt_jac_g"]
    n = problem.n_variables
    if shift_always:
        zs, f, g, grad_f, jac_g, hess = _with_free_variable(n, problem.n_constraints, fns,
                                                            grad_f, jac_g, hess)
        for key, pad in (("x0", 0.0), ("lam_x0", 0.0), ("lbx", -np.inf), ("ubx", np.inf)):
            if key in args:
                args[key] = np.append(np.asarray(args[key], dtype=float).ravel(), pad)
    opts = {
        "ipopt": ipopt,
        "print_time": False,
        "grad_f": grad_f,
        "jac_g": jac_g,
        "hess_lag": hess,
        "error_on_fail": False,
        "show_eval_warnings": False,
    }
    t0 = time.perf_counter()
    if stop_diverged is not None:
        its, res_ = stop_diverged
        if isinstance(its, bool) or not isinstance(its, numbers.Integral) or its < 1 \
                or not (isinstance(res_, numbers.Real) and res_ > 0):
            raise ValueError("stop_diverged must be (iterations >= 1, residual > 0), got "
                             f"{stop_diverged!r}")
    clock = _IterationClock(n + int(shift_always), problem.n_constraints, t0, _stop_below,
                            stop_diverged)
    opts["iteration_callback"] = clock
    solver = _nlpsol({"x": zs, "f": f, "g": g}, opts, options)
    with _interrupts_noted() as interrupted:
        sol = solver(**args)
    if interrupted:
        # casadi catches the KeyboardInterrupt of a Ctrl-C and ends IPOPT with a status
        # (NonIpopt_Exception_Thrown or User_Requested_Stop) as if the solve had failed; a
        # caller would then carry on (stage 3 retried the step) or checkpoint the stage.
        log.warning("ipopt: interrupted (signal %d) after %.1f s", interrupted[0],
                    time.perf_counter() - t0)
        raise KeyboardInterrupt("IPOPT solve interrupted")
    secs = time.perf_counter() - t0
    stats = solver.stats()
    if str(stats.get("return_status")) == "Invalid_Option":
        # IPOPT accepted the values when they were set but cannot use them (a linear solver
        # whose library it cannot load, ...): nothing was solved, and its statistics are
        # uninitialized (iter_count 560449664, objective NaN).
        raise ValueError(f"IPOPT refused its options (Invalid_Option): "
                         f"{_invalid_option_reason(ipopt)}; options given: {options or {}!r}")
    z_all = np.asarray(sol["x"]).ravel()
    z = z_all[:n]
    if shift_always and z_all[n] != 0.0:  # it appears nowhere: its steps must be 0
        log.warning("ipopt: the free variable of shift_always moved to %.3g", z_all[n])
    it = stats.get("iterations", {})
    history = []
    for k in range(len(it.get("obj", []))):
        # time: wall seconds since the start (nlpsol creation included) at the end of the
        # iteration; stationarity: IPOPT's dual infeasibility of the scaled NLP;
        # regularization: the Hessian shift delta of the iteration's KKT matrix (lg(rg)).
        history.append({"iteration": k,
                        "time": clock.times[k] if k < len(clock.times) else secs,
                        "objective": float(it["obj"][k]),
                        "residual": float(it["inf_pr"][k]),
                        "stationarity": float(it["inf_du"][k]),
                        "regularization": float(it["regularization_size"][k])
                        if k < len(it.get("regularization_size", [])) else float("nan")})
    name = "ipopt" if hessian == "exact" else "ipopt-gn"
    status = str(stats.get("return_status"))
    if clock.diverged_at is not None and status == "User_Requested_Stop":
        status = DIVERGED_STATUS
    objective = float(sol["f"])
    if not history or not math.isfinite(objective):
        # IPOPT stopped before its first iterate (its f is 0, not f(z0)) or has no finite
        # objective: the objective of the point returned, as the other solvers report it
        objective = _value_or_nan(problem.objective, z)
    # IPOPT's iter_count is not set when it stops before its first iterate (garbage, e.g.
    # 560449664): the history (iterations 0..k) bounds it.
    iterations = int(stats.get("iter_count", len(history) - 1)) if history else 0
    if not 0 <= iterations <= len(history) - 1:
        iterations = max(len(history) - 1, 0)
    res = SolveResult(
        solver=name, z=z, values=problem.unpack(z), objective=objective,
        distance=problem.distance_objective(z), max_residual=problem.max_residual(z),
        success=bool(stats.get("success", False)) and status != DIVERGED_STATUS,
        status=status,
        iterations=iterations, seconds=secs,
        factorizations=None, history=history,
        multipliers=np.asarray(sol["lam_g"]).ravel(),
        bound_multipliers=np.asarray(sol["lam_x"]).ravel()[:n])
    stopped = _stop_below is not None and res.status == "User_Requested_Stop"  # by design
    (log.info if res.success or stopped else log.warning)(res.summary())
    return res


# The settings that both an argument of solve_ipopt and its ``options`` can give.
_ARGUMENT_OPTIONS = (("tol", "tol"), ("constr_tol", "constr_viol_tol"),
                     ("max_iter", "max_iter"))


def _check_option_conflicts(options, **arguments) -> None:
    """Raise ValueError if ``options`` gives a setting that an argument gives too, with
    another value (``options`` used to win silently: tol=1e-3 with {"tol": 1e-12} ran at
    1e-12)."""
    if not options:
        return
    for arg, key in _ARGUMENT_OPTIONS:
        given = arguments.get(arg)
        if given is None or key not in options:
            continue
        value = options[key]
        try:
            same = float(value) == float(given)
        except (TypeError, ValueError):
            same = False
        if not same:
            raise ValueError(f"{arg}={given!r} and options[{key!r}]={value!r} give IPOPT's "
                             f"{key!r} two values; give it once")


def _value_or_nan(fn, z) -> float:
    """``fn(z)`` as a float, NaN if it cannot be evaluated there."""
    try:
        return float(fn(z))
    except Exception:  # noqa: BLE001  (e.g. casadi's evaluation error at an inverted element)
        return float("nan")


def _nlpsol(nlp: dict, opts: dict, options: dict | None):
    """casadi's IPOPT nlpsol; an option IPOPT refuses when it is set (an unknown name, a
    value out of range) is a ValueError naming it, not casadi's RuntimeError."""
    try:
        return ca.nlpsol("design", "ipopt", nlp, opts)
    except RuntimeError as exc:
        text = str(exc)
        if "No such IPOPT option" in text:
            reason = text.strip().splitlines()[-1].split(": ", 1)[-1]
        elif "Invalid options were detected" in text:
            reason = "an invalid value (IPOPT printed which, above)"
        else:
            raise
        raise ValueError(f"IPOPT refused its options: {reason}; options given: "
                         f"{options or {}!r}") from None


def _invalid_option_reason(ipopt: dict) -> str:
    """Why IPOPT ended a solve with Invalid_Option: its own message, read from the output
    file of a one-variable solve with the same IPOPT options (``print_level`` 0 shows
    nothing), or a generic hint if that gives none."""
    hint = ("an option IPOPT cannot use, e.g. a linear_solver whose library it cannot load "
            f"(linear_solver {ipopt.get('linear_solver')!r})")
    try:
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "ipopt.out"
            x = ca.MX.sym("x")  # min x^2 with the same IPOPT options
            ca.nlpsol("option_probe", "ipopt", {"x": x, "f": x * x},
                      {"ipopt": {**ipopt, "output_file": str(out), "file_print_level": 5,
                                 "print_level": 0},
                       "print_time": False, "error_on_fail": False})(x0=1.0)
            text = out.read_text() if out.is_file() else ""
    except Exception:  # noqa: BLE001  (the probe is a courtesy; the error stands without it)
        return hint
    reasons = [ln.split(":", 1)[1].strip() for ln in text.splitlines()
               if ln.strip().startswith("Exception message:")]
    return "; ".join(reasons) if reasons else hint


@contextlib.contextmanager
def _interrupts_noted():
    """Note a SIGINT (Ctrl-C) that arrives while casadi runs IPOPT: yields a list that gets
    the signal number. The previous handler still runs (by default it raises
    KeyboardInterrupt, which casadi catches to stop IPOPT). Outside the main thread, where
    Python delivers no signals, it notes nothing."""
    noted: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield noted
        return
    previous = signal.getsignal(signal.SIGINT)
    if previous is None or previous == signal.SIG_IGN:  # not Python's, or ignored: leave it
        yield noted
        return

    def note(signum, frame):
        noted.append(signum)
        if callable(previous):
            previous(signum, frame)
        else:  # SIG_DFL
            raise KeyboardInterrupt

    signal.signal(signal.SIGINT, note)
    try:
        yield noted
    finally:
        signal.signal(signal.SIGINT, previous)


def _with_free_variable(n: int, ng: int, fns: dict, grad_f, jac_g, hess):
    """The NLP with one more variable, appended, that appears in no function (see
    ``shift_always``): the symbols and the three derivative Functions, padded."""
    xe = ca.MX.sym("z_free", n + 1)
    p, sigma, lam = ca.MX.sym("p", 0), ca.MX.sym("sigma"), ca.MX.sym("lam", ng)
    x = xe[:n]
    f0, gr = grad_f(x, p)
    g0, J = jac_g(x, p)
    H = hess(x, p, sigma, lam)
    return (xe, fns["f"](x), fns["g"](x),
            # dense: IPOPT's gradient array is written nonzero by nonzero, so a structural zero
            # would leave the free variable's entry unset (it drifted to 1e22)
            ca.Function("nlp_grad_f", [xe, p], [f0, ca.densify(ca.vertcat(gr, ca.MX(1, 1)))]),
            ca.Function("nlp_jac_g", [xe, p], [g0, ca.horzcat(J, ca.MX(ng, 1))]),
            ca.Function("nlp_hess_l", [xe, p, sigma, lam], [ca.diagcat(H, ca.MX(1, 1))]))


# ipopt-gn-exact switches from Gauss-Newton to the exact Hessian at the first iterate, from
# SWITCH_MIN_ITERATIONS on, whose max scaled residual is below SWITCH_RESIDUAL. On grampolo3d
# (20.7k tets, 7 pins, direct solve) Gauss-Newton alone needed 244 iterations (227 s), its
# objective wandering between 0.089 and 0.112 for the last 150; with this rule it switched at
# iteration 74 (residual 9.6e-4) and the exact Hessian finished in 25 more: the same optimum
# (E_d 877.533) in 92 s. The exact Hessian from the start positions diverged (regularization
# 1e8 within 9 iterations).
SWITCH_RESIDUAL = 1e-3
SWITCH_MIN_ITERATIONS = 20


def _joined(name: str, parts: list[SolveResult], last: SolveResult) -> SolveResult:
    """One SolveResult for consecutive solves: ``last``'s point and status, summed counts,
    the histories concatenated (iterations and times continued)."""
    history, it0, t0 = [], 0, 0.0
    for k, r in enumerate(parts):
        for h in r.history:
            if k and h["iteration"] == 0:  # a later part starts where an earlier one ended
                continue
            history.append({**h, "iteration": h["iteration"] + it0, "time": h["time"] + t0})
        it0 += r.iterations
        t0 += r.seconds
    return dataclasses.replace(last, solver=name, iterations=sum(r.iterations for r in parts),
                               seconds=sum(r.seconds for r in parts), history=history)


def solve_ipopt_gn_exact(problem, *, z0: np.ndarray | None = None, warm_start=None,
                         tol: float | None = None, max_iter: int | None = None,
                         options: dict | None = None, shift_always: bool = False,
                         stop_diverged: tuple[int, float] | None = None,
                         constr_tol: float | None = None,
                         switch_residual: float = SWITCH_RESIDUAL,
                         switch_min_iterations: int = SWITCH_MIN_ITERATIONS) -> SolveResult:
    """IPOPT with the Gauss-Newton Hessian until near equilibrium, then the exact Hessian.

    Gauss-Newton is robust far from a solution (its Hessian is positive semidefinite) but
    converges slowly near one when targets are not reachable; the exact Hessian converges in
    a few iterations near a solution and can diverge far from it. The Gauss-Newton solve stops
    at the first iterate, from ``switch_min_iterations`` on, whose max scaled residual is below
    ``switch_residual`` (or converges before: then that is the result); the exact-Hessian
    solve is warm-started there. If it does not converge, Gauss-Newton resumes from the switch
    point. ``max_iter`` (default: IPOPT's, 500) is the iteration limit of the solves
    together: each later one gets what is left (none left: the result so far, not a
    success; after a failed exact solve, at the switch point). Each solve gets ``options``,
    ``shift_always`` and ``stop_diverged``
    (see :func:`solve_ipopt`; a Gauss-Newton solve it stops is the result); a
    ``max_wall_time`` in ``options`` holds for the solves together (each later one gets what
    is left of it, and a solve it cuts is the result, with IPOPT's status);
    the result's iterations, seconds and history cover all of them (solver name
    ``"ipopt-gn-exact"``; ``status`` is the last solve's). Options IPOPT refuses, or that
    conflict with an argument, raise ValueError as in :func:`solve_ipopt`.
    """
    name = "ipopt-gn-exact"
    _check_option_conflicts(options, tol=tol, constr_tol=constr_tol, max_iter=max_iter)
    kw = {"tol": tol, "max_iter": max_iter, "options": options, "shift_always": shift_always,
          "stop_diverged": stop_diverged, "constr_tol": constr_tol}
    budget = (options or {}).get("max_wall_time")
    t_start = time.perf_counter()

    total_iter = int(IPOPT_DEFAULTS["max_iter"] if max_iter is None else max_iter)
    if "max_iter" in (options or {}):
        total_iter = int(options["max_iter"])

    later_options = {k: v for k, v in (options or {}).items() if k != "max_iter"}

    def rest_of_budget(done: list) -> dict | None:
        """A later solve's arguments: the iterations (and wall time) left; None: none left."""
        left_it = total_iter - sum(r.iterations for r in done)
        if left_it <= 0:
            return None
        opts = dict(later_options)
        if budget is not None:
            opts["max_wall_time"] = max(float(budget) - (time.perf_counter() - t_start), 1e-3)
        return {**kw, "max_iter": left_it, "options": opts or None}

    def out_of_iterations(parts: list, point: SolveResult, note: str = "") -> SolveResult:
        last = dataclasses.replace(point, success=False,
                                   status="Maximum_Iterations_Exceeded" + note)
        log.warning("ipopt-gn-exact: its %d iterations are used up%s", total_iter, note)
        return _joined(name, parts, last)

    gn = solve_ipopt(problem, hessian="gauss-newton", z0=z0, warm_start=warm_start,
                     _stop_below=(int(switch_min_iterations), float(switch_residual)), **kw)
    if gn.status != "User_Requested_Stop":  # converged or failed before the switch
        return _joined(name, [gn], gn)
    log.info("ipopt-gn-exact: switching to the exact Hessian after %d Gauss-Newton iterations "
             "(max residual %.2e)", gn.iterations, gn.max_residual)
    left = rest_of_budget([gn])
    if left is None:
        return out_of_iterations([gn], gn)
    ex = solve_ipopt(problem, hessian="exact", warm_start=gn, **left)
    if ex.success or "WallTime" in ex.status:
        return _joined(name, [gn, ex], ex)
    left = rest_of_budget([gn, ex])
    if left is None:
        # the result is the point Gauss-Newton would have resumed from
        return out_of_iterations([gn, ex], gn, f" (the exact-Hessian solve did not converge: "
                                               f"{ex.status}; the result is the switch point)")
    log.warning("ipopt-gn-exact: the exact-Hessian solve did not converge (%s); Gauss-Newton "
                "resumes from the switch point", ex.status)
    rest = solve_ipopt(problem, hessian="gauss-newton", warm_start=gn, **left)
    return _joined(name, [gn, ex, rest], rest)
