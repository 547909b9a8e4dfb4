"""``python -m engine calibrate``: estimate the subject's limb lengths and radii from a recording.

    python -m engine calibrate INPUT --output SUBJECT.json [--frames A:B]
        [--viewpoint X,Y,Z] [--seed S] [--count K] [--particles N] [--rounds R]
        [--scale F] [--threads N] [--quiet] [--parent-watch]

The method is ``engine.calibration``; this module is its command line only.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..calibration.calibrate import CalibrationResult, CalibrationSettings, calibrate
from ..errors import InputError
from ..fitting.settings import MAX_PARTICLES
from .common import (
    COMPILING_NOTE,
    Parser,
    UsageError,
    check_scale,
    check_writable,
    command,
    compiling,
    parse_frames,
    parse_viewpoint,
    refuse_overwrite,
    set_threads,
    watch_parent,
)

PROG = "python -m engine calibrate"
# Upper bounds: several times the defaults (6 of 18 frames, 2 rounds); the joint fit's
# time and memory grow with the square of --count.
MAX_COUNT = 30
MAX_CANDIDATES = 300
MAX_ROUNDS = 20


def build_parser() -> argparse.ArgumentParser:
    d = CalibrationSettings()
    p = Parser(prog=PROG, description="Estimate the subject's nine limb lengths and radii "
                "from a stretch of the recording, with uncertainties, and write a subject "
                "file for 'fit --subject'.")
    p.add_argument("input", metavar="INPUT", help="sequence .npz, folder of clouds, or one cloud")
    p.add_argument("--output", "-o", required=True, metavar="SUBJECT.json",
                   help="subject file to write ('-' for stdout)")
    p.add_argument("--frames", metavar="A:B",
                   help=f"frame numbers A (incl.) to B (excl.); default the first {d.seconds:g} s")
    p.add_argument("--viewpoint", metavar="X,Y,Z", help="sensor position (metres)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--count", type=int, default=d.count,
                   help=f"frames in the joint fit (default {d.count})")
    p.add_argument("--candidates", type=int,
                   help=f"frames tracked to choose them from (default {d.candidates}, or "
                   "--count if more)")
    p.add_argument("--particles", type=int, default=d.particles,
                   help=f"swarm size of the pose fits (default {d.particles})")
    p.add_argument("--rounds", type=int, default=d.rounds,
                   help=f"pose re-fit + joint fit rounds (default {d.rounds})")
    p.add_argument("--scale", type=float, default=1.0, help="coordinate scale (0.001 for mm)")
    p.add_argument("--sensor-frame", action="store_true",
                   help="the clouds are in the camera's frame with the room in them, as for "
                   "'fit --sensor-frame' (implied for a depth folder)")
    p.add_argument("--threads", type=int, help="numba threads (default: all)")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress, only the table")
    p.add_argument("--parent-watch", action="store_true",
                   help="end when stdin closes (the program that started us has gone), "
                   "as 'fit --parent-watch' does")
    return p


def settings_from(args: argparse.Namespace) -> CalibrationSettings:
    given = args.candidates is not None
    if not given:  # the default, or as many as --count asks for
        args.candidates = max(CalibrationSettings.candidates, args.count)
    for name, lo, hi in (("count", 1, MAX_COUNT), ("candidates", 1, MAX_CANDIDATES),
                         ("particles", 2, MAX_PARTICLES), ("rounds", 0, MAX_ROUNDS)):
        v = getattr(args, name)
        if not lo <= v <= hi:
            raise UsageError(f"{PROG}: --{name} must be {lo}..{hi}; got {v}")
    if given and args.candidates < args.count:
        raise UsageError(f"{PROG}: --candidates ({args.candidates}) must be at least --count "
                         f"({args.count}): the joint fit's frames are chosen from them")
    if not 0 <= args.seed < 2**64:
        raise UsageError(f"{PROG}: --seed must be 0..2**64-1; got {args.seed}")
    return CalibrationSettings(count=args.count, candidates=args.candidates,
                               particles=args.particles, rounds=args.rounds, seed=args.seed)


def write_subject(result: CalibrationResult, output: str) -> None:
    text = json.dumps(result.to_json(), indent=2) + "\n"
    if output == "-":
        sys.stdout.write(text)
        sys.stdout.flush()
        return
    try:
        Path(output).write_text(text, encoding="utf-8")
    except OSError as exc:
        raise InputError(output, f"cannot write: {exc.strerror or exc}") from None


def _calibrate(args) -> int:
    """Calibrate the subject for the parsed options."""
    s = settings_from(args)
    if args.parent_watch:
        watch_parent()
    frames = parse_frames(args.frames, PROG)
    vp = parse_viewpoint(args.viewpoint, PROG)
    set_threads(args.threads, PROG)
    check_scale(PROG, args.scale)
    refuse_overwrite(PROG, args.output, input=args.input)
    check_writable(PROG, args.output)  # not after the calibration's minute
    from ..scene.take import open_take  # the readers: once the options are known good

    seq, _ = open_take(args.input, sensor_frame=args.sensor_frame, scale=args.scale,
                       seed=args.seed)

    def say(line: str) -> None:
        if not args.quiet:
            print(line, file=sys.stderr, flush=True)

    if not args.quiet:
        from ..calibration import kernel

        if compiling(kernel._kernel):  # the first frames wait for it: say so
            say(f"calibrate: {COMPILING_NOTE}")
    result = calibrate(seq, frames=frames, viewpoints=None if vp is None else [vp],
                       settings=s, report=say)
    print(result.table(), file=sys.stderr, flush=True)
    write_subject(result, args.output)
    return 0


def main(argv: list[str] | None = None) -> int:
    return command(argv, build_parser, _calibrate)
