"""The scene of a room take: floor and up, background, the person kept, legs cut.

Rooms are ray-cast here: a floor, two walls, a cabinet, a table, person-like columns, seen
by a tilted 320x240 camera with a known pose and depth noise.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from engine.io.depth import read_depth
from engine.io.depth_images import Intrinsics, back_project
from engine.scene import Floor, Scene, drop_legs, find_floor, find_scene, sensor_axes
from engine.scene.background import take_background
from engine.scene.floor import transform
from engine.scene.kernels import cluster_sums, foreground_points, voxel_labels
from tests.support import naive_scene

INTR = Intrinsics(320, 240, 285.7, 285.7, 160.0, 120.0, 0.001, 30.0)
RAYS = INTR.rays()


def camera_pose(height=1.4, pitch=20.0, roll=3.0, yaw=8.0) -> np.ndarray:
    """world_from_camera 4x4: camera at (0, 0, height), pitched down, rolled, yawed."""
    p, r, y = np.radians([pitch, roll, yaw])
    f = np.array([np.sin(y) * np.cos(p), np.cos(y) * np.cos(p), -np.sin(p)])
    right = np.array([np.cos(y), -np.sin(y), 0.0])
    down = np.cross(f, right)
    # roll about the forward axis
    right, down = (np.cos(r) * right + np.sin(r) * down, -np.sin(r) * right + np.cos(r) * down)
    m = np.eye(4)
    m[:3, :3] = np.stack([right, down, f], axis=1)  # columns: camera axes in the world
    m[:3, 3] = [0, 0, height]
    return m


class Room:
    """Axis-aligned world boxes and vertical cylinders on a floor with two walls."""

    def __init__(self, *, walls=True, cabinet=True, table=False):
        self.boxes = []
        if cabinet:
            self.boxes.append(((-1.3, 3.0, 0.0), (-0.7, 3.6, 1.2)))
        if table:
            self.boxes.append(((-0.6, 1.6, 0.70), (0.6, 2.2, 0.75)))
        self.walls = walls

    def render(self, pose: np.ndarray, people=(), noise=0.004, rng=None) -> np.ndarray:
        rng = rng or np.random.default_rng(0)
        r, o = pose[:3, :3], pose[:3, 3]
        d = RAYS.reshape(-1, 3) @ r.T  # world direction per pixel, t = camera depth
        t = np.full(len(d), np.inf)
        planes = [(2, 0.0)] + ([(1, 4.5), (0, -2.5)] if self.walls else [])
        for axis, value in planes:
            with np.errstate(divide="ignore", invalid="ignore"):
                tt = (value - o[axis]) / d[:, axis]
            t = np.where((tt > 0) & (tt < t), tt, t)
        for lo, hi in self.boxes:
            with np.errstate(divide="ignore", invalid="ignore"):
                a = (np.array(lo) - o) / d
                b = (np.array(hi) - o) / d
            tn = np.nanmax(np.minimum(a, b), axis=1)
            tf = np.nanmin(np.maximum(a, b), axis=1)
            hit = (tn <= tf) & (tn > 0)
            t = np.where(hit & (tn < t), tn, t)
        for cx, cy, rad, top in people:  # vertical cylinders standing on the floor
            px, py = o[0] - cx, o[1] - cy
            a = d[:, 0] ** 2 + d[:, 1] ** 2
            b = 2 * (px * d[:, 0] + py * d[:, 1])
            c = px * px + py * py - rad * rad
            disc = b * b - 4 * a * c
            with np.errstate(invalid="ignore"):
                tt = (-b - np.sqrt(disc)) / (2 * a)
            z = o[2] + tt * d[:, 2]
            hit = (disc > 0) & (tt > 0) & (z >= 0) & (z <= top)
            t = np.where(hit & (tt < t), tt, t)
        t[~np.isfinite(t) | (t > 8.0)] = 0.0
        t = np.where(t > 0, t + rng.normal(0, noise, len(t)), 0.0)
        return t.reshape(INTR.height, INTR.width).astype(np.float32)


class Take:
    """A DepthSequence-like take of rendered frames (``depth(i)``, ``rays``, ``read``)."""

    def __init__(self, depths):
        self.depths = list(depths)
        self.rays = RAYS
        self.intrinsics = INTR
        self.source = "synthetic"
        self.frames = np.arange(len(self.depths))

    def __len__(self):
        return len(self.depths)

    def depth(self, i):
        return self.depths[i]


POSE = camera_pose()
STILL = (0.2, 2.6, 0.2, 1.75)  # x, y, radius, height: a person 2.6 m ahead


def _take(room, people_per_frame, pose=POSE):
    rng = np.random.default_rng(1)
    return Take(room.render(pose, people, rng=rng) for people in people_per_frame)


def test_floor_and_up_found_within_a_degree_and_two_centimetres():
    for pose in (POSE, camera_pose(1.1, 35.0, -4.0, -12.0), camera_pose(2.0, 10.0, 0.0, 0.0)):
        room = Room(table=True)
        take = _take(room, [[STILL]] * 5, pose)
        pool = np.concatenate([back_project(d, RAYS) for d in take.depths])
        floor = find_floor(pool)
        assert floor.found
        true_up = pose[:3, :3].T @ np.array([0.0, 0.0, 1.0])  # world up in camera frame
        ang = np.degrees(np.arccos(np.clip(floor.plane.normal @ true_up, -1, 1)))
        assert ang < 1.0
        assert abs(floor.height - pose[2, 3]) < 0.02
        # the found world differs from the true one by a turn about Z only
        rel = floor.world_from_input @ np.linalg.inv(pose)
        assert np.allclose(rel[2, :3], [0, 0, 1], atol=0.02) and abs(rel[2, 3]) < 0.02
        # the camera looks along +Y: its forward axis has no X component in the world
        fwd = floor.world_from_input[:3, :3] @ np.array([0.0, 0.0, 1.0])
        assert abs(fwd[0]) < 1e-9 and fwd[1] > 0
        assert np.allclose(floor.viewpoint, [0, 0, floor.height])


def test_floor_seen_only_as_a_sliver_at_the_bottom_rows_is_found():
    pose = camera_pose(1.3, -5.0, 2.0, 5.0)  # level camera tipped up a little: 4 % floor
    take = _take(Room(), [[STILL]] * 2, pose)
    pool = np.concatenate([back_project(d, RAYS) for d in take.depths])
    floor = find_floor(pool)
    assert floor.found
    true_up = pose[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    assert np.degrees(np.arccos(np.clip(floor.plane.normal @ true_up, -1, 1))) < 1.0
    assert abs(floor.height - 1.3) < 0.02
    cut = find_scene(take).cut(depth=take.depths[0])
    assert cut.points is not None and cut.points[:, 2].min() > 0.04


def test_camera_facing_a_wall_reports_no_floor_and_uses_sensor_axes():
    pts = np.stack(np.meshgrid(np.linspace(-1, 1, 80), np.linspace(-1, 1, 80)), -1).reshape(-1, 2)
    wall = np.column_stack([pts, np.full(len(pts), 2.0)]).astype(np.float32)
    floor = find_floor(wall)
    assert not floor.found and "no floor" in floor.reason
    assert np.array_equal(floor.world_from_input, sensor_axes())
    assert np.allclose(transform(sensor_axes(), np.array([[0, -1.0, 2.0]])), [[0, 2, 1]])


def test_person_standing_still_the_whole_take_is_kept():
    room = Room()
    take = _take(room, [[STILL]] * 12)
    scene = find_scene(take)
    assert scene.floor.found
    for d in take.depths:
        cut = scene.cut(depth=d)
        assert cut.points is not None, cut.reason
        world_centre = np.linalg.inv(scene.world_from_input) @ np.append(cut.centre, 1)
        true_centre = POSE @ world_centre  # back to the true world
        assert np.hypot(true_centre[0] - STILL[0], true_centre[1] - STILL[1]) < 0.25
        # nearly all of the visible person is kept, and nothing else
        assert cut.kept > 1500
        assert cut.points[:, 2].max() < STILL[3] + 0.05
        assert cut.points[:, 2].min() > 0.04


def test_second_person_walking_past_is_not_kept():
    room = Room()
    frames = [[STILL, (-1.6 + 0.25 * k, 2.0, 0.2, 1.8)] for k in range(12)]
    take = _take(room, frames)
    scene = find_scene(take)
    prev = first = None
    kept = 0
    for d in take.depths:
        cut = scene.cut(depth=d, previous=prev)
        if cut.points is None:  # hidden behind the walker: lost, never swapped
            assert prev is not None and "lost" in cut.reason
            continue
        first = cut.centre if first is None else first
        assert np.linalg.norm(cut.centre[:2] - first[:2]) < 0.2
        prev, kept = cut.centre, kept + 1
    assert kept >= 9


def test_empty_room_gives_none_and_a_reason():
    room = Room(table=True)
    take = _take(room, [[]] * 6)
    scene = find_scene(take)
    for d in take.depths:
        cut = scene.cut(depth=d)
        assert cut.points is None and cut.kept == 0
        assert "nobody" in cut.reason


def test_empty_room_recording_removes_furniture_next_to_the_person():
    room = Room()
    touching = (-0.5, 3.3, 0.2, 1.7)  # beside the cabinet
    take = _take(room, [[touching]] * 4)
    empty = _take(room, [[]] * 4)
    plain = find_scene(take)
    with_room = find_scene(take, room=empty)
    d = take.depths[0]
    a = plain.foreground(depth=d)
    b = with_room.foreground(depth=d)
    assert len(b) < len(a)
    cut = with_room.cut(depth=d)
    assert cut.points is not None and cut.points[:, 2].max() < 1.75


def test_table_top_in_front_of_the_person_is_removed_and_legs_cut():
    room = Room(table=True)
    person = (0.0, 2.45, 0.2, 1.75)
    take = _take(room, [[person]] * 6)
    scene = find_scene(take)
    assert scene.background.tables
    cut = scene.cut(depth=take.depths[0])
    assert cut.points is not None, cut.reason
    z = cut.points[:, 2]
    # heights are true heights in the found world: no table-top point far from the person
    off_axis = np.hypot(*(cut.points[:, :2] - cut.centre[:2]).T) > 0.35
    assert not (off_axis & (np.abs(z - 0.75) < 0.03)).any()


def test_legs_are_cut_near_their_axis_and_hanging_arms_kept():
    take = _take(Room(), [[STILL]] * 3)
    cut = find_scene(take).cut(depth=take.depths[0])
    z = cut.points[:, 2]
    assert z.min() < 0.1  # legs down to the floor are in the cut
    top = np.percentile(z, 99.5)
    centre = np.median(cut.points[z < 0.3, :2], axis=0)
    # a hand hanging beside the hips: 0.35 m out from the legs' axis, below the cut
    hand = np.array([[centre[0] + 0.35, centre[1], 0.75]], np.float32)
    pts = np.vstack([cut.points, hand])
    upper = drop_legs(pts)
    near = np.hypot(*(upper[:, :2] - centre).T) < 0.15
    assert not (near & (upper[:, 2] < 0.55 * top - 1e-3)).any()  # the legs have gone
    assert (np.abs(upper - hand).sum(axis=1) < 1e-6).any()  # the hand stays
    assert 0.3 * len(z) < len(upper) < 0.8 * len(z)
    root = np.array([centre[0], centre[1], 1.0])
    above = drop_legs(pts, root=root)
    near = np.hypot(*(above[:, :2] - centre).T) < 0.15
    assert not (near & (above[:, 2] < 1.0 - 1e-3)).any()
    assert (np.abs(above - hand).sum(axis=1) < 1e-6).any()


def test_capture_volume_limits_the_search():
    room = Room()
    take = _take(room, [[STILL]] * 4)
    scene = find_scene(take, volume=(-5, -5, -1, 5, 0.5, 5))  # a box that excludes the person
    assert scene.cut(depth=take.depths[0]).points is None
    with pytest.raises(ValueError):
        find_scene(take, volume=(0, 0, 0, -1, 1, 1))


REAL = "/work/shared/mocap/depth"
ITOP = ("ITOP_train_000000000053.npy", "ITOP_train_000000009814.npy")  # 320x240, fx 285.71


def _real_itop(name):
    path = f"{REAL}/{name}"
    if not os.path.isfile(path):
        pytest.skip(f"real ITOP frame {path} not available (needs /work/shared/mocap/depth)")
    return read_depth(path).astype(np.float32)


def _pixels(scene, pts):
    """(u, v) image coordinates of world points."""
    inv = np.linalg.inv(scene.world_from_input)
    cam = pts @ inv[:3, :3].T + inv[:3, 3]
    return (cam[:, 0] / cam[:, 2] * INTR.fx + INTR.cx, cam[:, 1] / cam[:, 2] * INTR.fy + INTR.cy)


@pytest.mark.parametrize("name", ITOP)
@pytest.mark.parametrize("floor", [True, False])
def test_real_itop_frame_keeps_the_person_not_the_slab(name, floor):
    """One real frame is the whole take; the person stands mid-image at ~3 m, a slab at the
    left edge at ~2.5 m, the floor only a sliver at the bottom rows.  ``floor=False`` drops
    the floor found, to check the fallback that splits the person from what they stand on."""
    depth = _real_itop(name)
    scene = find_scene(Take([depth]))
    assert scene.floor.found and 1.0 < scene.floor.height < 1.5
    if not floor:
        none = Floor(False, sensor_axes(), reason="dropped")
        scene = Scene(none, take_background(depth, RAYS, none.world_from_input, False),
                      rays=RAYS)
    cut = scene.cut(depth=depth)
    assert cut.points is not None, cut.reason
    assert cut.kept > 3000
    u, v = _pixels(scene, cut.points.astype(np.float64))
    inside = (v >= 55) & (v <= 240) & (u >= 120) & (u <= 270)
    assert inside.mean() > 0.85  # an arm held out may leave the box
    assert (u < 70).mean() < 0.01  # the slab at the left edge is not kept


# ----------------------------------------------------------------------------- kernels
def test_voxel_labels_match_ndimage_label_exactly():
    rng = np.random.default_rng(3)
    for trial in range(6):
        blobs = [rng.normal(rng.uniform(-2, 2, 3), rng.uniform(0.02, 0.4), (400, 3))
                 for _ in range(rng.integers(1, 8))]
        pts = np.concatenate(blobs).astype(np.float32)
        lab, n = voxel_labels(pts, 0.05)
        ref, m = naive_scene.voxel_labels(pts, 0.05)
        assert n == m and np.array_equal(lab, ref), trial
        for got, want in zip(cluster_sums(lab, pts, n), naive_scene.cluster_sums(lab, pts, n)):
            assert np.array_equal(got, want), trial
    one = np.zeros((1, 3), np.float32)
    assert voxel_labels(one, 0.05)[1] == 1


@pytest.mark.parametrize("room", [False, True])
def test_foreground_kernel_matches_its_numpy_reference(room):
    rng = np.random.default_rng(4)
    depth = rng.uniform(0.3, 6.0, (INTR.height, INTR.width)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.1] = 0
    limit = np.where(rng.random(depth.shape) < 0.5, 4.0, np.inf).astype(np.float32) \
        if room else None
    m = camera_pose()
    wrays = (RAYS.reshape(-1, 3) @ m[:3, :3].T.astype(np.float32))
    t = m[:3, 3].astype(np.float32)
    normals = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])
    dots = np.stack([wrays @ nrm.astype(np.float32) for nrm in normals]) if room else \
        np.empty((0, len(wrays)), np.float32)
    offs = np.array([4.5, 2.0], np.float32)[:len(dots)]
    for band, volume in [(0.05, None), (None, None), (0.05, np.array([-1, 0.5, 0.1, 1, 4, 1.8]))]:
        args = (depth, limit, wrays, t, band, dots, offs, 0.05, volume)
        got, ref = foreground_points(*args), naive_scene.foreground_points(*args)
        assert got.dtype == np.float32 and len(got) > 100
        assert np.array_equal(got, ref)


def _column(x, z0, z1, n, rng, y=3.0, spread=0.0):
    """n points along a vertical line at (x, y) from z0 to z1, jittered by ``spread``."""
    return np.c_[x + rng.uniform(-spread, spread, n), np.full(n, y) + rng.normal(0, 0.003, n),
                 np.linspace(z0, z1, n)]


def test_an_arm_hanging_beside_the_hips_is_not_cut_as_a_leg():
    """A forearm 15 cm from the legs' axis, below the root, apart from the thigh: kept
    with no fit's arms given; the thigh, and a hand touching the thigh, are cut."""
    rng = np.random.default_rng(4)
    root = np.array([0.0, 3.0, 1.0], np.float32)
    lateral = np.array([1.0, 0.0, 0.0])
    forearm = _column(-0.15, 0.95, 0.75, 50, rng)
    thigh = _column(-0.02, 0.95, 0.6, 50, rng)
    pts = (np.r_[forearm, thigh] + rng.normal(0, 0.003, (100, 3))).astype(np.float32)
    kept = drop_legs(pts, root=root, lateral=lateral)
    assert len(kept) == 50 and np.allclose(kept[:, 0], -0.15, atol=0.02)
    touching = (np.r_[_column(-0.035, 0.95, 0.75, 50, rng), thigh]).astype(np.float32)
    assert len(drop_legs(touching, root=root, lateral=lateral)) == 0
    # well below the cut everything goes, apart or not
    shin_hand = _column(-0.2, 0.5, 0.4, 20, rng).astype(np.float32)
    assert len(drop_legs(np.r_[pts, shin_hand], root=root, lateral=lateral)) == 50


def test_a_leg_set_apart_is_cut_to_the_root():
    """Legs apart (or a stride): one thigh 20 cm from the axis through the root, outside
    its 10 cm core, reaches down to the floor; it goes up to the root like the other.  The
    forearm hanging apart from both stays."""
    rng = np.random.default_rng(5)
    root = np.array([0.0, 3.0, 1.0], np.float32)
    lateral = np.array([1.0, 0.0, 0.0])
    near = _column(0.0, 0.95, 0.05, 150, rng)
    apart = _column(0.2, 0.95, 0.05, 150, rng)
    forearm = _column(-0.25, 0.95, 0.75, 50, rng)
    pts = (np.r_[near, apart, forearm] + rng.normal(0, 0.002, (350, 3))).astype(np.float32)
    kept = drop_legs(pts, root=root, lateral=lateral)
    assert len(kept) == 50 and np.allclose(kept[:, 0], -0.25, atol=0.02)
    # the same without a fit (the first frame's rule), the legs' axis from their median
    trunk = _column(0.1, 1.6, 1.05, 80, rng, spread=0.15).astype(np.float32)
    first = drop_legs(np.r_[pts, trunk], floor_z=0.0)
    low = first[first[:, 2] < 0.9]
    assert len(low) > 0 and np.allclose(low[:, 0], -0.25, atol=0.02)


class _Clouds:
    """A world-frame sequence of clouds for ``PersonTake`` (its scene cut is ``_AsIs``)."""

    source, fps, kind = "clouds", 10.0, "file"

    def __init__(self, clouds):
        self.clouds = clouds
        self.frames = np.arange(len(clouds))

    def source_of(self, index):
        return f"clouds[{index}]"

    def read(self, index):
        from engine.io.sequence import Frame

        return Frame(index=index, number=index, points=self.clouds[index], notes=[])


class _AsIs:
    """A scene whose cut keeps every point: the person is the whole cloud."""

    viewpoint = np.zeros(3)

    def cut(self, *, points=None, depth=None, previous=None):
        from engine.scene.person import Cut

        pts = np.asarray(points, np.float32)
        return Cut(pts, None, len(pts), pts.mean(axis=0), len(pts))


def test_a_wrong_arm_along_a_thigh_does_not_keep_the_thigh():
    """The last fit put an arm down along the outside of the thigh while the real arms
    are raised: the next frame's cut still drops the whole thigh (a kept thigh would hold
    the wrong arm there), and keeps the raised arms."""
    from engine import skeleton as sk
    from engine.scene.take import PersonTake

    rng = np.random.default_rng(7)
    torso = np.c_[rng.uniform(-0.17, 0.17, 800), rng.normal(3.0, 0.01, 800),
                  rng.uniform(1.0, 1.45, 800)]
    arms = np.r_[np.c_[np.linspace(0.18, 0.6, 100), np.full(100, 3.0), np.linspace(1.4, 1.6, 100)],
                 np.c_[np.linspace(-0.18, -0.6, 100), np.full(100, 3.0), np.linspace(1.4, 1.6, 100)]]
    gx, gz = np.meshgrid(np.arange(0.015, 0.15, 0.01), np.arange(0.1, 1.0, 0.01))
    thigh = np.c_[gx.ravel(), np.full(gx.size, 3.0), gz.ravel()]  # a 1 cm grid
    thighs = np.r_[thigh, thigh * [-1, 1, 1]] + rng.normal(0, 0.002, (2 * len(thigh), 3))
    cloud = np.r_[torso, arms, thighs].astype(np.float32)
    take = PersonTake(_Clouds([cloud, cloud]), _AsIs())
    take.read(0)
    joints = np.tile([0.0, 3.0, 1.0], (len(sk.JOINTS), 1))
    for name, at in {"root": (0, 3, 1.0), "clavicle": (0, 3, 1.4), "neck_top": (0, 3, 1.46),
                     "head": (0, 3, 1.55), "l_shoulder": (0.18, 3, 1.4),
                     "r_shoulder": (-0.18, 3, 1.4), "l_elbow": (0.16, 3, 1.15),
                     "l_wrist": (0.14, 3, 0.9), "r_elbow": (-0.5, 3, 1.55),
                     "r_wrist": (-0.6, 3, 1.6)}.items():
        joints[sk.JOINTS.index(name)] = at
    take.observe_fit(joints)
    pts = take.read(1).points
    assert not (pts[:, 2] < 1.0 - 1e-3).any()  # nothing of the thighs is left
    assert (pts[:, 0] > 0.5).sum() > 20 and (pts[:, 0] < -0.5).sum() > 20


def test_the_first_cut_leaves_no_thigh_tops_below_the_root():
    """Without a fit, a person 1.7 m tall whose thighs reach the root at 1.0 m (0.59 of
    the height, as the report's takes): the thighs go up to the root, the trunk stays."""
    rng = np.random.default_rng(3)
    gx, gz = np.meshgrid(np.arange(-0.15, 0.151, 0.01), np.arange(0.1, 1.0, 0.01))
    thighs = np.c_[gx.ravel(), np.full(gx.size, 3.0), gz.ravel()]
    tx, tz = np.meshgrid(np.arange(-0.17, 0.171, 0.01), np.arange(1.0, 1.7, 0.01))
    trunk = np.c_[tx.ravel(), np.full(tx.size, 3.0), tz.ravel()]
    pts = (np.r_[thighs, trunk] + rng.normal(0, 0.002, (len(thighs) + len(trunk), 3)))
    kept = drop_legs(pts.astype(np.float32))
    assert not (kept[:, 2] < 0.99).any()  # nothing of the thighs is left
    assert (kept[:, 2] > 1.05).sum() > 0.9 * (trunk[:, 2] > 1.05).sum()
