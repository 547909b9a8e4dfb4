"""Point-cloud input: read and validate sequences of frames (metres, Z up).

``open_sequence(path, scale=...)`` opens a packed ``.npz`` (``npz``; ``save_npz`` writes it),
a folder of per-frame files with an optional ``sequence.json`` (``folder``), or one per-frame
file; ``read_points`` reads one ``.ply`` / ``.pcd`` / ``.xyz`` / ``.npy`` file (``formats``).
A ``Sequence`` reads frames lazily and validates each (``checks``: non-finite rows dropped,
units checked).  Every problem is an ``engine.errors.InputError`` whose ``str`` is one line
naming the file (and frame).  Needs numpy only; ``plyfile`` only for ``.ply``.
"""

from ..errors import InputError
from .checks import (
    MAX_CENTRE,
    MAX_SPAN,
    MIN_SPAN,
    MIN_SPAN_POINTS,
    UnitError,
    check_units,
    validate_points,
)
from .folder import SIDECAR
from .formats import CLOUD_EXTS, read_points
from .lzf import lzf_decompress
from .npz import save_npz
from .opener import open_sequence
from .ply import MissingPlyfile
from .sequence import OPEN_CHECK_FRAMES, Frame, Sequence

__all__ = [
    "CLOUD_EXTS", "MAX_CENTRE", "MAX_SPAN", "MIN_SPAN", "MIN_SPAN_POINTS", "OPEN_CHECK_FRAMES",
    "SIDECAR", "Frame", "InputError", "MissingPlyfile", "Sequence", "UnitError", "check_units",
    "lzf_decompress", "open_sequence", "read_points", "save_npz", "validate_points",
]
