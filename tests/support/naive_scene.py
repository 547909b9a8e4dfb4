"""Plain-numpy references of ``engine/scene/kernels.py`` (the per-frame cut's kernels)."""

from __future__ import annotations

import numpy as np
from scipy import ndimage


def foreground_points(depth, limit, wrays, t, floor_band, wall_dots, wall_offs, wall_band,
                      volume):
    """Mask the pixels with numpy's float32 operations, then project the kept ones."""
    z = np.asarray(depth, np.float32).reshape(-1)
    ok = z > 0
    if limit is not None:
        ok &= ~(depth >= limit).reshape(-1)
    if floor_band is not None:
        ok &= z * wrays[:, 2] + t[2] > floor_band
    for dot, off in zip(wall_dots, wall_offs):
        ok &= z * dot + off >= wall_band
    idx = np.flatnonzero(ok)
    world = wrays[idx] * z[idx, None] + t
    if volume is None:
        return world
    lo, hi = volume[:3], volume[3:]
    return world[np.all((world >= lo) & (world <= hi), axis=1)]


def voxel_labels(pts, voxel):
    """``scipy.ndimage.label`` (26-connected) over the dense grid bounding the cells."""
    cell = np.floor(pts / voxel).astype(np.int32)
    cell -= cell.min(axis=0)
    shape = tuple(int(s) for s in cell.max(axis=0) + 1)
    flat = np.ravel_multi_index((cell[:, 0], cell[:, 1], cell[:, 2]), shape)
    grid = np.zeros(shape, bool)
    grid.reshape(-1)[flat] = True
    lab, n = ndimage.label(grid, structure=np.ones((3, 3, 3), bool))
    return lab.reshape(-1)[flat].astype(np.int64), int(n)


def cluster_sums(lab, pts, n):
    """Counts and x, y sums per label 0..n by ``np.bincount``."""
    return (np.bincount(lab, minlength=n + 1), np.bincount(lab, pts[:, 0], minlength=n + 1),
            np.bincount(lab, pts[:, 1], minlength=n + 1))
