"""BVH and FBX export of a fitted rig through Blender's own exporters, mocap settings.

BVH (``export_anim.bvh``, Blender's io_anim_bvh):

* The exporter writes armature space as it is, so a Z-up Blender rig would come out lying
  on its back in every Y-up BVH reader (Blender's own importer included, whose defaults
  are Y up, -Z forward).  We export a temporary copy of the rig whose *rest* has been
  turned into BVH axes (``Armature.transform``: Blender (x, y, z) -> BVH (x, z, -y)).  Pose
  channels are relative to the rest, so the same action plays on the copy and the whole
  motion turns rigidly with it; the subject, facing Blender's -Y, faces the BVH's +Z.
  The object's own placement is folded in too (location and rotation into the copy's
  rest, a uniform scale into the exporter's scale), so the BVH holds world positions.
  ``up="Z"`` skips the axis turn (raw Blender axes).
* Rest pose = the armature's rest = all dofs zero = a real T-pose (OFFSETs are the rest).
* Root translation on the root only (``root_transform_only``): every other joint is
  rotation-only, as BVH readers expect.
* Frame time from the scene's frame rate (``fps / fps_base``), which the importer sets from
  the recording; scale metres (1) or centimetres (100).

FBX (``export_scene.fbx``, Blender's io_scene_fbx): only the rig, no leaf bones, deform
bones only, no key reduction (``bake_anim_simplify_factor=0``, every frame keyed), only the
rig's current action (no NLA strips, no other actions), axes and units per preset.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path

import bpy
from mathutils import Matrix

from ..core.outputs import write_problem

Report = Callable[[set, str], None] | None

BVH_SCALES = {"m": 1.0, "cm": 100.0}

# Per target application: the axis system written into the FBX GlobalSettings (engines'
# importers convert from it) and how Blender's metres become the file's units.
#  unity:   Y up / -Z forward, "FBX All": objects at scale 1 and UnitScaleFactor 100, which
#           Unity reads as "1 m (File)", so the rig arrives at its real size, unscaled.
#  unreal:  Y up / -Z forward (Unreal's importer converts the declared axis system to its
#           Z up), "All Local": the unit conversion is baked into the transforms so the file
#           is in centimetres at FBX scale 1.0, Unreal's native unit.
#  blender: Blender's own axes (Z up, -Y forward), no conversion at all.
FBX_PRESETS: dict[str, dict] = {
    "unity": {"axis_forward": "-Z", "axis_up": "Y", "apply_scale_options": "FBX_SCALE_ALL"},
    "unreal": {"axis_forward": "-Z", "axis_up": "Y", "apply_scale_options": "FBX_SCALE_NONE"},
    "blender": {"axis_forward": "-Y", "axis_up": "Z", "apply_scale_options": "FBX_SCALE_NONE"},
}

# Blender Z-up armature space -> BVH Y-up: (x, y, z) -> (x, z, -y).
Z_UP_TO_Y_UP = Matrix.Rotation(-math.pi / 2.0, 4, "X")


class ExportError(Exception):
    """A one-line reason the export cannot run (bad object, range, path or option)."""


def _say(report: Report, level: str, message: str) -> None:
    if report is not None:
        report({level}, message)
    else:
        print(message)


def _check_armature(arm_obj) -> None:
    if arm_obj is None or getattr(arm_obj, "type", None) != "ARMATURE":
        name = getattr(arm_obj, "name", arm_obj)
        raise ExportError(f"{name!r} is not an armature object")
    if arm_obj.mode == "EDIT":
        arm_obj.update_from_editmode()  # export the bones as edited, not as last saved


def _check_target(filepath: str | Path, suffix: str) -> Path:
    path = Path(bpy.path.abspath(str(filepath)))
    if path.suffix.lower() != suffix:
        raise ExportError(f"{path}: expected a {suffix} file name")
    problem = write_problem(path)  # before the exporter: its own failure is a traceback
    if problem is not None:
        raise ExportError(f"{path}: {problem}")
    return path


def _exporter(path: Path, what: str, call) -> set[str]:
    """Run Blender's exporter ``call()``; what it raises (a write that failed: disk full, a
    device, a folder gone) as one ``ExportError`` line naming the file."""
    try:
        return call()
    except (OSError, RuntimeError) as exc:
        lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
        said = [ln for ln in lines if re.match(r"^\w+(Error|Exception): ", ln)]
        raise ExportError(f"{path}: {what} failed: "
                          f"{(said or lines or [str(exc)])[-1]}") from None


def _check_animated(arm_obj, report: Report) -> None:
    if keyed_range(arm_obj) is None:
        _say(report, "WARNING", f"{arm_obj.name} has no keyed animation: the file holds its "
                                "rest pose only")


def keyed_range(arm_obj) -> tuple[int, int] | None:
    """First and last keyed frame of the rig's action (None if it has no action)."""
    ad = arm_obj.animation_data
    if ad is None or ad.action is None:
        return None
    start, end = ad.action.frame_range
    return int(math.floor(start + 1e-6)), int(math.ceil(end - 1e-6))


def _frame_range(context, arm_obj, frame_start, frame_end) -> tuple[int, int]:
    """The requested range, defaulting to the keyed range (else the scene's)."""
    scene = context.scene
    default = keyed_range(arm_obj) or (scene.frame_start, scene.frame_end)
    start = default[0] if frame_start is None else int(frame_start)
    end = default[1] if frame_end is None else int(frame_end)
    if end < start:
        raise ExportError(f"frame range {start}..{end} is empty")
    return start, end


def _rigid(matrix: Matrix) -> tuple[Matrix, float | None]:
    """Location and rotation of ``matrix``, and its scale if uniform (else None)."""
    loc, rot, scale = matrix.decompose()
    uniform = max(scale) - min(scale) <= 1e-6 * max(abs(max(scale)), 1.0)
    return Matrix.Translation(loc) @ rot.to_matrix().to_4x4(), (scale[0] if uniform else None)


@contextmanager
def _temporary_copy(context, arm_obj, rest_transform: Matrix):
    """A linked copy of the rig (same action) with ``rest_transform`` applied to its rest."""
    data = arm_obj.data.copy()
    tmp = arm_obj.copy()
    tmp.data = data
    tmp.matrix_world = Matrix.Identity(4)
    tmp.parent = None
    context.scene.collection.objects.link(tmp)
    try:
        data.transform(rest_transform)
        if tmp.animation_data is not None and arm_obj.animation_data is not None:
            tmp.animation_data.action = arm_obj.animation_data.action
            slot = getattr(arm_obj.animation_data, "action_slot", None)
            if slot is not None:
                tmp.animation_data.action_slot = slot
        yield tmp
    finally:
        bpy.data.objects.remove(tmp, do_unlink=True)
        bpy.data.armatures.remove(data, do_unlink=True)


def export_bvh(
    context,
    arm_obj,
    filepath: str | Path,
    *,
    scale: str = "m",
    frame_start: int | None = None,
    frame_end: int | None = None,
    up: str = "Y",
    report: Report = None,
) -> Path:
    """Write ``arm_obj``'s animation as BVH (see the module notes); returns the path.

    ``frame_start``/``frame_end`` default to the keyed range (else the scene's).
    """
    _check_armature(arm_obj)
    if scale not in BVH_SCALES:
        raise ExportError(f"BVH scale must be one of {sorted(BVH_SCALES)}, got {scale!r}")
    if up not in ("Y", "Z"):
        raise ExportError(f"BVH up axis must be 'Y' or 'Z', got {up!r}")
    path = _check_target(filepath, ".bvh")
    if not arm_obj.data.bones:
        raise ExportError(f"{arm_obj.name}: no bones to export")
    start, end = _frame_range(context, arm_obj, frame_start, frame_end)
    _check_animated(arm_obj, report)
    # The object's placement goes into the copy's rest; a uniform object scale (a rig
    # imported in centimetres under a 0.01 object, say) into the exporter's scale.
    placement, obj_scale = _rigid(arm_obj.matrix_world)
    if obj_scale is None:
        obj_scale = 1.0
        _say(report, "WARNING", f"{arm_obj.name}: non-uniform object scale ignored in the BVH")
    axes = Z_UP_TO_Y_UP if up == "Y" else Matrix.Identity(4)
    with _temporary_copy(context, arm_obj, axes @ placement) as tmp:
        with context.temp_override(
            object=tmp, active_object=tmp, selected_objects=[tmp], selected_editable_objects=[tmp]
        ):
            result = _exporter(path, "Blender's BVH exporter", lambda: bpy.ops.export_anim.bvh(
                filepath=str(path),
                check_existing=False,
                global_scale=BVH_SCALES[scale] * obj_scale,
                frame_start=start,
                frame_end=end,
                rotate_mode="NATIVE",
                root_transform_only=True,
            ))
    if "FINISHED" not in result:
        raise ExportError(f"{path}: Blender's BVH exporter did not finish ({result})")
    fps = context.scene.render.fps / context.scene.render.fps_base
    _say(report, "INFO", f"BVH: {path.name}, frames {start}-{end} at {fps:g} fps, {scale}, {up} up")
    return path


@contextmanager
def _scene_range(scene, start: int, end: int):
    old = scene.frame_start, scene.frame_end, scene.frame_current
    scene.frame_start, scene.frame_end = start, end
    try:
        yield
    finally:
        scene.frame_start, scene.frame_end = old[0], old[1]
        scene.frame_set(old[2])


def export_fbx(
    context,
    arm_obj,
    filepath: str | Path,
    *,
    preset: str = "unity",
    frame_start: int | None = None,
    frame_end: int | None = None,
    report: Report = None,
) -> Path:
    """Write ``arm_obj`` and its current action as FBX with mocap-safe settings."""
    _check_armature(arm_obj)
    if preset not in FBX_PRESETS:
        raise ExportError(f"FBX preset must be one of {sorted(FBX_PRESETS)}, got {preset!r}")
    path = _check_target(filepath, ".fbx")
    start, end = _frame_range(context, arm_obj, frame_start, frame_end)
    deform = [b.name for b in arm_obj.data.bones if b.use_deform]
    if not deform:
        raise ExportError(f"{arm_obj.name}: no deform bones to export")
    _check_animated(arm_obj, report)
    with _scene_range(context.scene, start, end), context.temp_override(
        object=arm_obj, active_object=arm_obj, selected_objects=[arm_obj],
        selected_editable_objects=[arm_obj],
    ):
        result = _exporter(path, "Blender's FBX exporter", lambda: bpy.ops.export_scene.fbx(
            filepath=str(path),
            check_existing=False,
            use_selection=True,
            object_types={"ARMATURE"},
            use_custom_props=False,
            add_leaf_bones=False,
            primary_bone_axis="Y",
            secondary_bone_axis="X",
            use_armature_deform_only=True,
            armature_nodetype="NULL",
            bake_anim=True,
            bake_anim_use_all_bones=True,
            bake_anim_use_nla_strips=False,
            bake_anim_use_all_actions=False,
            bake_anim_force_startend_keying=True,
            bake_anim_step=1.0,
            bake_anim_simplify_factor=0.0,
            global_scale=1.0,
            apply_unit_scale=True,
            use_space_transform=True,
            bake_space_transform=False,
            path_mode="AUTO",
            batch_mode="OFF",
            **FBX_PRESETS[preset],
        ))
    if "FINISHED" not in result:
        raise ExportError(f"{path}: Blender's FBX exporter did not finish ({result})")
    _say(report, "INFO", f"FBX ({preset}): {path.name}, frames {start}-{end}, {len(deform)} bones")
    return path
