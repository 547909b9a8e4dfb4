"""Add Capture Volume: a cube Empty the user moves and scales; its world box is the fit's
``--volume`` (``blender.fit_settings.volume_bounds``)."""

from __future__ import annotations

import bpy


class HPSO_OT_add_volume(bpy.types.Operator):
    """Add a box (an Empty) that bounds where the engine looks for the person in a depth
    take; move and scale it around the person"""

    bl_idname = "hpso.add_volume"
    bl_label = "Add Capture Volume"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        from ..blender import depth
        from ..core import sensor

        s = context.scene.hpso
        box = bpy.data.objects.new("Capture Volume", None)
        box.empty_display_type = "CUBE"
        box.empty_display_size = 1.0
        if s.cloud is not None and depth.WORLD_PROP in s.cloud:
            matrix = [list(s.cloud[depth.WORLD_PROP][4 * r:4 * r + 4]) for r in range(4)]
            box.location, box.scale = sensor.default_box(matrix)
        else:
            box.location, box.scale = (0.0, 0.0, 1.1), (1.0, 1.0, 1.1)
        (context.collection or context.scene.collection).objects.link(box)
        s.volume, s.use_volume = box, True
        return {"FINISHED"}
