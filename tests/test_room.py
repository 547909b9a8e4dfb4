"""Room takes (engine.evaluation.room): files, camera geometry, occlusion, camera-frame truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from engine import io, wire
from engine import skeleton as sk
from engine.errors import InputError
from engine.evaluation import room
from engine.evaluation.room_scene import FLOOR, LEGS, UPPER, WALL, Noise, cast

BVH = Path("/work/shared/mocap/bandai_namco/dataset-1_bye_normal_001.bvh")
FRAMES = np.arange(0, 50, 10)

pytestmark = pytest.mark.skipif(not BVH.exists(), reason=f"real mocap not present: {BVH}")


def _png(path):
    from PIL import Image

    with Image.open(path) as im:
        return im.mode, np.asarray(im)


@pytest.fixture(scope="module")
def takes(tmp_path_factory):
    base = tmp_path_factory.mktemp("room")
    out = {}
    for name, opts in (("noisy", room.RoomOptions()),
                       ("clean", room.RoomOptions(noise=Noise.clean())),
                       ("desk", room.RoomOptions(desk=True, noise=Noise.clean()))):
        room.synth_room(BVH, base / name, frames=FRAMES, opts=opts)
        out[name] = base / name
    return out


def _camera(take):
    with np.load(take / "truth.npz") as z:
        return z["world_from_camera"]


def test_files_written(takes):
    d = takes["noisy"]
    pngs = sorted((d / "depth").glob("*.png"))
    assert [p.name for p in pngs] == [f"{f:06d}.png" for f in FRAMES]
    intr = json.loads((d / "depth" / "intrinsics.json").read_text())
    assert intr == {"width": 320, "height": 240, "fx": 285.7143, "fy": 285.7143, "cx": 160.0,
                    "cy": 120.0, "depth_scale": 0.001, "fps": pytest.approx(30.0, rel=1e-4)}
    seq = io.open_sequence(d / "cloud.npz")
    assert len(seq) == len(FRAMES)
    assert np.allclose(seq.viewpoints, 0.0)
    cut = io.open_sequence(d / "cut" / "cloud.npz")
    assert len(cut) == len(FRAMES)
    assert np.allclose(cut.viewpoints[0], _camera(d)[:3, 3])
    subject = json.loads((d / "subject.json").read_text())
    assert set(subject["lengths"]) == set(subject["radii"]) == set(sk.LIMBS)
    with np.load(d / "truth.npz") as t, np.load(d / "truth_world.npz") as w:
        assert str(t["frame"]) == "camera" and str(w["frame"]) == "world"
        assert t["joints"].shape == (len(FRAMES), 10, 3)
        assert list(t["frames"]) == list(FRAMES)
        assert t["world_from_camera"].shape == (4, 4)
        for key in ("names", "fps", "transform", "source", "units", "roles", "settings"):
            assert key in t.files


def test_png_is_16_bit_and_matches_intrinsics(takes):
    d = takes["noisy"]
    mode, mm = _png(d / "depth" / "000000.png")
    assert mode.startswith("I;16") and mm.dtype == np.uint16
    assert mm.shape == (240, 320)
    valid = mm[mm > 0]
    assert valid.size > 0.8 * mm.size and 1500 < np.median(valid) < 6000
    # The stored cloud is exactly the PNG back-projected.
    seq = io.open_sequence(d / "cloud.npz")
    cam = room.make_room(*room.prepare(BVH, FRAMES)[2:], room.RoomOptions()).camera
    assert np.allclose(seq.read(0).points, room.back_project(mm, cam), atol=1e-6)


def test_floor_pixels_lie_on_the_floor(takes):
    d = takes["clean"]
    mm = _png(d / "depth" / "000000.png")[1]
    lab = _png(d / "labels" / "000000.png")[1]
    cam = room.make_room(*room.prepare(BVH, FRAMES)[2:], room.RoomOptions()).camera
    pts = room.back_project(mm, cam, lab == FLOOR)
    assert len(pts) > 5000
    wfc = _camera(d)
    world = pts @ wfc[:3, :3].T + wfc[:3, 3]
    assert np.abs(world[:, 2]).max() < 0.01
    # The camera is pitched down 5..25 deg, 1.0-1.6 m high.
    assert 1.0 <= wfc[2, 3] <= 1.6 + 1e-9
    pitch = np.rad2deg(np.arcsin(-wfc[2, 2]))
    assert 5.0 <= pitch <= 25.0


def test_person_in_front_of_the_wall(takes):
    d = takes["clean"]
    _, posed, toes = room.prepare(BVH, FRAMES)[1:]
    scene = room.make_room(posed, toes, room.RoomOptions())
    still, still_label = cast(scene)
    for name in ("000000.png", "000040.png"):
        mm = _png(d / "depth" / name)[1]
        lab = _png(d / "labels" / name)[1]
        person = (lab == UPPER) | (lab == LEGS)
        assert person.sum() > 1000
        behind = person & (still_label == WALL)
        assert behind.sum() > 500
        assert np.all(mm[behind] * 0.001 < still[behind] - 0.3)


def test_desk_hides_the_legs(takes):
    assert np.allclose(_camera(takes["desk"]), _camera(takes["clean"]))
    for name in ("000000.png", "000020.png"):
        legs_open = (_png(takes["clean"] / "labels" / name)[1] == LEGS).sum()
        legs_desk = (_png(takes["desk"] / "labels" / name)[1] == LEGS).sum()
        upper_desk = (_png(takes["desk"] / "labels" / name)[1] == UPPER).sum()
        assert legs_open > 500
        assert legs_desk < 0.5 * legs_open
        assert upper_desk > 1000


def test_camera_truth_is_world_truth_in_the_camera(takes):
    d = takes["noisy"]
    with np.load(d / "truth.npz") as t, np.load(d / "truth_world.npz") as w:
        cfw = np.linalg.inv(t["world_from_camera"])
        mapped = w["joints"] @ cfw[:3, :3].T + cfw[:3, 3]
        assert np.allclose(t["joints"], mapped, atol=1e-9)
        assert np.allclose(t["transform"], cfw @ w["transform"])
        # In front of the camera, the head above (smaller y than) the hips.
        assert np.all(t["joints"][..., 2] > 1.5)
        head, root = sk.JOINTS.index("head"), sk.JOINTS.index("root")
        assert np.all(t["joints"][:, head, 1] < t["joints"][:, root, 1])
        # World: the floor at z = 0 under the subject's hips.
        assert np.all((w["joints"][:, root, 2] > 0.7) & (w["joints"][:, root, 2] < 1.2))


def test_cut_cloud_is_the_upper_body(takes):
    d = takes["clean"]
    cut = io.open_sequence(d / "cut" / "cloud.npz").read(0).points
    with np.load(d / "truth_world.npz") as w:
        joints = w["joints"][0]
    assert len(cut) > 1000
    near = np.linalg.norm(cut[:, None] - joints[None], axis=2).min(axis=1)
    assert near.max() < 0.35
    assert cut[:, 2].min() > joints[sk.JOINTS.index("root"), 2] - 0.25


def _fit(path, joints, frames, header_extra):
    with open(path, "w") as fh:
        wire.write(fh, {"type": "header", "version": wire.VERSION, "dofs": [], "joints": [],
                        "limbs": [], "lengths": {}, "radii": {}, **header_extra})
        for k, (f, j) in enumerate(zip(frames, joints)):
            wire.write(fh, {"type": "frame", "frame": int(f), "index": k,
                            "joints": {n: j[i].tolist() for i, n in enumerate(sk.JOINTS)},
                            "params": [0.0] * 24, "cost": 0.01, "iterations": 40,
                            "seconds": 0.1, "mode": "track"})
    return path


def test_score_in_camera_undoes_world_from_input(takes, tmp_path):
    d = takes["noisy"]
    with np.load(d / "truth.npz") as t:
        cam_joints, frames = t["joints"], t["frames"]
    a = np.deg2rad(30.0)
    m = np.eye(4)
    m[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    m[:3, 3] = [0.3, -1.0, 1.2]
    shifted = cam_joints @ m[:3, :3].T + m[:3, 3] + np.array([0.01, 0.0, 0.0])
    fit = _fit(tmp_path / "fit.jsonl", shifted, frames, {"world_from_input": m.tolist()})
    summ = room.score_in_camera(fit, d / "truth.npz", tmp_path / "out")
    assert summ["mean_mm"] == pytest.approx(10.0, abs=1e-6)
    assert (tmp_path / "out" / "summary.json").exists()
    bad = _fit(tmp_path / "bad.jsonl", shifted, frames, {"world_from_input": [[1, 2]]})
    with pytest.raises(InputError, match="world_from_input"):
        room.score_in_camera(bad, d / "truth.npz")
