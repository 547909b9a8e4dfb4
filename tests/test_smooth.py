"""Smoothing of fitted curves: less jitter, no extra error, never past a joint limit."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.signal import savgol_filter

from engine import skeleton as sk
from engine import wire
from engine.__main__ import main as engine_main
from engine.fitting import model, smooth

S = model.Subject()
IDX = sk.dof_index


def wave_sequence(n: int = 90, fps: float = 30.0) -> np.ndarray:
    """A clean waving motion (F, 24) inside the limits, some dofs resting on a limit."""
    t = np.arange(n) / fps
    p = np.tile(model.CANONICAL, (n, 1))
    p[:, IDX("root_tx")] = 0.02 * np.sin(0.5 * t)
    p[:, IDX("root_tz")] = 1.0
    p[:, IDX("root_ry")] = 175.0 + 10.0 * t  # crosses +180 -> -180 (wraps)
    p[:, IDX("root_ry")] = (p[:, IDX("root_ry")] + 180.0) % 360.0 - 180.0
    p[:, IDX("r_shoulder_rz")] = 60.0 + 25.0 * np.sin(2 * np.pi * 0.8 * t)
    p[:, IDX("r_elbow_rx")] = 70.0 + 50.0 * np.sin(2 * np.pi * 1.2 * t)
    p[:, IDX("l_elbow_rx")] = 0.0  # straight arm: on its lower limit
    p[:, IDX("l_shoulder_rz")] = -90.0 + 4.0 * np.sin(t)
    return model.clip(p)


def noisy(clean: np.ndarray, seed: int = 7, deg: float = 3.0, metres: float = 0.005) -> np.ndarray:
    rng = np.random.default_rng(seed)
    noise = rng.normal(0.0, deg, clean.shape)
    noise[:, :3] = rng.normal(0.0, metres, (clean.shape[0], 3))
    out = clean + noise
    out[:, IDX("root_ry")] = (out[:, IDX("root_ry")] + 180.0) % 360.0 - 180.0
    return model.clip(out)


def mean_error(params: np.ndarray, truth: np.ndarray) -> float:
    a = model.forward_kinematics(params, S)
    b = model.forward_kinematics(truth, S)
    return float(np.linalg.norm(a - b, axis=-1).mean())


@pytest.mark.parametrize("window", [5, 9, 15])
def test_savgol_matches_scipy(window):
    rng = np.random.default_rng(0)
    x = rng.normal(size=(40, 3)).cumsum(axis=0)
    ours = smooth.savgol(x, window, 2)
    ref = savgol_filter(x, window, 2, axis=0, mode="interp")
    np.testing.assert_allclose(ours, ref, atol=1e-10)


def test_savgol_short_signal_shrinks_window():
    x = np.arange(4.0)[:, None] ** 2  # a parabola: order-2 fit reproduces it
    np.testing.assert_allclose(smooth.savgol(x, 15, 2), x, atol=1e-12)
    x2 = np.array([[1.0], [5.0]])
    np.testing.assert_array_equal(smooth.savgol(x2, 5, 2), x2)


@pytest.mark.parametrize("method", smooth.METHODS)
def test_smoothing_reduces_jitter_without_adding_error(method):
    clean = wave_sequence()
    raw = noisy(clean)
    out = smooth.smooth_params(raw, 0.6, method=method, fps=30.0)
    j_raw = smooth.jitter(model.forward_kinematics(raw, S))
    j_out = smooth.jitter(model.forward_kinematics(out, S))
    j_clean = smooth.jitter(model.forward_kinematics(clean, S))
    e_raw, e_out = mean_error(raw, clean), mean_error(out, clean)
    print(f"{method}: jitter {1e3*j_raw:.2f} -> {1e3*j_out:.2f} mm/f^2 (clean {1e3*j_clean:.2f}); "
          f"mean error {1e3*e_raw:.2f} -> {1e3*e_out:.2f} mm")
    assert j_out < 0.5 * j_raw
    # "not more than a few millimetres" worse; the centred filter is in fact better.
    assert e_out <= e_raw + 0.003
    if method == "savgol":
        assert e_out < e_raw
    assert (out >= model.LO).all() and (out <= model.HI).all()


def test_wrap_safe_yaw():
    clean = wave_sequence()
    out = smooth.smooth_params(clean, 1.0)
    ry = IDX("root_ry")
    # The clean yaw crosses 180 -> -180; smoothing a smooth curve must leave it alone
    # (a naive filter averages 179 and -179 to 0).
    d = (out[:, ry] - clean[:, ry] + 180.0) % 360.0 - 180.0
    assert np.abs(d).max() < 0.05
    assert (out[:, ry] >= -180.0).all() and (out[:, ry] <= 180.0).all()


def test_never_past_a_limit_near_limits():
    clean = wave_sequence()
    raw = noisy(clean, deg=8.0)
    le = IDX("l_elbow_rx")
    assert (raw[:, le] == 0.0).sum() > 10  # noise clipped onto the limit many times
    for method in smooth.METHODS:
        for strength in (0.1, 0.5, 1.0):
            out = smooth.smooth_params(raw, strength, method=method)
            assert (out >= model.LO).all() and (out <= model.HI).all()


@settings(max_examples=40, deadline=None)
@given(
    arrays(np.float64, st.tuples(st.integers(1, 30), st.just(sk.N_DOF)),
           elements=st.floats(-400, 400)),
    st.floats(0.0, 1.0),
    st.sampled_from(smooth.METHODS),
)
def test_property_within_limits(raw, strength, method):
    out = smooth.smooth_params(model.clip(raw), strength, method=method)
    assert out.shape == raw.shape
    assert (out >= model.LO).all() and (out <= model.HI).all()


def test_gaps_are_not_bridged():
    clean = wave_sequence(40)
    raw = clean.copy()
    raw[20:, IDX("r_elbow_rx")] = 140.0  # a jump exactly at a gap in the frame numbers
    frames = np.r_[np.arange(20), np.arange(30, 50)]
    out = smooth.smooth_params(raw, 1.0, frames=frames)
    # each run is filtered on its own: the jump does not leak across the gap
    np.testing.assert_allclose(out[:20], smooth.smooth_params(raw[:20], 1.0), atol=1e-12)
    np.testing.assert_allclose(out[20:], smooth.smooth_params(raw[20:], 1.0), atol=1e-12)
    bridged = smooth.smooth_params(raw, 1.0)  # the same curves without the gap do differ
    assert np.abs(bridged[18:22] - out[18:22]).max() > 5.0


def test_a_strided_take_is_one_run_and_its_gaps_still_break_it():
    # A take fitted at every third source frame (frame numbers 0, 3, 6, ...) is continuous:
    # smoothed exactly as the same records numbered 0, 1, 2, ... at a third of the rate.
    raw = noisy(wave_sequence(40))
    strided = np.arange(40) * 3
    out = smooth.smooth_params(raw, 0.6, frames=strided)
    np.testing.assert_allclose(out, smooth.smooth_params(raw, 0.6, fps=10.0), atol=1e-12)
    assert np.abs(out - raw).max() > 0.1  # it did smooth
    # One missing record (a step of 6 in a step-3 take) is a gap, as in a consecutive take.
    gapped = np.r_[np.arange(20) * 3, 63 + np.arange(20) * 3]
    assert smooth.runs(gapped) == [slice(0, 20), slice(20, 40)]
    assert smooth.frame_step(gapped) == 3
    assert smooth.frame_step(np.array([7])) == 1
    # fps counts frame numbers: the causal filter runs at fps / step records per second.
    one = smooth.smooth_params(raw, 0.6, method="one_euro", fps=30.0, frames=strided)
    np.testing.assert_allclose(one, smooth.smooth_params(raw, 0.6, method="one_euro", fps=10.0),
                               atol=1e-12)


def test_strength_zero_and_bad_input():
    raw = noisy(wave_sequence(10))
    np.testing.assert_array_equal(smooth.smooth_params(raw, 0.0), raw)
    with pytest.raises(ValueError, match="strength"):
        smooth.smooth_params(raw, 1.5)
    with pytest.raises(ValueError, match="24"):
        smooth.smooth_params(raw[:, :5], 0.5)
    with pytest.raises(ValueError, match="NaN"):
        smooth.smooth_params(np.full((3, 24), np.nan), 0.5)


def _write_run(path, params, costs):
    joints = model.forward_kinematics(params, S)
    with open(path, "w", encoding="utf-8") as fh:
        wire.write(fh, {"type": "header", "version": wire.VERSION, "engine": "test",
                        "dofs": list(sk.DOF_NAMES), "joints": list(sk.JOINTS),
                        "limbs": list(sk.LIMBS), **S.to_json(), "fps": 30.0,
                        "settings": {}, "input": "synthetic", "frames_total": len(params)})
        for i, (p, j, c) in enumerate(zip(params, joints, costs)):
            if i == 5:
                wire.write(fh, {"type": "skip", "frame": 100 + i, "index": i, "reason": "bad"})
                continue
            wire.write(fh, {"type": "frame", "frame": 100 + i, "index": i, "params": p.tolist(),
                            "joints": {n: x.tolist() for n, x in zip(sk.JOINTS, j)},
                            "cost": float(c), "iterations": 10, "seconds": 0.1, "mode": "track"})
        wire.write(fh, {"type": "end", "frames": len(params) - 1, "skipped": 1, "seconds": 1.0})


def test_cli_round_trip_and_error_curve(tmp_path, capsys):
    clean = wave_sequence(60)
    raw = noisy(clean)
    raw[40, IDX("r_elbow_rx")] = 140.0  # one wild frame
    costs = np.full(60, 0.01)
    costs[33] = 0.2  # one frame the fitter itself found bad
    src, dst, curve = tmp_path / "in.jsonl", tmp_path / "out.jsonl", tmp_path / "c.csv"
    _write_run(src, raw, costs)
    rc = engine_main(["smooth", str(src), "--output", str(dst), "--strength", "0.5",
                      "--curve", str(curve)])
    assert rc == 0
    msg = capsys.readouterr().out
    assert "flagged frames" in msg
    header, frames = wire.load(str(dst))
    assert header["settings"]["smooth"] == {"strength": 0.5, "method": "savgol"}
    assert len(frames) == 59
    kinds = [json.loads(line)["type"] for line in dst.read_text().splitlines()]
    assert kinds[0] == "header" and kinds[-1] == "end" and "skip" in kinds
    p = np.array([f["params"] for f in frames])
    assert (p >= model.LO).all() and (p <= model.HI).all()
    # joints are the FK of the new params
    j = np.array([[f["joints"][n] for n in sk.JOINTS] for f in frames])
    np.testing.assert_allclose(j, model.forward_kinematics(p, S), atol=1e-9)
    rows = curve.read_text().splitlines()
    assert rows[0] == "frame,cost,shift_mm,bad" and len(rows) == 60
    bad = {int(r.split(",")[0]) for r in rows[1:] if r.endswith(",1")}
    assert 133 in bad and 140 in bad  # the costly frame and the wild one
    assert len(bad) <= 6


def test_cli_bad_input_one_line(tmp_path, capsys):
    missing = tmp_path / "nope.jsonl"
    rc = engine_main(["smooth", str(missing), "--output", str(tmp_path / "o.jsonl")])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and "nope.jsonl: no such file" in err and "\n" not in err
    garbage = tmp_path / "g.jsonl"
    garbage.write_text("{not json}\n{}\n")
    rc = engine_main(["smooth", str(garbage), "--output", str(tmp_path / "o.jsonl")])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and "g.jsonl" in err and "line 1" in err and "\n" not in err


def test_sample_wave_truth_with_noise():
    """The bundled wave's true motion plus noise: smoothing recovers it, within limits."""
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "sample_scenes" / "wave" / "truth.npz"
    if not path.is_file():
        pytest.skip(f"{path} missing (scripts/make_samples.py writes it)")
    with np.load(path, allow_pickle=False) as data:
        truth, fps = data["params"].astype(np.float64), float(data["fps"])
    subject = model.Subject.load(path.with_name("subject.json"))
    raw = noisy(truth, seed=11, deg=2.0, metres=0.004)
    out = smooth.smooth_params(raw, 0.5, fps=fps)
    fk = lambda p: model.forward_kinematics(p, subject)  # noqa: E731
    e_raw = float(np.linalg.norm(fk(raw) - fk(truth), axis=-1).mean())
    e_out = float(np.linalg.norm(fk(out) - fk(truth), axis=-1).mean())
    j_raw, j_out, j_true = smooth.jitter(fk(raw)), smooth.jitter(fk(out)), smooth.jitter(fk(truth))
    print(f"wave: jitter {1e3*j_raw:.1f} -> {1e3*j_out:.1f} mm/f^2 (truth {1e3*j_true:.1f}); "
          f"error {1e3*e_raw:.1f} -> {1e3*e_out:.1f} mm")
    assert j_out < 0.5 * j_raw
    assert e_out <= e_raw + 0.003
    assert (out >= model.LO).all() and (out <= model.HI).all()


def test_the_savgol_window_spans_the_same_time_at_any_rate():
    # 30 records/s: the documented 5..15 records (1/6 s .. 1/2 s)
    assert [smooth.savgol_window(x) for x in (0.01, 0.5, 1.0)] == [5, 11, 15]
    assert smooth.savgol_window(1.0, 60.0) == 29 and smooth.savgol_window(0.5, 60.0) == 21
    assert smooth.savgol_window(1.0, 10.0) == 5  # never fewer than 5: order 2 must smooth
    raw = noisy(wave_sequence(60))
    fast = smooth.smooth_params(raw, 1.0, fps=60.0)
    slow = smooth.smooth_params(raw, 1.0, fps=30.0)
    assert np.abs(fast - slow).max() > 0.1  # the window follows the rate
    np.testing.assert_allclose(smooth.smooth_params(raw, 1.0, fps=30.0, frames=np.arange(60) * 2),
                               smooth.smooth_params(raw, 1.0, fps=15.0), atol=1e-12)
