"""Render synthetic depth-sensor clouds of a posed body, with occlusion and sensor faults.

Each sensor is a pinhole camera (defaults: 320x240, f = 285.7 px, the ITOP intrinsics).
The body surface (``engine.evaluation.body``) is sampled more densely than a pixel's footprint and
z-buffered: each pixel keeps its nearest sample, so anything behind an arm is hidden.
The visible samples are the clean cloud -- they lie exactly on the body surface.

Faults, each with its own switch and its own seeded stream (keyed by seed, frame number,
sensor and fault, so a frame's cloud does not depend on which other frames are made):

* depth noise along the viewing ray, sigma(z) = level * (1.2 mm + 1.9 mm * (z - 0.4)^2)
  with z in metres (Nguyen, Izadi & Lovell, "Modeling Kinect sensor noise", 3DIMPVT 2012);
* dropout: each pixel lost with probability ``dropout``;
* holes: ``holes`` discs of missing pixels (radius ``hole_radius`` px) per frame;
* flying pixels: silhouette pixels (an empty neighbour or a depth step > 10 cm) pushed
  back along their ray, with probability ``flying``, by a uniform 2-30 cm or up to the
  farther neighbour (Kinect mixes foreground and background at edges);
* outliers: a fraction ``outliers`` of the output count, uniform in the body's
  bounding box grown by 30 cm.

Then the union over sensors is subsampled (seeded) to ``points`` per frame.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field, replace

import numpy as np

from .body import Dimensions, surface
from .roles import Posed

# Stream ids, so that each fault draws from its own stream.
_DEPTH, _DROP, _HOLES, _FLY, _OUT, _SUB = range(6)


@dataclass(frozen=True)
class Sensor:
    """A pinhole depth camera at ``position`` looking at ``target`` (world, metres)."""

    position: tuple[float, float, float]
    target: tuple[float, float, float]
    width: int = 320
    height: int = 240
    fx: float = 285.7143
    fy: float = 285.7143
    cx: float = 160.0
    cy: float = 120.0
    near: float = 0.3

    def rotation(self) -> np.ndarray:
        """Rows: camera right, down, forward in world (OpenCV camera axes)."""
        pos, tgt = np.asarray(self.position, float), np.asarray(self.target, float)
        fwd = tgt - pos
        fwd /= np.linalg.norm(fwd)
        right = np.cross(fwd, [0.0, 0.0, 1.0])
        if np.linalg.norm(right) < 1e-6:
            right = np.array([1.0, 0.0, 0.0])
        right /= np.linalg.norm(right)
        down = np.cross(fwd, right)
        return np.stack([right, down, fwd])


def default_sensors(count: int = 1, distance: float = 2.0, height: float = 0.5,
                    target_height: float = 0.3) -> list[Sensor]:
    """One sensor 2 m in front of the subject (who faces -Y); a second 60 deg to its left."""
    if count not in (1, 2):
        raise ValueError("1 or 2 sensors")
    out = [Sensor((0.0, -distance, height), (0.0, 0.0, target_height))]
    if count == 2:
        a = np.deg2rad(60.0)
        out.append(Sensor((distance * np.sin(a), -distance * np.cos(a), height),
                          (0.0, 0.0, target_height)))
    return out


# Each fault's range (low, high, whether high itself is allowed): a dropout or outlier
# fraction of 1 leaves no body in the cloud; beyond the highs nothing body-like is left.
LIMITS = {"depth": (0.0, 100.0, True), "dropout": (0.0, 1.0, False),
          "holes": (0, 1000, True), "hole_radius": (0.0, 100.0, True),
          "flying": (0.0, 1.0, True), "outliers": (0.0, 1.0, False)}


def limit_text(name: str) -> str:
    """``LIMITS[name]`` as an interval, e.g. ``[0, 1)``."""
    lo, hi, closed = LIMITS[name]
    return f"[{lo:g}, {hi:g}{']' if closed else ')'}"


@dataclass(frozen=True)
class Faults:
    """Sensor faults; every field at 0 renders the clean cloud."""

    depth: float = 1.0          # multiplier on the Kinect sigma(z)
    dropout: float = 0.02       # per-pixel loss probability
    holes: int = 2              # missing discs per frame and sensor
    hole_radius: float = 6.0    # pixels
    flying: float = 0.2         # probability that a silhouette pixel flies
    outliers: float = 0.005     # fraction of the output count

    @classmethod
    def clean(cls) -> Faults:
        return cls(depth=0.0, dropout=0.0, holes=0, flying=0.0, outliers=0.0)

    def scaled(self, level: float) -> Faults:
        """All faults at ``level`` times these (0 = clean), holes rounded."""
        return replace(self, depth=self.depth * level, dropout=min(0.9, self.dropout * level),
                       holes=int(round(self.holes * level)),
                       flying=min(1.0, self.flying * level), outliers=self.outliers * level)

    def outside(self) -> str | None:
        """The first field outside its ``LIMITS`` (NaN is outside every range), or None."""
        for name, (lo, hi, closed) in LIMITS.items():
            v = getattr(self, name)
            if not (lo <= v <= hi and (closed or v < hi)):
                return name
        return None


def sigma(z: np.ndarray, level: float = 1.0) -> np.ndarray:
    """Kinect axial noise (m) at depth ``z`` (m)."""
    return level * (0.0012 + 0.0019 * (z - 0.4) ** 2)


@dataclass
class View:
    """What one sensor sees of one frame: visible pixels and their points."""

    pixel: np.ndarray    # (M,) flat pixel index v*W+u
    depth: np.ndarray    # (M,) camera z, metres
    points: np.ndarray   # (M,3) world
    image: np.ndarray = field(repr=False, default=None)  # (H,W) depth, inf where empty


def render(samples: np.ndarray, sensor: Sensor) -> View:
    """Z-buffer ``samples`` (N,3) into ``sensor``: the nearest sample per pixel."""
    rot = sensor.rotation()
    pc = (samples - np.asarray(sensor.position)) @ rot.T
    z = pc[:, 2]
    ok = z > sensor.near
    pc, z, pts = pc[ok], z[ok], samples[ok]
    u = np.floor(sensor.fx * pc[:, 0] / z + sensor.cx).astype(np.int64)
    v = np.floor(sensor.fy * pc[:, 1] / z + sensor.cy).astype(np.int64)
    ok = (u >= 0) & (u < sensor.width) & (v >= 0) & (v < sensor.height)
    key = v[ok] * sensor.width + u[ok]
    z, pts = z[ok], pts[ok]
    order = np.lexsort((z, key))
    key_sorted = key[order]
    first = np.ones(key_sorted.size, dtype=bool)
    first[1:] = key_sorted[1:] != key_sorted[:-1]
    win = order[first]
    image = np.full(sensor.width * sensor.height, np.inf)
    image[key[win]] = z[win]
    return View(key[win], z[win], pts[win], image.reshape(sensor.height, sensor.width))


def sample_spacing(posed: Posed, sensors: list[Sensor]) -> float:
    """Surface sample spacing: under half the smallest pixel footprint on the body."""
    best = np.inf
    for s in sensors:
        d = np.linalg.norm(posed.joints - np.asarray(s.position), axis=-1).min()
        best = min(best, max(d - 0.35, s.near) / max(s.fx, s.fy))
    return float(np.clip(0.45 * best, 0.0015, 0.02))


def _rng(seed: int, frame: int, sensor: int, stream: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), int(frame), int(sensor), int(stream)])


def _silhouette(image: np.ndarray, step: float = 0.10) -> tuple[np.ndarray, np.ndarray]:
    """Body pixels at an edge, and the depth behind them (inf if empty)."""
    h, w = image.shape
    pad = np.pad(image, 1, constant_values=np.inf)
    behind = np.zeros_like(image)
    edge = np.zeros(image.shape, dtype=bool)
    for dy, dx in ((0, 1), (2, 1), (1, 0), (1, 2)):
        nb = pad[dy:dy + h, dx:dx + w]
        jump = nb > image + step
        edge |= jump
        behind = np.maximum(behind, np.where(jump, nb, 0.0))
    edge &= np.isfinite(image)
    return edge, behind


def apply_faults(view: View, sensor: Sensor, faults: Faults, seed: int, frame: int,
                 index: int) -> np.ndarray:
    """The (M',3) world points this sensor reports after its faults."""
    keep = np.ones(view.pixel.size, dtype=bool)
    depth = view.depth.copy()
    if faults.dropout > 0:
        keep &= _rng(seed, frame, index, _DROP).random(view.pixel.size) >= faults.dropout
    if faults.holes > 0 and view.pixel.size:
        rng = _rng(seed, frame, index, _HOLES)
        u = view.pixel % sensor.width
        v = view.pixel // sensor.width
        for c in rng.integers(0, view.pixel.size, size=faults.holes):
            r = faults.hole_radius * rng.uniform(0.5, 1.5)
            keep &= (u - u[c]) ** 2 + (v - v[c]) ** 2 > r * r
    if faults.flying > 0:
        edge, behind = _silhouette(view.image)
        flat_edge = edge.reshape(-1)[view.pixel]
        bg = behind.reshape(-1)[view.pixel]
        rng = _rng(seed, frame, index, _FLY)
        fly = flat_edge & (rng.random(view.pixel.size) < faults.flying)
        frac = rng.random(view.pixel.size)
        push = np.where(np.isfinite(bg), frac * (bg - depth), 0.02 + 0.28 * frac)
        depth = np.where(fly, depth + push, depth)
    if faults.depth > 0:
        rng = _rng(seed, frame, index, _DEPTH)
        depth = depth + rng.standard_normal(depth.size) * sigma(depth, faults.depth)
    pos = np.asarray(sensor.position)
    pts = pos + (view.points - pos) * (depth / view.depth)[:, None]
    return pts[keep]


@dataclass
class Options:
    """Everything ``synthesise`` needs besides the pose."""

    sensors: list[Sensor]
    faults: Faults = field(default_factory=Faults)
    seed: int = 0
    points: int = 1000          # per frame over all sensors; 0 keeps every pixel
    legs: bool = False


def synthesise(posed: Posed, dims: Dimensions, opts: Options) -> Iterator[np.ndarray]:
    """One float32 (N,3) cloud per frame of ``posed``."""
    spacing = sample_spacing(posed, opts.sensors)
    for f in range(posed.joints.shape[0]):
        number = int(posed.frames[f])
        samples = surface(posed, f, dims, spacing, legs=opts.legs)
        clouds = []
        for k, s in enumerate(opts.sensors):
            view = render(samples, s)
            clouds.append(apply_faults(view, s, opts.faults, opts.seed, number, k))
        pts = np.vstack(clouds)
        total = opts.points if opts.points else pts.shape[0]
        n_out = int(round(total * opts.faults.outliers))
        n_body = total - n_out
        if opts.points and pts.shape[0] > n_body:
            pick = _rng(opts.seed, number, 0, _SUB).choice(pts.shape[0], n_body, replace=False)
            pts = pts[np.sort(pick)]
        if n_out > 0:
            lo = posed.joints[f].min(axis=0) - 0.3
            hi = posed.joints[f].max(axis=0) + 0.3
            extra = _rng(opts.seed, number, 0, _OUT).uniform(lo, hi, size=(n_out, 3))
            pts = np.vstack([pts, extra])
        yield pts.astype(np.float32)
