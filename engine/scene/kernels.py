"""Numba kernels of the per-frame cut: the foreground pixels of a depth image, the
26-connected components of a voxel grid, and each component's size and centre.

``foreground_points`` is one pass over the pixels: no return, at or behind the background
depth, in the floor band, on or behind a wall, outside the capture volume: dropped; the
rest are projected along their world rays.  ``voxel_labels`` labels the occupied voxels
with a union-find over their 13 lower neighbours, numbered like ``scipy.ndimage.label``
(in the grid's raster order), so it gives the same labels without a pass over the empty
grid; ``cluster_sums`` is ``np.bincount`` of the labels with and without the x and y
weights, in one pass.  ``tests/support/naive_scene.py`` holds the plain-numpy references.

No fastmath: the kernels round exactly as numpy's float32 operations do, so the kept
points are the same bit for bit.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from ..fitting.jit import EXACT


def foreground_points(depth: np.ndarray, limit: np.ndarray | None, wrays: np.ndarray,
                      t: np.ndarray, floor_band: float | None, wall_dots: np.ndarray,
                      wall_offs: np.ndarray, wall_band: float,
                      volume: np.ndarray | None) -> np.ndarray:
    """float32 (M,3) world points of the pixels kept: ``depth`` (H,W) metres (as float32);
    ``limit`` (H,W) float32 background depth (at or beyond it is background) or None;
    ``wrays`` (H*W,3) float32 world rays and ``t`` (3,) float32 the sensor's position;
    ``floor_band`` (None: no floor); ``wall_dots`` (K,H*W) float32 rays . normal and
    ``wall_offs`` (K,) float32 (kept where ``z * dot + off >= wall_band``); ``volume`` (6,)."""
    z = np.ascontiguousarray(depth, np.float32).reshape(-1)
    if z.shape[0] != wrays.shape[0]:
        raise ValueError(f"depth image of {z.shape[0]} pixels vs {wrays.shape[0]} rays")
    lim = np.empty(0, np.float32) if limit is None else \
        np.ascontiguousarray(limit, np.float32).reshape(-1)
    wrays = np.ascontiguousarray(wrays, np.float32)
    wall_offs = np.ascontiguousarray(wall_offs, np.float32).reshape(-1)
    t = np.ascontiguousarray(t, np.float32)
    wall_dots = np.ascontiguousarray(wall_dots, np.float32).reshape(len(wall_offs), z.shape[0])
    vol = np.zeros(6) if volume is None else np.asarray(volume, np.float64)
    return _foreground(z, lim, wrays, t, floor_band is not None,
                       np.float32(0.0 if floor_band is None else floor_band),
                       wall_dots, wall_offs, np.float32(wall_band), vol, volume is not None)


@numba.njit(**EXACT)
def _foreground(z, lim, wrays, t, use_floor, band, dots, offs, wall_band, vol, use_vol):
    n = z.shape[0]
    keep = np.empty(n, np.int32)
    m = 0
    has_lim = lim.shape[0] == n
    for i in range(n):
        zi = z[i]
        if not zi > 0:
            continue
        if has_lim and zi >= lim[i]:
            continue
        if use_floor and not zi * wrays[i, 2] + t[2] > band:
            continue
        drop = False
        for k in range(dots.shape[0]):
            if not zi * dots[k, i] + offs[k] >= wall_band:
                drop = True
                break
        if not drop:
            keep[m] = i
            m += 1
    out = np.empty((m, 3), np.float32)
    j = 0
    for q in range(m):
        i = keep[q]
        zi = z[i]
        x = wrays[i, 0] * zi + t[0]
        y = wrays[i, 1] * zi + t[1]
        h = wrays[i, 2] * zi + t[2]
        if use_vol and not (vol[0] <= x <= vol[3] and vol[1] <= y <= vol[4]
                            and vol[2] <= h <= vol[5]):
            continue
        out[j, 0] = x
        out[j, 1] = y
        out[j, 2] = h
        j += 1
    return out[:j] if j < m else out


def voxel_labels(pts: np.ndarray, voxel: float) -> tuple[np.ndarray, int]:
    """(N,) int64 labels 1..n of the 26-connected voxel components of float32 ``pts``
    (N>0,3) at cells ``floor(pts / voxel)``, and n; labels numbered in raster order."""
    p = np.ascontiguousarray(pts, np.float32)
    return _voxel_labels(p, np.float32(voxel))


@numba.njit(**EXACT)
def _find(parent, a):
    while parent[a] != a:
        parent[a] = parent[parent[a]]
        a = parent[a]
    return a


@numba.njit(**EXACT)
def _voxel_labels(pts, voxel):
    n = pts.shape[0]
    cell = np.empty((n, 3), np.int64)
    lo = np.full(3, np.iinfo(np.int64).max, np.int64)
    hi = np.full(3, np.iinfo(np.int64).min, np.int64)
    for i in range(n):
        for k in range(3):
            c = np.int64(math.floor(pts[i, k] / voxel))
            cell[i, k] = c
            lo[k] = min(lo[k], c)
            hi[k] = max(hi[k], c)
    sy, sz = hi[1] - lo[1] + 3, hi[2] - lo[2] + 3  # a margin of one empty cell all round
    grid = np.full((hi[0] - lo[0] + 3) * sy * sz, -1, np.int32)
    first = np.empty(n, np.int64)  # flat grid index of each occupied voxel
    vox = np.empty(n, np.int32)
    nv = 0
    for i in range(n):
        f = ((cell[i, 0] - lo[0] + 1) * sy + (cell[i, 1] - lo[1] + 1)) * sz + (cell[i, 2] - lo[2] + 1)
        g = grid[f]
        if g < 0:
            g = nv
            grid[f] = g
            first[nv] = f
            nv += 1
        vox[i] = g
    back = np.empty(13, np.int64)  # the 13 neighbours earlier in raster order
    m = 0
    for dx in range(-1, 1):
        for dy in range(-1, 2):
            for dz in range(-1, 2):
                if dx == 0 and (dy > 0 or (dy == 0 and dz >= 0)):
                    continue
                back[m] = (dx * sy + dy) * sz + dz
                m += 1
    parent = np.arange(nv)
    for v in range(nv):
        f = first[v]
        for m in range(13):
            w = grid[f + back[m]]
            if w >= 0:
                ra, rb = _find(parent, v), _find(parent, w)
                if ra != rb:
                    parent[max(ra, rb)] = min(ra, rb)
    low = np.full(nv, np.iinfo(np.int64).max, np.int64)  # each root's first grid index
    for v in range(nv):
        r = _find(parent, v)
        low[r] = min(low[r], first[v])
    roots = np.flatnonzero(low < np.iinfo(np.int64).max)
    order = roots[np.argsort(low[roots])]
    label = np.zeros(nv, np.int64)
    for k in range(order.shape[0]):
        label[order[k]] = k + 1
    lab = np.empty(n, np.int64)
    for i in range(n):
        lab[i] = label[_find(parent, vox[i])]
    return lab, order.shape[0]


@numba.njit(**EXACT)
def cluster_sums(lab, pts, n):
    """(n+1,) point counts and float64 sums of x and y per label 0..n, summed in point
    order (as ``np.bincount`` does)."""
    counts = np.zeros(n + 1, np.int64)
    sx = np.zeros(n + 1)
    sy = np.zeros(n + 1)
    for i in range(lab.shape[0]):
        k = lab[i]
        counts[k] += 1
        sx[k] += np.float64(pts[i, 0])
        sy[k] += np.float64(pts[i, 1])
    return counts, sx, sy
