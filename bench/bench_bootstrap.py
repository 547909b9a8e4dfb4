"""Bootstrap benchmark (not a test): a fit started from scratch on any frame of a take, as
``fit --frames A:B`` or a lost track does; how often it loses a limb, and how long it takes.

    .venv/bin/python bench/bench_bootstrap.py [--stride 3] [--seeds 0,1] [--threads N]
                                              [--out build/bench]

Takes: the bundled wave sample (its own subject) and bench_fit's two clouds rendered from
real motion capture in ../shared/mocap (or $HPSO_SHARED; skipped with a note where absent).
Every ``--stride``-th frame is fitted alone by a fresh tracker with the default settings,
once per seed.  A start is *lost* when any joint is more than ``LOST_MM`` from the truth
(a limb on the wrong side of the body or left hanging).  Seconds are the frame's own
(``FrameFit.seconds``), after the kernels are compiled.  Everything printed is measured in
this run; the rows also go to OUT/bench_bootstrap.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numba
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from bench_fit import SEQUENCES, Data, make_clouds, shared  # noqa: E402

from engine.fitting.tracker import FitSettings, Tracker  # noqa: E402

LOST_MM = 150.0
SAMPLE = ROOT / "sample_scenes" / "wave"


def starts(data: Data, stride: int, seeds: list[int], threads: int) -> dict:
    errs, worst, secs, lost = [], [], [], []
    for i in range(0, len(data.frames), stride):
        frame = data.frames[i]
        for seed in seeds:
            tr = Tracker(data.subject, FitSettings(seed=seed), viewpoints=data.seq.viewpoints)
            with numba_threads(threads):
                r = tr.fit(frame.points, frame.index)
            e = np.linalg.norm(r.joints - data.truth[frame.number], axis=1) * 1000
            errs.append(float(e.mean()))
            worst.append(float(e.max()))
            secs.append(float(r.seconds))
            if e.max() > LOST_MM:
                lost.append((frame.number, seed))
    return {"starts": len(errs), "lost": len(lost), "lost_at": lost,
            "mean_mm": float(np.mean(errs)), "median_worst_mm": float(np.median(worst)),
            "median_s": float(np.median(secs)), "max_s": float(np.max(secs))}


class numba_threads:
    def __init__(self, n: int):
        self.n = n

    def __enter__(self):
        self.old = numba.get_num_threads()
        numba.set_num_threads(self.n)

    def __exit__(self, *exc):
        numba.set_num_threads(self.old)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stride", type=int, default=3, help="every Nth frame (default 3)")
    ap.add_argument("--seeds", default="0,1", help="comma-separated fit seeds (default 0,1)")
    ap.add_argument("--threads", type=int, default=numba.config.NUMBA_NUM_THREADS)
    ap.add_argument("--out", type=Path, default=ROOT / "build" / "bench")
    args = ap.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",") if s]
    takes = [("wave (sample)", SAMPLE)]
    if shared().is_dir():
        takes += [(name, make_clouds(name, rel, frames, args.out))
                  for name, rel, frames in SEQUENCES]
    else:
        print(f"bench_bootstrap: {shared()} not found: the sample only")
    rows = {}
    for name, folder in takes:
        data = Data(folder)
        # Compile (or load) the kernels outside the timing.
        Tracker(data.subject, FitSettings(), viewpoints=data.seq.viewpoints).fit(
            data.frames[0].points, 0)
        rows[name] = r = starts(data, args.stride, seeds, args.threads)
        print(f"{name:16s} {r['starts']:4d} starts  lost {r['lost']:3d}  "
              f"mean {r['mean_mm']:6.1f} mm  median worst joint {r['median_worst_mm']:6.1f} mm"
              f"  {r['median_s']:.2f} s median, {r['max_s']:.2f} s max"
              + (f"  lost at (frame, seed) {r['lost_at']}" if r["lost_at"] else ""),
              flush=True)
    n = sum(r["starts"] for r in rows.values())
    n_lost = sum(r["lost"] for r in rows.values())
    print(f"all: {n_lost} of {n} starts lost a joint by more than {LOST_MM:.0f} mm "
          f"(stride {args.stride}, seeds {seeds}, {args.threads} thread(s))")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_bootstrap.json").write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
