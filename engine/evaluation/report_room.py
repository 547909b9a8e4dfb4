"""The report's room scenes: BVH takes rendered as a tilted depth camera in a room
(``room.synth_room``: whole body, floor, walls, cabinet, optionally a desk), fitted from the
depth folder as users run it (``engine fit DEPTH_DIR``, the scene found from the take), and
the same take cut to the person by hand, fitted and scored beside it.

``room_rows(runner, files)`` returns the Markdown lines of that section; runs live under
OUT/runs/<bvh>/room-standing|room-desk and are redone every time (no cache).
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from . import room, score

SCENES = (("standing", False), ("desk", True))


def run_scene(runner, bvh, desk: bool) -> dict:
    args = runner.args
    where = runner.out / "runs" / bvh.stem / ("room-desk" if desk else "room-standing")
    info = room.synth_room(bvh, where, frames=args.frames, stride=args.stride,
                           opts=room.RoomOptions(desk=desk, seed=args.seed))
    res = {"file": bvh.name, "scene": "desk" if desk else "standing", "info": info}
    p = args.particles
    err = runner.fit(where / "depth", where / "subject.json", where / "fit.jsonl", p)
    if err is None:
        err = runner.fit(where / "cut" / "cloud.npz", where / "subject.json",
                         where / "cut.jsonl", p)
    if err is not None:
        res["error"] = err
        return res
    try:
        res["room"] = room.score_in_camera(where / "fit.jsonl", where / "truth.npz",
                                           where / "score")
        res["cut"] = score.run(where / "cut.jsonl", where / "truth_world.npz", None)
    except (InputError, OSError) as exc:
        res["error"] = str(exc)
    return res


def room_rows(runner, files, md_table, worst_joint) -> list[str]:
    rows, room_err, cut_err, pck = [], [], [], []
    for bvh in files:
        for name, desk in SCENES:
            r = run_scene(runner, bvh, desk)
            if "error" in r:
                rows.append([name, r["file"], "-", "-", "-", "-", "-", f"failed: {r['error'][:80]}"])
                continue
            s, c = r["room"], r["cut"]
            room_err.append(s["mean_mm"])
            cut_err.append(c["mean_mm"])
            pck.append(s["pck100"])
            rows.append([name, r["file"], s["frames_scored"], f"{s['mean_mm']:.1f}",
                         f"{s['pck100']:.2f}", worst_joint(s), f"{c['mean_mm']:.1f}",
                         f"{s['mean_mm'] - c['mean_mm']:+.1f}"])
            print(f"  {r['file']:<44} room-{name:<9} {s['mean_mm']:7.1f} mm "
                  f"(cut by hand {c['mean_mm']:.1f})", flush=True)
    lines = [
        "## Room scenes: a depth camera in a room",
        "",
        "Each BVH rendered as a 320x240 depth camera 1.0-1.6 m up, pitched down 10-25 deg, "
        "2.2-3 m away, in a room with floor, walls and a cabinet ('desk': a desk between the "
        "person and the camera hides the legs and sometimes the hands); the whole body with "
        "legs and feet; Kinect-like depth noise and edge dropouts. Fitted from the depth "
        "folder (`engine fit DEPTH_DIR`: floor and up found from the take, the person cut "
        "out, legs cut below the last fit's root), with the take's subject file, scored in "
        "the camera frame. 'cut by hand' fits the same take's upper-body pixels only (the "
        "renderer's labels) in the world frame.",
        "",
        md_table(["scene", "file", "frames", "mean mm", "PCK@100", "worst joint (mean mm)",
                   "cut by hand mm", "room - hand mm"], rows),
        "",
    ]
    if room_err:
        lines += [f"Mean over {len(room_err)} room scenes: {np.mean(room_err):.1f} mm "
                  f"(cut by hand {np.mean(cut_err):.1f} mm), worst scene "
                  f"{max(room_err):.1f} mm, mean PCK@100 {np.mean(pck):.2f}.", ""]
    return lines
