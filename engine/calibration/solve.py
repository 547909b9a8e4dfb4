"""The joint fit's solve: bounded nonlinear least squares over the free variables.

``solve(prob, x0, max_iter)`` returns the optimum and {"cost" (0.5 sum r^2), "iterations",
"jac" (the Jacobian at the last step, a column per variable)}; ``jacobian`` is the
forward-difference Jacobian, grouped by its pattern (a frame's rows depend on its own pose
and on the shape).
"""

from __future__ import annotations

import numpy as np

from .layout import N_SHAPE, D
from .problem import JointProblem


def solve(prob: JointProblem, x0: np.ndarray, max_iter: int) -> tuple[np.ndarray, dict]:
    """Levenberg-Marquardt on the normal equations, projected onto the bounds.

    The problem is small in variables (19 + 24 K) and large in rows, so J^T J is cheap
    to form and solve.  The variables in ``prob.fixed`` are held still.
    """
    # Ours, not scipy.optimize.least_squares (trf + jac_sparsity): at about the same time,
    # its subjects fitted the real-capture benchmark worse (docs/calibration.md).
    lo, hi = prob.bounds()
    x = np.clip(x0, lo, hi)
    r = prob.residuals(x)
    f = 0.5 * float(r @ r)
    lam = 1e-3
    jac = None
    it = 0
    for _ in range(max_iter):
        it += 1
        jac = jacobian(prob, x, base=r, bounds=(lo, hi))
        free = ~prob.fixed
        jf = jac[:, free]
        g = jf.T @ r
        h = jf.T @ jf
        diag = np.diag(h).copy() + 1e-9
        improved = False
        for _ in range(12):
            step = np.zeros_like(x)
            step[free] = np.linalg.solve(h + lam * np.diag(diag), -g)
            xn = np.clip(x + step, lo, hi)
            rn = prob.residuals(xn)
            fn = 0.5 * float(rn @ rn)
            if fn < f:
                improved = True
                break
            lam *= 4.0
        if not improved:
            break
        rel = (f - fn) / max(f, 1e-12)
        x, r, f = xn, rn, fn
        lam = max(lam / 3.0, 1e-7)
        if rel < 1e-5:
            break
    if jac is None:
        jac = jacobian(prob, x, base=r, bounds=(lo, hi))
    return x, {"cost": f, "iterations": it, "jac": jac}


def jacobian(prob: JointProblem, x: np.ndarray, base: np.ndarray | None = None,
             bounds: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Dense forward-difference Jacobian, exploiting its pattern: one evaluation per
    shape variable and one per pose dof (that dof moved in every frame at once, since
    a frame's residuals depend only on its own pose)."""
    r0 = prob.residuals(x) if base is None else base
    h = prob.steps()
    if bounds is not None:
        h = np.where(x + h > bounds[1], -h, h)
    jac = np.zeros((r0.size, x.size))
    for i in range(N_SHAPE):
        xp = x.copy()
        xp[i] += h[i]
        jac[:, i] = (prob.residuals(xp) - r0) / h[i]
    owner = prob.row_frame()
    for j in range(D):
        cols = N_SHAPE + j + D * np.arange(prob.k)
        xp = x.copy()
        xp[cols] += h[cols]
        diff = prob.residuals(xp) - r0
        for k, c in enumerate(cols):
            rows = owner == k
            jac[rows, c] = diff[rows] / h[c]
    return jac
