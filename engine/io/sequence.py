"""A sequence of frames read lazily: ``Sequence`` and the validated ``Frame`` it yields.

``Sequence(source, frames, loader)`` wraps a ``loader(i)`` returning frame ``i``'s raw (N,3)
points; ``read(i)`` validates them (``checks.validate_points``) and names the file and frame
in any ``InputError``.  Iterating yields a ``Frame`` per good frame and the ``InputError``
instance (not raised) per bad one.  ``check_first_frame`` fails at once on a wrong unit.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError
from .checks import UnitError, validate_points

OPEN_CHECK_FRAMES = 5  # frames open_sequence tries when looking for a first readable one
DEFAULT_FPS = 30.0     # frame numbers per second where a sequence does not say


def leading_count(numbers, seconds: float, fps: float | None) -> int:
    """How many of the leading frame ``numbers`` fall within ``seconds`` of the first, at
    ``fps`` frame numbers per second (``DEFAULT_FPS`` if None); at least 1 (0 if empty).

    A sequence's ``fps`` counts frame numbers, not records: a take of every third source
    frame (numbers 0, 3, 6, ...) keeps its source rate, and its first second is 10 records.
    """
    numbers = np.asarray(numbers)
    if numbers.size == 0:
        return 0
    span = seconds * (fps if fps else DEFAULT_FPS)
    return max(1, int(np.count_nonzero(numbers - numbers[0] < span - 1e-9)))


@dataclass
class Frame:
    """One validated frame: float32 (N,3) C-contiguous points, all finite, already scaled."""

    index: int  # 0-based position in the sequence
    number: int  # the sequence's frame number
    points: np.ndarray
    notes: list[str] = field(default_factory=list)
    kept: int | None = None  # points kept as the person when a scene cut the frame


class Frames:
    """What every frame sequence shares (``Sequence``, a depth folder, a scene take): it
    has ``source``, ``frames`` (int64 (F,) frame numbers) and ``read(i)``; this gives its
    length, positions and iteration."""

    source: str
    frames: np.ndarray

    def read(self, index: int) -> Frame:
        raise NotImplementedError

    def __len__(self) -> int:
        return len(self.frames)

    def position(self, index: int) -> int:
        """``index`` (0-based; negative counts from the end) as a plain int position;
        ``IndexError`` outside the sequence."""
        n = len(self.frames)
        if not -n <= index < n:
            raise IndexError(f"frame index {index} outside 0..{n - 1}")
        return int(index) % n

    def index_of(self, number: int) -> int:
        """Position of frame number ``number``; ``KeyError`` if the sequence lacks it."""
        i = int(np.searchsorted(self.frames, number))
        if i < len(self.frames) and self.frames[i] == number:
            return i
        raise KeyError(f"{self.source}: no frame number {number}")

    def __iter__(self) -> Iterator[Frame | InputError]:
        """A ``Frame`` per good frame, the ``InputError`` instance (not raised) per bad one."""
        for i in range(len(self)):
            try:
                yield self.read(i)
            except InputError as exc:
                yield exc


class Sequence(Frames):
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

    def __repr__(self) -> str:
        return f"Sequence({self.source!r}, {len(self)} frames, kind={self.kind!r})"

    def source_of(self, index: int) -> str:
        """The file frame ``index`` comes from (the npz itself, or that frame's file)."""
        return self._sources[index] if self._sources is not None else self.source

    def read(self, index: int) -> Frame:
        """Frame ``index`` (0-based; negative counts from the end), validated and scaled.

        Raises ``InputError(file, problem, frame=number)`` for an unreadable, truncated or
        malformed frame, one with no points, one whose points are all non-finite, and
        ``UnitError`` for implausible coordinates.  ``IndexError`` outside the sequence.
        """
        index = self.position(index)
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


def check_first_frame(seq: Sequence) -> None:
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
