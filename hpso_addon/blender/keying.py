"""Frame records → pose channels → keyframes (main thread only).

Only the channels that carry a dof are keyed (24 F-curves: 21 rotation axes plus the
root's location), so locked axes stay at zero and every F-curve maps to one dof.  The
frame's cost is keyed too, as the ``hpso_cost`` custom property of the armature object,
which gives the per-frame error curve in the Graph Editor and the panel.  A record of a
sensor take carries ``kept`` (points kept as the person): the last one is ``KEPT_PROP``.

``key_records`` keys many records at once: per F-curve one ``keyframe_points.add`` and
``foreach_set`` (new keys get the interpolation, handle and key types ``keyframe_insert``
gives them, then ``FCurve.update`` sorts them and computes the handles); ``key_record``
keys one record with ``keyframe_insert``.  Both give the same keys.
"""

from __future__ import annotations

import array
from collections.abc import Sequence

import bpy

from ..core import rig
from .armature import subject_of

COST_PROP = "hpso_cost"
KEPT_PROP = "hpso_kept"  # [frame, points kept as the person] of the last keyed sensor frame
_SPEC_CACHE: dict[str, list[rig.BoneSpec]] = {}


def _specs(arm_obj: bpy.types.Object) -> list[rig.BoneSpec]:
    key = arm_obj.get("hpso_subject", "")
    if key not in _SPEC_CACHE:
        _SPEC_CACHE[key] = rig.bone_specs(subject_of(arm_obj))
    return _SPEC_CACHE[key]


def missing_bones(arm_obj: bpy.types.Object) -> list[str]:
    """The rig's bones that are not on ``arm_obj`` any more (renamed or deleted)."""
    bones = arm_obj.pose.bones
    return [spec.name for spec in _specs(arm_obj) if spec.name not in bones]


def apply_params(arm_obj: bpy.types.Object, params: list[float]) -> None:
    """Pose the rig (no keys) from 24 values in degrees and metres."""
    for name, ch in rig.pose_channels(params, _specs(arm_obj)).items():
        pb = arm_obj.pose.bones[name]
        pb.rotation_euler = ch["rotation"]
        if ch["location"] is not None:
            pb.location = ch["location"]


def key_record(arm_obj: bpy.types.Object, record: dict, frame: int | None = None) -> None:
    """Key one wire ``frame`` record on the rig at ``frame`` (default: the record's frame)."""
    if record.get("type", "frame") != "frame":
        raise ValueError(f"not a frame record: type {record.get('type')!r}")
    frame = int(record["frame"] if frame is None else frame)
    specs = _specs(arm_obj)
    apply_params(arm_obj, record["params"])
    for spec in specs:
        pb = arm_obj.pose.bones[spec.name]
        for k, i in enumerate(spec.dof):
            if i >= 0:
                pb.keyframe_insert("rotation_euler", index=k, frame=frame, group=spec.name)
        if spec.parent is None:
            pb.keyframe_insert("location", frame=frame, group=spec.name)
    arm_obj[COST_PROP] = float(record["cost"])
    arm_obj.keyframe_insert(f'["{COST_PROP}"]', frame=frame, group="HPSO fit")
    if isinstance(record.get("kept"), int):
        arm_obj[KEPT_PROP] = [frame, int(record["kept"])]


def key_records(arm_obj: bpy.types.Object, records: Sequence[dict]) -> None:
    """Key many wire ``frame`` records on the rig, each at its own frame (a frame keyed
    before gets the new values), in one pass per F-curve; the rig is left in the last pose."""
    records = list(records)
    for rec in records:
        if rec.get("type", "frame") != "frame":
            raise ValueError(f"not a frame record: type {rec.get('type')!r}")
    if not records:
        return
    channels = _channel_values(arm_obj, records)
    curves = _curves_by_channel(arm_obj)
    if any(key not in curves for key in channels):
        # The first key of a channel creates its F-curve (and the action, its slot, the
        # bone's group) as Blender does it; the rest go in one batch.
        key_record(arm_obj, records[0])
        records = records[1:]
        if not records:
            return
        channels = _channel_values(arm_obj, records)
        curves = _curves_by_channel(arm_obj)
    frames = [float(int(rec["frame"])) for rec in records]
    new_key = _new_key_settings()
    for key, values in channels.items():
        _add_keys(curves[key], frames, values, new_key)
    last = records[-1]
    apply_params(arm_obj, last["params"])
    arm_obj[COST_PROP] = float(last["cost"])
    kept = [rec for rec in records if isinstance(rec.get("kept"), int)]
    if kept:
        arm_obj[KEPT_PROP] = [int(kept[-1]["frame"]), int(kept[-1]["kept"])]


def _channel_values(arm_obj, records) -> dict[tuple[str, int], list[float]]:
    """(data path, index) -> the value of every record, for each channel ``key_record`` keys."""
    specs = _specs(arm_obj)
    out: dict[tuple[str, int], list[float]] = {}
    for rec in records:
        poses = rig.pose_channels(rec["params"], specs)
        for spec in specs:
            ch = poses[spec.name]
            base = f'pose.bones["{spec.name}"]'
            for k, i in enumerate(spec.dof):
                if i >= 0:
                    out.setdefault((f"{base}.rotation_euler", k), []).append(ch["rotation"][k])
            if spec.parent is None:
                for k in range(3):
                    out.setdefault((f"{base}.location", k), []).append(ch["location"][k])
        out.setdefault((f'["{COST_PROP}"]', 0), []).append(float(rec["cost"]))
    return out


def _curves_by_channel(arm_obj) -> dict[tuple[str, int], bpy.types.FCurve]:
    ad = arm_obj.animation_data
    if ad is None or ad.action is None:
        return {}
    return {(fc.data_path, fc.array_index): fc for fc in _fcurves(arm_obj)}


def _new_key_settings() -> dict[str, tuple[str, int]]:
    """The enum values ``keyframe_insert`` gives a new key (the user's preferences and the
    scene's key type): name -> (identifier, the integer ``foreach_set`` takes)."""
    edit = bpy.context.preferences.edit
    tool = getattr(bpy.context.scene, "tool_settings", None)
    props = bpy.types.Keyframe.bl_rna.properties
    handle = edit.keyframe_new_handle_type
    wanted = {
        "interpolation": edit.keyframe_new_interpolation_type,
        "handle_left_type": handle, "handle_right_type": handle,
        "type": getattr(tool, "keyframe_type", "KEYFRAME"),
    }
    return {name: (value, props[name].enum_items[value].value) for name, value in wanted.items()}


APPEND_ONE_BY_ONE = 8  # up to this many keys after the last one: set per key, not per array


def _add_keys(fc: bpy.types.FCurve, frames: list[float], values: list[float],
              new_key: dict[str, tuple[str, int]]) -> None:
    """Key ``values`` at ``frames`` on ``fc``: a frame already keyed gets the new value (as
    ``keyframe_insert`` replaces it), the others are added; then sorted and handled.

    Handles start one frame either side at the key's value, as ``keyframe_insert`` sets
    them; ``update()`` then computes the automatic ones."""
    points = fc.keyframe_points
    old = len(points)
    ascending = all(a < b for a, b in zip(frames, frames[1:]))
    if (ascending and len(frames) <= APPEND_ONE_BY_ONE
            and (old == 0 or frames[0] > points[old - 1].co[0] + 0.5)):
        # A fit streaming in: a few keys after the last one.  Touch only those (the
        # whole-array path below costs as much as there are keys already).
        points.add(len(frames))
        for j, (f, v) in enumerate(zip(frames, values)):
            key = points[old + j]
            key.co = (f, v)
            key.handle_left = (f - 1.0, v)
            key.handle_right = (f + 1.0, v)
            for name, (identifier, _) in new_key.items():
                setattr(key, name, identifier)
        fc.update()
        return
    co = array.array("f", bytes(8 * old))
    points.foreach_get("co", co)
    left = array.array("f", bytes(8 * old))
    right = array.array("f", bytes(8 * old))
    points.foreach_get("handle_left", left)
    points.foreach_get("handle_right", right)
    at = dict(zip(map(round, co[0::2]), range(old)))
    extra = 0
    for f, v in zip(frames, values):
        i = at.get(int(f))
        if i is None:  # a new key, appended
            i = old + extra
            extra += 1
            at[int(f)] = i
            for arr in (co, left, right):
                arr.extend((0.0, 0.0))
        co[2 * i], co[2 * i + 1] = f, v
        left[2 * i], left[2 * i + 1] = f - 1.0, v
        right[2 * i], right[2 * i + 1] = f + 1.0, v
    if extra:
        points.add(extra)
    points.foreach_set("co", co)
    points.foreach_set("handle_left", left)
    points.foreach_set("handle_right", right)
    if extra:
        n = old + extra
        for name, (_, value) in new_key.items():
            ints = array.array("i", bytes(4 * n))
            points.foreach_get(name, ints)
            ints[old:] = array.array("i", [value] * extra)
            points.foreach_set(name, ints)
    fc.update()


def params_at_frame(arm_obj: bpy.types.Object, frame: int) -> list[float]:
    """The 24 parameters the rig's animation holds at ``frame`` (evaluated F-curves)."""
    specs = _specs(arm_obj)
    ad = arm_obj.animation_data
    channels = {s.name: {"rotation": [0.0, 0.0, 0.0], "location": [0.0, 0.0, 0.0]} for s in specs}
    if ad is None or ad.action is None:
        raise ValueError(f"{arm_obj.name} has no keyed pose")
    found = False
    for fc in _fcurves(arm_obj):
        path = fc.data_path
        if not path.startswith('pose.bones["'):
            continue
        bone = path[len('pose.bones["'):path.index('"]')]
        if bone not in channels:
            continue
        if path.endswith(".rotation_euler"):
            channels[bone]["rotation"][fc.array_index] = fc.evaluate(frame)
            found = True
        elif path.endswith(".location"):
            channels[bone]["location"][fc.array_index] = fc.evaluate(frame)
    if not found:
        raise ValueError(f"{arm_obj.name} has no keyed rotations")
    return rig.params_from_channels(channels, specs)


def _fcurves(obj: bpy.types.Object):
    """The F-curves of the object's action (Blender 4.4+ slotted actions or legacy)."""
    action = obj.animation_data.action
    legacy = getattr(action, "fcurves", None)
    if legacy is not None and len(legacy):
        return list(legacy)
    # AnimData.action_slot is Blender 4.4+; on 4.2/4.3 an action with no F-curves left
    # (every key deleted) ends here and has no slots either.
    slot = getattr(obj.animation_data, "action_slot", None)
    out = []
    for layer in getattr(action, "layers", ()):
        for strip in layer.strips:
            bag = strip.channelbag(slot) if slot is not None else None
            if bag is not None:
                out.extend(bag.fcurves)
    return out


def keyed_costs(arm_obj: bpy.types.Object) -> list[tuple[int, float]]:
    """(frame, cost) of every keyed frame, from the ``hpso_cost`` F-curve."""
    if arm_obj.animation_data is None or arm_obj.animation_data.action is None:
        return []
    for fc in _fcurves(arm_obj):
        if fc.data_path == f'["{COST_PROP}"]':
            return [(int(round(k.co[0])), float(k.co[1])) for k in fc.keyframe_points]
    return []
