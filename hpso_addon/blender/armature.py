"""Build the 24-dof rig from the engine's model table (``rig.bone_specs``).

Bones are named for the limbs (by child joint, as the engine names them), each bone's
``EditBone.matrix`` is the engine's rest frame (limb along +Y) so posing with
``rotation_euler`` = dof angles reproduces the engine's FK; locked axes, Limit Rotation
constraints (local space) and IK limits all come from the same table.
"""

from __future__ import annotations

import json
from pathlib import Path

import bpy
from mathutils import Matrix

from ..core import rig

SUBJECT_PROP = "hpso_subject"
RIG_PROP = "hpso_rig"
LIMIT_CONSTRAINT = "HPSO limits"


def _rest_matrix(spec: rig.BoneSpec) -> Matrix:
    x, y, z = spec.axes
    h = spec.head
    return Matrix((
        (x[0], y[0], z[0], h[0]),
        (x[1], y[1], z[1], h[1]),
        (x[2], y[2], z[2], h[2]),
        (0.0, 0.0, 0.0, 1.0),
    ))


def build_armature(
    context: bpy.types.Context,
    subject: dict | None = None,
    name: str = "HPSO_Armature",
    *,
    enforce_limits: bool = False,
) -> bpy.types.Object:
    """Create and link the rig; ``subject`` is ``{"lengths": {...}, "radii": {...}}`` or None.

    Every bone gets a Limit Rotation constraint with the engine's limits; it is enabled
    where it provably never changes a legal pose (``rig.limit_constraint_exact``: neck,
    head, collars, elbows) and, with ``enforce_limits``, on the trunk and shoulders too.
    The subject used (defaults filled in) is stored as JSON in the object's
    ``hpso_subject`` custom property, so fits and exports know the lengths.
    """
    specs = rig.bone_specs(subject)
    stored = {"lengths": {s.name: s.length for s in specs}, "radii": rig.subject_radii(subject)}

    data = bpy.data.armatures.new(name)
    data.display_type = "STICK"
    obj = bpy.data.objects.new(name, data)
    (context.collection or context.scene.collection).objects.link(obj)
    obj.show_in_front = True
    obj[RIG_PROP] = 1
    obj[SUBJECT_PROP] = json.dumps(stored, sort_keys=True)

    view_layer = context.view_layer
    previous_mode = context.object.mode if context.object else "OBJECT"
    if previous_mode != "OBJECT":
        bpy.ops.object.mode_set(mode="OBJECT")
    for other in list(view_layer.objects.selected):
        other.select_set(False)
    view_layer.objects.active = obj
    obj.select_set(True)

    bpy.ops.object.mode_set(mode="EDIT")
    edit_bones = data.edit_bones
    for spec in specs:
        eb = edit_bones.new(spec.name)
        eb.head = (0.0, 0.0, 0.0)
        eb.tail = (0.0, spec.length, 0.0)
        eb.matrix = _rest_matrix(spec)
        if spec.parent is not None:
            eb.parent = edit_bones[spec.parent]
            eb.use_connect = True
    bpy.ops.object.mode_set(mode="OBJECT")

    for spec in specs:
        pb = obj.pose.bones[spec.name]
        pb.rotation_mode = spec.order
        pb.lock_rotation = tuple(i < 0 for i in spec.dof)
        pb.lock_location = (spec.parent is not None,) * 3
        pb.lock_scale = (True, True, True)
        pb.lock_rotation_w = True
        con = pb.constraints.new("LIMIT_ROTATION")
        con.name = LIMIT_CONSTRAINT
        con.owner_space = "LOCAL"
        con.euler_order = spec.order
        con.use_transform_limit = True
        # On the trunk and shoulders the constraint may clamp a legal pose (it keeps one
        # of two Euler decompositions, see rig.limit_constraint_exact), so there it is on
        # only on request; the fit's keys are inside the limits by construction.
        con.enabled = enforce_limits or rig.limit_constraint_exact(spec)
        for k, axis in enumerate(rig.AXES):
            setattr(con, f"use_limit_{axis}", True)
            setattr(con, f"min_{axis}", spec.lo[k])
            setattr(con, f"max_{axis}", spec.hi[k])
            locked = spec.dof[k] < 0
            setattr(pb, f"lock_ik_{axis}", locked)
            setattr(pb, f"use_ik_limit_{axis}", not locked)
            setattr(pb, f"ik_min_{axis}", spec.lo[k])
            setattr(pb, f"ik_max_{axis}", spec.hi[k])
    return obj


def subject_of(obj: bpy.types.Object) -> dict | None:
    """The subject stored on a rig built by ``build_armature`` (None if absent); a
    ``ValueError`` naming the rig if the property was edited into something else."""
    text = obj.get(SUBJECT_PROP)
    if not isinstance(text, str):
        return None
    try:
        subject = json.loads(text)
    except ValueError:
        subject = None
    if not (isinstance(subject, dict) and isinstance(subject.get("lengths"), dict)):
        raise ValueError(f"{obj.name}: its '{SUBJECT_PROP}' property is not a subject (JSON "
                         "with limb lengths); add the HPSO armature again")
    return subject


def is_rig(obj: bpy.types.Object | None) -> bool:
    return obj is not None and obj.type == "ARMATURE" and RIG_PROP in obj


def set_limits_enabled(obj: bpy.types.Object, enabled: bool) -> None:
    """``True``: every Limit Rotation constraint on (hand posing); ``False``: back to the
    default, on only where it is exact (IK limits always apply)."""
    specs = {s.name: s for s in rig.bone_specs(subject_of(obj))}
    for pb in obj.pose.bones:
        con = pb.constraints.get(LIMIT_CONSTRAINT)
        if con is not None and pb.name in specs:
            con.enabled = enabled or rig.limit_constraint_exact(specs[pb.name])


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


def rebuild_rig(obj: bpy.types.Object, subject: dict) -> None:
    """Give an HPSO rig the lengths (and stored radii) of ``subject``, keeping its keys.

    The edit bones are re-laid from the model table exactly as ``build_armature`` lays
    them; pose bones, their channels, constraints and the action are untouched, so every
    keyed rotation (and the root's keyed location) means the same dof values as before.
    """
    specs = rig.bone_specs(subject)
    view_layer = bpy.context.view_layer
    previous = view_layer.objects.active
    mode = previous.mode if previous is not None else "OBJECT"
    if mode != "OBJECT":
        bpy.ops.object.mode_set(mode="OBJECT")
    view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode="EDIT")
    ebs = obj.data.edit_bones
    for spec in specs:  # parents first, so a connected child follows its parent's tail
        eb = ebs[spec.name]
        eb.use_connect = False
        eb.head = (0.0, 0.0, 0.0)
        eb.tail = (0.0, spec.length, 0.0)
        eb.matrix = _rest_matrix(spec)
    for spec in specs:
        if spec.parent is not None:
            ebs[spec.name].use_connect = True
    bpy.ops.object.mode_set(mode="OBJECT")
    obj[SUBJECT_PROP] = json.dumps(
        {"lengths": {s.name: s.length for s in specs}, "radii": rig.subject_radii(subject)},
        sort_keys=True)
    view_layer.objects.active = previous
    if previous is not None and mode != "OBJECT":
        bpy.ops.object.mode_set(mode=mode)
