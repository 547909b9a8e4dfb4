"""File > Import > Depth Sequence, the capture volume and a fit of a depth take, in Blender
(the bpy module, in this process, the add-on registered), on a small rendered room take
(``python -m engine evaluate synth BVH --room``)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy", reason="the Blender tests need the bpy module")

pytestmark = pytest.mark.blender
ROOT = Path(__file__).resolve().parents[1]
BVH = Path("/work/shared/mocap/bandai_namco/dataset-1_bye_normal_001.bvh")


@pytest.fixture(scope="module")
def take(tmp_path_factory):
    if not BVH.is_file():
        pytest.skip(f"{BVH} is absent: the room take is rendered from it")
    out = tmp_path_factory.mktemp("room") / "take"
    subprocess.run([sys.executable, "-m", "engine", "evaluate", "synth", str(BVH), "--room",
                    "--frames", "0:6", "--out", str(out)], cwd=ROOT, check=True,
                   capture_output=True, timeout=300)
    return out


@pytest.fixture(scope="module")
def imported(take):
    import hpso_addon

    bpy.ops.wm.read_factory_settings(use_empty=True)
    hpso_addon.register()
    try:
        result = bpy.ops.hpso.import_depth(directory=str(take / "depth"), stride=2)
        assert result == {"FINISHED"}
        yield bpy.context.scene.hpso.cloud
    finally:
        hpso_addon.unregister()


def _scene_file(take) -> dict:
    return json.loads((take / "depth_scene.json").read_text())


def test_cloud_stands_on_the_floor_in_the_z_up_world(imported, take):
    from hpso_addon.blender import depth

    obj = imported
    assert obj[depth.DEPTH_PROP] == str((take / "depth").resolve())
    assert (bpy.context.scene.frame_start, bpy.context.scene.frame_end) == (0, 5)
    (room,) = depth.removed_objects(bpy.context.scene)
    pts = np.array([v.co[:] for v in room.data.vertices])
    assert len(pts) > 10000
    # the room's floor is the lowest large surface: at z = 0, nothing far below it
    assert abs(np.percentile(pts[:, 2], 2)) < 0.03
    assert pts[:, 2].min() > -0.1
    scene = _scene_file(take)
    np.testing.assert_allclose(np.reshape(obj[depth.WORLD_PROP], (4, 4)),
                               scene["world_from_input"], atol=1e-9)


def test_camera_at_the_sensor_looking_along_its_axis(imported, take):
    from hpso_addon.blender import depth

    scene = _scene_file(take)
    cams = [o for o in bpy.context.scene.objects if o.get(depth.CAMERA_PROP)]
    assert len(cams) == 1 and cams[0].type == "CAMERA"
    m = np.array(cams[0].matrix_world)
    w = np.array(scene["world_from_input"])
    np.testing.assert_allclose(m[:3, 3], scene["sensor_position"], atol=1e-5)
    np.testing.assert_allclose(-m[:3, 2], w[:3, 2], atol=1e-5)  # looks down its local -Z
    np.testing.assert_allclose(m[:3, 1], -w[:3, 1], atol=1e-5)  # +Y up = OpenCV's -y
    assert m[2, 3] == pytest.approx(scene["scene"]["sensor_height"], abs=1e-5)
    intr = scene["intrinsics"]
    assert cams[0].data.lens == pytest.approx(intr["fx"] * 36.0 / intr["width"], rel=1e-5)
    # no sensor cone left from the .npz: the camera is the sensor
    assert not [o for o in bpy.context.scene.objects if "hpso_sensor" in o]


def _points(obj) -> np.ndarray:
    return np.array([v.co[:] for v in obj.data.vertices]).reshape(-1, 3)


def test_person_and_removed_points_are_two_objects(imported, take):
    from hpso_addon.blender import depth

    person = imported
    (removed,) = depth.removed_objects(bpy.context.scene)
    assert removed.parent == person and removed[depth.DEPTH_PROP] == person[depth.DEPTH_PROP]
    kept, rest = _points(person), _points(removed)
    assert 100 < len(kept) < len(rest)
    # the person stands in the room, above the hips (the legs are cut); none of it removed
    assert kept[:, 2].min() > 0.4 and kept[:, 2].max() < 2.2
    gap = np.min(np.linalg.norm(rest[:, None, :] - kept[None, ::7, :], axis=2))
    assert gap > 1e-4
    frame = bpy.context.scene.frame_current
    full = _scene_file(take)["person_points"][frame - _scene_file(take)["first"]]
    assert depth.kept_points(person, frame) == full
    assert len(kept) < full  # the objects show every stride-th pixel; the fit gets them all


def test_show_removed_toggle_hides_the_removed_points(imported):
    from hpso_addon.blender import depth
    from hpso_addon.ui import panel

    s, scene = bpy.context.scene.hpso, bpy.context.scene
    (removed,) = depth.removed_objects(scene)
    assert s.show_removed and not removed.hide_viewport
    s.show_removed = False
    assert removed.hide_viewport and removed.hide_render
    assert not imported.hide_viewport
    scene.frame_set(3)  # hidden: not updated
    assert removed[cloud_shown()] != 3 and imported[cloud_shown()] == 3
    s.show_removed = True
    assert not removed.hide_viewport and removed[cloud_shown()] == 3
    assert len(removed.data.vertices) > len(imported.data.vertices)
    scene.frame_set(0)
    drawn = _draw(panel.HPSO_PT_main, bpy.context)
    assert ("prop", "show_removed") in drawn
    assert ("label", f"{depth.kept_points(imported, 0)} points kept (frame 0)") in drawn


def cloud_shown() -> str:
    from hpso_addon.blender import cloud

    return cloud.SHOWN_PROP


class _Layout:
    """Records what a panel's ``draw`` puts in its layout."""

    def __init__(self, log: list):
        self.log = log

    def _child(self, *args, **kwargs):
        return _Layout(self.log)

    row = column = box = _child

    def operator(self, idname, **kwargs):
        self.log.append(("operator", idname))

    def prop(self, data, name, **kwargs):
        assert name in data.bl_rna.properties, name
        self.log.append(("prop", name))

    def label(self, **kwargs):
        self.log.append(("label", kwargs.get("text", "")))


def _draw(cls, context) -> list:
    log: list = []
    cls.draw(type("FakePanel", (), {"layout": _Layout(log)})(), context)
    return log


def test_capture_volume_box_becomes_the_fits_volume(imported):
    from hpso_addon.blender import fit_settings

    assert bpy.ops.hpso.add_volume() == {"FINISHED"}
    s = bpy.context.scene.hpso
    box = s.volume
    assert box.empty_display_type == "CUBE"
    lo = np.array(box.location) - np.array(box.scale)
    assert lo[2] == pytest.approx(0.0)  # stands on the floor
    box.location, box.scale = (0.2, 3.0, 1.0), (0.8, 0.9, 1.0)
    bpy.context.view_layer.update()
    opts, _ = fit_settings.options(bpy.context)
    assert opts.volume == pytest.approx((-0.6, 2.1, 0.0, 1.0, 3.9, 2.0))
    (arg,) = [a for a in opts.argv() if a.startswith("--volume")]
    assert [float(v) for v in arg.removeprefix("--volume=").split(",")] == list(opts.volume)
    s.use_volume = False
    assert fit_settings.options(bpy.context)[0].volume is None
    s.use_volume = True


def test_fit_sequence_fits_the_depth_folder_and_shows_kept(imported):
    from hpso_addon.blender import keying

    s = bpy.context.scene.hpso
    assert bpy.ops.hpso.add_armature() == {"FINISHED"}
    s.particles, s.seed = 40, 0
    s.volume.location, s.volume.scale = (0.0, 3.0, 1.1), (1.5, 1.5, 1.1)
    bpy.context.view_layer.update()
    assert bpy.ops.hpso.fit_sequence() == {"FINISHED"}, s.status
    arm = s.armature
    assert len(keying.keyed_costs(arm)) == 6
    frame, kept = arm[keying.KEPT_PROP]
    assert frame == 5 and 500 < kept < 76800
    root_z = arm.pose.bones[0].matrix.translation.z
    assert root_z > 0.5  # fitted to the person standing on the floor, not to the room
