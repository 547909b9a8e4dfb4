"""Point-cloud sequences read lazily, one frame at a time (numpy only, no bpy).

The add-on shows a long recording by swapping one mesh's vertices on every frame change, so
a frame must be fetched without loading the rest.  ``open_sequence`` wraps the engine's own
reader (``engine.io``: a packed ``.npz`` read frame by frame, a folder of per-frame
``.ply`` / ``.pcd`` / ``.xyz`` / ``.npy`` files, or one such file; unit checks), which needs
only numpy.  A ``.ply`` in a Python without ``plyfile`` (Blender's own) gives a one-line
message with the install command.  ``FrameCache`` keeps a few decoded frames.

Errors are ``InputError``: one line naming the file (and frame) and the problem.
"""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path

import numpy as np

from .engine_link import engine_module, errors
from .requirements import install_args

io = engine_module("io")
InputError = errors.InputError


class CloudSequence:
    """``engine.io.Sequence`` as the add-on uses it: ``path``, ``frames`` (frame numbers),
    ``fps`` (or None), ``step`` (the regular step between frame numbers), ``viewpoints`` ((C, 3)
    float32, possibly empty), ``read``, ``index_of``, ``shown_at``."""

    def __init__(self, seq):
        self.path = Path(seq.source)
        self._seq = seq
        self.frames = [int(f) for f in seq.frames]
        self._index = {f: i for i, f in enumerate(self.frames)}
        # The regular step between frame numbers (``engine.fitting.smooth.frame_step``).
        self.step = engine_module("fitting.smooth").frame_step(np.array(self.frames))
        self.fps = seq.fps
        vp = seq.viewpoints
        self.viewpoints = (np.zeros((0, 3), np.float32) if vp is None
                           else np.asarray(vp, dtype=np.float32).reshape(-1, 3))

    def __len__(self) -> int:
        return len(self.frames)

    def read(self, index: int) -> np.ndarray:
        """Points of the ``index``-th frame (0-based) as float32 (N, 3), finite rows only."""
        try:
            return self._seq.read(index).points
        except io.MissingPlyfile as exc:  # the add-on knows the pinned version to install
            fix = install_args(("plyfile",))
            raise InputError(
                exc.source,
                f"reading .ply needs the 'plyfile' package in this Python; install it with "
                f"\"<python>\" -m pip install {fix} (or convert the sequence to .npz)",
                exc.frame,
            ) from None

    def index_of(self, frame: int) -> int | None:
        """Position of sequence frame number ``frame``, or None when it is not in the file."""
        return self._index.get(int(frame))

    def shown_at(self, frame: int) -> int | None:
        """Position of the frame to show at scene frame ``frame``: that frame, or between two
        frames of a strided sequence (numbers 0, 3, 6, ...) the earlier one, held for one
        regular step; None outside the sequence and in a gap."""
        index = self.index_of(frame)
        if index is not None or not self.frames:
            return index
        k = int(np.searchsorted(self.frames, int(frame), side="right")) - 1
        if k < 0 or k == len(self.frames) - 1:
            return None
        return k if int(frame) - self.frames[k] < self.step else None


def open_sequence(path: str | Path) -> CloudSequence:
    """Open a packed ``.npz``, a folder of frame files, or one frame file."""
    return CloudSequence(io.open_sequence(Path(path)))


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
        """Points to show at frame number ``frame`` (``CloudSequence.shown_at``: between the
        frames of a strided sequence the earlier one; None where there is none)."""
        seq = self.sequence(path)
        index = seq.shown_at(frame)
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
