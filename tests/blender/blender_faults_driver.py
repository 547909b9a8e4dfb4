"""Faults of a fit inside Blender (the ``bpy`` module), measured; ``test_addon_faults.py``
asserts.  The add-on is registered straight from the repository (its engine is this
repository's, with a warm numba cache), not installed from the zip: the install path is
``blender_driver.py``'s business.

    python tests/blender/blender_faults_driver.py --mode kill --cloud SEQ.npz --subject S.json \
        --work DIR --out RESULT.json
    python tests/blender/blender_faults_driver.py --mode hold --ranks 2 ...   # then kill it

``kill``: the engine SIGKILLed mid-fit (keys kept, the message, Resume Fit), Cancel pressed
twice, then Blender quits with a fit running (``--work/engine_tree.json`` lists the
engine's processes for the test to watch).  ``hold``: starts a fit, writes the engine's
processes and ``ready``, then waits to be killed from outside.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
import traceback
from pathlib import Path

import bpy
import psutil

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

import hpso_addon  # noqa: E402
from engine import wire  # noqa: E402
from hpso_addon.blender import armature, fit_settings, keying  # noqa: E402
from hpso_addon.ui import fit_ops as ops_fit  # noqa: E402
from tests.blender import blender_driver  # noqa: E402  (its panel recorder)

RESULT: dict = {"steps": []}
DEADLINE = time.monotonic() + 240


class FakeEvent:
    def __init__(self, kind: str):
        self.type = kind


class Operator(ops_fit._FitBase):
    """The fit operator's modal path without a window (``invoke`` needs a screen)."""

    def __init__(self):
        self.log: list[list] = []

    def report(self, level, message):
        self.log.append([sorted(level), message])


def start_modal(ctx) -> Operator:
    op = Operator()
    op.begin(ctx)
    op.timer = ctx.window_manager.event_timer_add(0.1, window=None)
    return op


def fit_on_new_rig(ctx, like, name: str, output: Path):
    """A fresh rig of ``like``'s subject, set as the fit's armature, and a fit started on
    it into ``output``: (the rig, the running operator)."""
    rig = armature.build_armature(ctx, armature.subject_of(like), name=name)
    s = ctx.scene.hpso
    s.armature = rig
    s.output_path = str(output)
    return rig, start_modal(ctx)


def tick_until(op: Operator, ctx, done: int | None = None) -> set:
    """Timer ticks until ``done`` frames are keyed (None: until the fit ends)."""
    result = {"PASS_THROUGH"}
    while time.monotonic() < DEADLINE:
        result = op.modal(ctx, FakeEvent("TIMER"))
        if "PASS_THROUGH" not in result or (done is not None and op.session.done >= done):
            return result
        time.sleep(0.02)
    raise TimeoutError("the fit did not get there in time")


def valid_frames(path: Path) -> list[int]:
    with open(path, encoding="utf-8") as fh:
        return [r["frame"] for r in wire.read(fh) if r["type"] == "frame"]


def keyed_frames(arm) -> list[int]:
    return [f for f, _ in keying.keyed_costs(arm)]


def engine_tree() -> list[dict]:
    return [{"pid": p.pid, "cmd": " ".join(p.cmdline()[:8])}
            for p in psutil.Process().children(recursive=True)
            if p.is_running() and p.status() != psutil.STATUS_ZOMBIE]


def setup(args) -> tuple:
    ctx = bpy.context
    hpso_addon.register()
    assert sorted(bpy.ops.hpso.import_cloud(filepath=args.cloud)) == ["FINISHED"]
    assert sorted(bpy.ops.hpso.add_armature(subject_path=args.subject)) == ["FINISHED"]
    s = ctx.scene.hpso
    s.particles, s.threads, s.ranks = args.particles, 1, args.ranks
    return ctx, s


def scenario_kill(args, work: Path) -> None:
    ctx, s = setup(args)
    arm = s.armature
    total = s.cloud["hpso_cloud_last"] - s.cloud["hpso_cloud_first"] + 1

    # -- 1. the engine SIGKILLed half way ---------------------------------------------------
    s.output_path = str(work / "fit.jsonl")
    op = start_modal(ctx)
    tick_until(op, ctx, done=3)
    pid = op.session.run.process.pid
    os.kill(pid, signal.SIGKILL)
    result = tick_until(op, ctx)
    keyed = keyed_frames(arm)
    before = {f: keying.params_at_frame(arm, f) for f in keyed}
    panel = blender_driver.draw_panels(ctx)
    RESULT["steps"].append("killed")
    RESULT.update(
        killed_result=sorted(result), killed_log=op.log, killed_status=s.status,
        killed_keyed=keyed, killed_written=valid_frames(work / "fit.jsonl"), total=total,
        killed_children=engine_tree(), resume_from=fit_settings.resume_from(ctx),
        resume_poll=bpy.ops.hpso.resume_fit.poll(), killed_panel_ops=panel["operators"],
        killed_panel_missing=panel["missing_operators"], active_after_kill=ops_fit.ACTIVE["session"],
    )

    # -- 2. Resume Fit: the frames after the last keyed one, warm-started from it -------------
    start = fit_settings.resume_from(ctx)
    res = bpy.ops.hpso.resume_fit()
    out = work / f"fit_from{start}.jsonl"
    with open(out, encoding="utf-8") as fh:
        recs = list(wire.read(fh))
    header = next(r for r in recs if r["type"] == "header")
    frames = [r for r in recs if r["type"] == "frame"]
    after = {f: keying.params_at_frame(arm, f) for f in before}
    RESULT["steps"].append("resumed")
    RESULT.update(
        resume_result=sorted(res), resume_frames=[r["frame"] for r in frames],
        resume_modes=sorted({r["mode"] for r in frames}), resume_first_mode=frames[0]["mode"],
        resume_init=header["settings"].get("init"),
        resume_init_left=os.path.exists(header["settings"].get("init") or ""),
        resume_header_frames=header["settings"].get("frames"),
        resume_first_cost=frames[0]["cost"],
        killed_costs=[r["cost"] for r in wire.load(str(work / "fit.jsonl"))[1]],
        keyed_after_resume=keyed_frames(arm),
        old_keys_max_change=max(abs(a - b) for f in before for a, b in zip(before[f], after[f])),
        resume_from_after=fit_settings.resume_from(ctx), resume_status=s.status,
        resume_panel_ops=blender_driver.draw_panels(ctx)["operators"],
        sequence_output_untouched=valid_frames(work / "fit.jsonl") == RESULT["killed_written"],
    )

    # -- 3. Cancel pressed twice (the button, then Esc, then the session again) -------------
    arm2, op = fit_on_new_rig(ctx, arm, "HPSO_Cancel", work / "cancel.jsonl")
    tick_until(op, ctx, done=2)
    pid = op.session.run.process.pid
    errors, polls, presses = [], [], []
    result = {"PASS_THROUGH"}
    # Cancel twice before the next timer tick, then Esc twice -- each only while the
    # operator is still modal (Blender stops sending it events once it returns CANCELLED).
    for press in ("button", "button", "esc", "esc"):
        polls.append(bpy.ops.hpso.cancel_fit.poll())
        if not ({"PASS_THROUGH", "RUNNING_MODAL"} & result):
            break
        try:
            if press == "button":
                bpy.ops.hpso.cancel_fit()
            else:
                result = op.modal(ctx, FakeEvent("ESC"))
            presses.append(press)
        except Exception as exc:  # noqa: BLE001 -- any exception is the failure measured
            errors.append(f"{press}: {type(exc).__name__}: {exc}")
    try:
        if {"PASS_THROUGH", "RUNNING_MODAL"} & result:
            result = tick_until(op, ctx)
        op.session.cancel()  # and twice more on the finished session
        op.session.cancel()
    except Exception as exc:  # noqa: BLE001
        errors.append(f"after: {type(exc).__name__}: {exc}")
    RESULT["steps"].append("cancel_twice")
    RESULT.update(
        cancel_errors=errors, cancel_result=sorted(result), cancel_log=op.log,
        cancel_keyed=keyed_frames(arm2), cancel_written=valid_frames(work / "cancel.jsonl"),
        cancel_pid_alive=psutil.pid_exists(pid) and psutil.Process(pid).status() != psutil.STATUS_ZOMBIE,
        cancel_children=engine_tree(), cancel_active=ops_fit.ACTIVE["session"] is None,
        cancel_poll_after=bpy.ops.hpso.cancel_fit.poll(), cancel_polls=polls, cancel_status=s.status,
        cancel_presses=presses,
    )

    # -- 4. Blender quits with a fit running (on a sequence too long to finish first) ------
    assert sorted(bpy.ops.hpso.import_cloud(filepath=args.long_cloud)) == ["FINISHED"]
    _, op = fit_on_new_rig(ctx, arm, "HPSO_Quit", work / "quit.jsonl")
    tick_until(op, ctx, done=1)
    (work / "engine_tree.json").write_text(json.dumps(engine_tree()))
    RESULT["steps"].append("quitting")


def scenario_hold(args, work: Path) -> None:
    args.cloud = args.long_cloud
    ctx, s = setup(args)
    s.output_path = str(work / "hold.jsonl")
    op = start_modal(ctx)
    tick_until(op, ctx, done=1)
    tree = engine_tree()
    (work / "engine_tree.json").write_text(json.dumps(tree))
    RESULT["steps"].append("holding")
    write_result(work / "result.json", ok=True)
    (work / "ready").write_text("1")
    while time.monotonic() < DEADLINE:  # the test kills us here; keep the fit alive
        op.modal(ctx, FakeEvent("TIMER"))
        time.sleep(0.1)


def write_result(path: Path, ok: bool) -> None:
    RESULT["ok"] = ok
    path.write_text(json.dumps(RESULT, indent=1, default=str))


def main() -> None:
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    ap = argparse.ArgumentParser()
    ap.add_argument("--mode", choices=("kill", "hold"), required=True)
    ap.add_argument("--cloud", required=True)
    ap.add_argument("--long-cloud", required=True, help="for the fits Blender leaves running")
    ap.add_argument("--subject", required=True)
    ap.add_argument("--work", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--particles", type=int, default=20)
    ap.add_argument("--ranks", type=int, default=1)
    args = ap.parse_args(argv)
    work, out = Path(args.work), Path(args.out)
    try:
        (scenario_kill if args.mode == "kill" else scenario_hold)(args, work)
        ok = True
    except Exception:  # noqa: BLE001 -- reported to the test, which fails on it
        RESULT["traceback"] = traceback.format_exc()
        ok = False
    write_result(out, ok)
    print(json.dumps({"ok": ok, "steps": RESULT["steps"]}), flush=True)
    if args.mode == "kill":
        # Blender's File > Quit with the fit still running (modal handler and engine alive).
        bpy.ops.wm.quit_blender()
        sys.exit(0)  # the bpy module may return from quit_blender; leave as Python does


if __name__ == "__main__":
    main()
