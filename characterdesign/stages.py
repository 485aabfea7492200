"""Stage drivers. Stage 1 (paper section 4.3): choose the number and places of pin actuators by
group-sparse regularization of forces at a dense set of boundary candidates.

The driver solves a sequence of design problems over k_sparse: it brackets the admissible range
of actuator counts by factors of ``bracket_factor`` in k_sparse and then bisects in log k_sparse
(warm-starting every solve from the solved k nearest in log k), until the number of *active*
candidates lies in the user's range. A candidate is active when its group force norm
sqrt(sum_i ||q_j^i||^2) is at least ``active_threshold`` times the largest group norm (and above
10 x the last eps).

Forces enter eq. 7 relative to the FEM model's force scale F0. Each k_sparse is solved with a
decreasing smoothing eps (``eps_schedule``), each step warm-started from the previous one.
Between eps steps, candidates whose group norm is
still inside the smoothing zone (below ``prune_factor`` x eps x F0, where the smoothed penalty is
nearly quadratic and does not drive forces to zero) are switched off by bounds for the rest of
that k_sparse. Without pruning, the small-eps solve starts with hundreds of candidates on the
steep, concave part of eq. 7: on a 4,764-triangle character (294 candidates) one such solve took
IPOPT 500+ iterations (340 s) and ended in a worse local minimum (36 actives); with pruning the
whole stage took 19-32 s and selected the planted pins. Where every force is still inside the
zone (bar2d's forces are ~1e-2 F0), nothing is pruned and the next, 10x smaller eps separates
them: on bar2d the schedule (1e-2, 1e-4) took 63 s (283 iterations in one solve) for a 3-pin
layout with E_d 54 mm^2; (1e-2, 1e-3, 1e-4) took 8 s for 4 pins with E_d 1.4 mm^2. (A reference
force from a dense least-norm solve instead of F0 was tried too: faster on the swaying tower,
but it selected a wrong layout on the planted 3-pin bar, so it is not used.)

The selected layout is then *debiased*: re-solved with only the selected pins and no
regularizer, so the reported error is that of the chosen layout.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import numbers
import time
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from .actuators import ClampActuators, PinActuators, TargetDistance
from .fem import FemModel
from .problem import build_problem
from .regularizers import SparseForces
from .solvers import PIPELINE_SOLVERS, SOLVERS, solve
from .solvers.result import SolveResult

log = logging.getLogger(__name__)

__all__ = ["Stage1Config", "Stage1Result", "PathPoint", "initial_actuation", "select_candidates",
           "sparsity_path", "plot_sparsity_path", "Stage3Config", "Stage3Result",
           "material_optimization", "material_islands", "element_map", "interpolated_positions",
           "transferred_materials", "Stage2Config", "Stage2Result",
           "actuator_locations", "kernel_weight_matrix", "string_locations", "ring_anchor",
           "candidate_string_start", "strings_at_points", "strings_from_pins"]


def _check_field_types(cfg, solvers: dict) -> None:
    """ValueError naming the field of a stage-config dataclass whose value has the wrong type
    for its annotation (int, float, str, bool, each optionally ``| None``: a bool is not a
    number, NaN is refused), or whose solver field is not one of ``solvers`` (field ->
    allowed names). Run before the value checks, so that those see numbers."""
    for f in dataclasses.fields(cfg):
        kind = str(f.type).replace(" ", "")
        optional = kind.endswith("|None")
        kind = kind.removesuffix("|None")
        v = getattr(cfg, f.name)
        if v is None and optional:
            continue
        if kind == "int":
            ok = isinstance(v, numbers.Integral) and not isinstance(v, (bool, np.bool_))
            want = "an integer"
        elif kind == "float":
            ok = (isinstance(v, numbers.Real) and not isinstance(v, (bool, np.bool_))
                  and not np.isnan(v))
            want = "a number"
        elif kind == "bool":
            ok, want = isinstance(v, (bool, np.bool_)), "true or false"
        elif kind == "str":
            ok, want = isinstance(v, str), "a string"
        else:
            continue
        if not ok:
            raise ValueError(f"{type(cfg).__name__}.{f.name} must be {want}"
                             + (" or None" if optional else "") + f", got {v!r}")
    for name, allowed in solvers.items():
        if getattr(cfg, name) not in allowed:
            raise ValueError(f"{type(cfg).__name__}.{name} must be one of "
                             f"{', '.join(allowed)}, got {getattr(cfg, name)!r}")


@dataclass(frozen=True)
class Stage1Config:
    """Settings of stage 1 (initial actuation).

    Attributes
    ----------
    count : (min, max) admissible number of actuators.
    candidates : rest-mesh vertex indices of the candidates; None = boundary vertices.
    max_candidates : if there are more candidates, a farthest-point subsample of this size.
    k_init : first k_sparse (dimensionless: relative to E_d / L^2).
    bracket_factor : factor between k_sparse values while bracketing the range.
    max_solves : budget of k_sparse values.
    alpha : eq. 7's exponent (> 2).
    eps_schedule : regularizer smoothing values (relative to the force scale F0), solved in
        turn.
    prune_factor : after each eps step but the last, candidates with group norm below
        ``prune_factor`` x eps x F0 are switched off for the rest of this k_sparse (unless that
        is every candidate: then none is); 0 disables pruning.
    active_threshold : a candidate is active if its group norm is >= this x the largest.
    solver : ``"ipopt-gn"``, ``"ipopt"`` or ``"alm"``.
    string_solver : solver of string candidates: the sparse path's solves and the debias solve
        (the strings at the selected points, anchors and tensions free); the exact Hessian by
        default, as for stage 2's strings (Gauss-Newton drops the string direction's
        curvature). On toureiffel2d's path the exact Hessian reached the same optima as
        ipopt-gn, whose first two solves stopped at 500 iterations (115 and 38 iterations
        instead; stage 1 120.5 -> 75.0 s, the same design).
    """

    count: tuple
    candidates: np.ndarray | None = None
    max_candidates: int = 300
    k_init: float = 1e-3
    bracket_factor: float = 10.0
    max_solves: int = 16
    alpha: float = 4.0
    eps_schedule: tuple = (1e-2, 1e-3, 1e-4)
    prune_factor: float = 3.0
    active_threshold: float = 0.05
    solver: str = "ipopt-gn"
    string_solver: str = "ipopt"

    def __post_init__(self):
        _check_field_types(self, {"solver": PIPELINE_SOLVERS,
                                  "string_solver": PIPELINE_SOLVERS})
        c = tuple(int(v) for v in self.count)
        if len(c) != 2 or c[0] < 1 or c[0] > c[1]:
            raise ValueError(f"count must be (min, max) with 1 <= min <= max, got {self.count!r}")
        object.__setattr__(self, "count", c)
        if not self.k_init > 0 or not self.bracket_factor > 1:
            raise ValueError("k_init must be > 0 and bracket_factor > 1")
        if self.max_solves < 1 or self.max_candidates < 1:
            raise ValueError("max_solves and max_candidates must be >= 1")
        if not 0 < self.active_threshold < 1:
            raise ValueError(f"active_threshold must lie in (0, 1), got {self.active_threshold}")
        if not (isinstance(self.alpha, (int, float)) and self.alpha > 2):
            raise ValueError(f"alpha must be > 2 (eq. 6-7), got {self.alpha!r}")
        if not self.eps_schedule or any(not e > 0 for e in self.eps_schedule):
            raise ValueError("eps_schedule must be a non-empty sequence of positive numbers")
        if not (np.isfinite(self.prune_factor) and self.prune_factor >= 0):
            raise ValueError(f"prune_factor must be finite and >= 0, got {self.prune_factor!r}")


@dataclass(frozen=True, eq=False)
class PathPoint:
    """One solved k_sparse: active count, E_d [unit^2], regularized objective, solver status.

    ``result`` is the last eps step's solve (what the point's values are); ``iterations`` the
    solver iterations of all its eps steps and ``seconds`` their wall time [s] (problem
    builds included); None and NaN in a point of an older version.
    """

    k_sparse: float
    n_active: int
    active: np.ndarray
    distance: float
    objective: float
    success: bool
    group_norms: np.ndarray
    result: SolveResult = field(repr=False)
    iterations: int | None = None
    seconds: float = float("nan")


@dataclass(frozen=True, eq=False)
class Stage1Result:
    """Stage 1 outcome.

    Attributes
    ----------
    vertices : selected actuator vertices (rest-mesh indices).
    forces : (n_poses, n_a, d) debiased forces [N]; for strings the (n_poses, n_a) tensions.
    result : debiased SolveResult (positions and forces of the chosen layout).
    path : PathPoints sorted by k_sparse.
    candidates : the candidate vertices used.
    in_range : whether a k_sparse with an admissible count was found.
    status : text (says when the range was not met within the budget).
    seconds : wall time; n_solves : NLP solves (all eps steps and the debias solve).
    problem, pins : the debias problem and its actuator term (PinActuators, or for strings
        a SlidingStrings term with fixed locations).
    k_sparse : the selected path point's k_sparse (None in a result of an older version).
    """

    vertices: np.ndarray
    forces: np.ndarray
    result: SolveResult
    path: list
    candidates: np.ndarray
    in_range: bool
    status: str
    seconds: float
    n_solves: int
    problem: object = None
    pins: object = None
    k_sparse: float | None = None


def select_candidates(mesh, candidates=None, max_candidates: int = 300) -> np.ndarray:
    """Candidate vertices: the given ones or the boundary, farthest-point subsampled."""
    cand = mesh.boundary_vertices if candidates is None else np.asarray(candidates, np.int64)
    if cand.size == 0:
        raise ValueError("no candidate vertices")
    if cand.min() < 0 or cand.max() >= mesh.n_vertices:
        raise ValueError("candidate vertex indices out of range")
    if cand.size <= max_candidates:
        return np.unique(cand)
    P = mesh.vertices[cand]
    chosen = [0]
    dist = np.linalg.norm(P - P[0], axis=1)
    for _ in range(max_candidates - 1):
        k = int(np.argmax(dist))
        chosen.append(k)
        dist = np.minimum(dist, np.linalg.norm(P - P[k], axis=1))
    return np.unique(cand[chosen])


class _SparsityPath:
    """Solves the regularized problem for given k_sparse values, warm-starting each from the
    solved k nearest in log k, with the eps schedule of the config."""

    def __init__(self, fem, targets, tracked, cand, config, x_init, progress, other_terms=(),
                 ring=None):
        self.fem, self.cand, self.config = fem, cand, config
        self.other_terms = list(other_terms)
        # Candidates that a clamp holds (a fixed base): their forces act on rows the clamp
        # replaces, so they do nothing and are never selected.
        self.held = np.concatenate([np.concatenate(t.groups) for t in self.other_terms
                                    if isinstance(t, ClampActuators) and t.groups] or
                                   [np.zeros(0, np.int64)])
        self.x_init, self.progress = x_init, progress
        self.n_poses = targets.shape[0]
        self.ring = ring
        self.pins = self.candidates()
        self.distance = TargetDistance(targets, tracked)
        self.path: list[PathPoint] = []
        self.n_solves = 0

    def candidates(self, off=None):
        """The candidate actuator term: pins, or strings to the ring (``off``: held at 0)."""
        if self.ring is None:
            return PinActuators(self.cand, off=off)
        if not hasattr(self, "_string_start"):
            self._string_start = candidate_string_start(self.fem, self.cand, self.x_init,
                                                        self.ring, self.n_poses)
        from .sliding import CandidateStrings

        anchors, tens = self._string_start
        return CandidateStrings(self.cand, anchors, tens, centre=self.ring["centre"],
                                radius=self.ring["radius"], plane_normal=self.ring.get("normal"),
                                off=off)

    def note(self, msg: str) -> None:
        log.info(msg)
        if self.progress is not None:
            self.progress(msg)

    def _norms(self, res: SolveResult) -> np.ndarray:
        comps = getattr(self.pins, "components", self.fem.dim)
        q = res.values[self.pins.block].reshape(self.n_poses, self.cand.size, comps)
        return np.sqrt(np.sum(q**2, axis=(0, 2)))

    def solve(self, k: float) -> PathPoint:
        cfg, fem, cand = self.config, self.fem, self.cand
        smaller = [p for p in self.path if p.k_sparse < k]
        if smaller:
            # Path following: start from the nearest smaller k and keep its inactive
            # candidates off, so the active set can only shrink as k grows.
            base = max(smaller, key=lambda p: p.k_sparse)
            warm = base.result
            off = np.flatnonzero(~np.isin(cand, base.active))
        else:
            warm = (min(self.path, key=lambda p: abs(math.log(p.k_sparse / k))).result
                    if self.path else None)
            off = None
        off = np.zeros(cand.size, bool) if off is None else np.isin(np.arange(cand.size), off)
        res = None
        F0 = fem.force_scale
        t0, iterations = time.perf_counter(), 0
        for step, eps in enumerate(cfg.eps_schedule):
            pins = self.candidates(np.flatnonzero(off) if off.any() else None)
            reg = SparseForces(pins, k, alpha=cfg.alpha, eps=eps)
            prob = build_problem(fem, [self.distance, pins, reg, *self.other_terms],
                                 n_poses=self.n_poses, x_init=self.x_init)
            res = solve(prob, cfg.string_solver if self.ring is not None else cfg.solver,
                        warm_start=warm)
            self.n_solves += 1
            iterations += int(res.iterations)
            warm = res
            norms = self._norms(res)
            if step + 1 < len(cfg.eps_schedule):  # the last step's line follows below
                self.note(f"stage 1: k_sparse {k:.3g}, smoothing eps {eps:.3g}: "
                          f"{res.iterations} iterations, {int((~off).sum())} candidates on, "
                          f"E_d {res.distance:.4g}")
            else:
                log.debug("k_sparse %.3g eps %.3g: %d iterations, %d candidates on, E_d %.4g",
                          k, eps, res.iterations, int((~off).sum()), res.distance)
            if step + 1 < len(cfg.eps_schedule) and cfg.prune_factor > 0:
                small = norms < cfg.prune_factor * eps * F0
                if small.all():
                    # Normal for small forces (bar2d, toureiffel2d): the next, smaller eps
                    # separates them.
                    log.info("k_sparse %.3g: every candidate force is within the smoothing "
                             "zone of eps %.3g (largest group norm %.3g F0): nothing pruned",
                             k, eps, norms.max() / F0)
                else:
                    off |= small
        floor = 10.0 * cfg.eps_schedule[-1] * F0
        active = np.flatnonzero((norms >= cfg.active_threshold * norms.max()) & (norms > floor)
                                & ~np.isin(cand, self.held))
        pt = PathPoint(k_sparse=k, n_active=int(active.size), active=cand[active],
                       distance=res.distance, objective=res.objective, success=res.success,
                       group_norms=norms, result=res, iterations=iterations,
                       seconds=time.perf_counter() - t0)
        self.path.append(pt)
        self.note(f"stage 1: k_sparse {k:.3g}: {active.size} active actuators, "
                  f"E_d {res.distance:.4g} ({'converged' if res.success else res.status})")
        return pt


def sparsity_path(fem: FemModel, targets: np.ndarray, tracked, k_values, config: Stage1Config,
                  *, x_init: np.ndarray | None = None, other_terms=(),
                  ring: dict | None = None) -> list[PathPoint]:
    """The regularized solutions for the given k_sparse values (in the given order, each
    warm-started from the nearest solved one); the Fig. 3 sweep. With ``ring``, string
    candidates as in :func:`initial_actuation`."""
    cand = select_candidates(fem.mesh, config.candidates, config.max_candidates)
    sp_ = _SparsityPath(fem, targets, tracked, cand, config, x_init, None, other_terms, ring)
    for k in k_values:
        sp_.solve(float(k))
    return sorted(sp_.path, key=lambda p: p.k_sparse)


def initial_actuation(fem: FemModel, targets: np.ndarray, tracked, config: Stage1Config, *,
                      x_init: np.ndarray | None = None, progress=None,
                      other_terms=(), ring: dict | None = None) -> Stage1Result:
    """Stage 1: sparse actuator selection (eq. 7), then the debiased layout.

    With ``ring`` (a support ring: ``centre``, ``radius``, in 3D ``normal``) the candidates
    are strings, not pins: each candidate vertex pulls toward its own anchor on the ring with
    tensions >= 0 (:class:`~characterdesign.sliding.CandidateStrings`), eq. 7 groups a
    candidate's tensions over the poses, and the debiased layout is the selected strings
    (:func:`strings_at_points`: anchors and tensions free, attachment points fixed). So the
    stage-1 layout of a string model is one that strings can realize, and stage 2 starts from
    it. (Free pin forces are a relaxation strings may not reach: on toureiffel2d the pins'
    layout had a max error of 0.24 mm, the same places as strings 2.2 mm.)

    Parameters
    ----------
    fem : FemModel
    targets : (n_poses, k, d) target positions of the tracked points [unit].
    tracked : tracked points (vertex indices or embedding matrix), as for TargetDistance.
    config : Stage1Config.
    x_init : (n_poses, n, d) start positions (default: rest).
    progress : optional callable(str) told about each sub-solve.
    other_terms : further terms kept in every solve (e.g. a fixed base).

    Raises
    ------
    ValueError
        If the admissible range cannot be met at all (its minimum exceeds the candidates).
    """
    t0 = time.perf_counter()
    cand = select_candidates(fem.mesh, config.candidates, config.max_candidates)
    nmin, nmax = config.count
    if nmin > cand.size:
        raise ValueError(f"the admissible range {nmin}-{nmax} needs more actuators than the "
                         f"{cand.size} candidates")
    n_poses = targets.shape[0]
    sp_ = _SparsityPath(fem, targets, tracked, cand, config, x_init, progress, other_terms,
                        ring)
    path = sp_.path

    lo = hi = None  # lo: k with too many actuators; hi: k with too few
    k = config.k_init
    found = None
    for _ in range(config.max_solves):
        pt = sp_.solve(k)
        if nmin <= pt.n_active <= nmax:
            if pt.success:
                found = pt
                break
            # In range, but the solve did not converge: its active set is not a selection.
            # Another weight inside the bracket is tried (between k and the smallest weight
            # known to give too few, or half a bracket step up); the point stays a fallback.
            k = math.sqrt(k * hi) if hi is not None else k * math.sqrt(config.bracket_factor)
            continue
        if pt.n_active > nmax:
            lo = k if lo is None else max(lo, k)
        else:
            hi = k if hi is None else min(hi, k)
        if lo is not None and hi is not None:
            k = math.sqrt(lo * hi)
        elif hi is None:
            k = k * config.bracket_factor
        else:
            k = k / config.bracket_factor
    if found is None:
        # The closest count to the range among converged solves (a failed one only if none
        # converged), a layout with no actuator only if there is no other, then lowest E_d.
        def gap(p):
            return (p.n_active == 0, not p.success,
                    max(nmin - p.n_active, p.n_active - nmax, 0), p.distance)

        found = min(path, key=gap)
        hit = nmin <= found.n_active <= nmax  # then only by a solve that did not converge
        status = (f"range {nmin}-{nmax} {'met only by a solve that did not converge' if hit else 'not met'}"
                  f" within {config.max_solves} k_sparse values; "
                  f"{'taken' if hit else 'closest'}: {found.n_active} actuators at k_sparse "
                  f"{found.k_sparse:.3g}"
                  + ("" if found.success else f" (its solve did not converge: "
                     f"{found.result.status})"))
        log.warning(status)
    else:
        status = f"{found.n_active} actuators at k_sparse {found.k_sparse:.3g}"
    if found.n_active == 0:
        raise ValueError("stage 1 found no active actuator at any k_sparse; lower k_init")
    # Debias: only the selected actuators, no regularizer, warm-started from the sparse one.
    sel = found.active
    pick = np.searchsorted(cand, sel)
    if ring is not None:
        anchors, tens = sp_.pins.values_of(found.result.values, n_poses, fem.dim)
        prob, deb, pins_sel = strings_at_points(
            fem, targets, tracked, fem.mesh.vertices[sel], anchors[pick],
            np.maximum(tens[:, pick], 0.0), found.result.x, ring, solver=config.string_solver,
            other_terms=other_terms)
        forces = pins_sel.values_of(deb.values, n_poses, fem.dim)[2]
    else:
        q_all = found.result.values[sp_.pins.block].reshape(n_poses, cand.size, fem.dim)
        pins_sel = PinActuators(sel, init=q_all[:, pick])
        prob = build_problem(fem, [sp_.distance, pins_sel, *other_terms], n_poses=n_poses,
                             x_init=found.result.x,
                             block_init={k: v for k, v in found.result.values.items()
                                         if k != sp_.pins.block})
        deb = solve(prob, config.solver)
        forces = deb.values[pins_sel.block].reshape(n_poses, sel.size, fem.dim)
    n_solves = sp_.n_solves + 1
    sp_.note(f"stage 1 debiased: {sel.size} {'strings' if ring is not None else 'actuators'}, "
             f"E_d {deb.distance:.4g} ({'converged' if deb.success else deb.status})")
    if not deb.success:
        status += f"; the debias solve did not converge ({deb.status})"
    crowded = _crowded_pairs(fem.mesh, sel)
    if crowded:
        note = (f"actuators {crowded} lie within the default kernel radius h of each other (they "
                "act nearly as one point; another layout of this count may be better: try "
                "another [stage1].k_sparse path or give [actuators].vertices)")
        log.warning("stage 1: %s", note)
        status += f"; {note}"
    path.sort(key=lambda p: p.k_sparse)
    return Stage1Result(
        vertices=sel, forces=forces,
        result=deb, path=path, candidates=cand, in_range=nmin <= found.n_active <= nmax,
        status=status, seconds=time.perf_counter() - t0, n_solves=n_solves, problem=prob,
        pins=pins_sel, k_sparse=found.k_sparse)


def _crowded_pairs(mesh, vertices: np.ndarray, max_pairs: int = 5) -> str:
    """The pairs of ``vertices`` closer than the kernel radius h (2.5 mean boundary edges) at
    rest, as text ("" if none; at most ``max_pairs`` listed)."""
    from .sliding import support_radius

    v = np.asarray(vertices)
    if v.size < 2:
        return ""
    P = mesh.vertices[v]
    dist = np.linalg.norm(P[:, None] - P[None], axis=-1)
    i, j = np.nonzero(np.triu(dist < support_radius(mesh), k=1))
    if not i.size:
        return ""
    pairs = ", ".join(f"{int(v[a])}-{int(v[b])}" for a, b in zip(i[:max_pairs], j[:max_pairs]))
    return pairs + (f" and {i.size - max_pairs} more pairs" if i.size > max_pairs else "")


def candidate_string_start(fem: FemModel, vertices: np.ndarray, x_init, ring: dict,
                           n_poses: int):
    """Start anchors and tensions of string candidates at ``vertices``: each anchor where the
    vertex's outward rest normal meets the ring (eq. 14's preferred direction); each tension
    the pull component, toward that anchor, of the force that balances the internal force at
    the vertex in the start positions (clipped at 0). Returns ((n_c, d), (n_poses, n_c))."""
    mesh, d = fem.mesh, fem.dim
    X = mesh.vertices
    x0 = np.broadcast_to(X, (n_poses,) + X.shape) if x_init is None else np.asarray(x_init)
    N = mesh.vertex_normals
    anchors = np.array([ring_anchor(X[v], N[v], ring["centre"], ring["radius"],
                                    ring.get("normal")) for v in vertices]).reshape(-1, d)
    g = np.array([(fem.grad(x0[i]) - fem.body_force()).reshape(-1, d)[vertices]
                  for i in range(n_poses)])
    return anchors, _pull_tensions(anchors, x0[:, vertices], g)


def _pull_tensions(anchors: np.ndarray, points: np.ndarray, forces: np.ndarray) -> np.ndarray:
    """(n_poses, n) components of ``forces`` (n_poses, n, d) at ``points`` (n_poses, n, d)
    toward ``anchors`` (n, d), clipped at 0: what strings there can pull of them."""
    u = anchors[None] - points
    u /= np.maximum(np.linalg.norm(u, axis=2, keepdims=True), 1e-300)
    return np.maximum(np.sum(forces * u, axis=2), 0.0)


def strings_from_pins(W, forces: np.ndarray, x: np.ndarray, ring: dict):
    """Start anchors and tensions of strings at pin places (weights ``W`` (n_a, n), forces
    (n_poses, n_a, d), positions x (n_poses, n, d)): each anchor where the pin's largest
    force, from its deformed point, meets the ring; tensions the force components toward that
    anchor (clipped at 0). Returns ((n_a, d), (n_poses, n_a))."""
    P = np.array([W @ xi for xi in x])  # (n_poses, n_a, d) deformed pin points
    _, na, d = forces.shape
    anchors = np.zeros((na, d))
    for j in range(na):
        i = int(np.argmax(np.linalg.norm(forces[:, j], axis=1)))
        anchors[j] = ring_anchor(P[i, j], forces[i, j], ring["centre"], ring["radius"],
                                 ring.get("normal"))
    return anchors, _pull_tensions(anchors, P, forces)


def strings_at_points(fem: FemModel, targets: np.ndarray, tracked, locations: np.ndarray,
                      anchors: np.ndarray, tensions: np.ndarray, x_init, ring: dict, *,
                      solver: str = "ipopt", other_terms=(), h: float | None = None,
                      k_dir: float = 1e-3, k_imls: float = 1e2, k_rep: float = 1.0,
                      eps_rep: float | None = None):
    """Strings attached at fixed rest ``locations`` (eq. 10 kernel weights), anchors on the
    ring and tensions >= 0 free: the design problem of a string layout, solved from the given
    anchors, tensions and positions. Returns (problem, result, SlidingStrings term)."""
    from .sliding import SlidingStrings

    term = SlidingStrings(locations, anchors, tensions, centre=ring["centre"],
                          radius=ring["radius"], plane_normal=ring.get("normal"), h=h,
                          k_imls=k_imls, k_rep=k_rep, eps_rep=eps_rep, k_dir=k_dir,
                          fixed_locations=True)
    prob = build_problem(fem, [TargetDistance(targets, tracked), term, *other_terms],
                         n_poses=targets.shape[0], x_init=x_init)
    res = solve(prob, solver)
    return prob, res, term.with_values(res.values, targets.shape[0], fem.dim)


def _candidate_forces(res: SolveResult, candidates: np.ndarray, mesh) -> np.ndarray:
    """(n_c, d) pose-1 force vectors of stage 1's candidates: pin forces, or for string
    candidates tension x the unit direction from the deformed vertex to the anchor."""
    v, nc, d = res.values, candidates.size, mesh.dim
    if "pin_forces" in v:
        return v["pin_forces"].reshape(-1, nc, d)[0]
    a = v["candidate_anchors"].reshape(nc, d)
    k = v["candidate_tensions"].reshape(-1, nc)[0]
    u = a - res.x[0][candidates]
    return k[:, None] * u / np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-300)


def plot_sparsity_path(mesh, stage1: Stage1Result, path_png, *, max_panels: int = 4) -> None:
    """A Fig. 3-like image: rest shape with the pose-1 force arrows of active candidates for
    several k_sparse values (2D models; 3D models are projected on x-y)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = stage1.path
    if len(pts) > max_panels:
        pts = [pts[i] for i in np.linspace(0, len(pts) - 1, max_panels).round().astype(int)]
    fig, axes = plt.subplots(1, len(pts), figsize=(4 * len(pts), 4), squeeze=False)
    V = mesh.vertices[:, :2]
    F = mesh.boundary_facets
    scale = 0.15 * mesh.bbox_size
    for ax, p in zip(axes[0], pts):
        for f in F:
            ax.plot(V[f[:2], 0], V[f[:2], 1], color="0.6", lw=0.6)
        q = _candidate_forces(p.result, stage1.candidates, mesh)
        qmax = np.linalg.norm(q, axis=1).max() or 1.0
        on = np.isin(stage1.candidates, p.active)
        c = V[stage1.candidates[on]]
        ax.plot(c[:, 0], c[:, 1], "o", color="C3", ms=4)
        ax.quiver(c[:, 0], c[:, 1], q[on, 0] / qmax * scale, q[on, 1] / qmax * scale,
                  angles="xy", scale_units="xy", scale=1, color="k", width=0.006)
        ax.set_title(f"k_sparse = {p.k_sparse:.2g}: {p.n_active} actuators")
        ax.set_aspect("equal")
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path_png, dpi=110)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------
# Stage 3: material optimization (paper section 4.5)


@dataclass(frozen=True)
class Stage3Config:
    """Settings of stage 3 (two-material layout).

    Attributes
    ----------
    k_soft, k_smooth : eq. 18 and eq. 17 weights (per element, relative to E_d / L^2).
    k_mat_rel : the first eq. 16 weight, relative to the continuous solution: R_mat of an
        all-gray layout (rho = 0.5) equals ``k_mat_rel`` times the continuous objective. Scale
        free: on coarse palmy2d an absolute first weight of 1e-2 was already 7x the objective,
        and every snapped layout of that path was worse than the homogeneous one.
        On questionmark3d the first three steps (k_mat 3.6e-3 to 3.2e-2) take 0 iterations
        (0.15-0.8 s each, measured when the k_mat problem was built at the first of them):
        R_mat's gradient, k_mat / m per element, stays below ``step_tol`` until k_mat is
        about 0.1.
    k_mat_init : an absolute first eq. 16 weight instead (None: use ``k_mat_rel``).
    k_mat_factor : growth of k_mat per outer step.
    max_outer : budget of k_mat steps (retries included); a path it ends before every
        weight is binary says so in ``Stage3Result.stopped``.
    max_retries : a failed k_mat step (not cut by the time budget) is solved again from the
        last usable step with half the log increment (k_mat = k_prev sqrt(k / k_prev)), at most
        this many times in a row, before the continuation ends.
    step_tol : stationarity tolerance of the continuous and k_mat solves (IPOPT's ``tol`` and
        ``dual_inf_tol``; equilibrium stays at the solver's tight default): they only lead
        the continuation, and the binary layout's final re-optimization uses the solver's
        default tolerance. None = the default for every solve.
    step_max_iter : iteration cap of the k_mat > 0 solves (None: the solver's limit; the
        continuous solve always has the solver's own limit). A step that reaches a cap or the
        solver's limit near an equilibrium (max scaled residual below 0.1) still leads the path;
        any other failed step is retried with a smaller increment (``max_retries``), and
        then ends the continuation (its point is not used). If even the
        continuous solve fails, the homogeneous start is kept with ``track_best``
        (``stopped`` says why; without it the stage raises RuntimeError). Off
        by default: on coarse palmy2d (268 triangles) a cap of 100 left the k_mat 4e-3 step
        at residual 1.2 (uncapped it converges in 129 iterations), which ended the path.
    continuous_max_iter : iteration cap of the continuous (k_mat = 0) solve (None: the
        solver's limit). The gray optimum only starts the continuation, and IPOPT approaches
        it slowly (regularized, gradient-like steps: on questionmark3d E_d fell 200 -> 3.6 in
        50 iterations, 2.5 in 100 and needed ~400 to converge); a capped solve leads the path
        under the same rule as a capped k_mat step.
    max_seconds : wall-time budget of the continuation [s] (None: none), counted from the
        end of the homogeneous start's solve (which is never cut). The continuous solve always
        runs (with at least 1 s); a step still running when the budget ends is cut (IPOPT's
        ``max_wall_time``, ALM's and L-BFGS-B's ``time_limit``), no further step
        starts, and the cut step's layout is snapped and competes. The snapped layouts'
        re-optimizations share the budget too: each gets what is left of it, but at least
        ``SNAP_BUDGET_SHARE`` (10 %) of it, and counts only if it converges (unless nothing
        converged). So the stage ends within about 1.2-1.3 budgets after the homogeneous start
        (plus the snaps' forward solves, :func:`equilibrium_start`); without ``track_best``
        the one snapped layout is re-solved without a cap. ``stopped`` says when the budget
        ended the continuation. Measured: questionmark3d with 60 s took 64-66 s (E_d 200.6 ->
        39-45; unbounded: 300-378 s, -> 15.2), when each snap still got a whole budget.
    snap_max_iter : iteration cap of each snapped layout's re-optimization (None or 0: the
        solver's limit; the homogeneous start, and without ``track_best`` the one snapped
        layout, are never capped); a snap that does not converge within it does not
        compete (unless nothing else converged). The snaps that won converged in a few dozen
        iterations; on wormeye2d a snap of a layout with a few gray elements left ended at
        E_d 1.3e5 and did not converge in 500 iterations (27 s), on palmy2d such snaps took
        minutes each.
    snap_patience : 0 (the default: off) or a count: with ``track_best``, end the
        continuation once this many new snapped layouts in a row were no better (in E_d),
        or their re-solves did not converge, than the best converged one before them;
        ``stopped`` says so (stop reason ``"patience"``), and the best layout competes as
        usual. Steps whose snapped layout was seen before do not count (on the planted bar
        of the tests, two such steps came before a re-solve of the same layout that was far
        better), nor do steps before the first converged snap (mean rho (1 - rho) still >=
        0.05, or the re-solve failed) and re-solves the time budget cut (the budget then
        ends the path). A heuristic, not the paper's scheme (k_mat grows until every weight
        is binary): a later step could still find a better layout, and the E_d it compares
        is the one ``error_gate`` and ``stable_only`` have not judged yet (the best snap may
        be turned away in the end, and the path then ends before layouts that would have
        competed). Measured on the bundled models: on grampolo3d's layout mesh the snaps went
        43.82, 43.36, 41.91, 43.56, then a layout seen before and the binary step (E_d
        45.29), and 1 ends the path after the 43.56 (59 of its 309 iterations not run, the
        same layout); on wormeye2d they went 9.225, 9.829, 9.93, 10.07, and on
        questionmark3d each snap was better than the last.
    binary_eps : stop increasing k_mat once rho (1 - rho) < binary_eps for every element.
    rho_init : initial material weight of every element (0 = soft).
    island_size : material regions of at most this many elements are reported as islands.
    interpolation : eq. 15's weight as a function of rho: ``"linear"`` (w = rho) or
        ``"geometric"`` (w = (c^rho - 1)/(c - 1), c the stiffness contrast: moduli log-uniform
        in rho). Identical for binary layouts; with contrasts of 1e3-1e4 (printed rubber vs
        rigid plastic) the linear weight makes every rho above ~0.01 nearly rigid, and the
        binarization then snaps the gray optimum to all-soft (see the stage-3 tests).
    track_best : snap the layout of every k_mat step to {0, 1} (once the mean rho (1 - rho) is
        below 0.05), re-optimize its actuation and keep the best binary layout seen, the
        homogeneous (all-soft) start included, so stage 3 never ends above the layout it
        started from (in E_d; a pose's max error can rise, as wormeye2d's pose 3 did; with
        ``stable_only`` unless the start is an unstable equilibrium). Off: only the last
        step is snapped (the paper's scheme).
    equilibrium_start : start each snapped layout's re-optimization from its equilibrium with
        the actuator points held where the step's solution has them
        (:func:`equilibrium_start`), instead of from the gray layout's positions.
    solver : solver name (the exact Hessian: the rho-x coupling lives in the constraint
        curvature, which Gauss-Newton drops; on questionmark3d ipopt-gn kept the equilibrium
        residual near 1 for 150 iterations).
    manifold : make every snapped layout fabricable before its actuation is re-optimized:
        relabel elements of one material that touch the rest of it only along an edge or at a
        vertex (:func:`characterdesign.export.manifold_layout`), so that the layout stage 3
        reports, and the errors it reports, are those of the part the exports describe. The
        FEM joins elements that share only an edge or a vertex there; a printed part (or a
        moulded inset) does not, and the continuation exploits such joints. On questionmark3d
        the winner without this step had E_d 23.26, and the export had to relabel 352 of its
        4,836 elements; re-solved with those labels it had E_d 200.2, the homogeneous
        layout's 200.6. False: optimize and report the snapped layout as it is.
    shift_always : every IPOPT solve of this stage (the continuation steps, and the
        re-solves of the homogeneous and the snapped layouts) factorizes only shifted KKT
        matrices (:func:`characterdesign.solvers.ipopt.solve_ipopt`'s ``shift_always``): the
        exact Hessian of the layout problem is indefinite at nearly every iterate, and IPOPT
        would first factorize the unshifted matrix every time, to find its inertia wrong.
        questionmark3d's continuous solve: 65 instead of 94 MUMPS factorizations in its first
        40 iterations (6.7 s against 10.0 s in the linear solver). The path changes with it:
        questionmark3d took 99.0 s instead of 137.8 s (452 against 458 iterations, E_d 31.98
        against 44.78), questionmark2d 3.8 s instead of 4.5 s (the same layout); wormeye2d's
        path grew from 434 to 1,000 iterations (a k_mat step failed after 500), so that
        model turns it off.
    shift_decrease : with ``shift_always``, each iteration first tries the last iteration's
        shift times this factor (IPOPT's ``perturb_dec_fact``; IPOPT's default 1/3), and a
        shift that is too small is raised eightfold and factorized again.
    error_gate : with ``track_best``, a snapped layout competes only if no pose's max or mean
        error is above the homogeneous start's (as stage 2's rounds are gated), so stage 3
        never worsens a pose. Lowest E_d alone let wormeye2d's pose 3 max error rise 0.518 ->
        0.593 mm while E_d fell 10.53 -> 8.39. The layouts it turns away are in
        ``Stage3Result.gated``. False: lowest E_d wins.
    stable_only : the lowest-E_d layout is kept only if each of its poses is a stable
        equilibrium (:func:`pose_stability`: the stiffness on the free dofs, actuator points
        held, positive definite); an unstable one is turned away (in ``Stage3Result.gated``)
        and the next one is checked, so a fabricated character stays in the poses it is
        reported in. Eq. 4 asks for equilibrium only: on a 4.3k-tet grampolo3d every
        step from k_mat 0.03 on was an unstable equilibrium (lowest eigenvalue -0.05 to
        -1.0). If no layout is stable, the lowest E_d wins as without it (logged, none
        listed). A layout whose stability is not known (an actuator kind
        :func:`pose_stability` does not know, a stiffness no shift made definite) is not
        turned away. The homogeneous start is checked like the others, so with it stage 3
        can end above the start's E_d when the start is unstable. Each usable k_mat step's
        state is checked too (``Stage3Result.steps``: where the path leaves the stable
        equilibria). False: no check.
    stability_bound : with ``stable_only``, keep the path on stable equilibria: when a
        step's state is an unstable equilibrium, the step is solved again from the step
        before with lambda_min(K) >= ``stability_margin`` for each unstable pose
        (:class:`~characterdesign.modes.EigenvalueBound`: the lowest eigenvalue of the
        stiffness, actuator points held, computed at every evaluation), and the bound stays
        for the later steps and the snapped layouts' re-solves. If a re-solve fails, the
        unstable step leads the path (logged, ``bound_failed`` in its record), and so it
        does if the re-solve's state is still unstable in a bounded pose; no more bounds are
        added then. The re-solve does not start once ``max_seconds`` has ended. IPOPT solvers
        and pins and clamps only (else it is off, logged). A path that stays stable is
        unchanged. Off by default: IPOPT converges slowly with the bound (its Hessian drops
        the eigenvector's derivative): on a 4.3k-tet grampolo3d the bounded re-solve of the
        first unstable step did not converge in 500 iterations (0.4 s each), so cap the steps
        (``step_max_iter``; 150 there). With it every step of that path was stable and the
        binary step reached E_d 49.76 against the homogeneous 73.05, but its manifold
        relabelling (11 elements) re-solved to 1,103 (``studies/stage3_bench.md``,
        session 29).
    stability_margin : the bound's margin relative to the mean diagonal of the stiffness
        (:attr:`characterdesign.forward.Stability.scale`), > 0.
    freeze_tol : 0 or None (the default: off; TOML has no None) or a tolerance: each k_mat
        step fixes the elements whose weight in the step before satisfied rho (1 - rho) <
        ``freeze_tol`` at the nearer bound (0 or 1; lower bound = upper bound, so the solver
        holds them there and IPOPT drops them from its KKT system). A fixed element stays
        binary, so the fixed set only grows; the elements still gray are optimized as before.
        A different path, not an approximation of the same one, and not better everywhere
        (``studies/stage3_bench.md``, session 15): with 1e-4, questionmark3d ended at E_d
        27.21 instead of 36.07 in about the same time, and with ``k_mat_factor`` 6 and
        ``k_mat_rel`` 4 (its model's settings) at 26.96 in 60.6-65.7 s against the defaults'
        81.6 s; wormeye2d found a layout below the homogeneous one (E_d 9.23 against 10.53,
        11 s against 31 s); questionmark2d ended at 5.64 instead of 2.92 (1,104 against 168
        iterations).
    diverge_iterations, diverge_residual : a k_mat step (IPOPT) whose max scaled
        equilibrium residual stays above ``diverge_residual`` for ``diverge_iterations``
        iterations in a row is stopped as failed (status ``Stopped_Diverging``), and the
        stage retries a smaller k_mat increment (while ``max_retries`` lasts) or ends the
        continuation, as for any failed step (None or 0: off; IPOPT solvers only, the ALM and
        L-BFGS-B have no such stop). A step starts next to the last one's solution; the
        steps of questionmark2d/3d and wormeye2d never triggered it (their paths are
        unchanged; at most 4.4 for one iteration, 0.21 held for 20), while palmy2d's k_mat
        4.04 step (with a 900 s budget) stayed at residual 20-225 from iteration 40 on,
        entered IPOPT's restoration phase and from iteration ~90 took 10-30 s per iteration.
    layout_edge_length_fac : None or 0 (the default: off) or fTetWild's relative edge length
        of a layout mesh, larger than ``[meshing] edge_length_fac`` (the pipeline's
        ``characterdesign design``, for models whose rest shape is a closed surface): the
        continuation runs on a coarser tetrahedralization of the same rest surface (the
        same targets, actuators and settings; pins are carried to their points projected
        onto its surface, clamps and the fixed base by their boxes), and its layout
        is transferred to the model's mesh (each element takes the material of the layout
        mesh's element that holds its centroid), made manifold and re-solved there
        (:func:`transferred_materials`); it competes with the homogeneous start on the
        model's mesh. For a fine mesh whose stage-3 iterations are slow: the bundled
        grampolo3d's 20.7k tets cost 2.2-2.7 s per iteration, and ~4k tets ~0.1 s.
    layout_model : "" (the default: none) or a model folder, relative to the model's (the
        pipeline's ``characterdesign design``): the continuation runs on that model's mesh
        and targets, a lower-resolution version of the same character (the same unit, pose
        names, actuator kind and boxes; checked), simulated with this model's materials,
        thickness and gravity, and its layout is transferred as with
        ``layout_edge_length_fac`` (give one of the two). Its own settings (stage tables,
        overrides) are not used: this model's are.
    layout_epsilon : fTetWild's relative envelope for the layout mesh (None: the model's
        ``[meshing] epsilon``).
    layout_cache : file name (in the model folder) of the layout mesh's cache, with a
        record of what it was made from as the model's own tetrahedra have
        (``[meshing] cache``); fTetWild is not deterministic, so commit both to make runs
        repeatable.
    """

    k_soft: float = 1e-5
    k_smooth: float = 1e-2
    k_mat_rel: float = 1.0
    k_mat_init: float | None = None
    k_mat_factor: float = 3.0
    max_outer: int = 20
    max_retries: int = 2
    step_tol: float | None = 1e-5
    step_max_iter: int | None = None
    continuous_max_iter: int | None = None
    max_seconds: float | None = None
    snap_max_iter: int | None = 100
    snap_patience: int = 0
    binary_eps: float = 1e-3
    rho_init: float = 0.5
    island_size: int = 4
    interpolation: str = "geometric"
    track_best: bool = True
    equilibrium_start: bool = True
    solver: str = "ipopt"
    manifold: bool = True
    shift_always: bool = True
    shift_decrease: float = 1.0 / 3.0
    error_gate: bool = True
    stable_only: bool = True
    stability_bound: bool = False
    stability_margin: float = 1e-6
    freeze_tol: float | None = None
    diverge_iterations: int | None = 20
    diverge_residual: float = 10.0
    layout_edge_length_fac: float | None = None
    layout_epsilon: float | None = None
    layout_cache: str = "stage3_tets.vtu"
    layout_model: str = ""

    def __post_init__(self):
        _check_field_types(self, {"solver": SOLVERS})
        from .fem import INTERPOLATIONS

        if self.interpolation not in INTERPOLATIONS:
            raise ValueError(f"interpolation must be one of {INTERPOLATIONS}")
        for name in ("k_soft", "k_smooth"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
        if self.k_mat_init is not None and not self.k_mat_init > 0:
            raise ValueError(f"k_mat_init must be None or > 0, got {self.k_mat_init!r}")
        if not (np.isfinite(self.k_mat_rel) and self.k_mat_rel > 0):
            raise ValueError(f"k_mat_rel must be > 0, got {self.k_mat_rel!r}")
        if not self.k_mat_factor > 1:
            raise ValueError(f"k_mat_factor must be > 1, got {self.k_mat_factor!r}")
        if not 0 < self.binary_eps < 0.25:
            raise ValueError(f"binary_eps must lie in (0, 0.25), got {self.binary_eps}")
        if not 0 <= self.rho_init <= 1:
            raise ValueError(f"rho_init must lie in [0, 1], got {self.rho_init}")
        if self.step_tol is not None and not (np.isfinite(self.step_tol) and self.step_tol > 0):
            raise ValueError(f"step_tol must be None or > 0, got {self.step_tol!r}")
        for name, low in (("step_max_iter", 1), ("continuous_max_iter", 1),
                          ("snap_max_iter", 0), ("diverge_iterations", 0),
                          ("snap_patience", 0)):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, numbers.Integral)
                                  or v < low):
                none = "" if name == "snap_patience" else "None or "
                raise ValueError(f"{name} must be {none}an integer >= {low}, got {v!r}")
        if self.max_seconds is not None and (isinstance(self.max_seconds, bool)
                                             or not isinstance(self.max_seconds, numbers.Real)
                                             or not np.isfinite(self.max_seconds)
                                             or not self.max_seconds > 0):
            raise ValueError(f"max_seconds must be None or > 0, got {self.max_seconds!r}")
        if not (isinstance(self.diverge_residual, numbers.Real)
                and not isinstance(self.diverge_residual, bool)
                and np.isfinite(self.diverge_residual) and self.diverge_residual > 0):
            raise ValueError(f"diverge_residual must be > 0, got {self.diverge_residual!r}")
        if self.max_outer < 1:
            raise ValueError(f"max_outer must be >= 1, got {self.max_outer!r}")
        if self.snap_patience and not self.track_best:
            raise ValueError("snap_patience needs track_best (it compares the k_mat steps' "
                             "snapped layouts, which only track_best re-solves)")
        if (isinstance(self.stability_margin, bool)
                or not isinstance(self.stability_margin, numbers.Real)
                or not (np.isfinite(self.stability_margin) and self.stability_margin > 0)):
            raise ValueError(f"stability_margin must be a number > 0, got "
                             f"{self.stability_margin!r}")
        if self.island_size < 0:
            raise ValueError(f"island_size must be >= 0, got {self.island_size!r}")
        if (isinstance(self.max_retries, bool) or not isinstance(self.max_retries, numbers.Integral)
                or self.max_retries < 0):
            raise ValueError(f"max_retries must be an integer >= 0, got {self.max_retries!r}")
        if not (isinstance(self.shift_decrease, numbers.Real)
                and 0 < self.shift_decrease < 1):
            raise ValueError(f"shift_decrease must lie in (0, 1), got {self.shift_decrease!r}")
        if self.freeze_tol is not None and (
                isinstance(self.freeze_tol, bool) or not isinstance(self.freeze_tol, numbers.Real)
                or not 0 <= self.freeze_tol < 0.25):
            raise ValueError(f"freeze_tol must be None or lie in [0, 0.25) (0: off), got "
                             f"{self.freeze_tol!r}")
        for name in ("layout_edge_length_fac", "layout_epsilon"):
            v = getattr(self, name)
            if v is not None and not (np.isfinite(v) and 0 <= v < 1):
                raise ValueError(f"{name} must be None or lie in [0, 1) (relative to the "
                                 f"bounding-box diagonal), got {v!r}")
        if self.layout_epsilon == 0:
            raise ValueError("layout_epsilon must be > 0 (None: the model's [meshing] epsilon)")
        if self.layout_epsilon is not None and not self.layout_edge_length_fac:
            raise ValueError("layout_epsilon applies to layout_edge_length_fac's mesh, which "
                             "is off")
        lm = self.layout_model
        if lm and (lm != lm.strip() or lm.startswith(("/", "\\")) or ":" in lm):
            raise ValueError(f"layout_model must be a folder relative to the model's, got "
                             f"{lm!r}")
        if lm and self.layout_edge_length_fac:
            raise ValueError("give layout_model or layout_edge_length_fac, not both")
        c = self.layout_cache
        if (not c.endswith(".vtu") or c != c.strip() or "/" in c or "\\" in c
                or c in (".vtu", "..vtu")):
            raise ValueError(f"layout_cache must be a file name ending in .vtu (in the model "
                             f"folder), got {c!r}")
        for name in ("manifold", "error_gate", "shift_always", "track_best",
                     "equilibrium_start", "stable_only", "stability_bound"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ValueError(f"{name} must be true or false, got {getattr(self, name)!r}")


@dataclass(frozen=True, eq=False)
class Stage3Result:
    """Stage 3 outcome.

    Attributes
    ----------
    rho : (m,) final binary layout (0 soft, 1 stiff).
    rho_continuous : (m,) material weights of the continuation step the layout was snapped
        from (zeros when the homogeneous start was kept).
    result : SolveResult of the actuation re-optimized for the binary layout.
    problem : its DesignProblem (``fixed_rho = rho``).
    steps : per outer step: k_mat, max and mean rho (1 - rho), E_d, iterations, solver status,
        with ``track_best`` E_d of its snapped layout (``snapped_distance``), and with
        ``freeze_tol`` the number of weights the step held fixed (``fixed_elements``), and
        with ``stable_only`` (usable steps) whether each pose of the step's state is a stable
        equilibrium (``stable``) and the lowest stiffness eigenvalue over the poses
        (``lowest_eigenvalue`` [N / unit]); with ``stability_bound``, the poses whose lowest
        eigenvalue the step's problem bounded (``bounded_poses``, 1-based), the unstable
        solutions it replaced (``unstable_solutions``: E_d, lowest eigenvalue, iterations) and
        why a re-solve with a new bound was not used (``bound_failed``).
    bounded_poses : the poses (1-based) whose lowest stiffness eigenvalue the continuation
        bounded (``Stage3Config.stability_bound``).
    layout_mesh : None, or with ``Stage3Config.layout_model`` or ``layout_edge_length_fac``
        (the continuation on a layout mesh, :func:`transferred_materials`; ``steps`` are then
        its steps, and ``seconds``, ``total_iterations`` and ``n_solves`` count its
        continuation and the re-solves here, not the layout model's loading and its
        homogeneous solve): its ``elements`` and ``vertices``, its own result (``chosen``,
        ``distance``, ``homogeneous_distance``, ``stiff_elements``, ``relabelled``,
        ``seconds``), how many of the model's elements have their centroid outside it
        (``outside_centroids``; they take the nearest element's material), the transferred
        layout's re-solve (``distance``, ``status``, ``iterations``, ``stiff_elements``,
        ``relabelled`` under ``transferred``; None if there was none) and, if it gave no
        layout, why (``failed``).
    binary : whether rho (1 - rho) < binary_eps was reached before snapping.
    islands : list of (material, element indices) regions of at most ``island_size`` elements.
    chosen : where the layout comes from (``"k_mat step N"`` or ``"homogeneous start"``).
    start_distance : E_d of the homogeneous (all-soft) layout, actuation re-optimized.
    stopped : why the continuation ended early (a failed step, the time budget,
        ``max_outer`` steps before every weight was binary, or ``snap_patience``), else "".
    stop_reason : the same as a word: ``"budget"`` (``max_seconds`` ended or cut the
        continuation), ``"step_failed"``, ``"max_outer"``, ``"patience"``
        (``snap_patience``), or "" (not stopped early).
    relabelled : (r,) indices of the elements whose snapped label was changed to make the
        material shells manifold (``Stage3Config.manifold``); ``rho`` is the layout after it.
    gated : ((label, reason), ...) converged layouts that ``error_gate`` kept from competing,
        e.g. ``("k_mat step 6", "pose 3 max error 0.593 above the start's 0.518")``, and,
        with ``stable_only``, those of lower E_d than the kept one that had an unstable pose
        (none when no layout was stable).
    total_iterations, n_solves, seconds.
    """

    rho: np.ndarray
    rho_continuous: np.ndarray
    result: SolveResult
    problem: object
    steps: list
    binary: bool
    islands: list
    total_iterations: int
    n_solves: int
    seconds: float
    chosen: str = ""
    start_distance: float = float("nan")
    stopped: str = ""
    stop_reason: str = ""
    relabelled: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    gated: tuple = ()
    bounded_poses: tuple = ()
    layout_mesh: dict | None = None


# track_best snaps a step's layout only once most elements have chosen (mean rho (1 - rho)
# below this, i.e. rho within ~0.05 of 0 or 1 on average): snapping the all-gray continuous
# layout of coarse palmy2d gave E_d 1.3e5 and its re-optimization took half the stage's time.
_SNAP_MEAN = 0.05
# A continuation step stopped by ``step_max_iter`` (or the solver's iteration limit) still
# leads the path if its equilibrium rows
# (scaled by the force scale) are below this; its layout is re-solved exactly when snapped.
# The continuous solve on palmy2d (2,728 triangles, 3 poses) was at E_d 1.46 (homogeneous:
# 30.7) after 150 iterations, residual 0.05, and still not converged after 300.
_STEP_RESIDUAL = 0.1
# With ``max_seconds``, a snapped layout's re-solve gets what is left of the budget, but at
# least this share of it: the snaps after the continuation (of a step the budget cut, and of
# the last usable step) get a chance to converge, and the stage ends within about 1.2-1.3
# budgets (plus the snaps' forward solves and builds).
# Before, each snap got the whole budget again: palmy2d with 60 s took 70-148 s.
SNAP_BUDGET_SHARE = 0.1


def _at_iteration_limit(status: str) -> bool:
    """Whether a solve ended at its iteration limit: IPOPT's Maximum_Iterations_Exceeded, the
    ALM's "maximum ... iterations reached", L-BFGS-B's "TOTAL NO. OF ITERATIONS REACHED"."""
    return ("Maximum_Iterations" in status or "iterations reached" in status
            or "NO. OF ITERATIONS" in status.upper())


def _cut_by_time(status: str) -> bool:
    """Whether a solve ended at its wall-time budget (IPOPT's Maximum_WallTime_Exceeded,
    ALM's and L-BFGS-B's "time limit ... reached")."""
    return "WallTime" in status or status.startswith("time limit")


def material_islands(mesh, rho: np.ndarray, max_size: int) -> list[tuple[int, np.ndarray]]:
    """Connected regions (through shared facets) of one material with <= max_size elements."""
    from scipy.sparse.csgraph import connected_components

    out = []
    A = mesh.adjacency.tocsr()
    for mat in (0, 1):
        sel = np.flatnonzero(rho == mat)
        if sel.size == 0:
            continue
        n, lab = connected_components(A[sel][:, sel], directed=False)
        for c in range(n):
            members = sel[lab == c]
            if members.size <= max_size:
                out.append((mat, members))
    return out


def equilibrium_start(fem: FemModel, actuators: list, values: dict, x: np.ndarray,
                      rho: np.ndarray) -> tuple[np.ndarray, dict, int]:
    """Positions per pose at equilibrium for the layout ``rho``, with every actuator point held
    where ``x`` has it: pins at vertices and clamps prescribed, pins between vertices as held
    points (stage 2), strings as their loads (anchors and tensions from ``values``). The
    forward solve starts from ``x``, with the held points' reactions started at the forces
    that hold the body there: it finds the equilibrium nearest to it (with zero multipliers
    the first Newton solve held the points by the penalty alone and could leave for another
    equilibrium: 6.2 mm away on a 4.3k-tet grampolo3d, from a state that was already one).
    Energy descent usually ends at a stable equilibrium, but not from a state that already
    is an equilibrium of ``rho``, stable or not (Newton stops at once): see
    :func:`pose_stability`.

    The gray positions are not an equilibrium of a snapped layout (an element at rho = 0.3
    that snaps to 0 is ~10x softer with the geometric interpolation). Pin forces are replaced
    by the forces that hold the pins there (the reactions: for pins at vertices the internal
    force at those vertices, for pins between vertices the least-squares forces through their
    weights), so the re-optimization starts feasible. Poses whose forward solve fails keep
    ``x`` and their forces (logged). Returns the positions, the values with the pin forces
    replaced (a copy), and how many poses were solved.
    """
    from .forward import ForwardSolveError, simulate
    from .sliding import SlidingStrings

    mesh = fem.mesh
    n, d = mesh.n_vertices, mesh.dim
    n_poses = x.shape[0]
    out = np.array(x, dtype=float, copy=True)
    vals = {k: np.array(v, dtype=float, copy=True) for k, v in values.items()}
    for t in actuators:
        if not isinstance(t, (PinActuators, ClampActuators, SlidingStrings)):
            log.info("equilibrium start: %s is not supported; the positions stay",
                     type(t).__name__)
            return out, vals, 0
    pin_terms = [t for t in actuators if isinstance(t, PinActuators) and t.block in vals]
    solved = 0
    for i in range(n_poses):
        xi = out[i]
        loading = _holding_loading(fem, actuators, values, i, n_poses, xi, rho)
        try:
            out[i] = simulate(fem, loading, rho, x0=xi).x
        except (ForwardSolveError, ValueError) as exc:
            log.info("equilibrium start, pose %d: %s; its positions stay", i, exc)
            continue
        solved += 1
        for t in pin_terms:  # the forces that hold the pins there, for this layout
            q = vals[t.block].reshape(n_poses, t.n_pins(n), d)
            q[i] = t.balancing_forces(fem, out[i], rho)
            if t.off.size:
                q[i, t.off] = 0.0
    return out, vals, solved


def _holding_loading(fem: FemModel, actuators: list, values: dict, i: int, n_poses: int,
                     xi: np.ndarray, rho: np.ndarray):
    """Pose ``i``'s Loading with every actuator point held where ``xi`` has it: pins at
    vertices and clamps prescribed, pins between vertices as held points (their reactions
    started at the forces that hold the body at ``xi`` for ``rho``, so a forward solve from
    an equilibrium stays there: Loading.held_reactions), strings as their loads."""
    from .forward import Loading
    from .sliding import SlidingStrings

    n = fem.mesh.n_vertices
    pv, between = _held_parts(actuators)
    held = reactions = None
    if between is not None:
        W = between.weight_matrix(n)
        held = (W, W @ xi)
        reactions = between.balancing_forces(fem, xi, rho)
    strings = [ld for t in actuators if isinstance(t, SlidingStrings)
               for ld in t.string_loads(values, i, n_poses, fem.mesh)]
    return Loading(prescribed_vertices=pv, prescribed_positions=xi[pv] if pv.size else None,
                   strings=strings, held_points=held, held_reactions=reactions)


def pose_stability(fem: FemModel, actuators: list, values: dict, x: np.ndarray,
                   rho: np.ndarray) -> list:
    """Per pose, :func:`~characterdesign.forward.stability` of the positions ``x``
    (n_poses, n, d) held by the actuators as they are there (pins and clamps fixed, strings
    pulling with their tensions in ``values``). Empty for actuator terms it does not know
    (then nothing is known about stability)."""
    from .forward import stability
    from .sliding import SlidingStrings

    if not all(isinstance(t, (PinActuators, ClampActuators, SlidingStrings))
               for t in actuators):
        return []
    x = np.asarray(x, dtype=float)
    return [stability(fem, _holding_loading(fem, actuators, values, i, x.shape[0], x[i], rho),
                      x[i], rho) for i in range(x.shape[0])]


class _Candidate(NamedTuple):
    """A snapped layout that stage 3 re-solved: where it comes from, the binary layout (after
    the manifold relabelling), the continuous weights it was snapped from, its problem and
    result, and the elements the relabelling changed."""

    label: str
    rho: np.ndarray
    rho_continuous: np.ndarray
    problem: object
    result: SolveResult
    relabelled: np.ndarray


def material_optimization(fem: FemModel, targets: np.ndarray, tracked, actuators: list,
                          config: Stage3Config, *, x_init: np.ndarray | None = None,
                          start=None, progress=None) -> Stage3Result:
    """Stage 3: optimize a two-material layout for fixed actuators (eq. 15-18).

    ``start`` is the previous stage's SolveResult (same actuator terms, homogeneous soft
    material), if known: the homogeneous candidate is warm-started from it. A cold re-solve
    from its positions left the coarse questionmark3d at residual 170 after 500 iterations.

    ``actuators`` are the actuator terms of the previous stage (e.g. PinActuators with their
    forces as ``init``, ClampActuators with their motions); their actuation stays free. The
    continuous layout is solved first (k_mat = 0), then k_mat grows by ``k_mat_factor``
    (warm-started) until rho (1 - rho) < binary_eps everywhere, the budget ends, or a step
    fails (after its retries with smaller increments). Layouts are snapped to {0, 1}, made
    manifold (``config.manifold``) and the actuation re-optimized for them, so the reported
    result is a truly two-material character that can be fabricated as it is; with
    ``track_best`` every step's snapped layout and the homogeneous start compete, and the
    lowest E_d wins.
    """
    from .modes import EigenvalueBound, LowestEigenvalue, extend_warm_start, start_eigen_slacks
    from .regularizers import BinaryPenalty, MaterialWeights, SmoothMaterial, SoftMaterial

    t0 = time.perf_counter()
    fem = fem.with_interpolation(config.interpolation)
    n_poses, m = targets.shape[0], fem.mesh.n_cells
    dist = TargetDistance(targets, tracked)
    base = [dist, *actuators, MaterialWeights(config.rho_init),
            SoftMaterial(config.k_soft), SmoothMaterial(config.k_smooth)]
    counts = {"iterations": 0, "solves": 0}
    # config.stability_bound: pose -> (provider, margin, scale) of the poses bounded so far
    bounds: dict = {}
    held = (_held_structure(actuators, fem.mesh.n_vertices) if config.stability_bound
            else None)
    use_bound = (config.stable_only and config.stability_bound and held is not None
                 and config.solver.startswith("ipopt"))
    if config.stability_bound and not use_bound:
        log.warning("stage 3: stability_bound needs stable_only, an IPOPT solver and pins or "
                    "clamps only (not strings); it is off")

    def bound_terms() -> list:
        if not bounds:
            return []
        return [EigenvalueBound({i: b[0] for i, b in bounds.items()},
                                {i: b[1] for i, b in bounds.items()},
                                {i: b[2] for i, b in bounds.items()})]

    def note(msg):
        log.info(msg)
        if progress is not None:
            progress(msg)

    def fabricable(rho_bin):
        """The snapped layout made manifold (``config.manifold``), and the elements changed."""
        if not config.manifold or np.all(rho_bin == rho_bin[0]):  # one material: nothing
            return rho_bin, np.zeros(0, dtype=np.int64)              # to relabel
        from .export import manifold_layout

        lab, flips = manifold_layout(fem.mesh, rho_bin)
        return lab.astype(float), flips

    def run(prob, **kw):
        res = solve(prob, config.solver, **_with_shift(config, kw))
        counts["iterations"] += res.iterations
        counts["solves"] += 1
        return res

    def snapped(rho_bin, x, values, warm=None, cap=True):
        """The actuation re-optimized for a binary layout (default tolerance), from the
        layout's equilibrium near ``x`` (:func:`equilibrium_start`)."""
        if config.equilibrium_start and warm is None and x is not None and values:
            x, values, _ = equilibrium_start(fem, actuators, values, x, rho_bin)
        prob = build_problem(fem, [dist, *actuators, *bound_terms()], n_poses=n_poses,
                             x_init=x, fixed_rho=rho_bin, block_init=values)
        if warm is not None and (warm.z.size != prob.n_variables
                                 or warm.multipliers is None
                                 or warm.multipliers.size != prob.n_constraints):
            warm = None
        if warm is None and bounds:  # the slacks start at the eigenvalues there
            prob = dataclasses.replace(prob, z0=start_eigen_slacks(prob, prob.z0))
        kw = {}
        if cap:  # what is left of the budget, or 10 %
            kw = _snap_caps(config, None if config.max_seconds is None else
                            max(remaining(), SNAP_BUDGET_SHARE * config.max_seconds))
        return prob, run(prob, warm_start=warm, **kw)

    clock = {"start": time.perf_counter()}  # the continuation's budget clock

    def remaining() -> float:
        """Seconds of the budget left (at least 1: a solve always gets to start)."""
        return max(config.max_seconds - (time.perf_counter() - clock["start"]), 1.0)

    def step_options(k_mat):
        opts, kw = {}, {}
        cap = config.step_max_iter if k_mat > 0 else config.continuous_max_iter
        if config.solver.startswith("ipopt"):
            # MUMPS' automatic ordering factorized this KKT system (positions, rho and
            # multipliers) ~20 % faster than METIS (5, the default for actuation problems) on
            # questionmark3d, 25 iterations, 5.3-6.3 vs 6.9-8.0 s.
            opts["mumps_pivot_order"] = 7
            if config.step_tol is not None:
                opts.update(tol=config.step_tol, dual_inf_tol=config.step_tol)
            if cap is not None:
                opts["max_iter"] = int(cap)
            if config.max_seconds is not None:
                opts["max_wall_time"] = remaining()
            kw["options"] = opts
            if k_mat > 0 and config.diverge_iterations:  # None or 0: off
                kw["stop_diverged"] = (int(config.diverge_iterations),
                                       float(config.diverge_residual))
        else:
            if cap is not None:
                kw["max_iter"] = int(cap)
            if config.solver in ("lbfgsb", "alm") and config.max_seconds is not None:
                kw["time_limit"] = remaining()
        return kw

    candidates: list[_Candidate] = []
    seen = set()

    def consider(rho_bin, rho_c, x, values, label, warm=None, cap=True, start_distance=None):
        """Snap, re-solve and enter a layout. A layout seen before is skipped, unless
        ``start_distance`` (the E_d of a binary step's own solution, a near-solution of this
        layout) is clearly below (< 90 %) every earlier re-solve of it that converged: the
        re-solve is local, and from a binary step it can reach a better optimum of the same
        layout than from a gray step's snap (coarse grampolo3d, layouts not made manifold:
        E_d 43.2 against 4,495 for the same 113 stiff elements). The layout is made manifold
        (``config.manifold``) before it is keyed and re-solved."""
        rho_bin, flips = fabricable(rho_bin)
        key = rho_bin.astype(bool).tobytes()
        if key in seen:
            best_seen = min((c.result.distance for c in candidates
                             if c.result.success and c.rho.astype(bool).tobytes() == key),
                            default=np.inf)
            if start_distance is None or not start_distance < 0.9 * best_seen - 1e-12:
                return None
        seen.add(key)
        prob, res = snapped(rho_bin, x, values, warm, cap)
        if flips.size:
            label += (f", {flips.size} element{'s' if flips.size != 1 else ''} relabelled to "
                      "manifold shells")
        candidates.append(_Candidate(label, rho_bin, rho_c, prob, res, flips))
        return res

    if config.track_best:
        homog = consider(np.zeros(m), np.zeros(m), x_init, None, "homogeneous start",
                         warm=start, cap=False)  # the safety net: never capped
        note(f"stage 3: homogeneous start E_d {homog.distance:.4g}")
    clock["start"] = time.perf_counter()
    steps = []
    warm, warm_step, warm_k = None, -1, 0.0
    retries, ratio = 0, config.k_mat_factor  # failed-step retries; k_mat's growth this step
    binary = False
    stopped, stop_reason = "", ""
    unretried = ""  # a failed step's retry that max_outer left no step for
    # snap_patience: the lowest E_d of a converged snapped k_mat step, its step, and the
    # steps since whose new snapped layouts were no better.
    patience = {"best": np.inf, "step": None, "idle": []}
    k_mat = 0.0
    # The continuous problem and those of the k_mat steps differ only in k_mat: built once
    # (~0.5 s on questionmark3d) and bound to each step's k_mat (~0.04 s). The continuous
    # solve is the k_mat = 0 one: the values of one built without R_mat, and its Hessian
    # pattern too unless k_soft = k_smooth = 0 (then R_mat adds the rho diagonal).
    kmat_problem = None

    def step_problem():
        """The problem of the step at ``k_mat`` (built when ``kmat_problem`` is None: at the
        first step and after a new eigenvalue bound), with ``freeze_tol``'s fixed weights from
        ``warm``, and how many were fixed."""
        nonlocal kmat_problem
        if kmat_problem is None:
            kmat_problem = build_problem(
                fem, base + [BinaryPenalty(k_mat, parameter="k_mat")] + bound_terms(),
                n_poses=n_poses, x_init=x_init)
        p = kmat_problem.with_parameters(k_mat=k_mat)
        nfix = 0
        if k_mat > 0 and config.freeze_tol:  # None or 0: off
            p, nfix = _fix_binary(p, warm.values["rho"], config.freeze_tol)
        return p, nfix

    def usable_result(r):
        """Whether a step's solve leads the path: converged, or stopped by a cap or the budget
        near an equilibrium."""
        cap = config.step_max_iter if k_mat > 0 else config.continuous_max_iter
        capped = (_at_iteration_limit(r.status) or _cut_by_time(r.status)
                  or r.iterations >= (cap or np.inf))
        return r.success or (capped and r.max_residual < _STEP_RESIDUAL)

    for outer in range(config.max_outer + 1):
        if (outer > 0 and config.max_seconds is not None
                and time.perf_counter() - clock["start"] >= config.max_seconds):
            stopped = (f"the time budget ({config.max_seconds:g} s) ended the continuation "
                       f"after {outer} step(s)")
            stop_reason = "budget"
            note(f"stage 3: {stopped}")
            break
        prob, n_fixed = step_problem()
        if n_fixed:
            note(f"stage 3: k_mat {k_mat:.3g}: {n_fixed} of {m} material weights fixed at "
                 "their bounds")
        res = run(prob, warm_start=None if warm is None else extend_warm_start(warm, prob),
                  **step_options(k_mat))
        rho = res.values["rho"]
        bin_err = float(np.max(rho * (1 - rho)))
        usable = usable_result(res)
        step = {"k_mat": k_mat, **_step_record(res)}
        if k_mat > 0 and config.freeze_tol:
            step["fixed_elements"] = n_fixed
        steps.append(step)
        if bounds:
            step["bounded_poses"] = sorted(i + 1 for i in bounds)
        if not usable:
            if _cut_by_time(res.status) and np.all(np.isfinite(rho)):
                # Cut by the time budget off equilibrium: its layout still competes (its
                # snapped re-solve must converge to count), the path ends here.
                r = consider((rho >= 0.5).astype(float), rho, res.x, res.values,
                             f"k_mat step {outer} (cut)", cap=config.track_best)
                step["snapped_distance"] = r.distance if r is not None else None
                snap = ("its snapped layout was seen before" if r is None else
                        f"its snapped layout re-solved to E_d {r.distance:.4g}"
                        + ("" if r.success else f" ({r.status})"))
                stopped = (f"the time budget ({config.max_seconds:g} s) cut the k_mat "
                           f"{k_mat:.3g} step at max residual {res.max_residual:.2g}; {snap}; "
                           "the continuation ends")
                stop_reason = "budget"
            elif k_mat > 0 and retries < config.max_retries:
                # A smaller increment from the last usable step: half the log step.
                retries += 1
                base_k = warm_k if warm_k > 0 else k_mat / ratio
                ratio = math.sqrt(ratio)
                failed, k_mat = k_mat, base_k * ratio
                note(f"stage 3: the k_mat {failed:.3g} step failed ({res.status}, max residual "
                     f"{res.max_residual:.2g}); retrying from the step before with k_mat "
                     f"{k_mat:.3g} (retry {retries} of {config.max_retries})")
                unretried = (f"the k_mat {failed:.3g} step failed ({res.status}, max residual "
                             f"{res.max_residual:.2g}), and max_outer ({config.max_outer}) "
                             "left no step for its retry; the continuation stops at the step "
                             "before")
                continue
            else:
                stopped = (f"the k_mat {k_mat:.3g} step failed ({res.status}, max residual "
                           f"{res.max_residual:.2g})"
                           + (f" after {retries} smaller retries" if retries else "")
                           + "; the continuation stops at the step before")
                stop_reason = "step_failed"
            note(f"stage 3: {stopped}")
            break
        if config.stable_only:  # where the path leaves the stable equilibria, if it does
            stab = _safe_stability(fem, actuators, res.values, res.x, rho)
            while use_bound and stab:
                new = {i: st for i, st in enumerate(stab)
                       if not st.stable and i not in bounds and np.isfinite(st.lowest_eigenvalue)}
                if not new:
                    break
                if (config.max_seconds is not None
                        and time.perf_counter() - clock["start"] >= config.max_seconds):
                    note(f"stage 3: k_mat {k_mat:.3g}: the step's state is an unstable "
                         "equilibrium, and the time budget leaves no re-solve with the "
                         "eigenvalue bound")
                    break
                for i, st in new.items():
                    margin = config.stability_margin * st.scale
                    bounds[i] = (LowestEigenvalue(fem, *held), margin,
                                 max(abs(st.lowest_eigenvalue), 10.0 * margin))
                lowest = min(st.lowest_eigenvalue for st in new.values())
                kmat_problem = None  # rebuilt with the new rows
                prob, _ = step_problem()
                note(f"stage 3: k_mat {k_mat:.3g}: the step's state is an unstable equilibrium "
                     f"(E_d {res.distance:.4g}, lowest stiffness eigenvalue {lowest:.3g}); "
                     "solved again with its lowest eigenvalue bounded in pose"
                     f"{'s' if len(new) > 1 else ''} {', '.join(str(i + 1) for i in new)}")
                again = run(prob, warm_start=extend_warm_start(warm if warm is not None
                                                               else res, prob),
                            **step_options(k_mat))
                ok = usable_result(again)
                stab_again = (_safe_stability(fem, actuators, again.values, again.x,
                                              again.values["rho"]) if ok else [])
                still = [i + 1 for i in new if stab_again and not stab_again[i].stable]
                if not ok or still:
                    why = (f"failed ({again.status}, max residual {again.max_residual:.2g})"
                           if not ok else "ended unstable in pose"
                           f"{'s' if len(still) > 1 else ''} {', '.join(map(str, still))}")
                    note(f"stage 3: k_mat {k_mat:.3g}: the re-solve with the eigenvalue bound "
                         f"{why}; the unstable step leads the path, and no more bounds are "
                         "added")
                    step["bound_failed"] = why
                    for i in new:
                        del bounds[i]
                    kmat_problem = None
                    use_bound = False
                    break
                step.setdefault("unstable_solutions", []).append(
                    {"distance": res.distance, "lowest_eigenvalue": lowest,
                     "iterations": res.iterations})
                res, rho = again, again.values["rho"]
                bin_err = float(np.max(rho * (1 - rho)))
                step.update(_step_record(res))
                stab = stab_again
            if bounds:
                step["bounded_poses"] = sorted(i + 1 for i in bounds)
            if stab:
                step["stable"] = all(st.stable for st in stab)
                known = [st.lowest_eigenvalue for st in stab if np.isfinite(st.lowest_eigenvalue)]
                step["lowest_eigenvalue"] = min(known) if known else None
        warm, warm_step, warm_k = res, outer, k_mat
        unretried = ""
        done = k_mat > 0 and bin_err < config.binary_eps
        snap = None  # this step's snapped layout re-solve, if it was snapped (None: seen before)
        snapped_now = False
        if config.track_best and k_mat > 0 and step["mean_rho_1_minus_rho"] < _SNAP_MEAN:
            r = consider((rho >= 0.5).astype(float), rho, res.x, res.values,
                         f"k_mat step {outer}",
                         start_distance=res.distance if bin_err < config.binary_eps else None)
            step["snapped_distance"] = (r.distance if r is not None else None)
            snap, snapped_now = r, True
        note(f"stage 3: k_mat {k_mat:.3g}: max rho(1-rho) {bin_err:.2e}, E_d {res.distance:.4g}"
             + (f", snapped E_d {step['snapped_distance']:.4g}"
                if step.get("snapped_distance") is not None else "")
             + (f", unstable (lowest stiffness eigenvalue {_num(step['lowest_eigenvalue'])})"
                if step.get("stable") is False else "")
             + f", {res.iterations} iterations ({'converged' if res.success else res.status})")
        if done:
            binary = True
            break
        if snapped_now and config.snap_patience:
            if snap is None or _cut_by_time(snap.status):
                pass  # seen before, or the budget cut its re-solve (the budget ends the path)
            elif snap.success and snap.distance < patience["best"]:
                patience.update(best=snap.distance, step=outer, idle=[])
            elif patience["step"] is not None:  # a new layout: no better, or not converged
                patience["idle"].append(f"{outer}" + ("" if snap.success else
                                                      " (its re-solve did not converge)"))
            if len(patience["idle"]) >= config.snap_patience:
                idle = patience["idle"]
                stopped = ((f"the snapped layout of k_mat step {idle[0]} was" if len(idle) == 1
                            else "the snapped layouts of k_mat steps " + ", ".join(idle)
                            + " were")
                           + f" no better than k_mat step {patience['step']}'s (E_d "
                           f"{patience['best']:.4g}); the continuation ends (snap_patience "
                           f"{config.snap_patience})")
                stop_reason = "patience"
                note(f"stage 3: {stopped}")
                break
        retries, ratio = 0, config.k_mat_factor
        if k_mat == 0:
            if config.k_mat_init is not None:
                k_mat = config.k_mat_init
            else:  # R_mat of an all-gray layout = k_mat / 4 (objective units)
                k_mat = 4.0 * config.k_mat_rel * max(res.objective, 1e-12)
        else:
            k_mat *= config.k_mat_factor
    else:  # every outer step ran, none ended the loop (the last may await a retry)
        if unretried:
            stopped, stop_reason = unretried, "step_failed"
        else:
            stop_reason = "max_outer"
            last = float(np.max(warm.values["rho"] * (1 - warm.values["rho"])))
            stopped = (f"the continuation ended after max_outer ({config.max_outer}) k_mat "
                       f"steps, before every weight was binary (max rho(1-rho) {last:.3g} > "
                       f"binary_eps {config.binary_eps:g})")
        note(f"stage 3: {stopped}")
    if warm is None and not candidates:
        raise RuntimeError(f"stage 3: the continuous layout solve failed ({steps[0]['status']})")
    if warm is not None:  # the paper's scheme: snap the last usable step (if not seen yet)
        # Without track_best this is the only candidate: its re-solve is not capped.
        consider((warm.values["rho"] >= 0.5).astype(float), warm.values["rho"], warm.x,
                 warm.values, f"k_mat step {warm_step}", cap=config.track_best)
    pick, gated = _choose(candidates, homog if config.track_best else None, dist, fem,
                          actuators, config, note)
    chosen, rho_bin, rho_c, prob, final, flips = pick
    islands = material_islands(fem.mesh, rho_bin, config.island_size)
    start_d = homog.distance if config.track_best else float("nan")
    note(f"stage 3 binary layout ({chosen}): {int(rho_bin.sum())} of {m} elements stiff, "
         f"E_d {final.distance:.4g} (homogeneous {start_d:.4g}), {len(islands)} small islands")
    return Stage3Result(rho=rho_bin, rho_continuous=rho_c, result=final, problem=prob,
                        steps=steps, binary=binary, islands=islands,
                        total_iterations=counts["iterations"], n_solves=counts["solves"],
                        seconds=time.perf_counter() - t0, chosen=chosen,
                        start_distance=start_d, stopped=stopped, stop_reason=stop_reason,
                        relabelled=flips,
                        gated=tuple(gated),
                        bounded_poses=tuple(sorted(i + 1 for i in bounds)))


def _step_record(res: SolveResult) -> dict:
    """A k_mat step's record of its solve ``res``: how binary its weights are, E_d, the
    objective, iterations, status and the stiff fraction."""
    rho = res.values["rho"]
    return {"max_rho_1_minus_rho": float(np.max(rho * (1 - rho))),
            "mean_rho_1_minus_rho": float(np.mean(rho * (1 - rho))),
            "distance": res.distance, "objective": res.objective,
            "iterations": res.iterations, "status": res.status,
            "stiff_fraction": float(np.mean(rho > 0.5))}


def _with_shift(config: Stage3Config, kw: dict) -> dict:
    """``kw`` (solve()'s keyword arguments) with stage 3's ``shift_always`` for IPOPT (and
    ``shift_decrease`` as ``perturb_dec_fact``, added to its options)."""
    if config.solver.startswith("ipopt"):
        kw["shift_always"] = config.shift_always
        if config.shift_always:
            kw["options"] = {**(kw.get("options") or {}),
                             "perturb_dec_fact": float(config.shift_decrease)}
    return kw


def _snap_caps(config: Stage3Config, seconds: float | None) -> dict:
    """solve()'s keyword arguments capping a snapped layout's re-solve: ``snap_max_iter``
    iterations (None or 0: no cap) and ``seconds`` of wall time (None: none; the ALM and
    L-BFGS-B as ``time_limit``)."""
    kw, opts = {}, {}
    ipopt = config.solver.startswith("ipopt")
    if seconds is not None:
        if ipopt:
            opts["max_wall_time"] = seconds
        elif config.solver in ("lbfgsb", "alm"):
            kw["time_limit"] = seconds
    if config.snap_max_iter:
        if ipopt:
            opts["max_iter"] = int(config.snap_max_iter)
        else:
            kw["max_iter"] = int(config.snap_max_iter)
    if opts:
        kw["options"] = opts
    return kw


def _choose(candidates: list, homog, dist, fem, actuators, config, note):
    """The winning layout among re-solved ``candidates`` (:class:`_Candidate`), and the
    ``(label, reason)`` of those turned away: the converged ones (all, if none converged),
    with ``error_gate`` none with a pose's max or mean error above the homogeneous start's
    (``homog``, its SolveResult, or None), and with ``stable_only`` the one of lowest E_d
    that is a stable equilibrium in every pose (the lowest E_d if none is)."""
    ok = [c for c in candidates if c.result.success] or candidates
    gated = []
    if homog is not None and config.error_gate and homog.success:
        start_err = dist.pose_errors(homog.x)  # (n_poses, 2): max, mean
        kept = []
        for c in ok:
            why = "" if c.result is homog else _worse_pose(dist.pose_errors(c.result.x),
                                                            start_err)
            if why:
                gated.append((c.label, why))
                note(f"stage 3: {c.label} (E_d {c.result.distance:.4g}) does not compete: {why}")
            else:
                kept.append(c)
        ok = kept
    ok = sorted(ok, key=lambda c: c.result.distance)
    pick = ok[0]
    if config.stable_only:
        unstable = []
        for c in ok:
            why = _unstable_pose(_safe_stability(fem, actuators, c.result.values,
                                                 c.result.x, c.rho))
            if not why:
                pick = c
                break
            unstable.append((c.label, why))
        else:
            unstable = []  # none is stable: nothing is turned away
            note("stage 3: no layout is a stable equilibrium in every pose; the lowest E_d "
                 "is kept")
        for label, why in unstable:
            note(f"stage 3: {label} does not compete: {why}")
        gated += unstable
    return pick, gated


def element_map(layout_mesh, mesh) -> tuple[np.ndarray, int]:
    """For each element of ``mesh``, the element of ``layout_mesh`` (a mesh of the same shape,
    same dimension) that holds its centroid, or the nearest element for a centroid outside
    it; and how many centroids lay outside."""
    if layout_mesh.dim != mesh.dim:
        raise ValueError(f"the layout mesh is {layout_mesh.dim}D, the model's mesh "
                         f"{mesh.dim}D")
    cell, outside = _locate(layout_mesh, mesh.vertices[mesh.cells].mean(axis=1))
    return cell, int(outside.sum())


def _locate(mesh, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The element of ``mesh`` holding each point (the nearest element for a point outside
    it), and which points were outside."""
    import pyvista as pv

    def three(v):
        v = np.asarray(v, dtype=float)
        return v if v.shape[1] == 3 else np.column_stack([v, np.zeros(v.shape[0])])

    kind = pv.CellType.TETRA if mesh.dim == 3 else pv.CellType.TRIANGLE
    grid = pv.UnstructuredGrid({kind: np.asarray(mesh.cells)}, three(mesh.vertices))
    pts = three(points)
    cell = np.asarray(grid.find_containing_cell(pts), dtype=np.int64).reshape(-1)
    outside = cell < 0
    if outside.any():
        cell[outside] = np.asarray(grid.find_closest_cell(pts[outside]),
                                   dtype=np.int64).reshape(-1)
    return cell, outside


def interpolated_positions(layout_mesh, x: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(n_poses, k, d) positions of rest ``points`` (k, d) in the deformations ``x``
    (n_poses, n, d) of ``layout_mesh``: linear in the element holding each point (the
    nearest element's affine map extended for a point outside it)."""
    cell, _ = _locate(layout_mesh, points)
    X = layout_mesh.vertices[layout_mesh.cells[cell]]  # (k, d + 1, d)
    T = np.transpose(X[:, 1:] - X[:, :1], (0, 2, 1))
    lam = np.linalg.solve(T, (np.asarray(points, dtype=float) - X[:, 0])[..., None])[..., 0]
    w = np.column_stack([1.0 - lam.sum(axis=1), lam])  # (k, d + 1) barycentric
    return np.einsum("kj,pkjd->pkd", w, np.asarray(x, dtype=float)[:, layout_mesh.cells[cell]])


def transferred_materials(fem: FemModel, targets: np.ndarray, tracked, actuators: list,
                          config: Stage3Config, layout: Stage3Result | None, layout_mesh, *,
                          x_init: np.ndarray, start: SolveResult | None = None,
                          progress=None, why_none: str = "") -> Stage3Result:
    """Stage 3 on the model's mesh from a layout found on a layout mesh.

    ``layout`` is :func:`material_optimization`'s result on ``layout_mesh`` (a coarser mesh
    of the same shape, with the model's targets and actuators there; None: it failed,
    ``why_none`` says why, and only the homogeneous layout is left). Its binary layout is
    transferred (:func:`element_map`: each element takes the material of the layout mesh's
    element holding its centroid), made manifold (``config.manifold``) and the actuation
    re-optimized for it from its equilibrium near the layout mesh's state
    (:func:`interpolated_positions`; clamp motions fitted to it and the clamped vertices
    moved rigidly, pins held where it has them), capped like a snapped layout's re-solve
    (``snap_max_iter``, with ``max_seconds`` a tenth of the budget). With ``track_best`` the
    homogeneous layout, re-solved from ``x_init`` (the previous stage's state; ``start``, its
    SolveResult with the same actuator terms, warm-starts it), competes with it as in
    :func:`material_optimization` (``error_gate``, ``stable_only``, the lowest E_d); without
    it the transferred layout is the result (the homogeneous one if the layout mesh kept
    it). ``steps`` are the layout mesh's; ``layout_mesh`` in the result records what
    happened there and in the transfer.
    """
    t0 = time.perf_counter()
    fem = fem.with_interpolation(config.interpolation)
    n_poses, m = targets.shape[0], fem.mesh.n_cells
    dist = TargetDistance(targets, tracked)
    counts = {"iterations": 0, "solves": 0}

    def note(msg):
        log.info(msg)
        if progress is not None:
            progress(msg)

    def run(rho_bin, x, values, warm, cap=False):
        prob = build_problem(fem, [dist, *actuators], n_poses=n_poses, x_init=x,
                             fixed_rho=rho_bin, block_init=values)
        if warm is not None and (warm.z.size != prob.n_variables or warm.multipliers is None
                                 or warm.multipliers.size != prob.n_constraints):
            warm = None
        kw = {}
        if cap:
            kw = _snap_caps(config, None if config.max_seconds is None
                            else SNAP_BUDGET_SHARE * config.max_seconds)
        res = solve(prob, config.solver, warm_start=warm, **_with_shift(config, kw))
        counts["iterations"] += res.iterations
        counts["solves"] += 1
        return prob, res

    zeros = np.zeros(m)
    none = np.zeros(0, dtype=np.int64)
    info = {"elements": int(layout_mesh.n_cells), "vertices": int(layout_mesh.n_vertices),
            "transferred": None}
    rho_t = zeros
    if layout is None:
        info["failed"] = why_none
        note(f"stage 3: no layout from the layout mesh ({why_none}); the homogeneous layout "
             "stays")
    else:
        cell, outside = element_map(layout_mesh, fem.mesh)
        rho_t = layout.rho[cell].astype(float)
        info.update({"chosen": layout.chosen, "distance": layout.result.distance,
                     "homogeneous_distance": layout.start_distance,
                     "stiff_elements": int(layout.rho.sum()),
                     "relabelled": int(layout.relabelled.size), "seconds": layout.seconds,
                     "outside_centroids": outside})
    homog = None
    candidates = []
    if config.track_best or not rho_t.any():
        hprob, homog = run(zeros, x_init, None, start)
        note(f"stage 3: homogeneous start E_d {homog.distance:.4g} on the model's mesh "
             f"({m} elements)")
        candidates.append(_Candidate("homogeneous start", zeros, zeros, hprob, homog, none))
    if rho_t.any():
        flips = none
        if config.manifold and not rho_t.all():
            from .export import manifold_layout

            lab, flips = manifold_layout(fem.mesh, rho_t)
            rho_t = lab.astype(float)
        # From the layout mesh's state: the homogeneous state was far from the layout's
        # optimum (on a planted bar the re-solve from there did not converge in 500
        # iterations).
        x, values = _carried_state(fem.mesh, actuators, layout_mesh, layout.result,
                                   start.values if start is not None else None)
        if config.equilibrium_start:
            x, values, _ = equilibrium_start(fem, actuators, values, x, rho_t)
        prob, res = run(rho_t, x, values, None, cap=config.track_best)
        label = f"the layout mesh's {layout.chosen}"
        if flips.size:
            label += (f"; here {flips.size} element{'s' if flips.size != 1 else ''} "
                      "relabelled to manifold shells")
        note(f"stage 3: the layout mesh's layout ({int(rho_t.sum())} of {m} elements stiff) "
             f"re-solved to E_d {res.distance:.4g} ({res.iterations} iterations, "
             f"{'converged' if res.success else res.status})")
        info["transferred"] = {"distance": res.distance, "status": res.status,
                               "iterations": res.iterations, "stiff_elements": int(rho_t.sum()),
                               "relabelled": int(flips.size)}
        candidates.append(_Candidate(label, rho_t, layout.rho_continuous[cell], prob, res,
                                     flips))
    pick, gated = _choose(candidates, homog, dist, fem, actuators, config, note)
    chosen, rho_bin, rho_c, prob, final, flips = pick
    islands = material_islands(fem.mesh, rho_bin, config.island_size)
    start_d = homog.distance if homog is not None else float("nan")
    note(f"stage 3 binary layout ({chosen}): {int(rho_bin.sum())} of {m} elements stiff, "
         f"E_d {final.distance:.4g} (homogeneous {start_d:.4g}), {len(islands)} small "
         "islands")
    base = layout if layout is not None else Stage3Result(
        rho=zeros, rho_continuous=zeros, result=final, problem=None, steps=[], binary=False,
        islands=[], total_iterations=0, n_solves=0, seconds=0.0, stopped=why_none,
        stop_reason="step_failed")
    return Stage3Result(
        rho=rho_bin, rho_continuous=rho_c, result=final, problem=prob, steps=base.steps,
        binary=base.binary, islands=islands,
        total_iterations=base.total_iterations + counts["iterations"],
        n_solves=base.n_solves + counts["solves"],
        seconds=base.seconds + time.perf_counter() - t0, chosen=chosen,
        start_distance=start_d, stopped=base.stopped, stop_reason=base.stop_reason,
        relabelled=flips,
        gated=tuple((f"{lab} (layout mesh)", why) for lab, why in base.gated) + tuple(gated),
        bounded_poses=base.bounded_poses, layout_mesh=info)


def _carried_state(mesh, actuators: list, layout_mesh, result: SolveResult, values):
    """Start positions and values on ``mesh`` from a solution on ``layout_mesh``: the
    positions interpolated (:func:`interpolated_positions`), each clamp group's motion fitted
    to them and its vertices moved by it (fixed groups at rest), so the clamp rows hold; the
    other values ``values`` (the actuators' on ``mesh``, e.g. the homogeneous solution's; pin
    forces are replaced by the equilibrium start)."""
    x = interpolated_positions(layout_mesh, result.x, mesh.vertices)
    vals = {k: np.array(v, dtype=float, copy=True) for k, v in (values or {}).items()}
    X, d = mesh.vertices, mesh.dim
    for t in actuators:
        if not isinstance(t, ClampActuators):
            continue
        motions = (np.zeros((x.shape[0], len(t.groups), t._nr(d) + d)) if t.fixed
                   else t.fitted_motions(mesh, x))
        for i in range(x.shape[0]):
            x[i, np.concatenate(t.groups)] = t.path(motions[i], X, d)(1.0)
        if t.block in vals and not t.fixed:  # a fixed group's block is zero by its bounds
            vals[t.block] = motions.ravel()
    return x, vals


def _fix_binary(prob, rho: np.ndarray, tol: float):
    """``prob`` with the material weights whose ``rho (1 - rho) < tol`` fixed at the nearer
    bound (their lower and upper bounds both set to it), and how many they are."""
    off, _ = prob.blocks["rho"]
    idx = off + np.flatnonzero(rho * (1 - rho) < tol)
    lb, ub = prob.lbz.copy(), prob.ubz.copy()
    lb[idx] = ub[idx] = np.where(rho[idx - off] >= 0.5, prob.ubz[idx], prob.lbz[idx])
    return dataclasses.replace(prob, lbz=lb, ubz=ub), int(idx.size)


def _held_parts(actuators: list):
    """(vertices held fixed: pins at vertices and clamps, the pin term held between vertices
    or None) of the actuators as a fabricated character has them; other terms (strings) are
    skipped."""
    verts, between = [], None
    for t in actuators:
        if isinstance(t, ClampActuators):
            verts.append(np.concatenate(t.groups))
        elif isinstance(t, PinActuators):
            if t.vertices is not None:
                verts.append(np.asarray(t.vertices, dtype=np.int64))
            else:
                between = t
    return (np.concatenate(verts) if verts else np.zeros(0, np.int64)), between


def _held_structure(actuators: list, n: int):
    """(prescribed vertices, held-point weights or None) for
    :class:`~characterdesign.modes.LowestEigenvalue` (:func:`_held_parts`); None if an
    actuator is neither a pin nor a clamp (strings: their load stiffness depends on the
    tensions)."""
    if not all(isinstance(t, (PinActuators, ClampActuators)) for t in actuators):
        return None
    pv, between = _held_parts(actuators)
    return pv, None if between is None else between.weight_matrix(n)


def _safe_stability(fem, actuators, values, x, rho) -> list:
    """:func:`pose_stability`, or [] (not known, logged) if no shift made a pose's stiffness
    positive definite or a pose has an inverted element. Stage 3 treats "not known" as not
    unstable: it turns a layout away only for a pose known to be unstable."""
    try:
        return pose_stability(fem, actuators, values, x, rho)
    except (np.linalg.LinAlgError, ValueError) as exc:
        log.warning("stage 3: stability not known (%s)", exc)
        return []


def _num(v) -> str:
    """A number for a log line, 'not known' for None."""
    return "not known" if v is None else f"{v:.3g}"


def _unstable_pose(stab: list) -> str:
    """Which pose is an unstable equilibrium ("" if none), from :func:`pose_stability`."""
    for i, st in enumerate(stab):
        if not st.stable:
            return (f"pose {i + 1} is an unstable equilibrium (lowest stiffness eigenvalue "
                    f"{st.lowest_eigenvalue:.3g} N/unit, {st.lowest_eigenvalue / st.scale:.2g} "
                    "of the mean diagonal)")
    return ""


def _worse_pose(errors: np.ndarray, start: np.ndarray) -> str:
    """Which pose's max or mean error (rows of ``errors``, ``start``: (n_poses, 2)) is above
    the start's ("" if none; relative slack 1e-9). Stage 2's and stage 3's gates."""
    worse = np.argwhere(errors > start * (1 + 1e-9))
    if not worse.size:
        return ""
    i, k = (int(v) for v in worse[0])
    what = ("max", "mean")[k]
    return f"pose {i + 1} {what} error {errors[i, k]:.4g} above the start's {start[i, k]:.4g}"


# ---------------------------------------------------------------------------------------------
# Stage 2: actuator locations (paper section 4.4), pins


@dataclass(frozen=True)
class Stage2Config:
    """Settings of stage 2 (sliding pin actuators).

    Attributes
    ----------
    k_imls : weight of eq. 9 (keeps locations on the surface).
    k_rep : weight of eq. 11; eps_rep : repulsion distance [unit] (default 2 h).
    h : kernel support radius [unit] (default 2.5 x mean boundary edge length).
    max_rounds : re-centred solves (each lets actuators move by ``move_factor`` x h).
    move_factor : how far an actuator may move per round, relative to h (its location is
        bounded to the box of that half-width; the kernel neighbourhood grows with it).
    min_decrease : stop when a round lowers the objective by less than this fraction of the
        previous round's, or when the gains shrink so that the next round's forecast (the last
        gain times its ratio to the one before) is below it (0: only ``max_rounds`` and the
        move test stop). On palmy2d rounds 6-8 each gained 0.8-2 %.
    solver : solver name for sliding pins.
    string_solver : solver name for strings; the exact Hessian by default, since the string
        direction's curvature (it depends on the deformed attachment point) is what
        Gauss-Newton drops: on toureiffel2d ipopt-gn stalled at 500 iterations, ipopt
        converged in 23.
    """

    k_imls: float = 1e2
    k_rep: float = 1.0
    eps_rep: float | None = None
    h: float | None = None
    max_rounds: int = 8
    move_factor: float = 0.5
    min_decrease: float = 0.02
    solver: str = "ipopt-gn"
    string_solver: str = "ipopt"

    def __post_init__(self):
        _check_field_types(self, {"solver": PIPELINE_SOLVERS,
                                  "string_solver": PIPELINE_SOLVERS})
        if self.k_imls < 0 or self.k_rep < 0:
            raise ValueError("k_imls and k_rep must be >= 0")
        if not (np.isfinite(self.move_factor) and self.move_factor > 0):
            raise ValueError(f"move_factor must be > 0, got {self.move_factor!r}")
        if self.max_rounds < 1:
            raise ValueError("max_rounds must be >= 1")
        if not 0 <= self.min_decrease < 1:
            raise ValueError(f"min_decrease must lie in [0, 1), got {self.min_decrease!r}")
        if self.h is not None and not self.h > 0:
            raise ValueError(f"h must be > 0, got {self.h}")


@dataclass(frozen=True, eq=False)
class Stage2Result:
    """Stage 2 outcome: final rest locations (n_a, d), forces (n_poses, n_a, d) [N], the
    SolveResult and DesignProblem of the last round, the per-round history, the fixed-location
    pin term for later stages (kernel weights at the final locations), and whether the result
    was accepted (it never increases E_d of the layout it started from). For strings made
    from pin places, ``start`` is the strings' solve there that the rounds start from (None
    for pins, and for strings that start from a given string design)."""

    locations: np.ndarray
    forces: np.ndarray
    result: SolveResult
    problem: object
    rounds: list
    pins: object
    accepted: bool
    status: str
    seconds: float
    start: SolveResult | None = None


def kernel_weight_matrix(mesh, locations: np.ndarray, h: float | None = None):
    """(n_a, n) sparse eq. 10 weights of actuators at rest ``locations``."""
    import scipy.sparse as sp

    from .sliding import kernel_weights

    rows, cols, vals = [], [], []
    for j, l in enumerate(locations):
        idx, w = kernel_weights(mesh, l, h)
        rows += [j] * idx.size
        cols += idx.tolist()
        vals += w.tolist()
    return sp.csr_matrix((vals, (rows, cols)), shape=(len(locations), mesh.n_vertices))


def actuator_locations(fem: FemModel, targets: np.ndarray, tracked, locations: np.ndarray,
                       forces: np.ndarray, config: Stage2Config, *, other_terms=(),
                       x_init: np.ndarray | None = None, start_distance: float | None = None,
                       start_x: np.ndarray | None = None, progress=None) -> Stage2Result:
    """Stage 2: let pin actuators slide on the surface (eq. 8-11).

    Parameters
    ----------
    locations : (n_a, d) initial rest locations (e.g. the stage-1 vertices' positions).
    forces : (n_poses, n_a, d) initial forces [N].
    other_terms : further actuator terms kept as they are (e.g. clamps).
    start_distance : E_d of the layout this stage starts from; a round above it does not
        count.
    start_x : (n_poses, n, d) positions of that layout; a round where some pose's max or mean
        error (Table 1) is above the start's does not count either.

    The result is the counting round of lowest E_d (usually the last); if no round counts,
    it is not accepted (``accepted = False``) and the caller keeps the old layout.
    """
    from .sliding import SlidingPins, support_radius

    t0 = time.perf_counter()
    n_poses = targets.shape[0]
    h = support_radius(fem.mesh) if config.h is None else config.h
    dist = TargetDistance(targets, tracked)
    loc = np.asarray(locations, dtype=float).copy()
    q = np.asarray(forces, dtype=float).copy()
    x = x_init
    rounds = []
    res = prob = None
    cut = ""
    gate = _RoundGate(dist, start_distance, start_x)
    for rnd in range(config.max_rounds):
        term = SlidingPins(loc, q, h=h, move=config.move_factor * h, k_imls=config.k_imls,
                           k_rep=config.k_rep, eps_rep=config.eps_rep)
        prob = build_problem(fem, [dist, term, *other_terms], n_poses=n_poses, x_init=x,
                             block_init=res.values if res is not None else None)
        res = solve(prob, config.solver)
        new = res.values["pin_locations"].reshape(loc.shape)
        counted = gate.offer(rnd, res, (prob, new, res.values["pin_forces"].reshape(q.shape)))
        moved = float(np.max(np.linalg.norm(new - loc, axis=1)))
        rounds.append({"round": rnd, "distance": res.distance, "objective": res.objective,
                       "max_move": moved, "success": res.success,
                       "iterations": res.iterations})
        msg = (f"stage 2 round {rnd}: E_d {res.distance:.4g}, moved {moved:.3g}"
               + ("" if counted else f" (not counted: {gate.rejected[rnd]})"))
        log.info(msg)
        if progress is not None:
            progress(msg)
        loc, q, x = new, res.values["pin_forces"].reshape(q.shape), res.x
        if moved < 0.5 * config.move_factor * h:  # well inside the move radius: not limited
            break                                   # by the neighbourhood
        if _small_gain(rounds, config.min_decrease):
            break
    else:
        cut = _rounds_cut(rounds, config.max_rounds, "[stage2].max_rounds",
                          config.move_factor * h)
    last = len(rounds) - 1
    accepted = gate.best is not None
    if accepted:
        rnd, res, (prob, loc, q) = gate.best
    status = "converged" if res.success else f"solver: {res.status}"
    if not accepted:
        bounds = ([f"E_d {start_distance:.4g}"] if start_distance is not None else []) + \
            (["every pose error"] if start_x is not None else [])
        status = (f"stage 2: no round converged"
                  + (f" and stayed at or below the start ({' and '.join(bounds)})"
                     if bounds else "")
                  + f"; the last ended at E_d {res.distance:.4g} ({gate.why(None)}); the "
                  "previous layout is kept")
        log.warning(status)
    elif rnd != last:
        status += f"; {gate.why(rnd)}"
        log.info("stage 2: %s", gate.why(rnd))
    if cut and accepted and rnd == last:  # still improving when cut (not: rounds got worse)
        status += f"; {cut}"
        log.warning("stage 2: %s", cut)
    pins = PinActuators(weights=kernel_weight_matrix(fem.mesh, loc, h), init=q, locations=loc)
    return Stage2Result(locations=loc, forces=q, result=res, problem=prob, rounds=rounds,
                        pins=pins, accepted=accepted, status=status,
                        seconds=time.perf_counter() - t0)


class _RoundGate:
    """Which stage-2 rounds count: a converged solve, E_d at most the start's, and (given the
    start positions) no pose's max or mean error above the start's; keeps the counting round
    of lowest E_d."""

    def __init__(self, dist: TargetDistance, start_distance, start_x):
        self.dist, self.start_distance = dist, start_distance
        self.start_errors = None if start_x is None else dist.pose_errors(np.asarray(start_x))
        self.best = None
        self.rejected: dict = {}

    def offer(self, rnd, res: SolveResult, payload) -> bool:
        if not res.success:  # off equilibrium, its E_d says nothing about the design
            self.rejected[rnd] = f"its solve did not converge ({res.status})"
            return False
        if self.start_distance is not None and \
                not res.distance <= self.start_distance * (1 + 1e-9):
            self.rejected[rnd] = (f"E_d {res.distance:.4g} above the start's "
                                  f"{self.start_distance:.4g}")
            return False
        if self.start_errors is not None:
            worse = _worse_pose(self.dist.pose_errors(res.x), self.start_errors)
            if worse:
                self.rejected[rnd] = worse
                return False
        if self.best is None or res.distance < self.best[1].distance:
            self.best = (rnd, res, payload)
        return True

    def why(self, kept) -> str:
        """Which round was kept (None: none), and why the others were not."""
        reasons = ", ".join(f"round {r}: {w}" for r, w in self.rejected.items())
        if kept is None:
            return f"not counted: {reasons}" if reasons else "no round"
        return f"round {kept} kept" + (f" (not counted: {reasons})" if reasons else "")


def _rounds_cut(rounds: list, max_rounds: int, key: str, move: float) -> str:
    """The note when the sliding rounds ran out at ``max_rounds`` while the last round still
    moved by at least half the per-round limit ``move`` and gained at least the stop rule's
    share: the locations had not settled ("" when no round ran). The callers add it (and log
    it as a warning) only when that last round is the one kept."""
    if not rounds or max_rounds <= 0:
        return ""
    gain = ""
    if len(rounds) >= 2:
        a, b = rounds[-2]["objective"], rounds[-1]["objective"]
        pct = 100 * (a - b) / max(abs(a), 1e-300)
        gain = f", and its objective fell by {pct:.3g} %"
    return (f"the sliding stopped at max_rounds ({max_rounds}) before the locations settled: "
            f"the last round, the best, moved them by {rounds[-1]['max_move']:.3g} (limit "
            f"{move:.3g} per round){gain}; raise {key} to let them settle")


def _small_gain(rounds: list, min_decrease: float) -> bool:
    """Whether to stop the rounds: the last one lowered the objective by less than
    ``min_decrease`` of the one before, or the gains shrink geometrically and the next one's
    forecast (last gain x last gain / previous gain) is below it. The objective, not E_d: for
    strings E_d alone need not fall every round. On grampolo3d the gains were 30, 22, 11,
    3.9 %, the forecast 1.4 %, and the round that the plain rule ran next gained 1.3 % in
    25 s."""
    if len(rounds) < 2 or min_decrease <= 0:
        return False
    gains = [(a["objective"] - b["objective"]) / max(abs(a["objective"]), 1e-300)
             for a, b in zip(rounds[:-1], rounds[1:])]
    if gains[-1] < min_decrease:
        return True
    return len(gains) >= 2 and 0 < gains[-1] < gains[-2] and \
        gains[-1] ** 2 / gains[-2] < min_decrease


def ring_anchor(point: np.ndarray, direction: np.ndarray, centre, radius, normal=None):
    """Where the ray point + t direction (t > 0) leaves the support ring's disc (or, in 3D, the
    ring's cylinder after projecting onto its plane); the nearest ring point if it misses."""
    c = np.asarray(centre, float)
    p, u = np.asarray(point, float), np.asarray(direction, float)
    if normal is not None:
        m = np.asarray(normal, float) / np.linalg.norm(normal)
        p = p - ((p - c) @ m) * m
        u = u - (u @ m) * m
    nu = np.linalg.norm(u)
    if nu > 0:
        u = u / nu
        b = (p - c) @ u
        disc = b * b - ((p - c) @ (p - c) - radius**2)
        if disc >= 0:
            t = -b + np.sqrt(disc)
            if t > 0:
                return p + t * u
    rel = p - c
    return c + radius * rel / (np.linalg.norm(rel) or 1.0)


def string_locations(fem: FemModel, targets: np.ndarray, tracked, locations: np.ndarray,
                     forces: np.ndarray | None, x_pins: np.ndarray | None, ring: dict,
                     config: Stage2Config, *, other_terms=(), start_distance: float | None = None,
                     k_dir: float = 1e-3, start: SolveResult | None = None,
                     start_term=None, progress=None) -> Stage2Result:
    """Stage 2 for strings (eq. 12-14): the strings' attachment points slide on the surface.

    The rounds start from a string layout at ``locations``: ``start``, a solved string
    design there (stage 1's strings, with their SlidingStrings ``start_term``: its
    ``string_anchors`` and ``string_tensions`` are the start values, and if sliding does not
    improve on it, it is returned as it is; ``forces`` and ``x_pins`` are then unused), or
    else one made from pin
    ``forces`` (n_poses, n_a, d) and positions ``x_pins``: each pin's initial anchor is where
    its largest force, from its deformed point, meets the ring, initial tensions are the force
    components toward that anchor (clipped at 0), and the strings are solved at the pin points
    (anchors and tensions free; :func:`strings_at_points`); that solve is
    ``Stage2Result.start``. Then the locations slide as for pins (re-centred rounds); anchors
    and tensions are free (tension >= 0 by bounds, anchors on the ring by eq. 13). If sliding
    ends above the start's E_d, the start is returned (``status`` says so), so stage 2 never
    makes the strings' layout worse. ``start_distance`` (the free pin forces' E_d) is only
    compared in the status: strings may not reach it.
    """
    from .sliding import SlidingStrings, support_radius

    t0 = time.perf_counter()
    n_poses, d = targets.shape[0], fem.dim
    h = support_radius(fem.mesh) if config.h is None else config.h
    na = locations.shape[0]
    dist = TargetDistance(targets, tracked)
    loc0 = np.asarray(locations, float).copy()

    def strings(loc, anchors, tens, fixed):
        return SlidingStrings(loc, anchors, tens, centre=ring["centre"], radius=ring["radius"],
                              plane_normal=ring.get("normal"), h=h,
                              move=config.move_factor * h, k_imls=config.k_imls,
                              k_rep=config.k_rep, eps_rep=config.eps_rep, k_dir=k_dir,
                              fixed_locations=fixed)

    given = start is not None
    if given != (start_term is not None):
        raise ValueError("give start and start_term together")
    if given:
        start_prob = None
        msg = f"stage 2 (strings) starts from the stage-1 strings: E_d {start.distance:.4g}"
    else:
        anchors, tens = strings_from_pins(kernel_weight_matrix(fem.mesh, locations, h),
                                          forces, x_pins, ring)
        # The start: strings at the pin points (anchors and tensions free). This, not the
        # free pin forces, is the layout the sliding rounds must not make worse. Any
        # equilibrium point is a valid start: on toureiffel2d this solve used all 500
        # iterations and ended at residual 1e-7 (each sliding round converges in ~50; capped
        # at 150 it ended at residual 4e-4, not an equilibrium).
        start_prob, start, _ = strings_at_points(
            fem, targets, tracked, loc0, anchors, tens, x_pins, ring,
            solver=config.string_solver, other_terms=other_terms, h=h, k_dir=k_dir,
            k_imls=config.k_imls, k_rep=config.k_rep, eps_rep=config.eps_rep)
        msg = (f"stage 2 (strings) at the stage-1 points: E_d {start.distance:.4g}"
               + (f" (free pin forces: {start_distance:.4g})"
                  if start_distance is not None else ""))
    log.info(msg)
    if progress is not None:
        progress(msg)
    rounds = [{"round": "start", "distance": start.distance, "objective": start.objective,
               "max_move": 0.0, "success": start.success, "iterations": start.iterations}]
    anchors = start.values["string_anchors"].reshape(na, d)
    tens = np.maximum(start.values["string_tensions"].reshape(n_poses, na), 0.0)
    loc, x, res = loc0.copy(), start.x, start
    start_state = (anchors, tens)
    cut = ""
    start_ok = start.success or start.max_residual < 1e-6  # an equilibrium: a real design
    # Rounds count if they stay at or below the start in E_d and in every pose's error (if
    # the start is a real design; otherwise every round counts).
    gate = _RoundGate(dist, start.distance if start_ok else None,
                      start.x if start_ok else None)
    for rnd in range(config.max_rounds):
        term = strings(loc, anchors, tens, False)
        prob = build_problem(fem, [dist, term, *other_terms], n_poses=n_poses, x_init=x,
                             block_init=res.values)
        res = solve(prob, config.string_solver)
        new = res.values["string_locations"].reshape(loc.shape)
        moved = float(np.max(np.linalg.norm(new - loc, axis=1)))
        rounds.append({"round": rnd, "distance": res.distance, "objective": res.objective,
                       "max_move": moved, "success": res.success,
                       "iterations": res.iterations})
        anchors = res.values["string_anchors"].reshape(na, d)
        tens = np.maximum(res.values["string_tensions"].reshape(n_poses, na), 0.0)
        counted = gate.offer(rnd, res, (prob, new, anchors, tens))
        msg = (f"stage 2 (strings) round {rnd}: E_d {res.distance:.4g}, moved {moved:.3g}"
               + ("" if counted else f" (not counted: {gate.rejected[rnd]})"))
        log.info(msg)
        if progress is not None:
            progress(msg)
        loc, x = new, res.x
        if moved < 0.5 * config.move_factor * h or _small_gain(rounds[1:], config.min_decrease):
            break
    else:
        cut = _rounds_cut(rounds[1:], config.max_rounds, "[stage2].max_rounds",
                          config.move_factor * h)
    last = len(rounds) - 2
    if gate.best is None:
        status = (f"sliding stayed above the strings at the stage-1 points (E_d "
                  f"{start.distance:.4g}) in E_d or a pose's error, or did not converge (last "
                  f"round: E_d {res.distance:.4g}; {gate.why(None)}); those are kept")
        log.warning(status)
        loc, res, prob = loc0, start, start_prob
        anchors, tens = start_state
    else:
        rnd, res, (prob, loc, anchors, tens) = gate.best
        status = "converged" if res.success else f"solver: {res.status}"
        if rnd != last:
            status += f"; {gate.why(rnd)}"
            log.info("stage 2 (strings): %s", gate.why(rnd))
    if cut and gate.best is not None and gate.best[0] == last:  # still improving when cut
        status += f"; {cut}"
        log.warning("stage 2 (strings): %s", cut)
    if given and res is start:
        # The given design as it is (its own kernel radius and weights); its problem rebuilt.
        final = start_term.with_values(start.values, n_poses, d)
        prob = build_problem(fem, [dist, final, *other_terms], n_poses=n_poses, x_init=start.x)
        return Stage2Result(locations=loc0, forces=final.values_of(start.values, n_poses, d)[2],
                            result=start, problem=prob, rounds=rounds, pins=final,
                            accepted=True, status=status, seconds=time.perf_counter() - t0)
    if start_distance is not None and res.distance > start_distance:
        # Strings are what the model asks for, so the result is kept even when it is worse
        # than the free pin forces of stage 1 (strings only pull, along one line each).
        status += (f"; strings reach E_d {res.distance:.4g}, above the free pins' "
                   f"{start_distance:.4g} (strings only pull)")
    final = strings(loc, anchors, tens, True)
    return Stage2Result(locations=loc, forces=tens, result=res, problem=prob, rounds=rounds,
                        pins=final, accepted=True, status=status,
                        seconds=time.perf_counter() - t0, start=None if given else start)
