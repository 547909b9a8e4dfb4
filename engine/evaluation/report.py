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
4. accuracy against particles (from 2) and against the noise level (all faults scaled);
5. speed against accuracy: particles x local refinement on/off, one fit each, its
   speed timed again over ``SPEED_PASSES`` passes that alternate the cells (the same
   seed: the same joints, checked), so a slow spell of the machine falls on all.

Every accuracy run is fitted with ``--seeds`` fit seeds on the same cloud (default 4): the
table gives the report's seed and the mean over seeds +- half the range.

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
from ..fitting.settings import FitSettings, OptionError
from ..fitting.tracker import Tracker
from . import score
from .report_plots import figure6, line_plot, speed_accuracy
from .report_room import room_rows
from .score import load_truth
from .synth import Faults
from .takes import synth_bvh

REPO = Path(__file__).resolve().parents[2]
CONDITIONS = (("clean", 1), ("noisy", 1), ("clean", 2), ("noisy", 2))
PARTICLES = (25, 50, 100, 200)
SPEED_PARTICLES = (20, 40, 100)
SPEED_PASSES = 3       # timing passes over the speed table's cells, alternating
REFINE_ON = 8          # LM iterations per frame when the fit's default has none
NOISE_LEVELS = (0.0, 0.5, 1.0, 2.0, 4.0)


def _fit_command(args) -> list[str]:
    """The fit program: ``--fit-command`` (a JSON list of strings; ``OptionError`` if it is
    not one) or this Python's ``-m engine fit``."""
    text = getattr(args, "fit_command", None)
    if not text:
        return [sys.executable, "-m", "engine", "fit"]
    try:
        cmd = json.loads(text)
    except ValueError:
        cmd = None
    if not (isinstance(cmd, list) and cmd and all(isinstance(c, str) for c in cmd)):
        raise OptionError(f"--fit-command must be a JSON list of strings; got {text!r}")
    return cmd


class Runner:
    """Synthesise, fit (subprocess) and score one configuration, with a settings cache."""

    def __init__(self, args, out: Path, cmd: list[str]):
        self.args = args
        self.out = out
        self.cmd = cmd
        self.log: list[str] = []
        self.fitted = 0
        self.reused = 0

    def _synth(self, bvh: Path, where: Path, faults, sensors: int) -> None:
        synth_bvh(bvh, where, frames=self.args.frames, stride=self.args.stride,
                  sensors=sensors, faults=faults, seed=self.args.seed,
                  points=self.args.points)

    def fit(self, source: Path, subject: Path, out: Path, particles: int,
            flat: bool = False, seed: int | None = None, extra: list[str] = ()) -> str | None:
        """Run the fit command on ``source`` into ``out`` with the report's settings (seed
        ``seed``, default the report's; ``extra`` arguments after the report's own); None,
        or the line that says why it failed."""
        seed = self.args.seed if seed is None else seed
        argv = self.cmd + [str(source), "--output", str(out), "--subject", str(subject),
                           "--particles", str(particles), "--seed", str(seed),
                           "--quiet"]
        if flat:
            argv.append("--flat")
        if self.args.threads:
            argv += ["--threads", str(self.args.threads)]
        argv += self.args.fit_arg + list(extra)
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
            flat: bool = False, seeds: int = 1, extra: list[str] = ()) -> dict:
        """Synthesise (cached) and fit ``seeds`` fit seeds (the report's seed, then the next
        ones) on one cloud; the result describes the report's seed, ``result["seeds"]``
        every seed and ``result["spread"]`` their mean and spread."""
        where = self.out / "runs" / bvh.stem / tag
        where.mkdir(parents=True, exist_ok=True)
        synth_key = {"bvh": str(bvh), "mtime": bvh.stat().st_mtime, "faults": asdict(faults),
                     "sensors": sensors, "frames": self.args.frames,
                     "stride": self.args.stride, "seed": self.args.seed,
                     "points": self.args.points, "version": 3}
        stamp = where / "run.json"
        old = json.loads(stamp.read_text()) if stamp.exists() else {}
        if old.get("synth") != synth_key or not (where / "cloud.npz").exists():
            self._synth(bvh, where, faults, sensors)
            old = {}
        fits = old.get("fits", {})
        result = {"file": bvh.name, "tag": tag, "sensors": sensors, "particles": particles,
                  "flat": flat, "extra": list(extra), "faults": "clean"
                  if faults.depth == 0 and faults.dropout == 0 else "noisy",
                  "dir": str(where.relative_to(self.out))}
        per_seed = []
        for k in range(max(1, seeds)):
            seed = self.args.seed + k
            suffix = "" if k == 0 else f"-seed{seed}"
            fit_path = where / f"fit{suffix}.jsonl"
            fit_key = {"particles": particles, "flat": flat, "seed": seed,
                       "threads": self.args.threads, "extra": self.args.fit_arg + list(extra),
                       "cmd": self.cmd[1:]}
            rec = fits.get(fit_path.name, {})
            if rec.get("fit") != fit_key or not fit_path.exists():
                t0 = time.perf_counter()
                error = self.fit(where / "cloud.npz", where / "subject.json", fit_path,
                                 particles, flat, seed=seed, extra=extra)
                if error is not None:
                    fits.pop(fit_path.name, None)
                    per_seed.append({"seed": seed, "error": error})
                    continue
                rec = {"fit": fit_key, "wall": time.perf_counter() - t0}
                fits[fit_path.name] = rec
                stamp.write_text(json.dumps({"synth": synth_key, "fits": fits}))
            else:
                self.reused += 1
            try:
                summ = score.run(fit_path, where / "truth.npz", where / f"score{suffix}")
                fit = score.load_fit(fit_path)
            except InputError as exc:
                per_seed.append({"seed": seed, "error": str(exc)})
                continue
            per_seed.append({"seed": seed, "mean_mm": summ["mean_mm"], "pck50": summ["pck50"],
                             "pck100": summ["pck100"], "fps": summ["fps"],
                             "joints": {n: j["mean_mm"] for n, j in summ["joints"].items()}})
            if k == 0:
                result.update(summary=summ, wall=rec.get("wall"),
                              iterations=fit.iterations.tolist(),
                              seconds=fit.seconds.tolist(),
                              modes=[r.get("mode") for r in fit.records],
                              phases=fit.records[0].get("phases"))
        result["seeds"] = per_seed
        ok = [s["mean_mm"] for s in per_seed if "error" not in s]
        if ok:
            result["spread"] = {"n": len(ok), "of": len(per_seed), "mean_mm": float(np.mean(ok)),
                                "half_range_mm": 0.5 * float(np.ptp(ok)),
                                "std_mm": float(np.std(ok))}
        if "summary" not in result:
            result["error"] = per_seed[0]["error"]
            return result
        summ = result["summary"]
        spread = result["spread"]
        more = (f"  {spread['n']} seeds {spread['mean_mm']:.1f} +- {spread['half_range_mm']:.1f}"
                if len(per_seed) > 1 else "")
        print(f"  {bvh.name:<44} {tag:<16} {summ['mean_mm']:7.1f} mm  "
              f"PCK50 {summ['pck50']:.2f}  {summ['fps'] or 0:.2f} frames/s{more}", flush=True)
        return result


def _md_table(header: list[str], rows: list[list]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def _worst_joint(summ: dict) -> str:
    name, j = max(summ["joints"].items(), key=lambda kv: kv[1]["mean_mm"])
    return f"{name} {j['mean_mm']:.0f}"


def _spread_cell(r: dict) -> str:
    sp = r.get("spread")
    if not sp:
        return "-"
    cell = f"{sp['mean_mm']:.1f} ± {sp['half_range_mm']:.1f}"
    return cell if sp["n"] == sp["of"] else f"{cell} ({sp['of'] - sp['n']} failed)"


def _accuracy_rows(results: list[dict]) -> list[list]:
    rows = []
    for r in results:
        if "error" in r:
            rows.append([r["file"], r["sensors"], r["faults"], "-", "-", "-", "-", "-", "-",
                         "-", f"failed: {r['error'][:80]}"])
            continue
        s = r["summary"]
        rows.append([r["file"], r["sensors"], r["faults"], s["frames_scored"],
                     f"{s['mean_mm']:.1f}", _spread_cell(r), f"{s['median_mm']:.1f}",
                     f"{s['pck50']:.2f}", f"{s['pck100']:.2f}", _worst_joint(s),
                     f"{s['fps']:.2f}"])
    return rows


def _seed_lines(ok: list[dict], seeds: int) -> list[str]:
    """The spread paragraph under the accuracy table."""
    spread = [(r["spread"]["half_range_mm"], r) for r in ok if r.get("spread", {}).get("n", 0) > 1]
    if not spread:
        return []
    hr = np.array([h for h, _ in spread])
    worst_h, worst = max(spread, key=lambda t: t[0])
    return [f"Seed spread: every run is fitted with fit seeds {seeds} times on the same cloud "
            f"(seeds {ok[0]['seeds'][0]['seed']}..{ok[0]['seeds'][0]['seed'] + seeds - 1}); "
            f"'mean mm, {seeds} seeds' is the mean of the per-seed means ± half their range "
            f"(max - min) / 2. Over the {len(hr)} rows: median ± {np.median(hr):.1f} mm, "
            f"largest ± {worst_h:.1f} mm ({worst['file']}, {worst['faults']}, "
            f"{worst['sensors']} sensor(s)); {int(np.sum(hr <= 3.0))}/{len(hr)} rows within "
            "± 3 mm.", ""]


def _mapping_lines(out: Path, results: list[dict]) -> list[str]:
    """Which BVH joint plays each of our joints, per file (from the truth files)."""
    rows, seen = [], set()
    for r in results:
        if r["file"] in seen or "error" in r:
            continue
        try:
            with np.load(out / r["dir"] / "truth.npz", allow_pickle=False) as z:
                names = json.loads(str(z["roles"]))
                head, units = str(z["head_mode"]), str(z["units"])
        except (OSError, KeyError, ValueError):
            continue
        seen.add(r["file"])
        rows.append([r["file"], units] + [names.get(j, "-") for j in sk.JOINTS] + [head])
    if not rows:
        return []
    return ["## Joint mapping", "",
            "Our 10 joints are found in each BVH by role (`engine.evaluation.roles`): root = "
            "the hips joint (the rendered torso starts there); clavicle = the base of the "
            "neck, the lowest neck joint not below the shoulder joints (CMU's `Neck` lies "
            "in the thorax, 7 cm below its shoulder joints, so CMU files use `Neck1`); "
            "neck_top = the head joint (skull base); head = a head-top joint or the head's "
            "End Site if at least 5 cm long, else extrapolated 15 cm above the skull base "
            "along the neck; shoulders, elbows, wrists = the upper-arm, forearm and hand "
            "joints. Subject files give the mean distance between mapped joints as limb "
            "lengths, so the truth is in the model's reach.", "",
            _md_table(["file", "units"] + list(sk.JOINTS) + ["head top"], rows), ""]


def _speed_lines(out: Path, speed: dict, first: str) -> list[str]:
    rows, series, notes = [], {}, []
    for run in speed["runs"]:
        r, label, p = run["result"], run["mode"], run["particles"]
        if "error" in r:
            rows.append([label, p, "-", "-", "-", "-", "-", f"failed: {r['error'][:60]}"])
            continue
        s = r["summary"]
        fps, tracked = _timed_fps(run)
        t = run.get("timed") or {}
        if t.get("failed"):
            notes.append(f"{label}, {p} particles: a timing pass failed ({t['failed'][:80]})")
        if t.get("passes") and not t.get("same"):
            notes.append(f"{label}, {p} particles: a timing pass gave other joints than the "
                         "cell's fit")
        rows.append([label, p, f"{s['mean_mm']:.1f}", f"{s['median_mm']:.1f}",
                     f"{s['pck100']:.2f}", f"{fps:.1f}" if fps else "-",
                     f"{tracked:.1f}" if tracked else "-", f"{s['iterations_mean']:.0f}"])
        if tracked:
            series.setdefault(label, []).append((p, tracked, s["mean_mm"]))
    passes = speed.get("passes")
    timing = (f"frames/s from {passes} more timing passes of every cell, the cells taken in "
              "turn in each pass, by the frame records' own seconds summed over the passes "
              "(the same seed: every pass gave the cell's joints"
              + (", but see the notes" if notes else "") + "), " if passes else
              "frames/s by the frame records' own seconds, ")
    lines = [f"## Speed and accuracy: particles x local refinement ({first}, noisy, 1 sensor)",
             "", "Errors from one fit per cell (the report's seed); " + timing
             + "over all frames and over the tracked frames only (the bootstrap frame left "
             "out). Other processes share the machine's cores, so speeds are noisy."
             + (f" Note: {speed['note']}." if speed.get("note") else "")
             + "".join(f" Note: {n}." for n in notes), "",
             _md_table(["search", "particles", "mean mm", "median mm", "PCK@100",
                        "frames/s", "tracked frames/s", "iterations/frame"], rows), ""]
    if series:
        speed_accuracy(series, out / "speed_accuracy.png")
        lines += ["![speed against accuracy](speed_accuracy.png)", ""]
    return lines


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


def refine_options(settings_for: Callable) -> tuple[list[str], list[str], int] | None:
    """The fit arguments for refinement on and off, and the on setting's LM iterations;
    None if the fit command has no local refinement."""
    import dataclasses

    if "refine" not in {f.name for f in dataclasses.fields(FitSettings)}:
        return None
    try:
        default = int(settings_for(SPEED_PARTICLES[0], 0, False, []).refine)
        settings_for(SPEED_PARTICLES[0], 0, False, ["--no-refine"])
        settings_for(SPEED_PARTICLES[0], 0, False, ["--refine", str(REFINE_ON)])
    except (Exception, SystemExit):        # the command line has no --refine yet
        return None
    if default > 0:
        return [], ["--no-refine"], default
    return ["--refine", str(REFINE_ON)], [], REFINE_ON


def speed_table(runner: Runner, bvh: Path, faults, settings_for: Callable) -> dict:
    """Particles x refinement on/off on one noisy one-sensor take: one fit each."""
    args = runner.args
    opts = refine_options(settings_for)
    modes = [("swarm only", [])] if opts is None else \
        [(f"swarm + refine {opts[2]}", opts[0]), ("swarm only", opts[1])]
    if opts is not None and not opts[1]:
        modes = modes[::-1]
    runs = []
    for label, extra in modes:
        for p in SPEED_PARTICLES:
            default = p == args.particles and not extra
            tag = "noisy-1s" if default else \
                f"noisy-1s-p{p}" + ("-" + "".join(extra).strip("-") if extra else "")
            r = runner.run(bvh, tag, faults, 1, p, extra=extra)
            runs.append({"mode": label, "particles": p, "result": r})
    note = None if opts is not None else \
        "this fit command has no local refinement (--refine): swarm only"
    time_cells(runner, runs)
    return {"runs": runs, "note": note, "passes": SPEED_PASSES}


def time_cells(runner: Runner, runs: list[dict], passes: int = SPEED_PASSES) -> None:
    """Fit every cell of ``runs`` again ``passes`` times, cell after cell in each pass, and
    set each run's ``timed``: the passes' frame seconds and modes, one after another, the
    passes done, and whether every pass gave the cell's joints (the same seed: it must).
    A failed pass is left out and named."""
    cells = []
    for run in runs:
        run["timed"] = {"seconds": [], "modes": [], "passes": 0, "same": True, "failed": None}
        if "error" not in run["result"]:
            where = runner.out / run["result"]["dir"]
            cells.append((run, where, score.load_fit(where / "fit.jsonl").joints))
    for k in range(passes):
        for run, where, joints in cells:
            t = run["timed"]
            out = where / f"timing-{k}.jsonl"
            error = runner.fit(where / "cloud.npz", where / "subject.json", out,
                               run["particles"], extra=run["result"]["extra"])
            try:
                if error is not None:
                    raise InputError(str(out), error)
                fit = score.load_fit(out)
            except InputError as exc:
                t["failed"] = str(exc)
                continue
            t["passes"] += 1
            t["same"] &= bool(np.array_equal(fit.joints, joints))
            t["seconds"] += fit.seconds.tolist()
            t["modes"] += [rec.get("mode") for rec in fit.records]


def _timed_fps(run: dict) -> tuple[float | None, float | None]:
    """(frames/s, tracked frames/s) over a cell's timing passes, else its one fit's."""
    t = run.get("timed") or {}
    if t.get("passes"):
        total = sum(t["seconds"])
        return (len(t["seconds"]) / total if total > 0 else None), _tracked_fps(t)
    return run["result"]["summary"]["fps"], _tracked_fps(run["result"])


def _tracked_fps(r: dict) -> float | None:
    """Frames per second over the tracked frames (the bootstrap frame left out)."""
    sec = [s for s, m in zip(r.get("seconds", []), r.get("modes", [])) if m != "bootstrap"]
    return len(sec) / sum(sec) if sec and sum(sec) > 0 else None


def _git_commit() -> str:
    """HEAD's short hash, with a note when the engine's files differ from it (the figures
    are then not that commit's)."""
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO,
                             capture_output=True, text=True, timeout=10)
        commit = out.stdout.strip() or "unknown"
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "engine"], cwd=REPO,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return f"{commit} with uncommitted changes to engine/" if dirty else commit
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
            raise OptionError(f"--focus: no .bvh file under {folder} matches {args.focus!r}")
        focus = hits[0]
        files = [focus] + [f for f in files if f != focus]
    cmd = _fit_command(args)
    if args.quick:
        args.frames = args.frames or "0:60"
        args.stride = args.stride if args.stride != 1 else 12
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    runner = Runner(args, out, cmd)
    seeds = getattr(args, "seeds", 1) or 1
    if seeds < 1:
        raise InputError("--seeds", f"{seeds} must be at least 1")
    t_start = time.perf_counter()
    faults = {"clean": Faults.clean(), "noisy": Faults()}
    results = []
    print(f"accuracy suite: {len(files)} file(s)", flush=True)
    for k, f in enumerate(files):
        for name, sensors in CONDITIONS:
            if args.quick and k > 0 and sensors == 2:
                continue
            results.append(runner.run(f, f"{name}-{sensors}s", faults[name], sensors,
                                      args.particles, seeds=seeds))
    extras: dict = {"seeds": seeds}
    first = focus
    if not getattr(args, "skip_speed", False):
        print(f"speed and accuracy on {first.name}", flush=True)
        extras["speed"] = speed_table(runner, first, faults["noisy"], settings_for)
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
        extras.update(table3=table3, flat=flat, noise=noise)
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
        f"{args.points} points per frame, seed {args.seed} (synthesis; fit seeds "
        f"{args.seed}..{args.seed + extras.get('seeds', 1) - 1}). Clouds are rendered from each BVH "
        "by `evaluate synth` (elliptic torso, head, tapered arms, hands; nothing below the "
        "hips; one sensor 2 m in front, or two with the second 60 deg to the side); "
        "'noisy' = Kinect depth noise sigma(z), 2% dropout, 2 holes, flying pixels at edges, "
        "0.5% outliers. Errors are 3-D joint position errors against the BVH's mapped joints.",
        "",
        "## Accuracy per file and condition",
        "",
        _md_table(["file", "sensors", "faults", "frames", "mean mm",
                   f"mean mm, {extras.get('seeds', 1)} seeds", "median mm", "PCK@50",
                   "PCK@100", "worst joint (mean mm)", "frames/s"], _accuracy_rows(results)),
        "",
    ]
    ok = [r for r in results if "error" not in r]
    if ok:
        lines += _seed_lines(ok, extras.get("seeds", 1))
        per_joint = {n: np.mean([r["summary"]["joints"][n]["mean_mm"] for r in ok])
                     for n in sk.JOINTS}
        table = [["seed " + str(args.seed)] + [f"{per_joint[n]:.1f}" for n in sk.JOINTS]]
        every = [s for r in ok for s in r.get("seeds", []) if "error" not in s]
        if len(every) > len(ok):
            table.append([f"all {extras.get('seeds', 1)} seeds"]
                         + [f"{np.mean([s['joints'][n] for s in every]):.1f}"
                            for n in sk.JOINTS])
        lines += ["Mean error per joint over these runs (mm):", "",
                  _md_table(["fit seed"] + list(sk.JOINTS), table), ""]
        for cond in sorted({(r["faults"], r["sensors"]) for r in ok}):
            rs = [r for r in ok if (r["faults"], r["sensors"]) == cond]
            sel = [r["summary"]["mean_mm"] for r in rs]
            line = (f"- {cond[0]}, {cond[1]} sensor(s): mean of file means "
                    f"{np.mean(sel):.1f} mm over {len(sel)} file(s)")
            sp = [r["spread"] for r in rs if r.get("spread", {}).get("n", 0) > 1]
            if sp:
                line += (f"; over {extras.get('seeds', 1)} seeds {np.mean([x['mean_mm'] for x in sp]):.1f}"
                         f" mm, largest spread ± {max(x['half_range_mm'] for x in sp):.1f} mm")
            lines.append(line)
        lines.append("")
    lines += _mapping_lines(out, results)
    if "speed" in extras:
        lines += _speed_lines(out, extras["speed"], files[0].name)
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
