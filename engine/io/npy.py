"""NPY reader and the ``.npy`` header check the npz reader shares.

``npy_header`` reads a stream's shape, order and dtype with ``numpy.lib.format`` and refuses
object dtypes before anything is unpickled.  ``read_npy`` accepts (N,3..MAX_COLUMNS) int/float
arrays or structured arrays with ``x``/``y``/``z`` fields; a wider 2-D array is a depth image
(ITOP's are 240 x 320), refused with where depth images go; truncation is a one-line
``InputError``.
"""

from __future__ import annotations

import struct
import tokenize
import warnings
from pathlib import Path

import numpy as np

from ..errors import InputError
from .common import DEPTH_FOLDER, one_line

# A cloud's columns: x, y, z, then colours, normals, intensity and the like.  A 2-D array any
# wider is an image (a depth frame), not points.
MAX_COLUMNS = 16


def npy_header(fh, src: str) -> tuple[tuple[int, ...], bool, np.dtype]:
    """Shape, fortran order and dtype of the .npy stream at ``fh``; refuses object dtypes."""
    fmt = np.lib.format
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # numpy warns on "Python 2" or odd headers
            version = fmt.read_magic(fh)
            if version == (1, 0):
                shape, fortran, dtype = fmt.read_array_header_1_0(fh)
            elif version == (2, 0):
                shape, fortran, dtype = fmt.read_array_header_2_0(fh)
            else:
                raise ValueError(f"unsupported .npy format version {version}")
    # numpy parses the header with tokenize and ast.literal_eval: garbage can raise any of these.
    except (ValueError, EOFError, OSError, SyntaxError, TypeError, KeyError, IndexError,
            struct.error, tokenize.TokenError, MemoryError, RecursionError) as exc:
        raise InputError(src, f"not a valid .npy array: {one_line(exc)}") from None
    if dtype.hasobject:
        raise InputError(src, "holds an object array; refusing to unpickle it (save numbers)")
    return shape, fortran, dtype


def coords_from_array(arr: np.ndarray, src: str, what: str = "array") -> np.ndarray:
    """(N,3) coordinates from an (N,≥3) numeric or an x/y/z structured array."""
    if arr.dtype.names:
        if not all(a in arr.dtype.names for a in "xyz") or arr.ndim != 1:
            raise InputError(src, f"structured {what} needs 1-D fields x, y, z (has {arr.dtype.names})")
        cols = [arr[a] for a in "xyz"]
        if any(c.dtype.kind not in "fiu" or c.ndim != 1 for c in cols):
            raise InputError(src, f"{what} fields x, y, z must be plain numbers")
        return np.stack(cols, axis=1) if len(arr) else np.empty((0, 3))
    if arr.dtype.kind not in "fiu":
        raise InputError(src, f"{what} has dtype {arr.dtype}, expected integers or floats")
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise InputError(src, f"{what} has shape {arr.shape}, expected (N, 3)")
    if arr.shape[1] > MAX_COLUMNS:
        raise InputError(src, f"{what} has shape {arr.shape}: a depth image, not an (N, 3) "
                         f"cloud? {DEPTH_FOLDER}")
    return arr[:, :3]


def read_npy(path: Path) -> np.ndarray:
    """The coordinates of one ``.npy`` as (N,3) in the file's dtype, without unpickling."""
    return coords_from_array(read_array(path), str(path))


def read_array(path: Path) -> np.ndarray:
    """The numeric array of one ``.npy`` (read-only), without unpickling; a file that is
    not one, or is truncated, is an ``InputError`` naming the problem."""
    src = str(path)
    try:
        fh = open(path, "rb")
    except FileNotFoundError:
        raise InputError(src, "no such file") from None
    except IsADirectoryError:
        raise InputError(src, "is a folder, expected a file") from None
    except OSError as exc:
        raise InputError(src, f"cannot read: {exc.strerror or exc}") from None
    with fh:
        shape, fortran, dtype = npy_header(fh, src)
        count = 1
        for s in shape:
            count *= int(s)
        need = count * dtype.itemsize
        data = fh.read(need + 1) if need < (1 << 34) else b""
        if len(data) < need:
            raise InputError(
                src, f"truncated .npy: shape {shape} needs {need} bytes of data, file has {len(data)}"
            )
    return np.frombuffer(data, dtype=dtype, count=count).reshape(shape, order="F" if fortran else "C")

