"""numba's disk cache cannot serve a kernel compiled against an older callee or constant,
and a kernel gives the same numbers compiled in this process as loaded from disk.

A kernel compiles its callees and the globals it reads in (``cost`` inlines
``fk_kernel.pose_one``), so the cache of every engine kernel is stamped with a digest over
all kernel modules and the engine modules they import (``engine.fitting.jit``).  The
callees a kernel links in are private to it, so the JIT cannot swap in the callee's own
library (compiled alongside) for the kernel's copy (what the cache holds).
"""

from __future__ import annotations

import json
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


# Two kernels with something linked in: a callee LLVM cannot inline away (recursive, on a
# run-time argument) and a parallel loop (numba links its body in as a weak definition).
# What the test prints: the linkages of everything defined in each kernel's module but the
# kernel's own entry points.
LINKED = """
import numba
import numpy as np
from numba import njit
from .jit import JIT

@njit(**JIT)
def fib(n):
    if n < 2:
        return n
    return fib(n - 1) + fib(n - 2)

@njit(**JIT)
def fib_caller(n):
    return fib(n) + 1

@njit(parallel=True, **JIT)
def doubled(x):
    out = np.empty_like(x)
    for i in numba.prange(x.shape[0]):
        out[i] = 2.0 * x[i]
    return out
"""

LINKAGE = """
import numpy as np
from engine.fitting.probe_linked import doubled, fib_caller
assert fib_caller(20) == 6766
assert doubled(np.arange(3.0)).tolist() == [0.0, 2.0, 4.0]
for kernel in (fib_caller, doubled):
    library = kernel.overloads[kernel.signatures[0]].library
    print(sorted({fn.linkage.name for fn in library._final_module.functions
                  if not fn.is_declaration and fn.linkage.name != "external"}))
"""


def _run(tree: Path, code: str = "from engine.fitting.probe_caller import caller; "
         "print(caller())") -> str:
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["PYTHONPATH"] = str(tree)
    out = subprocess.run(
        [sys.executable, "-c", code],
        cwd=tree,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    return out.stdout.strip()


def _probe_tree(tmp_path: Path) -> tuple[Path, Path]:
    tree = tmp_path / "tree"
    shutil.copytree(ROOT / "engine", tree / "engine", ignore=shutil.ignore_patterns("__pycache__"))
    fitting = tree / "engine" / "fitting"
    (fitting / "probe_caller.py").write_text(CALLER)
    (fitting / "probe_callee.py").write_text(CALLEE.format(1))
    (fitting / "probe_constants.py").write_text("OFFSET = 1\n")  # no kernel in it
    return tree, fitting


def test_a_changed_callee_recompiles_its_cached_caller(tmp_path):
    tree, fitting = _probe_tree(tmp_path)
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


def test_a_kernel_links_its_callees_in_as_private_copies(tmp_path):
    # numba's own linkage is linkonce_odr: a weak symbol the JIT may resolve elsewhere
    tree, fitting = _probe_tree(tmp_path)
    (fitting / "probe_linked.py").write_text(LINKED)
    assert _run(tree, LINKAGE).splitlines() == ["['internal']", "['internal']"]


def test_a_fit_gives_the_same_numbers_compiling_as_loading_its_kernels(tmp_path):
    """The first run of an install (every kernel compiled) and the next (every kernel from
    the disk cache), bit for bit.  Before the callees were private, the params differed
    from the first frame on (1e-13, growing to 1e-4 over the demo)."""
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "cache"))
    scene = ROOT / "sample_scenes" / "wave"
    runs, said = [], []
    for name in ("compiling", "cached"):
        out = tmp_path / f"{name}.jsonl"
        proc = subprocess.run(
            [sys.executable, "-m", "engine", "fit", str(scene / "cloud.npz"),
             "--subject", str(scene / "subject.json"), "--frames", "0:3", "--threads", "1",
             "--output", str(out)],
            cwd=ROOT, env=env, check=True, capture_output=True, text=True,
        )
        records = [json.loads(line) for line in out.read_text().splitlines()]
        runs.append([r["params"] for r in records if r.get("type") == "frame"])
        said.append("compiling the engine's kernels" in proc.stderr)
    assert len(runs[0]) == 3
    assert runs[0] == runs[1]
    # the terminal hears of the first run's wait; the next run's starts at once
    assert said == [True, False]
