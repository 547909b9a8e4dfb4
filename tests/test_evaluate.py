"""``python -m engine evaluate``: synth, score, depth, report (engine.cli.evaluate, engine.evaluation.takes, engine.evaluation.report)."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
from test_bvh import SCHEMES, _humanoid

from engine import io
from engine import skeleton as sk
from engine.cli import evaluate
from engine.evaluation import takes
from engine.fitting import model


def _moving_humanoid(tmp_path, frames=4, axis=0, step=2.0):
    text = _humanoid(SCHEMES["mixamo"], 100.0, 0.12)
    head, _, row = text.rpartition("Frame Time: 0.033\n")
    vals = row.split()
    rows = []
    for f in range(frames):
        v = list(vals)
        v[axis] = f"{step * f:g}"             # the hips drift along a BVH axis (cm)
        rows.append(" ".join(v))
    text = head.replace("Frames: 1", f"Frames: {frames}") + "Frame Time: 0.033\n" + \
        "\n".join(rows) + "\n"
    path = tmp_path / "humanoid.bvh"
    path.write_text(text)
    return path


def test_synth_writes_engine_input(tmp_path, capsys):
    bvh = _moving_humanoid(tmp_path)
    out = tmp_path / "scene"
    rc = evaluate.main(["synth", str(bvh), "--out", str(out), "--frames", "1:4",
                        "--points", "400", "--sensors", "2", "--seed", "3"])
    assert rc == 0
    assert "3 frames" in capsys.readouterr().out
    seq = io.open_sequence(out / "cloud.npz")        # the engine's own reader accepts it
    assert list(seq.frames) == [1, 2, 3] and seq.fps == pytest.approx(1 / 0.033)
    assert np.asarray(seq.viewpoints).shape == (2, 3)
    assert seq.read(0).points.shape == (400, 3)
    subject = model.Subject.load(out / "subject.json")
    assert subject.lengths[sk.LIMBS.index("l_elbow")] == pytest.approx(0.28, rel=1e-4)
    with np.load(out / "truth.npz", allow_pickle=False) as t:
        assert t["joints"].shape == (3, 10, 3) and list(t["frames"]) == [1, 2, 3]
        assert list(t["names"]) == list(sk.JOINTS)
        assert t["transform"].shape == (4, 4) and str(t["units"]) == "cm"
        # The hips start at the origin and drift 2 cm per frame along the world X.
        np.testing.assert_allclose(t["joints"][:, 0, 0], [0.0, 0.02, 0.04], atol=1e-9)


def test_synth_no_noise_and_stride(tmp_path):
    bvh = _moving_humanoid(tmp_path, frames=6)
    out = tmp_path / "clean"
    assert evaluate.main(["synth", str(bvh), "--out", str(out), "--stride", "2",
                          "--no-noise", "--points", "0"]) == 0
    seq = io.open_sequence(out / "cloud.npz")
    # Every second source frame, numbered as in the source: fps is the source's rate.
    assert list(seq.frames) == [0, 2, 4] and seq.fps == pytest.approx(1 / 0.033)
    settings = json.loads(str(np.load(out / "truth.npz")["settings"]))
    assert all(v == 0 for k, v in settings["faults"].items() if k != "hole_radius")


def test_sensor_steps_back_from_a_walker(tmp_path):
    # Walking 1.5 m forward (BVH +Z is the humanoid's front, world -Y: at the sensor).
    bvh = _moving_humanoid(tmp_path, frames=4, axis=2, step=50.0)
    info = takes.synth_bvh(bvh, tmp_path / "walk", points=200)
    seq = io.open_sequence(tmp_path / "walk" / "cloud.npz")
    sensor_y = np.asarray(seq.viewpoints)[0, 1]
    joints = np.load(tmp_path / "walk" / "truth.npz")["joints"]
    assert joints[-1, 0, 1] == pytest.approx(-1.5)
    assert joints[..., 1].min() - sensor_y == pytest.approx(takes.CLEARANCE)
    assert info["distance"] > 2.0


def test_bad_input_is_one_line(tmp_path, capsys):
    assert evaluate.main(["synth", str(tmp_path / "none.bvh"), "--out", str(tmp_path)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "none.bvh: no such file" in err
    assert evaluate.main(["score", str(tmp_path / "a.jsonl"), str(tmp_path / "t.npz")]) == 1
    assert "a.jsonl: no such file" in capsys.readouterr().err


def test_depth_frames_make_plausible_clouds(shared_mocap, tmp_path, capsys):
    d = shared_mocap / "depth"
    if not d.is_dir():
        pytest.skip(f"no depth samples in {d}")
    cases = [("ITOP_train_000000000053.npy", "itop_config_file.json"),
             ("depth_02_000000005014.mat", "panoptic_config_file.json")]
    for frame, config in cases:
        out = tmp_path / (frame + ".npz")
        assert evaluate.main(["depth", str(d / frame), "--config", str(d / config),
                              "--out", str(out)]) == 0
        seq = io.open_sequence(out)
        pts = seq.read(0).points
        assert len(pts) > 20000
        # In front of the camera, within range, a room-sized spread, Z up around the camera.
        assert pts[:, 1].min() >= 0.5 - 1e-6 and pts[:, 1].max() <= 4.5 + 1e-6
        assert 0.5 < np.ptp(pts[:, 0]) < 8 and 0.5 < np.ptp(pts[:, 2]) < 6
        assert np.asarray(seq.viewpoints)[0] == pytest.approx([0.0, 0.0, 1.0])
        # the whole room: the summary says how to fit the person instead
        said = capsys.readouterr().out
        assert "whole view, room and all" in said and "intrinsics.json" in said
    # A box around the ITOP subject (standing ~2.5-3 m away) keeps the person, not the room.
    out = tmp_path / "person.npz"
    assert evaluate.main(["depth", str(d / cases[0][0]), "--config", str(d / cases[0][1]),
                          "--out", str(out), "--box=-0.6,0.6,2.6,3.3,-0.25,1.8"]) == 0
    person = io.open_sequence(out).read(0).points
    assert "whole view" not in capsys.readouterr().out
    assert 2000 < len(person) < 0.5 * 73480
    assert 1.3 < np.ptp(person[:, 2]) < 2.3          # about a person's height
    # The unit matters: reading the ITOP millimetres as metres leaves nothing in range.
    assert evaluate.main(["depth", str(d / cases[0][0]), "--config", str(d / cases[0][1]),
                          "--out", str(tmp_path / "x.npz"), "--units", "m"]) == 1
    assert "no depth between" in capsys.readouterr().err


STANDIN = '''
"""A stand-in fitter for the report's plumbing test: reports truth + (20 + seed) mm along X."""
import json, sys
from pathlib import Path
import numpy as np
cloud = Path(sys.argv[1]); out = sys.argv[sys.argv.index("--output") + 1]
particles = int(sys.argv[sys.argv.index("--particles") + 1])
seed = int(sys.argv[sys.argv.index("--seed") + 1])
t = np.load(cloud.parent / "truth.npz")
slow = 2 if Path(out).name.startswith("timing") else 1  # the speed table's timing passes
with open(out, "w") as fh:
    fh.write(json.dumps({"type": "header", "version": 1, "dofs": [], "joints": [],
                         "limbs": [], "lengths": {}, "radii": {}}) + "\\n")
    for k, (f, j) in enumerate(zip(t["frames"], t["joints"])):
        rec = {"type": "frame", "frame": int(f), "index": k, "params": [0.0] * 24,
               "joints": {str(n): (j[i] + [0.02 + 0.001 * seed, 0, 0]).tolist() for i, n in enumerate(t["names"])},
               "cost": 0.01, "iterations": particles, "seconds": 0.01 * particles * slow,
               "mode": "bootstrap" if k == 0 else "track",
               "phases": [{"phase": 1, "iterations": particles, "cost": 0.01, "start": 0}]}
        fh.write(json.dumps(rec) + "\\n")
'''


def test_report_plumbing_with_a_standin_fitter(tmp_path):
    folder = tmp_path / "bvh"
    folder.mkdir()
    _moving_humanoid(folder, frames=3)
    script = tmp_path / "standin_fit.py"
    script.write_text(STANDIN)
    out = tmp_path / "report"
    # Bad options are usage errors (exit 2), one line each, before any work.
    assert evaluate.main(["report", str(folder), "--out", str(out), "--focus", "nope"]) == 2
    for bad in ("not json", "[1]", "[]", '"python"'):
        assert evaluate.main(["report", str(folder), "--out", str(out),
                              "--fit-command", bad]) == 2
    assert not out.exists()
    rc = evaluate.main(["report", str(folder), "--out", str(out), "--skip-extras",
                        "--focus", "human",
                        "--points", "300", "--fit-command", json.dumps([sys.executable,
                                                                        str(script)])])
    assert rc == 0
    md = (out / "report.md").read_text()
    rows = [ln for ln in md.splitlines() if ln.startswith(("| humanoid.bvh | 1 |",
                                                           "| humanoid.bvh | 2 |"))]
    assert len(rows) == 4                             # clean/noisy x 1/2 sensors
    for ln in rows:
        cells = [c.strip() for c in ln.strip("|").split("|")]
        # mean mm of seed 0, over seeds 0..3 (20..23 mm) +- half the range, PCK@50
        assert cells[4] == "20.0" and cells[5] == "21.5 ± 1.5" and cells[7] == "1.00"
    assert "Over the 4 rows: median ± 1.5 mm" in md and "4/4 rows within ± 3 mm" in md
    # the mapping section names each file's joints
    assert "| humanoid.bvh | cm | mixamorig:Hips | mixamorig:Neck | mixamorig:Head |" in md
    # speed table: particles 20/40/100, one fit each for the errors; its frames/s from the
    # timing passes (the stand-in takes 0.01 s x particles a frame, 0.02 in a timing pass)
    speed = [ln for ln in md.splitlines() if ln.startswith("| swarm")]
    assert [ln.split("|")[2].strip() for ln in speed] == \
        ["20", "40", "100"] * (len(speed) // 3) and len(speed) in (3, 6)
    assert all(ln.split("|")[3].strip() == "20.0" for ln in speed)
    assert [float(ln.split("|")[7]) for ln in speed[:3]] == [2.5, 1.2, 0.5]  # 1.25 printed .1f
    assert "3 more timing passes" in md and "every pass gave the cell's joints)" in md
    cell = out / "runs" / "humanoid" / "noisy-1s-p40"
    if not cell.exists():
        cell = next((out / "runs" / "humanoid").glob("noisy-1s-p40*"))
    assert sorted(f.name for f in cell.glob("timing-*.jsonl")) == [
        "timing-0.jsonl", "timing-1.jsonl", "timing-2.jsonl"]
    assert (out / "speed_accuracy.png").exists()
    results = json.loads((out / "results.json").read_text())["results"]
    assert [s["mean_mm"] for s in results[0]["seeds"]] == pytest.approx([20, 21, 22, 23])
    assert {r["tag"] for r in results} == {"clean-1s", "noisy-1s", "clean-2s", "noisy-2s"}
    assert (out / "runs" / "humanoid" / "noisy-2s" / "score" / "errors.png").exists()


def test_speed_table_says_when_a_timing_pass_disagrees(tmp_path):
    """The speed cells' frames/s come from their timing passes; a pass that gave other
    joints than the cell's fit, or failed, is a note under the table, not a silent number."""
    from engine.evaluation import report

    def cell(same, failed=None):
        return {"mode": "swarm + refine 2", "particles": 20,
                "result": {"summary": {"mean_mm": 20.0, "median_mm": 19.0, "pck100": 1.0,
                                       "fps": 5.0, "iterations_mean": 3},
                           "seconds": [0.1, 0.1], "modes": ["bootstrap", "track"]},
                "timed": {"passes": 2, "same": same, "failed": failed, "seconds": [0.1] * 6,
                          "modes": ["bootstrap", "track", "track"] * 2}}

    text = "\n".join(report._speed_lines(tmp_path, {"runs": [cell(True)], "passes": 3}, "x"))
    assert "| 20 | 20.0 | 19.0 | 1.00 | 10.0 | 10.0 | 3 |" in text and "Note:" not in text
    text = "\n".join(report._speed_lines(
        tmp_path, {"runs": [cell(False, "fit timed out after 600 s")], "passes": 3}, "x"))
    assert "gave other joints than the cell's fit" in text and "but see the notes" in text
    assert "a timing pass failed (fit timed out after 600 s)" in text
