"""Local refinement of one pose: an articulated Levenberg-Marquardt step on the fitting cost.

``refine(x, f, lo, hi, active, subject, frame, settings, iterations)`` lowers the cost of the
pose ``x`` (24,) over the ``active`` dofs, within the bounds [lo, hi]; it never raises it.
Per iteration: the points' residuals of ``engine.fitting.residuals`` (truncated distances
to their nearest limb) and their Jacobian over the active dofs: in closed form
(``engine.fitting.jacobian``) for the cylinder cost, else by forward differences with the
min over limbs taken at every step (a step re-scores only the limbs it moves; 1 + K poses in
one parallel kernel call); least squares on them (``WEIGHTING``); a few damped Gauss-Newton
steps (Marquardt scaling), clipped into the bounds and scored by the real cost
(``engine.fitting.cost.evaluate``, one batched call); the best is kept only if it lowers the
cost.  With ``chord`` the later iterations reuse the first Jacobian (the chord method:
one residual evaluation instead of 1 + K poses).  Deterministic (no randomness), so every
MPI rank refining the same pose gets the same result.  ``method="scipy"`` runs
``scipy.optimize.least_squares`` (trf, bounds, soft_l1 loss) on the same residuals
instead, for comparison.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import skeleton as sk
from . import cost
from .frame_data import FrameData
from .model import Subject
from .residuals import Problem, damped_steps, gradient, normal_equations

D = sk.N_DOF
# Forward-difference steps (metres / degrees): ~1 mm at the hands.
TRUNK = np.array([d["name"].startswith("root_") for d in sk.DOFS])  # the root's six dofs
FD_STEP = np.array([1e-3 if d["kind"] == "t" else 0.1 for d in sk.DOFS])
EPS = 0.002  # metres: residuals below this weigh as if they were this (IRLS)
# Marquardt damping, relative to the diagonal: LAMBDA0 times these tried together each
# iteration; the best one sets the next iteration's lambda.  When none lowers the cost, up to
# RETRIES tries with ten thousand times more damping (shorter steps), then stop.
LAMBDA0 = 1e-2
DAMPING = (0.1, 1.0, 10.0, 100.0)
_DAMPING = np.array(DAMPING)
RETRIES = 2
WEIGHTING = "plain"  # or "irls" (weights 1 / max(r, EPS): squares matching the L1-like mean)
M2D_IN_STEP = False  # the limbs' model->data residuals in the step (always in the cost test)
# The points' Jacobian: "closed" (engine.fitting.jacobian, where the cost allows it: the
# cylinder kind, elliptic limbs included) or "forward" differences.
JACOBIAN = "closed"


@dataclass
class Refined:
    x: np.ndarray  # (24,)
    f: float  # its cost (<= the input's)
    iterations: int  # iterations that lowered the cost
    evaluations: int  # poses evaluated (residual rows + cost candidates)


def _weights(r: np.ndarray, n_points: int, n_limbs: int) -> np.ndarray:
    """Row weights of the step's least squares: r (M,) is N point rows, then (with
    M2D_IN_STEP) the L limbs' model->data rows."""
    if WEIGHTING == "plain":
        return np.ones(r.shape[0])
    eps = np.full(r.shape[0], EPS / n_limbs)
    eps[:n_points] = EPS / n_points
    return 1.0 / np.maximum(r, eps)


def _jacobian(x: np.ndarray, idx: np.ndarray, hi: np.ndarray, problem: Problem,
              points_only: bool | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(residuals at x (M,), Jacobian (M, K)): in closed form (``JACOBIAN``, where the cost
    allows it), else by forward differences (backward at an upper bound).  ``points_only``
    (default: not M2D_IN_STEP): the rows are the N points' (``Problem.point_jacobian``);
    else all N + L rows of the residual kernel (forward differences)."""
    points = (not M2D_IN_STEP) if points_only is None else points_only
    if points and JACOBIAN == "closed" and problem.closed_form:
        return problem.point_jacobian_closed(x, idx)
    h = FD_STEP[idx].copy()
    h[x[idx] + h > hi[idx]] *= -1.0
    if points:
        return problem.point_jacobian(x, idx, h)
    poses = np.tile(x, (idx.size + 1, 1))
    poses[1 + np.arange(idx.size), idx] += h
    res = problem.residuals(poses)
    return res[0], ((res[1:] - res[0]) / h[:, None]).T


def refine(x: np.ndarray, f: float, lo: np.ndarray, hi: np.ndarray, active: np.ndarray,
           subject: Subject, frame: FrameData, settings: cost.CostSettings,
           iterations: int, method: str = "lm", evaluate=None,
           trunk_first: bool = True, problem: Problem | None = None,
           chord: bool = False) -> Refined:
    """The refined pose and its cost (see the module docstring); ``f`` is x's cost.

    ``evaluate(params, subject, frame, settings)`` scores the candidates (default: the
    cost's kernel, as ``cost.evaluate``).  With ``trunk_first`` and more than the trunk's
    dofs active, the root's six dofs (the trunk's place) are refined alone first, up to
    ``iterations`` each stage: moved as a rigid whole, the limbs keep their points, where a
    joint step from a pose centimetres off lets an arm grab the trunk's points.
    ``problem``: the (subject, frame, settings) kernels' arguments already built.
    ``chord``: iterations after a stage's first keep its Jacobian and normal matrix and
    re-score only the residuals (the chord method; "lm" only)."""
    if method not in ("lm", "scipy"):
        raise ValueError(f"refine method must be 'lm' or 'scipy'; got {method!r}")
    if problem is None:
        problem = Problem(subject, frame, settings)
    if evaluate is None:
        score = problem.evaluate
    else:
        def score(params):
            return np.asarray(evaluate(params, subject, frame, settings), np.float64)
    x = np.clip(np.asarray(x, np.float64), lo, hi)
    f = float(f)
    active = np.asarray(active, bool)
    trunk = active & TRUNK
    stages = [trunk, active] if trunk_first and trunk.any() and (active & ~TRUNK).any() \
        else [active]
    done = evals = 0
    for stage in stages:
        idx = np.flatnonzero(stage)
        if iterations <= 0 or idx.size == 0:
            continue
        if method == "lm":
            x, f, d, e = _lm(x, f, lo, hi, idx, problem, score, iterations, chord)
        else:
            x, f, d, e = _scipy(x, f, lo, hi, idx, problem, score, iterations)
        done, evals = done + d, evals + e
    return Refined(x, f, done, evals)


def _lm(x, f, lo, hi, idx, problem: Problem, score, iterations, chord=False):
    evals = done = 0
    lam = LAMBDA0
    for it in range(iterations):
        if it == 0 or not chord:
            r, jac = _jacobian(x, idx, hi, problem)
            evals += idx.size + 1
            w = _weights(r, problem.n_points, problem.n_limbs)
            a, g = normal_equations(jac, w, r)
        else:  # the first Jacobian, the residuals at the new pose
            r, _ = _jacobian(x, idx[:0], hi, problem)
            evals += 1
            if WEIGHTING != "plain":
                w = _weights(r, problem.n_points, problem.n_limbs)
            g = gradient(jac, w, r)
        moved = False
        for _retry in range(RETRIES + 1):
            lams = lam * _DAMPING
            cand = np.empty((lams.size, x.size))
            cand[:] = x
            cand[:, idx] += damped_steps(a, g, lams)
            np.minimum(np.maximum(cand, lo, out=cand), hi, out=cand)  # np.clip's numbers
            fc = score(cand)
            evals += cand.shape[0]
            k = int(np.argmin(fc))
            if fc[k] < f:
                x, f, done, moved = cand[k].copy(), float(fc[k]), done + 1, True
                lam = float(lams[k])
                break
            lam *= DAMPING[-1] / DAMPING[0] * 10.0  # shorter steps on the same Jacobian
        if not moved:
            break
    return x, f, done, evals


def _scipy(x, f, lo, hi, idx, problem: Problem, score, iterations):
    from scipy.optimize import least_squares

    n_points = problem.n_points
    evals = [0]
    base = x.copy()

    def full(z):
        p = base.copy()
        p[idx] = z
        return p

    def fun(z):
        evals[0] += 1
        return problem.residuals(full(z)[None])[0] * n_points

    def jac(z):
        _, j = _jacobian(full(z), idx, hi, problem, points_only=False)
        evals[0] += idx.size + 1
        return j * n_points

    lo_i, hi_i = lo[idx], hi[idx]
    free = hi_i > lo_i  # a dof pinned by its bounds stays out of the problem
    idx, lo_i, hi_i = idx[free], lo_i[free], hi_i[free]
    if idx.size == 0:
        return x, f, 0, 0
    # least_squares wants a strictly feasible start
    z0 = np.clip(x[idx], lo_i + 1e-9 * (hi_i - lo_i), hi_i - 1e-9 * (hi_i - lo_i))
    sol = least_squares(fun, z0, jac=jac, bounds=(lo_i, hi_i), method="trf", loss="soft_l1",
                        f_scale=EPS, x_scale=FD_STEP[idx] * 10, max_nfev=iterations)
    cand = np.clip(full(sol.x), lo, hi)
    fc = float(score(cand[None])[0])
    evals[0] += 1
    if fc < f:
        return cand, fc, int(sol.nfev), evals[0]
    return x, f, 0, evals[0]
