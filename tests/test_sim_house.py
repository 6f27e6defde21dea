"""Procedural houses: determinism, plan ranges, connectivity, walkability, categories and placement rules."""

from __future__ import annotations

import functools

import numpy as np
import pytest
from goalvlm.sim import furniture as fu
from goalvlm.sim.categories import CATEGORIES, COMPANIONS, ROOM_TYPES, hard_categories
from goalvlm.sim.house import generate_house
from scipy import ndimage
from scipy.sparse.csgraph import connected_components

SEEDS = range(30)


@functools.cache
def house(seed: int, **opts):
    return generate_house(seed, **opts)


def test_same_seed_same_house_different_seed_different_house():
    a, b = generate_house(7), generate_house(7)
    assert a.content_hash() == b.content_hash()
    assert np.array_equal(a.mesh.vertices, b.mesh.vertices) and np.array_equal(a.face_instance, b.face_instance)
    assert [i.description for i in a.instances.values()] == [i.description for i in b.instances.values()]
    assert generate_house(8).content_hash() != a.content_hash()


@pytest.mark.parametrize("seed", SEEDS)
def test_plan_ranges_and_frame(seed):
    s = house(seed)
    assert 4 <= len(s.rooms) <= 12
    area = sum(r.area for r in s.rooms)
    assert 60.0 <= area <= 250.0
    xmin, ymin, xmax, ymax = s.bounds
    assert max(abs(xmin), abs(ymin), abs(xmax), abs(ymax)) <= 11.0  # fits the 24 m agent map
    assert abs(xmin + xmax) < 1e-6 and abs(ymin + ymax) < 1e-6  # centred on the origin
    assert s.mesh.vertices[:, 2].min() == pytest.approx(-0.05) and 2.5 <= s.wall_height <= 3.0
    hull = (min(r.bounds[0] for r in s.rooms), min(r.bounds[1] for r in s.rooms),
            max(r.bounds[2] for r in s.rooms), max(r.bounds[3] for r in s.rooms))
    assert area == pytest.approx((hull[2] - hull[0]) * (hull[3] - hull[1]))  # rooms tile the footprint
    assert {r.room_type for r in s.rooms} <= set(ROOM_TYPES)
    for r in s.rooms:
        assert s.room_at(*r.center) is r
    types = [r.room_type for r in s.rooms]
    assert "kitchen" in types and "living room" in types and "bedroom" in types and "bathroom" in types
    for r in s.rooms:
        if r.room_type in ("bathroom", "closet"):
            assert r.area <= 16.0


@pytest.mark.parametrize("n", range(4, 13))
def test_room_count_option(n):
    assert len(generate_house(100 + n, n_rooms=n, furnish=False).rooms) == n


def test_bad_options_are_rejected():
    with pytest.raises(ValueError):
        generate_house(0, n_rooms=3)
    with pytest.raises(ValueError):
        generate_house(0, max_extent_m=30.0)
    with pytest.raises(ValueError):
        generate_house(0, wall_height=4.0)


@pytest.mark.parametrize("seed", SEEDS)
def test_doors_connect_every_room(seed):
    s = house(seed)
    ids = [r.room_id for r in s.rooms]
    index = {rid: i for i, rid in enumerate(ids)}
    adj = np.zeros((len(ids), len(ids)))
    for d in s.doors:
        assert d.width >= 0.9 - 1e-9
        a, b = (s.room(r) for r in d.rooms)
        # the opening lies on the wall the two rooms share
        line = d.center[1] if d.axis == "x" else d.center[0]
        k0, k1 = (1, 3) if d.axis == "x" else (0, 2)
        assert line in (a.bounds[k0], a.bounds[k1]) and line in (b.bounds[k0], b.bounds[k1])
        along = d.center[0] if d.axis == "x" else d.center[1]
        j0, j1 = (0, 2) if d.axis == "x" else (1, 3)
        lo, hi = max(a.bounds[j0], b.bounds[j0]), min(a.bounds[j1], b.bounds[j1])
        assert lo <= along - d.width / 2 and along + d.width / 2 <= hi
        adj[index[d.rooms[0]], index[d.rooms[1]]] = 1
    assert connected_components(adj, directed=False)[0] == 1
    by_type = {r.room_id: r.room_type for r in s.rooms}
    for d in s.doors:
        pair = {by_type[d.rooms[0]], by_type[d.rooms[1]]}
        if d.kind == "open":
            assert pair <= {"kitchen", "dining room", "living room"}
        if "closet" in pair:
            assert pair & {"bedroom", "hallway", "closet"}


def _free_space(s, radius=0.22, res=0.05):
    """Free cells at agent height: walls and objects (not flat ones) between 0.1 m and 1.5 m, dilated."""
    xmin, ymin, xmax, ymax = s.bounds
    shape = (int((ymax - ymin) / res) + 1, int((xmax - xmin) / res) + 1)
    occ = np.zeros(shape, dtype=bool)
    tris = s.mesh.vertices[s.mesh.faces[s.face_instance == 0]]
    normals = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    vertical = np.abs(normals[:, 2]) < 1e-9 * np.linalg.norm(normals, axis=1).clip(1e-12)
    in_band = (tris[:, :, 2].max(1) > 0.1) & (tris[:, :, 2].min(1) < 1.5)
    for tri in tris[vertical & in_band]:  # a vertical wall face projects to a segment on the floor
        xy = tri[:, :2]
        i, j = max(((a, b) for a in range(3) for b in range(a + 1, 3)), key=lambda ab: np.ptp(xy[list(ab)], 0).sum())
        n = int(np.linalg.norm(xy[i] - xy[j]) / (res / 2)) + 2
        seg = np.linspace(xy[i], xy[j], n)
        occ[((seg[:, 1] - ymin) / res).astype(int), ((seg[:, 0] - xmin) / res).astype(int)] = True
    for inst in s.instances.values():
        if inst.bbox_max[2] - inst.bbox_min[2] < 0.03 or inst.bbox_min[2] > 1.5:
            continue
        r0, c0 = int((inst.bbox_min[1] - ymin) / res), int((inst.bbox_min[0] - xmin) / res)
        r1, c1 = int((inst.bbox_max[1] - ymin) / res), int((inst.bbox_max[0] - xmin) / res)
        occ[r0:r1 + 1, c0:c1 + 1] = True
    dist = ndimage.distance_transform_edt(~occ) * res
    return dist > radius, (xmin, ymin, res)


@pytest.mark.parametrize("seed", range(12))
def test_every_room_is_walkable_from_every_other(seed):
    s = house(seed)
    free, (xmin, ymin, res) = _free_space(s)
    labels, _ = ndimage.label(free)
    centre_labels = set()
    for r in s.rooms:
        cx, cy = r.center
        lab = labels[int((cy - ymin) / res), int((cx - xmin) / res)]
        assert lab > 0, f"centre of {r.room_type} {r.room_id} is blocked"
        centre_labels.add(lab)
    assert len(centre_labels) == 1, "some rooms cannot be reached on foot"


@pytest.mark.parametrize("seed", SEEDS)
def test_doorways_stay_clear(seed):
    s = house(seed)
    for d in s.doors:
        if d.kind != "door":
            continue
        half = np.array([d.width / 2, 0.6]) if d.axis == "x" else np.array([0.6, d.width / 2])
        lo, hi = np.array(d.center) - half, np.array(d.center) + half
        for inst in s.instances.values():
            if inst.bbox_max[2] - inst.bbox_min[2] < 0.03 or inst.bbox_min[2] > d.height:
                continue
            overlap = np.all(inst.bbox_min[:2] < hi) and np.all(lo < inst.bbox_max[:2])
            assert not overlap, f"{inst.category} blocks door {d.door_id}"


def test_category_table():
    assert len(CATEGORIES) >= 80
    companion_items = {name for items in COMPANIONS.values() for name, *_ in items}
    for c in CATEGORIES.values():
        assert c.placement == "opening" or any(c.rooms.values()) or c.name in companion_items, c.name
        w, d, h = (sum(r) / 2 for r in c.size)
        parts, _ = fu.build_object(c.shape, w, d, h)
        lo = np.min([p.lo for p in parts], axis=0)
        assert lo[2] >= -1e-9  # nothing below its base
        for s_ in c.supports:
            assert s_ in CATEGORIES
    assert CATEGORIES["refrigerator"].rooms["kitchen"] > 0.8 and CATEGORIES["toilet"].rooms["bathroom"] == 1.0
    assert CATEGORIES["bed"].rooms["bedroom"] == 1.0 and CATEGORIES["sofa"].rooms["living room"] > 0.8
    assert 0.0 < CATEGORIES["sofa"].rooms["bedroom"] < 0.5
    for name in ("book", "photo frame", "mirror", "glass door", "window", "wine glass"):
        assert name in hard_categories()


def test_every_category_is_placed_in_some_house():
    seen = set()
    for seed in range(40):
        seen |= {i.category for i in house(seed).instances.values()}
    for seed in range(20):
        seen |= {i.category for i in house(seed, clutter=2.0).instances.values()}
    assert seen == set(CATEGORIES), sorted(set(CATEGORIES) - seen)


@pytest.mark.parametrize("seed", SEEDS)
def test_placement_rules(seed):
    s = house(seed)
    t = s.wall_thickness
    verts, faces = s.mesh.vertices, s.mesh.faces
    for inst in s.instances.values():
        room = s.room(inst.room_id)
        placement = inst.attributes["placement"]
        x0, y0, x1, y1 = room.bounds
        if placement != "opening":  # inside the room's interior, walls excluded
            assert inst.bbox_min[0] >= x0 + t / 2 - 1e-6 and inst.bbox_max[0] <= x1 - t / 2 + 1e-6
            assert inst.bbox_min[1] >= y0 + t / 2 - 1e-6 and inst.bbox_max[1] <= y1 - t / 2 + 1e-6
            assert inst.bbox_max[2] <= s.wall_height + 1e-6
        if placement == "surface":
            support = next(j for j in s.instances.values() if j.category == inst.attributes["on"]
                           and np.all(j.bbox_min[:2] - 1e-6 <= inst.bbox_min[:2])
                           and np.all(inst.bbox_max[:2] <= j.bbox_max[:2] + 1e-6))
            tri = verts[faces[s.instance_faces(support.instance_id)]]
            flat_at_z = np.all(np.abs(tri[:, :, 2] - inst.bbox_min[2]) < 1e-6, axis=1)
            assert flat_at_z.any(), f"{inst.category} does not stand on a top of the {support.category}"
            cx, cy = inst.center[:2]
            tops = tri[flat_at_z]
            assert np.any((tops[:, :, 0].min(1) <= cx) & (cx <= tops[:, :, 0].max(1)) &
                          (tops[:, :, 1].min(1) <= cy) & (cy <= tops[:, :, 1].max(1)))
        elif placement in ("floor", "wall", "corner"):
            assert inst.bbox_min[2] == pytest.approx(0.0, abs=1e-6)
        if placement in ("wall_mounted", "wall", "corner"):
            faces_in = [x0 + t / 2, x1 - t / 2, y0 + t / 2, y1 - t / 2]
            gaps = [abs(inst.bbox_min[0] - faces_in[0]), abs(inst.bbox_max[0] - faces_in[1]),
                    abs(inst.bbox_min[1] - faces_in[2]), abs(inst.bbox_max[1] - faces_in[3])]
            assert min(gaps) <= 0.02, f"{inst.category} does not touch a wall"
        if placement == "wall_mounted":
            assert inst.bbox_min[2] >= 0.5
        if inst.category in ("picture", "mirror", "whiteboard", "book", "mug", "toilet", "bed", "refrigerator"):
            assert placement == CATEGORIES[inst.category].placement


@pytest.mark.parametrize("seed", SEEDS)
def test_objects_do_not_overlap(seed):
    s = house(seed)
    solid = [i for i in s.instances.values() if CATEGORIES[i.category].placement != "opening"
             and i.bbox_max[2] - i.bbox_min[2] >= 0.03]
    lo = np.array([i.bbox_min for i in solid])
    hi = np.array([i.bbox_max for i in solid])
    overlap = np.all((lo[:, None] < hi[None] - 1e-6) & (lo[None] < hi[:, None] - 1e-6), axis=2)
    np.fill_diagonal(overlap, False)
    for a, b in zip(*np.nonzero(overlap), strict=True):
        ia, ib = solid[a], solid[b]
        # only a thing and what it stands on may share a bounding box (a book inside its bookshelf)
        assert ia.attributes.get("on") == ib.category or ib.attributes.get("on") == ia.category, (
            f"{ia.category} overlaps {ib.category}")


@pytest.mark.parametrize("seed", SEEDS)
def test_attributes_and_descriptions(seed):
    s = house(seed)
    descs = []
    for inst in s.instances.values():
        a = inst.attributes
        assert {"color", "color_rgb", "material", "size", "placement"} <= set(a)
        assert a["size"] in ("small", "medium", "large")
        rgb = [int(v) for v in a["color_rgb"].split(",")]
        assert len(rgb) == 3 and all(0 <= v <= 255 for v in rgb)
        assert inst.category in inst.description
        assert a["color"] in inst.description
        assert f"in the {inst.room_type}" in inst.description
        assert inst.room_type == s.room(inst.room_id).room_type
        descs.append(inst.description)
    unique = sum(1 for i in s.instances.values() if i.attributes["description_unique"] == "yes")
    assert unique >= 0.8 * len(descs)
    for inst in s.instances.values():
        if inst.attributes["description_unique"] == "yes":
            assert descs.count(inst.description) == 1


def test_hard_things_and_materials_exist():
    cats, mats = set(), set()
    for seed in range(10):
        s = house(seed)
        cats |= {i.category for i in s.instances.values()}
        mats |= set(np.unique(s.face_material).tolist())
    assert {"book", "photo frame", "mirror", "window", "glass door", "picture"} <= cats
    assert {0, 1, 2} <= mats  # matte, mirror, glass


def test_tables_have_legs_so_the_space_under_them_is_free():
    s = house(1)
    tables = [i for i in s.instances.values() if i.category in ("dining table", "coffee table", "desk")]
    assert tables
    verts, faces = s.mesh.vertices, s.mesh.faces
    for table in tables:
        tri = verts[faces[s.instance_faces(table.instance_id)]]
        c = table.center
        near_centre = np.all(np.abs(tri[:, :, :2].mean(1) - c[:2]) < 0.15, axis=1)
        low = tri[:, :, 2].max(1) < table.bbox_max[2] - 0.06
        assert not np.any(near_centre & low)
    beds = [i for i in s.instances.values() if i.category == "bed"]
    shelves = [i for i in s.instances.values() if i.category == "bookshelf"]
    for inst in beds + shelves:
        assert len(s.instance_faces(inst.instance_id)) > 12  # composite, not one box


def test_windows_are_glass_panes_in_exterior_walls():
    s = house(2)
    assert s.windows
    for w in s.windows:
        inst = s.instances[w.instance_id]
        assert inst.category == w.kind
        assert (s.face_material[s.instance_faces(w.instance_id)] == 2).any()
        assert w.sill_z < w.top_z <= s.wall_height
