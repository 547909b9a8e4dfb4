"""Run every benchmark script once, in order, each in its own process (``make bench``).

    .venv/bin/python bench/run_all.py [--quick] [--only kernels,fit,...]

Each script prints what it measured in that run; this only runs them and says how long
each took.  ``--quick`` passes the scripts' own quick options where they have them.
Benchmarks need the real motion capture in ../shared/mocap (or $HPSO_SHARED) where they
say so, and they are not tests: nothing here asserts a speed.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
# (name, script, full arguments, quick arguments)
BENCHES = [
    ("kernels", "bench_kernels.py", [], ["--repeat", "50"]),
    ("fit", "bench_fit.py", [], ["--quick"]),
    ("bootstrap", "bench_bootstrap.py", [], ["--stride", "6", "--seeds", "0"]),
    ("mpi", "bench_mpi.py", [], ["--frames", "20"]),
    ("load", "bench_load.py", ["--fit"], ["--frames", "2000"]),
    ("big_frames", "bench_big_frames.py", [], ["--frames", "60"]),
    ("calibrate", "bench_calibrate.py", [], []),
    ("depth_path", "bench_depth_path.py", [], ["--takes", "quick"]),
    ("room", "bench_room.py", [], []),
    ("no_subject", "bench_no_subject.py", [], ["--quick"]),
    ("keying", "bench_keying.py", [], ["--frames", "200", "--repeat", "1"]),
    ("engine_start", "bench_engine_start.py", [], ["--repeat", "1"]),
]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="the scripts' quick settings")
    ap.add_argument("--only", default="", help="comma-separated names: "
                    + ",".join(b[0] for b in BENCHES))
    args = ap.parse_args(argv)
    only = {s for s in args.only.split(",") if s}
    unknown = only - {b[0] for b in BENCHES}
    if unknown:
        ap.error(f"unknown benchmark(s) {sorted(unknown)}")
    failed = []
    for name, script, full, quick in BENCHES:
        if only and name not in only:
            continue
        cmd = [sys.executable, str(HERE / script), *(quick if args.quick else full)]
        print(f"\n=== {name}: {' '.join(cmd[1:])}", flush=True)
        t0 = time.perf_counter()
        rc = subprocess.call(cmd, cwd=HERE.parent)
        print(f"=== {name}: exit {rc} after {time.perf_counter() - t0:.0f} s", flush=True)
        if rc:
            failed.append(name)
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
