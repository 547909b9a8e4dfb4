"""BVH reader (engine.io.bvh) and role mapping (engine.evaluation.roles)."""

from __future__ import annotations

import numpy as np
import pytest

from engine import skeleton as sk
from engine.errors import InputError
from engine.evaluation import roles
from engine.io import bvh
from tests.support import naive_bvh

# Three joints, channels in three different orders, an End Site; values chosen so the
# world positions can be worked out by hand (see test_three_joint_positions).
THREE = """HIERARCHY
ROOT A
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT B
  {
    OFFSET 0 1 0
    CHANNELS 3 Zrotation Yrotation Xrotation
    JOINT C
    {
      OFFSET 1 0 0
      CHANNELS 2 Xrotation Zrotation
      End Site
      {
        OFFSET 0 0 2
      }
    }
  }
}
MOTION
Frames: 3
Frame Time: 0.04
0 0 0 0 0 0 0 0 0 0 0
1 2 3 90 0 0 0 0 90 0 0
0 0 0 0 0 0 0 0 0 90 90
"""


def _three(tmp_path):
    p = tmp_path / "three.bvh"
    p.write_text(THREE)
    return bvh.load(p)


def test_three_joint_structure(tmp_path):
    m = _three(tmp_path)
    assert m.names == ["A", "B", "C", "C/End Site"]
    assert [j.parent for j in m.joints] == [-1, 0, 1, 2]
    assert m.n_frames == 3 and m.fps == pytest.approx(25.0)
    assert m.joints[2].channels == ("Xrotation", "Zrotation")
    assert m.joints[3].end_site and m.data.shape == (3, 11)


def test_three_joint_positions(tmp_path):
    pos, _ = _three(tmp_path).world()
    # Frame 0: offsets only.
    np.testing.assert_allclose(pos[0], [[0, 0, 0], [0, 1, 0], [1, 1, 0], [1, 1, 2]], atol=1e-12)
    # Frame 1: root at (1,2,3) turned 90 about Z ((x,y) -> (-y,x)); B turned 90 about X.
    #   B = (1,2,3) + Rz(0,1,0) = (0,2,3);  C = B + Rz Rx (1,0,0) = B + (0,1,0) = (0,3,3)
    #   End = C + Rz Rx (0,0,2) = C + Rz (0,-2,0) = C + (2,0,0) = (2,3,3)
    np.testing.assert_allclose(pos[1], [[1, 2, 3], [0, 2, 3], [0, 3, 3], [2, 3, 3]], atol=1e-12)
    # Frame 2: C's channels "Xrotation Zrotation" at 90, 90 compose as Rx @ Rz:
    #   Rx Rz (0,0,2) = Rx (0,0,2) = (0,-2,0) -> End = (1,1,0) + (0,-2,0).  (Rz @ Rx would
    #   give (2,0,0).)
    np.testing.assert_allclose(pos[2, 3], [1, -1, 0], atol=1e-12)


def test_matches_independent_reader_on_three(tmp_path):
    m = _three(tmp_path)
    ref = naive_bvh.parse(tmp_path / "three.bvh")
    pos, _ = m.world()
    for f in range(3):
        heads, ends = naive_bvh.forward_kinematics(ref, f)
        for name in "ABC":
            np.testing.assert_allclose(pos[f, m.index(name)], heads[name], atol=1e-9)
        np.testing.assert_allclose(pos[f, 3], ends["C"], atol=1e-9)


@pytest.mark.parametrize("text,problem", [
    ("HIERARCHY\nROOT A\n{\n OFFSET 0 0 0\n}\n", "no MOTION"),
    (THREE.replace("Frames: 3", "Frames: 4"), "declares 4 frames but has 3"),
    (THREE.replace("Frames: 3", "Frames: 2"), "declares 2 frames but has 3"),
    (THREE.replace("0 0 0 0 0 0 0 0 0 90 90", "0 0 0 0 0 0 0 0 0 90"), "frame 2"),
    (THREE.replace("OFFSET 1 0 0", "OFFSET 1 x 0"), "line 12"),
    (THREE.replace("Xrotation Zrotation", "Xrotation Wrotation"), "unknown channel"),
    (THREE.replace("1 2 3 90", "1 2 nan 90"), "not finite"),
])
def test_bad_files_name_file_and_problem(tmp_path, text, problem):
    p = tmp_path / "bad.bvh"
    p.write_text(text)
    with pytest.raises(InputError) as exc:
        bvh.load(p)
    assert str(p) in str(exc.value) and problem in str(exc.value)
    assert "\n" not in str(exc.value)


def _real_files(shared):
    files = sorted(shared.rglob("*.bvh"))
    if not files:
        pytest.skip(f"no BVH files under {shared}")
    return files


def test_real_files_bone_lengths_constant(shared_mocap):
    for path in _real_files(shared_mocap):
        m = bvh.load(path)
        pos, _ = m.world()
        for i, j in enumerate(m.joints):
            if j.parent < 0:
                continue
            cols = [j.first_channel + k for k, c in enumerate(j.channels) if "position" in c]
            if cols and np.ptp(m.data[:, cols], axis=0).max() > 0:
                continue   # a moving translation (the hips under a floor root)
            length = np.linalg.norm(pos[:, i] - pos[:, j.parent], axis=1)
            assert np.ptp(length) < 1e-6 * max(1.0, length.max()), (path.name, j.name)


def test_real_files_match_independent_reader(shared_mocap):
    import bvh as bvh_package  # the PyPI 'bvh' parser: an independent channel read

    for path in _real_files(shared_mocap)[:3]:
        m = bvh.load(path)
        ref = naive_bvh.parse(path)
        pos, _ = m.world(np.array([0, m.n_frames // 2]))
        for k, f in enumerate([0, m.n_frames // 2]):
            heads, _ = naive_bvh.forward_kinematics(ref, f)
            for name, h in heads.items():
                np.testing.assert_allclose(pos[k, m.index(name)], h, atol=1e-6)
        pkg = bvh_package.Bvh(path.read_text())
        assert pkg.nframes == m.n_frames
        np.testing.assert_allclose(np.array(pkg.frames[-1], dtype=float), m.data[-1])


EXPECT = {
    "bandai_namco": {"root": "Hips", "clavicle": "Neck", "neck_top": "Head",
                     "head": "Head/End Site", "l_shoulder": "UpperArm_L",
                     "l_elbow": "LowerArm_L", "l_wrist": "Hand_L", "r_shoulder": "UpperArm_R",
                     "r_elbow": "LowerArm_R", "r_wrist": "Hand_R"},
    # CMU's Neck lies in the thorax, 7 cm below the shoulder joints: Neck1 is the neck base
    "cmu": {"root": "Hips", "clavicle": "Neck1", "neck_top": "Head", "head": "(extrapolated)",
            "l_shoulder": "LeftArm", "l_elbow": "LeftForeArm", "l_wrist": "LeftHand",
            "r_shoulder": "RightArm", "r_elbow": "RightForeArm", "r_wrist": "RightHand"},
}
UNITS = {"bandai_namco": "cm", "cmu": "cmu"}


def test_roles_on_both_families(shared_mocap):
    for path in _real_files(shared_mocap):
        family = path.parent.name
        if family not in EXPECT:
            continue
        m = bvh.load(path)
        r = roles.map_roles(m)
        want = dict(EXPECT[family])
        end = m.joints[m.index("Head")].children
        if family == "bandai_namco" and not np.linalg.norm(m.joints[end[0]].offset):
            want["head"] = "(extrapolated)"   # some Bandai-Namco files: zero-length End Site
        assert r.names == want, path.name
        assert r.units == UNITS[family], path.name
        posed = roles.pose(m, r, np.arange(0, m.n_frames, 10))
        j0 = dict(zip(sk.JOINTS, posed.joints[0]))
        # Our world: hips at the origin, upright, left = +X, facing -Y.
        np.testing.assert_allclose(j0["root"], 0.0, atol=1e-9)
        assert j0["root"][2] < j0["clavicle"][2] < j0["neck_top"][2] < j0["head"][2]
        assert j0["l_shoulder"][0] > 0.05 > -0.05 > j0["r_shoulder"][0]
        assert abs(j0["l_shoulder"][1] - j0["r_shoulder"][1]) < 0.02
        assert posed.head_forward[0] @ [0, -1, 0] > 0.8
        lengths = roles.limb_lengths(posed.joints)
        # A zero-length CMU head End Site still gives a head; plausible adult sizes.
        assert 0.05 <= lengths["head"] <= 0.25
        for limb in ("l_elbow", "l_wrist", "r_elbow", "r_wrist"):
            assert 0.15 < lengths[limb] < 0.40, (path.name, limb, lengths[limb])


# A small humanoid written in several naming schemes: the roles must not depend on one.
def _humanoid(names: dict, unit: float, head_end: float) -> str:
    def j(key, off, body, kind="JOINT"):
        o = " ".join(f"{v * unit:g}" for v in off)
        return f"{kind} {names[key]}\n{{\nOFFSET {o}\nCHANNELS 3 Zrotation Xrotation Yrotation\n" \
               f"{body}}}\n"

    def end(off):
        o = " ".join(f"{v * unit:g}" for v in off)
        return f"End Site\n{{\nOFFSET {o}\n}}\n"

    def arm(s, sign):
        return j(f"{s}collar", (sign * 0.03, 0.2, 0), j(f"{s}upper", (sign * 0.15, 0, 0), j(
            f"{s}fore", (sign * 0.28, 0, 0), j(f"{s}hand", (sign * 0.25, 0, 0),
                                                end((sign * 0.08, 0, 0))))))

    head_body = end((0, head_end, 0))
    if "headtop" in names:
        head_body = j("headtop", (0, head_end, 0), end((0, 0.01, 0)))
    neck = j("neck", (0, 0.05, 0), j("head", (0, 0.1, 0), head_body))
    chest = j("chest", (0, 0.2, 0), neck + arm("l", 1) + arm("r", -1))
    root = j("hips", (0, 0, 0), j("spine", (0, 0.1, 0), chest), kind="ROOT").replace(
        "CHANNELS 3", "CHANNELS 6 Xposition Yposition Zposition", 1)
    n = 6 + 12 * 3 + (3 if "headtop" in names else 0)
    return f"HIERARCHY\n{root}MOTION\nFrames: 1\nFrame Time: 0.033\n" + " ".join(["0"] * n) + "\n"


SCHEMES = {
    "mixamo": dict(hips="mixamorig:Hips", spine="mixamorig:Spine", chest="mixamorig:Spine1",
                   neck="mixamorig:Neck", head="mixamorig:Head", headtop="mixamorig:HeadTop_End",
                   lcollar="mixamorig:LeftShoulder", lupper="mixamorig:LeftArm",
                   lfore="mixamorig:LeftForeArm", lhand="mixamorig:LeftHand",
                   rcollar="mixamorig:RightShoulder", rupper="mixamorig:RightArm",
                   rfore="mixamorig:RightForeArm", rhand="mixamorig:RightHand"),
    "poser": dict(hips="hip", spine="abdomen", chest="chest", neck="neck", head="head",
                  lcollar="lCollar", lupper="lShldr", lfore="lForeArm", lhand="lHand",
                  rcollar="rCollar", rupper="rShldr", rfore="rForeArm", rhand="rHand"),
    "plain": dict(hips="pelvis", spine="spine", chest="chest", neck="neck", head="head",
                  lcollar="l_clavicle", lupper="l_shoulder", lfore="l_elbow", lhand="l_wrist",
                  rcollar="r_clavicle", rupper="r_shoulder", rfore="r_elbow", rhand="r_wrist"),
    "biovision": dict(hips="Hips", spine="Chest", chest="Chest2", neck="Neck", head="Head",
                      lcollar="LeftCollar", lupper="LeftUpArm", lfore="LeftLowArm",
                      lhand="LeftHand", rcollar="RightCollar", rupper="RightUpArm",
                      rfore="RightLowArm", rhand="RightHand"),
    "unreal": dict(hips="pelvis", spine="spine_01", chest="spine_02", neck="neck_01",
                   head="head", lcollar="clavicle_l", lupper="upperarm_l",
                   lfore="lowerarm_l", lhand="hand_l", rcollar="clavicle_r",
                   rupper="upperarm_r", rfore="lowerarm_r", rhand="hand_r"),
}


@pytest.mark.parametrize("scheme", sorted(SCHEMES))
@pytest.mark.parametrize("unit,unit_name", [(1.0, "m"), (100.0, "cm"), (1 / 0.0254, "inch")])
def test_roles_by_role_not_spelling(tmp_path, scheme, unit, unit_name):
    names = SCHEMES[scheme]
    head_end = 0.0 if scheme == "poser" else 0.12     # Poser-like: zero-length End Site
    m = bvh.parse(_humanoid(names, unit, head_end), f"{scheme}.bvh")
    r = roles.map_roles(m)
    want = {"root": "hips", "clavicle": "neck", "neck_top": "head", "l_shoulder": "lupper",
            "l_elbow": "lfore", "l_wrist": "lhand", "r_shoulder": "rupper",
            "r_elbow": "rfore", "r_wrist": "rhand"}
    for ours, key in want.items():
        assert r.names[ours] == names[key], (scheme, ours)
    assert r.units == unit_name
    posed = roles.pose(m, r)
    head = roles.limb_lengths(posed.joints)["head"]
    if head_end == 0.0:
        assert r.head_mode == "extrapolated" and head == pytest.approx(roles.HEAD_TOP)
    else:
        assert r.head_mode in ("joint", "end_site") and head == pytest.approx(0.12, rel=1e-5)
    assert roles.limb_lengths(posed.joints)["l_elbow"] == pytest.approx(0.28, rel=1e-5)


def test_missing_roles_are_named(tmp_path):
    names = dict(SCHEMES["plain"], lhand="l_thing", rhand="r_thing")
    m = bvh.parse(_humanoid(names, 1.0, 0.1), "odd.bvh")
    with pytest.raises(InputError, match=r"odd.bvh: cannot find the role\(s\) \['l_shoulder'"):
        roles.map_roles(m)
