"""Blender-side driver of `make gui-test`: runs inside a real Blender window (not --background).

Started as ``blender --python gui/driver.py -- --out DIR --sample CLOUD [...]`` after the extension
was installed into the user repository the way a user installs it.  Everything happens from
``bpy.app.timers`` callbacks, so Blender's event loop keeps running between our steps exactly as it
does for a user: the add-on's modal operator, its timer and its drawing are the real ones.

The driver only *observes* and writes ``result.json`` (plus the screenshots it asks ImageMagick for);
``gui/check.py`` judges the observations.  Steps:

1. check the add-on is enabled; point its engine-Python preference at the root's venv only when
   given ``--engine-python`` (an extension that carries its wheels runs the engine on Blender's
   own Python with no preference set);
2. open the 3D viewport's sidebar on the "Mocap" tab;
3. import the sample sequence, add the armature;
4. start Fit Sequence with INVOKE_DEFAULT from a timer under a window/area/region override (the
   UI path: the modal operator with its timer), sample the keyed frames and the panel's settings
   at every tick, screenshot the X display from outside Blender while it runs;
5. press a real Esc (xdotool, X server level) a third of the way; sample the key count every few
   milliseconds after it and read the operator's own clock of the stop and of its last key;
   record that the operator ended, the keys stayed, and which engine processes are left;
6. run Fit Sequence again to the end; record every keyed frame's joint positions, evaluated from
   the armature in world space, for comparison with the engine's JSON Lines output;
7. Key Fit File, modal, of a long file made of fit 2's records (keying in the window with a
   backlog: frames keyed per second with the window redrawing);
8. Calibrate Subject, modal, on the imported sample: the window's responsiveness while the
   engine calibrates, the status it ends with, and the rig and the keys before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import traceback
from pathlib import Path

import bpy

TICK = 0.2  # seconds between observations while a fit runs
STEP_TIMEOUT = 600.0  # a whole fit of the sample must end well within this


def parse_args() -> argparse.Namespace:
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []
    p = argparse.ArgumentParser(prog="driver.py")
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--sample", required=True, type=Path, help="the cloud sequence to import")
    p.add_argument("--subject", type=Path, default=None)
    p.add_argument("--engine-python", default=None,
                   help="set the add-on's engine-Python preference (default: none set)")
    p.add_argument("--module", required=True, help="the extension's module, bl_ext.REPO.ID")
    p.add_argument("--cancel-at", type=float, default=0.25,
                   help="press Esc once this fraction of the frames is keyed")
    # 5000 particles on one thread slow the tracking to a few frames/s (the engine tracks the
    # sample at ~2 ms a frame with its defaults; with 2000 the 60 frames came in 4-5 s, keyed
    # a second's burst at a time, and Esc once landed after the last), so the keys are seen
    # streaming in and Esc lands while frames are still coming.
    p.add_argument("--particles", type=int, default=5000, help="set in the panel; 0 = default")
    p.add_argument("--threads", type=int, default=1, help="set in the panel; 0 = default")
    p.add_argument("--replay-frames", type=int, default=600,
                   help="frames of the long file keyed by Key Fit File (step 7)")
    return p.parse_args(argv)


ARGS = parse_args()
if not os.environ.get("HPSO_GUI_TAG"):
    raise SystemExit("driver.py: HPSO_GUI_TAG must be set (in_root.sh does)")
ARGS.out.mkdir(parents=True, exist_ok=True)
RESULT: dict = {"driver_ok": False, "blender": bpy.app.version_string, "steps": [], "notes": []}


def log(msg: str) -> None:
    print(f"gui-driver [{time.monotonic() - T0:7.2f}s] {msg}", flush=True)


def step(name: str, **data) -> None:
    RESULT["steps"].append({"step": name, "t": round(time.monotonic() - T0, 3), **data})
    log(f"{name} {json.dumps(data, default=str)[:300]}")
    save()  # so a crash of Blender still leaves what was seen up to here


def save() -> None:
    (ARGS.out / "result.json").write_text(json.dumps(RESULT, indent=1, default=str))


T0 = time.monotonic()
SHOTS: list[subprocess.Popen] = []


def screenshot(name: str, wait: bool = False) -> str:
    """Grab the whole X screen with ImageMagick: an X client of its own, outside Blender's GL
    (Blender's own screen.screenshot saves black images under Xvfb + llvmpipe).

    Beside it, ``NAME.crops`` names the status bar and the sidebar in X coordinates, for
    in_root.sh to read back with OCR, and what the add-on's properties said at that moment.
    ``wait`` blocks Blender until the grab is done, so the picture is of this very moment."""
    path = ARGS.out / f"{name}.png"
    win, area, _, ui = view3d()
    crops = {"statusbar": (win.width, 28, 0, win.height - 28)}
    if ui is not None and ui.width > 1:
        crops["sidebar"] = (ui.width, ui.height, ui.x, win.height - (ui.y + ui.height))
    (ARGS.out / f"{name}.crops").write_text(
        "".join(f"{k} {w}x{h}+{x}+{y}\n" for k, (w, h, x, y) in crops.items()))
    proc = subprocess.Popen(["import", "-window", "root", str(path)])
    if wait:
        proc.wait(timeout=60)
    SHOTS.append(proc)
    RESULT.setdefault("screenshots", []).append(str(path))
    RESULT.setdefault("screenshot_state", {})[name] = {
        "keys": len(keyed_frames(armature())) if any(
            o.type == "ARMATURE" for o in bpy.context.scene.objects) else 0,
        "settings": settings_snapshot(),
    }
    return str(path)


# ---------------------------------------------------------------- what Blender shows

def view3d():
    """The first 3D viewport: (window, area, main region, sidebar region)."""
    for win in bpy.context.window_manager.windows:
        for area in win.screen.areas:
            if area.type == "VIEW_3D":
                regions = {r.type: r for r in area.regions}
                return win, area, regions["WINDOW"], regions.get("UI")
    raise RuntimeError("no 3D viewport in any window")


def override():
    win, area, region, _ = view3d()
    return bpy.context.temp_override(window=win, screen=win.screen, area=area, region=region)


def fcurves(obj) -> list:
    """Legacy Action.fcurves (Blender 4.3) or the slotted-action channel bag (4.4+)."""
    ad = obj.animation_data
    if ad is None or ad.action is None:
        return []
    legacy = getattr(ad.action, "fcurves", None)
    if legacy is not None:
        return list(legacy)
    slot = getattr(ad, "action_slot", None)
    out = []
    for layer in getattr(ad.action, "layers", ()):
        for strip in layer.strips:
            bag = strip.channelbag(slot) if slot is not None else None
            if bag is not None:
                out.extend(bag.fcurves)
    return out


def keyed_frames(obj) -> list[int]:
    """Frames that carry a key on any of the armature's pose channels."""
    frames: set[int] = set()
    for fc in fcurves(obj):
        if fc.data_path.startswith("pose.bones"):
            frames.update(int(round(k.co[0])) for k in fc.keyframe_points)
    return sorted(frames)


def armature():
    arms = [o for o in bpy.context.scene.objects if o.type == "ARMATURE"]
    if len(arms) != 1:
        raise RuntimeError(f"expected one armature in the scene, found {[o.name for o in arms]}")
    return arms[0]


def settings_snapshot() -> dict:
    """Every plain property of Scene.hpso: the panel's progress/status fields among them."""
    hp = getattr(bpy.context.scene, "hpso", None)
    if hp is None:
        return {}
    out = {}
    for prop in hp.bl_rna.properties:
        if prop.identifier == "rna_type" or prop.type in {"POINTER", "COLLECTION"}:
            continue
        try:
            value = getattr(hp, prop.identifier)
        except Exception as exc:  # noqa: BLE001 - record, do not stop observing
            value = f"<{exc}>"
        if hasattr(value, "__len__") and not isinstance(value, str):
            value = list(value)
        out[prop.identifier] = value
    return out


def modal_running() -> list[str]:
    """Idnames of the modal operators Blender reports running (Window.modal_operators, 4.2+)."""
    names = []
    for win in bpy.context.window_manager.windows:
        for op in getattr(win, "modal_operators", ()):
            names.append(op.bl_idname)
    return names


RUN_TAG = os.environ.get("HPSO_GUI_TAG", "")


def engine_processes(command: str = "fit") -> list[dict]:
    """Live engine processes (python ... -m engine COMMAND ...) started from this Blender.

    /proc in the root is the host's, where other programs may run the engine too; ours carry the
    HPSO_GUI_TAG variable in_root.sh gave Blender (the add-on passes its environment on), which
    also finds an engine orphaned by a Blender that lost track of it."""
    found = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            raw = Path(f"/proc/{pid}/cmdline").read_bytes()
            stat = Path(f"/proc/{pid}/stat").read_text()
            env = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
        except OSError:
            continue
        if not RUN_TAG or f"HPSO_GUI_TAG={RUN_TAG}".encode() not in env:
            continue
        argv = [a.decode(errors="replace") for a in raw.split(b"\0") if a]
        if "engine" not in argv or command not in argv:
            continue
        state = stat.rsplit(")", 1)[1].split()[0]
        found.append({"pid": int(pid), "argv": argv, "state": state, "zombie": state == "Z"})
    return found


def op(name: str):
    """bpy.ops.hpso.<name>, failing with the list of what the add-on does register."""
    ops = bpy.ops.hpso
    if name not in dir(ops):
        raise RuntimeError(f"bpy.ops.hpso.{name} missing; the add-on registers {dir(ops)}")
    return getattr(ops, name)


def key_xdotool(*keys: str) -> dict:
    """A real key press through the X server: move the pointer over the viewport (focus follows
    the pointer without a window manager), then press."""
    win, area, _, _ = view3d()
    # X's y grows downwards, Blender's window coordinates upwards.
    x = area.x + area.width // 3
    y = win.height - (area.y + area.height // 2)
    cmds = [["xdotool", "mousemove", str(x), str(y)], ["xdotool", "key", *keys]]
    out = []
    for cmd in cmds:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=20)
        out.append({"cmd": cmd, "rc": r.returncode, "stderr": r.stderr.strip()})
    return {"xdotool": out}


# ---------------------------------------------------------------- the scripted session

def script():
    """A generator: each ``yield`` gives Blender back its event loop for that many seconds."""
    yield 1.0
    while not bpy.context.window_manager.windows:
        yield 0.5
    prefs = bpy.context.preferences
    step("start", module=ARGS.module, addons=sorted(a.module for a in prefs.addons))
    addon = prefs.addons.get(ARGS.module)
    if addon is None:
        raise RuntimeError(f"add-on {ARGS.module} not enabled after install-file -e")
    ap = addon.preferences
    py_props = [p.identifier for p in ap.bl_rna.properties
                if p.type == "STRING" and "python" in p.identifier.lower()]
    if len(py_props) != 1:
        raise RuntimeError(f"cannot tell the engine-Python preference among {py_props}")
    if ARGS.engine_python:
        setattr(ap, py_props[0], ARGS.engine_python)
    step("preference", prop=py_props[0], value=getattr(ap, py_props[0]),
         set_by_driver=bool(ARGS.engine_python))

    # Sidebar on the Mocap tab.  The tab list is built while drawing, so draw once first.
    win, area, region, _ = view3d()
    area.spaces.active.show_region_ui = True
    area.tag_redraw()
    yield 0.5
    _, _, _, ui = view3d()
    ui.active_panel_category = "Mocap"
    ui.tag_redraw()
    yield 0.5
    step("sidebar", category=view3d()[3].active_panel_category,
         panel_registered=hasattr(bpy.types, "HPSO_PT_main"))

    # Import the sample and add the armature, as the panel's buttons would.
    import_name = next((n for n in dir(bpy.ops.hpso) if n.startswith("import")), None)
    if import_name is None:
        raise RuntimeError(f"no import operator in bpy.ops.hpso: {dir(bpy.ops.hpso)}")
    with override():
        r = op(import_name)(filepath=str(ARGS.sample))
    step("import", operator=import_name, result=sorted(r),
         objects=[o.name for o in bpy.context.scene.objects],
         frame_range=[bpy.context.scene.frame_start, bpy.context.scene.frame_end])
    with override():
        r = op("add_armature")()
    arm = armature()
    step("add_armature", result=sorted(r), armature=arm.name,
         bones=[b.name for b in arm.data.bones])
    # As a user would: drop the startup cube (it hides the subject) and look at the subject from
    # the front (it faces -Y), framed on the cloud and the rig.
    cube = bpy.data.objects.get("Cube")
    if cube is not None:
        bpy.data.objects.remove(cube)
    for obj in bpy.context.scene.objects:
        obj.select_set(obj.type in {"ARMATURE", "MESH", "POINTCLOUD"})
    with override():
        bpy.ops.view3d.view_axis(type="FRONT")
        bpy.ops.view3d.view_selected()
    step("framed", selected=[o.name for o in bpy.context.selected_objects])
    if ARGS.particles:
        bpy.context.scene.hpso.particles = ARGS.particles  # AttributeError names a renamed field
    if ARGS.threads:
        bpy.context.scene.hpso.threads = ARGS.threads
    RESULT["settings_before_fit"] = settings_snapshot()
    yield 0.5
    screenshot("01_ready")

    # ---- Fit 1: the modal operator, cancelled with a real Esc a third of the way.
    total = bpy.context.scene.frame_end - bpy.context.scene.frame_start + 1
    samples = yield from run_fit("fit1", total, cancel_at=ARGS.cancel_at)
    RESULT["fit1"] = samples
    # After Esc: the operator must have ended, the engine gone, the keys kept.
    keys_at_end = len(keyed_frames(armature()))
    yield 2.0
    RESULT["after_cancel"] = {
        "keys_right_after": keys_at_end,
        "keys_2s_later": len(keyed_frames(armature())),
        "keyed_frames": keyed_frames(armature()),
        "engine_processes": engine_processes(),
        "modal_operators": modal_running(),
        "settings": settings_snapshot(),
    }
    step("after_cancel", **{k: v for k, v in RESULT["after_cancel"].items() if k != "settings"})
    screenshot("03_cancelled")

    # ---- Fit 2: from scratch to the end.  Clear the cancelled run's keys first (as a user
    # would, so that the growing key count shows fit 2 streaming too).
    armature().animation_data_clear()
    step("cleared_keys", keys=len(keyed_frames(armature())))
    samples = yield from run_fit("fit2", total, cancel_at=None)
    RESULT["fit2"] = samples
    yield 1.0
    screenshot("05_done")
    RESULT["after_fit2"] = {
        "engine_processes": engine_processes(),
        "modal_operators": modal_running(),
        "settings": settings_snapshot(),
    }
    RESULT["joints"] = evaluated_joints(armature())
    RESULT["frame_range"] = [bpy.context.scene.frame_start, bpy.context.scene.frame_end]

    # ---- Key Fit File of a long file: how fast the window keys a backlog while redrawing.
    RESULT["replay"] = yield from replay_long_file(ARGS.replay_frames)

    # ---- Calibrate Subject on the imported sample, as its button does.
    RESULT["calibrate"] = yield from run_calibrate()

    # A user deletes every key (the action stays assigned, now empty): the panel, which lists
    # the keyed frames' errors, must still draw.  check.py reads blender.log for tracebacks.
    action = armature().animation_data.action
    legacy = getattr(action, "fcurves", None)
    if legacy is not None:
        for fc in list(legacy):
            legacy.remove(fc)
    print("gui-driver: MARK all keys deleted", flush=True)
    for _ in range(3):
        view3d()[1].tag_redraw()
        yield 0.5
    step("keys_deleted", keys=len(keyed_frames(armature())))
    for p in SHOTS:
        p.wait(timeout=60)
    RESULT["screenshot_rc"] = [p.returncode for p in SHOTS]
    RESULT["driver_ok"] = True


def run_fit(tag: str, total: int, cancel_at: float | None):
    """Invoke Fit Sequence as the UI does and observe it tick by tick until it ends."""
    arm = armature()
    bpy.context.view_layer.objects.active = arm
    arm.select_set(True)
    with override():
        r = op("fit_sequence")("INVOKE_DEFAULT")
    t_start = time.monotonic()
    step(f"{tag}_invoked", result=sorted(r), modal=modal_running())
    samples: list[dict] = []
    esc_sent = None
    shots_at = (0.3, 0.65) if cancel_at is None else ()
    shots_done: set[int] = set()
    while True:
        t_yield = time.monotonic()
        yield TICK
        now = time.monotonic()
        keys = keyed_frames(armature())
        sample = {
            "t": round(now - t_start, 3),
            "gap": round(now - t_yield, 3),  # how long Blender took to come back to our timer
            "keys": len(keys),
            "modal": modal_running(),
            "engines": len([p for p in engine_processes() if not p.get("zombie")]),
            "settings": settings_snapshot(),
        }
        samples.append(sample)
        running = bool(sample["modal"]) or sample["engines"] > 0
        link_engine_output(tag)
        # Before a grab, one short wait: Blender draws at the end of the event loop's turn, so
        # a grab from this very timer would show the window as it was before the last keys.
        for k, frac in enumerate(shots_at):
            if k not in shots_done and running and len(keys) >= frac * total:
                yield 0.3
                screenshot(f"{'04' if tag == 'fit2' else '02'}{'abc'[k]}_{tag}_running", wait=True)
                shots_done.add(k)
        if cancel_at is not None and esc_sent is None and len(keys) >= max(1, cancel_at * total):
            if running:  # what the window shows the moment before Esc
                yield 0.3
                screenshot(f"02_{tag}_before_esc", wait=True)
            esc_sent = yield from press_esc(t_start)
            step(f"{tag}_esc", **{k: v for k, v in esc_sent.items() if k != "after"})
        if not running and len(samples) > 1:
            break
        if now - t_start > STEP_TIMEOUT:
            step(f"{tag}_timeout")
            break
    step(f"{tag}_ended", ticks=len(samples), keys=samples[-1]["keys"],
         seconds=samples[-1]["t"])
    return {"samples": samples, "esc": esc_sent, "total_frames": total}


def run_calibrate():
    """Invoke Calibrate Subject as the UI does, observe it tick by tick until it ends, and
    record the rig's bone lengths, the keys and the subject field before and after."""
    arm = armature()
    hp = bpy.context.scene.hpso

    def rig_state() -> dict:
        a = armature()
        return {"lengths": {b.name: round(b.length, 6) for b in a.data.bones},
                "keys": len(keyed_frames(a)), "subject_path": hp.subject_path}

    before = rig_state()
    bpy.context.view_layer.objects.active = arm
    with override():
        r = op("calibrate_subject")("INVOKE_DEFAULT")
    t_start = time.monotonic()
    step("calibrate_invoked", result=sorted(r), modal=modal_running())
    gaps, engines_seen, shot = [], 0, False
    while True:
        t_yield = time.monotonic()
        yield TICK
        now = time.monotonic()
        gaps.append(round(now - t_yield, 3))
        engines = len([p for p in engine_processes("calibrate") if not p.get("zombie")])
        engines_seen = max(engines_seen, engines)
        running = bool(modal_running()) or engines > 0
        if running and not shot and now - t_start > 3.0:
            yield 0.3
            screenshot("07a_calibrating", wait=True)
            shot = True
        if not running and len(gaps) > 1:
            break
        if now - t_start > STEP_TIMEOUT:
            step("calibrate_timeout")
            break
    seconds = round(time.monotonic() - t_start, 2)
    yield 1.0
    screenshot("07b_calibrated", wait=True)
    res = {"result": sorted(r), "seconds": seconds, "ticks": len(gaps),
           "max_gap": max(gaps, default=0.0), "engines_seen": engines_seen,
           "status": hp.status, "before": before, "after": rig_state(),
           "engine_processes": engine_processes("calibrate"), "modal_operators": modal_running()}
    step("calibrated", **{k: v for k, v in res.items() if k not in ("before", "after")})
    return res


def fit_ops_module():
    """The add-on's fit_ops module (bl_ext.<repo>.<id>.hpso_addon.ui.fit_ops)."""
    for name, mod in list(sys.modules.items()):
        if name.endswith("hpso_addon.ui.fit_ops"):
            return mod
    raise RuntimeError("the add-on's hpso_addon.ui.fit_ops is not loaded")


def press_esc(t_start: float):
    """A real Esc, then the key count every few ms until the operator has ended (and one
    second more): when did the last key land, by our clock and by the operator's."""
    keys_before = len(keyed_frames(armature()))
    t_press = time.monotonic()
    sent = key_xdotool("Escape")
    t_sent = time.monotonic()
    after = []
    ended_at = None
    while time.monotonic() - t_press < 30.0:
        yield 0.005
        now = time.monotonic()
        after.append((round(now - t_press, 4), len(keyed_frames(armature()))))
        if ended_at is None and not modal_running():
            ended_at = now
        if ended_at is not None and now - ended_at > 1.0:
            break
    session = fit_ops_module().ACTIVE.get("last")
    changes = [t for (t, k), (_, k0) in zip(after[1:], after) if k != k0]
    if after and after[0][1] != keys_before:
        changes.insert(0, after[0][0])
    op_clock = {}
    if session is not None and session.stopped_at is not None:
        op_clock = {
            "stopped_after_press": round(session.stopped_at - t_press, 4),
            "keyed_at_stop": session.keyed_at_stop,
            "last_key_after_press": (None if session.last_key_at is None
                                     else round(session.last_key_at - t_press, 4)),
            "keyed_when_ended": session.done,
            "unkeyed_in_file": len(session.unkeyed_frames()),
        }
    return {"t": round(t_press - t_start, 3), "keys": keys_before,
            "xdotool_seconds": round(t_sent - t_press, 4), **sent,
            "last_key_change_after_press": changes[-1] if changes else None,
            "operator": op_clock, "after": after}


def replay_long_file(n: int):
    """Key Fit File (modal, from the UI) of an ``n``-frame file made of fit 2's records
    (renumbered 1..n) onto the cleared armature: frames keyed per second in the window."""
    src = ARGS.out / "fit2_engine.jsonl"
    if not src.exists():
        step("replay_skipped", reason=f"{src.name} missing (fit 2 wrote nothing)")
        return None
    recs = [json.loads(ln) for ln in src.read_text().splitlines() if ln.strip()]
    header = next(r for r in recs if r.get("type") == "header")
    frames = [r for r in recs if r.get("type") == "frame"]
    out = []
    for i in range(n):
        rec = dict(frames[i % len(frames)], frame=i + 1, index=i)
        out.append(rec)
    path = ARGS.out / "replay.jsonl"
    lines = [dict(header, frames_total=n), *out,
             {"type": "end", "frames": n, "skipped": 0, "seconds": 0.0}]
    path.write_text("".join(json.dumps(r) + "\n" for r in lines))
    armature().animation_data_clear()
    yield 0.5
    t0 = time.monotonic()
    with override():
        r = op("key_jsonl")("INVOKE_DEFAULT", filepath=str(path))
    samples = []
    shot = False
    while time.monotonic() - t0 < STEP_TIMEOUT:
        t_yield = time.monotonic()
        yield TICK / 4
        now = time.monotonic()
        keys = len(keyed_frames(armature()))
        running = bool(modal_running())
        samples.append({"t": round(now - t0, 3), "gap": round(now - t_yield, 3), "keys": keys,
                        "running": running, "status": bpy.context.scene.hpso.status})
        if not shot and running and keys >= n // 2:
            screenshot("06_key_file_busy", wait=False)
            shot = True
        if not running:
            break
    session = fit_ops_module().ACTIVE.get("last")
    seconds = samples[-1]["t"] if samples else None
    keyed = len(keyed_frames(armature()))
    res = {"result": sorted(r), "frames": n, "keyed": keyed, "seconds": seconds,
           "frames_per_second": round(keyed / seconds, 1) if seconds else None,
           "key_seconds": round(session.key_seconds, 3) if session is not None else None,
           "status": bpy.context.scene.hpso.status, "samples": samples}
    step("replay", **{k: v for k, v in res.items() if k != "samples"})
    return res


LINKED: dict[str, str] = {}


def link_engine_output(tag: str) -> None:
    """Hard-link the running engine's --output JSONL into the results folder.

    The add-on deletes its temporary folder after a run; the link keeps the very file the engine
    wrote (same inode, so every line appended after linking is in it too), which check.py
    compares with the keyed armature."""
    if tag in LINKED:
        return
    for proc in engine_processes():
        argv = proc["argv"]
        if "--output" not in argv or proc.get("zombie"):
            continue
        path = Path(argv[argv.index("--output") + 1])
        if not path.is_absolute():
            path = Path(os.readlink(f"/proc/{proc['pid']}/cwd")) / path
        if path.exists():
            dest = ARGS.out / f"{tag}_engine.jsonl"
            dest.unlink(missing_ok=True)
            os.link(path, dest)
            LINKED[tag] = str(path)
            RESULT[f"{tag}_engine_argv"] = argv
            step(f"{tag}_linked_output", path=str(path), argv=argv)
            return


def evaluated_joints(arm) -> dict:
    """World-space joint positions per keyed frame, from the evaluated pose.

    Bones are named for their child joint, so joint J is bone J's tail; the trunk bone's head
    (the bone without a parent) is the root joint."""
    scene = bpy.context.scene
    out = {}
    frames = keyed_frames(arm)
    keep = scene.frame_current
    for f in frames:
        scene.frame_set(f)
        ev = arm.evaluated_get(bpy.context.evaluated_depsgraph_get())
        mw = ev.matrix_world
        joints = {}
        for pb in ev.pose.bones:
            joints[pb.name] = list(mw @ pb.tail)
            if pb.parent is None:
                joints["root"] = list(mw @ pb.head)
        out[str(f)] = joints
    scene.frame_set(keep)
    return out


GEN = script()


def tick():
    try:
        wait = next(GEN)
        return wait
    except StopIteration:
        pass
    except Exception:  # noqa: BLE001 - the traceback goes into result.json for check.py
        RESULT["error"] = traceback.format_exc()
        log(RESULT["error"])
    save()
    log("done; quitting Blender")
    bpy.app.timers.register(quit_blender, first_interval=0.5)
    return None


def quit_blender():
    for p in SHOTS:
        try:
            p.wait(timeout=30)
        except subprocess.TimeoutExpired:
            p.kill()
    with override():
        bpy.ops.wm.quit_blender()
    return None


bpy.app.timers.register(tick, first_interval=1.0)
