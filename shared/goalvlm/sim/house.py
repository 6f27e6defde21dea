"""Procedural houses: floor plan, walls with doors and windows, furniture and small objects.

``generate_house(seed)`` is deterministic (same seed and options -> identical scene, bit for bit) and
takes well under a second.

Floor plan. The footprint is split into a *public zone* at one end (living room, kitchen, dining room;
the kitchen always touches the dining room or the living room), a *private zone* of rooms on one or both
sides of a hallway spine (bedrooms, optionally with a walk-in closet on the outer side, bathrooms,
offices, a laundry room, standalone closets) and optionally a garage at the far end of the hallway.
Small houses (4 rooms) have no hallway: their private rooms open onto the public zone. The layout is
scaled into 60-250 m^2 and clamped to ``max_extent_m`` per side, then rotated/mirrored at random and
centred on the origin. Doors: a minimum spanning tree over the room adjacency graph (shared walls long
enough for a >= 0.9 m opening) with costs that encode plausible connections (every private room opens
onto the hallway, closets onto bedrooms, the garage onto the hallway or kitchen ...), plus extra
openings between public rooms; some public connections become open-plan gaps (the wall removed).
Windows (and glass patio doors) are cut into exterior walls with a glass pane object in the hole.

The ``"large"`` layout (12-20 rooms, scaled into 260-460 m^2 within the same 21.6 m) puts the public
rooms (and maybe the garage) in a column along a spine hallway; two wing hallways branch off the spine,
each with a row of private rooms on both sides. Where two hallways meet the junction is an open gap of
the narrower one's width.

Furnishing. Per room, categories are drawn by room affinity (:mod:`goalvlm.sim.categories`), placed
large first against walls / in corners / free on the floor, with their companions (chairs around a
dining table, nightstands beside a bed, a mirror above a sink); then wall-mounted things, ceiling lights
and finally small things on supporting tops. Every placement is checked: inside the room's interior
(walls excluded), no overlap with what is already there, windows and doorways kept clear, and an L-shaped
free corridor from every doorway to the room centre, so rooms stay walkable. Each instance gets a colour
(name + RGB), a material and a size class, and a description naming its category, colour, a spatial
relation and its room ("the small white mug on the kitchen counter in the kitchen").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.sparse.csgraph import connected_components, minimum_spanning_tree

from goalvlm.sim import furniture as fu
from goalvlm.sim.categories import CATEGORIES, COLORS, COMPANIONS, Category, categories_for_room
from goalvlm.sim.scene import Door, ObjectInstance, Room, Scene, Window

PUBLIC = ("living room", "kitchen", "dining room")
MIN_AREA_M2, MAX_AREA_M2 = 60.0, 250.0
# the large layout: 12-20 rooms; a footprint that fills most of the 24 m map, about 150-300 m^2 navigable
LARGE_ROOMS = (12, 20)
LARGE_MIN_AREA_M2, LARGE_MAX_AREA_M2 = 260.0, 460.0
DOOR_MIN_WIDTH = 0.9
DOOR_HEIGHT = (2.03, 2.1)
WALL_HEIGHT = (2.5, 3.0)

_SLOT_WIDTH = {"bedroom": (3.0, 4.2), "bathroom": (1.9, 2.7), "office": (2.6, 3.5), "laundry room": (1.9, 2.6),
               "closet": (1.5, 2.0)}
_COLUMN_DEPTH = {"bedroom": (3.2, 4.2), "bathroom": (2.0, 2.8), "office": (2.6, 3.4), "laundry room": (2.0, 2.6),
                 "closet": (1.4, 1.8)}
_FLOOR_COLOR = {"kitchen": (205, 200, 190), "bathroom": (222, 224, 228), "laundry room": (195, 195, 188),
                "garage": (128, 128, 126), "closet": (165, 150, 130), "bedroom": (168, 150, 135),
                "hallway": (150, 112, 76), "living room": (158, 118, 80), "dining room": (150, 108, 70),
                "office": (140, 120, 100)}
_WALL_COLORS = [(226, 222, 212), (232, 228, 220), (214, 218, 214), (225, 215, 200), (210, 214, 222),
                (236, 233, 226)]
# Quarter turns that make an object's front (local +y) face into the room from each wall side.
_SIDE_TURNS = {"S": 0, "N": 2, "W": 3, "E": 1}


@dataclass
class _PlanRoom:
    room_type: str
    x0: float
    y0: float
    x1: float
    y1: float


@dataclass
class _Placed:
    iid: int
    cat: Category
    lo: np.ndarray
    hi: np.ndarray
    parts: list[fu.Part]
    color: str
    material: str
    size: str
    room_id: int
    turns: int = 0
    side: str | None = None
    supports: list[tuple] = field(default_factory=list)  # world: (x0, y0, x1, y1, z, max_h, kind)
    on: int = 0  # supporting instance id
    anchor: int = 0
    relation: str = ""  # companion relation to the anchor
    flat: bool = False
    placement: str = ""  # how it was actually placed (a category's "wall" thing may stand on a shelf)


def generate_house(seed: int, *, layout: str = "default", n_rooms: int | None = None, windows: bool = True,
                   furnish: bool = True, open_plan_prob: float = 0.5, wall_height: float | None = None,
                   wall_thickness: float = 0.12, max_extent_m: float = 21.6, clutter: float = 1.0) -> Scene:
    """A furnished house from ``seed``. Options: ``layout`` ("default": 4-12 rooms around one hallway;
    "large": 12-20 rooms on branching hallways, see ``LAYOUTS``), ``n_rooms`` (in the layout's range,
    default drawn), ``windows``, ``furnish`` (False: empty shell), ``open_plan_prob`` (chance a public
    connection is an open gap), ``wall_height`` (2.5-3.0 m, default drawn), ``wall_thickness``,
    ``max_extent_m`` (house side, at most 21.6 so the walls fit in +-11 m), ``clutter`` (scales the
    probability of every object, 0 = none)."""
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {sorted(LAYOUTS)}, got {layout!r}")
    plan_rooms, lo_rooms, hi_rooms = LAYOUTS[layout]
    if n_rooms is not None and not lo_rooms <= int(n_rooms) <= hi_rooms:
        raise ValueError(f"n_rooms of a {layout} house must be in [{lo_rooms}, {hi_rooms}], got {n_rooms}")
    if not 8.0 <= max_extent_m <= 21.6:
        raise ValueError(f"max_extent_m must be in [8, 21.6] (the map is 24 m wide), got {max_extent_m}")
    if wall_height is not None and not WALL_HEIGHT[0] <= wall_height <= WALL_HEIGHT[1]:
        raise ValueError(f"wall_height must be in {WALL_HEIGHT}, got {wall_height}")
    if not 0.05 <= wall_thickness <= 0.3:
        raise ValueError(f"wall_thickness must be in [0.05, 0.3], got {wall_thickness}")
    if not 0.0 <= open_plan_prob <= 1.0 or clutter < 0.0:
        raise ValueError("open_plan_prob must be in [0, 1] and clutter >= 0")
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, 0x484F555345])
    height = round(float(wall_height) if wall_height is not None else float(rng.uniform(*WALL_HEIGHT)), 4)
    for _ in range(200):
        plan = plan_rooms(rng, n_rooms, max_extent_m, wall_thickness)
        if plan is None:
            continue
        doors = _doors(rng, plan, wall_thickness, open_plan_prob)
        if doors is not None:
            break
    else:  # pragma: no cover - the planner succeeds within a few tries for every room count
        raise RuntimeError(f"could not lay out a house for seed {seed}")
    rooms = [Room(i + 1, r.room_type, (r.x0, r.y0, r.x1, r.y1)) for i, r in enumerate(plan)]
    house = _HouseBuilder(rng, rooms, doors, height, wall_thickness)
    if windows:
        house.add_windows()
    house.add_door_leaves()
    if furnish:
        for room in rooms:
            house.furnish(room, clutter)
    return house.build(seed)


# ------------------------------------------------------------------------------------------ floor plan
def _private_types(rng: np.random.Generator, k: int) -> list[str]:
    types = ["bedroom", "bathroom"][:k]
    pool = ["bedroom", "bathroom", "office", "closet", "laundry room"]
    weights = np.array([3.0, 1.2, 1.2, 1.2, 1.0])
    caps = {"bedroom": 5, "bathroom": 3, "office": 2, "closet": 3, "laundry room": 1}
    while len(types) < k:
        t = pool[int(rng.choice(len(pool), p=weights / weights.sum()))]
        if types.count(t) < caps[t] and (t != "closet" or types.count("closet") < types.count("bedroom") + 1):
            types.append(t)
    return types


def _plan(rng: np.random.Generator, n_rooms: int | None, max_extent: float, t: float) -> list[_PlanRoom] | None:
    n = int(n_rooms) if n_rooms is not None else int(rng.integers(4, 13))
    hall = n >= 5
    public = ["living room", "kitchen"]
    if n >= 9 or (n >= 6 and rng.random() < 0.7):
        public.append("dining room")
    garage = n >= 7 and rng.random() < 0.35
    k = n - len(public) - int(hall) - int(garage)
    private = _private_types(rng, k)
    # Slots along the hallway: a room, or a bedroom with a walk-in closet behind it.
    slots: list[list[str]] = [[t_] for t_ in private if t_ != "closet"]
    for _ in range(private.count("closet")):
        host = next((s for s in slots if s == ["bedroom"]), None)
        if host is not None and rng.random() < 0.75:
            host.append("closet")
        else:
            slots.append(["closet"])
    rng.shuffle(slots)
    rooms: list[_PlanRoom] = []
    if not hall:
        pw = rng.uniform(4.5, 6.5)
        cw = max(rng.uniform(*_SLOT_WIDTH[s[0]]) for s in slots)
        depths = [rng.uniform(*_COLUMN_DEPTH[s[0]]) + (rng.uniform(1.1, 1.4) if len(s) > 1 else 0.0) for s in slots]
        d_total = float(sum(depths))
        ys = np.concatenate([[0.0], np.cumsum(depths)])
        ys[-1] = d_total
        for s, y0, y1 in zip(slots, ys[:-1], ys[1:], strict=True):
            if len(s) > 1:
                split = y1 - rng.uniform(1.1, 1.4)
                rooms += [_PlanRoom(s[0], pw, y0, pw + cw, split), _PlanRoom("closet", pw, split, pw + cw, y1)]
            else:
                rooms.append(_PlanRoom(s[0], pw, y0, pw + cw, y1))
        ks = d_total * rng.uniform(0.38, 0.5)
        if rng.random() < 0.5:
            rooms += [_PlanRoom("kitchen", 0.0, 0.0, pw, ks), _PlanRoom("living room", 0.0, ks, pw, d_total)]
        else:
            rooms += [_PlanRoom("living room", 0.0, 0.0, pw, d_total - ks),
                      _PlanRoom("kitchen", 0.0, d_total - ks, pw, d_total)]
        x_end = pw + cw
    else:
        hw = rng.uniform(1.2, 1.6)
        two_bands = len(slots) >= 4
        bands: list[list[tuple[list[str], float]]] = [[], []]
        lengths = [0.0, 0.0]
        sized = sorted(((s, rng.uniform(*_SLOT_WIDTH[s[0]])) for s in slots), key=lambda sw: -sw[1])
        for s, w in sized:
            b = int(np.argmin(lengths)) if two_bands else 0
            bands[b].append((s, w))
            lengths[b] += w
        for b in bands:
            rng.shuffle(b)
        depth_a = rng.uniform(3.2, 4.4)
        depth_b = rng.uniform(3.2, 4.4) if two_bands else 0.0
        if any(len(s) > 1 for s, _ in bands[0]):
            depth_a = max(depth_a, 3.9)
        if any(len(s) > 1 for s, _ in bands[1]):
            depth_b = max(depth_b, 3.9)
        pw = rng.uniform(4.5, 6.5) if len(public) == 2 else rng.uniform(6.0, 8.5)
        length = max(lengths)
        x_end = pw + length
        ya, yh = depth_a, depth_a + hw
        d_total = yh + depth_b
        for bi, band in enumerate(bands):
            if not band:
                continue
            widths = np.array([w for _, w in band])
            stretchable = np.array([s[0] in ("bedroom", "office", "laundry room") for s, _ in band], dtype=float)
            if stretchable.sum() == 0:
                stretchable[:] = 1.0
            widths = widths + (length - widths.sum()) * stretchable * widths / (stretchable * widths).sum()
            xs = pw + np.concatenate([[0.0], np.cumsum(widths)])
            xs[-1] = x_end
            for (s, _), x0, x1 in zip(band, xs[:-1], xs[1:], strict=True):
                outer0, outer1 = (0.0, ya) if bi == 0 else (yh, d_total)
                if len(s) > 1:
                    c = rng.uniform(1.1, 1.4)
                    if bi == 0:
                        rooms += [_PlanRoom("closet", x0, 0.0, x1, c), _PlanRoom(s[0], x0, c, x1, ya)]
                    else:
                        rooms += [_PlanRoom(s[0], x0, yh, x1, d_total - c), _PlanRoom("closet", x0, d_total - c, x1,
                                                                                       d_total)]
                else:
                    rooms.append(_PlanRoom(s[0], x0, outer0, x1, outer1))
        rooms.append(_PlanRoom("hallway", pw, ya, x_end, yh))
        if len(public) == 2:
            if two_bands:
                if rng.random() < 0.5:
                    rooms += [_PlanRoom("kitchen", 0.0, 0.0, pw, ya), _PlanRoom("living room", 0.0, ya, pw, d_total)]
                else:
                    rooms += [_PlanRoom("living room", 0.0, 0.0, pw, yh), _PlanRoom("kitchen", 0.0, yh, pw, d_total)]
            else:
                kw = pw * rng.uniform(0.4, 0.5)
                rooms += [_PlanRoom("kitchen", 0.0, 0.0, kw, d_total), _PlanRoom("living room", kw, 0.0, pw, d_total)]
        else:
            kx = pw * rng.uniform(0.4, 0.55)
            first, second = ("kitchen", "dining room") if rng.random() < 0.5 else ("dining room", "kitchen")
            if two_bands:
                if rng.random() < 0.5:
                    rooms += [_PlanRoom("living room", 0.0, 0.0, pw, yh), _PlanRoom(first, 0.0, yh, kx, d_total),
                              _PlanRoom(second, kx, yh, pw, d_total)]
                else:
                    rooms += [_PlanRoom("living room", 0.0, ya, pw, d_total), _PlanRoom(first, 0.0, 0.0, kx, ya),
                              _PlanRoom(second, kx, 0.0, pw, ya)]
            else:
                ky = d_total * rng.uniform(0.4, 0.55)
                lx = pw * rng.uniform(0.4, 0.5)
                rooms += [_PlanRoom("kitchen", 0.0, 0.0, lx, ky), _PlanRoom("dining room", 0.0, ky, lx, d_total),
                          _PlanRoom("living room", lx, 0.0, pw, d_total)]
        if garage:
            rooms.append(_PlanRoom("garage", x_end, 0.0, x_end + rng.uniform(3.2, 4.5), d_total))
            x_end = rooms[-1].x1

    return _fit_plan(rng, rooms, x_end, d_total, max_extent, (MIN_AREA_M2, MAX_AREA_M2))


def _fit_plan(rng: np.random.Generator, rooms: list[_PlanRoom], width: float, depth: float, max_extent: float,
              area_range: tuple[float, float]) -> list[_PlanRoom] | None:
    """The plan scaled into ``area_range`` (each side clamped to ``max_extent``), turned and mirrored at
    random and centred on the origin; None when a room comes out too narrow or the house too small."""
    area = width * depth
    s = math.sqrt(float(np.clip(area, area_range[0] * 1.02, area_range[1] * 0.98)) / area)
    sx = min(s, max_extent / width)
    sy = min(s, max_extent / depth)
    if width * sx * depth * sy < area_range[0]:
        return None
    swap, fx, fy = rng.random() < 0.5, rng.random() < 0.5, rng.random() < 0.5
    out = []
    for r in rooms:
        xs_ = np.array([r.x0 * sx - width * sx / 2.0, r.x1 * sx - width * sx / 2.0])
        ys_ = np.array([r.y0 * sy - depth * sy / 2.0, r.y1 * sy - depth * sy / 2.0])
        if fx:
            xs_ = -xs_
        if fy:
            ys_ = -ys_
        if swap:
            xs_, ys_ = ys_, xs_
        xs_, ys_ = np.round(np.sort(xs_), 3), np.round(np.sort(ys_), 3)
        out.append(_PlanRoom(r.room_type, float(xs_[0]), float(ys_[0]), float(xs_[1]), float(ys_[1])))
    for r in out:
        min_side = 1.0 if r.room_type == "closet" else 1.3 if r.room_type == "hallway" else 1.8
        if min(r.x1 - r.x0, r.y1 - r.y0) < min_side:
            return None
    return out


def _bands_of(rng: np.random.Generator, slots: list[list[str]], n_bands: int) -> list[list[tuple[list[str], float]]]:
    """Slots dealt, widest first, to the shortest of ``n_bands`` bands, each band then shuffled."""
    bands: list[list[tuple[list[str], float]]] = [[] for _ in range(n_bands)]
    lengths = [0.0] * n_bands
    for s_, w in sorted(((s_, rng.uniform(*_SLOT_WIDTH[s_[0]])) for s_ in slots), key=lambda sw: -sw[1]):
        b = int(np.argmin(lengths))
        bands[b].append((s_, w))
        lengths[b] += w
    for b in bands:
        rng.shuffle(b)
    return bands


def _band_rooms(rng: np.random.Generator, band: list[tuple[list[str], float]], x0: float, length: float,
                y0: float, y1: float, hall_above: bool) -> list[_PlanRoom]:
    """A row of rooms filling ``[x0, x0 + length] x [y0, y1]`` beside a hallway (above it when
    ``hall_above``); a walk-in closet lies behind its bedroom, on the side away from the hallway."""
    widths = np.array([w for _, w in band])
    stretchable = np.array([s_[0] in ("bedroom", "office", "laundry room") for s_, _ in band], dtype=float)
    if stretchable.sum() == 0:
        stretchable[:] = 1.0
    widths = widths + (length - widths.sum()) * stretchable * widths / (stretchable * widths).sum()
    xs = x0 + np.concatenate([[0.0], np.cumsum(widths)])
    xs[-1] = x0 + length
    rooms = []
    for (s_, _), a, b in zip(band, xs[:-1], xs[1:], strict=True):
        if len(s_) > 1:
            c = rng.uniform(1.1, 1.4)
            if hall_above:
                rooms += [_PlanRoom("closet", a, y0, b, y0 + c), _PlanRoom(s_[0], a, y0 + c, b, y1)]
            else:
                rooms += [_PlanRoom(s_[0], a, y0, b, y1 - c), _PlanRoom("closet", a, y1 - c, b, y1)]
        else:
            rooms.append(_PlanRoom(s_[0], a, y0, b, y1))
    return rooms


def _plan_large(rng: np.random.Generator, n_rooms: int | None, max_extent: float,
                t: float) -> list[_PlanRoom] | None:
    """A GOAT-scale plan: a column of public rooms (and maybe the garage) along a spine hallway, from which
    two wing hallways branch, each with a row of private rooms on both sides."""
    n = int(n_rooms) if n_rooms is not None else int(rng.integers(LARGE_ROOMS[0], LARGE_ROOMS[1] + 1))
    garage = n >= 15 and rng.random() < 0.4
    public = ["living room", "kitchen", "dining room"] + (["garage"] if garage else [])
    k = n - len(public) - 3  # the spine and two wing hallways
    private = _private_types(rng, k)
    slots: list[list[str]] = [[t_] for t_ in private if t_ != "closet"]
    for _ in range(private.count("closet")):
        host = next((s_ for s_ in slots if s_ == ["bedroom"]), None)
        if host is not None and rng.random() < 0.75:
            host.append("closet")
        else:
            slots.append(["closet"])
    rng.shuffle(slots)
    bands = _bands_of(rng, slots, 4)
    if any(not b for b in bands):
        return None
    hw = rng.uniform(1.3, 1.6)
    pw = rng.uniform(6.0, 8.0)
    length = max(sum(w for _, w in b) for b in bands)
    x0, x_end = pw + hw, pw + hw + length
    rooms: list[_PlanRoom] = []
    y = 0.0
    for wing in range(2):
        depth_a = max(rng.uniform(3.2, 4.4), 3.9 if any(len(s_) > 1 for s_, _ in bands[2 * wing]) else 0.0)
        depth_b = max(rng.uniform(3.2, 4.4), 3.9 if any(len(s_) > 1 for s_, _ in bands[2 * wing + 1]) else 0.0)
        rooms += _band_rooms(rng, bands[2 * wing], x0, length, y, y + depth_a, hall_above=True)
        rooms.append(_PlanRoom("hallway", x0, y + depth_a, x_end, y + depth_a + hw))
        rooms += _band_rooms(rng, bands[2 * wing + 1], x0, length, y + depth_a + hw, y + depth_a + hw + depth_b,
                             hall_above=False)
        y += depth_a + hw + depth_b
    d_total = y
    rooms.append(_PlanRoom("hallway", pw, 0.0, pw + hw, d_total))
    # the public column: its rooms in a random order along the spine, the living room the largest
    order = [public[int(i)] for i in rng.permutation(len(public))]
    share = {"living room": rng.uniform(1.3, 1.7), "kitchen": 1.0, "dining room": rng.uniform(0.8, 1.1),
             "garage": rng.uniform(0.9, 1.1)}
    cuts = np.concatenate([[0.0], np.cumsum([share[r] for r in order])])
    cuts = cuts / cuts[-1] * d_total
    for r, a, b in zip(order, cuts[:-1], cuts[1:], strict=True):
        rooms.append(_PlanRoom(r, 0.0, float(a), pw, float(b)))
    return _fit_plan(rng, rooms, x_end, d_total, max_extent, (LARGE_MIN_AREA_M2, LARGE_MAX_AREA_M2))


# layout name -> (floor planner, fewest rooms, most rooms)
LAYOUTS = {"default": (_plan, 4, 12), "large": (_plan_large, *LARGE_ROOMS)}


def _shared_segments(rooms: list[_PlanRoom]) -> dict[tuple[int, int], tuple[str, float, float, float]]:
    """(i, j) -> (axis, line coordinate, start, end) of the wall two rooms share."""
    out = {}
    for i, a in enumerate(rooms):
        for j in range(i + 1, len(rooms)):
            b = rooms[j]
            for line, ok in ((a.x1, b.x0 == a.x1), (a.x0, b.x1 == a.x0)):
                if ok:
                    lo, hi = max(a.y0, b.y0), min(a.y1, b.y1)
                    if hi > lo:
                        out[(i, j)] = ("y", line, lo, hi)
            for line, ok in ((a.y1, b.y0 == a.y1), (a.y0, b.y1 == a.y0)):
                if ok:
                    lo, hi = max(a.x0, b.x0), min(a.x1, b.x1)
                    if hi > lo:
                        out[(i, j)] = ("x", line, lo, hi)
    return out


def _pair_cost(a: str, b: str) -> float:
    s = {a, b}
    if "closet" in s:
        other = s - {"closet"} or {"closet"}
        return 0.5 if "bedroom" in other else 2.0 if "hallway" in other else 30.0
    if "hallway" in s:
        return 1.0
    if s <= set(PUBLIC):
        return 1.0
    if "garage" in s:
        return 1.5 if s & {"kitchen", "laundry room", "hallway"} else 20.0
    if "bathroom" in s:
        return 3.0 if "bedroom" in s else 4.0 if "living room" in s else 15.0
    if "living room" in s:
        return 2.0
    return 6.0


def _is_junction(a: _PlanRoom, b: _PlanRoom) -> bool:
    return a.room_type == b.room_type == "hallway"


def _doors(rng: np.random.Generator, rooms: list[_PlanRoom], t: float, open_prob: float) -> list[Door] | None:
    shared = _shared_segments(rooms)
    n = len(rooms)
    margin = t / 2.0 + 0.1
    cost = np.zeros((n, n))
    for (i, j), (_, _, lo, hi) in shared.items():
        # where hallways branch, the junction is the whole width of the narrower one (an open gap)
        junction = _is_junction(rooms[i], rooms[j])
        if hi - lo >= (DOOR_MIN_WIDTH + t if junction else DOOR_MIN_WIDTH + 0.05 + 2 * margin):
            cost[i, j] = _pair_cost(rooms[i].room_type, rooms[j].room_type) + rng.uniform(0.0, 0.3)
    if connected_components(cost + cost.T, directed=False)[0] != 1:
        return None
    tree = minimum_spanning_tree(cost).toarray()
    edges = [(i, j) for i in range(n) for j in range(n) if tree[i, j] > 0]
    for (i, j) in shared:
        pair = {rooms[i].room_type, rooms[j].room_type}
        if cost[i, j] > 0 and tree[i, j] == 0 and pair <= set(PUBLIC) and len(pair) == 2 and rng.random() < 0.5:
            edges.append((i, j))
    doors = []
    for i, j in sorted(edges):
        axis, line, lo, hi = shared[(i, j)]
        pair = {rooms[i].room_type, rooms[j].room_type}
        is_public = pair <= set(PUBLIC) and len(pair) == 2
        if _is_junction(rooms[i], rooms[j]):
            width, center = hi - lo - t, (lo + hi) / 2.0
            kind, dh = "open", 0.0
        elif is_public and rng.random() < open_prob:
            width = hi - lo - t
            center = (lo + hi) / 2.0
            kind, dh = "open", 0.0
        else:
            width = min(rng.uniform(0.9, 1.1 if "garage" in pair else 1.0), hi - lo - 2 * margin - 0.01)
            a, b = lo + margin + width / 2.0, hi - margin - width / 2.0
            if rng.random() < 0.6:
                center = a + rng.uniform(0.0, min(0.3, b - a)) if rng.random() < 0.5 else b - rng.uniform(
                    0.0, min(0.3, b - a))
            else:
                center = rng.uniform(a, b)
            kind, dh = "door", rng.uniform(*DOOR_HEIGHT)
        c = (round(center, 4), line) if axis == "x" else (line, round(center, 4))
        doors.append(Door(len(doors), c, round(float(width), 4), axis, (i + 1, j + 1), kind,
                          round(float(dh), 4) if kind == "door" else 0.0))
    return doors


# ------------------------------------------------------------------------------------------ building
def _overlap_1d(a0: float, a1: float, b0: float, b1: float, gap: float = 0.0) -> bool:
    return a0 < b1 + gap and b0 < a1 + gap


def _boxes_overlap(lo, hi, lo2, hi2, gap: float = 0.0) -> bool:
    return (_overlap_1d(lo[0], hi[0], lo2[0], hi2[0], gap) and _overlap_1d(lo[1], hi[1], lo2[1], hi2[1], gap)
            and lo[2] < hi2[2] - 1e-6 and lo2[2] < hi[2] - 1e-6)


def _rects_overlap(a, b) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


class _HouseBuilder:
    def __init__(self, rng: np.random.Generator, rooms: list[Room], doors: list[Door], height: float, t: float):
        self.rng, self.rooms, self.doors, self.height, self.t = rng, rooms, doors, height, t
        self.windows: list[Window] = []
        self.placed: dict[int, _Placed] = {}
        self.by_room: dict[int, list[_Placed]] = {r.room_id: [] for r in rooms}
        self.next_id = 1
        xs = [r.bounds[0] for r in rooms] + [r.bounds[2] for r in rooms]
        ys = [r.bounds[1] for r in rooms] + [r.bounds[3] for r in rooms]
        self.hull = (min(xs), min(ys), max(xs), max(ys))

    # -------------------------------------------------- per-room geometry
    def interior(self, room: Room) -> tuple[float, float, float, float]:
        x0, y0, x1, y1 = room.bounds
        h = self.t / 2.0
        return (x0 + h, y0 + h, x1 - h, y1 - h)

    def side_info(self, room: Room, side: str):
        """(face coordinate, along-lo, along-hi, openings [(a, b, z0, z1, kind)]) of one wall side."""
        ix0, iy0, ix1, iy1 = self.interior(room)
        x0, y0, x1, y1 = room.bounds
        if side in ("S", "N"):
            line, face, lo, hi, axis = (y0, iy0, ix0, ix1, "x") if side == "S" else (y1, iy1, ix0, ix1, "x")
        else:
            line, face, lo, hi, axis = (x0, ix0, iy0, iy1, "y") if side == "W" else (x1, ix1, iy0, iy1, "y")
        openings = []
        for d in self.doors:
            if room.room_id in d.rooms and d.axis == axis:
                c_line, c_along = (d.center[1], d.center[0]) if axis == "x" else (d.center[0], d.center[1])
                if abs(c_line - line) < 1e-6:
                    top = self.height if d.kind == "open" else d.height
                    openings.append((c_along - d.width / 2, c_along + d.width / 2, 0.0, top, d.kind))
        for w in self.windows:
            if w.room_id == room.room_id and w.axis == axis:
                c_line, c_along = (w.center[1], w.center[0]) if axis == "x" else (w.center[0], w.center[1])
                if abs(c_line - line) < 1e-6:
                    openings.append((c_along - w.width / 2, c_along + w.width / 2, w.sill_z, w.top_z, w.kind))
        return face, lo, hi, openings

    def exterior_sides(self, room: Room) -> list[str]:
        x0, y0, x1, y1 = room.bounds
        hx0, hy0, hx1, hy1 = self.hull
        return [s for s, ok in (("S", y0 == hy0), ("N", y1 == hy1), ("W", x0 == hx0), ("E", x1 == hx1)) if ok]

    def new_id(self) -> int:
        iid = self.next_id
        self.next_id += 1
        return iid

    def _attrs(self, cat: Category) -> tuple[str, str]:
        return str(self.rng.choice(cat.colors)), str(self.rng.choice(cat.materials))

    def _register(self, cat: Category, parts: list[fu.Part], room: Room, color: str, material: str, size: str,
                  **kw) -> _Placed:
        lo = np.min([p.lo for p in parts], axis=0)
        hi = np.max([p.hi for p in parts], axis=0)
        p = _Placed(self.new_id(), cat, lo, hi, parts, color, material, size, room.room_id, **kw)
        self.placed[p.iid] = p
        self.by_room[room.room_id].append(p)
        return p

    # -------------------------------------------------- openings
    def add_windows(self) -> None:
        rng = self.rng
        for room in self.rooms:
            if room.room_type == "closet":
                continue
            p_side = {"hallway": 0.25, "garage": 0.35, "bathroom": 0.6}.get(room.room_type, 0.6)
            glass_door_done = False
            for side in self.exterior_sides(room):
                face, lo, hi, _ = self.side_info(room, side)
                length = hi - lo
                if length < 1.6 or rng.random() > p_side:
                    continue
                glass = (room.room_type in ("living room", "dining room") and not glass_door_done and length >= 3.0
                         and rng.random() < 0.35)
                cat = CATEGORIES["glass door" if glass else "window"]
                if glass:
                    width = rng.uniform(1.6, min(2.4, length - 0.8))
                    sill, top = 0.0, rng.uniform(2.05, 2.1)
                    glass_door_done = True
                else:
                    width = rng.uniform(0.8, min(1.8, length - 0.7))
                    if room.room_type == "bathroom":
                        width = min(width, 0.9)
                        sill = rng.uniform(1.3, 1.5)
                    else:
                        sill = rng.uniform(0.8, 1.0)
                    top = min(rng.uniform(1.95, 2.2), self.height - 0.25)
                center = rng.uniform(lo + 0.35 + width / 2, hi - 0.35 - width / 2)
                x0, y0, x1, y1 = room.bounds
                axis = "x" if side in ("S", "N") else "y"
                line = {"S": y0, "N": y1, "W": x0, "E": x1}[side]
                parts, _ = fu.build_object(cat.shape, width, self.t, top - sill)
                c3 = (center, line, sill) if axis == "x" else (line, center, sill)
                parts = fu.transform_parts(parts, 0 if axis == "x" else 1, c3)
                color, material = self._attrs(cat)
                p = self._register(cat, parts, room, color, material, "medium", side=side,
                                   turns=_SIDE_TURNS[side])
                cxy = (round(center, 4), line) if axis == "x" else (line, round(center, 4))
                self.windows.append(Window(len(self.windows), cxy, round(float(width), 4), axis, room.room_id,
                                           round(float(sill), 4), round(float(top), 4), p.iid,
                                           "glass door" if glass else "window"))

    def add_door_leaves(self) -> None:
        """An opened door leaf flat against the wall beside most doorways (a thin, easily missed object)."""
        rng, cat = self.rng, CATEGORIES["door"]
        for d in self.doors:
            if d.kind != "door" or rng.random() > 0.7:
                continue
            room = self.room(d.rooms[int(rng.integers(0, 2))])
            side = self._side_of_door(room, d)
            face, lo, hi, _ = self.side_info(room, side)
            c_along = d.center[0] if d.axis == "x" else d.center[1]
            w = d.width - 0.05
            options = []
            if c_along - d.width / 2 - w - 0.02 >= lo:
                options.append(c_along - d.width / 2 - 0.01 - w / 2)
            if c_along + d.width / 2 + w + 0.02 <= hi:
                options.append(c_along + d.width / 2 + 0.01 + w / 2)
            if not options:
                continue
            u = options[int(rng.integers(0, len(options)))]
            h = min(d.height - 0.03, 2.02)
            parts, _ = fu.build_object(cat.shape, w, 0.045, h)
            parts = fu.transform_parts(parts, _SIDE_TURNS[side], self._wall_center(side, face, u, 0.045, 0.0))
            lo = np.min([p.lo for p in parts], axis=0)
            hi = np.max([p.hi for p in parts], axis=0)
            if any(self._in_doorway(lo, hi, other) for other in self.doors if other is not d):
                continue
            color, material = self._attrs(cat)
            self._register(cat, parts, room, color, material, "medium", side=side, turns=_SIDE_TURNS[side])

    @staticmethod
    def _in_doorway(lo, hi, d: Door, depth: float = 0.7) -> bool:
        half = np.array([d.width / 2 + 0.1, depth]) if d.axis == "x" else np.array([depth, d.width / 2 + 0.1])
        a, b = np.array(d.center) - half, np.array(d.center) + half
        return bool(np.all(lo[:2] < b) and np.all(a < hi[:2]))

    def room(self, room_id: int) -> Room:
        return self.rooms[room_id - 1]

    def _side_of_door(self, room: Room, d: Door) -> str:
        x0, y0, x1, y1 = room.bounds
        if d.axis == "x":
            return "S" if abs(d.center[1] - y0) < 1e-6 else "N"
        return "W" if abs(d.center[0] - x0) < 1e-6 else "E"

    @staticmethod
    def _wall_center(side: str, face: float, u: float, depth: float, z: float, gap: float = 0.005):
        off = gap + depth / 2.0
        return {"S": (u, face + off, z), "N": (u, face - off, z), "W": (face + off, u, z),
                "E": (face - off, u, z)}[side]

    # -------------------------------------------------- furnishing
    def _keepouts(self, room: Room) -> list[tuple[float, float, float, float]]:
        """L-shaped free corridors from every opening (doors, open-plan gaps, glass doors) to the room centre."""
        ix0, iy0, ix1, iy1 = self.interior(room)
        cx, cy = (ix0 + ix1) / 2.0, (iy0 + iy1) / 2.0
        half = 0.5
        out = []
        for side in "SNWE":
            face, lo, hi, openings = self.side_info(room, side)
            for a, b, z0, _z1, kind in openings:
                if kind == "window" or (kind != "glass door" and z0 > 0.0):
                    continue
                a, b = max(a, lo), min(b, hi)
                u = (a + b) / 2.0
                # Door: its own width (+15 cm each side) straight in; open gap: a strip along it, then a 1 m
                # lane from its middle. Both then run along the room's centre line to the centre.
                span = (a - 0.15, b + 0.15) if kind != "open" else (u - half, u + half)
                if side in ("S", "N"):
                    out.append((span[0], min(face, cy) - 0.01, span[1], max(face, cy) + 0.01))
                    out.append((min(u, cx) - half, cy - half, max(u, cx) + half, cy + half))
                    if kind == "open":
                        out.append((a, min(face, face + (0.9 if side == "S" else -0.9)), b,
                                    max(face, face + (0.9 if side == "S" else -0.9))))
                else:
                    out.append((min(face, cx) - 0.01, span[0], max(face, cx) + 0.01, span[1]))
                    out.append((cx - half, min(u, cy) - half, cx + half, max(u, cy) + half))
                    if kind == "open":
                        out.append((min(face, face + (0.9 if side == "W" else -0.9)), a,
                                    max(face, face + (0.9 if side == "W" else -0.9)), b))
        return out

    def _fits(self, room: Room, lo, hi, placement: str, keepouts, ignore: int = 0, flat: bool = False) -> bool:
        ix0, iy0, ix1, iy1 = self.interior(room)
        eps = 1e-6
        if lo[0] < ix0 - eps or lo[1] < iy0 - eps or hi[0] > ix1 + eps or hi[1] > iy1 + eps:
            return False
        if hi[2] > self.height + (1e-6 if placement == "ceiling" else -0.05):
            return False
        on_floor = placement in ("floor", "wall", "corner")
        if on_floor and not flat:
            rect = (lo[0], lo[1], hi[0], hi[1])
            if any(_rects_overlap(rect, k) for k in keepouts):
                return False
        for p in self.by_room[room.room_id]:
            if p.iid == ignore or p.flat != flat:
                continue
            gap = 0.03 if on_floor and p.cat.placement in ("floor", "wall", "corner") else 0.0
            if _boxes_overlap(lo, hi, p.lo, p.hi, gap):
                return False
        # Windows and doorways: nothing tall in front of a window, nothing hung across an opening.
        for side in "SNWE":
            face, _, _, openings = self.side_info(room, side)
            axis_along = 0 if side in ("S", "N") else 1
            axis_perp = 1 - axis_along
            dist = min(abs(lo[axis_perp] - face), abs(hi[axis_perp] - face))
            if dist > 0.4:
                continue
            for a, b, z0, z1, kind in openings:
                if not _overlap_1d(lo[axis_along], hi[axis_along], a, b, 0.05):
                    continue
                if placement == "wall_mounted" or (kind in ("window", "glass door") and hi[2] > z0 - 0.02 and
                                                   lo[2] < z1):
                    return False
                if kind in ("door", "open") and on_floor and not flat:
                    return False
        return True

    def _size(self, cat: Category) -> tuple[float, float, float, str]:
        u = self.rng.random()
        dims = []
        for lo, hi in cat.size:
            v = float(np.clip(u + self.rng.uniform(-0.15, 0.15), 0.0, 1.0))
            dims.append(lo + v * (hi - lo))
        size = "small" if u < 0.33 else "large" if u > 0.67 else "medium"
        return dims[0], dims[1], dims[2], size

    def _try_place(self, room: Room, cat: Category, keepouts, budget: list[float], anchor: _Placed | None = None,
                   relation: str = "", slot: int = 0, n_slots: int = 1, dims=None, tries: int = 20) -> _Placed | None:
        rng = self.rng
        w, d, h, size = dims if dims is not None else self._size(cat)
        parts0, supports0 = fu.build_object(cat.shape, w, d, h)
        base = min(float(p.lo[2]) for p in parts0)  # stand exactly on the floor / the supporting top
        if base != 0.0:
            parts0 = fu.transform_parts(parts0, 0, (0.0, 0.0, -base))
            supports0 = [(*s_[:4], s_[4] - base, *s_[5:]) for s_ in supports0]
        ix0, iy0, ix1, iy1 = self.interior(room)
        flat = cat.placement == "floor" and h < 0.03
        for _ in range(tries if anchor is None or relation == "on" else 4):
            side = None
            on = 0
            if relation == "on" or (anchor is None and cat.placement == "surface"):
                candidates = ([s + (anchor.iid,) for s in anchor.supports] if anchor is not None else
                              [s + (p.iid,) for p in self.by_room[room.room_id] if p.cat.name in cat.supports
                               for s in p.supports])
                if not candidates:
                    return None
                sup = candidates[int(rng.integers(0, len(candidates)))]
                sx0, sy0, sx1, sy1, sz, max_h, _kind, on = sup
                if h > max_h:
                    continue
                turns = int(rng.integers(0, 4))
                fw, fd = (w, d) if turns % 2 == 0 else (d, w)
                if sx1 - sx0 < fw or sy1 - sy0 < fd:
                    continue
                center = (rng.uniform(sx0 + fw / 2, sx1 - fw / 2), rng.uniform(sy0 + fd / 2, sy1 - fd / 2), sz)
                placement = "surface"
            elif relation == "above" or (anchor is None and cat.placement == "wall_mounted"):
                if anchor is not None:
                    if anchor.side is None:
                        return None
                    side = anchor.side
                    face, lo_a, hi_a, _ = self.side_info(room, side)
                    u = float((anchor.lo[0] + anchor.hi[0]) / 2 if side in ("S", "N") else (anchor.lo[1] +
                                                                                          anchor.hi[1]) / 2)
                    z = float(anchor.hi[2]) + rng.uniform(0.15, 0.35)
                else:
                    side = "SNWE"[int(rng.integers(0, 4))]
                    face, lo_a, hi_a, _ = self.side_info(room, side)
                    if hi_a - lo_a < w + 0.1:
                        continue
                    u = rng.uniform(lo_a + w / 2 + 0.05, hi_a - w / 2 - 0.05)
                    z = rng.uniform(*cat.mount_z)
                turns = _SIDE_TURNS[side]
                center = self._wall_center(side, face, u, d, z, gap=0.002)
                placement = "wall_mounted"
            elif cat.placement == "ceiling":
                turns = 0
                cx, cy = (ix0 + ix1) / 2.0, (iy0 + iy1) / 2.0
                center = (cx, cy, self.height - h)
                placement = "ceiling"
            elif anchor is not None and relation in ("front", "around", "beside"):
                res = self._companion_pose(room, anchor, relation, w, d, slot, n_slots)
                if res is None:
                    return None
                center, turns, side = res
                placement = "floor" if side is None else "wall"
            elif cat.placement in ("wall", "corner"):
                side = "SNWE"[int(rng.integers(0, 4))]
                face, lo_a, hi_a, _ = self.side_info(room, side)
                if hi_a - lo_a < w + 0.02:
                    continue
                if cat.placement == "corner":
                    u = lo_a + w / 2 + 0.01 if rng.random() < 0.5 else hi_a - w / 2 - 0.01
                else:
                    u = rng.uniform(lo_a + w / 2 + 0.01, hi_a - w / 2 - 0.01)
                turns = _SIDE_TURNS[side]
                center = self._wall_center(side, face, u, d, 0.0, gap=0.01)
                placement = cat.placement
            else:  # free-standing on the floor
                turns = int(rng.integers(0, 4))
                fw, fd = (w, d) if turns % 2 == 0 else (d, w)
                m = 0.05 if flat else 0.3
                if ix1 - ix0 < fw + 2 * m or iy1 - iy0 < fd + 2 * m:
                    continue
                center = (rng.uniform(ix0 + m + fw / 2, ix1 - m - fw / 2),
                          rng.uniform(iy0 + m + fd / 2, iy1 - m - fd / 2), 0.0)
                placement = "floor"
            parts = fu.transform_parts(parts0, turns, center)
            lo = np.min([p.lo for p in parts], axis=0)
            hi = np.max([p.hi for p in parts], axis=0)
            if side is not None and placement in ("wall", "corner", "wall_mounted"):
                # Round things are narrower than their nominal depth: push the back flush to the wall.
                shift = self._flush_shift(room, side, lo, hi, 0.002 if placement == "wall_mounted" else 0.01)
                parts = fu.transform_parts(parts, 0, shift)
                lo, hi = lo + shift, hi + shift
                center = tuple(np.asarray(center) + shift)
            footprint = 0.0 if flat or placement not in ("floor", "wall", "corner") else (hi[0] - lo[0]) * (
                hi[1] - lo[1])
            if footprint > budget[0]:
                return None
            if not self._fits(room, lo, hi, placement, keepouts, ignore=on, flat=flat):
                continue
            budget[0] -= footprint
            supports = [self._support_world(s, turns, center) for s in supports0]
            color, material = self._attrs(cat)
            return self._register(cat, parts, room, color, material, size, turns=turns, side=side,
                                  supports=supports, on=on, anchor=anchor.iid if anchor is not None else 0,
                                  relation=relation, flat=flat, placement=placement)
        return None

    def _flush_shift(self, room: Room, side: str, lo, hi, gap: float) -> np.ndarray:
        face = self.side_info(room, side)[0]
        shift = np.zeros(3)
        if side == "S":
            shift[1] = face + gap - lo[1]
        elif side == "N":
            shift[1] = face - gap - hi[1]
        elif side == "W":
            shift[0] = face + gap - lo[0]
        else:
            shift[0] = face - gap - hi[0]
        return shift

    @staticmethod
    def _support_world(s, turns: int, center) -> tuple:
        x0, y0, x1, y1, z, max_h, kind = s
        corners = fu.transform_parts([fu.box([x0, y0, z], [x1, y1, z + 1e-3])], turns, center)[0]
        return (float(corners.lo[0]), float(corners.lo[1]), float(corners.hi[0]), float(corners.hi[1]),
                float(center[2] + z), float(max_h), kind)

    def _companion_pose(self, room: Room, anchor: _Placed, relation: str, w: float, d: float, slot: int,
                        n_slots: int):
        """Centre, quarter turns and wall side of a companion next to ``anchor``."""
        k = anchor.turns % 4
        front = np.array([[0, 1], [-1, 0], [0, -1], [1, 0]][k], dtype=float)  # local +y after the anchor's turn
        right = np.array([front[1], -front[0]])
        c = (anchor.lo[:2] + anchor.hi[:2]) / 2.0
        ext = (anchor.hi[:2] - anchor.lo[:2]) / 2.0
        half_front = float(abs(front) @ ext)
        half_side = float(abs(right) @ ext)
        gap = 0.08
        if relation == "front":
            along = (slot + 0.5) / n_slots * 2.0 - 1.0
            pos = c + front * (half_front + gap + d / 2.0) + right * along * max(0.0, half_side - w / 2.0)
            return (float(pos[0]), float(pos[1]), 0.0), (k + 2) % 4, None
        if relation == "beside":
            sign = 1.0 if slot % 2 == 0 else -1.0
            pos = c + right * sign * (half_side + gap + w / 2.0) - front * (half_front - d / 2.0)
            return (float(pos[0]), float(pos[1]), 0.0), k, anchor.side
        # around: alternate the two long sides of a table, then its ends
        long_x = (anchor.hi[0] - anchor.lo[0]) >= (anchor.hi[1] - anchor.lo[1])
        per_side = max(1, int((2 * (ext[0] if long_x else ext[1])) // 0.62))
        if slot < 2 * per_side:
            side_sign = 1.0 if slot % 2 == 0 else -1.0
            idx = slot // 2
            along = ((idx + 0.5) / per_side * 2.0 - 1.0) * (ext[0] if long_x else ext[1])
            if long_x:
                pos = (c[0] + along, c[1] + side_sign * (ext[1] + gap + d / 2.0))
                turns = 2 if side_sign > 0 else 0
            else:
                pos = (c[0] + side_sign * (ext[0] + gap + d / 2.0), c[1] + along)
                turns = 1 if side_sign > 0 else 3
        else:
            side_sign = 1.0 if slot % 2 == 0 else -1.0
            if long_x:
                pos = (c[0] + side_sign * (ext[0] + gap + d / 2.0), c[1])
                turns = 1 if side_sign > 0 else 3
            else:
                pos = (c[0], c[1] + side_sign * (ext[1] + gap + d / 2.0))
                turns = 2 if side_sign > 0 else 0
        return (float(pos[0]), float(pos[1]), 0.0), turns, None

    def furnish(self, room: Room, clutter: float) -> None:
        rng = self.rng
        keepouts = self._keepouts(room)
        ix0, iy0, ix1, iy1 = self.interior(room)
        budget = [0.45 * (ix1 - ix0) * (iy1 - iy0)]
        wanted: list[Category] = []
        for cat in categories_for_room(room.room_type):
            p = min(1.0, cat.rooms[room.room_type] * clutter)
            for _ in range(cat.max_count):
                if rng.random() >= p:
                    break
                wanted.append(cat)
                p *= 0.5
        order = {"wall": 0, "corner": 0, "floor": 0, "wall_mounted": 1, "ceiling": 2, "surface": 3}

        def key(c: Category):
            w, d, _ = (sum(r) / 2 for r in c.size)
            flat = c.placement == "floor" and c.size[2][1] < 0.03
            return (order[c.placement] + (0.5 if flat else 0.0), -w * d)

        wanted.sort(key=key)
        for cat in wanted:
            placed = self._try_place(room, cat, keepouts, budget)
            if placed is not None:
                self._companions(room, placed, keepouts, budget, clutter)

    def _companions(self, room: Room, anchor: _Placed, keepouts, budget, clutter: float) -> None:
        rng = self.rng
        for name, relation, p, (lo, hi) in COMPANIONS.get(anchor.cat.name, []):
            if rng.random() >= min(1.0, p * clutter):
                continue
            count = int(rng.integers(lo, hi + 1))
            cat = CATEGORIES[name]
            dims = self._size(cat) if relation in ("around", "front") else None
            for slot in range(count):
                placed = self._try_place(room, cat, keepouts, budget, anchor=anchor, relation=relation, slot=slot,
                                         n_slots=count, dims=dims)
                if placed is not None and placed.cat.name in COMPANIONS and relation != "on":
                    self._companions(room, placed, keepouts, budget, clutter)

    # -------------------------------------------------- walls and final assembly
    def _walls(self, b: fu.MeshBuilder) -> None:
        t, hgt = self.t, self.height
        lines: dict[tuple[str, float], list[list[float]]] = {}
        for r in self.rooms:
            x0, y0, x1, y1 = r.bounds
            for key, a, c in ((("x", y0), x0, x1), (("x", y1), x0, x1), (("y", x0), y0, y1), (("y", x1), y0, y1)):
                lines.setdefault(key, []).append([a, c])
        openings: dict[tuple[str, float], list[tuple[float, float, float, float]]] = {}
        for d in self.doors:
            line = d.center[1] if d.axis == "x" else d.center[0]
            along = d.center[0] if d.axis == "x" else d.center[1]
            top = hgt + 1.0 if d.kind == "open" else d.height
            openings.setdefault((d.axis, line), []).append((along - d.width / 2, along + d.width / 2, -1.0, top))
        for w in self.windows:
            line = w.center[1] if w.axis == "x" else w.center[0]
            along = w.center[0] if w.axis == "x" else w.center[1]
            openings.setdefault((w.axis, line), []).append((along - w.width / 2, along + w.width / 2, w.sill_z,
                                                            w.top_z))
        wall_rgb = _WALL_COLORS[int(self.rng.integers(0, len(_WALL_COLORS)))]
        for key in sorted(lines):
            axis, line = key
            ivs = sorted(lines[key])
            merged = [list(ivs[0])]
            for a, c in ivs[1:]:
                if a <= merged[-1][1] + 1e-9:
                    merged[-1][1] = max(merged[-1][1], c)
                else:
                    merged.append([a, c])
            ops = openings.get(key, [])
            for a, c in merged:
                a, c = a - t / 2, c + t / 2
                cuts = sorted({a, c, *[v for o in ops for v in (o[0], o[1]) if a < v < c]})
                for s0, s1 in zip(cuts[:-1], cuts[1:], strict=True):
                    mid = (s0 + s1) / 2.0
                    solid = [(0.0, hgt)]
                    for o0, o1, z0, z1 in ops:
                        if o0 < mid < o1:
                            solid = [seg for lo_, hi_ in solid for seg in ((lo_, min(hi_, z0)), (max(lo_, z1), hi_))
                                     if seg[1] - seg[0] > 1e-6]
                    for z0, z1 in solid:
                        if axis == "x":
                            b.add_box([s0, line - t / 2, z0], [s1, line + t / 2, z1], 0, wall_rgb)
                        else:
                            b.add_box([line - t / 2, s0, z0], [line + t / 2, s1, z1], 0, wall_rgb)

    def build(self, seed: int) -> Scene:
        b = fu.MeshBuilder()
        for r in self.rooms:
            x0, y0, x1, y1 = r.bounds
            b.add_box([x0, y0, -0.05], [x1, y1, 0.0], 0, _FLOOR_COLOR.get(r.room_type, (150, 130, 110)))
        hx0, hy0, hx1, hy1 = self.hull
        h = self.t / 2
        b.add_box([hx0 - h, hy0 - h, self.height], [hx1 + h, hy1 + h, self.height + 0.05], 0, (242, 242, 240))
        self._walls(b)
        instances: dict[int, ObjectInstance] = {}
        descriptions = _Describer(self).describe_all()
        for iid in sorted(self.placed):
            p = self.placed[iid]
            rgb = COLORS[p.color]
            b.add_parts(p.parts, iid, rgb)
            room = self.room(p.room_id)
            attrs = {"color": p.color, "color_rgb": ",".join(str(c) for c in rgb), "material": p.material,
                     "size": p.size, "placement": p.placement or p.cat.placement}
            if p.on:
                attrs["on"] = self.placed[p.on].cat.name
            desc, unique = descriptions[iid]
            attrs["description_unique"] = "yes" if unique else "no"
            instances[iid] = ObjectInstance(iid, p.cat.name, p.room_id, p.lo.copy(), p.hi.copy(), attrs, desc,
                                            room.room_type)
        mesh, fi, fc, fm = b.build()
        return Scene(mesh, fi, fc, fm, list(self.rooms), instances, list(self.doors), round(self.height, 4),
                     seed=int(seed), windows=list(self.windows), wall_thickness=self.t)


class _Describer:
    """Language descriptions: "the [size] <colour> <category> <relation> in the <room>", made unique in the
    house where the attributes allow (material, then a second relation)."""

    def __init__(self, house: _HouseBuilder):
        self.h = house

    def _aabb_dist(self, a: _Placed, b: _Placed) -> float:
        gap = np.maximum(0.0, np.maximum(a.lo[:2] - b.hi[:2], b.lo[:2] - a.hi[:2]))
        return float(np.hypot(*gap))

    def relations(self, p: _Placed) -> list[str]:
        h = self.h
        room_items = [q for q in h.by_room[p.room_id] if q.iid != p.iid]
        out = []
        if p.on:
            out.append(f"on the {h.placed[p.on].cat.name}")
        if p.cat.placement == "wall_mounted":
            below = [q for q in room_items if q.cat.placement in ("wall", "floor") and not q.flat and
                     q.hi[2] <= p.lo[2] + 0.05 and _overlap_1d(q.lo[0], q.hi[0], p.lo[0], p.hi[0]) and
                     _overlap_1d(q.lo[1], q.hi[1], p.lo[1], p.hi[1], 0.3)]
            if below:
                out.append(f"above the {max(below, key=lambda q: q.hi[2]).cat.name}")
        near = sorted((self._aabb_dist(p, q), q.iid, q) for q in room_items
                      if q.cat.placement not in ("surface", "wall_mounted", "ceiling") and not q.flat and q.iid != p.on
                      and q.cat.name not in ("ceiling light", p.cat.name))
        near = [q for dist, _, q in near if dist < 0.8]
        if p.cat.placement == "opening":
            big = [q for q in near if q.cat.placement in ("wall", "floor", "corner")]
            if big:
                out.append(f"behind the {big[0].cat.name}" if p.cat.name == "window" else f"next to the "
                           f"{big[0].cat.name}")
        else:
            out += [f"next to the {q.cat.name}" for q in near[:2] if q.cat.placement != "opening"]
            if any(q.cat.name in ("window", "glass door") for q in near[:3]):
                out.append("next to the window")
        if p.cat.placement == "corner":
            out.append("in the corner")
        if p.cat.placement == "ceiling":
            out.append("on the ceiling")
        if p.cat.placement in ("wall", "wall_mounted") and not out:
            out.append("on the wall" if p.cat.placement == "wall_mounted" else "against the wall")
        if not out:
            out.append("in the middle of the room" if p.cat.placement == "floor" else "")
        return [o for o in out if o]

    def describe_all(self) -> dict[int, tuple[str, bool]]:
        h = self.h
        options: dict[int, list[str]] = {}
        for iid, p in h.placed.items():
            room = h.room(p.room_id).room_type
            size = f"{p.size} " if p.size != "medium" and p.cat.placement != "opening" else ""
            rel = self.relations(p)
            base = f"the {size}{p.color} {p.cat.name}"
            mat = f"the {size}{p.color} {p.material} {p.cat.name}"
            first = rel[0] if rel else ""
            cands = [f"{base} {first} in the {room}", f"{mat} {first} in the {room}"]
            if len(rel) > 1:
                cands.append(f"{mat} {rel[0]} and {rel[1]} in the {room}")
            options[iid] = [" ".join(c.split()) for c in cands]
        chosen = {iid: 0 for iid in options}
        for _ in range(3):
            texts = [options[i][chosen[i]] for i in sorted(options)]
            counts: dict[str, int] = {}
            for t in texts:
                counts[t] = counts.get(t, 0) + 1
            changed = False
            for iid in sorted(options):
                if counts[options[iid][chosen[iid]]] > 1 and chosen[iid] + 1 < len(options[iid]):
                    chosen[iid] += 1
                    changed = True
            if not changed:
                break
        final = {iid: options[iid][chosen[iid]] for iid in options}
        counts = {}
        for t in final.values():
            counts[t] = counts.get(t, 0) + 1
        return {iid: (t, counts[t] == 1) for iid, t in final.items()}
