"""Test clouds with known truth: points sampled on the model's own surface at a pose.

Used by the tracker and CLI tests (no dependence on the BVH synthesiser): a clean frame
is the model's surface at a known pose, optionally only the half facing a sensor, with
Gaussian noise.
"""

from __future__ import annotations

import numpy as np

from engine import skeleton as sk
from engine.fitting import cost, model


def sample_surface(params: np.ndarray, subject: model.Subject, n: int, seed: int = 0,
                   noise: float = 0.0, viewpoint: np.ndarray | None = None,
                   head_top: str = "dome", trunk_aspect: float | None = None,
                   head_shape: tuple[float, float] | None = None) -> np.ndarray:
    """``n`` points (float32 (n,3)) on the limb cylinders of pose ``params`` (24,).

    The trunk's cross-section is the cost's ellipse (``trunk_aspect``, default the cost's
    own: ``engine.fitting.cost.limb_ellipses``; 1: a circle of the subject's radius), and
    so is the head's (``head_shape`` (aspect, forward in radii), default the cost's; (1, 0): a
    round head on its bone).

    Points are spread over limbs in proportion to their side area; with a ``viewpoint``
    only surface facing it is kept (a single-sensor cloud).  A capped limb (the head,
    ``skeleton.CAPPED_LIMBS``) is the cost's capsule: its side stops a radius short of the
    tail joint and a dome reaches the joint; ``head_top="flat"``: every side runs to its
    tail joint, no dome (the calibration's flat-topped head).
    """
    if head_top not in ("dome", "flat"):
        raise ValueError(f"head_top must be 'dome' or 'flat', not {head_top!r}")
    rng = np.random.default_rng(seed)
    rot, head = model.bone_frames(np.asarray(params, dtype=np.float64), subject)
    rot, head = rot[0], head[0]
    flat = head_top == "flat"
    lengths = np.array(subject.lengths, dtype=np.float64) if flat else \
        model.surface_lengths(subject)
    r = subject.radii
    k = cost.CostSettings().trunk_aspect if trunk_aspect is None else float(trunk_aspect)
    semi = np.stack([r, r], axis=1)  # (L, 2): half-width along local X, half-depth along Z
    semi[0] = (2.0 * r[0] / (1.0 + k), 2.0 * k * r[0] / (1.0 + k))
    d = cost.CostSettings()
    kh, fwd = (d.head_aspect, d.head_forward) if head_shape is None else head_shape
    h = sk.LIMBS.index("head")
    semi[h] = (2.0 * r[h] / (1.0 + kh), 2.0 * kh * r[h] / (1.0 + kh))
    shift = np.zeros(len(sk.LIMBS))
    shift[h] = fwd * r[h]  # along the bone's local Z (forward)
    dome = np.where(model.CAPPED & (not flat), r, 0.0)  # dome area 2 pi r^2 = side of r
    area = (lengths + dome) * r
    out = []
    while sum(len(o) for o in out) < n:
        m = 4 * n
        limb = rng.choice(len(sk.LIMBS), size=m, p=area / area.sum())
        u = rng.random(m) * (lengths[limb] + dome[limb])
        on_dome = u > lengths[limb]
        ang = rng.random(m) * 2 * np.pi
        # side: height u; dome: uniform on the hemisphere (cos of the polar angle uniform)
        c = np.where(on_dome, rng.random(m), 0.0) if not flat else np.zeros(m)
        sn = np.sqrt(1.0 - c * c)
        normal_local = np.stack([np.cos(ang) * sn, c, np.sin(ang) * sn], axis=1)
        base = np.where(on_dome, lengths[limb], u)
        local = normal_local * r[limb][:, None]
        side = ~on_dome
        local[side, 0] = np.cos(ang[side]) * semi[limb[side], 0]
        local[side, 2] = np.sin(ang[side]) * semi[limb[side], 1]
        local[on_dome, 0] *= semi[limb[on_dome], 0] / r[limb[on_dome]]  # an elliptic dome
        local[on_dome, 2] *= semi[limb[on_dome], 1] / r[limb[on_dome]]
        local[:, 1] += base
        local[:, 2] += shift[limb]
        pts = head[limb] + np.einsum("mij,mj->mi", rot[limb], local)
        nl = normal_local.copy()  # the ellipse's outward normal on the side
        nl[side, 0] = np.cos(ang[side]) / semi[limb[side], 0]
        nl[side, 2] = np.sin(ang[side]) / semi[limb[side], 1]
        nrm = np.einsum("mij,mj->mi", rot[limb], nl)
        if viewpoint is not None:
            keep = np.einsum("mi,mi->m", nrm, np.asarray(viewpoint) - pts) > 0
            pts = pts[keep]
        out.append(pts)
    pts = np.concatenate(out)[:n]
    if noise:
        pts = pts + rng.normal(0.0, noise, pts.shape)
    return np.ascontiguousarray(pts, dtype=np.float32)


def test_pose(seed: int = 1) -> np.ndarray:
    """A plausible non-trivial pose (24,) well inside the limits."""
    rng = np.random.default_rng(seed)
    p = model.CANONICAL.copy()
    p[:3] = [0.1, 0.2, 0.9]
    span = model.HI - model.LO
    mid = (model.HI + model.LO) / 2
    p[3:] = np.clip(model.CANONICAL[3:] + rng.normal(0, 0.12, 21) * span[3:],
                    mid[3:] - 0.35 * span[3:], mid[3:] + 0.35 * span[3:])
    p[4] = rng.uniform(-20, 20)  # yaw near facing the sensor at -Y
    return p


def wave_sequence(n_frames: int, seed: int = 0) -> np.ndarray:
    """(F, 24) a smooth waving motion: the right arm raises and the elbow swings."""
    f = np.arange(n_frames)
    base = model.CANONICAL.copy()
    base[:3] = [0.0, 0.0, 0.9]
    poses = np.tile(base, (n_frames, 1))
    poses[:, sk.dof_index("r_shoulder_rz")] = 70 - 60 * np.sin(f / 12.0)
    poses[:, sk.dof_index("r_elbow_rx")] = 40 + 35 * np.sin(f / 5.0)
    poses[:, sk.dof_index("root_ry")] = 8 * np.sin(f / 20.0)
    poses[:, 0] = 0.01 * f
    return poses


VIEW = np.array([0.0, -2.5, 1.3])
