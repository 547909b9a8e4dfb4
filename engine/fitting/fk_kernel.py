"""Forward kinematics for a whole swarm as a numba kernel (the cost kernels call it inline).

The same chain as ``engine.fitting.model.bone_frames`` (which stays the readable reference and is
what the tests compare against), written as scalar loops so it can run per particle
inside the cost kernels' ``prange`` without allocating.  The model's table enters only as
arrays (:data:`TABLES`), never as numba globals, so a change to ``engine.skeleton`` can
never be hidden by numba's on-disk cache.
"""

from __future__ import annotations

import numpy as np

from . import model
from .kernels import fk_batch

# Rotation order of every bone as axis indices in the order applied ('XYZ' -> 0, 1, 2).
ORDER_IDX = np.array([["XYZ".index(c) for c in o] for o in model.ORDER], dtype=np.int64)

# (rest_rel (9,3,3), parent (9,), axis_dof (9,3), order (9,3), trans_dof (3,)): the table.
TABLES = (
    np.ascontiguousarray(model.REST_REL, dtype=np.float64),
    np.ascontiguousarray(model.PARENT, dtype=np.int64),
    np.ascontiguousarray(model.AXIS_DOF, dtype=np.int64),
    ORDER_IDX,
    np.ascontiguousarray(model.TRANS_DOF, dtype=np.int64),
)


def bone_frames(params: np.ndarray, lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Numba twin of ``model.bone_frames``: rotations (P,9,3,3) and heads (P,9,3), float64.

    ``params`` (P,24) or (24,) metres/degrees; ``lengths`` (9,) metres.
    """
    params = np.ascontiguousarray(np.atleast_2d(np.asarray(params, dtype=np.float64)))
    if params.ndim != 2 or params.shape[1] != model.N_DOF:
        raise ValueError(f"params must have shape (P, {model.N_DOF}); got {params.shape}")
    lengths = np.ascontiguousarray(lengths, dtype=np.float64)
    if lengths.shape != (model.N_LIMB,):
        raise ValueError(f"lengths must have shape ({model.N_LIMB},); got {lengths.shape}")
    n = params.shape[0]
    rot = np.empty((n, model.N_LIMB, 3, 3))
    head = np.empty((n, model.N_LIMB, 3))
    fk_batch(params, lengths, *TABLES, rot, head)
    return rot, head


def segments(params: np.ndarray, lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Numba twin of ``model.segments``: limb heads and tails, each (P,9,3) float64."""
    rot, head = bone_frames(params, lengths)
    return head, head + rot[:, :, :, 1] * np.asarray(lengths, dtype=np.float64)[None, :, None]
