"""Fit the real depth frames in ``../shared/mocap/depth`` and draw the fits over them.

    python scripts/real_frame_overlays.py [--shared ../shared/mocap] [--out docs/report]

Each frame (ITOP x2: .npy millimetres; CMU Panoptic: .mat metres, three people) becomes a
one-frame depth folder (the frame as .npy plus ``intrinsics.json`` from its config) in a
temporary folder, is fitted by ``python -m engine fit DEPTH_DIR`` with default settings
(no subject file: default proportions), and the fitted joints are projected back into the
image with the header's ``world_from_input``: ``real_<name>.png``, the depth image with the
kept person's pixels tinted and the skeleton drawn.  No truth exists for these frames: the
pictures are for looking at.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

FRAMES = (  # (name, file, config)
    ("itop_53", "ITOP_train_000000000053.npy", "itop_config_file.json"),
    ("itop_9814", "ITOP_train_000000009814.npy", "itop_config_file.json"),
    ("panoptic", "depth_02_000000005014.mat", "panoptic_config_file.json"),
)
BONES = (("root", "clavicle"), ("clavicle", "neck_top"), ("neck_top", "head"),
         ("clavicle", "l_shoulder"), ("l_shoulder", "l_elbow"), ("l_elbow", "l_wrist"),
         ("clavicle", "r_shoulder"), ("r_shoulder", "r_elbow"), ("r_elbow", "r_wrist"))


def depth_folder(shared: Path, name: str, frame: str, config: str, where: Path) -> Path:
    from engine.io import depth as real

    k = real.read_intrinsics(shared / "depth" / config)
    depth = real.read_depth(shared / "depth" / frame)  # metres, float
    folder = where / name
    folder.mkdir(parents=True)
    np.save(folder / "frame_000000.npy", depth.astype(np.float32))
    h, w = depth.shape
    (folder / "intrinsics.json").write_text(json.dumps(
        {"width": w, "height": h, "fx": float(k[0, 0]), "fy": float(abs(k[1, 1])),
         "cx": float(k[0, 2]), "cy": float(k[1, 2]), "depth_scale": 1.0}))
    return folder


def fit(folder: Path) -> list[dict]:
    out = folder.parent / f"{folder.name}.jsonl"
    proc = subprocess.run([sys.executable, "-m", "engine", "fit", str(folder), "--output",
                           str(out), "--no-calibrate", "--quiet"], cwd=ROOT,
                          capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"{folder.name}: {proc.stderr.strip()}")
    return [json.loads(line) for line in out.read_text().splitlines()]


def draw(folder: Path, recs: list[dict], path: Path) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from engine import skeleton as sk
    from engine.io import depth_images
    from engine.scene.take import open_take

    seq = depth_images.open_depth_folder(folder)
    intr = seq.intrinsics
    depth = seq.depth(0)
    head = recs[0]
    frame = next((r for r in recs if r["type"] == "frame"), None)
    m = np.array(head["world_from_input"])
    cam_from_world = np.linalg.inv(m)
    take, _ = open_take(str(folder))
    kept = take.read(0).points if frame is not None else np.zeros((0, 3), np.float32)

    def project(world: np.ndarray) -> np.ndarray:
        c = world @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
        return np.stack([intr.fx * c[:, 0] / c[:, 2] + intr.cx,
                         intr.fy * c[:, 1] / c[:, 2] + intr.cy], axis=1)

    fig, ax = plt.subplots(figsize=(intr.width / 60, intr.height / 60), dpi=100)
    ax.imshow(np.where(depth > 0, depth, np.nan), cmap="gray_r")
    if len(kept):
        uv = project(kept)
        ax.scatter(uv[:, 0], uv[:, 1], s=0.3, c="tab:orange", alpha=0.35, lw=0)
    text = "no fit"
    if frame is not None:
        joints = {n: np.array(frame["joints"][n]) for n in sk.JOINTS}
        for a, b in BONES:
            uv = project(np.stack([joints[a], joints[b]]))
            ax.plot(uv[:, 0], uv[:, 1], "-", color="tab:blue", lw=2.5)
        uv = project(np.stack(list(joints.values())))
        ax.plot(uv[:, 0], uv[:, 1], "o", color="yellow", ms=4, mec="black", mew=0.5)
        text = (f"kept {frame.get('kept')} points, cost {frame['cost']:.4f}, floor "
                f"{'found' if head['scene']['floor_found'] else 'not found'}, sensor "
                f"{head['viewpoints'][0][2]:.2f} m up")
    ax.set_title(f"{folder.name}: {text}", fontsize=8)
    ax.set_axis_off()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return text


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--shared", type=Path, default=ROOT.parent / "shared" / "mocap")
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "report")
    args = p.parse_args(argv)
    if not (args.shared / "depth").is_dir():
        print(f"real_frame_overlays: no depth frames at {args.shared / 'depth'}", file=sys.stderr)
        return 1
    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        for name, frame, config in FRAMES:
            folder = depth_folder(args.shared, name, frame, config, Path(tmp))
            recs = fit(folder)
            path = args.out / f"real_{name}.png"
            print(f"{path}: {draw(folder, recs, path)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
