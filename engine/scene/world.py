"""A take's scene, found once from a sample of its frames, then applied to every frame.

``find_scene(seq)`` reads up to ``samples`` frames spread over the take (a ``DepthSequence``
gives depth images; any other sequence of sensor-frame clouds gives points), finds the floor
(hence ``world_from_input``), the walls and table tops, and an optional empty-room recording's
per-pixel depth; a one-frame take is its own sample.  ``Scene.cut(depth=..., previous=...)`` then turns one frame into the person's
world points: background pixels and points dropped (floor band, walls, tables, empty room),
the capture volume applied, and one cluster kept (``person.pick_person``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError
from ..io.depth_images import back_project
from .background import Background, farthest_depth, find_walls, median_depth, take_background
from .floor import Floor, find_floor, transform
from .kernels import foreground_points
from .person import Cut, PersonSize, pick_person

SAMPLES = 30
POOL_PER_FRAME = 4000  # points per sampled frame pooled for the floor fit
WALL_BAND = 0.05  # metres in front of a wall that count as the wall


@dataclass
class Scene:
    """The floor/world, background and capture volume of one take."""

    floor: Floor
    background: Background
    rays: np.ndarray | None = None  # (H, W, 3) for depth input
    volume: np.ndarray | None = None  # (6,) xmin, ymin, zmin, xmax, ymax, zmax (world)
    floor_band: float = 0.05  # metres above the floor that count as floor
    size: PersonSize = PersonSize()
    notes: list[str] = field(default_factory=list)

    @property
    def world_from_input(self) -> np.ndarray:
        return self.floor.world_from_input

    @property
    def viewpoint(self) -> np.ndarray:
        """(3,) the sensor's position in the world."""
        return self.floor.viewpoint

    def to_world(self, pts: np.ndarray) -> np.ndarray:
        return transform(self.world_from_input, pts)

    def header(self) -> dict:
        """JSON-ready facts for a run's header."""
        return {"world_from_input": self.world_from_input.tolist(),
                "floor_found": self.floor.found, "sensor_height": self.floor.height,
                "walls": len(self.background.walls), "tables": len(self.background.tables),
                "notes": list(self.notes)}

    def __post_init__(self):
        self._wrays = None
        if self.rays is not None:  # per-pixel world rays: masks are tested before projecting
            m = self.world_from_input
            self._wrays = (self.rays.reshape(-1, 3) @ m[:3, :3].T.astype(np.float32))
            self._t = m[:3, 3].astype(np.float32)
            walls = self.background.walls
            self._wall_dots = np.empty((len(walls), len(self._wrays)), np.float32)
            for k, w in enumerate(walls):
                self._wall_dots[k] = self._wrays @ w.normal.astype(np.float32)
            self._wall_offs = np.array([w.normal @ self._t + w.offset for w in walls],
                                       np.float32)

    def foreground(self, *, depth: np.ndarray | None = None, points: np.ndarray | None = None
                   ) -> np.ndarray:
        """float32 (N,3) world points of one frame left after removing the background:
        from its ``depth`` image (metres) or its sensor-frame ``points``."""
        if depth is None:
            world = self.to_world(np.asarray(points, np.float32))
            keep = ~self.background.point_mask(world)
            if self.floor.found:
                keep &= world[:, 2] > self.floor_band
            return self._in_volume(world[keep])
        if self._wrays is None:
            raise ValueError("this scene was found from clouds, not depth images")
        return foreground_points(depth, self.background.depth_limit(depth), self._wrays,
                                 self._t, self.floor_band if self.floor.found else None,
                                 self._wall_dots, self._wall_offs, WALL_BAND, self.volume)

    def _in_volume(self, world: np.ndarray) -> np.ndarray:
        if self.volume is None:
            return world
        lo, hi = self.volume[:3], self.volume[3:]
        return world[np.all((world >= lo) & (world <= hi), axis=1)]

    def cut(self, *, depth: np.ndarray | None = None, points: np.ndarray | None = None,
            previous: np.ndarray | None = None) -> Cut:
        """The person of one frame (see ``person.pick_person``); ``previous`` is the last
        kept centre (or fit root) in world coordinates, or None to acquire."""
        fg = self.foreground(depth=depth, points=points)
        return pick_person(fg, previous, viewpoint=self.viewpoint, size=self.size,
                           floor=self.floor.found)


def _spread(n: int, k: int) -> list[int]:
    return sorted({int(round(x)) for x in np.linspace(0, n - 1, min(n, k))})


def _sample_depths(seq, k: int, errors: list | None = None) -> list[np.ndarray]:
    out = []
    for i in _spread(len(seq), k):
        try:
            out.append(seq.depth(i))
        except InputError as exc:  # a bad frame is reported when the run reaches it
            if errors is not None:
                errors.append(exc)
    return out


def check_volume(volume) -> np.ndarray | None:
    """(6,) float64 box or None; ``ValueError`` unless min < max on each axis."""
    if volume is None:
        return None
    v = np.asarray(volume, np.float64).reshape(-1)
    if v.shape != (6,) or not np.isfinite(v).all() or not np.all(v[:3] < v[3:]):
        raise ValueError("volume must be XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX with each min < max")
    return v


def find_scene(seq, *, samples: int = SAMPLES, room=None, volume=None, seed: int = 0
               ) -> Scene:
    """The scene of ``seq`` (a ``DepthSequence`` or a sequence of sensor-frame clouds).

    ``room``: an empty-room ``DepthSequence`` of the same camera, or None.  Raises
    ``InputError`` (naming the sequence) when no sampled frame is readable."""
    rng = np.random.default_rng(seed)
    vol = check_volume(volume)
    depth_input = hasattr(seq, "depth")
    errors: list[InputError] = []
    if depth_input:
        depths = _sample_depths(seq, samples, errors)
        clouds = [back_project(d, seq.rays) for d in depths]
    else:
        clouds = []
        for i in _spread(len(seq), samples):
            try:
                clouds.append(np.asarray(seq.read(i).points, np.float32))
            except InputError as exc:
                errors.append(exc)
    if not clouds:
        first = f" (the first: {errors[0]})" if errors else ""
        raise InputError(seq.source, "no readable frame among those sampled to find the "
                                     f"floor{first}")
    pool = np.concatenate([c[rng.integers(0, len(c), min(len(c), POOL_PER_FRAME))]
                           for c in clouds if len(c)])
    floor = find_floor(pool, seed=seed)
    notes = [] if floor.found else [floor.reason]
    if depth_input:
        roomd = None
        if room is not None:
            if room.intrinsics.width != seq.intrinsics.width or \
                    room.intrinsics.height != seq.intrinsics.height:
                raise InputError(room.source, "empty-room recording's image size differs "
                                              "from the take's")
            rd = _sample_depths(room, samples)
            if not rd:
                raise InputError(room.source, "no readable frame in the empty-room recording")
            roomd = median_depth(rd)
        bg = take_background(farthest_depth(depths), seq.rays, floor.world_from_input,
                             floor.found, room=roomd, seed=seed)
        return Scene(floor, bg, rays=seq.rays, volume=vol, notes=notes)
    bg = take_background_points(pool, floor, rng)
    return Scene(floor, bg, volume=vol, notes=notes)


def take_background_points(pool: np.ndarray, floor: Floor, rng) -> Background:
    """Walls only, for clouds without pixels."""
    world = transform(floor.world_from_input, pool)
    if floor.found:
        world = world[world[:, 2] > 0.05]
    return Background(walls=find_walls(world, rng, floor.viewpoint))
