"""A sensor take's world as the add-on shows it (numpy only, no bpy).

``read_scene`` reads the SCENE.json of ``python -m engine scene`` (one ``InputError`` line
otherwise).  ``camera_matrix`` turns its ``world_from_input`` (OpenCV camera: x right, y
down, looking along +z) into a Blender camera's world matrix (looking along its local -Z,
+Y up); ``camera_lens`` gives the focal length and shifts of the intrinsics for a sensor
``sensor_width`` mm wide.  ``box_bounds`` is the world-axis box (``--volume``) that holds a
cube Empty of display size ``size`` under ``matrix``; ``default_box`` places a new one.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from .engine_link import errors

InputError = errors.InputError
OPENCV_TO_BLENDER_CAMERA = np.diag([1.0, -1.0, -1.0, 1.0])  # flip y and z: the same camera


def read_scene(path: str | os.PathLike) -> dict:
    """SCENE.json as a dict with ``world_from_input`` a (4, 4) float array."""
    src = str(path)
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(src, f"not a readable scene file ({exc})") from None
    try:
        m = np.asarray(data["world_from_input"], np.float64)
        if m.shape != (4, 4) or not np.isfinite(m).all():
            raise ValueError
    except (KeyError, TypeError, ValueError):
        raise InputError(src, "no 4x4 'world_from_input' in the scene file") from None
    return {**data, "world_from_input": m}


def camera_matrix(world_from_input) -> np.ndarray:
    """(4, 4) world matrix of a Blender camera at the sensor, looking where it looks."""
    return np.asarray(world_from_input, np.float64) @ OPENCV_TO_BLENDER_CAMERA


def camera_lens(intrinsics: dict, sensor_width: float = 36.0) -> dict:
    """Blender camera settings (``lens`` mm, ``shift_x``, ``shift_y``, ``sensor_fit``) that
    match the pinhole ``intrinsics`` (width, height, fx, fy, cx, cy; pixels)."""
    w, h = float(intrinsics["width"]), float(intrinsics["height"])
    fx, cx, cy = float(intrinsics["fx"]), float(intrinsics["cx"]), float(intrinsics["cy"])
    big = max(w, h)  # Blender's shifts are in units of the larger image side
    return {"lens": fx * sensor_width / w, "sensor_width": sensor_width,
            "sensor_fit": "HORIZONTAL",
            "shift_x": (w / 2.0 - cx) / big, "shift_y": (cy - h / 2.0) / big}


def box_bounds(matrix, size: float = 1.0) -> tuple[float, ...]:
    """(xmin, ymin, zmin, xmax, ymax, zmax): the world box around the cube from
    ``-size`` to ``size`` on each local axis, placed by the (4, 4) ``matrix``."""
    m = np.asarray(matrix, np.float64)
    s = float(size)
    corners = np.array([[x, y, z, 1.0] for x in (-s, s) for y in (-s, s) for z in (-s, s)])
    world = corners @ m.T
    lo, hi = world[:, :3].min(axis=0), world[:, :3].max(axis=0)
    return tuple(float(v) for v in (*lo, *hi))


def default_box(world_from_input, distance: float = 2.5, half: tuple = (1.0, 1.0, 1.1)
                ) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """(location, scale) of a capture box standing on the floor ``distance`` metres in
    front of the sensor (its view direction, made level), for a unit-size cube Empty."""
    m = np.asarray(world_from_input, np.float64)
    ahead = m[:3, 2].copy()
    ahead[2] = 0.0
    norm = float(np.linalg.norm(ahead))
    ahead = ahead / norm if norm > 1e-6 else np.array([0.0, 1.0, 0.0])
    centre = m[:3, 3] + distance * ahead
    return (float(centre[0]), float(centre[1]), float(half[2])), tuple(float(h) for h in half)
