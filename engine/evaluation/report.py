"""``python -m engine evaluate report FOLDER``: the benchmark suite, as Markdown and plots.

Every fit is ``python -m engine fit`` run as a subprocess (argument list, no shell), so
the report measures exactly what users run; results come back through the JSON Lines
output only.  Steps:

1. accuracy: every BVH under FOLDER, synthesised clean and noisy, from one and two
   sensors (``--quick``: all four conditions on the first file, clean and noisy from one
   sensor on the others), fitted and scored;
2. the paper's Table 3 on this machine: particles 25/50/100/200 against iterations and
   seconds per frame (bootstrap frame and tracked frames), with the accuracy reached;
3. its Figure 6: hierarchical against flat, best cost against iteration on the first
   (bootstrap) frame with the phase changes marked.  The JSONL frame records carry only
   per-phase totals, so the per-iteration curve is recorded in-process through the
   tracker's API (``engine.fitting.tracker.Tracker``'s ``on_phase_end`` hook), on the
   same cloud and settings; the JSONL totals of the subprocess fits are tabulated beside;
4. accuracy against particles (from 2) and against the noise level (all faults scaled).

Runs are cached under OUT/runs by their settings; a re-run redoes only what changed.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import numpy as np

from .. import io
from .. import skeleton as sk
from ..errors import InputError
from ..fitting import model
from ..fitting.settings import FitSettings
from ..fitting.tracker import Tracker
from . import score
from .report_plots import figure6, line_plot
from .report_room import room_rows
from .score import load_truth
from .synth import Faults
from .takes import synth_bvh

REPO = Path(__file__).resolve().parents[2]
CONDITIONS = (("clean", 1), ("noisy", 1), ("clean", 2), ("noisy", 2))
PARTICLES = (25, 50, 100, 200)
NOISE_LEVELS = (0.0, 0.5, 1.0, 2.0, 4.0)


def _fit_command(args) -> list[str]:
    if getattr(args, "fit_command", None):
        cmd = json.loads(args.fit_command)
        if not (isinstance(cmd, list) and cmd and all(isinstance(c, str) for c in cmd)):
            raise InputError("--fit-command", "must be a JSON list of strings")
        return cmd
    return [sys.executable, "-m", "engine", "fit"]


class Runner:
    """Synthesise, fit (subprocess) and score one configuration, with a settings cache."""

    def __init__(self, args, out: Path):
        self.args = args
        self.out = out
        self.cmd = _fit_command(args)
        self.log: list[str] = []
        self.fitted = 0
        self.reused = 0

    def _synth(self, bvh: Path, where: Path, faults, sensors: int) -> None:
        synth_bvh(bvh, where, frames=self.args.frames, stride=self.args.stride,
                  sensors=sensors, faults=faults, seed=self.args.seed,
                  points=self.args.points)

    def fit(self, source: Path, subject: Path, out: Path, particles: int,
            flat: bool = False) -> str | None:
        """Run the fit command on ``source`` into ``out`` with the report's settings; None,
        or the line that says why it failed."""
        argv = self.cmd + [str(source), "--output", str(out), "--subject", str(subject),
                           "--particles", str(particles), "--seed", str(self.args.seed),
                           "--quiet"]
        if flat:
            argv.append("--flat")
        if self.args.threads:
            argv += ["--threads", str(self.args.threads)]
        argv += self.args.fit_arg
        try:
            proc = subprocess.run(argv, cwd=REPO, capture_output=True, text=True,
                                  timeout=self.args.timeout)
        except subprocess.TimeoutExpired:
            return f"fit timed out after {self.args.timeout:.0f} s"
        self.fitted += 1
        if proc.returncode != 0:
            lines = (proc.stderr or proc.stdout or "").strip().splitlines()
            return lines[-1] if lines else f"fit exited {proc.returncode}"
        return None

    def run(self, bvh: Path, tag: str, faults, sensors: int, particles: int,
            flat: bool = False) -> dict:
        where = self.out / "runs" / bvh.stem / tag
        where.mkdir(parents=True, exist_ok=True)
        synth_key = {"bvh": str(bvh), "mtime": bvh.stat().st_mtime, "faults": asdict(faults),
                     "sensors": sensors, "frames": self.args.frames,
                     "stride": self.args.stride, "seed": self.args.seed,
                     "points": self.args.points, "version": 2}
        fit_key = {"particles": particles, "flat": flat, "seed": self.args.seed,
                   "threads": self.args.threads, "extra": self.args.fit_arg,
                   "cmd": self.cmd[1:]}
        stamp = where / "run.json"
        old = json.loads(stamp.read_text()) if stamp.exists() else {}
        if old.get("synth") != synth_key or not (where / "cloud.npz").exists():
            self._synth(bvh, where, faults, sensors)
            old = {}
        fit_path = where / "fit.jsonl"
        result = {"file": bvh.name, "tag": tag, "sensors": sensors, "particles": particles,
                  "flat": flat, "faults": "clean" if faults.depth == 0 and faults.dropout == 0
                  else "noisy", "dir": str(where.relative_to(self.out))}
        if old.get("fit") != fit_key or not fit_path.exists():
            t0 = time.perf_counter()
            error = self.fit(where / "cloud.npz", where / "subject.json", fit_path, particles,
                             flat)
            if error is not None:
                result["error"] = error
                return result
            wall = time.perf_counter() - t0
            stamp.write_text(json.dumps({"synth": synth_key, "fit": fit_key, "wall": wall}))
        else:
            wall = old.get("wall")
            self.reused += 1
        try:
            summ = score.run(fit_path, where / "truth.npz", where / "score")
            fit = score.load_fit(fit_path)
        except InputError as exc:
            result["error"] = str(exc)
            return result
        result.update(summary=summ, wall=wall, iterations=fit.iterations.tolist(),
                      seconds=fit.seconds.tolist(), modes=[r.get("mode") for r in fit.records],
                      phases=fit.records[0].get("phases"))
        print(f"  {bvh.name:<44} {tag:<16} {summ['mean_mm']:7.1f} mm  "
              f"PCK50 {summ['pck50']:.2f}  {summ['fps'] or 0:.2f} frames/s", flush=True)
        return result


def _md_table(header: list[str], rows: list[list]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def _worst_joint(summ: dict) -> str:
    name, j = max(summ["joints"].items(), key=lambda kv: kv[1]["mean_mm"])
    return f"{name} {j['mean_mm']:.0f}"


def _accuracy_rows(results: list[dict]) -> list[list]:
    rows = []
    for r in results:
        if "error" in r:
            rows.append([r["file"], r["sensors"], r["faults"], "-", "-", "-", "-", "-", "-",
                         f"failed: {r['error'][:80]}"])
            continue
        s = r["summary"]
        rows.append([r["file"], r["sensors"], r["faults"], s["frames_scored"],
                     f"{s['mean_mm']:.1f}", f"{s['median_mm']:.1f}", f"{s['pck50']:.2f}",
                     f"{s['pck100']:.2f}", _worst_joint(s), f"{s['fps']:.2f}"])
    return rows


def _iteration_curves(where: Path, settings: FitSettings) -> dict:
    """Best cost at every iteration of the first frame, via the tracker's API."""
    seq = io.open_sequence(where / "cloud.npz")
    frame = seq.read(0)
    subject = model.Subject.load(where / "subject.json")
    histories: list[list[float]] = []
    tr = Tracker(subject, settings, viewpoints=seq.viewpoints,
                 on_phase_end=lambda number, history: histories.append(history))
    res = tr.fit(frame.points, 0)
    phases = [p for p in res.phases if p.get("phase") != "local"]
    return {"histories": histories, "phases": phases, "joints": res.joints.tolist(),
            "seconds": res.seconds}


def _phase_note(phases: list | None) -> str:
    """'15 phase runs in 3 starts + 2 refinements, 446 iterations' from a frame's log."""
    if not phases:
        return "-"
    runs = [p for p in phases if p.get("phase") != "local"]
    starts = {p["start"] for p in runs if "start" in p}
    extra = sum(1 for p in runs if "start" not in p)
    total = sum(int(p.get("iterations", 0)) for p in phases)
    return (f"{len(runs) - extra} phase runs in {len(starts)} starts + {extra} refinements, "
            f"{total} iterations")


def _git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO,
                             capture_output=True, text=True, timeout=10)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def main(args, settings_for: Callable[[int, int, bool, list[str]], FitSettings]) -> int:
    """Run the suite for the ``evaluate report`` options ``args``; ``settings_for(particles,
    seed, flat, extra fit arguments)`` is the FitSettings the fit command would use."""
    folder = Path(args.folder)
    if not folder.is_dir():
        raise InputError(str(folder), "no such folder")
    files = sorted(folder.rglob("*.bvh"))
    if not files:
        raise InputError(str(folder), "holds no .bvh files")
    focus = files[0]
    if getattr(args, "focus", None):
        hits = [f for f in files if args.focus in f.name]
        if not hits:
            raise InputError("--focus", f"no file under {folder} matches {args.focus!r}")
        focus = hits[0]
        files = [focus] + [f for f in files if f != focus]
    if args.quick:
        args.frames = args.frames or "0:60"
        args.stride = args.stride if args.stride != 1 else 12
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    runner = Runner(args, out)
    t_start = time.perf_counter()
    faults = {"clean": Faults.clean(), "noisy": Faults()}
    results = []
    print(f"accuracy suite: {len(files)} file(s)", flush=True)
    for k, f in enumerate(files):
        for name, sensors in CONDITIONS:
            if args.quick and k > 0 and sensors == 2:
                continue
            results.append(runner.run(f, f"{name}-{sensors}s", faults[name], sensors,
                                      args.particles))
    extras: dict = {}
    first = focus
    if not args.skip_extras:
        print(f"Table 3 and sweeps on {first.name}", flush=True)
        table3 = [runner.run(first, "noisy-1s" if p == args.particles else f"noisy-1s-p{p}",
                             faults["noisy"], 1, p) for p in PARTICLES]
        flat = runner.run(first, "noisy-1s-flat", faults["noisy"], 1, args.particles, flat=True)
        levels = (0.0, 1.0, 4.0) if args.quick else NOISE_LEVELS
        tags = {0.0: "clean-1s", 1.0: "noisy-1s"}
        noise = [(lv, runner.run(first, tags.get(lv, f"level-{lv:g}"),
                                 Faults.clean() if lv == 0 else Faults().scaled(lv), 1,
                                 args.particles)) for lv in levels]
        extras = {"table3": table3, "flat": flat, "noise": noise}
        hier = next(r for r in results if r["file"] == first.name and r["tag"] == "noisy-1s")
        try:
            where = out / "runs" / first.stem / "noisy-1s"
            curves = {
                "hierarchical": _iteration_curves(where, settings_for(
                    args.particles, args.seed, False, args.fit_arg)),
                "flat": _iteration_curves(where, settings_for(
                    args.particles, args.seed, True, args.fit_arg)),
            }
            truth0 = load_truth(out / "runs" / first.stem / "noisy-1s" / "truth.npz").joints[0]
            extras["figure6_rows"] = figure6(curves, truth0, out / "figure6.png")

            def runs(phases):
                return [(p["phase"], p["iterations"]) for p in phases or []
                        if p.get("phase") != "local"]

            for row, r in zip(extras["figure6_rows"], (hier, flat)):
                same = runs(r.get("phases")) == runs(curves[row[0]]["phases"])
                row.append("identical" if same else "differs")
        except Exception as exc:   # the tracker API moved: say so in the report
            extras["figure6_error"] = f"{type(exc).__name__}: {exc}"
        extras["hier"] = hier
    if not getattr(args, "skip_room", False):
        print("room scenes", flush=True)
        extras["room"] = room_rows(runner, files, _md_table,
                                   _worst_joint)
    write_report(args, out, files, results, extras, time.perf_counter() - t_start,
                 (runner.fitted, runner.reused))
    print(f"wrote {out / 'report.md'}")
    return 0


def write_report(args, out: Path, files, results, extras, wall: float,
                 counts: tuple[int, int] = (0, 0)) -> None:
    """report.md, plots and results.json from the collected runs."""
    lines = [
        "# Benchmark report",
        "",
        f"Generated by `python -m engine evaluate report` on "
        f"{_dt.datetime.now(_dt.UTC):%Y-%m-%d %H:%M} UTC, commit {_git_commit()}, "
        f"{platform.machine()} with {os.cpu_count()} cores, in {wall / 60:.1f} min "
        f"({counts[0]} fits run now, {counts[1]} reused from the cache under runs/).",
        f"Frames {args.frames or 'all'}, stride {args.stride}, {args.particles} particles, "
        f"{args.points} points per frame, seed {args.seed}. Clouds are rendered from each BVH "
        "by `evaluate synth` (elliptic torso, head, tapered arms, hands; nothing below the "
        "hips; one sensor 2 m in front, or two with the second 60 deg to the side); "
        "'noisy' = Kinect depth noise sigma(z), 2% dropout, 2 holes, flying pixels at edges, "
        "0.5% outliers. Errors are 3-D joint position errors against the BVH's mapped joints.",
        "",
        "## Accuracy per file and condition",
        "",
        _md_table(["file", "sensors", "faults", "frames", "mean mm", "median mm", "PCK@50",
                   "PCK@100", "worst joint (mean mm)", "frames/s"], _accuracy_rows(results)),
        "",
    ]
    ok = [r for r in results if "error" not in r]
    if ok:
        per_joint = {n: np.mean([r["summary"]["joints"][n]["mean_mm"] for r in ok])
                     for n in sk.JOINTS}
        lines += ["Mean error per joint over these runs (mm):", "",
                  _md_table(list(sk.JOINTS), [[f"{per_joint[n]:.1f}" for n in sk.JOINTS]]),
                  ""]
        for cond in sorted({(r["faults"], r["sensors"]) for r in ok}):
            sel = [r["summary"]["mean_mm"] for r in ok if (r["faults"], r["sensors"]) == cond]
            lines.append(f"- {cond[0]}, {cond[1]} sensor(s): mean of file means "
                         f"{np.mean(sel):.1f} mm over {len(sel)} file(s)")
        lines.append("")
    if "table3" in extras:
        first = files[0].name
        t3 = extras["table3"]
        rows = []
        for p, r in zip(PARTICLES, t3):
            if "error" in r:
                rows.append([p, "-", "-", "-", "-", "-", f"failed: {r['error'][:60]}"])
                continue
            it, sec = np.array(r["iterations"]), np.array(r["seconds"])
            boot = [i for i, m in enumerate(r["modes"]) if m == "bootstrap"][:1] or [0]
            rest = [i for i in range(len(it)) if i not in boot]
            rows.append([p, int(it[boot[0]]), f"{sec[boot[0]]:.2f}",
                         f"{it[rest].mean():.1f}" if rest else "-",
                         f"{sec[rest].mean():.3f}" if rest else "-",
                         f"{r['summary']['mean_mm']:.1f}", f"{r['summary']['pck50']:.2f}"])
        lines += [f"## Table 3: particles against iterations and time ({first}, noisy, 1 sensor)",
                  "", "Iterations are summed over the phases (and, on the bootstrap frame, over "
                  "its starts) until each phase's stop rule fired.", "",
                  _md_table(["particles", "bootstrap iterations", "bootstrap s",
                             "track iterations/frame", "track s/frame", "mean mm", "PCK@50"],
                            rows), ""]
        good = [(p, r) for p, r in zip(PARTICLES, t3) if "error" not in r]
        if good:
            line_plot([p for p, _ in good],
                       {"mean error (mm)": [r["summary"]["mean_mm"] for _, r in good],
                        "seconds per frame x100": [100 * np.mean(r["seconds"]) for _, r in good]},
                       "particles", "mm  /  s x100", "accuracy and time against particles",
                       out / "particles.png", logx=True)
            lines += ["![accuracy against particles](particles.png)", ""]
        lines += ["## Figure 6: hierarchical against flat", ""]
        if "figure6_rows" in extras:
            lines += ["Best cost against iteration on the bootstrap frame, recorded through the "
                      "tracker's API on the same cloud with the fit CLI's own settings for the "
                      "same options (every start drawn; the best one bold, its phase changes "
                      "dotted). The search is seeded, so this re-run should repeat the "
                      "subprocess fit's first frame: the last column compares its phase "
                      "iteration counts with the JSONL record.", "",
                      "![Figure 6](figure6.png)", "",
                      _md_table(["search", "starts", "refinement runs", "iterations",
                                 "best start's cost",
                                 "frame-0 mean joint error mm", "seconds",
                                 "phase iterations vs the JSONL fit"],
                                extras["figure6_rows"]), ""]
        else:
            lines += [f"Per-iteration curves unavailable ({extras.get('figure6_error')}); "
                      "the JSONL totals follow.", ""]
        rows = []
        for label, r in (("hierarchical", extras["hier"]), ("flat", extras["flat"])):
            if "error" in r:
                rows.append([label, "-", "-", "-", "-", f"failed: {r['error'][:60]}"])
                continue
            s = r["summary"]
            rows.append([label, f"{s['mean_mm']:.1f}", f"{s['pck50']:.2f}",
                         f"{np.mean(r['iterations']):.0f}", f"{s['fps']:.2f}",
                         _phase_note(r.get("phases"))])
        lines += ["Whole sequence, from the fits' JSONL records:", "",
                  _md_table(["search", "mean mm", "PCK@50", "iterations/frame", "frames/s",
                             "bootstrap frame (JSONL phases)"], rows), ""]
        nz = [(lv, r) for lv, r in extras["noise"] if "error" not in r]
        lines += [f"## Accuracy against noise level ({first}, 1 sensor)", "",
                  "Level scales every fault (depth sigma, dropout, holes, flying pixels, "
                  "outliers) from 0 (clean) to 4x the defaults.", "",
                  _md_table(["level", "mean mm", "median mm", "PCK@50", "PCK@100"],
                            [[f"{lv:g}", f"{r['summary']['mean_mm']:.1f}",
                              f"{r['summary']['median_mm']:.1f}",
                              f"{r['summary']['pck50']:.2f}", f"{r['summary']['pck100']:.2f}"]
                             for lv, r in nz]), ""]
        if nz:
            line_plot([lv for lv, _ in nz],
                       {"mean": [r["summary"]["mean_mm"] for _, r in nz],
                        "median": [r["summary"]["median_mm"] for _, r in nz]},
                       "noise level (x defaults)", "joint error (mm)",
                       "accuracy against noise level", out / "noise.png")
            lines += ["![accuracy against noise](noise.png)", ""]
    lines += extras.get("room", [])
    real = sorted(out.glob("real_*.png"))
    if real:
        lines += ["## Real depth frames", "",
                  "The two ITOP frames and the three-person CMU Panoptic frame in "
                  "`../shared/mocap/depth`, fitted as one-frame depth folders with default "
                  "proportions (`scripts/real_frame_overlays.py`): the kept person tinted, the "
                  "fit drawn over the depth image. No truth exists for these frames.", ""]
        lines += [f"![{p.stem}]({p.name})" for p in real] + [""]
    lines += ["Per-run folders (clouds, truth, fit JSONL, per-frame CSV and error plots) are under "
              "`runs/`."]
    (out / "report.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
    slim = {"results": results, "extras": {k: v for k, v in extras.items()}}
    (out / "results.json").write_text(json.dumps(slim, indent=1, default=str) + "\n",
                                      encoding="utf-8")
