"""An independent BVH reader and forward kinematics, for checking exports.

Shares nothing with Blender's exporter (or importer): a tokenizer over the text, the
hierarchy as a list of joints, and FK with numpy, following the common reading of the
format:

* a joint's local transform is ``T(offset) @ R`` where the rotation channels compose in
  the order they are listed (``Zrotation Xrotation Yrotation`` -> ``Rz @ Rx @ Ry``);
* position channels, where a joint has them, give its position in the parent's frame
  and replace the OFFSET (so the root's channels are absolute, which is how Blender's
  exporter writes them and its importer reads them);
* an End Site is a fixed OFFSET in its joint's frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class Joint:
    name: str
    parent: int  # index into BVH.joints, -1 for the root
    offset: np.ndarray
    channels: list[str]
    end_site: np.ndarray | None = None
    first_channel: int = 0


@dataclass
class BVH:
    joints: list[Joint] = field(default_factory=list)
    frame_time: float = 0.0
    motion: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))

    def index(self, name: str) -> int:
        for i, j in enumerate(self.joints):
            if j.name == name:
                return i
        raise KeyError(name)


def parse(path: str | Path) -> BVH:
    tokens = Path(path).read_text(encoding="utf-8").split()
    pos = 0

    def take() -> str:
        nonlocal pos
        tok = tokens[pos]
        pos += 1
        return tok

    def expect(word: str) -> None:
        tok = take()
        if tok != word:
            raise ValueError(f"BVH: expected {word!r}, got {tok!r} at token {pos}")

    out = BVH()
    n_channels = 0
    expect("HIERARCHY")
    stack: list[int] = []
    last = -1
    while True:
        tok = take()
        if tok in ("ROOT", "JOINT"):
            name = take()
            expect("{")
            expect("OFFSET")
            offset = np.array([float(take()) for _ in range(3)])
            expect("CHANNELS")
            k = int(take())
            chans = [take() for _ in range(k)]
            parent = stack[-1] if stack else -1
            out.joints.append(Joint(name, parent, offset, chans, first_channel=n_channels))
            n_channels += k
            last = len(out.joints) - 1
            stack.append(last)
        elif tok == "End":
            expect("Site")
            expect("{")
            expect("OFFSET")
            out.joints[stack[-1]].end_site = np.array([float(take()) for _ in range(3)])
            expect("}")
        elif tok == "}":
            stack.pop()
        elif tok == "MOTION":
            break
        else:
            raise ValueError(f"BVH: unexpected {tok!r} in the hierarchy")
    expect("Frames:")
    n_frames = int(take())
    expect("Frame")
    expect("Time:")
    out.frame_time = float(take())
    values = np.array([float(t) for t in tokens[pos:]])
    if values.size != n_frames * n_channels:
        raise ValueError(f"BVH: {values.size} motion values, expected {n_frames} x {n_channels}")
    out.motion = values.reshape(n_frames, n_channels)
    return out


def _rot(axis: str, deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    if axis == "X":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "Y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def forward_kinematics(bvh: BVH, frame: int) -> tuple[dict, dict]:
    """World heads {joint: (3,)} and End Site positions {joint: (3,)} at ``frame``."""
    row = bvh.motion[frame]
    world: list[np.ndarray] = []
    heads, ends = {}, {}
    for j in bvh.joints:
        rot = np.eye(3)
        trans = j.offset.copy()
        vals = row[j.first_channel : j.first_channel + len(j.channels)]
        pos_seen = {}
        for name, v in zip(j.channels, vals):
            if name.endswith("position"):
                pos_seen[name[0]] = v
            else:
                rot = rot @ _rot(name[0], v)
        if pos_seen:
            trans = np.array([pos_seen.get(a, 0.0) for a in "XYZ"])
        local = np.eye(4)
        local[:3, :3] = rot
        local[:3, 3] = trans
        m = local if j.parent < 0 else world[j.parent] @ local
        world.append(m)
        heads[j.name] = m[:3, 3].copy()
        if j.end_site is not None:
            ends[j.name] = (m @ np.r_[j.end_site, 1.0])[:3]
    return heads, ends
