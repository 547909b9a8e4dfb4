"""The per-frame fitter on clouds sampled from the model itself at known poses."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

# numba's OpenMP threads spin while waiting by default; on a loaded 2-core machine that
# made this file 10x slower (83 s vs 9 s).  Effective only if OpenMP has not started yet
# in this process (tests/conftest.py would be the place for the whole suite).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np
import pytest

from engine import skeleton as sk
from engine.fitting import cost, model, tracker
from engine.fitting.tracker import FitSettings, FrameFit, FrameSkip, Tracker
from tests.support.synthetic import VIEW, sample_surface, wave_sequence

S = model.Subject()
POSES = wave_sequence(12)


def _err_mm(fit: FrameFit, truth: np.ndarray) -> float:
    t = model.forward_kinematics(truth, S)[0]
    return float(np.linalg.norm(fit.joints - t, axis=1).mean() * 1000)


def _cloud(k: int, noise: float = 0.0, n: int = 800) -> np.ndarray:
    return sample_surface(POSES[k], S, n, seed=k, noise=noise, viewpoint=VIEW)


class CheckingCost:
    """engine.fitting.cost, asserting every evaluated particle is inside the (narrowed) limits."""

    CostSettings = cost.CostSettings
    prepare_frame = staticmethod(cost.prepare_frame)
    evaluate_limbs = staticmethod(cost.evaluate_limbs)

    def __init__(self):
        self.calls = 0

    def evaluate(self, params, subject, frame, settings):
        self.calls += 1
        assert np.all(params >= model.LO) and np.all(params <= model.HI)
        # root translation narrowed to the cloud's box plus the margin
        m = FitSettings.root_margin + 1e-9
        assert np.all(params[:, :3] >= frame.lo - m) and np.all(params[:, :3] <= frame.hi + m)
        return cost.evaluate(params, subject, frame, settings)


def test_every_evaluated_particle_respects_the_limits():
    chk = CheckingCost()
    tr = Tracker(S, FitSettings(particles=30, starts=1), cost=chk, viewpoints=VIEW[None])
    for k in range(3):
        assert isinstance(tr.fit(_cloud(k), k), FrameFit)
    assert chk.calls > 50
    assert np.all(tr.last >= model.LO) and np.all(tr.last <= model.HI)


def test_a_seed_reproduces_its_result_exactly():
    def run(seed):
        tr = Tracker(S, FitSettings(particles=30, starts=1, seed=seed), viewpoints=VIEW[None])
        return [tr.fit(_cloud(k, 0.004), k) for k in range(3)]

    a, b, c = run(5), run(5), run(6)
    for fa, fb in zip(a, b):
        np.testing.assert_array_equal(fa.params, fb.params)
        assert fa.cost == fb.cost and fa.iterations == fb.iterations
    assert not np.array_equal(a[-1].params, c[-1].params)


@pytest.mark.parametrize("k", [0, 6])
def test_clean_frame_recovered_from_scratch(k):
    # With the optional final local search (--local-search): without it the swarm alone
    # ends ~8-9 mm off on these frames.
    tr = Tracker(S, FitSettings(seed=1, local_search=8), viewpoints=VIEW[None])
    fit = tr.fit(_cloud(k, n=1000), 0)
    assert fit.mode == "bootstrap"
    assert _err_mm(fit, POSES[k]) < 8.0  # a few millimetres on a noise-free cloud
    # front and back: the fitted trunk faces the sensor
    fwd = tracker.facing(fit.params[None])[0]
    assert fwd @ (VIEW - fit.joints[0]) > 0


def test_yaw_facing_matches_the_model():
    for yaw in (-150.0, -30.0, 0.0, 45.0, 120.0):
        p = model.CANONICAL.copy()
        p[tracker.YAW] = yaw
        assert tracker.yaw_facing(tracker.facing(p[None])[0]) == pytest.approx(yaw, abs=1e-9)


def test_hierarchical_beats_flat_on_a_clean_frame():
    """Same swarm, same stop rule: the paper's hierarchy against all 24 dofs at once (the
    pure swarm: with the local refinement both land within ~1 mm)."""
    errs = {}
    for flat in (False, True):
        e = []
        for k in (0, 6):
            tr = Tracker(S, FitSettings(seed=2, flat=flat, starts=1, local_search=0,
                                        arm_refine=False, refine=0, refine_bootstrap=0),
                         viewpoints=VIEW[None])
            e.append(_err_mm(tr.fit(_cloud(k, n=1000), 0), POSES[k]))
        errs[flat] = np.mean(e)
    assert errs[False] < errs[True], errs


def test_tracking_a_short_noisy_sequence():
    tr = Tracker(S, FitSettings(particles=60, seed=3), viewpoints=VIEW[None])
    fits = [tr.fit(_cloud(k, noise=0.005), k) for k in range(len(POSES))]
    assert fits[0].mode == "bootstrap"
    assert all(f.mode in ("track", "recover") for f in fits[1:])
    errs = [_err_mm(f, p) for f, p in zip(fits, POSES)]
    assert np.mean(errs) < 30.0, errs
    # warm starts are far cheaper than the bootstrap
    assert np.mean([f.iterations for f in fits[1:]]) < fits[0].iterations / 4


def test_too_few_points_is_a_skip_and_the_track_goes_on():
    tr = Tracker(S, FitSettings(particles=40, seed=4, starts=1), viewpoints=VIEW[None])
    first = tr.fit(_cloud(0), 0)
    skip = tr.fit(_cloud(1)[:5], 1)
    assert isinstance(skip, FrameSkip) and "5 point" in skip.reason
    np.testing.assert_array_equal(tr.last, first.params)  # the pose carries over
    nxt = tr.fit(_cloud(2), 2)
    assert nxt.mode == "track" and _err_mm(nxt, POSES[2]) < 30.0


def test_warm_start_from_a_given_pose_skips_the_bootstrap():
    tr = Tracker(S, FitSettings(particles=40, seed=4), viewpoints=VIEW[None])
    tr.set_pose(POSES[2])
    fit = tr.fit(_cloud(3), 3)
    assert fit.mode == "track" and _err_mm(fit, POSES[3]) < 25.0


def test_a_lost_arm_is_re_explored():
    tr = Tracker(S, FitSettings(particles=60, seed=5), viewpoints=VIEW[None])
    for k in range(4):
        tr.fit(_cloud(k), k)
    # Throw the right arm far off (raised, folded) and forget the swarm's memory, so the
    # warm start alone cannot bring it back.
    bad = tr.last.copy()
    bad[sk.dof_index("r_shoulder_rz")] = -85.0
    bad[sk.dof_index("r_shoulder_rx")] = -40.0
    bad[sk.dof_index("r_elbow_rx")] = 140.0
    tr.last = bad
    tr.prev = None
    tr.state = None
    fit = tr.fit(_cloud(4), 4)
    assert fit.mode == "recover"
    assert any(p.get("recover") == "right arm" for p in fit.phases)
    wrist = sk.JOINTS.index("r_wrist")
    truth = model.forward_kinematics(POSES[4], S)[0]
    assert np.linalg.norm(fit.joints[wrist] - truth[wrist]) < 0.05


def test_settings_round_trip_to_json():
    s = FitSettings(particles=20, viewpoint=(0.0, -2.0, 1.0), cost=cost.CostSettings())
    js = s.to_json()
    assert js["particles"] == 20 and js["viewpoint"] == [0.0, -2.0, 1.0]
    assert js["cost"]["kind"] == "cylinder"
    assert dataclasses.asdict(s.pso)["kind"] == js["pso"]["kind"]


def test_track_flat_bootstraps_hierarchically_then_moves_all_dofs_at_once():
    tr = Tracker(S, FitSettings(particles=30, starts=1, track_flat=True), viewpoints=VIEW[None])
    boot = tr.fit(_cloud(0), 0)
    nxt = tr.fit(_cloud(1), 1)
    assert {p["phase"] for p in boot.phases if "start" in p} == {1, 2, 3, 4, 5}
    assert nxt.mode == "track" and [p["phase"] for p in nxt.phases] == [0]


def _fits_on_threads(threads, monkeypatch=None, layer=None, **settings):
    """Three frames fitted with numba set to ``threads``: (fits, tracker, threads that ran
    a bootstrap start)."""
    import threading

    import numba

    ran = []
    start_run = Tracker._start_run

    def spy(self, view, *args):
        ran.append(threading.current_thread().name)
        return start_run(self, view, *args)

    patch = pytest.MonkeyPatch() if monkeypatch is None else monkeypatch
    patch.setattr(Tracker, "_start_run", spy)
    if layer is not None:
        patch.setattr(numba, "threading_layer", lambda: layer)
    before = numba.get_num_threads()
    numba.set_num_threads(threads)
    try:
        tr = Tracker(S, FitSettings(**{"seed": 7, **settings}), viewpoints=VIEW[None])
        tr.trace = []
        fits = [tr.fit(_cloud(k, 0.004), k) for k in range(3)]
        return fits, tr, ran
    finally:
        numba.set_num_threads(before)
        if monkeypatch is None:
            patch.undo()


def test_the_numbers_do_not_depend_on_the_thread_count():
    """Small batches run on one thread (jit.threads_for), large ones on all, and the
    bootstrap's starts side by side on the threads: either way every parallel loop runs
    over independent poses and every start has its own random streams, so the fit, its
    log, its counters and its trace are the same."""
    import numba

    from engine.fitting import jit

    if numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip("numba has one thread here")
    for particles, starts in ((20, 3), (jit.SERIAL_WORK // 200, 1)):
        (one, tr1, ran1), (two, tr2, ran2) = (
            _fits_on_threads(n, particles=particles, starts=starts) for n in (1, 2))
        assert set(ran1) == {"MainThread"}
        if starts > 1:
            assert ran2 and all(n.startswith("hpso-start") for n in ran2)
        for a, b in zip(one, two):
            np.testing.assert_array_equal(a.params, b.params)
            assert a.phases == b.phases and a.mode == b.mode
        assert (tr1.evaluations, tr1.swarm_iterations) == (tr2.evaluations,
                                                           tr2.swarm_iterations)
        assert len(tr1.trace) == len(tr2.trace)
        for (p1, f1, x1), (p2, f2, x2) in zip(tr1.trace, tr2.trace):
            assert (p1, f1) == (p2, f2)
            np.testing.assert_array_equal(x1, x2)


def test_the_starts_run_in_turn_where_the_threading_layer_is_not_thread_safe(monkeypatch):
    """numba's workqueue layer ends the process when two threads call a parallel kernel
    at once: there the starts run one after another, with the same numbers."""
    import numba

    if numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip("numba has one thread here")
    fits, _, ran = _fits_on_threads(2, monkeypatch, layer="workqueue", starts=3)
    ref, _, _ = _fits_on_threads(2, starts=3)
    assert ran and set(ran) == {"MainThread"}
    for a, b in zip(fits, ref):
        np.testing.assert_array_equal(a.params, b.params)


def test_the_phase_end_hook_sees_the_starts_in_order():
    """The hook is called as every phase ends, in the order of the starts one after
    another, whether the starts ran side by side or not."""
    import numba

    if numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip("numba has one thread here")
    seen = {}
    for threads in (1, 2):
        calls = []
        before = numba.get_num_threads()
        numba.set_num_threads(threads)
        try:
            tr = Tracker(S, FitSettings(seed=3, starts=3), viewpoints=VIEW[None],
                         on_phase_end=lambda n, h, out=calls: out.append((n, h)))
            tr.fit(_cloud(0, 0.004), 0)
        finally:
            numba.set_num_threads(before)
        seen[threads] = calls
    assert [n for n, _ in seen[1]][:15] == [1, 2, 3, 4, 5] * 3
    assert seen[1] == seen[2]


def test_threads_for_runs_small_batches_on_one_thread():
    import numba

    from engine.fitting import jit

    if numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip("numba has one thread here")
    before = numba.get_num_threads()
    numba.set_num_threads(2)
    small = jit.SERIAL_WORK // 200 - 1
    try:
        with jit.threads_for(small, 200):
            assert numba.get_num_threads() == 1
            assert jit.threads_allowed() == 2
            with jit.threads_for(small + 1, 200):  # a large batch gets the threads back
                assert numba.get_num_threads() == 2
            assert numba.get_num_threads() == 1
        assert numba.get_num_threads() == 2
        with jit.threads_for(small + 1, 200):
            assert numba.get_num_threads() == 2
        with jit.threads_for(1000, 10):  # few points: small whatever the poses
            assert numba.get_num_threads() == 1
        with pytest.raises(RuntimeError), jit.threads_for(1):
            raise RuntimeError("restored on the way out")
        assert numba.get_num_threads() == 2
        assert jit.threads_allowed() == 2
    finally:
        numba.set_num_threads(before)


def test_the_tracked_swarm_scores_thinned_points_and_the_frame_all():
    """Every tracked-frame swarm evaluation (and a bootstrap's arm grid) sees at most
    swarm_points points; the frame's reported cost is that of all its points."""
    seen = []

    class Counting(CheckingCost):
        def evaluate(self, params, subject, frame, settings):
            seen.append(frame.n)
            return super().evaluate(params, subject, frame, settings)

    tr = Tracker(S, FitSettings(particles=20, starts=1, seed=3, swarm_points=200),
                 cost=Counting(), viewpoints=VIEW[None])
    tr.fit(_cloud(0, n=800), 0)
    # The bootstrap's swarm: all points; its arm grid (one call per arm) the thinned ones.
    assert seen.count(200) == 2 and set(seen) == {200, 800}
    seen.clear()
    fit = tr.fit(_cloud(1, n=800), 1)
    assert fit.mode == "track" and _err_mm(fit, POSES[1]) < 25.0
    assert set(seen) == {200, 800}
    full = cost.evaluate(fit.params, S, cost.prepare_frame(_cloud(1, n=800), VIEW[None]))[0]
    assert fit.cost == pytest.approx(full, rel=1e-12)
    with pytest.raises(ValueError, match="swarm_points"):
        FitSettings(swarm_points=-1)


def test_the_trackers_median_is_numpys():
    rng = np.random.default_rng(4)
    for n in range(1, 12):
        rows = rng.random((n, 9))
        np.testing.assert_array_equal(tracker._median(list(rows)), np.median(rows, axis=0))
        assert tracker._median(list(rows[:, 0])) == np.median(rows[:, 0])


def test_swap_particles_move_a_share_between_collar_and_shoulder():
    tr = Tracker(S, FitSettings(particles=20, starts=1, seed=2, collar_swap=15.0),
                 viewpoints=VIEW[None])
    tr.fit(_cloud(0), 0)
    tr.fit(_cloud(1), 1)  # a velocity for the prediction
    centre = tr.last.copy()
    phase = tracker.phases(flat=True)[0]
    x = tr._init_positions(centre, phase, tr._bounds(), bootstrap=False, first=True)
    for k, ((collar, shoulder), sign) in enumerate(tracker.SWAPS):
        want = centre.copy()
        want[collar] += sign * 15.0
        want[shoulder] -= sign * 15.0
        np.testing.assert_allclose(x[2 + k], np.clip(want, model.LO, model.HI))
    names = {sk.DOF_NAMES[i] for pair, _ in tracker.SWAPS for i in pair}
    assert names == {"l_collar_rx", "l_shoulder_rx", "r_collar_rx", "r_shoulder_rx"}
    # later phases and collar_swap 0 leave those particles to chance
    none = Tracker(S, FitSettings(particles=20, starts=1, seed=2, collar_swap=0.0),
                   viewpoints=VIEW[None])
    none.fit(_cloud(0), 0)
    y = none._init_positions(centre, phase, none._bounds(), bootstrap=False, first=True)
    assert not np.allclose(y[2], x[2])
    with pytest.raises(ValueError, match="collar_swap"):
        FitSettings(collar_swap=-1.0)


@pytest.mark.parametrize("frame", [25, 45])
def test_a_start_on_a_raised_arm_finds_it(frame):
    """The sample's right arm is raised over the head at these frames; a fit started there
    (``--frames 25:``) used to leave it hanging (wrist ~0.9 m off, seed 0) because a small
    swarm spread over the arm's range never came near it.  The arm grid does."""
    from engine import io as eio
    from engine.evaluation.score import load_truth

    wave = Path(__file__).resolve().parents[1] / "sample_scenes" / "wave"
    seq = eio.open_sequence(wave / "cloud.npz")
    truth = load_truth(wave / "truth.npz")
    fr = seq.read(frame)
    tr = Tracker(model.Subject.load(wave / "subject.json"), FitSettings(seed=0),
                 viewpoints=seq.viewpoints)
    fit = tr.fit(fr.points, fr.index)
    err = np.linalg.norm(fit.joints - truth.joints[list(truth.frames).index(fr.number)], axis=1)
    assert err.max() < 0.08, dict(zip(sk.JOINTS, np.round(err * 1000)))


def test_an_arm_gone_astray_is_checked_against_the_grid_when_the_trunk_cost_rises():
    """The points of an arm folded the wrong way go to the trunk, by less than the lost-limb
    test sees; a trunk cost above ``arm_check`` x its median has each arm tried against the
    arm grid, and an arm the grid beats re-explored."""
    tr = Tracker(S, FitSettings(seed=5), viewpoints=VIEW[None])
    for k in range(5):
        tr.fit(_cloud(k), k)
    bounds = tr._bounds()  # the tracker still holds frame 4's points
    bad = tr.last.copy()
    bad[sk.dof_index("r_shoulder_rz")] = 75.0  # hanging at the side, folded up
    bad[sk.dof_index("r_shoulder_rx")] = 0.0
    bad[sk.dof_index("r_elbow_rx")] = 140.0
    f_bad = float(tr._eval(bad[None])[0])
    limb = tr._limb_cost(bad)
    trunk = sk.LIMBS.index("clavicle")
    quiet = limb.copy()
    quiet[trunk] = tracker._median(tr.limb_hist)[trunk]
    assert tr._arm_check(bad, f_bad, quiet, bounds)[3] == []  # trunk at its level: no check
    raised = limb.copy()
    raised[trunk] = 2.0 * tracker._median(tr.limb_hist)[trunk]
    x, f, _, log = tr._arm_check(bad, f_bad, raised, bounds)
    assert any(p.get("recover") == "right arm" for p in log) and f < f_bad
    wrist = sk.JOINTS.index("r_wrist")
    truth = model.forward_kinematics(POSES[4], S)[0]
    got = model.forward_kinematics(x, S)[0]
    before = model.forward_kinematics(bad, S)[0]
    assert np.linalg.norm(before[wrist] - truth[wrist]) > 0.15
    assert np.linalg.norm(got[wrist] - truth[wrist]) < 0.05
    with pytest.raises(ValueError, match="arm_check"):
        FitSettings(arm_check=0.5)
