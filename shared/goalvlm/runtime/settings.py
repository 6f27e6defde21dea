"""Settings of the distributed runtime, read from the environment (``GOALVLM_RUNTIME_<NAME>``).

They sit beside ``GoalVLMConfig`` rather than in it: they are process wiring (ids, timeouts, where the run
folder goes), not parameters of the method, and compose sets them per service in env files. The method's
own settings are ``GOALVLM_<SECTION>__<FIELD>`` (``goalvlm.config``), which this class leaves alone.

Nothing is silently ignored: a ``GOALVLM_RUNTIME_`` variable (any case) that is no field here raises
``UnknownConfigKey`` naming the nearest valid variable, and an unknown keyword argument fails validation.
"""

from __future__ import annotations

import os
from collections.abc import Mapping

from pydantic import Field
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict

from goalvlm.config import RUNTIME_ENV_PREFIX, UnknownConfigKey, nearest_name, unknown_names_message


class RuntimeSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix=RUNTIME_ENV_PREFIX, extra="forbid")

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
    house: str = "default"  # default | small | large (goalvlm.runtime.episodes.HOUSES, WORLD_HOUSES)
    max_subtasks: int | None = Field(default=None, ge=1)  # cut every episode's chain (short runs, tests)
    out: str = "runs/station"
    agent_wait_s: float = Field(default=120.0, gt=0)  # wait for the agents and the sim at the start
    # then until no agent has joined for this long: replicas started together (compose --scale) play from the
    # first episode, not from a later subtask
    team_settle_s: float = Field(default=0.0, ge=0)
    pictures: bool = True
    # shared
    ready_file: str | None = None  # a service touches this file once it is on the bus (launcher, compose)

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        # called on every construction, before any source is read
        check_runtime_environment()
        return (init_settings, env_settings, dotenv_settings, file_secret_settings)


def runtime_env_names() -> list[str]:
    """Every ``GOALVLM_RUNTIME_<NAME>`` variable ``RuntimeSettings`` reads."""
    return [f"{RUNTIME_ENV_PREFIX}{name}".upper() for name in RuntimeSettings.model_fields]


def check_runtime_environment(environ: Mapping[str, str] | None = None) -> None:
    """Raise ``UnknownConfigKey`` for a ``GOALVLM_RUNTIME_`` variable that is no ``RuntimeSettings`` field,
    naming the nearest valid one."""
    environ = os.environ if environ is None else environ
    valid = runtime_env_names()
    unknown = sorted(name for name in environ
                     if name.upper().startswith(RUNTIME_ENV_PREFIX) and name.upper() not in valid)
    if unknown:
        found = [(name, nearest_name(name.upper(), valid)) for name in unknown]
        raise UnknownConfigKey(unknown_names_message("runtime variable", found, "the environment"))
