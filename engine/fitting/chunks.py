"""``--chunks K``: fit K stretches of a long recording in parallel, then join them.

The sequence's selected frames are cut into K contiguous stretches.  Every stretch after
the first starts ``OVERLAP`` frames early, bootstrapped from scratch there; those lead-in
frames are fitted only to let the new track settle and are not written, so the written
track joins the previous stretch's without a seam of fresh bootstraps.  The first
stretch starts from ``--init`` when given.  A bootstrap can still settle on a wrong pose
(an arm lost where the stretch begins with it raised): where a stretch's first frames cost
``JOIN_RATIO`` times what the previous stretch's last ones did, it is fitted again, in
order, warm-started from the previous stretch's last pose, and the lower-cost of the two
is kept (``rejoin``).

Who fits what: under ``mpiexec -n P`` (P > 1) stretch k goes to rank k mod P, each rank
fitting its stretches with the whole swarm on its own; otherwise a pool of
``min(K, cores)`` worker processes.  Rank 0 (or the parent) writes the records in
sequence order, a stretch at a time as each is finished (so records arrive in bursts,
not one per frame).  Random streams are keyed to the frame index, so a stretch's fit is
the same whichever process fits it.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from . import model
from .comm import SerialComm
from .run import iter_records
from .settings import FitSettings
from .tracker import Tracker

OVERLAP = 5  # lead-in frames of every stretch after the first
JOIN = 3  # frames each side of a join whose costs are compared
JOIN_RATIO = 1.5  # a stretch starting this much dearer than the last one ended is refitted


@dataclass(frozen=True)
class Job:
    """One stretch: positions to fit, and from which of them records are kept."""

    number: int
    positions: tuple[int, ...]
    keep_from: int  # index into positions of the first written frame


def plan(todo: list[int], k: int, overlap: int = OVERLAP) -> list[Job]:
    """Cut ``todo`` into at most ``k`` contiguous stretches (each >= 1 frame)."""
    k = max(1, min(k, len(todo)))
    bounds = np.linspace(0, len(todo), k + 1).round().astype(int)
    jobs = []
    for j in range(k):
        a, b = int(bounds[j]), int(bounds[j + 1])
        lead = 0 if j == 0 else min(overlap, a)
        jobs.append(Job(j, tuple(todo[a - lead:b]), lead))
    return jobs


def fit_job(seq, job: Job, subject: model.Subject, settings: FitSettings,
            init: np.ndarray | None) -> list[dict]:
    """The records of one stretch, fitted with the whole swarm in this process."""
    tracker = Tracker(subject, settings, comm=SerialComm(), viewpoints=seq.viewpoints)
    if init is not None and job.number == 0:
        tracker.set_pose(init)
    recs = list(iter_records(seq, list(job.positions), tracker, SerialComm()))
    return recs[job.keep_from:]


def _costs(recs: list[dict]) -> list[float]:
    return [r["cost"] for r in recs if r["type"] == "frame"]


def rejoin(seq, job: Job, recs: list[dict], before: list[dict], subject: model.Subject,
           settings: FitSettings) -> list[dict]:
    """Stretch ``job``'s records ``recs``, or, where they begin ``JOIN_RATIO`` times dearer
    than ``before`` (the previous stretch's records) ended, its frames fitted again in this
    process warm-started from ``before``'s last pose, if that costs less over the stretch."""
    ended, begins = _costs(before)[-JOIN:], _costs(recs)[:JOIN]
    if not ended or not begins or np.median(begins) <= JOIN_RATIO * np.median(ended):
        return recs
    last = next(r for r in reversed(before) if r["type"] == "frame")
    tracker = Tracker(subject, settings, comm=SerialComm(), viewpoints=seq.viewpoints)
    tracker.set_pose(np.asarray(last["params"], dtype=np.float64))
    again = list(iter_records(seq, list(job.positions[job.keep_from:]), tracker, SerialComm()))
    if _costs(again) and np.mean(_costs(again)) < np.mean(_costs(recs) or [np.inf]):
        return again
    return recs


def _joined(seq, per_job, subject: model.Subject, settings: FitSettings) -> Iterator[dict]:
    """The records of ``per_job`` ((job, records) in order), each stretch ``rejoin``ed to
    the one before."""
    before: list[dict] = []
    for job, recs in per_job:
        if before and job.keep_from > 0:
            recs = rejoin(seq, job, recs, before, subject, settings)
        before = recs if _costs(recs) else before
        yield from recs


def _worker(payload: tuple) -> list[dict]:
    """Pool entry point: reopen the input (nothing big crosses processes) and fit."""
    reopen, job, subject_json, settings, init, threads = payload
    if threads:
        import numba

        numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
    seq = reopen()
    subject = model.Subject.from_mapping(subject_json)
    return fit_job(seq, job, subject, settings, init)


def records(seq, todo: list[int], k: int, subject: model.Subject, settings: FitSettings,
            init: np.ndarray | None, comm: SerialComm, *, reopen: Callable[[], object],
            threads: int | None) -> Iterator[dict]:
    """``fit --chunks K``: the ``frame``/``skip`` records in sequence order, on rank 0 (the
    other ranks yield nothing).  ``reopen()`` opens the input again in a pool worker: a
    picklable callable, e.g. ``functools.partial(engine.io.open_sequence, path)``."""
    jobs = plan(todo, k)
    if comm.size > 1:
        def ranked() -> Iterator[tuple[Job, list[dict]]]:
            for job in jobs:
                owner = job.number % comm.size
                recs = None
                if comm.rank == owner:
                    recs = fit_job(seq, job, subject, settings, init)
                    if owner != 0:
                        comm.send(recs, dest=0, tag=job.number)
                if comm.rank == 0:
                    yield job, (recs if owner == 0 else comm.recv(source=owner, tag=job.number))

        stream = ranked()
        if comm.rank != 0:
            for _ in stream:  # the other ranks fit their stretches and send them
                pass
            return
        yield from _joined(seq, stream, subject, settings)
        return
    workers = max(1, min(len(jobs), os.cpu_count() or 1))
    threads = threads or max(1, (os.cpu_count() or 1) // workers)
    payloads = [(reopen, job, subject.to_json(), settings, init, threads) for job in jobs]
    ctx = mp.get_context("spawn")  # never fork a process that holds numba threads
    with cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        # in order, as each completes
        yield from _joined(seq, zip(jobs, pool.map(_worker, payloads)), subject, settings)
