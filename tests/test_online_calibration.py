"""`fit` without a subject file: it fits at once and calibrates beside the fit, keeping the
calibrated lengths only where they beat the interim ones on held-out frames; a switch
re-fits every frame, and readers take the latest record of each frame."""

from __future__ import annotations

import argparse
import functools
import io as stdio
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from engine import wire
from engine.calibration import online
from engine.cli import fit as fitcli
from engine.fitting import model
from engine.fitting.settings import FitSettings
from engine.fitting.tracker import Tracker
from engine.scene.take import open_take
from tests.support import slow_parts

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "sample_scenes" / "tiny" / "cloud.npz"


class FakeBackground:
    """Ready after ``after`` polls, with a fixed decision."""

    def __init__(self, after: int, decision: dict):
        self.after, self.decision, self.polls = after, decision, 0

    def ready(self) -> bool:
        self.polls += 1
        return self.polls >= self.after

    def result(self) -> dict:
        return self.decision

    def lines(self) -> list[str]:
        return [f"progress {self.polls}"]

    def idle(self) -> None:
        self.idled = self.polls

    def wait(self, timeout) -> bool:
        return self.ready()

    def close(self) -> None:
        pass


def _run(after: int, kept: str, tmp_path: Path) -> tuple[list[dict], int, int]:
    reopen = functools.partial(open_take, str(TINY))
    seq = reopen()[0]
    todo = list(range(0, 6))
    settings = FitSettings(particles=24, starts=1, seed=3)
    other = model.Subject(lengths=model.Subject().lengths * 0.9,
                          radii=model.Subject().radii * 0.9)
    decision = {"kept": kept, "subject": other.to_json(), "source": "test subject",
                "costs": {"a": 1.0, "b": 0.5}, "held_out": 3, "calibration": None,
                "note": "decided"}
    tracker = Tracker(model.Subject(), settings, viewpoints=seq.viewpoints)
    out = stdio.StringIO()
    wire.write(out, {"type": "header", "version": wire.VERSION, "dofs": [], "joints": [],
                     "limbs": [], "lengths": model.Subject().to_json()["lengths"],
                     "radii": model.Subject().to_json()["radii"]})
    args = argparse.Namespace(quiet=True)
    n_fit, n_skip, _, extra = fitcli.fit_calibrating(
        args, seq, todo, tracker, FakeBackground(after, decision), "interim", reopen,
        settings, None, out, lambda done, text: None)
    recs = [wire.decode(line) for line in out.getvalue().splitlines()]
    # the background's progress, relayed after every frame as a status record
    said = [r for r in recs if r["type"] == "status"]
    assert said and all(r["state"] == "calibrating" for r in said)
    assert [r["message"] for r in said[:2]] == ["progress 1", "progress 2"]
    recs = [r for r in recs if r["type"] != "status"]
    return recs, n_fit + n_skip, extra["interim_frames"]


def test_switch_refits_every_frame_and_load_takes_the_latest(tmp_path):
    recs, n_final, n_interim = _run(after=2, kept="calibrated", tmp_path=tmp_path)
    kinds = [r["type"] for r in recs]
    assert n_interim == 2 and n_final == 6  # stopped after the 2nd frame, then all six again
    sub = kinds.index("subject")
    assert kinds[1:sub] == ["frame", "frame"] and kinds[sub + 1:] == ["frame"] * 6
    assert recs[sub]["refit"] is True and recs[sub]["kept"] == "calibrated"
    header, frames = wire.latest(recs)
    assert [f["frame"] for f in frames] == [f["frame"] for f in recs[sub + 1:]]
    assert all(f is r for f, r in zip(frames, recs[sub + 1:]))  # the re-fits won
    assert header["lengths"] == recs[sub]["lengths"]
    # The re-fit's joints follow the calibrated (0.9x) lengths: root to neck top is the
    # trunk plus the neck, at 0.9 of the default.
    column = 0.9 * (model.Subject().lengths[0] + model.Subject().lengths[1])
    trunk = [np.linalg.norm(np.subtract(f["joints"]["neck_top"], f["joints"]["root"]))
             for f in frames]
    assert np.allclose(trunk, column, atol=0.01)  # the default gives ~0.06 m more


def test_kept_interim_lengths_fit_once(tmp_path):
    recs, n_final, n_interim = _run(after=2, kept="header", tmp_path=tmp_path)
    kinds = [r["type"] for r in recs]
    assert n_final == n_interim == 6 and kinds.count("frame") == 6
    assert kinds[-1] == "subject" and recs[-1]["refit"] is False
    header, frames = wire.latest(recs)
    assert header["lengths"] == model.Subject().to_json()["lengths"] and len(frames) == 6


def test_a_calibration_worse_than_the_default_is_no_candidate(monkeypatch):
    """A calibration that fits its own frames worse than the default proportions lost a
    limb: it is dropped with a note, and its frames stay held out for the others."""
    from engine.calibration import calibrate as calmod
    from engine.calibration.settings import CalibrationResult

    def fake(seq, frames=None, viewpoints=None, seed=None, settings=None, report=None):
        worse = seed == 1  # seed + 1 of the decision's seed 0
        sub = model.Subject(lengths=model.Subject().lengths * (1.3 if worse else 0.95),
                            radii=model.Subject().radii)
        return CalibrationResult(
            subject=sub, length_sd=np.zeros(9), radius_sd=np.zeros(9), flags={},
            frames=[21] if worse else [20, 22], poses=np.zeros((1, 24)), scale=1.0,
            cost_initial=0.010, cost_calibrated=0.020 if worse else 0.009, seconds=0.0)

    monkeypatch.setattr(calmod, "calibrate", fake)
    reopen = functools.partial(open_take, str(TINY))
    out = online.decide(reopen, list(range(10)), None, None, 0,
                        FitSettings(particles=24, starts=1, seed=3), threads=1)
    dropped = online.calibrated_name(1)
    assert dropped not in out["costs"] and "calibrated" in out["costs"], out["costs"]
    assert f"{dropped}: fits its own frames worse than the default proportions " \
           "(0.0200 against 0.0100), not a candidate" in out["note"], out["note"]
    assert out["held_out"] == 8  # frame 21 is held out again; 20 and 22 are not
    assert out["kept"] != dropped


def test_subject_record_is_validated():
    good = {"type": "subject", "lengths": {}, "radii": {}, "refit": False}
    assert wire.decode(json.dumps(good))["type"] == "subject"
    for bad in ({**good, "refit": "yes"}, {**good, "lengths": [1, 2]}):
        try:
            wire.decode(json.dumps(bad))
        except wire.WireError as exc:
            assert "subject record" in str(exc)
        else:
            raise AssertionError(f"accepted {bad}")


def test_fit_without_subject_starts_at_once_and_decides(tmp_path):
    """The real command: frames come before the decision; one subject record says which
    lengths were kept and why; the loaded result has every frame once."""
    out = tmp_path / "fit.jsonl"
    proc = subprocess.run([sys.executable, "-m", "engine", "fit", str(TINY), "--frames",
                           "20:27", "--particles", "20", "--output", str(out)], cwd=ROOT,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert "fitting at once" in proc.stderr and "held-out mean cost" in proc.stderr
    recs = [json.loads(line) for line in out.read_text().splitlines()]
    kinds = [r["type"] for r in recs]
    assert recs[0]["subject_source"] == "default proportions (calibrating)"
    assert recs[0]["lengths"] == model.Subject().to_json()["lengths"]
    assert kinds.count("subject") == 1 and kinds.index("frame") < kinds.index("subject")
    sub = recs[kinds.index("subject")]
    c = sub["costs"]
    # The calibrated subjects (one per seed) and the default at each scale, the unscaled
    # one first fitted.
    # Seven frames: two calibrations of six frames each may leave none held out, and then
    # only the first competes.
    calibrated = {online.calibrated_name(e) for e in online.SEEDS}
    assert len(calibrated) == len(online.SEEDS) >= 2
    defaults = set(online.candidates(online.CalibrationSettings().scales))
    assert sub["held_out"] >= 1 and set(c) - defaults <= calibrated
    assert defaults <= set(c)
    # The first calibration competed or the note says why not (on this sample, whose truth
    # is the default proportions, both fit their own frames worse than the default).
    first = online.calibrated_name(online.SEEDS[0])
    if first not in c:
        assert f"{first}: fits its own frames worse" in sub["note"] or \
            f"{first}: calibration failed" in sub["note"], sub["note"]
    # The record's calibration is the calibrated candidate of the lowest held-out cost.
    if sub["kept"] in calibrated:
        assert sub["kept"] == min(calibrated & set(c), key=c.get)  # those that competed
        assert sub["calibration"]["lengths"] == sub["lengths"]
    best = min(c, key=c.get)
    header = online.name_of(1.0)
    beats = best != header and c[best] < (1 - online.MARGIN) * c[header]
    assert sub["kept"] == (best if beats else "header") and sub["refit"] == beats
    header, frames = wire.load(str(out))
    assert sorted(f["frame"] for f in frames) == list(range(20, 27))
    if sub["refit"]:
        assert header["lengths"] == sub["lengths"]
    else:
        assert kinds.count("frame") == 7


def test_smooth_keeps_only_the_refit(tmp_path):
    from engine.fitting.smooth import smooth_file

    recs, _, _ = _run(after=2, kept="calibrated", tmp_path=tmp_path)
    src, dst = tmp_path / "fit.jsonl", tmp_path / "smooth.jsonl"
    src.write_text("".join(wire.encode(r) + "\n" for r in recs))
    smooth_file(str(src), str(dst), 0.5)
    out = [wire.decode(line) for line in dst.read_text().splitlines()]
    kinds = [r["type"] for r in out]
    assert kinds == ["header"] + ["frame"] * 6 and "subject" not in kinds
    subject = next(r for r in recs if r["type"] == "subject")
    assert out[0]["lengths"] == subject["lengths"]


class SlowBackground(online.Background):
    calibrate_one = staticmethod(slow_parts.calibrate_one)
    compare = staticmethod(slow_parts.compare)


def _spans(note: str) -> list[tuple[float, float]]:
    return [tuple(map(float, part.split()[1:])) for part in note.split(";") if part.strip()]


def test_background_calibrates_one_at_a_time_then_side_by_side_once_idle():
    """While the fit runs the calibrations take turns (the fit keeps its core); once the
    fit only waits they run at once; the comparison gets every outcome in seed order,
    and each part's progress is relayed."""
    args = (None, [0], None, None, 0, FitSettings())
    bg = SlowBackground(*args, 1)
    try:
        decision = bg.result()  # never idle: one after the other
        lines = bg.lines()
    finally:
        bg.close()
    (a0, a1), (b0, b1) = _spans(decision["note"])
    assert b0 >= a1  # the second started after the first ended
    assert decision["names"] == [online.calibrated_name(e) for e in online.SEEDS]
    assert lines == ["calibration 0 started", "calibration 1 started", "comparing"]
    assert decision["seconds"] >= 2 * slow_parts.SECONDS

    bg = SlowBackground(*args, 1)
    try:
        bg.idle()
        decision = bg.result()
    finally:
        bg.close()
    (a0, a1), (b0, b1) = _spans(decision["note"])
    if (os.cpu_count() or 1) >= 2:
        assert b0 < a1 and a0 < b1  # side by side
    else:  # one core: still one at a time
        assert b0 >= a1
    assert decision["names"] == [online.calibrated_name(e) for e in online.SEEDS]
