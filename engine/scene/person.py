"""The person in a frame's foreground: connected clusters, the tracked one kept; legs cut.

Clusters are 26-connected components of a voxel grid (``kernels.voxel_labels``: a
union-find over the occupied voxels only, labelled as ``scipy.ndimage.label`` would).  With a previous centre the cluster whose centre is
horizontally nearest to it (within ``max_jump``) is kept, so someone walking past is not.
Without one, the person-sized cluster nearest the sensor's axis (+Y in the world): tall
enough, its top at a seated or standing person's height above the floor (a wall or a door
reaching out of view is taller), not too wide, not flat-faced furniture (``boxy``).  Without
a floor, a cluster that is not person-sized is retried with the level surface at its base
removed (``split_base``: a person merged with what they stand on).  Input and output
points are world coordinates (Z up, floor at z = 0 when the floor is known).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .floor import ransac_plane
from .kernels import cluster_sums, voxel_labels


@dataclass
class Cut:
    """The kept person (``points`` float32 (N,3) world) or None with a ``reason``."""

    points: np.ndarray | None
    reason: str | None
    kept: int  # points kept as the person
    centre: np.ndarray | None  # (3,) mean of the kept points, the next frame's ``previous``
    foreground: int = 0  # points left after removing the background


@dataclass(frozen=True)
class PersonSize:
    """What a person-sized cluster is (metres, points).  ``min_top``..``max_top`` bound the
    top of the cluster above the floor (a seated or a standing person), used when the floor
    is known; a wall, a door or a shelf reaching out of view is taller."""

    min_points: int = 150
    min_height: float = 0.4  # vertical extent
    max_width: float = 1.4  # horizontal extent (3rd..97th percentile; arms out fit)
    max_height: float = 2.4
    min_top: float = 1.0
    max_top: float = 2.1


def clusters(pts: np.ndarray, voxel: float = 0.05) -> tuple[np.ndarray, int]:
    """(N,) int labels 1..n of the 26-connected voxel components of ``pts``, and n."""
    if not len(pts):
        return np.zeros(0, np.int64), 0
    return voxel_labels(pts, voxel)


def boxy(pts: np.ndarray, *, planes: int = 2, band: float = 0.015, share: float = 0.95,
         seed: int = 0) -> bool:
    """True when ``planes`` planes hold ``share`` of the points: flat-faced furniture
    (a cabinet, a box), not a body, whose surfaces are curved."""
    rng = np.random.default_rng(seed)
    sub = pts[rng.integers(0, len(pts), min(len(pts), 1000))].astype(np.float64)
    rest = sub
    for _ in range(planes):
        p = ransac_plane(rest, rng, threshold=band, hypotheses=200, score_points=500,
                         towards=rest.mean(axis=0) + 10.0)
        if p is None:
            break
        rest = rest[np.abs(p.distance(rest)) >= band]
    return len(rest) <= (1 - share) * len(sub)


def _sized(pts: np.ndarray, size: PersonSize, floor: bool = True) -> bool:
    """Person-sized: enough points, tall but not too tall, not too wide, not boxy."""
    if len(pts) < size.min_points:
        return False
    sub = pts[:: max(1, len(pts) // 1500)]  # percentiles of a strided sample are plenty
    lo, hi = np.percentile(sub, [3, 97], axis=0)
    tall = hi[2] - lo[2]
    if not (size.min_height <= tall <= size.max_height
            and max(hi[0] - lo[0], hi[1] - lo[1]) <= size.max_width):
        return False
    if floor and not size.min_top <= hi[2] <= size.max_top:
        return False
    return not boxy(pts)


def split_base(pts: np.ndarray, *, low: float = 0.2, band: float = 0.06,
               voxel: float = 0.05, seed: int = 0) -> list[np.ndarray]:
    """Without a known floor: the parts of a cluster left when the level surface at its
    bottom (what a person stands on) is removed; ``[]`` when there is none."""
    z = pts[:, 2]
    base = pts[z <= np.quantile(z, low)].astype(np.float64)
    if len(base) < 50:
        return []
    rng = np.random.default_rng(seed)
    plane = ransac_plane(base, rng, axis=np.array([0.0, 0.0, 1.0]), max_angle=30.0,
                         threshold=0.02, hypotheses=200, towards=base.mean(axis=0) + [0, 0, 10])
    if plane is None or plane.inliers < 0.3 * len(base):
        return []
    rest = pts[plane.distance(pts) > band]
    lab, n = clusters(rest, voxel)
    return [rest[lab == k] for k in range(1, n + 1)]


def _acquire(pts: np.ndarray, lab: np.ndarray, n: int, vp: np.ndarray, size: PersonSize,
             floor: bool) -> np.ndarray | None:
    """The person-sized cluster nearest the sensor's axis (+Y), or None.  Clusters are
    tried in order of their angle off the axis, so only the nearest few are measured;
    without a floor, a cluster that is not person-sized is retried with its base removed."""
    counts = np.bincount(lab, minlength=n + 1)
    ok = np.flatnonzero(counts >= size.min_points)
    ok = ok[ok > 0]
    if not len(ok):
        return None
    cx = np.bincount(lab, pts[:, 0], minlength=n + 1)[ok] / counts[ok] - vp[0]
    cy = np.bincount(lab, pts[:, 1], minlength=n + 1)[ok] / counts[ok] - vp[1]
    order = np.argsort(lab, kind="stable")
    bounds = np.searchsorted(lab[order], np.arange(n + 2))
    for k in ok[np.argsort(np.abs(np.arctan2(cx, cy)))]:
        sel = pts[order[bounds[k]:bounds[k + 1]]]
        if _sized(sel, size, floor):
            return sel
        if not floor:  # maybe a person merged with what they stand on
            parts = [q for q in split_base(sel) if _sized(q, size, floor)]
            if parts:
                c = [q.mean(axis=0) - vp for q in parts]
                return parts[int(np.argmin([abs(np.arctan2(v[0], v[1])) for v in c]))]
    return None


def pick_person(pts: np.ndarray, previous: np.ndarray | None = None, *,
                viewpoint: np.ndarray | None = None, voxel: float = 0.05,
                max_jump: float = 0.5, size: PersonSize = PersonSize(),
                floor: bool = True) -> Cut:
    """Keep one cluster of foreground ``pts`` (world): the one holding ``previous`` (the
    last frame's centre or fit root), else the person-sized one nearest the sensor's axis.
    ``floor``: the world's z is height above a found floor (else the sensor's own axes)."""
    n_fg = len(pts)
    if n_fg < size.min_points:
        return Cut(None, f"nobody in view ({n_fg} foreground points)", 0, None, n_fg)
    lab, n = clusters(pts, voxel)
    if previous is not None:
        prev = np.asarray(previous, np.float64).reshape(3)
        counts, sx, sy = cluster_sums(lab, pts, n)
        counts = counts[1:]
        cx = sx[1:] / np.maximum(counts, 1)
        cy = sy[1:] / np.maximum(counts, 1)
        near = np.hypot(cx - prev[0], cy - prev[1])  # horizontal: a root or a centre will do
        near = np.where(counts >= size.min_points, near, np.inf)
        best = int(np.argmin(near))
        if not near[best] <= max_jump:
            return Cut(None, f"person lost: no cluster within {max_jump} m of the previous "
                             f"position", 0, None, n_fg)
        keep = pts[lab == best + 1]
    else:
        vp = np.zeros(3) if viewpoint is None else np.asarray(viewpoint, np.float64)
        keep = _acquire(pts, lab, n, vp, size, floor)
        if keep is None:
            return Cut(None, f"nobody in view: no person-sized cluster among {n} "
                             f"({n_fg} foreground points)", 0, None, n_fg)
    return Cut(np.ascontiguousarray(keep, np.float32), None, len(keep),
               keep.mean(axis=0).astype(np.float64), n_fg)


CORE = 0.10  # metres either side of the legs' axis that are always the legs
LEG_VOXEL = 0.015  # metres: the grid that tells a hand beside the hips from the legs


def drop_legs(pts: np.ndarray, *, floor_z: float = 0.0, fraction: float = 0.6,
              root: np.ndarray | None = None, lateral: np.ndarray | None = None,
              above_root: float = 0.0, half_width: float = 0.28, shins: float = 0.6,
              core: float = CORE, voxel: float = LEG_VOXEL) -> np.ndarray:
    """The person's points without the hips and legs.  Below a cut height, a point goes
    when it lies within ``half_width`` of the legs' axis along the body's left-right
    direction ``lateral`` (a striding leg reaches far forward or back, a hand hanging beside
    the hips lies farther out sideways) and is joined to the legs: in the 26-connected
    ``voxel`` components (``kernels.voxel_labels``) of the points below the cut, its
    component holds a point within ``core`` of the axis or below ``shins`` of the cut (a
    leg set apart or striding lies outside the core but reaches the knees).  A hand or
    forearm hanging apart from the thighs is its own component and stays; one touching a
    thigh goes with it.  Every point below ``shins`` of the cut goes (knees and feet: hands
    do not reach so low).  The cut is ``above_root`` over the previous fit's ``root`` (3,)
    and the axis passes through it; without a fit the cut is ``floor_z`` + ``fraction`` of
    the person's height (the top is the 99.5th percentile of z, so one stray point does not
    move it): at or a little above the root (the pelvis), as a few centimetres of trunk
    lost on the first frame cost less than thigh tops left to pull the root and the arms
    down; the axis through the median of the points below it, and ``lateral`` the world X
    (a person facing the sensor).  The rule uses only this frame's points and the fit's root
    and shoulders, never where the fit put the arms, so a wrong arm cannot hold a leg."""
    if not len(pts):
        return pts
    if root is not None:
        cut, axis = float(root[2]) + above_root, np.asarray(root[:2], np.float32)
    else:
        top = float(np.percentile(pts[:, 2], 99.5))
        cut = floor_z + fraction * (top - floor_z)
        low = pts[pts[:, 2] < cut]
        if not len(low):
            return np.ascontiguousarray(pts)
        axis = np.median(low[:, :2], axis=0).astype(np.float32)
    side = np.array([1.0, 0.0] if lateral is None else lateral[:2], np.float32)
    side /= max(float(np.linalg.norm(side)), 1e-6)
    off = np.abs((pts[:, :2] - axis) @ side)
    z = pts[:, 2]
    below = np.flatnonzero(z < cut)
    legs = np.zeros(len(pts), bool)
    if len(below):
        lab, n = voxel_labels(pts[below], voxel)
        joined = np.zeros(n + 1, bool)
        low = z[below] < floor_z + shins * (cut - floor_z)
        joined[lab[off[below] < core]] = True
        joined[lab[low]] = True  # reaches the knees: a leg set apart or striding
        legs[below] = joined[lab] & (off[below] < half_width)
        legs[below] |= low
    return np.ascontiguousarray(pts[~legs])
