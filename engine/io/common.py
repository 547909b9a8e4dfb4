"""Helpers the per-frame readers share: reading a file's bytes, one-line exception text,
spotting byte-swapped float data, parsing numeric text columns with line-exact errors, and
the hint a depth image given as a cloud gets (``DEPTH_FOLDER``)."""

from __future__ import annotations

import io
import warnings
from pathlib import Path

import numpy as np

from ..errors import InputError

# Where a depth frame goes instead of a cloud input: the hint of every message that finds one.
DEPTH_FOLDER = ("a depth frame goes, as a 16-bit PNG or a 2-D .npy, in a folder with an "
                "intrinsics.json: docs/inputs.md, \"Depth cameras in a room\"")


def read_bytes(path: Path) -> bytes:
    """The whole file; a missing file, a folder or a read error is an ``InputError``."""
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise InputError(str(path), "no such file") from None
    except IsADirectoryError:
        raise InputError(str(path), "is a folder, expected a file") from None
    except OSError as exc:
        raise InputError(str(path), f"cannot read: {exc.strerror or exc}") from None


def looks_byteswapped(cols: list[np.ndarray]) -> bool:
    """Float coordinates that are garbage as read but plausible byte-swapped."""

    def bad_fraction(v: np.ndarray) -> float:
        with np.errstate(over="ignore", invalid="ignore"):
            a = np.abs(v.astype(np.float64))
            bad = ~np.isfinite(a) | (a > 1e5) | ((a > 0) & (a < 1e-20))
        return float(bad.mean())

    if not cols or not all(c.dtype.kind == "f" for c in cols) or len(cols[0]) == 0:
        return False
    as_read = max(bad_fraction(c) for c in cols)
    swapped = max(bad_fraction(c.byteswap()) for c in cols)
    return as_read > 0.5 and swapped < 0.05


def one_line(exc: BaseException) -> str:
    """An exception's text on one line (its type name when it has none)."""
    return " ".join(str(exc).split()) or type(exc).__name__


def parse_columns(
    text: str, src: str, usecols: tuple[int, int, int], *, line0: int = 0, ncols: int | None = None,
    commas: bool = False,
) -> np.ndarray:
    """Numbers in columns ``usecols`` of each non-blank, non-comment line, as float64 (N,3)."""
    body = text.replace(",", " ") if commas else text
    need = max(usecols) + 1 if ncols is None else ncols
    arr = None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "input contained no data": empty is handled later
            # With ncols (PCD), read every column so loadtxt itself insists on ncols per row.
            arr = np.loadtxt(io.StringIO(body), dtype=np.float64, comments="#",
                             usecols=None if ncols else usecols, ndmin=2)
        if ncols is None:
            return arr.reshape(-1, 3)
        if arr.size == 0:
            return np.empty((0, 3))
        if arr.shape[1] == ncols:
            return arr[:, list(usecols)]
    except ValueError:
        pass
    # Slow path: find the first bad line for the message (or check column counts exactly).
    for k, line in enumerate(body.splitlines(), start=line0 + 1):
        words = line.split("#", 1)[0].split()
        if not words:
            continue
        if len(words) < need or (ncols is not None and len(words) != ncols):
            raise InputError(src, f"line {k}: expected {need} columns, found {len(words)} (truncated or malformed?)")
        for w in (words[c] for c in usecols):
            try:
                float(w)
            except ValueError:
                raise InputError(src, f"line {k}: {w[:30]!r} is not a number") from None
    raise InputError(src, "malformed numbers (no single bad line found)")

