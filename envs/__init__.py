"""Multi-robot scenarios of the paper as PettingZoo environments and a batched runner.

Three scenarios (``SCENARIOS``): ``"multi_room"``, ``"retrieve_flag"`` and
``"search_rescue"``. Robots are pymunk circles driven by velocity commands, walls
and gates static segments; every step reports per robot its observation, the
named event propositions that fired, the communication graph, and a dense reward
per sub-task (see :mod:`teamdfa.envs.base` for the interface).

Examples:
    >>> import numpy as np
    >>> from teamdfa.envs import make, make_batched
    >>> env = make("multi_room", n_robots=3, start="even")
    >>> observations, infos = env.reset(seed=1)
    >>> env.event_names
    ('Yellow switch', 'Orange switch', 'Violet switch', 'Goal', 'No event')
    >>> batch = make_batched("search_rescue", n_envs=4, seed=0)
    >>> batch.step(np.zeros((4, 4, 2))).events.shape
    (4, 4, 7)
"""

from .base import ArenaConfig, EnvConfigError, Scenario, StepResult
from .batched import SubprocBatchedEnv, make_batched
from .multi_room import MultiRoom, MultiRoomConfig
from .parallel import TeamParallelEnv
from .registry import SCENARIOS, make, make_config, make_scenario, register, registered
from .render import RenderError, record_episode, save_episode
from .retrieve_flag import RetrieveFlag, RetrieveFlagConfig
from .search_rescue import SearchRescue, SearchRescueConfig

__all__ = [
    "SCENARIOS",
    "ArenaConfig",
    "EnvConfigError",
    "MultiRoom",
    "MultiRoomConfig",
    "RenderError",
    "RetrieveFlag",
    "RetrieveFlagConfig",
    "Scenario",
    "SearchRescue",
    "SearchRescueConfig",
    "StepResult",
    "SubprocBatchedEnv",
    "TeamParallelEnv",
    "make",
    "make_batched",
    "make_config",
    "make_scenario",
    "record_episode",
    "register",
    "registered",
    "save_episode",
]
