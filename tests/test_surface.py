"""The head's capsule ends at the head-top joint (skeleton.CAPPED_LIMBS): the cost's surface
stops there and no joint moves."""

from __future__ import annotations

import numpy as np
import pytest

from engine import skeleton as sk
from engine.fitting import cost, model
from tests.support.synthetic import VIEW

S = model.Subject()
HEAD = sk.LIMBS.index("head")


def test_only_the_head_is_shortened_and_no_joint_moves():
    lengths = model.surface_lengths(S)
    want = S.lengths.copy()
    want[HEAD] -= S.radii[HEAD]
    np.testing.assert_allclose(lengths, want)
    tiny = model.Subject(S.lengths.copy(), S.radii.copy())
    tiny.radii[HEAD] = 0.9 * tiny.lengths[HEAD]           # never shorter than a quarter
    assert model.surface_lengths(tiny)[HEAD] == pytest.approx(0.25 * tiny.lengths[HEAD])
    p = model.CANONICAL.copy()
    joints = model.forward_kinematics(p[None], S)[0]
    surface = model.Subject(lengths, S.radii.copy())
    moved = model.forward_kinematics(p[None], surface)[0] - joints
    assert np.abs(np.delete(moved, sk.JOINTS.index("head"), axis=0)).max() == 0.0


def test_cost_sees_the_dome_end_at_the_head_top():
    p = model.CANONICAL.copy()
    p[:3] = [0.0, 0.0, 0.9]
    joints = model.forward_kinematics(p[None], S)[0]
    neck, top = joints[sk.JOINTS.index("neck_top")], joints[sk.JOINTS.index("head")]
    r = S.radii[HEAD]
    axis = (top - neck) / np.linalg.norm(top - neck)          # upright at rest: +Z
    end = top - r * axis
    rng = np.random.default_rng(0)
    d = rng.normal(size=(400, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    dome = end + r * d[d @ axis > 0]                          # the cost's top dome
    # a round head on its bone (the default head is deeper than wide and forward of it)
    s = cost.CostSettings(model_weight=0.0, hands=False, head_aspect=1.0, head_forward=0.0)
    assert cost.evaluate(p, S, cost.prepare_frame(dome, VIEW[None]), s)[0] < 1e-6
    assert np.max((dome - neck) @ axis) <= np.linalg.norm(top - neck) + 1e-9
    # a point half a radius above the head-top joint is that far from the surface (the
    # capsule around the whole bone had it inside, half a radius under its dome)
    above = (top + 0.5 * r * axis)[None]
    assert cost.evaluate(p, S, cost.prepare_frame(above, VIEW[None]), s)[0] == \
        pytest.approx(0.5 * r, rel=1e-3)
