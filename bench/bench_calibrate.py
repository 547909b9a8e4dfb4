"""Benchmark: fitting with calibrated lengths vs the true lengths vs the default lengths.

For each BVH file of the real motion capture in ../shared/mocap (env HPSO_SHARED
overrides), ``python -m engine evaluate synth`` renders noisy single-sensor clouds with the
true subject (subject.json, lengths measured from the mapped joints); then

* ``calibrate`` estimates a subject from the clouds alone (default stretch: first 3 s),
* ``fit`` runs three times over the same frames: --subject calibrated / true / default,
* ``evaluate score`` gives the mean per-joint error (mm) of each against truth.npz.

Writes build/bench/calibrate.md (table + command) and prints it.  Run from the repo root:

    .venv/bin/python bench/bench_calibrate.py [--files a.bvh,b.bvh] [--frames 0:90]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("HPSO_SHARED", ROOT.parent / "shared")) / "mocap"
DEFAULT_FILES = ("bandai_namco/dataset-1_byebye_normal_001.bvh",
                 "bandai_namco/dataset-2_wave-left-hand_normal_001.bvh",
                 "cmu/141_16.bvh")


def run(cmd: list[str], log) -> float:
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    log.write("$ " + " ".join(cmd) + "\n" + proc.stderr[-4000:] + "\n")
    if proc.returncode != 0:
        raise SystemExit(f"failed ({proc.returncode}): {' '.join(cmd)}\n{proc.stderr[-2000:]}")
    return time.perf_counter() - t0


def mean_error(work: Path, name: str, py: str, log) -> dict:
    run([py, "-m", "engine", "evaluate", "score", str(work / f"fit_{name}.jsonl"),
         str(work / "truth.npz"), "--out", str(work / f"score_{name}")], log)
    return json.loads((work / f"score_{name}" / "summary.json").read_text())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--files", default=",".join(DEFAULT_FILES))
    ap.add_argument("--frames", default="0:90", help="BVH frames rendered and fitted")
    ap.add_argument("--stride", type=int, default=1)
    ap.add_argument("--particles", type=int, default=100)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=str(ROOT / "build" / "bench"))
    args = ap.parse_args(argv)
    if not SHARED.is_dir():
        print(f"skipped: {SHARED} is absent (set HPSO_SHARED)", file=sys.stderr)
        return 0
    py = sys.executable
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    with open(out / "calibrate.log", "w", encoding="utf-8") as log:
        for rel in args.files.split(","):
            bvh = SHARED / rel
            work = out / "calibrate" / Path(rel).stem
            work.mkdir(parents=True, exist_ok=True)
            run([py, "-m", "engine", "evaluate", "synth", str(bvh), "--out", str(work),
                 "--frames", args.frames, "--stride", str(args.stride)], log)
            t_cal = run([py, "-m", "engine", "calibrate", str(work / "cloud.npz"), "--output",
                         str(work / "calibrated.json"), "--threads", str(args.threads)], log)
            default = work / "default.json"
            default.write_text(json.dumps(_default_subject()) + "\n", encoding="utf-8")
            res = {}
            for name, subj in (("calibrated", work / "calibrated.json"),
                               ("true", work / "subject.json"), ("default", default)):
                run([py, "-m", "engine", "fit", str(work / "cloud.npz"), "--output",
                     str(work / f"fit_{name}.jsonl"), "--subject", str(subj), "--particles",
                     str(args.particles), "--threads", str(args.threads), "--quiet"], log)
                res[name] = mean_error(work, name, py, log)
            true_l = json.loads((work / "subject.json").read_text())["lengths"]
            cal_l = json.loads((work / "calibrated.json").read_text())["lengths"]
            dev = {n: 1e3 * (cal_l[n] - true_l[n]) for n in true_l}
            rows.append((rel, res, dev, t_cal))
            print(_row(rel, res, t_cal), flush=True)
    text = _report(rows, args)
    (out / "calibrate.md").write_text(text, encoding="utf-8")
    print(text)
    return 0


def _default_subject() -> dict:
    sys.path.insert(0, str(ROOT))
    from engine import model

    return model.Subject().to_json()


def _mean(summary: dict) -> float:
    return float(summary["mean_mm"])


def _row(rel: str, res: dict, t_cal: float) -> str:
    c, t, d = (_mean(res[k]) for k in ("calibrated", "true", "default"))
    return (f"| {Path(rel).stem} | {c:.1f} | {t:.1f} | {d:.1f} | {100 * (c / t - 1):+.1f} % "
            f"| {t_cal:.0f} s |")


def _report(rows, args) -> str:
    lines = ["# Subject calibration benchmark", "",
             "Mean per-joint error (mm, all 10 joints, every fitted frame) of `fit` with the "
             "calibrated subject, the true subject (lengths measured from the BVH, radii of the "
             "rendered body) and the default subject, on noisy single-sensor clouds rendered "
             "from the real motion capture (`evaluate synth`, default faults).", "",
             "Command: `.venv/bin/python bench/bench_calibrate.py "
             f"--frames {args.frames} --particles {args.particles} --threads {args.threads}`",
             "", "| sequence | calibrated | true | default | calibrated vs true | calibrate time |",
             "|---|---|---|---|---|---|"]
    lines += [_row(rel, res, t) for rel, res, _, t in rows]
    lines += ["", "Calibrated minus true length (mm):", "",
              "| sequence | " + " | ".join(rows[0][2]) + " |",
              "|---|" + "---|" * len(rows[0][2])]
    for rel, _, dev, _ in rows:
        lines.append(f"| {Path(rel).stem} | " + " | ".join(f"{v:+.0f}" for v in dev.values())
                     + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
