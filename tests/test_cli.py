"""``python -m engine fit`` as a user runs it: a subprocess, its output file and stderr."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from engine import skeleton as sk
from engine import wire
from engine.fitting import model
from tests.support.synthetic import VIEW, sample_surface, wave_sequence

ROOT = Path(__file__).resolve().parents[1]
S = model.Subject()
POSES = wave_sequence(8)
FAST = ["--particles", "24", "--starts", "1", "--no-calibrate", "--quiet"]


def fit(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "engine", "fit", *map(str, args)],
                          cwd=ROOT, capture_output=True, text=True, timeout=300, env=env)


@pytest.fixture(scope="module")
def seq(tmp_path_factory) -> Path:
    """8 frames numbered 100, 102, ... ; frame 104 has 3 points, frame 106 is all NaN."""
    path = tmp_path_factory.mktemp("seq") / "seq.npz"
    clouds = [sample_surface(p, S, 500, seed=k, noise=0.004, viewpoint=VIEW)
              for k, p in enumerate(POSES)]
    clouds[2] = clouds[2][:3]
    clouds[3] = np.full((50, 3), np.nan, np.float32)
    pts = np.concatenate(clouds)
    offsets = np.concatenate([[0], np.cumsum([len(c) for c in clouds])]).astype(np.int64)
    np.savez(path, points=pts, offsets=offsets, frames=np.arange(100, 116, 2),
             fps=np.float64(15.0), viewpoints=VIEW[None])
    return path


def records(path: Path) -> list[dict]:
    with open(path, encoding="utf-8") as fh:
        return list(wire.read(fh))


def test_fit_writes_header_frames_skips_and_end(seq, tmp_path):
    out = tmp_path / "out.jsonl"
    r = fit(seq, "--output", out, *FAST[:-1])
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr and "frames" in r.stderr  # progress on stderr
    recs = records(out)
    assert recs[0]["type"] == "header" and recs[-1]["type"] == "end"
    h = recs[0]
    assert h["dofs"] == list(sk.DOF_NAMES) and h["joints"] == list(sk.JOINTS)
    assert h["limits"]["lo"] == sk.limits()[0] and h["frames_total"] == 8
    assert h["settings"]["particles"] == 24 and h["fps"] == 15.0
    # a "compiling" status comes first when the kernels are not cached yet (a run alone)
    assert all(r["state"] == "compiling" for r in recs if r["type"] == "status")
    kinds = [(r["type"], r.get("frame")) for r in recs[1:-1] if r["type"] != "status"]
    assert kinds == [("frame", 100), ("frame", 102), ("skip", 104), ("skip", 106),
                     ("frame", 108), ("frame", 110), ("frame", 112), ("frame", 114)]
    skips = [r for r in recs if r["type"] == "skip"]
    assert "3 point" in skips[0]["reason"] and skips[1]["reason"]
    frames = [r for r in recs if r["type"] == "frame"]
    assert frames[0]["mode"] == "bootstrap" and frames[-1]["mode"] in ("track", "recover")
    for rec in frames:
        assert len(rec["params"]) == 24 and set(rec["joints"]) == set(sk.JOINTS)
        assert rec["iterations"] > 0 and rec["seconds"] > 0 and rec["cost"] > 0
        p = np.array(rec["params"])
        assert np.all(p >= model.LO) and np.all(p <= model.HI)
        truth = model.forward_kinematics(POSES[rec["index"]], S)[0]
        got = np.array([rec["joints"][n] for n in sk.JOINTS])
        assert np.linalg.norm(got - truth, axis=1).mean() < 0.06
    assert recs[-1]["frames"] == 6 and recs[-1]["skipped"] == 2


def test_frames_range_is_numbers_inclusive_exclusive_and_init_warm_starts(seq, tmp_path):
    pose = tmp_path / "pose.json"
    pose.write_text(json.dumps({"params": POSES[5].tolist()}))
    out = tmp_path / "out.jsonl"
    r = fit(seq, "--output", out, "--frames", "110:114", "--init", pose, *FAST)
    assert r.returncode == 0, r.stderr
    frames = [x for x in records(out) if x["type"] == "frame"]
    assert [f["frame"] for f in frames] == [110, 112]
    assert frames[0]["mode"] == "track"  # warm-started from the given pose
    # a frame record of our own output is accepted as --init too
    line = tmp_path / "line.jsonl"
    line.write_text(wire.encode(frames[-1]) + "\n")
    r = fit(seq, "--output", tmp_path / "o2.jsonl", "--frames", "114", "--init", line, *FAST)
    assert r.returncode == 0, r.stderr


def _one_line_error(r: subprocess.CompletedProcess, *words: str) -> None:
    assert r.returncode != 0
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert "Traceback" not in r.stderr
    for w in words:
        assert w in lines[0], (w, lines[0])


def test_bad_inputs_give_one_line_errors(seq, tmp_path):
    out = tmp_path / "o.jsonl"
    _one_line_error(fit(tmp_path / "missing.npz", "--output", out), "missing.npz")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip at all")
    _one_line_error(fit(junk, "--output", out), "junk.npz")
    subj = tmp_path / "subject.json"
    subj.write_text(json.dumps({"lengths": dict(sk.DEFAULT_LENGTHS, l_elbow=-0.3)}))
    _one_line_error(fit(seq, "--output", out, "--subject", subj), "subject.json", "l_elbow")
    _one_line_error(fit(seq, "--output", out, "--frames", "x:y"), "--frames")
    _one_line_error(fit(seq, "--output", out, "--frames", "500:600"), "selects no frames")
    _one_line_error(fit(seq, "--output", out, "--viewpoint", "1,2"), "--viewpoint")
    _one_line_error(fit(seq, "--output", out, "--particles", "1"), "--particles")
    _one_line_error(fit(seq, "--output", out, "--cost", "nope"), "--cost")
    _one_line_error(fit(seq), "--output")
    bad_init = tmp_path / "init.json"
    bad_init.write_text(json.dumps({"params": [0.0] * 23}))
    _one_line_error(fit(seq, "--output", out, "--init", bad_init), "init.json", "24")
    bad_init.write_text(json.dumps({"params": [0.0] * 17 + [500.0] + [0.0] * 6}))
    _one_line_error(fit(seq, "--output", out, "--init", bad_init), "l_elbow_rx", "limits")
    _one_line_error(fit(seq, "--output", tmp_path / "no" / "dir" / "o.jsonl", "--no-calibrate"),
                    "o.jsonl")


def test_object_array_npz_is_refused_without_unpickling(tmp_path):
    path = tmp_path / "obj.npz"
    np.savez(path, points=np.array([object()] * 3, dtype=object),
             offsets=np.array([0, 3]))
    _one_line_error(fit(path, "--output", tmp_path / "o.jsonl"), "obj.npz")


def test_help_exits_zero():
    r = fit("--help")
    assert r.returncode == 0 and "--frames" in r.stdout and "inclusive" in r.stdout


def test_tracking_is_flat_by_default_and_hierarchical_on_request():
    from engine.cli import fit as cli

    def parsed(*extra):
        return cli.settings_from(cli.build_parser().parse_args(["in.npz", "-o", "o.jsonl", *extra]))[0]
    assert parsed().track_flat and parsed("--track-flat").track_flat  # the old flag: a no-op
    assert not parsed("--track-hierarchical").track_flat and not parsed("--track-hierarchical").flat
    assert parsed("--flat").flat
    with pytest.raises(cli.UsageError, match="not allowed"):
        parsed("--track-flat", "--track-hierarchical")
