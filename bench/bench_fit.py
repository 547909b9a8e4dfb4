"""Fitter benchmark (not a test): tracking speed and accuracy on clouds from real mocap,
against a plain hierarchical PSO in the same run, particles x refinement, the paper's
Table 3, its Figure 6 (hierarchical vs flat convergence), and ablations.

    .venv/bin/python bench/bench_fit.py [--quick] [--threads N] [--out build/bench]

Clouds: ``engine.evaluation.takes.synth_bvh`` turns BVH files in ../shared/mocap (or
$HPSO_SHARED) into noisy single-sensor depth clouds with per-frame joint truth (cached
under OUT/synth/).  Everything printed is measured in this run; results also go to
OUT/bench_fit.json and the convergence plot to OUT/fig6_convergence.png.  Frames/s are by the
frames' own seconds (``FrameFit.seconds``, as in the fit's records; the bootstrap frame
apart), after the kernels are compiled.  The plain hierarchical PSO is the paper's
algorithm on our cost: its five phases on every frame, warm-started from the last pose,
100 particles, all points, no local refinement (``PLAIN``).  For the ratio the two
alternate take by take over ``PASSES`` passes and each rate is over the summed seconds; the
"best of the passes" rates take each frame's least time over the passes instead.
A take's bootstrap time is the median over those passes' first frames and ``BOOT_REPEATS``
more bootstraps of the same frame (the measured target is the mean of the takes' medians).
The particles x refinement cells are timed the same way: ``PASSES`` passes, the cells in turn.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numba
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
# As the fit command does (engine.cli.fit.main): OpenMP threads wait passively.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from engine import io  # noqa: E402
from engine.fitting import cost, model  # noqa: E402
from engine.fitting.tracker import FitSettings, FrameFit, Tracker  # noqa: E402

SEQUENCES = [  # (name, BVH path under the shared folder, BVH frames)
    ("bandai_bye", "bandai_namco/dataset-1_bye_normal_001.bvh", "0:240"),
    ("cmu_141_16", "cmu/141_16.bvh", "0:240"),
]


# The paper's kind of tracker, for the speed ratio: per-frame hierarchical phases, 100
# particles, pure swarm on all the frame's points, no swap particles.
PLAIN = FitSettings(particles=100, track_flat=False, refine=0, refine_bootstrap=0,
                    swarm_points=0, collar_swap=0.0)
PASSES = 3  # passes of the default / plain comparison, alternating
BOOT_REPEATS = 5  # extra bootstraps of each take's first frame, for the median


def shared() -> Path:
    env = os.environ.get("HPSO_SHARED")
    return Path(env) if env else ROOT.parent / "shared" / "mocap"


def make_clouds(name: str, rel: str, frames: str, out: Path) -> Path:
    from engine.evaluation import takes

    folder = out / "synth" / name
    if not (folder / "truth.npz").exists():
        src = shared() / rel
        if not src.exists():
            raise SystemExit(f"bench_fit: {src} not found (set HPSO_SHARED)")
        takes.synth_bvh(src, folder, frames=frames)
    return folder


class Data:
    def __init__(self, folder: Path):
        self.seq = io.open_sequence(folder / "cloud.npz")
        self.subject = model.Subject.load(folder / "subject.json")
        t = np.load(folder / "truth.npz", allow_pickle=False)
        self.truth = {int(f): j for f, j in zip(t["frames"], t["joints"])}
        self.frames = [self.seq.read(i) for i in range(len(self.seq))]

    def error_mm(self, number: int, joints: np.ndarray) -> float:
        return float(np.linalg.norm(joints - self.truth[number], axis=1).mean() * 1000)


def track(data: Data, settings: FitSettings, n: int | None = None) -> dict:
    """Fit the frames in order; per-frame seconds include prepare_frame (not file reading)."""
    tr = Tracker(data.subject, settings, viewpoints=data.seq.viewpoints)
    errs, secs, its, modes = [], [], [], []
    for fr in data.frames[:n]:
        t0 = time.perf_counter()
        fit = tr.fit(fr.points, fr.index)
        dt = time.perf_counter() - t0
        if not isinstance(fit, FrameFit):
            continue
        errs.append(data.error_mm(fr.number, fit.joints))
        secs.append(dt)
        its.append(fit.iterations)
        modes.append(fit.mode)
    secs_t = np.array(secs[1:])
    return {
        "tracked": len(secs_t), "track_seconds": float(secs_t.sum()),
        "frames": len(errs), "mean_mm": float(np.mean(errs)),
        "median_frame_mm": float(np.median(errs)),
        "bootstrap_s": float(secs[0]), "bootstrap_mm": float(errs[0]),
        "track_fps": float(len(secs_t) / secs_t.sum()) if len(secs_t) else None,
        "track_iterations": float(np.mean(its[1:])) if len(its) > 1 else None,
        "recovered_frames": modes.count("recover"),
        "frame_seconds": secs[1:],  # for the best of the passes; not kept in the JSON
    }


def sweep(datas: dict, default: FitSettings, n: int) -> list[dict]:
    """Particles x refinement: every cell tracks the first ``n`` frames of each sequence in
    each of ``PASSES`` passes, the cells in turn in each pass (a slow spell of the machine
    falls on all of them).  Error: the first pass's mean over the sequences (a seed gives
    the same fit every pass; ``same`` says whether it did); frames/s: tracked frames over
    the summed seconds; bootstrap: the median of the passes' first frames."""
    cells = [(p, ref) for p in (15, 20, 30, 50, 100) for ref in (default.refine, 0)]
    acc = {c: {"frames": 0, "seconds": 0.0, "boot": [], "mm": []} for c in cells}
    for _ in range(PASSES):
        for p, ref in cells:
            s = dataclasses.replace(default, particles=p, refine=ref,
                                    refine_bootstrap=default.refine_bootstrap if ref else 0)
            rs = [track(data, s, n) for data in datas.values()]
            a = acc[(p, ref)]
            a["frames"] += sum(r["tracked"] for r in rs)
            a["seconds"] += sum(r["track_seconds"] for r in rs)
            a["boot"] += [r["bootstrap_s"] for r in rs]
            a["mm"].append(float(np.mean([r["mean_mm"] for r in rs])))
    return [{"particles": p, "refine": ref, "mean_mm": a["mm"][0],
             "track_fps": a["frames"] / a["seconds"] if a["seconds"] > 0 else None,
             "bootstrap_s": float(np.median(a["boot"])), "same": len(set(a["mm"])) == 1}
            for (p, ref), a in acc.items()]


def table3(data: Data, picks: list[int]) -> list[dict]:
    """The paper's Table 3: one hierarchical run from scratch (its algorithm: 1 start, no
    refinements) per frame, for 25/50/100/200 particles."""
    rows = []
    for p in (25, 50, 100, 200):
        s = FitSettings(particles=p, starts=1, arm_refine=False, local_search=0, refine=0,
                        refine_bootstrap=0)
        its, secs, errs = [], [], []
        for k in picks:
            fr = data.frames[k]
            tr = Tracker(data.subject, s, viewpoints=data.seq.viewpoints)
            t0 = time.perf_counter()
            fit = tr.fit(fr.points, fr.index)
            secs.append(time.perf_counter() - t0)
            its.append(fit.iterations)
            errs.append(data.error_mm(fr.number, fit.joints))
        rows.append({"particles": p, "iterations": float(np.mean(its)),
                     "seconds": float(np.mean(secs)), "mean_mm": float(np.mean(errs))})
    return rows


def figure6(data: Data, k: int, out: Path, seeds: int = 3) -> dict:
    """Best cost and joint error against iteration, hierarchical vs flat, from scratch."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fr = data.frames[k]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    summary = {}
    for flat, colour in ((False, "tab:blue"), (True, "tab:red")):
        finals = []
        for seed in range(seeds):
            s = FitSettings(seed=seed, flat=flat, starts=1, arm_refine=False, local_search=0,
                            refine=0, refine_bootstrap=0)
            tr = Tracker(data.subject, s, viewpoints=data.seq.viewpoints)
            tr.trace = []
            tr.fit(fr.points, fr.index)
            phase = np.array([t[0] for t in tr.trace])
            best = np.array([t[1] for t in tr.trace])
            joints = model.forward_kinematics(np.array([t[2] for t in tr.trace]), data.subject)
            err = np.linalg.norm(joints - data.truth[fr.number][None], axis=2).mean(1) * 1000
            label = ("flat" if flat else "hierarchical") if seed == 0 else None
            axes[0].plot(best, color=colour, alpha=0.8, label=label)
            axes[1].plot(err, color=colour, alpha=0.8, label=label)
            if not flat and seed == 0:
                for i in np.flatnonzero(np.diff(phase)) + 1:
                    for ax in axes:
                        ax.axvline(i, color="grey", lw=0.6, ls="--")
            finals.append((len(best), float(best[-1]), float(err[-1])))
        summary["flat" if flat else "hierarchical"] = {
            "iterations": float(np.mean([f[0] for f in finals])),
            "final_cost": float(np.mean([f[1] for f in finals])),
            "final_mm": float(np.mean([f[2] for f in finals]))}
    axes[0].set_yscale("log")
    axes[0].set_xlabel("iteration")
    axes[0].set_ylabel("best cost")
    axes[1].set_xlabel("iteration")
    axes[1].set_ylabel("mean joint error of the best (mm)")
    axes[1].set_ylim(0, 300)
    for ax in axes:
        ax.legend()
    fig.suptitle(f"From scratch, frame {fr.number}: hierarchical (phase changes dashed) vs "
                 f"flat, {seeds} seeds each")
    fig.tight_layout()
    fig.savefig(out / "fig6_convergence.png", dpi=110)
    plt.close(fig)
    return summary


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "build" / "bench"))
    ap.add_argument("--quick", action="store_true", help="fewer frames (a smoke run)")
    ap.add_argument("--threads", type=int, help="numba threads")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.threads:
        numba.set_num_threads(args.threads)
    n = 40 if args.quick else None
    results: dict = {"threads": args.threads, "quick": args.quick}
    datas = {}
    for name, rel, frames in SEQUENCES:
        datas[name] = Data(make_clouds(name, rel, frames, out))
    first = datas[SEQUENCES[0][0]]
    # Warm the kernels (numba compile / cache load) outside every timing.
    Tracker(first.subject, FitSettings(particles=10, starts=1),
            viewpoints=first.seq.viewpoints).fit(first.frames[0].points, 0)

    print(f"== Tracking, default settings (noisy single-sensor clouds from real mocap; "
          f"{numba.get_num_threads()} numba threads) ==")
    results["tracking"] = {}
    default = FitSettings()
    print(f"defaults: {default.particles} particles, flat phase min/cap "
          f"{default.track_flat_stop.min_iter}/{default.track_flat_stop.cap} iterations, "
          f"refinement {default.refine} iterations per stage (bootstrap "
          f"{default.refine_bootstrap}), {default.starts} bootstrap starts")
    # Default and plain alternate, take by take, for PASSES passes; each frame rate is the
    # frames over the summed seconds of its passes, so a slow spell of a shared machine
    # weighs on both sides of the ratio alike.  (The fits repeat to the bit: one seed.)
    runs: dict = {}
    for _ in range(PASSES):
        for name, data in datas.items():
            for label, s in (("", default), (" plain HPSO", PLAIN)):
                runs.setdefault(name + label, []).append(track(data, s, n))
    for key, rs in runs.items():
        r = dict(rs[0])
        secs = sum(x["track_seconds"] for x in rs)
        r["track_fps"] = sum(x["tracked"] for x in rs) / secs if secs > 0 else None
        r["passes"] = [x["track_fps"] for x in rs]
        # each tracked frame's least disturbed time over the passes (the fits repeat to
        # the bit, so frame k is the same work in every pass)
        best = np.min([x["frame_seconds"] for x in rs], axis=0)
        r["best_fps"] = float(best.size / best.sum()) if best.size else None
        del r["frame_seconds"]
        results["tracking"][key] = r
    for name, data in datas.items():  # one bootstrap a pass is too few to time it by
        r = results["tracking"][name]
        r["bootstrap_times"] = [x["bootstrap_s"] for x in runs[name]] + [
            track(data, default, 1)["bootstrap_s"] for _ in range(BOOT_REPEATS)]
        r["bootstrap_s"] = float(np.median(r["bootstrap_times"]))
    for name in datas:
        r = results["tracking"][name]
        print(f"{name:12s} {r['frames']:4d} frames  mean joint error {r['mean_mm']:6.1f} mm  "
              f"tracking {r['track_fps']:6.1f} frames/s ({r['track_iterations']:.0f} it/frame)"
              f"  bootstrap {r['bootstrap_s']:.2f} s (median of "
              f"{len(r['bootstrap_times'])}) / {r['bootstrap_mm']:.1f} mm"
              f"  recovered {r['recovered_frames']}")
    for name in datas:
        r = results["tracking"][name + " plain HPSO"]
        d = results["tracking"][name]
        print(f"{name:12s} plain hierarchical PSO (100 particles, phases every frame, all "
              f"points, no refinement): {r['mean_mm']:6.1f} mm, {r['track_fps']:6.1f} frames/s "
              f"({r['track_iterations']:.0f} it/frame) -> default is "
              f"{d['track_fps'] / r['track_fps']:.1f}x faster")
    print("passes, frames/s: " + "; ".join(
        f"{k} " + " / ".join(f"{v:.1f}" for v in r["passes"])
        for k, r in results["tracking"].items()))
    rows = results["tracking"]
    allm = np.mean([rows[k]["mean_mm"] for k in datas])
    fps = np.mean([rows[k]["track_fps"] for k in datas])
    plain = np.mean([rows[k + " plain HPSO"]["track_fps"] for k in datas])
    boot = np.mean([rows[k]["bootstrap_s"] for k in datas])
    best = np.mean([rows[k]["best_fps"] for k in datas])
    best_plain = np.mean([rows[k + " plain HPSO"]["best_fps"] for k in datas])
    results["summary"] = {"mean_mm": allm, "track_fps": fps, "plain_fps": plain,
                          "ratio": fps / plain, "bootstrap_s": boot, "best_fps": best,
                          "best_plain_fps": best_plain, "best_ratio": best / best_plain}
    print(f"each frame's best of the {PASSES} passes: {best:.1f} frames/s against the plain "
          f"PSO's {best_plain:.1f}, {best / best_plain:.1f}x (the cost of the work itself, "
          "with the machine's slow spells left out)")
    print(f"measured: {allm:.1f} mm, {fps:.1f} frames/s (target >= 150), {fps / plain:.1f}x "
          f"the plain hierarchical PSO's {plain:.1f} frames/s (target >= 10x), bootstrap "
          f"{boot:.2f} s (target <= 0.3 s)")

    print(f"\n== Particles x refinement (tracking; {PASSES} passes, the cells in turn in "
          "each; error: mean over the sequences; frames/s over the passes' summed seconds) ==")
    results["sweep"] = sweep(datas, default, 40 if args.quick else 120)
    print(f"{'particles':>9} {'refine':>6} {'error mm':>9} {'frames/s':>9} {'bootstrap s':>11}")
    for row in results["sweep"]:
        same = "" if row["same"] else "  (the passes' errors differ)"
        print(f"{row['particles']:9d} {row['refine']:6d} {row['mean_mm']:9.1f} "
              f"{row['track_fps']:9.1f} {row['bootstrap_s']:11.2f}{same}")

    print("\n== Table 3: particles vs iterations and seconds to converge (1 HPSO run) ==")
    picks = [0, len(first.frames) // 3, 2 * len(first.frames) // 3]
    results["table3"] = table3(first, picks)
    print(f"{'particles':>9} {'iterations':>10} {'seconds':>8} {'error mm':>9}")
    for r in results["table3"]:
        print(f"{r['particles']:9d} {r['iterations']:10.0f} {r['seconds']:8.3f} "
              f"{r['mean_mm']:9.1f}")

    print("\n== Figure 6: hierarchical vs flat from scratch ==")
    results["figure6"] = figure6(first, picks[1], out)
    for k, v in results["figure6"].items():
        print(f"{k:13s} {v['iterations']:5.0f} it  final cost {v['final_cost']:.5f}  "
              f"final error {v['final_mm']:.1f} mm")
    print(f"plot: {out / 'fig6_convergence.png'}")

    print("\n== Ablations (tracking, mean joint error; every other setting default) ==")
    base_cost = cost.CostSettings()
    variants = {
        "default": FitSettings(),
        "model_weight 0 (paper's one-sided cost)": FitSettings(
            cost=dataclasses.replace(base_cost, model_weight=0.0)),
        "endpoints distance": FitSettings(
            cost=dataclasses.replace(base_cost, kind="endpoints")),
        "hierarchical tracking (--track-hierarchical)": FitSettings(track_flat=False),
        "no hands (cost hands=False)": FitSettings(
            cost=dataclasses.replace(base_cost, hands=False)),
        "circular trunk (cost trunk_aspect=1)": FitSettings(
            cost=dataclasses.replace(base_cost, trunk_aspect=1.0)),
        "all flat (--flat)": FitSettings(flat=True),
        "local search 8 (--local-search 8)": FitSettings(local_search=8),
        "refined prediction gate 1.1 (--track-gate 1.1)": FitSettings(track_gate=1.1),
        "refined prediction gate 1.2 (--track-gate 1.2)": FitSettings(track_gate=1.2),
        "pure swarm (--no-refine)": FitSettings(refine=0, refine_bootstrap=0),
        "chord refinement (refine_chord=True)": FitSettings(refine_chord=True),
        "no collar/shoulder swap particles": FitSettings(collar_swap=0.0),
        "swarm on all points (--swarm-points 0)": FitSettings(swarm_points=0),
        "scipy least_squares refinement": FitSettings(refine_method="scipy"),
        "no lost-limb recovery": FitSettings(lost_factor=1e9),
        "no per-phase limb weights (bootstrap)": FitSettings(phase_weights=False),
    }
    results["ablation"] = {}
    for label, s in variants.items():
        row = {}
        for name, data in datas.items():
            r = track(data, s, 40 if args.quick else 120)
            del r["frame_seconds"]
            row[name] = r
        results["ablation"][label] = row
        cells = "  ".join(f"{nm} {r['mean_mm']:6.1f} mm {r['track_fps']:5.1f} f/s"
                          for nm, r in row.items())
        print(f"{label:47s} {cells}")
    (out / "bench_fit.json").write_text(json.dumps(results, indent=2) + "\n")
    print(f"\nresults: {out / 'bench_fit.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
