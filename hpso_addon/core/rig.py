"""The armature's data, computed from the engine's model table (no bpy, no numpy).

``engine.skeleton`` is the one source of truth; this module turns it into what Blender
needs: per bone the rest frame (head in armature space, local axes), length, Euler order,
locked axes and limits in radians, and per frame record the pose channels.

Why this reproduces the engine's FK exactly: Blender composes a pose bone as
``M = M_parent @ (REST_parent^-1 @ REST_bone) @ T(location) @ R(rotation_euler)`` with
``REST`` the bone's armature-space rest matrix.  With ``EditBone.matrix`` set to the
engine's rest frame at the rest head, ``REST_parent^-1 @ REST_bone`` is
``T(0, L_parent, 0) @ R_parent^T @ R_bone`` (a child's head is its parent's tail), which is
the engine's ``M_child = M_parent @ T(0, L_parent, 0) @ REST_parent^T @ REST_child @
R_order(dofs)``.  The trunk's world translation ``t`` becomes
``location = R_trunk^T @ (t - rest_head)`` because pose location is in the bone's rest frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .engine_link import skeleton as sk

AXES = "xyz"


@dataclass(frozen=True)
class BoneSpec:
    name: str
    parent: str | None
    label: str
    head: tuple[float, float, float]  # rest head, armature space (metres)
    axes: tuple[tuple[float, float, float], ...]  # local X, Y (along the limb), Z in world
    length: float
    order: str  # Blender Euler order, e.g. "XYZ"
    dof: tuple[int, int, int]  # dof index per local axis x, y, z (-1 = locked)
    lo: tuple[float, float, float]  # radians per axis (0 where locked)
    hi: tuple[float, float, float]

    @property
    def tail(self) -> tuple[float, float, float]:
        return tuple(h + self.length * a for h, a in zip(self.head, self.axes[1]))


def subject_lengths(subject: dict | None) -> dict[str, float]:
    """Limb lengths from a ``{"lengths": {...}, "radii": {...}}`` mapping or the defaults.

    The engine's ``Subject.from_mapping`` is the validator (it needs numpy); here we only
    check what the rig needs so a bad file gives one clear line.
    """
    lengths = dict(sk.DEFAULT_LENGTHS)
    if subject is None:
        return lengths
    section = subject.get("lengths") if isinstance(subject, dict) else None
    if section is None:
        return lengths
    if not isinstance(section, dict):
        raise ValueError("subject: 'lengths' must be an object of limb: metres")
    unknown = set(section) - set(sk.LIMBS)
    if unknown:
        raise ValueError(f"subject: unknown limb(s) {sorted(unknown)}")
    lo, hi = sk.LENGTH_BOUNDS
    for name, value in section.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
            math.isfinite(value) and lo <= value <= hi
        ):
            raise ValueError(f"subject: lengths.{name} = {value!r} is not a length in {lo}..{hi} m")
        lengths[name] = float(value)
    return lengths


def subject_radii(subject: dict | None) -> dict[str, float]:
    """Limb radii from a subject mapping or the defaults (stored on the rig for the engine)."""
    radii = dict(sk.DEFAULT_RADII)
    section = subject.get("radii") if isinstance(subject, dict) else None
    if section is None:
        return radii
    if not isinstance(section, dict):
        raise ValueError("subject: 'radii' must be an object of limb: metres")
    lo, hi = sk.RADIUS_BOUNDS
    for name, value in section.items():
        if name not in radii:
            raise ValueError(f"subject: unknown limb {name!r} in radii")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
            math.isfinite(value) and lo <= value <= hi
        ):
            raise ValueError(f"subject: radii.{name} = {value!r} is not a radius in {lo}..{hi} m")
        radii[name] = float(value)
    return radii


def limb_table(subject: dict) -> list[tuple[str, float, float]]:
    """(label, length, radius) in metres per limb a subject mapping holds, in the model
    table's order (trunk, neck, head, then each side's collar, upper arm and forearm) and
    named by the table's labels ("left upper arm"), as the panel lists them; a radius the
    mapping lacks is 0, a name the table does not hold comes last, as written."""
    lengths, radii = subject.get("lengths") or {}, subject.get("radii") or {}
    names = [b["name"] for b in sk.BONES if b["name"] in lengths]
    names += [n for n in lengths if n not in names]
    label = {b["name"]: b["label"] for b in sk.BONES}
    return [(label.get(n, n), lengths[n], radii.get(n, 0.0)) for n in names]


def bone_specs(subject: dict | None = None) -> list[BoneSpec]:
    """Every bone of the rig, parents first, with rest heads chained tail to head."""
    lengths = subject_lengths(subject)
    specs: dict[str, BoneSpec] = {}
    for b in sk.BONES:
        dofs = sk.bone_dofs(b["name"])
        dof = tuple(dofs.get("r" + a, -1) for a in AXES)
        lo = tuple(math.radians(sk.DOFS[i]["lo"]) if i >= 0 else 0.0 for i in dof)
        hi = tuple(math.radians(sk.DOFS[i]["hi"]) if i >= 0 else 0.0 for i in dof)
        parent = b["parent"]
        head = (0.0, 0.0, 0.0) if parent is None else specs[parent].tail
        specs[b["name"]] = BoneSpec(
            name=b["name"], parent=parent, label=b["label"], head=head,
            axes=tuple(tuple(float(c) for c in axis) for axis in b["rest"]),
            length=lengths[b["name"]], order=b["order"], dof=dof, lo=lo, hi=hi,
        )
    return list(specs.values())


def limit_constraint_exact(spec: BoneSpec) -> bool:
    """Whether Blender's Limit Rotation constraint leaves every legal pose of this bone alone.

    The constraint turns the evaluated rotation back into Euler angles.  Every rotation has
    two decompositions, (a1, a2, a3) and (a1 + 180, 180 - a2, a3 + 180) (angles in the
    order's sequence, a2 the middle axis, wrapped to +-180), whose
    absolute sums are S and 540 - S degrees; Blender keeps the smaller, so it recovers the
    keyed angles exactly when S < 270.  Where the limits allow S >= 270 (the trunk's
    free yaw with its lean, the shoulders' wide ranges) a legal pose can come back as the
    other decomposition, out of range, and be clamped.  The margin keeps away from the tie.
    """
    reach = sum(max(abs(a), abs(b)) for a, b in zip(spec.lo, spec.hi))
    return math.degrees(reach) < 260.0


ROOT_BONE = sk.BONES[0]["name"]
TRANS_DOF = tuple(sk.dof_index(f"root_t{a}") for a in AXES)


def pose_channels(params: list[float], specs: list[BoneSpec]) -> dict[str, dict]:
    """Pose channels of one parameter vector (24 values, metres and degrees).

    Returns ``{bone: {"rotation": (x, y, z) radians, "location": (x, y, z) | None}}``;
    locked axes are 0, and only the root bone has a location.
    """
    if len(params) != sk.N_DOF:
        raise ValueError(f"a pose has {sk.N_DOF} parameters, got {len(params)}")
    out = {}
    for spec in specs:
        rot = tuple(math.radians(params[i]) if i >= 0 else 0.0 for i in spec.dof)
        loc = None
        if spec.parent is None:
            t = [params[i] - h for i, h in zip(TRANS_DOF, spec.head)]
            loc = tuple(sum(axis[k] * t[k] for k in range(3)) for axis in spec.axes)
        out[spec.name] = {"rotation": rot, "location": loc}
    return out


def params_from_channels(channels: dict[str, dict], specs: list[BoneSpec]) -> list[float]:
    """The inverse of ``pose_channels``: pose channels back to 24 values (degrees, metres)."""
    params = [0.0] * sk.N_DOF
    for spec in specs:
        ch = channels[spec.name]
        for k, i in enumerate(spec.dof):
            if i >= 0:
                params[i] = math.degrees(ch["rotation"][k])
        if spec.parent is None:
            loc = ch["location"]
            # location is in the rest frame: world t = rest_head + sum_k loc_k * axis_k
            for j, i in enumerate(TRANS_DOF):
                params[i] = spec.head[j] + sum(loc[k] * spec.axes[k][j] for k in range(3))
    return params
