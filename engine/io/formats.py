"""One per-frame file by its extension: ``.ply``, ``.pcd``, ``.xyz`` or ``.npy`` (any case).

``read_points(path)`` gives float32 (N,3), unscaled and unvalidated; ``read_raw`` the same
coordinates in the file's own dtype (what ``Sequence`` validates before converting).
Not detected: a text file cut at a line end or inside its last number, and integer
coordinates in the wrong byte order (float ones are caught).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import InputError
from .npy import read_npy
from .pcd import read_pcd
from .ply import read_ply
from .xyz import read_xyz

CLOUD_EXTS = (".ply", ".pcd", ".xyz", ".npy")
READERS = {".ply": read_ply, ".pcd": read_pcd, ".xyz": read_xyz, ".npy": read_npy}


def read_points(path: str | os.PathLike) -> np.ndarray:
    """The points of one per-frame file as float32 (N,3), unscaled and unvalidated.

    Non-finite rows are kept (``Sequence.read`` drops them); N may be 0.  Format problems
    (unreadable, truncated, malformed, no x/y/z) raise ``InputError`` naming the file.
    """
    path = Path(path)
    ext = path.suffix.lower()
    reader = READERS.get(ext)
    if reader is None:
        raise InputError(str(path), f"unsupported file type {path.suffix!r}; expected one of {CLOUD_EXTS}")
    with np.errstate(over="ignore", invalid="ignore"):
        return np.ascontiguousarray(reader(path), dtype=np.float32)


def read_raw(path: Path) -> np.ndarray:
    """A per-frame file's (N,3) coordinates in the file's own dtype (checked before float32)."""
    reader = READERS.get(path.suffix.lower())
    if reader is None:
        raise InputError(str(path), f"unsupported file type {path.suffix!r}; expected one of {CLOUD_EXTS}")
    return reader(path)
