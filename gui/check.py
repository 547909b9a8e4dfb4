"""Judge what gui/driver.py saw in Blender's window (stdlib only: runs with any Python 3.9+).

Usage: ``python gui/check.py build/gui`` — prints one line per check and a closing
``N passed, N failed`` line; exits 1 if any check failed.  Inputs in that folder: ``result.json``
(the driver's observations), ``fit1_engine.jsonl`` / ``fit2_engine.jsonl`` (the very files the
engine wrote during the two fits, hard-linked by the driver), the screenshots with their OCR text
(``*.ocr.txt``) and pixel standard deviation (``*.stddev``), ``blender_rc``,
``leftover_after_quit.txt`` and the headless command's ``cli_rc`` / ``cli.log`` / ``cli.jsonl`` /
``cli.bvh``.
"""

from __future__ import annotations

import json
import math
import re
import struct
import sys
from pathlib import Path

JOINT_TOLERANCE = 1e-3  # metres: keyed armature vs the engine's reported joints
MAX_TICK_GAP = 5.0  # seconds Blender may keep our timer waiting while a fit runs
STATUS_CHARS = 40  # the panel's status is one label: a sidebar cuts a longer one in the middle
ESC_SECONDS = 0.2  # no key may land later than this after Esc
WINDOW_KEYS_PER_SECOND = 30.0  # Key Fit File in the window, redrawing as it goes


class Checks:
    def __init__(self) -> None:
        self.passed = 0
        self.failed = 0

    def __call__(self, ok: bool, name: str, detail: str = "") -> bool:
        mark = "PASS" if ok else "FAIL"
        self.passed += ok
        self.failed += not ok
        print(f"{mark}  {name}" + (f" -- {detail}" if detail else ""), flush=True)
        return ok


def read_jsonl(path: Path) -> list[dict]:
    out = []
    for line in path.read_text(encoding="utf-8").splitlines():
        line = line.strip()
        if line:
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                break  # a line torn by a killed writer: what came before stands
    return out


def png_size(path: Path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    if head[:8] != b"\x89PNG\r\n\x1a\n":
        raise ValueError("not a PNG")
    return struct.unpack(">II", head[16:24])


def running(sample: dict) -> bool:
    return "HPSO_OT_fit_sequence" in sample["modal"] or sample["engines"] > 0


def growth(samples: list[dict], until: float | None = None) -> list[int]:
    """Key counts at the ticks while the fit ran (before Esc, if ``until``), in order."""
    return [s["keys"] for s in samples if running(s) and (until is None or s["t"] <= until)]


def main(out: Path) -> int:
    ok = Checks()
    res_path = out / "result.json"
    if not ok(res_path.exists(), "driver wrote result.json", str(res_path)):
        return finish(ok)
    res = json.loads(res_path.read_text())
    steps = {s["step"]: s for s in res["steps"]}
    ok(res.get("driver_ok", False) and "error" not in res, "driver ran every step",
       res.get("error", "").strip().splitlines()[-1] if res.get("error") else
       f"Blender {res.get('blender')}")
    rc = (out / "blender_rc").read_text().strip() if (out / "blender_rc").exists() else "?"
    ok(rc == "0", "Blender exited cleanly", f"exit code {rc}")
    if "sidebar" in steps:
        sb = steps["sidebar"]
        ok(sb["category"] == "Mocap" and sb["panel_registered"],
           "sidebar open on the Mocap tab, HPSO_PT_main registered",
           f"active tab {sb['category']!r}")
    if "import" in steps:
        ok("FINISHED" in steps["import"]["result"], "cloud imported",
           f"objects {steps['import']['objects']}, frames {steps['import']['frame_range']}")
    if "preference" in steps:
        pref = steps["preference"]
        print(f"INFO  engine-Python preference: {pref.get('value')!r}"
              f"{' (set by the driver: the zip carries no wheels)' if pref.get('set_by_driver') else ' (none set)'}")
    if "add_armature" in steps:
        ok(len(steps["add_armature"]["bones"]) == 9, "armature added with 9 bones",
           ", ".join(steps["add_armature"]["bones"]))

    fit1 = res.get("fit1")
    if fit1:
        check_fit1(ok, out, res, fit1)
    fit2 = res.get("fit2")
    if fit2:
        check_fit2(ok, out, res, fit2)
    if fit2:
        check_replay(ok, res.get("replay") or {})
    if fit2:
        check_calibrate(ok, out, res.get("calibrate") or {})
    check_screens(ok, out, res)
    check_cancel_drawn(ok, out)
    log = out / "blender.log"
    text = log.read_text(errors="replace") if log.exists() else ""
    errors = [ln for ln in text.splitlines() if re.match(r"\w*(Error|Exception)\b.*:", ln)]
    ok("Traceback" not in text, "no Python traceback in Blender's log (panel draws, timers)",
       "; ".join(dict.fromkeys(errors))[:300] or f"{len(text.splitlines())} lines read")
    check_cli(ok, out, steps.get("import", {}).get("frame_range"))
    left = (out / "leftover_after_quit.txt")
    text = left.read_text().strip() if left.exists() else "<not checked>"
    ok(text == "", "no engine process left after Blender quit", text or "none")
    return finish(ok)


def check_cli(ok: Checks, out: Path, frame_range) -> None:
    """``blender --command hpso_fit`` of the installed extension fitted and exported the
    sample (the headless pipeline with no checkout)."""
    rc_path = out / "cli_rc"
    rc = rc_path.read_text().strip() if rc_path.exists() else "?"
    log = out / "cli.log"
    text = log.read_text(errors="replace") if log.exists() else ""
    last = [ln for ln in text.splitlines() if ln.strip()][-1:] or ["<no output>"]
    if not ok(rc == "0", "blender --command hpso_fit exited 0", f"exit {rc}: {last[0][:200]}"):
        return
    jsonl = out / "cli.jsonl"
    frames = [r for r in read_jsonl(jsonl) if r.get("type") == "frame"] if jsonl.exists() else []
    want = None
    if frame_range and len(frame_range) == 2:
        want = int(frame_range[1]) - int(frame_range[0]) + 1
    ok(bool(frames) and (want is None or len(frames) == want),
       "hpso_fit fitted every frame of the sample", f"{len(frames)} frame records, want {want}")
    bvh = out / "cli.bvh"
    head = bvh.read_text(errors="replace")[:9] if bvh.exists() else ""
    ok(head == "HIERARCHY" and "Traceback" not in text, "hpso_fit exported a BVH, no traceback",
       f"{bvh.stat().st_size if bvh.exists() else 0} bytes")


def check_fit1(ok: Checks, out: Path, res: dict, fit1: dict) -> None:
    samples, esc, total = fit1["samples"], fit1["esc"], fit1["total_frames"]
    ok(any(running(s) for s in samples), "fit 1 ran as a modal operator",
       f"modal operators seen: {sorted({m for s in samples for m in s['modal']})}")
    esc_t = esc["t"] if esc else None
    # the count at the press itself is the last look while the operator still runs (the
    # first tick after the bootstrap may key a burst and reach the cancel point at once)
    counts = growth(samples, until=esc_t) + ([esc["keys"]] if esc else [])
    increases = sum(b > a for a, b in zip(counts, counts[1:]))
    distinct = sorted(set(counts))
    ok(increases >= 2 and 0 < len(distinct) and counts and counts[0] < counts[-1],
       "keyed frames grow from tick to tick while the operator runs",
       f"{increases} increases over {len(counts)} ticks: {compress(counts)}")
    gaps = [s["gap"] for s in samples if running(s)]
    ok(bool(gaps) and max(gaps) < MAX_TICK_GAP, "Blender stays responsive during the fit",
       f"longest wait for a {0.2:.1f} s timer: {max(gaps) if gaps else float('nan'):.2f} s")
    statuses = [s["settings"].get("status", "") for s in samples if running(s)]
    dones = [s["settings"].get("progress_done", 0) for s in samples if running(s)]
    ok(any(re.search(r"\d+/\d+ frames", t) for t in statuses) and max(dones, default=0) > 0,
       "progress in the panel's properties while running",
       f"e.g. {next((t for t in reversed(statuses) if '/' in t), statuses[-1] if statuses else '')!r}")
    if not ok(esc is not None, "Esc pressed (xdotool) part way", json.dumps(esc)[:200] if esc else
              "the fit ended before the key count reached the cancel point"):
        return
    ok(all(c["rc"] == 0 for c in esc["xdotool"]), "xdotool delivered the key",
       "; ".join(f"{' '.join(c['cmd'])} -> {c['rc']}" for c in esc["xdotool"]))
    after = res["after_cancel"]
    ok(not after["modal_operators"], "Esc ended the modal operator",
       f"still running: {after['modal_operators']}")
    ok(not after["engine_processes"], "no engine process left after Esc",
       json.dumps(after["engine_processes"])[:300])
    check_esc(ok, esc, after)
    status = str(after["settings"].get("status", ""))
    ok(status.startswith("stopped:") and "fail" not in status, "the panel says the fit was stopped",
       repr(status))
    kept = after["keys_right_after"]
    ok(kept == after["keys_2s_later"] and 0 < kept < total,
       "the keys stay after Esc (and the fit really stopped early)",
       f"{esc['keys']} keyed at Esc, {kept} when it ended, {after['keys_2s_later']} two seconds "
       f"later, of {total} frames; status {after['settings'].get('status')!r}")
    jsonl = out / "fit1_engine.jsonl"
    if ok(jsonl.exists(), "fit 1's engine output captured", str(jsonl)):
        frames = [r["frame"] for r in read_jsonl(jsonl) if r.get("type") == "frame"]
        keyed = after["keyed_frames"]
        rest = len(frames) - len(keyed)
        ok(keyed == frames[:len(keyed)] and (rest == 0 or f"{rest} more are in " in status),
           "the keys are the engine's first frames; the panel says where the rest are",
           f"engine wrote {len(frames)} frame records, {len(keyed)} keyed; status {status!r}")


def check_esc(ok: Checks, esc: dict, after: dict) -> None:
    """No key later than ESC_SECONDS after Esc: by the operator's own clock (same process,
    same monotonic clock) and by the driver's samples of the key count.  How long the window
    took to read the Esc at all is the responsiveness check's business (MAX_TICK_GAP)."""
    seen = esc.get("last_key_change_after_press")
    opc = esc.get("operator") or {}
    last = opc.get("last_key_after_press")
    stopped = opc.get("stopped_after_press")
    samples = esc.get("after") or []
    ok(bool(samples) and stopped is not None and (last is None or last <= ESC_SECONDS)
       and (seen is None or seen <= ESC_SECONDS),
       f"within {ESC_SECONDS} s of Esc no further key",
       f"last key {last} s after the key press (negative: before it); key count last changed "
       f"{seen} s after the press in {len(samples)} samples; keyed {esc.get('keys')} at the "
       f"press, {opc.get('keyed_at_stop')} at the stop, {after['keys_right_after']} at the "
       f"end, {opc.get('unkeyed_in_file')} left in the file")
    ok(stopped is not None and stopped < MAX_TICK_GAP, "the window read the Esc promptly",
       f"the operator stopped {stopped} s after the key press (xdotool took "
       f"{esc.get('xdotool_seconds')} s)")


def check_calibrate(ok: Checks, out: Path, cal: dict) -> None:
    """Calibrate Subject from its button: the engine ran beside a responsive window, the
    operator ended with its outcome on the panel in a few words, and the rig, its keys and
    the subject field follow the outcome (rebuilt with the keys kept, or left as they were
    when the calibration warns that it fits worse than the default proportions)."""
    ok("RUNNING_MODAL" in cal.get("result", []) and cal.get("engines_seen", 0) > 0,
       "Calibrate Subject ran the engine from a modal operator",
       f"operator {cal.get('result')}, engine processes seen {cal.get('engines_seen')}")
    ok(not cal.get("modal_operators") and not cal.get("engine_processes"),
       "Calibrate Subject ended and left no engine",
       f"{cal.get('seconds')} s; left {cal.get('modal_operators')} {cal.get('engine_processes')}")
    gap = cal.get("max_gap", float("inf"))
    ok(gap < MAX_TICK_GAP, "Blender stays responsive while the subject calibrates",
       f"longest wait for a 0.2 s timer: {gap:.2f} s over {cal.get('ticks')} ticks")
    status = str(cal.get("status", ""))
    applied = status.startswith("Subject calibrated")
    warned = status.startswith("Calibration not applied")
    ok((applied or warned) and len(status) <= STATUS_CHARS,
       f"the calibration's outcome on the panel, at most {STATUS_CHARS} characters", repr(status))
    before, after = cal.get("before", {}), cal.get("after", {})
    if applied:
        ok(after.get("subject_path") != before.get("subject_path")
           and after.get("lengths") != before.get("lengths")
           and after.get("keys") == before.get("keys"),
           "applied: the subject field set, the rig rebuilt, every key kept",
           f"subject {before.get('subject_path')!r} -> {after.get('subject_path')!r}, keys "
           f"{before.get('keys')} -> {after.get('keys')}")
    elif warned:
        ok(after == before, "not applied: the rig, its keys and the subject field unchanged",
           f"keys {before.get('keys')} -> {after.get('keys')}")
    f = out / "07b_calibrated.sidebar.ocr.txt"
    text = f.read_text(errors="replace") if f.exists() else ""
    line = next((ln.strip() for ln in text.splitlines()  # not the "Calibrate Subject" button
                 if re.search(r"subject calibrated|calibration not", ln.lower())), "")
    ok(bool(line), "07b_calibrated: the panel shows the outcome (OCR)", repr(line))


def check_replay(ok: Checks, rep: dict) -> None:
    fps = rep.get("frames_per_second") or 0.0
    ok(rep.get("keyed") == rep.get("frames") and str(rep.get("status", "")).startswith("done"),
       "Key Fit File (modal) keyed the whole long file",
       f"{rep.get('keyed')} of {rep.get('frames')} frames; status {rep.get('status')!r}")
    ok(fps >= WINDOW_KEYS_PER_SECOND,
       f"keying in the window keeps up: >= {WINDOW_KEYS_PER_SECOND:.0f} frames/s",
       f"{rep.get('keyed')} frames in {rep.get('seconds')} s = {fps} frames/s "
       f"({rep.get('key_seconds')} s of it keying)")


def check_fit2(ok: Checks, out: Path, res: dict, fit2: dict) -> None:
    samples, total = fit2["samples"], fit2["total_frames"]
    counts = growth(samples)
    ok(sum(b > a for a, b in zip(counts, counts[1:])) >= 1, "fit 2 also streams its keys",
       compress(counts))
    after = res["after_fit2"]
    status = str(after["settings"].get("status", ""))
    ok(not after["modal_operators"] and not after["engine_processes"]
       and status.startswith("done") and "fail" not in status,
       "fit 2 finished: operator ended, engine exited, the panel says done",
       f"status {status!r}")
    jsonl = out / "fit2_engine.jsonl"
    if not ok(jsonl.exists(), "fit 2's engine output captured", str(jsonl)):
        return
    records = read_jsonl(jsonl)
    frames = {str(r["frame"]): r for r in records if r.get("type") == "frame"}
    ok(bool(records) and records[-1].get("type") == "end" and len(frames) == total,
       "the engine ran to the end", f"{len(frames)} frame records of {total}")
    joints = res.get("joints", {})
    ok(set(joints) == set(frames), "every engine frame is keyed, nothing else",
       f"{len(joints)} keyed, {len(frames)} in the JSONL")
    worst = (0.0, None, None)
    for f, rec in frames.items():
        for name, xyz in rec["joints"].items():
            got = joints.get(f, {}).get(name)
            if got is None:
                worst = (math.inf, f, name)
                continue
            d = math.dist(got, xyz)
            if d > worst[0]:
                worst = (d, f, name)
    ok(worst[0] <= JOINT_TOLERANCE,
       f"keyed armature's joints equal the engine's output within {JOINT_TOLERANCE * 1000:.0f} mm",
       f"worst {worst[0] * 1000:.4f} mm (frame {worst[1]}, {worst[2]}) over {len(frames)} frames")
    if frames:
        last = max(frames, key=int)
        d = max(math.dist(joints.get(last, {}).get(n, (math.inf,) * 3), xyz)
                for n, xyz in frames[last]["joints"].items())
        ok(d <= JOINT_TOLERANCE, "final pose matches the engine's last frame",
           f"frame {last}: max {d * 1000:.4f} mm")


PROGRESS = re.compile(r"(\d+)\s*/\s*(\d+)\s*frames")


def check_screens(ok: Checks, out: Path, res: dict) -> None:
    shots = [Path(p) for p in res.get("screenshots", [])]
    ok(len(shots) >= 5, "screenshots taken before, during and after the fits",
       ", ".join(p.name for p in shots))
    for p in shots:
        local = out / p.name
        if not local.exists():
            ok(False, f"{p.name} saved", "missing")
            continue
        w, h = png_size(local)
        sd_file = local.with_suffix(".stddev")
        sd = float(sd_file.read_text()) if sd_file.exists() else 0.0
        ok(w >= 800 and h >= 600 and sd > 0.03, f"{p.name} is a real picture",
           f"{w}x{h}, pixel std {sd:.3f}")
    # While a fit runs, the window must show its progress: the panel's bar ("N/M frames") and the
    # status bar ("HPSO fit: N/M frames ...").  N may lag the keys by one redraw, never lead.
    states = res.get("screenshot_state", {})
    running = [n for n in states if "running" in n or "before_esc" in n]
    ok(bool(running), "screenshots taken while a fit ran", ", ".join(running))
    total = (res.get("fit2") or res.get("fit1") or {}).get("total_frames")
    for name in running:
        keys = states[name]["keys"]
        for label, where in (("sidebar", "the panel"), ("statusbar", "the status bar")):
            f = out / f"{name}.{label}.ocr.txt"
            text = f.read_text(errors="replace") if f.exists() else ""
            seen = [(int(n), int(m)) for n, m in PROGRESS.findall(text)]
            good = [(n, m) for n, m in seen if m == total and 0 < n <= keys]
            line = next((ln.strip() for ln in text.splitlines() if PROGRESS.search(ln)), "")
            ok(bool(good), f"{name}: progress drawn in {where}",
               f"OCR {line!r}; {keys} frames keyed when grabbed, of {total}")


def check_cancel_drawn(ok: Checks, out: Path) -> None:
    f = out / "03_cancelled.sidebar.ocr.txt"
    text = f.read_text(errors="replace") if f.exists() else ""
    line = next((ln.strip() for ln in text.splitlines() if "stopped" in ln.lower()
                 and "esc to stop" not in ln.lower()), "")
    ok(bool(line), "03_cancelled: the panel shows the fit was stopped (OCR)", repr(line))


def compress(counts: list[int]) -> str:
    """1,1,1,2,3,3 -> '1x3 2 3x2'."""
    out: list[str] = []
    for c in counts:
        if out and out[-1].split("x")[0] == str(c):
            k = int(out[-1].split("x")[1]) + 1 if "x" in out[-1] else 2
            out[-1] = f"{c}x{k}"
        else:
            out.append(str(c))
    return " ".join(out)


def finish(ok: Checks) -> int:
    print(f"gui-test: {ok.passed} passed, {ok.failed} failed")
    return 1 if ok.failed else 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1] if len(sys.argv) > 1 else "build/gui")))
