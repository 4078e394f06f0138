"""Scenario registry: ``make(name, **config)`` in the gymnasium style.

Examples:
    >>> from teamdfa.envs import make, SCENARIOS
    >>> SCENARIOS
    ('multi_room', 'retrieve_flag', 'search_rescue')
    >>> env = make("retrieve_flag", n_robots=6, task_flags=("Blue", "Green"))
    >>> observations, infos = env.reset(seed=0)
    >>> len(env.agents), infos["robot_0"]["event_names"]
    (6, ('No event',))
    >>> make("retrieve_flag", pick_radius=-1.0)
    Traceback (most recent call last):
    ...
    teamdfa.envs.base.EnvConfigError: pick_radius must be a finite number > 0, got -1.0
"""

from __future__ import annotations

import dataclasses
from typing import Any

from .base import ArenaConfig, EnvConfigError, Scenario
from .multi_room import MultiRoom
from .parallel import TeamParallelEnv
from .retrieve_flag import RetrieveFlag
from .search_rescue import SearchRescue

__all__ = ["SCENARIOS", "make", "make_config", "make_scenario", "register", "registered"]

#: The built-in scenarios (public, stable names).
SCENARIOS: tuple[str, ...] = ("multi_room", "retrieve_flag", "search_rescue")

_REGISTRY: dict[str, type[Scenario]] = {
    "multi_room": MultiRoom,
    "retrieve_flag": RetrieveFlag,
    "search_rescue": SearchRescue,
}


def register(name: str, scenario_class: type[Scenario]) -> None:
    """Add a scenario class under ``name`` (an existing name is an error)."""
    if name in _REGISTRY:
        raise EnvConfigError(f"scenario {name!r} is already registered")
    if not (isinstance(scenario_class, type) and issubclass(scenario_class, Scenario)):
        raise EnvConfigError(f"{scenario_class!r} is not a Scenario subclass")
    _REGISTRY[name] = scenario_class


def registered() -> tuple[str, ...]:
    """Every registered scenario name (the built-ins first)."""
    return tuple(_REGISTRY)


def scenario_class(name: str) -> type[Scenario]:
    """The batched scenario class registered under ``name``."""
    try:
        return _REGISTRY[name]
    except KeyError:
        raise EnvConfigError(f"unknown scenario {name!r}; known: {registered()}") from None


def make_config(name: str, config: ArenaConfig | None = None, **overrides: Any) -> ArenaConfig:
    """The config of scenario ``name``: defaults, or ``config``, with ``overrides`` applied.

    Raises:
        EnvConfigError: unknown scenario, unknown key, or invalid value (named).
    """
    cls = scenario_class(name).config_class
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise EnvConfigError(f"unknown {name} config key(s) {unknown}; known: {sorted(fields)}")
    if config is None:
        return cls(**overrides)
    if not isinstance(config, cls):
        raise EnvConfigError(f"{name} needs a {cls.__name__}, got {type(config).__name__}")
    return dataclasses.replace(config, **overrides)


def make(
    name: str,
    *,
    render_mode: str | None = None,
    config: ArenaConfig | None = None,
    **overrides: Any,
) -> TeamParallelEnv:
    """A PettingZoo ``ParallelEnv`` of scenario ``name`` (see :func:`make_config`)."""
    cfg = make_config(name, config, **overrides)
    return TeamParallelEnv(scenario_class(name), cfg, render_mode=render_mode)


def make_scenario(
    name: str,
    n_envs: int = 1,
    *,
    seed: int | None = None,
    config: ArenaConfig | None = None,
    **overrides: Any,
) -> Scenario:
    """The batched in-process core of scenario ``name`` with ``n_envs`` copies."""
    cfg = make_config(name, config, **overrides)
    return scenario_class(name)(cfg, n_envs=n_envs, seed=seed)
