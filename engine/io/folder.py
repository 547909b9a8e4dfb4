"""A folder of per-frame cloud files, with an optional ``sequence.json`` sidecar.

Files of one extension (``formats.CLOUD_EXTS``; names starting with ``.`` ignored) are ordered
by the last number in each name, which becomes the frame number (gaps allowed).  A file
without a number, two with the same number, or mixed extensions are errors naming the files.
``sequence.json`` may hold ``fps`` and ``viewpoints`` (one ``[x, y, z]`` or a list); other
keys are an error so a typo is not silently ignored.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np

from ..errors import InputError
from .checks import check_fps, check_viewpoints
from .formats import CLOUD_EXTS, read_raw
from .sequence import Sequence

SIDECAR = "sequence.json"

_NUMBER = re.compile(r"\d+")


def numbers_in(name: str) -> list[int]:
    """The numbers in a file name without its cloud extension (``f_2_0007.ply`` -> [2, 7])."""
    stem = name
    for ext in CLOUD_EXTS:
        if stem.lower().endswith(ext):
            stem = stem[: -len(ext)]
    return [int(m) for m in _NUMBER.findall(stem)]


def open_folder(folder: Path, scale: float) -> Sequence:
    """The folder's per-frame files as a lazy ``Sequence`` (kind ``"folder"``)."""
    src = str(folder)
    try:
        entries = sorted(os.listdir(folder))
    except OSError as exc:
        raise InputError(src, f"cannot list folder: {exc.strerror or exc}") from None
    files = [e for e in entries
             if not e.startswith(".") and Path(e).suffix.lower() in CLOUD_EXTS
             and not (folder / e).is_dir()]  # a broken link is a frame that fails
    if not files:
        if any(e.lower().endswith(".png") for e in entries):  # depth frames, no intrinsics
            raise InputError(src, "holds .png frames but no intrinsics.json beside them: a "
                             "depth folder needs the camera's intrinsics (docs/inputs.md)")
        raise InputError(src, f"folder holds no {'/'.join(CLOUD_EXTS)} files")
    exts = sorted({Path(e).suffix.lower() for e in files})
    if len(exts) > 1:
        counts = ", ".join(f"{sum(Path(e).suffix.lower() == x for e in files)} {x}" for x in exts)
        raise InputError(src, f"folder mixes file types ({counts}); keep one type per sequence")
    numbered = []
    for e in files:
        nums = numbers_in(e)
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
        src, np.array([n for n, _ in numbered], dtype=np.int64), lambda i: read_raw(paths[i]),
        fps=fps, viewpoints=viewpoints, scale=scale, sources=[str(q) for q in paths], kind="folder",
    )



def _read_sidecar(path: Path, scale: float) -> tuple[float | None, np.ndarray | None]:
    """``fps`` and scaled ``viewpoints`` from ``sequence.json`` (None for each when absent)."""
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
    fps = check_fps(data["fps"], src) if data.get("fps") is not None else None
    vp = data.get("viewpoints")
    return fps, (check_viewpoints(vp, src, scale) if vp is not None else None)
