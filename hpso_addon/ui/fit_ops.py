"""Fit Sequence / Fit Current Frame / Resume / Cancel / Key Fit File: the engine runs out of process.

From the UI (``invoke``) a fit is modal: a window-manager timer keys the engine's records
as they arrive (in batches, within a time budget per tick), the window follows at a fixed
rate (the keyed count as the progress in the panel and the status bar).  Esc or Cancel
stops at once: nothing more is keyed, the engine is ended, the frames it wrote and were not
keyed stay in its output file for Key Fit File or Resume Fit.  ``execute`` (scripts,
``blender --background``, where modal timers never fire) runs the same session
synchronously.  Key Fit File given a path from the UI keys the file the same modal way.
"""

from __future__ import annotations

import time

import bpy
from bpy.props import StringProperty

from .panel import redraw

# The one running fit (Blender has one UI thread; a second fit waits for the first), and
# the last one that ended (``last``: what it keyed, when Esc stopped it).
ACTIVE: dict = {"session": None, "cancel": False, "last": None}
# The modal's timer: arrived records are keyed and the window (viewport, panel, status bar)
# redrawn at this rate; keying in fewer, larger batches costs less (each batch sorts and
# re-handles every key of the F-curves).
TIMER_SECONDS = 0.1
REDRAW_SECONDS = 0.1
# Keying budget of one tick: KEY_SECONDS, or a quarter of the time since the last tick when
# the window is slow to come back (a busy machine, software OpenGL), so keying keeps up;
# never more than KEY_SECONDS_MAX, the most an Esc waits for keying to give way.
KEY_SECONDS = 0.04
KEY_SECONDS_MAX = 0.1


def _resume_hint(context) -> str:
    from ..blender import fit_settings

    start = fit_settings.resume_from(context)
    return "" if start is None else f"; Resume Fit continues from frame {start}"


def _check_ready(op, context) -> bool:
    from ..blender.armature import is_rig

    s = context.scene.hpso
    if ACTIVE["session"] is not None:
        op.report({"ERROR"}, "A fit is already running; cancel it first")
        return False
    if s.cloud is None:
        op.report({"ERROR"}, "Import a point-cloud sequence first (File > Import)")
        return False
    if not is_rig(s.armature):
        op.report({"ERROR"}, "Add an HPSO armature first")
        return False
    from ..blender.keying import missing_bones

    try:
        missing = missing_bones(s.armature)
    except ValueError as exc:  # its subject property edited into something else
        op.report({"ERROR"}, str(exc))
        return False
    if missing:
        op.report({"ERROR"}, f"{s.armature.name} has no bone(s) {missing} (renamed or "
                             "deleted?); add the HPSO armature again")
        return False
    return True


class _FitBase:
    bl_options = {"REGISTER"}
    uses_scene_range = False  # its frames follow Scene Range Only

    def _range_ok(self, context) -> bool:
        """Refuse a scene range that misses the take; warn about one that overhangs it."""
        if not self.uses_scene_range:
            return True
        from ..blender import fit_settings

        note = fit_settings.scene_range_note(context)
        if note is not None:
            self.report({note[0]}, note[1])
        return note is None or note[0] != "ERROR"

    def _fit_args(self, context):
        from ..blender import fit_settings

        return (*fit_settings.options(context), None)

    def _session(self, context):
        from ..blender import fit_settings

        options, ranks, pose = self._fit_args(context)
        return fit_settings.session(context, options, ranks, self._output_path(context), pose)

    def _output_path(self, context) -> str | None:
        from ..blender import fit_settings

        return fit_settings.output_path(context)

    def _problem(self, context) -> str | None:
        from ..blender import fit
        from .preferences import engine_check

        return engine_check(fit.engine_python(context))

    def _start(self, context):
        """The checks (a fit ready to run, its range, the engine's Python), then the
        engine's session, started; None, each failure reported, if it cannot start."""
        if not _check_ready(self, context) or not self._range_ok(context):
            return None
        problem = self._problem(context)
        if problem is not None:
            self.report({"ERROR"}, problem)
            return None
        try:
            return self._session(context).start()
        except (OSError, ValueError) as exc:
            self.report({"ERROR"}, f"cannot start the engine: {exc}")
            return None

    # -- synchronous (scripts, --background) --------------------------------------------
    def execute(self, context):
        session = self._start(context)
        if session is None:
            return {"CANCELLED"}
        return _run_sync(self, context, session)

    # -- modal (the UI) ------------------------------------------------------------------
    def invoke(self, context, event):
        if bpy.app.background:
            return self.execute(context)
        session = self._start(context)
        if session is None:
            return {"CANCELLED"}
        _begin(self, context, session, "starting the engine...")
        return _run_modal(self, context)

    def begin(self, context) -> None:
        """Start the engine and mark the fit as running (``invoke`` without the checks
        and the window's modal handler: the GUI drivers' entry)."""
        _begin(self, context, self._session(context).start(), "starting the engine...")

    def modal(self, context, event):
        return _modal(self, context, event)

    def _finish(self, context, session):
        return _finish(self, context, session)


def _run_sync(op, context, session):
    """Drive a started session to its end in this call (scripts, --background)."""
    ACTIVE.update(session=session, cancel=False)
    try:
        while _step(session):
            if ACTIVE["cancel"]:
                session.stop()
            time.sleep(0.02)
    except BaseException:  # KeyboardInterrupt in a script: no engine left running
        session.stop()
        raise
    finally:
        ACTIVE.update(session=None, cancel=False, last=session)
    result = op._finish(context, session)
    _cleanup(session)
    return result


def _step(session, seconds: float | None = None) -> bool:
    """``session.step``; anything it raises ends the session as its failure (the engine
    stopped, the frames keyed so far kept) instead of leaving a fit that never ends."""
    try:
        return session.step(seconds=seconds)
    except Exception as exc:  # noqa: BLE001 - one report instead of a wedged add-on
        session.fail(f"{type(exc).__name__}: {exc}")
        return session.step()


def _begin(op, context, session, status: str) -> None:
    """Mark ``session`` (started) as the running one, shown in the panel."""
    op.session = session
    op.shown_at, op.shown_done = 0.0, -1
    op.ticked_at = time.monotonic()
    ACTIVE.update(session=session, cancel=False)
    s = context.scene.hpso
    s.is_running, s.progress_done, s.progress_total = True, 0, 0
    s.status = status


def _run_modal(op, context):
    wm = context.window_manager
    op.timer = wm.event_timer_add(TIMER_SECONDS, window=context.window)
    wm.modal_handler_add(op)
    return {"RUNNING_MODAL"}


def _modal(op, context, event):
    """One event for a running session: Esc/Cancel stop it, a timer tick keys what arrived."""
    session = op.session
    esc = event.type == "ESC"
    if (esc and getattr(event, "value", "PRESS") == "PRESS") or ACTIVE["cancel"]:
        if session.stopped_at is None:
            session.stop()  # from here on nothing more is keyed
            _show(op, context, session, force=True)
    if esc:
        return {"RUNNING_MODAL"}  # Esc was ours: do not pass it on
    if event.type != "TIMER" and session.stopped_at is None:
        return {"PASS_THROUGH"}
    now = time.monotonic()
    budget = min(KEY_SECONDS_MAX, max(KEY_SECONDS, 0.25 * (now - op.ticked_at)))
    op.ticked_at = now
    alive = _step(session, seconds=budget)
    if not alive:
        return _end(op, context, session)
    _show(op, context, session)
    return {"PASS_THROUGH"}


def _show(op, context, session, force: bool = False) -> None:
    """The keyed count as progress, in the panel and the status bar, and the viewport on
    the last keyed frame; at most every REDRAW_SECONDS unless ``force``, and only when
    something changed (an engine compiling its kernels leaves the window idle)."""
    now = time.monotonic()
    if not force and now - op.shown_at < REDRAW_SECONDS:
        return
    state = (session.done, session.total, getattr(session.run, "status", None),
             session.stopped_at)
    if not force and state == getattr(op, "shown_state", None):
        return
    op.shown_at, op.shown_state = now, state
    s = context.scene.hpso
    s.progress_done = session.done
    s.progress_total = session.total or 0
    s.progress_fps = session.frames_per_second
    s.progress_cost = session.last_cost or 0.0
    if session.stopped_at is not None:
        s.status = f"stopping: {session.done} frames keyed, ending the engine..."
    else:
        s.status = session.progress_text()
    if context.workspace is not None:
        context.workspace.status_text_set(s.status)
    if session.done != op.shown_done and session.frames and session.stopped_at is None:
        op.shown_done = session.done
        context.scene.frame_set(session.frames[-1]["frame"])  # the viewport shows it grow
    redraw(context)


def _end(op, context, session):
    context.window_manager.event_timer_remove(op.timer)
    ACTIVE.update(session=None, cancel=False, last=session)
    if context.workspace is not None:
        context.workspace.status_text_set(None)
    s = context.scene.hpso
    s.is_running = False
    s.progress_done = session.done
    if session.stopped_at is None and session.frames and session.done != op.shown_done:
        context.scene.frame_set(session.frames[-1]["frame"])  # the last frames keyed since
    result = op._finish(context, session)
    _cleanup(session)
    redraw(context)
    return result


def _cleanup(session) -> None:
    """Drop the session's temporary folder, unless its output file is there and a stop left
    frames in it to key."""
    temporary = session.output_path.parent == session.workdir
    if not (temporary and session.stopped_at is not None and session.unkeyed_frames()):
        session.cleanup()


def _finish(op, context, session):
    s = context.scene.hpso
    message = session.failure()
    if message is not None:
        engine = session.run.argv is not None
        hint = _resume_hint(context) if engine else ""
        s.status = f"failed after {session.done} frames: {message}{hint}"
        said = "Engine: " if engine and session.fault is None else ""
        op.report({"ERROR"}, f"{said}{message} ({session.done} frames kept{hint})")
        return {"CANCELLED"}
    if session.stopped_at is not None or session.run.cancelled:
        s.status = session.stop_message(_resume_hint(context))
        op.report({"WARNING"}, s.status)
        return {"CANCELLED"}
    for warning in session.warnings:
        op.report({"WARNING"}, warning)
    skipped = f", {len(session.skipped)} skipped" if session.skipped else ""
    s.status = f"done: {session.done} frames{skipped}"
    if session.done == 0:
        op.report({"WARNING"}, f"Keyed 0 frames: {session.output_path} holds no frame record")
    else:
        op.report({"INFO"}, f"Keyed {session.done} frames{skipped}")
    return {"FINISHED"}


class HPSO_OT_fit_sequence(_FitBase, bpy.types.Operator):
    """Fit the armature to every frame of the cloud sequence (keys stream in as frames finish)"""

    bl_idname = "hpso.fit_sequence"
    bl_label = "Fit Sequence"
    uses_scene_range = True


class HPSO_OT_fit_current_frame(_FitBase, bpy.types.Operator):
    """Refit the current frame, warm-started from the pose keyed on the previous frame"""

    bl_idname = "hpso.fit_current_frame"
    bl_label = "Fit Current Frame"

    def _output_path(self, context) -> str | None:
        from ..blender import fit_settings

        return fit_settings.output_path(context, f"frame{context.scene.frame_current}")

    def _fit_args(self, context):
        from ..blender import fit_settings

        return fit_settings.frame_options(context, context.scene.frame_current)


class HPSO_OT_resume_fit(_FitBase, bpy.types.Operator):
    """Continue a stopped fit (cancelled, failed, engine killed) from the frame after the last keyed one, warm-started from its pose; the frames keyed so far stay as they are"""

    bl_idname = "hpso.resume_fit"
    bl_label = "Resume Fit"

    @classmethod
    def poll(cls, context):
        from ..blender import fit_settings

        return ACTIVE["session"] is None and fit_settings.resume_from(context) is not None

    def _output_path(self, context) -> str | None:
        from ..blender import fit_settings

        return fit_settings.output_path(context, f"from{self.start}")

    def _fit_args(self, context):
        from ..blender import fit_settings

        self.start = fit_settings.resume_from(context)
        if self.start is None:
            raise ValueError("nothing to resume: no keyed frame with frames after it")
        return fit_settings.resume_options(context, self.start)


class HPSO_OT_cancel_fit(bpy.types.Operator):
    """Stop the running fit; every frame keyed so far stays keyed"""

    bl_idname = "hpso.cancel_fit"
    bl_label = "Cancel Fit"

    @classmethod
    def poll(cls, context):
        return ACTIVE["session"] is not None

    def execute(self, context):
        ACTIVE["cancel"] = True
        return {"FINISHED"}


class HPSO_OT_key_jsonl(bpy.types.Operator):
    """Key the frames of a JSON Lines file an earlier engine run wrote onto the armature"""

    bl_idname = "hpso.key_jsonl"
    bl_label = "Key Fit File"
    bl_options = {"REGISTER", "UNDO"}

    filepath: StringProperty(subtype="FILE_PATH", options={"SKIP_SAVE"})
    filter_glob: StringProperty(default="*.jsonl", options={"HIDDEN"})

    @classmethod
    def poll(cls, context):
        from ..blender.armature import is_rig

        return is_rig(context.scene.hpso.armature) and ACTIVE["session"] is None

    def invoke(self, context, event):
        """With a path (a script, a drop): key it modally, as a fit streams; else browse."""
        if not self.filepath or bpy.app.background:
            if not self.filepath:
                context.window_manager.fileselect_add(self)
                return {"RUNNING_MODAL"}
            return self.execute(context)
        session = self._replay(context)
        if session is None:
            return {"CANCELLED"}
        _begin(self, context, session, f"keying {self.filepath}...")
        return _run_modal(self, context)

    def _replay(self, context):
        """The file checked whole (nothing keyed from a damaged one), then its session
        started; None (reported) if the check fails."""
        from ..blender import fit
        from ..core import fit_file

        try:
            fit_file.read(self.filepath)
        except fit_file.FitFileError as exc:
            self.report({"ERROR"}, str(exc))
            return None
        return fit.FitSession(context.scene.hpso.armature, None, output_path=self.filepath,
                              replay=True).start()

    def modal(self, context, event):
        return _modal(self, context, event)

    def _finish(self, context, session):
        return _finish(self, context, session)

    def execute(self, context):
        """The file browser's path, scripts, --background: the modal's keying, in this call
        (the same checks, counts and warnings)."""
        if ACTIVE["session"] is not None:
            self.report({"ERROR"}, "A fit is already running; cancel it first")
            return {"CANCELLED"}
        session = self._replay(context)
        if session is None:
            return {"CANCELLED"}
        return _run_sync(self, context, session)


class HPSO_OT_check_engine(bpy.types.Operator):
    """Check that the engine Python can import numba (the fitter's compiler)"""

    bl_idname = "hpso.check_engine"
    bl_label = "Check Engine"

    def execute(self, context):
        from ..blender import fit
        from .preferences import engine_check

        python = fit.engine_python(context)
        problem = engine_check(python, refresh=True)
        if problem is None:
            self.report({"INFO"}, f"Engine ready: numba imports in {python}")
            return {"FINISHED"}
        self.report({"ERROR"}, problem)
        return {"CANCELLED"}
