"""How well the calibration determined each limb: sds (1 sd, metres) and flags.

The sd of each log shape number is the larger of the Gauss-Newton posterior's (J^T J at
the optimum, residuals in noise units) and a leave-one-frame-out jackknife's.  A limb is
flagged when the data barely moved it (posterior sd > ``prior_ratio`` of the prior's),
when it is hardly seen, when it is seen far less than its mirror image, or -- upper arm
and forearm -- when the elbow never bends by ``min_bend`` degrees.
"""

from __future__ import annotations

import numpy as np

from .. import skeleton as sk
from .layout import ELBOWS, N_SHAPE, PAIRS, D, L
from .problem import JointProblem
from .settings import CalibrationSettings
from .solve import solve


def assess(prob: JointProblem, x: np.ndarray, jac: np.ndarray, s: CalibrationSettings,
           rad_sd: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict[str, list[str]]]:
    """Length sds (L,), radius sds (L,) and flags of the optimum ``x``; ``jac`` is the
    Jacobian there, ``rad_sd`` the silhouette's sds of the radii it fixed."""
    free = ~prob.fixed
    cov = np.zeros((x.size, x.size))
    cov[np.ix_(free, free)] = prob.covariance(jac[:, free])
    sd_log = np.sqrt(np.clip(np.diag(cov)[:2 * L], 0.0, None))
    sd_hess = sd_log.copy()  # "mostly prior" asks how far the data moved it: this one
    if s.jackknife and prob.k >= 3:
        # The Hessian's sd assumes the model right and the residuals independent; the
        # spread over leave-one-out fits also sees what varies from pose to pose.
        sd_log = np.maximum(sd_log, jackknife(prob, x, s))
    prior_sd = prob.prior_sd()
    lengths, radii, _, poses = prob.unpack(x)
    seg_len, seg_rad, _, _, rot, head = prob.geometry(x)
    _, arg = prob.data_distances(rot, head, seg_len, seg_rad)
    share = np.array([(arg == j).mean() for j in range(L)])
    flags: dict[str, list[str]] = {n: [] for n in sk.LIMBS}
    for j, n in enumerate(sk.LIMBS):
        if share[j] < s.min_share:
            flags[n].append(f"not seen ({100 * share[j]:.1f}% of points)")
        ratio = sd_hess[j] / prior_sd[j]
        if ratio > s.prior_ratio:
            flags[n].append(f"length mostly prior (sd {100 * ratio:.0f}% of the prior's)")
    # A limb seen far less than its mirror image: its length is the other side's.
    for a, b in PAIRS + tuple((r, q) for q, r in PAIRS):
        if share[a] < 0.3 * share[b] and share[a] >= s.min_share:
            flags[sk.LIMBS[a]].append(
                f"seen much less than {sk.LIMBS[b]} ({100 * share[a]:.1f}% vs "
                f"{100 * share[b]:.1f}% of points): follows the other side")
    for n, why in bend_flags(poses, s.min_bend).items():
        flags[n] += why
    radius_sd = np.where(prob.fixed[L:2 * L], rad_sd, radii * sd_log[L:])
    radius_sd = np.where(np.isfinite(radius_sd), radius_sd, radii * prior_sd[L:])
    return lengths * sd_log[:L], radius_sd, flags


def jackknife(prob: JointProblem, x: np.ndarray, s: CalibrationSettings) -> np.ndarray:
    """Leave-one-frame-out jackknife sd of the 18 log shape numbers: the joint fit re-run
    (warm, ``jackknife_iter`` steps) without each chosen frame in turn; sd =
    sqrt((K-1)/K * sum of squared deviations from their mean)."""
    k = prob.k
    est = []
    for drop in range(k):
        keep = [i for i in range(k) if i != drop]
        sub = JointProblem([prob.frames[i] for i in keep], s)
        sub.fixed[:N_SHAPE] = prob.fixed[:N_SHAPE]
        poses = x[N_SHAPE:].reshape(k, D)[keep]
        x2, _ = solve(sub, np.concatenate([x[:N_SHAPE], poses.ravel()]), s.jackknife_iter)
        est.append(x2[:2 * L])
    est = np.array(est)
    return np.sqrt((k - 1) / k * ((est - est.mean(axis=0)) ** 2).sum(axis=0))


def bend_flags(poses: np.ndarray, min_bend: float) -> dict[str, list[str]]:
    """Per limb, a reason if the elbow never bends by ``min_bend`` degrees in ``poses``
    (K,24): a straight arm shows its total length, not where the elbow is."""
    flags: dict[str, list[str]] = {n: [] for n in sk.LIMBS}
    for side, dof in ELBOWS.items():
        bend = float(np.max(np.asarray(poses)[:, dof]))
        if bend < min_bend:
            for n in (f"{side}_elbow", f"{side}_wrist"):
                flags[n].append(f"elbow never bends (max {bend:.0f} deg): split ambiguous")
    return flags
