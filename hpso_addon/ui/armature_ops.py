"""Add > Armature > HPSO Armature: the 24-dof rig from the engine's model table."""

from __future__ import annotations

import json
from pathlib import Path

import bpy
from bpy.props import StringProperty


def read_subject(path: str) -> dict:
    """A subject JSON as a dict, or ValueError with one line naming the file."""
    p = Path(bpy.path.abspath(path))
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ValueError(f"{p}: no such file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{p}: not a readable subject JSON ({exc})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{p}: expected an object with 'lengths' and 'radii'")
    return data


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
                subject = read_subject(path)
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
