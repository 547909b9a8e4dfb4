"""Fit Sequence / Fit Current Frame / Cancel: the engine runs out of process.

From the UI (``invoke``) a fit is modal: a window-manager timer drains the engine's records
and keys them, progress goes to the status bar and the panel, Esc or Cancel stops the
engine and keeps every keyed frame.  ``execute`` (scripts, ``blender --background``, where
modal timers never fire) runs the same session synchronously.
"""

from __future__ import annotations

import bpy
from bpy.props import StringProperty

# The one running fit (Blender has one UI thread; a second fit waits for the first).
ACTIVE: dict = {"session": None, "cancel": False}
RECORDS_PER_TICK = 50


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
    return True


class _FitBase:
    bl_options = {"REGISTER"}

    def _fit_args(self, context):
        from ..blender import fit_settings

        return fit_settings.options(context)

    def _session(self, context):
        from ..blender import fit_settings

        options, ranks = self._fit_args(context)
        return fit_settings.session(context, options, ranks, self._output_path(context))

    def _output_path(self, context) -> str | None:
        from ..blender import fit_settings

        return fit_settings.output_path(context)

    def _problem(self, context) -> str | None:
        from ..blender import fit
        from .preferences import engine_check

        return engine_check(fit.engine_python(context))

    # -- synchronous (scripts, --background) --------------------------------------------
    def execute(self, context):
        import time

        if not _check_ready(self, context):
            return {"CANCELLED"}
        problem = self._problem(context)
        if problem is not None:
            self.report({"ERROR"}, problem)
            return {"CANCELLED"}
        session = self._session(context).start()
        ACTIVE.update(session=session, cancel=False)
        try:
            while session.step():
                if ACTIVE["cancel"]:
                    session.cancel()
                time.sleep(0.02)
        finally:
            ACTIVE.update(session=None, cancel=False)
            if self._output_path(context) is None:
                session.cleanup()
        return self._finish(context, session)

    # -- modal (the UI) ------------------------------------------------------------------
    def invoke(self, context, event):
        if bpy.app.background:
            return self.execute(context)
        if not _check_ready(self, context):
            return {"CANCELLED"}
        problem = self._problem(context)
        if problem is not None:
            self.report({"ERROR"}, problem)
            return {"CANCELLED"}
        try:
            self.begin(context)
        except (OSError, ValueError) as exc:
            self.report({"ERROR"}, f"cannot start the engine: {exc}")
            return {"CANCELLED"}
        wm = context.window_manager
        self.timer = wm.event_timer_add(0.1, window=context.window)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def begin(self, context) -> None:
        """Start the engine and mark the fit as running (the modal part of ``invoke``)."""
        self.session = self._session(context).start()
        ACTIVE.update(session=self.session, cancel=False)
        s = context.scene.hpso
        s.is_running, s.progress_done, s.progress_total = True, 0, 0
        s.status = "starting the engine..."

    def modal(self, context, event):
        session = self.session
        if event.type == "ESC" or ACTIVE["cancel"]:
            session.cancel()
        if event.type in {"TIMER", "ESC"} or ACTIVE["cancel"]:
            before = session.done
            alive = session.step(limit=RECORDS_PER_TICK)
            s = context.scene.hpso
            s.progress_done = session.done
            s.progress_total = session.total or 0
            s.progress_fps = session.frames_per_second
            s.progress_cost = session.last_cost or 0.0
            s.status = session.progress_text()
            if context.workspace is not None:
                context.workspace.status_text_set(s.status)
            if session.done > before:  # follow the fit: the viewport shows it growing
                context.scene.frame_set(session.frames[-1]["frame"])
            _redraw(context)
            if not alive:
                context.window_manager.event_timer_remove(self.timer)
                ACTIVE.update(session=None, cancel=False)
                if context.workspace is not None:
                    context.workspace.status_text_set(None)
                s.is_running = False
                if self._output_path(context) is None:
                    session.cleanup()
                return self._finish(context, session)
            if event.type == "ESC":
                return {"RUNNING_MODAL"}  # Esc was ours: do not pass it on
        return {"PASS_THROUGH"}

    def _finish(self, context, session):
        s = context.scene.hpso
        message = session.failure()
        if message is not None:
            hint = _resume_hint(context)
            s.status = f"failed after {session.done} frames: {message}{hint}"
            self.report({"ERROR"}, f"Engine: {message} ({session.done} frames kept{hint})")
            return {"CANCELLED"}
        if session.run.cancelled:
            hint = _resume_hint(context)
            s.status = f"cancelled; {session.done} frames kept{hint}"
            self.report({"WARNING"}, f"Fit cancelled; {session.done} frames keyed{hint}")
            return {"CANCELLED"}
        for warning in session.warnings:
            self.report({"WARNING"}, warning)
        skipped = f", {len(session.skipped)} skipped" if session.skipped else ""
        s.status = f"done: {session.done} frames{skipped}"
        self.report({"INFO"}, f"Keyed {session.done} frames{skipped}")
        return {"FINISHED"}


def _redraw(context):
    for window in context.window_manager.windows:
        for area in window.screen.areas:
            if area.type in {"VIEW_3D", "STATUSBAR"}:
                area.tag_redraw()


class HPSO_OT_fit_sequence(_FitBase, bpy.types.Operator):
    """Fit the armature to every frame of the cloud sequence (keys stream in as frames finish)"""

    bl_idname = "hpso.fit_sequence"
    bl_label = "Fit Sequence"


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

    filepath: StringProperty(subtype="FILE_PATH")
    filter_glob: StringProperty(default="*.jsonl", options={"HIDDEN"})

    @classmethod
    def poll(cls, context):
        from ..blender.armature import is_rig

        return is_rig(context.scene.hpso.armature)

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        from ..blender import fit
        from ..core.engine_link import wire

        try:
            frames = fit.key_jsonl(context.scene.hpso.armature, self.filepath)
        except (OSError, wire.WireError) as exc:
            self.report({"ERROR"}, f"{self.filepath}: {exc}")
            return {"CANCELLED"}
        self.report({"INFO"}, f"Keyed {len(frames)} frames")
        return {"FINISHED"}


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
