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
    pts = np.array([v.co[:] for v in obj.data.vertices])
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
