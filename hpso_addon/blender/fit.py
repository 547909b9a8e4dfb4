"""Fitting from Blender: start the engine, key its frames as they arrive (bpy side).

``FitSession`` is shared by the modal operator (a window-manager timer calls ``step()``,
so Blender stays responsive and the viewport shows the fit growing) and by the
synchronous ``run_fit`` that scripts and ``blender --background`` use (modal timers do not
run there).  Every frame record is keyed the moment it is read, so a cancel or an engine
failure keeps all frames keyed so far.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import bpy

from ..core import client, requirements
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


def engine_mpiexec(context: bpy.types.Context | None = None) -> str:
    prefs = addon_prefs(context)
    if prefs and prefs.mpiexec_path.strip():
        return prefs.mpiexec_path.strip()
    beside = Path(engine_python(context)).with_name("mpiexec")
    return str(beside) if beside.exists() else (shutil.which("mpiexec") or "mpiexec")


def addon_prefs(context):
    """The add-on's preferences (None when it is not enabled as an add-on)."""
    from ..ui.preferences import addon_preferences

    return addon_preferences(context or bpy.context)


class FitSession:
    """One engine run keyed onto ``arm_obj``; drive it with ``step()`` until it returns False."""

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

    # -- driving -------------------------------------------------------------------------
    def start(self) -> FitSession:
        self.run.start()
        return self

    def step(self, limit: int | None = None) -> bool:
        """Key every record that has arrived; False once the run is over and drained."""
        running = self.run.is_running  # read before draining: nothing can arrive after
        for rec in self.run.poll(limit):
            self._handle(rec)
        if not running and self.run.pending() == 0:
            self.finished = True
            return False
        return True

    def _handle(self, rec: dict) -> None:
        kind = rec.get("type")
        if kind == "header":
            self.header = rec
            if isinstance(rec.get("frames_total"), int):
                self.total = rec["frames_total"]
            self.warnings += _subject_mismatch(subject_of(self.arm_obj), rec.get("lengths"))
        elif kind == "frame":
            keying.key_record(self.arm_obj, rec)
            self.frames.append(rec)
            self.last_cost = float(rec["cost"])
            if self.on_record is not None:
                self.on_record(rec)
        elif kind == "skip":
            self.skipped.append(rec)
        elif kind == "error":
            self.errors.append(rec.get("message", "engine error"))

    def cancel(self) -> None:
        self.run.cancel()

    def cleanup(self) -> None:
        shutil.rmtree(self.workdir, ignore_errors=True)

    # -- state ---------------------------------------------------------------------------
    @property
    def done(self) -> int:
        return len(self.frames)

    @property
    def frames_per_second(self) -> float:
        elapsed = time.monotonic() - self.run.started_at
        return self.done / elapsed if elapsed > 0 else 0.0

    def progress_text(self) -> str:
        if self.done == 0:
            return ("HPSO fit: engine starting (its first run in a new install compiles the "
                    "kernels, up to a minute)  (Esc to cancel)")
        total = "?" if self.total is None else str(self.total)
        cost = "-" if self.last_cost is None else f"{self.last_cost:.4g}"
        return (f"HPSO fit: {self.done}/{total} frames, {self.frames_per_second:.2f} frames/s, "
                f"error {cost}  (Esc to cancel)")

    def failure(self) -> str | None:
        """The run's error message, or None if it succeeded (or was cancelled)."""
        if self.run.cancelled:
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
            message += f'; fix: "{python}" -m pip install {requirements.install_args()}'
        return message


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
        mpiexec=mpiexec or engine_mpiexec(context), on_record=on_record,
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


def key_jsonl(arm_obj: bpy.types.Object, jsonl_path: str | os.PathLike) -> list[dict]:
    """Key every frame of a JSONL file an engine wrote earlier; returns the frame records."""
    frames = [r for r in client.read_jsonl(jsonl_path) if r.get("type") == "frame"]
    for rec in frames:
        keying.key_record(arm_obj, rec)
    return frames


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
