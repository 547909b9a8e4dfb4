"""Overlay of the scene cut on a single real depth frame.

``inspect_scene.py FRAME CONFIG OUT.png [--no-floor]``; ``--no-floor`` ignores the floor found
(the sensor's own axes), to see the fallback that splits a person from what they stand on.

Reads an ITOP ``.npy`` or Panoptic ``.mat`` frame with its config's intrinsics, finds the
scene from that frame alone, cuts the person and writes a PNG: the depth image in grey, the
kept points in colour, the floor pixels in blue.  Prints the cut's summary and timing.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from engine.io.depth import read_depth, read_intrinsics
from engine.io.depth_images import Intrinsics
from engine.scene import Floor, Scene, find_scene, sensor_axes
from engine.scene.background import take_background


class OneFrame:
    """A one-frame DepthSequence-like take."""

    def __init__(self, depth: np.ndarray, k: np.ndarray, source: str):
        h, w = depth.shape
        self.intrinsics = Intrinsics(w, h, k[0, 0], k[1, 1], k[0, 2], k[1, 2], 1.0)
        self.rays = self.intrinsics.rays()
        self.source = source
        self.frames = np.zeros(1, np.int64)
        self._d = depth.astype(np.float32)

    def __len__(self):
        return 1

    def depth(self, i):
        return self._d


def main(frame: str, config: str, out: str, no_floor: bool = False) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    depth = read_depth(frame).astype(np.float32)
    take = OneFrame(depth, read_intrinsics(config), frame)
    t0 = time.perf_counter()
    scene = find_scene(take)
    if no_floor:
        floor = Floor(False, sensor_axes(), reason="ignored (--no-floor)")
        scene = Scene(floor, take_background(depth, take.rays, floor.world_from_input, False),
                      rays=take.rays)
    t1 = time.perf_counter()
    cut = scene.cut(depth=depth)
    reps = 20
    t2 = time.perf_counter()
    for _ in range(reps):
        scene.cut(depth=depth)
    t3 = time.perf_counter()
    print(f"{frame}: scene {1e3 * (t1 - t0):.0f} ms, cut {1e3 * (t3 - t2) / reps:.1f} ms;",
          scene.header(), "kept", cut.kept, "fg", cut.foreground, cut.reason)
    fig, ax = plt.subplots(figsize=(8, 6.5))
    ax.imshow(np.where(depth > 0, depth, np.nan), cmap="gray_r")
    m = scene.world_from_input
    rays = take.rays.reshape(-1, 3)
    world = (rays * depth.reshape(-1, 1)) @ m[:3, :3].T + m[:3, 3]
    h, w = depth.shape
    if scene.floor.found:
        fl = (depth.reshape(-1) > 0) & (world[:, 2] < scene.floor_band)
        v, u = np.divmod(np.flatnonzero(fl), w)
        ax.scatter(u, v, s=1, c="tab:blue", alpha=0.3, lw=0)
    if cut.points is not None:
        inv = np.linalg.inv(m)
        cam = cut.points @ inv[:3, :3].T + inv[:3, 3]
        u = cam[:, 0] / cam[:, 2] * take.intrinsics.fx + take.intrinsics.cx
        v = cam[:, 1] / cam[:, 2] * abs(take.intrinsics.fy) + take.intrinsics.cy
        ax.scatter(u, v, s=1, c=cut.points[:, 2], cmap="autumn", lw=0)
        inside = np.mean((v >= 55) & (u >= 120) & (u <= 270))
        print(f"  kept rows {v.min():.0f}..{v.max():.0f} cols {u.min():.0f}..{u.max():.0f}; "
              f"share in ITOP person box {inside:.2f}")
    ax.set_title(f"{frame.rsplit('/', 1)[-1]}: kept {cut.kept} "
                 f"floor={scene.floor.found} {cut.reason or ''}", fontsize=8)
    fig.savefig(out, dpi=90)


if __name__ == "__main__":
    main(*sys.argv[1:4], no_floor="--no-floor" in sys.argv[4:])
