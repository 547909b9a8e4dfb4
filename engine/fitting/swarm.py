"""Particle swarm state and the stateless operators that move it.

The swarm is a plain record of arrays; every operator takes arrays and returns arrays (or
fills the record in place where saying so), so the tracker, the MPI split and the tests
all drive the same few functions.

Shapes (``P`` = particles held by this process, ``D`` = 24 dofs; metres and degrees):

* ``x``       (P, D) float64  positions (full pose vectors; inactive dofs held fixed)
* ``v``       (P, D) float64  velocities (zero on inactive dofs)
* ``f``       (P,)   float64  cost of ``x`` on the current frame (lower is better)
* ``pbest_x`` (P, D) float64  personal best positions
* ``pbest_f`` (P,)   float64  their costs on the current frame
* ``pid``     (P,)   int64    each particle's GLOBAL index in the whole swarm (random
  streams and the ring neighbourhood are keyed to it, so a split over MPI ranks changes
  nothing)

The update is the paper's (Robertson & Trucco 2006, eq. 3-4; Kennedy & Eberhart)::

    v <- K * (w v + c1 r1 (pbest - x) + c2 r2 (nbest - x))      (r1, r2 ~ U[0,1) per dof)
    x <- x + v

with either Clerc's constriction (K = chi = 0.7298, w = 1, c1 = c2 = 2.05, "Clerc &
Kennedy 2002") or a plain inertia weight (K = 1, w decreasing linearly from ``w_start``
to ``w_end`` over the phase).  The velocity is clamped to ``vmax_frac`` of each dof's
range, and the limits are hard constraints: a coordinate that leaves its box is put back
on the boundary and that velocity component is zeroed ("absorbing walls"), so every
particle is always a legal pose.  The step is one exact numba kernel (``_step``; the
same IEEE operations in the same order as numpy's, so the same numbers); reference:
``tests/support/naive.py`` (``pso_update``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import njit

from .jit import EXACT

TOPOLOGIES = ("global", "ring")


@dataclass
class SwarmState:
    """One process's share of the swarm (shapes in the module docstring)."""

    x: np.ndarray
    v: np.ndarray
    f: np.ndarray
    pbest_x: np.ndarray
    pbest_f: np.ndarray
    pid: np.ndarray

    @classmethod
    def create(cls, x: np.ndarray, pid: np.ndarray) -> SwarmState:
        """A swarm at positions ``x`` (P, D) with zero velocity and unknown costs."""
        x = np.ascontiguousarray(x, dtype=np.float64)
        n = x.shape[0]
        inf = np.full(n, np.inf)
        return cls(x=x, v=np.zeros_like(x), f=inf.copy(), pbest_x=x.copy(),
                   pbest_f=inf, pid=np.asarray(pid, dtype=np.int64))

    @property
    def n(self) -> int:
        return self.x.shape[0]


@dataclass(frozen=True)
class PSOParams:
    """Coefficients of the velocity update (see the module docstring)."""

    kind: str = "constriction"  # or "inertia"
    chi: float = 0.7298
    c1: float = 2.05
    c2: float = 2.05
    w_start: float = 0.9
    w_end: float = 0.4
    vmax_frac: float = 0.25

    def __post_init__(self) -> None:
        if self.kind not in ("constriction", "inertia"):
            raise ValueError(f"PSO kind must be 'constriction' or 'inertia', not {self.kind!r}")

    def coefficients(self, progress: float) -> tuple[float, float, float, float]:
        """(K, w, c1, c2) at ``progress`` in [0, 1] through a phase."""
        if self.kind == "constriction":
            return self.chi, 1.0, self.c1, self.c2
        w = self.w_start + (self.w_end - self.w_start) * min(max(progress, 0.0), 1.0)
        return 1.0, w, 1.49445, 1.49445


@dataclass
class Bounds:
    """Box constraints (D,) each, and the velocity clamp derived from them."""

    lo: np.ndarray
    hi: np.ndarray
    vmax: np.ndarray = field(init=False)
    vmax_frac: float = 0.25

    def __post_init__(self) -> None:
        self.lo = np.asarray(self.lo, dtype=np.float64)
        self.hi = np.asarray(self.hi, dtype=np.float64)
        if self.lo.shape != self.hi.shape or np.any(self.lo > self.hi):
            raise ValueError("bounds: lo and hi must have one shape with lo <= hi")
        self.vmax = self.vmax_frac * (self.hi - self.lo)

    @classmethod
    def checked(cls, lo: np.ndarray, hi: np.ndarray, vmax_frac: float) -> Bounds:
        """Bounds from float64 (D,) arrays the caller has already checked (lo <= hi), as
        the tracker's per-frame box is: without the constructor's checks."""
        b = object.__new__(cls)
        b.lo, b.hi, b.vmax_frac = lo, hi, vmax_frac
        b.vmax = vmax_frac * (hi - lo)
        return b


def update(
    state: SwarmState,
    nbest: np.ndarray,
    r1: np.ndarray,
    r2: np.ndarray,
    active: np.ndarray,
    bounds: Bounds,
    params: PSOParams,
    progress: float = 0.0,
) -> None:
    """One velocity and position step of every particle, in place.

    ``nbest`` (P, D) is each particle's neighbourhood best position (``neighbour_best``;
    (D,) for the global best),
    ``r1``/``r2`` (P, D) uniform [0, 1) draws from the particles' own streams, ``active``
    (D,) bool marks the dofs this phase moves; inactive dofs keep position and zero
    velocity.
    """
    k, w, c1, c2 = params.coefficients(progress)
    shape = state.x.shape
    nbest = np.asarray(nbest, np.float64)
    # one row for the global best (the kernel reads row 0 for every particle)
    nb = np.ascontiguousarray(nbest if nbest.ndim == 2 else nbest.reshape(1, shape[1]))

    def full(a):
        a = np.asarray(a, np.float64)
        return a if a.shape == shape and a.flags.c_contiguous else \
            np.ascontiguousarray(np.broadcast_to(a, shape))

    _step(state.x, state.v, state.pbest_x, nb, full(r1), full(r2),
          np.ascontiguousarray(active, np.bool_), bounds.lo, bounds.hi, bounds.vmax,
          float(k), float(w), float(c1), float(c2))


@njit(**EXACT)
def _step(x, v, pbest, nbest, r1, r2, active, lo, hi, vmax, k, w, c1, c2):
    """In place, per particle p and dof d: v = k (w v + c1 r1 (pbest - x) + c2 r2 (nbest -
    x)) clamped to +-vmax, 0 on inactive dofs; x += v; a coordinate out of [lo, hi] is put
    on the bound and its velocity zeroed.  ``nbest`` is (P, D), or
    (1, D): the same row for every particle."""
    one = nbest.shape[0] == 1
    for p in range(x.shape[0]):
        q = 0 if one else p
        for d in range(x.shape[1]):
            if not active[d]:
                vd = 0.0
            else:
                vd = v[p, d] * w
                vd = vd + c1 * r1[p, d] * (pbest[p, d] - x[p, d])
                vd = vd + c2 * r2[p, d] * (nbest[q, d] - x[p, d])
                vd = vd * k
                vd = min(max(vd, -vmax[d]), vmax[d])
            xd = x[p, d] + vd
            if xd < lo[d] or xd > hi[d]:
                xd = min(max(xd, lo[d]), hi[d])
                vd = 0.0
            x[p, d] = xd
            v[p, d] = vd


def update_bests(state: SwarmState) -> None:
    """In place: where the new cost ``f`` beats the personal best, adopt ``x``."""
    _adopt(state.f, state.x, state.pbest_f, state.pbest_x)


@njit(**EXACT)
def _adopt(f, x, pbest_f, pbest_x):
    """pbest_f[p], pbest_x[p] = f[p], x[p] where f[p] < pbest_f[p]."""
    for p in range(f.shape[0]):
        if f[p] < pbest_f[p]:
            pbest_f[p] = f[p]
            for d in range(x.shape[1]):
                pbest_x[p, d] = x[p, d]


def ring_best(
    pbest_x: np.ndarray, pbest_f: np.ndarray, radius: int = 1
) -> np.ndarray:
    """Ring neighbourhood: for particle i (global order), the best of i-r..i+r (wrapping).

    ``pbest_x`` (N, D) and ``pbest_f`` (N,) are the WHOLE swarm in global-index order;
    returns (N, D).  Ties go to the lower offset so the answer never depends on a split.
    """
    n = pbest_f.shape[0]
    idx = np.arange(n)
    best = idx.copy()
    best_f = pbest_f.copy()
    for off in range(1, radius + 1):
        for cand in ((idx - off) % n, (idx + off) % n):
            cf = pbest_f[cand]
            take = cf < best_f
            best[take] = cand[take]
            best_f[take] = cf[take]
    return pbest_x[best]


def local_best(pbest_f: np.ndarray) -> int:
    """Index of this process's best personal best (first on ties)."""
    return int(np.argmin(pbest_f))
