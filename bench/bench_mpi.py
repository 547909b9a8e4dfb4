"""MPI benchmark (not a test): frames/s for 1, 2 ranks x 1, 2 threads at 100 and 400
particles, with the communication time and bytes per swarm iteration.

    .venv/bin/python bench/bench_mpi.py [--frames 40] [--out build/bench]

Runs the real command line (``mpiexec -n P python -m engine fit ...``) on a synthetic
cloud sequence from real mocap (made by bench_fit's synth step, cached under
OUT/synth/).  "Tracking frames/s" excludes the first (bootstrap) frame.  The
communication time is each rank's wall time inside collectives (MINLOC allreduce,
best-position and decision broadcasts, the per-frame points broadcast), which includes
waiting for the slower rank; bytes are what every rank sent, summed, per iteration.
Results: printed, and OUT/bench_mpi.json.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from engine import wire  # noqa: E402

PY = Path(sys.executable)
MPIEXEC = PY.parent / "mpiexec"


def run(seq: Path, subject: Path, out: Path, ranks: int, threads: int, particles: int,
        frames: int) -> dict:
    cmd = [str(PY), "-m", "engine", "fit", str(seq), "--subject", str(subject),
           "--output", str(out), "--particles", str(particles), "--threads", str(threads),
           "--frames", f":{frames}", "--quiet"]
    if ranks > 1:
        cmd = [str(MPIEXEC), "-n", str(ranks), *cmd]
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=3600)
    if r.returncode != 0:
        raise SystemExit(f"bench_mpi: run failed ({' '.join(cmd)}): {r.stderr.strip()}")
    with open(out, encoding="utf-8") as fh:
        recs = list(wire.read(fh))
    fits = [x for x in recs if x["type"] == "frame"]
    end = recs[-1]
    track_s = sum(x["seconds"] for x in fits[1:])
    row = {"ranks": ranks, "threads": threads, "particles": particles,
           "frames": len(fits), "track_fps": (len(fits) - 1) / track_s,
           "bootstrap_s": fits[0]["seconds"], "wall_s": end["seconds"],
           "swarm_iterations": end["swarm_iterations"],
           "cost_mean": sum(x["cost"] for x in fits) / len(fits)}
    if "mpi" in end:
        it = max(end["swarm_iterations"], 1)
        row["comm_ms_per_iter"] = [1e3 * s / it for s in end["mpi"]["comm_seconds"]]
        row["bytes_per_iter"] = sum(end["mpi"]["bytes_sent"]) / it
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "build" / "bench"))
    ap.add_argument("--frames", type=int, default=40, help="frames per run (first 40)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    sys.path.insert(0, str(ROOT / "bench"))
    import bench_fit

    name, rel, frames = bench_fit.SEQUENCES[0]
    folder = bench_fit.make_clouds(name, rel, frames, out)
    if not MPIEXEC.exists():
        raise SystemExit(f"bench_mpi: {MPIEXEC} not found (pip install mpich)")
    rows = []
    print(f"sequence {folder.name}, first {args.frames} frames, ~1000 points/frame")
    print(f"{'particles':>9} {'ranks':>5} {'threads':>7} {'track f/s':>9} {'boot s':>7} "
          f"{'it/frame':>8} {'comm ms/it (per rank)':>22} {'bytes/it':>9}")
    for particles in (100, 400):
        for ranks in (1, 2):
            for threads in (1, 2):
                r = run(folder / "cloud.npz", folder / "subject.json",
                        out / f"mpi_p{particles}_n{ranks}_t{threads}.jsonl",
                        ranks, threads, particles, args.frames)
                rows.append(r)
                comm = ("-" if "comm_ms_per_iter" not in r else
                        " / ".join(f"{v:.3f}" for v in r["comm_ms_per_iter"]))
                byt = "-" if "bytes_per_iter" not in r else f"{r['bytes_per_iter']:.0f}"
                print(f"{particles:9d} {ranks:5d} {threads:7d} {r['track_fps']:9.1f} "
                      f"{r['bootstrap_s']:7.2f} {r['swarm_iterations'] / r['frames']:8.1f} "
                      f"{comm:>22} {byt:>9}", flush=True)
    (out / "bench_mpi.json").write_text(json.dumps(rows, indent=2) + "\n")
    print("per iteration a rank sends: MINLOC (double, int) pair 16 B, the owner "
          "192 B (24 float64) to each other rank, rank 0 a 1-byte decision; per frame "
          "rank 0 sends 12 B/point to each other rank")
    print(f"results: {out / 'bench_mpi.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
