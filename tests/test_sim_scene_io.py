"""The scene contract: box-room helper, save/load round trip, glb + JSON round trip, external glb loading."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from goalvlm.perception import InstanceInfo
from goalvlm.sim import Scene, make_box_room_scene
from goalvlm.sim.house import generate_house
from scipy.spatial import cKDTree


def _assert_same_scene(a: Scene, b: Scene) -> None:
    assert np.array_equal(a.mesh.vertices, b.mesh.vertices)
    assert np.array_equal(a.mesh.faces, b.mesh.faces)
    assert np.array_equal(a.face_instance, b.face_instance)
    assert np.array_equal(a.face_color, b.face_color)
    assert np.array_equal(a.face_material, b.face_material)
    assert a.rooms == b.rooms and a.doors == b.doors and a.windows == b.windows
    assert a.wall_height == b.wall_height and a.seed == b.seed
    assert sorted(a.instances) == sorted(b.instances)
    for i, inst in a.instances.items():
        other = b.instances[i]
        assert inst.to_json() == other.to_json()
    assert a.content_hash() == b.content_hash()


def test_box_room_layout():
    s = make_box_room_scene()
    assert s.bounds == pytest.approx((-2.1, -2.1, 2.1, 2.1))
    assert s.room_at(0.0, 0.0).room_type == "kitchen"
    assert s.room_at(5.0, 0.0) is None
    assert {i.category for i in s.instances.values()} == {"refrigerator", "dining table", "mug", "mirror"}
    assert set(np.unique(s.face_instance)) == {0, 1, 2, 3, 4}
    assert (s.face_material == 1).any()  # the mirror's glass
    mug, table = s.instances[3], s.instances[2]
    assert mug.bbox_min[2] == pytest.approx(table.bbox_max[2])
    info = mug.to_info()
    assert isinstance(info, InstanceInfo) and info.category == "mug" and info.room == "kitchen"
    assert "white" in info.description and info.attributes["color"] == "white"


def test_surface_points_cover_the_instance():
    s = make_box_room_scene()
    pts = s.instance_surface_points(2, spacing=0.05)
    inst = s.instances[2]
    assert np.all(pts >= inst.bbox_min - 1e-9) and np.all(pts <= inst.bbox_max + 1e-9)
    faces = s.instance_faces(2)
    sub = trimesh.Trimesh(s.mesh.vertices, s.mesh.faces[faces], process=False)
    probe, _ = trimesh.sample.sample_surface(sub, 2000, seed=0)
    gap, _ = cKDTree(pts).query(probe)
    assert gap.max() <= 0.05  # every surface point has a sample within the spacing
    with pytest.raises(KeyError):
        s.instance_surface_points(99)


def test_bad_per_face_arrays_are_rejected():
    s = make_box_room_scene()
    with pytest.raises(ValueError, match="per-face"):
        Scene(s.mesh, s.face_instance[:-1], s.face_color, s.face_material, s.rooms, s.instances)
    with pytest.raises(ValueError, match="no ObjectInstance"):
        Scene(s.mesh, s.face_instance, s.face_color, s.face_material, s.rooms, {})


def test_save_load_round_trip(tmp_path):
    s = make_box_room_scene()
    s.save(tmp_path / "box")
    _assert_same_scene(s, Scene.load(tmp_path / "box"))
    house = generate_house(3)
    house.save(tmp_path / "house")
    _assert_same_scene(house, Scene.load(tmp_path / "house"))
    assert (tmp_path / "house" / "mesh.ply").stat().st_size > 0


def test_load_detects_corruption_and_missing_files(tmp_path):
    s = make_box_room_scene()
    folder = s.save(tmp_path / "box")
    with np.load(folder / "faces.npz") as f:
        arrays = dict(f)
    arrays["face_instance"] = arrays["face_instance"].copy()
    arrays["face_instance"][0] = 2
    np.savez_compressed(folder / "faces.npz", **arrays)
    with pytest.raises(ValueError, match="geometry hash"):
        Scene.load(folder)
    with pytest.raises(FileNotFoundError):
        Scene.load(tmp_path / "nothing")


def test_glb_round_trip(tmp_path):
    s = make_box_room_scene()
    glb, meta = s.to_glb(tmp_path / "box.glb", tmp_path / "box.json")
    back = Scene.from_glb(glb, meta)
    assert sorted(back.instances) == sorted(s.instances)
    for iid, inst in s.instances.items():
        other = back.instances[iid]
        assert other.category == inst.category and other.description == inst.description
        assert other.attributes == inst.attributes and other.room_type == inst.room_type
        np.testing.assert_allclose(other.bbox_min, inst.bbox_min, atol=1e-5)
        np.testing.assert_allclose(other.bbox_max, inst.bbox_max, atol=1e-5)
        assert len(back.instance_faces(iid)) == len(s.instance_faces(iid))
        a = np.unique(s.face_color[s.instance_faces(iid)], axis=0)
        b = np.unique(back.face_color[back.instance_faces(iid)], axis=0)
        assert np.array_equal(a, b)
        assert np.array_equal(np.sort(s.face_material[s.instance_faces(iid)]),
                              np.sort(back.face_material[back.instance_faces(iid)]))
    np.testing.assert_allclose(back.bounds, s.bounds, atol=1e-5)
    assert back.rooms == s.rooms and back.wall_height == s.wall_height


def test_external_glb_y_up_with_names_and_scale(tmp_path):
    # A y-up file in centimetres, as a DCC tool would write it: a floor slab and one chair-like box.
    floor = trimesh.creation.box(extents=(400.0, 10.0, 300.0))
    floor.apply_translation((0.0, -5.0, 0.0))
    chair = trimesh.creation.box(extents=(50.0, 90.0, 50.0))
    chair.apply_translation((100.0, 45.0, -50.0))  # glTF -z is world +y
    chair.visual.face_colors = (200, 30, 30, 255)
    ts = trimesh.Scene()
    ts.add_geometry(floor, node_name="Floor", geom_name="FloorMesh")
    ts.add_geometry(chair, node_name="Chair_01", geom_name="ChairMesh")
    glb = tmp_path / "ext.glb"
    glb.write_bytes(ts.export(file_type="glb"))
    meta = {"format": "goalvlm.scene-glb", "version": 1, "up_axis": "y", "unit_scale": 0.01, "floor_z": 0.0,
            "rooms": [{"room_id": 1, "room_type": "living room", "bounds": [-2, -1.5, 2, 1.5]}],
            "objects": [{"node": "Chair_01", "instance_id": 5, "category": "chair", "description": "the red chair"}]}
    (tmp_path / "ext.json").write_text(json.dumps(meta))
    s = Scene.from_glb(glb, tmp_path / "ext.json")
    chair_inst = s.instances[5]
    np.testing.assert_allclose(chair_inst.bbox_min, [0.75, 0.25, 0.0], atol=1e-5)
    np.testing.assert_allclose(chair_inst.bbox_max, [1.25, 0.75, 0.9], atol=1e-5)
    assert chair_inst.room_id == 1 and chair_inst.room_type == "living room"  # found from its centre
    assert tuple(s.face_color[s.instance_faces(5)][0]) == (200, 30, 30)
    assert set(np.unique(s.face_instance)) == {0, 5}
    assert s.bounds == pytest.approx((-2.0, -1.5, 2.0, 1.5), abs=1e-5)

    meta["objects"][0]["node"] = "Sofa"
    (tmp_path / "bad.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="not in the file"):
        Scene.from_glb(glb, tmp_path / "bad.json")
    (tmp_path / "wrong.json").write_text(json.dumps({"format": "something else"}))
    with pytest.raises(ValueError, match="expected format"):
        Scene.from_glb(glb, tmp_path / "wrong.json")
