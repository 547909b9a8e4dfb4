"""Shared fixtures: the real motion-capture folder beside the repository."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

# numba's OpenMP threads spin while waiting by default, which starves the other threads of a
# shared machine.  Set before numba starts its pool; the engine's own CLI does the same for
# its subprocesses.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def shared_dir() -> Path:
    """``../shared/mocap`` beside the repository root, or ``$HPSO_SHARED``."""
    env = os.environ.get("HPSO_SHARED")
    return Path(env) if env else ROOT.parent / "shared" / "mocap"


@pytest.fixture(scope="session")
def shared_mocap() -> Path:
    path = shared_dir()
    if not path.is_dir():
        pytest.skip(
            f"real motion-capture data not found at {path} (set HPSO_SHARED); "
            "these checks run in CI, where ../shared/mocap is present"
        )
    return path


@pytest.fixture
def addon():
    """The add-on registered in a fresh factory scene (in-process ``bpy``), unregistered
    after the test; for test files that import bpy themselves."""
    import hpso_addon
    from tests.blender import blender_rigs as rigs

    rigs.fresh()
    hpso_addon.register()
    try:
        yield hpso_addon
    finally:
        hpso_addon.unregister()
