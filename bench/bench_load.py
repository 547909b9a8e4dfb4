"""Long-sequence load: memory and read throughput of engine.io, and optionally a long fit.

    .venv/bin/python bench/bench_load.py [--frames 10000] [--big 50000] [--fit]
                                         [--fit-frames 10000] [--workdir DIR] [--keep]

Measured, never estimated:
- writes a ``--frames``-frame packed npz (the sample scene ``wave``'s 60 frames of ~1,000
  points played back and forth, so consecutive frames are continuous motion) with
  ``engine.io.save_npz`` from a generator;
- in a fresh process per measurement (so each peak is its own): peak RSS from the kernel
  (``getrusage(RUSAGE_SELF).ru_maxrss``), the RSS after imports and after opening, frames/s
  over the first and the last thousand frames and overall (a timed pass), and the
  tracemalloc peak of Python/numpy allocations over a second pass (tracemalloc slows
  allocation, so it is kept out of the timed pass);
- the same for the naive way (``np.load(...)["points"]`` in memory, then slicing), for contrast;
- one ``--big``-point frame in every per-frame format: seconds per read (best of 3) and the
  tracemalloc peak;
- with ``--fit``: ``python -m engine fit`` on a ``--fit-frames`` sequence with small settings,
  its peak RSS (``RUSAGE_CHILDREN``; psutil samples too) and frames/s over its first and last
  thousand frames, from the wall-clock arrival of each JSONL line and from the records'
  own ``seconds``.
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
import tracemalloc
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from engine import io as eio  # noqa: E402

MB = 1024 * 1024


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: kB


def rss_mb() -> float:
    import psutil

    return psutil.Process().memory_info().rss / MB


def source_clouds(n_frames: int):
    """The wave sample's frames played back and forth (0..59, 58..1, ...), or boxes if absent."""
    sample = ROOT / "sample_scenes" / "wave" / "cloud.npz"
    if sample.exists():
        seq = eio.open_sequence(sample)
        base = [seq.read(i).points for i in range(len(seq))]
    else:
        rng = np.random.default_rng(0)
        base = [rng.uniform([-0.25, -0.15, 0.6], [0.25, 0.15, 1.6], (1000, 3)).astype(np.float32)
                for _ in range(60)]
    cycle = list(range(len(base))) + list(range(len(base) - 2, 0, -1))
    for k in range(n_frames):
        yield base[cycle[k % len(cycle)]]


def child_write(path: str, n_frames: int) -> dict:
    t0 = time.perf_counter()
    eio.save_npz(path, source_clouds(n_frames), fps=30.0, viewpoints=[[0.0, -2.0, 0.5]])
    return {"seconds": time.perf_counter() - t0, "peak_rss_mb": peak_rss_mb(),
            "file_mb": os.path.getsize(path) / MB}


def _rates(stamps: list[float]) -> dict:
    n = len(stamps) - 1
    k = min(1000, n)
    return {
        "first_1000_fps": k / (stamps[k] - stamps[0]),
        "last_1000_fps": k / (stamps[n] - stamps[n - k]),
        "overall_fps": n / (stamps[n] - stamps[0]),
        "block_fps": [k / (stamps[min(a + k, n)] - stamps[a]) for a in range(0, n - k + 1, k)],
    }


def child_read_lazy(path: str) -> dict:
    rss_imports = rss_mb()
    seq = eio.open_sequence(path)
    rss_open = rss_mb()
    stamps = [time.perf_counter()]
    points = 0
    for item in seq:  # timed pass
        points += len(item.points)
        stamps.append(time.perf_counter())
    tracemalloc.start()  # second pass for the allocation peak (tracemalloc slows reading)
    for _item in seq:
        pass
    traced = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return {"frames": len(seq), "points": points, "rss_after_imports_mb": rss_imports,
            "rss_after_open_mb": rss_open, "rss_end_mb": rss_mb(), "peak_rss_mb": peak_rss_mb(),
            "tracemalloc_peak_mb": traced / MB, **_rates(stamps)}


def child_read_naive(path: str) -> dict:
    rss_imports = rss_mb()
    with np.load(path, allow_pickle=False) as z:
        pts, offsets = z["points"], z["offsets"]
    stamps = [time.perf_counter()]
    for f in range(len(offsets) - 1):
        frame = np.ascontiguousarray(pts[offsets[f]:offsets[f + 1]], dtype=np.float32)
        assert np.isfinite(frame).all()
        stamps.append(time.perf_counter())
    return {"rss_after_imports_mb": rss_imports, "peak_rss_mb": peak_rss_mb(), **_rates(stamps)}


def child_big(path: str) -> dict:
    best = float("inf")
    for _ in range(3):  # timed without tracemalloc, which slows allocation-heavy parsers
        t0 = time.perf_counter()
        frame = eio.open_sequence(path).read(0)
        best = min(best, time.perf_counter() - t0)
    tracemalloc.start()
    eio.open_sequence(path).read(0)
    traced = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return {"points": len(frame.points), "seconds": best, "tracemalloc_peak_mb": traced / MB,
            "peak_rss_mb": peak_rss_mb(), "file_mb": os.path.getsize(path) / MB}


def run_child(*args: str) -> dict:
    out = subprocess.run([sys.executable, __file__, "--child", *args], capture_output=True,
                         text=True, check=False)
    if out.returncode != 0:
        raise SystemExit(f"child {args} failed:\n{out.stderr}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def write_big_frames(work: Path, n: int) -> dict[str, Path]:
    from tests.support.bad_inputs import write_pcd, write_ply, write_xyz  # the tests' writers

    rng = np.random.default_rng(7)
    pts = rng.uniform([-0.3, -0.2, 0.4], [0.3, 0.2, 1.8], (n, 3)).astype(np.float32)
    files = {
        "ply binary": write_ply(work / "big_bin.ply", pts),
        "ply ascii": write_ply(work / "big_txt.ply", pts, text=True),
        "pcd binary": write_pcd(work / "big_bin.pcd", pts, data="binary"),
        "pcd ascii": write_pcd(work / "big_txt.pcd", pts),
        "pcd compressed": write_pcd(work / "big_lzf.pcd", pts, data="binary_compressed"),
        "xyz": write_xyz(work / "big.xyz", pts),
        "npy": work / "big.npy",
    }
    np.save(files["npy"], pts)
    eio.save_npz(work / "big.npz", [pts])
    files["npz (1 frame)"] = work / "big.npz"
    return files


def run_fit(seq_path: Path, work: Path, threads: int) -> dict:
    import psutil

    out = work / f"fit-{seq_path.stem}.jsonl"
    cmd = [sys.executable, "-m", "engine", "fit", str(seq_path), "--output", str(out),
           "--particles", "24", "--starts", "1", "--max-iter", "6", "--local-search", "0",
           "--threads", str(threads), "--quiet"]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True)
    ps = psutil.Process(proc.pid)
    sampled = 0.0
    stamps: list[float] = []
    seconds: list[float] = []
    iters: list[int] = []
    kinds: dict[str, int] = {}
    pos = 0
    pending = ""
    while True:
        done = proc.poll() is not None
        try:
            sampled = max(sampled, ps.memory_info().rss / MB)
        except psutil.Error:
            pass
        if out.exists():
            with open(out, encoding="utf-8") as fh:
                fh.seek(pos)
                chunk = fh.read()
                pos = fh.tell()
            now = time.perf_counter()
            pending += chunk
            *lines, pending = pending.split("\n")
            for line in lines:
                rec = json.loads(line)
                kinds[rec["type"]] = kinds.get(rec["type"], 0) + 1
                if rec["type"] in ("frame", "skip"):
                    stamps.append(now)
                if rec["type"] == "frame":
                    seconds.append(rec["seconds"])
                    iters.append(rec["iterations"])
        if done:
            break
        time.sleep(0.05)
    wall = time.perf_counter() - t0
    err = proc.stderr.read()
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    res = {"cmd": " ".join(cmd[1:]), "returncode": proc.returncode, "wall_seconds": wall,
           "frames_per_second": len(stamps) / wall,
           "records": kinds, "peak_rss_mb": peak, "sampled_peak_rss_mb": sampled,
           "stderr_tail": err.strip().splitlines()[-3:]}
    if len(stamps) > 2000:
        res["wall_rates"] = _rates([stamps[0]] + stamps)
        k = 1000
        res["fit_only_first_1000_fps"] = k / sum(seconds[:k])
        res["fit_only_last_1000_fps"] = k / sum(seconds[-k:])
        # Per block of 1000: frames/s from the records' seconds, iterations per frame and
        # ms per iteration, to tell a trend with sequence length from machine load.
        res["blocks"] = [
            {"fps": len(sb) / sum(sb), "iterations": sum(ib) / len(ib),
             "ms_per_iteration": 1e3 * sum(sb) / max(1, sum(ib))}
            for sb, ib in ((seconds[a:a + k], iters[a:a + k]) for a in range(0, len(seconds), k))
        ]
    return res


def run_fit_isolated(seq_path: Path, work: Path, threads: int) -> dict:
    """``run_fit`` in a child, so RUSAGE_CHILDREN's peak belongs to this fit alone."""
    return run_child("fit", str(seq_path), str(work), str(threads))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=10_000)
    ap.add_argument("--big", type=int, default=50_000)
    ap.add_argument("--fit", action="store_true", help="also run `python -m engine fit`")
    ap.add_argument("--fit-frames", type=int, default=10_000)
    ap.add_argument("--threads", type=int, default=1, help="numba threads for the fit")
    ap.add_argument("--workdir", type=Path, help="where to write (default: a temp folder)")
    ap.add_argument("--keep", action="store_true", help="keep the generated files")
    ap.add_argument("--child", nargs="+", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        kind, *rest = args.child
        fn = {"write": lambda: child_write(rest[0], int(rest[1])),
              "lazy": lambda: child_read_lazy(rest[0]),
              "naive": lambda: child_read_naive(rest[0]),
              "big": lambda: child_big(rest[0]),
              "fit": lambda: run_fit(Path(rest[0]), Path(rest[1]), int(rest[2]))}[kind]
        print(json.dumps(fn()))
        return

    work = args.workdir or Path(tempfile.mkdtemp(prefix="hpso-bench-load-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        seq = work / "long.npz"
        w = run_child("write", str(seq), str(args.frames))
        print(f"write {args.frames} frames with save_npz (generator): {w['seconds']:.1f} s, "
              f"file {w['file_mb']:.0f} MB, writer peak RSS {w['peak_rss_mb']:.0f} MB")
        lazy = run_child("lazy", str(seq))
        print(f"read lazily (engine.io): {lazy['frames']} frames, {lazy['points']} points; "
              f"RSS after imports {lazy['rss_after_imports_mb']:.0f} MB, after open "
              f"{lazy['rss_after_open_mb']:.0f} MB, peak {lazy['peak_rss_mb']:.0f} MB; "
              f"tracemalloc peak while iterating {lazy['tracemalloc_peak_mb']:.2f} MB")
        print(f"  frames/s: first 1000 {lazy['first_1000_fps']:.0f}, last 1000 "
              f"{lazy['last_1000_fps']:.0f}, overall {lazy['overall_fps']:.0f}; per 1000: "
              + " ".join(f"{r:.0f}" for r in lazy["block_fps"]))
        naive = run_child("naive", str(seq))
        print(f"naive np.load for contrast: RSS after imports {naive['rss_after_imports_mb']:.0f}"
              f" MB, peak {naive['peak_rss_mb']:.0f} MB; frames/s overall "
              f"{naive['overall_fps']:.0f} (slicing only, no validation)")
        print(f"one {args.big}-point frame (open + read + validate, best of 3):")
        for name, path in write_big_frames(work, args.big).items():
            b = run_child("big", str(path))
            print(f"  {name:14s} {b['seconds'] * 1e3:8.1f} ms  ({b['file_mb']:.1f} MB file, "
                  f"tracemalloc peak {b['tracemalloc_peak_mb']:.1f} MB, process peak RSS "
                  f"{b['peak_rss_mb']:.0f} MB)")
        if args.fit:
            fit_seq = seq if args.fit_frames == args.frames else work / "fit.npz"
            if fit_seq != seq:
                run_child("write", str(fit_seq), str(args.fit_frames))
            # A short run first, in its own process tree, for the baseline peak RSS: the long
            # run's peak should match it if memory does not grow with the sequence.
            short_seq = work / "short.npz"
            run_child("write", str(short_seq), "300")
            s = run_fit_isolated(short_seq, work, args.threads)
            print(f"fit, 300 frames: exit {s['returncode']}, peak RSS {s['peak_rss_mb']:.0f} MB, "
                  f"{s['frames_per_second']:.1f} frames/s overall (wall, incl. start-up)")
            if s["returncode"] != 0:
                print("  stderr:", *s["stderr_tail"], sep="\n    ")
            f = run_fit_isolated(fit_seq, work, args.threads)
            print(f"fit: {f['cmd']}")
            print(f"  exit {f['returncode']}, {f['wall_seconds']:.0f} s wall, records "
                  f"{f['records']}, peak RSS {f['peak_rss_mb']:.0f} MB (psutil samples: "
                  f"{f['sampled_peak_rss_mb']:.0f} MB)")
            if "wall_rates" in f:
                r = f["wall_rates"]
                print(f"  frames/s by line arrival: first 1000 {r['first_1000_fps']:.1f}, "
                      f"last 1000 {r['last_1000_fps']:.1f}, overall {r['overall_fps']:.1f}")
                print(f"  frames/s by the records' own seconds: first 1000 "
                      f"{f['fit_only_first_1000_fps']:.1f}, last 1000 "
                      f"{f['fit_only_last_1000_fps']:.1f}")
            for n, blk in enumerate(f.get("blocks", [])):
                print(f"    frames {n * 1000:5d}-{n * 1000 + 999:5d}: {blk['fps']:5.1f} frames/s, "
                      f"{blk['iterations']:.1f} iterations/frame, "
                      f"{blk['ms_per_iteration']:.2f} ms/iteration")
            if f["returncode"] != 0:
                print("  stderr:", *f["stderr_tail"], sep="\n    ")
    finally:
        if not args.keep and not args.workdir:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
