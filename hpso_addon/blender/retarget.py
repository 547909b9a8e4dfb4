"""Retarget the fitted rig's motion onto another armature and bake it to keys there.

The map (``presets/*.json`` or a user-edited copy) names, for each of our bones, the
target bone that should follow it, plus the target bone that carries the root
translation::

    {"name": "...", "root": "spine",
     "bones": {"clavicle": "spine.001", "l_elbow": "upper_arm.L", ...},
     "align": ["l_elbow", "l_wrist", ...],
     "properties": {"upper_arm_parent.L": {"IK_FK": 1.0}}}

Per frame and mapped pair (source bone s, target bone t), in world space::

    R_t = R_s_pose @ R_s_rest^-1 @ C @ R_t_rest

i.e. the target turns, from its own rest, by the same world rotation the source made
from its rest, so differing bone rolls cancel out.  ``C`` corrects for differing rest
*poses* on the bones listed in ``align``: the shortest-arc rotation taking the target's
rest bone direction onto ours (an A-pose arm onto our T-pose arm), so the target's limb
points where ours points, whatever its rest.  Bones not aligned (the spine, neck and head
by default) keep their own rest shape (a curved spine stays curved) and copy the turn.

The root bone's head follows our root joint: ``head_t = rest_head_t + k (root_s(f) -
root_s(start))`` with ``k`` the target/source arm-length ratio (proportions), so the
character starts where it stands and moves as far as the subject did, at its own scale.

Bones are solved parents first and converted to local channels with Blender's own
``Object.convert_space`` after a view-layer update, so parents driven by constraints
(Rigify's MCH chains) are honoured; the result is keyed on every frame (own per-frame
keying, Euler channels kept continuous, quaternions kept in one hemisphere).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import bpy
from mathutils import Matrix, Quaternion, Vector

Report = Callable[[set, str], None] | None

PRESET_DIR = Path(__file__).resolve().parents[1] / "presets"
# Our bones whose lengths set the proportion ratio (upper arms and forearms).
ARM_BONES = ("l_elbow", "l_wrist", "r_elbow", "r_wrist")
ROOT_MODES = ("first_frame", "rest", "none")


class RetargetError(Exception):
    """A one-line reason the retarget cannot run (bad map, rig or range)."""


@dataclass
class BoneMap:
    name: str
    root: str | None
    bones: dict[str, str]
    align: set[str] = field(default_factory=set)
    properties: dict[str, dict[str, float]] = field(default_factory=dict)
    source: str = ""


def preset_names() -> list[str]:
    """Shipped presets (file stems in ``presets/``)."""
    return sorted(p.stem for p in PRESET_DIR.glob("*.json"))


def _fail(source: str, problem: str) -> RetargetError:
    return RetargetError(f"{source}: {problem}")


def parse_map(data: object, source: str = "bone map") -> BoneMap:
    """Validate a bone-map mapping (see the module notes) into a ``BoneMap``."""
    if not isinstance(data, dict):
        raise _fail(source, "a bone map must be a JSON object")
    unknown = set(data) - {"name", "description", "root", "bones", "align", "properties",
                           "target_kind"}
    if unknown:
        raise _fail(source, f"unknown key(s) {sorted(unknown)}")
    bones = data.get("bones")
    if not isinstance(bones, dict) or not bones:
        raise _fail(source, "'bones' must be a non-empty object of our bone -> target bone")
    for ours, theirs in bones.items():
        if not isinstance(ours, str) or not isinstance(theirs, str) or not theirs:
            raise _fail(source, f"'bones': {ours!r} -> {theirs!r} is not a pair of names")
    if len(set(bones.values())) != len(bones):
        raise _fail(source, "'bones': two of our bones map onto the same target bone")
    root = data.get("root")
    if root is not None and not isinstance(root, str):
        raise _fail(source, "'root' must be a target bone name or null")
    align = data.get("align", [])
    if not isinstance(align, list) or not all(isinstance(a, str) for a in align):
        raise _fail(source, "'align' must be a list of our bone names")
    stray = set(align) - set(bones)
    if stray:
        raise _fail(source, f"'align' names bone(s) not in 'bones': {sorted(stray)}")
    props = data.get("properties", {})
    if not isinstance(props, dict) or not all(
        isinstance(v, dict) and all(isinstance(x, (int, float)) for x in v.values())
        for v in props.values()
    ):
        raise _fail(source, "'properties' must be {target bone: {property: number}}")
    return BoneMap(
        name=str(data.get("name", source)), root=root, bones=dict(bones), align=set(align),
        properties={k: {p: float(x) for p, x in v.items()} for k, v in props.items()},
        source=source,
    )


def load_map(preset_or_path: str | Path) -> BoneMap:
    """A shipped preset by name (``"rigify_metarig"``, ``"mixamo"``...) or a JSON file."""
    text = str(preset_or_path)
    path = Path(text)
    if not path.suffix and (PRESET_DIR / f"{text}.json").is_file():
        path = PRESET_DIR / f"{text}.json"
    try:
        raw = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise _fail(str(path), f"no such bone map (presets: {', '.join(preset_names())})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise _fail(str(path), f"cannot read: {exc}") from None
    try:
        data = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise _fail(str(path), f"not valid JSON: {exc}") from None
    return parse_map(data, str(path))


def save_map(bone_map: BoneMap, path: str | Path) -> None:
    """Write a map as JSON, for the user to edit."""
    data = {"name": bone_map.name, "root": bone_map.root, "bones": bone_map.bones,
            "align": sorted(bone_map.align), "properties": bone_map.properties}
    Path(path).write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")


# ---------------------------------------------------------------------------- geometry


def _world_rest(obj, bone) -> tuple[Quaternion, Vector, Vector]:
    """World rest rotation, head and unit direction of a bone (object scale removed)."""
    mw = obj.matrix_world
    rot = (mw.to_quaternion() @ bone.matrix_local.to_quaternion()).normalized()
    head = mw @ bone.head_local
    direction = (mw.to_3x3() @ (bone.tail_local - bone.head_local)).normalized()
    return rot, head, direction


def _world_pose_rot(obj, pb) -> Quaternion:
    return (obj.matrix_world.to_quaternion() @ pb.matrix.to_quaternion()).normalized()


def _depth(bone) -> int:
    d = 0
    while bone.parent is not None:
        bone = bone.parent
        d += 1
    return d


def _length_world(obj, bone) -> float:
    return (obj.matrix_world.to_3x3() @ (bone.tail_local - bone.head_local)).length


def proportion(src_obj, tgt_obj, bone_map: BoneMap) -> float:
    """Target/source length ratio over the mapped upper arms and forearms (else all)."""
    pairs = [(s, t) for s, t in bone_map.bones.items() if s in ARM_BONES] or list(
        bone_map.bones.items()
    )
    ls = sum(_length_world(src_obj, src_obj.data.bones[s]) for s, _ in pairs)
    lt = sum(_length_world(tgt_obj, tgt_obj.data.bones[t]) for _, t in pairs)
    if ls <= 0.0:
        raise RetargetError(f"{src_obj.name}: mapped bones have zero length")
    return lt / ls


def _key_rotation(pb, basis_rot: Quaternion, frame: int, prev: dict) -> None:
    mode = pb.rotation_mode
    if mode == "QUATERNION":
        q = basis_rot.copy()
        last = prev.get(pb.name)
        if last is not None and last.dot(q) < 0.0:
            q.negate()
        pb.rotation_quaternion = q
        prev[pb.name] = q
        pb.keyframe_insert("rotation_quaternion", frame=frame, group=pb.name)
    elif mode == "AXIS_ANGLE":
        axis, angle = basis_rot.to_axis_angle()
        pb.rotation_axis_angle = (angle, *axis)
        pb.keyframe_insert("rotation_axis_angle", frame=frame, group=pb.name)
    else:
        last = prev.get(pb.name)
        e = basis_rot.to_euler(mode, last) if last is not None else basis_rot.to_euler(mode)
        pb.rotation_euler = e
        prev[pb.name] = e.copy()
        pb.keyframe_insert("rotation_euler", frame=frame, group=pb.name)


# ---------------------------------------------------------------------------- retarget


@dataclass
class RetargetResult:
    frames: tuple[int, int]
    bones: int
    scale: float
    action: str


def retarget(
    context,
    src_obj,
    tgt_obj,
    bone_map: BoneMap | str | Path,
    *,
    frame_start: int | None = None,
    frame_end: int | None = None,
    root_mode: str = "first_frame",
    scale: float | None = None,
    action_name: str | None = None,
    report: Report = None,
) -> RetargetResult:
    """Bake ``src_obj``'s motion onto ``tgt_obj`` through ``bone_map``, one key per frame.

    ``scale`` overrides the proportion ratio for the root translation; ``root_mode``:
    ``"first_frame"`` (moves relative to the first frame, from the target's rest place),
    ``"rest"`` (relative to the source's rest root) or ``"none"`` (no translation).
    A new action (``action_name``, default "<target>_retarget") receives the keys; the
    target's own action, if it had one, keeps a fake user (it stays in the file, to put
    back from the Action Editor) and is named in the report.
    """
    if not isinstance(bone_map, BoneMap):
        bone_map = load_map(bone_map)
    for obj, what in ((src_obj, "source"), (tgt_obj, "target")):
        if obj is None or getattr(obj, "type", None) != "ARMATURE":
            raise RetargetError(f"{what} {getattr(obj, 'name', obj)!r} is not an armature")
    if src_obj == tgt_obj:
        raise RetargetError("source and target are the same armature")
    if root_mode not in ROOT_MODES:
        raise RetargetError(f"root_mode must be one of {ROOT_MODES}, got {root_mode!r}")
    missing_src = [s for s in bone_map.bones if s not in src_obj.data.bones]
    if missing_src:
        raise _fail(bone_map.source, f"{src_obj.name} has no bone(s) {missing_src}")
    missing = [t for t in bone_map.bones.values() if t not in tgt_obj.data.bones]
    if bone_map.root is not None and bone_map.root not in tgt_obj.data.bones:
        missing.append(bone_map.root)
    if missing:
        raise _fail(bone_map.source, f"target {tgt_obj.name} has no bone(s) {missing}")
    ad = src_obj.animation_data
    if ad is None or ad.action is None:
        raise RetargetError(f"{src_obj.name} has no animation to retarget")
    a0, a1 = ad.action.frame_range
    start = int(round(a0)) if frame_start is None else int(frame_start)
    end = int(round(a1)) if frame_end is None else int(frame_end)
    if end < start:
        raise RetargetError(f"frame range {start}..{end} is empty")
    k = proportion(src_obj, tgt_obj, bone_map) if scale is None else float(scale)

    for obj in (src_obj, tgt_obj):
        if abs(obj.matrix_world.determinant()) < 1e-12:
            raise RetargetError(f"{obj.name}: its object transform has a zero scale (not "
                                "invertible); apply or reset its scale first")

    scene = context.scene
    view_layer = context.view_layer
    src_root = next(b for b in src_obj.data.bones if b.parent is None)

    # Rest data and alignment corrections, fixed for the whole bake.
    pairs = []  # (src bone, tgt pose bone, rest factor) in target hierarchy order
    for s, t in sorted(bone_map.bones.items(), key=lambda st: _depth(tgt_obj.data.bones[st[1]])):
        s_rot, _, s_dir = _world_rest(src_obj, src_obj.data.bones[s])
        t_rot, _, t_dir = _world_rest(tgt_obj, tgt_obj.data.bones[t])
        corr = t_dir.rotation_difference(s_dir) if s in bone_map.align else Quaternion()
        # R_t = R_s_pose @ (R_s_rest^-1 @ C @ R_t_rest): the bracket is constant.
        pairs.append((s, tgt_obj.pose.bones[t], s_rot.inverted() @ corr @ t_rot))
    root_pb = tgt_obj.pose.bones[bone_map.root] if bone_map.root else None
    _, root_rest_head, _ = (
        _world_rest(tgt_obj, root_pb.bone) if root_pb is not None else (None, None, None)
    )
    src_rest_root = src_obj.matrix_world @ src_root.head_local

    # A fresh action on the target, so the source's keys elsewhere stay untouched.
    tgt_ad = tgt_obj.animation_data or tgt_obj.animation_data_create()
    own = tgt_ad.action
    if own is not None:
        own.use_fake_user = True  # not lost when the file is saved without a user of it
    action = bpy.data.actions.new(action_name or f"{tgt_obj.name}_retarget")
    tgt_ad.action = action
    for bone_name, values in bone_map.properties.items():
        pb = tgt_obj.pose.bones.get(bone_name)
        if pb is not None:
            for prop, value in values.items():
                pb[prop] = value

    mw_t = tgt_obj.matrix_world
    mw_t_rot_inv = mw_t.to_quaternion().inverted()
    mw_t_inv = mw_t.inverted()
    prev: dict = {}
    current = scene.frame_current
    first_root = None
    try:
        for frame in range(start, end + 1):
            scene.frame_set(frame)
            src_rot = {s: _world_pose_rot(src_obj, src_obj.pose.bones[s]) for s, _, _ in pairs}
            root_now = src_obj.matrix_world @ src_obj.pose.bones[src_root.name].head
            if first_root is None:
                first_root = root_now.copy()
            if root_pb is not None and root_mode != "none":
                ref = first_root if root_mode == "first_frame" else src_rest_root
                head_w = root_rest_head + k * (root_now - ref)
                pose_rot = mw_t_rot_inv @ _world_pose_rot(tgt_obj, root_pb)
                if root_pb.name in bone_map.bones.values():
                    s = next(s for s, t in bone_map.bones.items() if t == root_pb.name)
                    fac = next(f for s2, _, f in pairs if s2 == s)
                    pose_rot = mw_t_rot_inv @ src_rot[s] @ fac
                m = Matrix.Translation(mw_t_inv @ head_w) @ pose_rot.to_matrix().to_4x4()
                basis = tgt_obj.convert_space(
                    pose_bone=root_pb, matrix=m, from_space="POSE", to_space="LOCAL"
                )
                root_pb.location = basis.to_translation()
                root_pb.keyframe_insert("location", frame=frame, group=root_pb.name)
                _key_rotation(root_pb, basis.to_quaternion(), frame, prev)
                view_layer.update()
            for s, pb, fac in pairs:
                if pb == root_pb and root_mode != "none":
                    continue
                pose_rot = mw_t_rot_inv @ src_rot[s] @ fac
                m = Matrix.Translation(pb.matrix.translation) @ pose_rot.to_matrix().to_4x4()
                basis = tgt_obj.convert_space(
                    pose_bone=pb, matrix=m, from_space="POSE", to_space="LOCAL"
                )
                _key_rotation(pb, basis.to_quaternion(), frame, prev)
                view_layer.update()
    finally:
        scene.frame_set(current)
    n = len(pairs)
    msg = (f"retargeted {src_obj.name} -> {tgt_obj.name} ({bone_map.name}): frames "
           f"{start}-{end}, {n} bones, proportion {k:.3f}")
    if own is not None and own != action:
        msg += f"; its own action {own.name!r} is kept (fake user)"
    if report is not None:
        report({"INFO"}, msg)
    else:
        print(msg)
    return RetargetResult(frames=(start, end), bones=n, scale=k, action=action.name)
