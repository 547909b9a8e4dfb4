"""Plain-numpy references that the numba kernels are tested against (obviously correct,
slow).  Other helpers may append their own references at the end of this file.

Everything here is float64 broadcasting over (particles, points, limbs); no tricks.  Nothing
is imported from the code under test: the model enters only as ``engine.skeleton``'s table
(data), and ``subject`` / ``frame`` / ``settings`` arguments are read as plain records
(``.lengths``, ``.radii``; ``.px``, ``.cams``, ``.depth``; ``.kind``, ``.tau``, ...).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from engine import skeleton as sk

N_LIMB = len(sk.LIMBS)

# ------------------------------------------------------------------ body model (engine.fitting.model)


def bone_frames(params, lengths):
    """World rotation (P,L,3,3) and head (P,L,3) of every bone, by 4x4 transforms down the
    chain exactly as ``engine.skeleton``'s docstring writes it::

        M_trunk = T(root_t) @ REST[trunk] @ R_order(rx, ry, rz)
        M_child = M_parent @ T(0, L_parent, 0) @ REST_parent^T @ REST_child @ R_order(dofs)

    REST has the bone's local axes (world directions) as columns; R_order is a Blender Euler
    rotation (``'XYZ'``: X applied first), i.e. scipy's extrinsic ``'xyz'``.
    """
    params = np.atleast_2d(np.asarray(params, np.float64))
    lengths = np.asarray(lengths, np.float64)
    n = params.shape[0]
    names = list(sk.LIMBS)
    world = {}
    for bone in sk.BONES:
        rest = np.array(bone["rest"], np.float64).T
        dofs = {d["axis"]: i for i, d in enumerate(sk.DOFS) if d["bone"] == bone["name"]
                and d["kind"] == "r"}
        order = bone["order"]
        angles = np.stack([params[:, dofs[a.lower()]] if a.lower() in dofs else np.zeros(n)
                           for a in order], axis=1)
        local = np.zeros((n, 4, 4))
        local[:, 3, 3] = 1.0
        if bone["parent"] is None:
            local[:, :3, :3] = rest @ Rotation.from_euler(order.lower(), angles, degrees=True).as_matrix()
            trans = [next(i for i, d in enumerate(sk.DOFS) if d["name"] == f"root_t{a}") for a in "xyz"]
            local[:, :3, 3] = params[:, trans]
            world[bone["name"]] = local
        else:
            parent = sk.BONES[names.index(bone["parent"])]
            prest = np.array(parent["rest"], np.float64).T
            local[:, :3, :3] = prest.T @ rest @ Rotation.from_euler(order.lower(), angles,
                                                                    degrees=True).as_matrix()
            shift = np.eye(4)
            shift[1, 3] = lengths[names.index(bone["parent"])]
            world[bone["name"]] = world[bone["parent"]] @ shift @ local
    mats = np.stack([world[name] for name in names], axis=1)  # (P,L,4,4)
    return mats[:, :, :3, :3], mats[:, :, :3, 3]


def segments(params, lengths):
    """Limb heads and tails (P,L,3) each: a bone's tail is M_bone @ (0, L_bone, 0)."""
    rot, head = bone_frames(params, lengths)
    return head, head + np.einsum("plij,j->pli", rot, [0.0, 1.0, 0.0]) * np.asarray(lengths)[None, :, None]


def hand_geometry(subject, hands=True):
    """Per-limb hand segment length and radius (L,) each: on each forearm of
    ``skeleton.HAND_LIMBS`` a capsule whose tip reaches HAND_LENGTH past the wrist (segment
    HAND_LENGTH - HAND_RADIUS, radius HAND_RADIUS), both scaled by the subject's arm (upper
    arm + forearm) over the default arm; zeros elsewhere or without hands."""
    hlen, hrad = np.zeros(N_LIMB), np.zeros(N_LIMB)
    if hands:
        for name in sk.HAND_LIMBS:
            fore = sk.LIMBS.index(name)
            upper_name = next(b["parent"] for b in sk.BONES if b["name"] == name)
            upper = sk.LIMBS.index(upper_name)
            scale = ((subject.lengths[fore] + subject.lengths[upper])
                     / (sk.DEFAULT_LENGTHS[name] + sk.DEFAULT_LENGTHS[upper_name]))
            hlen[fore] = (sk.HAND_LENGTH - sk.HAND_RADIUS) * scale
            hrad[fore] = sk.HAND_RADIUS * scale
    return hlen, hrad


def limb_ellipses(subject, kind="cylinder", aspect=1.0, head_aspect=1.0, head_forward=0.0):
    """(L,4): semi-axes (X, Z, end caps) and the forward offset along the bone's Z, cylinder
    kind only.  The trunk for aspect < 1 and the head for head_aspect != 1: half-width a and
    half-depth aspect * a averaging the limb's radius r, caps r; the head's surface
    head_forward * r forward of its bone."""
    semi = np.zeros((N_LIMB, 4))
    if kind != "cylinder":
        return semi
    h = sk.LIMBS.index("head")
    for li, k in ((0, aspect), (h, head_aspect)):
        if k != 1.0 and (li == h or k < 1.0):
            r = subject.radii[li]
            a = 2.0 * r / (1.0 + k)
            semi[li, :3] = a, k * a, r
    semi[h, 3] = head_forward * subject.radii[h]
    return semi


# ------------------------------------------------------------------ cost (engine.fitting.cost)


def data_to_model(a, b, radii, points, kind="cylinder", tau=0.10, hands=None):
    """Mean over points of min(min_limbs D, tau): a, b (P,L,3), radii (L,), points (N,3)."""
    d = limb_distances(a, b, radii, points, kind, hands)  # (P,N,L)
    return np.minimum(d.min(axis=2), tau).mean(axis=1)


def limb_distances(a, b, radii, points, kind="cylinder", hands=None, ellipses=None):
    """D(point, limb) for every particle, point and limb: (P,N,L) float64.

    hands: None or (hand lengths (L,), hand radii (L,)); a limb with a hand length > 0 has
    D = min(D to the limb, D to the segment from b along b - a of that length and radius).
    ellipses: None or (semi-axes (L,3), bone frames rot (P,L,3,3)); a limb with semi-axes
    (sa, sb, sc) > 0 (cylinder only) has D = |rho - rho / sqrt(q)| in its own frame, rho the
    offset (x, y - clip(y, 0, L), z) from the axis, q = (x/sa)^2 + (y'/sc)^2 + (z/sb)^2.
    """
    if ellipses is not None:
        semi, rot = (np.asarray(e, np.float64) for e in ellipses)
        d = limb_distances(a, b, radii, points, kind, hands)
        if kind != "cylinder":
            return d
        a64 = np.asarray(a, np.float64)
        length = np.linalg.norm(np.asarray(b, np.float64) - a64, axis=-1)  # (P,L)
        rel = np.asarray(points, np.float64)[None, :, None, :] - a64[:, None]  # (P,N,L,3)
        local = np.einsum("pnlj,pljk->pnlk", rel, rot)  # coordinates on the bone's X, Y, Z
        local[..., 1] -= np.clip(local[..., 1], 0.0, length[:, None, :])
        rho = np.linalg.norm(local, axis=-1)
        q = ((local / np.where(semi[:, [0, 2, 1]] > 0, semi[:, [0, 2, 1]], 1.0)) ** 2).sum(-1)
        with np.errstate(divide="ignore", invalid="ignore"):
            de = np.where(q > 1e-12, np.abs(rho - rho / np.sqrt(q)), semi[:, 1])
        return np.where((semi[:, 0] > 0)[None, None, :], de, d)  # the ellipse replaces the circle
    if hands is not None:
        hlen, hrad = (np.asarray(h, np.float64) for h in hands)
        d = limb_distances(a, b, radii, points, kind)
        a64, b64 = np.asarray(a, np.float64), np.asarray(b, np.float64)
        length = np.linalg.norm(b64 - a64, axis=-1, keepdims=True)
        unit = (b64 - a64) / np.where(length > 0, length, 1.0)  # no hand on a 0-length limb
        tip = b64 + unit * hlen[None, :, None]
        dh = limb_distances(b64, tip, hrad, points, kind)
        return np.where((hlen > 0)[None, None, :], np.minimum(d, dh), d)
    a = np.asarray(a, np.float64)[:, None, :, :]  # (P,1,L,3)
    b = np.asarray(b, np.float64)[:, None, :, :]
    p = np.asarray(points, np.float64)[None, :, None, :]  # (1,N,1,3)
    r = np.asarray(radii, np.float64)[None, None, :]
    if kind == "cylinder":
        ab = b - a
        l2 = (ab * ab).sum(-1)
        t = np.clip(((p - a) * ab).sum(-1) / np.where(l2 > 0, l2, 1.0), 0.0, 1.0)
        closest = a + t[..., None] * ab
        return np.abs(np.linalg.norm(p - closest, axis=-1) - r)
    if kind == "endpoints":
        length = np.linalg.norm(b - a, axis=-1)
        s = np.sqrt(length**2 + 4.0 * r**2)
        return np.abs(np.linalg.norm(p - a, axis=-1) + np.linalg.norm(p - b, axis=-1) - s) / 2.0
    raise ValueError(kind)


def golden_samples(count):
    """Sample k: fraction (k + 1/2)/count along the limb, angle k * golden angle."""
    k = np.arange(count)
    ang = k * np.pi * (3.0 - np.sqrt(5.0))
    return (k + 0.5) / count, np.cos(ang), np.sin(ang)


def model_to_data_samples(rot, head, subject, frame, count, tau, kind="cylinder", semi=None):
    """Per-sample, per-view penalties (P,L,S,C) of the model->data term (see engine.fitting.cost).

    semi: None or (L,3) semi-axes; a limb with semi[l, 0] > 0 (cylinder kind) samples its
    elliptic surface at sa c X + sb s Z with outward normal sb c X + sa s Z.
    """
    t, c, s = golden_samples(count)
    length, r = subject.lengths[:, None], subject.radii[:, None]  # (L,1)
    if kind == "cylinder":
        rho = np.broadcast_to(r, (length.shape[0], count))
    else:  # the spheroid with foci at the limb's ends and equatorial radius r
        semi = np.sqrt(length**2 + 4 * r**2) / 2
        x = (t[None, :] - 0.5) * length
        rho = r * np.sqrt(np.clip(1 - (x / semi) ** 2, 0, None))
    x, y, z = rot[..., :, 0], rot[..., :, 1], rot[..., :, 2]  # (P,L,3) bone axes in world
    if semi is not None and kind == "cylinder":  # each limb's surface moved along its Z
        head = head + z * np.asarray(semi)[None, :, 3, None]
    n_l = subject.lengths.shape[0]
    cx, cz = rho * c[None, :], rho * s[None, :]  # (L,S) offsets along X and Z
    ncx, ncz = np.broadcast_to(c, (n_l, count)).copy(), np.broadcast_to(s, (n_l, count)).copy()
    if semi is not None and kind == "cylinder":
        for li in np.flatnonzero(np.asarray(semi)[:, 0] > 0):
            sa, sb = semi[li, 0], semi[li, 1]
            cx[li], cz[li], ncx[li], ncz[li] = sa * c, sb * s, sb * c, sa * s
    normal = ncx[None, :, :, None] * x[:, :, None, :] + ncz[None, :, :, None] * z[:, :, None, :]
    q = (head[:, :, None, :] + (t[None, None, :] * subject.lengths[None, :, None])[..., None]
         * y[:, :, None, :] + cx[None, :, :, None] * x[:, :, None, :]
         + cz[None, :, :, None] * z[:, :, None, :])  # (P,L,S,3)
    out = np.zeros(q.shape[:3] + (frame.cams.shape[0],))
    h, w = frame.depth.shape[1:]
    for ci, cam in enumerate(frame.cams):
        o, u, v, fwd = cam[0:3], cam[3:6], cam[6:9], cam[9:12]
        f, u0, v0 = cam[12], cam[13], cam[14]
        rel = q - o
        facing = (normal * (o - q)).sum(-1) > 0
        zc = rel @ fwd
        with np.errstate(divide="ignore", invalid="ignore"):
            col = f * (rel @ u) / zc - u0
            row = f * (rel @ v) / zc - v0
        pen = np.full(zc.shape, float(tau))
        inside = (zc > 1e-6) & (col >= 0) & (row >= 0) & (col < w) & (row < h)
        zb = np.full(zc.shape, -1.0)
        zb[inside] = frame.depth[ci][row[inside].astype(int), col[inside].astype(int)]
        hit = inside & (zb > 0)
        pen[hit] = np.clip(zb[hit] - zc[hit], 0.0, tau)
        out[..., ci] = np.where(facing, pen, 0.0)
    return out


def model_to_data(rot, head, subject, frame, count=24, tau=0.10, kind="cylinder"):
    """Mean model->data penalty per particle (P,)."""
    return model_to_data_samples(rot, head, subject, frame, count, tau, kind).mean(axis=(1, 2, 3))


def surface_subject(subject):
    """The subject as the whole cost sees it: each limb in ``skeleton.CAPPED_LIMBS`` (a leaf)
    shortened by its radius, to no less than a quarter of its length, so its capsule ends
    at the tail joint."""
    lengths = np.array(subject.lengths, dtype=np.float64)
    radii = np.array(subject.radii, dtype=np.float64)
    for k, name in enumerate(sk.LIMBS):
        if name in sk.CAPPED_LIMBS:
            lengths[k] = max(lengths[k] - radii[k], 0.25 * lengths[k])
    return type("Surface", (), {"lengths": lengths, "radii": radii})()


def _geometry(params, subject, frame, settings):
    """Limb ends, bone frames, cloud and per-point limb distances (P,N,L) of a settings."""
    params = np.atleast_2d(params)
    a, b = segments(params, subject.lengths)
    rot, head = bone_frames(params, subject.lengths)
    pts = np.stack([frame.px, frame.py, frame.pz], axis=1)
    semi = limb_ellipses(subject, settings.kind, settings.trunk_aspect, settings.head_aspect,
                         settings.head_forward)
    shift = rot[..., :, 2] * semi[None, :, 3, None]  # (P,L,3): each surface along its Z
    a, b = a + shift, b + shift
    d = limb_distances(a, b, subject.radii, pts, settings.kind,
                       hand_geometry(subject, settings.hands), (semi, rot))
    return rot, head, semi, d


def evaluate(params, subject, frame, settings):
    """The whole cost (P,) from numpy FK, the references above and the frame's buffers."""
    subject = surface_subject(subject)
    rot, head, semi, d = _geometry(params, subject, frame, settings)
    cost = np.minimum(d.min(axis=2), settings.tau).mean(axis=1)
    if settings.model_weight:
        pen = model_to_data_samples(rot, head, subject, frame, settings.samples_per_limb,
                                    settings.tau, settings.kind, semi)
        per_limb = pen.mean(axis=(2, 3)) * _limb_w(settings)  # (P,L)
        cost = cost + settings.model_weight * per_limb.mean(axis=1)
    return cost


def _limb_w(settings):
    if settings.limb_weights is None:
        return np.ones(N_LIMB)
    return np.array(settings.limb_weights)


def evaluate_limbs(params, subject, frame, settings):
    """Per-limb shares (P,L): a point's truncated D goes to its nearest limb."""
    subject = surface_subject(subject)
    rot, head, semi, d = _geometry(params, subject, frame, settings)  # d (P,N,L)
    owner = d.argmin(axis=2)
    term = np.minimum(d.min(axis=2), settings.tau) / d.shape[1]
    out = np.zeros((d.shape[0], N_LIMB))
    for p in range(d.shape[0]):
        np.add.at(out[p], owner[p], term[p])
    if settings.model_weight:
        pen = model_to_data_samples(rot, head, subject, frame, settings.samples_per_limb,
                                    settings.tau, settings.kind, semi)
        out += settings.model_weight * _limb_w(settings) * pen.sum(axis=(2, 3)) / pen[0].size
    return out


def render_model_cloud(params, subject, viewpoint, n=1500, rng=None, noise=0.0, pixel=0.004,
                       shape="capsule", head=(1.25, 0.25)):
    """A single-sensor cloud of the model's limbs as seen from ``viewpoint``.

    ``shape`` "capsule" (the cylinder cost's limb) or "spheroid" (the endpoints cost's).
    ``head`` (aspect, forward) for capsules: the head's capsule stretched to the semi-axes
    of that depth / width averaging its radius and moved forward by forward * radius along
    its bone's Z (the cylinder cost's default head; (1, 0) a plain capsule).
    Dense random samples on every limb surface, z-buffered
    in a pinhole image of ``pixel`` metres at 2 m (only the nearest sample per pixel
    survives: the visible surface), then ``n`` of them chosen, plus Gaussian noise.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    subject = surface_subject(subject)
    a, b = segments(params, subject.lengths)
    a, b = a[0], b[0]
    rot = bone_frames(params, subject.lengths)[0][0]
    h = sk.LIMBS.index("head")
    pts = []
    for li in range(a.shape[0]):
        r = subject.radii[li]
        axis = b[li] - a[li]
        length = np.linalg.norm(axis)
        area_side = 2 * np.pi * r * length
        area_caps = 4 * np.pi * r * r
        m = int(4e5 * (area_side + area_caps)) + 200
        # uniform on the capsule surface: sphere points, split at the equator, shifted
        d = rng.normal(size=(m, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        e = axis / length
        along = d @ e
        side = rng.random(m) < area_side / (area_side + area_caps)
        radial = d - along[:, None] * e
        radial /= np.maximum(np.linalg.norm(radial, axis=1, keepdims=True), 1e-12)
        t = rng.random(m)
        p_side = a[li] + t[:, None] * axis + r * radial
        p_cap = np.where(along[:, None] > 0, b[li], a[li]) + r * d
        if shape == "capsule":
            q = np.where(side[:, None], p_side, p_cap)
            if li == h and tuple(head) != (1.0, 0.0):
                k = head[0]
                local = (q - a[li]) @ rot[li]  # the bone's X, Y, Z
                local[:, 0] *= 2.0 / (1.0 + k)
                local[:, 2] *= 2.0 * k / (1.0 + k)
                local[:, 2] += head[1] * r
                q = a[li] + local @ rot[li].T
            pts.append(q)
        else:  # unit sphere stretched to semi-axes (s/2, r, r) about the midpoint
            semi = np.sqrt(length**2 + 4 * r**2) / 2
            pts.append((a[li] + b[li]) / 2 + along[:, None] * semi * e + r * (d - along[:, None] * e))
    pts = np.concatenate(pts)
    viewpoint = np.asarray(viewpoint, np.float64)
    centre = pts.mean(axis=0)
    w = centre - viewpoint
    w /= np.linalg.norm(w)
    up = np.array([0.0, 0.0, 1.0]) if abs(w[2]) < 0.95 else np.array([0.0, 1.0, 0.0])
    u = np.cross(w, up)
    u /= np.linalg.norm(u)
    v = np.cross(w, u)
    rel = pts - viewpoint
    z = rel @ w
    f = 2.0 / pixel
    col = np.floor(f * (rel @ u) / z).astype(np.int64)
    row = np.floor(f * (rel @ v) / z).astype(np.int64)
    key = (row - row.min()) * (col.max() - col.min() + 1) + (col - col.min())
    order = np.lexsort((z, key))
    first = np.ones(order.size, bool)
    first[1:] = key[order][1:] != key[order][:-1]
    visible = pts[order[first]]
    keep = rng.choice(visible.shape[0], size=min(n, visible.shape[0]), replace=False)
    out = visible[np.sort(keep)]
    if noise:
        out = out + rng.normal(0.0, noise, out.shape)
    return out


# ------------------------------------------------ calibration data term (engine.calibration.kernel)


def calib_data_distances(pts, axis, head, lengths, radii, round_lo, round_hi, t,
                         across=None, aspect=None):
    """Soft-min distance (K,N) of points pts (K,N,3) to S segments (axis, head (K,S,3),
    lengths, radii (S,)), flat-ended cylinders whose ends flagged in round_lo / round_hi are
    spheres of the radius about the joint; a segment with aspect k != 1 has an elliptic
    side, half-width a = 2 r / (1 + k) along ``across`` (K,S,3) and half-depth k a along
    across x axis, radial distance rho (1 - 1 / sqrt((x/a)^2 + (z/ka)^2)), and its rounded
    ends are half-ellipsoids (a, k a, r along the axis); and the nearest segment (K,N)."""
    ap = pts[:, :, None, :] - head[:, None, :, :]                      # (K,N,S,3)
    along = np.einsum("knlc,klc->knl", ap, axis)
    rho2 = np.maximum(np.einsum("knlc,knlc->knl", ap, ap) - along ** 2, 0.0)
    radial = np.sqrt(rho2) - radii[None, None, :]
    below = np.abs(np.sqrt(rho2 + along ** 2) - radii[None, None, :])
    beyond = np.abs(np.sqrt(rho2 + (along - lengths[None, None, :]) ** 2) - radii[None, None, :])
    if aspect is not None and np.any(np.asarray(aspect) != 1.0):
        k = np.asarray(aspect, float)
        sa = 2.0 * radii / (1.0 + k)
        x = np.einsum("knlc,klc->knl", ap, across)
        z = np.einsum("knlc,klc->knl", ap, np.cross(across, axis))
        q = (x / sa) ** 2 + (z / (k * sa)) ** 2
        rho = np.sqrt(rho2)
        with np.errstate(divide="ignore", invalid="ignore"):
            ell = np.where(q > 1e-24, rho - rho / np.sqrt(q), -k * sa)
            radial = np.where(k != 1.0, ell, radial)
            for name, e in (("below", along), ("beyond", along - lengths[None, None, :])):
                # the elliptic cap: semi-axes sa, k sa across and r along the axis
                rc = np.sqrt(rho2 + e ** 2)
                qc = q + (e / radii) ** 2
                cap = np.where(qc > 1e-24, np.abs(rc - rc / np.sqrt(qc)), k * sa)
                if name == "below":
                    below = np.where(k != 1.0, cap, below)
                else:
                    beyond = np.where(k != 1.0, cap, beyond)
    past = np.maximum(np.maximum(-along, along - lengths[None, None, :]), 0.0)
    d = np.sqrt(radial ** 2 + past ** 2)
    d = np.where(round_lo & (along < 0.0), below, d)
    d = np.where(round_hi & (along > lengths[None, None, :]), beyond, d)
    arg = np.argmin(d, axis=2)
    dmin = np.take_along_axis(d, arg[..., None], axis=2)[..., 0]
    soft = dmin - t * np.log(np.exp(-(d - dmin[..., None]) / t).sum(axis=2))
    return soft, arg


def residuals(params, subject, frame, settings):
    """The cost split into residuals (P, N + L) (engine.fitting.residuals): each point's
    min(min_limbs D, tau) / N, then each limb's weighted model->data share."""
    subject = surface_subject(subject)
    rot, head, semi, d = _geometry(params, subject, frame, settings)  # d (P,N,L)
    data = np.minimum(d.min(axis=2), settings.tau) / d.shape[1]
    limbs = np.zeros((d.shape[0], N_LIMB))
    if settings.model_weight:
        pen = model_to_data_samples(rot, head, subject, frame, settings.samples_per_limb,
                                    settings.tau, settings.kind, semi)
        limbs = settings.model_weight * _limb_w(settings) * pen.sum(axis=(2, 3)) / pen[0].size
    return np.concatenate([data, limbs], axis=1)


def nearest_limb(params, subject, frame, settings):
    """Each point's nearest limb (P, N) (hands count as their forearm)."""
    return _geometry(params, surface_subject(subject), frame, settings)[3].argmin(axis=2)


def normal_equations(jac, w, r):
    """A = J^T diag(w) J and g = J^T diag(w) r."""
    return jac.T @ (jac * w[:, None]), jac.T @ (w * r)


def damped_steps(a, g, lams):
    """-(A + lam diag(A))^-1 g per lam, diag(A) floored at 1e-9 of its largest entry."""
    d = np.maximum(np.diag(a), 1e-9 * max(np.diag(a).max(), 1e-30))
    return np.stack([np.linalg.solve(a + lam * np.diag(d), -g) for lam in lams])


# ------------------------------------------------------------------ frame preparation (engine.fitting.frame_data)
def nn_distances(pts):
    """Every point's distance to its nearest other point (N,), all pairs."""
    d = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=2)
    np.fill_diagonal(d, np.inf)
    return d.min(axis=1)


def splat(rows, cols, z, h, w):
    """Depth image (h, w) float32: least z per pixel, an empty pixel the least of its 3x3
    neighbours' own values, -1 where still empty."""
    from scipy import ndimage

    buf = np.full((h, w), np.inf)
    np.minimum.at(buf, (rows, cols), z)
    filled = ndimage.minimum_filter(buf, size=3, mode="constant", cval=np.inf)
    buf = np.where(np.isinf(buf), filled, buf)
    return np.where(np.isinf(buf), -1.0, buf).astype(np.float32)



# ------------------------------------------------------------------ swarm (engine.fitting.swarm)
def pso_update(x, v, pbest, nbest, r1, r2, active, lo, hi, vmax, k, w, c1, c2):
    """The velocity and position step, in place, as whole-array numpy operations."""
    v *= w
    v += c1 * r1 * (pbest - x)
    v += c2 * r2 * (nbest - x)
    v *= k
    np.clip(v, -vmax, vmax, out=v)
    v[:, ~active] = 0.0
    x += v
    out = (x < lo) | (x > hi)
    np.clip(x, lo, hi, out=x)
    v[out] = 0.0


def adopt_bests(f, x, pbest_f, pbest_x):
    """Personal bests after an evaluation, as numpy masks: (pbest_f, pbest_x) copies."""
    better = f < pbest_f
    return np.where(better, f, pbest_f), np.where(better[:, None], x, pbest_x)


def stream_rows(seed, pid, frame, attempt, stream, first, rows, dim):
    """SplitMix64 in Python integers: (P, rows, dim) values of each particle's stream, as
    ``engine.fitting.streams`` documents its keys (frames keyed as frame * 64 + attempt)."""
    mask = (1 << 64) - 1
    g = 0x9E3779B97F4A7C15

    def mix(z):
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & mask
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & mask
        return z ^ (z >> 31)

    out = np.empty((len(pid), rows, dim))
    k0 = mix((seed + g) & mask)
    for i, p in enumerate(pid):
        k = mix(k0 ^ (((int(p) + 1) * g) & mask))
        k = mix(k ^ (((frame * 64 + attempt + 1) * g) & mask))
        k = mix(k ^ (((stream + 1) * g) & mask))
        for r in range(rows):
            for d in range(dim):
                n = (first + r) * dim + d
                out[i, r, d] = (mix((k + (n + 1) * g) & mask) >> 11) * 2.0 ** -53
    return out


def columns(points):
    """The cloud's arrays as numpy makes them: float64 points, float32 x / y / z, the mean,
    min and max over the points."""
    pts = points.astype(np.float64)
    p32 = points.astype(np.float32)
    return pts, p32[:, 0], p32[:, 1], p32[:, 2], pts.mean(axis=0), pts.min(axis=0), \
        pts.max(axis=0)
