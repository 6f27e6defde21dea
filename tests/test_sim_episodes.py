import json
import math

import numpy as np
import pytest
from goalvlm.config import GoalVLMConfig
from goalvlm.sim.episodes import (
    MAX_TASKS,
    MIN_TASKS,
    SPLIT_SCENE_SEEDS,
    Episode,
    episode_from_scene,
    generate_episode,
    generate_split,
    load_episodes,
    save_episodes,
    scene_seed,
)
from goalvlm.sim.house import generate_house
from goalvlm.sim.navigation import NavigationGrid
from goalvlm.sim.scene import make_box_room_scene
from goalvlm.sim.world import World


@pytest.fixture(scope="module")
def episodes():
    return {i: generate_episode("val", i, num_agents=3) for i in range(3)}


@pytest.fixture(scope="module")
def scenes(episodes):
    return {i: e.load_scene() for i, e in episodes.items()}


def test_same_arguments_same_episode_other_arguments_other_episode(episodes):
    again = generate_episode("val", 1, num_agents=3)
    assert again.to_json() == episodes[1].to_json()
    assert episodes[0].to_json()["tasks"] != episodes[1].to_json()["tasks"]
    reseeded = generate_episode("val", 1, num_agents=3, seed=7)
    assert reseeded.scene["seed"] == episodes[1].scene["seed"]  # same house, other sampling
    assert reseeded.start_poses != episodes[1].start_poses


def test_chains_have_5_to_7_valid_subtasks(episodes, scenes):
    for i, ep in episodes.items():
        scene = scenes[i]
        assert MIN_TASKS <= len(ep.tasks) <= MAX_TASKS == 7 and MIN_TASKS == 5
        keys = [(t.kind, tuple(t.instance_ids)) for t in ep.tasks]
        assert all(a != b for a, b in zip(keys, keys[1:], strict=False))  # never the same target twice in a row
        for t in ep.tasks:
            assert t.kind in ("object", "description")
            for iid in t.instance_ids:
                assert scene.instances[iid].category == t.category
            if t.kind == "description":
                assert len(t.instance_ids) == 1
                assert t.description == scene.instances[t.instance_ids[0]].description
                assert sum(inst.description == t.description for inst in scene.instances.values()) == 1
                assert t.goal_text == t.description
            else:
                assert t.goal_text == t.category and not t.description
    kinds = {t.kind for ep in episodes.values() for t in ep.tasks}
    assert kinds == {"object", "description"}


def test_every_target_is_reachable_from_every_start_and_not_trivially_done(episodes, scenes):
    for i, ep in episodes.items():
        nav = NavigationGrid(scenes[i])
        for x, y, _ in ep.start_poses:
            assert nav.is_navigable(x, y)
            for t in ep.tasks:
                d = nav.geodesic_distance((x, y), t.instance_ids, radius=ep.success_radius_m)
                assert math.isfinite(d), (ep.episode_id, t)
        first = ep.tasks[0]
        for x, y, _ in ep.start_poses:
            assert nav.distance_to_instances(x, y, first.instance_ids) > ep.success_radius_m
        np.testing.assert_allclose(
            ep.info["start_geodesic_m"],
            [nav.geodesic_distance(ep.start_poses[0][:2], t.instance_ids) for t in ep.tasks], atol=2e-3)


def test_start_poses_are_near_each_other_and_apart(episodes):
    for ep in episodes.values():
        assert ep.num_agents == 3
        xy = np.array([p[:2] for p in ep.start_poses])
        gaps = np.linalg.norm(xy[:, None] - xy[None], axis=-1)[np.triu_indices(3, 1)]
        assert (gaps >= 2 * 0.17).all()
        assert np.linalg.norm(xy - xy[0], axis=1).max() <= 1.0 + 1e-9


def test_targets_are_spread_through_the_house(episodes, scenes):
    rooms_per_episode = []
    for i, ep in episodes.items():
        rooms = {scenes[i].instances[t.instance_ids[0]].room_id for t in ep.tasks}
        rooms_per_episode.append(len(rooms))
        assert len({t.category for t in ep.tasks}) >= len(ep.tasks) - 1
    assert min(rooms_per_episode) >= 3


def test_split_seed_ranges_are_disjoint_and_documented():
    ranges = sorted(SPLIT_SCENE_SEEDS.values())
    for (_, hi1), (lo2, _) in zip(ranges, ranges[1:], strict=False):
        assert hi1 <= lo2
    assert scene_seed("train", 0) == 0 and scene_seed("val", 0) == 10_000 and scene_seed("test", 0) == 11_000
    assert scene_seed("val", 999) == 10_999
    with pytest.raises(ValueError):
        scene_seed("val", 1000)  # would be a test house
    with pytest.raises(ValueError):
        scene_seed("holdout", 0)
    seeds = {split: {scene_seed(split, i) for i in range(0, 1000, 7)} for split in ("train", "val", "test")}
    assert not (seeds["train"] & seeds["val"]) and not (seeds["val"] & seeds["test"])
    assert not (seeds["train"] & seeds["test"])


def test_json_round_trip_and_scene_check(episodes, tmp_path):
    ep = episodes[2]
    path = ep.save(tmp_path / "ep.json")
    back = Episode.load(path)
    assert back.to_json() == ep.to_json()
    record = json.loads(path.read_text())
    assert record["format"] == "goalvlm.episode" and record["scene"]["seed"] == scene_seed("val", 2)
    assert record["tasks"][0].keys() >= {"kind", "category", "instance_ids", "description"}
    assert back.load_scene().content_hash() == ep.scene["content_hash"]
    many = save_episodes(list(episodes.values()), tmp_path / "val.json")
    assert [e.to_json() for e in load_episodes(many)] == [e.to_json() for e in episodes.values()]
    # a wrong house is refused, not played
    record["scene"]["content_hash"] = "0" * 64
    with pytest.raises(ValueError, match="content hash"):
        Episode.from_json(record).load_scene()
    with pytest.raises(ValueError):
        Episode.from_json({**record, "format": "something"})
    with pytest.raises(ValueError):
        Episode.from_json({k: v for k, v in record.items() if k != "tasks"})


def test_generate_split_and_world_frames_are_deterministic(episodes, scenes):
    eps = generate_split("val", 2, num_agents=3, start=1)
    assert [e.to_json() for e in eps] == [episodes[1].to_json(), episodes[2].to_json()]
    ep = episodes[1]
    frames = []
    for _ in range(2):
        scene = generate_house(ep.scene["seed"])
        world = World(scene, GoalVLMConfig(), num_agents=ep.num_agents, start_poses=ep.start_poses)
        frames.append(world.observe(0))
    via_episode = ep.make_world(GoalVLMConfig())
    assert via_episode.poses == world.poses and via_episode.num_agents == 3
    np.testing.assert_array_equal(frames[0].rgb, frames[1].rgb)
    np.testing.assert_array_equal(frames[0].depth, frames[1].depth)
    np.testing.assert_array_equal(frames[0].instance_ids, frames[1].instance_ids)


def test_a_tiny_scene_still_gets_a_valid_chain():
    ep = episode_from_scene(make_box_room_scene(), "test", 0, num_agents=1)
    assert MIN_TASKS <= len(ep.tasks) <= MAX_TASKS
    assert {i for t in ep.tasks for i in t.instance_ids} <= {1, 2, 3, 4}


def test_every_team_size_plays_the_same_episode():
    # an ablation of the team size must compare the same chains from the same starts: N=1 is N=2's first
    # agent, N=3 is N=2 and a teammate next to them
    two = generate_episode("val", 5, num_agents=2)
    one = generate_episode("val", 5, num_agents=1)
    three = generate_episode("val", 5, num_agents=3)
    assert one.to_json()["tasks"] == two.to_json()["tasks"] == three.to_json()["tasks"]
    assert one.start_poses == two.start_poses[:1] and three.start_poses[:2] == two.start_poses
    x0, y0, _ = two.start_poses[0]
    nav = NavigationGrid(two.load_scene())
    x, y, _ = three.start_poses[2]
    assert 2 * nav.agent_radius + 0.05 <= math.hypot(x - x0, y - y0) <= 1.0
    assert all(math.hypot(x - px, y - py) >= 2 * nav.agent_radius + 0.05 for px, py, _ in two.start_poses)
    assert nav.component_at(x, y) == nav.component_at(x0, y0)
