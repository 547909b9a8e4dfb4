"""Forward kinematics for a whole swarm as a numba kernel; the cost kernels call ``fk_one`` inline.

The same chain as ``engine.fitting.model.bone_frames``, written as scalar loops so it runs
per particle inside the cost kernels' ``prange`` without allocating.  The model's table
enters only as arrays (:data:`TABLES`), never as numba globals.  Reference:
``tests/support/naive.py`` (``bone_frames``, ``segments``).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from . import model
from .jit import EXACT, JIT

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


@njit(**JIT)
def fk_one(q, lengths, rest_rel, parent, axis_dof, order, trans_dof, rot, head):
    """One particle: ``q`` (24,) metres/degrees -> ``rot`` (L,3,3), ``head`` (L,3), float64.

    ``rot[b]`` has the bone's local axes as columns (local Y along the limb), as in
    ``model.bone_frames``; writes into the given arrays and allocates nothing (the Euler
    matrix is nine scalars; a turn about axis k changes only the other two rows).
    """
    deg = np.pi / 180.0
    for b in range(rest_rel.shape[0]):
        # E = R_last @ ... @ R_first (Blender: the first letter is applied first)
        e00, e01, e02 = 1.0, 0.0, 0.0
        e10, e11, e12 = 0.0, 1.0, 0.0
        e20, e21, e22 = 0.0, 0.0, 1.0
        for step in range(3):
            k = order[b, step]
            d = axis_dof[b, k]
            if d < 0:
                continue
            ang = q[d] * deg
            c = np.cos(ang)
            s = np.sin(ang)
            # rows i = k+1, j = k+2 (mod 3): row_i <- c row_i - s row_j, row_j <- s row_i + c row_j
            if k == 0:
                e10, e11, e12, e20, e21, e22 = (c * e10 - s * e20, c * e11 - s * e21,
                                                c * e12 - s * e22, s * e10 + c * e20,
                                                s * e11 + c * e21, s * e12 + c * e22)
            elif k == 1:
                e20, e21, e22, e00, e01, e02 = (c * e20 - s * e00, c * e21 - s * e01,
                                                c * e22 - s * e02, s * e20 + c * e00,
                                                s * e21 + c * e01, s * e22 + c * e02)
            else:
                e00, e01, e02, e10, e11, e12 = (c * e00 - s * e10, c * e01 - s * e11,
                                                c * e02 - s * e12, s * e00 + c * e10,
                                                s * e01 + c * e11, s * e02 + c * e12)
        # L = REST_REL[b] @ E
        rr = rest_rel[b]
        l00 = rr[0, 0] * e00 + rr[0, 1] * e10 + rr[0, 2] * e20
        l01 = rr[0, 0] * e01 + rr[0, 1] * e11 + rr[0, 2] * e21
        l02 = rr[0, 0] * e02 + rr[0, 1] * e12 + rr[0, 2] * e22
        l10 = rr[1, 0] * e00 + rr[1, 1] * e10 + rr[1, 2] * e20
        l11 = rr[1, 0] * e01 + rr[1, 1] * e11 + rr[1, 2] * e21
        l12 = rr[1, 0] * e02 + rr[1, 1] * e12 + rr[1, 2] * e22
        l20 = rr[2, 0] * e00 + rr[2, 1] * e10 + rr[2, 2] * e20
        l21 = rr[2, 0] * e01 + rr[2, 1] * e11 + rr[2, 2] * e21
        l22 = rr[2, 0] * e02 + rr[2, 1] * e12 + rr[2, 2] * e22
        p = parent[b]
        if p < 0:
            rot[b, 0, 0], rot[b, 0, 1], rot[b, 0, 2] = l00, l01, l02
            rot[b, 1, 0], rot[b, 1, 1], rot[b, 1, 2] = l10, l11, l12
            rot[b, 2, 0], rot[b, 2, 1], rot[b, 2, 2] = l20, l21, l22
            for i in range(3):
                head[b, i] = q[trans_dof[i]]
        else:
            for i in range(3):  # rot[b] = rot[p] @ L
                g0, g1, g2 = rot[p, i, 0], rot[p, i, 1], rot[p, i, 2]
                rot[b, i, 0] = g0 * l00 + g1 * l10 + g2 * l20
                rot[b, i, 1] = g0 * l01 + g1 * l11 + g2 * l21
                rot[b, i, 2] = g0 * l02 + g1 * l12 + g2 * l22
                head[b, i] = head[p, i] + rot[p, i, 1] * lengths[p]


@njit(parallel=True, **JIT)
def _fk_batch(params, lengths, rest_rel, parent, axis_dof, order, trans_dof, rot, head):
    """FK for a swarm: params (P,24) -> rot (P,L,3,3), head (P,L,3), float64."""
    for p in prange(params.shape[0]):
        fk_one(params[p], lengths, rest_rel, parent, axis_dof, order, trans_dof, rot[p], head[p])


@njit(**JIT)
def segments_f32(rot, head, lengths, ell, a, b):
    """Limb surface segments of one particle as float32 (L,3) each: a bone's head and tail,
    moved ``ell[li, 3]`` along its local Z (``cost.limb_ellipses``)."""
    for li in range(head.shape[0]):
        off = ell[li, 3]
        for i in range(3):
            start = head[li, i] + rot[li, i, 2] * off
            a[li, i] = np.float32(start)
            b[li, i] = np.float32(start + rot[li, i, 1] * lengths[li])


@njit(**JIT)
def pose_one(q, lengths, rest_rel, parent, axis_dof, order, trans_dof, ell):
    """One particle's bone frames and limb surface segments, as every cost kernel needs
    them: (rot (L,3,3), head (L,3) float64; a, b (L,3) float32 limb ends; rot as float32).
    ``ell`` (L,4) is ``cost.limb_ellipses``: a limb's segment lies ``ell[li, 3]`` along its
    bone's local Z (forward) from the bone itself."""
    nl = lengths.shape[0]
    rot = np.empty((nl, 3, 3))
    head = np.empty((nl, 3))
    fk_one(q, lengths, rest_rel, parent, axis_dof, order, trans_dof, rot, head)
    a = np.empty((nl, 3), np.float32)
    b = np.empty((nl, 3), np.float32)
    segments_f32(rot, head, lengths, ell, a, b)
    return rot, head, a, b, rot.astype(np.float32)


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
    _fk_batch(params, lengths, *TABLES, rot, head)
    return rot, head


def segments(params: np.ndarray, lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Numba twin of ``model.segments``: limb heads and tails, each (P,9,3) float64."""
    rot, head = bone_frames(params, lengths)
    return head, head + rot[:, :, :, 1] * np.asarray(lengths, dtype=np.float64)[None, :, None]


def forward_kinematics(params: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Numba twin of ``model.forward_kinematics``: joint positions (P,10,3) float64."""
    head, tail = segments(params, lengths)
    joints = np.empty((head.shape[0], model.N_JOINT, 3))
    joints[:, model.HEAD_JOINT] = head
    joints[:, model.TAIL_JOINT] = tail
    return joints


@njit(**EXACT)
def _joints_one(q, lengths, rest_rel, parent, axis_dof, order, trans_dof, head_joint,
                tail_joint, out):
    """out (10,3): one pose's joints (``forward_kinematics`` of one row, serially; the tails
    rounded as numpy adds them: no fused multiply-add)."""
    nl = lengths.shape[0]
    rot = np.empty((nl, 3, 3))
    head = np.empty((nl, 3))
    fk_one(q, lengths, rest_rel, parent, axis_dof, order, trans_dof, rot, head)
    for b in range(nl):  # heads, then tails (a joint that is both takes the tail's)
        for i in range(3):
            out[head_joint[b], i] = head[b, i]
    for b in range(nl):
        for i in range(3):
            out[tail_joint[b], i] = head[b, i] + rot[b, i, 1] * lengths[b]


_JOINT_ROWS = (np.ascontiguousarray(model.HEAD_JOINT, np.int64),
               np.ascontiguousarray(model.TAIL_JOINT, np.int64))


def joints_one(params: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """``forward_kinematics(params, lengths)[0]`` for one pose (24,) float64, (10,3), without
    the batch kernel's thread dispatch (a fitted frame's output joints)."""
    out = np.empty((model.N_JOINT, 3))
    _joints_one(np.ascontiguousarray(params, dtype=np.float64),
                np.ascontiguousarray(lengths, dtype=np.float64), *TABLES, *_JOINT_ROWS, out)
    return out
