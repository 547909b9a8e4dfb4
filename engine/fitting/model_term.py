"""The model->data term: a free-space penalty on fixed samples of the model's surface.

A golden-angle spiral of samples on each limb's side (:func:`limb_samples`; the cylinder,
the spheroid for ``kind`` "endpoints", or the ellipse for limbs given semi-axes) is checked
against each view's depth buffer (``engine.fitting.frame_data``).  A sample facing the sensor
pays ``clip(z_buffer - z_sample, 0, tau)`` where its pixel holds data and ``tau`` where the
pixel is empty or outside the image: a sample in free space in front of the data pays, one
behind it (occluded, or inside the body) does not.  ``kernel_model_to_data`` is the
validating public wrapper; reference: ``tests/support/naive.py`` (``model_to_data``).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from . import model
from .data_term import KINDS
from .frame_data import FrameData, check_frame
from .jit import JIT
from .model import Subject

GOLDEN = np.pi * (3.0 - np.sqrt(5.0))  # golden angle, radians
_SAMPLES: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


def limb_samples(count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fixed surface samples of a limb: fraction along it, cos and sin of the angle (count,).

    A golden-angle spiral: sample k at fraction (k + 0.5) / count along the bone and angle
    k * golden angle around it, measured from the bone's local X towards local Z.
    """
    count = int(count)
    if count not in _SAMPLES:
        k = np.arange(count, dtype=np.float64)
        ang = k * GOLDEN
        _SAMPLES[count] = ((k + 0.5) / count, np.cos(ang), np.sin(ang))
    return _SAMPLES[count]


@njit(**JIT)
def m2d_one(rot, head, lengths, radii, kind, st, sc, ss, cams, depth, tau, lw, per_limb, ell):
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
    ell1 sc X + ell0 ss Z (the ellipse's outward normal, unnormalised); every sample of a
    limb moves ``ell[li, 3]`` along Z (the surface's axis forward of the bone).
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
        off = ell[li, 3] if ell.shape[0] > 0 else 0.0  # the surface's axis, forward of the bone
        for c in range(nv):
            # the bone's axes and head in this camera's coordinates (u right, v down, w
            # forward from the sensor), so a sample costs one small affine map
            ox = head[li, 0] + rot[li, 0, 2] * off - cams[c, 0]
            oy = head[li, 1] + rot[li, 1, 2] * off - cams[c, 1]
            oz = head[li, 2] + rot[li, 2, 2] * off - cams[c, 2]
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
def _m2d_batch(rot, head, lengths, radii, kind, st, sc, ss, cams, depth, tau, out):
    """out[p] = model->data mean penalty of particle p (sum / (L * S * C))."""
    norm = rot.shape[1] * st.shape[0] * cams.shape[0]
    nolimb = np.empty(0)
    ones = np.ones(rot.shape[1])
    for p in prange(rot.shape[0]):
        out[p] = m2d_one(rot[p], head[p], lengths, radii, kind, st, sc, ss, cams, depth, tau,
                         ones, nolimb, np.empty((0, 3))) / norm


def kernel_model_to_data(
    rot: np.ndarray,
    head: np.ndarray,
    subject: Subject,
    frame: FrameData,
    *,
    samples_per_limb: int = 24,
    tau: float = 0.10,
    kind: str = "cylinder",
) -> np.ndarray:
    """The raw model->data kernel on given bone frames: mean penalty per particle, (P,).

    rot (P,9,3,3), head (P,9,3) float64 as from ``model.bone_frames``.
    """
    if not (isinstance(rot, np.ndarray) and rot.dtype == np.float64 and rot.ndim == 4
            and rot.shape[1:] == (model.N_LIMB, 3, 3)):
        raise ValueError(f"rot must be float64 (P, {model.N_LIMB}, 3, 3)")
    if not (isinstance(head, np.ndarray) and head.dtype == np.float64
            and head.shape == rot.shape[:2] + (3,)):
        raise ValueError(f"head must be float64 (P, {model.N_LIMB}, 3) matching rot")
    subject = model.check_subject(subject)
    frame = check_frame(frame)
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {sorted(KINDS)}; got {kind!r}")
    st, sc, ss = limb_samples(samples_per_limb)
    out = np.empty(rot.shape[0])
    _m2d_batch(np.ascontiguousarray(rot), np.ascontiguousarray(head),
               np.ascontiguousarray(subject.lengths, dtype=np.float64),
               np.ascontiguousarray(subject.radii, dtype=np.float64),
               KINDS[kind], st, sc, ss, frame.cams, frame.depth, float(tau), out)
    return out
