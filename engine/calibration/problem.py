"""The joint shape + poses least-squares problem over the chosen frames.

Residuals, each in units of the point noise: data -> model (each point's Cauchy-robust
distance to the nearest limb surface), model -> data (samples on each limb's sensor-facing
side that lie in free space), a collar pose prior, and the shape priors (proportions,
left-right symmetry, the trunk + neck + head column).  A frame's residuals depend on its
own pose and on the shape only (``JointProblem.row_frame``).
"""

from __future__ import annotations

import math

import numpy as np

from .. import skeleton as sk
from ..fitting import cost, model
from .frames import Frame
from .kernel import data_distances
from .layout import (
    COLLAR_CANON,
    COLLAR_DOFS,
    COLUMN,
    DEF_LEN,
    DEF_RAD,
    FOREARMS,
    GOLDEN,
    HAND_LEN,
    HAND_RAD,
    HAND_RADIUS,
    HAND_RATIO,
    HI_FACTOR,
    N_SEG,
    N_SHAPE,
    PAIRS,
    SEGMENTS,
    D,
    L,
)
from .settings import CalibrationSettings


def _robust(d: np.ndarray, c: float) -> np.ndarray:
    """Signed Cauchy residual: r^2 = c^2 log(1 + (d/c)^2), ~d near 0, log-growth far out."""
    return np.sign(d) * c * np.sqrt(np.log1p((d / c) ** 2))


class JointProblem:
    """The joint shape + poses least-squares problem over the chosen frames.

    Variables: x = [log lengths (9), log radii (9), log scale (1), K poses (24 each, in
    metres and radians)].  ``residuals(x)`` is a fixed-length vector (see the module
    docstring); ``row_frame()`` the frame each of its rows belongs to.
    """

    def __init__(self, frames: list[Frame], s: CalibrationSettings):
        self.frames = frames
        self.s = s
        self.k = len(frames)
        self.n_pts = frames[0].sub.shape[0]
        self.pts = np.stack([f.sub for f in frames])  # (K,N,3)
        self.px, self.py, self.pz = (np.ascontiguousarray(self.pts[:, :, c]) for c in range(3))
        st = (np.arange(s.samples) + 0.5) / s.samples
        ang = np.arange(s.samples) * GOLDEN
        self.st, self.sc, self.ss = st, np.cos(ang), np.sin(ang)
        self.n_views = [f.fd.cams.shape[0] for f in frames]
        self.n_seg = N_SEG if s.hands else L
        self.n_model = [self.n_seg * s.samples * c for c in self.n_views]
        self.w_data = math.sqrt(s.n_eff / self.n_pts) / s.noise
        self.w_model = [math.sqrt(s.model_weight * s.n_eff / m) / s.noise
                        for m in self.n_model]
        self.n_prior = L + L + 1 + 2 + 1 + 2 * len(PAIRS)
        self.is_angle = model.IS_ANGLE
        self.fixed = np.zeros(N_SHAPE + self.k * D, dtype=bool)  # variables held still
        segs = SEGMENTS[:self.n_seg]
        self.round_lo = np.array([n in s.round_lo for n in segs])
        # A capped limb (``skeleton.CAPPED_LIMBS``) is the fitter's capsule: its side ends
        # at ``model.surface_lengths`` and a dome of its radius reaches the tail joint.
        self.round_hi = np.array([n in s.round_hi or n in sk.CAPPED_LIMBS for n in segs])
        # The fitter's hands are capsules (``cost.hand_geometry``): round at both ends.
        fitter_hand = np.array([n not in sk.LIMBS and not s.free_hands for n in segs])
        self.round_lo |= fitter_hand
        self.round_hi |= fitter_hand
        self.fixed[[HAND_LEN, HAND_RAD]] = not (s.hands and s.free_hands)
        # The fitter's trunk and head cross-sections (cost.limb_ellipses): ellipses of
        # aspect k whose half-width and half-depth average the radius, the head's surface
        # forward of its bone by a share of its radius; every other segment round.
        self.cost_settings = cs = cost.CostSettings()
        self.aspect = np.ones(self.n_seg)
        self.aspect[0] = cs.trunk_aspect
        self.aspect[cost.HEAD] = cs.head_aspect
        self.semi_x, self.semi_z = cost.ellipse_semi_axes(1.0, self.aspect)  # x the radius

    # -- packing -------------------------------------------------------------------
    def pack(self, lengths: np.ndarray, radii: np.ndarray, scale: float,
             poses: np.ndarray, hand: tuple[float, float] | None = None) -> np.ndarray:
        p = np.array(poses, dtype=np.float64).copy()
        p[:, self.is_angle] = np.deg2rad(p[:, self.is_angle])
        if hand is None:
            hand = (HAND_RATIO * float(np.mean(lengths[list(FOREARMS)])), HAND_RADIUS * scale)
        return np.concatenate([np.log(lengths), np.log(radii), [math.log(scale)],
                               np.log(hand), p.ravel()])

    def hand(self, x: np.ndarray) -> tuple[float, float]:
        """The hand segment's length and radius (m): the nuisance numbers with
        ``free_hands``, else the fitter's hand (``cost.hand_geometry``; the mean of the two
        sides, which the symmetry prior keeps alike)."""
        if self.s.free_hands:
            return float(np.exp(x[HAND_LEN])), float(np.exp(x[HAND_RAD]))
        hl, hr = self._fitter_hands(np.exp(x[:L]), np.exp(x[L:2 * L]))
        return float(hl.mean()), float(hr.mean())

    @staticmethod
    def _fitter_hands(lengths: np.ndarray, radii: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(2,) hand segment lengths and radii, left then right, as the fitter has them."""
        hl, hr = cost.hand_geometry(model.Subject(lengths=lengths, radii=radii),
                                    cost.CostSettings(hands=True))
        fa = list(FOREARMS)
        return hl[fa], hr[fa]

    def unpack(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
        lengths = np.exp(x[:L])
        radii = np.exp(x[L:2 * L])
        scale = float(np.exp(x[2 * L]))
        p = x[N_SHAPE:].reshape(self.k, D).copy()
        p[:, self.is_angle] = np.rad2deg(p[:, self.is_angle])
        return lengths, radii, scale, p

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        llo = np.log(np.clip(0.4 * DEF_LEN, *sk.LENGTH_BOUNDS))
        lhi = np.log(np.clip(2.0 * DEF_LEN * HI_FACTOR, *sk.LENGTH_BOUNDS))
        rlo = np.log(np.clip(0.25 * DEF_RAD, *sk.RADIUS_BOUNDS))
        rhi = np.log(np.clip(3.0 * DEF_RAD, *sk.RADIUS_BOUNDS))
        plo, phi = [], []
        for f in self.frames:
            lo, hi = model.LO.copy(), model.HI.copy()
            lo[:3] = np.maximum(lo[:3], f.fd.lo - 0.5)
            hi[:3] = np.minimum(hi[:3], f.fd.hi + 0.5)
            lo[self.is_angle] = np.deg2rad(lo[self.is_angle])
            hi[self.is_angle] = np.deg2rad(hi[self.is_angle])
            plo.append(lo)
            phi.append(hi)
        lo = np.concatenate([llo, rlo, [math.log(0.6), math.log(0.02), math.log(0.008)],
                             np.concatenate(plo)])
        hi = np.concatenate([lhi, rhi, [math.log(1.6), math.log(0.30), math.log(0.08)],
                             np.concatenate(phi)])
        return lo, hi

    # -- pieces --------------------------------------------------------------------
    def geometry(self, x: np.ndarray):
        """Segments of every frame: limbs then hands (frames, heads, surface lengths, radii).

        A limb's segment is its capsule's as the fitter's cost has it
        (``model.surface_lengths``: a capped limb's side stops a radius short of its tail
        joint, and ``round_hi`` domes it; each surface moved along its bone's Z by the
        fitter's offset, ``cost.limb_ellipses``: the head's forward of the neck's top)."""
        lengths, radii, scale, poses = self.unpack(x)
        subject = model.Subject(lengths=lengths, radii=radii)
        rot, head = model.bone_frames(poses, subject)  # (K,9,3,3), (K,9,3)
        offset = cost.limb_ellipses(subject, self.cost_settings)[:, 3]  # (9,) metres
        head = head + rot[:, :, :, 2] * offset[None, :, None]
        surface = model.surface_lengths(subject)
        if not self.s.hands:
            return surface, radii, scale, poses, rot, head
        fa = list(FOREARMS)
        if self.s.free_hands:
            hand_len, hand_rad = (np.full(2, v) for v in self.hand(x))
        else:
            hand_len, hand_rad = self._fitter_hands(lengths, radii)
        rot = np.concatenate([rot, rot[:, fa]], axis=1)                   # (K,11,3,3)
        tips = head[:, fa] + rot[:, fa][:, :, :, 1] * lengths[fa][None, :, None]
        head = np.concatenate([head, tips], axis=1)                        # (K,11,3)
        seg_len = np.concatenate([surface, hand_len])
        seg_rad = np.concatenate([radii, hand_rad])
        return seg_len, seg_rad, scale, poses, rot, head

    def data_distances(self, rot, head, lengths, radii) -> tuple[np.ndarray, np.ndarray]:
        """Distance of every point to its nearest limb surface (K,N) and that limb.

        Distance to the finite cylinder's side, unsigned as in the fitter's cost (a point
        on any limb's surface is explained, even where limbs overlap): |rho - r| along the
        bone, and beyond an end the distance to that end's rim -- not the capsule the
        fitter uses: a capsule's round end explains points past it almost for free
        (~delta^2 / 2r), which leaves the length of an end limb nearly undetermined.  But
        rounded where a body is round (``round_lo``/``round_hi``): the deltoid over the
        shoulder, the elbow, the jaw and chin below the skull base; with flat ends only,
        those surfaces were explained by stretching the neighbour.  A capped limb (the
        head) is the fitter's capsule at its top: its side ends at the surface length and a
        dome of its radius reaches the tail joint (``geometry``).  A soft minimum over limbs
        (temperature ``softmin`` metres): the hard minimum's kinks where the nearest limb
        changes would defeat the Gauss-Newton model.  The numba kernel is
        ``engine.calibration.kernel``; its numpy reference ``tests/support/naive.py``.
        """
        return data_distances(self.px, self.py, self.pz, rot[:, :, :, 1], head, lengths,
                               radii, self.round_lo, self.round_hi, self.s.softmin,
                               across=rot[:, :, :, 0], aspect=self.aspect)

    def model_penalties(self, rot, head, lengths, radii) -> list[np.ndarray]:
        """Per frame, the free-space penalty (metres) of every sample x view (flat)."""
        nl = lengths.shape[0]
        ax = (radii * self.semi_x[:nl])[None, :, None, None]
        az = (radii * self.semi_z[:nl])[None, :, None, None]
        cx = self.sc[None, None, :, None] * rot[:, :, None, :, 0]
        cz = self.ss[None, None, :, None] * rot[:, :, None, :, 2]
        nrm = cx / ax + cz / az  # the side's outward normal, unnormalised (K,9,S,3)
        q = (head[:, :, None, :]
             + (self.st[None, None, :, None] * lengths[None, :, None, None])
             * rot[:, :, None, :, 1]
             + ax * cx + az * cz)                                           # (K,9,S,3)
        out = []
        for k, f in enumerate(self.frames):
            cams, depth = f.fd.cams, f.fd.depth
            qk = q[k].reshape(-1, 3)
            nk = nrm[k].reshape(-1, 3)
            pens = []
            nn = None
            for c in range(cams.shape[0]):
                rel = qk - cams[c, :3]
                facing = np.einsum("ij,ij->i", nk, rel) < 0.0
                zc = rel @ cams[c, 9:12]
                xc = rel @ cams[c, 3:6]
                yc = rel @ cams[c, 6:9]
                safe = np.where(zc > 1e-6, zc, 1.0)
                u = cams[c, 12] * xc / safe - cams[c, 13]
                v = cams[c, 12] * yc / safe - cams[c, 14]
                h, w = depth.shape[1], depth.shape[2]
                inside = (zc > 1e-6) & (u >= 0) & (v >= 0) & (u < w) & (v < h)
                zb = np.full(qk.shape[0], -1.0)
                iu = np.clip(u, 0, w - 1).astype(np.int64)
                iv = np.clip(v, 0, h - 1).astype(np.int64)
                zb[inside] = depth[c, iv[inside], iu[inside]]
                # Behind the data by more than the margin: occluded, costs nothing.  Else
                # the distance to the nearest point (continuous in the pose, unlike the
                # depth buffer's pixels, whose steps would defeat the finite differences).
                occluded = (zb > 0) & (zc > zb + self.s.occlusion_margin)
                need = facing & ~occluded
                if nn is None:
                    nn = np.full(qk.shape[0], np.nan)
                # The tree query is most of a residual evaluation: only for the samples
                # that pay (facing a sensor, not occluded), and each sample at most once.
                ask = need & np.isnan(nn)
                if ask.any():
                    nn[ask] = f.tree.query(qk[ask])[0]
                # Less the cloud's own spacing: a sample on the surface is that far from
                # its nearest point, and that floor would swamp the signal.
                pen = np.zeros(qk.shape[0])
                pen[need] = np.maximum(nn[need] - f.fd.spacing, 0.0)
                pens.append(pen)
            out.append(np.concatenate(pens))
        return out

    def prior_residuals(self, x: np.ndarray) -> np.ndarray:
        s = self.s
        ll, lr, ls = x[:L], x[L:2 * L], x[2 * L]
        fa = list(FOREARMS)
        # The nuisance hands' priors (zero rows when the hands are the fitter's).
        free = float(s.hands and s.free_hands)
        r = [(ll - ls - np.log(DEF_LEN)) / s.length_sd,
             (lr - ls - np.log(DEF_RAD)) / s.radius_sd,
             [ls / s.scale_sd],
             [free * (x[HAND_LEN] - math.log(HAND_RATIO) - ll[fa].mean()) / s.hand_sd,
              free * (x[HAND_RAD] - ls - math.log(HAND_RADIUS)) / s.radius_sd]]
        # The column root -> head top (sitting height less the seat) is anthropometrically
        # tight where its split into trunk, neck and head is a rig's convention: a narrow
        # prior on the sum keeps a column that reached for a hand raised above the head
        # from being an option.
        col = np.exp(ll[COLUMN]).sum()
        r.append([(math.log(col) - ls - math.log(DEF_LEN[COLUMN].sum())) / s.column_sd])
        r.append([(ll[a] - ll[b]) / s.symmetry_sd for a, b in PAIRS])
        r.append([(lr[a] - lr[b]) / s.symmetry_sd for a, b in PAIRS])
        return np.concatenate([np.asarray(v, dtype=np.float64).ravel() for v in r])

    def residuals(self, x: np.ndarray) -> np.ndarray:
        lengths, radii, _, _, rot, head = self.geometry(x)
        d, _ = self.data_distances(rot, head, lengths, radii)
        parts = [self.w_data * _robust(d, self.s.robust).ravel()]
        for w, pen in zip(self.w_model, self.model_penalties(rot, head, lengths, radii)):
            parts.append(w * _robust(pen, self.s.robust))
        # Collar pose prior: the collar's swing (forward/back) and elevation trade against
        # its length and the trunk's (a long collar swung back, or a short trunk with
        # shrugged shoulders, puts the shoulder in the same place as seen from the front);
        # held near the canonical pose (collars ~20 deg below level, as in real rigs), the
        # lengths become determined.
        poses = x[N_SHAPE:].reshape(self.k, D)
        parts.append(((poses[:, COLLAR_DOFS] - COLLAR_CANON) / math.radians(self.s.collar_sd))
                     .ravel())
        parts.append(self.prior_residuals(x))
        return np.concatenate(parts)

    def steps(self) -> np.ndarray:
        """Finite-difference step per variable: 0.1 % of a length or radius, 0.5 mm of
        root translation, 0.06 degrees of rotation (larger than rounding, smaller than the
        cost's structure)."""
        pose = np.where(model.IS_ANGLE, 1e-3, 5e-4)
        return np.concatenate([np.full(N_SHAPE, 1e-3), np.tile(pose, self.k)])

    def row_frame(self) -> np.ndarray:
        """Frame index of every residual row (-1 for the priors)."""
        if getattr(self, "_owner", None) is None:
            parts = [np.full(self.n_pts, k) for k in range(self.k)]
            parts += [np.full(self.n_model[k], k) for k in range(self.k)]
            parts.append(np.repeat(np.arange(self.k), len(COLLAR_DOFS)))
            parts.append(np.full(self.n_prior, -1))
            self._owner = np.concatenate(parts)
        return self._owner

    def covariance(self, jac) -> np.ndarray:
        jd = np.asarray(jac)
        return np.linalg.pinv(jd.T @ jd, rcond=1e-12)

    def prior_sd(self) -> np.ndarray:
        """Prior-only sd of the 18 log shape numbers (what the data would have to beat)."""
        eps = 1e-5
        x = np.zeros(N_SHAPE)
        base = self.prior_residuals(x)
        jac = np.empty((base.size, N_SHAPE))
        for i in range(N_SHAPE):
            xp = x.copy()
            xp[i] += eps
            jac[:, i] = (self.prior_residuals(xp) - base) / eps
        cov = np.linalg.pinv(jac.T @ jac)
        return np.sqrt(np.diag(cov)[:2 * L])
