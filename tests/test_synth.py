"""Synthetic body (engine.evaluation.body) and depth-sensor rendering with faults (engine.evaluation.synth)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from engine import skeleton as sk
from engine.evaluation import body, synth
from engine.fitting import model


def _posed(tpose=False, **dofs):
    p = np.zeros(sk.N_DOF) if tpose else model.CANONICAL.copy()
    for k, v in dofs.items():
        p[sk.dof_index(k)] = v
    return body.posed_from_model(p[None], model.Subject())


# Left forearm across the front of the chest (checked below: the wrist is right of centre
# and in front of the torso).
ACROSS = dict(l_shoulder_rz=-60, l_shoulder_rx=45, l_shoulder_ry=60, l_elbow_rx=100)


def _rows(a: np.ndarray) -> set:
    return {r.tobytes() for r in np.ascontiguousarray(a, dtype=np.float32)}


def test_body_is_not_cylinders():
    posed = _posed(tpose=True)
    dims = body.dimensions(posed.joints)
    assert dims.chest_half_width > 1.3 * dims.chest_half_depth       # wider than deep
    pts = body.surface(posed, 0, dims, 0.005)
    j = dict(zip(sk.JOINTS, posed.joints[0]))
    # Hands extend beyond the wrists (T-pose: along +X past the left wrist).
    assert pts[:, 0].max() > j["l_wrist"][0] + 0.12
    # The head is wider front-to-back than side-to-side, and reaches the head joint.
    assert dims.head_axes[1] > dims.head_axes[0]
    # Nothing below the hips by default (a speaker seated behind a desk).
    assert pts[:, 2].min() > j["root"][2] - 0.05


def test_arm_in_front_of_torso_hides_it():
    posed = _posed(**ACROSS)
    j = dict(zip(sk.JOINTS, posed.joints[0]))
    assert j["l_wrist"][0] < 0.0 and j["l_wrist"][1] < -0.15
    dims = body.dimensions(posed.joints)
    sensor = synth.default_sensors(1)[0]
    spacing = synth.sample_spacing(posed, [sensor])
    full = synth.render(body.surface(posed, 0, dims, spacing), sensor)
    torso_pts = body._torso(posed.spine[0], posed.lateral[0],
                            np.stack([j["l_shoulder"], j["r_shoulder"]]), dims, spacing)
    torso = synth.render(torso_pts, sensor)
    fa = dims.forearm_radii
    arm = synth.render(body.tube(j["l_elbow"], j["l_wrist"], (fa[0],) * 2, (fa[1],) * 2,
                                 spacing), sensor)
    both = np.intersect1d(arm.pixel, torso.pixel)
    assert both.size > 100                      # the forearm covers part of the torso
    d_full = full.image.reshape(-1)[both]
    d_torso = torso.image.reshape(-1)[both]
    d_arm = arm.image.reshape(-1)[both]
    assert np.all(d_full <= d_arm + 1e-9)       # the sensor sees the arm there ...
    assert np.all(d_full < d_torso - 0.02)      # ... never the torso behind it
    hidden = _rows(torso_pts) & _rows(full.points[np.isin(full.pixel, both)])
    assert not hidden
    # Elsewhere the torso is visible: occlusion is local, not a blanket removal.
    seen = _rows(torso_pts) & _rows(full.points)
    assert len(seen) > 500


def _clouds(faults, seed=0, points=0, distance=2.0, **kw):
    posed = _posed(**ACROSS, **kw)
    dims = body.dimensions(posed.joints)
    opts = synth.Options(synth.default_sensors(1, distance=distance), faults, seed, points)
    return posed, dims, next(iter(synth.synthesise(posed, dims, opts)))


def test_noise_switches_off_exactly():
    posed, dims, clean = _clouds(synth.Faults.clean())
    spacing = synth.sample_spacing(posed, synth.default_sensors(1))
    surface = _rows(body.surface(posed, 0, dims, spacing))
    assert len(clean) > 1000
    assert _rows(clean) <= surface              # every clean point is a surface sample
    # Each fault at zero is the clean render, bit for bit, whatever the seed.
    for name in ("depth", "dropout", "holes", "flying", "outliers"):
        one = replace(synth.Faults.clean(), **{name: 0})
        np.testing.assert_array_equal(_clouds(one, seed=7)[2], clean)
    np.testing.assert_array_equal(_clouds(synth.Faults().scaled(0.0), seed=3)[2], clean)


def test_each_fault_does_what_it_says():
    _, _, clean = _clouds(synth.Faults.clean())
    off = synth.Faults.clean()
    depth = _clouds(replace(off, depth=1.0))[2]
    assert depth.shape == clean.shape and not np.array_equal(depth, clean)
    # Depth noise moves points along their viewing ray only.
    cam = np.array(synth.default_sensors(1)[0].position)
    a, b = clean - cam, depth - cam
    cos = np.sum(a * b, axis=1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
    assert np.all(cos > 1 - 1e-6)
    drop = _clouds(replace(off, dropout=0.3))[2]
    assert 0.6 < len(drop) / len(clean) < 0.8 and _rows(drop) <= _rows(clean)
    holes = _clouds(replace(off, holes=3, hole_radius=5))[2]
    assert len(holes) < len(clean) - 50 and _rows(holes) <= _rows(clean)
    fly = _clouds(replace(off, flying=1.0))[2]
    moved = np.linalg.norm(fly - clean, axis=1) > 1e-6
    assert 0.02 < moved.mean() < 0.5                     # edges only
    assert np.all(np.linalg.norm(fly - cam, axis=1)[moved]
                  > np.linalg.norm(clean - cam, axis=1)[moved])   # pushed away from the sensor
    out = _clouds(replace(off, outliers=0.05), points=800)[2]
    assert len(out) == 800


def test_depth_noise_grows_with_distance_squared():
    off = synth.Faults.clean()
    cam = lambda d: np.array(synth.default_sensors(1, distance=d)[0].position)  # noqa: E731
    spread = {}
    for d in (1.5, 3.0):
        _, _, c = _clouds(off, distance=d)
        _, _, n = _clouds(replace(off, depth=1.0), distance=d, seed=5)
        res = np.linalg.norm(n - cam(d), axis=1) - np.linalg.norm(c - cam(d), axis=1)
        spread[d] = res.std()
    expect = synth.sigma(3.0) / synth.sigma(1.5)
    assert spread[3.0] / spread[1.5] == pytest.approx(expect, rel=0.2)


def test_reproducible_and_seeded():
    f = synth.Faults()
    a = _clouds(f, seed=1, points=1000)[2]
    b = _clouds(f, seed=1, points=1000)[2]
    c = _clouds(f, seed=2, points=1000)[2]
    np.testing.assert_array_equal(a, b)
    assert a.shape == (1000, 3) and a.dtype == np.float32
    assert not np.array_equal(a, c)


def test_two_sensors_see_more_of_the_side():
    posed = _posed()
    dims = body.dimensions(posed.joints)
    one = next(iter(synth.synthesise(posed, dims, synth.Options(
        synth.default_sensors(1), synth.Faults.clean(), 0, 0))))
    two = next(iter(synth.synthesise(posed, dims, synth.Options(
        synth.default_sensors(2), synth.Faults.clean(), 0, 0))))
    assert len(two) > 1.3 * len(one)
    # The torso's back half (+Y) is barely seen from the front, more from the side.
    assert (two[:, 1] > 0.02).sum() > 3 * max(1, (one[:, 1] > 0.02).sum())


def test_legs_only_on_request(shared_mocap):
    from engine.evaluation import roles
    from engine.io import bvh

    path = shared_mocap / "bandai_namco" / "dataset-1_bye_normal_001.bvh"
    if not path.exists():
        pytest.skip(f"{path} absent")
    m = bvh.load(path)
    posed = roles.pose(m, roles.map_roles(m), np.array([0]))
    dims = body.dimensions(posed.joints)
    seated = body.surface(posed, 0, dims, 0.01)
    standing = body.surface(posed, 0, dims, 0.01, legs=True)
    # Below the hips only the hanging hands (within a hand's length of a wrist).
    low = seated[seated[:, 2] < -0.05]
    wrists = posed.joints[0, [sk.JOINTS.index("l_wrist"), sk.JOINTS.index("r_wrist")]]
    near = np.linalg.norm(low[:, None] - wrists[None], axis=2).min(axis=1)
    assert np.all(near < dims.hand_length + 0.03)
    assert standing[:, 2].min() < -0.7        # the shins reach towards the floor


def _point_segment_distance(p, a, b):
    ab = b - a
    t = np.clip(((p[:, None] - a) * ab).sum(-1) / (ab * ab).sum(-1), 0.0, 1.0)
    return np.linalg.norm(p[:, None] - (a + t[..., None] * ab), axis=-1)


def test_cloud_and_truth_agree_on_real_motion(shared_mocap, tmp_path):
    """The yardstick itself: the rendered surface sits around the truth skeleton."""
    from engine.evaluation import takes

    for path in (shared_mocap / "cmu" / "141_16.bvh",
                 shared_mocap / "bandai_namco" / "dataset-1_bow_normal_001.bvh"):
        if not path.exists():
            pytest.skip(f"{path} absent")
        out = tmp_path / path.stem
        takes.synth_bvh(path, out, frames="0:120", stride=40, faults=synth.Faults.clean(),
                           points=0)
        from engine import io

        seq = io.open_sequence(out / "cloud.npz")
        truth = np.load(out / "truth.npz")["joints"]
        # Frame numbers keep the source's (0, 40, 80) and so does the rate they count at.
        assert list(seq.frames) == [0, 40, 80]
        from engine.io import bvh

        assert seq.fps == pytest.approx(bvh.load(path).fps)
        assert float(np.load(out / "truth.npz")["fps"]) == pytest.approx(seq.fps)
        heads = [sk.JOINTS.index(b["head_joint"]) for b in sk.BONES]
        tails = [sk.JOINTS.index(b["name"]) for b in sk.BONES]
        for k in range(len(seq)):
            pts = seq.read(k).points.astype(np.float64)
            d = _point_segment_distance(pts, truth[k, heads], truth[k, tails]).min(axis=1)
            # Skin within a torso's half-width of the bones (hands reach ~20 cm past the
            # wrist), and most of it within a limb's thickness.
            assert d.max() < 0.25, (path.name, k, d.max())
            assert 0.02 < np.median(d) < 0.12, (path.name, k, np.median(d))
