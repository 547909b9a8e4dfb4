"""Real depth frames to point clouds in our world, for qualitative runs on real sensor data.

Inputs: an ITOP frame (``.npy``, uint16 millimetres, 240x320) or a CMU Panoptic Kinect v2
frame (``.mat`` with a ``depth`` array in metres, 424x512), and a JSON config holding
``matrix_calibration`` (3x3 pinhole intrinsics).  ITOP's config writes fy < 0 (its camera
Y axis points up); image rows still run downwards in both, so back-projection uses
|fy| with OpenCV axes (x right, y down, z forward).

World: camera right -> +X, camera forward -> +Y, camera up -> +Z, the camera at
(0, 0, height) looking along +Y (level; a real rig's pitch is unknown here).  So a person
facing the camera faces -Y, as the fitter expects, and ``viewpoint`` is the camera.
Zero depth (no return) and depths outside [near, far] are dropped.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import InputError
from .npy import read_array


def read_intrinsics(path: str | Path) -> np.ndarray:
    """The 3x3 ``matrix_calibration`` of a config JSON."""
    src = str(path)
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(src, "no such file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(src, f"not a readable JSON config ({exc})") from None
    k = np.asarray(data.get("matrix_calibration") if isinstance(data, dict) else None,
                   dtype=object)
    try:
        k = np.asarray(k.tolist(), dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(src, "'matrix_calibration' must be a 3x3 array of numbers") from None
    if k.shape != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] == 0 or k[1, 1] == 0:
        raise InputError(src, "'matrix_calibration' must be a finite 3x3 with fx, fy != 0")
    return k


def read_depth(path: str | Path, units: str | None = None) -> np.ndarray:
    """A depth image (H,W) in metres; 0 where the sensor had no return."""
    path = Path(path)
    src = str(path)
    if not path.exists():
        raise InputError(src, "no such file")
    if path.suffix.lower() == ".npy":
        img = read_array(path)
        default = "mm"
    elif path.suffix.lower() == ".mat":
        from scipy.io import loadmat
        from scipy.io.matlab import MatReadError

        try:
            mat = loadmat(path)
        except (ValueError, OSError, NotImplementedError, MatReadError) as exc:
            raise InputError(src, f"not a readable .mat file ({exc})") from None
        arrays = {k: v for k, v in mat.items() if not k.startswith("__")
                  and isinstance(v, np.ndarray) and v.ndim == 2}
        if "depth" in arrays:
            img = arrays["depth"]
        elif len(arrays) == 1:
            img = next(iter(arrays.values()))
        else:
            raise InputError(src, f"no 'depth' array (found {sorted(arrays)})")
        default = "m"
    else:
        raise InputError(src, "expected a .npy (ITOP) or .mat (CMU Panoptic) depth frame")
    if img.ndim != 2 or img.dtype.kind not in "fiu":
        raise InputError(src, f"expected a 2-D numeric depth image, got {img.dtype} {img.shape}")
    img = np.asarray(img, dtype=np.float64)
    img = np.where(np.isfinite(img), img, 0.0)
    scale = {"mm": 0.001, "m": 1.0}[units or default]
    return img * scale


def convert(frame: str | Path, config: str | Path, *, units: str | None = None,
            near: float = 0.5, far: float = 4.5, height: float = 1.0,
            stride: int = 1, box: tuple[float, ...] | None = None) -> tuple[np.ndarray, dict]:
    """Back-project ``frame`` with ``config``'s intrinsics: float32 (N,3) world points."""
    k = read_intrinsics(config)
    img = read_depth(frame, units)
    if stride < 1:
        raise InputError("--stride", "must be at least 1")
    h, w = img.shape
    v, u = np.mgrid[0:h:stride, 0:w:stride]
    z = img[::stride, ::stride]
    ok = (z > 0) & (z >= near) & (z <= far)
    if not ok.any():
        raise InputError(str(frame), f"no depth between {near} and {far} m "
                                     f"(is the unit right? try --units)")
    z, u, v = z[ok], u[ok], v[ok]
    fx, fy = k[0, 0], abs(k[1, 1])
    x = (u - k[0, 2]) * z / fx
    y = (v - k[1, 2]) * z / fy
    pts = np.stack([x, z, height - y], axis=1).astype(np.float32)
    if box is not None:
        # A world box around the person: real frames hold the room too (walls, floor).
        lo, hi = np.asarray(box[0::2], np.float32), np.asarray(box[1::2], np.float32)
        pts = pts[np.all((pts >= lo) & (pts <= hi), axis=1)]
        if not len(pts):
            raise InputError(str(frame), f"no point inside the box {list(box)}")
    return pts, {"shape": (h, w), "valid": int(ok.sum()),
                 "viewpoint": (0.0, 0.0, float(height))}
