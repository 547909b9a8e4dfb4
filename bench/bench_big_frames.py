"""Fitting 50,000-point frames: memory and speed against the same motion at ~1,000 points.

    .venv/bin/python bench/bench_big_frames.py [--frames 300] [--points 50000] [--threads 1]

Each of the wave sample's frames is replicated to ``--points`` points with 2 mm jitter
(the same motion, a denser sensor) and written with ``engine.io.save_npz`` from a
generator.  Both sequences are then fitted by ``python -m engine fit`` with small settings
and the wave's own subject (no calibration pass), each from its own child process so the
kernel's ``RUSAGE_CHILDREN`` peak RSS is that fit's alone.  Printed, all measured: peak RSS,
the file size, and frames/s over the first and the last ``--stretch`` frames, both by the
arrival of each JSONL line (wall clock) and by the records' own ``seconds``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from engine import io as eio  # noqa: E402

WAVE = ROOT / "sample_scenes" / "wave"
MB = 1024 * 1024


def write_sequence(path: Path, n_frames: int, n_points: int | None) -> None:
    seq = eio.open_sequence(WAVE / "cloud.npz")
    base = [seq.read(i).points for i in range(len(seq))]
    rng = np.random.default_rng(0)

    def frames():
        for k in range(n_frames):
            p = base[k % len(base)]
            if n_points is None:
                yield p
                continue
            big = np.repeat(p, -(-n_points // len(p)), axis=0)[:n_points]
            yield (big + rng.normal(0.0, 0.002, big.shape)).astype(np.float32)

    eio.save_npz(path, frames(), fps=30.0, viewpoints=seq.viewpoints)


def child_fit(seq_path: str, out: str, threads: str, stretch: str) -> dict:
    """Run one fit; its peak RSS is the only child's: RUSAGE_CHILDREN of this process."""
    cmd = [sys.executable, "-m", "engine", "fit", seq_path, "--output", out,
           "--subject", str(WAVE / "subject.json"), "--particles", "24", "--starts", "1",
           "--max-iter", "6", "--local-search", "0", "--threads", threads, "--quiet"]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)),
                            stderr=subprocess.PIPE, text=True)
    stamps, seconds, pos, pending = [], [], 0, ""
    while True:
        done = proc.poll() is not None
        if os.path.exists(out):
            with open(out, encoding="utf-8") as fh:
                fh.seek(pos)
                chunk = fh.read()
                pos = fh.tell()
            now = time.perf_counter()
            *lines, pending = (pending + chunk).split("\n")
            for line in lines:
                rec = json.loads(line)
                if rec["type"] == "frame":
                    stamps.append(now)
                    seconds.append(rec["seconds"])
        if done:
            break
        time.sleep(0.02)
    err = proc.stderr.read()
    k = min(int(stretch), len(stamps) // 2)
    res = {"returncode": proc.returncode, "frames": len(stamps),
           "wall_seconds": time.perf_counter() - t0,
           "peak_rss_mb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024,
           "stderr_tail": err.strip().splitlines()[-2:], "stretch": k}
    if k >= 2:
        res["first_fps_wall"] = (k - 1) / (stamps[k - 1] - stamps[0])
        res["last_fps_wall"] = (k - 1) / (stamps[-1] - stamps[-k])
        res["first_fps_own"] = k / sum(seconds[:k])
        res["last_fps_own"] = k / sum(seconds[-k:])
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--points", type=int, default=50_000)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--stretch", type=int, default=100, help="frames per first/last stretch")
    ap.add_argument("--child", nargs=4, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child_fit(*args.child)))
        return
    work = Path(tempfile.mkdtemp(prefix="hpso-bench-big-"))
    try:
        for label, points in (("~1,000 points (the wave sample)", None),
                              (f"{args.points:,} points", args.points)):
            seq = work / f"seq_{points or 'wave'}.npz"
            write_sequence(seq, args.frames, points)
            r = subprocess.run([sys.executable, __file__, "--child", str(seq),
                                str(work / f"fit_{points or 'wave'}.jsonl"), str(args.threads),
                                str(args.stretch)], capture_output=True, text=True, check=True)
            f = json.loads(r.stdout.strip().splitlines()[-1])
            print(f"{args.frames} frames of {label}: file {seq.stat().st_size / MB:.0f} MB, "
                  f"exit {f['returncode']}, {f['frames']} frames fitted in "
                  f"{f['wall_seconds']:.0f} s, peak RSS {f['peak_rss_mb']:.0f} MB")
            if "first_fps_wall" in f:
                print(f"  frames/s first {f['stretch']} / last {f['stretch']}: by line arrival "
                      f"{f['first_fps_wall']:.1f} / {f['last_fps_wall']:.1f}, by the records' "
                      f"seconds {f['first_fps_own']:.1f} / {f['last_fps_own']:.1f}")
            if f["returncode"] != 0:
                print("  stderr:", *f["stderr_tail"], sep="\n    ")
            seq.unlink()
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
