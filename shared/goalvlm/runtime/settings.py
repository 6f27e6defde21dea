"""Settings of the distributed runtime, read from the environment (``GOALVLM_RUNTIME_<NAME>``).

They sit beside ``GoalVLMConfig`` rather than in it: they are process wiring (ids, timeouts, where the run
folder goes), not parameters of the method, and compose sets them per service in env files.
"""

from __future__ import annotations

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class RuntimeSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="GOALVLM_RUNTIME_", extra="ignore")

    # agent
    agent_id: int | None = Field(default=None, ge=0)  # None: claim the lowest free id among live agents
    fusion_sync: bool = True  # lockstep: wait for the fused map of this step (exact Team semantics)
    fusion_wait_s: float = Field(default=3.0, gt=0)  # longest wait for that fused map
    assignment_wait_s: float = Field(default=3.0, gt=0)  # longest wait for the broker's frontier assignment
    detector_image_format: str = "png"
    # fusion
    fusion_rate_hz: float = Field(default=5.0, gt=0)  # fixed-rate publication (besides the lockstep rounds)
    allocation_window_s: float = Field(default=1.0, gt=0)  # a batch of requests waits this long for stragglers
    # sim
    step_timeout_s: float = Field(default=15.0, gt=0)  # wait for every live agent's command
    barrier_timeout_s: float = Field(default=10.0, gt=0)  # wait for every live agent to take the subtask
    # mission
    split: str = "val"
    episodes: int = Field(default=1, ge=1)
    first_index: int = Field(default=0, ge=0)
    seed: int | None = None
    house: str = "default"  # default | small (goalvlm.runtime.episodes.HOUSES)
    max_subtasks: int | None = Field(default=None, ge=1)  # cut every episode's chain (short runs, tests)
    out: str = "runs/station"
    agent_wait_s: float = Field(default=120.0, gt=0)  # wait for the agents and the sim at the start
    pictures: bool = True
    # shared
    ready_file: str | None = None  # a service touches this file once it is on the bus (launcher, compose)
