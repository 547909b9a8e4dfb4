"""Room-take rendering speed: frames/s of ``engine.evaluation.room.synth_room``.

    .venv/bin/python bench/bench_room.py [BVH] [--frames 60] [--desk] [--seed 0] [--keep DIR]

Renders ``--frames`` frames of a BVH file (default: the first Bandai-Namco take in
../shared/mocap) in a room, with and without Kinect-like noise, and prints the frames/s
of the whole write (surfaces, z-buffer, ray casting, PNGs, clouds, the cut cloud) and the
points per frame.  Measured, not a timed test.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from engine.evaluation import room  # noqa: E402
from engine.evaluation.room_scene import Noise  # noqa: E402

DEFAULT = ROOT.parent / "shared" / "mocap" / "bandai_namco" / "dataset-1_bye_normal_001.bvh"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bvh", nargs="?", default=str(DEFAULT))
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--desk", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keep", metavar="DIR", help="write the takes here and keep them")
    args = ap.parse_args(argv)
    if not Path(args.bvh).exists():
        print(f"bench_room: {args.bvh}: no such file", file=sys.stderr)
        return 1
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(args.keep or tmp)
        for name, noise in (("clean", Noise.clean()), ("noisy", Noise())):
            opts = room.RoomOptions(desk=args.desk, seed=args.seed, noise=noise)
            t0 = time.perf_counter()
            info = room.synth_room(args.bvh, base / name, frames=np.arange(args.frames),
                                   opts=opts)
            dt = time.perf_counter() - t0
            print(f"{name:<6} {'desk' if args.desk else 'open'}: {info['frames']} frames in "
                  f"{dt:.2f} s = {info['frames'] / dt:.1f} frames/s, "
                  f"{info['points_mean']:.0f} points/frame, camera "
                  f"{info['camera_height']:.2f} m high, {info['pitch']:.1f} deg down, "
                  f"{info['distance']:.2f} m away")
    return 0


if __name__ == "__main__":
    sys.exit(main())
