"""BVH motion files: hierarchy, channels (any order), offsets, End Sites, motion, and FK.

A hand-written reader rather than the ``bvh`` package: that one has no forward
kinematics, splits joint names containing spaces (``Bip01 L UpperArm``) and raises bare
Python errors on a malformed file; here every problem is an ``InputError`` naming the file
and line.  The ``bvh`` package is still used by the tests as an independent parse check.

Conventions of the file (Biovision): a joint's world matrix is
``M_parent @ T(offset) @ R``, where ``R`` is the product of the rotation channels *in the
order listed* (``Zrotation Xrotation Yrotation`` gives ``Rz @ Rx @ Ry``), in degrees.
Where a joint has position channels, they replace its OFFSET on those axes (the root's
channels are absolute; Bandai-Namco files repeat the OFFSET in every joint's channels).
End Sites are kept as leaf nodes named ``<parent>/End Site`` with no channels.
Positions come out in the file's units, in the file's axes (usually Y up).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError

CHANNEL_NAMES = (
    "Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation",
)


@dataclass
class Joint:
    """One node of the hierarchy (a JOINT, the ROOT or an End Site)."""

    name: str
    parent: int                      # index into Motion.joints, -1 for the root
    offset: np.ndarray               # (3,) file units
    channels: tuple[str, ...] = ()   # e.g. ("Zrotation", "Xrotation", "Yrotation")
    end_site: bool = False
    children: list[int] = field(default_factory=list)
    first_channel: int = 0           # column of its first channel in Motion.data


@dataclass
class Motion:
    """A parsed BVH file: joints in file order (parents first) and the motion table."""

    joints: list[Joint]
    data: np.ndarray                 # (F, n_channels) float64, as in the file
    frame_time: float                # seconds per frame
    source: str = "bvh"

    @property
    def n_frames(self) -> int:
        return int(self.data.shape[0])

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    @property
    def names(self) -> list[str]:
        return [j.name for j in self.joints]

    def index(self, name: str) -> int:
        for i, j in enumerate(self.joints):
            if j.name == name:
                return i
        raise KeyError(name)

    def world(
        self, frames: np.ndarray | slice | None = None, *, rest: bool = False
    ) -> tuple[np.ndarray, np.ndarray]:
        """World positions (F,J,3) and rotations (F,J,3,3) of every node, file units/axes.

        ``rest=True`` gives the hierarchy's rest pose (offsets only, no channels) as F=1.
        """
        if rest:
            data = np.zeros((1, self.data.shape[1]))
        else:
            data = self.data if frames is None else self.data[frames]
            data = np.atleast_2d(data)
        n = data.shape[0]
        nj = len(self.joints)
        pos = np.empty((n, nj, 3))
        rot = np.empty((n, nj, 3, 3))
        for i, j in enumerate(self.joints):
            trans = np.broadcast_to(j.offset, (n, 3)).copy()
            local = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
            if not rest:
                for k, ch in enumerate(j.channels):
                    col = data[:, j.first_channel + k]
                    axis = "XYZ".index(ch[0])
                    if ch.endswith("position"):
                        trans[:, axis] = col
                    else:
                        local = local @ _axis_rotation(np.deg2rad(col), axis)
            if j.parent < 0:
                pos[:, i] = trans
                rot[:, i] = local
            else:
                pr = rot[:, j.parent]
                pos[:, i] = pos[:, j.parent] + np.einsum("fab,fb->fa", pr, trans)
                rot[:, i] = pr @ local
        return pos, rot


def _axis_rotation(angle: np.ndarray, axis: int) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    out = np.zeros(angle.shape + (3, 3))
    i, k = [(1, 2), (2, 0), (0, 1)][axis]
    out[:, axis, axis] = 1.0
    out[:, i, i] = c
    out[:, k, k] = c
    out[:, i, k] = -s
    out[:, k, i] = s
    return out


class _Tokens:
    """Whitespace tokens with their line numbers, for error messages."""

    def __init__(self, lines: list[str], source: str):
        self.items: list[tuple[str, int]] = []
        for no, line in enumerate(lines, start=1):
            for tok in line.split():
                self.items.append((tok, no))
        self.pos = 0
        self.source = source

    def peek(self) -> str | None:
        return self.items[self.pos][0] if self.pos < len(self.items) else None

    def line(self) -> int:
        if self.pos < len(self.items):
            return self.items[self.pos][1]
        return self.items[-1][1] if self.items else 0

    def next(self, what: str) -> str:
        if self.pos >= len(self.items):
            raise InputError(self.source, f"unexpected end of HIERARCHY, expected {what}")
        tok = self.items[self.pos][0]
        self.pos += 1
        return tok

    def expect(self, word: str) -> None:
        line = self.line()
        tok = self.next(repr(word))
        if tok != word:
            raise InputError(self.source, f"line {line}: expected {word!r}, found {tok!r}")

    def number(self, what: str) -> float:
        line = self.line()
        tok = self.next(what)
        try:
            val = float(tok)
        except ValueError:
            raise InputError(self.source, f"line {line}: {what} {tok!r} is not a number") from None
        if not np.isfinite(val):
            raise InputError(self.source, f"line {line}: {what} is not finite")
        return val


def _parse_joint(tok: _Tokens, joints: list[Joint], parent: int, n_channels: int) -> int:
    """Parse one JOINT/ROOT body (after its keyword); returns the running channel count."""
    line = tok.line()
    words = []
    while tok.peek() not in ("{", None):
        words.append(tok.next("a joint name"))
    if not words:
        raise InputError(tok.source, f"line {line}: joint without a name")
    name = " ".join(words)
    tok.expect("{")
    tok.expect("OFFSET")
    offset = np.array([tok.number("OFFSET value") for _ in range(3)])
    channels: tuple[str, ...] = ()
    if tok.peek() == "CHANNELS":
        tok.next("CHANNELS")
        cline = tok.line()
        count = tok.number("channel count")
        if count != int(count) or not 0 <= count <= 6:
            raise InputError(tok.source, f"line {cline}: joint {name!r} has {count} channels")
        channels = tuple(tok.next("a channel name") for _ in range(int(count)))
        for ch in channels:
            if ch not in CHANNEL_NAMES:
                raise InputError(
                    tok.source, f"line {cline}: joint {name!r}: unknown channel {ch!r}"
                )
        if len(set(channels)) != len(channels):
            raise InputError(tok.source, f"line {cline}: joint {name!r} repeats a channel")
    index = len(joints)
    joints.append(Joint(name, parent, offset, channels, first_channel=n_channels))
    if parent >= 0:
        joints[parent].children.append(index)
    n_channels += len(channels)
    while True:
        line = tok.line()
        word = tok.next("JOINT, End Site or '}'")
        if word == "}":
            return n_channels
        if word == "JOINT":
            n_channels = _parse_joint(tok, joints, index, n_channels)
        elif word == "End":
            tok.expect("Site")
            tok.expect("{")
            tok.expect("OFFSET")
            end_off = np.array([tok.number("End Site OFFSET value") for _ in range(3)])
            tok.expect("}")
            joints.append(
                Joint(f"{name}/End Site", index, end_off, (), end_site=True,
                      first_channel=n_channels)
            )
            joints[index].children.append(len(joints) - 1)
        else:
            raise InputError(
                tok.source, f"line {line}: expected JOINT, End Site or '}}', found {word!r}"
            )


def parse(text: str, source: str = "bvh") -> Motion:
    """Parse BVH text; ``source`` names it in error messages."""
    lines = text.splitlines()
    motion_line = None
    for no, line in enumerate(lines):
        if line.strip() == "MOTION":
            motion_line = no
            break
    if motion_line is None:
        raise InputError(source, "no MOTION section (not a BVH file?)")
    tok = _Tokens(lines[:motion_line], source)
    tok.expect("HIERARCHY")
    tok.expect("ROOT")
    joints: list[Joint] = []
    n_channels = _parse_joint(tok, joints, -1, 0)
    if tok.peek() is not None:
        raise InputError(
            source, f"line {tok.line()}: only one ROOT is supported, found {tok.peek()!r}"
        )
    # MOTION header: "Frames: N" and "Frame Time: t".
    header = {}
    body_start = motion_line + 1
    for no in range(motion_line + 1, min(motion_line + 6, len(lines))):
        key, _, val = lines[no].partition(":")
        key = key.strip().lower()
        if key in ("frames", "frame time"):
            header[key] = (val.strip(), no + 1)
            body_start = no + 1
        if len(header) == 2:
            break
    for key in ("frames", "frame time"):
        if key not in header:
            raise InputError(source, f"MOTION section lacks the '{key.title()}:' line")
    try:
        n_frames = int(header["frames"][0])
        frame_time = float(header["frame time"][0])
    except ValueError:
        raise InputError(source, "MOTION header: bad 'Frames:' or 'Frame Time:' value") from None
    if n_frames < 1:
        raise InputError(source, f"MOTION declares {n_frames} frames")
    if not (np.isfinite(frame_time) and frame_time > 0):
        raise InputError(source, f"MOTION 'Frame Time:' {frame_time} is not a positive time")
    rows = [ln for ln in lines[body_start:] if ln.strip()]
    if len(rows) != n_frames:  # either way the file is not what its header says
        raise InputError(
            source, f"MOTION declares {n_frames} frames but has {len(rows)} data lines"
        )
    data = np.empty((n_frames, n_channels))
    for f in range(n_frames):
        vals = rows[f].split()
        if len(vals) != n_channels:
            raise InputError(
                source, f"has {len(vals)} values where the hierarchy has {n_channels} channels",
                frame=f,
            )
        try:
            data[f] = [float(v) for v in vals]
        except ValueError:
            raise InputError(source, "a motion value is not a number", frame=f) from None
    if not np.all(np.isfinite(data)):
        bad = int(np.nonzero(~np.all(np.isfinite(data), axis=1))[0][0])
        raise InputError(source, "a motion value is not finite", frame=bad)
    return Motion(joints, data, frame_time, source)


def load(path: str | Path) -> Motion:
    """Read and parse a BVH file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        raise InputError(str(path), "no such file") from None
    except OSError as exc:
        raise InputError(str(path), f"cannot read: {exc}") from None
    return parse(text, str(path))
