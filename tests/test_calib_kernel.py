"""engine.calibration.kernel (the calibration's data term) against its numpy reference."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from engine.calibration import kernel as calib_kernel
from tests.support import naive


def _case(seed: int, k: int = 3, n: int = 200, s: int = 11):
    rng = np.random.default_rng(seed)
    pts = rng.normal(0.0, 0.3, (k, n, 3))
    axis = rng.normal(size=(k, s, 3))
    axis /= np.linalg.norm(axis, axis=2, keepdims=True)
    head = rng.normal(0.0, 0.2, (k, s, 3))
    lengths = rng.uniform(0.05, 0.5, s)
    radii = rng.uniform(0.02, 0.15, s)
    lo = rng.random(s) < 0.5
    hi = rng.random(s) < 0.5
    return pts, axis, head, lengths, radii, lo, hi


def _both(pts, axis, head, lengths, radii, lo, hi, t):
    got = calib_kernel.data_distances(pts[..., 0], pts[..., 1], pts[..., 2], axis, head,
                                      lengths, radii, lo, hi, t)
    want = naive.calib_data_distances(pts, axis, head, lengths, radii, lo, hi, t)
    return got, want


@pytest.mark.parametrize("t", [0.002, 0.02])
def test_kernel_matches_numpy(t):
    got, want = _both(*_case(0), t)
    np.testing.assert_allclose(got[0], want[0], rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(got[1], want[1])
    # The case exercises every branch: points before, along and past the segments.
    pts, axis, head, lengths, *_ = _case(0)
    along = np.einsum("knlc,klc->knl", pts[:, :, None] - head[:, None], axis)
    assert (along < 0).any() and (along > lengths).any()
    assert ((along >= 0) & (along <= lengths)).any()


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), k=st.integers(1, 4), n=st.integers(1, 50),
       s=st.integers(1, 11))
def test_kernel_matches_numpy_any_shape(seed, k, n, s):
    got, want = _both(*_case(seed, k, n, s), 0.002)
    np.testing.assert_allclose(got[0], want[0], rtol=1e-9, atol=1e-12)
    # argmin ties are possible only on exact equality, which random floats do not hit
    np.testing.assert_array_equal(got[1], want[1])


def test_point_on_a_surface_and_rounded_end():
    """A point on a cylinder's side is at 0 (soft-min of one segment); past a rounded end
    its distance is to the sphere, past a flat one to the rim."""
    axis = np.array([[[0.0, 0.0, 1.0]]])
    head = np.zeros((1, 1, 3))
    lengths, radii = np.array([1.0]), np.array([0.1])
    p = np.array([[[0.1, 0.0, 0.5], [0.0, 0.0, 1.2], [0.0, 0.0, -0.3]]])
    flat = calib_kernel.data_distances(p[..., 0], p[..., 1], p[..., 2], axis, head, lengths,
                                       radii, np.array([False]), np.array([False]), 0.002)[0]
    np.testing.assert_allclose(flat[0], [0.0, np.hypot(0.1, 0.2), np.hypot(0.1, 0.3)],
                               atol=1e-12)
    rnd = calib_kernel.data_distances(p[..., 0], p[..., 1], p[..., 2], axis, head, lengths,
                                      radii, np.array([True]), np.array([True]), 0.002)[0]
    np.testing.assert_allclose(rnd[0], [0.0, 0.1, 0.2], atol=1e-12)


def _frames(axis, rng):
    """A unit X axis (K,S,3) perpendicular to each segment's axis."""
    a = np.cross(axis, rng.normal(size=axis.shape))
    return a / np.linalg.norm(a, axis=2, keepdims=True)


@pytest.mark.parametrize("seed", [0, 5])
def test_elliptic_side_matches_numpy(seed):
    pts, axis, head, lengths, radii, lo, hi = _case(seed)
    rng = np.random.default_rng(seed + 100)
    across = _frames(axis, rng)
    aspect = np.where(rng.random(axis.shape[1]) < 0.5, 0.6, 1.0)
    aspect[-1] = 1.25  # deeper than wide, the head's (its rounded ends elliptic caps)
    aspect[0] = 0.8
    got = calib_kernel.data_distances(pts[..., 0], pts[..., 1], pts[..., 2], axis, head,
                                      lengths, radii, lo, hi, 0.002, across=across,
                                      aspect=aspect)
    want = naive.calib_data_distances(pts, axis, head, lengths, radii, lo, hi, 0.002,
                                      across=across, aspect=aspect)
    np.testing.assert_allclose(got[0], want[0], rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(got[1], want[1])
    circle = calib_kernel.data_distances(pts[..., 0], pts[..., 1], pts[..., 2], axis, head,
                                         lengths, radii, lo, hi, 0.002)
    assert not np.allclose(got[0], circle[0])


def test_point_on_an_elliptic_side_is_at_zero():
    """The fitter's ellipse (half-width 2r/(1+k) along X, k times that along X x axis): its
    points are at 0; the circle of radius r is not on it."""
    axis = np.array([[[0.0, 1.0, 0.0]]])
    across = np.array([[[1.0, 0.0, 0.0]]])
    head = np.zeros((1, 1, 3))
    lengths, radii, k = np.array([1.0]), np.array([0.1]), 0.8
    sa = 2 * 0.1 / (1 + k)
    ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    # X x Y = Z: the depth axis is world z here
    on = np.stack([sa * np.cos(ang), np.full(12, 0.5), k * sa * np.sin(ang)], axis=1)[None]
    no = np.array([False])
    d = calib_kernel.data_distances(on[..., 0], on[..., 1], on[..., 2], axis, head, lengths,
                                    radii, no, no, 1e-6, across=across,
                                    aspect=np.array([k]))[0]
    np.testing.assert_allclose(d, 0.0, atol=1e-12)
    circ = calib_kernel.data_distances(on[..., 0], on[..., 1], on[..., 2], axis, head,
                                       lengths, radii, no, no, 1e-6)[0]
    assert np.abs(circ).max() > 0.005


def test_bad_shapes_are_refused():
    pts, axis, head, lengths, radii, lo, hi = _case(1)
    with pytest.raises(ValueError, match="axis, head"):
        calib_kernel.data_distances(pts[..., 0], pts[..., 1], pts[..., 2], axis[:1], head,
                                    lengths, radii, lo, hi, 0.002)
    with pytest.raises(ValueError, match="lengths"):
        calib_kernel.data_distances(pts[..., 0], pts[..., 1], pts[..., 2], axis, head,
                                    lengths[:3], radii, lo, hi, 0.002)
    with pytest.raises(ValueError, match="across"):
        calib_kernel.data_distances(pts[..., 0], pts[..., 1], pts[..., 2], axis, head,
                                    lengths, radii, lo, hi, 0.002,
                                    aspect=np.full(axis.shape[1], 0.8))
    with pytest.raises(ValueError, match="aspect"):
        calib_kernel.data_distances(pts[..., 0], pts[..., 1], pts[..., 2], axis, head,
                                    lengths, radii, lo, hi, 0.002, aspect=np.zeros(3))
    with pytest.raises(ValueError, match="softmin"):
        calib_kernel.data_distances(pts[..., 0], pts[..., 1], pts[..., 2], axis, head,
                                    lengths, radii, lo, hi, 0.0)


def test_problem_heads_top_is_the_fitters_capsule():
    """The joint problem's head is the fitter's capsule (``model.surface_lengths``): every
    point of a clean cloud of the model's surface, the head's dome included, is on it, even
    with no end rounded by the settings; and its free-space samples stop where the side
    does."""
    from scipy.spatial import cKDTree

    from engine import skeleton as sk
    from engine.calibration.frames import Frame
    from engine.calibration.problem import JointProblem
    from engine.calibration.settings import CalibrationSettings
    from engine.fitting import cost, model
    from tests.support.synthetic import sample_surface, test_pose

    subject = model.Subject()
    pose = test_pose(seed=3)
    pts = sample_surface(pose, subject, 3000, seed=1)
    fd = cost.prepare_frame(pts, np.array([[0.0, -3.0, 1.0]]), max_points=3000, seed=0)
    sub = pts.astype(np.float64)
    frame = Frame(0, 0, pts, fd, cKDTree(sub), sub)
    s = CalibrationSettings(hands=False, round_lo=(), round_hi=(), softmin=1e-6)
    prob = JointProblem([frame], s)
    x = prob.pack(subject.lengths, subject.radii, 1.0, pose[None])
    seg_len, seg_rad, _, _, rot, head = prob.geometry(x)
    np.testing.assert_allclose(seg_len, model.surface_lengths(subject))
    d, arg = prob.data_distances(rot, head, seg_len, seg_rad)
    hd = sk.LIMBS.index("head")
    on_head = arg[0] == hd
    # some of the head's points lie on its dome, above where its side ends
    along = (sub - head[0, hd]) @ rot[0, hd, :, 1]
    assert (along[on_head] > seg_len[hd] + 0.5 * seg_rad[hd]).sum() > 10
    assert np.abs(d).max() < 1e-4, np.abs(d).max()
