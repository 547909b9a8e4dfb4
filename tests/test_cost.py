"""The cost kernels against their numpy references (tests/support/naive.py), and the cost's
behaviour on clouds rendered from the model itself."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from engine import skeleton as sk
from engine.fitting import cost, fk_kernel, frame_data, model
from tests.support import naive

S = model.Subject()
KINDS = ("cylinder", "endpoints")
VIEW = np.array([0.3, -2.6, 1.3])  # a sensor in front of the subject (who faces -Y)


def random_pose(rng, spread=0.6):
    """A plausible pose: canonical plus a random fraction of each dof's range."""
    p = model.CANONICAL.copy()
    p[:3] = rng.normal(0.0, 0.05, 3) + [0.0, 0.0, 0.9]
    span = (model.HI - model.LO)[3:]
    p[3:] += rng.uniform(-0.5, 0.5, 21) * spread * np.minimum(span, 120.0)
    p[sk.dof_index("root_ry")] = rng.uniform(-60, 60)  # roughly facing the sensor
    for side in ("l", "r"):  # flex the elbows so the forearm twist is observable
        p[sk.dof_index(f"{side}_elbow_rx")] = rng.uniform(25, 110)
    return model.clip(p)


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(7)
    p = random_pose(rng)
    pts = naive.render_model_cloud(p, S, VIEW, 1500, rng)
    return p, pts, cost.prepare_frame(pts, VIEW[None])


# ----------------------------------------------------------------- kernels vs numpy
def test_fk_kernel_matches_model():
    rng = np.random.default_rng(0)
    params = model.LO + rng.random((64, model.N_DOF)) * (model.HI - model.LO)
    params[:, :3] = rng.normal(0, 1, (64, 3))
    rot, head = fk_kernel.bone_frames(params, S.lengths)
    rot_ref, head_ref = model.bone_frames(params, S)
    np.testing.assert_allclose(rot, rot_ref, atol=1e-12)
    np.testing.assert_allclose(head, head_ref, atol=1e-12)
    a, b = fk_kernel.segments(params, S.lengths)
    a_ref, b_ref = model.segments(params, S)
    np.testing.assert_allclose(b, b_ref, atol=1e-12)
    np.testing.assert_allclose(fk_kernel.forward_kinematics(params, S.lengths),
                               model.forward_kinematics(params, S), atol=1e-12)
    # one pose's output joints: the batch's numbers to the bit
    batch = fk_kernel.forward_kinematics(params, S.lengths)
    for q, want in zip(params, batch):
        np.testing.assert_array_equal(fk_kernel.joints_one(q, S.lengths), want)
    # both against the independent reference (4x4 transforms, scipy's Euler angles)
    rot_naive, head_naive = naive.bone_frames(params, S.lengths)
    np.testing.assert_allclose(rot_ref, rot_naive, atol=1e-12)
    np.testing.assert_allclose(head_ref, head_naive, atol=1e-12)
    np.testing.assert_allclose(a_ref, naive.segments(params, S.lengths)[0], atol=1e-12)
    np.testing.assert_allclose(b_ref, naive.segments(params, S.lengths)[1], atol=1e-12)


@pytest.mark.parametrize("hands, kind, aspect, head", [
    (True, "cylinder", 1.0, (1.0, 0.0)), (False, "cylinder", 0.6, (1.25, 0.25)),
    (True, "cylinder", 0.8, (0.8, -0.3)), (True, "endpoints", 0.5, (1.25, 0.25))])
def test_hand_trunk_and_head_geometry_match_numpy(hands, kind, aspect, head):
    subject = model.Subject(lengths=S.lengths * 1.1, radii=S.radii * 0.9)
    s = cost.CostSettings(kind=kind, hands=hands, trunk_aspect=aspect, head_aspect=head[0],
                          head_forward=head[1])
    for got, want in zip(cost.hand_geometry(subject, s), naive.hand_geometry(subject, hands)):
        np.testing.assert_allclose(got, want, atol=1e-15)
    np.testing.assert_allclose(cost.limb_ellipses(subject, s),
                               naive.limb_ellipses(subject, kind, aspect, *head), atol=1e-15)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 300), p=st.integers(1, 7),
       kind=st.sampled_from(KINDS), tau=st.floats(0.01, 2.0))
def test_data_to_model_kernel_matches_numpy(seed, n, p, kind, tau):
    rng = np.random.default_rng(seed)
    a = rng.normal(0, 0.5, (p, 9, 3)).astype(np.float32)
    b = (a + rng.normal(0, 0.3, (p, 9, 3))).astype(np.float32)
    if seed % 5 == 0:
        b[:, 0] = a[:, 0]  # a degenerate (zero-length) limb
    radii = rng.uniform(0.01, 0.2, 9).astype(np.float32)
    pts = rng.normal(0, 0.7, (n, 3)).astype(np.float32)
    # hands on a random subset of limbs (none when seed % 3 == 0)
    hlen = (rng.uniform(0.05, 0.3, 9) * (rng.random(9) < 0.4) * (seed % 3 != 0)).astype(np.float32)
    hrad = rng.uniform(0.01, 0.06, 9).astype(np.float32)
    if seed % 5 == 0:  # a zero-length limb has no direction to carry a hand along
        hlen[0] = 0.0
    hands = (hlen, hrad) if seed % 3 else None
    got = cost.kernel_data_to_model(a, b, radii, *(np.ascontiguousarray(pts[:, i]) for i in range(3)),
                                    kind=kind, tau=tau, hand_lengths=hands and hlen,
                                    hand_radii=hands and hrad)
    want = naive.data_to_model(a, b, radii, pts, kind, tau, hands and (hlen, hrad))
    np.testing.assert_allclose(got, want, rtol=2e-5, atol=2e-6)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), kind=st.sampled_from(KINDS),
       weight=st.sampled_from([0.0, 1.0, 2.5]), samples=st.integers(1, 40),
       views=st.integers(0, 3), n=st.integers(2, 800),
       limb_w=st.one_of(st.none(), st.integers(1, 5).map(cost.phase_limb_weights),
                        st.lists(st.floats(0, 3), min_size=9, max_size=9)),
       hands=st.booleans(), aspect=st.sampled_from([1.0, 0.7, 0.5]))
def test_evaluate_matches_numpy(seed, kind, weight, samples, views, n, limb_w, hands, aspect):
    rng = np.random.default_rng(seed)
    truth = random_pose(rng)
    a, b = model.segments(truth[None], S)
    # a rough cloud around the true limbs plus clutter (cheaper than rendering)
    t = rng.random((n, 1))
    limb = rng.integers(0, 9, n)
    pts = a[0, limb] + t * (b[0, limb] - a[0, limb]) + rng.normal(0, 0.06, (n, 3))
    pts[: n // 10] = rng.uniform(-1.5, 1.5, (n // 10, 3)) + [0, 0, 1]
    vps = None if views == 0 else rng.normal(0, 1, (views, 3)) * [1, 0.3, 0.3] + [0, -2.5, 1.2]
    frame = cost.prepare_frame(pts.astype(np.float32), vps, max_points=500, seed=seed % 97)
    s = cost.CostSettings(kind=kind, tau=0.08, model_weight=weight, samples_per_limb=samples,
                          limb_weights=limb_w, hands=hands, trunk_aspect=aspect)
    params = np.stack([truth] + [random_pose(rng) for _ in range(5)])
    got = cost.evaluate(params, S, frame, s)
    np.testing.assert_allclose(got, naive.evaluate(params, S, frame, s), rtol=1e-4, atol=1e-6)
    limbs = cost.evaluate_limbs(params, S, frame, s)
    # a point whose two nearest limbs are equally near (to float32 precision) may go to
    # either: compare per limb only the particles without such ties
    # (on the cost's own surface: the head's capsule stops short of its tip joint)
    _, _, _, d = naive._geometry(params, naive.surface_subject(S), frame, s)
    d = np.sort(d, axis=2)
    clear = ((d[:, :, 1] - d[:, :, 0]) > 1e-5 * (1 + d[:, :, 0])).all(axis=1)
    np.testing.assert_allclose(limbs[clear], naive.evaluate_limbs(params, S, frame, s)[clear],
                               rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(limbs.sum(axis=1), got, rtol=1e-9, atol=1e-12)


def test_model_to_data_kernel_matches_numpy(scene):
    rng = np.random.default_rng(3)
    _, _, frame = scene
    params = np.stack([random_pose(rng) for _ in range(16)])
    rot, head = model.bone_frames(params, S)
    for count, tau in ((24, 0.1), (7, 0.03)):
        for kind in KINDS:
            got = cost.kernel_model_to_data(rot, head, S, frame, samples_per_limb=count, tau=tau,
                                            kind=kind)
            np.testing.assert_allclose(got, naive.model_to_data(rot, head, S, frame, count, tau, kind),
                                       rtol=1e-9, atol=1e-12)


# ----------------------------------------------------------------- behaviour
def test_trunk_is_elliptic_wider_than_deep():
    s = cost.CostSettings(model_weight=0.0, hands=False, trunk_aspect=0.6)
    sa, sb, sc, off = cost.limb_ellipses(S, s)[0]
    assert off == 0.0
    assert sa > S.radii[0] > sb and (sa + sb) / 2 == pytest.approx(S.radii[0])
    assert sb / sa == pytest.approx(0.6) and sc == pytest.approx(S.radii[0])
    assert cost.limb_ellipses(S, cost.CostSettings())[0, 1] > 0  # elliptic by default (0.8)
    assert not cost.limb_ellipses(S, cost.CostSettings(trunk_aspect=1.0))[0].any()
    # points around the middle of the canonical trunk (local X = world X, Z = world -Y)
    a, b = model.segments(model.CANONICAL[None], S)
    ang = np.linspace(0, 2 * np.pi, 60, endpoint=False)
    mid = 0.5 * (a[0, 0] + b[0, 0])
    pts = (mid + np.stack([sa * np.cos(ang), -sb * np.sin(ang), 0.05 * np.sin(3 * ang)], axis=1))
    frame = cost.prepare_frame(pts.astype(np.float32), VIEW[None])
    assert cost.evaluate(model.CANONICAL, S, frame, s)[0] < 1e-5
    circle = dataclasses.replace(s, trunk_aspect=1.0)
    assert cost.evaluate(model.CANONICAL, S, frame, circle)[0] > 0.01
    with pytest.raises(ValueError, match="trunk_aspect"):
        cost.CostSettings(trunk_aspect=0.1)


def test_head_is_deeper_than_wide_and_forward_of_its_bone():
    s = cost.CostSettings(model_weight=0.0, hands=False)
    h = sk.LIMBS.index("head")
    sa, sb, sc, off = cost.limb_ellipses(S, s)[h]
    r = S.radii[h]
    assert sb > r > sa and sb / sa == pytest.approx(1.25) and (sa + sb) / 2 == pytest.approx(r)
    assert off == pytest.approx(0.25 * r) and sc == pytest.approx(r)
    # a ring around the canonical head's capsule segment (local X = world X, Z = world -Y),
    # centred forward of the bone: the default head explains it, a round centred one not
    surf = model.surface_lengths(S)
    a, _ = model.segments(model.CANONICAL[None], S)
    ang = np.linspace(0, 2 * np.pi, 60, endpoint=False)
    mid = a[0, h] + np.array([0.0, -off, 0.5 * surf[h]])
    pts = mid + np.stack([sa * np.cos(ang), -sb * np.sin(ang), np.zeros_like(ang)], axis=1)
    frame = cost.prepare_frame(pts.astype(np.float32), VIEW[None])
    only_head = dataclasses.replace(s, limb_weights=None)
    assert cost.evaluate_limbs(model.CANONICAL, S, frame, only_head)[0, h] < 1e-5
    round_centred = dataclasses.replace(s, head_aspect=1.0, head_forward=0.0)
    assert cost.evaluate_limbs(model.CANONICAL, S, frame, round_centred)[0, h] > 0.005
    for bad in ({"head_aspect": 3.0}, {"head_forward": 2.0}, {"head_aspect": "1"}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            cost.CostSettings(**bad)


def test_hand_points_are_explained_by_the_hand_and_count_as_the_forearms():
    a, b = model.segments(model.CANONICAL[None], S)
    li = sk.LIMBS.index("l_wrist")
    hlen, hrad = cost.hand_geometry(S, cost.CostSettings())
    assert hlen[li] > 0.1 and 0.02 < hrad[li] < 0.06 and (hlen > 0).sum() == 2
    unit = (b[0, li] - a[0, li]) / np.linalg.norm(b[0, li] - a[0, li])
    side = np.cross(unit, [0.0, 1.0, 0.0])
    side /= np.linalg.norm(side)
    t = np.linspace(0.03, hlen[li], 40)[:, None]
    pts = (b[0, li] + t * unit + hrad[li] * side).astype(np.float32)  # on the hand's surface
    frame = cost.prepare_frame(pts, VIEW[None])
    on = cost.CostSettings(model_weight=0.0)
    off = cost.CostSettings(model_weight=0.0, hands=False)
    assert cost.evaluate(model.CANONICAL, S, frame, on)[0] < 1e-5
    assert cost.evaluate(model.CANONICAL, S, frame, off)[0] > 0.02
    share = cost.evaluate_limbs(model.CANONICAL, S, frame, on)[0]
    assert share.shape == (9,) and share[li] == pytest.approx(share.sum(), abs=1e-12)
    with pytest.raises(ValueError, match="hands"):
        cost.CostSettings(hands=1)


def test_truncation_caps_outliers():
    rng = np.random.default_rng(1)
    a = rng.normal(0, 0.1, (1, 9, 3)).astype(np.float32)
    b = (a + 0.2).astype(np.float32)
    radii = np.full(9, 0.05, np.float32)
    far = np.full(50, 100.0, np.float32)
    for kind in KINDS:
        got = cost.kernel_data_to_model(a, b, radii, far, far.copy(), far.copy(), kind=kind, tau=0.1)
        assert got[0] == pytest.approx(0.1, rel=1e-6)
    # an outlier moves the cost by at most tau / N
    p = naive.render_model_cloud(model.CANONICAL, S, VIEW, 400, rng)
    base = cost.prepare_frame(p.astype(np.float32), VIEW[None])
    bad = cost.prepare_frame(np.vstack([p, [[50.0, 50.0, 50.0]]]).astype(np.float32), VIEW[None])
    s = cost.CostSettings(model_weight=0.0)
    d = cost.evaluate(model.CANONICAL, S, bad, s)[0] - cost.evaluate(model.CANONICAL, S, base, s)[0] * 400 / 401
    assert 0 < d <= 0.1 / 401 + 1e-7


def test_model_to_data_small_on_own_surface_and_grows_off_data(scene):
    p, pts, frame = scene
    s = cost.CostSettings()
    rot, head = model.bone_frames(p[None], S)
    own = cost.kernel_model_to_data(rot, head, S, frame)[0]
    assert own < 0.02 * s.tau
    moved = p.copy()
    moved[sk.dof_index("l_shoulder_rz")] = 80.0 if p[sk.dof_index("l_shoulder_rz")] < 20 else -80.0
    rot, head = model.bone_frames(moved[None], S)
    off = cost.kernel_model_to_data(rot, head, S, frame)[0]
    assert off > own + 0.005  # two limbs of nine in free space: ~ (2/9) * tau / 2


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("weight", [0.0, 1.0])
def test_true_pose_beats_perturbations(kind, weight):
    rng = np.random.default_rng(11)
    s = cost.CostSettings(kind=kind, model_weight=weight)
    for _ in range(3):
        p = random_pose(rng)
        shape = "capsule" if kind == "cylinder" else "spheroid"  # each kind's own limb shape
        pts = naive.render_model_cloud(p, S, VIEW, 1500, rng, noise=0.005, shape=shape)
        frame = cost.prepare_frame(pts, VIEW[None])
        perturbed = []
        for i in range(model.N_DOF):
            for sign in (-1, 1):
                q = p.copy()
                q[i] += sign * (0.04 if i < 3 else 12.0)
                perturbed.append(q)
        perturbed = np.array(perturbed)
        c0 = cost.evaluate(p, S, frame, s)[0]
        c = cost.evaluate(perturbed, S, frame, s)
        # a perturbation clipped back by a limit is not a perturbation; others must cost more,
        # except the twists of the neck and head: axially symmetric limbs whose only child
        # is coaxial cannot see them
        moved = np.abs(model.clip(perturbed) - p).max(axis=1) > 1e-9
        moved[[2 * sk.dof_index(n) + k for n in ("clavicle_ry", "neck_ry") for k in (0, 1)]] = False
        # the model->data term is quantised (fixed samples, depth-buffer pixels): with it, a
        # perturbation may win by at most 2% of the cost; the data term alone, never
        slack = 0.0 if weight == 0 else 0.02 * c0
        worse = c > c0 - slack
        assert worse[moved].all(), [sk.DOF_NAMES[i // 2] for i in np.flatnonzero(moved & ~worse)]
        assert (c[moved] > c0).mean() > 0.9


def test_virtual_viewpoint_is_on_the_sensor_side():
    rng = np.random.default_rng(5)
    for trial in range(9):
        p = random_pose(rng)
        yaw = rng.uniform(0, 2 * np.pi)
        vp = np.array([2.5 * np.sin(yaw), -2.5 * np.cos(yaw), 1.2 + rng.normal(0, 0.3)])
        pts = naive.render_model_cloud(p, S, vp, 1500, rng, noise=(0.0, 0.01, 0.02)[trial % 3])
        frame = cost.prepare_frame(pts, None)
        assert frame.viewpoints is None and frame.sensors.shape == (1, 3)
        toward = (frame.sensors[0] - frame.centroid) @ (vp - frame.centroid)
        assert toward > 0
        again = cost.prepare_frame(pts, None)
        np.testing.assert_array_equal(again.sensors, frame.sensors)


def test_prepare_frame_downsamples_deterministically():
    rng = np.random.default_rng(2)
    pts = rng.normal(0, 0.3, (50_000, 3))
    a = cost.prepare_frame(pts, max_points=1500, seed=4)
    b = cost.prepare_frame(pts, max_points=1500, seed=4)
    c = cost.prepare_frame(pts, max_points=1500, seed=5)
    assert a.n == 1500 and a.px.dtype == np.float32 and a.px.flags.c_contiguous
    np.testing.assert_array_equal(a.points, b.points)
    assert not np.array_equal(a.points, c.points)
    # every kept point is an input point; small clouds are kept whole
    assert np.isin(a.px, pts[:, 0].astype(np.float32)).all()
    assert cost.prepare_frame(pts[:10]).n == 10
    np.testing.assert_allclose(a.lo, a.points.min(axis=0), atol=1e-6)
    np.testing.assert_allclose(a.centroid, a.points.astype(np.float64).mean(axis=0), atol=1e-6)


def test_depth_buffer_holds_every_point():
    rng = np.random.default_rng(4)
    pts = naive.render_model_cloud(random_pose(rng), S, VIEW, 1200, rng)
    frame = cost.prepare_frame(pts, VIEW[None])
    cam = frame.cams[0]
    rel = pts - cam[:3]
    z = rel @ cam[9:12]
    col = (cam[12] * (rel @ cam[3:6]) / z - cam[13]).astype(int)
    row = (cam[12] * (rel @ cam[6:9]) / z - cam[14]).astype(int)
    zb = frame.depth[0][row, col]
    assert (zb > 0).all() and (zb <= z + 1e-4).all()


@pytest.mark.parametrize("case", ["body", "plane", "line", "duplicates", "clusters", "lattice",
                                  "lone", "volume", "two"])
def test_nn_distances_kernel_matches_numpy(case):
    rng = np.random.default_rng(11)
    if case == "body":
        pts = naive.render_model_cloud(random_pose(rng), S, VIEW, 900, rng).astype(np.float64)
    elif case == "plane":
        pts = np.c_[rng.uniform(-1, 1, (700, 2)), np.zeros(700)]
    elif case == "line":
        pts = np.c_[rng.uniform(0, 3, 300), np.zeros((300, 2))]
    elif case == "duplicates":
        pts = rng.normal(size=(200, 3))
        pts = np.vstack([pts, pts[:50]])
    elif case == "clusters":  # two far clusters: the search must cross the gap between them
        pts = np.vstack([rng.normal(0, 0.01, (100, 3)), rng.normal(5, 0.01, (3, 3))])
    elif case == "lattice":  # ties everywhere, points on the grid's cell walls
        g = np.arange(12) * 0.25
        pts = np.stack(np.meshgrid(g, g[:7], [0.0, 0.5]), axis=-1).reshape(-1, 3)
        pts = rng.permutation(np.vstack([pts, pts[::5] + [0.0, 0.0, 0.25]]))
    elif case == "lone":  # one point far from a dense patch: its search spans the grid
        pts = np.vstack([rng.uniform(0, 0.1, (400, 3)) * [1, 1, 0], [[3.0, 2.0, 0.01]]])
    elif case == "volume":  # a filled box rather than a surface
        pts = rng.uniform(-1, 1, (800, 3))
    else:
        pts = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 2.0]])
    out = np.empty(pts.shape[0])
    frame_data._nn_distances(np.ascontiguousarray(pts), out)
    want = naive.nn_distances(pts)
    np.testing.assert_allclose(out, want, rtol=1e-12, atol=1e-15)
    assert frame_data.spacing_of(pts) == pytest.approx(np.median(want), rel=1e-12)


def test_nn_distances_of_one_point_is_inf():
    out = np.zeros(1)
    frame_data._nn_distances(np.zeros((1, 3)), out)
    assert out[0] == np.inf


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("n", [1, 7, 1000, 20000])
def test_columns_kernel_matches_numpy_bit_for_bit(dtype, n):
    rng = np.random.default_rng(n)
    pts = (rng.normal(size=(n, 3)) * [0.3, 0.2, 0.8] + [0.1, 2.5, 1.0]).astype(dtype)
    for got, want in zip(frame_data._columns(pts), naive.columns(pts)):
        assert got.dtype == want.dtype and got.flags.c_contiguous
        np.testing.assert_array_equal(got, want)


def test_splat_kernel_matches_numpy():
    rng = np.random.default_rng(12)
    for h, w, n in [(7, 9, 20), (40, 30, 500), (1, 1, 3), (5, 5, 0)]:
        rows = rng.integers(0, h, n)
        cols = rng.integers(0, w, n)
        z = rng.uniform(0.5, 3.0, n)
        got = frame_data._splat(rows, cols, z, h, w)
        np.testing.assert_array_equal(got, naive.splat(rows, cols, z, h, w))


# ----------------------------------------------------------------- validation
@pytest.mark.parametrize("bad, msg", [
    (np.zeros((10, 2)), "shape"),
    (np.zeros((10, 3), np.int32), "float32 or float64"),
    (np.zeros((0, 3)), "empty"),
    (np.array([[0.0, np.nan, 0.0]] * 3), "NaN"),
    ([[0.0, 0.0, 0.0]], "numpy array"),
])
def test_prepare_frame_rejects(bad, msg):
    with pytest.raises(ValueError, match=msg):
        cost.prepare_frame(bad)


def test_bad_arguments_rejected(scene):
    _, _, frame = scene
    with pytest.raises(ValueError, match="shape"):
        cost.prepare_frame(np.zeros((5, 3)), np.zeros((2, 2)))
    with pytest.raises(ValueError, match=r"\(P, 24\)"):
        cost.evaluate(np.zeros((3, 23)), S, frame)
    with pytest.raises(ValueError, match="NaN"):
        cost.evaluate(np.full(24, np.nan), S, frame)
    with pytest.raises(ValueError, match="kind"):
        cost.CostSettings(kind="sphere")
    with pytest.raises(ValueError, match="tau"):
        cost.CostSettings(tau=0.0)
    with pytest.raises(ValueError, match="tau"):
        cost.CostSettings(tau="0.1")
    with pytest.raises(ValueError, match="model_weight"):
        cost.CostSettings(model_weight=-1.0)
    with pytest.raises(ValueError, match="samples_per_limb"):
        cost.CostSettings(samples_per_limb=2.5)
    with pytest.raises(ValueError, match="FrameData"):
        cost.evaluate(model.CANONICAL, S, "frame")
    a = np.zeros((2, 9, 3), np.float32)
    x = np.zeros(5, np.float32)
    r = np.full(9, 0.05, np.float32)
    with pytest.raises(ValueError, match="float32"):
        cost.kernel_data_to_model(a.astype(np.float64), a, r, x, x, x)
    with pytest.raises(ValueError, match="shape"):
        cost.kernel_data_to_model(a, a[:1], r, x, x, x)
    with pytest.raises(ValueError, match="contiguous"):
        cost.kernel_data_to_model(a, a, r, np.zeros(10, np.float32)[::2], x, x)
    with pytest.raises(ValueError, match="shape"):
        cost.kernel_data_to_model(a, a, r[:8], x, x, x)


def test_same_costs_with_any_thread_count(scene):
    import numba

    _, _, frame = scene
    rng = np.random.default_rng(8)
    params = np.stack([random_pose(rng) for _ in range(37)])
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = cost.evaluate(params, S, frame)
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
        many = cost.evaluate(params, S, frame)
    finally:
        numba.set_num_threads(before)
    np.testing.assert_array_equal(one, many)
    np.testing.assert_array_equal(cost.evaluate(params[5], S, frame), one[5:6])


def test_tiny_frames_work():
    for n in (1, 2, 5):
        pts = np.random.default_rng(n).normal(0, 0.2, (n, 3)) + [0, 0, 1]
        for vps in (None, VIEW[None]):
            frame = cost.prepare_frame(pts, vps)
            c = cost.evaluate(model.CANONICAL, S, frame)
            assert frame.n == n and np.isfinite(c).all() and c[0] >= 0


def test_evaluate_limbs_points_at_the_moved_arm(scene):
    # the left arm swung up or down into free space in view of the sensor: its own
    # model->data share is what grows most
    p, _, frame = scene
    q = p.copy()
    q[sk.dof_index("l_shoulder_rz")] = 80.0 if p[sk.dof_index("l_shoulder_rz")] < 20 else -80.0
    # (the model->data shares: the points the arm left behind go to whichever limb is
    # nearest, which for this pose includes the trunk and the right forearm)
    def m2d(params):
        d2m_only = cost.CostSettings(model_weight=0.0)
        return (cost.evaluate_limbs(params, S, frame)[0]
                - cost.evaluate_limbs(params, S, frame, d2m_only)[0])
    base, moved = m2d(p), m2d(q)
    assert sk.LIMBS[int(np.argmax(moved - base))] in ("l_elbow", "l_wrist")
    np.testing.assert_allclose(moved[6:], base[6:], atol=1e-12)  # the right arm is untouched


def test_phase_limb_weights():
    assert cost.phase_limb_weights(1) == cost.phase_limb_weights(2) == (1.0,) + (0.0,) * 8
    w3, w4, w5 = (dict(zip(sk.LIMBS, cost.phase_limb_weights(k))) for k in (3, 4, 5))
    assert w3["head"] == w3["neck_top"] == 1 and w3["l_elbow"] == 0
    assert w4["l_shoulder"] == w4["r_elbow"] == 1 and w4["l_wrist"] == w4["r_wrist"] == 0
    assert all(v == 1 for v in w5.values())
    with pytest.raises(ValueError, match="phase"):
        cost.phase_limb_weights(6)
    with pytest.raises(ValueError, match="limb_weights"):
        cost.CostSettings(limb_weights=(1.0,) * 8)
    with pytest.raises(ValueError, match="limb_weights"):
        cost.CostSettings(limb_weights=(1.0,) * 8 + (-1.0,))


def test_idle_limbs_weighted_out_sharpen_the_trunk(scene):
    # with the arms left at their canonical pose (as in the early phases), their free-space
    # penalty swamps the trunk's; weighting them out restores the trunk's signal
    p, _, frame = scene
    trunk = model.CANONICAL.copy()
    trunk[:12] = p[:12]
    off = trunk.copy()
    off[sk.dof_index("root_rz")] += 15.0
    full = cost.evaluate(np.stack([trunk, off]), S, frame, cost.CostSettings(model_weight=1.0))
    only = cost.evaluate(np.stack([trunk, off]), S, frame,
                         cost.CostSettings(limb_weights=cost.phase_limb_weights(3)))
    assert only[1] - only[0] > 0  # the true trunk still wins
    limbs = cost.evaluate_limbs(trunk, S, frame, cost.CostSettings(limb_weights=cost.phase_limb_weights(3)))
    base = cost.evaluate_limbs(trunk, S, frame, cost.CostSettings(model_weight=0.0))
    np.testing.assert_allclose(limbs[0, 3:], base[0, 3:])  # idle limbs: data share only
    assert full[0] > only[0]


def test_thinned_frame_keeps_every_kth_point_and_the_depth_buffers():
    rng = np.random.default_rng(0)
    fd = cost.prepare_frame(rng.normal(size=(1000, 3)).astype(np.float32))
    assert fd.thinned(0) is fd and fd.thinned(1000) is fd
    th = fd.thinned(300)  # every 4th point: 250
    assert th.n == 250
    np.testing.assert_array_equal(th.points, fd.points[::4])
    assert th.px.flags.c_contiguous and th.depth is fd.depth and th.cams is fd.cams
    assert fd.n == 1000  # the frame itself is unchanged
