"""Import a depth-camera take (a folder of depth frames + ``intrinsics.json``) in its world.

The engine finds the take's floor once (``python -m engine scene``, the same scene finding
``fit`` does) and writes, beside the folder, ``<folder>_scene.json`` and the take's clouds
in the Z-up world (floor at z = 0) as ``<folder>_world.npz``: Blender's Python cannot decode
16-bit PNGs without Pillow, and this way the one back-projection and floor fit are the
engine's.  That .npz becomes the usual point-cloud object (``cloud.load``: read lazily,
frame by frame); the object remembers the depth folder (``DEPTH_PROP``), which is what a
fit sends the engine, and its ``world_from_input``.  A camera object stands at the
sensor's pose with the sensor's field of view.
"""

from __future__ import annotations

from pathlib import Path

import bpy
from mathutils import Matrix

from ..core import client, sensor
from ..core.commands import scene_command
from . import cloud, fit

DEPTH_PROP = "hpso_depth_source"
WORLD_PROP = "hpso_world_from_input"
CAMERA_PROP = "hpso_sensor_camera"


def outputs(folder: str | Path, cache: str | Path | None = None) -> tuple[Path, Path]:
    """Where the scene file and the world clouds of ``folder`` go (``cache`` or beside it)."""
    folder = Path(folder).resolve()
    where = Path(cache).resolve() if cache else folder.parent
    return where / f"{folder.name}_scene.json", where / f"{folder.name}_world.npz"


def find_world(folder: str | Path, *, python: str, stride: int = 2, seed: int = 0,
               cache: str | Path | None = None) -> tuple[dict, Path]:
    """Run the engine's scene finding on ``folder``; (scene dict, world .npz path).
    ``InputError`` with the engine's one line when it fails."""
    scene_path, npz = outputs(folder, cache)
    argv = scene_command(python, Path(folder).resolve(), scene_path, cloud_path=npz,
                         stride=stride, seed=seed)
    problem = client.run_to_end(argv)
    if problem is not None:
        raise sensor.InputError(str(folder), problem.removeprefix("error: "))
    return sensor.read_scene(scene_path), npz


def add_camera(context, scene: dict, name: str, parent=None) -> bpy.types.Object:
    """A camera object at the sensor's pose (and with its field of view, if known)."""
    data = bpy.data.cameras.new(f"{name}_sensor")
    intr = scene.get("intrinsics")
    if intr:
        for key, value in sensor.camera_lens(intr).items():
            setattr(data, key, value)
    cam = bpy.data.objects.new(f"{name}_sensor", data)
    cam.matrix_world = Matrix(sensor.camera_matrix(scene["world_from_input"]).tolist())
    cam[CAMERA_PROP] = True
    (context.collection or context.scene.collection).objects.link(cam)
    if parent is not None:
        cam.parent = parent  # the cloud object sits at the identity: the pose is unchanged
    return cam


def load(context, folder: str | Path, *, stride: int = 2, seed: int = 0,
         cache: str | Path | None = None, python: str | None = None,
         set_scene_range: bool = True, point_radius: float = 0.006, report=None
         ) -> bpy.types.Object:
    """Import the depth take ``folder`` as a cloud object in its world, plus its camera."""
    folder = Path(folder).resolve()
    scene, npz = find_world(folder, python=python or fit.engine_python(context),
                            stride=stride, seed=seed, cache=cache)
    obj = cloud.load(context, str(npz), set_scene_range=set_scene_range,
                     point_radius=point_radius)
    obj.name = folder.name
    obj[DEPTH_PROP] = str(folder)
    obj[WORLD_PROP] = [float(v) for v in scene["world_from_input"].ravel()]
    for child in list(obj.children):  # the .npz's sensor marker: the camera replaces it
        if "hpso_sensor" in child:
            bpy.data.objects.remove(child, do_unlink=True)
    add_camera(context, scene, folder.name, parent=obj)
    if report is not None:
        floor = "floor found" if scene.get("scene", {}).get("floor_found") else \
            "no floor found: the sensor's own axes are used"
        report({"INFO"}, f"Imported {scene.get('frames', '?')} depth frames from "
                         f"{folder.name} ({floor}; sensor {scene['sensor_position'][2]:.2f} m up)")
    return obj


def fit_input(obj) -> str:
    """What a fit of cloud object ``obj`` sends the engine: its depth folder, if it has one."""
    if obj is not None and DEPTH_PROP in obj:
        return str(Path(bpy.path.abspath(obj[DEPTH_PROP])).resolve())
    return cloud.resolved_path(obj)
