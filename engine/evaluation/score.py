"""Score a fit against ground truth: per-joint position error, PCK, speed; CSV and plot.

The fit is the engine's JSON Lines output (``engine.wire``): frame records carry the
sequence's ``frame`` number and ``joints`` (name -> [x, y, z] m).  The truth is
``truth.npz`` from ``evaluate synth`` (``joints`` (F,10,3) m, ``frames`` (F,), ``names``).
Frames are matched by number; truth frames the fit did not report count as missing
(they are listed, not silently dropped).
"""

from __future__ import annotations

import csv
import json
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import skeleton as sk
from .. import wire
from ..errors import InputError

PCK_THRESHOLDS = (0.05, 0.10)      # metres: PCK@50 mm and @100 mm


@dataclass
class Truth:
    frames: np.ndarray      # (F,) int64
    joints: np.ndarray      # (F,10,3) float64, skeleton.JOINTS order
    fps: float | None = None


def load_truth(path: str | Path) -> Truth:
    """Read and validate a truth file (never unpickles)."""
    src = str(path)
    if not Path(path).exists():  # is_zipfile says False for a missing file too
        raise InputError(src, "no such file")
    try:
        if not zipfile.is_zipfile(path):  # np.load would try a pickle and say so
            raise InputError(src, "not a valid npz (zip) archive — truncated or corrupt?")
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise InputError(src, "no such file") from None
    except (OSError, ValueError) as exc:
        raise InputError(src, f"not a readable .npz truth file ({exc})") from None
    for key in ("joints", "frames", "names"):
        if key not in data:
            raise InputError(src, f"truth file lacks '{key}'")
    names = [str(n) for n in data["names"]]
    joints = np.asarray(data["joints"], dtype=np.float64)
    frames = np.asarray(data["frames"])
    if joints.ndim != 3 or joints.shape[2] != 3 or joints.shape[1] != len(names):
        raise InputError(src, f"'joints' has shape {joints.shape}; expected (F, {len(names)}, 3)")
    if frames.shape != (joints.shape[0],) or frames.dtype.kind not in "iu":
        raise InputError(src, "'frames' must be F integers, one per joints row")
    missing = [n for n in sk.JOINTS if n not in names]
    if missing:
        raise InputError(src, f"truth lacks joint(s) {missing}")
    if not np.all(np.isfinite(joints)):
        raise InputError(src, "'joints' holds non-finite values")
    if len(np.unique(frames)) != len(frames):
        raise InputError(src, "'frames' repeats a frame number")
    order = [names.index(n) for n in sk.JOINTS]
    fps = float(data["fps"]) if "fps" in data else None
    return Truth(frames.astype(np.int64), joints[:, order], fps)


@dataclass
class Fit:
    frames: np.ndarray       # (F,) frame numbers
    joints: np.ndarray       # (F,10,3)
    seconds: np.ndarray      # (F,)
    iterations: np.ndarray   # (F,)
    cost: np.ndarray         # (F,)
    records: list[dict]
    header: dict | None


def load_fit(path: str | Path) -> Fit:
    """Frame records of a fit's JSONL output."""
    src = str(path)
    try:
        header, recs = wire.load(src)
    except FileNotFoundError:
        raise InputError(src, "no such file") from None
    except wire.WireError as exc:
        raise InputError(src, str(exc)) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(src, f"cannot read: {exc}") from None
    if not recs:
        raise InputError(src, "no frame records (did the fit fail? see its error/log lines)")
    joints = np.empty((len(recs), len(sk.JOINTS), 3))
    for i, r in enumerate(recs):
        for k, name in enumerate(sk.JOINTS):
            if name not in r["joints"]:
                raise InputError(src, f"frame record lacks joint {name!r}", frame=r["frame"])
            joints[i, k] = r["joints"][name]
    return Fit(
        frames=np.array([r["frame"] for r in recs], dtype=np.int64), joints=joints,
        seconds=np.array([r["seconds"] for r in recs], dtype=np.float64),
        iterations=np.array([r["iterations"] for r in recs], dtype=np.int64),
        cost=np.array([r["cost"] for r in recs], dtype=np.float64), records=recs,
        header=header,
    )


@dataclass
class Score:
    frames: np.ndarray       # (M,) matched frame numbers
    errors: np.ndarray       # (M,10) metres
    fit: Fit
    missing: np.ndarray      # truth frames without a fit record
    extra: np.ndarray        # fit frames without truth

    def summary(self) -> dict:
        e = self.errors
        per_frame = e.mean(axis=1)
        out = {
            "frames_scored": int(len(self.frames)),
            "frames_missing": [int(f) for f in self.missing],
            "frames_without_truth": [int(f) for f in self.extra],
            "mean_mm": 1000 * float(e.mean()),
            "median_mm": 1000 * float(np.median(e)),
            "max_mm": 1000 * float(e.max()),
            "worst_frame": int(self.frames[int(np.argmax(per_frame))]),
            "worst_frame_mean_mm": 1000 * float(per_frame.max()),
        }
        for t in PCK_THRESHOLDS:
            out[f"pck{int(t * 1000)}"] = float(np.mean(e < t))
        secs = self.fit.seconds[np.isin(self.fit.frames, self.frames)]
        out["seconds_total"] = float(secs.sum())
        out["fps"] = float(len(secs) / secs.sum()) if secs.sum() > 0 else None
        # The first frame bootstraps (and on an install's first run compiles the kernels):
        # the rate of the frames after it is the tracking's own.
        rest = secs[1:]
        out["fps_after_first"] = float(len(rest) / rest.sum()) if rest.sum() > 0 else None
        out["iterations_mean"] = float(
            self.fit.iterations[np.isin(self.fit.frames, self.frames)].mean()
        )
        joints = {}
        for k, name in enumerate(sk.JOINTS):
            col = e[:, k]
            joints[name] = {
                "mean_mm": 1000 * float(col.mean()),
                "median_mm": 1000 * float(np.median(col)),
                "max_mm": 1000 * float(col.max()),
                "worst_frame": int(self.frames[int(np.argmax(col))]),
                **{f"pck{int(t * 1000)}": float(np.mean(col < t)) for t in PCK_THRESHOLDS},
            }
        out["joints"] = joints
        return out


def score(fit: Fit, truth: Truth, source: str = "fit") -> Score:
    """Match frames by number and measure every joint's error."""
    common, fi, ti = np.intersect1d(fit.frames, truth.frames, return_indices=True)
    if common.size == 0:
        raise InputError(
            source, f"no frame number in common with the truth (fit {fit.frames[:3].tolist()}..."
                    f", truth {truth.frames[:3].tolist()}...)"
        )
    err = np.linalg.norm(fit.joints[fi] - truth.joints[ti], axis=2)
    return Score(common, err, fit, np.setdiff1d(truth.frames, fit.frames),
                 np.setdiff1d(fit.frames, truth.frames))


def table(summary: dict) -> str:
    """A plain-text table: one row per joint, then the overall line."""
    rows = [f"{'joint':<11} {'mean':>7} {'median':>7} {'max':>7} {'worst':>6} "
            f"{'PCK50':>6} {'PCK100':>6}   (mm, frame, fraction)"]
    for name, j in summary["joints"].items():
        rows.append(f"{name:<11} {j['mean_mm']:7.1f} {j['median_mm']:7.1f} {j['max_mm']:7.1f} "
                    f"{j['worst_frame']:6d} {j['pck50']:6.2f} {j['pck100']:6.2f}")
    s = summary
    rows.append(f"{'all':<11} {s['mean_mm']:7.1f} {s['median_mm']:7.1f} {s['max_mm']:7.1f} "
                f"{s['worst_frame']:6d} {s['pck50']:6.2f} {s['pck100']:6.2f}")
    fps = "n/a" if s["fps"] is None else f"{s['fps']:.2f} frames/s"
    after = s.get("fps_after_first")
    if after is not None:  # the first frame's bootstrap (or compiling) apart
        fps += f" ({after:.2f} after the first frame)"
    rows.append(f"frames scored {s['frames_scored']}, missing {len(s['frames_missing'])}, "
                f"fit speed {fps}, {s['iterations_mean']:.0f} iterations/frame")
    return "\n".join(rows)


def write_csv(sc: Score, path: str | Path) -> None:
    """One row per matched frame: joint errors (mm), mean, and the fit's own numbers."""
    idx = {int(f): i for i, f in enumerate(sc.fit.frames)}
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["frame"] + [f"{n}_mm" for n in sk.JOINTS]
                   + ["mean_mm", "cost", "iterations", "seconds", "mode"])
        for r, f in enumerate(sc.frames):
            i = idx[int(f)]
            rec = sc.fit.records[i]
            w.writerow([int(f)] + [f"{1000 * x:.2f}" for x in sc.errors[r]]
                       + [f"{1000 * sc.errors[r].mean():.2f}", f"{sc.fit.cost[i]:.6g}",
                          int(sc.fit.iterations[i]), f"{sc.fit.seconds[i]:.4f}",
                          rec.get("mode", "")])


def plot(sc: Score, path: str | Path, title: str = "") -> None:
    """Error over time per joint (PNG), with PCK thresholds drawn."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 5))
    for k, name in enumerate(sk.JOINTS):
        ax.plot(sc.frames, 1000 * sc.errors[:, k], label=name, lw=1,
                ls="-" if k < 7 else "--")
    ax.plot(sc.frames, 1000 * sc.errors.mean(axis=1), color="k", lw=2.5, label="mean")
    for t in PCK_THRESHOLDS:
        ax.axhline(1000 * t, color="grey", lw=0.8, ls=":")
    ax.set_xlabel("frame")
    ax.set_ylabel("joint position error (mm)")
    ax.set_title(title or "joint error over time")
    ax.legend(ncol=4, fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def run(fit_path: str | Path, truth_path: str | Path, out: str | Path | None) -> dict:
    """Score, print nothing; write per_frame.csv, errors.png, summary.json into ``out``."""
    sc = score(load_fit(fit_path), load_truth(truth_path), str(fit_path))
    summ = sc.summary()
    summ["fit"] = str(fit_path)
    summ["truth"] = str(truth_path)
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        write_csv(sc, out / "per_frame.csv")
        plot(sc, out / "errors.png", title=Path(fit_path).name)
        (out / "summary.json").write_text(json.dumps(summ, indent=2) + "\n", encoding="utf-8")
    return summ
