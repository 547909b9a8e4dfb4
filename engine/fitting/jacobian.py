"""The points' residual Jacobian in closed form, for the cylinder cost (elliptic limbs included).

Residual i is ``min(D_i, tau) / N`` with ``D_i = | |p_i - c_i| - r |``, ``c_i`` the
nearest point of the nearest limb's (or its hand's) segment.  A dof moves that segment
rigidly: a translation at velocity ``e_k``; an Euler turn of bone j about its world axis
``w`` through the bone's head ``o``, every limb below j with it (``c' = w x (c - o)``).
With the unit normal ``n = (p - c) / |p - c|`` (the closest point's own slide along the
segment is normal to ``n``), ``dD = -sign(|p - c| - r) n . c'``, zero where ``D >= tau``,
for a point on the axis, and for dofs that do not move the nearest limb.  A limb of
elliptic cross-section (``engine.fitting.data_term._ell_distances``) has D's gradient
``G`` in the point instead of ``sign n``: moving the limb rigidly moves the point the
other way in its frame, so ``dD = -G . (e_k)`` and ``-w . ((p - o) x G)``.  The min over
limbs is taken at the pose (a step that would change a point's nearest limb is not
seen; forward differences see it).  One pass over the limbs, then a vectorised loop per
dof.  Distances and ``r0`` are the cost kernel's own float32 numbers.  Reference: central
differences of ``tests/support/naive.py``'s residuals (``tests/test_refine.py``).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .data_term import d2m_one, hand_tip
from .fk_kernel import pose_one
from .jit import JIT


@njit(**JIT)
def _closest(ax, ay, az, bx, by, bz, px, py, pz):
    """(closest point of segment ab to p, float64 x, y, z)."""
    abx, aby, abz = bx - ax, by - ay, bz - az
    l2 = abx * abx + aby * aby + abz * abz
    t = 0.0
    if l2 > 0.0:
        t = ((px - ax) * abx + (py - ay) * aby + (pz - az) * abz) / l2
        t = min(max(t, 0.0), 1.0)
    return ax + t * abx, ay + t * aby, az + t * abz


@njit(**JIT)
def _analytic_jacobian(x, idx, lengths, radii, rest_rel, parent, axis_dof, order, trans_dof,
                       px, py, pz, tau, hlen, hrad, ell, r0, jt):
    """r0[i] = min(D_i, tau) / N at pose ``x`` (24,); jt[k, i] = d r_i / d x[idx[k]]
    (per metre or degree); cylinder kind; ``ell`` (L, 4) ``cost.limb_ellipses`` (semi-axes,
    rows of 0 circular, and each surface's forward offset)."""
    nl = lengths.shape[0]
    n = px.shape[0]
    nd = x.shape[0]
    rot, head, a, b, rot32 = pose_one(x, lengths, rest_rel, parent, axis_dof, order,
                                      trans_dof, ell)
    r32 = radii.astype(np.float32)
    tau32 = np.float32(tau)
    inv_n = 1.0 / n
    # the nearest limb of every point (hands counting as their forearm): the cost kernel's
    best = np.empty(n, np.float32)
    arg = np.zeros(n, np.int64)
    ell32 = ell.astype(np.float32)
    d2m_one(a, b, r32, hlen, hrad, ell32, rot32, px, py, pz, 0, tau32, best, arg)
    hb = np.zeros((nl, 3), np.float32)  # hand tips, as d2m_one places them
    for li in range(nl):
        if hlen[li] > 0.0:
            hb[li, 0], hb[li, 1], hb[li, 2] = hand_tip(a, b, hlen, li)
    # per point: sign(|p - c| - r) / N (0 if clamped), the normal n and c x n
    g = np.zeros(n)
    nrm = np.zeros((3, n))
    cxn = np.zeros((3, n))
    # each elliptic limb's length and inverse semi-axes (X, Z, the caps along Y), once
    eln = np.zeros(nl)
    inv = np.zeros((nl, 3))
    for li in range(nl):
        if ell32[li, 0] > 0.0:
            dx, dy, dz = b[li, 0] - a[li, 0], b[li, 1] - a[li, 1], b[li, 2] - a[li, 2]
            eln[li] = np.float64(np.sqrt(dx * dx + dy * dy + dz * dz))
            for c in range(3):
                inv[li, c] = 1.0 / np.float64(ell32[li, c])
    for i in range(n):
        t = min(best[i], tau32)
        r0[i] = t * inv_n
        if best[i] >= tau32:
            continue
        li = arg[i]
        p0, p1, p2 = np.float64(px[i]), np.float64(py[i]), np.float64(pz[i])
        if ell32[li, 0] > 0.0:
            # elliptic limb: D = |f|, f = rho (1 - q^-1/2) in the bone's frame, so
            # df = (1 - q^-1/2) drho + rho q^-3/2 dq / 2 (the capsule rule where its hand
            # is the nearer surface)
            v0 = p0 - np.float64(a[li, 0])
            v1 = p1 - np.float64(a[li, 1])
            v2 = p2 - np.float64(a[li, 2])
            lx = v0 * rot32[li, 0, 0] + v1 * rot32[li, 1, 0] + v2 * rot32[li, 2, 0]
            ly = v0 * rot32[li, 0, 1] + v1 * rot32[li, 1, 1] + v2 * rot32[li, 2, 1]
            lz = v0 * rot32[li, 0, 2] + v1 * rot32[li, 1, 2] + v2 * rot32[li, 2, 2]
            ly = ly - min(max(ly, 0.0), eln[li])  # 0 beside the axis: no derivative along it
            ia, ib, ic = inv[li, 0], inv[li, 1], inv[li, 2]
            q = (lx * ia) ** 2 + (ly * ic) ** 2 + (lz * ib) ** 2
            rho = np.sqrt(lx * lx + ly * ly + lz * lz)
            if q <= 1e-12 or rho <= 1e-12:  # on the axis: D is constant (sb)
                continue
            iq = 1.0 / np.sqrt(q)
            fe = rho - rho * iq
            hand = False
            if hlen[li] > 0.0:
                c0, c1, c2 = _closest(np.float64(b[li, 0]), np.float64(b[li, 1]),
                                      np.float64(b[li, 2]), np.float64(hb[li, 0]),
                                      np.float64(hb[li, 1]), np.float64(hb[li, 2]), p0, p1, p2)
                dh = abs(np.sqrt((p0 - c0) ** 2 + (p1 - c1) ** 2 + (p2 - c2) ** 2)
                         - np.float64(hrad[li]))
                hand = dh < abs(fe)
            if not hand:
                s = 1.0 if fe >= 0.0 else -1.0
                k1 = s * (1.0 - iq) / rho
                k2 = s * rho * iq * iq * iq
                gx = (k1 + k2 * ia * ia) * lx
                gy = (k1 + k2 * ic * ic) * ly
                gz = (k1 + k2 * ib * ib) * lz
                w0 = rot32[li, 0, 0] * gx + rot32[li, 0, 1] * gy + rot32[li, 0, 2] * gz
                w1 = rot32[li, 1, 0] * gx + rot32[li, 1, 1] * gy + rot32[li, 1, 2] * gz
                w2 = rot32[li, 2, 0] * gx + rot32[li, 2, 1] * gy + rot32[li, 2, 2] * gz
                g[i] = inv_n
                nrm[0, i], nrm[1, i], nrm[2, i] = w0, w1, w2
                cxn[0, i] = p1 * w2 - p2 * w1
                cxn[1, i] = p2 * w0 - p0 * w2
                cxn[2, i] = p0 * w1 - p1 * w0
                continue
        c0, c1, c2 = _closest(np.float64(a[li, 0]), np.float64(a[li, 1]), np.float64(a[li, 2]),
                              np.float64(b[li, 0]), np.float64(b[li, 1]), np.float64(b[li, 2]),
                              p0, p1, p2)
        rad = np.float64(r32[li])
        if hlen[li] > 0.0:  # the hand, where it is the nearer segment
            h0, h1, h2 = _closest(np.float64(b[li, 0]), np.float64(b[li, 1]),
                                  np.float64(b[li, 2]), np.float64(hb[li, 0]),
                                  np.float64(hb[li, 1]), np.float64(hb[li, 2]), p0, p1, p2)
            dl = abs(np.sqrt((p0 - c0) ** 2 + (p1 - c1) ** 2 + (p2 - c2) ** 2) - rad)
            hr = np.float64(hrad[li])
            dh = abs(np.sqrt((p0 - h0) ** 2 + (p1 - h1) ** 2 + (p2 - h2) ** 2) - hr)
            if dh < dl:
                c0, c1, c2, rad = h0, h1, h2, hr
        v0, v1, v2 = p0 - c0, p1 - c1, p2 - c2
        rho = np.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
        if rho <= 1e-12:
            continue
        v0, v1, v2 = v0 / rho, v1 / rho, v2 / rho
        g[i] = inv_n if rho >= rad else -inv_n  # sign(|p - c| - r) / N
        nrm[0, i], nrm[1, i], nrm[2, i] = v0, v1, v2
        cxn[0, i] = c1 * v2 - c2 * v1
        cxn[1, i] = c2 * v0 - c0 * v2
        cxn[2, i] = c0 * v1 - c1 * v0
    # each rotational dof: its bone, its world axis (per degree) and the bone's head
    dof_bone = np.full(nd, -1, np.int64)
    axis = np.zeros((nd, 3))
    deg = np.pi / 180.0
    for bn in range(nl):
        pb = parent[bn]
        # F = rot[parent] @ REST_REL[bn] (the root: REST_REL alone), then F @ R of each turn
        # from the last applied to the first: the axis of a turn is F's column k then.
        f = np.empty((3, 3))
        for i in range(3):
            for j in range(3):
                if pb < 0:
                    f[i, j] = rest_rel[bn, i, j]
                else:
                    f[i, j] = (rot[pb, i, 0] * rest_rel[bn, 0, j] + rot[pb, i, 1]
                               * rest_rel[bn, 1, j] + rot[pb, i, 2] * rest_rel[bn, 2, j])
        for step in range(2, -1, -1):
            k = order[bn, step]
            d = axis_dof[bn, k]
            if d < 0:
                continue
            dof_bone[d] = bn
            for i in range(3):
                axis[d, i] = f[i, k] * deg
            ang = x[d] * deg
            c, s = np.cos(ang), np.sin(ang)
            i1, j1 = (k + 1) % 3, (k + 2) % 3
            for i in range(3):  # F <- F @ R_k(ang)
                u, w = f[i, i1], f[i, j1]
                f[i, i1] = u * c + w * s
                f[i, j1] = -u * s + w * c
    # gb[bn, i]: point i's g where bone bn moves its limb (li below bn, or bn itself), else
    # 0, so each turn's column is one branch-free loop over the points
    gb = np.zeros((nl, n))
    for i in range(n):
        j = arg[i]
        while j >= 0:
            gb[j, i] = g[i]
            j = parent[j]
    for col in range(idx.shape[0]):
        d = idx[col]
        t_axis = -1
        for k in range(3):
            if trans_dof[k] == d:
                t_axis = k
        if t_axis >= 0:  # c' = e_k for every limb
            for i in range(n):
                jt[col, i] = -g[i] * nrm[t_axis, i]
            continue
        bn = dof_bone[d]
        if bn < 0:
            for i in range(n):
                jt[col, i] = 0.0
            continue
        w0, w1, w2 = axis[d, 0], axis[d, 1], axis[d, 2]
        o0, o1, o2 = head[bn, 0], head[bn, 1], head[bn, 2]
        # n . (w x (c - o)) = w . (c x n) - (w x o) . n
        q0, q1, q2 = w1 * o2 - w2 * o1, w2 * o0 - w0 * o2, w0 * o1 - w1 * o0
        gm = gb[bn]
        for i in range(n):
            val = (w0 * cxn[0, i] + w1 * cxn[1, i] + w2 * cxn[2, i]
                   - q0 * nrm[0, i] - q1 * nrm[1, i] - q2 * nrm[2, i])
            jt[col, i] = -gm[i] * val
