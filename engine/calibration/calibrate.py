"""Subject calibration: the nine limb lengths and radii estimated from the recording itself.

    python -m engine calibrate INPUT --output SUBJECT.json [--frames A:B]
        [--viewpoint X,Y,Z] [--seed S] [--count K] [--particles N] [--rounds R]
        [--scale F] [--threads N] [--quiet]

The paper (Robertson & Trucco 2006) leaves run-time bone-length estimation as future
work; this is ours.  Method:

1. Candidates: up to ``candidates`` frames evenly spread over the stretch (default: the
   first ``seconds`` of the recording, or ``--frames A:B``), posed with the default
   proportions at the global scale that fits the first frame best (a few scales are
   tried): the ordinary fitter (``engine.fitting.tracker``, its defaults) tracks every frame of
   the stretch, and each candidate is also fitted from scratch; the cheaper pose is kept.
2. Frame choice: ``count`` frames by farthest-point selection on the fitted poses (trunk
   lean, neck and arm angles), so that varied poses -- a bent elbow, a raised arm -- are
   in; only among candidates whose cost is within ``cost_outlier`` x the median (a fit
   that lost a limb has an unusual pose too).
3. Joint fit (Levenberg-Marquardt on the normal equations, joint limits as bounds):
   the 18 shape numbers (log lengths and log radii), a global scale, and the 24 pose dofs
   of every chosen frame together.  Residuals, each in units of the point noise ``noise``:

   - data -> model: each point's distance to the nearest limb surface (a cylinder of
     radius r around the bone; rounded like a body's joints at the shoulders, elbows and
     below the skull base, ``round_lo``/``round_hi``), through a Cauchy robust function
     (so outliers and parts the model lacks do not drag the fit);
   - model -> data: fixed samples on each limb's side that face a sensor, looked up in
     that frame's depth buffer (``engine.fitting.cost.prepare_frame``): a sample in front of the
     data pays the gap (free space), one on an empty pixel pays its distance to the
     nearest point, one behind the data pays nothing (occluded).  Without this term a
     limb with no child (head, forearm) could grow into empty space for free;
   - priors: each log length is Gaussian about ``log(scale * DEFAULT_LENGTHS)``
     (anthropometric proportions, sd ``length_sd``), radii likewise (wider sd); left and
     right are two numbers tied by a Gaussian on their log difference (``symmetry_sd``),
     so they stay equal unless the data say otherwise, and a hidden arm follows the seen;
     the column trunk + neck + head is held tighter (``column_sd``) than its split, which
     is a rig's convention; the collars are held about the canonical pose (``collar_sd``).

   Both data terms are weighted as if each frame held ``n_eff`` independent points (the
   points of one frame are strongly correlated), which sets how far data outweigh priors.
   The Jacobian is sparse (a frame's residuals depend on its own pose and on the shape),
   so finite differences cost ~50 residual evaluations per step, whatever ``count`` is.
4. ``rounds`` times: re-fit every chosen frame's pose with the fitter (warm start from the
   joint fit) under the new shape, and repeat the joint fit.

Uncertainty: the posterior covariance from the Gauss-Newton Hessian J^T J at the optimum
(residuals are in noise units, so no rescaling).  It assumes the residuals independent
beyond ``n_eff``, so read it as a guide, not a guarantee.  A limb is *poorly determined*
when its posterior sd is more than ``prior_ratio`` of its prior-only sd (the data barely
moved it), when few points are assigned to it in the chosen frames (never seen), or --
for an upper arm and forearm -- when the elbow never bends by ``min_bend`` degrees in
the chosen frames (a straight arm shows its total length, not where the elbow is).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from .. import skeleton as sk
from ..errors import InputError
from ..fitting import model

PROG = "python -m engine calibrate"
L = model.N_LIMB
D = model.N_DOF
# Shape variables: log lengths (9), log radii (9), log global scale, and two nuisance
# numbers for the hands (log length, log radius): the model has no hands, but real clouds
# do, and a forearm left to explain them grows by most of a hand (measured: +77 mm).
N_SHAPE = 2 * L + 3
HAND_LEN, HAND_RAD = 2 * L + 1, 2 * L + 2
FOREARMS = (sk.LIMBS.index("l_wrist"), sk.LIMBS.index("r_wrist"))
HAND_RATIO = 0.74   # hand / forearm length (Winter: 0.108 H / 0.146 H)
HAND_RADIUS = 0.03  # a flat hand's covering radius at scale 1 (m)
N_SEG = L + 2       # limbs + hands in the residuals
SEGMENTS = tuple(sk.LIMBS) + ("l_hand", "r_hand")
# The head has no child and sits next to a raised hand: left at 2x it grew into an arm
# waved overhead (measured: 420 mm, the bound).  Skull base to vertex is ~0.13 of stature
# (0.23 m at 1.75 m); 1.35 x the default (0.28 m) leaves room for any adult.
HI_FACTOR = np.array([1.35 / 2.0 if n == "head" else 1.0 for n in sk.LIMBS])
COLLAR_DOFS = np.array([sk.dof_index(n) for n in ("l_collar_rx", "l_collar_rz",
                                                  "r_collar_rx", "r_collar_rz")])
COLUMN = [sk.LIMBS.index(n) for n in ("clavicle", "neck_top", "head")]
COLLAR_CANON = np.deg2rad(model.CANONICAL[COLLAR_DOFS])
PAIRS = tuple((sk.LIMBS.index(f"l_{n}"), sk.LIMBS.index(f"r_{n}"))
              for n in ("shoulder", "elbow", "wrist"))
DEF_LEN = np.array([sk.DEFAULT_LENGTHS[n] for n in sk.LIMBS])
DEF_RAD = np.array([sk.DEFAULT_RADII[n] for n in sk.LIMBS])
ELBOWS = {"l": sk.dof_index("l_elbow_rx"), "r": sk.dof_index("r_elbow_rx")}
# Dofs that describe a pose for frame choice (not where or which way the subject stands).
POSE_FEATURES = np.array([i for i, d in enumerate(sk.DOFS)
                          if d["kind"] == "r" and d["name"] != "root_ry"])
GOLDEN = math.pi * (3.0 - math.sqrt(5.0))


@dataclass(frozen=True)
class CalibrationSettings:
    """Every knob of the calibration (defaults aim at ~10-30 s on one core)."""

    count: int = 6              # frames in the joint fit
    candidates: int = 18        # frames tracked to choose them from
    seconds: float = 3.0        # default stretch: the first seconds of the recording
    particles: int = 60         # swarm size of the pose fits
    rounds: int = 1             # pose re-fits + joint fits after the first joint fit
    points: int = 400           # points per frame in the joint fit
    samples: int = 64           # model->data samples per limb (24 left a long limb's end
    # nearly free: ~1 sample in the last 4 cm of a trunk; measured trunk +37 vs +4 mm)
    noise: float = 0.01         # residual unit (metres)
    robust: float = 0.015       # Cauchy scale of the distance residuals (metres)
    softmin: float = 0.002      # temperature of the soft minimum over limbs (metres)
    hands: bool = True          # fit nuisance hands (False: clouds of the bare model)
    n_eff: float = 60.0         # independent points a frame is worth
    model_weight: float = 1.0   # weight of model->data against data->model
    occlusion_margin: float = 0.03  # a sample this far behind the data is occluded (m)
    hand_sd: float = 0.15       # prior sd of log(hand / (HAND_RATIO forearm))
    length_sd: float = 0.15     # prior sd of log length about the scaled default
    # (skeletons differ in where they put the clavicle, neck and head-top joints, but the
    # surface reads that split worse than the proportions do: at 0.30 the Bandai wave's
    # trunk came out +42 mm and its head -52, at 0.15 +24 and -26; CMU's head -51 -> -6)
    radius_sd: float = 0.15     # prior sd of log radius about the scaled default
    scale_sd: float = 0.25      # prior sd of the log global scale about 1
    symmetry_sd: float = 0.02   # prior sd of log(left / right)
    column_sd: float = 0.1      # prior sd of log(trunk + neck + head) about the scaled default
    collar_sd: float = 10.0     # prior sd of the collar dofs about canonical (degrees)
    scales: tuple[float, ...] = (0.85, 1.0, 1.15)  # global scales tried on the first frame
    max_iter: int = 30          # Levenberg-Marquardt iterations per joint fit
    # Restarts of the final joint fit: (limb indices, metres added) -- trunk, upper arms,
    # forearms each moved both ways.
    restarts: tuple[tuple[tuple[int, ...], float], ...] = (
        ((0,), -0.05), ((0,), -0.025), ((0,), 0.025), ((0,), 0.05),
        ((4, 7), -0.02), ((4, 7), 0.02),
        ((5, 8), -0.02), ((5, 8), 0.02))
    min_points: int = 30
    fresh: bool = True          # each candidate also fitted from scratch (cheaper kept)
    track_all: bool = True      # the fitter tracks every frame of the stretch first
    cost_outlier: float = 1.5   # candidates above this x the median cost are not chosen
    # Limbs whose start (lo) or end (hi) is rounded in the data term, like a body's
    # joints: a sphere of the limb's radius about the joint (see data_distances).
    round_lo: tuple[str, ...] = ("head", "l_elbow", "l_wrist", "r_elbow", "r_wrist")
    round_hi: tuple[str, ...] = ("l_elbow", "r_elbow")
    # Limbs whose radius comes from the silhouette width (see _silhouette): the big ones,
    # whose points are many and their own.  An arm hanging against the trunk contaminates
    # the arms' and collars' widths (measured: upper arm 97 mm for a true 41), so theirs
    # stay with the joint fit under the radius prior.
    silhouette: tuple[str, ...] = ("clavicle", "head")
    # depth / width of the cross-section where a limb is not round: chest depth ~0.65 of
    # its breadth, head length ~1.25 of its breadth; the model's radius is their mean
    # ("a trunk cylinder between the torso's half-width and half-depth", skeleton.py).
    section: tuple[tuple[str, float], ...] = (("clavicle", 0.65), ("head", 1.25))
    max_points: int = 1500
    silhouette_reach: float = 1.6  # silhouette points: within this x the current radius
    min_bend: float = 20.0      # degrees of elbow flexion needed to split the arm
    min_share: float = 0.01     # fewer points than this share per frame: "not seen"
    prior_ratio: float = 0.7    # posterior sd / prior sd above this: "mostly prior"
    jackknife: bool = True      # sd also from leave-one-frame-out re-fits (larger kept)
    jackknife_iter: int = 10    # joint-fit steps of each leave-one-out re-fit
    seed: int = 0

    def __post_init__(self) -> None:
        if self.count < 1:
            raise ValueError("count must be at least 1")
        if self.candidates < self.count:
            raise ValueError("candidates must be at least count")
        if self.particles < 2:
            raise ValueError("particles must be at least 2")
        if self.rounds < 0:
            raise ValueError("rounds must be >= 0")
        if not (self.seconds > 0 and math.isfinite(self.seconds)):
            raise ValueError("seconds must be > 0")


@dataclass
class CalibrationResult:
    """The estimate: the subject, its uncertainties (1 sd, metres) and what is doubtful."""

    subject: model.Subject
    length_sd: np.ndarray          # (9,)
    radius_sd: np.ndarray          # (9,)
    flags: dict[str, list[str]]    # limb -> reasons it is poorly determined
    frames: list[int]              # frame numbers of the chosen frames
    poses: np.ndarray              # (K,24) their fitted poses, metres and degrees
    scale: float                   # global scale of the proportion prior
    cost_initial: float            # mean engine cost of the chosen frames, default x scale
    cost_calibrated: float         # the same with the calibrated subject
    seconds: float
    source: str = ""
    notes: list[str] = field(default_factory=list)

    def to_json(self) -> dict:
        """The subject file: ``model.Subject.from_mapping`` reads it back."""
        out = self.subject.to_json()
        out["uncertainty"] = {
            "lengths": {n: float(v) for n, v in zip(sk.LIMBS, self.length_sd)},
            "radii": {n: float(v) for n, v in zip(sk.LIMBS, self.radius_sd)},
            "poorly_determined": {n: r for n, r in self.flags.items() if r},
            "frames": [int(f) for f in self.frames],
        }
        out["source"] = self.source
        out["notes"] = list(self.notes)
        return out

    def table(self) -> str:
        """A readable table: estimate +- sd (mm), default, flags."""
        lines = [f"{'limb':<16}{'length mm':>16}{'default':>9}{'radius mm':>15}  flags"]
        for j, n in enumerate(sk.LIMBS):
            flag = "; ".join(self.flags.get(n, [])) or "ok"
            lines.append(
                f"{sk.bone(n)['label'] + ' (' + n + ')':<28}"[:16].ljust(16)
                + f"{1e3 * self.subject.lengths[j]:>8.1f} ±{1e3 * self.length_sd[j]:>5.1f}"
                + f"{1e3 * DEF_LEN[j]:>9.0f}"
                + f"{1e3 * self.subject.radii[j]:>8.1f} ±{1e3 * self.radius_sd[j]:>4.1f}"
                + f"  {flag}")
        lines.append(f"frames {self.frames}; global scale {self.scale:.3f}; mean cost "
                     f"{self.cost_initial:.4f} (default proportions) -> "
                     f"{self.cost_calibrated:.4f} (calibrated); {self.seconds:.1f} s")
        lines += [f"note: {n}" for n in self.notes if n.startswith(("column", "hands"))]
        return "\n".join(lines)


# ---------------------------------------------------------------------------- frames
@dataclass
class _Frame:
    number: int
    index: int
    points: np.ndarray        # (N,3) float32 as read
    fd: object                # engine.fitting.cost.FrameData
    tree: cKDTree             # of fd's prepared points
    sub: np.ndarray           # (n, 3) float64 points used by the data residual


def stretch(seq, frames: tuple[int | None, int | None] | None, seconds: float) -> list[int]:
    """Positions of the frames to calibrate from: ``frames`` (numbers, B exclusive) or the
    first ``seconds`` of the sequence (90 frames if its rate is unknown)."""
    if frames is not None:
        from ..cli.fit import select  # the fit's own --frames rule: numbers, B exclusive

        return select(seq, frames, seq.source)
    nums = np.asarray(seq.frames)
    fps = seq.fps if seq.fps else 30.0
    n = max(1, int(round(seconds * fps)))
    return list(range(min(n, len(nums))))


def _spread_pick(positions: list[int], k: int) -> list[int]:
    if len(positions) <= k:
        return list(positions)
    sel = np.unique(np.round(np.linspace(0, len(positions) - 1, k)).astype(int))
    return [positions[i] for i in sel]


def farthest_frames(features: np.ndarray, k: int) -> list[int]:
    """Indices of ``k`` rows chosen by farthest-point selection, starting from row 0."""
    n = features.shape[0]
    if k >= n:
        return list(range(n))
    chosen = [0]
    dist = np.linalg.norm(features - features[0], axis=1)
    for _ in range(k - 1):
        i = int(np.argmax(dist))
        chosen.append(i)
        dist = np.minimum(dist, np.linalg.norm(features - features[i], axis=1))
    return sorted(chosen)


# ---------------------------------------------------------------------------- residuals
def _robust(d: np.ndarray, c: float) -> np.ndarray:
    """Signed Cauchy residual: r^2 = c^2 log(1 + (d/c)^2), ~d near 0, log-growth far out."""
    return np.sign(d) * c * np.sqrt(np.log1p((d / c) ** 2))


class JointProblem:
    """The joint shape + poses least-squares problem over the chosen frames.

    Variables: x = [log lengths (9), log radii (9), log scale (1), K poses (24 each, in
    metres and radians)].  ``residuals(x)`` is a fixed-length vector (see the module
    docstring); ``jacobian(x)`` its forward differences, using the sparsity pattern.
    """

    def __init__(self, frames: list[_Frame], s: CalibrationSettings):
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
        self.round_hi = np.array([n in s.round_hi for n in segs])
        from .kernel import data_distances  # numba: loaded with the first problem

        self._distances = data_distances
        self.fixed[[HAND_LEN, HAND_RAD]] = not s.hands

    # -- packing -------------------------------------------------------------------
    def pack(self, lengths: np.ndarray, radii: np.ndarray, scale: float,
             poses: np.ndarray, hand: tuple[float, float] | None = None) -> np.ndarray:
        p = np.array(poses, dtype=np.float64).copy()
        p[:, self.is_angle] = np.deg2rad(p[:, self.is_angle])
        if hand is None:
            hand = (HAND_RATIO * float(np.mean(lengths[list(FOREARMS)])), HAND_RADIUS * scale)
        return np.concatenate([np.log(lengths), np.log(radii), [math.log(scale)],
                               np.log(hand), p.ravel()])

    @staticmethod
    def hand(x: np.ndarray) -> tuple[float, float]:
        """The nuisance hand's length and radius (m)."""
        return float(np.exp(x[HAND_LEN])), float(np.exp(x[HAND_RAD]))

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
        """Segments of every frame: limbs then hands (frames, heads, lengths, radii)."""
        lengths, radii, scale, poses = self.unpack(x)
        subject = model.Subject(lengths=lengths, radii=radii)
        rot, head = model.bone_frames(poses, subject)  # (K,9,3,3), (K,9,3)
        if not self.s.hands:
            return lengths, radii, scale, poses, rot, head
        fa = list(FOREARMS)
        hand_len, hand_rad = self.hand(x)
        rot = np.concatenate([rot, rot[:, fa]], axis=1)                   # (K,11,3,3)
        tips = head[:, fa] + rot[:, fa][:, :, :, 1] * lengths[fa][None, :, None]
        head = np.concatenate([head, tips], axis=1)                        # (K,11,3)
        seg_len = np.concatenate([lengths, [hand_len, hand_len]])
        seg_rad = np.concatenate([radii, [hand_rad, hand_rad]])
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
        those surfaces were explained by stretching the neighbour (measured on the Bandai
        byebye clouds: collar +20 mm, upper arm -35, neck -15).  A soft minimum over limbs
        (temperature ``softmin`` metres): the hard minimum's kinks where the nearest limb
        changes would defeat the Gauss-Newton model.  The numba kernel is
        ``engine.calibration.kernel``; its numpy reference ``tests/naive.py``.
        """
        return self._distances(self.px, self.py, self.pz, rot[:, :, :, 1], head, lengths,
                               radii, self.round_lo, self.round_hi, self.s.softmin)

    def model_penalties(self, rot, head, lengths, radii) -> list[np.ndarray]:
        """Per frame, the free-space penalty (metres) of every sample x view (flat)."""
        nrm = (self.sc[None, None, :, None] * rot[:, :, None, :, 0]
               + self.ss[None, None, :, None] * rot[:, :, None, :, 2])   # (K,9,S,3)
        q = (head[:, :, None, :]
             + (self.st[None, None, :, None] * lengths[None, :, None, None])
             * rot[:, :, None, :, 1]
             + radii[None, :, None, None] * nrm)                            # (K,9,S,3)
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
        r = [(ll - ls - np.log(DEF_LEN)) / s.length_sd,
             (lr - ls - np.log(DEF_RAD)) / s.radius_sd,
             [ls / s.scale_sd],
             [(x[HAND_LEN] - math.log(HAND_RATIO) - ll[fa].mean()) / s.hand_sd,
              (x[HAND_RAD] - ls - math.log(HAND_RADIUS)) / s.radius_sd]]
        # The column root -> head top (sitting height less the seat) is anthropometrically
        # tight where its split into trunk, neck and head is a rig's convention: a narrow
        # prior on the sum keeps a column that reached for a hand raised above the head
        # (measured: wave-left-hand, trunk+neck+head +340 mm) from being an option.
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
        # held near the canonical pose (collars ~20 deg below level, as in real rigs: not
        # level, which pulled byebye's trunk 30 mm short), the lengths become determined.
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

    def jacobian(self, x: np.ndarray, base: np.ndarray | None = None,
                 bounds: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """Dense forward-difference Jacobian, exploiting its pattern: one evaluation per
        shape variable and one per pose dof (that dof moved in every frame at once, since
        a frame's residuals depend only on its own pose)."""
        r0 = self.residuals(x) if base is None else base
        h = self.steps()
        if bounds is not None:
            h = np.where(x + h > bounds[1], -h, h)
        jac = np.zeros((r0.size, x.size))
        for i in range(N_SHAPE):
            xp = x.copy()
            xp[i] += h[i]
            jac[:, i] = (self.residuals(xp) - r0) / h[i]
        owner = self.row_frame()
        for j in range(D):
            cols = N_SHAPE + j + D * np.arange(self.k)
            xp = x.copy()
            xp[cols] += h[cols]
            diff = self.residuals(xp) - r0
            for k, c in enumerate(cols):
                rows = owner == k
                jac[rows, c] = diff[rows] / h[c]
        return jac

    def row_frame(self) -> np.ndarray:
        """Frame index of every residual row (-1 for the priors)."""
        if getattr(self, "_owner", None) is None:
            parts = [np.full(self.n_pts, k) for k in range(self.k)]
            parts += [np.full(self.n_model[k], k) for k in range(self.k)]
            parts.append(np.repeat(np.arange(self.k), len(COLLAR_DOFS)))
            parts.append(np.full(self.n_prior, -1))
            self._owner = np.concatenate(parts)
        return self._owner

    def solve(self, x0: np.ndarray, max_iter: int) -> tuple[np.ndarray, dict]:
        """Levenberg-Marquardt on the normal equations, projected onto the bounds.

        The problem is small in variables (19 + 24 K) and large in rows, so J^T J is cheap
        to form and solve; scipy's trust-region solvers would factor the tall J itself.
        Returns the optimum and {"cost", "iterations", "jac"} (cost = 0.5 sum r^2).
        """
        lo, hi = self.bounds()
        x = np.clip(x0, lo, hi)
        r = self.residuals(x)
        f = 0.5 * float(r @ r)
        lam = 1e-3
        jac = None
        it = 0
        for _ in range(max_iter):
            it += 1
            jac = self.jacobian(x, base=r, bounds=(lo, hi))
            free = ~self.fixed
            jf = jac[:, free]
            g = jf.T @ r
            h = jf.T @ jf
            diag = np.diag(h).copy() + 1e-9
            improved = False
            for _ in range(12):
                step = np.zeros_like(x)
                step[free] = np.linalg.solve(h + lam * np.diag(diag), -g)
                xn = np.clip(x + step, lo, hi)
                rn = self.residuals(xn)
                fn = 0.5 * float(rn @ rn)
                if fn < f:
                    improved = True
                    break
                lam *= 4.0
            if not improved:
                break
            rel = (f - fn) / max(f, 1e-12)
            x, r, f = xn, rn, fn
            lam = max(lam / 3.0, 1e-7)
            if rel < 1e-5:
                break
        if jac is None:
            jac = self.jacobian(x, base=r, bounds=(lo, hi))
        return x, {"cost": f, "iterations": it, "jac": jac}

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

    def silhouette_radii(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Each limb's half-width as the sensors see it, per frame (K,9), NaN if unseen.

        The points assigned to a limb, measured across its axis and across the line of
        sight: the 98th percentile of that offset, / 0.99.  Unlike the radius the cost
        prefers (the curvature of the visible front), this is the width a cylinder must
        have to cover the silhouette.
        """
        seg_len, seg_rad, _, _, rot, head = self.geometry(x)
        _, arg = self.data_distances(rot, head, seg_len, seg_rad)
        out = np.full((self.k, L), np.nan)
        counts = np.zeros((self.k, L), dtype=int)
        for k, f in enumerate(self.frames):
            sensor = f.fd.sensors.mean(axis=0)
            for j in range(L):
                pts = self.pts[k][arg[k] == j]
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
                        & (np.linalg.norm(perp, axis=1) <= self.s.silhouette_reach * seg_rad[j]))
                pts, perp = pts[near], perp[near]
                if pts.shape[0] < 8:
                    continue
                view = pts - sensor
                lat = np.cross(axis, view)
                lat /= np.linalg.norm(lat, axis=1, keepdims=True) + 1e-12
                off = np.abs(np.einsum("ij,ij->i", perp, lat))
                out[k, j] = np.percentile(off, 98.0) / 0.99
        return out, counts


def bend_flags(poses: np.ndarray, min_bend: float) -> dict[str, list[str]]:
    """Per limb, a reason if the elbow never bends by ``min_bend`` degrees in ``poses``
    (K,24): a straight arm shows its total length, not where the elbow is."""
    flags: dict[str, list[str]] = {n: [] for n in sk.LIMBS}
    for side, dof in ELBOWS.items():
        bend = float(np.max(np.asarray(poses)[:, dof]))
        if bend < min_bend:
            for n in (f"{side}_elbow", f"{side}_wrist"):
                flags[n].append(f"elbow never bends (max {bend:.0f} deg): split ambiguous")
    return flags


# ---------------------------------------------------------------------------- driver
def _scaled(scale: float, lengths=None, radii=None) -> model.Subject:
    return model.Subject(lengths=(DEF_LEN if lengths is None else lengths) * scale,
                         radii=(DEF_RAD if radii is None else radii) * scale)


def _read_usable(seq, i: int, s: CalibrationSettings, report: Callable[[str], None]):
    """Frame ``i`` of ``seq``, or None (said through ``report``) if it cannot be read or
    holds fewer than ``min_points`` points."""
    try:
        fr = seq.read(i)
    except InputError as exc:
        report(f"calibrate: skipping {exc}")
        return None
    if fr.points.shape[0] < s.min_points:
        report(f"calibrate: skipping frame {fr.number}: {fr.points.shape[0]} points")
        return None
    return fr


def _load_frames(seq, positions: list[int], s: CalibrationSettings, viewpoints,
                 report: Callable[[str], None]) -> list[_Frame]:
    from ..fitting import cost

    out = []
    for i in positions:
        fr = _read_usable(seq, i, s, report)
        if fr is None:
            continue
        fd = cost.prepare_frame(fr.points, viewpoints, max_points=s.max_points,
                                seed=s.seed + i)
        pts = fd.points.astype(np.float64)
        rng = np.random.default_rng([s.seed, i, 7])
        pick = rng.choice(pts.shape[0], size=s.points, replace=pts.shape[0] < s.points)
        out.append(_Frame(int(fr.number), int(i), fr.points, fd, cKDTree(pts), pts[np.sort(pick)]))
    return out


def _tracker(subject: model.Subject, s: CalibrationSettings, viewpoints, seed_offset: int = 0):
    from ..fitting.tracker import FitSettings, Tracker

    # Hierarchical tracking (not the fitter's flat default): calibration is offline, and
    # with flat tracking the clean-cloud length test missed by 15 mm (neck) instead of < 8.
    fs = FitSettings(particles=s.particles, seed=s.seed + seed_offset, starts=2, track_flat=False)
    return Tracker(subject, fs, viewpoints=viewpoints)


def _track_stretch(sequence, positions: list[int], cand: list[_Frame], scale: float,
                   s: CalibrationSettings, viewpoints) -> dict:
    """The fitter's ordinary tracking (its defaults) over every frame from the first
    candidate to the last: consecutive frames keep a fast arm in its basin.  Returns
    {position: FrameFit} of the candidates."""
    from ..fitting.tracker import FitSettings, Tracker

    known = {c.index: c.points for c in cand}  # read already
    span = [i for i in positions if cand[0].index <= i <= cand[-1].index]
    tr = Tracker(_scaled(scale), FitSettings(seed=s.seed), viewpoints=viewpoints)
    out = {}
    for i in span:
        points = known.get(i)
        if points is None:
            # Skips between candidates are not reported: the candidates' own were.
            fr = _read_usable(sequence, i, s, report=lambda line: None)
            if fr is None:
                continue
            points = fr.points
        fit = tr.fit(points, i)
        if i in known and hasattr(fit, "params"):
            out[i] = fit
    return out


def calibrate(
    sequence,
    frames: tuple[int | None, int | None] | None = None,
    viewpoints: np.ndarray | None = None,
    seed: int | None = None,
    settings: CalibrationSettings | None = None,
    report: Callable[[str], None] = print,
) -> CalibrationResult:
    """Estimate lengths and radii from ``sequence`` (an ``engine.io.Sequence``).

    ``frames`` (A, B) frame numbers, B exclusive (None: the first ``settings.seconds``);
    ``viewpoints`` (C,3) sensor positions (default: the sequence's own, else virtual);
    ``report`` receives progress lines.  Raises ``InputError`` if the stretch holds no
    usable frame.
    """
    t0 = time.perf_counter()
    s = settings or CalibrationSettings()
    if seed is not None:
        s = CalibrationSettings(**{**asdict(s), "seed": int(seed)})
    if viewpoints is None and getattr(sequence, "viewpoints", None) is not None:
        viewpoints = np.asarray(sequence.viewpoints, dtype=np.float64)
    if viewpoints is not None:
        viewpoints = np.atleast_2d(np.asarray(viewpoints, dtype=np.float64))
    from ..fitting import cost

    positions = stretch(sequence, frames, s.seconds)
    cand = _load_frames(sequence, _spread_pick(positions, s.candidates), s, viewpoints, report)
    if not cand:
        raise InputError(sequence.source, "no usable frame to calibrate from in the chosen "
                         "stretch")
    if viewpoints is None:  # one fixed virtual sensor for the whole stretch
        viewpoints = np.asarray(cand[0].fd.sensors, dtype=np.float64)
        cand = _load_frames(sequence, [c.index for c in cand], s, viewpoints, report)
    report(f"calibrate: {len(cand)} candidate frames {cand[0].number}..{cand[-1].number}")

    # 1. global scale on the first frame, then track the candidates.
    best = (np.inf, 1.0)
    for sc in s.scales:
        tr = _tracker(_scaled(sc), s, viewpoints)
        fit = tr.fit(cand[0].points, cand[0].index)
        if fit.cost < best[0]:
            best = (fit.cost, sc)
    scale = best[1]
    tr = _tracker(_scaled(scale), s, viewpoints)
    tracked = _track_stretch(sequence, positions, cand, scale, s, viewpoints) if s.track_all else {}
    poses, costs = [], []
    fresh_won = 0
    for c in cand:
        # The candidates are frames apart, and a fast arm can leave the warm start's basin
        # (measured: wave-left-hand lost the waving arm from the second candidate on, and
        # the head grew into it): the fitter's own track over every frame of the stretch
        # where there is one, and a fit from scratch beside it, the cheaper kept.
        fit = tracked.get(c.index) or tr.fit(c.points, c.index)
        if s.fresh:
            alt = _tracker(_scaled(scale), s, viewpoints, seed_offset=1 + c.index).fit(
                c.points, c.index)
            if hasattr(alt, "params") and (not hasattr(fit, "params") or alt.cost < fit.cost):
                fit = alt
                fresh_won += 1
                tr.set_pose(fit.params)
        poses.append(fit.params if hasattr(fit, "params") else
                     (poses[-1] if poses else model.CANONICAL.copy()))
        costs.append(float(getattr(fit, "cost", np.nan)))
    poses = np.array(poses)
    report(f"calibrate: default proportions x {scale:.2f} fit best; candidates tracked "
           f"(a fresh fit beat the tracked one on {fresh_won} of {len(cand)})")

    # 2. the chosen frames: varied poses among the frames that fit about as well as most
    # (a frame whose fit is much worse than the median has likely lost a limb, and a lost
    # limb's pose is "varied" too -- farthest-point choice would pick it first).
    costs_a = np.array(costs)
    ok = np.flatnonzero(np.isfinite(costs_a)
                        & (costs_a <= s.cost_outlier * np.nanmedian(costs_a)))
    if len(ok) < s.count:
        ok = np.argsort(np.where(np.isfinite(costs_a), costs_a, np.inf))[:s.count]
        ok.sort()
    feat = poses[ok][:, POSE_FEATURES]
    pick = [int(ok[i]) for i in farthest_frames(feat, s.count)]
    chosen = [cand[i] for i in pick]
    poses = poses[pick]
    init_cost = np.array(costs)[pick]
    prob = JointProblem(chosen, s)
    lengths, radii = DEF_LEN * scale, DEF_RAD * scale
    x = prob.pack(lengths, radii, scale, poses)

    # 3-4. joint fits, with pose re-fits between them.
    res: dict = {}
    rad_sd = np.full(L, np.nan)
    for r in range(s.rounds + 1):
        if r:
            # Each pose again under the new shape: a warm start from the joint fit's pose
            # and a fit from scratch (which can leave a wrong basin); the cheaper wins.
            subj = model.Subject(lengths=lengths, radii=radii)
            for k, c in enumerate(chosen):
                fits = []
                for warm in (True, False):
                    tr = _tracker(subj, s, viewpoints, seed_offset=101 * r)
                    if warm:
                        tr.set_pose(poses[k])
                    fits.append(tr.fit(c.points, c.index))
                fits = [f for f in fits if hasattr(f, "params")]
                if fits:
                    poses[k] = min(fits, key=lambda f: f.cost).params
            x = prob.pack(lengths, radii, float(np.exp(x[2 * L])), poses, prob.hand(x))
        x, res = prob.solve(x, s.max_iter)
        if s.silhouette:  # every round: the widths are only as good as the poses
            radii_new, rad_sd = _silhouette(prob, x, s)
            sil = np.array([n in s.silhouette for n in sk.LIMBS])
            x[L:2 * L][sil] = np.log(np.clip(radii_new[sil], *sk.RADIUS_BOUNDS))
            rad_sd = np.where(sil, rad_sd, np.nan)
            prob.fixed[L:2 * L] = sil
            x, res = prob.solve(x, s.max_iter)
        lengths, radii, sc_now, poses = prob.unpack(x)
        report(f"calibrate: joint fit {r + 1}/{s.rounds + 1}: cost {res['cost']:.1f}, "
               f"{res['iterations']} steps; lengths (mm) "
               + " ".join(f"{1e3 * v:.0f}" for v in lengths))

    # Multi-start polish: the joint fit is local, and a few lengths sit in shallow valleys
    # (the trunk against the collars' elevation, an upper arm against its collar): restart
    # from the optimum with each moved by a couple of centimetres, keep the lowest.
    for idx, delta in s.restarts:
        x2 = x.copy()
        x2[list(idx)] = np.log(np.maximum(np.exp(x[list(idx)]) + delta, 0.02))
        x2, res2 = prob.solve(x2, s.max_iter)
        if res2["cost"] < res["cost"]:
            x, res = x2, res2
    if s.restarts:
        lengths, radii, sc_now, poses = prob.unpack(x)
        report(f"calibrate: after {len(s.restarts)} restarts: cost {res['cost']:.1f}; "
               "lengths (mm) " + " ".join(f"{1e3 * v:.0f}" for v in lengths))

    # Uncertainty and flags.
    free = ~prob.fixed
    cov = np.zeros((x.size, x.size))
    cov[np.ix_(free, free)] = prob.covariance(res["jac"][:, free])
    sd_log = np.sqrt(np.clip(np.diag(cov)[:2 * L], 0.0, None))
    sd_hess = sd_log.copy()  # "mostly prior" asks how far the data moved it: this one
    if s.jackknife and len(chosen) >= 3:
        # The Hessian's sd assumes the model right and the residuals independent; the
        # spread of the estimate when each frame in turn is left out also sees what varies
        # from pose to pose (a pose fit slightly off, the body's shape against the
        # cylinders).  The larger of the two is reported.
        sd_log = np.maximum(sd_log, _jackknife(prob, x, chosen, s))
    prior_sd = prob.prior_sd()
    lengths, radii, sc_now, poses = prob.unpack(x)
    seg_len, seg_rad, _, _, rot, head = prob.geometry(x)
    _, arg = prob.data_distances(rot, head, seg_len, seg_rad)
    share = np.array([(arg == j).mean() for j in range(L)])
    flags: dict[str, list[str]] = {n: [] for n in sk.LIMBS}
    for j, n in enumerate(sk.LIMBS):
        if share[j] < s.min_share:
            flags[n].append(f"not seen ({100 * share[j]:.1f}% of points)")
        ratio = sd_hess[j] / prior_sd[j]
        if ratio > s.prior_ratio:
            flags[n].append(f"length mostly prior (sd {100 * ratio:.0f}% of the prior's)")
    # A limb seen far less than its mirror image: its length is the other side's.
    for a, b in PAIRS + tuple((r, q) for q, r in PAIRS):
        if share[a] < 0.3 * share[b] and share[a] >= s.min_share:
            flags[sk.LIMBS[a]].append(
                f"seen much less than {sk.LIMBS[b]} ({100 * share[a]:.1f}% vs "
                f"{100 * share[b]:.1f}% of points): follows the other side")
    for n, why in bend_flags(poses, s.min_bend).items():
        flags[n] += why
    subject = model.Subject(lengths=np.clip(lengths, *sk.LENGTH_BOUNDS),
                            radii=np.clip(radii, *sk.RADIUS_BOUNDS))
    radius_sd = np.where(prob.fixed[L:2 * L], rad_sd, radii * sd_log[L:])
    radius_sd = np.where(np.isfinite(radius_sd), radius_sd, radii * prior_sd[L:])

    settings_c = cost.CostSettings()
    cal_cost = [float(cost.evaluate(poses[k], subject, c.fd, settings_c)[0])
                for k, c in enumerate(chosen)]
    hand_len, hand_rad = prob.hand(x)
    notes = [f"{n}: {'; '.join(r)}" for n, r in flags.items() if r]
    col = float(lengths[COLUMN].sum())
    notes.append(f"column: trunk + neck + head {1e3 * col:.0f} mm is what the surface fixes; "
                 "its split is where a skeleton puts its neck-base and skull-base joints, a "
                 "convention the cloud cannot show, and the printed sds do not include it")
    if s.hands:
        notes.append(f"hands (not in the model, fitted so the forearms do not absorb them): "
                     f"length {1e3 * hand_len:.0f} mm, radius {1e3 * hand_rad:.0f} mm")
    return CalibrationResult(
        subject=subject, length_sd=lengths * sd_log[:L], radius_sd=radius_sd,
        flags=flags, frames=[c.number for c in chosen], poses=poses, scale=sc_now,
        cost_initial=float(np.mean(init_cost)), cost_calibrated=float(np.mean(cal_cost)),
        seconds=time.perf_counter() - t0, notes=notes,
        source=f"calibrated from {getattr(sequence, 'source', '?')} frames "
               f"{[c.number for c in chosen]} ({PROG})")


def _jackknife(prob: JointProblem, x: np.ndarray, chosen: list[_Frame],
               s: CalibrationSettings) -> np.ndarray:
    """Leave-one-frame-out jackknife sd of the 18 log shape numbers: the joint fit re-run
    (warm, ``jackknife_iter`` steps) without each chosen frame in turn; sd =
    sqrt((K-1)/K * sum of squared deviations from their mean)."""
    k = len(chosen)
    est = []
    for drop in range(k):
        keep = [i for i in range(k) if i != drop]
        sub = JointProblem([chosen[i] for i in keep], s)
        sub.fixed[:N_SHAPE] = prob.fixed[:N_SHAPE]
        poses = x[N_SHAPE:].reshape(k, D)[keep]
        x2, _ = sub.solve(np.concatenate([x[:N_SHAPE], poses.ravel()]), s.jackknife_iter)
        est.append(x2[:2 * L])
    est = np.array(est)
    return np.sqrt((k - 1) / k * ((est - est.mean(axis=0)) ** 2).sum(axis=0))


def _silhouette(prob: JointProblem, x: np.ndarray,
                s: CalibrationSettings) -> tuple[np.ndarray, np.ndarray]:
    """Radii from the silhouette half-widths (median over frames, left and right pooled),
    turned into the model's radius by each limb's cross-section (``s.section``), and their
    sd (robust spread over frames / sqrt(frames)); limbs never seen keep their radius."""
    _, radii, _, _ = prob.unpack(x)
    per, _ = prob.silhouette_radii(x)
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
