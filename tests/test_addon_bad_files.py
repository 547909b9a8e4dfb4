"""Damaged fit files, a rig changed under a fit, and failing exports / retargets in Blender
(in-process ``bpy``): one ERROR naming the file and the problem, nothing keyed from a damaged
file, nothing already keyed or saved lost, and no session left running.

* Key Fit File checks the whole file first (``core.fit_file``) on both of its paths (the
  file browser's ``execute`` and the modal one a dropped path takes).
* A frame that cannot be keyed ends the session as its failure (the frames before it stay).
* The engine's earlier output survives a run that fails before writing its own.
"""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

bpy = pytest.importorskip("bpy", reason="the add-on tests need the bpy module")

from engine import skeleton as sk  # noqa: E402
from tests.blender import blender_rigs as rigs  # noqa: E402

pytestmark = pytest.mark.blender

N = 6
PARAMS = rigs.motion(N, seed=5)


@pytest.fixture
def rig(addon):
    from hpso_addon.blender import armature

    ctx = bpy.context
    arm = armature.build_armature(ctx, None)
    ctx.scene.hpso.armature = arm
    return arm


def write(path, records) -> str:
    path.write_text("".join(json.dumps(r) + "\n" for r in records), encoding="utf-8")
    return str(path)


def keyed(arm) -> list[int]:
    from hpso_addon.blender import keying

    return [f for f, _ in keying.keyed_costs(arm)]


def key_file(path: str) -> tuple[set[str] | None, str]:
    """Key Fit File as the file browser runs it (execute); (result, error text)."""
    try:
        return bpy.ops.hpso.key_jsonl(filepath=path), ""
    except RuntimeError as exc:  # an ERROR report
        return None, str(exc)


def _damaged(tmp_path) -> list[tuple[str, str]]:
    lines = rigs.fit_output(PARAMS)
    text = [json.dumps(r) for r in lines]
    out = []

    def case(name, body: str | bytes, says: str) -> None:
        path = tmp_path / name
        if isinstance(body, bytes):
            path.write_bytes(body)
        else:
            path.write_text(body, encoding="utf-8")
        out.append((str(path), says))

    case("version.jsonl", "\n".join([text[0].replace('"version": 1', '"version": 99'),
                                      *text[1:]]) + "\n", "protocol version 99")
    case("torn.jsonl", "\n".join([*text[:3], text[3][:40], *text[4:]]) + "\n", "line 4")
    case("empty.jsonl", "", "not the engine's header")
    case("headless.jsonl", "\n".join(text[1:]) + "\n", "not the engine's header")
    case("utf8.jsonl", ("\n".join(text) + "\n").encode() + b"\xff\xfe\n", "not UTF-8")
    short = dict(lines[2], params=lines[2]["params"][:20])
    case("short.jsonl", "\n".join([*text[:2], json.dumps(short), *text[3:]]) + "\n",
         "'params' must be 24 numbers; got 20")
    wild = dict(lines[2], params=[*lines[2]["params"][:14], 720.0, *lines[2]["params"][15:]])
    case("limits.jsonl", "\n".join([*text[:2], json.dumps(wild), *text[3:]]) + "\n",
         "l_shoulder_rx = 720 is outside its limits")
    far = dict(lines[2], frame=10**12)
    case("frame.jsonl", "\n".join([*text[:2], json.dumps(far), *text[3:]]) + "\n",
         "beyond Blender's")
    huge = dict(lines[2], cost=1e300)
    case("cost.jsonl", "\n".join([*text[:2], json.dumps(huge), *text[3:]]) + "\n",
         "does not fit a float32")
    out.append((str(tmp_path / "missing.jsonl"), "no such file"))
    out.append((str(tmp_path), "is a folder"))
    return out


def test_key_fit_file_refuses_a_damaged_file_whole(rig, tmp_path):
    from hpso_addon.ui import fit_ops

    for path, says in _damaged(tmp_path):
        result, error = key_file(path)
        assert result is None and says in error and "Traceback" not in error, (path, error)
        assert "\n" not in error.strip().removeprefix("Error: "), error
        assert keyed(rig) == [], path  # nothing keyed from it
        assert fit_ops.ACTIVE["session"] is None


def test_key_fit_file_modal_path_refuses_a_damaged_file(rig, tmp_path):
    from hpso_addon.ui import fit_ops

    class Op:  # what the operator's own _replay reads, without a window
        def __init__(self, path):
            self.filepath, self.log = path, []

        def report(self, level, message):
            self.log.append((sorted(level), message))

    for path, says in _damaged(tmp_path)[:4]:
        op = Op(path)
        assert fit_ops.HPSO_OT_key_jsonl._replay(op, bpy.context) is None
        log = op.log
        assert log and log[0][0] == ["ERROR"] and says in log[0][1], log
        assert keyed(rig) == []


def test_key_fit_file_counts_frames_and_warns_as_the_modal_path(rig, tmp_path):
    lines = rigs.fit_output(PARAMS)
    again = dict(lines[2], cost=0.5)  # frame 2 refitted: keyed once, counted once
    other = dict(lines[0], lengths={**lines[0]["lengths"], "clavicle": 0.62})
    path = write(tmp_path / "fit.jsonl", [other, *lines[1:-1], again, lines[-1]])
    result, error = key_file(path)
    assert result == {"FINISHED"}, error
    assert keyed(rig) == list(range(1, N + 1))
    assert bpy.context.scene.hpso.status == f"done: {N} frames"


def test_a_bone_removed_mid_session_ends_it_with_the_frames_kept(rig, tmp_path, monkeypatch):
    """The rig edited while its fit streams in: the session ends as failed (one line naming
    the bone), the frames keyed before stay, no session is left running."""
    from hpso_addon.blender import fit
    from hpso_addon.ui import fit_ops

    lines = rigs.fit_output(rigs.motion(40, seed=2))
    path = write(tmp_path / "fit.jsonl", lines)
    monkeypatch.setattr(fit.FitSession, "KEY_CHUNK", 4)

    def rename_after_first_chunk(rec):
        if rec["frame"] == 4:
            rig.pose.bones["l_elbow"].name = "elbow_renamed"

    session = fit.FitSession(rig, None, output_path=path, replay=True,
                             on_record=rename_after_first_chunk).start()
    log = []

    class Op:
        def report(self, level, message):
            log.append((sorted(level), message))

        def _finish(self, context, s):
            return fit_ops._finish(self, context, s)

    assert fit_ops._run_sync(Op(), bpy.context, session) == {"CANCELLED"}
    assert fit_ops.ACTIVE["session"] is None
    # the chunk being keyed when the bone went (frames 4-7) is in; nothing after it
    assert keyed(rig) == list(range(1, 8)) and session.done == 7
    assert len(log) == 1 and log[0][0] == ["ERROR"], log
    assert "'l_elbow'" in log[0][1] and "renamed or deleted" in log[0][1], log
    assert "7 frames kept" in log[0][1] and not log[0][1].startswith("Engine"), log


def test_a_failing_engine_keeps_the_earlier_output(tmp_path):
    from hpso_addon.core import client

    out = tmp_path / "fit.jsonl"
    out.write_text("an earlier run's records\n", encoding="utf-8")
    refuse = [sys.executable, "-c", "import sys; sys.stderr.write('bad option\\n'); sys.exit(2)"]
    run = client.EngineRun(refuse, out).start()
    assert run.wait(30)
    assert out.read_text(encoding="utf-8") == "an earlier run's records\n"
    assert not run.previous_path.exists()
    writes = [sys.executable, "-c",
              f"open({str(out)!r}, 'w').write('new\\n')"]
    run = client.EngineRun(writes, out).start()
    assert run.wait(30)
    assert out.read_text(encoding="utf-8") == "new\n" and not run.previous_path.exists()


def test_export_to_a_folder_or_without_animation_says_so(rig, tmp_path):
    from hpso_addon.blender import export

    folder = tmp_path / "take.bvh"
    folder.mkdir()
    with pytest.raises(export.ExportError, match="is a folder"):
        export.export_bvh(bpy.context, rig, folder)
    said = []
    export.export_bvh(bpy.context, rig, tmp_path / "rest.bvh",
                      report=lambda level, message: said.append((sorted(level), message)))
    assert (["WARNING"], f"{rig.name} has no keyed animation: the file holds its rest "
            "pose only") in said


def test_retarget_keeps_the_targets_own_action(addon):
    from hpso_addon.blender import retarget

    ctx = bpy.context
    src = rigs.hpso_rig(ctx, rigs.motion(4))
    tgt = rigs.mixamo_rig(ctx)
    own = bpy.data.actions.new("UserWalk")
    tgt.animation_data_create().action = own
    tgt.scale = (0.0, 1.0, 1.0)
    ctx.view_layer.update()
    with pytest.raises(retarget.RetargetError, match="zero scale"):
        retarget.retarget(ctx, src, tgt, "mixamo")
    assert tgt.animation_data.action == own  # refused before touching it
    tgt.scale = (1.0, 1.0, 1.0)
    ctx.view_layer.update()
    said = []
    retarget.retarget(ctx, src, tgt, "mixamo",
                      report=lambda level, message: said.append(message))
    assert tgt.animation_data.action != own and own.use_fake_user
    assert "'UserWalk' is kept" in said[-1]


def test_frame_problem_accepts_what_the_engine_writes():
    from hpso_addon.core import fit_file

    lo, hi = sk.limits()
    for params in (lo, hi, list(np.clip(PARAMS[0], lo, hi))):
        rec = {"frame": 3, "params": [float(v) for v in params], "cost": 0.01}
        assert fit_file.frame_problem(rec) is None


def test_a_take_imports_whatever_frame_the_playhead_is_on(addon, tmp_path):
    """The frame shown on import may be empty (the fit skips it); only a one-frame input
    whose frame is bad is refused, with nothing half-imported left."""
    from hpso_addon.blender import cloud

    rng = np.random.default_rng(0)
    frames = [rng.normal(0, 0.3, (50, 3)).astype(np.float32) for _ in range(3)]
    frames[1] = np.empty((0, 3), np.float32)
    path = tmp_path / "take.npz"
    np.savez(path, points=np.concatenate(frames),
             offsets=np.cumsum([0] + [len(f) for f in frames]), frames=np.arange(3))
    bpy.context.scene.frame_current = 1
    said = []
    obj = cloud.load(bpy.context, str(path), report=lambda level, m: said.append((level, m)))
    assert obj["hpso_cloud_count"] == 3 and len(obj.data.vertices) == 0
    assert said and "WARNING" in said[0][0] and "frame 1: no points" in said[0][1], said
    single = tmp_path / "one.npy"
    np.save(single, np.full((30, 3), np.nan, np.float32))
    before = set(bpy.data.objects)
    with pytest.raises(Exception, match="non-finite"):
        cloud.load(bpy.context, str(single))
    assert set(bpy.data.objects) == before


def test_a_scene_range_that_misses_the_take_is_refused_and_an_overhang_noted(rig, tmp_path):
    """Scene Range Only used to key fewer frames than the range without a word (or none)."""
    from hpso_addon.blender import cloud, fit_settings

    rng = np.random.default_rng(1)
    frames = [rng.normal(0, 0.3, (50, 3)).astype(np.float32) for _ in range(3)]
    path = tmp_path / "take.npz"
    np.savez(path, points=np.concatenate(frames),
             offsets=np.cumsum([0] + [len(f) for f in frames]), frames=np.arange(10, 13))
    scene = bpy.context.scene
    scene.hpso.cloud = cloud.load(bpy.context, str(path))
    scene.hpso.use_scene_range = True
    scene.frame_start, scene.frame_end = 11, 12
    assert fit_settings.scene_range_note(bpy.context) is None
    scene.frame_start, scene.frame_end = 1, 250
    level, note = fit_settings.scene_range_note(bpy.context)
    assert level == "WARNING" and "frames 10-12" in note and "fitting frames 10-12" in note
    scene.frame_start, scene.frame_end = 20, 30
    with pytest.raises(RuntimeError, match="scene range 20-30 holds none of the take"):
        bpy.ops.hpso.fit_sequence()
    scene.hpso.use_scene_range = False
    assert fit_settings.scene_range_note(bpy.context) is None
