"""The cost split into non-negative residuals, for the local refinement (engine.fitting.refine).

``residuals(params, subject, frame, settings)`` -> (P, N + L) float64: for every pose, the
first N columns are the points' truncated distances ``min(min_limbs D, tau) / N`` and the
last L the limbs' weighted model->data penalties ``m2d_w[li] * sum_samples,views / norm``
(as ``engine.fitting.cost.evaluate_limbs`` splits them), so every row sums to
``engine.fitting.cost.evaluate``.  ``nearest`` gives each point's limb (the correspondence:
the limb attaining the min, hands counting as their forearm).  One numba call, parallel over
poses (the finite-difference Jacobian's 1 + K poses at once).  ``normal_equations`` and ``damped_steps`` solve the refinement's damped normal equations for
several damping values (Cholesky, in numba: a 24 x 24 solve through a threaded BLAS costs
more in thread wake-ups than in arithmetic).  References: ``tests/support/naive.py``
(``residuals``, ``normal_equations``, ``damped_steps``).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from . import cost
from .data_term import BIG, d2m_one, hand_into, limb_into
from .fk_kernel import pose_one
from .frame_data import FrameData
from .jacobian import _analytic_jacobian
from .jit import JIT
from .model import Subject
from .model_term import m2d_one


@njit(parallel=True, **JIT)
def _residual_batch(params, lengths, radii, rest_rel, parent, axis_dof, order, trans_dof,
                    px, py, pz, kind, tau, m2d_w, st, sc, ss, cams, depth, hlen, hrad, ell,
                    out, arg_out):
    """out[p, :N] = min(D_i, tau) / N; out[p, N + li] = limb li's m2d share; arg_out[p, i]
    = point i's limb (when arg_out has P rows)."""
    nl = lengths.shape[0]
    n = px.shape[0]
    tau32 = np.float32(tau)
    r32 = radii.astype(np.float32)
    ell32 = ell.astype(np.float32)
    norm = nl * st.shape[0] * cams.shape[0]
    use_m2d = norm > 0 and np.any(m2d_w != 0.0)
    want_arg = arg_out.shape[0] == params.shape[0]
    inv_n = 1.0 / n
    for p in prange(params.shape[0]):
        rot, head, a, b, rot32 = pose_one(params[p], lengths, rest_rel, parent, axis_dof,
                                          order, trans_dof, ell)
        best = np.empty(n, np.float32)
        arg = np.zeros(n if want_arg else 0, np.int64)
        d2m_one(a, b, r32, hlen, hrad, ell32, rot32, px, py, pz, kind, tau32, best, arg)
        for i in range(n):
            out[p, i] = min(best[i], tau32) * inv_n
        if want_arg:
            for i in range(n):
                arg_out[p, i] = arg[i]
        if use_m2d:
            per = np.zeros(nl)
            m2d_one(rot, head, lengths, radii, kind, st, sc, ss, cams, depth, tau, m2d_w, per,
                    ell)
            for li in range(nl):
                out[p, n + li] = per[li] / norm
        else:
            for li in range(nl):
                out[p, n + li] = 0.0


@njit(**JIT)
def _limb_raw(li, a, b, r32, ell32, rot32, hlen, hrad, kind, px, py, pz, out):
    """out[i] = D(point i, limb li), its hand included (the nearer of the two)."""
    for i in range(px.shape[0]):
        out[i] = BIG
    noarg = np.empty(0, np.int64)
    limb_into(li, a, b, r32, ell32, rot32, kind, px, py, pz, out, noarg)
    if hlen[li] > 0.0:
        hand_into(li, a, b, hlen, hrad, kind, px, py, pz, out, noarg)


@njit(parallel=True, **JIT)
def _point_jacobian(params, h, lengths, radii, rest_rel, parent, axis_dof, order,
                    trans_dof, px, py, pz, kind, tau, hlen, hrad, ell, r0, jt):
    """Forward differences of the point residuals min(min_limbs D, tau) / N: r0 at
    params[0], jt[k, i] = (the residual at params[1 + k] - r0[i]) / h[k] (the Jacobian
    transposed, a column per row).  A limb whose segment a step does not move keeps its
    distances at params[0] (not scored again)."""
    nl = lengths.shape[0]
    n = px.shape[0]
    tau32 = np.float32(tau)
    r32 = radii.astype(np.float32)
    ell32 = ell.astype(np.float32)
    inv_n = 1.0 / n
    _, _, a0, b0, rot0 = pose_one(params[0], lengths, rest_rel, parent, axis_dof, order,
                                  trans_dof, ell)
    d0 = np.empty((nl, n), np.float32)
    for li in range(nl):
        _limb_raw(li, a0, b0, r32, ell32, rot0, hlen, hrad, kind, px, py, pz, d0[li])
    t0 = np.empty(n, np.float32)  # min(D, tau) at params[0]
    for i in range(n):
        best = d0[0, i]
        for li in range(1, nl):
            best = min(best, d0[li, i])
        t0[i] = min(best, tau32)
        r0[i] = t0[i] * inv_n
    for k in prange(params.shape[0] - 1):
        _, _, a, b, rot32 = pose_one(params[1 + k], lengths, rest_rel, parent, axis_dof,
                                     order, trans_dof, ell)
        best = np.empty(n, np.float32)
        tmp = np.empty(n, np.float32)
        for i in range(n):
            best[i] = BIG
        for li in range(nl):
            same = True
            for c in range(3):
                if a[li, c] != a0[li, c] or b[li, c] != b0[li, c]:
                    same = False
            if same:
                for i in range(n):
                    best[i] = min(best[i], d0[li, i])
            else:
                _limb_raw(li, a, b, r32, ell32, rot32, hlen, hrad, kind, px, py, pz, tmp)
                for i in range(n):
                    best[i] = min(best[i], tmp[i])
        scale = inv_n / h[k]
        for i in range(n):
            # exactly 0 where the point's truncated distance did not change
            jt[k, i] = (np.float64(min(best[i], tau32)) - np.float64(t0[i])) * scale


# positions in Problem._args (cost._args without params): lengths, radii, the 5 tables, px,
# py, pz, kind, tau, m2d_w, st, sc, ss, cams, depth, hlen, hrad, ell
_PX, _KIND, _CAMS, _HLEN = 7, 10, 16, 18
_STEP_ROWS = np.arange(1, len(cost.model.CANONICAL) + 1)  # poses[1 + k] is step k's


class Problem:
    """One (subject, frame, cost settings): the kernels' arguments checked and built once,
    for the many small calls of a refinement (the checks cost more than a 4-pose call)."""

    def __init__(self, subject: Subject, frame: FrameData, settings: cost.CostSettings):
        self.subject, self.frame, self.settings = subject, frame, settings
        self._args = cost._args(np.zeros((1, len(cost.model.CANONICAL))), subject, frame,
                                settings)[1:]
        self.n_points = int(frame.px.shape[0])
        self.n_limbs = int(len(subject.lengths))

    def on(self, frame: FrameData) -> Problem:
        """The same subject and cost settings on another frame from ``prepare_frame``
        (only the frame's arrays change; the rest is reused)."""
        new = object.__new__(Problem)
        new.subject, new.frame, new.settings = self.subject, frame, self.settings
        a = list(self._args)
        a[_PX:_PX + 3] = frame.px, frame.py, frame.pz
        a[_CAMS:_CAMS + 2] = frame.cams, frame.depth
        new._args = tuple(a)
        new.n_points = int(frame.px.shape[0])
        new.n_limbs = self.n_limbs
        return new

    def evaluate_limbs(self, params: np.ndarray) -> np.ndarray:
        """``cost.evaluate_limbs`` of (P, 24) poses, (P, L)."""
        params = np.ascontiguousarray(params, dtype=np.float64)
        out = np.empty((params.shape[0], self.n_limbs))
        cost._evaluate_limbs_batch(params, *self._args, out)
        return out

    def evaluate(self, params: np.ndarray) -> np.ndarray:
        """``cost.evaluate`` of (P, 24) poses (finite, as the swarm's), (P,)."""
        params = np.ascontiguousarray(params, dtype=np.float64)
        out = np.empty(params.shape[0])
        cost._evaluate_batch(params, *self._args, out)
        return out

    @property
    def closed_form(self) -> bool:
        """Whether ``point_jacobian_closed`` applies: the cylinder kind."""
        return self._args[_KIND] == 0

    def point_jacobian_closed(self, x: np.ndarray,
                              idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``point_jacobian``'s (r0 (N,), Jacobian (N, K)) in closed form
        (``engine.fitting.jacobian``; only where ``closed_form``)."""
        x = np.ascontiguousarray(x, dtype=np.float64)
        a = self._args
        r0 = np.empty(self.n_points)
        jt = np.empty((idx.size, self.n_points))
        _analytic_jacobian(x, np.ascontiguousarray(idx, np.int64), *a[:_KIND],
                           a[_KIND + 1], *a[_HLEN:_HLEN + 3], r0, jt)
        return r0, jt.T

    def point_jacobian(self, x: np.ndarray, idx: np.ndarray,
                       h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The point residuals at ``x`` (N,) and their forward-difference Jacobian (N, K)
        over dofs ``idx`` with steps ``h``: the residual kernel's first N columns, the min
        over limbs taken at every step, but a step re-scores only the limbs it moves.  The
        Jacobian is the transpose of a C-contiguous (K, N) array (what
        ``normal_equations`` reads)."""
        x = np.ascontiguousarray(x, dtype=np.float64)
        a = self._args
        poses = np.empty((idx.size + 1, x.size))
        poses[:] = x
        poses[_STEP_ROWS[:idx.size], idx] += h
        r0 = np.empty(self.n_points)
        jt = np.empty((idx.size, self.n_points))
        _point_jacobian(poses, np.ascontiguousarray(h, np.float64), *a[:_KIND + 2],
                        *a[_HLEN:_HLEN + 3], r0, jt)
        return r0, jt.T

    def residuals(self, params: np.ndarray) -> np.ndarray:
        """``residuals`` of (P, 24) poses, (P, N + L)."""
        params = np.ascontiguousarray(params, dtype=np.float64)
        out = np.empty((params.shape[0], self.n_points + self.n_limbs))
        _residual_batch(params, *self._args, out, np.empty((0, 0), np.int64))
        return out


def residuals(params: np.ndarray, subject: Subject, frame: FrameData,
              settings: cost.CostSettings | None = None, nearest: bool = False,
              ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """(P, N + L) residuals of every pose (rows sum to ``cost.evaluate``; settings None:
    the cost's defaults); with ``nearest`` also each point's limb, (P, N) int64."""
    settings = cost.CostSettings() if settings is None else settings
    args = cost._args(params, subject, frame, settings)
    p = args[0].shape[0]
    n = frame.px.shape[0]
    out = np.empty((p, n + len(subject.lengths)))
    arg = np.empty((p, n) if nearest else (0, 0), np.int64)
    _residual_batch(*args, out, arg)
    return (out, arg) if nearest else out


@njit(**JIT)
def _normal_equations(jt, w, r, a, g):
    """Lower triangle of a = J^T W J (the upper zero) and g = J^T W r from jt = J^T (K, M):
    dot products of the Jacobian's columns, four at a time."""
    k, m = jt.shape
    wp = np.empty(m)
    for p in range(k):
        s = 0.0
        for i in range(m):
            v = jt[p, i] * w[i]
            wp[i] = v
            s += v * r[i]
        g[p] = s
        for q in range(p + 1, k):
            a[p, q] = 0.0
        q = 0
        while q + 4 <= p + 1:
            s0 = s1 = s2 = s3 = 0.0
            for i in range(m):
                v = wp[i]
                s0 += v * jt[q, i]
                s1 += v * jt[q + 1, i]
                s2 += v * jt[q + 2, i]
                s3 += v * jt[q + 3, i]
            a[p, q], a[p, q + 1], a[p, q + 2], a[p, q + 3] = s0, s1, s2, s3
            q += 4
        while q <= p:
            s0 = 0.0
            for i in range(m):
                s0 += wp[i] * jt[q, i]
            a[p, q] = s0
            q += 1


@njit(**JIT)
def _gradient(jt, w, r, g):
    """g = J^T W r from jt = J^T (K, M)."""
    k, m = jt.shape
    for p in range(k):
        s = 0.0
        for i in range(m):
            s += jt[p, i] * w[i] * r[i]
        g[p] = s


@njit(**JIT)
def _damped_steps(a, g, lams, out):
    """out[t] = -(A + lams[t] diag(A))^-1 g, A given by its lower triangle."""
    k = g.shape[0]
    big = 0.0
    for p in range(k):
        big = max(big, a[p, p])
    floor = 1e-9 * max(big, 1e-30)
    chol = np.empty((k, k))
    y = np.empty(k)
    for t in range(lams.shape[0]):
        # Cholesky of the damped (symmetric positive definite) matrix, lower triangle
        for p in range(k):
            d = max(a[p, p], floor)
            for q in range(p + 1):
                s = a[p, q] + (lams[t] * d if p == q else 0.0)
                for j in range(q):
                    s -= chol[p, j] * chol[q, j]
                if p == q:
                    chol[p, p] = np.sqrt(max(s, 1e-300))
                else:
                    chol[p, q] = s / chol[q, q]
        for p in range(k):
            s = -g[p]
            for j in range(p):
                s -= chol[p, j] * y[j]
            y[p] = s / chol[p, p]
        for p in range(k - 1, -1, -1):
            s = y[p]
            for j in range(p + 1, k):
                s -= chol[j, p] * out[t, j]
            out[t, p] = s / chol[p, p]


def normal_equations(jac: np.ndarray, w: np.ndarray,
                     r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A = J^T diag(w) J (lower triangle filled, the upper zero) and g = J^T diag(w) r;
    jac (M, K) (read as its transpose: no copy when that is C-contiguous, as
    ``Problem.point_jacobian`` gives it), w and r (M,) float64."""
    jt = np.ascontiguousarray(np.asarray(jac, dtype=np.float64).T)
    a = np.empty((jt.shape[0], jt.shape[0]))
    g = np.empty(jt.shape[0])
    _normal_equations(jt, np.ascontiguousarray(w, np.float64),
                      np.ascontiguousarray(r, np.float64), a, g)
    return a, g


def gradient(jac: np.ndarray, w: np.ndarray, r: np.ndarray) -> np.ndarray:
    """g = J^T diag(w) r alone (``normal_equations``' second half); jac (M, K)."""
    jt = np.ascontiguousarray(np.asarray(jac, dtype=np.float64).T)
    g = np.empty(jt.shape[0])
    _gradient(jt, np.ascontiguousarray(w, np.float64), np.ascontiguousarray(r, np.float64), g)
    return g


def damped_steps(a: np.ndarray, g: np.ndarray, lams: np.ndarray) -> np.ndarray:
    """Levenberg-Marquardt steps (len(lams), K): ``-(A + lam diag(A))^-1 g``, A (K, K) by
    its lower triangle (diag(A) floored at 1e-9 of its largest entry, so a dof the
    residuals do not see stays put)."""
    out = np.empty((len(lams), g.shape[0]))
    _damped_steps(np.ascontiguousarray(a, np.float64), np.ascontiguousarray(g, np.float64),
                  np.ascontiguousarray(lams, np.float64), out)
    return out
