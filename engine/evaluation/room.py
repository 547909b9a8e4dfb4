"""Room takes from BVH mocap, as a depth camera records them; and scoring in its frame.

``synth_room(bvh, DIR)`` renders the whole body (``body.surface`` plus legs and feet) in
a room (``room_scene``) seen by a tilted camera and writes, in the CAMERA frame (OpenCV:
x right, y down, z forward, the sensor at the origin):

* DIR/depth/NNNNNN.png: 16-bit depth in millimetres (0 = no return), NNNNNN the BVH
  frame number, and DIR/depth/intrinsics.json {width, height, fx, fy, cx, cy,
  depth_scale: 0.001, fps};
* DIR/labels/NNNNNN.png: 8-bit surface label per pixel (``room_scene.LABELS``);
* DIR/cloud.npz: the depth images back-projected (``engine.io.save_npz``, viewpoint 0);
* DIR/subject.json and DIR/truth.npz (as ``evaluate synth`` writes them; joints in the
  camera frame, plus ``frame`` = "camera" and ``world_from_camera`` 4x4);
* DIR/truth_world.npz: the same joints in the room's world (Z up, floor z = 0);
* DIR/cut/cloud.npz: the take cut to the person by hand: the upper-body pixels of the
  same images, in the world frame, with the camera position as the viewpoint.

``score_in_camera(fit, truth)`` maps a fit's joints back to the camera frame with the
inverse of its header's ``world_from_input`` and scores them with ``score``.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from .. import io
from .. import skeleton as sk
from ..errors import InputError
from ..fitting.frames import clamp
from ..io import bvh
from . import body, roles, score
from .body import Dimensions
from .roles import Posed
from .room_scene import LEGS, NONE, UPPER, Camera, Noise, Room, cast, layout, noisy
from .synth import sample_spacing

TOE_CLEARANCE = 0.02   # m: the toe joint above the sole


@dataclass
class RoomOptions:
    """Everything a room take needs besides the motion."""

    desk: bool = False
    seed: int = 0
    noise: Noise = field(default_factory=Noise)
    intrinsics: dict | None = None      # width, height, fx, fy, cx, cy (default ITOP)
    max_depth: float = 6.0              # m: farther surfaces give no return


def _toes(motion: bvh.Motion, rmap: roles.Roles, frames: np.ndarray,
          posed: Posed) -> dict[str, np.ndarray]:
    """side -> (F,3) world position of the foot's farthest descendant (the toes)."""
    pos = motion.world(frames)[0]
    out = {}
    for side, (_, _, foot) in rmap.legs.items():
        todo, desc = list(motion.joints[foot].children), []
        while todo:
            k = todo.pop()
            desc.append(k)
            todo += motion.joints[k].children
        if desc:
            d = [np.linalg.norm(pos[0, k] - pos[0, foot]) for k in desc]
            if max(d) * rmap.scale > 0.03:
                tip = pos[:, desc[int(np.argmax(d))]]
                out[side] = tip @ posed.transform[:3, :3].T + posed.transform[:3, 3]
    return out


def _raised(posed: Posed, toes: dict, dz: float) -> tuple[Posed, dict]:
    """``posed`` and ``toes`` moved up by ``dz`` (the floor to z = 0)."""
    up = np.array([0.0, 0.0, dz])
    mat = posed.transform.copy()
    mat[2, 3] += dz
    return (replace(posed, joints=posed.joints + up, spine=posed.spine + up,
                    legs={k: v + up for k, v in posed.legs.items()}, transform=mat),
            {k: v + up for k, v in toes.items()})


def legs_surface(posed: Posed, f: int, dim: Dimensions, spacing: float,
                 toes: dict) -> np.ndarray:
    """Dense samples (N,3) of frame ``f``'s thighs, shins and feet (empty if no legs)."""
    parts = []
    for side, chain in posed.legs.items():
        hip, knee, ankle = chain[f]
        parts.append(body.tube(hip, knee, (dim.thigh_radii[0],) * 2,
                               (dim.thigh_radii[1],) * 2, spacing))
        parts.append(body.tube(knee, ankle, (dim.shin_radii[0],) * 2,
                               (dim.shin_radii[1],) * 2, spacing))
        for p, r in ((knee, dim.thigh_radii[1]), (ankle, dim.shin_radii[1])):
            parts.append(body.sphere(p, r, spacing))
        if side in toes:
            toe = toes[side][f]
        else:
            fwd = np.cross(posed.lateral[f, 0], [0.0, 0.0, 1.0])
            toe = ankle + 0.15 * fwd / max(np.linalg.norm(fwd), 1e-9) - [0.0, 0.0, 0.06]
        along = toe - ankle
        length = float(np.linalg.norm(along))
        if length < 1e-6:
            continue
        along /= length
        up = np.array([0.0, 0.0, 1.0]) - along * along[2]
        up /= max(np.linalg.norm(up), 1e-9)
        axes = np.stack([np.cross(along, up), up, along])
        parts.append(body.ellipsoid(ankle + 0.55 * length * along - 0.02 * up, axes,
                                    (0.045, 0.035, 0.5 * length + 0.05), spacing))
    return np.vstack(parts) if parts else np.empty((0, 3))


def zbuffer(samples: np.ndarray, cam: Camera, near: float = 0.3) -> np.ndarray:
    """(H,W) camera z of the nearest of ``samples`` (N,3 world) per pixel, inf where none."""
    pc = cam.to_camera(samples)
    z = pc[:, 2]
    ok = z > near
    pc, z = pc[ok], z[ok]
    u = np.rint(cam.fx * pc[:, 0] / z + cam.cx).astype(np.int64)
    v = np.rint(cam.fy * pc[:, 1] / z + cam.cy).astype(np.int64)
    ok = (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
    image = np.full(cam.width * cam.height, np.inf)
    np.minimum.at(image, v[ok] * cam.width + u[ok], z[ok])
    return image.reshape(cam.height, cam.width)


def render_frame(posed: Posed, f: int, dims: Dimensions, spacing: float, toes: dict,
                 room: Room, room_image: tuple[np.ndarray, np.ndarray]) -> tuple:
    """Clean (H,W) camera z (inf = empty) and (H,W) labels of frame ``f``."""
    depth, label = room_image[0].copy(), room_image[1].copy()
    for lab, samples in ((UPPER, body.surface(posed, f, dims, spacing)),
                         (LEGS, legs_surface(posed, f, dims, spacing, toes))):
        if len(samples):
            img = zbuffer(samples, room.camera)
            nearer = img < depth
            depth[nearer], label[nearer] = img[nearer], lab
    return depth, label


def back_project(mm: np.ndarray, cam: Camera, mask: np.ndarray | None = None) -> np.ndarray:
    """Camera-frame points (N,3) float32 of the nonzero pixels of a millimetre image."""
    ok = mm > 0 if mask is None else (mm > 0) & mask
    v, u = np.nonzero(ok)
    z = mm[v, u].astype(np.float64) * 0.001
    return np.stack([(u - cam.cx) * z / cam.fx, (v - cam.cy) * z / cam.fy, z],
                    axis=1).astype(np.float32)


def _png(path: Path, image: np.ndarray) -> None:
    from PIL import Image

    Image.fromarray(image).save(path, compress_level=1)


def _read_png(path: Path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im)


def _save_truth(path: Path, joints: np.ndarray, posed: Posed, transform: np.ndarray,
                extra: dict) -> None:
    """The keys ``evaluate synth`` writes, with these joints and transform, plus ``extra``."""
    data = {"joints": joints.astype(np.float64), "frames": posed.frames.astype(np.int64),
            "names": np.array(sk.JOINTS, dtype=str), "fps": np.array(float(posed.fps)),
            "transform": transform}
    for k, v in extra.items():
        data[k] = np.array(v, dtype=str) if isinstance(v, str) else np.array(v)
    np.savez(path, **data)


def prepare(bvh_path: str | Path, frames=None, stride: int = 1,
            units: str | None = None) -> tuple:
    """(motion, roles, posed with the floor at z = 0, toes) of ``frames``: BVH frame numbers
    as an array, or the ``--frames`` grammar as text or parsed (clamped to the file)."""
    if stride < 1:
        raise InputError("--stride", f"{stride} must be at least 1")
    motion = bvh.load(bvh_path)
    rmap = roles.map_roles(motion, units)
    sel = (clamp(frames, motion.n_frames) if frames is None or isinstance(frames, (str, tuple))
           else np.asarray(frames, dtype=np.int64))
    posed = roles.pose(motion, rmap, sel[::stride])
    toes = _toes(motion, rmap, posed.frames, posed)
    if toes:
        floor = min(float(t[:, 2].min()) for t in toes.values()) - TOE_CLEARANCE
    elif posed.legs:
        floor = min(float(c[:, 2, 2].min()) for c in posed.legs.values()) - 0.08
    else:
        floor = float(posed.joints[:, 0, 2].min()) - 0.9     # no legs: hips 0.9 m up
    posed, toes = _raised(posed, toes, -floor)
    return motion, rmap, posed, toes  # posed.fps: the source rate (frame numbers/s)


def make_room(posed: Posed, toes: dict, opts: RoomOptions) -> Room:
    """The room and camera of a take (``room_scene.layout``)."""
    reach = [posed.joints.reshape(-1, 3)] + [c.reshape(-1, 3) for c in posed.legs.values()] \
        + list(toes.values())
    ji = [sk.JOINTS.index(n) for n in ("root", "clavicle")]
    core = [posed.joints[:, ji].reshape(-1, 3)] + reach[1:]
    head = float(posed.joints[:, sk.JOINTS.index("head")].max(axis=0)[2]) + 0.08
    return layout(np.vstack(reach), np.vstack(core), head, seed=opts.seed, desk=opts.desk,
                  intrinsics=opts.intrinsics)


def synth_room(bvh_path: str | Path, out: str | Path, *, frames=None, stride: int = 1,
               units: str | None = None, opts: RoomOptions | None = None) -> dict:
    """Write a room take of ``bvh_path`` into ``out`` (see the module docstring)."""
    opts = RoomOptions() if opts is None else opts
    motion, rmap, posed, toes = prepare(bvh_path, frames, stride, units)
    dims = body.dimensions(posed.joints)
    room = make_room(posed, toes, opts)
    cam = room.camera
    out = Path(out)
    for sub in ("depth", "labels", "cut"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    spacing = sample_spacing(posed, [cam.sensor()])
    still = cast(room, opts.max_depth)
    counts: list[int] = []
    names = [f"{int(n):06d}.png" for n in posed.frames]

    def clouds():
        for f, name in enumerate(names):
            depth, label = render_frame(posed, f, dims, spacing, toes, room, still)
            rng = np.random.default_rng([int(opts.seed), int(posed.frames[f]), 7002])
            depth = noisy(depth, opts.noise, rng)
            depth[depth > opts.max_depth] = np.inf
            mm = np.where(np.isfinite(depth), np.clip(np.rint(depth * 1000), 1, 65535), 0)
            mm = mm.astype(np.uint16)
            label[mm == 0] = NONE
            _png(out / "depth" / name, mm)
            _png(out / "labels" / name, label.astype(np.uint8))
            pts = back_project(mm, cam)
            counts.append(len(pts))
            yield pts

    io.save_npz(out / "cloud.npz", clouds(), frames=posed.frames, fps=posed.fps,
                viewpoints=np.zeros((1, 3)))

    def cut():
        for name in names:
            mm = _read_png(out / "depth" / name)
            keep = _read_png(out / "labels" / name) == UPPER
            yield back_project(mm, cam, keep) @ cam.rotation.astype(np.float32) \
                + cam.position.astype(np.float32)

    io.save_npz(out / "cut" / "cloud.npz", cut(), frames=posed.frames, fps=posed.fps,
                viewpoints=cam.position[None])
    (out / "depth" / "intrinsics.json").write_text(json.dumps(
        {**cam.intrinsics(), "depth_scale": 0.001, "fps": posed.fps}, indent=2) + "\n",
        encoding="utf-8")
    subject = {"lengths": roles.limb_lengths(posed.joints), "radii": dims.radii(),
               "source": f"measured from {Path(bvh_path).name} (evaluate synth --room)"}
    (out / "subject.json").write_text(json.dumps(subject, indent=2) + "\n", encoding="utf-8")
    w_from_c = cam.world_from_camera()
    c_from_w = np.linalg.inv(w_from_c)
    settings = {"room": room.layout, "noise": asdict(opts.noise), "seed": opts.seed,
                "desk": opts.desk, "stride": stride, "max_depth": opts.max_depth,
                "camera": cam.intrinsics()}
    common = {"source": str(bvh_path), "units": rmap.units, "scale": rmap.scale,
              "head_mode": rmap.head_mode, "roles": json.dumps(rmap.names),
              "settings": json.dumps(settings), "world_from_camera": w_from_c}
    _save_truth(out / "truth.npz", cam.to_camera(posed.joints), posed,
                c_from_w @ posed.transform, {**common, "frame": "camera"})
    _save_truth(out / "truth_world.npz", posed.joints, posed, posed.transform,
                {**common, "frame": "world"})
    return {"frames": len(names), "points_mean": float(np.mean(counts)), "fps": posed.fps,
            "camera_height": float(cam.position[2]), "pitch": room.layout["pitch"],
            "distance": room.layout["distance"], "units": rmap.units, "head": rmap.head_mode,
            "roles": rmap.names}


def world_from_input(header: dict | None, source: str) -> np.ndarray:
    """The fit header's 4x4 ``world_from_input`` (identity if absent), checked."""
    raw = (header or {}).get("world_from_input")
    if raw is None:
        return np.eye(4)
    try:
        mat = np.array(raw, dtype=np.float64)
    except (TypeError, ValueError):
        mat = np.zeros(0)
    if mat.shape != (4, 4) or not np.all(np.isfinite(mat)) or \
            abs(np.linalg.det(mat[:3, :3])) < 1e-9:
        raise InputError(source, "header 'world_from_input' is not an invertible 4x4 matrix")
    return mat


def score_in_camera(fit_path: str | Path, truth_path: str | Path,
                    out: str | Path | None = None) -> dict:
    """Score a fit of a room take in the truth's camera frame (``score.run`` otherwise)."""
    fit = score.load_fit(fit_path)
    inv = np.linalg.inv(world_from_input(fit.header, str(fit_path)))
    fit.joints = fit.joints @ inv[:3, :3].T + inv[:3, 3]
    sc = score.score(fit, score.load_truth(truth_path), str(fit_path))
    summ = sc.summary()
    summ.update(fit=str(fit_path), truth=str(truth_path), frame="camera")
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        score.write_csv(sc, out / "per_frame.csv")
        score.plot(sc, out / "errors.png", title=Path(fit_path).name)
        (out / "summary.json").write_text(json.dumps(summ, indent=2) + "\n", encoding="utf-8")
    return summ
