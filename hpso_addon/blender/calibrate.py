"""Calibrate Subject's work: run ``python -m engine calibrate`` on the imported sequence,
then set the subject file it writes and rebuild the rig with its lengths, keys kept (not
when the calibration warns that its subject fits worse than the default proportions).

The engine runs as a subprocess (``commands.calibrate_command``, no shell;
``client.engine_env``) started with ``--parent-watch`` and a stdin pipe Blender holds open
and never writes to: when Blender ends, however it ends, the pipe closes and the engine
stops instead of calibrating on as an orphan.  ``ACTIVE["proc"]`` is the running one.
"""

from __future__ import annotations

import subprocess
import tempfile
from pathlib import Path

from ..core import client
from ..core.commands import calibrate_command
from ..core.engine_link import ENGINE_ROOT
from . import cloud, depth, fit
from .armature import is_rig, read_subject, rebuild_rig

ACTIVE: dict = {"proc": None}


def output_path(context) -> str:
    """Where the subject goes: ``<sequence>_subject.json`` beside the scene's sequence (in
    the temporary folder when that folder does not exist)."""
    source = Path(cloud.resolved_path(context.scene.hpso.cloud))
    folder = source.parent if source.parent.is_dir() else Path(tempfile.gettempdir())
    return str(folder / f"{source.stem}_subject.json")


def command(context, output: str | Path) -> list[str]:
    """The command Calibrate Subject runs for the scene's imported sequence."""
    s = context.scene.hpso
    return calibrate_command(fit.engine_python(context), depth.fit_input(s.cloud), output,
                             viewpoint=tuple(s.viewpoint) if s.use_viewpoint else None,
                             seed=s.seed, threads=s.threads, parent_watch=True)


def start_engine(argv: list[str], log) -> subprocess.Popen:
    """Start ``argv`` with stderr to ``log`` and stdin a pipe this process keeps open and
    never writes to: it closes when Blender ends (the OS closes it, however Blender ends),
    which an engine started with ``--parent-watch`` takes as the signal to stop."""
    env = client.engine_env(python=client.python_of(argv))
    return subprocess.Popen(argv, cwd=ENGINE_ROOT, env=env,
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


def warning_of(subject: dict) -> str | None:
    """The calibration's warning in a subject file's notes (``CalibrationResult.warning``:
    the estimate fits its own frames worse than the default proportions), or None."""
    notes = subject.get("notes")
    found = [n for n in notes if isinstance(n, str) and n.startswith("warning: ")] \
        if isinstance(notes, list) else []
    return found[0].removeprefix("warning: ") if found else None


def apply_result(context, path: str | Path) -> tuple[str, str, bool]:
    """Read the calibrated subject file, set it as the scene's subject, rebuild the rig
    (if there is one); returns (a status short enough for the sidebar's one label, the
    full message for the report and the Info log, whether it was applied).  A subject the
    calibration itself warns about is left unapplied: the file stays for the user to set by
    hand.  ValueError on a bad file."""
    subject = read_subject(str(path))
    warning = warning_of(subject)
    if warning is not None:
        return ("Calibration not applied: see Info log",
                f"Calibration not applied: {warning}. The subject is in {path}", False)
    s = context.scene.hpso
    s.subject_path = str(path)
    lengths = subject.get("lengths", {})
    text = ", ".join(f"{n} {100 * v:.1f}" for n, v in lengths.items())
    if is_rig(s.armature):
        rebuild_rig(s.armature, subject)
        return ("Subject calibrated, rig rebuilt",
                f"Calibrated subject (cm): {text}; {s.armature.name} rebuilt, keys kept", True)
    return "Subject calibrated", f"Calibrated subject (cm): {text}", True
