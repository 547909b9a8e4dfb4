"""A synthetic room around a take, a tilted depth camera in it, and its depth images.

World: the posed BVH world (``roles.pose``: metres, Z up, the subject facing -Y) moved up
so the floor is the plane z = 0.  The room is axis-aligned boxes: the floor, a back wall
behind the subject, one or two side walls, a cabinet against the back wall and, on
request, a desk between the subject and the camera (a top 0.72-0.78 m high, four legs,
a modesty panel on the camera's side) that hides the legs and sometimes the hands.

The camera is an OpenCV pinhole (x right, y down, z forward; ITOP intrinsics by default)
with no roll, 1.0-1.6 m high, 2-3 m from the take, pitched down 10-25 deg and placed so
the whole upper body stays in view (higher or pitched less when it must be).  Pixel
(u, v) sees along ((u - cx) / fx, (v - cy) / fy, 1).  Everything random comes from
``seed`` in a fixed order, so the desk switch changes nothing else.

Depth images are camera z in metres, ``inf`` where nothing is hit; ``noisy`` adds
Kinect-like faults: axial noise growing with range (``synth.sigma``), lost pixels at
depth edges and a few lost at random.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .synth import Sensor, sigma

# Surface labels of a rendered pixel.
NONE, UPPER, LEGS, FLOOR, WALL, CABINET, DESK = range(7)
LABELS = ("none", "upper body", "legs", "floor", "wall", "cabinet", "desk")
WALL_HEIGHT = 2.6


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics and the pose (``rotation`` rows = camera axes in world)."""

    position: np.ndarray           # (3,) world
    rotation: np.ndarray           # (3,3) rows: right, down, forward
    width: int = 320
    height: int = 240
    fx: float = 285.7143
    fy: float = 285.7143
    cx: float = 160.0
    cy: float = 120.0

    def world_from_camera(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = self.rotation.T
        m[:3, 3] = self.position
        return m

    def to_camera(self, pts: np.ndarray) -> np.ndarray:
        return (np.asarray(pts) - self.position) @ self.rotation.T

    def sensor(self) -> Sensor:
        """The same camera for ``synth.render``: half a pixel on, so samples round to pixels."""
        return Sensor(tuple(self.position), tuple(self.position + self.rotation[2]),
                      self.width, self.height, self.fx, self.fy, self.cx + 0.5, self.cy + 0.5)

    def rays(self) -> np.ndarray:
        """(H*W,3) camera-frame rays with z = 1, row-major."""
        v, u = np.mgrid[0:self.height, 0:self.width]
        return np.stack([(u.ravel() - self.cx) / self.fx, (v.ravel() - self.cy) / self.fy,
                         np.ones(u.size)], axis=1)

    def intrinsics(self) -> dict:
        return {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy,
                "cx": self.cx, "cy": self.cy}


@dataclass
class Room:
    """Boxes (K,2,3) lo/hi corners in world metres, each with a surface label."""

    boxes: np.ndarray
    labels: np.ndarray
    camera: Camera
    layout: dict = field(default_factory=dict)   # the drawn numbers, for the settings


@dataclass(frozen=True)
class Noise:
    """Kinect-like faults of a depth image; all 0 renders it clean."""

    depth: float = 1.0       # multiplier on the Kinect sigma(z)
    edge: float = 0.5        # probability that a pixel at a depth edge is lost
    dropout: float = 0.005   # probability that any pixel is lost
    step: float = 0.02       # 1/m: second difference of 1/z that makes an edge

    @classmethod
    def clean(cls) -> Noise:
        return cls(depth=0.0, edge=0.0, dropout=0.0)


def _look(position: np.ndarray, azimuth: float, pitch: float) -> np.ndarray:
    """Rotation of a roll-free camera looking along ``azimuth`` (rad, from +Y), pitched down."""
    fwd = np.array([np.sin(azimuth) * np.cos(pitch), np.cos(azimuth) * np.cos(pitch),
                    -np.sin(pitch)])
    return Sensor(tuple(position), tuple(position + fwd)).rotation()


def _box(x0, x1, y0, y1, z0, z1) -> list:
    return [[min(x0, x1), min(y0, y1), min(z0, z1)], [max(x0, x1), max(y0, y1), max(z0, z1)]]


def layout(points: np.ndarray, core: np.ndarray, head_top: float, *, seed: int = 0,
           desk: bool = False, intrinsics: dict | None = None) -> Room:
    """A room and camera for a take whose body lies within ``points`` (N,3 world, floor z=0).

    ``core`` (M,3): trunk and leg joints over the take (the desk stays in front of them);
    ``head_top``: the highest point that must stay in view.
    """
    rng = np.random.default_rng([int(seed), 7001])
    draw = {"distance": rng.uniform(2.2, 3.0), "height": rng.uniform(1.0, 1.6),
            "pitch": rng.uniform(10.0, 25.0), "azimuth": rng.uniform(-25.0, 25.0),
            "walls": int(rng.integers(2, 4)), "side": int(rng.integers(0, 2)),
            "back_gap": rng.uniform(0.4, 1.0), "side_gap": rng.uniform(0.5, 1.2, 2),
            "cab_width": rng.uniform(0.5, 0.9), "cab_depth": rng.uniform(0.35, 0.5),
            "cab_height": rng.uniform(0.8, 1.9), "desk_height": rng.uniform(0.72, 0.78),
            "desk_depth": rng.uniform(0.6, 0.8), "desk_width": rng.uniform(1.2, 1.6),
            "desk_gap": rng.uniform(0.12, 0.25)}
    cam = Camera(np.zeros(3), np.eye(3), **(intrinsics or {}))
    lo, hi = points.min(axis=0) - 0.25, points.max(axis=0) + 0.25
    centre = 0.5 * (lo[:2] + hi[:2])
    half = 0.5 * (hi[:2] - lo[:2])
    az = np.deg2rad(draw["azimuth"])
    # The camera stands at azimuth az on the subject's front side (-Y), looking back at them.
    toward = -np.array([np.sin(az), np.cos(az)])            # from the take to the camera
    fov_h = np.arctan(min(cam.cx, cam.width - cam.cx) / cam.fx)
    fov_v = np.arctan(min(cam.cy, cam.height - cam.cy) / cam.fy)
    reach = float(half @ np.abs(toward)[::-1])      # half-extent across the view
    depth_half = float(half @ np.abs(toward))       # half-extent along it
    distance = max(draw["distance"] + depth_half,
                   reach / np.tan(fov_h - np.deg2rad(4.0)) + depth_half, 1.2 + depth_half)
    near = distance - depth_half
    pitch = np.deg2rad(draw["pitch"])
    margin = np.deg2rad(1.5)
    height = max(draw["height"], head_top - near * np.tan(fov_v - pitch - margin))
    if height > 1.6:       # cannot see the head from 1.6 m at this pitch: pitch less
        height = max(draw["height"], 1.6)
        pitch = max(np.deg2rad(5.0), fov_v - margin - np.arctan((head_top - height) / near))
    pos = np.array([*(centre + distance * toward), height])
    cam = Camera(pos, _look(pos, np.arctan2(-toward[0], -toward[1]), pitch),
                 **(intrinsics or {}))
    boxes, labels = [], []

    def add(label, *b):
        boxes.append(_box(*b))
        labels.append(label)

    big = 8.0
    add(FLOOR, centre[0] - big, centre[0] + big, centre[1] - big, centre[1] + big, -0.05, 0.0)
    back = hi[1] + draw["back_gap"]
    left = min(lo[0] - draw["side_gap"][0], pos[0] - 0.5)
    right = max(hi[0] + draw["side_gap"][1], pos[0] + 0.5)
    front = pos[1] - 1.0
    add(WALL, left - 0.1, right + 0.1, back, back + 0.1, 0.0, WALL_HEIGHT)
    sides = (0, 1) if draw["walls"] == 3 else (draw["side"],)
    for s in sides:
        x = left if s == 0 else right
        add(WALL, x - 0.1 if s == 0 else x, x if s == 0 else x + 0.1, front, back, 0.0,
            WALL_HEIGHT)
    # The cabinet against the back wall, beside the take on the drawn side.
    if draw["side"] == 0:
        x1 = lo[0] - 0.1
        x0 = max(left, x1 - draw["cab_width"])
    else:
        x0 = hi[0] + 0.1
        x1 = min(right, x0 + draw["cab_width"])
    if x1 - x0 > 0.2:
        add(CABINET, x0, x1, back - draw["cab_depth"], back, 0.0, draw["cab_height"])
    if desk:
        edge = core[:, 1].min() - draw["desk_gap"]         # the side nearer the subject
        far = edge - draw["desk_depth"]                    # the camera's side
        # Centred on the line from the subject to the camera.
        mid = 0.5 * (core.min(axis=0) + core.max(axis=0))
        ctr = mid[0] + (0.5 * (edge + far) - mid[1]) * toward[0] / toward[1]
        top = draw["desk_height"]
        wx = 0.5 * draw["desk_width"]
        add(DESK, ctr - wx, ctr + wx, far, edge, top - 0.03, top)
        for sx in (-1, 1):
            for y in (far, edge - 0.05):
                x = ctr + sx * (wx - 0.05)
                add(DESK, x - 0.025, x + 0.025, y, y + 0.05, 0.0, top - 0.03)
        add(DESK, ctr - wx + 0.05, ctr + wx - 0.05, far + 0.02, far + 0.04, 0.3, top - 0.03)
    draw.update(distance=float(distance), height=float(height),
                pitch=float(np.rad2deg(pitch)), desk=bool(desk))
    return Room(np.array(boxes, dtype=np.float64), np.array(labels, dtype=np.int8), cam,
                {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in draw.items()})


def cast(room: Room, max_depth: float = 6.0) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast the room's boxes: (H,W) camera z (inf: no hit) and (H,W) labels."""
    cam = room.camera
    d = cam.rays() @ cam.rotation                      # world directions with camera z = 1
    d = np.where(np.abs(d) < 1e-12, 1e-12, d)
    inv = 1.0 / d
    best = np.full(d.shape[0], np.inf)
    label = np.zeros(d.shape[0], dtype=np.int8)
    for (lo, hi), lab in zip(room.boxes, room.labels):
        t1 = (lo - cam.position) * inv
        t2 = (hi - cam.position) * inv
        tn = np.minimum(t1, t2).max(axis=1)
        tf = np.maximum(t1, t2).min(axis=1)
        hit = (tn <= tf) & (tn > 0) & (tn < best)
        best[hit] = tn[hit]
        label[hit] = lab
    far = best > max_depth
    best[far], label[far] = np.inf, NONE
    return best.reshape(cam.height, cam.width), label.reshape(cam.height, cam.width)


def noisy(image: np.ndarray, noise: Noise, rng: np.random.Generator) -> np.ndarray:
    """``image`` (H,W camera z, inf = empty) with the faults of ``noise`` (lost = inf)."""
    out = image.copy()
    ok = np.isfinite(out)
    if noise.edge > 0:
        # 1/z is affine in (u, v) over a plane, so its second difference is ~0 on any
        # plane, however slanted, and large at a step between surfaces (or to no return).
        inv = np.pad(1.0 / out, 1, mode="edge")
        h, w = out.shape
        mid = inv[1:-1, 1:-1]
        edge = (np.abs(inv[1:-1, :-2] - 2 * mid + inv[1:-1, 2:]) > noise.step) | \
            (np.abs(inv[:-2, 1:-1] - 2 * mid + inv[2:, 1:-1]) > noise.step)
        out[edge & ok & (rng.random(out.shape) < noise.edge)] = np.inf
    if noise.dropout > 0:
        out[rng.random(out.shape) < noise.dropout] = np.inf
    if noise.depth > 0:
        ok = np.isfinite(out)
        out[ok] += rng.standard_normal(int(ok.sum())) * sigma(out[ok], noise.depth)
    return out
