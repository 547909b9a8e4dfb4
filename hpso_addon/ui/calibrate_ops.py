"""Calibrate Subject: run ``python -m engine calibrate`` on the imported sequence, fill the
subject setting with the file it writes, and rebuild the rig's bones with the new lengths,
keeping every key (bones keep their names; only their rest lengths move).

The engine runs as a subprocess (argument list, no shell; ``client.engine_env``), polled
by a modal timer so Blender stays responsive; its stderr is kept for the error message.
As for a fit, it is started with ``--parent-watch`` and a stdin pipe Blender holds open
and never writes to: when Blender ends, however it ends, the pipe closes and the engine
stops instead of calibrating on as an orphan.
"""

from __future__ import annotations

import json
import subprocess
import tempfile
from pathlib import Path

import bpy

from ..core import client

ACTIVE: dict = {"proc": None}


def calibrate_command(python: str, input_path: str | Path, output_path: str | Path, *,
                      viewpoint: tuple[float, float, float] | None = None,
                      seed: int = 0, threads: int = 0,
                      parent_watch: bool = False) -> list[str]:
    """The argument list that calibrates ``input_path`` into ``output_path``.

    ``parent_watch``: the engine ends when its stdin closes (see ``start_engine``)."""
    cmd = [str(python), "-m", "engine", "calibrate", str(input_path), "--output",
           str(output_path), "--seed", str(int(seed))]
    if viewpoint is not None:
        cmd += ["--viewpoint", ",".join(f"{float(v):.6g}" for v in viewpoint)]
    if threads > 0:
        cmd += ["--threads", str(int(threads))]
    if parent_watch:
        cmd.append("--parent-watch")
    return cmd


def operator_command(context, output_path: str | Path) -> list[str]:
    """The command Calibrate Subject runs for the scene's imported sequence."""
    from ..blender import cloud as cloud_import
    from ..blender import fit

    s = context.scene.hpso
    return calibrate_command(fit.engine_python(context), cloud_import.resolved_path(s.cloud),
                             output_path,
                             viewpoint=tuple(s.viewpoint) if s.use_viewpoint else None,
                             seed=s.seed, threads=s.threads, parent_watch=True)


def start_engine(argv: list[str], log) -> subprocess.Popen:
    """Start ``argv`` with stderr to ``log`` and stdin a pipe this process keeps open and
    never writes to: it closes when Blender ends (the OS closes it, however Blender ends),
    which an engine started with ``--parent-watch`` takes as the signal to stop."""
    return subprocess.Popen(argv, cwd=client.ENGINE_ROOT, env=client.engine_env(),
                            stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=log)


def release(proc: subprocess.Popen) -> None:
    """Close our end of the engine's stdin: after it has exited, to free the pipe; while it
    runs, to ask a ``--parent-watch`` engine to stop."""
    if proc.stdin is not None and not proc.stdin.closed:
        try:
            proc.stdin.close()
        except OSError:
            pass  # already broken: the engine has gone


def stop_active(grace: float = 3.0) -> None:
    """End a running calibration (the add-on is being disabled): close its stdin, then
    SIGTERM, then kill after ``grace`` seconds."""
    proc = ACTIVE["proc"]
    ACTIVE["proc"] = None
    if proc is None:
        return
    release(proc)
    client.stop_process(proc, grace)


def rebuild_rig(obj: bpy.types.Object, subject: dict) -> None:
    """Give an HPSO rig the lengths (and stored radii) of ``subject``, keeping its keys.

    The edit bones are re-laid from the model table exactly as ``build_armature`` lays
    them; pose bones, their channels, constraints and the action are untouched, so every
    keyed rotation (and the root's keyed location) means the same dof values as before.
    """
    from ..blender import armature
    from ..core import rig

    specs = rig.bone_specs(subject)
    context = bpy.context
    view_layer = context.view_layer
    previous = view_layer.objects.active
    mode = previous.mode if previous is not None else "OBJECT"
    if mode != "OBJECT":
        bpy.ops.object.mode_set(mode="OBJECT")
    view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode="EDIT")
    ebs = obj.data.edit_bones
    for spec in specs:  # parents first, so a connected child follows its parent's tail
        eb = ebs[spec.name]
        eb.use_connect = False
        eb.head = (0.0, 0.0, 0.0)
        eb.tail = (0.0, spec.length, 0.0)
        eb.matrix = armature._rest_matrix(spec)
    for spec in specs:
        if spec.parent is not None:
            ebs[spec.name].use_connect = True
    bpy.ops.object.mode_set(mode="OBJECT")
    obj[armature.SUBJECT_PROP] = json.dumps(
        {"lengths": {s.name: s.length for s in specs}, "radii": rig.subject_radii(subject)},
        sort_keys=True)
    view_layer.objects.active = previous
    if previous is not None and mode != "OBJECT":
        bpy.ops.object.mode_set(mode=mode)


def apply_result(context, path: str | Path) -> str:
    """Read the calibrated subject file, set it as the scene's subject, rebuild the rig
    (if there is one); returns a one-line summary.  ValueError on a bad file."""
    from ..blender.armature import is_rig
    from .armature_ops import read_subject

    subject = read_subject(str(path))
    s = context.scene.hpso
    s.subject_path = str(path)
    lengths = subject.get("lengths", {})
    text = ", ".join(f"{n} {100 * v:.1f}" for n, v in lengths.items())
    if is_rig(s.armature):
        rebuild_rig(s.armature, subject)
        return f"Calibrated subject (cm): {text}; {s.armature.name} rebuilt, keys kept"
    return f"Calibrated subject (cm): {text}"


class HPSO_OT_calibrate_subject(bpy.types.Operator):
    """Estimate the subject's limb lengths and radii from the imported sequence (the
    engine's calibrate command), fill the subject field and rebuild the rig"""

    bl_idname = "hpso.calibrate_subject"
    bl_label = "Calibrate Subject"
    bl_options = {"REGISTER"}

    _timer = None

    def invoke(self, context, event):
        from ..blender import cloud as cloud_import

        s = context.scene.hpso
        if ACTIVE["proc"] is not None:
            self.report({"ERROR"}, "A calibration is already running")
            return {"CANCELLED"}
        if s.cloud is None:
            self.report({"ERROR"}, "Import a point-cloud sequence first (File > Import)")
            return {"CANCELLED"}
        source = Path(cloud_import.resolved_path(s.cloud))
        folder = source.parent if source.parent.is_dir() else Path(tempfile.gettempdir())
        self.output = str(folder / f"{source.stem}_subject.json")
        argv = operator_command(context, self.output)
        self.log = tempfile.TemporaryFile(mode="w+", encoding="utf-8")
        try:
            ACTIVE["proc"] = start_engine(argv, self.log)
        except OSError as exc:
            self.log.close()
            self.report({"ERROR"}, f"Cannot start the engine: {exc}")
            return {"CANCELLED"}
        s.status = "Calibrating the subject..."
        self._timer = context.window_manager.event_timer_add(0.25, window=context.window)
        context.window_manager.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        return self.invoke(context, None)

    def modal(self, context, event):
        if event.type == "ESC":
            release(ACTIVE["proc"])  # a --parent-watch engine stops on its own...
            ACTIVE["proc"].terminate()  # ...and SIGTERM makes sure
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        proc = ACTIVE["proc"]
        code = proc.poll()
        if code is None:
            return {"PASS_THROUGH"}
        context.window_manager.event_timer_remove(self._timer)
        release(proc)
        ACTIVE["proc"] = None
        self.log.seek(0)
        lines = [ln for ln in self.log.read().splitlines() if ln.strip()]
        self.log.close()
        s = context.scene.hpso
        if code != 0:
            s.status = "Calibration failed"
            self.report({"ERROR"}, lines[-1] if lines else f"engine exited with {code}")
            return {"CANCELLED"}
        try:
            s.status = apply_result(context, self.output)
        except ValueError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self.report({"INFO"}, s.status)
        return {"FINISHED"}
