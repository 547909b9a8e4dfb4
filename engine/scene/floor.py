"""Planes of a room (floor, walls, table tops) by RANSAC, and the Z-up world they define.

Library: numpy, vectorised RANSAC (all hypotheses scored in one matrix product); scipy has no
robust plane fit, and scikit-learn or Open3D would be large new dependencies for 60 lines.
Input points are in the sensor's frame (OpenCV: x right, y down, z forward, sensor at the
origin).  The floor is the lowest plane, below the sensor with nothing beneath it, whose
normal is within ``max_tilt`` of the camera's up (-y): a large one anywhere, or a smaller one
among the points lowest in the image (a level camera sees the floor only as a sliver at the
bottom rows).  Its normal, turned towards the sensor, is the world's up.  World: Z up, the
floor at z = 0, the sensor at (0, 0, height), the camera looking along +Y (so a person facing
the sensor faces -Y), X = Y x Z.  No floor in view -> ``Floor(found=False, reason=...)`` with
``sensor_axes()`` as the transform: X = x, Y = z, Z = -y, the sensor at the origin.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CAMERA_UP = np.array([0.0, -1.0, 0.0])
CAMERA_FORWARD = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class Plane:
    """``normal . p + offset = 0`` (unit normal towards the sensor), ``inliers`` points."""

    normal: np.ndarray
    offset: float
    inliers: int

    def distance(self, pts: np.ndarray) -> np.ndarray:
        """Signed distance, positive on the sensor's side."""
        return pts @ self.normal.astype(pts.dtype) + np.asarray(self.offset, pts.dtype)


@dataclass(frozen=True)
class Floor:
    """The floor found (or not) and the rigid 4x4 ``world_from_input`` it gives."""

    found: bool
    world_from_input: np.ndarray
    plane: Plane | None = None
    reason: str | None = None

    @property
    def height(self) -> float | None:
        """The sensor's height above the floor (metres), or None without a floor."""
        return None if self.plane is None else float(self.plane.offset)

    @property
    def viewpoint(self) -> np.ndarray:
        """The sensor's position in the world."""
        return self.world_from_input[:3, 3].copy()


def sensor_axes() -> np.ndarray:
    """Fallback world_from_input without a floor: X = x, Y = z (forward), Z = -y (up)."""
    m = np.eye(4)
    m[:3, :3] = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]
    return m


def world_from_floor(plane: Plane) -> np.ndarray:
    """Rigid 4x4: Z = the plane's normal, the floor at z = 0, camera forward along +Y."""
    z = plane.normal / np.linalg.norm(plane.normal)
    y = CAMERA_FORWARD - (CAMERA_FORWARD @ z) * z
    if np.linalg.norm(y) < 1e-6:  # looking straight down: use the image's up instead
        y = CAMERA_UP - (CAMERA_UP @ z) * z
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    m = np.eye(4)
    m[:3, :3] = np.stack([x, y, z])
    m[2, 3] = plane.offset  # the sensor (origin) is offset above the plane
    return m


def transform(m: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """float32 (N,3) ``m`` applied to points."""
    r = m[:3, :3].astype(np.float32)
    return pts @ r.T + m[:3, 3].astype(np.float32)


def _refine(pts: np.ndarray, normal: np.ndarray, offset: float, threshold: float
            ) -> tuple[np.ndarray, float, int]:
    """Least squares (SVD) on the inliers, twice with a shrinking band."""
    for band in (threshold, threshold * 0.5):
        inl = pts[np.abs(pts @ normal + offset) < band]
        if len(inl) < 3:
            break
        c = inl.mean(axis=0)
        _, _, vt = np.linalg.svd(inl - c, full_matrices=False)
        n = vt[2] if vt[2] @ normal > 0 else -vt[2]
        normal, offset = n, float(-n @ c)
    count = int((np.abs(pts @ normal + offset) < threshold).sum())
    return normal, offset, count


def ransac_plane(pts: np.ndarray, rng: np.random.Generator, *, axis: np.ndarray | None = None,
                 max_angle: float = 90.0, min_angle: float = 0.0, threshold: float = 0.02,
                 hypotheses: int = 400, score_points: int = 4000,
                 towards: np.ndarray | None = None) -> Plane | None:
    """The best-supported plane of ``pts`` (float64 (N,3)) whose normal makes an angle in
    [min_angle, max_angle] degrees with ``axis`` (any normal without it), its normal turned
    towards the point ``towards`` (the sensor; the origin by default); None if none."""
    if len(pts) < 3:
        return None
    tri = pts[rng.integers(0, len(pts), size=(hypotheses, 3))]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-9
    n, tri = n[ok] / norm[ok, None], tri[ok]
    eye = np.zeros(3) if towards is None else np.asarray(towards, np.float64)
    d = -np.einsum("ij,ij->i", n, tri[:, 0])
    flip = n @ eye + d < 0  # normals towards the sensor
    n[flip], d[flip] = -n[flip], -d[flip]
    if axis is not None:
        ang = np.degrees(np.arccos(np.clip(np.abs(n @ axis), 0.0, 1.0)))
        keep = (ang <= max_angle) & (ang >= min_angle)
        n, d = n[keep], d[keep]
    if not len(n):
        return None
    sub = pts[rng.integers(0, len(pts), size=min(score_points, len(pts)))]
    score = (np.abs(sub @ n.T + d) < threshold).sum(axis=0)
    best = int(np.argmax(score))
    normal, offset, count = _refine(pts, n[best], float(d[best]), threshold)
    if axis is not None:  # the refit may leave the allowed cone
        ang = float(np.degrees(np.arccos(min(1.0, abs(normal @ axis)))))
        if not min_angle - 5 <= ang <= max_angle + 5:
            return None
    return Plane(normal=normal, offset=offset, inliers=count)


def _below_share(pts: np.ndarray, plane: Plane, margin: float) -> float:
    """Share of ``pts`` more than ``margin`` beneath ``plane`` (a floor has nothing there)."""
    return float(np.mean(plane.distance(pts) < -margin))


def _low_points(pts: np.ndarray, share: float) -> np.ndarray:
    """The ``share`` of ``pts`` seen lowest in the image (largest ray slope y / z): where
    the floor is when only a sliver of it is in view."""
    ok = pts[:, 2] > 1e-6
    pts = pts[ok]
    if not len(pts):
        return pts
    slope = pts[:, 1] / pts[:, 2]
    return pts[slope >= np.quantile(slope, 1.0 - share)]


def find_floor(pts: np.ndarray, *, max_tilt: float = 40.0, threshold: float = 0.02,
               min_fraction: float = 0.03, sliver_fraction: float = 0.01,
               below_margin: float = 0.1, max_below: float = 0.01, tries: int = 4,
               seed: int = 0) -> Floor:
    """The floor of camera-frame ``pts`` (a pool of points from frames across the take).

    Candidates: horizontal-ish planes peeled off the whole pool one by one (up to ``tries``,
    each holding ``min_fraction`` of the points), and planes peeled off the points lowest in
    the image (a floor seen only as a sliver at the bottom rows), which need only
    ``sliver_fraction`` of the pool.  A candidate must lie below the sensor and have at most
    ``max_below`` of the points more than ``below_margin`` beneath it; the one farthest below
    the sensor wins (a table top or a seat is above the floor).  Needs the camera upright
    within ``max_tilt`` degrees (the floor's normal near the image's up)."""
    rng = np.random.default_rng(seed)
    pts = np.asarray(pts, np.float64)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) > 20000:
        pts = pts[rng.choice(len(pts), 20000, replace=False)]
    need = max(50, int(min_fraction * len(pts)))
    need_sliver = max(50, int(sliver_fraction * len(pts)))
    cands: list[Plane] = []
    for pool, enough in ((pts, need), (_low_points(pts, 0.15), need_sliver),
                         (_low_points(pts, 0.06), need_sliver)):
        rest = pool
        for _ in range(tries):
            plane = ransac_plane(rest, rng, axis=CAMERA_UP, max_angle=max_tilt,
                                 threshold=threshold)
            if plane is None:
                break
            if pool is not pts:  # support and refit over the whole pool
                normal, offset, count = _refine(pts, plane.normal, plane.offset, threshold)
                plane = Plane(normal=normal, offset=offset, inliers=count)
            if plane.inliers < enough:
                break
            cands.append(plane)
            rest = rest[np.abs(plane.distance(rest)) >= 2 * threshold]
    best: Plane | None = None
    for plane in cands:
        ang = float(np.degrees(np.arccos(min(1.0, abs(plane.normal @ CAMERA_UP)))))
        below = plane.normal @ CAMERA_UP > 0  # the sensor sees its top (a floor, not a ceiling)
        if (below and ang <= max_tilt + 5 and _below_share(pts, plane, below_margin) <= max_below
                and (best is None or plane.offset > best.offset)):
            best = plane
    if best is None:
        return Floor(False, sensor_axes(), reason=(
            f"no floor in view (no plane within {max_tilt:.0f} deg of the image's up with "
            f"nothing beneath it holds {sliver_fraction:.0%} of the points); using the "
            f"sensor's own axes"))
    return Floor(True, world_from_floor(best), plane=best)
