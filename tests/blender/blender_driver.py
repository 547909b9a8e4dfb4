"""Drive the installed extension inside Blender (the ``bpy`` module) and print JSON results.

Run by ``tests/test_addon_blender.py`` in a subprocess whose BLENDER_USER_* variables point
at a temporary folder, so the zip is installed exactly as a user installs it (they must be
set before ``bpy`` is imported, hence the separate process).  This script measures; the test
asserts.

    python tests/blender/blender_driver.py --zip dist/hpso_mocap-0.1.0.zip --cloud SEQ.npz \
        [--subject S.json] --work DIR --out RESULT.json [--particles N]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import traceback
from pathlib import Path

import bpy
import numpy as np
import psutil

RESULT: dict = {"steps": []}

# A Python where numba is not installed (the usual case for Blender's own Python): the
# import fails exactly as it would there.
NO_NUMBA = """#!{python}
import runpy, sys

class NoNumba:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] == "numba":
            raise ModuleNotFoundError("No module named 'numba'", name="numba")

sys.meta_path.insert(0, NoNumba())
if sys.argv[1] == "-c":
    exec(sys.argv[2])
else:
    sys.argv = sys.argv[2:]
    runpy.run_module("engine", run_name="__main__")
"""


def step(name: str, **data) -> None:
    RESULT["steps"].append(name)
    RESULT.update(data)


class RecordingLayout:
    """Stands in for ``UILayout``: records operators and checks every property drawn."""

    def __init__(self, log: dict):
        self.log = log

    def _child(self, *args, **kwargs):
        return RecordingLayout(self.log)

    row = column = box = split = grid_flow = column_flow = _child

    def operator(self, idname, **kwargs):
        self.log["operators"].append(idname)
        return RecordingLayout(self.log)

    def prop(self, data, name, **kwargs):
        if name not in data.bl_rna.properties:  # a typo in draw() would raise in Blender
            self.log["bad_props"].append(f"{type(data).__name__}.{name}")

    def label(self, **kwargs):
        self.log["labels"].append(kwargs.get("text", ""))

    def progress(self, **kwargs):
        self.log["progress"].append(kwargs.get("text", ""))

    def separator(self, **kwargs):
        pass


def draw_panels(context) -> dict:
    log = {"operators": [], "bad_props": [], "labels": [], "progress": [], "panels": []}
    for name in ("HPSO_PT_main", "HPSO_PT_subject", "HPSO_PT_fit", "HPSO_PT_export"):
        cls = getattr(bpy.types, name)
        fake = type("FakePanel", (), {"layout": RecordingLayout(log)})()
        cls.draw(fake, context)
        log["panels"].append(name)
    missing = []
    for idname in log["operators"]:
        module, op = idname.split(".")
        try:
            getattr(getattr(bpy.ops, module), op).get_rna_type()
        except (AttributeError, KeyError):
            missing.append(idname)
    log["missing_operators"] = missing
    return log


def joint_positions(arm) -> dict[str, np.ndarray]:
    """Armature-space joints of the evaluated pose (object at the origin, identity)."""
    ev = arm.evaluated_get(bpy.context.evaluated_depsgraph_get())
    mw = np.array(ev.matrix_world)
    out = {}
    for pb in ev.pose.bones:
        if pb.parent is None:
            out["root"] = (mw @ np.append(np.array(pb.head), 1.0))[:3]
        out[pb.name] = (mw @ np.append(np.array(pb.tail), 1.0))[:3]
    return out


def keyed_limit_violations(arm, pkg) -> list[str]:
    """Every keyed rotation value outside its dof's limits (float32 slack 1e-4 degrees)."""
    rig, keying = pkg.rig, pkg.keying
    specs = {s.name: s for s in rig.bone_specs(pkg.armature.subject_of(arm))}
    bad, checked = [], 0
    for fc in keying._fcurves(arm):
        if not fc.data_path.endswith(".rotation_euler"):
            continue
        bone = fc.data_path.split('"')[1]
        s = specs[bone]
        lo, hi = math.degrees(s.lo[fc.array_index]), math.degrees(s.hi[fc.array_index])
        if s.dof[fc.array_index] < 0:
            bad.append(f"{bone}[{fc.array_index}] keyed but locked")
        for kp in fc.keyframe_points:
            checked += 1
            v = math.degrees(kp.co[1])
            if not lo - 1e-4 <= v <= hi + 1e-4:
                bad.append(f"{bone}[{fc.array_index}] frame {kp.co[0]:.0f}: {v:.3f} not in {lo}..{hi}")
    RESULT["keys_checked"] = checked
    return bad


def engine_children() -> list[str]:
    return [" ".join(p.cmdline()[:6]) for p in psutil.Process().children(recursive=True)
            if p.is_running() and p.status() != psutil.STATUS_ZOMBIE]


class FakeEvent:
    def __init__(self, kind):
        self.type = kind


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--zip", required=True)
    ap.add_argument("--cloud", required=True)
    ap.add_argument("--subject")
    ap.add_argument("--work", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--particles", type=int, default=30)
    args = ap.parse_args()
    work = Path(args.work)
    ctx = bpy.context

    # -- install as a user does ------------------------------------------------------------
    res = bpy.ops.extensions.package_install_files(filepath=args.zip, repo="user_default",
                                                   enable_on_install=True)
    pkg_name = "bl_ext.user_default.hpso_mocap"
    enabled = pkg_name in ctx.preferences.addons
    step("install", install_result=sorted(res), enabled=enabled)
    import importlib
    import types

    pkg = types.SimpleNamespace(**{  # the add-on's modules by the short names used below
        short: importlib.import_module(f"{pkg_name}.hpso_addon.{path}")
        for short, path in (("armature", "blender.armature"), ("keying", "blender.keying"),
                            ("rig", "core.rig"), ("fit", "blender.fit"),
                            ("cloud_import", "blender.cloud"), ("ops_fit", "ui.fit_ops"),
                            ("engine_link", "core.engine_link"))})
    RESULT["engine_root"] = str(pkg.engine_link.ENGINE_ROOT)
    RESULT["prefs_found"] = ctx.preferences.addons[pkg_name].preferences is not None
    RESULT["panel_before"] = draw_panels(ctx)
    menus = {}
    for menu in ("TOPBAR_MT_file_import", "VIEW3D_MT_armature_add"):
        mlog = {"operators": [], "bad_props": [], "labels": [], "progress": []}
        fake = type("FakeMenu", (), {"layout": RecordingLayout(mlog)})()
        for fn in getattr(bpy.types, menu)._dyn_ui_initialize():
            if getattr(fn, "__module__", "").startswith(pkg_name):
                fn(fake, ctx)
        menus[menu] = mlog["operators"]
    RESULT["menus"] = menus
    prefs = ctx.preferences.addons[pkg_name].preferences
    check = bpy.ops.hpso.check_engine()  # numba imports in this venv's Python

    class FakePrefs:
        def __init__(self, log):
            self.layout = RecordingLayout(log)

        def __getattr__(self, name):
            return getattr(prefs, name)

    plog = {"operators": [], "bad_props": [], "labels": [], "progress": []}
    type(prefs).draw(FakePrefs(plog), ctx)
    step("prefs", check_result=sorted(check), prefs_operators=plog["operators"],
         prefs_bad_props=plog["bad_props"], prefs_labels=plog["labels"])

    # -- a folder of per-frame files, picked by one of its files ---------------------------
    folder = work / "frames"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for n in (7, 5, 6):
        np.savetxt(folder / f"take_{n:04d}.xyz", rng.normal(0, 0.2, (40 + n, 3)) + [0, 0, 1])
    res = bpy.ops.hpso.import_cloud(filepath=str(folder / "take_0005.xyz"), set_scene_range=True)
    fcloud = ctx.scene.hpso.cloud
    ctx.scene.frame_set(6)
    step("import_folder", folder_result=sorted(res),
         folder_range=[fcloud["hpso_cloud_first"], fcloud["hpso_cloud_last"]],
         folder_points_on_6=len(fcloud.data.vertices))
    bpy.data.objects.remove(fcloud)

    # -- import the cloud ------------------------------------------------------------------
    res = bpy.ops.hpso.import_cloud(filepath=args.cloud)
    s = ctx.scene.hpso
    cloud = s.cloud
    seq = pkg.cloud_import.CACHE.sequence(pkg.cloud_import.resolved_path(cloud))
    frames = list(seq.frames)
    shown = {}
    drawn = {}
    for f in frames:
        ctx.scene.frame_set(f)
        shown[f] = [len(cloud.data.vertices), len(seq.read(seq.index_of(f)))]
        # What the viewport draws: the Geometry Nodes output, a point cloud.
        geometry = cloud.evaluated_get(ctx.evaluated_depsgraph_get()).evaluated_geometry()
        drawn[f] = len(geometry.pointcloud.points) if geometry.pointcloud else 0
    step("import", import_result=sorted(res), frame_range=[ctx.scene.frame_start, ctx.scene.frame_end],
         fps=ctx.scene.render.fps / ctx.scene.render.fps_base, frames=frames,
         shown_points=shown, drawn_points=drawn, cache_len=len(pkg.cloud_import.CACHE),
         cache_capacity=pkg.cloud_import.CACHE.capacity,
         sensors=[o.name for o in bpy.data.objects if "hpso_sensor" in o])

    # -- the rig ---------------------------------------------------------------------------
    res = bpy.ops.hpso.add_armature(subject_path=args.subject or "")
    arm = s.armature
    con = arm.pose.bones["l_wrist"].constraints["HPSO limits"]
    pb = arm.pose.bones["l_wrist"]
    step("armature", armature_result=sorted(res), bones=[b.name for b in arm.data.bones],
         rotation_modes={b.name: b.rotation_mode for b in arm.pose.bones},
         locks={b.name: list(b.lock_rotation) for b in arm.pose.bones},
         elbow_limit_deg=[math.degrees(con.min_x), math.degrees(con.max_x)],
         elbow_ik_deg=[math.degrees(pb.ik_min_x), math.degrees(pb.ik_max_x), pb.use_ik_limit_x,
                       pb.lock_ik_y],
         constraint_space=con.owner_space,
         subject_prop=json.loads(arm["hpso_subject"]))

    # -- random in-limit poses: Blender's evaluated rig against the engine's FK -------------
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
    from engine.fitting import model  # numpy only; the engine's FK is the reference

    subj = model.Subject.from_mapping(pkg.armature.subject_of(arm))
    rng = np.random.default_rng(7)
    params = rng.uniform(model.LO, model.HI, size=(200, 24))
    params[:, :3] = rng.uniform(-2, 2, size=(200, 3))
    truth = model.forward_kinematics(params, subj)
    names = model.sk.JOINTS
    worst = {}
    for enforce in (False, True):
        pkg.armature.set_limits_enabled(arm, enforce)
        errs = []
        for p, j in zip(params, truth):
            pkg.keying.apply_params(arm, p.tolist())
            ctx.view_layer.update()
            pos = joint_positions(arm)
            errs.append(max(float(np.linalg.norm(pos[n] - j[k])) for k, n in enumerate(names)))
        worst[str(enforce)] = [max(errs), int(sum(e > 1e-3 for e in errs))]
    pkg.armature.set_limits_enabled(arm, False)
    step("random_poses", random_worst=worst)

    # -- fit the whole sequence (execute: the synchronous path, as under --background) ------
    s.particles = args.particles
    s.threads = 1
    s.output_path = str(work / "fit.jsonl")
    t0 = time.monotonic()
    res = bpy.ops.hpso.fit_sequence()
    fit_seconds = time.monotonic() - t0
    recs = [json.loads(line) for line in open(work / "fit.jsonl") if line.strip()]
    frame_recs = [r for r in recs if r["type"] == "frame"]
    errors = {}
    for rec in frame_recs:
        ctx.scene.frame_set(rec["frame"])
        pos = joint_positions(arm)
        errors[rec["frame"]] = max(float(np.linalg.norm(pos[j] - np.array(xyz)))
                                   for j, xyz in rec["joints"].items())
    step("fit", fit_result=sorted(res), fit_seconds=fit_seconds, n_frames=len(frame_recs),
         joint_error_max_m=errors, limit_violations=keyed_limit_violations(arm, pkg),
         costs_keyed=len(pkg.keying.keyed_costs(arm)), status=s.status,
         children_after_fit=engine_children())
    RESULT["panel_after"] = draw_panels(ctx)
    done_status = s.status  # a failure's message, as long as they come, then put back
    s.status = RESULT["long_status"] = (
        "failed after 3 frames: error: take/frame_0004.ply: malformed or truncated PLY: "
        "expected 1000 vertices, the file ends after 412")
    RESULT["panel_long_status"] = draw_panels(ctx)
    s.status = done_status
    default_on = sum(pb.constraints["HPSO limits"].enabled for pb in arm.pose.bones)
    s.enforce_limits = True  # the panel's "Limit Constraints" toggle
    toggled_on = sum(pb.constraints["HPSO limits"].enabled for pb in arm.pose.bones)
    s.enforce_limits = False
    step("limits_toggle", constraints_default_on=default_on, constraints_toggled_on=toggled_on,
         constraints_after_off=sum(pb.constraints["HPSO limits"].enabled for pb in arm.pose.bones))

    # -- fit current frame (warm start from the previous frame's keys) ----------------------
    target = frames[len(frames) // 2]
    ctx.scene.frame_set(target)
    # INVOKE as the panel button does; under --background (bpy.app.background) invoke runs
    # the fit synchronously because modal timers never fire there.
    res = bpy.ops.hpso.fit_current_frame("INVOKE_DEFAULT")
    one = [json.loads(line) for line in open(work / f"fit_frame{target}.jsonl") if line.strip()]
    seq_kept = sum(1 for line in open(work / "fit.jsonl") if '"type":"frame"' in line)
    header = next(r for r in one if r["type"] == "header")
    one_frames = [r for r in one if r["type"] == "frame"]
    ctx.scene.frame_set(target)
    pos = joint_positions(arm)
    step("fit_current", current_result=sorted(res), background=bpy.app.background, sequence_output_kept=seq_kept, current_frames=[r["frame"] for r in one_frames],
         current_modes=[r.get("mode") for r in one_frames],
         current_init=header.get("settings", {}).get("init"),
         current_init_left=os.path.exists(header.get("settings", {}).get("init") or ""),
         current_error_m=max(float(np.linalg.norm(pos[j] - np.array(xyz)))
                             for j, xyz in one_frames[0]["joints"].items()) if one_frames else None)

    # -- cancel half way through the modal path -------------------------------------------
    arm2 = pkg.armature.build_armature(ctx, pkg.armature.subject_of(arm), name="HPSO_Cancel")
    s.armature = arm2
    s.output_path = str(work / "cancel.jsonl")
    # Big enough that the engine cannot finish the short sequence between two polls
    # (tracking 500 particles on one thread: ~4 ms a frame): the cancel must land half way.
    s.particles = max(args.particles, 1000)
    log = []

    class FakeOperator(pkg.ops_fit._FitBase):
        def report(self, level, message):
            log.append((sorted(level), message))

    op = FakeOperator()
    op.begin(ctx)  # invoke() minus the window's modal handler, which needs a screen
    op.timer = ctx.window_manager.event_timer_add(0.1, window=None)
    pid = op.session.run.process.pid
    result = None
    deadline = time.monotonic() + 120
    want = max(2, len(frames) // 2)
    growth = []
    while time.monotonic() < deadline:
        result = op.modal(ctx, FakeEvent("TIMER"))
        if not growth or growth[-1] != op.session.done:
            growth.append(op.session.done)
        if "PASS_THROUGH" not in result or op.session.done >= want:
            break
        time.sleep(0.005)
    RESULT["panel_running"] = draw_panels(ctx)
    ops_seen = RESULT["panel_running"]["operators"]
    cancel_poll = bpy.ops.hpso.cancel_fit.poll()
    bpy.ops.hpso.cancel_fit()  # what the panel's Cancel button does; Esc does the same
    while "PASS_THROUGH" in (result or {"PASS_THROUGH"}) and time.monotonic() < deadline:
        result = op.modal(ctx, FakeEvent("TIMER"))
        time.sleep(0.02)
    keyed = [f for f, _ in pkg.keying.keyed_costs(arm2)]
    written = [json.loads(line)["frame"] for line in open(work / "cancel.jsonl")
               if line.strip().endswith("}") and '"type":"frame"' in line]
    step("cancel", cancel_result=sorted(result), cancel_done=op.session.done,
         cancel_keyed=keyed, cancel_written=written, cancel_pid_alive=psutil.pid_exists(pid)
         and psutil.Process(pid).status() != psutil.STATUS_ZOMBIE,
         cancel_log=log, cancel_poll=cancel_poll, cancel_growth=growth,
         cancel_total=op.session.total, cancel_status=s.status, running_status=RESULT["panel_running"]["progress"], running_ops=ops_seen,
         children_after_cancel=engine_children(), active_after=pkg.ops_fit.ACTIVE["session"] is None)

    # -- key a JSONL an earlier run wrote (replay) ------------------------------------------
    arm_replay = pkg.armature.build_armature(ctx, pkg.armature.subject_of(arm), name="HPSO_Replay")
    s.armature = arm_replay
    res = bpy.ops.hpso.key_jsonl(filepath=str(work / "fit.jsonl"))
    step("replay", replay_result=sorted(res),
         replay_keyed=[f for f, _ in pkg.keying.keyed_costs(arm_replay)])

    # -- an engine failure keeps its keys and reports the message -------------------------
    bad = work / "bad.npz"
    np.savez(bad, points=np.zeros((3, 3), np.float32), offsets=np.array([0, 5]))
    arm3 = pkg.armature.build_armature(ctx, None, name="HPSO_Fail")
    fail_message = None
    try:
        pkg.fit.run_fit(ctx, arm3, bad, particles=10)
    except pkg.fit.FitError as exc:
        fail_message = str(exc)
    # -- an engine Python without numba: a clear message and the one-line fix -------------
    fake = work / "python-without-numba"
    fake.write_text(NO_NUMBA.format(python=sys.executable))
    fake.chmod(0o755)
    nonumba_message = None
    try:
        pkg.fit.run_fit(ctx, arm3, args.cloud, particles=10, python=str(fake))
    except pkg.fit.FitError as exc:
        nonumba_message = str(exc)
    prefs.python_path = str(fake)
    try:
        op_result = bpy.ops.hpso.fit_sequence()
        op_report = None
    except RuntimeError as exc:  # bpy.ops raises what the operator reported as ERROR
        op_result, op_report = {"CANCELLED"}, str(exc)
    prefs_problem = sys.modules[pkg_name + ".hpso_addon.ui.preferences"].engine_check(str(fake))
    prefs.python_path = ""
    step("failure", fail_message=fail_message, nonumba_message=nonumba_message,
         nonumba_op_result=sorted(op_result), nonumba_op_report=op_report,
         nonumba_prefs_problem=prefs_problem)

    # -- save, reopen: the cloud still follows the timeline -------------------------------
    s.armature = arm
    blend = work / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    ctx = bpy.context
    cloud = ctx.scene.hpso.cloud
    reopened = {}
    for f in (frames[-1], frames[0], frames[len(frames) // 3]):
        ctx.scene.frame_set(f)
        reopened[f] = [len(cloud.data.vertices), shown[f][1]]
    step("reopen", reopened=reopened, blend_bytes=blend.stat().st_size,
         arm_keyed_after_reopen=len(pkg.keying.keyed_costs(ctx.scene.hpso.armature)))

    bpy.ops.preferences.addon_disable(module=pkg_name)
    step("disable", hpso_types_left=[n for n in dir(bpy.types) if n.startswith("HPSO_")],
         children_at_end=engine_children())


if __name__ == "__main__":
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    sys.argv = [sys.argv[0], *argv]
    out = None
    try:
        out = Path(argv[argv.index("--out") + 1])
        main()
        RESULT["ok"] = True
    except Exception:
        RESULT["ok"] = False
        RESULT["traceback"] = traceback.format_exc()
    if out is not None:
        out.write_text(json.dumps(RESULT, indent=1, default=str))
    print(json.dumps({"ok": RESULT.get("ok"), "steps": RESULT["steps"]}))
