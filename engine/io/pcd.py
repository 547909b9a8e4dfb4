"""PCD reader: ``DATA ascii``, ``binary`` and ``binary_compressed`` (PCL's LZF column layout).

``read_pcd(path)`` returns the x/y/z fields as (N,3) in the file's dtype; any header, size or
data problem raises a one-line ``InputError`` naming the file.  Other fields are skipped.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from ..errors import InputError
from .common import looks_byteswapped, one_line, parse_columns, read_bytes
from .lzf import lzf_decompress

_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4",
              ("I", 8): "i8", ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}


def read_pcd(path: Path) -> np.ndarray:
    """The x/y/z fields as (N,3) in the file's dtype (float64 for ascii)."""
    src = str(path)
    blob = read_bytes(path)
    header: dict[str, list[str]] = {}
    pos = 0
    data_kind = None
    lineno = 0
    while pos < len(blob):
        end = blob.find(b"\n", pos)
        if end < 0:
            raise InputError(src, "truncated PCD: header ends before its DATA line")
        lineno += 1
        line = blob[pos:end]
        pos = end + 1
        try:
            text = line.decode("ascii").strip()
        except UnicodeDecodeError:
            raise InputError(src, f"malformed PCD: header line {lineno} is not ASCII") from None
        if not text or text.startswith("#"):
            continue
        key, *vals = text.split()
        key = key.upper()
        if key == "DATA":
            data_kind = vals[0].lower() if vals else ""
            break
        header[key] = vals
    if data_kind is None:
        raise InputError(src, "malformed PCD: no DATA line in the header")
    if data_kind not in ("ascii", "binary", "binary_compressed"):
        raise InputError(src, f"malformed PCD: unknown DATA kind {data_kind!r}")
    fields = header.get("FIELDS")
    if not fields:
        raise InputError(src, "malformed PCD: header lacks FIELDS")
    missing = [a for a in "xyz" if a not in fields]
    if missing:
        raise InputError(src, f"PCD has no field {missing} (fields {fields})")
    nf = len(fields)
    try:
        sizes = [int(s) for s in header.get("SIZE", [])]
        types = [t.upper() for t in header.get("TYPE", [])]
        counts = [int(c) for c in header.get("COUNT", ["1"] * nf)]
        if "POINTS" in header:
            npts = int(header["POINTS"][0])
        else:
            npts = int(header["WIDTH"][0]) * int(header.get("HEIGHT", ["1"])[0])
    except (ValueError, IndexError, KeyError):
        raise InputError(src, "malformed PCD: SIZE/COUNT/POINTS/WIDTH are not integers") from None
    if not (len(sizes) == len(types) == len(counts) == nf):
        raise InputError(src, "malformed PCD: FIELDS, SIZE, TYPE and COUNT differ in length")
    if npts < 0 or any(c < 1 for c in counts):
        raise InputError(src, "malformed PCD: negative POINTS or COUNT below 1")
    try:
        codes = [_PCD_TYPES[(t, s)] for t, s in zip(types, sizes)]
    except KeyError:
        raise InputError(src, f"malformed PCD: unknown TYPE/SIZE {list(zip(types, sizes))}") from None
    # Unnamed-field collisions (PCL writes '_' padding fields) must not break the dtype.
    names = [f if f in "xyz" else f"f{i}_{f}" for i, f in enumerate(fields)]
    if len(set(names)) != nf:
        raise InputError(src, "malformed PCD: a field is named twice")
    if any(k != 1 for f, k in zip(fields, counts) if f in "xyz"):
        raise InputError(src, "PCD x/y/z fields must have COUNT 1")
    if data_kind == "binary_compressed":
        return _pcd_compressed(blob, pos, src, fields, sizes, counts, codes, npts)
    if data_kind == "binary":
        row = sum(s * k for s, k in zip(sizes, counts))  # Python ints: no overflow
        need = npts * row
        have = len(blob) - pos
        if have < need:
            raise InputError(
                src, f"truncated PCD: {npts} points need {need} bytes of binary data, file has {have}"
            )
        try:
            dtype = np.dtype([(n, "<" + c, (k,)) if k > 1 else (n, "<" + c)
                              for n, c, k in zip(names, codes, counts)])
        except ValueError as exc:
            raise InputError(src, f"malformed PCD: {one_line(exc)}") from None
        rec = np.frombuffer(blob, dtype=dtype, count=npts, offset=pos)
        cols = [rec[a] for a in "xyz"]
        if looks_byteswapped(cols):
            raise InputError(
                src, "PCD binary coordinates only make sense byte-swapped: the data is big-endian "
                "(PCD binary is little-endian)"
            )
        return np.stack(cols, axis=1)
    # ascii: one row per point; columns expand COUNT > 1 fields.
    col = 0
    where = {}
    for f, k in zip(fields, counts):
        if f in "xyz":
            where[f] = col
        col += k
    body = blob[pos:].decode("ascii", errors="replace")
    pts = parse_columns(body, src, (where["x"], where["y"], where["z"]), line0=lineno, ncols=col)
    if len(pts) != npts:
        raise InputError(src, f"truncated or malformed PCD: header says {npts} points, found {len(pts)}")
    return pts


def _pcd_compressed(blob: bytes, pos: int, src: str, fields: list[str], sizes: list[int],
                    counts: list[int], codes: list[str], npts: int) -> np.ndarray:
    """PCL's ``DATA binary_compressed``: uint32 compressed and raw sizes, then LZF data
    holding each field's column in turn (x x x ... y y y ...); fields named ``_`` (padding)
    are not stored."""
    if len(blob) - pos < 8:
        raise InputError(src, "truncated PCD: binary_compressed data lacks its size words")
    csize, usize = struct.unpack_from("<II", blob, pos)
    stored = [(f, s, k, c) for f, s, k, c in zip(fields, sizes, counts, codes) if f != "_"]
    need = npts * sum(s * k for _, s, k, _ in stored)
    if usize != need:
        raise InputError(src, f"malformed PCD: binary_compressed says {usize} bytes uncompressed, "
                              f"{npts} points of these fields need {need}")
    data = blob[pos + 8:pos + 8 + csize]
    if len(data) < csize:
        raise InputError(src, f"truncated PCD: {csize} bytes of compressed data declared, "
                              f"file has {len(data)}")
    try:
        raw = lzf_decompress(data, usize)
    except ValueError as exc:
        raise InputError(src, f"corrupt PCD binary_compressed data: {exc}") from None
    cols = {}
    at = 0
    for f, s, k, c in stored:
        if f in "xyz":
            cols[f] = np.frombuffer(raw, dtype="<" + c, count=npts, offset=at)
        at += npts * s * k
    out = np.stack([cols[a] for a in "xyz"], axis=1)
    if looks_byteswapped([out[:, 0], out[:, 1], out[:, 2]]):
        raise InputError(src, "PCD coordinates only make sense byte-swapped: the data is "
                              "big-endian (PCD binary is little-endian)")
    return out
