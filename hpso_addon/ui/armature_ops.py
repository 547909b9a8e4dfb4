"""Add > Armature > HPSO Armature: the 24-dof rig from the engine's model table."""

from __future__ import annotations

from pathlib import Path

import bpy
from bpy.props import StringProperty


class HPSO_OT_add_armature(bpy.types.Operator):
    """Add the 24-dof HPSO armature (lengths from the subject file, or the defaults)"""

    bl_idname = "hpso.add_armature"
    bl_label = "Add HPSO Armature"
    bl_options = {"REGISTER", "UNDO"}

    subject_path: StringProperty(name="Subject", subtype="FILE_PATH", default="",
                                 description="Subject JSON; empty = the scene's subject setting")

    def execute(self, context):
        from ..blender import armature
        from ..core import rig

        settings = context.scene.hpso
        path = self.subject_path or settings.subject_path
        subject = None
        try:
            if path:
                subject = armature.read_subject(path)
            rig.subject_lengths(subject)
            rig.subject_radii(subject)
        except ValueError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        obj = armature.build_armature(context, subject, enforce_limits=settings.enforce_limits)
        settings.armature = obj
        self.report({"INFO"}, f"Added {obj.name}" + (f" from {Path(path).name}" if path else ""))
        return {"FINISHED"}


def menu_add(self, context):
    self.layout.operator(HPSO_OT_add_armature.bl_idname, icon="ARMATURE_DATA")
