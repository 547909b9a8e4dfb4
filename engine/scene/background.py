"""What of a room take is background: walls, table tops, an empty-room recording.

Built once per take.  The take's own model never marks a pixel background because it did not
change (a person standing still the whole take would vanish); it marks only geometry: points
on or behind a wall (a large vertical plane, removed as a half-space), and the pixels where the
farthest depth seen over the sampled frames lies on a table top (a large horizontal patch
above the floor, found as a peak of the height histogram; finite, so it is kept as a pixel mask, never as a slab through the person).
An empty-room recording (same format) adds a per-pixel depth: at or behind it is background.
Depth tolerance grows with range like a sensor's noise: ``tol(z) = 0.03 + 0.005 z^2`` m.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from .floor import Plane, ransac_plane, transform

UP = np.array([0.0, 0.0, 1.0])


def tolerance(z: np.ndarray) -> np.ndarray:
    """Depth tolerance (metres) at range ``z``."""
    return 0.03 + 0.005 * np.square(z)


@dataclass
class Background:
    """Per-pixel background depth (``far``, 0 = none) and, in world coordinates, the walls
    (planes with normals towards the room) whose far side is background."""

    far: np.ndarray | None = None  # (H, W) float32 metres; 0 where nothing is known
    walls: list[Plane] = field(default_factory=list)
    tables: list[float] = field(default_factory=list)  # table-top heights (m)

    def __post_init__(self):
        self._limit = None if self.far is None else np.where(
            self.far > 0, self.far - tolerance(self.far), np.inf).astype(np.float32)

    def depth_limit(self, depth: np.ndarray) -> np.ndarray | None:
        """(H, W) float32: a pixel of ``depth`` at or beyond it is background (inf where
        nothing is known); None if no pixel is known."""
        if self._limit is None:
            return None
        if depth.shape != self._limit.shape:
            raise ValueError(f"depth image {depth.shape} vs background {self._limit.shape}")
        return self._limit

    def point_mask(self, world_pts: np.ndarray, tol: float = 0.05) -> np.ndarray:
        """(N,) bool, True for world points on or behind a wall."""
        out = np.zeros(len(world_pts), bool)
        for w in self.walls:
            out |= w.distance(world_pts) < tol
        return out


def median_depth(depths: list[np.ndarray]) -> np.ndarray:
    """Per-pixel median of the non-zero depths (0 where a pixel never returned)."""
    stack = np.stack(depths).astype(np.float32)
    stack[stack <= 0] = np.nan
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN pixels
        med = np.nanmedian(stack, axis=0)
    return np.nan_to_num(med, nan=0.0).astype(np.float32)


def farthest_depth(depths: list[np.ndarray]) -> np.ndarray:
    """Per-pixel farthest non-zero depth over the frames (what is behind a moving person)."""
    return np.max(np.stack(depths), axis=0).astype(np.float32)


def find_walls(world_pts: np.ndarray, rng: np.random.Generator, viewpoint: np.ndarray, *,
               threshold: float = 0.03, min_fraction: float = 0.08, min_extent: float = 1.5,
               min_height: float = 0.8, tries: int = 4) -> list[Plane]:
    """Vertical planes (within 10 deg) holding ``min_fraction`` of the points, covering
    ``min_extent`` m horizontally without gaps (10 cm bins, 85 % filled) and ``min_height``
    m vertically; normals towards the sensor (into the room)."""
    pts = np.asarray(world_pts, np.float64)
    need = max(100, int(min_fraction * len(pts)))
    walls, rest = [], pts
    for _ in range(tries):
        p = ransac_plane(rest, rng, axis=UP, min_angle=80.0, threshold=threshold,
                         towards=viewpoint)
        if p is None or p.inliers < need:
            break
        on = np.abs(p.distance(rest)) < threshold
        inl = rest[on]
        side = np.cross(UP, p.normal)
        side /= max(np.linalg.norm(side), 1e-9)
        s = inl @ side
        lo, hi = np.percentile(s, [2, 98])
        filled = np.mean(np.histogram(s, bins=max(1, int((hi - lo) / 0.1)), range=(lo, hi))[0] > 0)
        z_lo, z_hi = np.percentile(inl[:, 2], [2, 98])
        if hi - lo >= min_extent and filled >= 0.85 and z_hi - z_lo >= min_height:
            walls.append(p)
        rest = rest[~on]
    return walls


def table_pixels(far_world: np.ndarray, valid: np.ndarray, *, band: float = 0.02,
                 low: float = 0.3, high: float = 1.3, min_pixels: int = 400, tries: int = 3
                 ) -> tuple[np.ndarray, list[float]]:
    """(H, W) bool of table-top pixels and the tops' heights: connected patches of
    ``min_pixels`` or more within ``band`` of a peak of the height histogram (1 cm bins)
    between ``low`` and ``high`` m above the floor (the up is known: tops are level)."""
    h, w = valid.shape
    mask = np.zeros((h, w), bool)
    idx = np.flatnonzero(valid)
    z = far_world[:, 2]
    cand = (z > low) & (z < high)
    heights: list[float] = []
    edges = np.arange(low, high + 0.01, 0.01)
    for _ in range(tries):
        hist = np.convolve(np.histogram(z[cand], bins=edges)[0], np.ones(3), "same")
        k = int(np.argmax(hist))
        if hist[k] < min_pixels:
            break
        on = cand & (np.abs(z - (edges[k] + 0.005)) < band)
        img = np.zeros(h * w, bool)
        img[idx[on]] = True
        lab, n = ndimage.label(img.reshape(h, w))
        sizes = np.bincount(lab.ravel(), minlength=n + 1)
        big = np.flatnonzero(sizes >= min_pixels)
        big = big[big > 0]
        if len(big):
            mask |= np.isin(lab, big)
            heights.append(float(edges[k] + 0.005))
        cand &= ~on
    return mask, heights


def take_background(far: np.ndarray, rays: np.ndarray, world_from_input: np.ndarray,
                    floor_found: bool, *, room: np.ndarray | None = None, seed: int = 0
                    ) -> Background:
    """The take's background from its per-pixel farthest depth ``far`` (and an optional
    empty-room median depth ``room``, which then decides per pixel where it is known)."""
    rng = np.random.default_rng(seed)
    valid = far > 0
    world = transform(world_from_input, rays[valid] * far[valid][:, None])
    above = world[:, 2] > 0.05 if floor_found else np.ones(len(world), bool)
    sub = world[above]
    if len(sub) > 20000:
        sub = sub[rng.integers(0, len(sub), 20000)]
    walls = find_walls(sub, rng, world_from_input[:3, 3])
    out = np.zeros(far.shape, np.float32)
    tables: list[float] = []
    if floor_found:
        tmask, tables = table_pixels(world, valid)
        out[tmask] = far[tmask]
    if room is not None:
        out = np.where(room > 0, room, out).astype(np.float32)
    return Background(far=out if (out > 0).any() else None, walls=walls, tables=tables)
