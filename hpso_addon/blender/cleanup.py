"""Clean-up of a keyed fit inside Blender: smooth the parameter curves, re-key them.

The filtering itself is ``engine.fitting.smooth`` (numpy only, so it runs in Blender's Python):
the rig's keyed frames are read back as the 24 parameters, smoothed within the joint
limits, and keyed again.  The per-frame error curve lands on the armature object as two
keyed custom properties, visible in the Graph Editor: ``hpso_cost`` (the fit's cost,
keyed by the fit) and ``hpso_smooth_shift`` (millimetres the smoothing moved the frame's
farthest joint; a spike marks a frame that disagreed with its neighbours).
"""

from __future__ import annotations

from collections.abc import Callable

from ..core.engine_link import engine_module
from . import keying
from .armature import subject_of

SHIFT_PROP = "hpso_smooth_shift"
Report = Callable[[set, str], None] | None


class CleanupError(Exception):
    """A one-line reason the clean-up cannot run."""


def keyed_frames(arm_obj) -> list[tuple[int, float]]:
    """(frame, cost) of every fitted frame; frames of the action's range if no costs."""
    costs = keying.keyed_costs(arm_obj)
    if costs:
        return costs
    ad = arm_obj.animation_data
    if ad is None or ad.action is None:
        return []
    a, b = ad.action.frame_range
    return [(f, 0.0) for f in range(int(round(a)), int(round(b)) + 1)]


def smooth_rig(
    context,
    arm_obj,
    *,
    strength: float = 0.5,
    method: str = "savgol",
    report: Report = None,
) -> dict:
    """Smooth the rig's keyed fit in place; returns ``engine.fitting.smooth.error_curve``."""
    import numpy as np

    smooth = engine_module("fitting.smooth")
    if arm_obj is None or getattr(arm_obj, "type", None) != "ARMATURE":
        raise CleanupError(f"{getattr(arm_obj, 'name', arm_obj)!r} is not an armature")
    frames = keyed_frames(arm_obj)
    if not frames:
        raise CleanupError(f"{arm_obj.name} has no keyed fit to smooth")
    try:
        params = [keying.params_at_frame(arm_obj, f) for f, _ in frames]
    except ValueError as exc:
        raise CleanupError(str(exc)) from None
    scene = context.scene
    fps = scene.render.fps / scene.render.fps_base
    header = None
    subject = subject_of(arm_obj)
    if subject is not None:
        header = {"lengths": subject["lengths"], "radii": subject["radii"], "fps": fps}
    records = [
        {"type": "frame", "frame": int(f), "params": [float(v) for v in p], "cost": float(c)}
        for (f, c), p in zip(frames, params)
    ]
    try:
        smoothed = smooth.smooth_records(header, records, strength, method=method)
    except ValueError as exc:
        raise CleanupError(f"{arm_obj.name}: {exc}") from None
    for rec in smoothed:
        keying.key_record(arm_obj, rec)
        arm_obj[SHIFT_PROP] = 1000.0 * rec["smooth_shift"]
        arm_obj.keyframe_insert(f'["{SHIFT_PROP}"]', frame=rec["frame"], group="HPSO fit")
    curve = smooth.error_curve(smoothed)
    bad = [int(f) for f in np.asarray(curve["frame"])[np.asarray(curve["bad"])]]
    msg = (f"Smoothed {len(smoothed)} frames ({method}, strength {strength:g}); largest shift "
           f"{1000.0 * float(np.max(curve['shift'])):.1f} mm"
           + (f"; check frames {bad[:10]}" if bad else ""))
    if report is not None:
        report({"INFO"}, msg)
    else:
        print(msg)
    scene.frame_set(scene.frame_current)
    return curve
