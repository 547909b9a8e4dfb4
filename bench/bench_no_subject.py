"""The fit without a subject file against the true subject: error, first record, wall time.

    .venv/bin/python bench/bench_no_subject.py [--files N] [--quick] [--keep DIR]

For ``sample_scenes/wave`` and the first N report takes (every BVH under ../shared/mocap,
frames 0:90 stride 3, noisy, one sensor: the report's rows), fits each with its true
subject file and with none (the default path: fit at once, calibrate beside, keep the
better), and prints both mean joint errors, their ratio, the seconds from the start of
the process to its first frame record, the wall time and the calibration's decision.
Measured, not a timed test.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from engine import wire  # noqa: E402
from engine.evaluation import score  # noqa: E402
from engine.evaluation.synth import Faults  # noqa: E402
from engine.evaluation.takes import synth_bvh  # noqa: E402

SHARED = ROOT.parent / "shared" / "mocap"


def report_bvhs(limit: int, prog: str) -> list[Path]:
    """The first ``limit`` BVH files under ``SHARED`` (the report's takes), sorted; none,
    said on stderr, when the folder holds none (then only the sample is run)."""
    bvhs = sorted(SHARED.rglob("*.bvh")) if SHARED.is_dir() else []
    if not bvhs:
        print(f"{prog}: {SHARED} holds no BVH file: only the sample is run", file=sys.stderr)
    return bvhs[:limit]


def run_fit(cloud: Path, out: Path, extra: list[str]) -> dict:
    """One ``engine fit`` writing to stdout: (first frame record s, wall s, records)."""
    cmd = [sys.executable, "-m", "engine", "fit", str(cloud), "--output", "-", "-q", *extra]
    t0 = time.perf_counter()
    first = None
    lines = []
    with subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, text=True) as proc:
        for line in proc.stdout:
            if first is None and '"type":"frame"' in line:
                first = time.perf_counter() - t0
            lines.append(line)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"bench_no_subject: {' '.join(cmd)} exited {proc.returncode}")
    out.write_text("".join(lines), encoding="utf-8")
    recs = [wire.decode(line) for line in lines]
    sub = next((r for r in recs if r["type"] == "subject"), None)
    return {"first": first, "wall": wall, "subject": sub}


def error(fit: Path, truth: Path) -> float:
    """Mean joint error in mm (the latest record of each frame: ``engine.wire.load``)."""
    sc = score.score(score.load_fit(fit), score.load_truth(truth), str(fit))
    return sc.summary()["mean_mm"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--files", type=int, default=9, help="report takes to run (default 9)")
    ap.add_argument("--quick", action="store_true", help="the sample and two report takes")
    ap.add_argument("--keep", metavar="DIR", help="keep the takes and fits here")
    args = ap.parse_args(argv)
    bvhs = report_bvhs(2 if args.quick else args.files, "bench_no_subject")
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(args.keep or tmp)
        takes = [("wave (sample)", ROOT / "sample_scenes" / "wave")]
        for b in bvhs:
            d = base / b.stem
            synth_bvh(b, d, frames="0:90", stride=3, faults=Faults(), seed=0)
            takes.append((b.name, d))
        print(f"{'take':<44} {'true mm':>8} {'none mm':>8} {'ratio':>6} {'first s':>8} "
              f"{'wall s':>7}  decision")
        ratios = []
        for name, d in takes:
            out_t, out_n = base / f"{d.name}_true.jsonl", base / f"{d.name}_none.jsonl"
            run_fit(d / "cloud.npz", out_t, ["--subject", str(d / "subject.json")])
            got = run_fit(d / "cloud.npz", out_n, [])
            e_t = error(out_t, d / "truth.npz")
            e_n = error(out_n, d / "truth.npz")
            ratios.append(e_n / e_t)
            sub = got["subject"] or {}
            print(f"{name:<44} {e_t:>8.1f} {e_n:>8.1f} {e_n / e_t:>6.2f} "
                  f"{got['first']:>8.2f} {got['wall']:>7.1f}  {sub.get('note', '?')}",
                  flush=True)
        print(f"mean ratio none/true {np.mean(ratios):.3f} over {len(ratios)} takes; "
              f"worst {np.max(ratios):.3f}")
        print(json.dumps({"ratios": [round(r, 3) for r in ratios]}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
