"""Blender extension entry point: the repository root is the extension.

The add-on itself lives in ``hpso_addon/``; the fitting engine (``engine/``) ships beside it
in the same zip and runs only as a subprocess.
"""

from .hpso_addon import register, unregister

__all__ = ["register", "unregister"]
