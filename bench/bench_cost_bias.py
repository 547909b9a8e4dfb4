"""Is the cost biased?  Compare the true pose's cost with the fitted pose's, and find how far
the cost's local minimum nearest the truth lies from it (search-independent).

    python bench/bench_cost_bias.py FIT.jsonl SYNTH_DIR [--frames 24] [--drift 6]
        [--no-hands] [--trunk-aspect K] [--threads 1]

SYNTH_DIR is an ``evaluate synth`` folder (cloud.npz, subject.json, truth.npz) and FIT.jsonl
a fit of its cloud.  The "true pose" is the 24 parameters closest (least squares, joint
positions) to the truth's joints; its residual (``ik``) is the part of the truth the model
cannot reach at all.  With an unbiased cost the true pose is the cheaper one and the local
minimum (Powell from the true pose, within 0.15 m / 25 deg of it) stays close to the truth.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numba
import numpy as np
from scipy.optimize import least_squares, minimize

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from engine import io, wire
from engine import skeleton as sk  # noqa: E402
from engine.evaluation import score
from engine.fitting import cost, model  # noqa: E402


def true_pose(joints: np.ndarray, start: np.ndarray, subject: model.Subject) -> tuple[np.ndarray, float]:
    """Parameters whose joints best match ``joints`` (10,3), and the mean residual (m)."""
    def res(q):
        return (model.forward_kinematics(q[None], subject)[0] - joints).ravel()
    q = least_squares(res, start, bounds=(model.LO, model.HI)).x
    return q, float(np.linalg.norm(res(q).reshape(-1, 3), axis=1).mean())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("fit", help="the fit's JSON Lines")
    p.add_argument("synth", help="evaluate synth folder")
    p.add_argument("--frames", type=int, default=24, help="frames compared (evenly spread)")
    p.add_argument("--drift", type=int, default=6, help="frames whose local minimum is sought")
    p.add_argument("--no-hands", action="store_true", help="cost without the hand capsules")
    p.add_argument("--trunk-aspect", type=float, default=1.0, help="trunk depth / width")
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    numba.set_num_threads(a.threads)
    folder = Path(a.synth)
    subject = model.Subject.load(folder / "subject.json")
    truth = score.load_truth(folder / "truth.npz")
    seq = io.open_sequence(folder / "cloud.npz")
    _, recs = wire.load(a.fit)
    s = cost.CostSettings(hands=not a.no_hands, trunk_aspect=a.trunk_aspect)
    numbers = truth.frames.tolist()
    print(f"cost: {s}")
    rows, drift = [], []
    picked = recs[:: max(1, len(recs) // a.frames)]
    step = max(1, len(picked) // max(a.drift, 1))
    for k, rec in enumerate(picked):
        tj = truth.joints[numbers.index(rec["frame"])]
        fitted = np.array(rec["params"], float)
        q, ik = true_pose(tj, fitted, subject)
        frame = cost.prepare_frame(seq.read(seq.index_of(rec["frame"])).points, seq.viewpoints)
        c_true, c_fit = cost.evaluate(np.stack([q, fitted]), subject, frame, s)
        fit_mm = np.linalg.norm(model.forward_kinematics(fitted[None], subject)[0] - tj, axis=1)
        rows.append((ik, fit_mm.mean(), c_true, c_fit))
        line = (f"frame {rec['frame']:5d}: ik {ik * 1e3:5.1f} mm, fit {fit_mm.mean() * 1e3:6.1f} mm, "
                f"cost true {c_true:.4f} fit {c_fit:.4f}")
        if k % step == 0 and len(drift) < a.drift:
            span = np.where(np.arange(model.N_DOF) < 3, 0.15, 25.0)
            lo, hi = np.maximum(model.LO, q - span), np.minimum(model.HI, q + span)
            m = minimize(lambda x, fr=frame: cost.evaluate(x, subject, fr, s)[0], q, method="Powell",
                         bounds=list(zip(lo, hi)), options=dict(maxfev=4000, xtol=1e-3))
            e = np.linalg.norm(model.forward_kinematics(m.x[None], subject)[0] - tj, axis=1)
            drift.append(e)
            line += f", local minimum {e.mean() * 1e3:5.1f} mm from the truth"
        print(line, flush=True)
    r = np.array(rows)
    print(f"{len(r)} frames: ik residual {r[:, 0].mean() * 1e3:.1f} mm, fit error "
          f"{r[:, 1].mean() * 1e3:.1f} mm; true pose cheaper in {(r[:, 2] < r[:, 3]).sum()}/{len(r)}"
          f" (mean true - fit {np.mean(r[:, 2] - r[:, 3]):+.4f})")
    if drift:
        d = np.array(drift) * 1e3
        print(f"local minimum nearest the truth, {len(d)} frames: {d.mean():.1f} mm from it; "
              "per joint " + " ".join(f"{n} {v:.0f}" for n, v in zip(sk.JOINTS, d.mean(axis=0))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
