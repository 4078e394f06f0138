"""PettingZoo ``ParallelEnv`` view of one scenario copy.

Each agent acts with a 2D velocity command in ``[-1, 1]^2`` (scaled by
``max_speed``, norm clipped to 1) and observes the ``(obs_dim,)`` float32 vector of
:attr:`TeamParallelEnv.observation_layout`. Per step and agent, ``infos[agent]``
holds:

* ``"events"``: ``(n_events,)`` bool row aligned with :attr:`event_names`;
* ``"event_names"``: the names that fired (``("No event",)`` when none did);
* ``"neighbours"``: agent names within ``comm_radius`` (the graph ``G_k``);
* ``"subtask"``: the agent's assigned sub-task; ``"subtask_rewards"``: a dict of
  the dense reward of every sub-task name; ``"task_reward"``, ``"success"``.

``rewards[agent]`` is the team task reward (``reward="task"``) or the agent's
assigned sub-task reward (``reward="subtask"``). Whole-team arrays are attributes:
:attr:`events` ``(n_agents, n_events)``, :attr:`adjacency` ``(n_agents, n_agents)``,
:meth:`subtask_rewards` ``(n_agents, n_subtasks)``, :meth:`rewards_for`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from .base import ArenaConfig, EnvConfigError, Scenario

__all__ = ["TeamParallelEnv"]


class TeamParallelEnv(ParallelEnv):
    """A PettingZoo parallel environment around a one-copy :class:`Scenario`.

    Args:
        scenario_class: the batched scenario class.
        config: its config.
        render_mode: None or ``"rgb_array"``.

    Reset options: ``{"subtasks": indices | names | "random"}`` assigns sub-tasks
    (other keys are ignored).
    """

    # PettingZoo reads this class-level dict (its API); each instance gets its own copy.
    metadata = {"render_modes": ["rgb_array"], "name": "teamdfa", "is_parallelizable": True}  # noqa: RUF012

    def __init__(
        self, scenario_class: type[Scenario], config: ArenaConfig, render_mode: str | None = None
    ) -> None:
        if render_mode not in (None, "rgb_array"):
            raise EnvConfigError(f"unknown render_mode {render_mode!r}; known: None, 'rgb_array'")
        self.core = scenario_class(config, n_envs=1)
        self.config = config
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "name": f"teamdfa_{scenario_class.name}_v0"}
        self.possible_agents = list(self.core.agents)
        self.agents: list[str] = []
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        high = np.full(self.core.obs_dim, np.float32(1e6), dtype=np.float32)
        obs_space = spaces.Box(-high, high, dtype=np.float32)
        act_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.observation_spaces = {a: obs_space for a in self.possible_agents}
        self.action_spaces = {a: act_space for a in self.possible_agents}
        self._actions = np.zeros((1, self.core.n_agents, 2))
        self._last_task_reward = 0.0
        self._last_success = False

    # Scenario facts, forwarded.
    @property
    def event_names(self) -> tuple[str, ...]:
        """Event proposition names (columns of :attr:`events`), ``"No event"`` last."""
        return self.core.event_names

    @property
    def subtasks(self) -> tuple[str, ...]:
        """Sub-task vocabulary (columns of :meth:`subtask_rewards`)."""
        return self.core.subtasks

    @property
    def observation_layout(self) -> dict[str, slice]:
        """Name -> slice of each observation field."""
        return self.core.observation_layout

    @property
    def events(self) -> np.ndarray:
        """``(n_agents, n_events)`` bool events of the last step."""
        return self.core.events[0].copy()

    @property
    def adjacency(self) -> np.ndarray:
        """``(n_agents, n_agents)`` bool communication graph now."""
        return self.core.adjacency[0].copy()

    def observation_space(self, agent: str) -> spaces.Box:
        """The (shared) observation space."""
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        """The (shared) velocity-command space."""
        return self.action_spaces[agent]

    def subtask_rewards(self) -> np.ndarray:
        """``(n_agents, n_subtasks)`` float32 dense reward of every sub-task, last step."""
        return self.core.subtask_rewards()[0]

    def rewards_for(self, subtask_index: Any) -> np.ndarray:
        """``(n_agents,)`` rewards of the given ``(n_agents,)`` sub-task indices."""
        return self.core.rewards_for(np.asarray(subtask_index)[None])[0]

    def set_subtasks(self, subtasks: Any) -> None:
        """Assign sub-tasks (``(n_agents,)`` indices or names, or ``"random"``)."""
        self.core.set_subtasks(
            subtasks if isinstance(subtasks, str) else np.asarray(subtasks)[None]
        )

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start an episode; returns ``(observations, infos)``."""
        # Other option keys are ignored, as PettingZoo's API test expects.
        subtasks = (options or {}).get("subtasks")
        if subtasks is not None and not isinstance(subtasks, str):
            subtasks = np.asarray(subtasks)[None]
        self.core.reset(seed=seed, subtasks=subtasks)
        self.agents = self.possible_agents[:]
        self._last_task_reward = 0.0
        self._last_success = False
        return self._observations(), self._infos()

    def step(self, actions: dict[str, Any]):
        """Step every live agent; returns ``(obs, rewards, terminations, truncations, infos)``."""
        self._actions[...] = 0.0
        for agent, action in actions.items():
            if agent not in self._index:
                raise EnvConfigError(f"unknown agent {agent!r}; known: {self.possible_agents}")
            self._actions[0, self._index[agent]] = action
        result = self.core.step(self._actions, autoreset=False)
        self._last_task_reward = float(result.task_reward[0])
        self._last_success = bool(result.success[0])
        if self.config.reward == "task":
            rewards = {a: self._last_task_reward for a in self.agents}
        else:
            per_robot = result.subtask_reward[0]
            rewards = {a: float(per_robot[self._index[a]]) for a in self.agents}
        terminated, truncated = bool(result.terminated[0]), bool(result.truncated[0])
        observations = self._observations()
        infos = self._infos()
        terminations = {a: terminated for a in self.agents}
        truncations = {a: truncated for a in self.agents}
        if terminated or truncated:
            self.agents = []
        return observations, rewards, terminations, truncations, infos

    def render(self) -> np.ndarray | None:
        """An ``(H, W, 3)`` uint8 frame in ``rgb_array`` mode (None otherwise)."""
        if self.render_mode is None:
            return None
        return self.core.render(0)

    def close(self) -> None:
        """Nothing to release."""

    def _observations(self) -> dict[str, np.ndarray]:
        obs = self.core.obs[0]
        return {a: obs[self._index[a]].copy() for a in self.agents}

    def _infos(self) -> dict[str, dict[str, Any]]:
        core = self.core
        events = core.events[0]
        adjacency = core.adjacency[0]
        subtask_rewards = core.subtask_rewards()[0]
        infos = {}
        for agent in self.agents:
            i = self._index[agent]
            row = events[i].copy()
            infos[agent] = {
                "events": row,
                "event_names": tuple(
                    n for n, fired in zip(core.event_names, row, strict=True) if fired
                ),
                "neighbours": tuple(self.possible_agents[j] for j in np.flatnonzero(adjacency[i])),
                "subtask": core.subtasks[core.subtask_index[0, i]],
                "subtask_rewards": dict(
                    zip(core.subtasks, subtask_rewards[i].tolist(), strict=True)
                ),
                "task_reward": self._last_task_reward,
                "success": self._last_success,
            }
        return infos
