"""``--chunks K``: fit K stretches of a long recording in parallel, then join them.

The sequence's selected frames are cut into K contiguous stretches.  Every stretch after
the first starts ``OVERLAP`` frames early, bootstrapped from scratch there; those lead-in
frames are fitted only to let the new track settle and are not written, so the written
track joins the previous stretch's without a seam of fresh bootstraps.  The first
stretch starts from ``--init`` when given.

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
        for job in jobs:
            owner = job.number % comm.size
            if comm.rank == owner:
                recs = fit_job(seq, job, subject, settings, init)
                if owner != 0:
                    comm.send(recs, dest=0, tag=job.number)
            if comm.rank == 0:
                yield from (recs if owner == 0 else comm.recv(source=owner, tag=job.number))
        return
    workers = max(1, min(len(jobs), os.cpu_count() or 1))
    threads = threads or max(1, (os.cpu_count() or 1) // workers)
    payloads = [(reopen, job, subject.to_json(), settings, init, threads) for job in jobs]
    ctx = mp.get_context("spawn")  # never fork a process that holds numba threads
    with cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        for recs in pool.map(_worker, payloads):  # in order, as each completes
            yield from recs
