"""The embedded default world: procedural houses (``house``), the scene contract (``scene``), rendering,
multi-agent dynamics, navigable grid and GOAT-style episodes."""

from goalvlm.sim.scene import Door, ObjectInstance, Room, Scene, Window, make_box_room_scene

__all__ = ["Door", "ObjectInstance", "Room", "Scene", "Window", "make_box_room_scene"]
