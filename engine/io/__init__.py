"""Point-cloud input: read and validate sequences of frames (metres, Z up).

What ``open_sequence(path, scale=...)`` accepts
-----------------------------------------------
``*.npz`` (packed sequence; ``save_npz`` writes it)
    ``points`` (M,3) numeric (float32 preferred), ``offsets`` (F+1,) integers with frame ``f``
    = ``points[offsets[f]:offsets[f+1]]``; optional ``frames`` (F,) strictly increasing
    integer frame numbers (default ``0..F-1``), ``fps`` (positive scalar), ``viewpoints``
    (C,3) or (3,) sensor positions.  Other members are ignored and never loaded.  Every member
    is read with ``allow_pickle=False``: an object array is refused, never unpickled.
    ``points`` is never loaded whole when the member is stored uncompressed (``np.savez``,
    ``save_npz``): each ``read`` reads only that frame's bytes from the file, so a 10,000-frame
    sequence costs memory for one frame, not for the sequence.  A compressed member
    (``np.savez_compressed``) cannot be sliced without inflating it, so it is loaded once
    (one copy of the points in memory, never two).
Folder
    Per-frame ``.ply`` / ``.pcd`` / ``.xyz`` / ``.npy`` files (one extension per folder; case
    does not matter; names starting with ``.`` are ignored, e.g. macOS ``._x.ply`` forks),
    ordered by the LAST number in each file name, which becomes the frame number (gaps are
    allowed: ``f_1, f_2, f_5`` are frames 1, 2, 5).  A file without a number, two files with
    the same number, or mixed extensions are file-level errors naming the files.
    Optional sidecar ``sequence.json`` in the folder: ``{"fps": 30, "viewpoints": [[x, y, z],
    ...]}`` (``"viewpoints"`` may also be one ``[x, y, z]``); unknown keys are an error, so a
    typo is not silently ignored.
One per-frame file
    A 1-frame sequence; its frame number is the last number in its name (0 if none).

Per-frame formats (``read_points``)
    PLY via ``plyfile``: ascii, binary little and big endian; the ``vertex`` element's
    ``x``/``y``/``z`` properties of any int or float type (other properties and elements, e.g.
    faces, are ignored).  PCD: ``DATA ascii``, ``binary`` and ``binary_compressed`` (PCL's
    LZF column layout, decompressed in pure Python).  XYZ: text, whitespace or comma
    separated, the first three columns used and extra ones ignored, ``#`` starts a comment.
    NPY: (N,≥3) int or float (first three columns), or a structured array with
    ``x``/``y``/``z`` fields.

``scale`` multiplies every coordinate and the viewpoints (0.001 for millimetres).

Validation of each frame (``Sequence.read``)
    Rows with a NaN/inf coordinate are dropped and the frame carries a note saying how many.
    A frame with no points, or with only non-finite points, raises ``InputError`` for that
    frame.  One point is returned (the tracker rejects too-few-point frames itself).
    Units: the frame's robust extent (1st..99th percentile per axis, so a few stray points do
    not trip it) must be at most ``MAX_SPAN`` m ("coordinates span 1834 m — is this in
    millimetres? pass --scale 0.001"), at least ``MIN_SPAN`` m when the frame has
    ``MIN_SPAN_POINTS`` or more points, and the cloud's centre within ``MAX_CENTRE`` m of the
    origin.  These raise ``UnitError`` (an ``InputError``) for the frame.  ``open_sequence``
    also checks the first readable frame (of the first few) and raises its ``UnitError`` at
    once, so a sequence in the wrong unit fails at the start with one line instead of
    skipping every frame.

Errors: every problem is an ``engine.errors.InputError`` whose ``str`` is one line naming the
file (and frame) and the problem.  What cannot be detected: a truncated text file cut exactly
at a line end or inside the last number (the remaining rows parse); a binary PLY/PCD whose data
is in the other byte order is detected only for float coordinates (as-read values are
mostly garbage while byte-swapped ones are plausible); integer coordinates in the wrong order
look like any other integers.
"""

from __future__ import annotations

import io as _stdio  # this module is engine.io; the standard one is _stdio
import json
import os
import re
import struct
import tempfile
import tokenize
import warnings
import zipfile
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import plyfile

from ..errors import InputError

CLOUD_EXTS = (".ply", ".pcd", ".xyz", ".npy")
SIDECAR = "sequence.json"
MAX_SPAN = 20.0  # metres: no upper body spans more; millimetres read as metres span ~2000
MIN_SPAN = 0.01  # metres: a person's cloud in kilometres would span ~0.002
MIN_SPAN_POINTS = 10  # below this a frame is too sparse to judge its size
MAX_CENTRE = 1000.0  # metres from the origin; float32 keeps ~0.1 mm there
OPEN_CHECK_FRAMES = 5  # frames open_sequence tries when looking for a first readable one


class UnitError(InputError):
    """A frame whose coordinates are implausible for a person in metres (wrong unit)."""


@dataclass
class Frame:
    """One validated frame: float32 (N,3) C-contiguous points, all finite, already scaled."""

    index: int  # 0-based position in the sequence
    number: int  # the sequence's frame number
    points: np.ndarray
    notes: list[str] = field(default_factory=list)


class Sequence:
    """Frames of one input, read lazily; ``read(i)`` validates frame ``i``.

    ``frames`` are the frame numbers (int64 (F,)), ``fps`` a float or None, ``viewpoints``
    (C,3) float64 sensor positions (scaled) or None.  Iterating yields, in order, a
    ``Frame`` for each good frame and the ``InputError`` instance (not raised) for each bad
    one, so a loop can report the bad frame and go on::

        for item in seq:
            if isinstance(item, InputError):
                report(item)      # str(item) names the file and frame
                continue
            fit(item.points)
    """

    def __init__(
        self,
        source: str,
        frames: np.ndarray,
        loader: Callable[[int], np.ndarray],
        *,
        fps: float | None = None,
        viewpoints: np.ndarray | None = None,
        scale: float = 1.0,
        sources: list[str] | None = None,
        kind: str = "npz",
    ):
        self.source = source
        self.frames = np.asarray(frames, dtype=np.int64)
        self.fps = fps
        self.viewpoints = viewpoints
        self.scale = scale
        self.kind = kind  # "npz" | "folder" | "file"
        self._loader = loader
        self._sources = sources
        self._checked: Frame | None = None  # the frame open_sequence validated, until read

    def __len__(self) -> int:
        return len(self.frames)

    def __repr__(self) -> str:
        return f"Sequence({self.source!r}, {len(self)} frames, kind={self.kind!r})"

    def source_of(self, index: int) -> str:
        """The file frame ``index`` comes from (the npz itself, or that frame's file)."""
        return self._sources[index] if self._sources is not None else self.source

    def index_of(self, number: int) -> int:
        """Position of frame number ``number``; ``KeyError`` if the sequence lacks it."""
        i = int(np.searchsorted(self.frames, number))
        if i < len(self.frames) and self.frames[i] == number:
            return i
        raise KeyError(f"{self.source}: no frame number {number}")

    def read(self, index: int) -> Frame:
        """Frame ``index`` (0-based; negative counts from the end), validated and scaled.

        Raises ``InputError(file, problem, frame=number)`` for an unreadable, truncated or
        malformed frame, one with no points, one whose points are all non-finite, and
        ``UnitError`` for implausible coordinates.  ``IndexError`` outside the sequence.
        """
        n = len(self.frames)
        if not -n <= index < n:
            raise IndexError(f"frame index {index} outside 0..{n - 1}")
        index = int(index) % n  # a plain int even when given a numpy integer
        if self._checked is not None and self._checked.index == index:
            frame, self._checked = self._checked, None  # read once at open: not twice
            return frame
        number = int(self.frames[index])
        src = self.source_of(index)
        try:
            raw = self._loader(index)
        except InputError as exc:
            if exc.frame is None:  # name the frame too
                raise type(exc)(exc.source, exc.problem, frame=number) from None
            raise
        points, notes = validate_points(raw, src, number, self.scale)
        return Frame(index=index, number=number, points=points, notes=notes)

    def __iter__(self) -> Iterator[Frame | InputError]:
        for i in range(len(self)):
            try:
                yield self.read(i)
            except InputError as exc:
                yield exc


# ----------------------------------------------------------------------------- validation


def validate_points(
    raw: np.ndarray, source: str, number: int | None, scale: float = 1.0
) -> tuple[np.ndarray, list[str]]:
    """Scale, drop non-finite rows, check units; float32 (N,3) C-contiguous and notes."""
    pts = np.asarray(raw)
    n = len(pts)
    if n == 0:
        raise InputError(source, "no points", frame=number)
    # float64 for the checks: float32 would turn 1e39 into inf and hide how big it was.
    # (Signalling NaNs and overflow raise FP flags on the way; they are handled below.)
    with np.errstate(invalid="ignore", over="ignore"):
        pts = pts.astype(np.float64, copy=False)
        if scale != 1.0:
            pts = pts * scale
    good = np.isfinite(pts).all(axis=1)
    notes = []
    kept = int(good.sum())
    if kept == 0:
        raise InputError(source, f"all {n} points are non-finite (NaN/inf)", frame=number)
    if kept < n:
        pts = pts[good]
        notes.append(f"dropped {n - kept} non-finite points")
    check_units(pts, source, number)
    with np.errstate(invalid="ignore", over="ignore"):
        out = np.ascontiguousarray(pts, dtype=np.float32)
    if not np.isfinite(out).all():  # finite in float64 but beyond float32's range
        raise UnitError(source, "coordinates exceed float32's range", frame=number)
    return out, notes


def _fmt(x: float) -> str:
    return f"{x:.3g}" if x < 1 else f"{x:.0f}" if x >= 100 else f"{x:.1f}"


def _plausible(lo: np.ndarray, hi: np.ndarray, n: int) -> bool:
    span = float((hi - lo).max())
    return (span <= MAX_SPAN and (n < MIN_SPAN_POINTS or span >= MIN_SPAN)
            and float(np.abs((lo + hi) / 2).max()) <= MAX_CENTRE)


def check_units(pts: np.ndarray, source: str, number: int | None) -> None:
    """Raise ``UnitError`` if finite (N,3) metres cannot be a person seen by a sensor."""
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    if _plausible(lo, hi, len(pts)):
        return  # the common case, without the cost of percentiles
    if len(pts) >= 3:  # judge by the 1st..99th percentile: a few stray points are not a unit
        lo, hi = np.percentile(pts, [1.0, 99.0], axis=0)
        if _plausible(lo, hi, len(pts)):
            return
    span = float((hi - lo).max())
    if span > MAX_SPAN:
        if span <= 300.0:
            hint = "is this in centimetres or millimetres? pass --scale 0.01 or --scale 0.001"
        elif span <= 20000.0:
            hint = "is this in millimetres? pass --scale 0.001"
        else:
            hint = "far too large for a person: wrong unit or corrupt data"
        raise UnitError(source, f"coordinates span {_fmt(span)} m — {hint}", frame=number)
    if len(pts) >= MIN_SPAN_POINTS and span < MIN_SPAN:
        raise UnitError(
            source,
            f"coordinates span only {span:.3g} m over {len(pts)} points — too small for a "
            "person in metres; wrong unit? (pass --scale, e.g. --scale 1000 for kilometres)",
            frame=number,
        )
    centre = float(np.abs((lo + hi) / 2).max())
    if centre > MAX_CENTRE:
        raise UnitError(
            source,
            f"cloud centre is {_fmt(centre)} m from the origin — expected sensor-frame "
            "coordinates within metres (wrong unit, or shift the cloud near the origin)",
            frame=number,
        )


# ----------------------------------------------------------------------------- per-frame formats


def read_points(path: str | os.PathLike) -> np.ndarray:
    """The points of one per-frame file as float32 (N,3), unscaled and unvalidated.

    Non-finite rows are kept (``Sequence.read`` drops them); N may be 0.  Format problems
    (unreadable, truncated, malformed, no x/y/z) raise ``InputError`` naming the file.
    """
    path = Path(path)
    ext = path.suffix.lower()
    reader = _READERS.get(ext)
    if reader is None:
        raise InputError(str(path), f"unsupported file type {path.suffix!r}; expected one of {CLOUD_EXTS}")
    with np.errstate(over="ignore", invalid="ignore"):
        return np.ascontiguousarray(reader(path), dtype=np.float32)


def _read_raw(path: Path) -> np.ndarray:
    """A per-frame file's (N,3) coordinates in the file's own dtype (checked before float32)."""
    reader = _READERS.get(path.suffix.lower())
    if reader is None:
        raise InputError(str(path), f"unsupported file type {path.suffix!r}; expected one of {CLOUD_EXTS}")
    return reader(path)


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise InputError(str(path), "no such file") from None
    except IsADirectoryError:
        raise InputError(str(path), "is a folder, expected a file") from None
    except OSError as exc:
        raise InputError(str(path), f"cannot read: {exc.strerror or exc}") from None


def _looks_byteswapped(cols: list[np.ndarray]) -> bool:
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


def _read_ply(path: Path) -> np.ndarray:
    src = str(path)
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
    except InputError:
        raise
    except FileNotFoundError:
        raise InputError(src, "no such file") from None
    except IsADirectoryError:
        raise InputError(src, "is a folder, expected a file") from None
    except plyfile.PlyParseError as exc:
        raise InputError(src, f"malformed or truncated PLY: {_one_line(exc)}") from None
    except UnicodeDecodeError:
        raise InputError(src, "malformed PLY: header is not ASCII text") from None
    except (ValueError, TypeError, struct.error, EOFError) as exc:
        raise InputError(src, f"malformed PLY: {_one_line(exc)}") from None
    except MemoryError:
        raise InputError(src, "PLY header declares more data than memory can hold") from None
    except OSError as exc:
        raise InputError(src, f"cannot read: {exc.strerror or exc}") from None
    if not text and _looks_byteswapped(cols):
        said = {"<": "binary_little_endian", ">": "binary_big_endian"}.get(order, order)
        raise InputError(
            src,
            f"PLY header says {said} but the coordinates only make sense byte-swapped: "
            "the data is in the other byte order (fix the header's format line)",
        )
    return np.stack(cols, axis=1) if cols[0].size else np.empty((0, 3))


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4",
              ("I", 8): "i8", ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}


def _read_pcd(path: Path) -> np.ndarray:
    src = str(path)
    blob = _read_bytes(path)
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
            raise InputError(src, f"malformed PCD: {_one_line(exc)}") from None
        rec = np.frombuffer(blob, dtype=dtype, count=npts, offset=pos)
        cols = [rec[a] for a in "xyz"]
        if _looks_byteswapped(cols):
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
    pts = _parse_columns(body, src, (where["x"], where["y"], where["z"]), line0=lineno, ncols=col)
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
    if _looks_byteswapped([out[:, 0], out[:, 1], out[:, 2]]):
        raise InputError(src, "PCD coordinates only make sense byte-swapped: the data is "
                              "big-endian (PCD binary is little-endian)")
    return out


def lzf_decompress(data: bytes, size: int) -> bytes:
    """Decompress an LZF block (liblzf's format, as PCL writes it) of ``size`` bytes.

    Control byte ``c < 32``: ``c + 1`` literal bytes follow.  Otherwise a back reference of
    length ``(c >> 5) + 2`` (``7`` means one more length byte follows) at distance
    ``((c & 31) << 8 | next byte) + 1``.  Raises ``ValueError`` on corrupt input.
    """
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        c = data[i]
        i += 1
        if c < 32:
            run = c + 1
            if i + run > n:
                raise ValueError("literal run past the end of the data")
            out += data[i:i + run]
            i += run
        else:
            length = c >> 5
            if length == 7:
                if i >= n:
                    raise ValueError("back reference cut short")
                length += data[i]
                i += 1
            if i >= n:
                raise ValueError("back reference cut short")
            dist = ((c & 31) << 8 | data[i]) + 1
            i += 1
            length += 2
            if dist > len(out):
                raise ValueError("back reference before the start of the data")
            start = len(out) - dist
            if dist >= length:
                out += out[start:start + length]
            else:  # overlapping copy: the last ``dist`` bytes repeat
                out += (out[start:] * (length // dist + 1))[:length]
        if len(out) > size:
            raise ValueError(f"decompresses to more than the declared {size} bytes")
    if len(out) != size:
        raise ValueError(f"decompresses to {len(out)} bytes, header declares {size}")
    return bytes(out)


def _parse_columns(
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
            arr = np.loadtxt(_stdio.StringIO(body), dtype=np.float64, comments="#",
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


def _read_xyz(path: Path) -> np.ndarray:
    src = str(path)
    blob = _read_bytes(path)
    try:
        text = blob.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(src, f"not a text XYZ file (undecodable byte at offset {exc.start})") from None
    if "\x00" in text:
        raise InputError(src, "not a text XYZ file (contains NUL bytes)")
    return _parse_columns(text, src, (0, 1, 2), commas=True)


def _npy_header(fh, src: str) -> tuple[tuple[int, ...], bool, np.dtype]:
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
        raise InputError(src, f"not a valid .npy array: {_one_line(exc)}") from None
    if dtype.hasobject:
        raise InputError(src, "holds an object array; refusing to unpickle it (save numbers)")
    return shape, fortran, dtype


def _coords_from_array(arr: np.ndarray, src: str, what: str = "array") -> np.ndarray:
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
    return arr[:, :3]


def _read_npy(path: Path) -> np.ndarray:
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
        shape, fortran, dtype = _npy_header(fh, src)
        count = 1
        for s in shape:
            count *= int(s)
        need = count * dtype.itemsize
        data = fh.read(need + 1) if need < (1 << 34) else b""
        if len(data) < need:
            raise InputError(
                src, f"truncated .npy: shape {shape} needs {need} bytes of data, file has {len(data)}"
            )
    arr = np.frombuffer(data, dtype=dtype, count=count).reshape(shape, order="F" if fortran else "C")
    return _coords_from_array(arr, src)


_READERS = {".ply": _read_ply, ".pcd": _read_pcd, ".xyz": _read_xyz, ".npy": _read_npy}


# ----------------------------------------------------------------------------- sequences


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
        seq = _open_folder(p, scale)
    elif not p.exists():
        raise InputError(str(p), "no such file or folder")
    elif p.suffix.lower() == ".npz":
        seq = _open_npz(p, scale)
    elif p.suffix.lower() in CLOUD_EXTS:
        numbers = _numbers_in(p.name)
        seq = Sequence(
            str(p), np.array([numbers[-1] if numbers else 0]), lambda i: _read_raw(p),
            scale=scale, sources=[str(p)], kind="file",
        )
    else:
        raise InputError(
            str(p), f"unsupported input {p.suffix!r}: expected .npz, a folder, or one of {CLOUD_EXTS}"
        )
    _check_first_frame(seq)
    return seq


def _check_first_frame(seq: Sequence) -> None:
    """A wrong unit shows in every frame: fail at once on the first readable one."""
    for i in range(min(OPEN_CHECK_FRAMES, len(seq))):
        try:
            frame = seq.read(i)
        except UnitError:
            raise
        except InputError:
            continue  # a bad frame is reported when the caller reaches it
        seq._checked = frame
        return


_NUMBER = re.compile(r"\d+")


def _numbers_in(name: str) -> list[int]:
    stem = name
    for ext in CLOUD_EXTS:
        if stem.lower().endswith(ext):
            stem = stem[: -len(ext)]
    return [int(m) for m in _NUMBER.findall(stem)]


def _open_folder(folder: Path, scale: float) -> Sequence:
    src = str(folder)
    try:
        entries = sorted(os.listdir(folder))
    except OSError as exc:
        raise InputError(src, f"cannot list folder: {exc.strerror or exc}") from None
    files = [e for e in entries
             if not e.startswith(".") and Path(e).suffix.lower() in CLOUD_EXTS
             and (folder / e).is_file()]
    if not files:
        raise InputError(src, f"folder holds no {'/'.join(CLOUD_EXTS)} files")
    exts = sorted({Path(e).suffix.lower() for e in files})
    if len(exts) > 1:
        counts = ", ".join(f"{sum(Path(e).suffix.lower() == x for e in files)} {x}" for x in exts)
        raise InputError(src, f"folder mixes file types ({counts}); keep one type per sequence")
    numbered = []
    for e in files:
        nums = _numbers_in(e)
        if not nums:
            raise InputError(str(folder / e), "no frame number in the file name (files are ordered by the last number in their names)")
        if nums[-1] >= 2**62:
            raise InputError(str(folder / e), f"frame number {nums[-1]} is too large")
        numbered.append((nums[-1], e))
    numbered.sort()
    for (a, ea), (b, eb) in zip(numbered, numbered[1:]):
        if a == b:
            raise InputError(src, f"two files have frame number {a}: {ea!r} and {eb!r}")
    paths = [folder / e for _, e in numbered]
    fps, viewpoints = _read_sidecar(folder / SIDECAR, scale)
    return Sequence(
        src, np.array([n for n, _ in numbered], dtype=np.int64), lambda i: _read_raw(paths[i]),
        fps=fps, viewpoints=viewpoints, scale=scale, sources=[str(q) for q in paths], kind="folder",
    )


def _check_fps(value: object, src: str) -> float:
    try:
        fps = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise InputError(src, f"fps {value!r} is not a number") from None
    if isinstance(value, bool) or not np.isfinite(fps) or fps <= 0:
        raise InputError(src, f"fps {value!r} must be a positive finite number")
    return fps


def _check_viewpoints(value: object, src: str, scale: float) -> np.ndarray:
    try:
        vp = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(src, "viewpoints must be numbers: [x, y, z] or a list of them") from None
    if vp.shape == (3,):
        vp = vp[None]
    if vp.ndim != 2 or vp.shape[1] != 3 or len(vp) == 0:
        raise InputError(src, f"viewpoints have shape {vp.shape}, expected (C, 3)")
    if not np.isfinite(vp).all():
        raise InputError(src, "viewpoints contain NaN/inf")
    vp = vp * scale
    if np.abs(vp).max() > MAX_CENTRE:
        raise InputError(src, f"a viewpoint is {np.abs(vp).max():.0f} m from the origin — wrong unit?")
    return vp


def _read_sidecar(path: Path, scale: float) -> tuple[float | None, np.ndarray | None]:
    if not path.is_file():
        return None, None
    src = str(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(src, f"cannot read: {exc}") from None
    except json.JSONDecodeError as exc:
        raise InputError(src, f"not valid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise InputError(src, 'expected a JSON object like {"fps": 30, "viewpoints": [[x, y, z]]}')
    unknown = set(data) - {"fps", "viewpoints"}
    if unknown:
        raise InputError(src, f"unknown key(s) {sorted(unknown)}; allowed: fps, viewpoints")
    fps = _check_fps(data["fps"], src) if data.get("fps") is not None else None
    vp = data.get("viewpoints")
    return fps, (_check_viewpoints(vp, src, scale) if vp is not None else None)


def _stored_member_offset(fh, info: zipfile.ZipInfo, src: str) -> int:
    """Byte offset in the archive where a stored member's data begins (after its local header)."""
    fh.seek(info.header_offset)
    local = fh.read(30)
    if len(local) < 30 or local[:4] != b"PK\x03\x04":
        raise InputError(src, f"corrupt npz: bad local header for {info.filename!r}")
    name_len, extra_len = struct.unpack("<HH", local[26:30])
    return info.header_offset + 30 + name_len + extra_len


# What zipfile raises on a damaged archive: bad structure, names that do not decode, an
# unsupported compression method or an encrypted member.
_ZIP_ERRORS = (zipfile.BadZipFile, EOFError, ValueError, struct.error, UnicodeDecodeError,
               NotImplementedError, RuntimeError, OverflowError, zlib.error)


def _open_npz(path: Path, scale: float) -> Sequence:
    src = str(path)
    try:
        zf = zipfile.ZipFile(path)
    except _ZIP_ERRORS:
        raise InputError(src, "not a valid npz (zip) archive — truncated or corrupt?") from None
    except OSError as exc:
        raise InputError(src, f"cannot read: {exc.strerror or exc}") from None
    try:
        return _read_npz_index(zf, path, scale)
    except InputError:
        raise
    except _ZIP_ERRORS as exc:
        raise InputError(src, f"corrupt npz: {_one_line(exc)}") from None
    finally:
        zf.close()


def _read_npz_index(zf: zipfile.ZipFile, path: Path, scale: float) -> Sequence:
    src = str(path)
    members = {n[:-4]: zf.getinfo(n) for n in zf.namelist() if n.endswith(".npy")}
    for key in ("points", "offsets"):
        if key not in members:
            raise InputError(src, f"npz lacks '{key}' (has {sorted(members)})")

    def small(key: str) -> np.ndarray:
        info = members[key]
        try:
            with zf.open(info) as fh:
                # The header first: refuse object arrays before numpy sees them, and
                # sizes the member cannot hold before numpy allocates them.
                shape, _, dtype = _npy_header(fh, src)
                need = fh.tell() + int(np.prod(shape, dtype=object)) * dtype.itemsize
                if need != info.file_size:
                    raise InputError(src, f"shape {shape} does not match the member's size (truncated or corrupt)")
            with zf.open(info) as fh:
                return np.load(fh, allow_pickle=False)
        except InputError as exc:
            raise InputError(src, f"'{key}': {exc.problem}") from None
        except (ValueError, OSError, EOFError, zipfile.BadZipFile, struct.error) as exc:
            raise InputError(src, f"'{key}' is unreadable: {_one_line(exc)}") from None

    offsets = small("offsets")
    pinfo = members["points"]
    try:
        with zf.open(pinfo) as fh:
            shape, fortran, dtype = _npy_header(fh, src)
            header_len = fh.tell()
    except InputError as exc:
        raise InputError(src, f"'points': {exc.problem}") from None
    except (OSError, EOFError, zipfile.BadZipFile, struct.error) as exc:
        raise InputError(src, f"'points' is unreadable: {_one_line(exc)}") from None
    if dtype.names or dtype.kind not in "fiu":
        raise InputError(src, f"'points' has dtype {dtype}, expected float32")
    if len(shape) != 2 or shape[1] != 3:
        raise InputError(src, f"'points' has shape {shape}, expected (M, 3)")
    m = int(shape[0])
    row = 3 * dtype.itemsize
    if pinfo.file_size != header_len + m * row:
        raise InputError(
            src, f"'points' is truncated or corrupt: shape {shape} needs {m * row} bytes, "
            f"member holds {pinfo.file_size - header_len}"
        )
    _check_offsets(offsets, m, src)
    nframes = len(offsets) - 1
    frames = np.arange(nframes, dtype=np.int64)
    if "frames" in members:
        frames = small("frames")
        if frames.dtype.kind not in "iu" or frames.shape != (nframes,):
            raise InputError(
                src, f"'frames' must be {nframes} integers (one per frame), got "
                f"{frames.dtype} {frames.shape}"
            )
        frames = frames.astype(np.int64)
        if nframes > 1 and not (np.diff(frames) > 0).all():
            k = int(np.argmax(np.diff(frames) <= 0))
            raise InputError(
                src, f"'frames' must be strictly increasing; frame numbers {frames[k]} then "
                f"{frames[k + 1]} at positions {k}, {k + 1}"
            )
    fps = None
    if "fps" in members:
        f = small("fps")
        if f.size != 1:
            raise InputError(src, f"'fps' must be one number, got shape {f.shape}")
        fps = _check_fps(f.reshape(()).item(), src)
    viewpoints = None
    if "viewpoints" in members:
        viewpoints = _check_viewpoints(small("viewpoints"), src, scale)
    offsets = offsets.astype(np.int64)
    if pinfo.compress_type == zipfile.ZIP_STORED and not fortran:
        with open(path, "rb") as fh:
            data_at = _stored_member_offset(fh, pinfo, src) + header_len
        loader = _StoredPoints(path, data_at, dtype, offsets)
    else:
        # Deflated members cannot be sliced without inflating them: hold one copy.
        try:
            with zf.open(pinfo) as fh:
                pts = np.load(fh, allow_pickle=False)
        except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
            raise InputError(src, f"'points' is unreadable: {_one_line(exc)}") from None
        loader = lambda i: pts[offsets[i]:offsets[i + 1]]  # noqa: E731
    return Sequence(src, frames, loader, fps=fps, viewpoints=viewpoints, scale=scale, kind="npz")


def _check_offsets(offsets: np.ndarray, m: int, src: str) -> None:
    if offsets.dtype.kind not in "iu" or offsets.ndim != 1:
        raise InputError(src, f"'offsets' must be a 1-D integer array, got {offsets.dtype} {offsets.shape}")
    if len(offsets) < 2:
        raise InputError(src, f"'offsets' has {len(offsets)} entries; needs F+1 ≥ 2 (at least one frame)")
    if offsets[0] != 0:
        raise InputError(src, f"'offsets' must start at 0, starts at {offsets[0]}")
    if offsets[-1] != m:
        raise InputError(src, f"'offsets' ends at {offsets[-1]} but 'points' has {m} rows")
    steps = np.diff(offsets.astype(np.int64))
    if (steps < 0).any():
        k = int(np.argmax(steps < 0))
        raise InputError(
            src, f"'offsets' decrease at frame {k} ({offsets[k]} then {offsets[k + 1]}); they must not"
        )


class _StoredPoints:
    """Reads one frame's rows of an uncompressed ``points`` member straight from the file."""

    def __init__(self, path: Path, data_at: int, dtype: np.dtype, offsets: np.ndarray):
        self.path, self.data_at, self.dtype, self.offsets = path, data_at, dtype, offsets
        self.row = 3 * dtype.itemsize

    def __call__(self, i: int) -> np.ndarray:
        a, b = int(self.offsets[i]), int(self.offsets[i + 1])
        need = (b - a) * self.row
        try:
            with open(self.path, "rb") as fh:
                fh.seek(self.data_at + a * self.row)
                buf = fh.read(need)
        except OSError as exc:
            raise InputError(str(self.path), f"cannot read: {exc.strerror or exc}") from None
        if len(buf) != need:
            raise InputError(str(self.path), "truncated: the file ends inside this frame's points")
        return np.frombuffer(buf, dtype=self.dtype).reshape(b - a, 3)


# ----------------------------------------------------------------------------- writer


def save_npz(
    path: str | os.PathLike,
    clouds: Iterable[np.ndarray],
    *,
    frames: Iterable[int] | None = None,
    fps: float | None = None,
    viewpoints: np.ndarray | None = None,
) -> None:
    """Write the packed ``.npz`` format (uncompressed, so readers can slice it lazily).

    ``clouds`` may be any iterable (a generator too): points are streamed to a spool file,
    never gathered in memory.  The archive is written beside ``path`` and renamed into
    place, so a crash leaves either the old file or the new one, never a torn one.
    """
    path = Path(path)
    fmt = np.lib.format
    offsets = [0]
    spool = tempfile.TemporaryFile(dir=path.parent)
    with spool:
        for k, cloud in enumerate(clouds):
            a = np.asarray(cloud)
            if a.ndim != 2 or a.shape[1] != 3 or a.dtype.kind not in "fiu":
                raise ValueError(f"cloud {k}: expected numeric (N, 3), got {a.dtype} {a.shape}")
            spool.write(np.ascontiguousarray(a, dtype="<f4").tobytes())
            offsets.append(offsets[-1] + len(a))
        if len(offsets) < 2:
            raise ValueError("save_npz needs at least one cloud")
        extras: dict[str, np.ndarray] = {"offsets": np.array(offsets, dtype=np.int64)}
        if frames is not None:
            fr = np.asarray(list(frames), dtype=np.int64)
            if fr.shape != (len(offsets) - 1,):
                raise ValueError(f"frames: expected {len(offsets) - 1} numbers, got {fr.shape}")
            extras["frames"] = fr
        if fps is not None:
            extras["fps"] = np.array(float(fps))
        if viewpoints is not None:
            vp = np.asarray(viewpoints, dtype=np.float64)
            extras["viewpoints"] = vp.reshape(1, 3) if vp.shape == (3,) else vp
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-", suffix=".npz")
        os.close(fd)
        try:
            with zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
                with zf.open("points.npy", "w", force_zip64=True) as out:
                    header = {"descr": "<f4", "fortran_order": False, "shape": (offsets[-1], 3)}
                    fmt.write_array_header_1_0(out, header)
                    spool.seek(0)
                    while chunk := spool.read(1 << 22):
                        out.write(chunk)
                for key, arr in extras.items():
                    with zf.open(key + ".npy", "w") as out:
                        fmt.write_array(out, arr, allow_pickle=False)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
