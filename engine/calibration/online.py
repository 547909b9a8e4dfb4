"""The subject when no subject file is given: fit at once, calibrate beside, keep the better.

* The fit starts at once with the default proportions.
* ``decide``: ``calibrate`` on the first seconds (once per seed of ``SEEDS``; one that fits
  its own frames worse than the default proportions is dropped), then the
  candidates (each calibrated subject, the default proportions at a few global scales)
  tracked with the fit's own settings over a validation window (the calibration stretch and
  a second after it); one is kept instead of the default only if its mean cost over the
  window's frames that no calibration used (held out) is lower by ``MARGIN``.  A pure
  function of its inputs and seeds: returns a plain dict.
* ``Background``: ``decide`` in a spawned process (numba threads given), polled between
  frames; killed with its parent.

The caller fits every frame again from the first when the decision keeps another subject,
so the final records never depend on when the decision came.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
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


def decide(opener, todo: list[int], frames: tuple[int, int] | None, viewpoints,
           seed: int, settings: FitSettings, threads: int | None = None) -> dict:
    """Calibrate (seed + each of ``SEEDS``), then compare the calibrated subjects and the
    default proportions at each of ``CalibrationSettings.scales`` on held-out frames (those
    no calibration used; if there are none, only the first calibration competes).  ``opener()`` gives
    ``(sequence, facts)`` afresh (``engine.scene.take``); ``frames`` is the calibration
    stretch (frame numbers, B exclusive).  The fit started with the unscaled default
    ("header"); another candidate is kept only if its held-out mean cost is lower by
    ``MARGIN``.  Returns {"kept": "header" | a candidate's name, "subject": its json,
    "source": str, "costs": {name: mean cost} (the candidates that fitted a held-out frame;
    the header kept if it fitted none), "held_out": n, "calibration": the subject
    json of the calibration of the lowest held-out cost (the first if none was compared) or
    None, "note": str, "seconds": float}."""
    from .calibrate import calibrate  # scipy: only when used

    if threads:
        import numba

        numba.set_num_threads(min(int(threads), numba.config.NUMBA_NUM_THREADS))
    t0 = time.perf_counter()
    cs = CalibrationSettings(seed=seed)
    header = name_of(1.0)
    out = {"kept": "header", "subject": scaled(1.0).to_json(), "costs": {}, "held_out": 0,
           "calibration": None, "source": header}
    seq = opener()[0]
    subjects = candidates(cs.scales)
    used: set[int] = set()
    results = {}
    failed = ""
    for extra in SEEDS:
        name = calibrated_name(extra)
        try:
            res = calibrate(opener()[0], frames=frames, viewpoints=viewpoints,
                            seed=seed + extra, report=lambda line: None)
        except EngineError as exc:
            failed += f"{name}: calibration failed ({exc}); "
        else:
            if res.warning:  # worse than where it started on its own frames
                failed += (f"{name}: fits its own frames worse than the default proportions "
                           f"({res.cost_calibrated:.4f} against {res.cost_initial:.4f}), "
                           "not a candidate; ")
                continue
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
        out.update(note=f"{failed}no held-out frame to compare on: {header} kept",
                   seconds=time.perf_counter() - t0)
        return out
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
        out.update(note=f"{failed}{header} kept", seconds=time.perf_counter() - t0)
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
    out["seconds"] = time.perf_counter() - t0
    return out


# ---------------------------------------------------------------------------- background
def _child(conn, parent: int, args: tuple) -> None:
    """The spawned process: ``decide(*args)``, its dict (or an error line) sent back."""
    def watch() -> None:  # ends with its parent, however the parent ended
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, daemon=True).start()
    try:
        conn.send(("ok", decide(*args)))
    except Exception as exc:  # noqa: BLE001 -- any failure becomes the parent's one line
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
    finally:
        conn.close()


class Background:
    """``decide`` in a spawned process; ``ready()`` polls, ``result()`` waits."""

    def __init__(self, *args):
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(target=_child, args=(child, os.getpid(), args), daemon=True,
                                 name="hpso-calibrate")
        self._proc.start()
        child.close()
        self._got: tuple | None = None

    def ready(self) -> bool:
        if self._got is None and self._conn.poll():
            self._receive()
        return self._got is not None

    def result(self) -> dict:
        """The decision dict; raises ``RuntimeError`` with the worker's one line."""
        if self._got is None:
            self._receive()
        kind, value = self._got
        if kind != "ok":
            raise RuntimeError(value)
        return value

    def _receive(self) -> None:
        try:
            self._got = self._conn.recv()
        except EOFError:
            self._got = ("error", f"the calibration process ended (exit {self._proc.exitcode})")
        self._proc.join(5)

    def close(self) -> None:
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(5)
        self._conn.close()
