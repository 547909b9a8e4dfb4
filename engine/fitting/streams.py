"""Each particle's random numbers, keyed to (seed, frame, attempt, the particle's GLOBAL index).

A counter-based generator: particle ``pid``'s stream ``s`` (0: phase initialisations, 1:
the PSO's r1/r2) for (seed, frame, attempt) is SplitMix64 (Steele, Lea & Flood, OOPSLA
2014) started at the key::

    k = mix(seed + G);  k = mix(k ^ (pid + 1) G);  k = mix(k ^ (frame * 64 + attempt + 1) G)
    k = mix(k ^ (s + 1) G)            (G = 0x9E3779B97F4A7C15, arithmetic mod 2**64)

and its value n (row r, column d: n = r * dim + d) is ``mix(k + (n + 1) G) >> 11`` times
2**-53, a float64 in [0, 1).  ``mix`` is SplitMix64's finaliser.  So a particle's numbers
depend only on (seed, frame, attempt, pid, stream, row): not on its rank, its place in a
local array, the swarm's size or what ran before (``--frames`` resumes and ``--chunks``
reproduce the same numbers, and one seed gives the same swarm on any number of MPI ranks),
and a row costs one kernel call, drawn when it is used.  Kernels ``_keys`` and ``_rows``;
reference ``tests/support/naive.py`` (``stream_rows``).
"""

from __future__ import annotations

import numpy as np
from numba import njit
from scipy.special import ndtri

from .jit import EXACT

_G = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_MASK = (1 << 64) - 1


@njit(**EXACT)
def _mix(z):
    z = (z ^ (z >> np.uint64(30))) * _M1
    z = (z ^ (z >> np.uint64(27))) * _M2
    return z ^ (z >> np.uint64(31))


@njit(**EXACT)
def _keys(seed, pid, frame_attempt, stream, out):
    """out[i] = the key of particle pid[i]'s stream for (seed, frame * 64 + attempt)."""
    k0 = _mix(seed + _G)
    fa = (frame_attempt + np.uint64(1)) * _G
    st = (stream + np.uint64(1)) * _G
    for i in range(pid.shape[0]):
        k = _mix(k0 ^ ((np.uint64(pid[i]) + np.uint64(1)) * _G))
        k = _mix(k ^ fa)
        out[i] = _mix(k ^ st)


@njit(**EXACT)
def _rows(keys, first, out):
    """out[r, i, d] = value (first + r) * dim + d of stream keys[i], in [0, 1)."""
    dim = out.shape[2]
    scale = 2.0 ** -53
    for r in range(out.shape[0]):
        base = np.uint64((first + r) * dim + 1)
        for i in range(out.shape[1]):
            k = keys[i]
            for d in range(dim):
                z = _mix(k + (base + np.uint64(d)) * _G)
                out[r, i, d] = np.float64(z >> np.uint64(11)) * scale


class ParticleStreams:
    """The random numbers of the particles ``pid`` (global indices), ``dim`` per row.

    ``start(frame, attempt)`` positions both streams; then ``uniform()`` / ``normal()``
    give the next (P, dim) row of the initialisation stream and ``pso()`` the next
    iteration's (r1, r2), each (P, dim).
    """

    MAX_ATTEMPTS = 64

    def __init__(self, seed: int, pid: np.ndarray, dim: int = 24):
        self.pid = np.ascontiguousarray(pid, dtype=np.int64)
        if self.pid.size and self.pid.min() < 0:
            raise ValueError("particle indices must be >= 0")
        self.seed = np.uint64(int(seed) & _MASK)
        self.dim = int(dim)
        self._init_keys = np.empty(self.pid.size, np.uint64)
        self._pso_keys = np.empty(self.pid.size, np.uint64)
        self.start(0, 0)

    def start(self, frame: int, attempt: int = 0) -> None:
        """Position every stream at (frame, attempt), row 0."""
        if not 0 <= attempt < self.MAX_ATTEMPTS or frame < 0:
            raise ValueError("stream key: frame >= 0 and 0 <= attempt < 64")
        fa = np.uint64((int(frame) * self.MAX_ATTEMPTS + int(attempt)) & _MASK)
        _keys(self.seed, self.pid, fa, np.uint64(0), self._init_keys)
        _keys(self.seed, self.pid, fa, np.uint64(1), self._pso_keys)
        self._ti = 0
        self._tp = 0

    def uniform(self) -> np.ndarray:
        """The next (P, dim) uniform [0, 1) row, one from each particle's stream."""
        out = np.empty((1, self.pid.size, self.dim))
        _rows(self._init_keys, self._ti, out)
        self._ti += 1
        return out[0]

    def normal(self) -> np.ndarray:
        """The next (P, dim) standard-normal row (inverse CDF of a uniform row)."""
        u = self.uniform()
        return ndtri(np.minimum(np.maximum(u, 1e-12, out=u), 1.0 - 1e-12, out=u))  # np.clip's

    def pso(self) -> tuple[np.ndarray, np.ndarray]:
        """The next iteration's (r1, r2), each (P, dim)."""
        out = np.empty((2, self.pid.size, self.dim))
        _rows(self._pso_keys, 2 * self._tp, out)
        self._tp += 1
        return out[0], out[1]
