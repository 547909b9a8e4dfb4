"""Blender extension entry point: the repository root is the extension.

The add-on itself lives in ``hpso_addon/``; the fitting engine (``engine/``) ships beside it
in the same zip and runs only as a subprocess.
"""

# Blender always imports this file as a package (``bl_ext.<repository>.<id>``). pytest
# imports it too, as the package of the checkout's folder, and a folder whose name is not a
# module name (``git clone . $(mktemp -d)`` gives ``tmp.Ab12Cd``) leaves it no package to
# import from: nothing to register there, so import nothing rather than fail collection.
if __package__:
    from .hpso_addon import register, unregister

    __all__ = ["register", "unregister"]
