"""Frame records → pose channels → keyframes (main thread only).

Only the channels that carry a dof are keyed (24 F-curves: 21 rotation axes plus the
root's location), so locked axes stay at zero and every F-curve maps to one dof.  The
frame's cost is keyed too, as the ``hpso_cost`` custom property of the armature object,
which gives the per-frame error curve in the Graph Editor and the panel.  A record of a
sensor take carries ``kept`` (points kept as the person): the last one is ``KEPT_PROP``.
"""

from __future__ import annotations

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
