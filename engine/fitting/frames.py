"""Frame-number ranges: the ``A:B`` grammar of every ``--frames`` option, and selecting a
sequence's frames by it.

``A:B`` means frame NUMBERS A (inclusive) to B (exclusive), like a Python slice; either
end may be left out (``10:``, ``:50``), and a single number ``N`` means just frame N.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError

FrameRange = tuple[int | None, int | None]


def parse_range(text: str) -> FrameRange:
    """'A:B' / 'A:' / ':B' / 'N' -> (A, B), B exclusive; ValueError naming the text."""
    try:
        if ":" not in text:
            a = int(text)
            return a, a + 1
        left, right = text.split(":", 1)
        return (int(left) if left.strip() else None, int(right) if right.strip() else None)
    except ValueError:
        raise ValueError(f"{text!r}: expected A:B, A:, :B or N (frame numbers)") from None


def select(seq, frames: FrameRange | None, source: str) -> list[int]:
    """Positions in ``seq`` of the frames whose numbers fall in [A, B)."""
    if frames is None:
        return list(range(len(seq)))
    a, b = frames
    nums = seq.frames
    keep = np.ones(len(nums), dtype=bool)
    if a is not None:
        keep &= nums >= a
    if b is not None:
        keep &= nums < b
    idx = np.flatnonzero(keep).tolist()
    if not idx:
        lo, hi = (int(nums[0]), int(nums[-1])) if len(nums) else (0, -1)
        raise InputError(source, f"--frames {'' if a is None else a}:{'' if b is None else b}"
                         f" selects no frames (its frame numbers run {lo}..{hi})")
    return idx


def clamp(frames: str | FrameRange | None, n: int, source: str = "--frames") -> np.ndarray:
    """The numbers 0..n-1 inside the range, given as text or parsed (a BVH file's frames
    are numbered so); ``InputError`` for bad text or a range that selects none."""
    if isinstance(frames, str):
        try:
            frames = parse_range(frames)
        except ValueError as exc:
            raise InputError(source, str(exc)) from None
    a, b = (None, None) if frames is None else frames
    lo, hi = max(0 if a is None else a, 0), min(n if b is None else b, n)
    if lo >= hi:
        text = f"{'' if a is None else a}:{'' if b is None else b}"
        raise InputError(source, f"{text!r} selects no frame of 0..{n - 1}")
    return np.arange(lo, hi)
