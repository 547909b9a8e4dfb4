"""``python -m engine fit``: fit the model to a point-cloud sequence, writing JSON Lines.

    python -m engine fit INPUT --output OUT.jsonl [--subject SUBJECT.json]
        [--particles N] [--seed S] [--cost cylinder|endpoints] [--flat | --track-hierarchical]
        [--viewpoint X,Y,Z] [--threads N] [--frames A:B] [--init POSE.json]
        [--topology global|ring] [--max-iter N] [--starts K] [--local-search N]
        [--scale F] [--model-weight W] [--tau M] [--chunks K] [--quiet]

INPUT is anything ``engine.io.open_sequence`` reads (a packed ``.npz``, a folder of
per-frame clouds, or one cloud file).  ``--output -`` writes the records to stdout.

``--frames A:B`` selects frames by their frame NUMBERS in the sequence (not positions):
A inclusive, B exclusive, like a Python slice; either end may be left out (``10:``,
``:50``), and a single number ``N`` means just frame N.

``--init POSE.json`` warm-starts the first fitted frame from a pose instead of fitting
it from scratch: a JSON object with ``"params"`` (24 numbers, metres and degrees, in the
header's dof order, inside the limits) -- which is exactly a ``frame`` record of our own
output, so one line cut from an OUT.jsonl works too (a file with several records must
hold exactly one ``frame`` record).

Under ``mpiexec -n P`` the same command splits the swarm over P ranks (rank 0 reads and
writes; see ``engine.fitting.comm``); ``--chunks K`` instead fits K stretches of the sequence in
parallel (``engine.fitting.chunks``).  ``--threads N`` sets numba's threads per process.

Records (engine.wire): a ``header`` (dofs, limits, joints, limbs, the lengths and radii
used, every setting), one ``frame`` per fitted frame, flushed as it is done (``mode``
"bootstrap" | "track" | "recover"; ``phases`` lists what ran: ``phase`` 1-5 the paper's
phases, 0 the flat phase, -1 a re-exploration of one dof group (``recover``/``refine``
names it), "local" the local search; ``start`` numbers a bootstrap's independent runs),
``skip`` for a frame that cannot be fitted (unreadable, all NaN, fewer than 30 points)
with its reason, and ``end`` (counts, wall seconds, swarm iterations, and under MPI every
rank's communication seconds and bytes sent).

Every failure is one line on stderr naming the file (and frame) and a non-zero exit;
lines already written to OUT stay valid (an ``error`` record is appended when possible).
"""

from __future__ import annotations

import _thread
import argparse
import dataclasses
import json
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import IO

import numpy as np

from .. import __version__, wire
from .. import skeleton as sk
from ..errors import EngineError, InputError
from ..fitting import model
from ..fitting.comm import SerialComm, get_comm
from ..fitting.hierarchy import StopRule
from ..fitting.swarm import PSOParams
from ..fitting.tracker import FitSettings, FrameFit, Tracker

PROG = "python -m engine fit"
FAULT_ENV = "HPSO_FAULT"  # test hook: "RANK:INDEX[:KIND]" at that frame index on that rank:
# KIND "raise" (default: an exception, the usual one-line failure), "exit" (os._exit(3):
# the rank vanishes without a word) or "kill" (SIGKILL): a rank dying under MPI.
_PARENT_GONE = threading.Event()  # set by the --parent-watch thread


class UsageError(EngineError):
    """A bad option value (exit code 2)."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, not argparse's usage + message
        raise UsageError(f"{PROG}: {message} (see --help)")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog=PROG, description="Fit the 24-dof upper-body model to every frame of "
                "a point-cloud sequence and write the poses as JSON Lines.",
                formatter_class=argparse.RawDescriptionHelpFormatter,
                epilog="--frames A:B selects frame NUMBERS, A inclusive, B exclusive.")
    p.add_argument("input", metavar="INPUT", help="sequence .npz, folder of clouds, or one cloud")
    p.add_argument("--output", "-o", required=True, metavar="OUT.jsonl",
                   help="output JSON Lines ('-' for stdout)")
    p.add_argument("--subject", metavar="SUBJECT.json", help="limb lengths and radii (metres)")
    p.add_argument("--no-calibrate", action="store_true",
                   help="without --subject, fit with the default lengths instead of "
                   "calibrating the subject from the recording first")
    p.add_argument("--particles", type=int, default=100, help="swarm size (default 100)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--cost", choices=("cylinder", "endpoints"), default="cylinder",
                   help="limb distance (default cylinder)")
    p.add_argument("--flat", action="store_true", help="all 24 dofs at once (no hierarchy)")
    # Tracking moves all 24 dofs at once by default (the bootstrap stays hierarchical):
    # measured as accurate as the paper's per-frame phases and 2-4x faster on real-mocap
    # clouds (bench/bench_fit.py).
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
    p.add_argument("--scale", type=float, default=1.0, help="coordinate scale (0.001 for mm)")
    p.add_argument("--model-weight", type=float, help="weight of the model->data cost term")
    p.add_argument("--tau", type=float, help="cost truncation (metres)")
    p.add_argument("--max-points", type=int, default=FitSettings.max_points,
                   help="points used per frame (random subset above this)")
    p.add_argument("--chunks", type=int, default=1, metavar="K",
                   help="fit K stretches of the sequence in parallel (default 1)")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress on stderr")
    p.add_argument("--parent-watch", action="store_true",
                   help="stop when stdin reaches end of file: the program that started the "
                   "engine holds a pipe to it, so the engine ends when that program does")
    return p


# ---------------------------------------------------------------------------- options
def parse_frames(text: str) -> tuple[int | None, int | None]:
    """'A:B' / 'A:' / ':B' / 'N' -> (A, B) frame numbers, B exclusive."""
    try:
        if ":" not in text:
            a = int(text)
            return a, a + 1
        left, right = text.split(":", 1)
        return (int(left) if left.strip() else None, int(right) if right.strip() else None)
    except ValueError:
        raise UsageError(f"{PROG}: --frames {text!r}: expected A:B, A:, :B or N "
                         "(frame numbers)") from None


def parse_viewpoint(text: str) -> tuple[float, float, float]:
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != 3 or not all(map(math.isfinite, vals)):
        raise UsageError(f"{PROG}: --viewpoint {text!r}: expected three finite numbers X,Y,Z")
    return vals  # type: ignore[return-value]


def load_init(path: str) -> np.ndarray:
    """The 24 params of ``--init`` (see the module docstring for the accepted forms)."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, f"cannot read: {exc}") from None
    try:
        rec = json.loads(text)
    except json.JSONDecodeError:
        recs = []
        for n, line in enumerate(text.splitlines(), 1):
            if line.strip():
                try:
                    recs.append(json.loads(line))
                except json.JSONDecodeError as exc:
                    raise InputError(path, f"line {n} is not JSON: {exc.msg}") from None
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
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise InputError(path, f"params[{i}] ({sk.DOF_NAMES[i]}) = {v!r} is not a "
                             "finite number")
        if not model.LO[i] - 1e-6 <= v <= model.HI[i] + 1e-6:
            raise InputError(path, f"params[{i}] ({sk.DOF_NAMES[i]}) = {v} is outside its "
                             f"limits {model.LO[i]:g}..{model.HI[i]:g}")
    return model.clip(np.array(params, dtype=np.float64))


def _positive(name: str, value: int | float | None, lo: float = 1) -> None:
    if value is not None and not (math.isfinite(value) and value >= lo):
        raise UsageError(f"{PROG}: {name} must be >= {lo:g}; got {value}")


def settings_from(args: argparse.Namespace) -> tuple[FitSettings, dict]:
    """FitSettings for the options (validated; UsageError on a bad value) and the cost's
    keyword arguments (engine.fitting.cost, which compiles kernels, is imported only once the
    inputs have been checked, so a mistyped path fails in a fraction of a second)."""
    _positive("--particles", args.particles, 2)
    _positive("--starts", args.starts, 1)
    _positive("--max-points", args.max_points, 10)
    _positive("--local-search", args.local_search, 0)
    _positive("--max-iter", args.max_iter, 2)
    if args.seed < 0:
        raise UsageError(f"{PROG}: --seed must be >= 0; got {args.seed}")
    if args.starts > 8:
        raise UsageError(f"{PROG}: --starts must be at most 8; got {args.starts}")
    cost_kw = {"kind": args.cost}
    if args.model_weight is not None:
        _positive("--model-weight", args.model_weight, 0)
        cost_kw["model_weight"] = args.model_weight
    if args.tau is not None:
        if not (math.isfinite(args.tau) and args.tau > 0):
            raise UsageError(f"{PROG}: --tau must be > 0; got {args.tau}")
        cost_kw["tau"] = args.tau
    base = FitSettings()
    boot, track, track_flat = base.bootstrap_stop, base.track_stop, base.track_flat_stop
    if args.max_iter is not None:
        def capped(rule: StopRule) -> StopRule:
            return StopRule(rule.window, rule.rel_slope, min(rule.min_iter, args.max_iter),
                            args.max_iter)

        boot, track, track_flat = capped(boot), capped(track), capped(track_flat)
    return dataclasses.replace(base,
        particles=args.particles, seed=args.seed, topology=args.topology, flat=args.flat,
        track_flat=not args.track_hierarchical,
        pso=PSOParams(kind=args.pso),
        bootstrap_stop=boot, track_stop=track, track_flat_stop=track_flat, starts=args.starts,
        local_search=args.local_search, max_points=args.max_points,
        viewpoint=parse_viewpoint(args.viewpoint) if args.viewpoint else None,
    ), cost_kw


def set_threads(n: int | None, comm: SerialComm) -> None:
    """numba threads for this process: ``--threads``, or under MPI the cores shared out
    among the ranks on this host (so 2 ranks on 2 cores do not run 4 threads)."""
    if n is None and comm.size <= 1:
        return
    import numba

    if n is None:
        local = next((int(os.environ[v]) for v in ("MPI_LOCALNRANKS",
                      "OMPI_COMM_WORLD_LOCAL_SIZE") if os.environ.get(v, "").isdigit()),
                     comm.size)
        n = max(1, min(numba.config.NUMBA_NUM_THREADS, (os.cpu_count() or 1) // local))

    top = numba.config.NUMBA_NUM_THREADS
    if not 1 <= n <= top:
        raise UsageError(f"{PROG}: --threads must be 1..{top}; got {n}")
    numba.set_num_threads(n)


def select(seq, frames: tuple[int | None, int | None] | None, source: str) -> list[int]:
    """Positions of the frames whose numbers fall in [A, B)."""
    if frames is None:
        return list(range(len(seq)))
    a, b = frames
    nums = seq.frames
    keep = np.ones(len(nums), dtype=bool)
    if a is not None:
        keep &= nums >= a
    if b is not None:
        keep &= nums < b
    idx = np.flatnonzero(keep).tolist()
    if not idx:
        lo, hi = (int(nums[0]), int(nums[-1])) if len(nums) else (0, -1)
        raise InputError(source, f"--frames {'' if a is None else a}:{'' if b is None else b}"
                         f" selects no frames (its frame numbers run {lo}..{hi})")
    return idx


# ---------------------------------------------------------------------------- records
def header_record(args, seq, subject, settings, n_frames, comm) -> dict:
    lo, hi = sk.limits()
    return {
        "type": "header", "version": wire.VERSION, "engine": f"hpso-mocap {__version__}",
        "dofs": list(sk.DOF_NAMES), "limits": {"lo": lo, "hi": hi},
        "joints": list(sk.JOINTS), "limbs": list(sk.LIMBS),
        "lengths": dict(zip(sk.LIMBS, map(float, subject.lengths))),
        "radii": dict(zip(sk.LIMBS, map(float, subject.radii))),
        "input": str(args.input), "frames_total": n_frames, "fps": seq.fps,
        "viewpoints": None if seq.viewpoints is None else np.asarray(seq.viewpoints).tolist(),
        "settings": dict(settings.to_json(), threads=args.threads, ranks=comm.size,
                         chunks=args.chunks, frames=args.frames,
                         init=args.init, scale=args.scale),
        "subject_source": getattr(args, "subject_source", None) or args.subject or "default",
    }


def frame_record(fit: FrameFit, number: int, index: int, notes: list[str]) -> dict:
    rec = {
        "type": "frame", "frame": int(number), "index": int(index),
        "joints": {n: [float(v) for v in xyz] for n, xyz in zip(sk.JOINTS, fit.joints)},
        "params": [float(v) for v in fit.params],
        "cost": float(fit.cost), "iterations": int(fit.iterations),
        "seconds": round(float(fit.seconds), 6), "mode": fit.mode,
        "phases": [_clean(p) for p in fit.phases],
        "limb_cost": {n: float(v) for n, v in zip(sk.LIMBS, fit.limb_cost)},
    }
    if notes:
        rec["notes"] = list(notes)
    return rec


def _clean(p: dict) -> dict:
    return {k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in p.items()}


class Progress:
    """At most about one line a second on stderr (and the last frame)."""

    def __init__(self, total: int, quiet: bool):
        self.total, self.quiet, self.t_last = total, quiet, 0.0
        self.t0 = time.perf_counter()

    def __call__(self, done: int, text: str) -> None:
        now = time.perf_counter()
        if self.quiet or (now - self.t_last < 1.0 and done != self.total):
            return
        self.t_last = now
        rate = done / max(now - self.t0, 1e-9)
        try:
            print(f"fit: {done}/{self.total} frames ({rate:.1f}/s) {text}", file=sys.stderr,
                  flush=True)
        except OSError:  # stderr closed with the program that read it: fit on
            pass


# ---------------------------------------------------------------------------- running
def _fault(comm, index: int) -> None:
    spec = os.environ.get(FAULT_ENV)
    if spec:
        rank, _, rest = spec.partition(":")
        at, _, kind = rest.partition(":")
        if int(rank) == comm.rank and int(at) == index:
            if kind == "exit":
                os._exit(3)
            if kind == "kill":
                os.kill(os.getpid(), signal.SIGKILL)
            raise RuntimeError(f"injected fault ({FAULT_ENV}) on rank {comm.rank} "
                               f"at frame index {index}")


def _watch_parent() -> None:
    """``--parent-watch``: whoever started us holds our stdin open (a pipe it never writes
    to); end of file means it has gone -- Blender quit or was killed -- so stop the way
    Ctrl-C does (one line, an error record, every MPI rank ends) instead of fitting on as
    an orphan.  Under mpiexec only rank 0 has the launcher's stdin."""

    def watch() -> None:
        try:
            # os.read on the descriptor, not sys.stdin: a daemon thread blocked inside a
            # buffered reader's lock aborts the interpreter at exit ("could not acquire
            # lock ... at interpreter shutdown").  What arrives is ignored; only EOF counts.
            while os.read(0, 65536):
                pass
        except OSError:
            pass
        _PARENT_GONE.set()
        _thread.interrupt_main()
        time.sleep(10.0)  # still here: the main thread is stuck (a long kernel, a dead peer)
        os._exit(130)

    threading.Thread(target=watch, name="hpso-parent-watch", daemon=True).start()


def run(args: argparse.Namespace, comm: SerialComm, out_holder: list) -> int:
    if args.parent_watch and comm.rank == 0:
        _watch_parent()
    settings, cost_kw = settings_from(args)
    frames = parse_frames(args.frames) if args.frames else None
    set_threads(args.threads, comm)
    _positive("--chunks", args.chunks, 1)
    if not (math.isfinite(args.scale) and args.scale > 0):
        raise UsageError(f"{PROG}: --scale must be > 0; got {args.scale}")
    if settings.particles < comm.size:
        raise UsageError(f"{PROG}: {comm.size} ranks need at least {comm.size} particles; "
                         f"got --particles {settings.particles}")
    subject = model.Subject.load(args.subject) if args.subject else model.Subject()
    init = load_init(args.init) if args.init else None
    from .. import io

    seq = io.open_sequence(args.input, scale=args.scale)
    todo = select(seq, frames, seq.source)
    if not args.subject and not args.no_calibrate:
        subject = calibrated_subject(args, seq, todo, comm)
    from ..fitting.cost import CostSettings

    settings = dataclasses.replace(settings, cost=CostSettings(**cost_kw))
    if args.chunks > 1:
        from ..fitting import chunks

        return chunks.run(args, comm, seq, todo, subject, settings, init, out_holder)
    out = _open_output(args, comm, out_holder)
    if comm.rank == 0:
        wire.write(out, header_record(args, seq, subject, settings, len(todo), comm))
    tracker = Tracker(subject, settings, comm=comm, viewpoints=seq.viewpoints)
    if init is not None:
        tracker.set_pose(init)
    n_fit, n_skip = fit_frames(seq, todo, tracker, comm, out, Progress(len(todo), args.quiet
                                                                         or comm.rank != 0))
    end = {"type": "end", "frames": n_fit, "skipped": n_skip,
           "seconds": round(time.perf_counter() - out_holder[1], 3),
           "swarm_iterations": tracker.swarm_iterations}
    if comm.is_mpi:
        # What the split cost: every rank's time inside collectives and bytes it sent.
        stats = comm.comm.gather((comm.comm_seconds, comm.bytes_sent), root=0)
        if comm.rank == 0:
            end["mpi"] = {"ranks": comm.size,
                          "comm_seconds": [round(s_[0], 4) for s_ in stats],
                          "bytes_sent": [int(s_[1]) for s_ in stats]}
    if comm.rank == 0:
        wire.write(out, end)
    return 0


def calibrated_subject(args, seq, todo: list[int], comm) -> model.Subject:
    """Without --subject: the subject estimated from the first seconds of the selected
    frames (``engine.calibration.calibrate``), on rank 0 and shared; ``--no-calibrate`` skips it."""
    from ..calibration import calibrate

    data = None
    if comm.rank == 0:
        print("fit: no --subject given: calibrating the subject from the recording first "
              "(--no-calibrate for the default lengths)", file=sys.stderr, flush=True)
        nums = seq.frames[todo]
        n = max(1, int(round(calibrate.CalibrationSettings().seconds * (seq.fps or 30.0))))
        vp = [parse_viewpoint(args.viewpoint)] if args.viewpoint else None
        res = calibrate.calibrate(
            seq, frames=(int(nums[0]), int(nums[min(n, len(nums)) - 1]) + 1), viewpoints=vp,
            seed=args.seed, report=(lambda line: None) if args.quiet else
            (lambda line: print(line, file=sys.stderr, flush=True)))
        if not args.quiet:
            print(res.table(), file=sys.stderr, flush=True)
        data = res.to_json()
    data = comm.bcast(data)
    args.subject_source = data["source"]
    return model.Subject.from_mapping(data, "calibration")


def _open_output(args, comm, out_holder: list) -> IO[str] | None:
    if comm.rank != 0:
        return None
    if args.output == "-":
        out = sys.stdout
    else:
        try:
            out = OutputFile(open(args.output, "w", encoding="utf-8"),  # noqa: SIM115
                             args.output)  # closed in main
        except OSError as exc:
            raise InputError(args.output, f"cannot write: {exc.strerror or exc}") from None
    out_holder[0] = out
    return out


class OutputFile:
    """The output file: a failed write (disk full, quota, file-size limit) becomes one
    ``InputError`` naming the file (one line, exit 1), and closing after it -- which retries
    the flush -- is not a second error.  The lines written before it stay valid."""

    def __init__(self, fh: IO[str], name: str):
        self._fh, self.name = fh, str(name)

    def _failed(self, exc: OSError) -> InputError:
        return InputError(self.name, f"cannot write: {exc.strerror or exc}")

    def write(self, text: str) -> int:
        try:
            return self._fh.write(text)
        except OSError as exc:
            raise self._failed(exc) from None

    def flush(self) -> None:
        try:
            self._fh.flush()
        except OSError as exc:
            raise self._failed(exc) from None

    def close(self) -> None:
        try:
            self._fh.close()
        except OSError:
            pass  # the write that failed has said so


def iter_records(seq, todo: list[int], tracker: Tracker, comm: SerialComm):
    """Fit the frames at positions ``todo`` in order; yields each ``frame``/``skip``
    record (on rank 0; ``None`` on the others, which only lend their particles)."""
    for i in todo:
        number = int(seq.frames[i])
        msg = fr = None
        if comm.rank == 0:
            try:
                fr = seq.read(i)
                msg = ("ok", fr.notes)
            except InputError as exc:
                msg = ("skip", exc.problem)
        msg = comm.bcast(msg)  # rank 0 reads; one decision for all
        _fault(comm, i)
        if msg[0] == "skip":
            tracker.skip()
            reason = msg[1]
        else:
            pts = comm.bcast_array(fr.points if comm.rank == 0 else None)  # once per frame
            result = tracker.fit(pts, i)
            reason = getattr(result, "reason", None)
        if comm.rank != 0:
            yield None
        elif reason is not None:
            yield {"type": "skip", "frame": number, "index": i, "reason": reason}
        else:
            yield frame_record(result, number, i, msg[1])


def progress_text(rec: dict) -> str:
    if rec["type"] == "skip":
        return f"frame {rec['frame']}: skipped ({rec['reason']})"
    return (f"frame {rec['frame']}: cost {rec['cost']:.4f}, {rec['iterations']} it, "
            f"{rec['seconds'] * 1e3:.1f} ms, {rec['mode']}")


def fit_frames(seq, todo: list[int], tracker: Tracker, comm: SerialComm,
               out: IO[str] | None, progress: Progress) -> tuple[int, int]:
    """Fit the frames at positions ``todo`` in order, writing records on rank 0."""
    n_fit = n_skip = 0
    for done, rec in enumerate(iter_records(seq, todo, tracker, comm), 1):
        if rec is None:
            continue
        wire.write(out, rec)
        if rec["type"] == "skip":
            n_skip += 1
        else:
            n_fit += 1
        progress(done, progress_text(rec))
    return n_fit, n_skip


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    # numba's OpenMP threads spin while they wait by default; on a machine shared with
    # Blender or other ranks that made the 2-thread fit 3x slower than 1 thread
    # (measured: 159 vs 47 ms/frame under load).  Must be set before OpenMP starts.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    comm: SerialComm = SerialComm()
    out_holder: list = [None, time.perf_counter()]
    code = 0
    try:
        try:
            args = build_parser().parse_args(argv)
        except SystemExit as exc:  # --help
            return int(exc.code or 0)
        comm = get_comm()
        code = run(args, comm, out_holder)
    except UsageError as exc:
        code = _fail(comm, str(exc), out_holder, 2)
    except EngineError as exc:
        code = _fail(comm, f"error: {exc}", out_holder, 1)
    except KeyboardInterrupt:
        code = _fail(comm, "stopped: the program that started the engine has gone (stdin "
                     "closed; --parent-watch)" if _PARENT_GONE.is_set() else "interrupted",
                     out_holder, 130)
    except MemoryError:
        code = _fail(comm, "error: out of memory", out_holder, 1)
    except Exception as exc:  # never a traceback; HPSO_DEBUG=1 shows one
        if os.environ.get("HPSO_DEBUG"):
            raise
        code = _fail(comm, f"internal error: {type(exc).__name__}: {exc}", out_holder, 1)
    finally:
        out = out_holder[0]
        if out is not None and out is not sys.stdout:
            out.close()
    return code


def _fail(comm: SerialComm, message: str, out_holder: list, code: int) -> int:
    message = " ".join(str(message).split())  # one line
    if comm.size > 1:
        message = f"[rank {comm.rank}] {message}"
    try:
        print(message, file=sys.stderr, flush=True)
    except OSError:  # stderr gone with its reader: the error record below still says it
        pass
    out = out_holder[0]
    if out is not None:
        try:
            wire.write(out, {"type": "error", "message": message})
        except (OSError, ValueError, EngineError):  # e.g. the disk that failed is still full
            pass
    if comm.size > 1:
        if out is not None and out is not sys.stdout:
            out.close()
            out_holder[0] = None
        comm.abort(code)  # every rank ends; frames already written stay valid
    return code
