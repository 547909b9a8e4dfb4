"""Old import path of the numba flags, kept for ``engine.calibration.kernel``; use ``.jit``."""

from __future__ import annotations

from .jit import JIT

__all__ = ["JIT"]
