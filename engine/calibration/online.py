"""The subject when no subject file is given: fit at once, calibrate beside, keep the better.

* The fit starts at once with the default proportions.
* ``decide``: ``calibrate`` on the first seconds (once per seed of ``SEEDS``; one that fits
  its own frames worse than the default proportions is dropped), then the
  candidates (each calibrated subject, the default proportions at a few global scales)
  tracked with the fit's own settings over a validation window (the calibration stretch and
  a second after it); one is kept instead of the default only if its mean cost over the
  window's frames that no calibration used (held out) is lower by ``MARGIN``.  A pure
  function of its inputs and seeds: returns a plain dict.
* ``Background``: the same decision in spawned processes (numba threads given), polled
  between frames: the calibrations one after the other while the fit runs, side by side
  once it only waits (``idle``), their progress relayed; killed with their parent.

The caller fits every frame again from the first when the decision keeps another subject,
so the final records never depend on when the decision came.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import multiprocessing.connection
import os
import signal
import threading
import time

import numpy as np

from ..errors import EngineError
from ..fitting import model
from ..fitting.comm import SerialComm
from ..fitting.settings import FitSettings
from ..fitting.tracker import Tracker
from ..io.sequence import leading_count
from .layout import DEF_LEN, DEF_RAD
from .settings import CalibrationSettings

MARGIN = 0.01  # the calibrated lengths must lower the held-out mean cost by 1 %
AFTER = 1.0    # seconds of frames after the calibration stretch in the validation window
# Calibrations from different seeds, each a candidate: one calibration's lengths depend on
# its pose fits' luck (docs/calibration.md), and the held-out cost picks the better.
SEEDS = (0, 1)


def scaled(scale: float) -> model.Subject:
    """The default proportions times ``scale``."""
    return model.Subject(lengths=DEF_LEN * scale, radii=DEF_RAD * scale)


def window(seq, todo: list[int], seconds: float) -> list[int]:
    """Positions of the validation window: the calibration stretch and ``AFTER`` s more."""
    return todo[:leading_count(seq.frames[todo], seconds + AFTER, seq.fps)]


def mean_cost(seq, positions: list[int], subject: model.Subject, settings: FitSettings,
              held: set[int]) -> tuple[float, int]:
    """Track ``positions`` with ``subject``; (mean cost over the held-out positions
    fitted, how many)."""
    from ..fitting.run import iter_records  # the fit loop itself, scene cut included

    tracker = Tracker(subject, settings, viewpoints=seq.viewpoints)
    costs = [rec["cost"] for rec in iter_records(seq, positions, tracker, SerialComm())
             if rec["type"] == "frame" and rec["index"] in held]
    return (float(np.mean(costs)) if costs else np.inf), len(costs)


def candidates(scales) -> dict[str, model.Subject]:
    """The default proportions at each global scale, named as the records name them."""
    return {name_of(sc): scaled(sc) for sc in scales}


def name_of(scale: float) -> str:
    return "default proportions" if scale == 1.0 else f"default proportions x {scale:.2f}"


def calibrated_name(extra: int) -> str:
    """The candidate calibrated with seed + ``extra`` (``SEEDS``)."""
    return "calibrated" if extra == 0 else f"calibrated (seed + {extra})"


def calibrate_one(opener, frames: tuple[int, int] | None, viewpoints, seed: int, extra: int,
                  report=None) -> tuple[str, object, str]:
    """The calibration of seed + ``extra`` (one of ``SEEDS``) on the stretch ``frames``:
    (its candidate name, its ``CalibrationResult`` or None, why it is no candidate: "" if
    it is one).  ``report(line)`` hears its progress, each line led by the name."""
    from .calibrate import calibrate  # scipy: only when used

    name = calibrated_name(extra)

    def say(line: str) -> None:
        if report is not None:
            report(f"{name}: {line.removeprefix('calibrate: ')}")

    try:
        res = calibrate(opener()[0], frames=frames, viewpoints=viewpoints, seed=seed + extra,
                        report=say)
    except EngineError as exc:
        return name, None, f"{name}: calibration failed ({exc}); "
    if res.warning:  # worse than where it started on its own frames
        return name, None, (f"{name}: fits its own frames worse than the default proportions "
                            f"({res.cost_calibrated:.4f} against {res.cost_initial:.4f}), "
                            "not a candidate; ")
    return name, res, ""


def compare(opener, todo: list[int], outcomes: list[tuple], seed: int, settings: FitSettings,
            report=None) -> dict:
    """The decision from ``calibrate_one``'s ``outcomes`` (in ``SEEDS`` order): the
    calibrated subjects and the default proportions at each of
    ``CalibrationSettings.scales`` tracked over the validation window and compared on its
    held-out frames (those no calibration used; if there are none, only the first
    calibration competes).  The fit started with the unscaled default ("header"); another
    candidate is kept only if its held-out mean cost is lower by ``MARGIN``.  Returns
    {"kept": "header" | a candidate's name, "subject": its json, "source": str, "costs":
    {name: mean cost} (the candidates that fitted a held-out frame; the header kept if it
    fitted none), "held_out": n, "calibration": the subject json of the calibration of the
    lowest held-out cost (the first if none was compared) or None, "note": str}."""
    cs = CalibrationSettings(seed=seed)
    header = name_of(1.0)
    out = {"kept": "header", "subject": scaled(1.0).to_json(), "costs": {}, "held_out": 0,
           "calibration": None, "source": header}
    seq = opener()[0]
    subjects = candidates(cs.scales)
    used: set[int] = set()
    results = {}
    failed = ""
    for name, res, why in outcomes:
        failed += why
        if res is not None:
            results[name] = res
            used |= {int(n) for n in res.frames}
            subjects[name] = res.subject
    if results:
        out["calibration"] = next(iter(results.values())).to_json()
    positions = window(seq, todo, cs.seconds)
    held = {i for i in positions if int(seq.frames[i]) not in used}
    if not held and len(results) > 1:  # a short take: only the first calibration competes
        first = next(iter(results))
        for name in list(results)[1:]:
            del results[name], subjects[name]
        used = {int(n) for n in results[first].frames}
        held = {i for i in positions if int(seq.frames[i]) not in used}
    if not held:
        out.update(note=f"{failed}no held-out frame to compare on: {header} kept")
        return out
    if report is not None:
        report(f"comparing {len(subjects)} candidates' lengths on {len(held)} frames no "
               "calibration used")
    vs = dataclasses.replace(settings, seed=seed)
    costs, n, unfitted = {}, 0, []
    for name, subject in subjects.items():
        cost, count = mean_cost(opener()[0], positions, subject, vs, held)
        if count:
            costs[name], n = cost, count
        else:
            unfitted.append(name)
    if unfitted:
        failed += f"no held-out frame fitted with {', '.join(unfitted)}; "
    if header not in costs:  # nothing to beat: the lengths the fit started with stay
        out.update(note=f"{failed}{header} kept")
        return out
    out["costs"], out["held_out"] = costs, n
    best = min(costs, key=costs.get)
    calibrated = [k for k in results if k in costs]
    if calibrated:  # the calibration reported: the best calibrated one
        out["calibration"] = results[min(calibrated, key=costs.get)].to_json()
    if best != header and costs[best] < (1.0 - MARGIN) * costs[header]:
        out.update(kept=best, subject=subjects[best].to_json(),
                   source=results[best].source if best in results else best)
        verdict = f"{best} kept"
    else:
        verdict = f"{header} kept"
    listed = ", ".join(f"{v:.4f} ({k})" for k, v in costs.items())
    out["note"] = f"{failed}held-out mean cost over {n} frames: {listed}: {verdict}"
    return out


def decide(opener, todo: list[int], frames: tuple[int, int] | None, viewpoints,
           seed: int, settings: FitSettings, threads: int | None = None,
           report=None) -> dict:
    """Calibrate (seed + each of ``SEEDS``, one after the other), then ``compare``; its
    dict with "seconds" added.  ``opener()`` gives ``(sequence, facts)`` afresh
    (``engine.scene.take``); ``frames`` is the calibration stretch (frame numbers, B
    exclusive); ``report(line)`` hears the progress.  ``Background`` makes the same
    decision in spawned processes."""
    _set_threads(threads)
    t0 = time.perf_counter()
    outcomes = [calibrate_one(opener, frames, viewpoints, seed, extra, report)
                for extra in SEEDS]
    out = compare(opener, todo, outcomes, seed, settings, report)
    out["seconds"] = time.perf_counter() - t0
    return out


def _set_threads(threads: int | None) -> None:
    if threads:
        import numba

        numba.set_num_threads(min(int(threads), numba.config.NUMBA_NUM_THREADS))


# ---------------------------------------------------------------------------- background
def _child(conn, parent: int, threads: int | None, fn, args: tuple) -> None:
    """A spawned process: ``fn(*args, report=...)``, its progress lines ("say", line) and
    then its value ("ok", value) or an error line ("error", text) sent back.  Ctrl-C in a
    terminal reaches the whole process group: the parent says "interrupted" and ends its
    parts, so a part ignores it (no traceback of its own)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    def watch() -> None:  # ends with its parent, however the parent ended
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, daemon=True).start()
    try:
        _set_threads(threads)
        conn.send(("ok", fn(*args, report=lambda line: conn.send(("say", line)))))
    except Exception as exc:  # noqa: BLE001 -- any failure becomes the parent's one line
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
    finally:
        conn.close()


class _Task:
    """One function in a spawned process; ``poll`` collects what it sent."""

    def __init__(self, ctx, threads: int | None, fn, args: tuple):
        self.conn, child = ctx.Pipe(duplex=False)
        self.proc = ctx.Process(target=_child, args=(child, os.getpid(), threads, fn, args),
                                daemon=True, name="hpso-calibrate")
        self.proc.start()
        child.close()
        self.got: tuple | None = None  # ("ok", value) or ("error", text)

    def poll(self) -> list[str]:
        """The progress lines sent since the last call (and the end, if it came)."""
        lines = []
        while self.got is None and self.conn.poll():
            try:
                kind, value = self.conn.recv()
            except EOFError:
                kind, value = "error", (f"the calibration process ended (exit "
                                        f"{self.proc.exitcode})")
            if kind == "say":
                lines.append(value)
            else:
                self.got = (kind, value)
                self.proc.join(5)
        return lines

    def close(self) -> None:
        if self.proc.is_alive():
            self.proc.terminate()
            self.proc.join(5)
        self.conn.close()


class Background:
    """``decide`` in spawned processes, polled between frames: the first calibration at
    once, each next one when the one before it ends, or at once, side by side, when the
    caller says it is ``idle`` (the fit is done and only waits); then ``compare``.  The
    same decision as ``decide``'s, whenever each part ran.  ``ready()`` polls,
    ``lines()`` gives the progress heard, ``wait`` blocks a while, ``result()`` until
    the end."""

    calibrate_one = staticmethod(calibrate_one)  # the parts each process runs
    compare = staticmethod(compare)

    def __init__(self, opener, todo: list[int], frames: tuple[int, int] | None, viewpoints,
                 seed: int, settings: FitSettings, threads: int | None = None):
        self._ctx = multiprocessing.get_context("spawn")
        self._calib = (opener, frames, viewpoints, seed)
        self._compare_args = (opener, todo, seed, settings)
        self._threads = threads
        self._t0 = time.perf_counter()
        self._tasks: dict[int, _Task] = {}  # extra -> its calibration
        self._compare: _Task | None = None
        self._width = 1  # calibrations at once
        self._lines: list[str] = []
        self._got: tuple | None = None
        self._seconds = 0.0  # from the start to the decision (or the failure)
        self._step()

    def idle(self) -> None:
        """The caller only waits from now on: run the calibrations left side by side."""
        self._width = max(1, min(len(SEEDS), os.cpu_count() or 1))
        self._step()

    def _step(self) -> None:
        for task in (*self._tasks.values(), self._compare):
            if task is not None:
                self._lines += task.poll()
        if self._got is not None:
            return
        ended = [t.got for t in self._tasks.values() if t.got is not None]
        for kind, value in ended:
            if kind != "ok":
                self._got = (kind, value)
                break
        if self._got is None:
            self._start_parts(len(ended))
        if self._compare is not None and self._compare.got is not None:
            self._got = self._compare.got
        if self._got is not None:
            self._seconds = time.perf_counter() - self._t0

    def _start_parts(self, ended: int) -> None:
        """The calibrations the width allows, then the comparison once all have ended."""
        running = sum(t.got is None for t in self._tasks.values())
        for extra in SEEDS:
            if extra not in self._tasks and running < self._width:
                self._tasks[extra] = _Task(self._ctx, self._threads, self.calibrate_one,
                                           (*self._calib, extra))
                running += 1
        if self._compare is None and ended == len(SEEDS):
            opener, todo, seed, settings = self._compare_args
            outcomes = [self._tasks[extra].got[1] for extra in SEEDS]
            self._compare = _Task(self._ctx, self._threads, self.compare,
                                  (opener, todo, outcomes, seed, settings))

    def ready(self) -> bool:
        if self._got is None:
            self._step()
        return self._got is not None

    def lines(self) -> list[str]:
        """The progress lines heard since the last call."""
        out, self._lines = self._lines, []
        return out

    def wait(self, timeout: float | None) -> bool:
        """Block until a part sends something or ``timeout`` seconds pass; ``ready()``."""
        if self._got is None:
            conns = [t.conn for t in (*self._tasks.values(), self._compare)
                     if t is not None and t.got is None]
            if conns:
                multiprocessing.connection.wait(conns, timeout)
        return self.ready()

    def result(self) -> dict:
        """The decision dict; raises ``RuntimeError`` with a part's one line."""
        while not self.wait(None):
            pass
        kind, value = self._got
        if kind != "ok":
            raise RuntimeError(value)
        return dict(value, seconds=self._seconds)

    def close(self) -> None:
        for task in (*self._tasks.values(), self._compare):
            if task is not None:
                task.close()
