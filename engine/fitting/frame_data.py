"""One frame's cloud prepared for the cost: downsampled float32 points and depth buffers.

``prepare_frame`` validates and downsamples the cloud (seeded, deterministic) and builds,
per sensor, a pinhole depth buffer looking at the centroid: pixels of twice the cloud's
median point spacing, each holding the nearest point's depth, empty pixels filled from
their 3x3 neighbours (``EMPTY`` where still empty).  The model->data term reads these.
Kernels (exact: no fastmath): ``_columns`` (the cloud's arrays and bounds),
``_nn_distances`` (every point's nearest other point, on a grid), ``_depth_image``
(projection) and ``_splat`` (the buffer's min-scatter and fill); references in
``tests/support/naive.py`` (``columns``, ``nn_distances``, ``splat``).
Sensors are ``viewpoints`` (C,3) when given, else one virtual sensor
(:func:`virtual_viewpoint`), deterministic for a given cloud.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np
from numba import njit
from scipy.spatial import cKDTree

from .jit import EXACT

EMPTY = np.float32(-1.0)  # an empty depth-buffer pixel (real depths are > 0)
VIRTUAL_DISTANCE = 2.5  # metres from the centroid to the virtual sensor
MAX_IMAGE = 256  # depth buffers are at most this many pixels a side
NN_CELL = 0.7  # ``_nn_distances``' cell, in mean spacings (speed only: the same distances)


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
    spacing: median nearest-neighbour distance of the prepared cloud (metres; ``spacing_of``).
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

    def thinned(self, max_points: int) -> FrameData:
        """The same frame with at most ``max_points`` of its points: every k-th point in
        input order (k the smallest that fits), the depth buffers unchanged.  Returns
        ``self`` when it already fits; ``max_points`` 0 means all points."""
        n = self.n
        if max_points <= 0 or n <= max_points:
            return self
        k = -(-n // max_points)
        out = copy.copy(self)  # the same frame but its points (dataclasses.replace is slow)
        out.px = np.ascontiguousarray(self.px[::k])
        out.py = np.ascontiguousarray(self.py[::k])
        out.pz = np.ascontiguousarray(self.pz[::k])
        return out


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


def check_frame(frame: object) -> FrameData:
    """``frame`` itself if it is a usable FrameData, else ValueError naming the problem."""
    if not isinstance(frame, FrameData):
        raise ValueError(f"frame must be a FrameData from prepare_frame(); got {type(frame).__name__}")
    for name in ("px", "py", "pz"):
        a = getattr(frame, name)
        if not (isinstance(a, np.ndarray) and a.dtype == np.float32 and a.ndim == 1
                and a.flags.c_contiguous and a.shape[0] == frame.px.shape[0] and a.shape[0] > 0):
            raise ValueError(f"frame.{name} must be a non-empty C-contiguous float32 (N,) array")
    return frame


@njit(**EXACT)
def _columns(points):
    """(points as float64 (N,3), x, y, z float32 (N,), mean (3,), min (3,), max (3,)) of
    ``points`` (N,3) float32/float64, N >= 1: the numbers of ``astype``, ``mean(axis=0)``
    (a running sum, as numpy reduces that axis), ``min`` / ``max(axis=0)``."""
    n = points.shape[0]
    pts = np.empty((n, 3))
    cols = np.empty((3, n), np.float32)
    total = np.zeros(3)
    lo = np.empty(3)
    hi = np.empty(3)
    for c in range(3):
        lo[c] = hi[c] = np.float64(points[0, c])
    for i in range(n):
        for c in range(3):
            v = np.float64(points[i, c])
            pts[i, c] = v
            cols[c, i] = np.float32(points[i, c])
            total[c] += v
            lo[c] = min(lo[c], v)
            hi[c] = max(hi[c], v)
    return pts, cols[0].copy(), cols[1].copy(), cols[2].copy(), total / n, lo, hi


@njit(**EXACT)
def _nn_distances(pts, out):
    """out[i] = distance from point i to its nearest other point (0 for a duplicate, inf
    for a lone point); pts (N,3) float64.  A grid over the two largest extents, cells of
    about ``NN_CELL`` times the mean spacing of N points over that rectangle (at most
    8N + 64 cells); each point scans the block of cells around its own, one ring wider at
    a time, until no point outside the block can be nearer than the best found (the
    distance to the block's nearest wall).  Squared distances are summed along the axis
    of largest extent first, then the next two in turn."""
    n = pts.shape[0]
    if n < 2:
        out[:] = np.inf
        return
    lo = np.empty(3)
    ext = np.empty(3)
    for c in range(3):
        lo[c] = pts[:, c].min()
        ext[c] = pts[:, c].max() - lo[c]
    ax = 0
    for c in range(1, 3):
        if ext[c] > ext[ax]:
            ax = c
    o1 = (ax + 1) % 3
    o2 = (ax + 2) % 3
    ga, gb = (ax, o1) if ext[o1] >= ext[o2] else (ax, o2)  # the grid's axes
    if ext[ga] == 0.0:  # every point the same
        out[:] = 0.0
        return
    h = max(NN_CELL * np.sqrt(ext[ga] * ext[gb] / n), ext[ga] / n)
    while True:
        na = int(ext[ga] / h) + 1
        nb = int(ext[gb] / h) + 1
        if na * nb <= 8 * n + 64:
            break
        h *= 1.25
    ca = np.empty(n, np.int64)
    cb = np.empty(n, np.int64)
    start = np.zeros(na * nb + 1, np.int64)  # cell k's points: start[k]:start[k + 1]
    for i in range(n):
        ca[i] = min(int((pts[i, ga] - lo[ga]) / h), na - 1)
        cb[i] = min(int((pts[i, gb] - lo[gb]) / h), nb - 1)
        start[cb[i] * na + ca[i] + 1] += 1
    for k in range(na * nb):
        start[k + 1] += start[k]
    fill = start[:-1].copy()
    idx = np.empty(n, np.int64)
    s = np.empty((n, 3))  # by cell, row by row: a row of a block is one run of points
    for i in range(n):
        k = cb[i] * na + ca[i]
        m = fill[k]
        fill[k] += 1
        idx[m] = i
        s[m, 0] = pts[i, ax]
        s[m, 1] = pts[i, o1]
        s[m, 2] = pts[i, o2]
    # far above the rounding of a point's cell, far below any spacing that matters
    margin = 1e-9 * (h + ext[ga] + abs(lo[ga]) + abs(lo[gb]))
    for m in range(n):
        i = idx[m]
        a = ca[i]
        b = cb[i]
        best = np.inf
        x0, y0, z0 = s[m, 0], s[m, 1], s[m, 2]
        s[m, 0] = np.inf  # the point itself scores inf: no test in the scan
        r = 1
        while True:
            a0 = max(a - r, 0)
            a1 = min(a + r, na - 1)
            for row in range(max(b - r, 0), min(b + r, nb - 1) + 1):
                for j in range(start[row * na + a0], start[row * na + a1 + 1]):
                    dx = s[j, 0] - x0
                    dy = s[j, 1] - y0
                    dz = s[j, 2] - z0
                    best = min(best, dx * dx + dy * dy + dz * dz)
            gap = np.inf  # to the block's nearest wall with cells beyond it
            if a - r > 0:
                gap = min(gap, pts[i, ga] - (lo[ga] + (a - r) * h))
            if a + r < na - 1:
                gap = min(gap, lo[ga] + (a + r + 1) * h - pts[i, ga])
            if b - r > 0:
                gap = min(gap, pts[i, gb] - (lo[gb] + (b - r) * h))
            if b + r < nb - 1:
                gap = min(gap, lo[gb] + (b + r + 1) * h - pts[i, gb])
            if gap == np.inf:
                break
            gap -= margin
            if gap > 0.0 and best <= gap * gap:
                break
            r += 1
        s[m, 0] = x0
        out[i] = np.sqrt(best)


def spacing_of(pts: np.ndarray) -> float:
    """Median nearest-neighbour distance of ``pts`` (N,3) (0 for fewer than 2 points)."""
    if pts.shape[0] < 2:
        return 0.0
    d = np.empty(pts.shape[0])
    _nn_distances(np.ascontiguousarray(pts, dtype=np.float64), d)
    n = d.shape[0]  # np.median's number: the mean of the middle one or two
    part = np.partition(d, [(n - 1) // 2, n // 2])
    return float((part[(n - 1) // 2] + part[n // 2]) / 2.0)


@njit(**EXACT)
def _splat(rows, cols, z, h, w):
    """Depth image (h, w) float32: each pixel the least z landing in it; an empty pixel
    takes the least among its 3x3 neighbours' own values; ``EMPTY`` where still empty."""
    buf = np.full((h, w), np.inf)
    for i in range(rows.shape[0]):
        if z[i] < buf[rows[i], cols[i]]:
            buf[rows[i], cols[i]] = z[i]
    depth = np.empty((h, w), np.float32)
    for r in range(h):
        for c in range(w):
            v = buf[r, c]
            if v == np.inf:
                for rr in range(max(r - 1, 0), min(r + 2, h)):
                    for cc in range(max(c - 1, 0), min(c + 2, w)):
                        v = min(v, buf[rr, cc])
            depth[r, c] = EMPTY if v == np.inf else np.float32(v)
    return depth


def _camera(origin: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Orthonormal pinhole axes (u right, v down, w forward) looking from origin at target."""
    w = target - origin
    norm = np.linalg.norm(w)
    if norm < 1e-6:
        raise ValueError(f"viewpoint {origin.tolist()} coincides with the cloud's centroid")
    w = w / norm
    up = (0.0, 0.0, 1.0) if abs(w[2]) < 0.95 else (0.0, 1.0, 0.0)
    u = np.array([w[1] * up[2] - w[2] * up[1], w[2] * up[0] - w[0] * up[2],
                  w[0] * up[1] - w[1] * up[0]])
    u /= np.sqrt(u @ u)
    v = np.array([w[1] * u[2] - w[2] * u[1], w[2] * u[0] - w[0] * u[2],
                  w[0] * u[1] - w[1] * u[0]])
    return np.stack([u, v, w])


@njit(**EXACT)
def _depth_image(pts, origin, axes, zc, pixel, max_image):
    """(focal f, u0, v0, depth (H,W) float32) of the points in front of a pinhole at
    ``origin`` with rows of ``axes`` = u, v, w; pixels of ``pixel`` metres at distance
    ``zc``, the image at most ``max_image`` a side; f 0 and no image if none is in front."""
    n = pts.shape[0]
    u = np.empty(n)
    v = np.empty(n)
    z = np.empty(n)
    m = 0
    for i in range(n):
        rx = pts[i, 0] - origin[0]
        ry = pts[i, 1] - origin[1]
        rz = pts[i, 2] - origin[2]
        zz = rx * axes[2, 0] + ry * axes[2, 1] + rz * axes[2, 2]
        if zz > 1e-3:
            u[m] = (rx * axes[0, 0] + ry * axes[0, 1] + rz * axes[0, 2]) / zz
            v[m] = (rx * axes[1, 0] + ry * axes[1, 1] + rz * axes[1, 2]) / zz
            z[m] = zz
            m += 1
    f = zc / pixel
    if m == 0:
        return 0.0, 0.0, 0.0, np.full((1, 1), EMPTY, np.float32)
    ulo = u[:m].min()
    vlo = v[:m].min()
    span = max(u[:m].max() - ulo, v[:m].max() - vlo)
    # Cap the image size: coarser pixels for a huge or very sparse cloud.
    f = min(f, (max_image - 5) / max(span, 1e-9))
    u0 = f * ulo - 2.0
    v0 = f * vlo - 2.0
    w = int(np.floor(f * (u[:m].max() - ulo))) + 5
    h = int(np.floor(f * (v[:m].max() - vlo))) + 5
    rows = np.empty(m, np.int64)
    cols = np.empty(m, np.int64)
    for i in range(m):
        cols[i] = int(np.floor(f * u[i] - u0))
        rows[i] = int(np.floor(f * v[i] - v0))
    return f, u0, v0, _splat(rows, cols, z[:m], h, w)


def _depth_buffer(pts: np.ndarray, origin: np.ndarray, centroid: np.ndarray, spacing: float):
    """One view's camera record (16,) and depth image (H,W) float32 (-1 = empty)."""
    axes = _camera(origin, centroid)
    zc = float(np.linalg.norm(centroid - origin))
    pixel = max(2.0 * spacing, 1e-3)  # 2x the NN spacing + one dilation bridges the gaps
    # Bridge sparse sampling: an empty pixel takes the nearest depth among its 3x3
    # neighbours (filled pixels keep their own value, so edges do not grow twice).
    f, u0, v0, depth = _depth_image(pts, np.ascontiguousarray(origin, np.float64),
                                    np.ascontiguousarray(axes), zc, pixel, MAX_IMAGE)
    rec = np.zeros(16)
    rec[:3] = origin
    rec[3:12] = axes.ravel()
    if f == 0.0:  # nothing in front of this sensor
        rec[12], rec[15] = zc / pixel, pixel
        return rec, depth
    rec[12], rec[13], rec[14], rec[15] = f, u0, v0, zc / f
    return rec, depth


def virtual_viewpoint(
    pts: np.ndarray, centroid: np.ndarray | None = None, *, neighbours: int = 192, probes: int = 150
) -> np.ndarray:
    """A sensor position for a cloud without one, (3,) float64; deterministic.

    Axis: a single sensor sees surfaces roughly face-on, so the dominant direction of the
    cloud's surface normals (principal eigenvector of sum n n^T over local-PCA normals of
    12 neighbours) is the viewing axis e (sign fixed: largest component positive).  This
    beats the least-variance axis of the points, which is wrong for a subject seen from
    the side.  Side: the visible surface of a body is convex towards the sensor; the depth
    along e around each of ~300 strided points, over about ``neighbours`` points' worth of
    area in the plane across e, is fitted with a quadratic ``s = c + b.x + x^T A x`` and
    the median of trace(A) votes: negative (bulging towards +e) puts the sensor at +e.
    Too small a ``neighbours`` lets sensor noise flip the vote.  The sensor goes 2.5 m out
    from the centroid.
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
    pts, px, py, pz, centroid, lo, hi = _columns(points)
    spacing = max(spacing_of(pts), 1e-3)
    sensors = viewpoints if viewpoints is not None else virtual_viewpoint(pts, centroid)[None]
    recs, bufs = zip(*(_depth_buffer(pts, o, centroid, spacing) for o in sensors))
    h = max(b.shape[0] for b in bufs)
    w = max(b.shape[1] for b in bufs)
    depth = np.full((len(bufs), h, w), EMPTY, np.float32)
    for i, b in enumerate(bufs):
        depth[i, : b.shape[0], : b.shape[1]] = b
    return FrameData(
        px=px,
        py=py,
        pz=pz,
        viewpoints=viewpoints,
        centroid=centroid,
        lo=lo,
        hi=hi,
        sensors=np.ascontiguousarray(sensors, dtype=np.float64),
        cams=np.ascontiguousarray(np.stack(recs), dtype=np.float64),
        depth=depth,
        spacing=spacing,
    )

