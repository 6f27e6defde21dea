"""World settings: the large world's houses and episodes meet their ranges, the default world is the one it
always was, the two never share a house, and the setting travels with a run."""

import hashlib
import json

import numpy as np
import pytest
from goalvlm.cli_args import WORLD_NAMES
from goalvlm.evaluation.houses import episode_statistics, summarise
from goalvlm.sim.episodes import WORLDS, Episode, generate_episode, room_hops, scene_seed
from goalvlm.sim.house import generate_house
from goalvlm.sim.navigation import NavigationGrid

LARGE_SEEDS = [110_000, 110_003, 100_017]

# Default houses and episodes as the generator has always made them: the content hash of the house and a
# digest of the episode's seed and tasks. Any change here changes every default-world result. (Starts and
# geodesics come from the Embree-built navigation grid, whose last digits differ between CPUs: left out.)
DEFAULT_FINGERPRINTS = {
    ("train", 0): ("0ac20a426c8caac5", "de6514bcb2a6f576"),
    ("train", 7): ("8bb9976bad7a000c", "14c9a268f58381a0"),
    ("val", 0): ("9e774da855cc165f", "bcad61588f168ab1"),
    ("val", 3): ("4a2b4c6be34e71e7", "3a5cd2dcee88240e"),
    ("test", 5): ("7433f118e9691bf3", "1f18726ae16c576f"),
}


@pytest.fixture(scope="module")
def large_houses():
    return {seed: generate_house(seed, layout="large") for seed in LARGE_SEEDS}


@pytest.fixture(scope="module")
def large_episodes():
    out = []
    for split, index in (("val", 0), ("val", 1), ("train", 2)):
        episode = generate_episode(split, index, world="large")
        scene = episode.load_scene()
        out.append((episode, scene, episode_statistics(episode, scene)))
    return out


@pytest.mark.parametrize("key", sorted(DEFAULT_FINGERPRINTS))
def test_default_world_houses_and_episodes_are_unchanged(key):
    episode = generate_episode(*key)
    record = episode.to_json()
    digest = hashlib.sha256(json.dumps({"seed": record["seed"], "tasks": record["tasks"]},
                                       sort_keys=True).encode()).hexdigest()
    assert (episode.scene["content_hash"][:16], digest[:16]) == DEFAULT_FINGERPRINTS[key]


@pytest.mark.parametrize("seed", LARGE_SEEDS)
def test_large_houses_have_12_to_20_rooms_on_branching_hallways_within_the_map(large_houses, seed):
    scene = large_houses[seed]
    assert 12 <= len(scene.rooms) <= 20
    assert sum(r.room_type == "hallway" for r in scene.rooms) == 3
    xmin, ymin, xmax, ymax = scene.bounds
    assert max(abs(xmin), abs(ymin), abs(xmax), abs(ymax)) <= 11.0  # inside the 24 m agent map
    area = sum(r.area for r in scene.rooms)
    hull = (xmax - xmin - scene.wall_thickness) * (ymax - ymin - scene.wall_thickness)
    assert area == pytest.approx(hull, rel=1e-3)  # the rooms tile the footprint
    hops = room_hops(scene)
    ids = [r.room_id for r in scene.rooms]
    assert np.isfinite(hops[np.ix_(ids, ids)]).all()  # every room has a way in
    halls = [r.room_id for r in scene.rooms if r.room_type == "hallway"]
    assert all(d.kind == "open" for d in scene.doors if set(d.rooms) <= set(halls))


@pytest.mark.parametrize("seed", LARGE_SEEDS)
def test_large_houses_have_150_to_300_square_metres_navigable_in_one_piece(large_houses, seed):
    nav = NavigationGrid(large_houses[seed])
    area = np.count_nonzero(nav.components == nav.largest_component()) * nav.resolution ** 2
    assert 150.0 <= area <= 300.0
    assert area >= 0.97 * np.count_nonzero(nav.navigable) * nav.resolution ** 2


def test_large_episodes_chain_5_to_10_subtasks_3_to_5_rooms_apart(large_episodes):
    legs = []
    for episode, _, stats in large_episodes:
        assert 5 <= len(episode.tasks) <= 10 and episode.episode_id.startswith("large_")
        assert 3 <= stats["legs"][0]["room_hops"] <= 5  # the first subtask, from the start
        legs += stats["legs"]
    in_range = [3 <= leg["room_hops"] <= 5 for leg in legs]
    assert np.mean(in_range) >= 0.8
    summary = summarise([s for _, _, s in large_episodes])
    assert summary["first_leg"]["geodesic_m"]["mean"] > 10.0 and summary["subtasks"] == len(legs)


def test_a_large_episode_record_rebuilds_its_own_house(large_episodes):
    episode, scene, _ = large_episodes[0]
    back = Episode.from_json(json.loads(json.dumps(episode.to_json())))
    assert back.scene["options"] == {"layout": "large"}
    assert back.load_scene().content_hash() == scene.content_hash()


def test_worlds_and_splits_never_share_a_house():
    ranges = sorted(r for w in WORLDS.values() for r in w.scene_seeds.values())
    for (_, hi), (lo, _) in zip(ranges, ranges[1:], strict=False):
        assert hi <= lo
    assert scene_seed("val", 0, "large") == WORLDS["large"].scene_seeds["val"][0] != scene_seed("val", 0)
    assert tuple(WORLDS) == WORLD_NAMES


def test_bad_world_and_layout_names_are_refused():
    with pytest.raises(ValueError, match="world must be one of"):
        scene_seed("val", 0, "huge")
    with pytest.raises(ValueError, match="layout must be one of"):
        generate_house(0, layout="huge")
    with pytest.raises(ValueError, match=r"\[12, 20\]"):
        generate_house(0, layout="large", n_rooms=8)


def test_the_station_plays_the_large_world_episode_the_evaluation_plays():
    from goalvlm.evaluation.runner import episode_id_for, load_episode
    from goalvlm.runtime.episodes import load_episode as station_episode

    options = {"split": "val", "agents": 2, "seed": None, "world": "large"}
    episode, _ = load_episode(options, 1)
    station = station_episode("val", 1, 2, house="large")
    assert station.episode_id == episode_id_for(options, 1) == "val-0001-large"
    assert [t.to_json() for t in station.episode.tasks] == [t.to_json() for t in episode.tasks]
    assert station.episode.start_poses == episode.start_poses


def test_a_run_records_its_world_and_refuses_to_resume_with_another(tmp_path, capsys):
    from goalvlm.evaluation.cli import build_parser, run_options
    from goalvlm.evaluation.cli import main as eval_main
    from goalvlm.evaluation.report import method_label

    out = tmp_path / "large"
    args = ["--split", "val", "--episodes", "1", "--agents", "1", "--workers", "1", "--step-budget", "2",
            "--max-subtasks", "1", "--quiet", "--trajectory-pictures", "0", "--out", str(out), "--world", "large"]
    assert eval_main(args) == 0
    options = json.loads((out / "run_config.json").read_text())
    assert options["world"] == "large" and method_label(options) == "goalvlm N=1 (first 1 subtasks, large world)"
    assert [p.name for p in (out / "episodes").glob("*.json")] == ["val-0000-large.json"]
    assert "world" not in run_options(build_parser().parse_args(args[:-2]))  # default folders resume as before
    capsys.readouterr()
    assert eval_main(args[:-2]) == 2
    assert "differs in: world" in capsys.readouterr().err
