"""The numba flags of every engine kernel: ``@njit(**JIT)`` (or ``parallel=True, **JIT``),
or ``@njit(**EXACT)`` where a kernel must round exactly as numpy does (the scene cut's
masks and labels, compared bit for bit with their numpy references).

One place, so every kernel compiles the same way.  fastmath allows reassociation (the
vectorised min/sum reductions) but not the no-NaN/no-inf assumptions: the public wrappers
reject NaN/inf, and the kernels' sentinels are finite, so comparisons stay exact.
``cache=True`` keeps compiled kernels on disk; the model's table always enters a kernel as
arrays, never as numba globals, so the cache cannot hide a change to ``engine.skeleton``.
"""

from __future__ import annotations

JIT = dict(nogil=True, cache=True, fastmath={"nsz", "arcp", "contract", "afn", "reassoc"})
EXACT = dict(nogil=True, cache=True)  # no fastmath: no contraction into FMA
