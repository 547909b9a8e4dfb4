"""Where the engine package is, seen from the add-on (no bpy, no numpy).

Inside Blender the extension is a package such as ``bl_ext.user_default.hpso_mocap`` and the
engine is its sibling sub-package ``<root>.engine``; in the repository's tests ``hpso_addon``
is a top-level package and the engine is plain ``engine``.  Either way we import only the
standard-library modules (``skeleton``, ``wire``, ``errors``); the engine's heavy parts run
in a separate process started from ``ENGINE_ROOT``.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from types import ModuleType

_ROOT_PACKAGE = ".".join(__package__.split(".")[:-2])  # above hpso_addon.core
ENGINE_PACKAGE = f"{_ROOT_PACKAGE}.engine" if _ROOT_PACKAGE else "engine"


def engine_module(name: str) -> ModuleType:
    """Import ``engine.<name>`` relative to wherever this add-on lives."""
    return importlib.import_module(f"{ENGINE_PACKAGE}.{name}")


skeleton = engine_module("skeleton")
wire = engine_module("wire")
errors = engine_module("errors")

# The folder that holds ``engine/``: the engine process runs with it as cwd and on
# PYTHONPATH so ``python -m engine`` finds this very copy of the engine.
ENGINE_ROOT: Path = Path(skeleton.__file__).resolve().parent.parent
