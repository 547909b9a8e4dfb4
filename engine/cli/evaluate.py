"""``python -m engine evaluate {synth,score,report,depth}``: the fitter's yardstick.

synth   BVH -> DIR/cloud.npz (engine input), DIR/subject.json, DIR/truth.npz
score   FIT.jsonl TRUTH.npz -> table on stdout, DIR/per_frame.csv, errors.png, summary.json
report  every BVH in a folder, clean/noisy x 1/2 sensors, plus the paper's Table 3 and
        Figure 6, accuracy against particles and noise -> DIR/report.md and plots
depth   a real depth frame (.npy mm / .mat m) with intrinsics -> a cloud (.npz)
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..evaluation import report, score
from ..evaluation.roles import UNITS
from ..evaluation.synth import LIMITS, Faults, limit_text
from ..evaluation.takes import CLEARANCE, MAX_DISTANCE, synth_bvh
from ..fitting.settings import FitSettings, OptionError
from . import fit as fit_cli
from .common import Parser, UsageError, at_least, command, parse_frames, writing

PROG = "python -m engine evaluate"
MAX_LEVEL = 100.0    # --level: every fault at 100x its default is already no sensor
MAX_HEIGHT = 10.0    # --height, m: a depth camera is mounted within a room's height


def _option(name: str) -> str:
    return "--" + name.replace("_", "-")


def _within(prog: str, name: str, value: float, lo: float, hi: float,
            low_open: bool = False) -> None:
    """UsageError unless ``value`` is finite and in [lo, hi] (``low_open``: (lo, hi])."""
    if not (math.isfinite(value) and (value > lo if low_open else value >= lo)
            and value <= hi):
        raise UsageError(f"{prog}: {name} must be in {'(' if low_open else '['}{lo:g}, "
                         f"{hi:g}]; got {value}")


def _faults_from(args) -> Faults:
    """The faults the options ask for; UsageError naming the option when one (or one
    scaled by ``--level``) is outside ``synth.LIMITS``."""
    prog = f"{PROG} synth"
    f = Faults() if args.noise else Faults.clean()
    upd = {k: getattr(args, k) for k in LIMITS if getattr(args, k) is not None}
    f = replace(f, **upd)
    bad = f.outside()
    if bad is not None:
        raise UsageError(f"{prog}: {_option(bad)} must be in {limit_text(bad)}; "
                         f"got {getattr(f, bad)}")
    if args.level is not None:
        _within(prog, "--level", args.level, 0.0, MAX_LEVEL)
        f = f.scaled(args.level)
        bad = f.outside()
        if bad is not None:
            raise UsageError(f"{prog}: --level {args.level:g} makes {_option(bad)} "
                             f"{getattr(f, bad):g}, outside {limit_text(bad)}")
    return f


def _out_folder(path: str | None) -> None:
    """InputError unless ``path`` (an output folder, when given) is a folder or can be
    made one: neither it nor its nearest existing parent may be another kind of file."""
    if path is None:
        return
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise InputError(path, "exists and is not a folder")
    parent = next((a for a in p.absolute().parents if a.exists()), None)
    if parent is not None and not parent.is_dir():
        raise InputError(path, f"cannot make the folder: {parent} is not a folder")


def _check_synth(args) -> None:
    """The synth options that no fault covers (UsageError naming the option)."""
    prog = f"{PROG} synth"
    at_least(prog, "--stride", args.stride)
    at_least(prog, "--seed", args.seed, 0)
    at_least(prog, "--points", args.points, 0)
    _within(prog, "--distance", args.distance, 0.0, MAX_DISTANCE, low_open=True)
    if args.units is not None and args.units not in UNITS:
        raise UsageError(f"{prog}: --units must be one of {', '.join(UNITS)}; "
                         f"got {args.units!r}")


def _add_synth(sub) -> None:
    p = sub.add_parser(
        "synth", help="render a BVH file as depth-sensor clouds with ground truth",
        description="Render BVH motion as the engine's input: DIR/cloud.npz (packed "
        "points, offsets, frames, fps, viewpoints), DIR/subject.json (limb lengths "
        "measured from the mapped joints, radii of the synthetic body) and "
        "DIR/truth.npz (joints (F,10,3) m, frames, names, transform). The body is not "
        "the fitter's cylinders (elliptic torso, head, tapered arms, hands); nothing "
        "below the hips unless --legs. Default: one sensor 2 m in front, mild Kinect "
        "faults, 1000 points per frame.")
    p.add_argument("bvh", help="BVH file (any skeleton family; joints mapped by role)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--frames", help="BVH frames A:B (0-based, B excluded)")
    p.add_argument("--stride", type=int, default=1, help="keep every K-th frame")
    p.add_argument("--sensors", type=int, choices=(1, 2), default=1,
                   help="1: in front; 2: plus one 60 deg to the subject's left")
    p.add_argument("--distance", type=float, default=2.0,
                   help=f"sensor distance from the first frame's hips, m, in (0, "
                   f"{MAX_DISTANCE:g}] (moved back if the subject comes nearer than "
                   f"{CLEARANCE} m)")
    p.add_argument("--noise", action=argparse.BooleanOptionalAction, default=True,
                   help="all sensor faults at their defaults (--no-noise: clean render)")
    p.add_argument("--level", type=float,
                   help=f"scale every fault by this factor, in [0, {MAX_LEVEL:g}]; each "
                   "scaled fault must stay in its own range")
    p.add_argument("--depth", type=float, help="depth noise, x Kinect sigma(z) (default 1), "
                   f"in {limit_text('depth')}")
    p.add_argument("--dropout", type=float, help="per-pixel loss probability (0.02), in "
                   f"{limit_text('dropout')}")
    p.add_argument("--holes", type=int, help="missing discs per frame per sensor (2), in "
                   f"{limit_text('holes')}")
    p.add_argument("--hole-radius", dest="hole_radius", type=float,
                   help=f"pixels (6), in {limit_text('hole_radius')}")
    p.add_argument("--flying", type=float, help="flying-pixel probability at edges (0.2), in "
                   f"{limit_text('flying')}")
    p.add_argument("--outliers", type=float, help="outlier fraction of the points (0.005), "
                   f"in {limit_text('outliers')}")
    p.add_argument("--seed", type=int, default=0, help="random seed, >= 0 (default 0)")
    p.add_argument("--points", type=int, default=1000,
                   help="points per frame over all sensors, >= 0 (0: every visible pixel)")
    p.add_argument("--legs", action="store_true", help="render legs (default: seated, none)")
    p.add_argument("--units", help="force BVH units: m, dm, cm, mm, inch, cmu (else guessed)")
    p.add_argument("--room", action="store_true",
                   help="a depth camera in a room instead: the whole body (legs and feet) "
                   "with floor, walls and a cabinet seen by a tilted 320x240 camera; writes "
                   "DIR/depth/ (16-bit PNGs + intrinsics.json) and DIR/cloud.npz in the camera "
                   "frame, DIR/truth.npz (camera frame), DIR/truth_world.npz and DIR/cut/ (the "
                   "take cut to the person by hand)")
    p.add_argument("--desk", action="store_true", help="--room: a desk in front of the person")


def _cmd_room(args, frames) -> int:
    from ..evaluation import room
    from ..evaluation.room_scene import Noise

    opts = room.RoomOptions(desk=args.desk, seed=args.seed,
                            noise=Noise() if args.noise else Noise.clean())
    info = room.synth_room(args.bvh, args.out, frames=frames, stride=args.stride,
                           units=args.units, opts=opts)
    print(f"{args.out}: {info['frames']} frames, {info['points_mean']:.0f} points/frame, "
          f"camera {info['camera_height']:.2f} m up, pitched {info['pitch']:.1f} deg, "
          f"{info['distance']:.2f} m away")
    return 0


def _cmd_synth(args) -> int:
    frames = parse_frames(args.frames, f"{PROG} synth")
    _check_synth(args)
    faults = _faults_from(args)
    _out_folder(args.out)
    if args.room:
        with writing(args.out):
            return _cmd_room(args, frames)
    with writing(args.out):
        info = synth_bvh(args.bvh, args.out, frames=frames, stride=args.stride,
                         sensors=args.sensors, faults=faults, seed=args.seed,
                         points=args.points, legs=args.legs, units=args.units,
                         distance=args.distance)
    print(f"{args.out}: {info['frames']} frames, {info['points_mean']:.0f} points/frame, "
          f"units {info['units']}, head {info['head']}, sensor {info['distance']:.2f} m away")
    print("roles: " + ", ".join(f"{k}={v}" for k, v in info["roles"].items()))
    return 0


def _add_score(sub) -> None:
    p = sub.add_parser("score", help="score a fit's JSONL against a truth file",
                       description="Per-joint position error (mean, median, worst frame), "
                       "PCK@50/100 mm and frames/s; writes DIR/per_frame.csv, "
                       "DIR/errors.png, DIR/summary.json.")
    p.add_argument("fit", help="the fit's JSON Lines output")
    p.add_argument("truth", help="truth.npz from 'evaluate synth'")
    p.add_argument("--out", help="output folder (omit to print only)")


def _camera_truth(path: str) -> bool:
    """A room take's truth (joints in the camera frame)?  Anything unreadable is left to
    the scorer, which names the problem."""
    import zipfile

    try:
        with np.load(path, allow_pickle=False) as z:
            return "frame" in z.files and str(z["frame"]) == "camera"
    except (OSError, ValueError, EOFError, zipfile.BadZipFile):
        return False


def _cmd_score(args) -> int:
    from ..evaluation import room

    # a room take's truth is in the camera frame: the fit is mapped back by world_from_input
    _out_folder(args.out)
    run = room.score_in_camera if _camera_truth(args.truth) else score.run
    with writing(args.out):
        summ = run(args.fit, args.truth, args.out)
    print(score.table(summ))
    return 0


def _add_depth(sub) -> None:
    p = sub.add_parser("depth", help="convert a real depth frame to a cloud",
                       description="Back-project a depth image with pinhole intrinsics "
                       "into our world (metres, Z up, the camera looking along +Y from "
                       "--height) and write a packed .npz the fitter reads.")
    p.add_argument("frame", help=".npy (ITOP, mm) or .mat (CMU Panoptic, m) depth image")
    p.add_argument("--config", required=True,
                   help="JSON with 'matrix_calibration' (3x3 intrinsics)")
    p.add_argument("--out", required=True, help="output .npz")
    p.add_argument("--units", choices=("mm", "m"), help="depth units (default by file type)")
    p.add_argument("--near", type=float, default=0.5, help="drop depths nearer, m (>= 0)")
    p.add_argument("--far", type=float, default=4.5,
                   help="drop depths farther, m (finite, > --near)")
    p.add_argument("--height", type=float, default=1.0,
                   help=f"camera height in the world, m, in [0, {MAX_HEIGHT:g}]")
    p.add_argument("--stride", type=int, default=1, help="use every K-th pixel (>= 1)")
    p.add_argument("--box", metavar="X0,X1,Y0,Y1,Z0,Z1",
                   help="keep only points inside this world box (m), e.g. around the person; "
                   "write --box=-1,1,... when it starts with a minus")


def _parse_box(text: str | None) -> tuple[float, ...] | None:
    """``--box X0,X1,Y0,Y1,Z0,Z1`` (finite, each low < high) or None."""
    if not text:
        return None
    try:
        box = tuple(float(v) for v in text.split(","))
    except ValueError:
        box = ()
    if len(box) != 6 or not all(np.isfinite(box)) or any(
            box[k] >= box[k + 1] for k in (0, 2, 4)):
        raise UsageError(f"{PROG} depth: --box {text!r}: expected X0,X1,Y0,Y1,Z0,Z1 with "
                         "X0<X1...")
    return box


def _check_depth(args) -> None:
    """``depth``'s numeric options (UsageError naming the option)."""
    prog = f"{PROG} depth"
    at_least(prog, "--stride", args.stride)
    at_least(prog, "--near", args.near, 0)
    if not (math.isfinite(args.far) and args.far > args.near):
        raise UsageError(f"{prog}: --far must be finite and > --near ({args.near:g}); "
                         f"got {args.far}")
    _within(prog, "--height", args.height, 0.0, MAX_HEIGHT)


def _convert(args, box):
    """``depth.convert`` of the frame, a MAT file scipy cannot parse named as the frame's."""
    from scipy.io.matlab import MatReadError

    from ..io import depth

    try:
        return depth.convert(args.frame, args.config, units=args.units, near=args.near,
                             far=args.far, height=args.height, stride=args.stride, box=box)
    except MatReadError as exc:  # engine.io.depth catches only ValueError/OSError
        raise InputError(args.frame, f"not a readable .mat file ({exc})") from None


def _cmd_depth(args) -> int:
    from .. import io

    box = _parse_box(args.box)
    _check_depth(args)
    pts, info = _convert(args, box)
    with writing(args.out):
        io.save_npz(args.out, [pts], frames=[0], viewpoints=np.array([info["viewpoint"]]))
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    print(f"{args.out}: {len(pts)} points from {info['valid']} valid pixels of "
          f"{info['shape'][1]}x{info['shape'][0]}; bounds x {lo[0]:.2f}..{hi[0]:.2f} "
          f"y {lo[1]:.2f}..{hi[1]:.2f} z {lo[2]:.2f}..{hi[2]:.2f} m")
    if box is None:
        from ..io.common import DEPTH_FOLDER

        print(f"note: {args.out} is the whole view, room and all (no --box); to fit the "
              f"person, {DEPTH_FOLDER}, and fit finds the floor and cuts the person out")
    return 0


def _add_report(sub) -> None:
    p = sub.add_parser(
        "report", help="run the benchmark suite and write a Markdown report with plots",
        description="For every BVH in FOLDER (recursively): synthesise clean and noisy "
        "clouds from one and two sensors, fit each with 'python -m engine fit' (a "
        "subprocess), score it. Then on the first file: the paper's Table 3 (particles "
        "25/50/100/200 against iterations and seconds), its Figure 6 (hierarchical "
        "against flat, cost against iteration on the bootstrap frame with phase changes "
        "marked: per-iteration costs recorded in-process through the tracker's API, "
        "beside the JSONL per-phase totals), accuracy against particles and against "
        "noise level. Runs are cached under OUT/runs by their settings. "
        "Writes OUT/report.md, OUT/*.png, OUT/results.json.")
    p.add_argument("folder", help="folder of BVH files (e.g. ../shared/mocap)")
    p.add_argument("--out", default="build/report", help="output folder (build/report)")
    p.add_argument("--frames", help="BVH frames A:B of every file (default: all)")
    p.add_argument("--stride", type=int, default=1, help="keep every K-th frame")
    p.add_argument("--particles", type=int, default=FitSettings.particles,
                   help=f"swarm size of the suite (default {FitSettings.particles}, the fit's)")
    p.add_argument("--points", type=int, default=1000, help="points per frame")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, help="passed to the fit")
    p.add_argument("--quick", action="store_true",
                   help="a smoke-test version (5 frames per file): --frames 0:60 --stride 12 "
                   "unless given; two-sensor runs on the first file only; noise levels "
                   "0, 1, 4 only")
    p.add_argument("--focus", metavar="NAME",
                   help="file (name or part of it) for Table 3, Figure 6 and the sweeps; "
                   "also the one given two-sensor runs by --quick (default: the first)")
    p.add_argument("--skip-room", action="store_true",
                   help="leave out the room scenes (depth camera in a room)")
    p.add_argument("--seeds", type=int, default=4,
                   help="fit seeds per accuracy run, on the same cloud: the table gives the "
                   "mean over seeds +- half their range (default 4; 1: the report's seed only)")
    p.add_argument("--skip-speed", action="store_true",
                   help="leave out the speed/accuracy table (particles 20/40/100 x local "
                   "refinement on/off)")
    p.add_argument("--skip-extras", action="store_true",
                   help="no Table 3, Figure 6 or noise sweep (the speed table has --skip-speed)")
    p.add_argument("--timeout", type=float, default=1800, help="seconds per fit")
    p.add_argument("--fit-arg", action="append", default=[], metavar="ARG",
                   help="extra argument passed to every fit (repeatable; write "
                   "--fit-arg=--max-iter --fit-arg=20 for dashed values)")
    p.add_argument("--fit-command", dest="fit_command", metavar="JSON",
                   help="the fit program as a JSON list (default: [python, -m, engine, fit]);"
                   " for testing the report with a stand-in")


def _cmd_report(args) -> int:
    prog = f"{PROG} report"
    parse_frames(args.frames, prog)  # checked here; the report keeps the text
    for name, value, lo in (("--stride", args.stride, 1), ("--particles", args.particles, 1),
                            ("--points", args.points, 0), ("--seed", args.seed, 0),
                            ("--seeds", args.seeds, 1)):
        at_least(prog, name, value, lo)
    if not (math.isfinite(args.timeout) and args.timeout > 0):
        raise UsageError(f"{prog}: --timeout must be > 0; got {args.timeout}")
    _out_folder(args.out)
    try:  # the report checks --focus and --fit-command before any work
        return report.main(args, settings_for=_fit_settings)
    except OptionError as exc:
        raise UsageError(f"{prog}: {exc}") from None


def _fit_settings(particles: int, seed: int, flat: bool, extra: list[str]):
    """The FitSettings ``fit`` would use for these options (the Figure 6 re-run)."""
    argv = ["cloud.npz", "--output", "unused.jsonl", "--particles", str(particles),
            "--seed", str(seed)] + (["--flat"] if flat else [])
    return fit_cli.settings_for(argv + list(extra))


def build_parser() -> Parser:
    ap = Parser(prog=PROG, description=__doc__,
                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    _add_synth(sub)
    _add_score(sub)
    _add_report(sub)
    _add_depth(sub)
    return ap


def _evaluate(args) -> int:
    """Run the chosen subcommand."""
    return {"synth": _cmd_synth, "score": _cmd_score, "report": _cmd_report,
            "depth": _cmd_depth}[args.cmd](args)


def main(argv: list[str] | None = None) -> int:
    return command(argv, build_parser, _evaluate)


if __name__ == "__main__":
    sys.exit(main())
