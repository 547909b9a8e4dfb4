"""BVH and FBX export: read back independently, the joints match the engine's FK.

BVH: parsed by ``tests/support/naive_bvh.py`` (no code shared with Blender's exporter), Y-up file
axes turned back to Blender's (BVH (x, y, z) -> Blender (x, -z, y)), units undone; every
joint of every frame within 1 mm of ``engine.fitting.model.forward_kinematics`` of the keyed
params.  FBX: re-imported with Blender's importer into a factory-empty scene; bone heads
give seven joints, and the three end joints (head top, wrists) are the leaf bones' heads
plus the subject's length along the imported bone's axis (FBX without leaf bones stores
no end points); within 1 mm, every frame.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

bpy = pytest.importorskip("bpy", reason="export tests need the bpy module")

from mathutils import Matrix  # noqa: E402

from engine import skeleton as sk  # noqa: E402
from engine.fitting import model  # noqa: E402
from tests.blender import blender_rigs as rigs  # noqa: E402
from tests.support import naive_bvh  # noqa: E402

pytestmark = pytest.mark.blender

TOL = 0.001  # metres
PARAMS = rigs.motion(12)
SUBJECT_JSON = {
    "lengths": {"clavicle": 0.46, "neck_top": 0.09, "head": 0.2, "l_shoulder": 0.17,
                "l_elbow": 0.31, "l_wrist": 0.25, "r_shoulder": 0.17, "r_elbow": 0.31,
                "r_wrist": 0.25},
    "radii": dict(sk.DEFAULT_RADII),
}
SUBJECT = model.Subject.from_mapping(SUBJECT_JSON)
TRUTH = model.forward_kinematics(PARAMS, SUBJECT)  # (F, 10, 3)
FPS = 25


def _scene_with_rig(placement: Matrix | None = None):
    ctx = rigs.fresh()
    ctx.scene.render.fps = FPS
    arm = rigs.hpso_rig(ctx, PARAMS, SUBJECT_JSON)
    if placement is not None:
        arm.matrix_world = placement
    return ctx, arm


def _bvh_joints(path, scale: float, y_up: bool = True) -> np.ndarray:
    bvh = naive_bvh.parse(path)
    out = np.empty((bvh.motion.shape[0], len(sk.JOINTS), 3))
    for f in range(bvh.motion.shape[0]):
        heads, ends = naive_bvh.forward_kinematics(bvh, f)
        pos = {b["head_joint"]: heads[b["name"]] for b in sk.BONES}
        pos.update(ends)  # End Sites: the head top and the wrists
        for i, name in enumerate(sk.JOINTS):
            v = np.asarray(pos[name]) / scale
            out[f, i] = (v[0], -v[2], v[1]) if y_up else v
    return out


@pytest.mark.parametrize("scale, factor", [("m", 1.0), ("cm", 100.0)])
def test_bvh_round_trip(tmp_path, scale, factor):
    from hpso_addon.blender import export

    ctx, arm = _scene_with_rig()
    path = export.export_bvh(ctx, arm, tmp_path / "take.bvh", scale=scale)
    got = _bvh_joints(path, factor)
    assert got.shape == TRUTH.shape
    err = np.linalg.norm(got - TRUTH, axis=-1)
    print(f"BVH {scale}: max joint error {1000 * err.max():.4f} mm over {len(got)} frames")
    assert err.max() < TOL

    bvh = naive_bvh.parse(path)
    assert bvh.frame_time == pytest.approx(1.0 / FPS, abs=1e-6)
    assert bvh.joints[0].name == "clavicle" and len(bvh.joints[0].channels) == 6
    assert all(len(j.channels) == 3 for j in bvh.joints[1:])  # root translation only
    # The rest (OFFSETs) is the T-pose: all-zero params, in the file's Y-up axes.
    rest = model.forward_kinematics(np.zeros(sk.N_DOF), SUBJECT)[0]
    for j in bvh.joints[1:]:
        b = sk.bone(j.name)
        parent = sk.bone(b["parent"])
        delta = rest[sk.JOINTS.index(b["head_joint"])] - rest[sk.JOINTS.index(parent["head_joint"])]
        np.testing.assert_allclose(j.offset / factor, (delta[0], delta[2], -delta[1]), atol=1e-6)
    assert rest[sk.JOINTS.index("l_wrist")][2] == pytest.approx(rest[0][2] + 0.46)  # arms level


def test_bvh_agrees_with_the_bvh_package(tmp_path):
    """A second, unrelated reader (PyPI ``bvh``) sees the same channels and frames."""
    import bvh as bvh_pkg

    from hpso_addon.blender import export

    ctx, arm = _scene_with_rig()
    path = export.export_bvh(ctx, arm, tmp_path / "take.bvh")
    ours = naive_bvh.parse(path)
    theirs = bvh_pkg.Bvh(path.read_text())
    assert theirs.nframes == len(PARAMS)
    assert theirs.frame_time == pytest.approx(ours.frame_time)
    for j in ours.joints:
        values = np.array(theirs.frames_joint_channels(j.name, j.channels), dtype=float)
        np.testing.assert_allclose(
            values, ours.motion[:, j.first_channel : j.first_channel + len(j.channels)]
        )


def test_bvh_placed_object_and_z_up(tmp_path):
    from hpso_addon.blender import export

    placement = Matrix.Translation((0.4, -1.0, 0.2)) @ Matrix.Rotation(math.radians(30), 4, "Z")
    ctx, arm = _scene_with_rig(placement)
    world = np.einsum("ij,fkj->fki", np.array(placement)[:3, :3], TRUTH) + np.array(placement)[:3, 3]
    got = _bvh_joints(export.export_bvh(ctx, arm, tmp_path / "y.bvh"), 1.0)
    assert np.linalg.norm(got - world, axis=-1).max() < TOL
    got_z = _bvh_joints(export.export_bvh(ctx, arm, tmp_path / "z.bvh", up="Z"), 1.0, y_up=False)
    assert np.linalg.norm(got_z - world, axis=-1).max() < TOL
    # a sub-range, and the temporary copy is gone
    export.export_bvh(ctx, arm, tmp_path / "part.bvh", frame_start=3, frame_end=5)
    assert naive_bvh.parse(tmp_path / "part.bvh").motion.shape[0] == 3
    assert [o.name for o in ctx.scene.objects] == [arm.name]
    assert len(bpy.data.armatures) == 1


def _fbx_global_settings(path) -> dict:
    from io_scene_fbx import parse_fbx

    root, _ = parse_fbx.parse(str(path))
    gs = next(e for e in root.elems if e.id == b"GlobalSettings")
    props = next(e for e in gs.elems if e.id == b"Properties70")
    return {p.props[0].decode(): p.props[4] for p in props.elems if len(p.props) > 4}


def _fcurves(obj):
    action = obj.animation_data.action
    out = []
    for layer in action.layers:
        for strip in layer.strips:
            for bag in strip.channelbags:
                out.extend(bag.fcurves)
    return out


@pytest.mark.parametrize("preset", ["unity", "unreal", "blender"])
def test_fbx_round_trip(tmp_path, preset):
    from hpso_addon.blender import export

    ctx, arm = _scene_with_rig()
    # a control bone that does not deform, and a second action: neither may be exported
    bpy.ops.object.mode_set(mode="EDIT")
    ctrl = arm.data.edit_bones.new("ctrl_not_deform")
    ctrl.head, ctrl.tail, ctrl.use_deform = (0, 0, 0), (0, 0.1, 0), False
    ctrl.parent = arm.data.edit_bones["clavicle"]
    bpy.ops.object.mode_set(mode="OBJECT")
    bpy.data.actions.new("unrelated_take").use_fake_user = True
    path = export.export_fbx(ctx, arm, tmp_path / f"take_{preset}.fbx", preset=preset)

    settings = _fbx_global_settings(path)
    expected = export.FBX_PRESETS[preset]
    up_axis = {"Y": 1, "Z": 2}[expected["axis_up"]]
    assert settings["UpAxis"] == up_axis
    if expected["apply_scale_options"] == "FBX_SCALE_ALL":
        assert settings["UnitScaleFactor"] == pytest.approx(100.0)  # metres declared
    else:
        assert settings["UnitScaleFactor"] == pytest.approx(1.0)  # centimetres

    ctx = rigs.fresh()
    ctx.scene.render.fps = FPS
    bpy.ops.import_scene.fbx(filepath=str(path), anim_offset=0.0)
    imported = [o for o in ctx.scene.objects if o.type == "ARMATURE"]
    assert len(imported) == 1
    a = imported[0]
    assert sorted(b.name for b in a.data.bones) == sorted(sk.LIMBS)  # no leaf, no ctrl
    assert len(bpy.data.actions) == 1  # only this action
    rot_curves = [fc for fc in _fcurves(a) if fc.data_path.endswith("rotation_quaternion")
                  or fc.data_path.endswith("rotation_euler")]
    assert rot_curves and all(len(fc.keyframe_points) == len(PARAMS) for fc in rot_curves)

    lengths = dict(zip(sk.LIMBS, SUBJECT.lengths))
    mw = a.matrix_world
    worst = 0.0
    for f in range(len(PARAMS)):
        ctx.scene.frame_set(1 + f)
        pos = {}
        for b in sk.BONES:
            pb = a.pose.bones[b["name"]]
            head = np.array(mw @ pb.head)
            pos[b["head_joint"]] = head
            axis = np.array((mw.to_3x3() @ pb.matrix.to_3x3()).col[1])
            pos.setdefault("_tail_" + b["name"], head + axis / np.linalg.norm(axis) * lengths[b["name"]])
        for i, name in enumerate(sk.JOINTS):
            p = pos.get(name, pos.get("_tail_" + name))
            worst = max(worst, float(np.linalg.norm(p - TRUTH[f, i])))
    print(f"FBX {preset}: max joint error {1000 * worst:.4f} mm")
    assert worst < TOL


def test_export_errors(tmp_path):
    from hpso_addon.blender import export

    ctx, arm = _scene_with_rig()
    empty = bpy.data.objects.new("Empty", None)
    with pytest.raises(export.ExportError, match="not an armature"):
        export.export_bvh(ctx, empty, tmp_path / "x.bvh")
    with pytest.raises(export.ExportError, match="scale"):
        export.export_bvh(ctx, arm, tmp_path / "x.bvh", scale="mm")
    with pytest.raises(export.ExportError, match="expected a .fbx"):
        export.export_fbx(ctx, arm, tmp_path / "x.bvh")
    with pytest.raises(export.ExportError, match="does not exist"):
        export.export_fbx(ctx, arm, tmp_path / "missing" / "x.fbx")
    with pytest.raises(export.ExportError, match="preset"):
        export.export_fbx(ctx, arm, tmp_path / "x.fbx", preset="maya")
    with pytest.raises(export.ExportError, match="empty"):
        export.export_bvh(ctx, arm, tmp_path / "x.bvh", frame_start=5, frame_end=2)


# ---------------------------------------------------------------------------- operators


def test_operators_export_retarget_smooth(addon, tmp_path):
    from engine.fitting import smooth
    from hpso_addon.blender import keying

    ctx = bpy.context
    ctx.scene.render.fps = FPS
    rng = np.random.default_rng(5)
    noisy = model.clip(PARAMS + rng.normal(0.0, 3.0, PARAMS.shape) * model.IS_ANGLE)
    arm = rigs.hpso_rig(ctx, noisy, SUBJECT_JSON)
    ctx.scene.hpso.armature = arm
    ctx.view_layer.objects.active = arm

    assert bpy.ops.hpso.export_bvh(filepath=str(tmp_path / "op.bvh"), scale="cm") == {"FINISHED"}
    got = _bvh_joints(tmp_path / "op.bvh", 100.0)
    want = model.forward_kinematics(noisy, SUBJECT)
    assert np.linalg.norm(got - want, axis=-1).max() < TOL
    assert bpy.ops.hpso.export_fbx(filepath=str(tmp_path / "op.fbx"), preset="unreal") == {"FINISHED"}
    assert (tmp_path / "op.fbx").stat().st_size > 1000
    with pytest.raises(RuntimeError, match=r"op.fbx: expected a .bvh file name$"):
        bpy.ops.hpso.export_bvh(filepath=str(tmp_path / "op.fbx"))  # reported, one line

    before = np.array([keying.params_at_frame(arm, 1 + f) for f in range(len(PARAMS))])
    assert bpy.ops.hpso.smooth(strength=0.6) == {"FINISHED"}
    after = np.array([keying.params_at_frame(arm, 1 + f) for f in range(len(PARAMS))])
    j_before = smooth.jitter(model.forward_kinematics(before, SUBJECT))
    j_after = smooth.jitter(model.forward_kinematics(after, SUBJECT))
    assert j_after < 0.6 * j_before
    assert (after >= model.LO - 1e-4).all() and (after <= model.HI + 1e-4).all()
    shift_curve = [fc for fc in _fcurves(arm) if fc.data_path == '["hpso_smooth_shift"]']
    assert shift_curve and len(shift_curve[0].keyframe_points) == len(PARAMS)

    target = rigs.mixamo_rig(ctx)
    ctx.view_layer.objects.active = target
    assert bpy.ops.hpso.retarget(bone_map="mixamo") == {"FINISHED"}
    assert target.animation_data.action is not None
    with pytest.raises(RuntimeError, match="none.json: no such bone map"):
        bpy.ops.hpso.retarget(bone_map="FILE", map_path=str(tmp_path / "none.json"))


def test_bvh_of_a_retargeted_character(tmp_path):
    """The script's default with --retarget: the character (a cm rig under a turned, 0.01
    scaled object) exported as BVH holds its world joint positions, in metres."""
    from hpso_addon.blender import export, retarget

    ctx, arm = _scene_with_rig()
    char = rigs.mixamo_rig(ctx)
    retarget.retarget(ctx, arm, char, "mixamo")
    path = export.export_bvh(ctx, char, tmp_path / "char.bvh")
    bvh = naive_bvh.parse(path)
    assert bvh.motion.shape[0] == len(PARAMS)
    worst = 0.0
    for f in range(len(PARAMS)):
        ctx.scene.frame_set(1 + f)
        heads, _ = naive_bvh.forward_kinematics(bvh, f)
        for name in ("mixamorig:LeftArm", "mixamorig:LeftForeArm", "mixamorig:RightHand",
                     "mixamorig:Head", "mixamorig:Hips"):
            v = heads[name]
            want = np.array(char.matrix_world @ char.pose.bones[name].head)
            worst = max(worst, float(np.linalg.norm(np.array((v[0], -v[2], v[1])) - want)))
    print(f"character BVH: max joint error {1000 * worst:.4f} mm")
    assert worst < TOL
