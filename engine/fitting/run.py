"""The fit run: frames in, records out (engine.wire's ``header``, ``frame``, ``skip`` and
``end``), for one ``Tracker`` over a sequence, serial or under MPI (rank 0 reads and
writes; the other ranks lend their particles and yield ``None``).  No options parsing
here: the command line (engine.cli.fit) hands in plain values.
"""

from __future__ import annotations

import os
import signal
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import IO

import numpy as np

from .. import __version__, wire
from .. import skeleton as sk
from ..errors import InputError
from . import model
from .comm import SerialComm
from .settings import FitSettings, FrameFit
from .tracker import Tracker

FAULT_ENV = "HPSO_FAULT"  # test hook: "RANK:INDEX[:KIND]" at that frame index on that rank:
# KIND "raise" (default: an exception, the usual one-line failure), "exit" (os._exit(3):
# the rank vanishes without a word) or "kill" (SIGKILL): a rank dying under MPI.


# ---------------------------------------------------------------------------- records
def header_record(seq, subject: model.Subject, settings: FitSettings, n_frames: int, *,
                  source: str, ranks: int, threads: int | None, chunks: int,
                  frames: str | None, init: str | None, scale: float,
                  subject_source: str, extra: dict | None = None) -> dict:
    """The ``header``: dofs, limits, joints, limbs, the lengths and radii, every setting."""
    lo, hi = sk.limits()
    return {
        "type": "header", "version": wire.VERSION, "engine": f"hpso-mocap {__version__}",
        "dofs": list(sk.DOF_NAMES), "limits": {"lo": lo, "hi": hi},
        "joints": list(sk.JOINTS), "limbs": list(sk.LIMBS),
        "lengths": dict(zip(sk.LIMBS, map(float, subject.lengths))),
        "radii": dict(zip(sk.LIMBS, map(float, subject.radii))),
        "input": str(source), "frames_total": n_frames, "fps": seq.fps,
        "viewpoints": None if seq.viewpoints is None else np.asarray(seq.viewpoints).tolist(),
        "settings": dict(settings.to_json(), threads=threads, ranks=ranks,
                         chunks=chunks, frames=frames, init=init, scale=scale),
        "subject_source": subject_source,
        **(extra or {}),
    }


def frame_record(fit: FrameFit, number: int, index: int, notes: list[str],
                 kept: int | None = None) -> dict:
    rec = {
        "type": "frame", "frame": int(number), "index": int(index),
        "joints": {n: [float(v) for v in xyz] for n, xyz in zip(sk.JOINTS, fit.joints)},
        "params": [float(v) for v in fit.params],
        "cost": float(fit.cost), "iterations": int(fit.iterations),
        "seconds": round(float(fit.seconds), 6), "mode": fit.mode,
        "phases": [_clean(p) for p in fit.phases],
        "limb_cost": {n: float(v) for n, v in zip(sk.LIMBS, fit.limb_cost)},
    }
    if kept is not None:
        rec["kept"] = int(kept)
    if notes:
        rec["notes"] = list(notes)
    return rec


def _clean(p: dict) -> dict:
    return {k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in p.items()}


def end_record(n_fit: int, n_skip: int, t0: float, **extra) -> dict:
    """The ``end``: counts and wall seconds since ``t0`` (perf_counter), then ``extra``."""
    return {"type": "end", "frames": n_fit, "skipped": n_skip,
            "seconds": round(time.perf_counter() - t0, 3), **extra}


def mpi_stats(comm: SerialComm) -> dict | None:
    """What the swarm split cost, on rank 0: every rank's seconds inside collectives and
    bytes it sent (a collective: every rank calls it)."""
    stats = comm.gather((comm.comm_seconds, comm.bytes_sent), root=0)
    if comm.rank != 0:
        return None
    return {"ranks": comm.size, "comm_seconds": [round(s[0], 4) for s in stats],
            "bytes_sent": [int(s[1]) for s in stats]}


# ---------------------------------------------------------------------------- progress
class Progress:
    """At most about one line a second on stderr (and the last frame); ``first_skip`` is
    the reason of the first frame skipped (what the error says when no frame fits)."""

    def __init__(self, total: int, quiet: bool):
        self.total, self.quiet, self.t_last = total, quiet, 0.0
        self.t0 = time.perf_counter()
        self.first_skip: str | None = None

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


def progress_text(rec: dict) -> str:
    if rec["type"] == "skip":
        return f"frame {rec['frame']}: skipped ({rec['reason']})"
    return (f"frame {rec['frame']}: cost {rec['cost']:.4f}, {rec['iterations']} it, "
            f"{rec['seconds'] * 1e3:.1f} ms, {rec['mode']}")


# ---------------------------------------------------------------------------- running
def _fault(comm: SerialComm, index: int) -> None:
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


def skip_reason(seq, exc: InputError) -> str:
    """A skipped frame's reason: the problem, after the file's name where the frame is a
    file of its own (a folder of frames), so the skip record says which file."""
    own = getattr(seq, "source", None)
    if own is not None and exc.source != str(own):
        return f"{Path(exc.source).name}: {exc.problem}"
    return exc.problem


def _load(seq, i: int):
    """Position ``i``'s stateless part of a read: ``seq.load`` where the sequence splits
    its reads (a scene take: decode ahead, cut after the last fit), else the whole read."""
    try:
        return ("ok", seq.load(i) if hasattr(seq, "load") else seq.read(i))
    except InputError as exc:
        return ("skip", skip_reason(seq, exc))


def _finish(seq, i: int, got: tuple) -> tuple:
    """("ok", notes, kept, points) or ("skip", reason, None, None)."""
    if got[0] == "skip":
        return ("skip", got[1], None, None)
    try:
        fr = seq.finish(i, got[1]) if hasattr(seq, "load") else got[1]
    except InputError as exc:
        return ("skip", skip_reason(seq, exc), None, None)
    return ("ok", fr.notes, fr.kept, fr.points)


def _reads(seq, todo: list[int], rank: int) -> Iterator[tuple | None]:
    """What rank 0 reads for each position in ``todo``, the next frame loaded on a thread
    while the current one is fitted (decoding a depth frame costs about a third of a
    tracked frame's fit); the other ranks read nothing.  Each frame is finished (cut)
    only when it is its turn, after the previous frame's fit."""
    if rank != 0:
        yield from (None for _ in todo)
        return
    if not todo:
        return
    with ThreadPoolExecutor(1, thread_name_prefix="read-ahead") as pool:
        ahead = pool.submit(_load, seq, todo[0])
        for k, i in enumerate(todo):
            got = ahead.result()  # an unexpected error in the reader is raised here
            if k + 1 < len(todo):
                ahead = pool.submit(_load, seq, todo[k + 1])
            yield _finish(seq, i, got)


def iter_records(seq, todo: list[int], tracker: Tracker,
                 comm: SerialComm) -> Iterator[dict | None]:
    """Fit the frames at positions ``todo`` in order; yields each ``frame``/``skip``
    record (on rank 0; ``None`` on the others, which only lend their particles)."""
    for i, got in zip(todo, _reads(seq, todo, comm.rank)):
        number = int(seq.frames[i])
        msg = None if got is None else got[:3]
        msg = comm.bcast(msg)  # rank 0 reads; one decision for all
        _fault(comm, i)
        if msg[0] == "skip":
            tracker.skip()
            reason = msg[1]
        else:
            pts = comm.bcast_array(got[3] if comm.rank == 0 else None)  # once per frame
            result = tracker.fit(pts, i)
            reason = getattr(result, "reason", None)
        if comm.rank != 0:
            yield None
        elif reason is not None:
            if msg[0] == "ok" and hasattr(seq, "lost"):
                seq.lost()  # a scene take searches the person afresh
            yield {"type": "skip", "frame": number, "index": i, "reason": reason}
        else:
            if hasattr(seq, "observe_fit"):
                seq.observe_fit(result.joints)  # the next cut keeps this fit's cluster
            yield frame_record(result, number, i, msg[1], msg[2])


def write_records(out: IO[str] | None, records: Iterable[dict | None],
                  progress: Callable[[int, str], None]) -> tuple[int, int]:
    """Write the records (``None``s, other ranks' turns, are passed over) with progress;
    (frames fitted, frames skipped)."""
    n_fit = n_skip = done = 0
    for rec in records:
        if rec is None:
            continue
        done += 1
        wire.write(out, rec)
        if rec["type"] == "skip":
            n_skip += 1
            if isinstance(progress, Progress) and progress.first_skip is None:
                progress.first_skip = rec["reason"]
        else:
            n_fit += 1
        progress(done, progress_text(rec))
    return n_fit, n_skip


def fit_frames(seq, todo: list[int], tracker: Tracker, comm: SerialComm,
               out: IO[str] | None, progress: Callable[[int, str], None]) -> tuple[int, int]:
    """Fit the frames at positions ``todo`` in order, writing records on rank 0."""
    return write_records(out, iter_records(seq, todo, tracker, comm), progress)
