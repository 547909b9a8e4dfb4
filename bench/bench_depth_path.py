"""Depth PNG to frame record: scene finding, the per-frame cut, the fit, and the room scores.

    python bench/bench_depth_path.py [--takes all|quick] [--memory N]

Renders room takes of the real mocap (``engine evaluate synth --room``, default noise; a
standing take and a desk take per BVH), then for each: the seconds to find the scene, the
milliseconds per frame to decode + back-project + cut (``PersonTake.read``), the fit's own
seconds per tracked frame (records), the whole path's frames/s from both, and the mean
joint error / PCK@100 of the room fit against the same take cut to the person by hand.
Prints a markdown table; numbers are from this one run.  ``--memory N`` instead reads an
N-frame depth folder (one rendered frame's PNG copied N times) through the whole cut path
and prints the peak resident memory after 10 % and after all of it: bounded means equal.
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
SHARED = ROOT.parent / "shared" / "mocap"
TAKES = (  # (name, BVH, frames, desk)
    ("bye standing", "bandai_namco/dataset-1_bye_normal_001.bvh", "0:110", False),
    ("byebye desk", "bandai_namco/dataset-1_byebye_normal_001.bvh", "0:120", True),
    ("CMU 141_16 standing", "cmu/141_16.bvh", "0:240:2", False),
    ("wave-left desk", "bandai_namco/dataset-2_wave-left-hand_normal_001.bvh", "0:196", True),
)


def engine(*args) -> None:
    proc = subprocess.run([sys.executable, "-m", "engine", *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(proc.stderr.strip())


def records(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def one(name: str, bvh: str, frames: str, desk: bool, where: Path) -> list:
    from engine.evaluation import room, score
    from engine.scene.take import open_take

    a, b, *step = frames.split(":")
    out = where / name.replace(" ", "_")
    engine("evaluate", "synth", SHARED / bvh, "--room", "--out", out, "--frames", f"{a}:{b}",
           "--stride", step[0] if step else 1, *(["--desk"] if desk else []))
    t0 = time.perf_counter()
    take, _ = open_take(str(out / "depth"))
    t_scene = time.perf_counter() - t0
    t0 = time.perf_counter()
    for i in range(len(take)):
        take.read(i)
    t_cut = (time.perf_counter() - t0) / len(take)
    fit = out / "fit.jsonl"
    engine("fit", out / "depth", "--subject", out / "subject.json", "--output", fit, "-q")
    tracked = [r["seconds"] for r in records(fit) if r["type"] == "frame" and r["mode"] == "track"]
    t_fit = float(np.mean(tracked))
    summ = room.score_in_camera(fit, out / "truth.npz")
    cut = out / "cut.jsonl"
    engine("fit", out / "cut" / "cloud.npz", "--subject", out / "subject.json", "--output",
           cut, "-q")
    hand = score.run(cut, out / "truth_world.npz", None)
    return [name, len(take), f"{t_scene:.2f}", f"{t_cut * 1e3:.1f}", f"{t_fit * 1e3:.1f}",
            f"{1.0 / (t_cut + t_fit):.0f}", f"{summ['mean_mm']:.1f}", f"{summ['pck100']:.2f}",
            f"{hand['mean_mm']:.1f}"]


def memory(n: int, where: Path) -> None:
    import resource
    import shutil

    from engine.scene.take import open_take

    src = where / "one"
    engine("evaluate", "synth", SHARED / TAKES[0][1], "--room", "--out", src, "--frames", "0:1")
    folder = where / "many"
    folder.mkdir()
    shutil.copy(src / "depth" / "intrinsics.json", folder)
    png = next((src / "depth").glob("*.png"))
    for i in range(n):
        shutil.copy(png, folder / f"{i:06d}.png")
    take, _ = open_take(str(folder))
    t0 = time.perf_counter()
    for i in range(n):
        take.read(i)
        if i + 1 == max(1, n // 10):
            early = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    late = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"{n} frames read and cut in {time.perf_counter() - t0:.1f} s; peak RSS "
          f"{early:.0f} MB after {max(1, n // 10)} frames, {late:.0f} MB after {n}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--takes", choices=("all", "quick"), default="all")
    p.add_argument("--memory", type=int, metavar="N", help="the memory check on N frames")
    args = p.parse_args(argv)
    if not SHARED.is_dir():
        print(f"bench_depth_path: no mocap at {SHARED}", file=sys.stderr)
        return 1
    if args.memory:
        with tempfile.TemporaryDirectory() as tmp:
            memory(args.memory, Path(tmp))
        return 0
    takes = TAKES if args.takes == "all" else TAKES[:1]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for take in takes:
            rows.append(one(*take, Path(tmp)))
            print(" | ".join(map(str, rows[-1])), file=sys.stderr, flush=True)
    head = ["take", "frames", "scene s", "cut ms/frame", "fit ms/frame", "path frames/s",
            "room mm", "PCK@100", "cut by hand mm"]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for r in rows:
        print("| " + " | ".join(map(str, r)) + " |")
    errs = [float(r[6]) for r in rows]
    print(f"\nmean room error {np.mean(errs):.1f} mm over {len(rows)} takes; "
          f"mean cut-by-hand {np.mean([float(r[8]) for r in rows]):.1f} mm")
    return 0


if __name__ == "__main__":
    sys.exit(main())
