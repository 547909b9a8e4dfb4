"""A depth camera's room: the floor and Z-up world, the background, the person cut out.

``find_scene(seq)`` once per take (``world``), then ``Scene.cut(depth=..., previous=...)``
per frame; ``drop_legs`` trims the kept person for the upper-body model (``person``).
"""

from .floor import Floor, Plane, find_floor, sensor_axes, world_from_floor
from .person import Cut, PersonSize, drop_legs, pick_person
from .world import Scene, find_scene

__all__ = ["Cut", "Floor", "PersonSize", "Plane", "Scene", "drop_legs", "find_floor",
           "find_scene", "pick_person", "sensor_axes", "world_from_floor"]
