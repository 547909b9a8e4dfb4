"""Map any BVH skeleton onto our 10 joints by anatomical role, and pose it in our world.

Skeleton families spell the same joints differently (Bandai-Namco ``UpperArm_L``, CMU
``LeftArm``, Mixamo ``mixamorig:LeftArm``, Poser ``lShldr``, UE ``upperarm_l``, plain
``l_shoulder``...).  Names are split into lower-case tokens (camelCase, ``_``, ``:``,
spaces), a side is read from a ``l``/``left``/``r``/``right`` token, and roles are found
by keyword *and* by structure: the hand is found first; the elbow is the nearest
ancestor of the hand that looks like a forearm (else the nearest non-twist ancestor);
the shoulder likewise above the elbow.  Nearest-ancestor search is what resolves
"Shoulder_L is the collar" (Bandai) against "l_shoulder is the upper arm".

Roles (``engine.skeleton.JOINTS``): root = hips/pelvis, clavicle = base of the neck (the
lowest neck joint), neck_top = the head joint (skull base), head = top of the head: a
head-top joint or the head's End Site when it is at least ``MIN_HEAD_TOP`` long, else
extrapolated along the head's own up axis by ``HEAD_TOP`` (a zero-length End Site, as in
the CMU conversions, would otherwise give a zero-length head).

World (``pose``): metres, Z up, subject faces -Y, left = +X.  BVH is Y up, converted
like Blender's importer, ``(x, y, z) -> (x, -z, y)``; then the sequence is turned about
Z so the first frame's shoulders run along +X (the subject faces the sensor) and moved
so the first frame's hips are at the origin.  The 4x4 transform is returned.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

from .. import skeleton as sk
from ..errors import InputError
from ..io.bvh import Motion

# Metres per file unit, tried in turn; the one giving a plausible body wins.
UNITS = {"m": 1.0, "dm": 0.1, "cm": 0.01, "mm": 0.001, "inch": 0.0254,
         "cmu": 0.056444}
# Hips->skull base plus shoulder->wrist of an adult as mocap skeletons draw them (m);
# the Bandai-Namco and CMU files give 0.94 and 0.91.
REFERENCE_SPAN = 0.95
HEAD_TOP = 0.15        # skull base to vertex, m (~0.085 of stature)
MIN_HEAD_TOP = 0.05    # a shorter head End Site is treated as missing
# File units: a translation beyond this is no capture volume (1 km in cm); posing it in
# float64 would lose the joint offsets to rounding and render a corrupted body.
MAX_TRANSLATION = 1e5

_LEFT = {"l", "left", "lft", "lf"}
_RIGHT = {"r", "right", "rgt", "rt"}
_FINGER = ("index", "thumb", "middle", "ring", "pinky", "finger", "little", "mid",
           "carpal", "digit", "palm")
_TWIST = ("twist", "roll", "nub", "share")


def tokens(name: str) -> list[str]:
    """Lower-case word tokens of a joint name, namespace prefixes dropped."""
    name = re.split(r"[:|]", name.replace("/End Site", ""))[-1]
    out: list[str] = []
    for part in re.split(r"[^A-Za-z0-9]+", name):
        out += re.findall(r"[A-Z]+(?![a-z])|[A-Z]?[a-z]+|\d+", part)
    return [t.lower() for t in out]


def side_of(name: str) -> str | None:
    """'l', 'r' or None, from the name's tokens."""
    toks = set(tokens(name))
    if toks & _LEFT and not toks & _RIGHT:
        return "l"
    if toks & _RIGHT and not toks & _LEFT:
        return "r"
    return None


def base_of(name: str) -> str:
    """The name's tokens without side words and digits, joined: 'upperarm', 'forearm'."""
    return "".join(t for t in tokens(name) if t not in _LEFT | _RIGHT and not t.isdigit())


def _is_twist(base: str) -> bool:
    return any(w in base for w in _TWIST)


def _is_hand(base: str) -> bool:
    return ("hand" in base or "wrist" in base) and not any(w in base for w in _FINGER) \
        and not _is_twist(base)


def _is_forearm(base: str) -> bool:
    return any(w in base for w in ("forearm", "lowerarm", "lowarm", "loarm", "elbow")) \
        and not _is_twist(base)


def _is_upperarm(base: str) -> bool:
    if _is_twist(base) or _is_forearm(base):
        return False
    return any(w in base for w in ("upperarm", "uparm", "shoulder", "shldr", "humerus")) \
        or base.endswith("arm")


def _is_head(base: str) -> bool:
    return "head" in base and not any(w in base for w in ("top", "end", "nub", "tip", "site"))


def _is_head_top(base: str) -> bool:
    return "head" in base and any(w in base for w in ("top", "end", "nub", "tip"))


@dataclass
class Roles:
    """Which BVH nodes play our joints' parts, and what the body model needs besides."""

    index: dict[str, int]              # our joint -> node index (not 'head' if extrapolated)
    head_mode: str                     # 'joint', 'end_site' or 'extrapolated'
    spine: list[int]                   # node indices hips .. neck base, no repeats
    hand_tip: dict[str, int | None]    # side -> farthest descendant of the hand
    legs: dict[str, list[int]] = field(default_factory=dict)  # side -> [hip, knee, ankle]
    units: str = "m"
    scale: float = 1.0                 # metres per file unit
    names: dict[str, str] = field(default_factory=dict)       # our joint -> BVH name


def _ancestors(motion: Motion, i: int) -> list[int]:
    out = []
    while motion.joints[i].parent >= 0:
        i = motion.joints[i].parent
        out.append(i)
    return out


def _descendants(motion: Motion, i: int) -> list[int]:
    out, todo = [], list(motion.joints[i].children)
    while todo:
        k = todo.pop()
        out.append(k)
        todo += motion.joints[k].children
    return out


def _nearest(motion: Motion, start: int, test, rest: np.ndarray) -> int | None:
    """Nearest ancestor of ``start`` passing ``test`` that is not at ``start``'s place."""
    for a in _ancestors(motion, start):
        if test(base_of(motion.joints[a].name)) and \
                np.linalg.norm(rest[a] - rest[start]) > 1e-9:
            return a
    return None


def _first_moved_ancestor(motion: Motion, start: int, rest: np.ndarray) -> int | None:
    """Structural fallback: nearest ancestor at a different place, skipping twist bones."""
    for a in _ancestors(motion, start):
        if not _is_twist(base_of(motion.joints[a].name)) and \
                np.linalg.norm(rest[a] - rest[start]) > 1e-9:
            return a
    return None


def check_extent(motion: Motion) -> None:
    """InputError naming the file (and the first such frame) unless every joint offset
    and position channel is within ``MAX_TRANSLATION`` file units."""
    offsets = np.array([j.offset for j in motion.joints], dtype=np.float64)
    if np.abs(offsets).max(initial=0.0) > MAX_TRANSLATION:
        raise InputError(motion.source, f"a joint offset is beyond {MAX_TRANSLATION:g} "
                                        "units (not a body)")
    cols = [j.first_channel + k for j in motion.joints
            for k, ch in enumerate(j.channels) if ch.endswith("position")]
    far = np.abs(motion.data[:, cols]).max(axis=1, initial=0.0) > MAX_TRANSLATION
    if far.any():
        raise InputError(motion.source, f"a position is beyond {MAX_TRANSLATION:g} units "
                                        "(not a capture volume)", frame=int(np.argmax(far)))


def map_roles(motion: Motion, units: str | float | None = None) -> Roles:
    """Find our 10 joints in ``motion`` (``check_extent`` first); ``units`` forces a unit
    name or metres/unit."""
    check_extent(motion)
    src = motion.source
    nodes = motion.joints
    first = motion.world(slice(0, 1))[0][0]
    real = [i for i, j in enumerate(nodes) if not j.end_site]
    found: dict[str, int] = {}
    for side in ("l", "r"):
        hands = [i for i in real if side_of(nodes[i].name) == side and _is_hand(base_of(nodes[i].name))]
        # The hand is the hand-named joint nearest the root (not a finger below it).
        hands = [h for h in hands if not any(a in hands for a in _ancestors(motion, h))]
        if not hands:
            continue
        hand = hands[0]
        elbow = _nearest(motion, hand, _is_forearm, first) or \
            _first_moved_ancestor(motion, hand, first)
        if elbow is None:
            continue
        shoulder = _nearest(motion, elbow, _is_upperarm, first) or \
            _first_moved_ancestor(motion, elbow, first)
        if shoulder is None:
            continue
        found[f"{side}_wrist"], found[f"{side}_elbow"], found[f"{side}_shoulder"] = \
            hand, elbow, shoulder
    heads = [i for i in real if _is_head(base_of(nodes[i].name))]
    heads = [h for h in heads if not any(a in heads for a in _ancestors(motion, h))]
    if heads:
        found["neck_top"] = heads[0]
        necks = [a for a in _ancestors(motion, heads[0])
                 if "neck" in base_of(nodes[a].name)]
        found["clavicle"] = _neck_base(motion, necks, found, heads[0], first) if necks \
            else nodes[heads[0]].parent
    hips = [i for i in real if base_of(nodes[i].name) in ("hips", "hip", "pelvis")
            and side_of(nodes[i].name) is None]
    if hips:
        found["root"] = hips[0]
    elif "clavicle" in found:
        anc = _ancestors(motion, found["clavicle"])
        found["root"] = anc[-1] if anc else 0
    need = [j for j in sk.JOINTS if j != "head" and j not in found]
    if need:
        raise InputError(
            src, f"cannot find the role(s) {need} among the joints "
                 f"{[nodes[i].name for i in real]}"
        )
    # Head top: a head-top joint, else the head's End Site, if long enough.
    head_mode, head_idx = "extrapolated", None
    if units is None:
        scale, unit_name = _guess_units(found, first)
    elif isinstance(units, str):
        if units not in UNITS:
            raise InputError(src, f"unknown units {units!r}; known: {sorted(UNITS)}")
        scale, unit_name = UNITS[units], units
    else:
        scale, unit_name = float(units), f"{float(units):g} m/unit"
    for d in _descendants(motion, found["neck_top"]):
        j = nodes[d]
        if (j.end_site and j.parent == found["neck_top"]) or _is_head_top(base_of(j.name)):
            length = np.linalg.norm(first[d] - first[found["neck_top"]]) * scale
            if length >= MIN_HEAD_TOP:
                head_mode, head_idx = ("end_site" if j.end_site else "joint"), d
                break
    if head_idx is not None:
        found["head"] = head_idx
    chain = ([found["clavicle"]] + _ancestors(motion, found["clavicle"]))[::-1]
    if found["root"] not in chain:
        raise InputError(src, f"the neck joint {nodes[found['clavicle']].name!r} is not "
                              f"below the hips joint {nodes[found['root']].name!r}")
    chain = chain[chain.index(found["root"]):]
    spine = [chain[0]]
    for k in chain[1:-1]:
        # Zero-length links (CMU LowerBack on Hips, Spine1 under Neck) add no shape.
        if np.linalg.norm(first[k] - first[spine[-1]]) > 1e-9 and \
                np.linalg.norm(first[k] - first[chain[-1]]) > 1e-9:
            spine.append(k)
    spine.append(chain[-1])
    tips: dict[str, int | None] = {}
    for side in ("l", "r"):
        hand = found[f"{side}_wrist"]
        desc = _descendants(motion, hand)
        dist = [np.linalg.norm(first[d] - first[hand]) for d in desc]
        tips[side] = desc[int(np.argmax(dist))] if desc and max(dist) * scale > 0.01 else None
    legs: dict[str, list[int]] = {}
    for side in ("l", "r"):
        feet = [i for i in real if side_of(nodes[i].name) == side
                and any(w in base_of(nodes[i].name) for w in ("foot", "ankle"))]
        feet = [f for f in feet if not any(a in feet for a in _ancestors(motion, f))]
        if not feet:
            continue
        knee = _first_moved_ancestor(motion, feet[0], first)
        hip = _first_moved_ancestor(motion, knee, first) if knee is not None else None
        if hip is not None:
            legs[side] = [hip, knee, feet[0]]
    names = {j: nodes[i].name for j, i in found.items()}
    if head_idx is None:
        names["head"] = "(extrapolated)"
    return Roles(found, head_mode, spine, tips, legs, unit_name, scale, names)


def _neck_base(motion: Motion, necks: list[int], found: dict[str, int], head: int,
               first: np.ndarray) -> int:
    """The base of the neck among the head's neck-named ancestors (nearest the head first):
    the lowest one not below the shoulder joints on the file's first frame.  The model's
    collars run from the base of the neck (C7) down to the shoulders; a neck joint below
    the shoulders is in the thorax (CMU's Neck, 7 cm below LeftArm, under Neck1)."""
    shoulders = [found[f"{s}_shoulder"] for s in ("l", "r") if f"{s}_shoulder" in found]
    root = next((a for a in _ancestors(motion, head)[::-1]
                 if base_of(motion.joints[a].name) in ("hips", "hip", "pelvis")),
                _ancestors(motion, head)[-1])
    up = first[head] - first[root]
    if not shoulders or np.linalg.norm(up) < 1e-9:
        return necks[-1]
    up = up / np.linalg.norm(up)
    level = float(np.mean([first[s] @ up for s in shoulders]))
    for n in necks[::-1]:                  # lowest first
        if first[n] @ up >= level:
            return n
    return necks[0]


def _guess_units(found: dict[str, int], first: np.ndarray) -> tuple[float, str]:
    span = np.linalg.norm(first[found["neck_top"]] - first[found["root"]])
    for side in ("l", "r"):
        span += 0.5 * (
            np.linalg.norm(first[found[f"{side}_elbow"]] - first[found[f"{side}_shoulder"]])
            + np.linalg.norm(first[found[f"{side}_wrist"]] - first[found[f"{side}_elbow"]])
        )
    if span <= 0:
        return 1.0, "m"
    best = min(UNITS, key=lambda u: abs(np.log(span * UNITS[u] / REFERENCE_SPAN)))
    return UNITS[best], best


# BVH Y-up axes to ours, as Blender's importer does: (x, y, z) -> (x, -z, y).
AXES = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 1e-12, n, 1.0)


@dataclass
class Posed:
    """A mapped sequence in our world (metres): truth joints and what the body needs."""

    frames: np.ndarray                 # (F,) BVH frame numbers (0-based)
    fps: float
    joints: np.ndarray                 # (F,10,3) in skeleton.JOINTS order
    spine: np.ndarray                  # (F,S,3) hips .. neck base
    lateral: np.ndarray                # (F,S,3) unit, the body's left at each spine node
    head_up: np.ndarray                # (F,3) unit
    head_forward: np.ndarray           # (F,3) unit
    hand_dir: dict[str, np.ndarray]    # side -> (F,3) unit, wrist towards the fingers
    palm_normal: dict[str, np.ndarray]  # side -> (F,3) unit, across the hand's thickness
    legs: dict[str, np.ndarray]        # side -> (F,3,3) hip, knee, ankle
    transform: np.ndarray              # (4,4) file units/axes -> world metres
    roles: Roles | None = None        # None for sequences posed by our own model


def pose(motion: Motion, roles: Roles, frames: np.ndarray | None = None,
         head_top: float = HEAD_TOP) -> Posed:
    """Truth joints and body landmarks for ``frames`` (BVH frame numbers), in our world."""
    frames = np.arange(motion.n_frames) if frames is None else np.asarray(frames, dtype=np.int64)
    if frames.size == 0:
        raise InputError(motion.source, "no frames selected")
    if frames.min() < 0 or frames.max() >= motion.n_frames:
        raise InputError(motion.source, f"frames outside 0..{motion.n_frames - 1} selected")
    pos, rot = motion.world(frames)
    pos0, rot0 = motion.world(slice(0, 1))        # calibration frame: the file's first
    ix = roles.index
    # Local directions calibrated on the file's frame 0: the body's left and up in each
    # node's own frame (so the torso twists and the head nods with their joints).
    lat0 = _unit(pos0[0, ix["l_shoulder"]] - pos0[0, ix["r_shoulder"]])
    up0 = _unit(pos0[0, ix["neck_top"]] - pos0[0, ix["root"]])
    lat0 = _unit(lat0 - up0 * (lat0 @ up0))
    fwd0 = np.cross(lat0, up0)                   # f = left x up
    # Shoulders, elbows, wrists and the head in metres, file axes.
    out = np.empty((frames.size, len(sk.JOINTS), 3))
    for k, name in enumerate(sk.JOINTS):
        if name in ix:
            out[:, k] = pos[:, ix[name]]
    nt = ix["neck_top"]
    head_up_local = rot0[0, nt].T @ _unit(pos0[0, nt] - pos0[0, ix["clavicle"]])
    head_fwd_local = rot0[0, nt].T @ fwd0
    head_up = np.einsum("fab,b->fa", rot[:, nt], head_up_local)
    head_fwd = np.einsum("fab,b->fa", rot[:, nt], head_fwd_local)
    if "head" not in ix:
        out[:, sk.JOINTS.index("head")] = pos[:, nt] + head_up * (head_top / roles.scale)
    lateral = np.stack(
        [np.einsum("fab,b->fa", rot[:, s], rot0[0, s].T @ lat0) for s in roles.spine], axis=1
    )
    hand_dir, palm = {}, {}
    for side in ("l", "r"):
        w, e = ix[f"{side}_wrist"], ix[f"{side}_elbow"]
        tip = roles.hand_tip[side]
        d = pos[:, tip] - pos[:, w] if tip is not None else pos[:, w] - pos[:, e]
        hand_dir[side] = _unit(d)
        # Palm normal at frame 0: up if the forearm is level (T-pose), else the body's left
        # (arms hanging, palms towards the thighs).
        fore0 = _unit(pos0[0, w] - pos0[0, e])
        n0 = up0 if abs(fore0 @ up0) < 0.5 else lat0
        pn = np.einsum("fab,b->fa", rot[:, w], rot0[0, w].T @ n0)
        pn = pn - hand_dir[side] * np.sum(pn * hand_dir[side], axis=1, keepdims=True)
        palm[side] = _unit(pn)
    # World transform from the first selected frame: axes, scale, facing, origin.
    s = roles.scale
    ax = AXES * s
    left = ax @ (pos[0, ix["l_shoulder"]] - pos[0, ix["r_shoulder"]])
    yaw = np.arctan2(left[1], left[0])            # turn the shoulders onto +X
    c, sn = np.cos(-yaw), np.sin(-yaw)
    rz = np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]])
    lin = rz @ ax
    origin = lin @ pos[0, ix["root"]]
    mat = np.eye(4)
    mat[:3, :3] = lin
    mat[:3, 3] = -origin

    def pts(p: np.ndarray) -> np.ndarray:
        return p @ lin.T - origin

    def dirs(v: np.ndarray) -> np.ndarray:
        return _unit(v @ (rz @ AXES).T)

    legs = {side: pts(pos[:, idx]) for side, idx in roles.legs.items()}
    return Posed(
        frames=frames, fps=motion.fps, joints=pts(out), spine=pts(pos[:, roles.spine]),
        lateral=dirs(lateral), head_up=dirs(head_up), head_forward=dirs(head_fwd),
        hand_dir={k: dirs(v) for k, v in hand_dir.items()},
        palm_normal={k: dirs(v) for k, v in palm.items()}, legs=legs, transform=mat,
        roles=roles,
    )


def limb_lengths(joints: np.ndarray) -> dict[str, float]:
    """Mean length of each limb (named by child joint) over frames, metres."""
    out = {}
    for b in sk.BONES:
        a = joints[:, sk.JOINTS.index(b["head_joint"])]
        c = joints[:, sk.JOINTS.index(b["name"])]
        out[b["name"]] = float(np.mean(np.linalg.norm(c - a, axis=1)))
    return out
