"""The packed ``.npz`` sequence: a lazy reader (``open_npz``) and its writer (``save_npz``).

Members: ``points`` (M,3) numbers, ``offsets`` (F+1,) integers (frame ``f`` is
``points[offsets[f]:offsets[f+1]]``), optional ``frames`` (F,) strictly increasing integers,
``fps`` (positive scalar), ``viewpoints`` (C,3) or (3,).  Other members are never loaded;
every member is read with ``allow_pickle=False``.  A stored (uncompressed) ``points`` is never
loaded whole: each frame's bytes are read from the file on demand.  A compressed one is
loaded once.  Damage (truncation, bad headers, inconsistent sizes) is a one-line
``InputError`` naming the file.  Needs only numpy and the standard library.
"""

from __future__ import annotations

import os
import struct
import tempfile
import zipfile
import zlib
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from ..errors import InputError
from .checks import check_fps, check_viewpoints
from .common import one_line
from .npy import npy_header
from .sequence import Sequence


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


def open_npz(path: Path, scale: float) -> Sequence:
    """The packed npz as a lazy ``Sequence`` (kind ``"npz"``); its small members are checked now."""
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
        raise InputError(src, f"corrupt npz: {one_line(exc)}") from None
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
                shape, _, dtype = npy_header(fh, src)
                need = fh.tell() + int(np.prod(shape, dtype=object)) * dtype.itemsize
                if need != info.file_size:
                    raise InputError(src, f"shape {shape} does not match the member's size (truncated or corrupt)")
            with zf.open(info) as fh:
                return np.load(fh, allow_pickle=False)
        except InputError as exc:
            raise InputError(src, f"'{key}': {exc.problem}") from None
        except (ValueError, OSError, EOFError, zipfile.BadZipFile, struct.error) as exc:
            raise InputError(src, f"'{key}' is unreadable: {one_line(exc)}") from None

    offsets = small("offsets")
    pinfo = members["points"]
    try:
        with zf.open(pinfo) as fh:
            shape, fortran, dtype = npy_header(fh, src)
            header_len = fh.tell()
    except InputError as exc:
        raise InputError(src, f"'points': {exc.problem}") from None
    except (OSError, EOFError, zipfile.BadZipFile, struct.error) as exc:
        raise InputError(src, f"'points' is unreadable: {one_line(exc)}") from None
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
        fps = check_fps(f.reshape(()).item(), src)
    viewpoints = None
    if "viewpoints" in members:
        viewpoints = check_viewpoints(small("viewpoints"), src, scale)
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
            raise InputError(src, f"'points' is unreadable: {one_line(exc)}") from None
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
