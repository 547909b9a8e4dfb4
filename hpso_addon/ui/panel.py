"""The "Mocap" tab in the 3D viewport's sidebar."""

from __future__ import annotations

import textwrap

import bpy

# Characters a sidebar label of the default width shows: it cuts a longer one in the middle.
LABEL_CHARS = 40

# The export panel's buttons: each drawn only when its operator is registered.
EXPORT_OPERATORS = (
    ("HPSO_OT_export_bvh", "hpso.export_bvh", "Export BVH", "EXPORT"),
    ("HPSO_OT_export_fbx", "hpso.export_fbx", "Export FBX", "EXPORT"),
    ("HPSO_OT_retarget", "hpso.retarget", "Retarget", "ARMATURE_DATA"),
    ("HPSO_OT_smooth", "hpso.smooth", "Smooth Fit", "MOD_SMOOTH"),
)


class _MocapPanel:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Mocap"


class HPSO_PT_main(_MocapPanel, bpy.types.Panel):
    bl_label = "HPSO Mocap"
    bl_idname = "HPSO_PT_main"

    def draw(self, context):
        from ..blender import depth

        layout = self.layout
        s = context.scene.hpso
        col = layout.column(align=True)
        row = col.row(align=True)
        row.operator("hpso.import_cloud", text="Import Cloud Sequence", icon="IMPORT")
        row.operator("hpso.import_depth", text="Depth", icon="OUTLINER_OB_CAMERA")
        col.prop(s, "cloud")
        if s.cloud is not None:
            first, last = s.cloud.get("hpso_cloud_first"), s.cloud.get("hpso_cloud_last")
            col.label(text=f"{s.cloud.get('hpso_cloud_count', '?')} frames ({first}..{last}), "
                           f"{len(s.cloud.data.vertices)} points now")
            if "hpso_depth_source" in s.cloud:
                box = layout.box()
                box.label(text="Depth take: the fit cuts out the person", icon="OUTLINER_OB_CAMERA")
                frame = context.scene.frame_current
                kept = depth.kept_points(s.cloud, frame)
                if kept is not None:
                    box.label(text=f"{kept} points kept (frame {frame})")
                removed = depth.removed_objects(context.scene)
                row = box.row()
                row.prop(s, "show_removed")
                if s.show_removed and removed:
                    row.label(text=f"{sum(len(o.data.vertices) for o in removed)} points")
                row = box.row(align=True)
                row.prop(s, "volume", text="")
                row.operator("hpso.add_volume", text="", icon="ADD")
                if s.volume is not None:
                    box.prop(s, "use_volume")
                box.prop(s, "background")


def status_shown(s) -> bool:
    """Whether the Fit panel shows the status line: not while frames come in, when the bar
    and the line under it say the same (the window's status bar shows it whole)."""
    if not s.status:
        return False
    return not (s.is_running and s.progress_done > 0 and not s.status.startswith("stopping"))


def redraw(context) -> None:
    """Redraw the sidebars (the panel) and the status bar: an operator's modal timer changes
    what the panel shows, which Blender redraws only on an event over it otherwise (a frame
    change redraws the viewports by itself)."""
    for window in context.window_manager.windows:
        for area in window.screen.areas:
            if area.type == "STATUSBAR":
                area.tag_redraw()
            elif area.type == "VIEW_3D":
                for region in area.regions:
                    if region.type == "UI":
                        region.tag_redraw()


class HPSO_PT_subject(_MocapPanel, bpy.types.Panel):
    bl_label = "Subject"
    bl_parent_id = "HPSO_PT_main"

    def draw(self, context):
        from ..blender.armature import is_rig, subject_of
        from ..core.rig import limb_table

        layout = self.layout
        s = context.scene.hpso
        layout.prop(s, "subject_path")
        layout.operator("hpso.calibrate_subject", icon="MOD_LENGTH")
        layout.operator("hpso.add_armature", icon="ARMATURE_DATA")
        layout.prop(s, "armature")
        layout.prop(s, "enforce_limits")
        if is_rig(s.armature):
            try:
                subject = subject_of(s.armature) or {}
            except ValueError as exc:  # edited by hand: say so where the lengths would be
                layout.label(text=str(exc), icon="ERROR")
                subject = {}
            rows = limb_table(subject)
            if rows:  # the names take most of the width: "right upper arm" stays whole
                col = layout.column(align=True)
                head = col.split(factor=0.6)
                for text in ("", "L cm", "r cm"):
                    head.label(text=text)
                for label, length, radius in rows:
                    row = col.split(factor=0.6)
                    row.label(text=label)
                    row.label(text=f"{length * 100:.1f}")
                    row.label(text=f"{radius * 100:.1f}")


class HPSO_PT_fit(_MocapPanel, bpy.types.Panel):
    bl_label = "Fit"
    bl_parent_id = "HPSO_PT_main"

    def draw(self, context):
        from ..blender import fit_settings, keying
        from ..blender.armature import is_rig

        layout = self.layout
        s = context.scene.hpso
        col = layout.column()
        col.enabled = not s.is_running
        col.prop(s, "particles")
        col.prop(s, "method", expand=True)
        col.prop(s, "cost")
        col.prop(s, "seed")
        row = col.row(align=True)
        row.prop(s, "ranks")
        row.prop(s, "threads")
        col.prop(s, "use_viewpoint")
        if s.use_viewpoint:
            col.prop(s, "viewpoint", text="")
        col.prop(s, "use_scene_range")
        col.prop(s, "output_path")

        row = layout.row(align=True)
        row.scale_y = 1.4
        if s.is_running:
            row.operator("hpso.cancel_fit", icon="CANCEL")
            layout.progress(
                factor=s.progress_done / s.progress_total if s.progress_total else 0.0,
                type="BAR", text=f"{s.progress_done}/{s.progress_total or '?'} frames keyed",
            )
            layout.label(text=f"{s.progress_fps:.2f} frames/s keyed, error {s.progress_cost:.4g}")
        else:
            row.operator("hpso.fit_sequence", icon="PLAY")
            row.operator("hpso.fit_current_frame", icon="KEYFRAME")
            start = fit_settings.resume_from(context)
            if start is not None:  # a fit stopped short: carry on where its keys end
                layout.operator("hpso.resume_fit", text=f"Resume from Frame {start}", icon="FF")
            layout.operator("hpso.key_jsonl", icon="FILE")
        if status_shown(s):
            col = layout.column(align=True)
            for line in textwrap.wrap(s.status, LABEL_CHARS):
                col.label(text=line)

        if is_rig(s.armature):
            kept = s.armature.get(keying.KEPT_PROP)
            if kept is not None:
                layout.label(text=f"person: {int(kept[1])} points (frame {int(kept[0])})")
            costs = keying.keyed_costs(s.armature)
            if costs:
                box = layout.box()
                values = [c for _, c in costs]
                # one short line each: a sidebar label is cut in the middle where it is long
                box.label(text=f"{len(costs)} frames keyed")
                box.label(text=f"mean error {sum(values) / len(values):.3g}, "
                               f"worst {max(values):.3g}")
                current = dict(costs).get(context.scene.frame_current)
                if current is not None:
                    box.label(text=f"frame {context.scene.frame_current}: error {current:.4g}")
                worst = sorted(costs, key=lambda fc: -fc[1])[:5]
                box.label(text="worst frames:")
                flow = box.grid_flow(row_major=True, columns=2, align=True)
                for frame, cost in worst:
                    flow.label(text=f"frame {frame}")
                    flow.label(text=f"{cost:.4g}")


class HPSO_PT_export(_MocapPanel, bpy.types.Panel):
    bl_label = "Export"
    bl_parent_id = "HPSO_PT_main"

    def draw(self, context):
        layout = self.layout
        shown = 0
        for cls_name, op_id, text, icon in EXPORT_OPERATORS:
            if hasattr(bpy.types, cls_name):
                layout.operator(op_id, text=text, icon=icon)
                shown += 1
        if not shown:
            layout.label(text="No exporters registered")
