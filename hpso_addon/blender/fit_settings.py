"""The fit the scene's settings (``Scene.hpso``) and the add-on's preferences ask for.

The fit operators hand the context to these functions unchanged: ``options`` reads the
settings into the engine's ``FitOptions`` (with the capture volume's world box) and the rank
count, ``frame_options`` and
``resume_options`` are those of Fit Current Frame and Resume Fit (warm-started from a keyed
pose), ``session`` builds the ``FitSession`` that runs them.
"""

from __future__ import annotations

from pathlib import Path

import bpy

from ..core import sensor
from ..core.commands import FitOptions
from . import depth, fit, keying
from .armature import is_rig


def options(context, frames=None) -> tuple[FitOptions, int]:
    """The engine options and rank count of the scene's settings (0 = the preference)."""
    s = context.scene.hpso
    prefs = fit.addon_prefs(context)
    threads = s.threads or (prefs.default_threads if prefs else 0)
    if frames is None and s.use_scene_range:
        frames = (context.scene.frame_start, context.scene.frame_end + 1)  # B exclusive
    opts = FitOptions(
        particles=s.particles or None, seed=s.seed,
        cost=None if s.cost == "DEFAULT" else s.cost, flat=s.method == "FLAT",
        viewpoint=tuple(s.viewpoint) if s.use_viewpoint else None,
        threads=threads or None, frames=frames, volume=volume_bounds(context),
        background=background_folder(context),
    )
    ranks = s.ranks or (prefs.default_ranks if prefs else 1)
    return opts, ranks


def scene_range_note(context) -> tuple[str, str] | None:
    """("ERROR" | "WARNING", message) when Scene Range Only fits a range that misses the
    imported take, wholly or in part (the engine fits the frames the two share); else None."""
    s = context.scene.hpso
    if not s.use_scene_range or s.cloud is None:
        return None
    first, last = s.cloud.get("hpso_cloud_first"), s.cloud.get("hpso_cloud_last")
    if first is None or last is None:
        return None
    a, b = context.scene.frame_start, context.scene.frame_end
    take = f"the take's frames {first}-{last}"
    if b < first or a > last:
        return "ERROR", (f"The scene range {a}-{b} holds none of {take}; set the range or "
                         "turn off Scene Range Only")
    if a < first or b > last:
        return "WARNING", (f"The scene range {a}-{b} reaches beyond {take}: fitting frames "
                           f"{max(a, first)}-{min(b, last)}")
    return None


def background_folder(context) -> str | None:
    """The empty-room recording (``--background``) as an absolute path, or None."""
    path = context.scene.hpso.background.strip()
    return bpy.path.abspath(path) if path else None


def volume_bounds(context) -> tuple[float, ...] | None:
    """The capture volume's world box (``--volume``), or None without one."""
    box = context.scene.hpso.volume
    if box is None or not context.scene.hpso.use_volume:
        return None
    return sensor.box_bounds([list(row) for row in box.matrix_world], box.empty_display_size)


def sequence_end(context) -> int:
    """One past the last frame a fit covers (the scene range's or the sequence's end)."""
    s = context.scene.hpso
    if s.use_scene_range or s.cloud is None or "hpso_cloud_last" not in s.cloud:
        return context.scene.frame_end + 1
    return int(s.cloud["hpso_cloud_last"]) + 1


def resume_from(context) -> int | None:
    """The frame a resumed fit starts at -- the one after the last keyed frame -- or None
    when nothing is keyed or no frame is left after it."""
    s = context.scene.hpso
    if s.cloud is None or not is_rig(s.armature):
        return None
    keyed = keying.keyed_costs(s.armature)
    if not keyed:
        return None
    start = max(f for f, _ in keyed) + 1
    return start if start < sequence_end(context) else None


def frame_options(context, frame: int) -> tuple[FitOptions, int, tuple | None]:
    """Fit Current Frame: ``frame`` alone, warm-started from the pose keyed on the frame
    before it when there is one (else the engine bootstraps the frame).  The third value is
    that pose, (params, frame) or None, for ``session``."""
    try:
        params = keying.params_at_frame(context.scene.hpso.armature, frame - 1)
    except ValueError:
        params = None
    pose = None if params is None else (params, frame - 1)
    return (*options(context, frames=(frame, frame + 1)), pose)


def resume_options(context, start: int) -> tuple[FitOptions, int, tuple]:
    """Resume Fit: from ``start`` to the end, warm-started from the last keyed frame; the
    third value is that pose, (params, frame), for ``session``."""
    last = start - 1
    params = keying.params_at_frame(context.scene.hpso.armature, last)
    return (*options(context, frames=(start, sequence_end(context))), (params, last))


def output_path(context, tag: str | None = None) -> str | None:
    """The settings' output path (None = temporary); with ``tag``, ``_<tag>`` added to its
    name, so a partial run (one frame, a resume) never overwrites the sequence's output."""
    s = context.scene.hpso
    if not s.output_path:
        return None
    path = bpy.path.abspath(s.output_path)
    if tag is None:
        return path
    p = Path(path)
    return str(p.with_name(f"{p.stem}_{tag}{p.suffix or '.jsonl'}"))


def session(context, opts: FitOptions, ranks: int, output: str | None,
            init_pose: tuple | None = None) -> fit.FitSession:
    """The engine run of the scene's cloud onto the scene's armature, warm-started from
    ``init_pose`` (params, frame) when given."""
    s = context.scene.hpso
    return fit.FitSession(
        s.armature, depth.fit_input(s.cloud), output_path=output, options=opts,
        python=fit.engine_python(context), ranks=ranks, mpiexec=fit.engine_mpiexec(context),
        init_pose=init_pose,
    )
