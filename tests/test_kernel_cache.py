"""numba's disk cache cannot serve a kernel compiled against an older callee or constant.

A kernel compiles its callees and the globals it reads in (``cost`` inlines
``fk_kernel.pose_one``), so the cache of every engine kernel is stamped with a digest over
all kernel modules and the engine modules they import (``engine.fitting.jit``).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

from engine.fitting import jit

ROOT = Path(__file__).resolve().parents[1]

CALLER = """
from numba import njit
from .jit import JIT
from .probe_callee import value
from .probe_constants import OFFSET

@njit(**JIT)
def caller():
    return value() + OFFSET
"""

CALLEE = """
from numba import njit
from .jit import JIT

@njit(**JIT)
def value():
    return {}
"""


def _run(tree: Path) -> str:
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["PYTHONPATH"] = str(tree)
    out = subprocess.run(
        [sys.executable, "-c", "from engine.fitting.probe_caller import caller; print(caller())"],
        cwd=tree,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    return out.stdout.strip()


def test_a_changed_callee_recompiles_its_cached_caller(tmp_path):
    tree = tmp_path / "tree"
    shutil.copytree(ROOT / "engine", tree / "engine", ignore=shutil.ignore_patterns("__pycache__"))
    fitting = tree / "engine" / "fitting"
    (fitting / "probe_caller.py").write_text(CALLER)
    (fitting / "probe_callee.py").write_text(CALLEE.format(1))
    (fitting / "probe_constants.py").write_text("OFFSET = 1\n")  # no kernel in it
    assert _run(tree) == "2"
    assert list((fitting / "__pycache__").glob("probe_caller.caller-*.nbi")), "nothing cached"
    assert _run(tree) == "2"  # loaded from the cache
    (fitting / "probe_callee.py").write_text(CALLEE.format(5))  # the caller's file unchanged
    assert _run(tree) == "6"
    (fitting / "probe_constants.py").write_text("OFFSET = 3\n")  # a global it compiled in
    assert _run(tree) == "8"


def test_the_digest_covers_the_kernel_modules_and_what_they_import():
    sources = jit.kernel_sources()
    names = {p.relative_to(jit.PACKAGE).as_posix() for p in sources}
    assert {
        "fitting/fk_kernel.py",
        "fitting/cost.py",
        "calibration/kernel.py",
        "scene/kernels.py",
    } <= names
    assert {"skeleton.py", "fitting/model.py"} <= names  # what the kernels import
    assert "cli/fit.py" not in names and "fitting/run.py" not in names
    from engine.fitting import cost

    stamp = cost._evaluate_batch._cache._impl.locator.get_source_stamp()
    assert stamp == ("hpso-kernels", jit.sources_digest(sources))


def test_the_digest_changes_with_any_one_file(tmp_path):
    a, b = tmp_path / "a.py", tmp_path / "b.py"
    a.write_text("x = 1\n")
    b.write_text("y = 2\n")
    before = jit.sources_digest([a, b])
    b.write_text("y = 3\n")
    assert jit.sources_digest([a, b]) != before
