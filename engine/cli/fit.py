"""``python -m engine fit``: fit the model to a point-cloud sequence, writing JSON Lines.

The options are checked here (one ``UsageError`` line, exit 2), then the run is
``engine.fitting.run`` (one track; under ``mpiexec -n P`` the swarm split over P ranks)
or ``engine.fitting.chunks`` (``--chunks K``).  Every failure is one line on stderr and a
non-zero exit; lines already written stay valid (an ``error`` record is appended when
possible).  ``--help`` describes the options, the records and ``--init``.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import time
from pathlib import Path
from typing import IO

import numpy as np

from .. import skeleton as sk
from .. import wire
from ..errors import EngineError, InputError
from ..fitting import model
from ..fitting import run as fitrun
from ..fitting.comm import SerialComm, get_comm
from ..fitting.frames import select
from ..fitting.settings import FitSettings, OptionError, from_options, with_cost
from ..fitting.tracker import Tracker
from ..io.sequence import leading_count
from .common import (
    COMPILING_NOTE,
    Parser,
    UsageError,
    at_least,
    check_scale,
    check_writable,
    close_output,
    command,
    compiling,
    open_output,
    parse_frames,
    parse_viewpoint,
    parse_volume,
    refuse_overwrite,
    say,
    set_threads,
    watch_parent,
)

PROG = "python -m engine fit"


EPILOG = """\
INPUT is anything engine.io.open_sequence reads (a packed .npz, a folder of per-frame
clouds, or one cloud file).  --output - writes the records to stdout.

--frames A:B selects frames by their frame NUMBERS in the sequence (not positions):
A inclusive, B exclusive, like a Python slice; either end may be left out (10:, :50),
and a single number N means just frame N.

--init POSE.json warm-starts the first fitted frame from a pose instead of fitting it
from scratch: a JSON object with "params" (24 numbers, metres and degrees, in the
header's dof order, inside the limits) -- which is exactly a frame record of our own
output, so one line cut from an OUT.jsonl works too (a file with several records must
hold exactly one frame record).

Under mpiexec -n P the same command splits the swarm over P ranks (rank 0 reads and
writes); --chunks K instead fits K stretches of the sequence in parallel.  --threads N
sets numba's threads per process.

Records (engine.wire): a header (dofs, limits, joints, limbs, the lengths and radii
used, every setting), one frame per fitted frame, flushed as it is done (mode
bootstrap | track | recover | refine, the last the refined prediction with no swarm;
phases lists what ran: phase 1-5 the paper's phases, 0 the flat phase (or the refined
prediction), -1 a re-exploration of one dof group (recover/refine names it), "local" the
local search, lm the refinement's iterations that lowered the cost; start numbers a
bootstrap's independent runs), skip for a frame that cannot be fitted (unreadable, all
NaN, fewer than 30 points) with its reason, and end
(counts, wall seconds, swarm iterations, and under MPI every rank's communication
seconds and bytes sent).
"""


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog=PROG, description="Fit the 24-dof upper-body model to every frame of "
                "a point-cloud sequence and write the poses as JSON Lines.",
                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=EPILOG)
    p.add_argument("input", metavar="INPUT", help="sequence .npz, folder of clouds, or one cloud")
    p.add_argument("--output", "-o", required=True, metavar="OUT.jsonl",
                   help="output JSON Lines ('-' for stdout)")
    p.add_argument("--subject", metavar="SUBJECT.json", help="limb lengths and radii (metres)")
    p.add_argument("--no-calibrate", action="store_true",
                   help="without --subject, fit with the default lengths instead of "
                   "calibrating the subject from the recording first")
    p.add_argument("--particles", type=int, default=FitSettings.particles,
                   help=f"swarm size (default {FitSettings.particles})")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--cost", choices=("cylinder", "endpoints"), default="cylinder",
                   help="limb distance (default cylinder)")
    p.add_argument("--flat", action="store_true", help="all 24 dofs at once (no hierarchy)")
    # Tracking moves all 24 dofs at once by default (the bootstrap stays hierarchical).
    track = p.add_mutually_exclusive_group()
    track.add_argument("--track-hierarchical", action="store_true",
                       help="the paper's hierarchical phases on every tracked frame too "
                            "(default: one 24-dof phase per tracked frame)")
    track.add_argument("--track-flat", action="store_true",
                       help="the default (kept for old command lines): hierarchical bootstrap, "
                            "then all 24 dofs at once per tracked frame")
    p.add_argument("--viewpoint", metavar="X,Y,Z", help="sensor position (metres)")
    p.add_argument("--threads", type=int, help="numba threads per process (default: all)")
    p.add_argument("--frames", metavar="A:B", help="frame numbers A (incl.) to B (excl.)")
    p.add_argument("--init", metavar="POSE.json", help="warm-start the first frame from a pose")
    p.add_argument("--topology", choices=("global", "ring"), default="global",
                   help="neighbourhood of the velocity update (default global)")
    p.add_argument("--pso", choices=("constriction", "inertia"), default="constriction",
                   help="Clerc's constriction (default) or a decreasing inertia weight")
    p.add_argument("--max-iter", type=int, help="iteration cap per phase (bootstrap and track)")
    p.add_argument("--starts", type=int, default=FitSettings.starts,
                   help=f"independent runs when fitting from scratch (default {FitSettings.starts})")
    p.add_argument("--local-search", type=int, default=FitSettings.local_search, metavar="N",
                   help="compass-search iterations after the swarm (0: off; default "
                   f"{FitSettings.local_search})")
    refine = p.add_mutually_exclusive_group()
    refine.add_argument("--refine", type=int, metavar="N",
                        help="Levenberg-Marquardt iterations on the swarm's best after every "
                        f"phase (default {FitSettings.refine}; 0: the pure swarm)")
    refine.add_argument("--no-refine", action="store_true", help="the pure swarm (--refine 0)")
    p.add_argument("--track-gate", type=float, metavar="G",
                   help="keep a tracked frame's refined prediction without the swarm when "
                   "its cost is at most G times the recent frames' median and no limb's "
                   f"exceeds its own by G (default {FitSettings.track_gate:g}; 0: the "
                   "swarm on every frame)")
    p.add_argument("--scale", type=float, default=1.0, help="coordinate scale (0.001 for mm)")
    p.add_argument("--sensor-frame", action="store_true",
                   help="the clouds are in the camera's frame (OpenCV: x right, y down, z "
                   "forward, sensor at the origin), with the room in them: find the floor and "
                   "cut out the person (implied for a depth folder)")
    p.add_argument("--background", metavar="DEPTH_DIR",
                   help="an empty-room depth recording of the same camera")
    p.add_argument("--volume", metavar="XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX",
                   help="capture volume (world metres, Z up, floor at 0) that bounds the "
                   "person search")
    p.add_argument("--model-weight", type=float, help="weight of the model->data cost term")
    p.add_argument("--tau", type=float, help="cost truncation (metres)")
    p.add_argument("--max-points", type=int, default=FitSettings.max_points,
                   help="points used per frame (random subset above this)")
    p.add_argument("--swarm-points", type=int, default=FitSettings.swarm_points, metavar="N",
                   help="points the swarm of a tracked frame scores (every k-th; its "
                   f"refinement uses all; default {FitSettings.swarm_points}); 0: all")
    p.add_argument("--chunks", type=int, default=1, metavar="K",
                   help="fit K stretches of the sequence in parallel (default 1)")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress on stderr")
    p.add_argument("--parent-watch", action="store_true",
                   help="stop when stdin reaches end of file: the program that started the "
                   "engine holds a pipe to it, so the engine ends when that program does")
    return p


# ---------------------------------------------------------------------------- options
def load_init(path: str) -> np.ndarray:
    """The 24 params of ``--init`` (see --help for the accepted forms)."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, f"cannot read: {exc}") from None
    try:
        rec = json.loads(text)
    except ValueError:  # not one JSON value (or an integer past Python's digit limit)
        recs = []
        for n, line in enumerate(text.splitlines(), 1):
            if line.strip():
                try:
                    recs.append(json.loads(line))
                except ValueError as exc:
                    raise InputError(path, f"line {n} is not JSON: "
                                     f"{getattr(exc, 'msg', exc)}") from None
        frames = [r for r in recs if isinstance(r, dict) and r.get("type") == "frame"]
        if len(frames) != 1:
            raise InputError(path, f"holds {len(frames)} frame records; --init needs one "
                             "pose ({\"params\": [24 numbers]} or one frame record)") from None
        rec = frames[0]
    if not isinstance(rec, dict) or "params" not in rec:
        raise InputError(path, "expected a JSON object with \"params\": [24 numbers]")
    params = rec["params"]
    if not (isinstance(params, list) and len(params) == sk.N_DOF):
        raise InputError(path, f"\"params\" must be a list of {sk.N_DOF} numbers")
    for i, v in enumerate(params):
        if isinstance(v, int) and not isinstance(v, bool) and abs(v) > 10**9:
            raise InputError(path, f"params[{i}] ({sk.DOF_NAMES[i]}) is outside its limits "
                             f"{model.LO[i]:g}..{model.HI[i]:g} (a huge integer)")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise InputError(path, f"params[{i}] ({sk.DOF_NAMES[i]}) = {v!r} is not a "
                             "finite number")
        if not model.LO[i] - 1e-6 <= v <= model.HI[i] + 1e-6:
            raise InputError(path, f"params[{i}] ({sk.DOF_NAMES[i]}) = {v} is outside its "
                             f"limits {model.LO[i]:g}..{model.HI[i]:g}")
    return model.clip(np.array(params, dtype=np.float64))


def settings_from(args: argparse.Namespace) -> tuple[FitSettings, dict]:
    """FitSettings for the options (UsageError on a bad value) and the cost's keyword
    arguments (``engine.fitting.settings.from_options``)."""
    try:
        return from_options(
            particles=args.particles, seed=args.seed, cost=args.cost, flat=args.flat,
            track_hierarchical=args.track_hierarchical, topology=args.topology,
            pso=args.pso, max_iter=args.max_iter, starts=args.starts,
            local_search=args.local_search, max_points=args.max_points,
            swarm_points=args.swarm_points, refine=0 if args.no_refine else args.refine,
            track_gate=args.track_gate,
            model_weight=args.model_weight, tau=args.tau,
            viewpoint=parse_viewpoint(args.viewpoint, PROG))
    except OptionError as exc:
        raise UsageError(f"{PROG}: {exc}") from None


def settings_for(argv: list[str]) -> FitSettings:
    """The FitSettings (cost included) this command would fit with for ``argv``."""
    settings, cost_kw = settings_from(build_parser().parse_args(argv))
    return with_cost(settings, cost_kw)


def calibration_stretch(seq, todo: list[int]) -> tuple[int, int] | None:
    """The first seconds of the selected frames, as frame numbers (B exclusive)."""
    from ..calibration.settings import CalibrationSettings

    if not todo:
        return None
    nums = seq.frames[todo]
    n = leading_count(nums, CalibrationSettings().seconds, seq.fps)
    return int(nums[0]), int(nums[n - 1]) + 1


def start_subject(args, seq, todo: list[int], settings: FitSettings, reopen, comm):
    """Without --subject: (subject to fit with now, its source, the background calibration
    or None; True on the MPI ranks other than 0).  The fit starts at once with the default
    proportions while ``engine.calibration.online`` calibrates beside rank 0 and decides.
    With --chunks the decision is made first and the chunks fit with its subject."""
    from ..calibration import online  # scipy: only if used

    vp = parse_viewpoint(args.viewpoint, PROG)
    job = (reopen, todo, calibration_stretch(seq, todo), None if vp is None else [vp],
           args.seed, settings)
    if args.chunks == 1:
        bg = None
        if comm.rank == 0:
            if not args.quiet:
                say("fit: no --subject given: fitting at once with the default proportions "
                    "while the subject is calibrated from the first seconds beside the fit "
                    "(--no-calibrate: the default lengths)")
            bg = online.Background(*job, 1)
        return model.Subject(), "default proportions (calibrating)", bg or True
    if not args.quiet and comm.rank == 0:
        say("fit: no --subject given: calibrating the subject from the recording first "
            "(--no-calibrate for the default lengths)")
    report = None if args.quiet else (lambda line: say(f"fit: {line}"))
    decision = online.decide(*job, report=report) if comm.rank == 0 else None
    decision = comm.bcast(decision)
    if not args.quiet and comm.rank == 0:
        say(f"fit: {decision['note']}")
    return model.Subject.from_mapping(decision["subject"], "calibration"), \
        decision["source"], None


def until(records, stop):
    """``records`` until ``stop()`` is true after one of them."""
    for rec in records:
        yield rec
        if stop():
            return


def subject_record(decision: dict) -> dict:
    return {"type": "subject", "lengths": decision["subject"]["lengths"],
            "radii": decision["subject"]["radii"], "source": decision["source"],
            "kept": decision["kept"], "costs": decision["costs"],
            "held_out": decision["held_out"], "note": decision.get("note", ""),
            "refit": decision["kept"] != "header", "calibration": decision["calibration"],
            "seconds": round(float(decision.get("seconds", 0.0)), 3)}


def relay(bg, args, out) -> None:
    """The background calibration's progress since the last call: on stderr (unless
    --quiet) and as ``status`` records (what the add-on shows while the fit waits)."""
    for line in bg.lines():
        wire.write(out, {"type": "status", "state": "calibrating", "message": line})
        if not args.quiet:
            say(f"fit: {line}")


def decision_of(bg, args, interim: str, out) -> dict:
    """Wait for the background calibration, relaying its progress (the calibrations left
    now side by side); a failure keeps the interim lengths."""
    if not bg.ready():
        if not args.quiet:
            say("fit: every frame fitted; waiting for the calibration to finish")
        bg.idle()
    try:
        while not bg.wait(0.5):
            relay(bg, args, out)
        relay(bg, args, out)
        decision = bg.result()
    except RuntimeError as exc:
        decision = {"kept": "header", "costs": {}, "held_out": 0, "calibration": None,
                    "note": f"calibration failed ({exc}): {interim} kept", "subject": None,
                    "source": interim}
    finally:
        bg.close()
    if not args.quiet:
        say(f"fit: {decision['note']}")
    return decision


def fit(args: argparse.Namespace, comm: SerialComm, out_holder: list) -> int:
    """Check the options, read the inputs, fit, write the records."""
    if args.parent_watch and comm.rank == 0:
        watch_parent()
    settings, cost_kw = settings_from(args)
    refuse_overwrite(PROG, args.output, input=args.input, subject=args.subject, init=args.init)
    if comm.rank == 0:
        check_writable(PROG, args.output)  # before the input is read and the kernels compile
    frames = parse_frames(args.frames, PROG)
    set_threads(args.threads, PROG, comm.size)
    at_least(PROG, "--chunks", args.chunks, 1)
    check_scale(PROG, args.scale)
    if settings.particles < comm.size:
        raise UsageError(f"{PROG}: {comm.size} ranks need at least {comm.size} particles; "
                         f"got --particles {settings.particles}")
    subject = model.Subject.load(args.subject) if args.subject else model.Subject()
    source = args.subject or "default"
    init = load_init(args.init) if args.init else None
    from ..scene.take import open_take  # the readers: once the options are known good

    volume = parse_volume(args.volume, PROG)
    reopen = functools.partial(open_take, args.input, sensor_frame=args.sensor_frame,
                               background=args.background, volume=volume, scale=args.scale,
                               seed=args.seed)
    seq, facts = reopen()
    todo = select(seq, frames, seq.source)
    settings = with_cost(settings, cost_kw)
    background = None
    if not args.subject and not args.no_calibrate:
        subject, source, background = start_subject(args, seq, todo, settings, reopen, comm)
    out: IO[str] | None = None
    if comm.rank == 0:
        out = out_holder[0] = open_output(args.output)
        wire.write(out, fitrun.header_record(
            seq, subject, settings, len(todo), source=args.input, ranks=comm.size,
            threads=args.threads, chunks=args.chunks, frames=args.frames, init=args.init,
            scale=args.scale, subject_source=source, extra=facts))
        if compiling():
            wire.write(out, {"type": "status", "state": "compiling",
                             "message": "compiling the engine, first run only"})
            if not args.quiet:  # the first frame waits for it: say so, not a silent wait
                say(f"fit: {COMPILING_NOTE}")
    progress = fitrun.Progress(len(todo), args.quiet or comm.rank != 0)
    t0 = out_holder[1]
    if args.chunks > 1:
        from ..fitting import chunks  # the worker pool's machinery: only when asked for

        recs = chunks.records(seq, todo, args.chunks, subject, settings, init, comm,
                              reopen=functools.partial(reopen_sequence, reopen),
                              threads=args.threads)
        end = fitrun.end_record(*fitrun.write_records(out, recs, progress), t0)
    else:
        tracker = Tracker(subject, settings, comm=comm, viewpoints=seq.viewpoints)
        if init is not None:
            tracker.set_pose(init)
        if background is None:
            n_fit, n_skip = fitrun.fit_frames(seq, todo, tracker, comm, out, progress)
            extra = {}
        else:
            n_fit, n_skip, tracker, extra = fit_calibrating(
                args, seq, todo, tracker, background, source, reopen, settings, init, out,
                progress, comm)
        end = fitrun.end_record(n_fit, n_skip, t0, swarm_iterations=tracker.swarm_iterations,
                                **extra)
        if comm.is_mpi:
            stats = fitrun.mpi_stats(comm)
            if stats is not None:
                end["mpi"] = stats
    if comm.rank == 0:
        wire.write(out, end)
    fitted = comm.bcast(end["frames"] if comm.rank == 0 else None)  # rank 0 counted
    if todo and fitted == 0:
        reason = comm.bcast(progress.first_skip if comm.rank == 0 else None)
        if len(todo) == 1 and reason:  # one frame: its problem is the file's
            raise InputError(args.input, reason)
        first = f"; the first: {reason}" if reason else ": see the skip records"
        raise InputError(args.input, f"not one of its {len(todo)} frames could be fitted "
                         f"({end['skipped']} skipped{first})")
    return 0


def fit_calibrating(args, seq, todo, tracker, bg, interim: str, reopen, settings, init,
                    out, progress, comm: SerialComm | None = None):
    """The fit without a subject file: the default lengths until the background decision
    (polled on rank 0, shared with every rank after each frame) keeps others, then every
    frame again from the first with those (their records supersede the first ones).
    Returns (frames, skipped, the tracker of the last pass, extra end-record fields); the
    counts are rank 0's."""
    comm = comm or SerialComm()

    def switch() -> bool:
        flag = False
        if comm.rank == 0 and bg.ready():
            try:
                flag = bg.result()["kept"] != "header"
            except RuntimeError:
                flag = False
        if comm.rank == 0:
            relay(bg, args, out)
        return bool(comm.bcast(flag)) if comm.size > 1 else flag

    records = fitrun.iter_records(seq, todo, tracker, comm)
    n_fit, n_skip = fitrun.write_records(out, until(records, switch), progress)
    extra = {"interim_frames": n_fit + n_skip}
    nothing = n_fit == 0 if comm.rank == 0 else None
    if comm.bcast(nothing) if comm.size > 1 else nothing:  # no frame fits: none to refit
        if comm.rank == 0:
            bg.close()
        return n_fit, n_skip, tracker, extra
    decision = None
    if comm.rank == 0:
        decision = decision_of(bg, args, interim, out)
        if decision["subject"] is None:
            decision["subject"] = tracker.subject.to_json()
        wire.write(out, subject_record(decision))
    decision = comm.bcast(decision) if comm.size > 1 else decision
    if decision["kept"] == "header":
        return n_fit, n_skip, tracker, extra
    subject = model.Subject.from_mapping(decision["subject"], decision["kept"])
    seq2 = reopen()[0]
    tracker = Tracker(subject, settings, comm=comm, viewpoints=seq2.viewpoints)
    if init is not None:
        tracker.set_pose(init)
    if not args.quiet and comm.rank == 0:
        say(f"fit: fitting every frame again from the first with the {decision['kept']} "
            "lengths")
    n_fit, n_skip = fitrun.fit_frames(seq2, todo, tracker, comm, out,
                                      fitrun.Progress(len(todo), args.quiet or comm.rank != 0))
    return n_fit, n_skip, tracker, extra


def reopen_sequence(opener: functools.partial):
    """The sequence ``opener`` (a partial of ``open_take``) opens: for chunk workers."""
    return opener()[0]


def main(argv: list[str] | None = None) -> int:
    # numba's OpenMP threads spin while they wait by default, which slows a machine
    # shared with Blender or other ranks.  Must be set before OpenMP starts.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    comm: list[SerialComm] = [SerialComm()]
    out_holder: list = [None, time.perf_counter()]

    def start(args: argparse.Namespace) -> int:
        comm[0] = get_comm()
        return fit(args, comm[0], out_holder)

    try:
        return command(argv, build_parser, start,
                       lambda message, code: _fail(comm[0], message, out_holder, code))
    finally:
        close_output(out_holder[0])


def _fail(comm: SerialComm, message: str, out_holder: list, code: int) -> int:
    """One line on stderr (rank-tagged under MPI), an ``error`` record when the output is
    open, and under MPI the end of every rank."""
    message = " ".join(str(message).split())  # one line
    if comm.size > 1:
        message = f"[rank {comm.rank}] {message}"
    say(message)  # if stderr has gone with its reader, the error record still says it
    out = out_holder[0]
    if out is not None:
        try:
            wire.write(out, {"type": "error", "message": message})
        except (OSError, ValueError, EngineError):  # e.g. the disk that failed is still full
            pass
    if comm.size > 1:
        close_output(out)
        out_holder[0] = None
        comm.abort(code)  # every rank ends; frames already written stay valid
    return code
