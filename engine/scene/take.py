"""A take seen in its scene's world: each frame cut to the person, legs trimmed.

``PersonTake(seq, scene)`` wraps a sensor-frame sequence (a ``DepthSequence`` or any
``engine.io`` sequence of camera-frame clouds) and reads like an ``engine.io.Sequence``:
``read(i)`` returns a ``Frame`` of float32 world points (Z up, floor at z = 0) holding only
the person above the hips, with ``kept`` = the person's points before the leg cut; a frame
with nobody in view raises ``InputError`` (the run loop writes it as a ``skip``).  The
person is the cluster that held the previous frame's fit (``observe_fit``), or the last
kept cluster, or, at the start or once lost, the one nearest the sensor's axis.
"""

from __future__ import annotations

import numpy as np

from .. import skeleton as sk
from ..errors import InputError
from ..io.checks import validate_points
from ..io.sequence import Frame, Frames
from .person import drop_legs
from .world import Scene

ROOT = sk.JOINTS.index("root")
L_SHOULDER, R_SHOULDER = sk.JOINTS.index("l_shoulder"), sk.JOINTS.index("r_shoulder")
IDENTITY = np.eye(4)


class PersonTake(Frames):
    """``seq`` as the fitter sees it once ``scene`` has cut each frame to the person."""

    def __init__(self, seq, scene: Scene, *, legs: str = "cut"):
        self.seq, self.scene = seq, scene
        self.source = seq.source
        self.frames = seq.frames
        self.fps = seq.fps
        self.scale = 1.0  # points are in metres once in the world
        self.kind = getattr(seq, "kind", "file")
        self.viewpoints = np.asarray(scene.viewpoint, np.float64).reshape(1, 3)
        self.legs = legs
        self._previous: np.ndarray | None = None  # the person's centre, world
        self._root: np.ndarray | None = None  # the last fit's root (3,), world
        self._lateral: np.ndarray | None = None  # its right-to-left shoulder direction

    def __repr__(self) -> str:
        return f"PersonTake({self.seq!r})"

    def source_of(self, index: int) -> str:
        return self.seq.source_of(index)

    def observe_fit(self, joints: np.ndarray) -> None:
        """The fitted joints (J,3) of the frame just read: the next cut keeps the cluster
        that holds them, and the legs are cut below this root."""
        j = np.asarray(joints, np.float64)
        self._previous = j.mean(axis=0)
        self._root = j[ROOT].copy()
        self._lateral = j[L_SHOULDER] - j[R_SHOULDER]

    def lost(self) -> None:
        """The fit of the last frame was not kept: search the person afresh."""
        self._previous, self._root, self._lateral = None, None, None

    def load(self, index: int) -> dict:
        """Frame ``index``'s raw data (its depth image, or its sensor-frame points): the
        part of a read that keeps no state, so a reader thread may run it ahead."""
        if hasattr(self.seq, "depth"):
            return {"depth": self.seq.depth(index)}
        return {"points": self.seq.read(index).points}

    def finish(self, index: int, data: dict) -> Frame:
        """Frame ``index`` cut from ``load``'s ``data`` with what the last fit left."""
        index = int(index) % len(self.frames)
        number = int(self.frames[index])
        src = self.source_of(index)
        cut = self.scene.cut(previous=self._previous, **data)
        if cut.points is None and self._previous is not None:
            self.lost()  # the person moved out of reach of the last fit: acquire again
            cut = self.scene.cut(previous=None, **data)
        if cut.points is None:
            self.lost()
            raise InputError(src, cut.reason or "nobody in view", frame=number)
        if self._previous is None:  # no fit yet: follow the kept cluster
            self._previous = cut.centre
        pts = cut.points
        if self.legs == "cut":
            pts = drop_legs(pts, root=self._root, lateral=self._lateral)
        points, notes = validate_points(pts, src, number, 1.0)
        return Frame(index=index, number=number, points=points, notes=notes, kept=int(cut.kept))

    def read(self, index: int) -> Frame:
        index = self.position(index)
        return self.finish(index, self.load(index))


def open_take(path: str, *, sensor_frame: bool = False, background: str | None = None,
              volume=None, scale: float = 1.0, seed: int = 0):
    """The input at ``path`` in the world the fitter works in, and the header's facts.

    A depth folder (``intrinsics.json`` beside the frames), or any cloud input with
    ``sensor_frame``, is in the camera's frame: its scene is found once (floor, hence Z up;
    walls, tables, the optional empty-room ``background`` recording; the capture
    ``volume`` in world metres) and every frame is cut to the person.  Any other input is
    taken as a Z-up world already.  Returns ``(seq, facts)``; ``facts`` holds
    ``world_from_input`` (4x4 nested lists) and, for a scene, ``scene``.
    """
    from .. import io
    from ..io import depth_images
    from .world import check_volume, find_scene

    depth = depth_images.is_depth_folder(path)
    if not (depth or sensor_frame):
        if background is not None or volume is not None:
            raise InputError(path, "--background and --volume need camera-frame input "
                                   "(a depth folder, or --sensor-frame)")
        return io.open_sequence(path, scale=scale), {"world_from_input": IDENTITY.tolist()}
    seq = depth_images.open_depth_folder(path) if depth else io.open_sequence(path, scale=scale)
    room = None
    if background is not None:
        if not depth_images.is_depth_folder(background):
            raise InputError(background, "the empty-room recording must be a depth folder "
                                         "(frames with intrinsics.json)")
        room = depth_images.open_depth_folder(background)
    try:
        volume = check_volume(volume)
    except ValueError as exc:
        raise InputError("--volume", str(exc)) from None
    scene = find_scene(seq, room=room, volume=volume, seed=seed)
    facts = scene.header()
    return PersonTake(seq, scene), {"world_from_input": facts.pop("world_from_input"),
                                    "scene": facts}
