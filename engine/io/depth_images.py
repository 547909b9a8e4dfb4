"""Depth-image sequences: a folder of depth frames plus ``intrinsics.json``, read as clouds.

Folder: 16-bit single-channel PNG frames (decoded by Pillow) or ``.npy`` 2-D arrays (integer
units times ``depth_scale``, or float metres), one type per folder, ordered by the LAST
number in each file name (the frame number); names starting with ``.`` are ignored.
``intrinsics.json`` beside them: ``{"width", "height", "fx", "fy", "cx", "cy",
"depth_scale"}`` (metres per unit; 0 = no return), optional ``"fps"``; other keys are an error.
A negative ``fy`` (ITOP writes one: its camera y points up) is read as ``|fy|``: image rows
still run downwards.
Clouds are in the camera frame, OpenCV convention: x right, y down, z forward, the sensor at
the origin (``viewpoints`` = [[0, 0, 0]]).  Back-projection multiplies each valid depth by a
per-pixel ray computed once per sequence; nothing per frame is kept, so a 10,000-frame folder
costs its file list.  Every problem is one ``InputError`` naming the file (and frame).
"""

from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from .npy import read_array
from .sequence import Frame, Frames

MAX_SIDE = 16384  # pixels: the largest depth image side read
INTRINSICS = "intrinsics.json"
DEPTH_EXTS = (".png", ".npy")
MAX_DEPTH = 50.0  # metres: beyond this the depth_scale is wrong (millimetres read as metres)
_KEYS = ("width", "height", "fx", "fy", "cx", "cy", "depth_scale")
_OPTIONAL = ("fps",)
_NUMBER = re.compile(r"\d+")
_PNG16 = ("I;16", "I;16L", "I;16B", "I;16N")


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of a depth camera and its depth unit (metres per stored unit)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    depth_scale: float
    fps: float | None = None

    def rays(self) -> np.ndarray:
        """(H, W, 3) float32: the camera-frame point at depth 1 m for each pixel."""
        v, u = np.mgrid[0:self.height, 0:self.width].astype(np.float32)
        out = np.empty((self.height, self.width, 3), np.float32)
        out[..., 0] = (u - self.cx) / self.fx
        out[..., 1] = (v - self.cy) / abs(self.fy)
        out[..., 2] = 1.0
        return out


def read_intrinsics(path: str | os.PathLike) -> Intrinsics:
    """``intrinsics.json``; one ``InputError`` naming the file and the key otherwise."""
    src = str(path)
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(src, "no such file (a depth folder needs intrinsics.json beside "
                              "its frames)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(src, f"not readable JSON ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise InputError(src, "expected a JSON object with " + ", ".join(_KEYS))
    unknown = sorted(set(data) - set(_KEYS) - set(_OPTIONAL))
    if unknown:
        raise InputError(src, f"unknown key {unknown[0]!r} (expected {', '.join(_KEYS)}, fps)")
    vals: dict = {}
    for key in _KEYS + _OPTIONAL:
        if key not in data:
            if key in _OPTIONAL:
                continue
            raise InputError(src, f"missing key {key!r}")
        v = data[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise InputError(src, f"key {key!r} must be a finite number, got {v!r}")
        vals[key] = v
    for key in ("width", "height"):
        if vals[key] != int(vals[key]) or vals[key] < 1:
            raise InputError(src, f"key {key!r} must be a positive integer, got {vals[key]!r}")
        vals[key] = int(vals[key])
    for key in ("fx", "depth_scale") + (("fps",) if "fps" in vals else ()):
        if not vals[key] > 0:
            raise InputError(src, f"key {key!r} must be positive, got {vals[key]!r}")
    if vals["fy"] == 0:
        raise InputError(src, "key 'fy' must not be 0")
    for key in ("width", "height"):  # no depth sensor's image is larger
        if vals[key] > MAX_SIDE:
            raise InputError(src, f"key {key!r} = {vals[key]} is implausible (a depth image "
                             f"is at most {MAX_SIDE} pixels a side)")
    for key in ("fx", "fy"):  # a focal length in pixels: about the image's size
        if not 1.0 <= abs(vals[key]) <= 100.0 * MAX_SIDE:
            raise InputError(src, f"key {key!r} = {vals[key]:g} is implausible (a focal length "
                             f"in pixels, 1..{100 * MAX_SIDE})")
    return Intrinsics(**{k: (float(v) if k not in ("width", "height") else v)
                         for k, v in vals.items()})


def is_depth_folder(path: str | os.PathLike) -> bool:
    """True for a folder holding ``intrinsics.json`` (a depth-image sequence)."""
    p = Path(path)
    return p.is_dir() and (p / INTRINSICS).is_file()


def read_depth_image(path: str | os.PathLike, intr: Intrinsics) -> np.ndarray:
    """(H, W) float32 depth in metres, 0 where there is no return; checked against ``intr``."""
    p = Path(path)
    src = str(p)
    if p.suffix.lower() == ".png":
        # Pillow only here: a fit of clouds or .npy depth needs no Pillow (Blender lacks it).
        from PIL import Image, UnidentifiedImageError

        try:
            with Image.open(p) as im:
                mode = im.mode
                if mode in ("1", "L", "P", "LA", "PA"):
                    raise InputError(src, f"8-bit PNG (mode {mode}), expected 16-bit depth")
                if mode not in _PNG16 and mode != "I":
                    raise InputError(src, f"{mode} PNG, expected 16-bit single-channel depth")
                img = np.asarray(im)
        except FileNotFoundError:
            raise InputError(src, "no such file") from None
        except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
            raise InputError(src, f"not a readable PNG ({str(exc).splitlines()[0]})") from None
        if img.dtype.kind == "i" and (img.min(initial=0) < 0 or img.max(initial=0) > 65535):
            raise InputError(src, "32-bit PNG values outside 0..65535, expected 16-bit depth")
        scale = intr.depth_scale
    elif p.suffix.lower() == ".npy":
        img = read_array(p)
        if img.ndim != 2 or img.dtype.kind not in "fiu":
            raise InputError(src, f"expected a 2-D numeric depth array, got {img.dtype} {img.shape}")
        scale = 1.0 if img.dtype.kind == "f" else intr.depth_scale  # float arrays are metres
    else:
        raise InputError(src, f"expected a depth frame ({'/'.join(DEPTH_EXTS)})")
    if img.shape != (intr.height, intr.width):
        raise InputError(src, f"image is {img.shape[1]}x{img.shape[0]} but {INTRINSICS} says "
                              f"{intr.width}x{intr.height}")
    with np.errstate(invalid="ignore", over="ignore"):
        depth = img.astype(np.float32) * np.float32(scale)
    depth[~np.isfinite(depth) | (depth < 0)] = 0.0
    return depth


def back_project(depth: np.ndarray, rays: np.ndarray, mask: np.ndarray | None = None
                 ) -> np.ndarray:
    """float32 (N,3) camera-frame points of the pixels with depth > 0 (and ``mask``)."""
    ok = depth > 0
    if mask is not None:
        ok &= mask
    return rays[ok] * depth[ok][:, None]


class DepthSequence(Frames):
    """A depth folder read lazily; mirrors ``engine.io.Sequence`` (``frames``, ``fps``,
    ``viewpoints``, ``read(i)``, iteration yielding frames or ``InputError`` instances) and
    adds ``depth(i)``, the raw (H, W) metres image of frame ``i``, and ``rays``."""

    def __init__(self, source: str, intrinsics: Intrinsics, frames: np.ndarray,
                 paths: list[Path]):
        self.source = source
        self.intrinsics = intrinsics
        self.frames = np.asarray(frames, dtype=np.int64)
        self.fps = intrinsics.fps
        self.viewpoints = np.zeros((1, 3))  # the sensor, at the camera frame's origin
        self.scale = 1.0
        self.kind = "depth"
        self.rays = intrinsics.rays()
        self._paths = paths

    def __repr__(self) -> str:
        i = self.intrinsics
        return f"DepthSequence({self.source!r}, {len(self)} frames, {i.width}x{i.height})"

    def source_of(self, index: int) -> str:
        return str(self._paths[index])

    def depth(self, index: int) -> np.ndarray:
        """(H, W) float32 metres of frame ``index``, 0 = no return; ``InputError`` if the
        file is unreadable, the wrong kind or size, all zero, or implausibly far."""
        index = self.position(index)
        number = int(self.frames[index])
        src = self.source_of(index)
        try:
            depth = read_depth_image(self._paths[index], self.intrinsics)
        except InputError as exc:
            raise InputError(exc.source, exc.problem, frame=number) from None
        valid = np.count_nonzero(depth > 0)
        if not valid:
            raise InputError(src, "no depth in the frame (every pixel is 0)", frame=number)
        if 2 * np.count_nonzero(depth > MAX_DEPTH) < valid:
            return depth  # fewer than half beyond: the median is within reach
        med = float(np.median(depth[depth > 0]))
        if med > MAX_DEPTH:
            raise InputError(src, f"median depth {med:.0f} m: is depth_scale right in "
                                  f"{INTRINSICS}? (0.001 for millimetres)", frame=number)
        return depth

    def read(self, index: int) -> Frame:
        """Frame ``index`` back-projected: every pixel with a return, camera frame."""
        index = self.position(index)
        pts = back_project(self.depth(index), self.rays)
        return Frame(index=index, number=int(self.frames[index]), points=pts)


def _frame_number(name: str) -> int | None:
    nums = _NUMBER.findall(Path(name).stem)
    return int(nums[-1]) if nums else None


def open_depth_folder(path: str | os.PathLike) -> DepthSequence:
    """A depth folder (``is_depth_folder``); file-level problems raise ``InputError``."""
    folder = Path(path)
    src = str(folder)
    intr = read_intrinsics(folder / INTRINSICS)
    try:
        entries = sorted(os.listdir(folder))
    except OSError as exc:
        raise InputError(src, f"cannot list folder: {exc.strerror or exc}") from None
    files = [e for e in entries if not e.startswith(".")
             and Path(e).suffix.lower() in DEPTH_EXTS
             and not (folder / e).is_dir()]  # a broken link is a frame that fails
    if not files:
        raise InputError(src, f"depth folder holds no {'/'.join(DEPTH_EXTS)} frames")
    exts = sorted({Path(e).suffix.lower() for e in files})
    if len(exts) > 1:
        raise InputError(src, f"folder mixes {' and '.join(exts)} frames; keep one type")
    numbered = []
    for e in files:
        n = _frame_number(e)
        if n is None:
            raise InputError(str(folder / e), "no frame number in the file name (frames are "
                                              "ordered by the last number in their names)")
        numbered.append((n, e))
    numbered.sort()
    for (a, ea), (b, eb) in zip(numbered, numbered[1:]):
        if a == b:
            raise InputError(src, f"two files have frame number {a}: {ea!r} and {eb!r}")
    return DepthSequence(src, intr, np.array([n for n, _ in numbered], np.int64),
                         [folder / e for _, e in numbered])
