"""Batched keying (``keying.key_records``) and Esc while keying (in-process ``bpy``).

* The batch gives the very keys ``keyframe_insert`` gives (value, handles, interpolation,
  handle and key types, groups), also over frames keyed before, and the keyed F-curves
  evaluate to the records' parameters.
* Esc in the modal keying of a JSON Lines file: nothing is keyed after it, the frames keyed
  stay, the status says how many more are in the file, and Key Fit File adds exactly those.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

bpy = pytest.importorskip("bpy", reason="keying tests need the bpy module")

from engine import skeleton as sk  # noqa: E402
from tests.blender import blender_rigs as rigs  # noqa: E402

pytestmark = pytest.mark.blender

N = 60
PARAMS = rigs.motion(N, seed=11)


def records(params: np.ndarray, start: int = 1, cost0: float = 0.0) -> list[dict]:
    return rigs.fit_output(params, start, cost0)[1:-1]


def dump(arm) -> dict:
    from hpso_addon.blender import keying

    out = {}
    for fc in keying._fcurves(arm):
        out[(fc.data_path, fc.array_index)] = (fc.group.name if fc.group else None, [
            (tuple(k.co), tuple(k.handle_left), tuple(k.handle_right), k.interpolation,
             k.handle_left_type, k.handle_right_type, k.type) for k in fc.keyframe_points])
    return out


def test_batch_keys_equal_keyframe_insert_and_the_params(addon):
    from hpso_addon.blender import armature, keying

    ctx = bpy.context
    one = armature.build_armature(ctx, None, name="ByInsert")
    many = armature.build_armature(ctx, None, name="ByBatch")
    first, again = records(PARAMS), records(PARAMS[::-1][:20], start=21, cost0=5.0)
    for rec in first + again:  # frames 21..40 keyed twice: the second values win
        keying.key_record(one, rec)
    for i in range(0, N, 7):  # uneven batches, the first one creates the F-curves
        keying.key_records(many, first[i:i + 7])
    keying.key_records(many, again)
    a, b = dump(one), dump(many)
    assert set(a) == set(b) and len(a) == 25  # 21 rotation axes, 3 location, the cost
    for key in a:  # the same keys; a value keyframe_insert replaced may differ by a float32 ulp
        (group_a, keys_a), (group_b, keys_b) = a[key], b[key]
        assert group_a == group_b and len(keys_a) == len(keys_b) == N
        for ka, kb in zip(keys_a, keys_b):
            assert ka[3:] == kb[3:], key
            assert np.allclose(np.array(ka[:3]), np.array(kb[:3]), rtol=0, atol=1e-6), key
    want = {rec["frame"]: rec for rec in first}
    want.update({rec["frame"]: rec for rec in again})
    got = np.array([keying.params_at_frame(many, f) for f in sorted(want)])
    expect = np.array([want[f]["params"] for f in sorted(want)])
    is_angle = np.array([not n.endswith(("_tx", "_ty", "_tz")) for n in sk.DOF_NAMES])
    assert np.abs(got - expect)[:, is_angle].max() < 1e-4  # degrees (float32 keys)
    assert np.abs(got - expect)[:, ~is_angle].max() < 1e-6  # metres
    assert keying.keyed_costs(many) == [(f, pytest.approx(want[f]["cost"])) for f in sorted(want)]


class FakeEvent:
    def __init__(self, kind: str, value: str = "PRESS"):
        self.type, self.value = kind, value


class FakeOperator:
    def __init__(self):
        self.log: list[tuple[list[str], str]] = []

    def report(self, level, message):
        self.log.append((sorted(level), message))

    def _finish(self, context, session):
        from hpso_addon.ui import fit_ops

        return fit_ops._finish(self, context, session)


def test_esc_stops_keying_and_leaves_the_rest_in_the_file(addon, tmp_path, monkeypatch):
    from hpso_addon.blender import armature, fit, keying
    from hpso_addon.ui import fit_ops

    ctx = bpy.context
    path = tmp_path / "fit.jsonl"
    lines = rigs.fit_output(PARAMS)
    path.write_text("".join(json.dumps(r) + "\n" for r in lines), encoding="utf-8")
    arm = armature.build_armature(ctx, None)
    ctx.scene.hpso.armature = arm
    monkeypatch.setattr(fit_ops, "KEY_SECONDS", 0.0)  # one chunk of frames per tick
    monkeypatch.setattr(fit_ops, "KEY_SECONDS_MAX", 0.0)
    op = FakeOperator()
    session = fit.FitSession(arm, None, output_path=path, replay=True).start()
    fit_ops._begin(op, ctx, session, "keying")
    op.timer = ctx.window_manager.event_timer_add(0.1, window=None)
    assert session.run.wait(10)  # the whole file is read and queued: a backlog to key
    for _ in range(2):
        assert fit_ops._modal(op, ctx, FakeEvent("TIMER")) == {"PASS_THROUGH"}
    keyed = len(keying.keyed_costs(arm))
    assert keyed == 2 * fit.FitSession.KEY_CHUNK - 1 == session.done  # the header was one
    assert fit_ops._modal(op, ctx, FakeEvent("ESC")) == {"RUNNING_MODAL"}
    result = {"PASS_THROUGH"}
    for _ in range(50):  # ticks after Esc key nothing and end the operator
        result = fit_ops._modal(op, ctx, FakeEvent("TIMER"))
        if result != {"PASS_THROUGH"}:
            break
    assert result == {"CANCELLED"}
    assert [f for f, _ in keying.keyed_costs(arm)] == list(range(1, keyed + 1))
    status = ctx.scene.hpso.status
    assert status.startswith(f"stopped: {keyed} of {N} frames keyed; {N - keyed} more are in "
                             f"{path}: Key Fit File to add them"), status
    assert op.log == [(["WARNING"], status)] and fit_ops.ACTIVE["session"] is None
    assert path.exists()  # the user's file is never removed
    assert bpy.ops.hpso.key_jsonl(filepath=str(path)) == {"FINISHED"}
    assert [f for f, _ in keying.keyed_costs(arm)] == list(range(1, N + 1))
    got = np.array([keying.params_at_frame(arm, f) for f in range(1, N + 1)])
    assert np.abs(got - PARAMS).max() < 1e-4


def test_the_progress_says_what_the_engine_waits_for_after_its_frames(addon):
    """A fit without a subject file waits for its calibration after the last frame: the
    progress shows the engine's latest status instead of a frames/s that only falls."""
    from types import SimpleNamespace

    from hpso_addon.blender import fit

    session = object.__new__(fit.FitSession)
    session._keyed, session.total, session.last_cost = {0, 1, 2}, 3, 0.01
    session.run = SimpleNamespace(status=None, started_at=0.0)
    assert "frames/s" in session.progress_text()
    session.run.status = "calibrated: joint fit 1/2: cost 119.2, 30 steps; lengths (mm) 588 109"
    assert session.progress_text() == ("HPSO fit: 3/3 frames keyed; calibrated: joint fit "
                                       "1/2: cost 119.2, 30 steps  (Esc to stop)")
