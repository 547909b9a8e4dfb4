"""Where the calibration's length errors come from: the estimator, or the body's shape?

    .venv/bin/python bench/bench_shape_bias.py [--files N] [--jobs J] [--seed S] [--keep DIR]

For ``sample_scenes/wave`` and the first N report takes (every BVH under ../shared/mocap,
frames 0:90 stride 3, noisy, one sensor: the no-subject benchmark's takes), per take:
1. ``calibrate`` it (seed S) and ``fit`` it with the calibrated subject;
2. render the fitted poses again at the calibrated subject, with the same sensor model
   and faults, twice: on the fitter's own surface (its cylinders, domes and hand
   capsules) and on the evaluation's body (the surface every
   benchmark cloud is rendered with, ``engine.evaluation.body``);
3. calibrate each rendering: what comes back minus what went in is the calibration's bias
   on that kind of surface, at this take's poses and viewpoint (a parametric bootstrap);
4. the bias-corrected lengths, calibrated - body bias, and the fits' mean joint errors with
   the true subject, the calibrated one and the corrected one (the calibrated radii).

Prints calibrated - true lengths, both biases and the corrected lengths' errors (mm, the
nine limbs of ``engine.skeleton.LIMBS``), then the means.  Measured, not a timed test;
about 5 minutes a take on one core.  Not in ``make bench``: it is a diagnosis
(docs/calibration.md).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_no_subject import report_bvhs  # noqa: E402  (this folder: the script's own)

from engine import skeleton as sk  # noqa: E402
from engine import wire  # noqa: E402
from engine.evaluation import body, score, synth  # noqa: E402
from engine.evaluation.takes import synth_bvh  # noqa: E402
from engine.fitting import cost, model  # noqa: E402
from engine.io import open_sequence, save_npz  # noqa: E402
from tests.support.synthetic import sample_surface  # noqa: E402

DENSE = 60000  # model-surface samples per frame before the sensor's z-buffer
HAND_SAMPLES = 3000  # per hand capsule: about the limbs' density


def engine(*args: str) -> None:
    done = subprocess.run([sys.executable, "-m", "engine", *args], cwd=ROOT,
                          capture_output=True, text=True)
    if done.returncode:
        raise SystemExit(f"bench_shape_bias: engine {' '.join(args)} failed: "
                         + (done.stderr.strip().splitlines() or ["?"])[-1])


def capsule(a: np.ndarray, b: np.ndarray, r: float, m: int, rng) -> np.ndarray:
    """``m`` samples uniform on the capsule of radius ``r`` around the segment a-b."""
    axis = b - a
    length = float(np.linalg.norm(axis))
    e = axis / length
    d = rng.normal(size=(m, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    along = d @ e
    side = rng.random(m) < length / (length + 2.0 * r)  # side 2 pi r L, caps 4 pi r^2
    radial = d - along[:, None] * e
    radial /= np.maximum(np.linalg.norm(radial, axis=1, keepdims=True), 1e-12)
    on_side = a + rng.random(m)[:, None] * axis + r * radial
    on_cap = np.where(along[:, None] > 0, b, a) + r * d
    return np.where(side[:, None], on_side, on_cap)


def model_surface(params: np.ndarray, subject: model.Subject, seed: int) -> np.ndarray:
    """Dense samples of the fitter's surface at one pose: its limbs
    (``tests/support/synthetic.py``) and its hand capsules (``cost.hand_geometry``)."""
    rng = np.random.default_rng(seed)
    parts = [sample_surface(params, subject, DENSE, seed=seed).astype(np.float64)]
    joints = model.forward_kinematics(params[None], subject)[0]
    hlen, hrad = cost.hand_geometry(subject, cost.CostSettings())
    for name in sk.HAND_LIMBS:
        li = sk.LIMBS.index(name)
        elbow = joints[sk.JOINTS.index(sk.bone(name)["parent"])]
        wrist = joints[sk.JOINTS.index(name)]
        e = (wrist - elbow) / np.linalg.norm(wrist - elbow)
        parts.append(capsule(wrist, wrist + e * hlen[li], hrad[li], HAND_SAMPLES, rng))
    return np.vstack(parts)


def fitted(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(frame numbers, params (F,24)) of a fit's latest records (``engine.wire.load``)."""
    _, frames = wire.load(str(path))
    return np.array([f["frame"] for f in frames]), np.array([f["params"] for f in frames])


def render(take: Path, fit: Path, subject: model.Subject, out: Path, surface: str,
           seed: int) -> Path:
    """The fit's poses at ``subject`` rendered on ``surface`` ("model" or "body") by the
    take's sensor, with the default faults; as many points per frame as the take."""
    seq = open_sequence(take / "cloud.npz")
    numbers, params = fitted(fit)
    (vp,) = np.asarray(seq.viewpoints)
    sensor = synth.Sensor(position=tuple(vp), target=(0.0, 0.0, 0.3))  # as synth's default
    faults = synth.Faults()
    n_points = int(np.median([len(seq.read(i).points) for i in range(len(seq))]))
    out.mkdir(parents=True, exist_ok=True)
    if surface == "body":
        posed = body.posed_from_model(params, subject, seq.fps or 30.0, numbers)
        opts = synth.Options([sensor], faults, seed, n_points)
        clouds = synth.synthesise(posed, body.dimensions(posed.joints), opts)
    else:
        def model_clouds():
            rng = np.random.default_rng(seed)
            for n, p in zip(numbers, params):
                view = synth.render(model_surface(p, subject, seed * 100003 + int(n)), sensor)
                pts = synth.apply_faults(view, sensor, faults, seed, int(n), 0)
                n_out = int(round(n_points * faults.outliers))  # as synth.synthesise
                keep = min(n_points - n_out, len(pts))
                pts = pts[np.sort(rng.choice(len(pts), keep, replace=False))]
                lo, hi = pts.min(axis=0) - 0.3, pts.max(axis=0) + 0.3
                yield np.vstack([pts, rng.uniform(lo, hi, (n_out, 3))]).astype(np.float32)
        clouds = model_clouds()
    save_npz(out / "cloud.npz", clouds, frames=numbers, fps=seq.fps,
             viewpoints=np.array([sensor.position]))
    return out / "cloud.npz"


def mean_error(take: Path, subject: Path, out: Path, seed: int) -> float:
    engine("fit", str(take / "cloud.npz"), "--subject", str(subject), "--output", str(out),
           "-q", "--threads", "1", "--seed", str(seed))
    sc = score.score(score.load_fit(out), score.load_truth(take / "truth.npz"), str(out))
    return sc.summary()["mean_mm"]


def one_take(name: str, take: Path, work: Path, seed: int) -> dict:
    work.mkdir(parents=True, exist_ok=True)
    cal = work / "calibrated.json"
    engine("calibrate", str(take / "cloud.npz"), "-o", str(cal), "--seed", str(seed),
           "--threads", "1", "-q")
    c = model.Subject.load(cal)
    e_cal = mean_error(take, cal, work / "fit_calibrated.jsonl", seed)
    bias = {}
    for surface in ("model", "body"):
        cloud = render(take, work / "fit_calibrated.jsonl", c, work / surface, surface,
                       seed + 100)
        back = work / surface / "calibrated.json"
        engine("calibrate", str(cloud), "-o", str(back), "--seed", str(seed), "--threads", "1",
               "-q")
        bias[surface] = model.Subject.load(back).lengths - c.lengths
    corrected = model.Subject(lengths=np.clip(c.lengths - bias["body"], *sk.LENGTH_BOUNDS),
                              radii=c.radii)
    corrected.save(work / "corrected.json")
    t = model.Subject.load(take / "subject.json")
    return {
        "name": name,
        "calibrated": 1e3 * (c.lengths - t.lengths),
        "model_bias": 1e3 * bias["model"],
        "body_bias": 1e3 * bias["body"],
        "corrected": 1e3 * (corrected.lengths - t.lengths),
        "true_mm": mean_error(take, take / "subject.json", work / "fit_true.jsonl", seed),
        "calibrated_mm": e_cal,
        "corrected_mm": mean_error(take, work / "corrected.json", work / "fit_corrected.jsonl",
                                   seed),
    }


def row(label: str, v: np.ndarray) -> str:
    return f"  {label:<11}" + " ".join(f"{x:>+6.0f}" for x in v) + f"   |mean| {np.abs(v).mean():5.1f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--files", type=int, default=9, help="report takes to run (default 9)")
    ap.add_argument("--jobs", type=int, default=2, help="takes at once (default 2)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keep", metavar="DIR", help="keep the takes, renders and fits here")
    args = ap.parse_args(argv)
    bvhs = report_bvhs(args.files, "bench_shape_bias")
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(args.keep or tmp)
        takes = [("wave (sample)", ROOT / "sample_scenes" / "wave")]
        for b in bvhs:
            synth_bvh(b, base / b.stem, frames="0:90", stride=3, faults=synth.Faults(), seed=0)
            takes.append((b.name, base / b.stem))
        with ProcessPoolExecutor(args.jobs) as pool:
            jobs = [pool.submit(one_take, name, d, base / f"{d.name}_work", args.seed)
                    for name, d in takes]
            results = [j.result() for j in jobs]
    print("lengths (mm):" + "".join(f" {n[:6]:>6}" for n in sk.LIMBS))
    for r in results:
        print(f"{r['name']}: error true {r['true_mm']:.1f}, calibrated {r['calibrated_mm']:.1f} "
              f"({r['calibrated_mm'] / r['true_mm']:.2f}), corrected {r['corrected_mm']:.1f} "
              f"({r['corrected_mm'] / r['true_mm']:.2f}) mm")
        for key in ("calibrated", "model_bias", "body_bias", "corrected"):
            print(row(key, r[key]))
    print("mean over the takes:")
    for key in ("calibrated", "model_bias", "body_bias", "corrected"):
        print(row(key, np.mean([r[key] for r in results], axis=0)))
    for key in ("calibrated", "corrected"):
        e = np.mean([np.abs(r[key]).mean() for r in results])
        ratio = np.mean([r[f"{key}_mm"] / r["true_mm"] for r in results])
        print(f"{key}: mean |length error| {e:.1f} mm, mean error ratio to the true subject "
              f"{ratio:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
