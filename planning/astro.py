"""ASTRO: the Admissible Subspace TRajectory Optimizer (thesis section V.B).

Formulation (each step documented in ``docs/planning.md``):

1. Each axis is a Legendre series of degree ``n`` (config ``order``) over the fixed duration
   ``T`` (:mod:`cans.planning.basis`).
2. The start and goal positions and velocities are four linear equations per axis; every
   admissible coefficient set is ``c = c0 + N z`` with ``c0`` the minimum-energy admissible
   polynomial and ``N`` an energy-orthonormal null-space basis, so the boundary conditions hold
   exactly for every ``z`` and the search is unconstrained in ``z``.
3. The objective is ``J(z) = E(z) / E0 + (w / M) sum_samples sum_obstacles max(0, 1 - d^2)^2``
   (plus a wall term when workspace bounds are given) with ``E`` the integral of the squared
   speed, ``E0 = L^2 / T`` its straight-line scale and ``d^2`` the normalised quadratic form of
   the inflated obstacle (:mod:`cans.planning.obstacles`) at ``M`` sample times.
4. ``J`` is minimised by BFGS with an Armijo backtracking line search (:func:`bfgs`), with a
   continuation on the penalty weight ``w`` (``weight_initial`` times ``weight_growth`` up to
   ``weight_max``), each stage warm-started from the previous one.
5. Initial guesses: the straight line first (``z = 0``, the unobstructed optimum); if its
   result is not collision-free, ``detours`` lateral detours ``(1 - tau^2)^2`` around the line,
   and the feasible result of least energy is kept.
6. A result succeeds when no segment of the polyline through ``check_samples`` uniformly timed
   samples enters any true (un-inflated) obstacle (exact segment-ellipsoid and slab tests, so a
   thin obstacle cannot slip between two samples), every sample is inside the bounds, and the
   exact clearance of the samples exceeds ``success_clearance_m`` (0 by default).
   The inflated geometry (safety margin) is what the optimiser keeps away from; the continuation
   stops early once the path clears the obstacles inflated by half the margin.

References
----------
G. E. Chamitoff et al., "Real-time maneuver optimization of space-based robots in a dynamic
environment: theory and on-orbit experiments", Acta Astronautica 142 (2018) 170-183.
J. Nocedal, S. J. Wright, "Numerical Optimization", 2nd ed., Springer 2006, algorithm 6.1
(BFGS) and algorithm 3.1 (backtracking line search).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np
from numpy.polynomial import legendre as npleg

from cans.config.errors import InputError
from cans.config.planning import PlanningConfig
from cans.config.validation import check_array
from cans.planning import _kernels
from cans.planning.basis import LegendreBasis
from cans.planning.obstacles import (
    Obstacle,
    PackedObstacles,
    clearance,
    inside_matrix,
    pack_obstacles,
    to_obstacles,
)

__all__ = ["BfgsResult", "Trajectory", "bfgs", "path_clearance", "planning_config", "plan"]

_WALL_SCALE_M = 0.05  # length scale of the wall penalty: (violation / scale)^2
_TIME_WEIGHT = 0.05  # share of the obstacle penalty weighted by time rather than arc length


def planning_config(config: Any = None) -> PlanningConfig:
    """Return the planning section of ``config`` (a PlanningConfig, a CansConfig, or None)."""
    if config is None:
        return PlanningConfig()
    if isinstance(config, PlanningConfig):
        return config
    section = getattr(config, "planning", None)
    if isinstance(section, PlanningConfig):
        return section
    raise InputError(
        f"config: expected a PlanningConfig or CansConfig, got {type(config).__name__}"
    )


@dataclass(frozen=True)
class Trajectory:
    """A planned trajectory and how it was found.

    Attributes
    ----------
    coefficients : numpy.ndarray
        (n + 1, 3) Legendre coefficients per axis, on the normalised time ``tau = 2 t / T - 1``.
    duration_s : float
        Duration ``T``, seconds.
    t : numpy.ndarray
        (N,) sample times over ``[0, T]``, seconds (N = config ``samples``).
    position, velocity, acceleration : numpy.ndarray
        (N, 3) samples in the world frame: metres, m/s, m/s^2.
    cost : float
        Integral of the squared speed over the trajectory, m^2/s (the energy ASTRO minimises).
    objective : float
        Final value of the penalised objective (unitless).
    iterations : int
        Quasi-Newton iterations over all guesses and continuation stages.
    evaluations : int
        Objective evaluations.
    success : bool
        True when the dense check found every sample outside every obstacle (see module doc).
    reason : str
        Why it succeeded or failed, for people.
    clearance_m : float
        Least Euclidean distance from the ``check_samples`` samples to the true (un-inflated)
        obstacles, metres (negative: penetration; ``inf`` without obstacles).
    solve_ms : float
        Wall time of the solve, milliseconds.
    n_obstacles : int
        Obstacles the plan considered.
    guess : int
        Index of the initial guess the result came from (0 = straight line).
    """

    coefficients: np.ndarray
    duration_s: float
    t: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    cost: float
    objective: float
    iterations: int
    evaluations: int
    success: bool
    reason: str
    clearance_m: float
    solve_ms: float
    n_obstacles: int = 0
    guess: int = 0
    meta: dict = field(default_factory=dict)

    def sample(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Resample at ``n`` uniform times: ``(t (n,), position, velocity, acceleration (n, 3))``."""
        if int(n) < 2:
            raise InputError(f"n: expected at least 2 samples, got {n}")
        basis = _basis(self.coefficients.shape[0] - 1, self.duration_s)
        t = basis.times(int(n))
        P, V, A = basis.matrices(t)
        c = self.coefficients
        return t, P @ c, V @ c, A @ c

    @property
    def length_m(self) -> float:
        """Path length, metres (on 1000 samples)."""
        _, p, _, _ = self.sample(1000)
        return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())

    def to_dict(self, samples: int | None = None) -> dict:
        """A JSON-ready dict: success, reason, t, position, velocity, cost, clearance, ..."""
        if samples is None:
            t, p, v = self.t, self.position, self.velocity
        else:
            t, p, v, _ = self.sample(samples)
        clear = self.clearance_m
        return {
            "success": bool(self.success),
            "reason": self.reason,
            "t": t.tolist(),
            "position": p.tolist(),
            "velocity": v.tolist(),
            "cost": float(self.cost),
            "clearance": None if not math.isfinite(clear) else float(clear),
            "iterations": int(self.iterations),
            "solve_ms": float(self.solve_ms),
            "duration_s": float(self.duration_s),
            "n_obstacles": int(self.n_obstacles),
            "coefficients": self.coefficients.tolist(),
            **{k: v for k, v in self.meta.items() if isinstance(v, int | float | str | bool)},
        }


@dataclass(frozen=True)
class BfgsResult:
    """Result of :func:`bfgs`: the point, its value and gradient, counts and the stop reason."""

    x: np.ndarray
    f: float
    g: np.ndarray
    iterations: int
    evaluations: int
    reason: str


def bfgs(
    fun: Callable[[np.ndarray], tuple[float, np.ndarray]],
    x0: np.ndarray,
    *,
    max_iterations: int = 200,
    gtol: float = 1e-6,
    ftol: float = 1e-12,
    c1: float = 1e-4,
    h0: float = 1.0,
    deadline: float = math.inf,
) -> BfgsResult:
    """Minimise ``fun`` by BFGS with an Armijo backtracking line search.

    The inverse Hessian approximation starts as ``h0 I``; after each step ``s`` with gradient
    change ``y`` it gets the BFGS update when the curvature ``s.y`` is positive (otherwise the
    update is skipped). A direction that is not a descent direction resets it. The step length
    starts at 1 and halves until ``f(x + a p) <= f(x) + c1 a g.p`` (Nocedal & Wright, algorithms
    3.1 and 6.1).

    Parameters
    ----------
    fun : callable
        ``fun(x) -> (f, g)`` value and gradient.
    x0 : numpy.ndarray
        (n,) start.
    max_iterations : int
        Iteration limit.
    gtol : float
        Stop when ``max |g| <= gtol``.
    ftol : float
        Stop when a step lowers ``f`` by less than ``ftol (1 + |f|)``.
    c1 : float
        Armijo constant.
    h0 : float
        Scale of the initial inverse Hessian.
    deadline : float
        ``time.perf_counter()`` value after which it stops.

    Returns
    -------
    BfgsResult
    """
    x = np.array(x0, dtype=np.float64)
    n = x.size
    f, g = fun(x)
    evals = 1
    eye = np.eye(n)
    H = h0 * eye
    reason = "iteration limit"
    it = 0
    while it < max_iterations:
        if np.max(np.abs(g)) <= gtol:
            reason = "gradient tolerance"
            break
        if time.perf_counter() > deadline:
            reason = "time limit"
            break
        p = -(H @ g)
        gp = float(g @ p)
        if not gp < 0.0:
            H = h0 * eye
            p = -h0 * g
            gp = float(g @ p)
        alpha = 1.0
        while True:
            xn = x + alpha * p
            fn, gn = fun(xn)
            evals += 1
            if fn <= f + c1 * alpha * gp:
                break
            alpha *= 0.5
            if alpha < 1e-12:
                break
        if alpha < 1e-12:
            reason = "line search failed"
            break
        it += 1
        s = xn - x
        y = gn - g
        sy = float(s @ y)
        decrease = f - fn
        x, f, g = xn, fn, gn
        if sy > 1e-12 * float(np.linalg.norm(s) * np.linalg.norm(y)) and sy > 0.0:
            if it == 1:
                H = (sy / float(y @ y)) * eye
            rho = 1.0 / sy
            Hy = H @ y
            H = (
                H
                - rho * (np.outer(s, Hy) + np.outer(Hy, s))
                + (rho * rho * float(y @ Hy) + rho) * np.outer(s, s)
            )
        if decrease <= ftol * (1.0 + abs(f)):
            reason = "function tolerance"
            break
    return BfgsResult(x, float(f), g, it, evals, reason)


@lru_cache(maxsize=32)
def _basis(order: int, duration_s: float) -> LegendreBasis:
    return LegendreBasis.create(order, duration_s)


@lru_cache(maxsize=32)
def _sample_matrices(order: int, duration_s: float, samples: int) -> tuple[np.ndarray, ...]:
    basis = _basis(order, duration_s)
    P, V, A = basis.matrices(basis.times(samples))
    return P, V, A, P @ basis.N


def _state(value: Any, name: str) -> tuple[np.ndarray, np.ndarray]:
    arr = check_array(value, name, ndim=1, finite=True)
    if arr.shape == (3,):
        return arr.copy(), np.zeros(3)
    if arr.shape == (6,):
        return arr[:3].copy(), arr[3:].copy()
    raise InputError(
        f"{name}: expected a position (3,) or a position and velocity (6,), got shape {arr.shape}"
    )


def _bounds(bounds: Any) -> tuple[np.ndarray, np.ndarray] | None:
    if bounds is None:
        return None
    try:
        lo, hi = bounds
    except (TypeError, ValueError):
        raise InputError("bounds: expected a pair (lo (3,), hi (3,)) or None") from None
    lo = check_array(lo, "bounds lo", shape=(3,), finite=True)
    hi = check_array(hi, "bounds hi", shape=(3,), finite=True)
    if not (lo < hi).all():
        raise InputError(
            f"bounds: expected lo < hi on every axis, got lo={lo.tolist()}, hi={hi.tolist()}"
        )
    return lo, hi


class _Problem:
    """The penalised objective in the scaled subspace coordinates ``zeta`` (Z = sigma zeta)."""

    def __init__(
        self,
        cfg: PlanningConfig,
        C0: np.ndarray,
        packed: PackedObstacles,
        bounds: tuple[np.ndarray, np.ndarray] | None,
        sigma: float,
    ) -> None:
        self.cfg = cfg
        self.basis = _basis(cfg.order, cfg.duration_s)
        self.C0 = C0
        self.packed = packed
        self.bounds = bounds
        self.sigma = sigma
        self.nz = self.basis.N.shape[1]
        self.weight = cfg.weight_initial
        self.v_ref = max(sigma * math.sqrt(2.0), 0.1) / cfg.duration_s  # mean speed, m/s
        m = cfg.safety_margin_m
        self._wall_lo = np.zeros(3) if bounds is None else bounds[0] + m
        self._wall_hi = np.zeros(3) if bounds is None else bounds[1] - m
        self.set_samples(cfg.cost_samples)
        self.evaluations = 0

    def set_samples(self, m: int) -> None:
        P, V, _, PN = _sample_matrices(self.cfg.order, self.cfg.duration_s, m)
        self.m = m
        self.X0 = P @ self.C0
        self.PN = PN
        self.V0 = V @ self.C0
        self.VN = V @ self.basis.N
        self.grad_buf = np.zeros((m, 3))
        self.per_sample = np.zeros(m)

    def coefficients(self, zeta: np.ndarray) -> np.ndarray:
        return self.C0 + self.basis.N @ (self.sigma * zeta.reshape(self.nz, 3))

    def __call__(self, zeta: np.ndarray) -> tuple[float, np.ndarray]:
        """The objective and its gradient at ``zeta`` (compiled kernel)."""
        self.evaluations += 1
        pk = self.packed
        grad = np.empty_like(zeta)
        f = _kernels.objective(
            zeta,
            self.sigma,
            self.X0,
            self.PN,
            self.V0,
            self.VN,
            pk.centers,
            pk.rotations,
            pk.inv_scale,
            pk.power,
            pk.radius2,
            self.v_ref,
            _TIME_WEIGHT,
            self.weight / self.m,
            self.bounds is not None,
            self._wall_lo,
            self._wall_hi,
            _WALL_SCALE_M,
            grad,
            self.grad_buf,
            self.per_sample,
        )
        return float(f), grad

    def reference(self, zeta: np.ndarray) -> tuple[float, np.ndarray]:
        """The same objective in numpy (a cross-check of the kernel for tests)."""
        Z = self.sigma * zeta.reshape(self.nz, 3)
        X = self.X0 + self.PN @ Z
        V = self.V0 + self.VN @ Z
        scale = self.weight / self.m
        f = float(zeta @ zeta)
        gX = np.zeros((self.m, 3))
        gV = np.zeros((self.m, 3))
        if len(self.packed):
            pk = self.packed
            _kernels.penalty_and_gradient(
                X, pk.centers, pk.rotations, pk.inv_scale, pk.power, pk.radius2,
                self.grad_buf, self.per_sample,
            )  # fmt: skip
            speed = np.sqrt((V * V).sum(axis=1))
            ws = speed / self.v_ref + _TIME_WEIGHT
            f += scale * float(self.per_sample @ ws)
            gX += scale * ws[:, None] * self.grad_buf
            with np.errstate(divide="ignore", invalid="ignore"):
                unit = np.where(speed[:, None] > 0, V / speed[:, None], 0.0)
            gV = (scale / self.v_ref) * self.per_sample[:, None] * unit
        if self.bounds is not None:
            below = np.minimum(X - self._wall_lo, 0.0) / _WALL_SCALE_M
            above = np.maximum(X - self._wall_hi, 0.0) / _WALL_SCALE_M
            f += scale * float((below * below).sum() + (above * above).sum())
            gX += scale * 2.0 * (below + above) / _WALL_SCALE_M
        g = 2.0 * zeta + self.sigma * (self.PN.T @ gX + self.VN.T @ gV).ravel()
        return f, g


def _bump_coefficients(order: int) -> np.ndarray:
    """Legendre coefficients (n + 1,) of ``(1 - tau^2)^2``: zero value and slope at both ends."""
    c = npleg.poly2leg([1.0, 0.0, -2.0, 0.0, 1.0])
    out = np.zeros(order + 1)
    out[: c.size] = c
    return out


def _detour_guesses(x0, xf, count: int, amplitude: float, basis: LegendreBasis, sigma: float):
    """Initial ``zeta`` of lateral detours of the given amplitude in ``count`` directions."""
    if count <= 0:
        return []
    e = xf - x0
    length = float(np.linalg.norm(e))
    e = e / length if length > 1e-9 else np.array([1.0, 0.0, 0.0])
    ref = np.array([0.0, 0.0, 1.0]) if abs(e[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(e, ref)
    u /= np.linalg.norm(u)
    v = np.cross(e, u)
    bump = _bump_coefficients(basis.order)
    out = []
    for j in range(count):
        th = 2.0 * math.pi * j / count
        d = math.cos(th) * u + math.sin(th) * v
        C_off = np.outer(bump, amplitude * d)
        Z, *_ = np.linalg.lstsq(basis.N, C_off, rcond=None)
        out.append((Z / sigma).ravel())
    return out


@dataclass
class _Candidate:
    zeta: np.ndarray
    objective: float
    inside_true: int
    in_bounds: bool
    guess: int
    energy: float


def _dense_check(problem: _Problem, zeta: np.ndarray, inflation_m: float) -> tuple[int, bool]:
    cfg = problem.cfg
    P, _, _, _ = _sample_matrices(cfg.order, cfg.duration_s, cfg.check_samples)
    X = P @ problem.coefficients(zeta)
    n_in = 0
    pk = problem.packed
    if len(pk):
        inv, r2 = pk.test_geometry(inflation_m)
        n_in = int(
            _kernels.count_segments_inside(X, pk.centers, pk.rotations, inv, pk.is_prism, r2)
        )
    ok = True
    if problem.bounds is not None:
        lo, hi = problem.bounds
        ok = bool(((X >= lo) & (X <= hi)).all())
    return n_in, ok


def _n_stages(cfg: PlanningConfig) -> int:
    ratio = math.log(cfg.weight_max / cfg.weight_initial) / math.log(cfg.weight_growth)
    return max(1, int(math.floor(ratio + 1e-9)) + 1)


def _solve_guess(
    problem: _Problem,
    zeta0: np.ndarray,
    guess: int,
    deadline: float,
    counts: dict,
    first_stage: int = 0,
):
    cfg = problem.cfg
    problem.set_samples(cfg.cost_samples)
    zeta = zeta0
    n_stages = _n_stages(cfg)
    budget = cfg.max_iterations
    res = None
    n_true, ok_bounds = 0, True
    for stage in range(min(first_stage, n_stages - 1), n_stages):
        problem.weight = min(cfg.weight_initial * cfg.weight_growth**stage, cfg.weight_max)
        res = bfgs(
            problem,
            zeta,
            max_iterations=max(1, budget),
            gtol=cfg.gradient_tolerance,
            c1=cfg.armijo_c1,
            h0=0.5,
            deadline=deadline,
        )
        counts["iterations"] += res.iterations
        budget -= res.iterations
        zeta = res.x
        n_true, ok_bounds = _dense_check(problem, zeta, 0.0)
        n_half, _ = _dense_check(problem, zeta, 0.5 * cfg.safety_margin_m)
        if n_half == 0 and ok_bounds:
            break
        if n_true and problem.m < 8 * cfg.cost_samples:
            # A sample of the dense check is inside while the cost samples may straddle the
            # obstacle: refine the cost sampling for the next stage.
            problem.set_samples(min(2 * problem.m, 8 * cfg.cost_samples))
        if budget <= 0 or time.perf_counter() > deadline:
            break
    energy = problem.basis.energy(problem.coefficients(zeta))
    return _Candidate(zeta, res.f, n_true, ok_bounds, guess, energy)


def _initial_coefficients(initial: Any, cfg: PlanningConfig) -> np.ndarray:
    if isinstance(initial, Trajectory):
        if initial.duration_s != cfg.duration_s:
            raise InputError(
                f"initial: duration {initial.duration_s} s differs from duration_s "
                f"{cfg.duration_s} s"
            )
        initial = initial.coefficients
    return check_array(initial, "initial", shape=(cfg.order + 1, 3), finite=True)


def _failure(cfg, basis, C0, reason, t0, n_obstacles, clear=math.nan) -> Trajectory:
    P, V, A, _ = _sample_matrices(cfg.order, cfg.duration_s, cfg.samples)
    return Trajectory(
        coefficients=C0,
        duration_s=cfg.duration_s,
        t=basis.times(cfg.samples),
        position=P @ C0,
        velocity=V @ C0,
        acceleration=A @ C0,
        cost=basis.energy(C0),
        objective=math.nan,
        iterations=0,
        evaluations=0,
        success=False,
        reason=reason,
        clearance_m=clear,
        solve_ms=(time.perf_counter() - t0) * 1e3,
        n_obstacles=n_obstacles,
    )


def path_clearance(points_m: Any, packed: PackedObstacles) -> float:
    """Least exact clearance (m) of sample points to obstacles; ``inf`` without obstacles.

    Parameters
    ----------
    points_m : array_like
        (n, 3) points in the world frame, metres (e.g. a trajectory's samples).
    packed : PackedObstacles
        :func:`cans.planning.obstacles.pack_obstacles` of the obstacles (with its margin).
    """
    X = np.ascontiguousarray(check_array(points_m, "points_m", shape=(None, 3), finite=True))
    return _path_clearance(X, packed)


def _path_clearance(X: np.ndarray, packed: PackedObstacles) -> float:
    """Least exact clearance of the samples ``X`` to the true obstacles, metres."""
    if len(packed) == 0:
        return math.inf
    best, _, _ = _kernels.min_clearance(
        X, packed.centers, packed.rotations, packed.axes, packed.is_prism
    )
    return float(best)


_WARM = [False]


def ensure_compiled() -> None:
    """Compile (or load from numba's cache) the kernels once, outside any timed solve."""
    if not _WARM[0]:
        _kernels.warm_up()
        _WARM[0] = True


def plan(
    start: Any,
    goal: Any,
    obstacles: Sequence[Obstacle] | Sequence[Any] = (),
    config: Any = None,
    *,
    bounds: Any = None,
    initial: Any = None,
) -> Trajectory:
    """Plan a minimum-energy trajectory from ``start`` to ``goal`` around ``obstacles`` (ASTRO).

    Parameters
    ----------
    start, goal : array_like
        (3,) position (zero velocity) or (6,) position and velocity, metres and m/s, world
        frame.
    obstacles : sequence of Obstacle or Feature
        Ellipsoids and prisms in the world frame (inflated by ``safety_margin_m`` for the cost).
    config : PlanningConfig or CansConfig, optional
        Settings (defaults: :class:`~cans.config.planning.PlanningConfig`).
    bounds : (lo (3,), hi (3,)), optional
        Axis-aligned workspace the path must stay in (a wall penalty keeps it
        ``safety_margin_m`` inside), metres.
    initial : Trajectory or numpy.ndarray, optional
        A previous trajectory (or its (n + 1, 3) coefficients, same ``order`` and
        ``duration_s``) to warm-start from: it is projected onto this problem's admissible
        subspace and tried first, entering the continuation at the last three weights; the
        straight line and the detours follow only if it does not give a collision-free result
        (reported as ``guess = -1``).

    Returns
    -------
    Trajectory
        Always returned, with ``success`` and ``reason``; a start or goal inside an obstacle, or
        no collision-free result within the iteration and time limits, gives
        ``success=False`` (the straight line, or the least-penetrating result, is returned).

    Raises
    ------
    InputError
        Malformed states, obstacles (NaN, negative axes; zero axes with a zero margin), bounds or
        config.
    """
    ensure_compiled()
    t0 = time.perf_counter()
    cfg = planning_config(config)
    x0, v0 = _state(start, "start")
    xf, vf = _state(goal, "goal")
    obs = to_obstacles(obstacles)
    packed = pack_obstacles(obs, cfg.safety_margin_m, cfg.prism_power)
    bnd = _bounds(bounds)
    deadline = t0 + cfg.time_limit_s
    basis = _basis(cfg.order, cfg.duration_s)
    b = np.stack([x0, xf, v0, vf])
    C0 = basis.K @ b
    k = len(packed)

    ends = np.stack([x0, xf])
    if k:
        inv, r2 = packed.test_geometry(0.0)
        for name, p in (("start", x0), ("goal", xf)):
            if _kernels.count_inside(
                p[None], packed.centers, packed.rotations, inv, packed.is_prism, r2
            ):
                which = int(np.argmax(inside_matrix(p[None], packed)[0]))
                return _failure(
                    cfg,
                    basis,
                    C0,
                    f"{name} {p.tolist()} is inside obstacle id={int(packed.ids[which])} "
                    f"({'prism' if packed.is_prism[which] else 'ellipsoid'})",
                    t0,
                    k,
                    clear=float(clearance(ends, packed).min()),
                )
    if bnd is not None:
        lo, hi = bnd
        for name, p in (("start", x0), ("goal", xf)):
            if not ((p >= lo) & (p <= hi)).all():
                return _failure(cfg, basis, C0, f"{name} {p.tolist()} is outside the bounds", t0, k)

    length = float(np.linalg.norm(xf - x0))
    lref = max(length, 0.1)
    sigma = lref / math.sqrt(2.0)
    problem = _Problem(cfg, C0, packed, bnd, sigma)
    counts = {"iterations": 0}
    nz = problem.nz * 3
    candidates = []
    if k == 0 and bnd is None:
        zeta = np.zeros(nz)
        candidates.append(_Candidate(zeta, float(problem(zeta)[0]), 0, True, 0, basis.energy(C0)))
    else:
        cand = None
        if initial is not None:
            # Warm start from a previous trajectory, projected onto this problem's admissible
            # subspace, entering the continuation at the last three penalty weights.
            Z_w, *_ = np.linalg.lstsq(basis.N, _initial_coefficients(initial, cfg) - C0, rcond=None)
            cand = _solve_guess(
                problem, (Z_w / sigma).ravel(), -1, deadline, counts, _n_stages(cfg) - 3
            )
            candidates.append(cand)
        if cand is None or not (cand.inside_true == 0 and cand.in_bounds):
            cand = _solve_guess(problem, np.zeros(nz), 0, deadline, counts)
            candidates.append(cand)
        if not (cand.inside_true == 0 and cand.in_bounds):
            # The straight-line homotopy is blocked: try the lateral detours.
            amplitude = cfg.detour_fraction * lref
            detours = _detour_guesses(x0, xf, cfg.detours, amplitude, basis, sigma)
            for gi, z_init in enumerate(detours, start=1):
                if time.perf_counter() > deadline:
                    break
                c = _solve_guess(problem, z_init, gi, deadline, counts)
                candidates.append(c)
                if cfg.first_feasible_detour and c.inside_true == 0 and c.in_bounds:
                    break

    feasible = [c for c in candidates if c.inside_true == 0 and c.in_bounds]
    if feasible:
        best = min(feasible, key=lambda c: c.energy)
    else:
        best = min(candidates, key=lambda c: (c.inside_true, not c.in_bounds, c.energy))
    C = problem.coefficients(best.zeta)
    Pd, _, _, _ = _sample_matrices(cfg.order, cfg.duration_s, cfg.check_samples)
    clear = _path_clearance(Pd @ C, packed)
    timed_out = time.perf_counter() > deadline
    if feasible and clear > cfg.success_clearance_m:
        success = True
        margin = "" if not math.isfinite(clear) else f", clearance {clear:.4f} m"
        reason = f"collision-free on {cfg.check_samples} samples{margin} (guess {best.guess})"
    else:
        success = False
        if feasible:
            reason = (
                f"clearance {clear:.4f} m is not above success_clearance_m "
                f"{cfg.success_clearance_m} m"
            )
        elif not best.in_bounds and best.inside_true == 0:
            reason = "no trajectory inside the bounds found"
        else:
            reason = (
                f"no collision-free trajectory found: best has {best.inside_true} of "
                f"{cfg.check_samples - 1} segments entering obstacles (clearance {clear:.4f} m)"
            )
        reason += f" after {len(candidates)} guesses" + (" (time limit)" if timed_out else "")
    P, V, A, _ = _sample_matrices(cfg.order, cfg.duration_s, cfg.samples)
    return Trajectory(
        coefficients=C,
        duration_s=cfg.duration_s,
        t=basis.times(cfg.samples),
        position=P @ C,
        velocity=V @ C,
        acceleration=A @ C,
        cost=basis.energy(C),
        objective=float(best.objective),
        iterations=counts["iterations"],
        evaluations=problem.evaluations,
        success=success,
        reason=reason,
        clearance_m=clear,
        solve_ms=(time.perf_counter() - t0) * 1e3,
        n_obstacles=k,
        guess=best.guess,
        meta={"guesses": len(candidates)},
    )
