"""XYZ reader: text, whitespace or comma separated; the first three columns, ``#`` comments."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from .common import parse_columns, read_bytes


def read_xyz(path: Path) -> np.ndarray:
    """The first three columns as float64 (N,3)."""
    src = str(path)
    blob = read_bytes(path)
    try:
        text = blob.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(src, f"not a text XYZ file (undecodable byte at offset {exc.start})") from None
    if "\x00" in text:
        raise InputError(src, "not a text XYZ file (contains NUL bytes)")
    return parse_columns(text, src, (0, 1, 2), commas=True)

