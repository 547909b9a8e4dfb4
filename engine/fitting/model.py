"""The body model in numpy: subject (lengths, radii), limits as arrays, batched FK.

Forward kinematics compounds homogeneous transforms down the chain for a whole swarm at
once (shape ``(P, 24)`` in, ``(P, 10, 3)`` joints out).  The table itself lives in
``engine.skeleton``; this module only turns it into arrays.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import skeleton as sk
from ..errors import InputError

N_DOF = sk.N_DOF
N_LIMB = len(sk.LIMBS)
N_JOINT = len(sk.JOINTS)

LO = np.array(sk.limits()[0], dtype=np.float64)
HI = np.array(sk.limits()[1], dtype=np.float64)
CANONICAL = np.array(sk.canonical(), dtype=np.float64)
IS_ANGLE = np.array([d["kind"] == "r" for d in sk.DOFS])

# Per bone: index of its parent bone (-1 for the trunk), rest frame (columns = local
# axes in world), rotation order, and the dof index for each local axis (-1 if locked).
PARENT = np.array(
    [-1 if b["parent"] is None else sk.LIMBS.index(b["parent"]) for b in sk.BONES]
)
REST = np.array([np.array(b["rest"], dtype=np.float64).T for b in sk.BONES])  # (9,3,3)
REST_REL = np.array(
    [REST[i] if PARENT[i] < 0 else REST[PARENT[i]].T @ REST[i] for i in range(N_LIMB)]
)
ORDER = tuple(b["order"] for b in sk.BONES)
AXIS_DOF = np.array(
    [[sk.bone_dofs(b["name"]).get("r" + a, -1) for a in "xyz"] for b in sk.BONES]
)
TRANS_DOF = np.array([sk.dof_index(n) for n in ("root_tx", "root_ty", "root_tz")])
# Joint index of each bone's head and tail (the tail is the joint named like the bone).
HEAD_JOINT = np.array([sk.JOINTS.index(b["head_joint"]) for b in sk.BONES])
TAIL_JOINT = np.array([sk.JOINTS.index(b["name"]) for b in sk.BONES])


@dataclass(frozen=True)
class Subject:
    """Limb lengths and radii in metres, each an array of 9 in ``skeleton.LIMBS`` order."""

    lengths: np.ndarray = field(
        default_factory=lambda: np.array([sk.DEFAULT_LENGTHS[n] for n in sk.LIMBS])
    )
    radii: np.ndarray = field(
        default_factory=lambda: np.array([sk.DEFAULT_RADII[n] for n in sk.LIMBS])
    )

    def to_json(self) -> dict:
        return {
            "lengths": {n: float(v) for n, v in zip(sk.LIMBS, self.lengths)},
            "radii": {n: float(v) for n, v in zip(sk.LIMBS, self.radii)},
        }

    @classmethod
    def from_mapping(cls, data: object, source: str = "subject") -> Subject:
        """Validate a ``{"lengths": {...}, "radii": {...}}`` mapping.

        Missing limbs keep their defaults only where a whole section is absent; a limb
        that is named must be a finite number inside the plausible bounds.
        """
        if not isinstance(data, dict):
            raise InputError(source, "expected a JSON object with 'lengths' and 'radii'")
        unknown = set(data) - {"lengths", "radii", "name", "notes", "uncertainty", "source"}
        if unknown:
            raise InputError(source, f"unknown key(s) {sorted(unknown)}")
        out = {}
        for key, defaults, (lo, hi) in (
            ("lengths", sk.DEFAULT_LENGTHS, sk.LENGTH_BOUNDS),
            ("radii", sk.DEFAULT_RADII, sk.RADIUS_BOUNDS),
        ):
            section = data.get(key)
            if section is None:
                out[key] = np.array([defaults[n] for n in sk.LIMBS])
                continue
            if not isinstance(section, dict):
                raise InputError(source, f"'{key}' must be an object of limb: metres")
            bad = set(section) - set(sk.LIMBS)
            if bad:
                raise InputError(
                    source, f"'{key}' names unknown limb(s) {sorted(bad)}; limbs are {list(sk.LIMBS)}"
                )
            missing = [n for n in sk.LIMBS if n not in section]
            if missing:
                raise InputError(source, f"'{key}' is missing limb(s) {missing}")
            vals = []
            for n in sk.LIMBS:
                v = section[n]
                if isinstance(v, bool) or not isinstance(v, (int, float)) \
                        or not math.isfinite(min(max(v, -1e300), 1e300) if isinstance(v, int)
                                             else v):
                    raise InputError(source, f"{key}.{n} = {v!r} is not a finite number")
                if not lo <= v <= hi:
                    raise InputError(
                        source, f"{key}.{n} = {v} m is outside the plausible {lo}..{hi} m"
                    )
                vals.append(float(v))
            out[key] = np.array(vals)
        return cls(lengths=out["lengths"], radii=out["radii"])

    @classmethod
    def load(cls, path: str | Path) -> Subject:
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise InputError(str(path), "no such file") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise InputError(str(path), f"cannot read: {exc}") from None
        try:
            data = json.loads(text)
        except ValueError as exc:  # JSONDecodeError, or an integer past the digit limit
            raise InputError(str(path), f"not valid JSON: {exc}") from None
        if isinstance(data, dict) and data.get("lengths") is None:
            raise InputError(str(path), "no 'lengths': a subject file gives the nine limb "
                             "lengths in metres (radii may be left out)")
        return cls.from_mapping(data, str(path))

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_json(), indent=2) + "\n", encoding="utf-8")


CAPPED = np.array([n in sk.CAPPED_LIMBS for n in sk.LIMBS])
if any(CAPPED[PARENT[b]] for b in range(N_LIMB) if PARENT[b] >= 0):
    raise RuntimeError("skeleton.CAPPED_LIMBS must be leaf limbs")


def surface_lengths(subject: Subject) -> np.ndarray:
    """(9,) lengths of the limbs' capsule segments: the bone's length, less its radius for
    ``skeleton.CAPPED_LIMBS`` (leaves, so no joint moves; at least a quarter of the bone)."""
    out = np.array(subject.lengths, dtype=np.float64)
    out[CAPPED] = np.maximum(out[CAPPED] - subject.radii[CAPPED], 0.25 * out[CAPPED])
    return out


def check_subject(subject: object) -> Subject:
    """``subject`` itself if it is a Subject, else ValueError."""
    if not isinstance(subject, Subject):
        raise ValueError(f"subject must be an engine.fitting.model.Subject; got {type(subject).__name__}")
    return subject


def _axis_rot(angle: np.ndarray, axis: int) -> np.ndarray:
    """Rotation matrices (P,3,3) about local axis 0/1/2 by ``angle`` radians (P,)."""
    c, s = np.cos(angle), np.sin(angle)
    out = np.zeros(angle.shape + (3, 3), dtype=angle.dtype)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    out[..., axis, axis] = 1.0
    out[..., i, i] = c
    out[..., j, j] = c
    out[..., i, j] = -s
    out[..., j, i] = s
    return out


def euler_matrix(angles: np.ndarray, order: str) -> np.ndarray:
    """Blender-convention Euler rotation: ``order`` lists axes in the order applied.

    ``angles`` is (P,3) radians as (x, y, z); ``'XYZ'`` gives ``Rz @ Ry @ Rx``.
    """
    mats = {a: _axis_rot(angles[..., k], k) for k, a in enumerate("XYZ")}
    r = mats[order[0]]
    for a in order[1:]:
        r = mats[a] @ r
    return r


def clip(params: np.ndarray) -> np.ndarray:
    """Clip parameter vectors to the joint limits."""
    return np.clip(params, LO, HI)


def bone_frames(params: np.ndarray, subject: Subject) -> tuple[np.ndarray, np.ndarray]:
    """World rotation (P,9,3,3) and head position (P,9,3) of every bone.

    ``params`` is (P,24) or (24,) in metres and degrees.
    """
    params = np.atleast_2d(np.asarray(params, dtype=np.float64))
    n = params.shape[0]
    rad = np.deg2rad(params)
    rot = np.empty((n, N_LIMB, 3, 3))
    head = np.empty((n, N_LIMB, 3))
    for b in range(N_LIMB):
        ang = np.zeros((n, 3))
        for k in range(3):
            if AXIS_DOF[b, k] >= 0:
                ang[:, k] = rad[:, AXIS_DOF[b, k]]
        local = REST_REL[b] @ euler_matrix(ang, ORDER[b])
        p = PARENT[b]
        if p < 0:
            rot[:, b] = local
            head[:, b] = params[:, TRANS_DOF]
        else:
            rot[:, b] = rot[:, p] @ local
            head[:, b] = head[:, p] + rot[:, p, :, 1] * subject.lengths[p]
    return rot, head


def forward_kinematics(params: np.ndarray, subject: Subject) -> np.ndarray:
    """Joint positions (P,10,3) in metres, in ``skeleton.JOINTS`` order."""
    rot, head = bone_frames(params, subject)
    tail = head + rot[:, :, :, 1] * subject.lengths[None, :, None]
    joints = np.empty((rot.shape[0], N_JOINT, 3))
    joints[:, HEAD_JOINT] = head
    joints[:, TAIL_JOINT] = tail
    return joints


def segments(params: np.ndarray, subject: Subject) -> tuple[np.ndarray, np.ndarray]:
    """Limb end points ``(a, b)``, each (P,9,3) float64: head and tail of every limb."""
    rot, head = bone_frames(params, subject)
    return head, head + rot[:, :, :, 1] * subject.lengths[None, :, None]
