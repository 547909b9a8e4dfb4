"""Depth-image folders: 16-bit PNG / .npy frames + intrinsics.json, back-projected lazily."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from engine.errors import InputError
from engine.io.depth_images import INTRINSICS, is_depth_folder, open_depth_folder, read_intrinsics
from engine.scene import find_scene

INTR = {"width": 8, "height": 6, "fx": 10.0, "fy": 10.0, "cx": 3.5, "cy": 2.5,
        "depth_scale": 0.001, "fps": 30}


def _folder(tmp_path, frames, intr=INTR, ext=".png"):
    tmp_path.mkdir(exist_ok=True)
    (tmp_path / INTRINSICS).write_text(json.dumps(intr))
    for n, img in frames.items():
        if ext == ".png":
            Image.fromarray(img).save(tmp_path / f"depth_{n:05d}.png")
        else:
            np.save(tmp_path / f"depth_{n:05d}.npy", img)
    return tmp_path


def _image(value=2000):
    img = np.full((6, 8), value, np.uint16)
    img[0, 0] = 0  # no return
    return img


def test_png_folder_is_read_lazily_in_the_camera_frame(tmp_path):
    folder = _folder(tmp_path, {7: _image(2000), 3: _image(1500)})
    assert is_depth_folder(folder) and not is_depth_folder(tmp_path / INTRINSICS)
    seq = open_depth_folder(folder)
    assert list(seq.frames) == [3, 7] and seq.fps == 30 and len(seq) == 2
    assert np.array_equal(seq.viewpoints, np.zeros((1, 3)))
    fr = seq.read(1)
    assert fr.number == 7 and fr.points.dtype == np.float32 and fr.points.shape == (47, 3)
    assert np.allclose(fr.points[:, 2], 2.0)
    # pixel (u=7, v=5): x = (7 - 3.5) / 10 * z right, y = (5 - 2.5) / 10 * z down
    assert np.allclose(fr.points[-1], [0.7, 0.5, 2.0], atol=1e-6)
    assert seq.depth(0)[1, 1] == pytest.approx(1.5)
    items = list(seq)
    assert [f.number for f in items] == [3, 7]


def test_npy_frames_integer_with_scale_or_float_metres(tmp_path):
    seq = open_depth_folder(_folder(tmp_path / "u", {0: _image(1234)}, ext=".npy"))
    assert seq.depth(0)[2, 2] == pytest.approx(1.234)
    metres = _image(0).astype(np.float32) + 2.5
    metres[1, 1] = np.nan  # no return
    seq = open_depth_folder(_folder(tmp_path / "f", {0: metres}, ext=".npy"))
    assert seq.depth(0)[2, 2] == pytest.approx(2.5) and seq.depth(0)[1, 1] == 0
    assert len(seq.read(0).points) == 47


def _one_line_error(exc, name):
    msg = str(exc.value)
    assert "\n" not in msg and name in msg
    return msg


@pytest.mark.parametrize("img, expect", [
    (np.full((6, 8), 100, np.uint8), "8-bit PNG"),
    (np.full((6, 8, 3), 100, np.uint8), "RGB PNG"),
    (np.full((5, 8), 100, np.uint16), "image is 8x5 but intrinsics.json says 8x6"),
    (np.zeros((6, 8), np.uint16), "every pixel is 0"),
])
def test_bad_frames_give_one_line_naming_the_file(tmp_path, img, expect):
    seq = open_depth_folder(_folder(tmp_path, {4: img}))
    with pytest.raises(InputError) as exc:
        seq.read(0)
    msg = _one_line_error(exc, "depth_00004.png")
    assert expect in msg and "frame 4" in msg
    assert isinstance(next(iter(seq)), InputError)  # iteration reports, never raises


def test_truncated_png_and_wrong_depth_scale(tmp_path):
    folder = _folder(tmp_path, {1: _image(), 2: _image()})
    raw = (folder / "depth_00002.png").read_bytes()
    (folder / "depth_00002.png").write_bytes(raw[: len(raw) // 2])
    seq = open_depth_folder(folder)
    with pytest.raises(InputError) as exc:
        seq.read(1)
    _one_line_error(exc, "depth_00002.png")
    far = _folder(tmp_path / "m", {1: _image()}, dict(INTR, depth_scale=1.0))
    with pytest.raises(InputError) as exc:
        open_depth_folder(far).read(0)
    assert "depth_scale" in _one_line_error(exc, "depth_00001.png")
    half = np.full((6, 8), 10.0, np.float32)
    half.reshape(-1)[:24] = 100.0  # median (10 + 100) / 2 = 55 m: too far
    with pytest.raises(InputError):
        open_depth_folder(_folder(tmp_path / "h", {1: half}, ext=".npy")).depth(0)
    half.reshape(-1)[23] = 10.0  # median 10 m
    assert open_depth_folder(_folder(tmp_path / "k", {1: half}, ext=".npy")).depth(0).max() == 100


@pytest.mark.parametrize("text, expect", [
    (None, "no such file"),
    ("{not json", "not readable JSON"),
    (json.dumps({k: v for k, v in INTR.items() if k != "fx"}), "missing key 'fx'"),
    (json.dumps(dict(INTR, fy="ten")), "key 'fy' must be a finite number"),
    (json.dumps(dict(INTR, width=8.5)), "key 'width' must be a positive integer"),
    (json.dumps(dict(INTR, depth_scale=0)), "key 'depth_scale' must be positive"),
    (json.dumps(dict(INTR, focal=1)), "unknown key 'focal'"),
    (json.dumps([1, 2]), "expected a JSON object"),
])
def test_bad_intrinsics_give_one_line_naming_the_file_and_key(tmp_path, text, expect):
    Image.fromarray(_image()).save(tmp_path / "d_1.png")
    if text is not None:
        (tmp_path / INTRINSICS).write_text(text)
    with pytest.raises(InputError) as exc:
        open_depth_folder(tmp_path)
    assert expect in _one_line_error(exc, INTRINSICS)


def test_folder_level_problems(tmp_path):
    (tmp_path / INTRINSICS).write_text(json.dumps(INTR))
    with pytest.raises(InputError, match="holds no"):
        open_depth_folder(tmp_path)
    Image.fromarray(_image()).save(tmp_path / "a_1.png")
    Image.fromarray(_image()).save(tmp_path / "b_1.png")
    with pytest.raises(InputError, match="two files have frame number 1"):
        open_depth_folder(tmp_path)
    np.save(tmp_path / "c_2.npy", _image())
    with pytest.raises(InputError, match="mixes"):
        open_depth_folder(tmp_path)


def test_real_itop_frames_as_a_depth_folder(shared_mocap, tmp_path):
    src = sorted((shared_mocap / "depth").glob("ITOP_train_*.npy"))
    if not src:
        pytest.skip(f"no ITOP frames under {shared_mocap / 'depth'}")
    k = json.loads((shared_mocap / "depth" / "itop_config_file.json").read_text())
    k = np.array(k["matrix_calibration"])
    intr = {"width": 320, "height": 240, "fx": k[0, 0], "fy": k[1, 1], "cx": k[0, 2],
            "cy": k[1, 2], "depth_scale": 0.001}  # fy < 0 there: read as |fy|
    frames = {int(p.stem.split("_")[-1]): np.load(p) for p in src}
    seq = open_depth_folder(_folder(tmp_path, frames, intr))
    assert read_intrinsics(tmp_path / INTRINSICS).fy < 0
    for i, img in enumerate(frames[n] for n in sorted(frames)):
        pts = seq.read(i).points
        assert len(pts) == int((img > 0).sum())
        assert 3.0 < float(np.median(pts[:, 2])) < 4.0  # a room 3-4 m deep
        assert np.median(pts[:, 1]) < 0.5  # image rows run down: y down
    scene = find_scene(seq)  # runs on real frames, floor found or reported
    assert scene.floor.found or "no floor" in scene.floor.reason
