"""Temporal clean-up of a fitted sequence: smoothing of the 24 parameter curves.

Numpy only (no scipy, no numba): the Blender add-on runs it inside Blender's own Python.
One ``strength`` knob in [0, 1] (0 = off) for two filters: ``"savgol"`` (default, offline),
a centred order-2 Savitzky-Golay filter whose window grows from 1/6 s to 1/2 s (5 to 15
records at 30 a second, never fewer than 5; its weights are checked against
``scipy.signal.savgol_filter`` in ``tests/test_smooth.py``), and
``"one_euro"`` (causal), Casiez et al.'s One Euro filter, whose minimum cut-off the strength
lowers.

Both filter the parameter curves, never joint positions, so the skeleton stays rigid.
Angles are unwrapped first and wrapped back after; every result is clipped to the joint
limits (``engine.fitting.model.LO/HI``), so no dof is pushed past its limit.  Runs of
frame numbers at the take's regular step (1, or a stride) are filtered separately: a gap
(skipped frames) is not bridged.
``error_curve`` gives per frame the fit's cost, how far the smoothing moved its joints, and
a robust outlier flag on both.  The command is ``python -m engine smooth`` (docs/blender.md).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from .. import skeleton as sk
from .. import wire
from ..errors import InputError
from . import model

METHODS = ("savgol", "one_euro")
SG_ORDER = 2
# The window's span (s) at strength -> 0 and 1; never fewer records than SG_MIN_WINDOW.
SG_SECONDS = (5.0 / 30.0, 15.0 / 30.0)
SG_MIN_WINDOW = 5  # the smallest window in which an order-2 fit smooths at all
DEFAULT_RATE = 30.0  # records per second when a take does not say
# One Euro minimum cut-off (Hz) at strength -> 0 and 1, and its speed coefficient.
OE_CUTOFF_WEAK, OE_CUTOFF_STRONG = 8.0, 0.4
OE_BETA = 0.02
OE_D_CUTOFF = 1.0
# A dof whose limit range covers a full turn is periodic (the trunk's yaw).
PERIODIC = model.IS_ANGLE & ((model.HI - model.LO) >= 360.0 - 1e-9)


# ---------------------------------------------------------------------------- filters


def savgol_weights(window: int, order: int) -> np.ndarray:
    """Least-squares polynomial smoothing weights, (window, window).

    Row ``i`` gives the value at sample ``i`` of the order-``order`` polynomial fitted
    to the ``window`` samples; the centre row is the classic Savitzky-Golay kernel and
    the other rows serve the ends of a signal (scipy's ``mode="interp"``).
    """
    if window % 2 != 1 or window <= order:
        raise ValueError(f"window must be odd and > order (got {window}, {order})")
    t = np.arange(window, dtype=np.float64) - window // 2
    vander = np.vander(t, order + 1, increasing=True)  # (window, order+1)
    return vander @ np.linalg.pinv(vander)  # hat matrix: fitted values from samples


def savgol(x: np.ndarray, window: int, order: int = SG_ORDER) -> np.ndarray:
    """Savitzky-Golay smoothing of ``x`` (F, D) along axis 0, polynomial fit at the ends.

    A signal shorter than the window gets the largest odd window that fits (and is
    returned unchanged when even that cannot exceed the order).
    """
    x = np.asarray(x, dtype=np.float64)
    n = x.shape[0]
    if n < window:
        window = n if n % 2 else n - 1
    if window <= order:
        return x.copy()
    hat = savgol_weights(window, order)
    half = window // 2
    out = np.empty_like(x)
    centre = hat[half]
    # Interior: a correlation with the centre row, via a sliding window view.
    view = np.lib.stride_tricks.sliding_window_view(x, window, axis=0)  # (n-w+1, D, w)
    out[half : n - half] = view @ centre
    # Ends: the polynomial fitted to the first / last window, evaluated there.
    out[:half] = hat[:half] @ x[:window]
    out[n - half :] = hat[half + 1 :] @ x[n - window :]
    return out


def _alpha(cutoff: np.ndarray | float, dt: float) -> np.ndarray:
    tau = 1.0 / (2.0 * math.pi * np.asarray(cutoff))
    return 1.0 / (1.0 + tau / dt)


def one_euro(
    x: np.ndarray,
    fps: float,
    min_cutoff: float,
    beta: float = OE_BETA,
    d_cutoff: float = OE_D_CUTOFF,
) -> np.ndarray:
    """The One Euro filter (Casiez, Roussel & Vogel, CHI 2012) along axis 0 of (F, D).

    Causal: each output depends only on that frame and earlier ones.
    """
    x = np.asarray(x, dtype=np.float64)
    if x.shape[0] == 0:
        return x.copy()
    dt = 1.0 / fps
    out = np.empty_like(x)
    out[0] = x[0]
    dx_hat = np.zeros(x.shape[1:])
    a_d = _alpha(d_cutoff, dt)
    for i in range(1, x.shape[0]):
        dx = (x[i] - out[i - 1]) / dt
        dx_hat = a_d * dx + (1.0 - a_d) * dx_hat
        a = _alpha(min_cutoff + beta * np.abs(dx_hat), dt)
        out[i] = a * x[i] + (1.0 - a) * out[i - 1]
    return out


# ---------------------------------------------------------------------------- params


def _check_strength(strength: float) -> float:
    if isinstance(strength, bool) or not isinstance(strength, (int, float)):
        raise ValueError(f"strength must be a number in [0, 1], got {strength!r}")
    if not 0.0 <= strength <= 1.0:
        raise ValueError(f"strength must be in [0, 1], got {strength}")
    return float(strength)


def savgol_window(strength: float, rate: float = DEFAULT_RATE) -> int:
    """The Savitzky-Golay window (odd, records) for a strength in (0, 1] at ``rate`` records
    per second: the span ``SG_SECONDS`` interpolates, in records, at least ``SG_MIN_WINDOW``.
    So a strength smooths over the same time at any frame rate (15 records at 30/s, 5 at
    10/s for strength 1)."""
    lo, hi = SG_SECONDS
    records = (lo + strength * (hi - lo)) * rate
    half = max(SG_MIN_WINDOW // 2, round((records - 1.0) / 2.0))
    return 2 * half + 1


def one_euro_cutoff(strength: float) -> float:
    """The One Euro minimum cut-off (Hz) for a strength in (0, 1], log-interpolated."""
    lw, ls = math.log(OE_CUTOFF_WEAK), math.log(OE_CUTOFF_STRONG)
    return math.exp(lw + strength * (ls - lw))


def frame_step(frames: np.ndarray) -> int:
    """The take's regular step between frame numbers: the most common positive difference
    (the smallest of equally common ones); 1 for fewer than two frames.  A take fitted at
    every third source frame (``--stride 3``) has step 3, and is no less continuous."""
    d = np.diff(np.asarray(frames))
    d = d[d > 0]
    if d.size == 0:
        return 1
    steps, counts = np.unique(d, return_counts=True)
    return int(steps[np.argmax(counts)])


def runs(frames: np.ndarray, step: int | None = None) -> list[slice]:
    """Slices of frame numbers one regular step apart (``step``, default
    ``frame_step(frames)``); a gap (a step longer than that, or a frame number out of
    order) starts a new run."""
    frames = np.asarray(frames)
    if frames.size == 0:
        return []
    step = frame_step(frames) if step is None else step
    breaks = np.flatnonzero(np.diff(frames) != step) + 1
    edges = [0, *breaks.tolist(), frames.size]
    return [slice(a, b) for a, b in zip(edges[:-1], edges[1:])]


def smooth_params(
    params: np.ndarray,
    strength: float,
    *,
    method: str = "savgol",
    fps: float | None = None,
    frames: np.ndarray | None = None,
) -> np.ndarray:
    """Smoothed copy of ``params`` (F, 24) in metres/degrees, always within the limits.

    ``frames`` (F,) are the frame numbers (gaps beyond the regular step are not bridged;
    default: consecutive);
    ``fps`` (frame numbers per second, default 30): both filters work at
    ``fps / frame_step(frames)`` records per second (the Savitzky-Golay window spans a
    time, the One Euro cut-offs are in Hz).
    """
    strength = _check_strength(strength)
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    p = np.asarray(params, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != sk.N_DOF:
        raise ValueError(f"params must be (frames, {sk.N_DOF}), got {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError("params contain NaN or infinity")
    if frames is None:
        frames = np.arange(p.shape[0])
    frames = np.asarray(frames)
    if frames.shape != (p.shape[0],):
        raise ValueError(f"frames must be ({p.shape[0]},), got {frames.shape}")
    if strength == 0.0 or p.shape[0] < 2:
        return model.clip(p)
    out = np.empty_like(p)
    # Records per second: ``fps`` counts frame numbers, and a strided take's step is > 1.
    step = frame_step(frames)
    rate = (DEFAULT_RATE if fps is None else float(fps)) / step
    for run in runs(frames, step):
        seg = p[run].copy()
        # Unwrap angles so a crossing of +-180 is a small step, not a full turn.
        seg[:, model.IS_ANGLE] = np.unwrap(seg[:, model.IS_ANGLE], period=360.0, axis=0)
        if method == "savgol":
            seg = savgol(seg, savgol_window(strength, rate))
        else:
            seg = one_euro(seg, rate, one_euro_cutoff(strength))
        out[run] = seg
    # Periodic dofs back into their [LO, LO + 360) turn; then every dof into its limits.
    lo = model.LO[PERIODIC]
    out[:, PERIODIC] = lo + np.mod(out[:, PERIODIC] - lo, 360.0)
    return model.clip(out)


def jitter(joints: np.ndarray) -> float:
    """Mean frame-to-frame acceleration of the joints (m/frame^2): |x[t+1] - 2x[t] + x[t-1]|."""
    joints = np.asarray(joints, dtype=np.float64)
    if joints.shape[0] < 3:
        return 0.0
    acc = joints[2:] - 2.0 * joints[1:-1] + joints[:-2]
    return float(np.linalg.norm(acc, axis=-1).mean())


def robust_flags(values: np.ndarray, k: float = 4.0) -> np.ndarray:
    """Values more than ``k`` robust deviations (MAD * 1.4826) above the median."""
    values = np.asarray(values, dtype=np.float64)
    if values.size == 0:
        return np.zeros(0, dtype=bool)
    med = np.median(values)
    mad = 1.4826 * np.median(np.abs(values - med))
    if mad <= 1e-12:
        mad = 1e-12 + 1e-6 * abs(med)
    return (values - med) > k * mad


# ---------------------------------------------------------------------------- records


def _subject_of(header: dict | None) -> model.Subject:
    if header is None:
        return model.Subject()
    return model.Subject.from_mapping(
        {"lengths": header["lengths"], "radii": header["radii"]}, "header"
    )


def smooth_records(
    header: dict | None,
    frames: list[dict],
    strength: float,
    *,
    method: str = "savgol",
) -> list[dict]:
    """Smoothed copies of frame records: new ``params``, their FK ``joints``, and
    ``smooth_shift`` (metres, the largest joint displacement the smoothing caused).

    ``cost`` stays the fit's cost of the raw pose (the cloud is not at hand here).
    """
    if not frames:
        return []
    subject = _subject_of(header)
    raw = np.array([f["params"] for f in frames], dtype=np.float64)
    if raw.ndim != 2 or raw.shape[1] != sk.N_DOF:
        raise ValueError(f"frame records must carry {sk.N_DOF} params each")
    numbers = np.array([f["frame"] for f in frames])
    fps = header.get("fps") if header else None
    new = smooth_params(raw, strength, method=method, fps=fps, frames=numbers)
    j_raw = model.forward_kinematics(raw, subject)
    j_new = model.forward_kinematics(new, subject)
    shift = np.linalg.norm(j_new - j_raw, axis=-1).max(axis=1)
    out = []
    for rec, p, j, s in zip(frames, new, j_new, shift):
        r = dict(rec)
        r["params"] = [float(v) for v in p]
        r["joints"] = {name: [float(c) for c in xyz] for name, xyz in zip(sk.JOINTS, j)}
        r["smooth_shift"] = float(s)
        out.append(r)
    return out


def error_curve(frames: list[dict], k: float = 4.0) -> dict[str, np.ndarray]:
    """Per-frame curve: ``frame``, ``cost``, ``shift`` (metres; 0 if not smoothed) and
    ``bad`` (cost or shift a robust outlier against the whole sequence)."""
    cost = np.array([f["cost"] for f in frames], dtype=np.float64)
    shift = np.array([f.get("smooth_shift", 0.0) for f in frames], dtype=np.float64)
    bad = robust_flags(cost, k)
    if shift.any():
        bad |= robust_flags(shift, k)
    return {
        "frame": np.array([f["frame"] for f in frames], dtype=np.int64),
        "cost": cost,
        "shift": shift,
        "bad": bad,
    }


def write_curve(path: str | Path, curve: dict[str, np.ndarray]) -> None:
    """The error curve as CSV: frame, cost, shift_mm, bad (0/1)."""
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["frame", "cost", "shift_mm", "bad"])
        for f, c, s, b in zip(curve["frame"], curve["cost"], curve["shift"], curve["bad"]):
            w.writerow([int(f), f"{c:.6g}", f"{1000.0 * s:.3f}", int(b)])


def smooth_file(
    src: str | Path, dst: str | Path, strength: float, *, method: str = "savgol"
) -> list[dict]:
    """Read a JSONL run, write it smoothed (header, skips and end kept, in order)."""
    src = str(src)
    try:
        with open(src, encoding="utf-8") as fh:
            records = list(wire.read(fh))
    except FileNotFoundError:
        raise InputError(src, "no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(src, f"cannot read: {exc}") from None
    except wire.WireError as exc:
        raise InputError(src, str(exc)) from None
    header, frames = wire.latest(records)  # a re-fit's records supersede (engine.wire)
    if not frames:
        raise InputError(src, "no frame records to smooth")
    try:
        smoothed = smooth_records(header, frames, strength, method=method)
    except (ValueError, KeyError) as exc:
        raise InputError(src, str(exc)) from None
    final = {id(f): s for f, s in zip(frames, smoothed)}
    out = []
    for rec in records:
        if rec["type"] == "frame":
            if id(rec) not in final:
                continue  # superseded by a re-fit
            rec = final[id(rec)]
        elif rec["type"] == "subject":
            continue  # its lengths are the header's now
        elif rec["type"] == "header":
            rec = dict(header)
            rec["settings"] = dict(rec.get("settings") or {})
            rec["settings"]["smooth"] = {"strength": strength, "method": method}
        out.append(rec)
    with open(dst, "w", encoding="utf-8") as fh:
        for rec in out:
            wire.write(fh, rec)
    return [r for r in out if r["type"] == "frame"]
