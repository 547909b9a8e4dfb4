"""Small point-cloud sequences for the add-on's tests (model surface at a known motion).

Made on the fly from ``tests/support/synthetic.py`` so the add-on tests do not depend on the sample
scenes being generated first.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from engine import io
from engine.fitting import model
from tests.support import synthetic


def make_sequence(path: str | Path, n_frames: int = 8, n_points: int = 600, *, first: int = 1,
                  fps: float = 25.0, seed: int = 0) -> np.ndarray:
    """Write a packed .npz of a waving motion seen from ``synthetic.VIEW``; returns the
    truth params (F, 24).  Frame numbers start at ``first``."""
    poses = synthetic.wave_sequence(n_frames, seed=seed)
    subject = model.Subject()
    clouds = [synthetic.sample_surface(p, subject, n_points, seed=seed + i, noise=0.003,
                                       viewpoint=synthetic.VIEW)
              for i, p in enumerate(poses)]
    io.save_npz(path, clouds, frames=range(first, first + n_frames), fps=fps,
                viewpoints=synthetic.VIEW[None, :])
    return poses
