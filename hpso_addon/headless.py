"""Headless pipeline: import a cloud or depth sequence, add the rig, fit, clean up, retarget, export.

With the extension installed, Blender's own command line runs it (it implies background)::

    blender --command hpso_fit INPUT [--subject S.json] [--particles N] [--ranks P] \
        [--jsonl OUT.jsonl] [--bvh OUT.bvh] [--fbx OUT.fbx] [--blend OUT.blend] \
        [--retarget RIG.blend --map PRESET|MAP.json] [--smooth S]

From a checkout, ``scripts/fit_sequence.py`` runs the same ``main``: inside Blender
(``blender --background --python scripts/fit_sequence.py -- INPUT ...``) or with plain
Python where the ``bpy`` module is installed.

INPUT is a cloud sequence or a depth folder (frames + ``intrinsics.json``): a depth take is
imported in its floor-standing world with a camera at the sensor, and the engine cuts the
person out of it (``--volume XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX`` bounds the search, world metres).
One progress line per fitted frame on stdout; on failure one line on stderr naming the
file and the problem, and exit status 1 (2 for bad arguments, 130 on Ctrl-C).  With
``--retarget`` the BVH/FBX exports are of the retargeted character (``--export-source`` keeps
our rig).  With ``--smooth S`` and ``--jsonl OUT.jsonl`` the smoothed run is also written as
``OUT.smooth.jsonl``; the rig is re-keyed with the smoothed curves either way.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

from .core import commands  # no bpy: for the option checks
from .core.engine_link import engine_module
from .core.outputs import write_problem

PROG = "hpso_fit"
COMMAND = "hpso_fit"  # blender --command hpso_fit ...


class Failure(Exception):
    """A one-line reason the pipeline stops."""


def script_argv(argv: list[str] | None = None) -> list[str]:
    """Our arguments: after ``--`` inside Blender, else everything after the script name."""
    argv = list(sys.argv if argv is None else argv)
    if "--" in argv:
        return argv[argv.index("--") + 1 :]
    return argv[1:]


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, not usage + message
        print(f"{PROG}: {message} (see --help)", file=sys.stderr)
        sys.exit(2)


def parse_args(argv: list[str]) -> argparse.Namespace:
    ap = _Parser(prog=PROG, description=__doc__.split("\n\n")[0])
    ap.add_argument("input", help="cloud sequence (.npz, a folder of frames, one frame file) or "
                    "a depth folder (depth frames + intrinsics.json)")
    ap.add_argument("--volume", metavar="XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX",
                    help="depth input: the capture volume (world metres) that bounds the "
                    "person search")
    ap.add_argument("--subject", help="subject JSON (limb lengths and radii)")
    ap.add_argument("--particles", type=int, help="particles per swarm (engine default if unset)")
    ap.add_argument("--ranks", type=int, default=1, help="MPI ranks (mpiexec -n P)")
    ap.add_argument("--seed", type=int, help="random seed of the swarm")
    ap.add_argument("--engine-python", help="Python that runs the engine (needs numpy, numba; "
                    "default: the add-on preference, else this Python)")
    ap.add_argument("--jsonl", help="write the fit's JSON Lines here")
    ap.add_argument("--bvh", help="export BVH here")
    ap.add_argument("--bvh-scale", choices=("m", "cm"), default="m")
    ap.add_argument("--fbx", help="export FBX here")
    ap.add_argument("--fbx-preset", choices=("unity", "unreal", "blender"), default="unity")
    ap.add_argument("--blend", help="save the scene as this .blend")
    ap.add_argument("--retarget", metavar="RIG.blend", help="a .blend holding your character's armature")
    ap.add_argument("--map", help="bone map: a preset name (rigify_metarig, rigify, mixamo) or a JSON file")
    ap.add_argument("--target", help="name of the armature in RIG.blend (default: the one the map fits)")
    ap.add_argument("--export-source", action="store_true",
                    help="with --retarget, export our rig rather than the character")
    ap.add_argument("--smooth", type=float, metavar="S", help="smooth the curves, strength 0..1")
    ap.add_argument("--smooth-method", choices=("savgol", "one_euro"), default="savgol")
    args = ap.parse_args(argv)
    if bool(args.retarget) != bool(args.map):
        ap.error("--retarget and --map go together")
    if args.smooth is not None and not 0.0 <= args.smooth <= 1.0:
        ap.error(f"--smooth must be in 0..1, got {args.smooth}")
    if args.particles is not None and args.particles < 1:
        ap.error(f"--particles must be positive, got {args.particles}")
    if args.ranks < 1:
        ap.error(f"--ranks must be at least 1, got {args.ranks}")
    if args.volume is not None:
        try:
            args.volume = [float(v) for v in args.volume.split(",")]
            commands.FitOptions(volume=args.volume).argv()
        except ValueError:
            ap.error(f"--volume must be XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX with each min < max, "
                     f"got {args.volume!r}")
    return args


def _check_paths(args: argparse.Namespace) -> None:
    src = Path(args.input)
    if not src.exists():
        raise Failure(f"{src}: no such file or folder")
    for flag, suffix in (("subject", ".json"), ("retarget", ".blend")):
        value = getattr(args, flag)
        if value and not Path(value).is_file():
            raise Failure(f"{value}: no such file (--{flag})")
        if value and Path(value).suffix.lower() != suffix:
            raise Failure(f"{value}: --{flag} expects a {suffix} file")
    for flag, suffix in (("jsonl", ".jsonl"), ("bvh", ".bvh"), ("fbx", ".fbx"), ("blend", ".blend")):
        value = getattr(args, flag)
        if value is None:
            continue
        out = Path(value)
        if out.suffix.lower() != suffix:
            raise Failure(f"{out}: --{flag} expects a {suffix} file name")
        problem = write_problem(out)  # now, not after the fit: it must not cost the run
        if problem is not None:
            raise Failure(f"{out}: {problem} (--{flag})")
    inputs = {Path(v).resolve() for v in (args.input, args.subject, args.retarget) if v}
    for flag in ("jsonl", "bvh", "fbx", "blend"):
        value = getattr(args, flag)
        if value and Path(value).resolve() in inputs:
            raise Failure(f"{value}: --{flag} is one of the inputs; refusing to overwrite it")


def _load_subject(path: str | None) -> dict | None:
    if not path:
        return None
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise Failure(f"{path}: not a readable subject JSON ({exc})") from None
    if not isinstance(data, dict):
        raise Failure(f"{path}: expected an object with 'lengths' and 'radii'")
    return data


def _load_target(bpy, context, blend: str, bone_map, name: str | None):
    """Append the armatures of ``blend``; the one named ``name`` or the best map match."""
    try:
        with bpy.data.libraries.load(str(Path(blend).resolve()), link=False) as (src, dst):
            dst.objects = list(src.objects)
    except OSError as exc:
        raise Failure(f"{blend}: cannot read ({exc})") from None
    arms = [o for o in dst.objects if o is not None and o.type == "ARMATURE"]
    for obj in dst.objects:
        if obj is not None and obj.name not in context.scene.collection.objects:
            context.scene.collection.objects.link(obj)
    if not arms:
        raise Failure(f"{blend}: holds no armature")
    if name:
        for obj in arms:
            if obj.name == name:
                return obj
        raise Failure(f"{blend}: no armature named {name!r} (has {[o.name for o in arms]})")
    wanted = set(bone_map.bones.values())
    return max(arms, key=lambda o: len(wanted & set(o.data.bones.keys())))


def run(args: argparse.Namespace) -> None:
    _check_paths(args)
    try:
        import bpy
    except ImportError:
        raise Failure("the bpy module is not available: run inside Blender "
                      "(blender --command hpso_fit ...) or pip install bpy") from None
    from .blender import armature, retarget
    from .blender import cloud as cloud_import
    from .blender import depth as depth_import
    from .core import cloud as cloud_io

    bone_map = retarget.load_map(args.map) if args.map else None
    subject = _load_subject(args.subject)
    # An empty scene; the preferences (and so the enabled add-ons) stay as they are.
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    context = bpy.context
    is_depth = (Path(args.input) / "intrinsics.json").is_file()
    try:
        if is_depth:
            cloud = depth_import.load(context, args.input, seed=args.seed or 0,
                                      python=args.engine_python)
        else:
            cloud = cloud_import.load(context, args.input, report=None)
    except cloud_io.InputError as exc:
        raise Failure(str(exc)) from None
    total = int(cloud.get("hpso_cloud_count", 0)) or None
    try:
        arm = armature.build_armature(context, subject)
    except ValueError as exc:
        raise Failure(f"{args.subject}: {exc}") from None
    print(f"{PROG}: {Path(args.input).name}: {total or '?'} frames, rig {arm.name}", flush=True)

    workdir = Path(tempfile.mkdtemp(prefix="hpso_fit_sequence_"))
    try:
        target = None
        if bone_map is not None:  # read and checked before the fit, not after it
            target = _load_target(bpy, context, args.retarget, bone_map, args.target)
            missing = [b for b in bone_map.bones.values() if b not in target.data.bones]
            if missing:
                raise Failure(f"{bone_map.source}: target {target.name} has no bone(s) "
                              f"{missing}")
        _fit_and_export(args, bpy, context, arm, total, workdir, bone_map, target)
    finally:
        shutil.rmtree(workdir, ignore_errors=True)


def _fit_and_export(args, bpy, context, arm, total, workdir: Path, bone_map, target) -> None:
    from .blender import cleanup, export, fit, retarget

    smooth = engine_module("fitting.smooth")

    jsonl = Path(args.jsonl) if args.jsonl else workdir / "fit.jsonl"
    started = time.monotonic()
    count = [0]

    def progress(rec: dict) -> None:
        count[0] += 1
        print(f"frame {rec['frame']} ({count[0]}/{total or '?'}): cost {rec['cost']:.4g}, "
              f"{rec.get('iterations', 0)} it, {1000 * rec.get('seconds', 0.0):.0f} ms, "
              f"{rec.get('mode', '')}"
              + (f", {rec['kept']} points kept" if "kept" in rec else ""), flush=True)

    said: list[tuple[set, str]] = []
    try:
        frames = fit.run_fit(
            context, arm, args.input, output_path=jsonl, particles=args.particles,
            seed=args.seed, subject_path=args.subject, ranks=args.ranks, on_record=progress,
            python=args.engine_python, volume=args.volume,
            report=lambda level, message: said.append((level, message)),
        )
    except fit.FitError as exc:
        raise Failure(str(exc)) from None
    if not frames:
        raise Failure(f"{args.input}: the engine fitted no frames")
    for level, message in said:
        if "WARNING" in level:  # e.g. the engine fitted other lengths than the rig's
            print(f"{PROG}: warning: {message}", file=sys.stderr, flush=True)
    skipped = _skipped(jsonl, frames)
    print(f"{PROG}: fitted {len(frames)} frames in {time.monotonic() - started:.1f} s"
          + (f", {len(skipped)} skipped ({_ranges(skipped)}: no keys there, the "
             "exports interpolate them)" if skipped else "")
          + (f" -> {jsonl}" if args.jsonl else ""), flush=True)

    if args.smooth is not None:
        curve = cleanup.smooth_rig(context, arm, strength=args.smooth, method=args.smooth_method)
        if args.jsonl:
            smoothed = jsonl.with_name(jsonl.stem + ".smooth.jsonl")
            smooth.smooth_file(jsonl, smoothed, args.smooth, method=args.smooth_method)
            print(f"{PROG}: smoothed run -> {smoothed}")
        bad = [int(f) for f, b in zip(curve["frame"], curve["bad"]) if b]
        print(f"{PROG}: smoothing strength {args.smooth}; frames to check: {bad or 'none'}")

    exported = arm
    if bone_map is not None:
        result = retarget.retarget(context, arm, target, bone_map)
        print(f"{PROG}: retargeted onto {target.name} ({bone_map.name}), frames "
              f"{result.frames[0]}-{result.frames[1]}, proportion {result.scale:.3f}")
        if not args.export_source:
            exported = target
    if args.bvh:
        export.export_bvh(context, exported, args.bvh, scale=args.bvh_scale, report=_quiet)
        print(f"{PROG}: BVH -> {args.bvh}")
    if args.fbx:
        export.export_fbx(context, exported, args.fbx, preset=args.fbx_preset, report=_quiet)
        print(f"{PROG}: FBX ({args.fbx_preset}) -> {args.fbx}")
    if args.blend:
        bpy.ops.wm.save_as_mainfile(filepath=str(Path(args.blend).resolve()), check_existing=False)
        print(f"{PROG}: scene -> {args.blend}")


def _skipped(jsonl: Path, frames: list[dict]) -> list[int]:
    """Frame numbers the run skipped and no later record fitted."""
    wire = engine_module("wire")
    with open(jsonl, encoding="utf-8") as fh:
        skips = {r["frame"] for r in wire.read(fh) if r["type"] == "skip"}
    return sorted(skips - {int(r["frame"]) for r in frames})


def _ranges(frames: list[int]) -> str:
    """``3-5, 9``: runs of consecutive frame numbers."""
    out, start = [], None
    for i, f in enumerate(frames):
        if start is None:
            start = f
        if i + 1 == len(frames) or frames[i + 1] != f + 1:
            out.append(str(start) if start == f else f"{start}-{f}")
            start = None
    return ("frame " if len(frames) == 1 else "frames ") + ", ".join(out)


def _quiet(level: set, message: str) -> None:
    if "ERROR" in level or "WARNING" in level:
        print(f"{PROG}: {message}", file=sys.stderr)


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    """Run the pipeline on ``argv`` (default: this process's, see ``script_argv``); its exit
    status.  ``prog`` names the command in messages (default ``hpso_fit``)."""
    global PROG
    if prog:
        PROG = prog
    args = parse_args(script_argv() if argv is None else argv)
    try:
        from .blender.cleanup import CleanupError
        from .blender.export import ExportError
        from .blender.retarget import RetargetError
    except ImportError:  # no bpy: run() says so in one line
        CleanupError = ExportError = RetargetError = Failure  # noqa: N806
    try:
        run(args)
    except KeyboardInterrupt:  # Ctrl-C: run_fit has stopped the engine; the JSONL stays
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    except (Failure, CleanupError, ExportError, RetargetError) as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        return 1
    except Exception as exc:  # noqa: BLE001 - never a traceback for the user
        print(f"{PROG}: {type(exc).__name__}: {' '.join(str(exc).split())}", file=sys.stderr)
        return 1
    return 0


def command(argv: list[str]) -> int:
    """``blender --command hpso_fit ARGS``: Blender passes the arguments after the id."""
    try:
        return main(list(argv))
    except SystemExit as exc:  # argparse: --help (0) or a usage error (2, already said)
        return exc.code if isinstance(exc.code, int) else 1
