"""The batched scenario core shared by every teamdfa environment.

A :class:`Scenario` simulates ``n_envs`` copies of one scenario at once (one pymunk
space, see :mod:`teamdfa.envs.physics`) and keeps every quantity as a numpy array
with the copy axis first and the robot axis second. The PettingZoo environment
(:mod:`teamdfa.envs.parallel`) is a ``n_envs=1`` view of it, and the batched runner
(:mod:`teamdfa.envs.batched`) uses it directly.

Each step produces, per copy and robot:

* ``obs``: ``(n_envs, n_agents, obs_dim)`` float32, laid out as
  :attr:`Scenario.observation_layout` says (own position and velocity first, then
  the relative position of *every* candidate target a sub-task may need; the
  policy picks its target from its task automaton's state);
* ``events``: ``(n_envs, n_agents, n_events)`` bool, columns named by
  :attr:`Scenario.event_names`; the last column is ``"No event"``, set exactly
  when no other event fired for that robot in that step;
* ``adjacency``: ``(n_envs, n_agents, n_agents)`` bool, the communication graph
  ``G_k``: robots closer than ``comm_radius`` (no self-loops), rebuilt every step.

Sub-task rewards. :attr:`Scenario.subtasks` is the sub-task vocabulary (for example
``("find Red", ..., "go to switch", "go to goal")``). After each step
:meth:`Scenario.subtask_rewards` is ``(n_envs, n_agents, n_subtasks)``: for every
robot the dense, shaped reward it *would* get if it pursued each sub-task,

    ``shaping_scale * (phi_prev - phi) + reach_bonus * reached - step_penalty``,

with ``phi`` the (geodesic, around walls) distance still to go for that sub-task
and ``reached`` true in the step the robot completes it. :meth:`Scenario.rewards_for`
gathers one sub-task per robot, vectorized; :meth:`Scenario.set_subtasks` stores
an assignment (used for the per-robot reward in :class:`StepResult` and for
rendering). The team-level task reward is the change in the number of task
milestones achieved (gates opened, flags delivered, targets rescued, robots at
their goals); ``success`` is the whole task done.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from .physics import PhysicsBatch

__all__ = ["ArenaConfig", "EnvConfigError", "Scenario", "StepResult"]


class EnvConfigError(ValueError):
    """An environment configuration or argument is invalid; the message names it."""


@dataclass(frozen=True)
class ArenaConfig:
    """Settings shared by every scenario (each scenario's config extends this)."""

    training_only: ClassVar[tuple[str, ...]] = ()
    """Fields that only augment training (evaluation resets them to their defaults)."""

    n_robots: int = 3
    """Number of robots in the team."""
    robot_radius: float = 0.1
    """Robot radius in metres."""
    max_speed: float = 0.5
    """Speed of a unit velocity command in m/s (actions are clipped to norm 1)."""
    dt: float = 0.1
    """Duration of one environment step in seconds."""
    substeps: int = 1
    """Equal physics substeps per environment step."""
    velocity_gain: float = 1.0
    """Fraction of the velocity error the force controller removes per substep."""
    comm_radius: float = 1.5
    """Communication radius in metres: the edges of the graph ``G_k``."""
    max_steps: int = 400
    """Steps after which an episode is truncated."""
    wall_radius: float = 0.02
    """Half thickness of wall and gate segments in metres."""
    collision_slop: float = 0.002
    """Overlap (metres) the contact solver tolerates; keep it small in metre units."""
    solver_iterations: int = 4
    """Impulse solver iterations per substep."""
    cell_size: float = 0.3
    """Pitch in metres of the grid of start and object cells (distinct cells never overlap)."""
    reward: str = "task"
    """Per-robot reward the PettingZoo ``step`` returns: ``"task"`` (the team reward) or
    ``"subtask"`` (each robot's reward for its assigned sub-task)."""
    shaping_scale: float = 1.0
    """Sub-task reward per metre of progress towards the sub-task's target."""
    reach_bonus: float = 1.0
    """Sub-task reward in the step the sub-task is completed."""
    step_penalty: float = 0.0
    """Constant subtracted from every sub-task reward each step."""
    terminate_on_success: bool = True
    """End the episode (terminated) when the whole task is done."""
    event_trigger: str = "edge"
    """When a condition event fires: ``"edge"``, in the step its condition becomes true (a
    robot entering a region, a flag coming within reach); ``"level"``, in every step the
    condition holds, as a labelling function reads propositions, so an event a noisy
    channel dropped fires again in the next step while the robot is still there (the
    paper's Table II: events as signals that can be re-discovered). Disruptions
    (``"Flag lost"``) fire once either way, and sub-task rewards always count the edge.
    Every built-in task automaton, once an event moved it, self-loops on that event until a
    disruption (:func:`teamdfa.automata.repeat_counterexample` finds no word against it),
    so repeats leave its state as the edge left it."""
    layout_seed: int | None = None
    """None: objects (switches, flags, goals, targets, bays) move to random cells at every
    reset; an int: one fixed object layout drawn from this seed (robot starts stay random)."""
    render_scale: int = 80
    """Pixels per metre in ``rgb_array`` frames."""

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise :class:`EnvConfigError` naming the first invalid field."""
        _check_int(self, "n_robots", minimum=1)
        for name in ("robot_radius", "max_speed", "dt", "comm_radius", "cell_size"):
            _check_positive(self, name)
        for name in ("wall_radius", "collision_slop", "shaping_scale", "reach_bonus"):
            _check_positive(self, name, allow_zero=True)
        _check_int(self, "substeps", minimum=1)
        _check_int(self, "max_steps", minimum=1)
        _check_int(self, "solver_iterations", minimum=1)
        _check_int(self, "render_scale", minimum=1)
        if not 0.0 < self.velocity_gain <= 1.0:
            raise EnvConfigError(f"velocity_gain must be in (0, 1], got {self.velocity_gain!r}")
        if self.event_trigger not in ("edge", "level"):
            raise EnvConfigError(
                f"event_trigger must be 'edge' or 'level', got {self.event_trigger!r}"
            )
        if self.reward not in ("task", "subtask"):
            raise EnvConfigError(f"reward must be 'task' or 'subtask', got {self.reward!r}")
        if not isinstance(self.step_penalty, int | float) or math.isnan(self.step_penalty):
            raise EnvConfigError(f"step_penalty must be a number, got {self.step_penalty!r}")
        # A robot moving further than half its radius per substep can tunnel through
        # another robot or a thin wall before a contact exists to stop it.
        travel = self.max_speed * self.dt / self.substeps
        if travel > 0.5 * self.robot_radius + 1e-12:
            raise EnvConfigError(
                f"max_speed * dt / substeps = {travel:.3g} m exceeds half the robot_radius "
                f"({0.5 * self.robot_radius:.3g} m): robots could tunnel; raise substeps"
            )
        if self.cell_size < 2.2 * self.robot_radius:
            raise EnvConfigError(
                f"cell_size {self.cell_size} is below 2.2 * robot_radius: robots in "
                "neighbouring start cells would overlap"
            )
        if self.layout_seed is not None and not isinstance(self.layout_seed, int):
            raise EnvConfigError(f"layout_seed must be an int or None, got {self.layout_seed!r}")


@dataclass
class StepResult:
    """What one batched step returns (arrays are fresh copies).

    With auto-reset, a copy whose episode ended in this step is reset at once:
    ``obs`` and ``adjacency`` are then its new episode's first ones, while
    ``final_obs`` holds the last observation of the ended episode (``None`` when no
    copy ended). Events and rewards always belong to the step just taken.
    """

    obs: np.ndarray
    """``(n_envs, n_agents, obs_dim)`` float32 observations."""
    events: np.ndarray
    """``(n_envs, n_agents, n_events)`` bool event propositions that fired."""
    adjacency: np.ndarray
    """``(n_envs, n_agents, n_agents)`` bool communication graph."""
    task_reward: np.ndarray
    """``(n_envs,)`` float32 team task reward."""
    subtask_reward: np.ndarray
    """``(n_envs, n_agents)`` float32 reward of each robot's assigned sub-task."""
    terminated: np.ndarray
    """``(n_envs,)`` bool: task completed (with ``terminate_on_success``)."""
    truncated: np.ndarray
    """``(n_envs,)`` bool: ``max_steps`` reached."""
    success: np.ndarray
    """``(n_envs,)`` bool: the whole task is done in this step."""
    final_obs: np.ndarray | None = None
    """``(n_envs, n_agents, obs_dim)`` last observations of ended episodes, or None."""


class Scenario:
    """Base class: ``n_envs`` copies of a scenario, stepped together.

    Subclasses set :attr:`name` and :attr:`config_class` and implement the hooks
    ``_build``, ``_reset_copies``, ``_update``, ``_observe``, ``_potential``,
    ``_reached``, ``_progress``, ``_success`` and ``_draw``.

    Args:
        config: the scenario's config dataclass.
        n_envs: number of copies.
        seed: seed of the copies' random generator (placements, random disruptions).
    """

    name: ClassVar[str] = ""
    config_class: ClassVar[type[ArenaConfig]] = ArenaConfig
    #: Observation fields, in order and contiguous, holding ``points - own position``:
    #: the scenario keeps ``self.points`` ``(n_envs, n_points, 2)`` up to date.
    points_fields: ClassVar[tuple[str, ...]] = ()
    #: Whether ``_update`` needs the positions before the physics step.
    _needs_previous_pos: ClassVar[bool] = False
    #: Extra per-robot distance columns a scenario keeps after ``point_dist`` (in the
    #: flat ``_dist_store``, as ``_extra_dist``), so one gather can pick from both.
    _extra_dist_columns: ClassVar[int] = 0

    def __init__(self, config: ArenaConfig, n_envs: int = 1, seed: int | None = None) -> None:
        if not isinstance(config, self.config_class):
            raise EnvConfigError(
                f"{self.name} needs a {self.config_class.__name__}, got {type(config).__name__}"
            )
        if not isinstance(n_envs, int | np.integer) or n_envs < 1:
            raise EnvConfigError(f"n_envs must be a positive int, got {n_envs!r}")
        self.config = config
        self.n_envs = int(n_envs)
        self.n_agents = config.n_robots
        self.rng = np.random.default_rng(seed)
        self.agents: tuple[str, ...] = self._agent_names()
        self.event_names: tuple[str, ...] = (*self._event_names(), "No event")
        self.subtasks: tuple[str, ...] = tuple(self._subtask_names())
        self.arena, walls, gates = self._build()
        self.walls = np.asarray(walls, dtype=np.float64).reshape(-1, 4)
        self.gates = np.asarray(gates, dtype=np.float64).reshape(-1, 4)
        layout: dict[str, slice] = {}
        start = 0
        for field_name, size in (("position", 2), ("velocity", 2), *self._observation_fields()):
            layout[field_name] = slice(start, start + size)
            start += size
        self.observation_layout: dict[str, slice] = layout
        self.obs_dim = start
        E, N = self.n_envs, self.n_agents
        self.physics = PhysicsBatch(
            E,
            N,
            radius=config.robot_radius,
            walls=self.walls,
            gates=self.gates,
            arena=self.arena,
            dt=config.dt,
            substeps=config.substeps,
            wall_radius=config.wall_radius,
            collision_slop=config.collision_slop,
            iterations=config.solver_iterations,
            velocity_gain=config.velocity_gain,
        )
        self.gate_open = np.zeros((E, len(self.gates)), dtype=bool)
        self.obs = np.zeros((E, N, self.obs_dim), dtype=np.float32)
        # Events live in rows padded to whole 8-byte words, so "did any event but
        # "No event" fire" is one masked integer test per word, not a slow numpy
        # reduction over a short axis. ``events`` is the unpadded view.
        K = len(self.event_names)
        words = -(-K // 8)
        self._event_store = np.zeros((E, N, 8 * words), dtype=bool)
        self.events = self._event_store[..., :K]
        self._event_words = self._event_store.view(np.uint64).reshape(E * N, words)
        other = np.zeros(8 * words, dtype=np.uint8)
        other[: K - 1] = 0xFF
        self._other_events = [int(w) for w in other.view(np.uint64)]
        self._any_event = np.zeros(E * N, dtype=np.uint64)
        self._no_event = self._event_store[..., K - 1].reshape(E * N)  # a view, not a copy
        if not np.shares_memory(self._no_event, self._event_store):
            raise RuntimeError("event storage view was copied")
        self.adjacency = np.zeros((E, N, N), dtype=bool)
        self.step_count = np.zeros(E, dtype=np.int64)
        self.subtask_index = np.zeros((E, N), dtype=np.int64)
        self._subtask_rewards = np.zeros((E, N, len(self.subtasks)), dtype=np.float32)
        self._phi = np.zeros((E, N, len(self.subtasks)))
        self._reward_buffer = np.zeros((E, N, len(self.subtasks)))
        self._flat_rows = np.arange(E * N)
        self._reward_rows = self._flat_rows * len(self.subtasks)
        self._reward_index = np.zeros(E * N, dtype=np.int64)
        self._points = self._points_slice()
        n_points = (self._points.stop - self._points.start) // 2
        # Points are handled as complex numbers x + iy (views of the float arrays, no
        # copies): one complex subtraction is the two float subtractions, bit for bit,
        # in a single numpy inner loop instead of one per robot and coordinate.
        self._points_c = self.points.view(np.complex128).reshape(E, n_points)
        self._pos_c = self.physics.pos.view(np.complex128).reshape(E, N)
        self._vel_c = self.physics.vel.view(np.complex128).reshape(E, N)
        self._rel_c = np.zeros((E, N, n_points), dtype=np.complex128)
        self._rel = self._rel_c.view(np.float64)  # (E, N, 2 n_points): x, y per point
        self._rel_square = np.zeros_like(self._rel)
        self._obs_points = _float32_pairs(self.obs, self._points.start, n_points)
        #: ``(n_envs, n_agents, width / 2)`` complex64 views of the observation fields of
        #: even width: writing complex128 positions into one is the float copy, bit for bit.
        self._obs_vectors = {
            name: _float32_pairs(self.obs, field.start, (field.stop - field.start) // 2)
            for name, field in layout.items()
            if (field.stop - field.start) % 2 == 0
        }
        self._obs_position = self._obs_vectors["position"][..., 0]
        self._obs_velocity = self._obs_vectors["velocity"][..., 0]
        # Landmark distances first, contiguous, then a scenario's extra columns: a flat
        # index ``q * n_points + k`` (robot row q) or ``E N n_points + q * extra + c``
        # picks from both.
        extra = self._extra_dist_columns
        self._dist_store = np.zeros(E * N * (n_points + extra))
        #: ``(n_envs, n_agents, n_points)`` robot-landmark distances, this step.
        self.point_dist = self._dist_store[: E * N * n_points].reshape(E, N, n_points)
        #: ``(n_envs, n_agents, extra)`` the scenario's extra distance columns.
        self._extra_dist = self._dist_store[E * N * n_points :].reshape(E, N, extra)
        self._progress_value = np.zeros(E)
        self._not_self = ~np.eye(N, dtype=bool)
        # The graph is computed robot-major, (N, N, E), so numpy's inner loops run
        # over the copies instead of over 2 coordinates or N robots.
        self._pos_t = np.zeros((N, E), dtype=np.complex128)
        self._pair_delta = np.zeros((N, N, E), dtype=np.complex128)
        self._pair_distance = np.zeros((N, N, E))
        self._not_self_t = self._not_self[:, :, None].copy()
        self._pair_adjacency = np.zeros((N, N, E), dtype=bool)
        self._command_square = np.zeros(E * N * 2)
        self._command_scale = np.zeros((E * N, 2))
        self._event_column = {name: i for i, name in enumerate(self.event_names)}
        self._subtask_column = {name: i for i, name in enumerate(self.subtasks)}
        self.reset(seed=None)

    # ------------------------------------------------------------------ public API
    @property
    def pos(self) -> np.ndarray:
        """``(n_envs, n_agents, 2)`` robot positions in each copy's frame (metres)."""
        return self.physics.pos

    @property
    def vel(self) -> np.ndarray:
        """``(n_envs, n_agents, 2)`` robot velocities (m/s)."""
        return self.physics.vel

    def reset(
        self,
        seed: int | None = None,
        env_ids: Sequence[int] | np.ndarray | None = None,
        subtasks: Any = None,
    ) -> np.ndarray:
        """Start new episodes; returns ``(n_envs, n_agents, obs_dim)`` observations.

        Args:
            seed: reseed the generator; with ``env_ids=None`` the physics space is
                rebuilt too, so the same seed gives the same trajectory bit for bit.
            env_ids: copies to reset (all when None).
            subtasks: optional sub-task assignment, as in :meth:`set_subtasks`, or
                ``"random"`` for a uniformly random sub-task per robot.
        """
        if seed is not None:
            self.rng = np.random.default_rng(seed)
            if env_ids is None:
                self.physics.rebuild()
                self.gate_open[...] = False
        ids = np.arange(self.n_envs) if env_ids is None else np.asarray(env_ids, dtype=np.int64)
        self._reset_envs(ids)
        if subtasks is not None:
            self.set_subtasks(subtasks, env_ids=ids)
        return self.obs.copy()

    def step(self, actions: np.ndarray, autoreset: bool = True) -> StepResult:
        """Apply velocity commands to every robot of every copy and advance one step.

        Args:
            actions: ``(n_envs, n_agents, 2)`` commands; a command of norm 1 means
                ``max_speed`` (longer ones are scaled down to norm 1).
            autoreset: reset copies whose episode ended (see :class:`StepResult`).
        """
        cfg = self.config
        E, N = self.n_envs, self.n_agents
        command = np.asarray(actions, dtype=np.float64).reshape(E * N * 2)
        square = np.multiply(command, command, out=self._command_square)
        pair_scale = self._command_scale  # (E N, 2): the same scale for x and y
        scale = np.add(square[0::2], square[1::2], out=pair_scale[:, 0])
        np.maximum(scale, 1.0, out=scale)
        np.sqrt(scale, out=scale)
        np.divide(cfg.max_speed, scale, out=scale)
        pair_scale[:, 1] = scale
        command = command * pair_scale.reshape(-1)
        previous = self.physics.pos.copy() if self._needs_previous_pos else None
        self.physics.step(command.reshape(E, N, 2))
        self.step_count += 1
        self._event_store[...] = False
        self._move_points(previous)
        self._sense()
        self._update(previous)
        self._mark_no_event()
        self.physics.set_gates(self.gate_open)
        self._refresh(sense=False)
        phi = self._potential()
        reward = np.subtract(self._phi, phi, out=self._reward_buffer)
        if cfg.shaping_scale != 1.0:
            reward *= cfg.shaping_scale
        if cfg.reach_bonus == 1.0:
            np.add(reward, self._reached(), out=reward)
        elif cfg.reach_bonus:
            reward += self._reached() * cfg.reach_bonus
        if cfg.step_penalty:
            reward -= cfg.step_penalty
        if cfg.event_trigger == "level":  # after the rewards, which count the edges
            self._hold_events()
            self._mark_no_event()
        self._subtask_rewards[...] = reward
        self._phi = phi
        progress = self._progress()
        task_reward = (progress - self._progress_value).astype(np.float32)
        self._progress_value = progress
        success = self._success()
        terminated = success & cfg.terminate_on_success
        truncated = (self.step_count >= cfg.max_steps) & ~terminated
        result = StepResult(
            obs=self.obs.copy(),
            events=self.events.copy(),
            adjacency=self.adjacency.copy(),
            task_reward=task_reward,
            subtask_reward=self._gather_rewards(self.subtask_index),
            terminated=terminated,
            truncated=truncated,
            success=success,
        )
        if autoreset:
            done = terminated | truncated
            if done.any():
                ids = np.flatnonzero(done)
                result.final_obs = result.obs.copy()
                self._reset_envs(ids)
                result.obs[ids] = self.obs[ids]
                result.adjacency[ids] = self.adjacency[ids]
        return result

    def subtask_rewards(self) -> np.ndarray:
        """``(n_envs, n_agents, n_subtasks)`` float32 rewards of every sub-task, last step."""
        return self._subtask_rewards.copy()

    def rewards_for(self, subtask_index: np.ndarray) -> np.ndarray:
        """Gather each robot's reward for one sub-task each.

        Args:
            subtask_index: ``(n_envs, n_agents)`` (or broadcastable, e.g.
                ``(n_agents,)``) integer indices into :attr:`subtasks`.

        Returns:
            ``(n_envs, n_agents)`` float32 rewards of the last step.
        """
        index = np.asarray(subtask_index)
        if index.shape != (self.n_envs, self.n_agents):
            index = np.broadcast_to(index, (self.n_envs, self.n_agents))
        return self._gather_rewards(index)

    def _gather_rewards(self, index: np.ndarray) -> np.ndarray:
        if index.dtype.kind not in "iu":
            raise EnvConfigError(f"sub-task indices must be integers, got dtype {index.dtype}")
        # One unsigned maximum checks both bounds (a negative index wraps to a huge one).
        unsigned = index.view(f"u{index.itemsize}") if index.dtype.kind == "i" else index
        if index.size and unsigned.max() >= len(self.subtasks):
            raise EnvConfigError(
                f"sub-task index out of range 0..{len(self.subtasks) - 1}: {index.max()}"
            )
        flat_index = np.add(self._reward_rows, index.reshape(-1), out=self._reward_index)
        rewards = self._subtask_rewards.reshape(-1).take(flat_index)
        return rewards.reshape(self.n_envs, self.n_agents)

    def set_subtasks(self, subtasks: Any, env_ids: np.ndarray | None = None) -> None:
        """Assign a sub-task to every robot (by index or name; broadcast to the copies).

        ``"random"`` draws one uniformly per robot from the copies' generator.
        """
        ids = np.arange(self.n_envs) if env_ids is None else np.asarray(env_ids, dtype=np.int64)
        if isinstance(subtasks, str) and subtasks == "random":
            index = self.rng.integers(0, len(self.subtasks), size=(len(ids), self.n_agents))
        else:
            index = self._subtask_indices(subtasks)
        self.subtask_index[ids] = np.broadcast_to(index, (len(ids), self.n_agents))

    def stage_events(
        self, env_ids: Sequence[int] | np.ndarray, words: Sequence[Sequence[Sequence[str]]]
    ) -> np.ndarray:
        """Start copies mid-task, as if their robots had already seen some events.

        For training segments that begin in a later sub-task (paper, Sec. IV-C): copy
        ``env_ids[i]`` is put in a state consistent with ``words[i][r]``, the events
        (names, in order) robot ``r`` has seen. Events that cannot take effect (an
        unknown name, a lift without free carriers) are skipped. The observations,
        rewards' baselines and event detectors follow, so the next step fires only that
        step's events.

        Returns:
            The copies whose state changed (a subset of ``env_ids``); this base scenario
            has no mid-task state to stage and changes none.
        """
        return np.zeros(0, dtype=np.int64)

    def right_of_way(self) -> np.ndarray | None:
        """Per-robot weights for the safety filter's objective, ``(n_envs, n_agents)``.

        A robot with a larger weight changes its command less where robots must give way
        (:meth:`teamdfa.policies.safety.SafetyFilter.solve`'s ``weights``): e.g. one
        carrying a payload through teammates. ``None``, as in this base scenario: every
        robot alike.
        """
        return None

    def keep_out(self, fatal: np.ndarray) -> np.ndarray:
        """Discs each robot must stay out of so that its own motion fires no fatal event.

        Args:
            fatal: ``(n_envs, n_agents, n_events)`` bool, the events each robot must keep
                from happening (e.g. from its copy of the task automaton:
                :func:`teamdfa.automata.fatal_events`).

        Returns:
            ``(n_envs, n_agents, K, 3)`` discs ``(centre x, centre y, radius)``, radius 0
            in unused rows, computed from what the robots observe (never from hidden
            state): the regions where robot ``r`` could fire a fatal event. For
            :meth:`teamdfa.policies.safety.SafetyFilter.solve`'s ``keep_out``. This base
            scenario knows no such region (``K = 0``).
        """
        return np.zeros((self.n_envs, self.n_agents, 0, 3))

    def _landmark_discs(
        self, fatal: np.ndarray, centres: np.ndarray, radius: np.ndarray | float
    ) -> np.ndarray:
        """Keep-out discs for events that fire within ``radius`` of a landmark.

        ``fatal (n_envs, n_agents, K)`` for the K events, ``centres`` broadcastable to
        ``(n_envs, n_agents, K, 2)``, ``radius`` to ``fatal``'s shape (per event ``(K,)``,
        or per copy and event ``(n_envs, 1, K)``) -> ``(n_envs, n_agents, K, 3)`` with
        radius 0 where the event is not fatal for the robot.
        """
        discs = np.zeros((*fatal.shape, 3))
        discs[..., :2] = centres
        discs[..., 2] = np.where(fatal, radius, 0.0)
        return discs

    @staticmethod
    def _deepest(words: Sequence[Sequence[Sequence[str]]]) -> list[tuple[int, Sequence[str]]]:
        """Per copy, ``(robot, word)`` of the robot that has seen the most events."""
        deepest = []
        for team in words:
            robot = max(range(len(team)), key=lambda r: len(team[r])) if len(team) else 0
            deepest.append((robot, team[robot] if len(team) else ()))
        return deepest

    def _restaged(self, ids: np.ndarray) -> None:
        """Observations and reward baselines of copies ``ids`` after their state was staged."""
        self._refresh()
        self._phi[ids] = self._potential()[ids]
        self._progress_value[ids] = self._progress()[ids]

    def event_index(self, name: str) -> int:
        """Column of event ``name`` in ``events``."""
        try:
            return self._event_column[name]
        except KeyError:
            raise EnvConfigError(f"unknown event {name!r}; known: {self.event_names}") from None

    def close(self) -> None:
        """Release nothing (in-process); present for interface parity with workers."""

    def render(self, env_index: int = 0, subtask_colours: Any = None) -> np.ndarray:
        """An ``(H, W, 3)`` uint8 top-down frame of copy ``env_index``.

        Robots are filled with the colour of their current sub-task (from
        :meth:`set_subtasks`, or ``subtask_colours``: per-robot indices or RGB tuples).
        """
        from .render import render_scenario

        return render_scenario(self, env_index, subtask_colours)

    # ------------------------------------------------------------- shared helpers
    def _reset_envs(self, ids: np.ndarray) -> None:
        if len(ids) == 0:
            return
        self.step_count[ids] = 0
        self.gate_open[ids] = False
        positions = self._reset_copies(ids)
        self.physics.set_state(ids, positions)
        self.physics.set_gates(self.gate_open)
        self._event_store[ids] = False
        self.events[ids, :, -1] = True
        self._refresh()
        self._phi[ids] = self._potential()[ids]
        self._progress_value[ids] = self._progress()[ids]
        self._subtask_rewards[ids] = 0.0

    def _sense(self) -> None:
        """Relative landmark positions into ``obs`` and their distances into ``point_dist``."""
        np.subtract(self._points_c[:, None, :], self._pos_c[:, :, None], out=self._rel_c)
        square = np.multiply(self._rel, self._rel, out=self._rel_square)
        np.add(square[..., 0::2], square[..., 1::2], out=self.point_dist)
        np.sqrt(self.point_dist, out=self.point_dist)
        self._hide_points(self._rel)
        np.copyto(self._obs_points, self._rel_c, casting="same_kind")
        self._measure()

    def _refresh(self, sense: bool = True) -> None:
        """Rebuild the communication graph and the observations from the state."""
        if sense:
            self._sense()
        robot_major = self._pos_t  # (N, E) complex positions
        np.copyto(robot_major, self._pos_c.T)
        delta = np.subtract(robot_major[:, None, :], robot_major[None, :, :], out=self._pair_delta)
        square = delta.view(np.float64)  # (N, N, 2E): x, y per copy
        np.multiply(square, square, out=square)
        distance = np.add(square[..., 0::2], square[..., 1::2], out=self._pair_distance)
        pairs = np.less(distance, self.config.comm_radius**2, out=self._pair_adjacency)
        pairs &= self._not_self_t
        np.copyto(self.adjacency, pairs.transpose(2, 0, 1))
        np.copyto(self._obs_position, self._pos_c, casting="same_kind")
        np.copyto(self._obs_velocity, self._vel_c, casting="same_kind")
        self._observe()

    def _mark_no_event(self) -> None:
        """Set the ``"No event"`` column exactly where no other event fired."""
        words = self._event_words
        any_event = np.bitwise_and(words[:, 0], self._other_events[0], out=self._any_event)
        for w in range(1, words.shape[1]):
            any_event |= words[:, w] & self._other_events[w]
        np.equal(any_event, 0, out=self._no_event)

    def _subtask_indices(self, subtasks: Any) -> np.ndarray:
        array = np.asarray(subtasks)
        if array.dtype.kind in "US":
            lookup = np.vectorize(self._subtask_lookup, otypes=[np.int64])
            return lookup(array)
        if array.dtype.kind not in "iu":
            raise EnvConfigError(f"sub-tasks must be indices or names, got {subtasks!r}")
        if array.size and (array.min() < 0 or array.max() >= len(self.subtasks)):
            raise EnvConfigError(f"sub-task index out of range 0..{len(self.subtasks) - 1}")
        return array.astype(np.int64)

    def _subtask_lookup(self, name: str) -> int:
        try:
            return self._subtask_column[str(name)]
        except KeyError:
            raise EnvConfigError(f"unknown sub-task {name!r}; known: {self.subtasks}") from None

    def _cells_in(self, x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
        """``(n_cells, 2)`` centres of the start/object grid inside a rectangle."""
        cfg = self.config
        margin = cfg.robot_radius + cfg.wall_radius + 0.05
        axes = []
        for lo, hi in ((x0, x1), (y0, y1)):
            usable = hi - lo - 2 * margin
            if usable < 0:
                return np.zeros((0, 2))
            count = math.floor(usable / cfg.cell_size + 1e-9) + 1
            first = lo + margin + (usable - (count - 1) * cfg.cell_size) / 2
            axes.append(first + cfg.cell_size * np.arange(count))
        xs, ys = np.meshgrid(axes[0], axes[1], indexing="ij")
        return np.stack([xs.ravel(), ys.ravel()], axis=1)

    def _draw_cells(self, k: int, n_cells: int, n_objects: int, n_robots: int):
        """Distinct cell indices: ``(k, n_objects)`` for objects, ``(k, n_robots)`` for robots.

        With ``layout_seed`` the object cells are the same in every copy and episode.
        """
        keys = self.rng.random((k, n_cells))
        if self.config.layout_seed is not None:
            fixed = np.random.default_rng(self.config.layout_seed).permutation(n_cells)[:n_objects]
            objects = np.broadcast_to(fixed, (k, n_objects))
            keys[:, fixed] = 2.0  # never drawn for robots
            robots = np.argsort(keys, axis=1, kind="stable")[:, :n_robots]
            return objects, robots
        order = np.argsort(keys, axis=1, kind="stable")
        return order[:, :n_objects], order[:, n_objects : n_objects + n_robots]

    def _points_slice(self) -> slice:
        """The contiguous observation fields named in ``points_fields``."""
        layout = self.observation_layout
        slices = [layout[name] for name in self.points_fields]
        for before, after in itertools.pairwise(slices):
            if before.stop != after.start:
                raise RuntimeError(f"{self.name}: points_fields must be contiguous")
        return slice(slices[0].start, slices[-1].stop)

    # ------------------------------------------------------------ subclass hooks
    def _agent_names(self) -> tuple[str, ...]:
        return tuple(f"robot_{i}" for i in range(self.n_agents))

    def _event_names(self) -> Sequence[str]:
        raise NotImplementedError

    def _subtask_names(self) -> Sequence[str]:
        raise NotImplementedError

    def _observation_fields(self) -> Sequence[tuple[str, int]]:
        raise NotImplementedError

    def _build(self):
        """Return ``((width, height), walls (n, 4), gates (m, 4))``."""
        raise NotImplementedError

    def _reset_copies(self, ids: np.ndarray) -> np.ndarray:
        """Reset scenario state of copies ``ids``; return ``(k, n_agents, 2)`` starts."""
        raise NotImplementedError

    def _move_points(self, previous_pos: np.ndarray | None) -> None:
        """After physics, before ``_sense``: move landmarks that move (carried objects)."""

    def _hide_points(self, rel: np.ndarray) -> None:
        """In ``_sense``, after the distances: edit ``rel`` ``(n_envs, n_agents, 2 n_points)``
        (relative positions, x and y per point) before it is observed."""

    def _measure(self) -> None:
        """After ``_sense`` (at reset too): per-robot measurements beyond ``points``."""

    def _update(self, previous_pos: np.ndarray) -> None:
        """After physics and ``_sense``: update the state, fill ``events``, set ``gate_open``."""
        raise NotImplementedError

    def _hold_events(self) -> None:
        """After the rewards, with ``event_trigger="level"``: OR every condition that still
        holds into ``events`` (the edges ``_update`` wrote are among them)."""
        raise NotImplementedError

    def _observe(self) -> None:
        """Fill ``obs`` beyond position and velocity."""
        raise NotImplementedError

    def _potential(self) -> np.ndarray:
        """``(n_envs, n_agents, n_subtasks)`` distance still to go per sub-task."""
        raise NotImplementedError

    def _reached(self) -> np.ndarray:
        """``(n_envs, n_agents, n_subtasks)`` bool: sub-task completed in this step."""
        raise NotImplementedError

    def _progress(self) -> np.ndarray:
        """``(n_envs,)`` float number of task milestones achieved."""
        raise NotImplementedError

    def _success(self) -> np.ndarray:
        """``(n_envs,)`` bool: the whole task is done."""
        raise NotImplementedError

    def _draw(self, canvas, e: int) -> None:
        """Draw the scenario's objects of copy ``e`` on a :class:`render.Canvas`."""


def _check_int(config: Any, name: str, minimum: int) -> None:
    value = getattr(config, name)
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise EnvConfigError(f"{name} must be an int >= {minimum}, got {value!r}")


def _check_positive(config: Any, name: str, allow_zero: bool = False) -> None:
    value = getattr(config, name)
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or value < 0 or (value == 0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise EnvConfigError(f"{name} must be a finite number {bound}, got {value!r}")


def _check_probability(config: Any, name: str) -> None:
    value = getattr(config, name)
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or not 0.0 <= value <= 1.0:
        raise EnvConfigError(f"{name} must be in [0, 1], got {value!r}")


def config_fields(config_class: type) -> tuple[str, ...]:
    """Names of a config dataclass's fields."""
    return tuple(f.name for f in dataclasses.fields(config_class))


def _float32_pairs(obs: np.ndarray, start: int, count: int) -> np.ndarray:
    """``(n_envs, n_agents, count)`` complex64 view of float32 ``obs[..., start:start + 2 count]``.

    Writing complex128 into it rounds the real and imaginary parts to float32 exactly as a
    float64 to float32 copy would, in one inner loop per copy instead of per coordinate.
    """
    E, N, D = obs.shape
    item = obs.itemsize
    return np.ndarray(
        (E, N, count),
        dtype=np.complex64,
        buffer=obs,
        offset=start * item,
        strides=(N * D * item, D * item, 2 * item),
    )


def norm(vectors: np.ndarray) -> np.ndarray:
    """Euclidean norm over a last axis of size 2 (faster than ``np.linalg.norm``)."""
    out = vectors[..., 0] ** 2
    out += vectors[..., 1] ** 2
    return np.sqrt(out, out=out)
