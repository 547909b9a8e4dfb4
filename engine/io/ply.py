"""PLY reader via ``plyfile``: ascii and binary either endian, ``vertex`` x/y/z of any number type.

``read_ply(path)`` returns (N,3) in the file's dtype; other properties and elements are
ignored.  ``plyfile`` is optional (Blender's own Python lacks it): without it this module
still imports and ``read_ply`` raises ``MissingPlyfile``, a one-line ``InputError`` saying
how to install it.  Any other import failure of ``plyfile`` is a real error and raises.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np

from ..errors import InputError
from .common import looks_byteswapped, one_line

try:
    import plyfile
except ModuleNotFoundError as exc:
    if exc.name != "plyfile":
        raise
    plyfile = None


class MissingPlyfile(InputError):
    """A ``.ply`` file read in a Python without the ``plyfile`` package."""


def _data_past_elements(path: Path, ply) -> str | None:
    """What the file holds after the elements its header declares ("N bytes", "N lines"),
    or None; None too where that cannot be told cheaply (list properties: faces)."""
    if any(isinstance(p, plyfile.PlyListProperty) for el in ply.elements for p in el.properties):
        return None
    with open(path, "rb") as fh:  # plyfile may have closed the stream it read
        head = fh.read(1 << 16)
        end = head.find(b"end_header")
        if end < 0:
            return None
        start = end + len(b"end_header")
        start += 2 if head[start:start + 2] == b"\r\n" else 1
        if ply.text:
            rows = sum(el.count for el in ply.elements)
            fh.seek(start)
            lines = sum(1 for line in fh if line.strip())
            return f"{lines - rows} lines" if lines > rows else None
        size = os.fstat(fh.fileno()).st_size
    need = start + sum(el.count * el.dtype(ply.byte_order).itemsize for el in ply.elements)
    return f"{size - need} bytes" if size > need else None


def read_ply(path: Path) -> np.ndarray:
    """The ``vertex`` element's x/y/z as (N,3) in the file's dtype."""
    src = str(path)
    if plyfile is None:
        raise MissingPlyfile(
            src, "reading .ply needs the 'plyfile' package in this Python; install it with "
            "pip install plyfile (or convert the sequence to .npz)"
        )
    try:
        with open(path, "rb") as fh:
            ply = plyfile.PlyData.read(fh)
            if "vertex" not in ply:
                raise InputError(src, "PLY has no 'vertex' element")
            vert = ply["vertex"]
            names = [p.name for p in vert.properties]
            missing = [a for a in "xyz" if a not in names]
            if missing:
                raise InputError(src, f"PLY vertex element lacks property {missing} (has {names})")
            cols = []
            for a in "xyz":
                prop = vert.ply_property(a)
                if isinstance(prop, plyfile.PlyListProperty):
                    raise InputError(src, f"PLY vertex property {a!r} is a list, expected a number")
                cols.append(np.array(vert.data[a]))  # copy out of the memory map
            text = ply.text
            order = ply.byte_order
            extra = _data_past_elements(path, ply)
            if extra:
                raise InputError(src, f"PLY header declares {vert.count} vertices but the "
                                 f"file holds {extra} more after its elements (a wrong count "
                                 "in the header?)")
    except InputError:
        raise
    except FileNotFoundError:
        raise InputError(src, "no such file") from None
    except IsADirectoryError:
        raise InputError(src, "is a folder, expected a file") from None
    except plyfile.PlyParseError as exc:
        raise InputError(src, f"malformed or truncated PLY: {one_line(exc)}") from None
    except UnicodeDecodeError:
        raise InputError(src, "malformed PLY: header is not ASCII text") from None
    except (ValueError, TypeError, struct.error, EOFError) as exc:
        raise InputError(src, f"malformed PLY: {one_line(exc)}") from None
    except MemoryError:
        raise InputError(src, "PLY header declares more data than memory can hold") from None
    except OSError as exc:
        raise InputError(src, f"cannot read: {exc.strerror or exc}") from None
    if not text and looks_byteswapped(cols):
        said = {"<": "binary_little_endian", ">": "binary_big_endian"}.get(order, order)
        raise InputError(
            src,
            f"PLY header says {said} but the coordinates only make sense byte-swapped: "
            "the data is in the other byte order (fix the header's format line)",
        )
    return np.stack(cols, axis=1) if cols[0].size else np.empty((0, 3))
