"""``python -m engine scene INPUT --output SCENE.json [--cloud WORLD.npz]``: a take's world.

INPUT is what ``fit`` takes from a sensor: a depth folder (frames + ``intrinsics.json``),
or camera-frame clouds with ``--sensor-frame``.  The scene is found exactly as ``fit``
finds it (``engine.scene``, same ``--seed``), so both agree on the world.  SCENE.json:
``{"type": "scene", "input", "world_from_input" (4x4 row-major, camera frame -> Z-up world,
floor at z = 0), "sensor_position" (world), "scene" (floor_found, sensor_height, walls,
tables, notes), "intrinsics" (width, height, fx, fy, cx, cy; null for clouds), "frames",
"first", "last", "fps", "cloud", "stride", "unreadable"}``.  ``--cloud`` also writes every
frame's points, whole room, in that world as a packed ``.npz`` (streamed; an unreadable
frame is empty), every ``--stride``-th pixel each way (every stride**2-th point of a cloud),
for viewers that cannot decode depth images (Blender's Python has no Pillow).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from ..errors import EngineError, InputError
from ..io import save_npz
from ..io.depth_images import back_project, is_depth_folder
from .common import Parser, at_least, check_scale, parse_args
from .common import run as run_command

PROG = "python -m engine scene"


def build_parser() -> Parser:
    p = Parser(prog=PROG, description="Find a sensor take's floor and world once and write "
               "them (and optionally the whole take's clouds in that world).")
    p.add_argument("input", metavar="INPUT", help="depth folder, or clouds with --sensor-frame")
    p.add_argument("--output", "-o", required=True, metavar="SCENE.json")
    p.add_argument("--cloud", metavar="WORLD.npz", help="also write the clouds in the world")
    p.add_argument("--stride", type=int, default=1, help="keep every N-th pixel each way")
    p.add_argument("--sensor-frame", action="store_true",
                   help="the clouds are in the camera's frame (implied for a depth folder)")
    p.add_argument("--background", metavar="DEPTH_DIR",
                   help="an empty-room depth recording of the same camera")
    p.add_argument("--seed", type=int, default=0, help="random seed (use the fit's; default 0)")
    p.add_argument("--scale", type=float, default=1.0, help="coordinate scale (0.001 for mm)")
    return p


def world_clouds(take, stride: int, unreadable: list[int]):
    """Each frame's points in the world (float32 (N, 3)); an unreadable frame is empty and
    its number goes to ``unreadable``."""
    seq, scene = take.seq, take.scene
    rays = seq.rays[::stride, ::stride] if hasattr(seq, "depth") else None
    for i in range(len(seq)):
        try:
            if rays is not None:
                pts = back_project(seq.depth(i)[::stride, ::stride], rays)
            else:
                pts = np.asarray(seq.read(i).points, np.float32)[::stride * stride]
        except InputError:
            unreadable.append(int(seq.frames[i]))
            pts = np.zeros((0, 3), np.float32)
        yield scene.to_world(pts).astype(np.float32)


def describe(take, facts: dict, args, unreadable: list[int]) -> dict:
    seq = take.seq
    intr = getattr(seq, "intrinsics", None)
    return {
        "type": "scene", "input": str(Path(args.input).resolve()),
        "world_from_input": facts["world_from_input"],
        "sensor_position": [float(v) for v in take.scene.viewpoint],
        "scene": facts["scene"],
        "intrinsics": None if intr is None else {
            k: getattr(intr, k) for k in ("width", "height", "fx", "fy", "cx", "cy")},
        "frames": len(seq), "first": int(seq.frames[0]), "last": int(seq.frames[-1]),
        "fps": None if seq.fps is None else float(seq.fps),
        "cloud": None if args.cloud is None else str(Path(args.cloud).resolve()),
        "stride": args.stride, "unreadable": unreadable,
    }


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)

    def body() -> int:
        args = parse_args(build_parser(), argv)
        if isinstance(args, int):
            return args
        at_least(PROG, "--stride", args.stride)
        check_scale(PROG, args.scale)
        from ..scene.take import open_take  # scipy: loaded once the options are good

        if not (args.sensor_frame or is_depth_folder(args.input)):
            raise InputError(args.input, "not a depth folder (no intrinsics.json beside the "
                                         "frames); camera-frame clouds need --sensor-frame")
        take, facts = open_take(args.input, sensor_frame=args.sensor_frame,
                                background=args.background, scale=args.scale, seed=args.seed)
        if not len(take.seq):
            raise InputError(args.input, "the take has no frames")
        unreadable: list[int] = []
        try:
            if args.cloud is not None:
                save_npz(args.cloud, world_clouds(take, args.stride, unreadable),
                         frames=take.seq.frames, fps=take.seq.fps,
                         viewpoints=np.asarray(take.scene.viewpoint).reshape(1, 3))
            out = describe(take, facts, args, unreadable)
            Path(args.output).write_text(json.dumps(out, indent=1) + "\n", encoding="utf-8")
        except OSError as exc:
            raise EngineError(f"{exc.filename or args.output}: cannot write "
                              f"({exc.strerror or exc})") from None
        floor = "floor found" if out["scene"].get("floor_found") else "no floor found"
        print(f"scene: {out['frames']} frames, {floor}, sensor at "
              + ",".join(f"{v:.3f}" for v in out["sensor_position"])
              + (f"; {len(unreadable)} frames unreadable" if unreadable else ""))
        return 0

    return run_command(body)
