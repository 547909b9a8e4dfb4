"""Benchmark: fitting with calibrated lengths vs the true lengths vs the default lengths.

For each BVH file of the real motion capture in ../shared/mocap (env HPSO_SHARED
overrides), ``python -m engine evaluate synth`` renders noisy single-sensor clouds with the
true subject (subject.json, lengths measured from the mapped joints); then

* ``calibrate`` estimates a subject from the clouds alone (default stretch: first 3 s),
* ``fit`` runs three times over the same frames: --subject calibrated / true / default,
* ``evaluate score`` gives the mean per-joint error (mm) of each against truth.npz.

All of it is repeated for ``--seeds`` seeds (calibration and fits both take the seed): one
fit's error moves by several millimetres from seed to seed (an arm lost for a stretch), so
a single run cannot tell a 15 % difference from noise.  The table gives the mean over seeds
and each seed's numbers; the lengths table the mean deviation from the true lengths, and how
often the truth lies within 2 of calibration's reported sd (a check of its uncertainties).

Writes build/bench/calibrate.md (tables + command) and prints it.  Run from the repo root:

    .venv/bin/python bench/bench_calibrate.py [--files a.bvh,b.bvh] [--frames 0:90] [--seeds 3]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("HPSO_SHARED", ROOT.parent / "shared")) / "mocap"
DEFAULT_FILES = ("bandai_namco/dataset-1_byebye_normal_001.bvh",
                 "bandai_namco/dataset-2_wave-left-hand_normal_001.bvh",
                 "cmu/141_16.bvh")


_LOG_LOCK = threading.Lock()


def run(cmd: list[str], log) -> float:
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    with _LOG_LOCK:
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
    ap.add_argument("--seeds", type=int, default=3, help="seeds 0..N-1 (calibrate and fit)")
    ap.add_argument("--jobs", type=int, default=2, help="runs at a time")
    ap.add_argument("--out", default=str(ROOT / "build" / "bench"))
    args = ap.parse_args(argv)
    if not SHARED.is_dir():
        print(f"skipped: {SHARED} is absent (set HPSO_SHARED)", file=sys.stderr)
        return 0
    py = sys.executable
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "calibrate.log", "w", encoding="utf-8") as log:
        works = []
        for rel in args.files.split(","):
            work = out / "calibrate" / Path(rel).stem
            work.mkdir(parents=True, exist_ok=True)
            run([py, "-m", "engine", "evaluate", "synth", str(SHARED / rel), "--out",
                 str(work), "--frames", args.frames, "--stride", str(args.stride)], log)
            (work / "default.json").write_text(json.dumps(_default_subject()) + "\n",
                                               encoding="utf-8")
            works.append(work)

        def one(job: tuple[Path, int]) -> tuple:
            work, seed = job
            cal = work / f"calibrated_s{seed}.json"
            t_cal = run([py, "-m", "engine", "calibrate", str(work / "cloud.npz"),
                         "--output", str(cal), "--threads", str(args.threads),
                         "--seed", str(seed)], log)
            res = {}
            for name, subj in (("calibrated", cal), ("true", work / "subject.json"),
                               ("default", work / "default.json")):
                tag = f"{name}_s{seed}"
                run([py, "-m", "engine", "fit", str(work / "cloud.npz"), "--output",
                     str(work / f"fit_{tag}.jsonl"), "--subject", str(subj),
                     "--particles", str(args.particles), "--threads", str(args.threads),
                     "--seed", str(seed), "--quiet"], log)
                res[name] = _mean(mean_error(work, tag, py, log))
            true_s = json.loads((work / "subject.json").read_text())
            cal_s = json.loads(cal.read_text())
            dev = {n: 1e3 * (cal_s["lengths"][n] - true_s["lengths"][n])
                   for n in true_s["lengths"]}
            sd = {n: 1e3 * cal_s["uncertainty"]["lengths"][n] for n in dev}
            row = (work.name, seed, res, dev, sd, t_cal)
            print(_row(row), flush=True)
            return row

        # Independent (sequence, seed) runs, ``--jobs`` at a time (each single-threaded
        # by default, so the calibrate times are one core's).
        with ThreadPoolExecutor(max_workers=args.jobs) as pool:
            rows = list(pool.map(one, [(w, sd) for w in works for sd in range(args.seeds)]))
    text = _report(rows, args)
    (out / "calibrate.md").write_text(text, encoding="utf-8")
    print(text)
    return 0


def _default_subject() -> dict:
    sys.path.insert(0, str(ROOT))
    from engine.fitting import model

    return model.Subject().to_json()


def _mean(summary: dict) -> float:
    return float(summary["mean_mm"])


def _row(row) -> str:
    name, seed, res, _, _, t_cal = row
    c, t, d = (res[k] for k in ("calibrated", "true", "default"))
    return (f"| {name} | {seed} | {c:.1f} | {t:.1f} | {d:.1f} | {100 * (c / t - 1):+.1f} % "
            f"| {t_cal:.0f} s |")


def _report(rows, args) -> str:
    import numpy as np

    names = list(dict.fromkeys(r[0] for r in rows))
    lines = ["# Subject calibration benchmark", "",
             "Mean per-joint error (mm, all 10 joints, every fitted frame) of `fit` with the "
             "calibrated subject, the true subject (lengths measured from the BVH, radii of the "
             "rendered body) and the default subject, on noisy single-sensor clouds rendered "
             "from the real motion capture (`evaluate synth`, default faults); calibration "
             f"and fits repeated for seeds 0..{args.seeds - 1}.", "",
             "Command: `.venv/bin/python bench/bench_calibrate.py "
             f"--frames {args.frames} --particles {args.particles} --threads {args.threads} "
             f"--seeds {args.seeds} --jobs {args.jobs}`", "",
             "| sequence | calibrated | true | default | calibrated vs true | default / true |",
             "|---|---|---|---|---|---|"]
    for n in names:
        rs = [r for r in rows if r[0] == n]
        c, t, d = (float(np.mean([r[2][k] for r in rs])) for k in ("calibrated", "true",
                                                                   "default"))
        lines.append(f"| {n} | {c:.1f} | {t:.1f} | {d:.1f} | {100 * (c / t - 1):+.1f} % "
                     f"| {d / t:.1f}x |")
    if len(names) > 1:
        c, t, d = (float(np.mean([r[2][k] for r in rows])) for k in ("calibrated", "true",
                                                                     "default"))
        lines.append(f"| **all** | {c:.1f} | {t:.1f} | {d:.1f} | {100 * (c / t - 1):+.1f} % "
                     f"| {d / t:.1f}x |")
    lines += ["", "Each seed:", "",
              "| sequence | seed | calibrated | true | default | calibrated vs true "
              "| calibrate time |", "|---|---|---|---|---|---|---|"]
    lines += [_row(r) for r in rows]
    limbs = list(rows[0][3])
    lines += ["", "Calibrated minus true length (mm), mean over seeds (and its range):", "",
              "| sequence | " + " | ".join(limbs) + " |", "|---|" + "---|" * len(limbs)]
    cover = []
    for n in names:
        rs = [r for r in rows if r[0] == n]
        cells = []
        for limb in limbs:
            v = [r[3][limb] for r in rs]
            cells.append(f"{np.mean(v):+.0f} ({min(v):+.0f}..{max(v):+.0f})")
            cover += [abs(r[3][limb]) <= 2 * r[4][limb] for r in rs]
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    lines += ["", f"True length within 2 reported sd: {sum(cover)} of {len(cover)} "
              f"({100 * sum(cover) / len(cover):.0f} %; a calibrated 2-sd interval would "
              "hold ~95 %)."]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
