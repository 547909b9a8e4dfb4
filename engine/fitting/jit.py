"""The numba flags of every engine kernel: ``@njit(**JIT)`` (or ``parallel=True, **JIT``),
or ``@njit(**EXACT)`` where a kernel must round exactly as numpy does (the scene cut's
masks and labels, compared bit for bit with their numpy references).

One place, so every kernel compiles the same way.  fastmath allows reassociation (the
vectorised min/sum reductions) but not the no-NaN/no-inf assumptions: the public wrappers
reject NaN/inf, and the kernels' sentinels are finite, so comparisons stay exact.
``cache=True`` keeps compiled kernels on disk; the model's table always enters a kernel as
arrays, never as numba globals, so the cache cannot hide a change to ``engine.skeleton``.
``cache_is_cold`` says whether kernels will compile rather than load (the fit's "compiling"
status record).  ``threads_for`` runs a block of small kernel calls on one thread: waking
numba's sleeping threads costs more than a small batch saves (docs/benchmarks.md).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

JIT = dict(nogil=True, cache=True, fastmath={"nsz", "arcp", "contract", "afn", "reassoc"})
EXACT = dict(nogil=True, cache=True)  # no fastmath: no contraction into FMA

# Batches of fewer poses than this run on one thread (``threads_for``).
SERIAL_BELOW = 64


@contextlib.contextmanager
def threads_for(poses: int) -> Iterator[None]:
    """Within the block, numba's parallel kernels use one thread when a batch holds fewer
    than ``SERIAL_BELOW`` poses, else the threads already set.  Every parallel loop of the
    engine runs over independent poses, so the numbers do not depend on it."""
    if poses >= SERIAL_BELOW:
        yield
        return
    import numba

    before = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        yield
    finally:
        numba.set_num_threads(before)


def cache_is_cold(kernels) -> bool:
    """True when one of ``kernels`` (cached numba dispatchers) has nothing on disk for its
    present source, so its first call compiles; False when all load (or numba's cache
    cannot be asked: then nothing is claimed)."""
    for kernel in kernels:
        try:
            # numba's own check: the index exists and matches this source's stamp
            if not kernel._cache._cache_file._load_index():
                return True
        except Exception:  # noqa: BLE001 - numba internals moved: claim nothing
            return False
    return False
