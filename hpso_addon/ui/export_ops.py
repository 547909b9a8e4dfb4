"""Operators for export, retarget and clean-up: thin wrappers over the worker modules.

Each gathers its properties, imports its worker lazily (``export``, ``retarget``,
``cleanup``) and reports the worker's one-line errors instead of raising.
"""

from __future__ import annotations

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, StringProperty
from bpy_extras.io_utils import ExportHelper


def _hpso_rig(context):
    """The fitted rig: the scene's HPSO armature setting, else the active armature."""
    settings = getattr(context.scene, "hpso", None)
    rig = getattr(settings, "armature", None) if settings is not None else None
    if rig is not None and rig.type == "ARMATURE":
        return rig
    obj = context.active_object
    return obj if obj is not None and obj.type == "ARMATURE" else None


def _frames(op) -> dict:
    if op.use_range:
        return {"frame_start": op.frame_start, "frame_end": op.frame_end}
    return {}


class _RangeProps:
    use_range: BoolProperty(name="Limit Range", default=False,
                            description="Export only the frames below (default: every keyed frame)")
    frame_start: IntProperty(name="Start", default=1)
    frame_end: IntProperty(name="End", default=250)


def _run_export(op, context, worker: str) -> set[str]:
    """The export operators' shared execute: gather the options, call the worker lazily."""
    from ..blender import export

    kw = op.as_keywords(ignore=("filepath", "filter_glob", "check_existing", "use_range",
                                "frame_start", "frame_end"))
    try:
        getattr(export, worker)(context, _hpso_rig(context), op.filepath, **kw,
                                **_frames(op), report=op.report)
    except export.ExportError as exc:
        op.report({"ERROR"}, str(exc))
        return {"CANCELLED"}
    return {"FINISHED"}


class HPSO_OT_export_bvh(bpy.types.Operator, ExportHelper, _RangeProps):
    """Export the fitted rig as BVH (Blender's exporter; T-pose rest, root translation)"""

    bl_idname = "hpso.export_bvh"
    bl_label = "Export BVH"
    bl_options = {"REGISTER"}

    filename_ext = ".bvh"
    filter_glob: StringProperty(default="*.bvh", options={"HIDDEN"})
    scale: EnumProperty(name="Units", default="m", items=(
        ("m", "Metres", "1 BVH unit = 1 m"), ("cm", "Centimetres", "1 BVH unit = 1 cm")))
    up: EnumProperty(name="Up Axis", default="Y", items=(
        ("Y", "Y Up", "Standard BVH axes (Y up, the subject faces +Z)"),
        ("Z", "Z Up", "Blender's axes, unconverted")))

    @classmethod
    def poll(cls, context):
        return _hpso_rig(context) is not None

    def execute(self, context):
        return _run_export(self, context, "export_bvh")


class HPSO_OT_export_fbx(bpy.types.Operator, ExportHelper, _RangeProps):
    """Export the fitted rig as FBX (no leaf bones, no key reduction, only this action)"""

    bl_idname = "hpso.export_fbx"
    bl_label = "Export FBX"
    bl_options = {"REGISTER"}

    filename_ext = ".fbx"
    filter_glob: StringProperty(default="*.fbx", options={"HIDDEN"})
    preset: EnumProperty(name="Target", default="unity", items=(
        ("unity", "Unity", "Y up, -Z forward, metres declared in the file (FBX All)"),
        ("unreal", "Unreal", "Y up, -Z forward, centimetres (Unreal's unit)"),
        ("blender", "Blender", "Blender's own axes, no conversion")))

    @classmethod
    def poll(cls, context):
        return _hpso_rig(context) is not None

    def execute(self, context):
        return _run_export(self, context, "export_fbx")


_MAP_ITEMS: list = []  # Blender needs the dynamic enum's strings kept alive by Python


def _map_items(self, context):
    from ..blender import retarget

    items = [(name, name.replace("_", " ").title(), f"Shipped bone map {name}.json")
             for name in retarget.preset_names()]
    items.append(("FILE", "Bone Map File", "A bone map JSON of your own (see the presets)"))
    _MAP_ITEMS[:] = items
    return _MAP_ITEMS


class HPSO_OT_retarget(bpy.types.Operator):
    """Bake the fitted rig's motion onto the active armature (your character's rig)"""

    bl_idname = "hpso.retarget"
    bl_label = "Retarget onto Active"
    bl_options = {"REGISTER", "UNDO"}

    bone_map: EnumProperty(name="Bone Map", items=_map_items)
    map_path: StringProperty(name="Map File", subtype="FILE_PATH", default="",
                             description="Bone map JSON, when Bone Map is 'Bone Map File'")
    root_mode: EnumProperty(name="Root Motion", default="first_frame", items=(
        ("first_frame", "From First Frame", "Start at the rig's rest place, move as the subject does"),
        ("rest", "From Rest", "Offset from our rig's rest root"),
        ("none", "None", "No root translation")))

    @classmethod
    def poll(cls, context):
        src, tgt = _hpso_rig(context), context.active_object
        return src is not None and tgt is not None and tgt.type == "ARMATURE" and tgt != src

    def execute(self, context):
        from ..blender import retarget

        which = self.map_path if self.bone_map == "FILE" else self.bone_map
        try:
            retarget.retarget(context, _hpso_rig(context), context.active_object, which,
                              root_mode=self.root_mode, report=self.report)
        except retarget.RetargetError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        return {"FINISHED"}


class HPSO_OT_smooth(bpy.types.Operator):
    """Smooth the fitted curves within the joint limits and key the per-frame error curve"""

    bl_idname = "hpso.smooth"
    bl_label = "Smooth Fit"
    bl_options = {"REGISTER", "UNDO"}

    strength: FloatProperty(name="Strength", default=0.5, min=0.0, max=1.0,
                            description="0 = off; 1 = strongest (a half-second Savitzky-Golay window)")
    method: EnumProperty(name="Filter", default="savgol", items=(
        ("savgol", "Savitzky-Golay", "Centred, keeps peaks; for finished takes"),
        ("one_euro", "One Euro", "Causal, speed-adaptive; as a live stream would be")))

    @classmethod
    def poll(cls, context):
        return _hpso_rig(context) is not None

    def execute(self, context):
        from ..blender import cleanup

        try:
            cleanup.smooth_rig(context, _hpso_rig(context), **self.as_keywords(),
                               report=self.report)
        except cleanup.CleanupError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        return {"FINISHED"}


CLASSES = (HPSO_OT_export_bvh, HPSO_OT_export_fbx, HPSO_OT_retarget, HPSO_OT_smooth)
