"""Calibrate Subject in Blender (the bpy module): the engine command it runs, and the rig
rebuilt with new lengths keeping its keys (hpso_addon.blender.calibrate)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("bpy", reason="the Blender tests need the bpy module (make setup installs it)")

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = r"""
import json, sys
sys.path.insert(0, sys.argv[1])
import bpy
import hpso_addon
from hpso_addon.blender import armature
from hpso_addon.blender import calibrate
from hpso_addon.core import commands, rig
hpso_addon.register()
assert hasattr(bpy.ops.hpso, "calibrate_subject")
ctx = bpy.context
obj = armature.build_armature(ctx, None)
ctx.scene.hpso.armature = obj
pb = obj.pose.bones["l_elbow"]
pb.rotation_euler = (0.3, 0.1, -0.5)
pb.keyframe_insert("rotation_euler", frame=3)
obj.pose.bones["clavicle"].location = (0.1, 0.0, 0.05)
obj.pose.bones["clavicle"].keyframe_insert("location", frame=3)
before = {b.name: b.length for b in obj.data.bones}
subject = json.load(open(sys.argv[2]))
status, summary, applied = calibrate.apply_result(ctx, sys.argv[2])
after = {b.name: b.length for b in obj.data.bones}
# A subject the calibration warns about is not applied: rig and subject field unchanged.
warned = dict(subject, lengths={n: 1.3 * v for n, v in subject["lengths"].items()},
              notes=["column: ...", "warning: the calibrated subject fits its own frames worse"])
open(sys.argv[2] + ".warned.json", "w").write(json.dumps(warned))
warned_status, warned_summary, warned_applied = calibrate.apply_result(
    ctx, sys.argv[2] + ".warned.json")
after_warned = {b.name: b.length for b in obj.data.bones}
pb.rotation_euler = (0.0, 0.0, 0.0)  # the keys must bring the values back
obj.pose.bones["clavicle"].location = (0.0, 0.0, 0.0)
ctx.scene.frame_set(4)
ctx.scene.frame_set(3)
fc = {("l_elbow.rotation_euler", k): pb.rotation_euler[k] for k in range(3)}
fc.update({("clavicle.location", k): obj.pose.bones["clavicle"].location[k] for k in range(3)})
heads = {b.name: list(obj.pose.bones[b.name].head) for b in obj.data.bones}
ctx.scene.hpso.cloud = None
try:  # no sequence imported: refused with a message (bpy raises it as RuntimeError)
    refused = str(bpy.ops.hpso.calibrate_subject())
except RuntimeError as exc:
    refused = str(exc)
cmd = commands.calibrate_command("/py", "in.npz", "out.json", viewpoint=(0, -2, 0.5),
                                  seed=3, threads=1)
# The command the operator itself runs, for a really imported sequence.
assert sorted(bpy.ops.hpso.import_cloud(filepath=sys.argv[3])) == ["FINISHED"]
op_cmd = calibrate.command(ctx, "out.json")
# The operator's launch: stdin is a pipe held open until release() closes it.  The child
# blocks reading stdin, so it only exits (with 7) once our end is closed.
import tempfile, time
log = tempfile.TemporaryFile(mode="w+")
child = calibrate.start_engine(
    [sys.executable, "-c", "import sys; sys.stdin.read(); sys.stderr.write('eof'); sys.exit(7)"],
    log)
time.sleep(0.5)
alive_while_held = child.poll() is None
calibrate.release(child)
t0 = time.monotonic()
code = child.wait(timeout=20)
released_after = time.monotonic() - t0
log.seek(0)
# stop_active (the add-on being disabled) ends a running one too.
calibrate.ACTIVE["proc"] = calibrate.start_engine(
    [sys.executable, "-c", "import time; time.sleep(60)"], log)
stopping = calibrate.ACTIVE["proc"]
calibrate.stop_active(grace=5.0)
print("RESULT" + json.dumps({"before": before, "after": after, "summary": summary,
      "status": status, "warned_status": warned_status,
      "applied": applied, "warned_summary": warned_summary, "warned_applied": warned_applied,
      "after_warned": after_warned,
      "keys": {f"{k[0]}[{k[1]}]": v for k, v in fc.items()}, "heads": heads,
      "stored": json.loads(obj[armature.SUBJECT_PROP]), "cmd": cmd, "op_cmd": op_cmd,
      "subject_path": ctx.scene.hpso.subject_path, "refused": refused,
      "alive_while_held": alive_while_held, "child_code": code, "child_log": log.read(),
      "released_after": released_after, "stopped_code": stopping.poll(),
      "active_after_stop": calibrate.ACTIVE["proc"] is not None}))
"""


def test_rebuild_keeps_keys_and_sets_lengths(tmp_path):
    from engine.fitting import model

    lengths = model.Subject().lengths * 0.9
    lengths[4] = lengths[7] = 0.25
    subject = {"lengths": dict(zip(model.sk.LIMBS, map(float, lengths))),
               "radii": model.Subject().to_json()["radii"]}
    path = tmp_path / "subject.json"
    path.write_text(json.dumps(subject))
    cloud = ROOT / "sample_scenes" / "tiny" / "cloud.npz"
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(ROOT), str(path), str(cloud)],
                          cwd=tmp_path,
                          capture_output=True, text=True, timeout=300)
    line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT")), None)
    assert line, proc.stdout[-2000:] + proc.stderr[-2000:]
    r = json.loads(line[len("RESULT"):])
    for n, v in subject["lengths"].items():
        assert abs(r["after"][n] - v) < 1e-5, (n, r["after"][n], v)
        assert abs(r["stored"]["lengths"][n] - v) < 1e-9
    assert abs(r["before"]["l_elbow"] - 0.30) < 1e-5
    # The keys are untouched: same channels, same values.
    assert r["keys"]["l_elbow.rotation_euler[0]"] == pytest.approx(0.3)
    assert r["keys"]["l_elbow.rotation_euler[2]"] == pytest.approx(-0.5)
    assert r["keys"]["clavicle.location[0]"] == pytest.approx(0.1)
    # Connected chain: the forearm's head sits on the new upper arm's tail.
    up, fore = r["heads"]["l_elbow"], r["heads"]["l_wrist"]
    assert sum((a - b) ** 2 for a, b in zip(up, fore)) ** 0.5 == pytest.approx(0.25, abs=1e-4)
    assert r["subject_path"] == str(path)
    assert "rebuilt, keys kept" in r["summary"] and r["applied"] is True
    assert r["warned_applied"] is False and r["after_warned"] == r["after"]
    assert r["warned_summary"].startswith("Calibration not applied: the calibrated subject "
                                          "fits its own frames worse"), r["warned_summary"]
    # The panel's status line stays short; the full message goes to the report (Info log).
    assert r["status"] == "Subject calibrated, rig rebuilt", r["status"]
    assert r["warned_status"].startswith("Calibration not applied") and "Info log" in \
        r["warned_status"]
    assert max(len(r["status"]), len(r["warned_status"])) <= 40  # a sidebar's width
    assert "Import a point-cloud sequence first" in r["refused"]
    assert r["cmd"] == ["/py", "-m", "engine", "calibrate", "in.npz", "--output", "out.json",
                        "--seed", "3", "--viewpoint=0.0,-2.0,0.5", "--threads", "1"]
    # The operator's own command watches its parent: --parent-watch, on the imported file.
    op = r["op_cmd"]
    assert op[1:4] == ["-m", "engine", "calibrate"] and op[-1] == "--parent-watch", op
    assert op[4] == str(cloud.resolve()) and op[op.index("--output") + 1] == "out.json"
    assert "--parent-watch" not in r["cmd"]  # only when asked for
    # start_engine holds the child's stdin open; release() closes it and the child ends.
    assert r["alive_while_held"], "the child saw end of file while Blender held the pipe"
    assert r["child_code"] == 7 and r["child_log"] == "eof", r
    assert r["released_after"] < 10
    assert r["stopped_code"] is not None and not r["active_after_stop"]
