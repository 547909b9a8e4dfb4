"""Bad options and files of ``evaluate`` and ``scene`` are one line naming the option or
file (exit 2 for an option, 1 for a file), never an internal error or silently bad output
(engine.cli.evaluate, engine.cli.scene, engine.evaluation)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from engine import skeleton as sk
from engine.cli import evaluate
from engine.cli import scene as scene_cli

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "mocap" / "depth"
ITOP = SHARED / "ITOP_train_000000000053.npy"
ITOP_CONFIG = SHARED / "itop_config_file.json"


def _joint(name: str, offset, body: str) -> str:
    o = " ".join(f"{v:g}" for v in offset)
    return f"JOINT {name}\n{{\nOFFSET {o}\nCHANNELS 3 Zrotation Xrotation Yrotation\n{body}}}\n"


def _arm(side: str, sign: int) -> str:
    hand = _joint(f"{side}Hand", (sign * 25, 0, 0), f"End Site\n{{\nOFFSET {sign * 8} 0 0\n}}\n")
    return _joint(f"{side}Shoulder", (sign * 3, 35, 0), _joint(
        f"{side}Arm", (sign * 15, 3, 0), _joint(f"{side}ForeArm", (sign * 28, 0, 0), hand)))


def _bvh(tmp_path, root_height: float = 90.0, frames: int = 3) -> Path:
    """A tiny upper body in cm (hips, spine, neck, head, two arms), the hips drifting 1 cm
    a frame along X at ``root_height`` up."""
    head = _joint("Neck", (0, 45, 0), _joint("Head", (0, 10, 0),
                                             "End Site\n{\nOFFSET 0 18 0\n}\n"))
    spine = _joint("Spine", (0, 10, 0), head + _arm("Left", 1) + _arm("Right", -1))
    root = ("ROOT Hips\n{\nOFFSET 0 0 0\nCHANNELS 6 Xposition Yposition Zposition "
            f"Zrotation Xrotation Yrotation\n{spine}}}\n")
    n = 6 + 3 * (1 + 2 + 2 * 4)
    rows = [" ".join([f"{f:g}", f"{root_height:g}"] + ["0"] * (n - 2)) for f in range(frames)]
    path = tmp_path / "tiny.bvh"
    path.write_text(f"HIERARCHY\n{root}MOTION\nFrames: {frames}\nFrame Time: 0.033\n"
                    + "\n".join(rows) + "\n")
    return path


def _one_line(capsys, code: int, want: int, *words: str) -> str:
    err = capsys.readouterr().err.strip()
    assert code == want, err
    assert err and "\n" not in err and "internal error" not in err, err
    for w in words:
        assert w in err, err
    return err


# ---------------------------------------------------------------- 1, 5: synth options
@pytest.mark.parametrize("opt,value", [
    ("--points", "-1"), ("--level", "nan"), ("--outliers", "nan"), ("--seed", "-1"),
    ("--dropout", "1"), ("--dropout", "1.5"), ("--dropout", "-0.1"), ("--flying", "2"),
    ("--outliers", "1"), ("--holes", "-1"), ("--hole-radius", "-5"), ("--depth", "nan"),
    ("--level", "-1"), ("--level", "1e300"), ("--distance", "1e9"), ("--distance", "0"),
    ("--distance", "-1"), ("--distance", "nan"), ("--stride", "0"), ("--units", "furlong"),
])
def test_synth_bad_option_is_a_usage_error_naming_it(tmp_path, capsys, opt, value):
    out = tmp_path / "out"
    code = evaluate.main(["synth", str(_bvh(tmp_path)), "--out", str(out), f"{opt}={value}"])
    err = _one_line(capsys, code, 2, opt)
    assert err.startswith("python -m engine evaluate synth: "), err
    assert not out.exists()


def test_synth_level_that_pushes_a_fault_out_of_range_names_level(tmp_path, capsys):
    code = evaluate.main(["synth", str(_bvh(tmp_path)), "--out", str(tmp_path / "o"),
                          "--outliers", "0.5", "--level", "4"])
    _one_line(capsys, code, 2, "--level", "--outliers")


def test_synth_edge_values_in_range_still_render(tmp_path, capsys):
    out = tmp_path / "out"
    assert evaluate.main(["synth", str(_bvh(tmp_path)), "--out", str(out), "--points", "300",
                          "--flying", "1", "--dropout", "0.5", "--level", "2",
                          "--distance", "20"]) == 0
    with np.load(out / "cloud.npz") as z:
        assert np.all(np.isfinite(z["points"])) and np.all(np.isfinite(z["viewpoints"]))


# ---------------------------------------------------------------- 2: --out is a file
def test_out_that_is_a_file_is_named(tmp_path, capsys):
    bvh = _bvh(tmp_path)
    taken = tmp_path / "taken"
    taken.write_text("not a folder")
    code = evaluate.main(["synth", str(bvh), "--out", str(taken), "--points", "200"])
    _one_line(capsys, code, 1, f"error: {taken}: exists and is not a folder")
    code = evaluate.main(["synth", str(bvh), "--out", str(taken / "sub"), "--points", "200"])
    _one_line(capsys, code, 1, f"error: {taken / 'sub'}: ", "is not a folder")

    take = tmp_path / "take"
    assert evaluate.main(["synth", str(bvh), "--out", str(take), "--points", "200"]) == 0
    fit = tmp_path / "fit.jsonl"
    _fit_of_truth(take / "truth.npz", fit)
    code = evaluate.main(["score", str(fit), str(take / "truth.npz"), "--out", str(taken)])
    _one_line(capsys, code, 1, f"error: {taken}: exists and is not a folder")


def _fit_of_truth(truth: Path, path: Path) -> None:
    """A fit's JSONL whose joints are the truth's (what ``score`` reads)."""
    from engine import wire

    with np.load(truth) as z:
        joints, frames = z["joints"], z["frames"]
    with open(path, "w") as fh:
        wire.write(fh, {"type": "header", "version": wire.VERSION, "dofs": [], "joints": [],
                        "limbs": [], "lengths": {}, "radii": {}})
        for k, (f, j) in enumerate(zip(frames, joints)):
            wire.write(fh, {"type": "frame", "frame": int(f), "index": k,
                            "joints": {n: j[i].tolist() for i, n in enumerate(sk.JOINTS)},
                            "params": [0.0] * 24, "cost": 0.01, "iterations": 40,
                            "seconds": 0.5, "mode": "track"})
        wire.write(fh, {"type": "end", "frames": len(frames), "skipped": 0, "seconds": 1.0})


# ---------------------------------------------------------------- 3, 4: depth
def _config(tmp_path) -> Path:
    path = tmp_path / "config.json"
    path.write_text('{"matrix_calibration": [[285.7, 0, 160], [0, -285.7, 120], [0, 0, 1]]}')
    return path


@pytest.mark.parametrize("content", [b"", b"hello\n", bytes(range(256)) * 2])
def test_depth_garbage_mat_is_named(tmp_path, capsys, content):
    bad = tmp_path / "bad.mat"
    bad.write_bytes(content)
    code = evaluate.main(["depth", str(bad), "--config", str(_config(tmp_path)),
                          "--out", str(tmp_path / "x.npz")])
    _one_line(capsys, code, 1, f"error: {bad}: not a readable .mat file (")


@pytest.mark.parametrize("opt,value", [
    ("--height", "nan"), ("--height", "inf"), ("--height", "-5"), ("--height", "1e9"),
    ("--near", "nan"), ("--near", "-1"), ("--far", "nan"), ("--far", "0.1"),
    ("--stride", "0"), ("--box", "1,0,0,1,0,1"),
])
def test_depth_bad_option_is_a_usage_error_naming_it(tmp_path, capsys, opt, value):
    frame = tmp_path / "frame.npy"
    np.save(frame, np.full((24, 32), 2000.0, np.float32))  # mm: a wall 2 m away
    out = tmp_path / "x.npz"
    code = evaluate.main(["depth", str(frame), "--config", str(_config(tmp_path)),
                          "--out", str(out), f"{opt}={value}"])
    _one_line(capsys, code, 2, "python -m engine evaluate depth: ", opt)
    assert not out.exists()


def test_depth_unwritable_out_names_the_out_file(tmp_path, capsys):
    frame = tmp_path / "frame.npy"
    np.save(frame, np.full((24, 32), 2000.0, np.float32))
    for out in (tmp_path / "none" / "x.npz", tmp_path):
        code = evaluate.main(["depth", str(frame), "--config", str(_config(tmp_path)),
                              "--out", str(out)])
        _one_line(capsys, code, 1, f"error: {out}: cannot write (")


@pytest.mark.skipif(not ITOP.exists(), reason=f"no {ITOP} (../shared absent)")
def test_depth_real_itop_frame_height_checked(tmp_path, capsys):
    code = evaluate.main(["depth", str(ITOP), "--config", str(ITOP_CONFIG),
                          "--out", str(tmp_path / "x.npz"), "--height", "nan"])
    _one_line(capsys, code, 2, "--height")


# ---------------------------------------------------------------- 6: implausible BVH
def test_bvh_with_a_root_far_beyond_any_room_is_named_with_its_frame(tmp_path, capsys):
    bvh = _bvh(tmp_path, root_height=1e30)
    code = evaluate.main(["synth", str(bvh), "--out", str(tmp_path / "o")])
    _one_line(capsys, code, 1, f"error: {bvh}, frame 0: ", "beyond")


# ---------------------------------------------------------------- 7: scene options
@pytest.fixture(scope="module")
def depth_take(tmp_path_factory):
    """A room take's depth folder rendered from the tiny BVH (3 frames)."""
    root = tmp_path_factory.mktemp("room")
    assert evaluate.main(["synth", str(_bvh(root)), "--out", str(root / "take"),
                          "--room"]) == 0
    return root / "take" / "depth"


def test_scene_bad_seed_and_volume_name_themselves(depth_take, tmp_path, capsys):
    argv = [str(depth_take), "--output", str(tmp_path / "s.json")]
    code = scene_cli.main(argv + ["--seed", "-1"])
    _one_line(capsys, code, 2, "python -m engine scene: --seed")
    code = scene_cli.main(argv + ["--volume", "1,1,1,0,0,0"])
    err = _one_line(capsys, code, 2, "python -m engine scene: --volume")
    assert "engine fit" not in err


def test_scene_unwritable_outputs_name_option_and_path(depth_take, tmp_path, capsys):
    argv = [str(depth_take), "--output", str(tmp_path / "s.json")]
    missing = tmp_path / "nonexistent" / "c.npz"
    code = scene_cli.main(argv + ["--cloud", str(missing)])
    _one_line(capsys, code, 1, f"error: --cloud {missing}: cannot write")
    code = scene_cli.main(argv + ["--person", str(tmp_path)])
    _one_line(capsys, code, 1, f"error: --person {tmp_path}: cannot write")
    code = scene_cli.main([str(depth_take), "--output", str(tmp_path)])
    _one_line(capsys, code, 1, f"error: --output {tmp_path}: cannot write")
    assert scene_cli.main(argv + ["--cloud", str(tmp_path / "c.npz")]) == 0


# ---------------------------------------------------------------- 8: missing truth
def test_score_missing_truth_says_no_such_file(tmp_path, capsys):
    take = tmp_path / "take"
    assert evaluate.main(["synth", str(_bvh(tmp_path)), "--out", str(take),
                          "--points", "200"]) == 0
    fit = tmp_path / "fit.jsonl"
    _fit_of_truth(take / "truth.npz", fit)
    capsys.readouterr()
    none = tmp_path / "none.npz"
    code = evaluate.main(["score", str(fit), str(none)])
    _one_line(capsys, code, 1, f"error: {none}: no such file")
    assert evaluate.main(["score", str(fit), str(take / "truth.npz")]) == 0
