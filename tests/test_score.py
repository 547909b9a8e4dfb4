"""The scorer (engine.evaluation.score) on fits with known errors."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from engine import skeleton as sk
from engine import wire
from engine.errors import InputError
from engine.evaluation import score


def _truth(tmp_path, n=20):
    rng = np.random.default_rng(0)
    joints = rng.normal(size=(n, 10, 3)) * 0.3
    frames = np.arange(100, 100 + n)
    path = tmp_path / "truth.npz"
    np.savez(path, joints=joints, frames=frames, names=np.array(sk.JOINTS), fps=np.array(30.0))
    return path, joints, frames


def _fit(tmp_path, joints, frames, offset, seconds=0.5, name="fit.jsonl"):
    path = tmp_path / name
    with open(path, "w") as fh:
        wire.write(fh, {"type": "header", "version": wire.VERSION, "dofs": [], "joints": [],
                        "limbs": [], "lengths": {}, "radii": {}})
        for k, (f, j) in enumerate(zip(frames, joints)):
            wire.write(fh, {"type": "frame", "frame": int(f), "index": k,
                            "joints": {n: (j[i] + offset).tolist()
                                       for i, n in enumerate(sk.JOINTS)},
                            "params": [0.0] * 24, "cost": 0.01, "iterations": 40,
                            "seconds": seconds, "mode": "track"})
        wire.write(fh, {"type": "end", "frames": len(frames), "skipped": 0, "seconds": 1.0})
    return path


def test_known_offset_10mm(tmp_path):
    tpath, joints, frames = _truth(tmp_path)
    fpath = _fit(tmp_path, joints, frames, np.array([0.010, 0.0, 0.0]))
    summ = score.run(fpath, tpath, tmp_path / "out")
    assert summ["mean_mm"] == pytest.approx(10.0, abs=1e-6)
    assert summ["median_mm"] == pytest.approx(10.0, abs=1e-6)
    assert summ["max_mm"] == pytest.approx(10.0, abs=1e-6)
    assert summ["pck50"] == 1.0 and summ["pck100"] == 1.0
    assert summ["fps"] == pytest.approx(2.0)
    assert summ["frames_scored"] == 20 and summ["frames_missing"] == []
    for j in summ["joints"].values():
        assert j["mean_mm"] == pytest.approx(10.0, abs=1e-6)
    rows = list(csv.DictReader(open(tmp_path / "out" / "per_frame.csv")))
    assert len(rows) == 20 and float(rows[0]["l_wrist_mm"]) == pytest.approx(10.0, abs=0.01)
    assert (tmp_path / "out" / "errors.png").stat().st_size > 1000
    assert json.loads((tmp_path / "out" / "summary.json").read_text())["pck50"] == 1.0


def test_the_speed_is_also_given_without_the_first_frame(tmp_path):
    """An install's first fit compiles the kernels inside its first frame (28 s on 2
    cores): the whole take's rate alone read 2.12 frames/s for a 200 frames/s tracker."""
    tpath, joints, frames = _truth(tmp_path)
    fpath = _fit(tmp_path, joints, frames, np.zeros(3), seconds=0.005)
    lines = fpath.read_text().splitlines()
    first = json.loads(lines[1])
    lines[1] = json.dumps(dict(first, seconds=28.0))
    fpath.write_text("\n".join(lines) + "\n")
    summ = score.run(fpath, tpath, None)
    assert summ["fps"] == pytest.approx(20 / 28.095)
    assert summ["fps_after_first"] == pytest.approx(19 / 0.095)
    assert "fit speed 0.71 frames/s (200.00 after the first frame)" in score.table(summ)


def test_pck_thresholds_and_worst_frame(tmp_path):
    tpath, joints, frames = _truth(tmp_path)
    fit = joints.copy()
    fit[:, :5] += [0.0, 0.07, 0.0]        # 70 mm on half the joints: fails @50, passes @100
    fit[7, 9] += [0.0, 0.0, 0.5]          # one bad wrist in frame 107
    fpath = _fit(tmp_path, fit, frames, 0.0)
    summ = score.run(fpath, tpath, None)
    assert summ["pck50"] == pytest.approx(0.5 - 1 / 200)  # the bad wrist fails both
    assert summ["pck100"] == pytest.approx(1.0 - 1 / 200)
    assert summ["worst_frame"] == 107
    assert summ["joints"]["r_wrist"]["worst_frame"] == 107
    assert summ["joints"]["r_wrist"]["max_mm"] == pytest.approx(500.0, abs=1e-6)
    assert summ["joints"]["root"]["mean_mm"] == pytest.approx(70.0, abs=1e-6)
    table = score.table(summ)
    assert "r_wrist" in table and "PCK50" in table


def test_frames_matched_by_number_and_missing_listed(tmp_path):
    tpath, joints, frames = _truth(tmp_path)
    # The fit skipped frames 103 and 104 and its records arrive out of order.
    keep = [k for k in range(20) if frames[k] not in (103, 104)][::-1]
    fpath = _fit(tmp_path, joints[keep] , frames[keep], 0.0)
    summ = score.run(fpath, tpath, None)
    assert summ["frames_missing"] == [103, 104]
    assert summ["frames_scored"] == 18 and summ["mean_mm"] == pytest.approx(0.0, abs=1e-9)


def test_bad_inputs_are_one_line_errors(tmp_path):
    tpath, joints, frames = _truth(tmp_path)
    with pytest.raises(InputError, match="no such file"):
        score.run(tmp_path / "nope.jsonl", tpath, None)
    fpath = _fit(tmp_path, joints, frames + 1000, 0.0)
    with pytest.raises(InputError, match="no frame number in common"):
        score.run(fpath, tpath, None)
    bad = tmp_path / "bad.npz"
    np.savez(bad, joints=np.zeros((3, 4, 3)), frames=np.arange(3), names=np.array(["a"] * 4))
    with pytest.raises(InputError, match="lacks joint"):
        score.load_truth(bad)
    obj = tmp_path / "obj.npz"
    np.savez(obj, joints=np.array([None], dtype=object))
    with pytest.raises(InputError, match=str(obj)):
        score.load_truth(obj)
