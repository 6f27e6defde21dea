"""The benchmarks measure what the station runs: the bus benchmark's map updates are ones a broker takes."""

from __future__ import annotations

from goalvlm.benchmarks import bus
from goalvlm.config import GoalVLMConfig
from goalvlm.serve import import_services_module


def test_the_bus_benchmark_sends_map_updates_with_the_channels_a_fusion_broker_accepts(monkeypatch):
    monkeypatch.setattr(bus, "STEPS", 3)
    cfg = GoalVLMConfig()
    station_channels = import_services_module("services.fusion.app").station_channels
    observations, updates = bus._recorded_steps(cfg)
    assert len(observations) == len(updates) == 3
    assert all(u.channel_names == station_channels(cfg) for u in updates)
    assert updates[-1].channels.shape[0] == len(station_channels(cfg))  # the team channels travel with it
