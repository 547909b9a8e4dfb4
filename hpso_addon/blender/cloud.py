"""Import a point-cloud sequence as ONE object whose points follow the timeline.

The mesh holds only the current frame's points (the path is on the object,
``hpso_cloud_path``); a persistent ``frame_change_pre`` handler swaps in the frame the scene
moves to, read lazily through a small LRU cache (``cloud_io.FrameCache``), and ``load_post``
refreshes every cloud of a reopened file; a cloud hidden both in the viewport and in
renders is not updated (``show_frame`` brings it to the frame when it is shown).  A Geometry Nodes "Mesh to Points" modifier draws
the vertices as points.  ``register_handlers`` / ``unregister_handlers`` install them.
"""

from __future__ import annotations

from pathlib import Path

import bpy
from bpy.app.handlers import persistent

from ..core import cloud as cloud_io

PATH_PROP = "hpso_cloud_path"
SHOWN_PROP = "hpso_cloud_shown"
NODE_GROUP = "HPSO Cloud Points"
CACHE = cloud_io.FrameCache(capacity=16)


def _points_node_group(radius: float) -> bpy.types.NodeTree:
    ng = bpy.data.node_groups.get(NODE_GROUP)
    if ng is not None:
        return ng
    ng = bpy.data.node_groups.new(NODE_GROUP, "GeometryNodeTree")
    ng.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    ng.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    gin = ng.nodes.new("NodeGroupInput")
    gout = ng.nodes.new("NodeGroupOutput")
    to_points = ng.nodes.new("GeometryNodeMeshToPoints")
    to_points.inputs["Radius"].default_value = radius
    gin.location, to_points.location, gout.location = (-300, 0), (0, 0), (300, 0)
    ng.links.new(gin.outputs[0], to_points.inputs["Mesh"])
    ng.links.new(to_points.outputs["Points"], gout.inputs[0])
    return ng


def resolved_path(obj: bpy.types.Object) -> str:
    """The object's sequence path, with Blender's ``//`` (relative to the .blend) resolved."""
    return str(Path(bpy.path.abspath(obj[PATH_PROP])).resolve())


def show_frame(obj: bpy.types.Object, frame: int, *, force: bool = False) -> int:
    """Put sequence frame ``frame``'s points into the object's mesh; returns the count.

    Between two frames of a strided sequence the earlier one is shown; a frame outside the
    sequence or in a gap shows no points (``core.cloud.CloudSequence.shown_at``).
    """
    if not force and obj.get(SHOWN_PROP) == frame:
        return len(obj.data.vertices)
    pts = CACHE.points(resolved_path(obj), frame)
    mesh = obj.data
    mesh.clear_geometry()
    if pts is not None and len(pts):
        mesh.vertices.add(len(pts))
        mesh.vertices.foreach_set("co", pts.ravel())
    mesh.update()
    obj[SHOWN_PROP] = frame
    return 0 if pts is None else len(pts)


def cloud_objects(scene: bpy.types.Scene) -> list[bpy.types.Object]:
    return [o for o in scene.objects if o.type == "MESH" and PATH_PROP in o]


@persistent
def on_frame_change(scene: bpy.types.Scene, depsgraph=None) -> None:
    for obj in cloud_objects(scene):
        if obj.hide_viewport and obj.hide_render:
            continue
        try:
            show_frame(obj, scene.frame_current)
        except cloud_io.InputError as exc:
            # A handler must not raise on every frame; say it once per object and frame.
            print(f"HPSO: {exc}")
            obj[SHOWN_PROP] = scene.frame_current


@persistent
def on_load_post(*_args) -> None:
    CACHE.forget()
    for scene in bpy.data.scenes:
        settings = getattr(scene, "hpso", None)
        if settings is not None and settings.is_running:
            settings.is_running = False  # saved mid-fit: that engine is gone
            settings.status = "the fit running when this file was saved did not finish"
        for obj in cloud_objects(scene):
            obj.pop(SHOWN_PROP, None)
        on_frame_change(scene)


HANDLERS = ((bpy.app.handlers.frame_change_pre, on_frame_change),
            (bpy.app.handlers.load_post, on_load_post))


def register_handlers() -> None:
    for handlers, fn in HANDLERS:
        # Replace any stale copy (same name) left by a previous enable of the add-on.
        for old in [h for h in handlers if getattr(h, "__name__", "") == fn.__name__
                    and getattr(h, "__module__", "") == fn.__module__]:
            handlers.remove(old)
        handlers.append(fn)


def unregister_handlers() -> None:
    for handlers, fn in HANDLERS:
        while fn in handlers:
            handlers.remove(fn)


def load(
    context: bpy.types.Context,
    filepath: str,
    *,
    set_scene_range: bool = True,
    point_radius: float = 0.006,
    report=None,
) -> bpy.types.Object:
    """Import ``filepath`` (.npz, a folder of frames, or one frame file) as one object.

    Raises ``cloud_io.InputError`` (one line naming the file and problem) on bad input.
    """
    path = str(Path(filepath).resolve())
    CACHE.forget(path)
    seq = CACHE.sequence(path)
    if len(seq) == 0:
        raise cloud_io.InputError(path, "the sequence has no frames")
    name = Path(path).stem if Path(path).suffix else Path(path).name
    mesh = bpy.data.meshes.new(f"{name}_points")
    obj = bpy.data.objects.new(name, mesh)
    (context.collection or context.scene.collection).objects.link(obj)
    obj[PATH_PROP] = path
    obj["hpso_cloud_first"] = seq.frames[0]
    obj["hpso_cloud_last"] = seq.frames[-1]
    obj["hpso_cloud_count"] = len(seq)
    if seq.fps:
        obj["hpso_cloud_fps"] = seq.fps
    mod = obj.modifiers.new("HPSO Points", "NODES")
    mod.node_group = _points_node_group(point_radius)

    for i, vp in enumerate(seq.viewpoints):
        empty = bpy.data.objects.new(f"{name}_sensor_{i}", None)
        empty.empty_display_type = "CONE"
        empty.empty_display_size = 0.15
        empty.location = tuple(float(v) for v in vp)
        empty.parent = obj
        empty["hpso_sensor"] = i
        (context.collection or context.scene.collection).objects.link(empty)

    scene = context.scene
    if set_scene_range:
        scene.frame_start = seq.frames[0]
        scene.frame_end = seq.frames[-1]
        if seq.fps:
            scene.render.fps = max(1, round(seq.fps))
            scene.render.fps_base = scene.render.fps / seq.fps
        if scene.frame_current < scene.frame_start or scene.frame_current > scene.frame_end:
            scene.frame_current = seq.frames[0]
    try:
        shown, problem = show_frame(obj, scene.frame_current, force=True), None
    except cloud_io.InputError as exc:  # this frame is bad; the take may still be good
        if len(seq) == 1:  # its one frame is the file: nothing half-imported stays
            _remove(obj)
            raise
        obj[SHOWN_PROP] = scene.frame_current
        shown, problem = 0, str(exc)
    if report is not None:
        if problem is None:
            report({"INFO"}, f"Imported {len(seq)} frames from {Path(path).name} "
                             f"({shown} points on frame {scene.frame_current})")
        else:
            report({"WARNING"}, f"Imported {len(seq)} frames from {Path(path).name}; "
                                f"{problem} (a fit skips such a frame)")
    return obj


def _remove(obj: bpy.types.Object) -> None:
    """Delete an imported cloud object, its sensor empties and its mesh."""
    mesh = obj.data
    for child in list(obj.children):
        bpy.data.objects.remove(child)
    bpy.data.objects.remove(obj)
    bpy.data.meshes.remove(mesh)
