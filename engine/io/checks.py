"""What a frame's points must satisfy: finite rows, plausible metres, valid fps/viewpoints.

``validate_points`` scales a raw (N,3) array, drops non-finite rows (with a note) and checks
units; ``check_units`` raises ``UnitError`` when the robust extent (1st..99th percentile per
axis) exceeds ``MAX_SPAN`` m, is under ``MIN_SPAN`` m for ``MIN_SPAN_POINTS`` or more points,
or the centre lies beyond ``MAX_CENTRE`` m (points all at one position say that instead of
a unit).  ``check_fps`` / ``check_viewpoints`` validate the
sequence metadata of an npz or a ``sequence.json``.  All errors are one-line ``InputError``.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError

MAX_SPAN = 20.0  # metres: no upper body spans more; millimetres read as metres span ~2000
MIN_SPAN = 0.01  # metres: a person's cloud in kilometres would span ~0.002
MIN_SPAN_POINTS = 10  # below this a frame is too sparse to judge its size
MAX_CENTRE = 1000.0  # metres from the origin; float32 keeps ~0.1 mm there


class UnitError(InputError):
    """A frame whose coordinates are implausible for a person in metres (wrong unit)."""



def validate_points(
    raw: np.ndarray, source: str, number: int | None, scale: float = 1.0
) -> tuple[np.ndarray, list[str]]:
    """Scale, drop non-finite rows, check units; float32 (N,3) C-contiguous and notes."""
    pts = np.asarray(raw)
    n = len(pts)
    if n == 0:
        raise InputError(source, "no points", frame=number)
    # float64 for the checks: float32 would turn 1e39 into inf and hide how big it was.
    # (Signalling NaNs and overflow raise FP flags on the way; they are handled below.)
    with np.errstate(invalid="ignore", over="ignore"):
        pts = pts.astype(np.float64, copy=False)
        if scale != 1.0:
            pts = pts * scale
    good = np.isfinite(pts).all(axis=1)
    notes = []
    kept = int(good.sum())
    if kept == 0:
        raise InputError(source, f"all {n} points are non-finite (NaN/inf)", frame=number)
    if kept < n:
        pts = pts[good]
        notes.append(f"dropped {n - kept} non-finite points")
    check_units(pts, source, number)
    with np.errstate(invalid="ignore", over="ignore"):
        out = np.ascontiguousarray(pts, dtype=np.float32)
    if not np.isfinite(out).all():  # finite in float64 but beyond float32's range
        raise UnitError(source, "coordinates exceed float32's range", frame=number)
    return out, notes


def _fmt(x: float) -> str:
    return f"{x:.3g}" if x < 1 else f"{x:.0f}" if x >= 100 else f"{x:.1f}"


def _plausible(lo: np.ndarray, hi: np.ndarray, n: int) -> bool:
    span = float((hi - lo).max())
    return (span <= MAX_SPAN and (n < MIN_SPAN_POINTS or span >= MIN_SPAN)
            and float(np.abs((lo + hi) / 2).max()) <= MAX_CENTRE)


def check_units(pts: np.ndarray, source: str, number: int | None) -> None:
    """Raise ``UnitError`` if finite (N,3) metres cannot be a person seen by a sensor."""
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    if _plausible(lo, hi, len(pts)):
        return  # the common case, without the cost of percentiles
    if len(pts) >= 3:  # judge by the 1st..99th percentile: a few stray points are not a unit
        lo, hi = np.percentile(pts, [1.0, 99.0], axis=0)
        if _plausible(lo, hi, len(pts)):
            return
    span = float((hi - lo).max())
    if span > MAX_SPAN:
        if span <= 300.0:
            hint = "is this in centimetres or millimetres? pass --scale 0.01 or --scale 0.001"
        elif span <= 20000.0:
            hint = "is this in millimetres? pass --scale 0.001"
        else:
            hint = "far too large for a person: wrong unit or corrupt data"
        raise UnitError(source, f"coordinates span {_fmt(span)} m — {hint}", frame=number)
    if len(pts) >= MIN_SPAN_POINTS and not (pts != pts[0]).any():
        where = ", ".join(f"{float(v):.3g}" for v in pts[0])
        raise UnitError(source, f"all {len(pts)} points are at one position ({where}): no "
                        "cloud in these numbers", frame=number)
    if len(pts) >= MIN_SPAN_POINTS and span < MIN_SPAN:
        raise UnitError(
            source,
            f"coordinates span only {span:.3g} m over {len(pts)} points — too small for a "
            "person in metres; wrong unit? (pass --scale, e.g. --scale 1000 for kilometres)",
            frame=number,
        )
    centre = float(np.abs((lo + hi) / 2).max())
    if centre > MAX_CENTRE:
        raise UnitError(
            source,
            f"cloud centre is {_fmt(centre)} m from the origin — expected sensor-frame "
            "coordinates within metres (wrong unit, or shift the cloud near the origin)",
            frame=number,
        )



def check_fps(value: object, src: str) -> float:
    try:
        fps = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise InputError(src, f"fps {value!r} is not a number") from None
    if isinstance(value, bool) or not np.isfinite(fps) or fps <= 0:
        raise InputError(src, f"fps {value!r} must be a positive finite number")
    return fps


def check_viewpoints(value: object, src: str, scale: float) -> np.ndarray:
    try:
        vp = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(src, "viewpoints must be numbers: [x, y, z] or a list of them") from None
    if vp.shape == (3,):
        vp = vp[None]
    if vp.ndim != 2 or vp.shape[1] != 3 or len(vp) == 0:
        raise InputError(src, f"viewpoints have shape {vp.shape}, expected (C, 3)")
    if not np.isfinite(vp).all():
        raise InputError(src, "viewpoints contain NaN/inf")
    vp = vp * scale
    if np.abs(vp).max() > MAX_CENTRE:
        raise InputError(src, f"a viewpoint is {np.abs(vp).max():.0f} m from the origin — wrong unit?")
    return vp

