"""The data->model term: mean over points of min(min_limbs D(point, limb), tau).

D is ``| |p - segment| - r |`` for ``kind`` "cylinder" (the distance to the limb's capsule
surface; an elliptic cross-section for limbs given semi-axes) or the paper's
``| |p-a| + |p-b| - sqrt(L^2 + 4 r^2) | / 2`` for "endpoints" (zero on the prolate spheroid
with foci a, b and equatorial radius r).  A forearm may carry a hand segment (see
``engine.fitting.cost.hand_geometry``).  Layout: limbs outside, points inside (three
contiguous float32 arrays, so the inner loop vectorises); distances float32, sums float64.
``kernel_data_to_model`` is the validating public wrapper; reference: ``tests/support/naive.py``
(``data_to_model``, ``limb_distances``).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from .jit import JIT

KIND_CYLINDER = 0
KIND_ENDPOINTS = 1
KINDS = {"cylinder": KIND_CYLINDER, "endpoints": KIND_ENDPOINTS}
BIG = np.float32(3.0e38)  # "no distance yet"; finite so fastmath stays exact


@njit(**JIT)
def _limb_distances(ax, ay, az, bx, by, bz, r, kind, px, py, pz, best, arg, li):
    """best[i] = min(best[i], D(point i, limb)); arg[i] = li where it improved (if arg given).

    cylinder: D = | |p - closest point of segment ab| - r |  (distance to the surface)
    endpoints: D = | |p-a| + |p-b| - sqrt(L^2 + 4 r^2) | / 2  (the paper's sum of end-point
    distances, made zero on the prolate spheroid with foci a, b and equatorial radius r, and
    halved so it is ~metric along the axis)
    """
    n = px.shape[0]
    zero = np.float32(0.0)
    one = np.float32(1.0)
    abx = bx - ax
    aby = by - ay
    abz = bz - az
    l2 = abx * abx + aby * aby + abz * abz
    track = arg.shape[0] > 0
    if kind == 0:
        inv = one / l2 if l2 > zero else zero
        if track:
            for i in range(n):
                apx = px[i] - ax
                apy = py[i] - ay
                apz = pz[i] - az
                t = (apx * abx + apy * aby + apz * abz) * inv
                t = min(max(t, zero), one)
                dx = apx - t * abx
                dy = apy - t * aby
                dz = apz - t * abz
                d = abs(np.sqrt(dx * dx + dy * dy + dz * dz) - r)
                if d < best[i]:
                    best[i] = d
                    arg[i] = li
        else:
            for i in range(n):
                apx = px[i] - ax
                apy = py[i] - ay
                apz = pz[i] - az
                t = (apx * abx + apy * aby + apz * abz) * inv
                t = min(max(t, zero), one)
                dx = apx - t * abx
                dy = apy - t * aby
                dz = apz - t * abz
                d = abs(np.sqrt(dx * dx + dy * dy + dz * dz) - r)
                best[i] = min(best[i], d)
    else:
        s = np.sqrt(l2 + np.float32(4.0) * r * r)
        half = np.float32(0.5)
        for i in range(n):
            apx = px[i] - ax
            apy = py[i] - ay
            apz = pz[i] - az
            bpx = px[i] - bx
            bpy = py[i] - by
            bpz = pz[i] - bz
            d = abs(np.sqrt(apx * apx + apy * apy + apz * apz)
                    + np.sqrt(bpx * bpx + bpy * bpy + bpz * bpz) - s) * half
            if track:
                if d < best[i]:
                    best[i] = d
                    arg[i] = li
            else:
                best[i] = min(best[i], d)


@njit(**JIT)
def _ell_distances(hx, hy, hz, rot, ln, sa, sb, sc, px, py, pz, best, arg, li):
    """Like ``_limb_distances`` (cylinder) for a limb of elliptic cross-section.

    In the bone's frame (head h, axes rot[:, 0..2] = X, Y along the limb, Z; float32) the
    point's offset from the nearest axis point is (x, y - clamp(y, 0, ln), z); with
    q = (x/sa)^2 + (y'/sc)^2 + (z/sb)^2 its radial distance to the surface (semi-axes sa
    along X, sb along Z, sc along Y on the end caps) is | rho - rho / sqrt(q) |, rho the
    offset's length (exact on the axes of the ellipse, a close approximation between them
    for aspect ratios >= 0.5; sb on the axis itself).
    """
    n = px.shape[0]
    zero = np.float32(0.0)
    one = np.float32(1.0)
    ia = one / sa
    ib = one / sb
    ic = one / sc
    track = arg.shape[0] > 0
    for i in range(n):
        dx = px[i] - hx
        dy = py[i] - hy
        dz = pz[i] - hz
        lx = dx * rot[0, 0] + dy * rot[1, 0] + dz * rot[2, 0]
        ly = dx * rot[0, 1] + dy * rot[1, 1] + dz * rot[2, 1]
        lz = dx * rot[0, 2] + dy * rot[1, 2] + dz * rot[2, 2]
        ly = ly - min(max(ly, zero), ln)
        rho = np.sqrt(lx * lx + ly * ly + lz * lz)
        ex = lx * ia
        ey = ly * ic
        ez = lz * ib
        q = ex * ex + ey * ey + ez * ez
        d = abs(rho - rho / np.sqrt(q)) if q > np.float32(1e-12) else sb
        if track:
            if d < best[i]:
                best[i] = d
                arg[i] = li
        else:
            best[i] = min(best[i], d)


@njit(**JIT)
def hand_tip(a, b, hlen, li):
    """(x, y, z) float32 of limb li's hand tip: from its tail b along (b - a), hlen[li] long."""
    dx = b[li, 0] - a[li, 0]
    dy = b[li, 1] - a[li, 1]
    dz = b[li, 2] - a[li, 2]
    ln = np.sqrt(dx * dx + dy * dy + dz * dz)
    k = hlen[li] / ln if ln > 0.0 else np.float32(0.0)
    return b[li, 0] + k * dx, b[li, 1] + k * dy, b[li, 2] + k * dz


@njit(**JIT)
def limb_into(li, a, b, radii, ell, rot32, kind, px, py, pz, best, arg):
    """best[i] = min(best[i], D(point i, limb li)) (its elliptic cross-section where
    ell[li, 0] > 0, cylinder kind); arg[i] = li where it improved (if arg given)."""
    if kind == 0 and ell[li, 0] > 0.0:
        dx = b[li, 0] - a[li, 0]
        dy = b[li, 1] - a[li, 1]
        dz = b[li, 2] - a[li, 2]
        _ell_distances(a[li, 0], a[li, 1], a[li, 2], rot32[li],
                       np.sqrt(dx * dx + dy * dy + dz * dz), ell[li, 0], ell[li, 1],
                       ell[li, 2], px, py, pz, best, arg, li)
    else:
        _limb_distances(a[li, 0], a[li, 1], a[li, 2], b[li, 0], b[li, 1], b[li, 2],
                        radii[li], kind, px, py, pz, best, arg, li)


@njit(**JIT)
def hand_into(li, a, b, hlen, hrad, kind, px, py, pz, best, arg):
    """As ``limb_into`` for limb li's hand (hlen[li] > 0), a segment from b to its tip."""
    tx, ty, tz = hand_tip(a, b, hlen, li)
    _limb_distances(b[li, 0], b[li, 1], b[li, 2], tx, ty, tz, hrad[li], kind, px, py, pz,
                    best, arg, li)


@njit(**JIT)
def d2m_one(a, b, radii, hlen, hrad, ell, rot32, px, py, pz, kind, tau, best, arg):
    """Mean over points of min(min_limbs D, tau) for one particle (float64).

    A limb with ``hlen[li] > 0`` carries a hand: a second segment from its tail b along
    (b - a) of length hlen[li] and radius hrad[li], scored with the same D; points it
    explains count as limb li's (``arg``).  A limb with ``ell[li, 0] > 0`` (cylinder kind
    only) has an elliptic cross-section of semi-axes ell[li] (X, Z, caps) in the frame
    ``rot32[li]`` (``_ell_distances``).
    """
    n = px.shape[0]
    for i in range(n):
        best[i] = BIG
    for li in range(a.shape[0]):
        limb_into(li, a, b, radii, ell, rot32, kind, px, py, pz, best, arg)
    for li in range(a.shape[0]):
        if hlen[li] > 0.0:
            hand_into(li, a, b, hlen, hrad, kind, px, py, pz, best, arg)
    total = 0.0
    for i in range(n):
        total += min(best[i], tau)
    return total / n


@njit(parallel=True, **JIT)
def _d2m_batch(a, b, radii, hlen, hrad, px, py, pz, kind, tau, out):
    """out[p] = data->model term of particle p; a, b (P,L,3) float32, radii, hlen, hrad (L,)
    float32 (hlen 0: no hand)."""
    n = px.shape[0]
    noarg = np.empty(0, np.int64)
    noell = np.zeros((a.shape[1], 3), np.float32)
    norot = np.zeros((a.shape[1], 3, 3), np.float32)
    for p in prange(a.shape[0]):
        best = np.empty(n, np.float32)
        out[p] = d2m_one(a[p], b[p], radii, hlen, hrad, noell, norot, px, py, pz, kind, tau,
                          best, noarg)


def _f32(name: str, a: object, shape: tuple) -> np.ndarray:
    if not isinstance(a, np.ndarray):
        raise ValueError(f"{name} must be a numpy array; got {type(a).__name__}")
    if a.dtype != np.float32:
        raise ValueError(f"{name} must be float32; got {a.dtype}")
    if a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape)):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {want}; got {a.shape}")
    if not a.flags.c_contiguous:
        raise ValueError(f"{name} must be C-contiguous")
    return a


def kernel_data_to_model(
    a: np.ndarray,
    b: np.ndarray,
    radii: np.ndarray,
    px: np.ndarray,
    py: np.ndarray,
    pz: np.ndarray,
    *,
    kind: str = "cylinder",
    tau: float = 0.10,
    hand_lengths: np.ndarray | None = None,
    hand_radii: np.ndarray | None = None,
) -> np.ndarray:
    """The raw data->model kernel: mean over points of min(min_limbs D, tau), (P,) float64.

    a, b: limb heads and tails (P,L,3) float32 C-contiguous; radii (L,) float32; px, py, pz
    (N,) float32 C-contiguous; hand_lengths, hand_radii (L,) float32 or None (no hands; see
    ``engine.fitting.cost.hand_geometry``).  Strict: no conversions, ValueError on anything else.
    """
    a = _f32("a", a, (None, None, 3))
    b = _f32("b", b, a.shape)
    radii = _f32("radii", radii, (a.shape[1],))
    if (hand_lengths is None) != (hand_radii is None):
        raise ValueError("give both hand_lengths and hand_radii, or neither")
    if hand_lengths is None:
        hand_lengths = np.zeros(a.shape[1], np.float32)
        hand_radii = np.zeros(a.shape[1], np.float32)
    hand_lengths = _f32("hand_lengths", hand_lengths, (a.shape[1],))
    hand_radii = _f32("hand_radii", hand_radii, (a.shape[1],))
    px = _f32("px", px, (None,))
    py = _f32("py", py, px.shape)
    pz = _f32("pz", pz, px.shape)
    if px.shape[0] == 0:
        raise ValueError("no points")
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {sorted(KINDS)}; got {kind!r}")
    if not (np.isfinite(tau) and tau > 0):
        raise ValueError(f"tau must be positive; got {tau!r}")
    out = np.empty(a.shape[0])
    _d2m_batch(a, b, radii, hand_lengths, hand_radii, px, py, pz, KINDS[kind], np.float32(tau),
               out)
    return out

