"""Evaluation takes: a BVH file rendered as the engine's input with its ground truth.

``synth_bvh`` writes DIR/cloud.npz (engine input), DIR/subject.json (limb lengths
measured from the mapped joints, radii of the synthetic body) and DIR/truth.npz
(``save_truth``: joints (F,10,3) m, frame numbers, names, the BVH->world transform).
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np

from .. import io
from .. import skeleton as sk
from ..errors import InputError
from ..fitting.frames import FrameRange, clamp
from ..io import bvh
from . import body, roles, synth

CLEARANCE = 1.0   # metres between the sensor and the subject's nearest approach
MAX_DISTANCE = 20.0  # metres: farther, the subject is a few pixels of a 320x240 sensor


def synth_bvh(bvh_path: str | Path, out: str | Path, *, frames: str | FrameRange | None = None,
              stride: int = 1, sensors: int = 1, faults=None, seed: int = 0,
              points: int = 1000, legs: bool = False, units: str | None = None,
              distance: float = 2.0) -> dict:
    """Make ``out``/{cloud.npz, subject.json, truth.npz} from one BVH file; ``frames``
    selects BVH frames (0-based) by the ``--frames`` grammar, text or parsed."""
    motion = bvh.load(bvh_path)
    rmap = roles.map_roles(motion, units)
    if stride < 1:
        raise InputError("--stride", f"{stride} must be at least 1")
    sel = clamp(frames, motion.n_frames)[::stride]
    posed = roles.pose(motion, rmap, sel)
    dims = body.dimensions(posed.joints)
    # A subject who walks towards the sensor must not walk into it: keep the nearest
    # approach at least CLEARANCE in front of the sensor (the sensor steps back).
    nearest = float(posed.joints[..., 1].min())
    distance = max(distance, CLEARANCE - nearest)
    opts = synth.Options(synth.default_sensors(sensors, distance=distance),
                         synth.Faults() if faults is None else faults, seed, points, legs)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    fps = motion.fps  # frame numbers per second: a stride keeps the source numbers
    counts: list[int] = []

    def clouds():
        for c in synth.synthesise(posed, dims, opts):
            counts.append(len(c))
            yield c

    io.save_npz(out / "cloud.npz", clouds(), frames=posed.frames, fps=fps,
                viewpoints=np.array([s.position for s in opts.sensors]))
    subject = {"lengths": roles.limb_lengths(posed.joints), "radii": dims.radii(),
               "source": f"measured from {Path(bvh_path).name} (evaluate synth)"}
    (out / "subject.json").write_text(json.dumps(subject, indent=2) + "\n", encoding="utf-8")
    save_truth(out / "truth.npz", posed, source=str(bvh_path), extra={
        "units": rmap.units, "scale": rmap.scale, "head_mode": rmap.head_mode,
        "roles": json.dumps(rmap.names), "settings": json.dumps(_settings(opts, stride)),
    })
    return {"frames": int(len(sel)), "points_mean": float(np.mean(counts)),
            "distance": distance,
            "units": rmap.units, "head": rmap.head_mode, "roles": rmap.names, "fps": fps}


def _settings(opts, stride: int) -> dict:
    return {"faults": asdict(opts.faults), "seed": opts.seed, "points": opts.points,
            "legs": opts.legs, "stride": stride,
            "sensors": [asdict(s) for s in opts.sensors]}


def save_truth(path: str | Path, posed, source: str, extra: dict | None = None) -> None:
    """Truth joints (F,10,3) m with frame numbers, names and the BVH->world transform."""
    data = {
        "joints": posed.joints.astype(np.float64), "frames": posed.frames.astype(np.int64),
        "names": np.array(sk.JOINTS, dtype=str), "fps": np.array(float(posed.fps)),
        "transform": posed.transform, "source": np.array(source, dtype=str),
    }
    for k, v in (extra or {}).items():
        data[k] = np.array(v) if not isinstance(v, str) else np.array(v, dtype=str)
    np.savez(path, **data)
