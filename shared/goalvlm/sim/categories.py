"""The object categories of the embedded world and how they furnish a house.

This table was written for this project. For every category it gives

* ``placement`` -- ``floor`` (free-standing), ``wall`` (on the floor, back against a wall), ``corner``
  (on the floor in a room corner), ``wall_mounted`` (hangs on a wall at ``mount_z``), ``surface`` (stands
  on a supporting top: a counter, a table, a shelf board, a bed), ``ceiling``, or ``opening`` (windows,
  glass doors and door leaves, which the floor plan places);
* ``shape`` -- the builder in :mod:`goalvlm.sim.furniture`, and ``size`` ranges ``(w, d, h)`` in metres
  (``w`` along the wall, ``d`` away from it);
* ``rooms`` -- the room affinity: for each room type, the probability that such a room has one (more
  copies follow with half that probability each, up to ``max_count``);
* ``supports`` -- for surface items, the categories they may stand on;
* ``colors`` / ``materials`` -- the palettes per-instance attributes are drawn from;
* ``tags`` -- visual difficulty: ``small``, ``thin``, ``reflective``, ``transparent`` (where real
  detectors fail) -- and ``similar``, categories easily confused with it (mug / cup, sofa / armchair).

``COMPANIONS`` adds things that come with an anchor object (chairs around a dining table, nightstands
beside a bed, a mirror above a bathroom sink, a television on a tv stand, books on a bookshelf).
"""

from __future__ import annotations

from dataclasses import dataclass, field

ROOM_TYPES = ("living room", "kitchen", "dining room", "bedroom", "bathroom", "office", "hallway", "laundry room",
              "garage", "closet")

PLACEMENTS = ("floor", "wall", "corner", "wall_mounted", "surface", "ceiling", "opening")

COLORS: dict[str, tuple[int, int, int]] = {
    "red": (190, 35, 35), "dark red": (120, 20, 25), "orange": (230, 120, 30), "yellow": (230, 200, 50),
    "green": (60, 150, 70), "dark green": (30, 85, 45), "olive": (120, 125, 60), "teal": (30, 130, 130),
    "blue": (40, 80, 190), "navy": (25, 35, 90), "light blue": (140, 185, 225), "purple": (110, 55, 150),
    "pink": (230, 140, 170), "brown": (125, 80, 45), "dark brown": (75, 48, 30), "tan": (195, 160, 115),
    "beige": (215, 200, 170), "cream": (240, 230, 205), "white": (238, 238, 235), "light grey": (190, 190, 190),
    "grey": (128, 128, 130), "dark grey": (70, 70, 74), "black": (28, 28, 30), "silver": (175, 178, 184),
    "gold": (200, 165, 60), "clear": (205, 225, 232), "natural wood": (170, 125, 80),
}

NEUTRAL = ("white", "light grey", "grey", "dark grey", "black", "beige", "cream")
WOODS = ("natural wood", "brown", "dark brown", "tan", "white", "black")
FABRIC = ("grey", "dark grey", "blue", "navy", "red", "green", "beige", "brown", "teal", "cream", "black", "olive")
BRIGHT = ("red", "blue", "yellow", "green", "orange", "pink", "purple", "white", "black", "teal", "light blue")
APPLIANCE = ("white", "silver", "black")


@dataclass(frozen=True)
class Category:
    name: str
    placement: str
    shape: str
    size: tuple[tuple[float, float], tuple[float, float], tuple[float, float]]
    rooms: dict[str, float] = field(default_factory=dict)
    max_count: int = 1
    supports: tuple[str, ...] = ()
    colors: tuple[str, ...] = NEUTRAL
    materials: tuple[str, ...] = ("wood",)
    mount_z: tuple[float, float] = (0.0, 0.0)  # wall_mounted: height range of the bottom edge
    tags: frozenset[str] = frozenset()
    similar: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.placement not in PLACEMENTS:
            raise ValueError(f"{self.name}: unknown placement {self.placement!r}")
        unknown = set(self.rooms) - set(ROOM_TYPES)
        if unknown:
            raise ValueError(f"{self.name}: unknown room types {sorted(unknown)}")
        if any(lo > hi or lo <= 0 for lo, hi in self.size):
            raise ValueError(f"{self.name}: bad size ranges {self.size}")
        if self.placement == "surface" and not self.supports:
            raise ValueError(f"{self.name}: surface items need supports")


def _c(name, placement, shape, w, d, h, rooms=None, **kw) -> Category:
    if "tags" in kw:
        kw["tags"] = frozenset(kw["tags"])
    return Category(name, placement, shape, (w, d, h), dict(rooms or {}), **kw)


TABLES = ("dining table", "coffee table", "side table", "desk", "kitchen island", "console table", "nightstand")
COUNTERS = ("kitchen counter", "kitchen island")
LOW_TOPS = ("nightstand", "dresser", "side table", "sideboard", "tv stand", "console table", "desk")
SHELVES = ("bookshelf", "storage shelf")

_TABLE = [
    # ------------------------------------------------------------------ kitchen
    _c("refrigerator", "wall", "refrigerator", (0.6, 0.9), (0.62, 0.75), (1.6, 2.0),
       {"kitchen": 0.95, "garage": 0.12}, colors=APPLIANCE, materials=("metal",), tags={"large"}),
    _c("stove", "wall", "stove", (0.6, 0.76), (0.6, 0.65), (0.86, 0.92), {"kitchen": 0.9},
       colors=APPLIANCE, materials=("metal",), similar=("oven",)),
    _c("dishwasher", "wall", "solid_top", (0.58, 0.6), (0.58, 0.62), (0.82, 0.86), {"kitchen": 0.45},
       colors=APPLIANCE, materials=("metal",), similar=("washing machine",)),
    _c("kitchen counter", "wall", "cabinet_top", (1.2, 2.4), (0.6, 0.65), (0.88, 0.92), {"kitchen": 1.0},
       max_count=3, colors=("white", "cream", "grey", "dark brown", "navy", "olive", "natural wood"),
       materials=("wood", "laminate"), similar=("kitchen island", "sideboard")),
    _c("kitchen island", "floor", "solid_top", (1.2, 1.8), (0.8, 1.0), (0.88, 0.92), {"kitchen": 0.35},
       colors=("white", "grey", "natural wood", "dark brown", "navy"), materials=("wood", "stone"),
       similar=("kitchen counter",)),
    _c("kitchen sink", "surface", "kitchen_sink", (0.5, 0.8), (0.4, 0.5), (0.25, 0.32), {"kitchen": 0.8},
       supports=("kitchen counter", "kitchen island"), colors=("silver", "white"), materials=("metal",),
       similar=("bathroom sink",)),
    _c("microwave", "surface", "microwave", (0.45, 0.55), (0.32, 0.4), (0.26, 0.32), {"kitchen": 0.7},
       supports=COUNTERS, colors=APPLIANCE, materials=("metal",), similar=("oven",)),
    _c("toaster", "surface", "solid", (0.25, 0.32), (0.15, 0.2), (0.18, 0.22), {"kitchen": 0.4},
       supports=COUNTERS, colors=("red", "white", "silver", "black"), materials=("metal",), tags={"small"}),
    _c("kettle", "surface", "cup", (0.15, 0.2), (0.15, 0.2), (0.2, 0.26), {"kitchen": 0.5},
       supports=COUNTERS + ("stove",), colors=("white", "silver", "black", "red"), materials=("metal", "plastic"),
       tags={"small"}, similar=("coffee maker",)),
    _c("coffee maker", "surface", "solid", (0.2, 0.3), (0.25, 0.35), (0.3, 0.4), {"kitchen": 0.45},
       supports=COUNTERS, colors=("black", "silver", "white", "red"), materials=("plastic", "metal"),
       similar=("kettle", "blender")),
    _c("blender", "surface", "bottle", (0.14, 0.18), (0.14, 0.18), (0.35, 0.45), {"kitchen": 0.25},
       supports=COUNTERS, colors=("black", "white", "red", "silver"), materials=("plastic",), tags={"small"},
       similar=("coffee maker",)),
    _c("mug", "surface", "mug", (0.11, 0.13), (0.08, 0.09), (0.09, 0.11),
       {"kitchen": 0.7, "office": 0.4, "living room": 0.3, "dining room": 0.3, "bedroom": 0.15}, max_count=3,
       supports=COUNTERS + ("dining table", "coffee table", "desk", "nightstand", "side table"),
       colors=BRIGHT, materials=("ceramic",), tags={"small"}, similar=("cup",)),
    _c("cup", "surface", "cup", (0.07, 0.09), (0.07, 0.09), (0.08, 0.12),
       {"kitchen": 0.5, "dining room": 0.4, "living room": 0.2}, max_count=3,
       supports=COUNTERS + ("dining table", "coffee table", "side table"), colors=BRIGHT,
       materials=("ceramic", "plastic"), tags={"small"}, similar=("mug", "wine glass")),
    _c("bowl", "surface", "bowl", (0.14, 0.2), (0.14, 0.2), (0.06, 0.09), {"kitchen": 0.5, "dining room": 0.4},
       max_count=2, supports=COUNTERS + ("dining table",), colors=BRIGHT + ("cream",), materials=("ceramic",),
       tags={"small"}, similar=("plate", "fruit bowl")),
    _c("plate", "surface", "cup", (0.22, 0.28), (0.22, 0.28), (0.015, 0.025), {"kitchen": 0.4, "dining room": 0.6},
       max_count=4, supports=COUNTERS + ("dining table",), colors=("white", "cream", "blue", "black"),
       materials=("ceramic",), tags={"small", "thin"}, similar=("bowl",)),
    _c("wine glass", "surface", "wine_glass", (0.07, 0.09), (0.07, 0.09), (0.17, 0.22),
       {"dining room": 0.4, "kitchen": 0.3, "living room": 0.15}, max_count=3,
       supports=COUNTERS + ("dining table", "coffee table", "sideboard"), colors=("clear",), materials=("glass",),
       tags={"small", "transparent"}, similar=("cup",)),
    _c("bottle", "surface", "bottle", (0.07, 0.09), (0.07, 0.09), (0.25, 0.33),
       {"kitchen": 0.5, "dining room": 0.3}, max_count=2, supports=COUNTERS + ("dining table", "sideboard"),
       colors=("green", "dark green", "clear", "brown"), materials=("glass", "plastic"), tags={"small"},
       similar=("vase", "detergent bottle")),
    _c("cutting board", "surface", "flat_box", (0.3, 0.45), (0.2, 0.3), (0.015, 0.03), {"kitchen": 0.4},
       supports=COUNTERS, colors=("natural wood", "tan", "white"), materials=("wood", "plastic"),
       tags={"thin"}, similar=("plate",)),
    _c("cooking pot", "surface", "cooking_pot", (0.28, 0.36), (0.2, 0.26), (0.14, 0.2), {"kitchen": 0.4},
       supports=COUNTERS + ("stove",), colors=("silver", "black", "red"), materials=("metal",),
       similar=("bowl", "bucket")),
    _c("fruit bowl", "surface", "fruit_bowl", (0.25, 0.32), (0.25, 0.32), (0.1, 0.14),
       {"kitchen": 0.3, "dining room": 0.35}, supports=COUNTERS + ("dining table", "coffee table"),
       colors=("white", "natural wood", "silver", "black"), materials=("ceramic", "wood"), similar=("bowl",)),
    _c("trash can", "wall", "cup", (0.25, 0.4), (0.25, 0.4), (0.4, 0.7),
       {"kitchen": 0.7, "bathroom": 0.4, "office": 0.5, "garage": 0.3, "bedroom": 0.15},
       colors=("silver", "white", "black", "grey"), materials=("metal", "plastic"), similar=("bucket",)),
    _c("stool", "floor", "stool", (0.34, 0.4), (0.34, 0.4), (0.6, 0.75), {"garage": 0.1},
       colors=WOODS + ("black", "red"), materials=("wood", "metal"), similar=("chair", "ottoman")),
    # ------------------------------------------------------------------ dining
    _c("dining table", "floor", "table", (1.2, 2.0), (0.8, 1.0), (0.73, 0.77), {"dining room": 1.0, "kitchen": 0.3},
       colors=WOODS, materials=("wood", "glass"), tags={"large"}, similar=("desk", "coffee table")),
    _c("chair", "floor", "chair", (0.42, 0.5), (0.45, 0.52), (0.85, 1.0),
       {"bedroom": 0.15, "living room": 0.1, "office": 0.15}, colors=WOODS + ("red", "blue", "green"),
       materials=("wood", "plastic", "metal"), similar=("office chair", "armchair", "stool")),
    _c("sideboard", "wall", "cabinet_top", (1.2, 1.8), (0.4, 0.5), (0.75, 0.9),
       {"dining room": 0.5, "living room": 0.2, "hallway": 0.1}, colors=WOODS + ("navy", "olive"),
       similar=("dresser", "tv stand")),
    _c("vase", "surface", "vase", (0.1, 0.18), (0.1, 0.18), (0.2, 0.4),
       {"living room": 0.4, "dining room": 0.4, "hallway": 0.25, "bedroom": 0.1},
       supports=("dining table", "coffee table", "side table", "sideboard", "console table", "bookshelf",
                 "dresser", "tv stand", "fireplace"),
       colors=BRIGHT + ("clear",), materials=("ceramic", "glass"), tags={"small"}, similar=("bottle",)),
    _c("candle", "surface", "candle", (0.05, 0.08), (0.05, 0.08), (0.08, 0.2),
       {"dining room": 0.3, "living room": 0.25, "bathroom": 0.15, "bedroom": 0.15}, max_count=2,
       supports=("dining table", "coffee table", "side table", "sideboard", "fireplace", "nightstand",
                 "bathroom sink", "dresser"),
       colors=("white", "cream", "red", "yellow"), materials=("wax",), tags={"small"}),
    # ------------------------------------------------------------------ living room
    _c("sofa", "wall", "sofa", (1.7, 2.4), (0.85, 1.0), (0.8, 0.95),
       {"living room": 0.95, "bedroom": 0.06, "office": 0.06}, colors=FABRIC, materials=("fabric", "leather"),
       tags={"large"}, similar=("armchair", "bench")),
    _c("armchair", "floor", "sofa", (0.75, 0.95), (0.75, 0.9), (0.8, 1.0),
       {"living room": 0.6, "bedroom": 0.15, "office": 0.1}, max_count=2, colors=FABRIC,
       materials=("fabric", "leather"), similar=("sofa", "chair")),
    _c("coffee table", "floor", "table", (0.9, 1.3), (0.5, 0.7), (0.38, 0.46), {"living room": 0.3},
       colors=WOODS, materials=("wood", "glass"), similar=("side table", "dining table")),
    _c("television", "surface", "television", (0.9, 1.5), (0.2, 0.28), (0.55, 0.9), {"bedroom": 0.1},
       supports=("tv stand", "dresser"), colors=("black",), materials=("plastic",), tags={"thin"},
       similar=("computer monitor",)),
    _c("tv stand", "wall", "cabinet_top", (1.2, 1.8), (0.4, 0.5), (0.45, 0.6),
       {"living room": 0.8, "bedroom": 0.2}, colors=WOODS + ("grey",), similar=("sideboard",)),
    _c("bookshelf", "wall", "shelf_unit", (0.7, 1.2), (0.28, 0.38), (1.5, 2.0),
       {"living room": 0.6, "office": 0.8, "bedroom": 0.3, "hallway": 0.1}, colors=WOODS,
       similar=("storage shelf",)),
    _c("floor lamp", "corner", "lamp", (0.3, 0.45), (0.3, 0.45), (1.4, 1.8),
       {"living room": 0.5, "bedroom": 0.25, "office": 0.2}, colors=("white", "black", "cream", "beige", "gold"),
       materials=("metal", "fabric"), similar=("table lamp",)),
    _c("rug", "floor", "flat_box", (1.6, 3.0), (1.2, 2.0), (0.008, 0.012),
       {"living room": 0.6, "bedroom": 0.5, "dining room": 0.3, "office": 0.2, "hallway": 0.2},
       colors=FABRIC + ("pink", "purple"), materials=("wool", "cotton"), tags={"thin"}, similar=("bath mat",)),
    _c("potted plant", "corner", "potted_plant", (0.3, 0.5), (0.3, 0.5), (0.5, 1.4),
       {"living room": 0.6, "dining room": 0.3, "office": 0.3, "hallway": 0.3, "bedroom": 0.2}, max_count=2,
       colors=("green", "dark green", "olive"), materials=("plant",), similar=("vase",)),
    _c("side table", "floor", "table", (0.4, 0.55), (0.4, 0.55), (0.5, 0.6), {"living room": 0.3},
       colors=WOODS, similar=("nightstand", "coffee table")),
    _c("ottoman", "floor", "solid", (0.5, 0.8), (0.5, 0.8), (0.38, 0.45), {"living room": 0.3, "bedroom": 0.1},
       colors=FABRIC, materials=("fabric", "leather"), similar=("stool", "armchair")),
    _c("fireplace", "wall", "fireplace", (1.2, 1.6), (0.35, 0.5), (1.0, 1.2), {"living room": 0.25},
       colors=("white", "grey", "dark grey", "tan"), materials=("stone", "brick")),
    _c("picture", "wall_mounted", "picture", (0.4, 1.2), (0.02, 0.04), (0.3, 0.9),
       {"living room": 0.8, "bedroom": 0.5, "dining room": 0.5, "hallway": 0.5, "office": 0.4}, max_count=3,
       mount_z=(1.1, 1.5), colors=BRIGHT + ("gold",), materials=("canvas", "paper"), tags={"thin"},
       similar=("photo frame", "mirror")),
    _c("mirror", "wall_mounted", "mirror", (0.4, 0.9), (0.02, 0.03), (0.6, 1.2),
       {"bedroom": 0.35, "hallway": 0.4, "bathroom": 0.2, "living room": 0.1}, mount_z=(0.8, 1.2),
       colors=("silver", "gold", "black", "white", "natural wood"), materials=("glass",),
       tags={"thin", "reflective"}, similar=("picture", "window")),
    _c("wall clock", "wall_mounted", "wall_clock", (0.25, 0.4), (0.04, 0.06), (0.25, 0.4),
       {"kitchen": 0.35, "living room": 0.3, "office": 0.2}, mount_z=(1.6, 1.85),
       colors=("white", "black", "silver", "natural wood"), materials=("plastic", "wood"), tags={"small"},
       similar=("alarm clock",)),
    _c("cushion", "surface", "flat_box", (0.35, 0.5), (0.35, 0.5), (0.1, 0.16), {"living room": 0.6, "bedroom": 0.1},
       max_count=3, supports=("sofa", "armchair", "bed", "bench"), colors=BRIGHT + ("cream", "beige"),
       materials=("fabric",), tags={"small"}, similar=("pillow",)),
    _c("remote control", "surface", "flat_box", (0.04, 0.06), (0.15, 0.2), (0.02, 0.03), {"living room": 0.5},
       supports=("coffee table", "sofa", "side table", "tv stand", "armchair"), colors=("black", "grey", "white"),
       materials=("plastic",), tags={"small", "thin"}, similar=("keyboard",)),
    _c("book", "surface", "book", (0.025, 0.05), (0.15, 0.22), (0.2, 0.28),
       {"living room": 0.5, "office": 0.6, "bedroom": 0.5}, max_count=4,
       supports=("bookshelf", "coffee table", "nightstand", "desk", "side table", "dining table"),
       colors=BRIGHT + ("navy", "dark red", "dark green"), materials=("paper",), tags={"small", "thin"},
       similar=("photo frame",)),
    _c("photo frame", "surface", "photo_frame", (0.12, 0.22), (0.06, 0.1), (0.15, 0.25),
       {"living room": 0.5, "bedroom": 0.5, "office": 0.3, "hallway": 0.2}, max_count=2,
       supports=("bookshelf", "nightstand", "dresser", "sideboard", "desk", "side table", "console table",
                 "fireplace", "tv stand"),
       colors=("black", "white", "silver", "gold", "natural wood"), materials=("wood", "metal"),
       tags={"small", "thin"}, similar=("picture", "book")),
    _c("speaker", "wall", "solid", (0.2, 0.3), (0.2, 0.3), (0.8, 1.1), {"living room": 0.3}, max_count=2,
       colors=("black", "natural wood", "white"), materials=("wood", "plastic")),
    _c("piano", "wall", "piano", (1.4, 1.55), (0.55, 0.65), (1.1, 1.3), {"living room": 0.12},
       colors=("black", "dark brown", "white"), materials=("wood",), tags={"large"}),
    _c("game console", "surface", "solid", (0.25, 0.35), (0.2, 0.3), (0.05, 0.09), {},
       supports=("tv stand",), colors=("black", "white"), materials=("plastic",), tags={"small"}),
    # ------------------------------------------------------------------ bedroom
    _c("bed", "wall", "bed", (0.9, 1.8), (1.9, 2.1), (0.9, 1.2), {"bedroom": 1.0},
       colors=("white", "cream", "blue", "grey", "beige", "green", "pink", "navy"), materials=("wood", "fabric"),
       tags={"large"}, similar=("sofa",)),
    _c("nightstand", "wall", "solid_top", (0.4, 0.55), (0.35, 0.45), (0.5, 0.65), {}, colors=WOODS,
       similar=("side table", "dresser")),
    _c("wardrobe", "wall", "solid", (0.8, 1.6), (0.55, 0.65), (1.8, 2.2),
       {"bedroom": 0.7, "hallway": 0.1, "closet": 0.2}, colors=WOODS, tags={"large"}, similar=("dresser",)),
    _c("dresser", "wall", "solid_top", (0.8, 1.4), (0.45, 0.55), (0.75, 1.0), {"bedroom": 0.5}, colors=WOODS,
       similar=("nightstand", "sideboard")),
    _c("table lamp", "surface", "lamp", (0.2, 0.35), (0.2, 0.35), (0.35, 0.6), {"living room": 0.25},
       supports=("nightstand", "side table", "dresser", "desk", "console table", "sideboard"),
       colors=("white", "cream", "beige", "black", "blue", "gold"), materials=("ceramic", "fabric"),
       similar=("floor lamp", "desk lamp")),
    _c("pillow", "surface", "flat_box", (0.5, 0.7), (0.35, 0.45), (0.1, 0.16), {}, max_count=2,
       supports=("bed",), colors=("white", "cream", "light blue", "grey", "pink"), materials=("cotton",),
       similar=("cushion",)),
    _c("alarm clock", "surface", "solid", (0.1, 0.16), (0.06, 0.09), (0.07, 0.11), {"bedroom": 0.4},
       supports=("nightstand", "dresser"), colors=("black", "white", "red", "blue"), materials=("plastic",),
       tags={"small"}, similar=("wall clock",)),
    _c("teddy bear", "surface", "teddy_bear", (0.2, 0.35), (0.15, 0.25), (0.25, 0.4), {"bedroom": 0.2},
       supports=("bed", "armchair", "sofa"), colors=("brown", "tan", "white", "pink"), materials=("fabric",),
       tags={"small"}),
    _c("laundry basket", "wall", "cup", (0.35, 0.5), (0.35, 0.5), (0.4, 0.6),
       {"laundry room": 0.8, "bedroom": 0.15, "bathroom": 0.2, "closet": 0.3},
       colors=("white", "tan", "grey", "blue"), materials=("plastic", "wicker"), similar=("trash can", "bucket")),
    _c("suitcase", "wall", "suitcase", (0.4, 0.5), (0.22, 0.28), (0.55, 0.75),
       {"bedroom": 0.12, "closet": 0.3, "garage": 0.1}, colors=("black", "navy", "red", "grey", "silver"),
       materials=("plastic", "fabric"), similar=("backpack",)),
    _c("backpack", "wall", "solid", (0.28, 0.35), (0.18, 0.25), (0.4, 0.5),
       {"bedroom": 0.2, "office": 0.15, "hallway": 0.15}, colors=BRIGHT, materials=("fabric",),
       similar=("suitcase",)),
    # ------------------------------------------------------------------ bathroom
    _c("toilet", "wall", "toilet", (0.38, 0.45), (0.65, 0.75), (0.75, 0.85), {"bathroom": 1.0},
       colors=("white",), materials=("porcelain",)),
    _c("bathtub", "wall", "bathtub", (1.5, 1.75), (0.7, 0.8), (0.5, 0.6), {"bathroom": 0.5},
       colors=("white", "cream"), materials=("porcelain", "acrylic"), tags={"large"}, similar=("shower",)),
    _c("shower", "corner", "shower", (0.8, 1.0), (0.8, 1.0), (2.0, 2.1), {"bathroom": 0.6},
       colors=("white",), materials=("glass",), tags={"transparent"}, similar=("bathtub", "glass door")),
    _c("bathroom sink", "wall", "bathroom_sink", (0.6, 1.0), (0.45, 0.55), (0.8, 0.88), {"bathroom": 1.0},
       colors=("white", "grey", "natural wood", "navy"), materials=("porcelain", "wood"), similar=("kitchen sink",)),
    _c("towel", "wall_mounted", "towel", (0.4, 0.6), (0.05, 0.08), (0.5, 0.8), {"bathroom": 0.8, "kitchen": 0.15},
       max_count=2, mount_z=(0.8, 1.1), colors=("white", "blue", "light blue", "pink", "grey", "yellow"),
       materials=("cotton",), tags={"thin"}),
    _c("toilet paper", "surface", "cup", (0.1, 0.12), (0.1, 0.12), (0.1, 0.11), {},
       supports=("toilet", "bathroom sink"), colors=("white",), materials=("paper",), tags={"small"}),
    _c("soap dispenser", "surface", "bottle", (0.06, 0.08), (0.06, 0.08), (0.15, 0.2),
       {"kitchen": 0.3}, supports=("bathroom sink", "kitchen counter"),
       colors=("white", "clear", "green", "pink"), materials=("plastic", "glass"), tags={"small"},
       similar=("bottle",)),
    _c("toothbrush holder", "surface", "cup", (0.07, 0.09), (0.07, 0.09), (0.1, 0.12), {"bathroom": 0.5},
       supports=("bathroom sink",), colors=("white", "clear", "blue", "green"), materials=("ceramic", "glass"),
       tags={"small"}, similar=("cup",)),
    _c("hair dryer", "surface", "solid", (0.2, 0.26), (0.08, 0.1), (0.2, 0.25), {"bathroom": 0.25, "bedroom": 0.05},
       supports=("bathroom sink", "dresser"), colors=("black", "white", "pink"), materials=("plastic",),
       tags={"small"}),
    _c("bath mat", "floor", "flat_box", (0.5, 0.8), (0.4, 0.55), (0.01, 0.015), {"bathroom": 0.6},
       colors=("white", "blue", "grey", "green", "beige"), materials=("cotton",), tags={"thin"}, similar=("rug",)),
    _c("bathroom scale", "floor", "flat_box", (0.28, 0.33), (0.28, 0.33), (0.03, 0.05), {"bathroom": 0.35},
       colors=("white", "black", "silver", "clear"), materials=("glass", "plastic"), tags={"small", "thin"}),
    # ------------------------------------------------------------------ office
    _c("desk", "wall", "desk", (1.0, 1.6), (0.6, 0.75), (0.72, 0.76), {"office": 1.0, "bedroom": 0.3},
       colors=WOODS + ("grey",), materials=("wood", "metal"), similar=("dining table", "console table")),
    _c("office chair", "floor", "office_chair", (0.55, 0.65), (0.55, 0.65), (0.9, 1.15), {"office": 0.1},
       colors=("black", "grey", "blue", "red"), materials=("fabric", "leather"), similar=("chair", "armchair")),
    _c("computer monitor", "surface", "monitor", (0.5, 0.7), (0.18, 0.24), (0.38, 0.5), {"office": 0.3},
       supports=("desk",), colors=("black", "silver", "white"), materials=("plastic",), tags={"thin"},
       similar=("television", "laptop")),
    _c("keyboard", "surface", "keyboard", (0.4, 0.46), (0.13, 0.16), (0.02, 0.03), {}, supports=("desk",),
       colors=("black", "white", "grey"), materials=("plastic",), tags={"small", "thin"},
       similar=("laptop", "remote control")),
    _c("laptop", "surface", "laptop", (0.3, 0.38), (0.22, 0.26), (0.2, 0.25),
       {"office": 0.4, "bedroom": 0.2, "living room": 0.1, "dining room": 0.1},
       supports=("desk", "dining table", "coffee table", "bed", "sofa"), colors=("silver", "black", "grey", "white"),
       materials=("metal", "plastic"), tags={"small"}, similar=("computer monitor", "keyboard")),
    _c("printer", "surface", "solid", (0.4, 0.5), (0.35, 0.45), (0.2, 0.3), {"office": 0.5, "bedroom": 0.03},
       supports=("desk", "filing cabinet"), colors=("white", "black", "grey"), materials=("plastic",)),
    _c("filing cabinet", "wall", "solid_top", (0.4, 0.5), (0.5, 0.6), (0.7, 1.3), {"office": 0.5},
       colors=("grey", "silver", "black", "white", "dark green"), materials=("metal",), similar=("dresser",)),
    _c("desk lamp", "surface", "desk_lamp", (0.12, 0.18), (0.25, 0.35), (0.35, 0.5),
       {"office": 0.3, "bedroom": 0.1}, supports=("desk", "nightstand"),
       colors=("black", "white", "silver", "red", "green"), materials=("metal",), tags={"small"},
       similar=("table lamp",)),
    _c("whiteboard", "wall_mounted", "whiteboard", (0.9, 1.6), (0.02, 0.03), (0.6, 0.9), {"office": 0.3},
       mount_z=(0.9, 1.15), colors=("white",), materials=("metal",), tags={"thin"}, similar=("picture",)),
    _c("globe", "surface", "globe", (0.25, 0.32), (0.25, 0.32), (0.35, 0.45), {"office": 0.15},
       supports=("desk", "bookshelf", "filing cabinet", "side table"), colors=("blue", "light blue", "tan"),
       materials=("plastic",), tags={"small"}),
    # ------------------------------------------------------------------ laundry room
    _c("washing machine", "wall", "appliance_with_window", (0.6, 0.62), (0.55, 0.62), (0.84, 0.88),
       {"laundry room": 1.0, "bathroom": 0.1, "garage": 0.12, "kitchen": 0.05}, colors=APPLIANCE,
       materials=("metal",), similar=("clothes dryer", "dishwasher")),
    _c("clothes dryer", "wall", "appliance_with_window", (0.6, 0.62), (0.55, 0.62), (0.84, 0.88),
       {"laundry room": 0.7, "garage": 0.08}, colors=APPLIANCE, materials=("metal",), similar=("washing machine",)),
    _c("ironing board", "wall", "ironing_board", (1.1, 1.3), (0.33, 0.38), (0.8, 0.92), {"laundry room": 0.4},
       colors=("white", "light blue", "grey", "yellow"), materials=("metal", "fabric"), tags={"thin"}),
    _c("detergent bottle", "surface", "bottle", (0.12, 0.16), (0.08, 0.1), (0.25, 0.32), {"laundry room": 0.5},
       supports=("washing machine", "clothes dryer", "storage shelf"), colors=("blue", "orange", "white", "green"),
       materials=("plastic",), tags={"small"}, similar=("bottle", "soap dispenser")),
    _c("broom", "wall", "solid", (0.25, 0.3), (0.05, 0.07), (1.2, 1.4),
       {"laundry room": 0.4, "kitchen": 0.08, "garage": 0.3, "closet": 0.1},
       colors=("yellow", "red", "blue", "natural wood"), materials=("plastic", "wood"), tags={"thin"},
       similar=("ladder",)),
    _c("bucket", "wall", "cup", (0.28, 0.32), (0.28, 0.32), (0.25, 0.3), {"laundry room": 0.3, "garage": 0.3},
       colors=("red", "blue", "yellow", "grey", "green"), materials=("plastic", "metal"),
       similar=("trash can", "laundry basket")),
    # ------------------------------------------------------------------ garage
    _c("bicycle", "wall", "bicycle", (1.6, 1.8), (0.45, 0.55), (0.95, 1.1), {"garage": 0.6, "hallway": 0.04},
       colors=("red", "blue", "black", "green", "silver", "yellow"), materials=("metal",), tags={"thin"}),
    _c("toolbox", "surface", "solid", (0.45, 0.6), (0.2, 0.28), (0.2, 0.28), {"garage": 0.5},
       supports=("workbench", "storage shelf"), colors=("red", "black", "blue", "grey"), materials=("metal",
                                                                                                     "plastic"),
       similar=("suitcase", "cardboard box")),
    _c("workbench", "wall", "workbench", (1.5, 2.0), (0.6, 0.75), (0.85, 0.95), {"garage": 0.7},
       colors=("natural wood", "grey", "tan"), materials=("wood", "metal"), similar=("desk", "dining table")),
    _c("storage shelf", "wall", "open_rack", (0.9, 1.5), (0.4, 0.5), (1.6, 2.0),
       {"garage": 0.8, "laundry room": 0.4, "closet": 0.5}, colors=("grey", "silver", "black", "natural wood"),
       materials=("metal", "wood"), similar=("bookshelf", "shoe rack")),
    _c("lawn mower", "floor", "solid", (0.5, 0.6), (0.6, 0.7), (0.35, 0.45), {"garage": 0.4},
       colors=("red", "green", "orange", "yellow"), materials=("metal", "plastic")),
    _c("cardboard box", "wall", "solid", (0.3, 0.6), (0.3, 0.5), (0.25, 0.5),
       {"garage": 0.6, "closet": 0.4, "office": 0.08, "laundry room": 0.1}, max_count=3,
       colors=("tan", "brown"), materials=("cardboard",), similar=("storage box", "toolbox")),
    _c("ladder", "wall", "ladder", (0.4, 0.5), (0.08, 0.12), (1.8, 2.2), {"garage": 0.35, "laundry room": 0.08},
       colors=("silver", "yellow", "natural wood"), materials=("metal", "wood"), tags={"thin"},
       similar=("broom",)),
    _c("paint can", "surface", "cup", (0.16, 0.18), (0.16, 0.18), (0.18, 0.2), {"garage": 0.3},
       supports=("workbench", "storage shelf"), colors=("white", "blue", "red", "yellow", "grey"),
       materials=("metal",), tags={"small"}, similar=("bucket",)),
    # ------------------------------------------------------------------ hallway / closet
    _c("coat rack", "corner", "coat_rack", (0.4, 0.5), (0.4, 0.5), (1.7, 1.85), {"hallway": 0.4},
       colors=("black", "natural wood", "dark brown", "white"), materials=("wood", "metal"), tags={"thin"},
       similar=("floor lamp",)),
    _c("shoe rack", "wall", "open_rack", (0.6, 1.0), (0.28, 0.35), (0.4, 0.6), {"hallway": 0.5, "closet": 0.3},
       colors=WOODS + ("silver",), similar=("storage shelf", "bench")),
    _c("console table", "wall", "table", (0.8, 1.2), (0.3, 0.4), (0.75, 0.85), {"hallway": 0.4, "living room": 0.1},
       colors=WOODS, similar=("desk", "side table")),
    _c("bench", "wall", "bench", (0.9, 1.4), (0.35, 0.45), (0.42, 0.48),
       {"hallway": 0.3, "bedroom": 0.08, "garage": 0.05}, colors=WOODS, similar=("sofa", "coffee table")),
    _c("umbrella stand", "corner", "cup", (0.2, 0.28), (0.2, 0.28), (0.45, 0.6), {"hallway": 0.25},
       colors=("black", "silver", "white", "dark green"), materials=("metal", "ceramic"), similar=("vase",
                                                                                                  "trash can")),
    _c("shoes", "wall", "solid", (0.22, 0.3), (0.25, 0.32), (0.08, 0.12),
       {"hallway": 0.4, "closet": 0.4, "bedroom": 0.1}, colors=("black", "brown", "white", "red", "blue"),
       materials=("leather", "fabric"), tags={"small"}),
    _c("storage box", "wall", "solid", (0.35, 0.55), (0.3, 0.4), (0.2, 0.35), {"closet": 0.6, "bedroom": 0.08},
       max_count=2, colors=("white", "clear", "grey", "blue", "tan"), materials=("plastic",),
       similar=("cardboard box",)),
    # ------------------------------------------------------------------ everywhere
    _c("ceiling light", "ceiling", "ceiling_light", (0.3, 0.5), (0.3, 0.5), (0.3, 0.5),
       {r: (0.3 if r in ("closet", "garage") else 0.6) for r in ROOM_TYPES}, colors=("white", "cream", "silver",
                                                                                     "gold", "black"),
       materials=("glass", "metal"), similar=("floor lamp",)),
    _c("radiator", "wall", "radiator", (0.6, 1.2), (0.08, 0.12), (0.5, 0.7),
       {"living room": 0.3, "bedroom": 0.3, "bathroom": 0.3, "office": 0.3, "hallway": 0.2, "kitchen": 0.1,
        "dining room": 0.2}, colors=("white", "light grey"), materials=("metal",)),
    _c("air conditioner", "wall_mounted", "solid", (0.7, 0.9), (0.2, 0.25), (0.25, 0.3),
       {"bedroom": 0.2, "living room": 0.2, "office": 0.2}, mount_z=(1.95, 2.05), colors=("white",),
       materials=("plastic",)),
    # placed by the floor plan
    _c("window", "opening", "glass_panel", (0.8, 1.8), (0.04, 0.06), (0.9, 1.4), colors=("white",),
       materials=("glass",), tags={"transparent"}, similar=("glass door", "mirror")),
    _c("glass door", "opening", "glass_panel", (1.6, 2.4), (0.04, 0.06), (2.05, 2.1), colors=("white", "black"),
       materials=("glass",), tags={"transparent"}, similar=("window", "door", "shower")),
    _c("door", "opening", "door_leaf", (0.8, 0.95), (0.04, 0.05), (1.98, 2.02),
       colors=("white", "natural wood", "brown", "grey"), materials=("wood",), tags={"thin"},
       similar=("glass door", "wardrobe")),
]

CATEGORIES: dict[str, Category] = {c.name: c for c in _TABLE}
if len(CATEGORIES) != len(_TABLE):
    raise RuntimeError("duplicate category names in the table")

# anchor -> [(category, relation, probability, (min, max) count)]; relation: around | front | beside | on | above
COMPANIONS: dict[str, list[tuple[str, str, float, tuple[int, int]]]] = {
    "dining table": [("chair", "around", 0.95, (2, 6)), ("plate", "on", 0.3, (1, 3))],
    "kitchen island": [("stool", "front", 0.6, (1, 3))],
    "desk": [("office chair", "front", 0.85, (1, 1)), ("computer monitor", "on", 0.6, (1, 2)),
             ("keyboard", "on", 0.5, (1, 1)), ("desk lamp", "on", 0.35, (1, 1)), ("printer", "on", 0.15, (1, 1))],
    "filing cabinet": [("printer", "on", 0.5, (1, 1))],
    "sofa": [("coffee table", "front", 0.75, (1, 1)), ("side table", "beside", 0.4, (1, 1)),
             ("picture", "above", 0.4, (1, 1)), ("cushion", "on", 0.5, (1, 2))],
    "bed": [("nightstand", "beside", 0.85, (1, 2)), ("pillow", "on", 0.9, (1, 2)), ("picture", "above", 0.3, (1, 1))],
    "nightstand": [("table lamp", "on", 0.6, (1, 1))],
    "tv stand": [("television", "on", 0.9, (1, 1)), ("game console", "on", 0.25, (1, 1))],
    "bathroom sink": [("mirror", "above", 0.85, (1, 1)), ("soap dispenser", "on", 0.5, (1, 1))],
    "toilet": [("toilet paper", "on", 0.5, (1, 1))],
    "washing machine": [("detergent bottle", "on", 0.4, (1, 1))],
    "workbench": [("toolbox", "on", 0.4, (1, 1))],
    "sideboard": [("picture", "above", 0.3, (1, 1))],
    "dresser": [("mirror", "above", 0.3, (1, 1)), ("photo frame", "on", 0.3, (1, 1))],
    "bookshelf": [("book", "on", 0.9, (3, 10))],
    "storage shelf": [("cardboard box", "on", 0.35, (1, 2)), ("paint can", "on", 0.25, (1, 2))],
    "shoe rack": [("shoes", "on", 0.6, (1, 3))],
    "console table": [("mirror", "above", 0.3, (1, 1)), ("vase", "on", 0.3, (1, 1))],
}


def _check_companions() -> None:
    for anchor, items in COMPANIONS.items():
        if anchor not in CATEGORIES:
            raise RuntimeError(f"companion anchor {anchor!r} is not a category")
        for name, relation, p, (lo, hi) in items:
            if name not in CATEGORIES or relation not in ("around", "front", "beside", "on", "above"):
                raise RuntimeError(f"bad companion {name!r} / {relation!r} of {anchor!r}")
            if not (0.0 < p <= 1.0 and 1 <= lo <= hi):
                raise RuntimeError(f"bad companion probability/count for {name!r} of {anchor!r}")


_check_companions()


def categories_for_room(room_type: str) -> list[Category]:
    """Categories a room of this type may hold by affinity (companions and openings not included)."""
    return [c for c in _TABLE if c.rooms.get(room_type, 0.0) > 0.0]


def hard_categories() -> list[str]:
    """Small, thin, reflective or transparent categories (where real detectors fail)."""
    return [c.name for c in _TABLE if c.tags & {"small", "thin", "reflective", "transparent"}]
