"""The local refinement (engine.fitting.refine) and its residual kernel (engine.fitting.residuals)."""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np
import pytest

from engine import skeleton as sk
from engine.fitting import cost, model, refine, residuals
from tests.support import naive
from tests.support.synthetic import VIEW, sample_surface
from tests.support.synthetic import test_pose as pose_of

S = model.Subject()
ALL = np.ones(model.N_DOF, dtype=bool)


def _frame(seed: int, n: int = 1500):
    truth = pose_of(seed)
    pts = sample_surface(truth, S, n, seed=seed, viewpoint=VIEW)
    return truth, cost.prepare_frame(pts, VIEW[None], max_points=n, seed=0)


def _rough_frame(rng, n=600, views=1):
    """A cloud around a random pose's limbs plus clutter (not model-shaped)."""
    truth = pose_of(int(rng.integers(1, 1000)))
    a, b = model.segments(truth[None], S)
    t = rng.random((n, 1))
    limb = rng.integers(0, 9, n)
    pts = a[0, limb] + t * (b[0, limb] - a[0, limb]) + rng.normal(0, 0.05, (n, 3))
    pts[: n // 10] = rng.uniform(-1.5, 1.5, (n // 10, 3)) + [0, 0, 1]
    vps = rng.normal(0, 1, (views, 3)) * [1, 0.3, 0.3] + [0, -2.5, 1.2] if views else None
    return truth, cost.prepare_frame(pts.astype(np.float32), vps, max_points=500)


def _err_mm(x, truth):
    d = model.forward_kinematics(x, S)[0] - model.forward_kinematics(truth, S)[0]
    return float(np.linalg.norm(d, axis=1).mean() * 1000)


# ----------------------------------------------------------------- the residual kernel
def test_problem_moved_to_another_frame_scores_as_one_built_there():
    rng = np.random.default_rng(8)
    _, f1 = _frame(3, 800)
    truth, f2 = _rough_frame(rng, views=1)
    cs = cost.CostSettings(trunk_aspect=0.8)
    x = truth + rng.normal(0, 2, (5, model.N_DOF)) * 0.01
    moved = residuals.Problem(S, f1, cs).on(f2)
    np.testing.assert_array_equal(moved.evaluate(x), cost.evaluate(x, S, f2, cs))
    np.testing.assert_array_equal(moved.evaluate_limbs(x), cost.evaluate_limbs(x, S, f2, cs))
    assert moved.n_points == f2.n != f1.n


@pytest.mark.parametrize("settings", [cost.CostSettings(), cost.CostSettings(hands=False),
                                      cost.CostSettings(tau=0.04),
                                      cost.CostSettings(trunk_aspect=0.7)])
def test_closed_form_jacobian_matches_central_differences(settings):
    """``engine.fitting.jacobian``: r0 the kernel's residuals to the bit, and the Jacobian as
    central differences of the numpy reference's residuals wherever the point keeps its
    nearest limb and stays clear of the truncation over the step (at those kinks the
    derivative is one-sided)."""
    rng = np.random.default_rng(11)
    truth, frame = _rough_frame(rng, views=1)
    x = truth + rng.normal(0, 1, model.N_DOF) * np.where(refine.FD_STEP < 0.01, 0.01, 3.0)
    prob = residuals.Problem(S, frame, settings)
    assert prob.closed_form
    idx = np.arange(model.N_DOF)
    r, jac = prob.point_jacobian_closed(x, idx)
    np.testing.assert_array_equal(r, prob.point_jacobian(x, idx[:0], refine.FD_STEP[:0])[0])
    n = frame.n
    h = refine.FD_STEP * 0.1
    poses = np.tile(x, (2 * idx.size + 1, 1))
    poses[1 + idx, idx] += h
    poses[1 + idx.size + idx, idx] -= h
    res, near = naive.residuals(poses, S, frame, settings)[:, :n], \
        naive.nearest_limb(poses, S, frame, settings)
    central = ((res[1:1 + idx.size] - res[1 + idx.size:]) / (2 * h[:, None])).T
    tau = settings.tau / n
    k = idx.size
    smooth = ((near[1:1 + k] == near[0]) & (near[1 + k:] == near[0])
              & (res[1:1 + k] < tau) & (res[1 + k:] < tau)).T
    assert smooth.mean() > 0.5
    # the surface's own kink (|p - c| = r) and the forearm/hand switch are not masked
    close = np.isclose(jac, central, rtol=2e-3, atol=2e-4 / n)
    assert close[smooth].mean() > 0.995, close[smooth].mean()
    assert np.abs(jac).max() > 0.3 / n
    # a clamped point has no derivative; a dof that does not move a point's limb gives 0
    far = res[0] >= tau
    assert (jac[far] == 0).all()
    fore = sk.LIMBS.index("r_wrist")
    elbow = sk.dof_index("r_elbow_rx")
    assert (jac[near[0] != fore, elbow] == 0).all() and np.abs(jac[:, elbow]).max() > 0


def test_closed_form_is_used_only_where_the_cost_allows_it():
    _, frame = _frame(3, 600)
    assert residuals.Problem(S, frame, cost.CostSettings()).closed_form
    assert not residuals.Problem(S, frame, cost.CostSettings(kind="endpoints")).closed_form
    assert residuals.Problem(S, frame, cost.CostSettings(trunk_aspect=0.7)).closed_form


@pytest.mark.parametrize("settings", [
    cost.CostSettings(),
    cost.CostSettings(kind="endpoints", tau=0.06),
    cost.CostSettings(trunk_aspect=0.7, hands=False),
])
def test_point_jacobian_matches_numpy(settings):
    """The forward differences of the points' residuals, with the min over limbs at every
    step, re-scoring only moved limbs: as differences of the numpy reference's residuals
    (float32 distances against float64)."""
    rng = np.random.default_rng(5)
    truth, frame = _rough_frame(rng, views=1)
    x = truth + rng.normal(0, 1, model.N_DOF) * np.where(refine.FD_STEP < 0.01, 0.01, 3.0)
    idx = np.array([0, 4, sk.dof_index("l_shoulder_rz"), sk.dof_index("r_elbow_rx")])
    h = refine.FD_STEP[idx]
    r, jac = residuals.Problem(S, frame, settings).point_jacobian(x, idx, h)
    poses = np.tile(x, (idx.size + 1, 1))
    poses[1 + np.arange(idx.size), idx] += h
    n = frame.n
    ref = naive.residuals(poses, S, frame, settings)[:, :n]
    np.testing.assert_allclose(r, ref[0], rtol=0, atol=2e-6 / n)
    # a 1 mm step moves a distance by at most 1 mm: |entries| <= ~1/N; float32 distances
    # differ from float64 by ~1e-7 m, i.e. 1e-4 of a step
    np.testing.assert_allclose(jac, ((ref[1:] - ref[0]) / h[:, None]).T, rtol=0,
                               atol=2e-3 / n)
    assert np.abs(jac).max() > 0.3 / n
    # an elbow step moves only the forearm (and hand): points whose nearest limb is
    # another and stays so get 0
    near = naive.nearest_limb(poses[[0, 4]], S, frame, settings)
    fore = sk.LIMBS.index("r_wrist")
    other = (near[0] != fore) & (near[1] != fore)
    # exactly 0 (no noise where the point's distance did not change)
    assert (jac[other, 3] == 0).all() and np.abs(jac[~other, 3]).max() > 0


@pytest.mark.parametrize("settings", [
    cost.CostSettings(),
    cost.CostSettings(kind="endpoints", tau=0.06, model_weight=2.0, samples_per_limb=9),
    cost.CostSettings(trunk_aspect=0.7, hands=False, limb_weights=cost.phase_limb_weights(4)),
    cost.CostSettings(model_weight=0.0),
])
@pytest.mark.parametrize("views", [0, 2])
def test_residual_kernel_matches_numpy(settings, views):
    rng = np.random.default_rng(views + 11)
    truth, frame = _rough_frame(rng, views=views)
    params = np.stack([truth] + [pose_of(k) for k in range(2, 6)])
    got, arg = residuals.residuals(params, S, frame, settings, nearest=True)
    n = frame.px.shape[0]
    assert got.shape == (5, n + model.N_LIMB)
    want = naive.residuals(params, S, frame, settings)
    np.testing.assert_allclose(got[:, :n], want[:, :n], rtol=1e-4, atol=1e-6 / n)
    np.testing.assert_allclose(got[:, n:], want[:, n:], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(got.sum(axis=1), cost.evaluate(params, S, frame, settings),
                               rtol=1e-9, atol=1e-12)
    # the correspondences, where the two nearest limbs are not tied to float32 precision
    # the head's capsule as the cost's: capped, elliptic, forward of its bone
    d = np.sort(naive._geometry(params, naive.surface_subject(S), frame, settings)[3], axis=2)
    clear = (d[:, :, 1] - d[:, :, 0]) > 1e-5 * (1 + d[:, :, 0])
    assert clear.mean() > 0.9
    np.testing.assert_array_equal(arg[clear], naive.nearest_limb(params, S, frame, settings)[clear])


# ----------------------------------------------------------------- the refinement
@pytest.mark.parametrize("method", ["lm", "chord", "scipy"])
def test_never_leaves_the_limits_nor_raises_the_cost(method):
    chord = method == "chord"
    method = "lm" if chord else method
    rng = np.random.default_rng(5)
    cs = cost.CostSettings()
    for _trial in range(6 if method == "lm" else 3):
        truth, frame = _rough_frame(rng)
        # narrowed bounds around a start that sits on some of them
        lo = model.LO.copy()
        hi = model.HI.copy()
        lo[:3], hi[:3] = truth[:3] - 0.2, truth[:3] + 0.2
        x0 = model.clip(truth + np.r_[rng.normal(0, 0.1, 3), rng.normal(0, 25, 21)])
        x0[:3] = np.clip(x0[:3], lo[:3], hi[:3])
        pinned = rng.random(model.N_DOF) < 0.2
        x0[pinned] = np.where(rng.random(pinned.sum()) < 0.5, lo[pinned], hi[pinned])
        active = rng.random(model.N_DOF) < 0.8
        f0 = float(cost.evaluate(x0, S, frame, cs)[0])
        r = refine.refine(x0, f0, lo, hi, active, S, frame, cs, 6, method=method,
                          chord=chord)
        assert np.all(r.x >= lo) and np.all(r.x <= hi)
        assert r.f <= f0
        assert r.f == pytest.approx(float(cost.evaluate(r.x, S, frame, cs)[0]), rel=1e-12)
        np.testing.assert_array_equal(r.x[~active], x0[~active])  # inactive dofs untouched


def test_is_deterministic_and_zero_iterations_is_identity():
    truth, frame = _frame(2, 800)
    cs = cost.CostSettings()
    x0 = truth.copy()
    x0[:3] += 0.05
    f0 = float(cost.evaluate(x0, S, frame, cs)[0])
    a = refine.refine(x0, f0, model.LO, model.HI, ALL, S, frame, cs, 5)
    b = refine.refine(x0, f0, model.LO, model.HI, ALL, S, frame, cs, 5)
    np.testing.assert_array_equal(a.x, b.x)
    assert a.f < f0
    c = refine.refine(x0, f0, model.LO, model.HI, ALL, S, frame, cs, 0)
    np.testing.assert_array_equal(c.x, x0)
    assert c.f == f0 and c.evaluations == 0


@pytest.mark.parametrize("seed", [1, 3, 6, 9])
def test_recovers_the_truth_from_10cm_and_15deg_off(seed):
    """Clean model-shaped cloud; start 10 cm off (mostly horizontal) and 15 deg off in yaw."""
    truth, frame = _frame(seed)
    rng = np.random.default_rng(seed)
    cs = cost.CostSettings()
    x0 = truth.copy()
    d = rng.normal(size=3)
    d[2] *= 0.3
    x0[:3] += 0.1 * d / np.linalg.norm(d)
    x0[sk.dof_index("root_ry")] += 15 * rng.choice([-1, 1])
    x0 = model.clip(x0)
    assert _err_mm(x0, truth) > 90
    f0 = float(cost.evaluate(x0, S, frame, cs)[0])
    r = refine.refine(x0, f0, model.LO, model.HI, ALL, S, frame, cs, 20)
    assert _err_mm(r.x, truth) < 5.0


def test_recovers_many_poses_with_the_arms_15deg_off_as_well():
    """The same plus 15 deg on four arm dofs: a local method, so not every time (measured
    from 90-160 mm: 9 of these 12 within 5 mm, the worst 39 mm with the closed-form
    Jacobian; 8 and 21 mm with forward differences; the swarm does the rest)."""
    cs = cost.CostSettings()
    good = 0
    for seed in range(1, 13):
        truth, frame = _frame(seed)
        rng = np.random.default_rng(seed)
        x0 = truth.copy()
        d = rng.normal(size=3)
        d[2] *= 0.3
        x0[:3] += 0.1 * d / np.linalg.norm(d)
        x0[sk.dof_index("root_ry")] += 15 * rng.choice([-1, 1])
        for name in ("l_shoulder_rz", "r_shoulder_rx", "l_elbow_rx", "r_elbow_rx"):
            x0[sk.dof_index(name)] += 15 * rng.choice([-1, 1])
        x0 = model.clip(x0)
        f0 = float(cost.evaluate(x0, S, frame, cs)[0])
        r = refine.refine(x0, f0, model.LO, model.HI, ALL, S, frame, cs, 20)
        err = _err_mm(r.x, truth)
        assert err < 45.0
        good += err < 5.0
    assert good >= 8


def test_the_chord_iterations_score_one_pose_for_a_jacobian():
    truth, frame = _frame(4, 800)
    cs = cost.CostSettings()
    x0 = truth.copy()
    x0[:3] += 0.03
    x0[3:] += 4.0
    x0 = model.clip(x0)
    f0 = float(cost.evaluate(x0, S, frame, cs)[0])
    full = refine.refine(x0, f0, model.LO, model.HI, ALL, S, frame, cs, 3, trunk_first=False)
    chord = refine.refine(x0, f0, model.LO, model.HI, ALL, S, frame, cs, 3, trunk_first=False,
                          chord=True)
    one = refine.refine(x0, f0, model.LO, model.HI, ALL, S, frame, cs, 1, trunk_first=False)
    assert full.iterations == chord.iterations == 3
    # iteration 1 the same; then one pose (the residuals) instead of 1 + 24 per iteration
    assert full.evaluations - chord.evaluations == 2 * model.N_DOF
    # the old Jacobian's later steps still lower the cost (less than fresh ones from here)
    assert full.f <= chord.f < one.f < f0


def test_gradient_kernel_matches_numpy():
    rng = np.random.default_rng(3)
    jac = rng.normal(size=(200, 9))
    jac[rng.random(jac.shape) < 0.4] = 0.0
    w = rng.random(200) * (rng.random(200) < 0.8)
    r = rng.random(200)
    np.testing.assert_allclose(residuals.gradient(jac, w, r), naive.normal_equations(jac, w, r)[1],
                               rtol=1e-10, atol=1e-12)


def test_normal_equations_and_damped_steps_match_numpy():
    rng = np.random.default_rng(2)
    jac = rng.normal(size=(300, 12))
    jac[rng.random(jac.shape) < 0.3] = 0.0
    jac[:, 4] = 0.0  # a dof the residuals do not see
    w = rng.random(300) * (rng.random(300) < 0.8)
    r = rng.random(300)
    a, g = residuals.normal_equations(jac, w, r)
    a_ref, g_ref = naive.normal_equations(jac, w, r)
    np.testing.assert_allclose(np.tril(a), np.tril(a_ref), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(g, g_ref, rtol=1e-10, atol=1e-12)
    lams = np.array([1e-4, 0.1, 10.0])
    steps = residuals.damped_steps(a, g, lams)
    np.testing.assert_allclose(steps, naive.damped_steps(a_ref, g_ref, lams), rtol=1e-7,
                               atol=1e-12)
    assert np.all(steps[:, 4] == 0.0)


def test_fit_options_set_the_refinement():
    from engine.cli.fit import settings_for
    from engine.fitting.settings import FitSettings, OptionError, from_options

    base = ["in.npz", "--output", "out.jsonl"]
    d = settings_for(base)
    assert (d.refine, d.refine_bootstrap, d.particles) == (
        FitSettings.refine, FitSettings.refine_bootstrap, FitSettings.particles)
    s = settings_for(base + ["--no-refine"])
    assert s.refine == 0 and s.refine_bootstrap == 0
    s = settings_for(base + ["--refine", "5", "--particles", "40"])
    assert (s.refine, s.refine_bootstrap, s.particles) == (5, 5, 40)
    with pytest.raises(OptionError, match="--refine"):
        from_options(refine=-1)
    with pytest.raises(ValueError, match="refine"):
        FitSettings(refine_method="newton")


def test_tracker_with_and_without_refinement_from_scratch():
    """The pure swarm stays an option; with the refinement clean frames land (measured over
    these 8 poses x 2 seeds: median 1.3 mm refined, 13.5 mm pure swarm, 20 particles)."""
    from engine.fitting.tracker import FitSettings, FrameFit, Tracker

    errs: dict[int, list[float]] = {0: [], 4: []}
    for k in range(1, 9):
        truth = pose_of(k)
        pts = sample_surface(truth, S, 1000, seed=k, viewpoint=VIEW)
        for ref in errs:
            tr = Tracker(S, FitSettings(particles=20, refine=ref, refine_bootstrap=ref),
                         viewpoints=VIEW[None])
            fit = tr.fit(pts, 0)
            assert isinstance(fit, FrameFit)
            assert all("lm" in p for p in fit.phases) == (ref > 0)
            errs[ref].append(_err_mm(fit.params, truth))
    assert np.median(errs[4]) < 5.0
    assert np.mean(np.array(errs[4]) < 10.0) >= 0.75
    assert np.median(errs[4]) < np.median(errs[0])
