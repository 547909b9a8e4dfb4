"""Fitting from Blender: start the engine, key its frames as they arrive (bpy side).

``FitSession`` is shared by the modal operator (a window-manager timer calls ``step()``,
so Blender stays responsive and the viewport shows the fit growing) and by the
synchronous ``run_fit`` that scripts and ``blender --background`` use (modal timers do not
run there).  ``step`` keys the records that have arrived in batches (``keying.key_records``)
within a time budget, so an engine failure keeps every frame keyed so far.  ``stop()``
(Esc, Cancel) keys nothing more from that moment: the engine is ended in the background, the
frames it wrote and were not keyed stay in its output file (``stop_message`` says where).
A frame that cannot be keyed (a bone renamed or deleted meanwhile, the armature deleted, a
record outside the joint limits) stops the session the same way, as its ``fault``: the
frames keyed before it stay, and ``failure()`` names the frame and the problem.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import bpy

from ..core import client, fit_file, requirements
from ..core.commands import FitOptions, engine_command
from . import keying
from .armature import subject_of


class FitError(RuntimeError):
    """The engine failed; ``str()`` is its one-line message."""


def engine_python(context: bpy.types.Context | None = None) -> str:
    prefs = addon_prefs(context)
    return (prefs.python_path.strip() if prefs and prefs.python_path.strip() else "") or (
        client.default_python()
    )


def engine_mpiexec(context: bpy.types.Context | None = None,
                   python: str | None = None) -> str:
    """The MPI launcher: the preference, else the one beside the engine Python (``python``,
    else the preference's), else the extension's own (mpich wheel), else on PATH."""
    prefs = addon_prefs(context)
    if prefs and prefs.mpiexec_path.strip():
        return prefs.mpiexec_path.strip()
    return client.default_mpiexec(python or engine_python(context)) or "mpiexec"


def addon_prefs(context):
    """The add-on's preferences (None when it is not enabled as an add-on)."""
    from ..ui.preferences import addon_preferences

    return addon_preferences(context or bpy.context)


class FitSession:
    """One engine run keyed onto ``arm_obj``; drive it with ``step()`` until it returns False."""

    KEY_CHUNK = 16  # frames keyed per key_records call; the time budget is checked between

    def __init__(
        self,
        arm_obj: bpy.types.Object,
        input_path: str | os.PathLike | None,
        *,
        output_path: str | os.PathLike | None = None,
        options: FitOptions | None = None,
        python: str | None = None,
        ranks: int = 1,
        mpiexec: str = "mpiexec",
        on_record: Callable[[dict], None] | None = None,
        replay: bool = False,
        init_pose: tuple[list[float], int] | None = None,
    ):
        self.arm_obj = arm_obj
        self.options = options or FitOptions()
        self.on_record = on_record
        self.workdir = Path(tempfile.mkdtemp(prefix="hpso_fit_"))
        # Absolute: the engine runs with the extension's folder as its cwd, so a path relative
        # to ours (a script's --jsonl out/x.jsonl, --subject s.json) would name another file.
        self.output_path = (Path(output_path).absolute() if output_path
                            else self.workdir / "fit.jsonl")
        for name in ("subject", "init"):
            value = getattr(self.options, name)
            if value:
                setattr(self.options, name, str(Path(value).absolute()))
        if replay:
            self.run = client.EngineRun(None, self.output_path)
        else:
            if init_pose is not None:  # in the session's folder: it goes with the session
                self.options.init = str(write_init_pose(self.workdir / "init.json", *init_pose))
            if self.options.subject is None:
                # The engine must fit the very lengths the rig was built with.
                subject = subject_of(arm_obj)
                if subject is not None:
                    path = self.workdir / "subject.json"
                    path.write_text(json.dumps(subject), encoding="utf-8")
                    self.options.subject = str(path)
            self.options.parent_watch = True  # no engine left behind if Blender goes
            argv = engine_command(
                python or client.default_python(), Path(input_path).resolve(), self.output_path,
                self.options, ranks=ranks, mpiexec=mpiexec,
            )
            self.run = client.EngineRun(argv, self.output_path)
        self.frames: list[dict] = []
        self.header: dict | None = None
        self.errors: list[str] = []
        self.warnings: list[str] = []
        self.skipped: list[dict] = []
        self.total: int | None = None
        self.last_cost: float | None = None
        self.finished = False
        self._backlog: list[dict] = []  # records read from the engine, not yet handled
        self._keyed: set[int] = set()  # frame numbers keyed (a refitted frame is keyed again)
        self.stopped_at: float | None = None  # time.monotonic() of stop()
        self.fault: str | None = None  # why keying stopped the session (``_key``)
        self.keyed_at_stop: int | None = None
        self.last_key_at: float | None = None  # time.monotonic() of the last key
        self.key_seconds = 0.0  # time spent keying

    # -- driving -------------------------------------------------------------------------
    def start(self) -> FitSession:
        self.run.start()
        return self

    def step(self, limit: int | None = None, seconds: float | None = None) -> bool:
        """Key the records that have arrived (at most ``limit``, within about ``seconds``);
        False once the run is over and every record is handled.  After ``stop()`` it keys
        nothing and is True until the engine has exited."""
        running = self.run.is_running  # read before draining: nothing can arrive after
        if self.stopped_at is not None:
            if not running:
                self.finished = True
            return running
        self._backlog += self.run.poll()
        deadline = None if seconds is None else time.monotonic() + seconds
        handled = 0
        while self._backlog and (limit is None or handled < limit):
            if deadline is not None and handled and time.monotonic() >= deadline:
                break
            take = self.KEY_CHUNK if limit is None else min(self.KEY_CHUNK, limit - handled)
            chunk, self._backlog = self._backlog[:take], self._backlog[take:]
            self._handle_chunk(chunk)
            handled += len(chunk)
        if not running and self.run.pending() == 0 and not self._backlog:
            self.finished = True
            return False
        return True

    def _handle_chunk(self, records: list[dict]) -> None:
        """Handle records in order, keying each run of frame records in one batch."""
        frames: list[dict] = []
        for rec in records:
            if rec.get("type") == "frame":
                frames.append(rec)
                continue
            self._key(frames)
            frames = []
            self._handle(rec)
        self._key(frames)

    def _key(self, frames: list[dict]) -> None:
        if not frames or self.stopped_at is not None:
            return
        for i, rec in enumerate(frames):
            problem = fit_file.frame_problem(rec)
            if problem is not None:
                self._key(frames[:i])
                self.fail(f"frame {rec['frame']}: {problem}")
                return
        t = time.monotonic()
        try:
            missing = keying.missing_bones(self.arm_obj)
            if missing:
                raise KeyError(missing[0])
            keying.key_records(self.arm_obj, frames)
        except Exception as exc:  # noqa: BLE001 - the rig changed under the fit: say so, stop
            self.fail(f"cannot key frames {frames[0]['frame']}-{frames[-1]['frame']}: "
                       f"{_keying_problem(self.arm_obj, exc)}")
            return
        self.last_key_at = time.monotonic()
        self.key_seconds += self.last_key_at - t
        self.frames += frames
        self._keyed.update(int(r["frame"]) for r in frames)
        self.last_cost = float(frames[-1]["cost"])
        if self.on_record is not None:
            for rec in frames:
                self.on_record(rec)

    @property
    def pending(self) -> int:
        """Records the engine wrote that are not keyed yet (read or still queued)."""
        return len(self._backlog) + self.run.pending()

    def _handle(self, rec: dict) -> None:
        kind = rec.get("type")
        if kind == "header":
            self.header = rec
            if isinstance(rec.get("frames_total"), int):
                self.total = rec["frames_total"]
            self.warnings += _subject_mismatch(subject_of(self.arm_obj), rec.get("lengths"))
        elif kind == "frame":
            self._key([rec])
        elif kind == "skip":
            self.skipped.append(rec)
        elif kind == "subject" and rec.get("refit"):
            # The engine chose other lengths and fits every frame again with them (a run
            # without a subject file); their keys replace the first ones as they come.
            self.warnings += _subject_mismatch(subject_of(self.arm_obj), rec.get("lengths"))
        elif kind == "error":
            self.errors.append(rec.get("message", "engine error"))

    def fail(self, message: str) -> None:
        """Stop keying for good (as ``stop``), with ``message`` as the session's failure."""
        self.fault = message
        self.stop()

    def cancel(self) -> None:
        """End the engine and wait for it (keys what arrives meanwhile on the next step)."""
        self.run.cancel()

    def stop(self) -> None:
        """Key nothing more from now on and end the engine without waiting for it (Esc)."""
        if self.stopped_at is not None:
            return
        self.stopped_at = time.monotonic()
        self.keyed_at_stop = self.done
        self._backlog = []  # they are in the output file
        threading.Thread(target=self.run.cancel, name="hpso-stop", daemon=True).start()

    def unkeyed_frames(self) -> list[int]:
        """Frames of the output file that are not keyed (after a stop: what Key Fit File
        would add)."""
        keyed = self._keyed
        try:
            records = client.read_jsonl(self.output_path)
        except OSError:
            return []
        return sorted({int(r["frame"]) for r in records
                       if r.get("type") == "frame" and int(r["frame"]) not in keyed})

    def stop_message(self, resume_hint: str = "") -> str:
        """One line for a stopped run: what is keyed and where the rest is."""
        total = f" of {self.total}" if self.total else ""
        text = f"stopped: {self.done}{total} frames keyed"
        rest = self.unkeyed_frames()
        if rest:
            text += (f"; {len(rest)} more are in {self.output_path}: Key Fit File to add them")
        return text + resume_hint

    def cleanup(self) -> None:
        shutil.rmtree(self.workdir, ignore_errors=True)

    # -- state ---------------------------------------------------------------------------
    @property
    def done(self) -> int:
        """Frames keyed."""
        return len(self._keyed)

    @property
    def frames_per_second(self) -> float:
        elapsed = time.monotonic() - self.run.started_at
        return self.done / elapsed if elapsed > 0 else 0.0

    def progress_text(self) -> str:
        # What the engine says it is doing (e.g. compiling its kernels on a first run).
        said = getattr(self.run, "status", None)
        if self.done == 0:
            return f"HPSO fit: {said or 'engine starting'}  (Esc to stop)"
        total = "?" if self.total is None else str(self.total)
        if said:  # e.g. the subject's calibration, which the fit waits for after its frames
            said = said.split(";")[0]  # its step, without the figures after it
            return f"HPSO fit: {self.done}/{total} frames keyed; {said}  (Esc to stop)"
        cost = "-" if self.last_cost is None else f"{self.last_cost:.4g}"
        return (f"HPSO fit: {self.done}/{total} frames keyed, {self.frames_per_second:.2f} "
                f"frames/s, error {cost}  (Esc to stop)")

    def failure(self) -> str | None:
        """The run's error message (the keying's ``fault`` first), or None if it succeeded
        (or was cancelled)."""
        if self.fault is not None:
            return self.fault
        if self.run.cancelled or self.stopped_at is not None:
            return None
        message = None
        if self.errors:
            message = self.errors[-1]
        elif self.run.returncode not in (0, None):
            message = self.run.error_message()
        elif self.header is None and self.run.argv is not None:
            message = self.run.error_message() if self.run.stderr_text else "engine wrote no output"
        if message is not None and self.run.argv and (
            "No module named" in message or "ModuleNotFoundError" in message
        ):
            # The engine's Python lacks a dependency: say how to install it.
            python = self.run.argv[self.run.argv.index("-m") - 1]
            if client.is_own_python(python) and client.PATHS.site_packages is not None:
                message += ("; fix: install the extension zip for this platform and Python "
                            "again (its wheels provide the engine's packages)")
            else:
                message += f'; fix: "{python}" -m pip install {requirements.install_args()}'
        return message


def _keying_problem(arm_obj, exc: Exception) -> str:
    """One line for what keying raised: the rig deleted or changed, else the error."""
    try:
        name = arm_obj.name
    except ReferenceError:
        return "the armature was deleted"
    if isinstance(exc, KeyError):
        return (f"{name} has no bone or channel {exc.args[0]!r} (renamed or deleted?); "
                "add the HPSO armature again")
    return f"{name}: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"


def _subject_mismatch(rig_subject: dict | None, engine_lengths: object) -> list[str]:
    """Warn when the engine fitted other lengths than the rig has (keys would not match)."""
    if not rig_subject or not isinstance(engine_lengths, dict):
        return []
    off = [name for name, length in rig_subject.get("lengths", {}).items()
           if not isinstance(engine_lengths.get(name), (int, float))
           or abs(engine_lengths[name] - length) > 1e-6]
    if not off:
        return []
    return [f"the engine fitted other limb lengths than the armature has ({', '.join(off)}); "
            "rebuild the armature from the same subject file"]


def run_fit(
    context: bpy.types.Context,
    arm_obj: bpy.types.Object,
    input_path: str | os.PathLike,
    *,
    output_path: str | os.PathLike | None = None,
    particles: int | None = None,
    seed: int | None = None,
    cost: str | None = None,
    flat: bool = False,
    viewpoint: Sequence[float] | None = None,
    threads: int | None = None,
    frames: tuple[int, int] | None = None,
    init: str | os.PathLike | None = None,
    volume: Sequence[float] | None = None,
    subject_path: str | os.PathLike | None = None,
    ranks: int = 1,
    python: str | None = None,
    mpiexec: str | None = None,
    on_record: Callable[[dict], None] | None = None,
    report: Callable | None = None,
) -> list[dict]:
    """Fit ``input_path`` synchronously, keying every frame on ``arm_obj``; returns the
    frame records.  Raises ``FitError`` with the engine's message if it fails (the frames
    keyed before the failure stay keyed)."""
    options = FitOptions(
        subject=str(subject_path) if subject_path else None, particles=particles, seed=seed,
        cost=cost, flat=flat, viewpoint=viewpoint, threads=threads, frames=frames,
        init=str(init) if init else None, volume=volume,
    )
    session = FitSession(
        arm_obj, input_path, output_path=output_path, options=options,
        python=python or engine_python(context), ranks=ranks,
        mpiexec=mpiexec or engine_mpiexec(context, python), on_record=on_record,
    ).start()
    try:
        while session.step():
            time.sleep(0.02)
    except BaseException:
        session.cancel()
        raise
    finally:
        if output_path is None:
            session.cleanup()
    message = session.failure()
    if message is not None:
        if report is not None:
            report({"ERROR"}, message)
        raise FitError(message)
    if report is not None:
        for warning in session.warnings:
            report({"WARNING"}, warning)
        report({"INFO"}, f"Keyed {session.done} frames"
                         + (f", {len(session.skipped)} skipped" if session.skipped else ""))
    return session.frames


def write_init_pose(path: str | os.PathLike, params: list[float], frame: int) -> Path:
    """A warm-start pose file for ``--init`` (params in skeleton.DOF_NAMES order).

    Values read back from F-curves are float32: clip them into the limits the engine
    checks, so a key sitting on a limit is not refused for a rounding error.
    """
    from ..core.engine_link import skeleton

    lo, hi = skeleton.limits()
    params = [min(max(float(v), a), b) for v, a, b in zip(params, lo, hi)]
    path = Path(path)
    path.write_text(json.dumps({
        "type": "frame", "frame": int(frame), "dofs": list(skeleton.DOF_NAMES),
        "params": [float(v) for v in params],
    }), encoding="utf-8")
    return path
