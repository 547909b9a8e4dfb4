"""A synthetic body surface for rendering test clouds: deliberately NOT the fitter's cylinders.

The fitter models every limb as a cylinder; a yardstick that rendered those same
cylinders would hide the model's shape bias.  So this body has what real people have
and the model lacks (the design notes measured 2-4 cm of bias from exactly these):

* a torso swept along the skeleton's own spine joints (it bends when the spine does),
  with a superelliptic cross-section wider than deep, a waist, a chest, and a shoulder
  cap reaching the shoulder joints;
* a neck, and an ellipsoidal head from the jaw (below the skull-base joint) to the
  head-top joint, deeper than wide, extending forward of the skull base (the face);
* tapered upper arms and forearms with rounded joints;
* flat hands that extend ~18 cm beyond the wrist joint;
* legs only on request: the default is a speaker seated behind a desk, nothing below
  the hips.

The surface is produced as dense samples (world points, metres); ``engine.evaluation.synth``
z-buffers them per sensor pixel.  Dimensions scale with the skeleton (shoulder span for
the torso, arm length for the limbs) and are returned as limb radii for subject files.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import skeleton as sk
from ..fitting import model
from .roles import Posed, _unit

HEAD_BELOW_SKULL_BASE = 0.05   # m: the jaw reaches this far below the skull-base joint


@dataclass(frozen=True)
class Dimensions:
    """Body sizes in metres (half-widths, radii), derived from one skeleton."""

    chest_half_width: float
    chest_half_depth: float
    neck_radius: float
    head_axes: tuple[float, float, float]     # lateral, forward, vertical (a default) semi-axes
    upper_arm_radii: tuple[float, float]      # at the shoulder, at the elbow
    forearm_radii: tuple[float, float]        # at the elbow, at the wrist
    hand_length: float
    hand_half_width: float
    hand_half_thickness: float
    thigh_radii: tuple[float, float]
    shin_radii: tuple[float, float]
    exponent: float = 2.6                     # torso superellipse (2 = ellipse)

    def radii(self) -> dict[str, float]:
        """Per-limb radii (skeleton.LIMBS) an honest subject file would give this body."""
        ua = float(np.mean(self.upper_arm_radii))
        fa = float(np.mean(self.forearm_radii))
        # The trunk cylinder that best covers a wider-than-deep section: the mean of the
        # half-width and half-depth (the fitter's model has only one number).
        trunk = 0.5 * (self.chest_half_width + self.chest_half_depth)
        head = float(np.mean(self.head_axes[:2]))
        collar = self.upper_arm_radii[0]
        return {
            "clavicle": trunk, "neck_top": self.neck_radius, "head": head,
            "l_shoulder": collar, "l_elbow": ua, "l_wrist": fa,
            "r_shoulder": collar, "r_elbow": ua, "r_wrist": fa,
        }


def dimensions(joints: np.ndarray) -> Dimensions:
    """Body sizes for a skeleton whose joints (F,10,3) are given (metres)."""
    j = {n: joints[:, k] for k, n in enumerate(sk.JOINTS)}
    half_span = 0.5 * float(np.median(np.linalg.norm(j["l_shoulder"] - j["r_shoulder"], axis=1)))
    arm = float(np.median(
        np.linalg.norm(j["l_elbow"] - j["l_shoulder"], axis=1)
        + np.linalg.norm(j["l_wrist"] - j["l_elbow"], axis=1)
    ))
    k = float(np.clip(arm / 0.50, 0.8, 1.2))       # limb size factor
    width = float(np.clip(half_span - 0.01, 0.09, 0.22))
    return Dimensions(
        chest_half_width=width, chest_half_depth=0.65 * width,
        neck_radius=0.05 * k, head_axes=(0.075 * k, 0.095 * k, 0.115 * k),
        upper_arm_radii=(0.048 * k, 0.040 * k), forearm_radii=(0.040 * k, 0.030 * k),
        hand_length=0.18 * k, hand_half_width=0.043 * k, hand_half_thickness=0.016 * k,
        thigh_radii=(0.075 * k, 0.05 * k), shin_radii=(0.05 * k, 0.035 * k),
    )


# ---------------------------------------------------------------------------------------
# Parametric surfaces, each returning (N,3) world samples at roughly ``spacing`` apart.

def _frame(axis: np.ndarray, hint: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors orthogonal to unit ``axis``, the first as close to ``hint`` as can be."""
    u = hint - axis * (hint @ axis)
    if np.linalg.norm(u) < 1e-6:
        alt = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        u = alt - axis * (alt @ axis)
    u = u / np.linalg.norm(u)
    return u, np.cross(axis, u)


def _superellipse(theta: np.ndarray, n: float) -> tuple[np.ndarray, np.ndarray]:
    c, s = np.cos(theta), np.sin(theta)
    e = 2.0 / n
    return np.sign(c) * np.abs(c) ** e, np.sign(s) * np.abs(s) ** e


def tube(a: np.ndarray, b: np.ndarray, ra: tuple[float, float], rb: tuple[float, float],
         spacing: float, hint: np.ndarray | None = None, n: float = 2.0) -> np.ndarray:
    """Side of a tapered (super)elliptic tube from ``a`` to ``b``; r = (along hint, across)."""
    axis = b - a
    length = float(np.linalg.norm(axis))
    if length < 1e-9:
        return np.empty((0, 3))
    axis = axis / length
    u, v = _frame(axis, np.array([1.0, 0.0, 0.0]) if hint is None else hint)
    rings = max(2, int(np.ceil(length / spacing)) + 1)
    around = max(8, int(np.ceil(2 * np.pi * max(ra + rb) / spacing)))
    t = np.linspace(0.0, 1.0, rings)[:, None]
    th = np.linspace(0.0, 2 * np.pi, around, endpoint=False)[None, :]
    cu, cv = _superellipse(th, n)
    r0 = ra[0] + (rb[0] - ra[0]) * t
    r1 = ra[1] + (rb[1] - ra[1]) * t
    pts = (a + t[..., None] * (b - a)
           + (r0 * cu)[..., None] * u + (r1 * cv)[..., None] * v)
    return pts.reshape(-1, 3)


def ellipsoid(centre: np.ndarray, axes: np.ndarray, radii: tuple[float, float, float],
              spacing: float, half: np.ndarray | None = None) -> np.ndarray:
    """Ellipsoid surface; ``axes`` (3,3) rows are its unit axes; ``half`` keeps one side."""
    big = max(radii)
    nlat = max(6, int(np.ceil(np.pi * big / spacing)))
    phi = (np.arange(nlat) + 0.5) / nlat * np.pi           # from the +axis-2 pole
    out = []
    for p in phi:
        ring = max(6, int(np.ceil(2 * np.pi * big * np.sin(p) / spacing)))
        th = np.linspace(0.0, 2 * np.pi, ring, endpoint=False)
        local = np.stack([radii[0] * np.sin(p) * np.cos(th),
                          radii[1] * np.sin(p) * np.sin(th),
                          np.full_like(th, radii[2] * np.cos(p))], axis=1)
        out.append(local)
    local = np.concatenate(out)
    pts = centre + local @ axes
    if half is not None:
        pts = pts[(pts - centre) @ half >= 0.0]
    return pts


def sphere(c: np.ndarray, r: float, spacing: float) -> np.ndarray:
    return ellipsoid(c, np.eye(3), (r, r, r), spacing)


def _torso(spine: np.ndarray, lateral: np.ndarray, shoulders: np.ndarray,
           dim: Dimensions, spacing: float) -> np.ndarray:
    """Sweep a superellipse along the spine polyline (S,3), up to the shoulders."""
    seg = np.diff(spine, axis=0)
    top_dir = _unit(seg[-1])
    # Reach at least the shoulder joints' height along the top segment (CMU skeletons
    # put the upper-arm joints above the base of the neck).
    reach = float((shoulders.mean(axis=0) - spine[-1]) @ top_dir) + 0.03
    if reach > 0:
        spine = np.vstack([spine, spine[-1] + top_dir * reach])
        lateral = np.vstack([lateral, lateral[-1:]])
    seg_len = np.linalg.norm(np.diff(spine, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    total = float(cum[-1])
    if total < 1e-6:
        return np.empty((0, 3))
    rings = max(3, int(np.ceil(total / spacing)) + 1)
    d = np.linspace(0.0, total, rings)
    s = d / total
    centre = np.stack([np.interp(d, cum, spine[:, k]) for k in range(3)], axis=1)
    lat = _unit(np.stack([np.interp(d, cum, lateral[:, k]) for k in range(3)], axis=1))
    k_seg = np.clip(np.searchsorted(cum, d, side="right") - 1, 0, len(seg_len) - 1)
    tangent = _unit(np.diff(spine, axis=0)[k_seg])
    lat = _unit(lat - tangent * np.sum(lat * tangent, axis=1, keepdims=True))
    fwd = np.cross(lat, tangent)                    # f = left x up
    # Width and depth profiles: hips, waist, chest, shoulder cap.
    w = np.interp(s, [0.0, 0.45, 0.75, 0.92, 1.0], [0.92, 0.82, 1.0, 1.0, 0.80])
    dd = np.interp(s, [0.0, 0.45, 0.75, 0.92, 1.0], [0.95, 0.88, 1.0, 0.9, 0.70])
    a = dim.chest_half_width * w
    b = dim.chest_half_depth * dd
    around = max(12, int(np.ceil(2 * np.pi * dim.chest_half_width / spacing)))
    th = np.linspace(0.0, 2 * np.pi, around, endpoint=False)
    cu, cv = _superellipse(th, dim.exponent)
    side = (centre[:, None] + (a[:, None] * cu[None])[..., None] * lat[:, None]
            + (b[:, None] * cv[None])[..., None] * fwd[:, None]).reshape(-1, 3)
    # Top cap: concentric superellipses closing the shoulder line towards the neck.
    caps = []
    n_cap = max(2, int(np.ceil(a[-1] / spacing)))
    for q in np.linspace(0.0, 1.0, n_cap, endpoint=False)[1:]:
        ring = max(8, int(np.ceil(around * (1 - q))))
        tq = np.linspace(0.0, 2 * np.pi, ring, endpoint=False)
        qu, qv = _superellipse(tq, dim.exponent)
        lift = 0.03 * np.sqrt(1 - (1 - q) ** 2)     # a shallow dome
        caps.append(centre[-1] + tangent[-1] * lift
                    + ((1 - q) * a[-1] * qu)[:, None] * lat[-1]
                    + ((1 - q) * b[-1] * qv)[:, None] * fwd[-1])
    return np.vstack([side] + caps) if caps else side


def surface(posed: Posed, f: int, dim: Dimensions, spacing: float = 0.004,
            legs: bool = False) -> np.ndarray:
    """Dense surface samples (N,3) of frame ``f`` (an index into ``posed``), metres."""
    j = {n: posed.joints[f, k] for k, n in enumerate(sk.JOINTS)}
    parts = [_torso(posed.spine[f], posed.lateral[f],
                    np.stack([j["l_shoulder"], j["r_shoulder"]]), dim, spacing)]
    neck_axis = _unit(j["neck_top"] - j["clavicle"])
    parts.append(tube(j["clavicle"] - 0.02 * neck_axis, j["neck_top"],
                      (dim.neck_radius,) * 2, (dim.neck_radius * 0.9,) * 2, spacing))
    # Head: top of the ellipsoid on the head-top joint, face forward of the skull base.
    up = _unit(j["head"] - j["neck_top"])
    fwd = posed.head_forward[f] - up * (posed.head_forward[f] @ up)
    fwd = _unit(fwd) if np.linalg.norm(fwd) > 1e-6 else _frame(up, np.array([0, -1.0, 0]))[0]
    lat = np.cross(up, fwd)
    # The skull spans from a little below the skull-base joint (the jaw) to the head-top
    # joint, so its height follows the rig's own head length (10 cm End Sites in some
    # Bandai-Namco files, 15 cm extrapolated, 21 cm in our default model).
    length = float(np.linalg.norm(j["head"] - j["neck_top"]))
    half_height = float(np.clip(0.5 * (length + HEAD_BELOW_SKULL_BASE), 0.08, 0.125))
    ha = (dim.head_axes[0], dim.head_axes[1], half_height)
    centre = j["head"] - up * half_height + fwd * 0.02
    parts.append(ellipsoid(centre, np.stack([lat, fwd, up]), ha, spacing))
    for side in ("l", "r"):
        sh, el, wr = j[f"{side}_shoulder"], j[f"{side}_elbow"], j[f"{side}_wrist"]
        ua, fa = dim.upper_arm_radii, dim.forearm_radii
        parts.append(tube(sh, el, (ua[0],) * 2, (ua[1],) * 2, spacing))
        parts.append(tube(el, wr, (fa[0],) * 2, (fa[1],) * 2, spacing))
        parts.append(sphere(sh, ua[0], spacing))
        parts.append(sphere(el, 0.5 * (ua[1] + fa[0]), spacing))
        parts.append(sphere(wr, fa[1], spacing))
        d = posed.hand_dir[side][f]
        nrm = posed.palm_normal[side][f]
        across = _unit(np.cross(d, nrm))
        hl = 0.5 * dim.hand_length
        parts.append(ellipsoid(wr + d * (hl - 0.01), np.stack([across, nrm, d]),
                               (dim.hand_half_width, dim.hand_half_thickness, hl + 0.01),
                               spacing))
    if legs:
        for chain in posed.legs.values():
            hip, knee, ankle = chain[f]
            parts.append(tube(hip, knee, (dim.thigh_radii[0],) * 2, (dim.thigh_radii[1],) * 2,
                              spacing))
            parts.append(tube(knee, ankle, (dim.shin_radii[0],) * 2, (dim.shin_radii[1],) * 2,
                              spacing))
            parts.append(sphere(knee, dim.thigh_radii[1], spacing))
            parts.append(sphere(hip, dim.thigh_radii[0], spacing))
    return np.vstack([p for p in parts if len(p)])


def posed_from_model(params: np.ndarray, subject: model.Subject, fps: float = 30.0,
                     frames: np.ndarray | None = None) -> Posed:
    """A ``Posed`` sequence driven by our own model's FK (params (F,24) metres/degrees)."""
    params = np.atleast_2d(np.asarray(params, dtype=np.float64))
    rot, _ = model.bone_frames(params, subject)
    joints = model.forward_kinematics(params, subject)
    li = {n: k for k, n in enumerate(sk.LIMBS)}
    trunk = rot[:, li["clavicle"]]
    spine = joints[:, [sk.JOINTS.index("root"), sk.JOINTS.index("clavicle")]]
    lateral = np.repeat(trunk[:, None, :, 0], 2, axis=1)      # trunk local X = left
    head = rot[:, li["head"]]
    hand_dir, palm = {}, {}
    for side in ("l", "r"):
        fore = rot[:, li[f"{side}_wrist"]]
        hand_dir[side] = fore[:, :, 1]                         # along the forearm
        palm[side] = fore[:, :, 0]                             # rest: palms down
    n = params.shape[0]
    return Posed(
        frames=np.arange(n) if frames is None else np.asarray(frames, dtype=np.int64),
        fps=float(fps), joints=joints, spine=spine, lateral=lateral,
        head_up=head[:, :, 1], head_forward=head[:, :, 2], hand_dir=hand_dir,
        palm_normal=palm, legs={}, transform=np.eye(4), roles=None,
    )
