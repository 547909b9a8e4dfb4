"""Radii from the silhouette: each limb's half-width across the line of sight.

``silhouette(prob, x, s)`` gives the radii of the limbs in ``s.silhouette`` from the
chosen frames' points (median over frames, left and right pooled) and their sd.
"""

from __future__ import annotations

import numpy as np

from .. import skeleton as sk
from .layout import PAIRS, L
from .problem import JointProblem
from .settings import CalibrationSettings


def silhouette_radii(prob: JointProblem, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each limb's half-width as the sensors see it, per frame (K,9), NaN if unseen.

    The points assigned to a limb, measured across its axis and across the line of
    sight: the 98th percentile of that offset, / 0.99.  Unlike the radius the cost
    prefers (the curvature of the visible front), this is the width a cylinder must
    have to cover the silhouette.
    """
    seg_len, seg_rad, _, _, rot, head = prob.geometry(x)
    _, arg = prob.data_distances(rot, head, seg_len, seg_rad)
    out = np.full((prob.k, L), np.nan)
    counts = np.zeros((prob.k, L), dtype=int)
    for k, f in enumerate(prob.frames):
        sensor = f.fd.sensors.mean(axis=0)
        for j in range(L):
            pts = prob.pts[k][arg[k] == j]
            counts[k, j] = pts.shape[0]
            if pts.shape[0] < 8:
                continue
            axis = rot[k, j, :, 1]
            ap = pts - head[k, j]
            t = ap @ axis
            perp = ap - t[:, None] * axis
            # Only points beside the bone and near its surface: a hand raised beside
            # the head is nearest the head, and counted made a 180 mm head radius
            # (true 80) that then grew the head into the arm (wave-left-hand).
            near = ((t >= 0.0) & (t <= seg_len[j])
                    & (np.linalg.norm(perp, axis=1) <= prob.s.silhouette_reach * seg_rad[j]))
            pts, perp = pts[near], perp[near]
            if pts.shape[0] < 8:
                continue
            view = pts - sensor
            lat = np.cross(axis, view)
            lat /= np.linalg.norm(lat, axis=1, keepdims=True) + 1e-12
            off = np.abs(np.einsum("ij,ij->i", perp, lat))
            out[k, j] = np.percentile(off, 98.0) / 0.99
    return out, counts


def silhouette(prob: JointProblem, x: np.ndarray,
               s: CalibrationSettings) -> tuple[np.ndarray, np.ndarray]:
    """Radii from the silhouette half-widths (median over frames, left and right pooled),
    turned into the model's radius by each limb's cross-section (``s.section``), and their
    sd (robust spread over frames / sqrt(frames)); limbs never seen keep their radius."""
    _, radii, _, _ = prob.unpack(x)
    per, _ = silhouette_radii(prob, x)
    for a, b in PAIRS:  # one body, two sides: pool them
        both = np.concatenate([per[:, a], per[:, b]])
        per[:, a] = per[:, b] = np.nanmedian(both) if np.isfinite(both).any() else np.nan
    ratio = np.ones(L)
    for name, r in s.section:
        ratio[sk.LIMBS.index(name)] = r
    seen = np.isfinite(per).sum(axis=0)
    med = np.array([np.nanmedian(per[:, j]) if seen[j] else np.nan for j in range(L)])
    est = np.where(seen > 0, med * (1.0 + ratio) / 2.0, radii)
    # Robust spread (1.4826 MAD): one frame with an arm against the trunk must not set it.
    spread = np.array([1.4826 * np.nanmedian(np.abs(per[:, j] - med[j])) if seen[j] > 1
                       else np.nan for j in range(L)])
    sd = spread * (1.0 + ratio) / 2.0 / np.sqrt(np.maximum(seen, 1))
    return est, sd
