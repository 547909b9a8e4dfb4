"""The engine's pinned packages, read from the project's ``requirements.txt`` (no bpy).

``requirements.txt`` is the one place versions are pinned.  It sits beside ``engine/`` in
the repository and in the extension zip (``blender_manifest.toml`` ships it), so
``ENGINE_ROOT / "requirements.txt"`` is found either way.  A pin may carry a
``python_version`` marker; it is evaluated for the Python given (default: this one).
"""

from __future__ import annotations

import operator
import re
import sys
from pathlib import Path

from .engine_link import ENGINE_ROOT

REQUIREMENTS = ENGINE_ROOT / "requirements.txt"
# What the engine process imports (numba brings its own llvmlite pin with it).
ENGINE_PACKAGES = ("numba", "numpy", "scipy", "plyfile")

_PIN = re.compile(r"^([A-Za-z0-9_.-]+)==([^\s;]+)\s*(?:;\s*(.*))?$")
_MARKER = re.compile(r"""^python_version\s*(<=|>=|==|!=|<|>)\s*["']([\d.]+)["']$""")
_OPS = {"<": operator.lt, "<=": operator.le, ">": operator.gt, ">=": operator.ge,
        "==": operator.eq, "!=": operator.ne}


def _version(text: str) -> tuple[int, ...]:
    return tuple(int(p) for p in text.split("."))


def _applies(marker: str | None, python: tuple[int, int], path: Path) -> bool:
    if not marker:
        return True
    m = _MARKER.match(marker.strip())
    if m is None:
        raise ValueError(f"{path}: marker {marker!r} not understood (only python_version)")
    return _OPS[m.group(1)](python, _version(m.group(2)))


def pins(names: tuple[str, ...] = ENGINE_PACKAGES, *, path: Path = REQUIREMENTS,
         python: tuple[int, int] | None = None) -> list[str]:
    """``name==version`` for each of ``names`` (in that order) as ``path`` pins it for
    ``python`` (major, minor); a name the file does not pin, or a missing file, gives the
    bare name."""
    python = python or sys.version_info[:2]
    found: dict[str, str] = {}
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except OSError:
        lines = []
    for line in lines:
        m = _PIN.match(line.split("#", 1)[0].strip())
        if m and _applies(m.group(3), python, path):
            found.setdefault(m.group(1).lower(), f"{m.group(1)}=={m.group(2)}")
    return [found.get(name.lower(), name) for name in names]


def install_args(names: tuple[str, ...] = ENGINE_PACKAGES) -> str:
    """The packages for a ``pip install`` hint, space-separated: ``numba==0.68.1 ...``."""
    return " ".join(pins(names))
