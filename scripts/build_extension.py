"""Build the Blender extension zip: ``dist/<id>-<version>.zip`` (what ``make extension`` runs).

Uses Blender's own extension tool (``bl_pkg/cli/blender_ext.py`` from the installed ``bpy``
module, or from a Blender given with ``--blender-ext``): ``build``, then ``validate`` on the
zip it wrote.  Prints the zip's path on the last line.
"""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def find_blender_ext() -> Path:
    """``blender_ext.py`` inside the ``bpy`` module this Python has (no import of bpy)."""
    spec = importlib.util.find_spec("bpy")
    if spec is None or spec.origin is None:
        raise SystemExit("build_extension: the bpy module is not installed here; run `make setup` "
                         "or pass --blender-ext PATH/TO/blender_ext.py")
    found = sorted(Path(spec.origin).parent.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    if not found:
        raise SystemExit(f"build_extension: no bl_pkg/cli/blender_ext.py under {Path(spec.origin).parent}")
    return found[-1]


def build(out_dir: Path = ROOT / "dist", blender_ext: Path | None = None) -> Path:
    tool = blender_ext or find_blender_ext()
    manifest = tomllib.loads((ROOT / "blender_manifest.toml").read_text(encoding="utf-8"))
    out_dir.mkdir(parents=True, exist_ok=True)
    zip_path = out_dir / f"{manifest['id']}-{manifest['version']}.zip"
    if zip_path.exists():
        zip_path.unlink()
    run = [sys.executable, str(tool)]
    subprocess.run([*run, "build", "--source-dir", str(ROOT), "--output-filepath", str(zip_path)],
                   check=True, cwd=ROOT)
    subprocess.run([*run, "validate", str(zip_path)], check=True, cwd=ROOT)
    return zip_path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out-dir", type=Path, default=ROOT / "dist")
    p.add_argument("--blender-ext", type=Path, default=None)
    args = p.parse_args(argv)
    try:
        zip_path = build(args.out_dir, args.blender_ext)
    except subprocess.CalledProcessError as exc:
        print(f"build_extension: {Path(exc.cmd[1]).name} {exc.cmd[2]} failed (exit {exc.returncode})",
              file=sys.stderr)
        return 1
    print(zip_path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
