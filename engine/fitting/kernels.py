"""Private numba kernels of the cost (callers: ``engine.fitting.cost``, ``engine.fitting.fk_kernel``).

Kernels see only arrays; the public wrappers in ``engine.fitting.cost`` validate shapes, dtypes
and contiguity first.  Each kernel has a plain-numpy twin in ``tests/naive.py``.

Layout and precision: cloud points are three contiguous float32 arrays (x, y, z), limbs
are looped outside and points inside so the inner loop vectorises; distances are float32,
sums and outputs float64.  Particles run in parallel (``prange``; the thread count is
whatever ``numba.set_num_threads`` last set).

Sentinels are finite on purpose (no inf/NaN): the fastmath flags below allow
reassociation (vectorised min/sum reductions) but not the no-inf/no-NaN assumptions.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

# The one place for the numba flags.  fastmath without 'nnan'/'ninf': the kernels never
# see NaN/inf (the wrappers reject them) but we keep comparisons exact by construction.
JIT = dict(nogil=True, cache=True, fastmath={"nsz", "arcp", "contract", "afn", "reassoc"})

KIND_CYLINDER = 0
KIND_ENDPOINTS = 1
BIG = np.float32(3.0e38)  # "no distance yet"; finite so fastmath stays exact
EMPTY = np.float32(-1.0)  # an empty depth-buffer pixel (real depths are > 0)


# ----------------------------------------------------------------------------- FK
@njit(**JIT)
def fk_one(q, lengths, rest_rel, parent, axis_dof, order, trans_dof, rot, head):
    """One particle: ``q`` (24,) metres/degrees -> ``rot`` (L,3,3), ``head`` (L,3), float64.

    ``rot[b]`` has the bone's local axes as columns (local Y along the limb), as in
    ``model.bone_frames``; writes into the given arrays.
    """
    deg = np.pi / 180.0
    euler = np.empty((3, 3))
    tmp = np.empty((3, 3))
    ax = np.empty((3, 3))
    for b in range(rest_rel.shape[0]):
        # R = R_last @ ... @ R_first (Blender: the first letter is applied first)
        for i in range(3):
            for j in range(3):
                euler[i, j] = 1.0 if i == j else 0.0
        for step in range(3):
            k = order[b, step]
            d = axis_dof[b, k]
            if d < 0:
                continue
            ang = q[d] * deg
            c = np.cos(ang)
            s = np.sin(ang)
            for i in range(3):
                for j in range(3):
                    ax[i, j] = 1.0 if i == j else 0.0
            i1 = (k + 1) % 3
            j1 = (k + 2) % 3
            ax[i1, i1] = c
            ax[j1, j1] = c
            ax[i1, j1] = -s
            ax[j1, i1] = s
            for i in range(3):
                for j in range(3):
                    tmp[i, j] = ax[i, 0] * euler[0, j] + ax[i, 1] * euler[1, j] + ax[i, 2] * euler[2, j]
            for i in range(3):
                for j in range(3):
                    euler[i, j] = tmp[i, j]
        # local = REST_REL[b] @ euler
        for i in range(3):
            for j in range(3):
                tmp[i, j] = (rest_rel[b, i, 0] * euler[0, j] + rest_rel[b, i, 1] * euler[1, j]
                             + rest_rel[b, i, 2] * euler[2, j])
        p = parent[b]
        if p < 0:
            for i in range(3):
                for j in range(3):
                    rot[b, i, j] = tmp[i, j]
                head[b, i] = q[trans_dof[i]]
        else:
            for i in range(3):
                for j in range(3):
                    rot[b, i, j] = (rot[p, i, 0] * tmp[0, j] + rot[p, i, 1] * tmp[1, j]
                                    + rot[p, i, 2] * tmp[2, j])
                head[b, i] = head[p, i] + rot[p, i, 1] * lengths[p]


@njit(parallel=True, **JIT)
def fk_batch(params, lengths, rest_rel, parent, axis_dof, order, trans_dof, rot, head):
    """FK for a swarm: params (P,24) -> rot (P,L,3,3), head (P,L,3), float64."""
    for p in prange(params.shape[0]):
        fk_one(params[p], lengths, rest_rel, parent, axis_dof, order, trans_dof, rot[p], head[p])


@njit(**JIT)
def _segments_f32(rot, head, lengths, a, b):
    """Limb heads/tails of one particle as float32 (L,3) each."""
    for li in range(head.shape[0]):
        for i in range(3):
            a[li, i] = np.float32(head[li, i])
            b[li, i] = np.float32(head[li, i] + rot[li, i, 1] * lengths[li])


# ---------------------------------------------------------------- data -> model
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
def _d2m_one(a, b, radii, hlen, hrad, ell, rot32, px, py, pz, kind, tau, best, arg):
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
        if kind == 0 and ell[li, 0] > 0.0:
            dx = b[li, 0] - a[li, 0]
            dy = b[li, 1] - a[li, 1]
            dz = b[li, 2] - a[li, 2]
            _ell_distances(a[li, 0], a[li, 1], a[li, 2], rot32[li],
                           np.sqrt(dx * dx + dy * dy + dz * dz), ell[li, 0], ell[li, 1],
                           ell[li, 2], px, py, pz, best, arg, li)
            continue
        _limb_distances(a[li, 0], a[li, 1], a[li, 2], b[li, 0], b[li, 1], b[li, 2], radii[li], kind,
                        px, py, pz, best, arg, li)
    for li in range(a.shape[0]):
        if hlen[li] > 0.0:
            dx = b[li, 0] - a[li, 0]
            dy = b[li, 1] - a[li, 1]
            dz = b[li, 2] - a[li, 2]
            ln = np.sqrt(dx * dx + dy * dy + dz * dz)
            k = hlen[li] / ln if ln > 0.0 else np.float32(0.0)
            _limb_distances(b[li, 0], b[li, 1], b[li, 2], b[li, 0] + k * dx, b[li, 1] + k * dy,
                            b[li, 2] + k * dz, hrad[li], kind, px, py, pz, best, arg, li)
    total = 0.0
    for i in range(n):
        total += min(best[i], tau)
    return total / n


@njit(parallel=True, **JIT)
def d2m_batch(a, b, radii, hlen, hrad, px, py, pz, kind, tau, out):
    """out[p] = data->model term of particle p; a, b (P,L,3) float32, radii, hlen, hrad (L,)
    float32 (hlen 0: no hand)."""
    n = px.shape[0]
    noarg = np.empty(0, np.int64)
    noell = np.zeros((a.shape[1], 3), np.float32)
    norot = np.zeros((a.shape[1], 3, 3), np.float32)
    for p in prange(a.shape[0]):
        best = np.empty(n, np.float32)
        out[p] = _d2m_one(a[p], b[p], radii, hlen, hrad, noell, norot, px, py, pz, kind, tau,
                          best, noarg)


# ---------------------------------------------------------------- model -> data
@njit(**JIT)
def _m2d_one(rot, head, lengths, radii, kind, st, sc, ss, cams, depth, tau, lw, per_limb, ell):
    """Sum over limbs, surface samples and views of the free-space penalty (float64).

    Sample k of limb li sits at head + st[k] L Y + rho (sc[k] X + ss[k] Z) with radial
    normal n = sc[k] X + ss[k] Z (X, Y, Z the bone's axes); rho = r on the cylinder, and for
    ``kind`` endpoints the spheroid's radius there, r sqrt(1 - ((2 t - 1) L / s)^2) with
    s = sqrt(L^2 + 4 r^2) (the facing test keeps the radial normal).  For each view whose
    sensor it faces
    (n . (o - q) > 0) it is projected into that view's depth buffer: an empty pixel or a
    pixel outside the image costs tau; otherwise the penalty is clip(zbuf - zq, 0, tau), i.e.
    a sample in front of the data (in free space) pays, one behind it (occluded, or inside
    the body, which the data->model term already punishes) does not.  Limb li's sum is
    weighted by ``lw[li]`` (a limb of weight 0 is skipped); ``per_limb`` (L,) receives each
    limb's weighted sum when it has length > 0.  A limb with ``ell[li, 0] > 0`` (cylinder
    kind) is elliptic: its samples sit at head + st L Y + ell0 sc X + ell1 ss Z, normal
    ell1 sc X + ell0 ss Z (the ellipse's outward normal, unnormalised).
    """
    nv = cams.shape[0]
    h = depth.shape[1]
    w = depth.shape[2]
    track = per_limb.shape[0] > 0
    total = 0.0
    for li in range(head.shape[0]):
        lsum = 0.0
        if lw[li] == 0.0:
            if track:
                per_limb[li] = 0.0
            continue
        ln = lengths[li]
        r = radii[li]
        inv_s = ln / np.sqrt(ln * ln + 4.0 * r * r)
        elliptic = kind == 0 and ell.shape[0] > 0 and ell[li, 0] > 0.0
        sa = ell[li, 0] if elliptic else r
        sb = ell[li, 1] if elliptic else r
        for c in range(nv):
            # the bone's axes and head in this camera's coordinates (u right, v down, w
            # forward from the sensor), so a sample costs one small affine map
            ox = head[li, 0] - cams[c, 0]
            oy = head[li, 1] - cams[c, 1]
            oz = head[li, 2] - cams[c, 2]
            mx = ox * cams[c, 3] + oy * cams[c, 4] + oz * cams[c, 5]
            my = ox * cams[c, 6] + oy * cams[c, 7] + oz * cams[c, 8]
            mz = ox * cams[c, 9] + oy * cams[c, 10] + oz * cams[c, 11]
            # camera coordinates of the bone's X (a*0), Y (a*1) and Z (a*2) axes
            ax0 = rot[li, 0, 0] * cams[c, 3] + rot[li, 1, 0] * cams[c, 4] + rot[li, 2, 0] * cams[c, 5]
            ay0 = rot[li, 0, 0] * cams[c, 6] + rot[li, 1, 0] * cams[c, 7] + rot[li, 2, 0] * cams[c, 8]
            az0 = rot[li, 0, 0] * cams[c, 9] + rot[li, 1, 0] * cams[c, 10] + rot[li, 2, 0] * cams[c, 11]
            ax1 = rot[li, 0, 1] * cams[c, 3] + rot[li, 1, 1] * cams[c, 4] + rot[li, 2, 1] * cams[c, 5]
            ay1 = rot[li, 0, 1] * cams[c, 6] + rot[li, 1, 1] * cams[c, 7] + rot[li, 2, 1] * cams[c, 8]
            az1 = rot[li, 0, 1] * cams[c, 9] + rot[li, 1, 1] * cams[c, 10] + rot[li, 2, 1] * cams[c, 11]
            ax2 = rot[li, 0, 2] * cams[c, 3] + rot[li, 1, 2] * cams[c, 4] + rot[li, 2, 2] * cams[c, 5]
            ay2 = rot[li, 0, 2] * cams[c, 6] + rot[li, 1, 2] * cams[c, 7] + rot[li, 2, 2] * cams[c, 8]
            az2 = rot[li, 0, 2] * cams[c, 9] + rot[li, 1, 2] * cams[c, 10] + rot[li, 2, 2] * cams[c, 11]
            f = cams[c, 12]
            u0 = cams[c, 13]
            v0 = cams[c, 14]
            for k in range(st.shape[0]):
                rho = r
                if kind != 0:
                    e = (2.0 * st[k] - 1.0) * inv_s
                    rho = r * np.sqrt(max(1.0 - e * e, 0.0))
                along = st[k] * ln
                if elliptic:
                    cx = sa * sc[k]
                    cz = sb * ss[k]
                    nx = sb * sc[k] * ax0 + sa * ss[k] * ax2
                    ny = sb * sc[k] * ay0 + sa * ss[k] * ay2
                    nz = sb * sc[k] * az0 + sa * ss[k] * az2
                else:
                    cx = rho * sc[k]
                    cz = rho * ss[k]
                    nx = sc[k] * ax0 + ss[k] * ax2
                    ny = sc[k] * ay0 + ss[k] * ay2
                    nz = sc[k] * az0 + ss[k] * az2
                qx = mx + along * ax1 + cx * ax0 + cz * ax2
                qy = my + along * ay1 + cx * ay0 + cz * ay2
                qz = mz + along * az1 + cx * az0 + cz * az2
                # branch-free: the facing test is a coin flip per sample (mispredictions
                # cost more than the arithmetic); indices are clamped so the load is safe
                facing = nx * qx + ny * qy + nz * qz < 0.0
                front = qz > 1e-6
                iz = 1.0 / qz if front else 0.0
                u = f * qx * iz - u0
                v = f * qy * iz - v0
                inside = front and u >= 0.0 and v >= 0.0 and u < w and v < h
                ui = min(max(int(u), 0), w - 1) if inside else 0
                vi = min(max(int(v), 0), h - 1) if inside else 0
                zb = depth[c, vi, ui]
                pen = min(max(zb - qz, 0.0), tau) if (inside and zb > 0.0) else tau
                lsum += pen if facing else 0.0
        total += lw[li] * lsum
        if track:
            per_limb[li] = lw[li] * lsum
    return total


@njit(parallel=True, **JIT)
def m2d_batch(rot, head, lengths, radii, kind, st, sc, ss, cams, depth, tau, out):
    """out[p] = model->data mean penalty of particle p (sum / (L * S * C))."""
    norm = rot.shape[1] * st.shape[0] * cams.shape[0]
    nolimb = np.empty(0)
    ones = np.ones(rot.shape[1])
    for p in prange(rot.shape[0]):
        out[p] = _m2d_one(rot[p], head[p], lengths, radii, kind, st, sc, ss, cams, depth, tau,
                          ones, nolimb, np.empty((0, 3))) / norm


# ---------------------------------------------------------------- the whole cost
@njit(parallel=True, **JIT)
def evaluate_batch(params, lengths, radii, rest_rel, parent, axis_dof, order, trans_dof,
                   px, py, pz, kind, tau, m2d_w, st, sc, ss, cams, depth, hlen, hrad, ell, out):
    """out[p] = data->model mean + model->data mean (limb li weighted by m2d_w[li])."""
    nl = lengths.shape[0]
    n = px.shape[0]
    tau32 = np.float32(tau)
    r32 = radii.astype(np.float32)
    ell32 = ell.astype(np.float32)
    norm = nl * st.shape[0] * cams.shape[0]
    use_m2d = norm > 0 and np.any(m2d_w != 0.0)
    noarg = np.empty(0, np.int64)
    nolimb = np.empty(0)
    for p in prange(params.shape[0]):
        rot = np.empty((nl, 3, 3))
        head = np.empty((nl, 3))
        fk_one(params[p], lengths, rest_rel, parent, axis_dof, order, trans_dof, rot, head)
        a = np.empty((nl, 3), np.float32)
        b = np.empty((nl, 3), np.float32)
        _segments_f32(rot, head, lengths, a, b)
        rot32 = rot.astype(np.float32)
        best = np.empty(n, np.float32)
        cost = _d2m_one(a, b, r32, hlen, hrad, ell32, rot32, px, py, pz, kind, tau32, best, noarg)
        if use_m2d:
            cost += _m2d_one(rot, head, lengths, radii, kind, st, sc, ss, cams, depth, tau, m2d_w,
                             nolimb, ell) / norm
        out[p] = cost


@njit(parallel=True, **JIT)
def evaluate_limbs_batch(params, lengths, radii, rest_rel, parent, axis_dof, order, trans_dof,
                         px, py, pz, kind, tau, m2d_w, st, sc, ss, cams, depth, hlen, hrad,
                         ell, out):
    """out[p, li] = limb li's share: its points' truncated D / N + m2d_w[li] * its m2d / norm.

    Each point belongs to the limb attaining its min (the first such limb on ties); the
    rows sum to ``evaluate_batch``'s costs.
    """
    nl = lengths.shape[0]
    n = px.shape[0]
    tau32 = np.float32(tau)
    r32 = radii.astype(np.float32)
    ell32 = ell.astype(np.float32)
    norm = nl * st.shape[0] * cams.shape[0]
    use_m2d = norm > 0 and np.any(m2d_w != 0.0)
    for p in prange(params.shape[0]):
        rot = np.empty((nl, 3, 3))
        head = np.empty((nl, 3))
        fk_one(params[p], lengths, rest_rel, parent, axis_dof, order, trans_dof, rot, head)
        a = np.empty((nl, 3), np.float32)
        b = np.empty((nl, 3), np.float32)
        _segments_f32(rot, head, lengths, a, b)
        rot32 = rot.astype(np.float32)
        best = np.empty(n, np.float32)
        arg = np.zeros(n, np.int64)
        _d2m_one(a, b, r32, hlen, hrad, ell32, rot32, px, py, pz, kind, tau32, best, arg)
        for li in range(nl):
            out[p, li] = 0.0
        for i in range(n):
            out[p, arg[i]] += min(best[i], tau32)
        for li in range(nl):
            out[p, li] /= n
        if use_m2d:
            per = np.zeros(nl)
            _m2d_one(rot, head, lengths, radii, kind, st, sc, ss, cams, depth, tau, m2d_w, per,
                     ell)
            for li in range(nl):
                out[p, li] += per[li] / norm
