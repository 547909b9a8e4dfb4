"""Generate sample_scenes/ (seeded, reproducible): procedural gestures of our own model.

No fetched data goes into the repository: the motion is a procedural wave driven by
``engine.fitting.model`` forward kinematics, rendered by the evaluation body (``engine.evaluation.body``,
not the fitter's cylinders) and sensor model (``engine.evaluation.synth``).

    .venv/bin/python scripts/make_samples.py            # writes sample_scenes/{wave,tiny}
    .venv/bin/python scripts/make_samples.py --check    # regenerate to a temp dir, compare
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from engine import skeleton as sk  # noqa: E402
from engine.evaluation import body, synth  # noqa: E402
from engine.evaluation.takes import save_truth  # noqa: E402
from engine.fitting import model  # noqa: E402
from engine.io import save_npz  # noqa: E402

FPS = 30.0


def wave_params(n: int = 60) -> np.ndarray:
    """(n,24) params: a seated speaker raises the right hand and waves three times."""
    p = np.tile(model.CANONICAL, (n, 1))
    t = np.arange(n) / FPS
    ix = sk.dof_index

    def ease(a: float, b: float) -> np.ndarray:   # 0 -> 1 smoothly between times a, b
        x = np.clip((t - a) / (b - a), 0.0, 1.0)
        return x * x * (3 - 2 * x)

    up = ease(0.0, 0.5)
    wave = np.sin(2 * np.pi * 1.5 * (t - 0.5)) * ease(0.4, 0.6)
    # Right arm: from hanging to upper arm out and slightly forward, forearm up.
    p[:, ix("r_shoulder_rz")] = 70 + (10 - 70) * up
    p[:, ix("r_shoulder_rx")] = 10 + (20 - 10) * up
    p[:, ix("r_shoulder_ry")] = 0 + 80 * up
    p[:, ix("r_elbow_rx")] = 20 + (85 - 20) * up + 25 * wave
    p[:, ix("r_collar_rz")] = model.CANONICAL[ix("r_collar_rz")] - 8 * up  # raise it a little
    # The rest of the body moves a little, as people do.
    p[:, ix("root_rz")] = 3 * np.sin(2 * np.pi * 0.4 * t)
    p[:, ix("root_rx")] = 4 + 2 * np.sin(2 * np.pi * 0.3 * t)
    p[:, ix("neck_ry")] = 12 * np.sin(2 * np.pi * 0.35 * t)
    p[:, ix("clavicle_rx")] = 5
    p[:, ix("l_shoulder_rz")] = -72 + 3 * np.sin(2 * np.pi * 0.5 * t)
    p[:, ix("l_elbow_rx")] = 25 + 10 * np.sin(2 * np.pi * 0.5 * t)
    return model.clip(p)


def make(out: Path, params: np.ndarray, frames: np.ndarray, points: int, seed: int) -> None:
    subject = model.Subject()
    posed = body.posed_from_model(params, subject, FPS, frames)
    dims = body.dimensions(posed.joints)
    sensors = synth.default_sensors(1)
    opts = synth.Options(sensors, synth.Faults().scaled(0.5), seed, points)
    out.mkdir(parents=True, exist_ok=True)
    save_npz(out / "cloud.npz", synth.synthesise(posed, dims, opts), frames=frames, fps=FPS,
             viewpoints=np.array([s.position for s in sensors]))
    subj = model.Subject(lengths=subject.lengths,
                         radii=np.array([dims.radii()[n] for n in sk.LIMBS]))
    subj.save(out / "subject.json")
    save_truth(out / "truth.npz", posed, source="scripts/make_samples.py (procedural wave)",
               extra={"params": params, "seed": seed})


def generate(dest: Path) -> None:
    params = wave_params(60)
    make(dest / "wave", params, np.arange(60), 1000, seed=1)
    make(dest / "tiny", params[20:30], np.arange(20, 30), 500, seed=2)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(ROOT / "sample_scenes"))
    ap.add_argument("--check", action="store_true",
                    help="regenerate into a temporary folder and compare with --out")
    args = ap.parse_args()
    if not args.check:
        generate(Path(args.out))
        for f in sorted(Path(args.out).glob("*/*")):
            print(f"{f.relative_to(ROOT) if f.is_relative_to(ROOT) else f}: {f.stat().st_size} bytes")
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        generate(Path(tmp))
        bad = []
        for f in sorted(Path(tmp).glob("*/*.npz")):
            ref = Path(args.out) / f.relative_to(tmp)
            with np.load(f) as a, np.load(ref) as b:
                for k in a.files:
                    if a[k].dtype.kind in "fiu" and not np.array_equal(a[k], b[k]):
                        bad.append(f"{ref}:{k}")
        print("reproducible" if not bad else f"differs: {bad}")
        return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
