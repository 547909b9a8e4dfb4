"""The model table and forward kinematics against hand-worked poses."""

from __future__ import annotations

import json

import numpy as np
import pytest

from engine import skeleton as sk
from engine.errors import InputError
from engine.fitting import model

S = model.Subject()
L = dict(zip(sk.LIMBS, S.lengths))


def joints(**dofs):
    p = np.zeros(sk.N_DOF)
    for name, v in dofs.items():
        p[sk.dof_index(name)] = v
    return dict(zip(sk.JOINTS, model.forward_kinematics(p, S)[0]))


def test_table_shape():
    assert len(sk.DOFS) == 24 and len(set(sk.DOF_NAMES)) == 24
    assert len(sk.JOINTS) == 10 and len(sk.LIMBS) == 9
    assert sum(1 for d in sk.DOFS if d["kind"] == "t") == 3
    # per-phase counts: root position 3, orientation 3, trunk/neck/head 6, shoulders 10, elbows 2
    counts = [len(sk.phase_dofs(k)) for k in range(1, 6)]
    assert counts == [3, 6, 12, 22, 24]
    for d in sk.DOFS:
        assert d["lo"] < d["hi"] and d["lo"] <= d["canonical"] <= d["hi"], d["name"]
    assert (sk.DOFS[sk.dof_index("l_elbow_rx")]["lo"], sk.DOFS[sk.dof_index("l_elbow_rx")]["hi"]) == (0.0, 145.0)
    json.dumps(sk.table())  # the header carries it


def test_rest_frames_right_handed():
    for r in model.REST:
        assert np.allclose(r.T @ r, np.eye(3))
        assert np.isclose(np.linalg.det(r), 1.0)


def test_rest_pose_is_t_pose():
    j = joints()
    assert np.allclose(j["root"], 0)
    assert np.allclose(j["clavicle"], [0, 0, L["clavicle"]])
    assert np.allclose(j["head"], [0, 0, L["clavicle"] + L["neck_top"] + L["head"]])
    arm = L["l_shoulder"] + L["l_elbow"] + L["l_wrist"]
    assert np.allclose(j["l_wrist"], [arm, 0, L["clavicle"]])
    assert np.allclose(j["r_wrist"], [-arm, 0, L["clavicle"]])


def test_root_translation_and_forward_lean():
    j = joints(root_tx=1.0, root_ty=2.0, root_tz=0.5, root_rx=90.0)
    # +90 about the trunk's local X leans the trunk forward (towards -Y, the facing side)
    assert np.allclose(j["root"], [1.0, 2.0, 0.5])
    assert np.allclose(j["clavicle"], [1.0, 2.0 - L["clavicle"], 0.5], atol=1e-12)


def test_yaw_turns_the_body_about_vertical():
    j = joints(root_ry=90.0)
    # local Y is the trunk axis (world Z): yaw keeps the trunk upright and turns the arms
    assert np.allclose(j["clavicle"], [0, 0, L["clavicle"]])
    assert abs(j["l_wrist"][2] - L["clavicle"]) < 1e-12
    assert np.isclose(np.linalg.norm(j["l_wrist"][:2]), L["l_shoulder"] + L["l_elbow"] + L["l_wrist"])


def test_elbow_flexion_swings_forearm_forward_on_both_sides():
    for side, sign in (("l", 1), ("r", -1)):
        j = joints(**{f"{side}_elbow_rx": 90.0})
        elbow, wrist = j[f"{side}_elbow"], j[f"{side}_wrist"]
        assert np.allclose(wrist - elbow, [0, -L[f"{side}_wrist"], 0], atol=1e-12)
        assert np.isclose(elbow[0], sign * (L[f"{side}_shoulder"] + L[f"{side}_elbow"]))


def test_shoulder_abduction_lowers_arms_symmetrically():
    j = joints(l_shoulder_rz=-90.0, r_shoulder_rz=90.0)
    for side in "lr":
        sh, wr = j[f"{side}_shoulder"], j[f"{side}_wrist"]
        assert np.allclose(wr - sh, [0, 0, -(L[f"{side}_elbow"] + L[f"{side}_wrist"])], atol=1e-12)


def test_batched_equals_single_and_lengths_hold():
    rng = np.random.default_rng(3)
    p = model.LO + rng.random((50, 24)) * (model.HI - model.LO)
    batch = model.forward_kinematics(p, S)
    for i in (0, 17, 49):
        assert np.allclose(batch[i], model.forward_kinematics(p[i], S)[0])
    a, b = model.segments(p, S)
    assert np.allclose(np.linalg.norm(b - a, axis=2), S.lengths[None, :])


def test_euler_matches_blender_convention():
    a = np.array([[0.3, 0.5, 0.7]])
    rx, ry, rz = (model._axis_rot(a[:, k], k)[0] for k in range(3))
    assert np.allclose(model.euler_matrix(a, "XYZ")[0], rz @ ry @ rx)
    assert np.allclose(model.euler_matrix(a, "ZXY")[0], ry @ rx @ rz)


@pytest.mark.parametrize(
    "data, problem",
    [
        ([], "JSON object"),
        ({"lengths": {"clavicle": 0.5}}, "missing limb"),
        ({"lengths": dict(sk.DEFAULT_LENGTHS, head=-0.1)}, "outside the plausible"),
        ({"lengths": dict(sk.DEFAULT_LENGTHS, head=0.0)}, "outside the plausible"),
        ({"lengths": dict(sk.DEFAULT_LENGTHS, head=40.0)}, "outside the plausible"),
        ({"lengths": dict(sk.DEFAULT_LENGTHS, head="long")}, "not a finite number"),
        ({"lengths": sk.DEFAULT_LENGTHS, "radii": dict(sk.DEFAULT_RADII, leg=0.1)},
         "unknown limb"),
        ({}, "no 'lengths'"),
        ({"lengths": None, "radii": sk.DEFAULT_RADII}, "no 'lengths'"),
        ({"lengths": dict(sk.DEFAULT_LENGTHS, head=10**400)}, "outside the plausible"),
    ],
)
def test_subject_validation(tmp_path, data, problem):
    f = tmp_path / "subject file.json"
    f.write_text(json.dumps(data))
    with pytest.raises(InputError) as exc:
        model.Subject.load(f)
    assert str(f) in str(exc.value) and problem in str(exc.value)


def test_subject_round_trip(tmp_path):
    s = model.Subject(lengths=S.lengths * 1.1, radii=S.radii)
    s.save(tmp_path / "s.json")
    back = model.Subject.load(tmp_path / "s.json")
    assert np.allclose(back.lengths, s.lengths) and np.allclose(back.radii, s.radii)
    with pytest.raises(InputError, match="no such file"):
        model.Subject.load(tmp_path / "absent.json")
