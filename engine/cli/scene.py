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
``--person PERSON.npz`` and ``--removed REMOVED.npz`` split those same points in two: the
person as the fit's cut keeps it (``PersonTake``, following the kept cluster as no fit
steers it) and the rest (room, legs, other people); SCENE.json then also holds "person",
"removed" and "person_points" (each frame's count of the person's points at full
resolution, what a fit sees).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io import save_npz
from ..io.depth_images import back_project, is_depth_folder
from .common import Parser, at_least, check_scale, command, parse_volume, writing

PROG = "python -m engine scene"


def build_parser() -> Parser:
    p = Parser(prog=PROG, description="Find a sensor take's floor and world once and write "
               "them (and optionally the whole take's clouds in that world).")
    p.add_argument("input", metavar="INPUT", help="depth folder, or clouds with --sensor-frame")
    p.add_argument("--output", "-o", required=True, metavar="SCENE.json")
    p.add_argument("--cloud", metavar="WORLD.npz", help="also write the clouds in the world")
    p.add_argument("--person", metavar="PERSON.npz",
                   help="also write the points kept as the person (same stride)")
    p.add_argument("--removed", metavar="REMOVED.npz",
                   help="also write the points the person cut removes (same stride)")
    p.add_argument("--stride", type=int, default=1, help="keep every N-th pixel each way")
    p.add_argument("--sensor-frame", action="store_true",
                   help="the clouds are in the camera's frame (implied for a depth folder)")
    p.add_argument("--background", metavar="DEPTH_DIR",
                   help="an empty-room depth recording of the same camera")
    p.add_argument("--volume", metavar="XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX",
                   help="capture volume (world metres, Z up, floor at 0) that bounds the "
                   "person search, as for fit")
    p.add_argument("--seed", type=int, default=0,
                   help="random seed, >= 0 (use the fit's; default 0)")
    p.add_argument("--scale", type=float, default=1.0, help="coordinate scale (0.001 for mm)")
    return p


SAME_POINT = 1e-4  # metres: a shown point this close to a kept point is that point


def world_clouds(take, stride: int, unreadable: list[int], person: list | None = None):
    """Each frame's points in the world (float32 (N, 3)); an unreadable frame is empty and
    its number goes to ``unreadable``.  With a ``person`` list, each frame also appends
    ``(mask, count)`` to it before its points are yielded: which of those points the
    person cut keeps (packed bits) and how many points it keeps at full resolution."""
    seq, scene = take.seq, take.scene
    rays = seq.rays[::stride, ::stride] if hasattr(seq, "depth") else None
    for i in range(len(seq)):
        try:
            data = take.load(i) if person is not None else None
            if rays is not None:
                depth = data["depth"] if data is not None else seq.depth(i)
                pts = back_project(depth[::stride, ::stride], rays)
            else:
                raw = data["points"] if data is not None else seq.read(i).points
                pts = np.asarray(raw, np.float32)[::stride * stride]
        except InputError:
            unreadable.append(int(seq.frames[i]))
            data, pts = None, np.zeros((0, 3), np.float32)
        world = scene.to_world(pts).astype(np.float32)
        if person is not None:
            person.append(_person_mask(take, i, data, world))
        yield world


def _person_mask(take, index: int, data: dict | None, world: np.ndarray):
    """(packed mask of ``world``'s points kept as the person, full-resolution count)."""
    from scipy.spatial import cKDTree  # scipy: loaded only when the person is asked for

    keep = np.zeros(len(world), bool)
    if data is None:
        return np.packbits(keep), 0
    try:
        kept = take.finish(index, data).points
    except InputError:  # nobody in view: every point is removed
        return np.packbits(keep), 0
    if len(world):
        dist, _ = cKDTree(kept).query(world, distance_upper_bound=SAME_POINT)
        keep = np.isfinite(dist)
    return np.packbits(keep), len(kept)


def _split(rooms, person: list, want: str):
    """``rooms``' points that the cut keeps (``want`` = "person") or removes."""
    for i, room in enumerate(rooms):
        keep = np.unpackbits(person[i][0], count=len(room)).astype(bool)
        yield room[keep] if want == "person" else room[~keep]


def write_clouds(take, args, unreadable: list[int]) -> list[int] | None:
    """Write the requested ``--cloud``/``--person``/``--removed`` files; the person's
    per-frame full-resolution counts when the person was asked for."""
    wanted = [(kind, path) for kind, path in (("cloud", args.cloud), ("person", args.person),
                                              ("removed", args.removed)) if path is not None]
    person = [] if args.person is not None or args.removed is not None else None
    extras = {"frames": take.seq.frames, "fps": take.seq.fps,
              "viewpoints": np.asarray(take.scene.viewpoint).reshape(1, 3)}
    for n, (kind, path) in enumerate(wanted):
        if n == 0:  # the first pass finds the person (a cut per frame) and the unreadable
            rooms = world_clouds(take, args.stride, unreadable, person)
        else:
            rooms = world_clouds(take, args.stride, [])
        with writing(f"--{kind} {path}"):
            save_npz(path, rooms if kind == "cloud" else _split(rooms, person, kind), **extras)
    return None if person is None else [int(count) for _, count in person]


def describe(take, facts: dict, args, unreadable: list[int], counts: list[int] | None
             ) -> dict:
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
        **{key: None if path is None else str(Path(path).resolve())
           for key, path in (("person", args.person), ("removed", args.removed))},
        "person_points": counts,
    }


OUTPUTS = ("output", "cloud", "person", "removed")  # the options that name output files


def check_outputs(args) -> None:
    """Before any work: every output option names a file in an existing folder."""
    for option in OUTPUTS:
        path = getattr(args, option)
        if path is None:
            continue
        p = Path(path).absolute()
        if p.is_dir():
            raise InputError(f"--{option} {path}", "cannot write (it is a folder)")
        if not p.parent.is_dir():
            raise InputError(f"--{option} {path}", f"cannot write (no folder {p.parent})")


def _scene(args) -> int:
    """Find the scene and write its file (and clouds)."""
    at_least(PROG, "--stride", args.stride)
    at_least(PROG, "--seed", args.seed, 0)
    check_scale(PROG, args.scale)
    volume = parse_volume(args.volume, PROG)
    check_outputs(args)
    from ..scene.take import open_take  # scipy: loaded once the options are good

    if not (args.sensor_frame or is_depth_folder(args.input)):
        raise InputError(args.input, "not a depth folder (no intrinsics.json beside the "
                                     "frames); camera-frame clouds need --sensor-frame")
    take, facts = open_take(args.input, sensor_frame=args.sensor_frame,
                            background=args.background, volume=volume,
                            scale=args.scale, seed=args.seed)
    if not len(take.seq):
        raise InputError(args.input, "the take has no frames")
    unreadable: list[int] = []
    counts = write_clouds(take, args, unreadable)
    out = describe(take, facts, args, unreadable, counts)
    with writing(f"--output {args.output}"):
        Path(args.output).write_text(json.dumps(out, indent=1) + "\n", encoding="utf-8")
    floor = "floor found" if out["scene"].get("floor_found") else "no floor found"
    print(f"scene: {out['frames']} frames, {floor}, sensor at "
          + ",".join(f"{v:.3f}" for v in out["sensor_position"])
          + (f"; {len(unreadable)} frames unreadable" if unreadable else ""))
    return 0


def main(argv: list[str] | None = None) -> int:
    return command(argv, build_parser, _scene)
