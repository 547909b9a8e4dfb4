"""Numba kernel of the calibration's data term (``engine.calibration.problem.JointProblem``).

Every residual evaluation of the joint fit measures each point of each chosen frame
against every segment (K frames x N points x 11 segments), and the finite-difference
Jacobian evaluates it many times.  ``data_distances`` validates and calls the private
kernel; ``tests/support/naive.py::calib_data_distances`` is its plain-numpy reference.

float64, not the fitter's float32: the residuals are differenced over steps of 0.1 % of
a length (~0.1 mm), where float32's 0.06 um rounding on a 1 m coordinate would cost the
Jacobian three significant digits.
"""

from __future__ import annotations

import numba
import numpy as np

from ..fitting.jit import JIT


def data_distances(
    px: np.ndarray, py: np.ndarray, pz: np.ndarray, axis: np.ndarray, head: np.ndarray,
    lengths: np.ndarray, radii: np.ndarray, round_lo: np.ndarray, round_hi: np.ndarray,
    softmin: float, across: np.ndarray | None = None, aspect: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Soft-minimum distance of every point to the segments' surfaces, and the nearest one.

    px, py, pz (K,N) float64 point coordinates; axis, head (K,S,3) each segment's unit
    axis and start; lengths, radii (S,); round_lo, round_hi (S,) bool: that end is a
    sphere of the segment's radius about the joint instead of a flat disc's rim.
    ``aspect`` (S,) (default all 1: circles) gives a segment of another aspect k an
    elliptic side, the fitter's (``engine.fitting.cost.limb_ellipses``): half-width
    2 r / (1 + k) along ``across`` (K,S,3, each segment's unit X axis), half-depth k times
    that along X x axis, its radial distance ``rho - rho / sqrt(q)`` as the fitter's kernel
    has it; a rounded end of such a segment is the half-ellipsoid of those semi-axes and r
    along the axis (the fitter's elliptic cap).
    Returns soft (K,N) float64 (``dmin - t log sum exp(-(d - dmin)/t)``) and arg (K,N)
    int64 (index of the nearest segment).
    """
    px, py, pz = (np.ascontiguousarray(a, dtype=np.float64) for a in (px, py, pz))
    if px.ndim != 2 or py.shape != px.shape or pz.shape != px.shape:
        raise ValueError(f"px, py, pz must be (K,N) alike; got {px.shape}, {py.shape}, "
                         f"{pz.shape}")
    k = px.shape[0]
    axis = np.ascontiguousarray(axis, dtype=np.float64)
    head = np.ascontiguousarray(head, dtype=np.float64)
    if axis.ndim != 3 or axis.shape[0] != k or axis.shape[2] != 3 or head.shape != axis.shape:
        raise ValueError(f"axis, head must be (K,S,3) with K={k}; got {axis.shape}, "
                         f"{head.shape}")
    s = axis.shape[1]
    lengths, radii = (np.ascontiguousarray(a, dtype=np.float64) for a in (lengths, radii))
    round_lo, round_hi = (np.ascontiguousarray(a, dtype=np.bool_) for a in (round_lo, round_hi))
    for name, a in (("lengths", lengths), ("radii", radii), ("round_lo", round_lo),
                    ("round_hi", round_hi)):
        if a.shape != (s,):
            raise ValueError(f"{name} must be ({s},); got {a.shape}")
    if not softmin > 0:
        raise ValueError(f"softmin must be > 0; got {softmin}")
    aspect = np.ones(s) if aspect is None else np.ascontiguousarray(aspect, dtype=np.float64)
    if aspect.shape != (s,) or not np.all((aspect > 0.0) & (aspect <= 3.0)):
        raise ValueError(f"aspect must be ({s},) in (0, 3]; got {aspect!r}")
    if np.any(aspect != 1.0):
        if across is None or np.shape(across) != axis.shape:
            raise ValueError("across must be (K,S,3) like axis where an aspect is not 1")
        across = np.ascontiguousarray(across, dtype=np.float64)
    else:
        across = np.zeros_like(axis)
    deep = np.ascontiguousarray(np.cross(across, axis))
    soft = np.empty(px.shape)
    arg = np.empty(px.shape, dtype=np.int64)
    _kernel(px, py, pz, axis, head, lengths, radii, round_lo, round_hi, float(softmin),
            across, deep, aspect, soft, arg)
    return soft, arg


@numba.njit(parallel=True, **JIT)
def _kernel(px, py, pz, axis, head, lengths, radii, round_lo, round_hi, t, across, deep,
            aspect, soft, arg):
    k, n = px.shape
    s = lengths.shape[0]
    for idx in numba.prange(k * n):
        f = idx // n
        i = idx - f * n
        x, y, z = px[f, i], py[f, i], pz[f, i]
        d = np.empty(s)
        best = 1e30
        which = 0
        for j in range(s):
            dx = x - head[f, j, 0]
            dy = y - head[f, j, 1]
            dz = z - head[f, j, 2]
            along = dx * axis[f, j, 0] + dy * axis[f, j, 1] + dz * axis[f, j, 2]
            rho2 = max(dx * dx + dy * dy + dz * dz - along * along, 0.0)
            r = radii[j]
            ln = lengths[j]
            elliptic = aspect[j] != 1.0
            sa = 2.0 * r / (1.0 + aspect[j])
            sb = aspect[j] * sa
            lx = 0.0
            lz = 0.0
            if elliptic:
                lx = dx * across[f, j, 0] + dy * across[f, j, 1] + dz * across[f, j, 2]
                lz = dx * deep[f, j, 0] + dy * deep[f, j, 1] + dz * deep[f, j, 2]
            e = along if along < 0.0 else along - ln  # past the nearer end, if rounded
            if (along < 0.0 and round_lo[j]) or (along > ln and round_hi[j]):
                if elliptic:  # the fitter's elliptic cap
                    rp = np.sqrt(rho2 + e * e)
                    q = (lx / sa) ** 2 + (e / r) ** 2 + (lz / sb) ** 2
                    dj = abs(rp - rp / np.sqrt(q)) if q > 1e-24 else sb
                else:
                    dj = abs(np.sqrt(rho2 + e * e) - r)
            else:
                if elliptic:  # elliptic side: the fitter's radial distance
                    rp = np.sqrt(rho2)
                    q = (lx / sa) ** 2 + (lz / sb) ** 2
                    radial = rp - rp / np.sqrt(q) if q > 1e-24 else -sb
                else:
                    radial = np.sqrt(rho2) - r
                past = max(max(-along, along - ln), 0.0)
                dj = np.sqrt(radial * radial + past * past)
            d[j] = dj
            if dj < best:
                best = dj
                which = j
        acc = 0.0
        for j in range(s):
            acc += np.exp(-(d[j] - best) / t)
        soft[f, i] = best - t * np.log(acc)
        arg[f, i] = which
