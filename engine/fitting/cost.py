"""The fitting cost: how badly a pose explains one frame's point cloud (lower is better).

``E(pose) = mean_points min(min_limbs D(point, limb), tau)
            + model_weight * mean_samples penalty(model surface sample)``

* data -> model (the paper's term, robust): every cloud point is explained by its nearest
  limb; the per-point term is truncated at ``tau`` so outliers (background, other people,
  sensor noise) cost at most ``tau`` each.  ``kind`` picks D:

  - ``"cylinder"``: distance to the limb's surface, ``| |p - segment| - r |`` (the limb is
    a capsule of radius r around its bone).
  - ``"endpoints"``: the paper's cheap ``|p - a| + |p - b|``, offset to be zero on the prolate
    spheroid with foci a, b and equatorial radius r and halved:
    ``| |p-a| + |p-b| - sqrt(L^2 + 4 r^2) | / 2`` (without the offset, truncation would cut
    every point of a long limb).

* Shape (ours, measured on clouds rendered from real motion capture by engine.evaluation.synth):
  each forearm continues past the wrist by a hand capsule (``hands``, data->model term
  only; nuisance geometry without dofs: hand points are explained by the hand instead of
  dragging the forearm and, with hanging arms, the trunk towards them; their share is the
  forearm's), and, optionally, the trunk's cross-section is an ellipse wider than deep
  (``trunk_aspect`` 0.7; the fitted circle of the mean radius sat 2-3 cm behind the true
  axis).  The local minimum nearest the true pose of a Bandai-Namco sequence lay 30 mm
  (mean joint) from it without hands, 20 with, 15 with the elliptic trunk as well; on a
  CMU sequence (whose neck joint sits low) 21, 24 and 24 mm.

* model -> data (ours; the paper's cost only pulls the model towards the data): a fixed
  golden-angle spiral of ``samples_per_limb`` points on each limb's side (the cylinder, or
  the spheroid for ``endpoints``) is checked against a per-view depth buffer of the cloud
  (built once per frame in ``prepare_frame``: a pinhole at the sensor looking at the
  centroid, pixels of twice the cloud's median point spacing, empty pixels filled from
  their 3x3 neighbours).  A sample that faces a sensor (radial normal . (sensor - sample)
  > 0) pays ``clip(z_buffer - z_sample, 0, tau)`` if its pixel holds data, ``tau`` if the
  pixel is empty or outside the image, so a sample in free space in front of the data
  pays, and one behind the data (occluded, or inside the body, which the data->model term
  already punishes) pays nothing.  We chose this one-sided rule over
  ``min(|z_buffer - z_sample|, tau)``: a limb occluded by another (an arm in front of the
  trunk) would otherwise pay for the trunk samples just behind the arm.  The term is the
  mean over limbs x samples x views (samples facing away count as 0), so it lies in
  ``[0, tau]`` like the data term; a limb in free space costs about ``tau / 2`` per sample.
  Every limb has the same number of samples (forearms weigh as much as the trunk).

Sensors: ``FrameData.viewpoints`` (C,3) are the sensor positions.  Without them a virtual
viewpoint is used (:func:`virtual_viewpoint`): 2.5 m out from the centroid along the
dominant direction of the surface normals (a sensor sees surfaces face-on), on the side
towards which the surface is convex (a body seen by one sensor bulges towards it; we vote
with the median of local quadratic-fit curvatures).  Deterministic for a given cloud.  It
costs a few ms per frame: a tracker with a static unknown sensor can compute it once
(``virtual_viewpoint(points)``) and pass it as ``viewpoints`` afterwards.

Cost scale: both terms are in metres, each in [0, tau]; a perfect fit of clean data is
~0 (the model->data term of the true pose on its own rendered surface: median 0.006 tau,
at most 0.015 tau over 12 poses with the sensor known; up to 0.05 tau with the virtual
one), noise of sigma adds ~0.8 sigma to the data term (0.0077 at 1 cm).  Twists about the axis of the neck and
head (clavicle_ry, neck_ry) are invisible to either term (axially symmetric limbs with a
coaxial child).

Speed (bench/bench_kernels.py): the whole ``evaluate`` is one numba call, parallel over
particles: FK, the data->model term (limbs outside, points inside, float32 x/y/z arrays,
vectorised) and the model->data term.  Its cost is linear in the number of points, so
``max_points`` is the knob.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from .. import skeleton as sk
from . import kernels as K
from . import model
from .fk_kernel import TABLES
from .model import Subject

LIMBS = sk.LIMBS
KINDS = {"cylinder": K.KIND_CYLINDER, "endpoints": K.KIND_ENDPOINTS}
VIRTUAL_DISTANCE = 2.5  # metres from the centroid to the virtual sensor
MAX_IMAGE = 256  # depth buffers are at most this many pixels a side
GOLDEN = np.pi * (3.0 - np.sqrt(5.0))  # golden angle, radians


@dataclass(frozen=True)
class CostSettings:
    """How the cost is computed; see the module docstring.

    kind: "cylinder" (distance to the limb's surface) or "endpoints" (the paper's D).
    tau: truncation in metres of every per-point and per-sample term (recommended 0.05-0.10;
    smaller is more robust to outliers but gives a flatter landscape far from the pose).
    model_weight: weight of the model->data term (0 disables it: the paper's cost).
    samples_per_limb: surface samples per limb for the model->data term.
    limb_weights: None (all 1) or 9 weights >= 0, in ``skeleton.LIMBS`` order, multiplying
    each limb's model->data term (on top of model_weight).
    hands: each forearm continues past the wrist by a hand capsule (:func:`hand_geometry`)
    in the data->model term, so hand points are explained by the hand instead of dragging
    the forearm (and, with hanging arms, the whole body) towards them.
    trunk_aspect: the trunk's depth / width (1, the default: a circular cylinder); below 1
    its cross-section is an ellipse whose semi-axes average the subject's trunk radius
    (:func:`limb_ellipses`), in both terms, for ``kind`` "cylinder" only.  0.7 (adult
    chests) removed the trunk's 2-3 cm depth offset on real-mocap clouds but left the mean
    joint error within seed noise (10 seeds: +1.5 mm on one sequence, -2.2 on another),
    and it misfits clouds of the model's own cylinders (tests, calibration checks), so it
    is opt-in.  For hierarchical fitting, give
    weight only to limbs whose dofs are being fitted (:func:`phase_limb_weights`): a limb
    left at its canonical pose hangs in free space, and its penalty (much the same for
    every candidate of the active dofs, or lower where the idle limb happens to overlap
    data) drowns the active limbs' signal.
    """

    kind: str = "cylinder"
    tau: float = 0.10
    model_weight: float = 1.0
    samples_per_limb: int = 24
    limb_weights: tuple[float, ...] | None = None
    hands: bool = True
    trunk_aspect: float = 1.0

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"cost kind must be one of {sorted(KINDS)}; got {self.kind!r}")
        def real(v: object) -> bool:
            return isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v)

        if not (real(self.tau) and self.tau > 0):
            raise ValueError(f"tau must be a positive number of metres; got {self.tau!r}")
        if not (real(self.model_weight) and self.model_weight >= 0):
            raise ValueError(f"model_weight must be >= 0; got {self.model_weight!r}")
        if not (isinstance(self.samples_per_limb, numbers.Integral)
                and not isinstance(self.samples_per_limb, bool) and self.samples_per_limb >= 1):
            raise ValueError(f"samples_per_limb must be a positive integer; got {self.samples_per_limb!r}")
        if not isinstance(self.hands, bool):
            raise ValueError(f"hands must be True or False; got {self.hands!r}")
        if not (real(self.trunk_aspect) and 0.3 <= self.trunk_aspect <= 1.0):
            raise ValueError(f"trunk_aspect must be in [0.3, 1]; got {self.trunk_aspect!r}")
        if self.limb_weights is not None:
            w = self.limb_weights
            if (not isinstance(w, (tuple, list, np.ndarray)) or len(w) != model.N_LIMB
                    or not all(real(v) and v >= 0 for v in w)):
                raise ValueError(f"limb_weights must be None or {model.N_LIMB} numbers >= 0 "
                                 f"(limbs {list(LIMBS)}); got {w!r}")
            object.__setattr__(self, "limb_weights", tuple(float(v) for v in w))

    def m2d_weights(self) -> np.ndarray:
        """Per-limb weight of the model->data term: model_weight * limb_weights, (9,)."""
        w = np.ones(model.N_LIMB) if self.limb_weights is None else np.array(self.limb_weights)
        return np.ascontiguousarray(self.model_weight * w, dtype=np.float64)


def hand_geometry(subject: Subject, settings: CostSettings) -> tuple[np.ndarray, np.ndarray]:
    """Per-limb hand segment length and radius, (9,) float64 each (0 where no hand).

    A hand is a capsule from the forearm's tail (the wrist) along the forearm whose tip
    reaches ``skeleton.HAND_LENGTH`` past the wrist (segment HAND_LENGTH - HAND_RADIUS),
    both scaled by the arm's length (upper arm + forearm) relative to the default arm
    (hand length is proportional to stature, and so is the arm; the forearm alone varies
    more with where a motion-capture rig puts its elbow and wrist).
    """
    hlen = np.zeros(model.N_LIMB)
    hrad = np.zeros(model.N_LIMB)
    if settings.hands:
        for name in sk.HAND_LIMBS:
            li = LIMBS.index(name)
            upper = LIMBS.index(sk.bone(name)["parent"])
            k = (float(subject.lengths[li] + subject.lengths[upper])
                 / (sk.DEFAULT_LENGTHS[name] + sk.DEFAULT_LENGTHS[LIMBS[upper]]))
            hrad[li] = sk.HAND_RADIUS * k
            hlen[li] = (sk.HAND_LENGTH - sk.HAND_RADIUS) * k
    return hlen, hrad


def limb_ellipses(subject: Subject, settings: CostSettings) -> np.ndarray:
    """Per-limb semi-axes (X left-right, Z front-back, Y on the end caps), (9,3) float64;
    rows of 0 are circular limbs.

    Only the trunk (for ``kind`` "cylinder" and ``trunk_aspect`` < 1): half-width
    a = 2 r / (1 + k), half-depth k a (so (a + b) / 2 is the subject's trunk radius r, which
    subject files give as the mean of the torso's half-width and half-depth), caps r.
    Anthropometry: adult chest depth / chest breadth ~0.7 (ANSUR II: chest breadth ~33 cm,
    chest depth ~24 cm for men, ~30 / ~23 cm for women).
    """
    ell = np.zeros((model.N_LIMB, 3))
    k = float(settings.trunk_aspect)
    if settings.kind == "cylinder" and k < 1.0:
        r = float(subject.radii[0])
        a = 2.0 * r / (1.0 + k)
        ell[0] = (a, k * a, r)
    return ell


def phase_limb_weights(phase: int) -> tuple[float, ...]:
    """limb_weights for hierarchical phase ``phase`` (1-5): 1 for a limb that has a dof
    active in that phase (trunk from phase 1, neck and head from 3, collars and upper arms
    from 4, forearms from 5), else 0."""
    if isinstance(phase, bool) or phase not in range(1, sk.N_PHASES + 1):
        raise ValueError(f"phase must be 1..{sk.N_PHASES}; got {phase!r}")
    active = {d["bone"] for d in sk.DOFS if d["phase"] <= phase}
    return tuple(1.0 if name in active else 0.0 for name in LIMBS)


@dataclass
class FrameData:
    """One frame, prepared once and used for every evaluation in that frame.

    px, py, pz: the (downsampled) cloud, float32 C-contiguous (N,).
    viewpoints: (C,3) float64 sensor positions as given, or None.
    centroid, lo, hi: (3,) float64 mean and bounding box of the prepared cloud.
    sensors: (C',3) float64 positions the model->data term uses (the viewpoints, or the one
    virtual viewpoint).
    cams: (C',16) float64 per view: origin(3), right u(3), down v(3), forward w(3), focal f
    (pixels per unit of x/z), u0, v0 (pixel offsets), pixel size at the centroid (metres).
    depth: (C',H,W) float32 depth (along w) of the nearest point per pixel, -1 where empty.
    spacing: median nearest-neighbour distance of the prepared cloud (metres).
    """

    px: np.ndarray
    py: np.ndarray
    pz: np.ndarray
    viewpoints: np.ndarray | None
    centroid: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    sensors: np.ndarray = field(repr=False, default=None)
    cams: np.ndarray = field(repr=False, default=None)
    depth: np.ndarray = field(repr=False, default=None)
    spacing: float = 0.0

    @property
    def n(self) -> int:
        return int(self.px.shape[0])

    @property
    def points(self) -> np.ndarray:
        """(N,3) float32 copy of the prepared cloud."""
        return np.stack([self.px, self.py, self.pz], axis=1)


# --------------------------------------------------------------------------- frames
def _check_points(points: object, name: str = "points") -> np.ndarray:
    if not isinstance(points, np.ndarray):
        raise ValueError(f"{name} must be a numpy array of shape (N, 3); got {type(points).__name__}")
    if points.dtype not in (np.float32, np.float64):
        raise ValueError(f"{name} must be float32 or float64; got {points.dtype}")
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3); got {points.shape}")
    if points.shape[0] < 1:
        raise ValueError(f"{name} is empty (0 points)")
    if not np.isfinite(points).all():
        bad = int((~np.isfinite(points)).any(axis=1).sum())
        raise ValueError(f"{name} has {bad} point(s) with NaN or infinite coordinates")
    return points


def _camera(origin: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Orthonormal pinhole axes (u right, v down, w forward) looking from origin at target."""
    w = target - origin
    norm = np.linalg.norm(w)
    if norm < 1e-6:
        raise ValueError(f"viewpoint {origin.tolist()} coincides with the cloud's centroid")
    w = w / norm
    up = np.array([0.0, 0.0, 1.0]) if abs(w[2]) < 0.95 else np.array([0.0, 1.0, 0.0])
    u = np.cross(w, up)
    u /= np.linalg.norm(u)
    v = np.cross(w, u)
    return np.stack([u, v, w])


def _depth_buffer(pts: np.ndarray, origin: np.ndarray, centroid: np.ndarray, spacing: float):
    """One view's camera record (16,) and depth image (H,W) float32 (-1 = empty)."""
    axes = _camera(origin, centroid)
    rel = pts - origin
    cam = rel @ axes.T  # (N,3): x right, y down, z forward
    front = cam[:, 2] > 1e-3
    cam = cam[front]
    zc = float(np.linalg.norm(centroid - origin))
    pixel = max(2.0 * spacing, 1e-3)  # 2x the NN spacing + one dilation bridges the gaps
    f = zc / pixel
    if cam.shape[0] == 0:
        rec = np.zeros(16)
        rec[:3], rec[3:12], rec[12], rec[15] = origin, axes.ravel(), f, pixel
        return rec, np.full((1, 1), K.EMPTY, np.float32)
    uv = cam[:, :2] / cam[:, 2:3]
    lo = uv.min(axis=0)
    span = uv.max(axis=0) - lo
    # Cap the image size: coarser pixels for a huge or very sparse cloud.
    f = min(f, (MAX_IMAGE - 5) / max(float(span.max()), 1e-9))
    u0, v0 = f * lo[0] - 2.0, f * lo[1] - 2.0
    w = int(np.floor(f * span[0])) + 5
    h = int(np.floor(f * span[1])) + 5
    cols = np.floor(f * uv[:, 0] - u0).astype(np.int64)
    rows = np.floor(f * uv[:, 1] - v0).astype(np.int64)
    buf = np.full((h, w), np.inf)
    np.minimum.at(buf, (rows, cols), cam[:, 2])
    # Bridge sparse sampling: an empty pixel takes the nearest depth among its 3x3
    # neighbours (filled pixels keep their own value, so edges do not grow twice).
    filled = ndimage.minimum_filter(buf, size=3, mode="constant", cval=np.inf)
    buf = np.where(np.isinf(buf), filled, buf)
    depth = np.where(np.isinf(buf), K.EMPTY, buf).astype(np.float32)
    rec = np.zeros(16)
    rec[:3] = origin
    rec[3:12] = axes.ravel()
    rec[12], rec[13], rec[14], rec[15] = f, u0, v0, zc / f
    return rec, depth


def virtual_viewpoint(
    pts: np.ndarray, centroid: np.ndarray | None = None, *, neighbours: int = 192, probes: int = 150
) -> np.ndarray:
    """A sensor position for a cloud without one (see the module docstring), (3,) float64.

    Axis: a single sensor sees surfaces roughly face-on, so the dominant direction of the
    cloud's surface normals (principal eigenvector of sum n n^T over local-PCA normals of
    12 neighbours) is the viewing axis e (sign fixed: largest component positive).  This
    beats the least-variance axis of the points, which is wrong for a subject seen from
    the side.  Side: the visible surface of a body is convex towards the sensor; the depth
    along e around each of ~300 strided points, over about ``neighbours`` points' worth of
    area in the plane across e, is fitted with a quadratic ``s = c + b.x + x^T A x`` and
    the median of trace(A) votes: negative (bulging towards +e) puts the sensor at +e.
    The scale matters: at ~24 neighbours 2 cm of noise flipped 11 of 30 synthetic views,
    at ~192 none (of 90, noise 0-2 cm).  The sensor goes 2.5 m out from the centroid.
    ``probes``: how many points get a normal for the axis.  For a segmented person;
    background walls (concave when seen from inside a room) mislead the side vote.
    """
    pts = np.asarray(pts, dtype=np.float64)
    c = pts.mean(axis=0) if centroid is None else np.asarray(centroid, dtype=np.float64)
    rel = pts - c
    if pts.shape[0] < 24:  # too few points for normals: the canonical sensor in front (-Y)
        return c + VIRTUAL_DISTANCE * np.array([0.0, -1.0, 0.0])
    # Every point is a neighbour, but only ~``probes`` evenly strided ones get a normal.
    probe = np.arange(0, pts.shape[0], max(1, pts.shape[0] // probes))
    _, nb = cKDTree(pts).query(pts[probe], k=12)
    local = pts[nb] - pts[nb].mean(axis=1, keepdims=True)
    _, vec = np.linalg.eigh(local.transpose(0, 2, 1) @ local)
    normals = vec[:, :, 0]
    _, axes = np.linalg.eigh(normals.T @ normals)
    e, across = axes[:, 2], axes[:, :2]
    if e[np.argmax(np.abs(e))] < 0:
        e = -e
    # The fit's scale matters more than its sample count: fit on an evenly strided subset
    # (<= 300 points) so ``neighbours`` of the full cloud's worth of area costs little.
    sub = np.arange(0, pts.shape[0], max(1, pts.shape[0] // 300))
    s = rel[sub] @ e
    xy = rel[sub] @ across
    k = int(min(max(8, neighbours * sub.shape[0] // pts.shape[0]), sub.shape[0]))
    _, nb = cKDTree(xy).query(xy, k=k)
    dx = xy[nb] - xy[:, None, :]  # (M,k,2)
    ds = s[nb] - s[:, None]
    x, y = dx[..., 0], dx[..., 1]
    design = np.stack([x, y, x * x, x * y, y * y], axis=-1)  # (M,k,5)
    ata = design.transpose(0, 2, 1) @ design
    ridge = np.trace(ata, axis1=1, axis2=2)[:, None, None] * 1e-9 + 1e-18
    atb = design.transpose(0, 2, 1) @ ds[..., None]
    coef = np.linalg.solve(ata + ridge * np.eye(5), atb)[..., 0]
    side = -1.0 if np.median(coef[:, 2] + coef[:, 4]) > 0 else 1.0
    return c + side * VIRTUAL_DISTANCE * e


def prepare_frame(
    points: np.ndarray,
    viewpoints: np.ndarray | None = None,
    *,
    max_points: int = 1500,
    seed: int = 0,
) -> FrameData:
    """Validate and downsample one frame's cloud and build its depth buffers.

    ``points`` (N,3) float32/float64, finite, metres.  At most ``max_points`` are kept: a
    seeded uniform choice without replacement (kept in input order), so the evaluation cost
    does not grow with the sensor's resolution and a given (cloud, seed) always gives the
    same frame.  ``viewpoints`` (C,3) sensor positions, or None for the virtual viewpoint.
    Raises ValueError with a one-line reason on bad input.
    """
    points = _check_points(points)
    if isinstance(max_points, bool) or int(max_points) != max_points or max_points < 1:
        raise ValueError(f"max_points must be a positive integer; got {max_points!r}")
    if viewpoints is not None:
        viewpoints = np.asarray(viewpoints)
        if viewpoints.dtype.kind not in "fiu":
            raise ValueError(f"viewpoints must be numeric; got {viewpoints.dtype}")
        viewpoints = np.atleast_2d(viewpoints.astype(np.float64))
        if viewpoints.ndim != 2 or viewpoints.shape[1] != 3 or viewpoints.shape[0] < 1:
            raise ValueError(f"viewpoints must have shape (C, 3); got {viewpoints.shape}")
        if not np.isfinite(viewpoints).all():
            raise ValueError("viewpoints has NaN or infinite coordinates")
    n = points.shape[0]
    if n > max_points:
        idx = np.sort(np.random.default_rng(seed).choice(n, size=int(max_points), replace=False))
        points = points[idx]
    pts = points.astype(np.float64)
    centroid = pts.mean(axis=0)
    if pts.shape[0] >= 2:
        dist, _ = cKDTree(pts).query(pts, k=2)
        spacing = float(np.median(dist[:, 1]))
    else:
        spacing = 0.0
    spacing = max(spacing, 1e-3)
    sensors = viewpoints if viewpoints is not None else virtual_viewpoint(pts, centroid)[None]
    recs, bufs = zip(*(_depth_buffer(pts, o, centroid, spacing) for o in sensors))
    h = max(b.shape[0] for b in bufs)
    w = max(b.shape[1] for b in bufs)
    depth = np.full((len(bufs), h, w), K.EMPTY, np.float32)
    for i, b in enumerate(bufs):
        depth[i, : b.shape[0], : b.shape[1]] = b
    p32 = np.ascontiguousarray(points, dtype=np.float32)
    return FrameData(
        px=np.ascontiguousarray(p32[:, 0]),
        py=np.ascontiguousarray(p32[:, 1]),
        pz=np.ascontiguousarray(p32[:, 2]),
        viewpoints=viewpoints,
        centroid=centroid,
        lo=pts.min(axis=0),
        hi=pts.max(axis=0),
        sensors=np.ascontiguousarray(sensors, dtype=np.float64),
        cams=np.ascontiguousarray(np.stack(recs), dtype=np.float64),
        depth=depth,
        spacing=spacing,
    )


# --------------------------------------------------------------------------- samples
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


# --------------------------------------------------------------------------- checks
def _check_params(params: object) -> np.ndarray:
    arr = np.asarray(params)
    if arr.dtype.kind not in "fiu":
        raise ValueError(f"params must be numeric; got {arr.dtype}")
    arr = np.atleast_2d(arr.astype(np.float64, copy=False))
    if arr.ndim != 2 or arr.shape[1] != model.N_DOF:
        raise ValueError(f"params must have shape (P, {model.N_DOF}); got {np.shape(params)}")
    if not np.isfinite(arr).all():
        raise ValueError("params has NaN or infinite values")
    return np.ascontiguousarray(arr)


def _check_frame(frame: object) -> FrameData:
    if not isinstance(frame, FrameData):
        raise ValueError(f"frame must be a FrameData from prepare_frame(); got {type(frame).__name__}")
    for name in ("px", "py", "pz"):
        a = getattr(frame, name)
        if not (isinstance(a, np.ndarray) and a.dtype == np.float32 and a.ndim == 1
                and a.flags.c_contiguous and a.shape[0] == frame.px.shape[0] and a.shape[0] > 0):
            raise ValueError(f"frame.{name} must be a non-empty C-contiguous float32 (N,) array")
    return frame


def _check_subject(subject: object) -> Subject:
    if not isinstance(subject, Subject):
        raise ValueError(f"subject must be an engine.fitting.model.Subject; got {type(subject).__name__}")
    return subject


def _args(params, subject, frame, settings):
    params = _check_params(params)
    subject = _check_subject(subject)
    frame = _check_frame(frame)
    if not isinstance(settings, CostSettings):
        raise ValueError(f"settings must be a CostSettings; got {type(settings).__name__}")
    st, sc, ss = limb_samples(settings.samples_per_limb)
    hlen, hrad = hand_geometry(subject, settings)
    ell = limb_ellipses(subject, settings)
    return (
        params,
        np.ascontiguousarray(subject.lengths, dtype=np.float64),
        np.ascontiguousarray(subject.radii, dtype=np.float64),
        *TABLES,
        frame.px, frame.py, frame.pz,
        KINDS[settings.kind],
        float(settings.tau),
        settings.m2d_weights(),
        st, sc, ss,
        frame.cams,
        frame.depth,
        hlen.astype(np.float32),
        hrad.astype(np.float32),
        ell,
    )


# --------------------------------------------------------------------------- public
def evaluate(
    params: np.ndarray,
    subject: Subject,
    frame: FrameData,
    settings: CostSettings = CostSettings(),
) -> np.ndarray:
    """Cost of every pose: params (P,24) or (24,) metres/degrees -> (P,) float64."""
    args = _args(params, subject, frame, settings)
    out = np.empty(args[0].shape[0])
    K.evaluate_batch(*args, out)
    return out


def evaluate_limbs(
    params: np.ndarray,
    subject: Subject,
    frame: FrameData,
    settings: CostSettings = CostSettings(),
) -> np.ndarray:
    """Each limb's share of the cost, (P,9) float64; rows sum to ``evaluate``.

    A limb's share is the truncated distances of the points whose nearest limb it is
    (divided by N) plus ``model_weight`` times its own model->data penalties (divided by
    the same L*S*C as the total).  Compare a limb with its own recent values to detect a
    lost limb: a limb hanging in free space has a large model->data share, a limb whose
    data went unexplained shows up in the data share of whatever limb took its points.
    """
    args = _args(params, subject, frame, settings)
    out = np.empty((args[0].shape[0], model.N_LIMB))
    K.evaluate_limbs_batch(*args, out)
    return out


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
    :func:`hand_geometry`).  Strict: no conversions, ValueError on anything else.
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
    K.d2m_batch(a, b, radii, hand_lengths, hand_radii, px, py, pz, KINDS[kind], np.float32(tau),
                out)
    return out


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
    subject = _check_subject(subject)
    frame = _check_frame(frame)
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {sorted(KINDS)}; got {kind!r}")
    st, sc, ss = limb_samples(samples_per_limb)
    out = np.empty(rot.shape[0])
    K.m2d_batch(np.ascontiguousarray(rot), np.ascontiguousarray(head),
                np.ascontiguousarray(subject.lengths, dtype=np.float64),
                np.ascontiguousarray(subject.radii, dtype=np.float64),
                KINDS[kind], st, sc, ss, frame.cams, frame.depth, float(tau), out)
    return out
