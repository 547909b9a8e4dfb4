"""``open_sequence``: a packed ``.npz``, a folder of per-frame files, or one per-frame file.

File-level problems raise a one-line ``InputError`` naming the file; a wrong unit in the
first readable frame raises its ``UnitError`` at once.  ``scale`` (0.001 for millimetres)
multiplies every coordinate and the viewpoints; it must be positive and finite.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import InputError
from .common import DEPTH_FOLDER
from .folder import numbers_in, open_folder
from .formats import CLOUD_EXTS, read_raw
from .npz import open_npz
from .sequence import Sequence, check_first_frame


def open_sequence(path: str | os.PathLike, *, scale: float = 1.0) -> Sequence:
    """An ``.npz`` packed sequence, a folder of per-frame files, or one per-frame file.

    File-level problems (missing, malformed, inconsistent offsets, wrong unit in the first
    readable frame, ...) raise ``InputError`` naming the file.  ``scale`` must be a positive
    finite number (else ``ValueError``).
    """
    if isinstance(scale, bool) or not np.isfinite(scale) or not scale > 0:
        raise ValueError(f"scale must be a positive finite number, got {scale!r}")
    scale = float(scale)
    p = Path(path)
    if p.is_dir():
        seq = open_folder(p, scale)
    elif not p.exists():
        raise InputError(str(p), "no such file or folder")
    elif p.suffix.lower() == ".npz":
        seq = open_npz(p, scale)
    elif p.suffix.lower() in CLOUD_EXTS:
        numbers = numbers_in(p.name)
        seq = Sequence(
            str(p), np.array([numbers[-1] if numbers else 0]), lambda i: read_raw(p),
            scale=scale, sources=[str(p)], kind="file",
        )
    else:
        hint = (f" (CMU Panoptic's depth frames are .mat: {DEPTH_FOLDER})"
                if p.suffix.lower() == ".mat" else "")
        raise InputError(
            str(p), f"unsupported input {p.suffix!r}: expected .npz, a folder, or one of "
            f"{CLOUD_EXTS}{hint}"
        )
    check_first_frame(seq)
    return seq
