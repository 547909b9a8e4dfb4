"""Retargeting onto a Rigify metarig, a Mixamo-named rig and a generated Rigify rig.

Tolerances (stated in docs/blender.md), per frame, both arms:

* direction of the target's upper arm (shoulder -> elbow) and forearm (elbow -> wrist)
  within DIR_TOL_DEG of ours;
* elbow and wrist positions, measured from the target's shoulder, within POS_TOL_M of
  ours after scaling ours by the target/source arm-length ratio (what remains is the
  targets' different upper-arm : forearm proportions);
* the root bone's head moves by that ratio times our root's displacement, within 1 mm.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

bpy = pytest.importorskip("bpy", reason="retarget tests need the bpy module")

from engine import skeleton as sk  # noqa: E402
from engine.fitting import model  # noqa: E402
from tests.blender import blender_rigs as rigs  # noqa: E402

pytestmark = pytest.mark.blender

DIR_TOL_DEG = 0.5
POS_TOL_M = 0.02
PARAMS = rigs.motion(10)
SUBJECT = model.Subject()
JOINTS = model.forward_kinematics(PARAMS, SUBJECT)
J = {n: JOINTS[:, i] for i, n in enumerate(sk.JOINTS)}

# target kind -> (builder, preset, per side: (upper arm bone, forearm bone, hand-side bone
# whose head is the wrist or None to use the forearm's tail), root bone)
ARMS = {
    "metarig": {"l": ("upper_arm.L", "forearm.L"), "r": ("upper_arm.R", "forearm.R")},
    "mixamo": {"l": ("mixamorig:LeftArm", "mixamorig:LeftForeArm"),
               "r": ("mixamorig:RightArm", "mixamorig:RightForeArm")},
    # the generated rig: measure the deform bones the FK controls drive
    "rigify": {"l": ("DEF-upper_arm.L", "DEF-forearm.L", "DEF-hand.L"),
               "r": ("DEF-upper_arm.R", "DEF-forearm.R", "DEF-hand.R")},
}


def _angle(a, b) -> np.ndarray:
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip((a * b).sum(-1), -1.0, 1.0)))


def _build(kind):
    from hpso_addon.blender import retarget

    ctx = rigs.fresh()
    src = rigs.hpso_rig(ctx, PARAMS)
    if kind == "mixamo":
        tgt, preset = rigs.mixamo_rig(ctx), "mixamo"
    elif kind == "metarig":
        tgt, preset = rigs.rigify_metarig(ctx), "rigify_metarig"
    else:
        _, tgt = rigs.rigify_generated(ctx)
        preset = "rigify"
    bmap = retarget.load_map(preset)
    rest_root = np.array(tgt.matrix_world @ tgt.data.bones[bmap.root].head_local)
    result = retarget.retarget(ctx, src, tgt, bmap)
    return ctx, src, tgt, bmap, result, rest_root


def _measure(kind):
    ctx, src, tgt, bmap, result, rest_root = _build(kind)
    assert result.frames == (1, len(PARAMS))
    out = {"dir": [], "pos": [], "root": []}
    for f in range(len(PARAMS)):
        ctx.scene.frame_set(1 + f)
        for side in "lr":
            bones = ARMS[kind][side]
            sh, el = rigs.world_head_tail(tgt, bones[0])
            el2, wr = rigs.world_head_tail(tgt, bones[1])
            if len(bones) == 3:
                wr = rigs.world_head_tail(tgt, bones[2])[0]
            el = el2  # the forearm's head is the elbow (a metarig's arm is connected)
            s_sh, s_el, s_wr = (J[f"{side}_{j}"][f] for j in ("shoulder", "elbow", "wrist"))
            out["dir"] += [_angle(el - sh, s_el - s_sh), _angle(wr - el, s_wr - s_el)]
            k = result.scale
            out["pos"] += [np.linalg.norm((el - sh) - k * (s_el - s_sh)),
                           np.linalg.norm((wr - sh) - k * (s_wr - s_sh))]
        root = np.array(tgt.matrix_world @ tgt.pose.bones[bmap.root].head)
        out["root"].append(np.linalg.norm((root - rest_root) - result.scale * (J["root"][f] - J["root"][0])))
    return {k: np.array(v) for k, v in out.items()}, result


@pytest.fixture(scope="module", params=["metarig", "mixamo"])
def measured(request):
    return request.param, *_measure(request.param)


def test_arms_follow(measured):
    kind, m, result = measured
    print(f"{kind}: proportion {result.scale:.3f}; direction max {m['dir'].max():.3f} deg; "
          f"shoulder-relative position max {1000 * m['pos'].max():.1f} mm, "
          f"mean {1000 * m['pos'].mean():.1f} mm; root max {1000 * m['root'].max():.3f} mm")
    assert m["dir"].max() < DIR_TOL_DEG
    assert m["pos"].max() < POS_TOL_M
    assert m["root"].max() < 0.001
    assert 0.5 < result.scale < 1.5 and abs(result.scale - 1.0) > 0.01  # truly rescaled


def test_generated_rigify_fk_controls():
    m, result = _measure("rigify")
    print(f"rigify generated: direction max {m['dir'].max():.3f} deg; position max "
          f"{1000 * m['pos'].max():.1f} mm; root max {1000 * m['root'].max():.3f} mm")
    assert m["dir"].max() < DIR_TOL_DEG
    assert m["pos"].max() < POS_TOL_M


def test_rest_pose_difference_is_corrected():
    """Without the rest alignment an A-pose target's arms would hang 35 degrees low."""
    from hpso_addon.blender import retarget

    ctx = rigs.fresh()
    src = rigs.hpso_rig(ctx, PARAMS[:2])
    tgt = rigs.mixamo_rig(ctx)
    bmap = retarget.load_map("mixamo")
    bmap.align = set()
    retarget.retarget(ctx, src, tgt, bmap)
    ctx.scene.frame_set(1)
    sh, el = rigs.world_head_tail(tgt, "mixamorig:LeftArm")
    assert _angle(el - sh, J["l_elbow"][0] - J["l_shoulder"][0]) > 20.0


def test_user_map_and_errors(tmp_path):
    from hpso_addon.blender import retarget

    ctx = rigs.fresh()
    src = rigs.hpso_rig(ctx, PARAMS[:3])
    tgt = rigs.mixamo_rig(ctx)
    # a user-edited map: only the left arm, saved and loaded back as JSON
    bmap = retarget.load_map("mixamo")
    bmap.bones = {k: v for k, v in bmap.bones.items() if k in ("l_elbow", "l_wrist")}
    bmap.align = {"l_elbow", "l_wrist"}
    path = tmp_path / "my_map.json"
    retarget.save_map(bmap, path)
    loaded = retarget.load_map(path)
    assert loaded.bones == bmap.bones and loaded.root == "mixamorig:Hips"
    res = retarget.retarget(ctx, src, tgt, loaded)
    assert res.bones == 2
    ctx.scene.frame_set(3)
    sh, el = rigs.world_head_tail(tgt, "mixamorig:LeftArm")
    assert _angle(el - sh, J["l_elbow"][2] - J["l_shoulder"][2]) < DIR_TOL_DEG

    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"bones": {"l_elbow": "NoSuchBone"}}))
    with pytest.raises(retarget.RetargetError, match="NoSuchBone"):
        retarget.retarget(ctx, src, tgt, bad)
    bad.write_text("{oops")
    with pytest.raises(retarget.RetargetError, match="bad.json: not valid JSON"):
        retarget.load_map(bad)
    with pytest.raises(retarget.RetargetError, match="no such bone map"):
        retarget.load_map("no_such_preset")
    with pytest.raises(retarget.RetargetError, match="same armature"):
        retarget.retarget(ctx, src, src, "mixamo")


def test_presets_parse_and_name_our_bones():
    from hpso_addon.blender import retarget

    names = retarget.preset_names()
    assert {"rigify_metarig", "rigify", "mixamo"} <= set(names)
    for name in names:
        bmap = retarget.load_map(name)
        assert set(bmap.bones) <= set(sk.LIMBS), name
        assert bmap.root


def test_mapped_root_turns_and_moves():
    """A user map whose root bone is also mapped: the hips take the trunk's turn and move."""
    from hpso_addon.blender import retarget

    ctx = rigs.fresh()
    src = rigs.hpso_rig(ctx, PARAMS)
    tgt = rigs.mixamo_rig(ctx)
    bmap = retarget.parse_map({"root": "mixamorig:Hips", "bones": {
        "clavicle": "mixamorig:Hips", "l_elbow": "mixamorig:LeftArm",
        "l_wrist": "mixamorig:LeftForeArm", "r_elbow": "mixamorig:RightArm",
        "r_wrist": "mixamorig:RightForeArm"}, "align": ["l_elbow", "l_wrist", "r_elbow", "r_wrist"]},
        "user map")
    hips_rest = tgt.matrix_world.to_quaternion() @ tgt.data.bones["mixamorig:Hips"].matrix_local.to_quaternion()
    trunk_rest = src.data.bones["clavicle"].matrix_local.to_quaternion()
    rest_head = np.array(tgt.matrix_world @ tgt.data.bones["mixamorig:Hips"].head_local)
    res = retarget.retarget(ctx, src, tgt, bmap, root_mode="rest")
    for f in range(len(PARAMS)):
        ctx.scene.frame_set(1 + f)
        hips = tgt.matrix_world.to_quaternion() @ tgt.pose.bones["mixamorig:Hips"].matrix.to_quaternion()
        trunk = src.pose.bones["clavicle"].matrix.to_quaternion()
        turn_t = hips @ hips_rest.inverted()
        turn_s = trunk @ trunk_rest.inverted()
        assert np.degrees(turn_t.rotation_difference(turn_s).angle) < 0.05
        head = np.array(tgt.matrix_world @ tgt.pose.bones["mixamorig:Hips"].head)
        # "rest" mode: offset from our rig's rest root (the origin) scaled onto the rest head
        np.testing.assert_allclose(head, rest_head + res.scale * J["root"][f], atol=1e-4)
        sh, el = rigs.world_head_tail(tgt, "mixamorig:LeftArm")
        assert _angle(el - sh, J["l_elbow"][f] - J["l_shoulder"][f]) < DIR_TOL_DEG
