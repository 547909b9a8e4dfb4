"""The numba flags of every engine kernel: ``@njit(**JIT)`` (or ``parallel=True, **JIT``),
or ``@njit(**EXACT)`` where a kernel must round exactly as numpy does (the scene cut's
masks and labels, compared bit for bit with their numpy references).

One place, so every kernel compiles the same way.  fastmath allows reassociation (the
vectorised min/sum reductions) but not the no-NaN/no-inf assumptions: the public wrappers
reject NaN/inf, and the kernels' sentinels are finite, so comparisons stay exact.
``cache=True`` keeps compiled kernels on disk; the model's table always enters a kernel as
arrays, never as numba globals, so the cache cannot hide a change to ``engine.skeleton``.
A cached kernel is stamped with one digest over every kernel module of the engine and the
modules they import (``kernel_sources``), not numba's stamp of its own file: a kernel
compiles its callees and the globals it reads in (``cost`` inlines ``fk_kernel.pose_one``),
so a change to any of those files recompiles them all.  The callees linked into a kernel
are private to it, so a kernel gives the same numbers compiled in this process as loaded
from the cache (``_keep_linked_callees_private``).
``cache_is_cold`` says whether kernels will compile rather than load (the fit's "compiling"
status record).  ``threads_for`` runs a block of small kernel calls on one thread: waking
numba's sleeping threads costs more than a small batch saves (docs/benchmarks.md).
"""

from __future__ import annotations

import hashlib
import re
import threading
from pathlib import Path

JIT = dict(nogil=True, cache=True, fastmath={"nsz", "arcp", "contract", "afn", "reassoc"})
EXACT = dict(nogil=True, cache=True)  # no fastmath: no contraction into FMA

# The engine package: every kernel module lives under it.
PACKAGE = Path(__file__).resolve().parents[1]


# ``from .x import a, b`` / ``from .. import (x, y)``: the relative dots, the module, the names.
_RELATIVE_IMPORT = re.compile(
    rb"^[ \t]*from[ \t]+(\.+)([\w.]*)[ \t]+import[ \t]+(\([^)]*\)|[^\n]*)", re.MULTILINE
)


def _engine_imports(path: Path, source: bytes, root: Path) -> set[Path]:
    """The files under ``root`` that ``path`` (its text ``source``) imports relatively
    (``from .x import y``, ``from .. import x``): the engine's imports are all relative
    (docs/development.md).  A text scan, not a parse, to keep the engine's start-up short;
    an import named in a docstring only adds a file to the digest."""
    out = set()
    for dots, module, names in _RELATIVE_IMPORT.findall(source):
        base = path.parent
        for _ in range(len(dots) - 1):
            base = base.parent
        mod = base.joinpath(*module.decode().split(".")) if module else base
        words = names.strip(b"()").replace(b"\n", b" ").split(b",")
        candidates = [mod] + [mod / w.split()[0].decode() for w in words if w.split()]
        for m in candidates:
            for f in (m.with_suffix(".py"), m / "__init__.py"):
                if f.is_file() and f.resolve().is_relative_to(root):
                    out.add(f.resolve())
    return out


def kernel_sources(root: Path = PACKAGE) -> list[Path]:
    """The kernel modules under ``root`` (the ``.py`` files that use numba's ``njit``) and
    every engine module they import, directly or not: whatever a kernel can read when it
    compiles (a callee, a constant)."""
    root = root.resolve()
    text = {p.resolve(): p.read_bytes() for p in root.rglob("*.py") if "__pycache__" not in p.parts}
    todo = [p for p, source in text.items() if b"njit" in source]
    seen = set(todo)
    while todo:
        path = todo.pop()
        for dep in _engine_imports(path, text[path], root):
            if dep not in seen:
                seen.add(dep)
                todo.append(dep)
    return sorted(seen)


def sources_digest(paths: list[Path]) -> str:
    """SHA-256 over the files' names and contents, in the order given."""
    h = hashlib.sha256()
    for path in paths:
        h.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()


def _stamp_with_all_sources() -> None:
    """Make numba's cache locators stamp engine kernels with ``sources_digest`` of every
    kernel module, so a cached kernel whose callee changed is compiled again.  Outside the
    engine package numba's own locators apply; if numba's internals moved, they apply
    everywhere (each kernel then keyed by its own file, as numba does)."""
    try:
        from numba.core import caching

        bases = (
            caching.UserProvidedCacheLocator,
            caching.InTreeCacheLocator,
            caching.UserWideCacheLocator,
        )
        locators = caching.CacheImpl._locator_classes
    except (ImportError, AttributeError):
        return
    if any(getattr(cls, "_hpso", False) for cls in locators):
        return
    digest = sources_digest(kernel_sources())

    def stamped(base):
        class Locator(base):
            _hpso = True

            def get_source_stamp(self):
                return ("hpso-kernels", digest)

            @classmethod
            def from_function(cls, py_func, py_file):
                if not Path(py_file).resolve().is_relative_to(PACKAGE):
                    return None
                return super().from_function(py_func, py_file)

        Locator.__name__ = Locator.__qualname__ = "Engine" + base.__name__
        return Locator

    locators[:0] = [stamped(base) for base in bases]


_stamp_with_all_sources()

# The mangled prefix of every engine function's symbol: ``_ZN6engine`` for ``engine.*``.
_ROOT_PACKAGE = __name__.rsplit(".", 2)[0]


def _keep_linked_callees_private() -> None:
    """Give the callees numba links into an engine kernel internal linkage, so the kernel
    always runs its own copy of them.  numba links a callee in as a ``linkonce_odr`` (weak)
    definition (a parallel loop's body as ``weak_odr``), and the JIT resolves a weak symbol
    to whichever definition it loaded first: right after compiling, the callee's own
    library (optimised once); from the cache, the kernel's copy (optimised again inside the
    kernel's module).  Under fastmath the two differ in the last bits, so a kernel compiled
    in this process gave other numbers than the same kernel loaded from disk
    (docs/development.md).  Outside the engine, and if numba's internals moved, numba's own
    linkage applies."""
    try:
        import llvmlite.binding as ll
        from numba.core import codegen
        from numba.core.itanium_mangler import mangle_identifier

        library = codegen.CPUCodeLibrary
        optimize = library._optimize_final_module
    except (ImportError, AttributeError):
        return
    if getattr(optimize, "_hpso", False):
        return
    prefix = "_ZN" + "".join(mangle_identifier(p) for p in _ROOT_PACKAGE.split("."))
    # the definitions another library's may stand in for (a parallel loop's wrapper is weak)
    replaceable = {ll.Linkage.linkonce_odr, ll.Linkage.linkonce_any, ll.Linkage.weak_odr,
                   ll.Linkage.weak_any}

    def _optimize_final_module(self):
        functions = list(self._final_module.functions)
        if any(fn.name.startswith(prefix) and fn.linkage == ll.Linkage.external
               and not fn.is_declaration for fn in functions):
            for fn in functions:
                if not fn.is_declaration and fn.linkage in replaceable:
                    fn.linkage = ll.Linkage.internal
        optimize(self)

    _optimize_final_module._hpso = True
    library._optimize_final_module = _optimize_final_module


_keep_linked_callees_private()

# A batch of fewer pose-point pairs than this runs on one thread (``threads_for``): 64
# poses on a tracked swarm's 200 points.
SERIAL_WORK = 64 * 200

_threads = threading.local()  # .allowed: the threads set outside every threads_for block;
# .current: numba's count inside the innermost block (set by it)


class threads_for:  # noqa: N801 - used as a function: ``with threads_for(poses, points):``
    """Within the block, numba's parallel kernels use one thread when a batch of ``poses``
    poses on ``points`` points holds fewer than ``SERIAL_WORK`` pose-point pairs, else the
    threads set outside every ``threads_for`` block (so a large batch inside a small one's
    block gets them back).  Every parallel loop of the engine runs over independent poses,
    so the numbers do not depend on it.  A block that keeps the count it is entered with
    calls nothing of numba's (a tracked frame enters one per kernel call)."""

    __slots__ = ("_want", "_before", "_outer")

    def __init__(self, poses: int, points: int = 200):
        self._want = poses * points >= SERIAL_WORK

    def __enter__(self) -> None:
        outer = getattr(_threads, "allowed", None)
        if outer is None:
            import numba

            before = allowed = numba.get_num_threads()
        else:
            before, allowed = _threads.current, outer
        want = allowed if self._want else 1
        self._before, self._outer = before, outer
        _threads.allowed, _threads.current = allowed, want
        if want != before:
            import numba

            numba.set_num_threads(want)

    def __exit__(self, *exc) -> None:
        if _threads.current != self._before:
            import numba

            numba.set_num_threads(self._before)
        _threads.current, _threads.allowed = self._before, self._outer


def threads_allowed() -> int:
    """The threads set outside every ``threads_for`` block (numba's count outside one)."""
    import numba

    outer = getattr(_threads, "allowed", None)
    return numba.get_num_threads() if outer is None else outer


def cache_is_cold(kernels) -> bool:
    """True when one of ``kernels`` (cached numba dispatchers) has nothing on disk for its
    present source, so its first call compiles; False when all load (or numba's cache
    cannot be asked: then nothing is claimed)."""
    for kernel in kernels:
        try:
            # numba's own check: the index exists and matches this source's stamp
            if not kernel._cache._cache_file._load_index():
                return True
        except Exception:  # noqa: BLE001 - numba internals moved: claim nothing
            return False
    return False
