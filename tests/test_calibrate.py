"""Subject calibration (engine.calibration.calibrate): lengths recovered from clean clouds of a known
subject, symmetric priors when one arm is hidden, the CLI's file and errors."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from engine import io
from engine import skeleton as sk
from engine.calibration import calibrate as cal
from engine.fitting import cost, model
from tests.support.synthetic import VIEW, sample_surface
from tests.support.synthetic import test_pose as make_pose

ROOT = Path(__file__).resolve().parents[1]
# A subject well away from the defaults (and from any uniform scaling of them).
TRUE_LENGTHS = np.array([0.46, 0.09, 0.19, 0.15, 0.28, 0.245, 0.15, 0.28, 0.245])
TRUE_RADII = np.array([0.13, 0.05, 0.09, 0.045, 0.045, 0.035, 0.045, 0.045, 0.035])
SUBJECT = model.Subject(lengths=TRUE_LENGTHS, radii=TRUE_RADII)
# Small and fast: the test checks the method on clouds of its own model (no hands, round
# limbs, so every radius from the silhouette) and without the collar prior: the test poses
# shrug and swing the collars at random, which the default prior (10 deg, meant for real
# recordings) trades against the trunk's length (measured: trunk +12 mm at 30 deg); and
# with the bare model's cylinders (no rounded joints: real bodies have them; the head's
# top domed, as the model has it).  The silhouette's cross-sections are the model's own: a
# round head and the cost's elliptic trunk.
MODEL_SECTION = (("clavicle", cost.CostSettings().trunk_aspect),)
FAST = cal.CalibrationSettings(count=5, candidates=5, particles=50, rounds=1, points=350,
                               max_iter=25, scales=(0.9, 1.0), section=MODEL_SECTION,
                               hands=False,
                               silhouette=sk.LIMBS, collar_sd=1000.0, round_lo=(),
                               round_hi=())
ARM = [sk.LIMBS.index(n) for n in ("l_elbow", "l_wrist")]


def _poses(n: int) -> np.ndarray:
    """Varied poses facing the sensor, both elbows clearly bent in some of them."""
    out = []
    for k in range(n):
        p = make_pose(seed=10 + k)
        p[sk.dof_index("l_elbow_rx")] = 25 + 20 * k
        p[sk.dof_index("r_elbow_rx")] = 90 - 15 * k
        out.append(model.clip(p))
    return np.array(out)


def _sequence(tmp_path: Path, hide_left_arm: bool = False) -> io.Sequence:
    poses = _poses(5)
    clouds = []
    for k, p in enumerate(poses):
        # the calibration's own surface, the fitter's: the head's top a dome
        pts = sample_surface(p, SUBJECT, 1500, seed=k, viewpoint=VIEW)
        if hide_left_arm:
            a, b = model.segments(p, SUBJECT)
            d = np.stack([_seg_dist(pts, a[0, j], b[0, j]) - SUBJECT.radii[j]
                          for j in range(model.N_LIMB)], axis=1)
            pts = pts[~np.isin(np.argmin(np.abs(d), axis=1), ARM)]
        clouds.append(pts)
    path = tmp_path / ("hidden.npz" if hide_left_arm else "clean.npz")
    io.save_npz(path, clouds, frames=range(len(clouds)), fps=30.0, viewpoints=VIEW[None])
    return io.open_sequence(path)


def _seg_dist(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    t = np.clip((p - a) @ ab / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)


@pytest.fixture(scope="module")
def clean_result(tmp_path_factory):
    seq = _sequence(tmp_path_factory.mktemp("cal"))
    return cal.calibrate(seq, settings=FAST, report=lambda s: None)


def test_lengths_recovered_on_clean_clouds(clean_result):
    """Model-surface clouds of a known subject: every length within 9 mm, the trunk within
    7 and half of them within 3.  Measured on this fixture: trunk -6.2 mm, the forearms
    6.4-6.7 (a forearm has the fewest points and a free end), the rest under 2 mm; on two
    other draws of the same clouds' points the trunk is -1.4 and -2.2 mm.  (With the
    circular trunk the cost had before: -0.5, +0.8, -0.5; where the elliptic trunk's few
    millimetres short come from is not traced.)"""
    err = np.abs(clean_result.subject.lengths - TRUE_LENGTHS)
    table = dict(zip(sk.LIMBS, np.round(1e3 * err, 1)))
    assert err.max() < 0.009, table
    assert err[0] < 0.007, table
    assert np.median(err) < 0.003, table
    # The default lengths are far off, so this is not the prior talking.
    assert np.abs(model.Subject().lengths - TRUE_LENGTHS).max() > 0.02
    rad_err = np.abs(clean_result.subject.radii - TRUE_RADII)
    # The trunk's silhouette width takes in the arms where they touch it (measured 1-23 mm).
    assert rad_err[1:].max() < 0.01, dict(zip(sk.LIMBS, np.round(1e3 * rad_err, 1)))
    assert rad_err[0] < 0.03, dict(zip(sk.LIMBS, np.round(1e3 * rad_err, 1)))
    assert clean_result.cost_calibrated < clean_result.cost_initial


def test_uncertainties_and_file(clean_result, tmp_path):
    r = clean_result
    assert np.all(np.isfinite(r.length_sd)) and np.all(r.length_sd > 0)
    assert np.all(r.length_sd < 0.05)
    data = r.to_json()
    back = model.Subject.from_mapping(data, "calibrated")
    np.testing.assert_allclose(back.lengths, r.subject.lengths)
    assert set(data["uncertainty"]["lengths"]) == set(sk.LIMBS)
    assert len(r.frames) == FAST.count
    assert "length mm" in r.table() and "±" in r.table()
    assert r.warning is None and "warning" not in r.table()  # it beat the default


def test_a_calibration_worse_than_the_default_says_so(clean_result):
    """Worse on its own frames than the default proportions it started from: the table,
    the subject file and the result all carry one warning with both costs."""
    r = replace(clean_result, cost_initial=0.0152, cost_calibrated=0.0174)
    assert r.warning.startswith("warning: ") and "0.0174 against 0.0152" in r.warning
    assert r.table().splitlines()[-1] == r.warning
    assert r.to_json()["notes"][-1] == r.warning
    assert r.to_json()["notes"][:-1] == clean_result.to_json()["notes"]


def test_hidden_arm_follows_the_other_side(tmp_path):
    """Left arm's points removed: its lengths follow the right arm (symmetric prior), and
    it is reported as poorly determined."""
    seq = _sequence(tmp_path, hide_left_arm=True)
    r = cal.calibrate(seq, settings=FAST, report=lambda s: None)
    lengths = r.subject.lengths
    for left, right in cal.PAIRS:
        assert abs(lengths[left] / lengths[right] - 1) < 0.03, dict(zip(sk.LIMBS, lengths))
    right_arm = [sk.LIMBS.index(n) for n in ("r_elbow", "r_wrist")]
    # The seen arm itself is looser than with both arms seen (measured 1-29 mm): the hidden
    # arm's model->data term pulls on the shared (tied) lengths.
    assert np.abs(lengths[right_arm] - TRUE_LENGTHS[right_arm]).max() < 0.035
    assert r.flags["l_elbow"] or r.flags["l_wrist"], r.flags
    assert not any(r.flags[n] for n in ("r_elbow", "r_wrist")), r.flags


def test_straight_arm_is_flagged():
    """An elbow that never bends leaves the upper arm / forearm split to the prior."""
    poses = np.tile(model.CANONICAL, (3, 1))
    poses[:, sk.dof_index("l_elbow_rx")] = 3.0
    poses[:, sk.dof_index("r_elbow_rx")] = 60.0
    flags = cal.bend_flags(poses, 20.0)
    assert "elbow never bends" in flags["l_elbow"][0] and flags["l_wrist"]
    assert not flags["r_elbow"] and not flags["r_wrist"]


def test_farthest_frames_picks_spread_rows():
    feats = np.array([[0.0], [0.1], [5.0], [10.0], [10.1]])
    assert cal.farthest_frames(feats, 3) == [0, 2, 3] or cal.farthest_frames(feats, 3) == [0, 2, 4]
    assert cal.farthest_frames(feats, 9) == [0, 1, 2, 3, 4]


def test_settings_validated():
    with pytest.raises(ValueError):
        replace(FAST, count=0)
    with pytest.raises(ValueError):
        replace(FAST, candidates=2, count=3)


def test_cli_bad_input_is_one_line(tmp_path):
    bad = tmp_path / "missing.npz"
    proc = subprocess.run([sys.executable, "-m", "engine", "calibrate", str(bad), "--output",
                           str(tmp_path / "s.json")], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "missing.npz" in lines[0] and "Traceback" not in proc.stderr
    proc = subprocess.run([sys.executable, "-m", "engine", "calibrate", str(bad), "--output",
                           "x.json", "--count", "0"], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 2 and "--count" in proc.stderr

