"""hpso-mocap engine: hierarchical PSO fitting of a 24-dof upper-body model to clouds.

Importing the package imports nothing heavy: the add-on reads ``engine.skeleton`` and
``engine.wire`` (standard library only) from inside Blender.
"""

__version__ = "0.1.0"
