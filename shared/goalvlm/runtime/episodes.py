"""The episodes the sim and the mission agree on: both rebuild the same one from ``(split, index, seed,
num_agents, house)`` -- the sim to render and move, the mission to judge against ground truth."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

# house sizes: keyword arguments of goalvlm.sim.house.generate_house ("default" is the GOAT-style split house)
HOUSES: dict[str, dict[str, Any]] = {
    "default": {},
    "small": {"n_rooms": 4, "max_extent_m": 12.0},  # short end-to-end runs and tests
}
# whole worlds of goalvlm.sim.episodes.WORLDS (their own houses, seeds and chains), as goalvlm eval --world plays them
WORLD_HOUSES = ("large",)


@dataclass
class LoadedEpisode:
    episode: Any  # goalvlm.sim.episodes.Episode
    scene: Any  # goalvlm.sim.scene.Scene

    @property
    def episode_id(self) -> str:
        return self.episode.episode_id


def load_episode(split: str, index: int, num_agents: int, seed: int | None = None,
                 house: str = "default") -> LoadedEpisode:
    from goalvlm.sim import episodes as ep

    if house not in HOUSES and house not in WORLD_HOUSES:
        raise ValueError(f"unknown house size {house!r}; known: {sorted([*HOUSES, *WORLD_HOUSES])}")
    # the evaluator's name for the same episode, so runs of both compare episode by episode
    name = f"{split}-{index:04d}" if seed is None else f"{split}-s{seed}-{index:04d}"
    if house == "default" or house in WORLD_HOUSES:
        world = "default" if house == "default" else house
        episode = ep.generate_episode(split, index, num_agents=num_agents, seed=seed, world=world)
        episode.episode_id = name if house == "default" else f"{name}-{house}"
        return LoadedEpisode(episode, episode.load_scene())
    from goalvlm.sim.house import generate_house

    scene_seed = ep.scene_seed(split, index)
    scene = generate_house(scene_seed, **HOUSES[house])
    spec = {"generator": ep.HOUSE_GENERATOR, "seed": scene_seed, "options": dict(HOUSES[house])}
    episode = ep.episode_from_scene(scene, split, index, num_agents, seed, scene_spec=spec)
    episode.episode_id = f"{name}-{house}"
    return LoadedEpisode(episode, scene)
