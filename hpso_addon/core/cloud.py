"""Point-cloud sequences read lazily, one frame at a time (numpy only, no bpy).

The add-on shows a long recording by swapping one mesh's vertices on every frame change,
so a reader must fetch frame *i* without loading the rest:

* packed ``.npz`` (the engine's input format: ``points`` (M,3), ``offsets`` (F+1,),
  optional ``frames``, ``fps``, ``viewpoints``): the small arrays are loaded once; a
  frame's points are read by seeking inside the archive's ``points.npy`` member (cheap
  when the archive is stored, as ``np.savez`` writes it; still bounded memory when
  compressed);
* a folder of per-frame ``.ply`` / ``.pcd`` / ``.xyz`` / ``.npy`` files ordered by the last
  number in each name, or one such file.

The engine's own reader (``engine.io``: every format variant, unit checks, lazy npz frames)
is used whenever it imports; it needs ``plyfile``, which Blender's bundled Python may lack,
and then this module's own reader takes over for ``.npz`` / ``.xyz`` / ``.npy`` and a
``.ply`` / ``.pcd`` gives a one-line message with the install command.

Errors are ``InputError``: one line naming the file (and frame) and the problem.
"""

from __future__ import annotations

import re
import zipfile
from collections import OrderedDict
from pathlib import Path

import numpy as np

from .engine_link import errors

InputError = errors.InputError
FRAME_SUFFIXES = (".ply", ".pcd", ".xyz", ".npy")
SUFFIXES = (".npz", *FRAME_SUFFIXES)
PLYFILE_FIX = "plyfile==1.1.3"


class CloudSequence:
    """A sequence of frames: ``frames`` (frame numbers), ``fps``, ``viewpoints``, ``read``."""

    path: Path
    frames: list[int]
    fps: float | None
    viewpoints: np.ndarray  # (C, 3) float32, possibly empty

    def __len__(self) -> int:
        return len(self.frames)

    def read(self, index: int) -> np.ndarray:
        """Points of the ``index``-th frame (0-based) as float32 (N, 3), finite rows only."""
        raise NotImplementedError

    def index_of(self, frame: int) -> int | None:
        """Position of sequence frame number ``frame``, or None when it is not in the file."""
        return self._index.get(int(frame))

    def _set_frames(self, frames: list[int]) -> None:
        self.frames = [int(f) for f in frames]
        self._index = {f: i for i, f in enumerate(self.frames)}
        if len(self._index) != len(self.frames):
            raise InputError(str(self.path), "frame numbers repeat")


def _finite_rows(points: np.ndarray) -> np.ndarray:
    points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    return np.ascontiguousarray(points[np.isfinite(points).all(axis=1)])


class NpzSequence(CloudSequence):
    def __init__(self, path: Path):
        self.path = path
        src = str(path)
        try:
            with np.load(path, allow_pickle=False) as npz:
                names = set(npz.files)
                for key in ("points", "offsets"):
                    if key not in names:
                        raise InputError(src, f"missing array '{key}' (has {sorted(names)})")
                offsets = np.asarray(npz["offsets"])
                frames = np.asarray(npz["frames"]) if "frames" in names else None
                fps = float(npz["fps"]) if "fps" in names else None
                viewpoints = (
                    np.asarray(npz["viewpoints"], dtype=np.float32).reshape(-1, 3)
                    if "viewpoints" in names else np.zeros((0, 3), np.float32)
                )
        except InputError:
            raise
        except FileNotFoundError:
            raise InputError(src, "no such file") from None
        except ValueError as exc:  # object arrays refused by allow_pickle=False, bad shapes
            raise InputError(src, f"unreadable npz: {exc}") from None
        except (OSError, zipfile.BadZipFile, EOFError) as exc:
            raise InputError(src, f"cannot read: {exc}") from None
        if offsets.ndim != 1 or offsets.size < 2 or not np.issubdtype(offsets.dtype, np.integer):
            raise InputError(src, "'offsets' must be a 1-D integer array of F+1 entries")
        if offsets[0] != 0 or np.any(np.diff(offsets) < 0):
            raise InputError(src, "'offsets' must start at 0 and never decrease")
        self.offsets = offsets.astype(np.int64)
        n_frames = offsets.size - 1
        if frames is None:
            frames = np.arange(n_frames)
        elif frames.shape != (n_frames,):
            raise InputError(src, f"'frames' has {frames.size} entries for {n_frames} frames")
        self._set_frames(frames.tolist())
        self.fps = fps if fps is not None and np.isfinite(fps) and fps > 0 else None
        self.viewpoints = viewpoints
        self._member = self._points_member(src)

    def _points_member(self, src: str) -> tuple[str, int, np.dtype]:
        """Name, data offset and dtype of ``points.npy`` inside the archive."""
        with zipfile.ZipFile(self.path) as zf, zf.open("points.npy") as fh:
            version = np.lib.format.read_magic(fh)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
            elif version == (2, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
            else:
                raise InputError(src, f"'points' uses .npy format {version}, not 1.0 or 2.0")
            start = fh.tell()
        if len(shape) != 2 or shape[1] != 3 or fortran or dtype.kind != "f":
            raise InputError(src, f"'points' must be a C-ordered float (M, 3) array, got {shape} {dtype}")
        if shape[0] != self.offsets[-1]:
            raise InputError(
                src, f"'offsets' ends at {self.offsets[-1]} but 'points' has {shape[0]} rows"
            )
        return "points.npy", start, dtype

    def read(self, index: int) -> np.ndarray:
        name, start, dtype = self._member
        a, b = int(self.offsets[index]), int(self.offsets[index + 1])
        row = 3 * dtype.itemsize
        with zipfile.ZipFile(self.path) as zf, zf.open(name) as fh:
            fh.seek(start + a * row)
            data = fh.read((b - a) * row)
        if len(data) != (b - a) * row:
            raise InputError(str(self.path), "points end early (truncated file)", self.frames[index])
        return _finite_rows(np.frombuffer(data, dtype=dtype))


_NUMBER = re.compile(r"(\d+)")


def frame_number(name: str) -> int | None:
    """The last number in a file name (``cloud_0042.ply`` → 42), or None."""
    found = _NUMBER.findall(Path(name).stem)
    return int(found[-1]) if found else None


class FileSequence(CloudSequence):
    """A folder of per-frame files, or a single file (one frame)."""

    def __init__(self, path: Path):
        self.path = path
        if path.is_dir():
            files = [p for p in path.iterdir() if p.suffix.lower() in FRAME_SUFFIXES]
            if not files:
                raise InputError(str(path), f"no {'/'.join(FRAME_SUFFIXES)} files in the folder")
            numbered = [(frame_number(p.name), p) for p in files]
            missing = [p.name for n, p in numbered if n is None]
            if missing:
                raise InputError(str(path), f"file(s) without a frame number: {missing[:3]}")
            numbered.sort()
            self.files = [p for _, p in numbered]
            self._set_frames([n for n, _ in numbered])
        else:
            if not path.exists():
                raise InputError(str(path), "no such file")
            self.files = [path]
            self._set_frames([frame_number(path.name) or 0])
        self.fps = None
        self.viewpoints = np.zeros((0, 3), np.float32)

    def read(self, index: int) -> np.ndarray:
        return read_frame_file(self.files[index], self.frames[index])


def read_frame_file(path: Path, frame: int | None = None) -> np.ndarray:
    """One frame file → float32 (N, 3)."""
    src = str(path)
    suffix = path.suffix.lower()
    try:
        if suffix == ".npy":
            pts = np.load(path, allow_pickle=False)
        elif suffix == ".xyz":
            pts = np.loadtxt(path, dtype=np.float64, ndmin=2, comments="#")[:, :3]
        elif suffix == ".ply":
            pts = _read_ply(path)
        elif suffix == ".pcd":
            pts = _read_with_engine(path)
        else:
            raise InputError(src, f"unknown file type {suffix!r}; use {'/'.join(SUFFIXES)}", frame)
    except InputError:
        raise
    except FileNotFoundError:
        raise InputError(src, "no such file", frame) from None
    except (OSError, ValueError, IndexError) as exc:
        raise InputError(src, f"cannot read: {exc}", frame) from None
    pts = np.asarray(pts)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise InputError(src, f"expected N x 3 points, got shape {pts.shape}", frame)
    return _finite_rows(pts[:, :3])


def _read_ply(path: Path) -> np.ndarray:
    try:
        import plyfile  # optional in Blender's Python
    except ImportError:
        raise InputError(
            str(path),
            f"reading .ply needs the 'plyfile' package in this Python; install it with "
            f"\"<python>\" -m pip install {PLYFILE_FIX} (or convert the sequence to .npz)",
        ) from None
    vertex = plyfile.PlyData.read(str(path))["vertex"]
    return np.stack([vertex["x"], vertex["y"], vertex["z"]], axis=1)


def _read_with_engine(path: Path) -> np.ndarray:
    """.pcd has many variants: use the engine's reader (``engine.io``) instead of a second one."""
    from .engine_link import engine_module

    io = engine_module("io")
    reader = getattr(io, "read_frame", None) or getattr(io, "read_points", None)
    if reader is None:
        raise InputError(str(path), "this engine version has no single-frame reader for .pcd")
    result = reader(path)
    return result[0] if isinstance(result, tuple) else result


class EngineSequence(CloudSequence):
    """``engine.io.Sequence`` seen through this module's interface."""

    def __init__(self, seq):
        self.path = Path(seq.source)
        self._seq = seq
        self._set_frames([int(f) for f in seq.frames])
        self.fps = seq.fps
        vp = seq.viewpoints
        self.viewpoints = (np.zeros((0, 3), np.float32) if vp is None
                           else np.asarray(vp, dtype=np.float32).reshape(-1, 3))

    def read(self, index: int) -> np.ndarray:
        return self._seq.read(index).points


_ENGINE_IO: list = []


def engine_io():
    """``engine.io`` if it imports here, else None (only a missing ``plyfile`` is tolerated:
    any other import failure is a real bug and raises)."""
    if not _ENGINE_IO:
        from .engine_link import engine_module

        try:
            _ENGINE_IO.append(engine_module("io"))
        except ModuleNotFoundError as exc:
            if exc.name != "plyfile":
                raise
            _ENGINE_IO.append(None)
    return _ENGINE_IO[0]


def open_sequence(path: str | Path, *, use_engine: bool = True) -> CloudSequence:
    """Open a packed ``.npz``, a folder of frame files, or one frame file.

    ``use_engine=False`` forces this module's own reader (what Blender without plyfile uses).
    """
    path = Path(path)
    io = engine_io() if use_engine else None
    if io is not None:
        return EngineSequence(io.open_sequence(path))
    if path.suffix.lower() == ".npz":
        return NpzSequence(path)
    if path.is_dir() or path.suffix.lower() in FRAME_SUFFIXES:
        return FileSequence(path)
    if not path.exists():
        raise InputError(str(path), "no such file or folder")
    raise InputError(str(path), f"unknown input type; use {'/'.join(SUFFIXES)} or a folder")


class FrameCache:
    """A small LRU of decoded frames keyed by (path, index), so scrubbing back is instant
    while memory stays bounded (``capacity`` frames, whatever the sequence length)."""

    def __init__(self, capacity: int = 16):
        self.capacity = capacity
        self._items: OrderedDict[tuple[str, int], np.ndarray] = OrderedDict()
        self._sequences: dict[str, CloudSequence] = {}

    def sequence(self, path: str) -> CloudSequence:
        seq = self._sequences.get(path)
        if seq is None:
            seq = self._sequences[path] = open_sequence(path)
        return seq

    def points(self, path: str, frame: int) -> np.ndarray | None:
        """Points of sequence frame number ``frame`` (None if the file has no such frame)."""
        seq = self.sequence(path)
        index = seq.index_of(frame)
        if index is None:
            return None
        key = (path, index)
        pts = self._items.get(key)
        if pts is None:
            pts = seq.read(index)
            self._items[key] = pts
            while len(self._items) > self.capacity:
                self._items.popitem(last=False)
        else:
            self._items.move_to_end(key)
        return pts

    def forget(self, path: str | None = None) -> None:
        if path is None:
            self._items.clear()
            self._sequences.clear()
            return
        self._sequences.pop(path, None)
        for key in [k for k in self._items if k[0] == path]:
            del self._items[key]

    def __len__(self) -> int:
        return len(self._items)
