"""PSO operators, random streams, the phase schedule and stop rule, the communicators."""

from __future__ import annotations

import sys
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from engine import skeleton as sk
from engine.fitting import comm as comm_mod
from engine.fitting import hierarchy, model
from engine.fitting.streams import ParticleStreams
from engine.fitting.swarm import (
    Bounds,
    PSOParams,
    SwarmState,
    ring_best,
    update,
    update_bests,
)
from tests.support import naive

B = Bounds(model.LO, model.HI)


def _swarm(n: int, seed: int) -> SwarmState:
    rng = np.random.default_rng(seed)
    x = model.LO + rng.random((n, sk.N_DOF)) * (model.HI - model.LO)
    st_ = SwarmState.create(x, np.arange(n))
    st_.v = rng.normal(0, 1, x.shape) * (model.HI - model.LO)  # wild velocities
    st_.pbest_x = model.LO + rng.random((n, sk.N_DOF)) * (model.HI - model.LO)
    return st_


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31), kind=st.sampled_from(["constriction", "inertia"]))
def test_every_particle_respects_every_limit(seed, kind):
    s = _swarm(40, seed)
    rng = np.random.default_rng(seed + 1)
    active = rng.random(sk.N_DOF) < 0.7
    params = PSOParams(kind=kind)
    frozen = s.x[:, ~active].copy()
    for it in range(15):
        nbest = np.tile(model.LO - 5.0, (40, 1))  # a neighbour best outside the box pulls out
        update(s, nbest, rng.random(s.x.shape), rng.random(s.x.shape), active, B, params,
               progress=it / 15)
        assert np.all(s.x >= model.LO) and np.all(s.x <= model.HI)
        assert np.all(np.abs(s.v) <= B.vmax + 1e-12)
        assert np.all(s.v[:, ~active] == 0.0)
        np.testing.assert_array_equal(s.x[:, ~active], frozen)


def test_limit_hit_zeroes_that_velocity_component():
    # dof 1 is pushed below its bound: put on it, its velocity zeroed; dof 0 moves inside
    # its bounds and keeps its velocity.
    s = SwarmState.create(np.zeros((1, 24)), np.arange(1))
    s.x[0, 1] = 6.5
    s.v[0, 0], s.v[0, 1] = 0.1, -100.0
    s.pbest_x[:] = s.x
    lo, hi = np.full(24, -10.0), np.full(24, 10.0)
    lo[1] = 6.0
    ones = np.ones((1, 24))
    update(s, s.x.copy(), ones, ones, np.ones(24, bool), Bounds(lo, hi), PSOParams())
    assert s.x[0, 1] == 6.0 and s.v[0, 1] == 0.0
    assert s.v[0, 0] > 0.0 and s.x[0, 0] == s.v[0, 0]
    assert np.all(s.v[0, 2:] == 0.0)


def test_update_is_the_constricted_pso_step():
    s = SwarmState.create(np.zeros((1, 24)), np.arange(1))
    s.v[:] = 1.0
    s.pbest_x[:] = 2.0
    nbest = np.full((1, 24), 4.0)
    r1 = np.full((1, 24), 0.5)
    r2 = np.full((1, 24), 0.25)
    wide = Bounds(np.full(24, -100.0), np.full(24, 100.0))
    p = PSOParams()
    update(s, nbest, r1, r2, np.ones(24, bool), wide, p)
    want_v = p.chi * (1.0 + p.c1 * 0.5 * 2.0 + p.c2 * 0.25 * 4.0)
    np.testing.assert_allclose(s.v, want_v)
    np.testing.assert_allclose(s.x, want_v)


@pytest.mark.parametrize("kind", ["constriction", "inertia"])
def test_update_kernel_matches_numpy_bit_for_bit(kind):
    rng = np.random.default_rng(7)
    for _ in range(20):
        s = _swarm(30, int(rng.integers(1 << 30)))
        nbest = model.LO + rng.random(s.x.shape) * (model.HI - model.LO)
        r1, r2 = rng.random(s.x.shape), rng.random(s.x.shape)
        active = rng.random(sk.N_DOF) < 0.7
        p = PSOParams(kind=kind)
        x, v = s.x.copy(), s.v.copy()
        k, w, c1, c2 = p.coefficients(0.3)
        naive.pso_update(x, v, s.pbest_x, nbest, r1, r2, active, B.lo, B.hi, B.vmax, k, w,
                         c1, c2)
        update(s, nbest, r1, r2, active, B, p, progress=0.3)
        np.testing.assert_array_equal(s.x, x)
        np.testing.assert_array_equal(s.v, v)
        assert (s.x == B.lo).any() or (s.x == B.hi).any()  # some hit a wall
    # the global best as one (D,) row, as the tracker passes it
    s = _swarm(5, 3)
    x, v = s.x.copy(), s.v.copy()
    naive.pso_update(x, v, s.pbest_x, nbest[0], r1[:5], r2[:5], active, B.lo, B.hi, B.vmax,
                     k, w, c1, c2)
    update(s, nbest[0], r1[:5], r2[:5], active, B, p, progress=0.3)
    np.testing.assert_array_equal(s.x, x)


def test_personal_bests_only_improve():
    s = _swarm(10, 3)
    s.pbest_f = np.linspace(0, 1, 10)
    s.f = np.full(10, 0.5)
    old = s.pbest_x.copy()
    update_bests(s)
    better = np.linspace(0, 1, 10) > 0.5
    np.testing.assert_array_equal(s.pbest_x[better], s.x[better])
    np.testing.assert_array_equal(s.pbest_x[~better], old[~better])
    assert np.all(s.pbest_f <= np.linspace(0, 1, 10))


def test_personal_best_kernel_matches_numpy():
    """Ties keep the old best; inf costs never win."""
    rng = np.random.default_rng(9)
    s = _swarm(40, 7)
    s.pbest_f = rng.random(40)
    s.f = np.where(rng.random(40) < 0.3, s.pbest_f, rng.random(40))
    s.f[:3] = np.inf
    want_f, want_x = naive.adopt_bests(s.f, s.x, s.pbest_f, s.pbest_x)
    update_bests(s)
    np.testing.assert_array_equal(s.pbest_f, want_f)
    np.testing.assert_array_equal(s.pbest_x, want_x)


def test_ring_best_matches_a_plain_loop():
    rng = np.random.default_rng(5)
    f = rng.random(13)
    x = rng.random((13, 24))
    got = ring_best(x, f, radius=2)
    for i in range(13):
        nb = [(i + o) % 13 for o in range(-2, 3)]
        j = min(nb, key=lambda k: f[k])
        np.testing.assert_array_equal(got[i], x[j])


def test_streams_depend_only_on_seed_frame_attempt_and_global_index():
    whole = ParticleStreams(7, np.arange(12))
    part = ParticleStreams(7, np.arange(5, 12))
    for s in (whole, part):
        s.start(frame=9, attempt=2)
    np.testing.assert_array_equal(whole.uniform()[5:], part.uniform())
    for _ in range(45):  # past a block boundary
        a, b = whole.pso(), part.pso()
    np.testing.assert_array_equal(a[0][5:], b[0])
    np.testing.assert_array_equal(a[1][5:], b[1])
    # another frame, attempt or seed gives other numbers
    whole.start(frame=9, attempt=2)
    u = whole.uniform()
    whole.start(frame=10, attempt=2)
    assert not np.array_equal(u, whole.uniform())
    whole.start(frame=9, attempt=3)
    assert not np.array_equal(u, whole.uniform())
    other = ParticleStreams(8, np.arange(12))
    other.start(frame=9, attempt=2)
    assert not np.array_equal(u, other.uniform())
    z = whole.normal()
    assert np.all(np.isfinite(z)) and abs(z.mean()) < 0.5


@pytest.mark.parametrize("seed,frame,attempt", [(0, 0, 0), (7, 9, 2), (2**63 + 5, 10**6, 63)])
def test_stream_kernel_matches_the_reference(seed, frame, attempt):
    pid = np.array([0, 3, 4, 19, 1000])
    s = ParticleStreams(seed, pid, dim=24)
    s.start(frame, attempt)
    u = np.stack([s.uniform() for _ in range(3)], axis=1)
    r = np.stack([np.stack(s.pso(), axis=1) for _ in range(2)], axis=1).reshape(5, 4, 24)
    np.testing.assert_array_equal(u, naive.stream_rows(seed, pid, frame, attempt, 0, 0, 3, 24))
    np.testing.assert_array_equal(r, naive.stream_rows(seed, pid, frame, attempt, 1, 0, 4, 24))


def test_stream_values_look_uniform():
    s = ParticleStreams(3, np.arange(50))
    s.start(5, 1)
    u = np.concatenate([np.concatenate(s.pso()) for _ in range(40)]).ravel()  # 96,000
    assert u.min() >= 0.0 and u.max() < 1.0
    hist = np.histogram(u, bins=20, range=(0, 1))[0]
    expected = u.size / 20
    chi2 = float(((hist - expected) ** 2 / expected).sum())
    assert chi2 < 45.0  # 19 dof: p ~ 0.001
    # neighbouring dofs, rows and particles are uncorrelated
    a = u.reshape(-1, 24)
    for x, y in ((a[:, :-1], a[:, 1:]), (a[:-1], a[1:])):
        assert abs(np.corrcoef(x.ravel(), y.ravel())[0, 1]) < 0.02


def test_phases_are_supersets_and_flat_is_everything():
    ph = hierarchy.phases()
    assert [p.number for p in ph] == [1, 2, 3, 4, 5]
    for a, b in zip(ph, ph[1:]):
        assert np.all(b.active >= a.active) and b.active.sum() > a.active.sum()
        np.testing.assert_array_equal(b.new, b.active & ~a.active)
    assert ph[-1].active.all()
    (flat,) = hierarchy.phases(flat=True)
    assert flat.active.all()


def test_stop_rule_window_slope_and_cap():
    rule = hierarchy.StopRule(window=3, rel_slope=0.01, min_iter=2, cap=50)
    mon = hierarchy.PhaseMonitor(rule)
    stops = [mon.record(1.0 * 0.5 ** k) for k in range(10)]  # halving every step
    assert not any(stops)
    mon = hierarchy.PhaseMonitor(rule)
    stops = [mon.record(v) for v in (1.0, 0.9, 0.9, 0.9, 0.9)]
    assert stops == [False, False, False, False, True]
    mon = hierarchy.PhaseMonitor(hierarchy.StopRule(window=2, rel_slope=0, min_iter=0, cap=4))
    assert [mon.record(10.0 - k) for k in range(4)] == [False, False, False, True]


def test_split_covers_the_swarm_evenly():
    for n in (2, 7, 100):
        for size in range(1, n + 1):
            ranges = [comm_mod.split(n, size, r) for r in range(size)]
            assert ranges[0][0] == 0 and ranges[-1][1] == n
            assert all(a[1] == b[0] for a, b in zip(ranges, ranges[1:]))
            sizes = [b - a for a, b in ranges]
            assert max(sizes) - min(sizes) <= 1
            for r, (a, b) in enumerate(ranges):
                assert all(comm_mod.owner_of(p, n, size) == r for p in range(a, b))


def test_get_comm_is_serial_and_quiet_without_a_launcher(monkeypatch, capfd):
    for var in comm_mod._SIZE_VARS:
        monkeypatch.delenv(var, raising=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        c = comm_mod.get_comm()
    assert isinstance(c, comm_mod.SerialComm) and not c.is_mpi and c.size == 1
    # a launcher that says size 2 but no mpi4py: still serial, still silent
    monkeypatch.setenv("PMI_SIZE", "2")
    monkeypatch.setitem(sys.modules, "mpi4py", None)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        c = comm_mod.get_comm()
    assert type(c) is comm_mod.SerialComm
    out, err = capfd.readouterr()
    assert out == "" and err == ""


def test_serial_comm_collectives_are_identity():
    c = comm_mod.SerialComm()
    x = np.arange(24.0)
    f, pid, got = c.global_best(0.5, 3, x, 10)
    assert (f, pid) == (0.5, 3) and got is x
    assert c.decide(True) is True and c.bcast("a") == "a"
    with pytest.raises(SystemExit):
        c.abort(3)
