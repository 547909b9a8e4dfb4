"""The frames a calibration reads: the stretch, the usable frames, and the choice among them.

``load_frames`` reads and prepares frames (``engine.fitting.cost.prepare_frame``) with a
fixed random subset of each one's points for the data residual; ``farthest_frames`` picks
varied poses by farthest-point selection.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..errors import InputError
from ..fitting import cost
from ..fitting.frames import select
from ..io.sequence import leading_count
from .settings import CalibrationSettings


@dataclass
class Frame:
    number: int
    index: int
    points: np.ndarray        # (N,3) float32 as read
    fd: object                # engine.fitting.cost.FrameData
    tree: cKDTree             # of fd's prepared points
    sub: np.ndarray           # (n, 3) float64 points used by the data residual


def stretch(seq, frames: tuple[int | None, int | None] | None, seconds: float) -> list[int]:
    """Positions of the frames to calibrate from: ``frames`` (numbers, B exclusive) or the
    first ``seconds`` of the sequence by its frame numbers (at 30 per second if its rate is
    unknown)."""
    if frames is not None:  # the fit's own --frames rule
        return select(seq, frames, seq.source)
    return list(range(leading_count(seq.frames, seconds, seq.fps)))


def spread_pick(positions: list[int], k: int) -> list[int]:
    """At most ``k`` of ``positions``, evenly spread, first and last included."""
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


def read_usable(seq, i: int, s: CalibrationSettings, report: Callable[[str], None]):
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


def load_frames(seq, positions: list[int], s: CalibrationSettings, viewpoints,
                report: Callable[[str], None]) -> list[Frame]:
    """The usable frames among ``positions``, prepared for the joint fit."""
    out = []
    for i in positions:
        fr = read_usable(seq, i, s, report)
        if fr is None:
            continue
        fd = cost.prepare_frame(fr.points, viewpoints, max_points=s.max_points,
                                seed=s.seed + i)
        pts = fd.points.astype(np.float64)
        rng = np.random.default_rng([s.seed, i, 7])
        pick = rng.choice(pts.shape[0], size=s.points, replace=pts.shape[0] < s.points)
        out.append(Frame(int(fr.number), int(i), fr.points, fd, cKDTree(pts), pts[np.sort(pick)]))
    return out
