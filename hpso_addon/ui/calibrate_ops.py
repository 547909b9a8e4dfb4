"""Calibrate Subject: a modal operator over ``blender.calibrate`` (the engine's calibrate
command on the imported sequence; the subject it writes fills the settings and rebuilds the
rig, keys kept; a subject the calibration warns about is reported and not applied).  From
the UI a timer polls the engine so Blender stays responsive; Esc stops it.  ``execute``
(scripts, ``blender --background``, where modal timers never fire) waits for the engine in
the call."""

from __future__ import annotations

import tempfile

import bpy

from .panel import redraw


class HPSO_OT_calibrate_subject(bpy.types.Operator):
    """Estimate the subject's limb lengths and radii from the imported sequence (the
    engine's calibrate command), fill the subject field and rebuild the rig"""

    bl_idname = "hpso.calibrate_subject"
    bl_label = "Calibrate Subject"
    bl_options = {"REGISTER"}

    _timer = None

    def _start(self, context) -> bool:
        """Start the engine (reported and False if it cannot start)."""
        from ..blender import calibrate

        s = context.scene.hpso
        if calibrate.ACTIVE["proc"] is not None:
            self.report({"ERROR"}, "A calibration is already running")
            return False
        if s.cloud is None:
            self.report({"ERROR"}, "Import a point-cloud sequence first (File > Import)")
            return False
        self.output = calibrate.output_path(context)
        argv = calibrate.command(context, self.output)
        self.log = tempfile.TemporaryFile(mode="w+", encoding="utf-8")
        try:
            calibrate.ACTIVE["proc"] = calibrate.start_engine(argv, self.log)
        except OSError as exc:
            self.log.close()
            self.report({"ERROR"}, f"Cannot start the engine: {exc}")
            return False
        s.status = "Calibrating the subject..."
        redraw(context)
        return True

    def invoke(self, context, event):
        if bpy.app.background:
            return self.execute(context)
        if not self._start(context):
            return {"CANCELLED"}
        self._timer = context.window_manager.event_timer_add(0.25, window=context.window)
        context.window_manager.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        from ..blender import calibrate

        if not self._start(context):
            return {"CANCELLED"}
        proc = calibrate.ACTIVE["proc"]
        try:
            code = proc.wait()
        except BaseException:  # KeyboardInterrupt in a script: no engine left running
            calibrate.release(proc)
            proc.terminate()
            calibrate.ACTIVE["proc"] = None
            self.log.close()
            raise
        return self._complete(context, proc, code)

    def modal(self, context, event):
        from ..blender import calibrate

        proc = calibrate.ACTIVE["proc"]
        if event.type == "ESC":
            calibrate.release(proc)  # a --parent-watch engine stops on its own...
            proc.terminate()  # ...and SIGTERM makes sure
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        code = proc.poll()
        if code is None:
            return {"PASS_THROUGH"}
        context.window_manager.event_timer_remove(self._timer)
        return self._complete(context, proc, code)

    def _complete(self, context, proc, code: int):
        """The engine has exited with ``code``: apply its subject, or report its error."""
        from ..blender import calibrate

        calibrate.release(proc)
        calibrate.ACTIVE["proc"] = None
        self.log.seek(0)
        lines = [ln for ln in self.log.read().splitlines() if ln.strip()]
        self.log.close()
        s = context.scene.hpso
        redraw(context)  # the panel's status and subject table change below
        if code != 0:
            s.status = "Calibration failed"
            said = lines[-1].removeprefix("error: ") if lines else f"engine exited with {code}"
            self.report({"ERROR"}, said)
            return {"CANCELLED"}
        try:
            s.status, message, applied = calibrate.apply_result(context, self.output)
        except ValueError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self.report({"INFO"} if applied else {"WARNING"}, message)
        return {"FINISHED"}
