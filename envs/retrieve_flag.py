"""The retrieve-the-flag scenario (paper, Sec. V-D, Figs. 1, 6, 7, 8).

An open area holds coloured flags and a switch; a wall with a gated door separates
the goal region on the right, where every robot has its own goal. A flag is
*picked* by the first robot that reaches it and then travels with that robot; it is
*delivered* when its carrier reaches the switch. The gate opens once every flag of
``task_flags`` has been delivered (several flags make the paper's "series of
flags"; the order is the task automaton's business, the task reward counts
milestones in ``task_flags`` order). A ``"Flag lost"`` disruption sends every
carried flag back to its place: scheduled (``flag_lost_steps``), random
(``flag_lost_prob`` per step) or injected (:meth:`RetrieveFlag.inject_flag_lost`).

Events (per robot): ``"<Colour>"`` when it comes within ``pick_radius`` of that
flag (wherever the flag is: at its place or with a teammate), ``"Switch"`` when it
delivers a flag or enters the switch region once a flag was delivered, ``"Flag
lost"`` (every robot of the copy, in the step of the disruption), ``"Goal"``,
``"No event"``. Sub-tasks: ``"find <Colour>"`` per flag, ``"go to switch"``,
``"go to goal"`` (geodesic through the door).

Examples:
    >>> import numpy as np
    >>> env = RetrieveFlag(RetrieveFlagConfig(n_robots=3, flag_lost_steps=(1,)), seed=0)
    >>> env.event_names
    ('Red', 'Green', 'Blue', 'Purple', 'Switch', 'Flag lost', 'Goal', 'No event')
    >>> env.subtasks
    ('find Red', 'find Green', 'find Blue', 'find Purple', 'go to switch', 'go to goal')
    >>> env.step(np.zeros((1, 3, 2))).obs.shape
    (1, 3, 31)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .base import ArenaConfig, EnvConfigError, Scenario, _check_positive, norm
from .render import COLOURS

__all__ = ["FLAG_AT_HOME", "FLAG_CARRIED", "FLAG_DELIVERED", "RetrieveFlag", "RetrieveFlagConfig"]

FLAG_AT_HOME, FLAG_CARRIED, FLAG_DELIVERED = 0, 1, 2


@dataclass(frozen=True)
class RetrieveFlagConfig(ArenaConfig):
    """Retrieve-the-flag settings (plus the shared :class:`ArenaConfig` fields)."""

    width: float = 6.0
    """Arena width in metres (goal region included)."""
    height: float = 4.0
    """Arena height in metres."""
    goal_region_width: float = 1.5
    """Width of the gated goal region at the right edge, metres."""
    door_width: float = 0.6
    """Width of the gated door into the goal region, metres."""
    flags: tuple[str, ...] = ("Red", "Green", "Blue", "Purple")
    """Colours of the flags in the arena (each names its event and its find sub-task)."""
    task_flags: tuple[str, ...] = ("Purple",)
    """Flags to deliver at the switch to open the gate, in task order."""
    pick_radius: float = 0.2
    """A robot this close to a flag finds it (and picks it when it lies at its place)."""
    switch_radius: float = 0.25
    """A robot this close to the switch is at the switch (metres)."""
    goal_radius: float = 0.15
    """A robot this close to its goal is at the goal (metres)."""
    flag_lost_steps: tuple[int, ...] = ()
    """Episode steps at which carried flags are lost (scheduled disruptions)."""
    flag_lost_prob: float = 0.0
    """Per-step probability that carried flags are lost (random disruptions)."""

    def validate(self) -> None:
        """Raise :class:`EnvConfigError` naming the first invalid field."""
        super().validate()
        for name in ("width", "height", "goal_region_width", "door_width"):
            _check_positive(self, name)
        for name in ("pick_radius", "switch_radius", "goal_radius"):
            _check_positive(self, name)
        if self.goal_region_width >= self.width - 1.0:
            raise EnvConfigError(f"goal_region_width {self.goal_region_width} leaves no open area")
        if self.door_width <= 2 * (self.robot_radius + self.wall_radius):
            raise EnvConfigError(f"door_width {self.door_width} is too narrow for the robots")
        if self.door_width >= self.height - 4 * self.wall_radius:
            raise EnvConfigError(f"door_width {self.door_width} must be below height")
        if not self.flags:
            raise EnvConfigError("flags must name at least one flag colour")
        for colour in self.flags:
            if colour not in COLOURS:
                raise EnvConfigError(f"unknown flag colour {colour!r}; known: {sorted(COLOURS)}")
        if len(set(self.flags)) != len(self.flags):
            raise EnvConfigError(f"flags repeat a colour: {self.flags}")
        if not self.task_flags:
            raise EnvConfigError("task_flags must name at least one flag")
        for colour in self.task_flags:
            if colour not in self.flags:
                raise EnvConfigError(f"task flag {colour!r} is not among flags {self.flags}")
        if len(set(self.task_flags)) != len(self.task_flags):
            raise EnvConfigError(f"task_flags repeat a flag: {self.task_flags}")
        for step in self.flag_lost_steps:
            if isinstance(step, bool) or not isinstance(step, int) or step < 1:
                raise EnvConfigError(f"flag_lost_steps entry {step!r} must be an int >= 1")
        if not 0.0 <= self.flag_lost_prob <= 1.0:
            raise EnvConfigError(f"flag_lost_prob must be in [0, 1], got {self.flag_lost_prob!r}")


class RetrieveFlag(Scenario):
    """Batched retrieve-the-flag scenario; see the module docstring."""

    name = "retrieve_flag"
    config_class = RetrieveFlagConfig
    points_fields = ("flags", "switch", "door")

    def _event_names(self):
        return (*self.config.flags, "Switch", "Flag lost", "Goal")

    def _subtask_names(self):
        return (*(f"find {f}" for f in self.config.flags), "go to switch", "go to goal")

    def _observation_fields(self):
        F = len(self.config.flags)
        return (
            ("flags", 2 * F),
            ("switch", 2),
            ("door", 2),
            ("flags_carried", F),
            ("flags_delivered", F),
            ("carrying", F),
            ("gate_open", 1),
            ("goal", 2),
        )

    def _build(self):
        cfg = self.config
        W, H = cfg.width, cfg.height
        x = W - cfg.goal_region_width
        low, high = (H - cfg.door_width) / 2, (H + cfg.door_width) / 2
        walls = [
            (0, 0, W, 0),
            (W, 0, W, H),
            (W, H, 0, H),
            (0, H, 0, 0),
            (x, 0, x, low),
            (x, high, x, H),
        ]
        gates = [(x, low, x, high)]
        self.door = np.array([x, H / 2])
        self.wall_x = x
        self.open_cells = self._cells_in(0, x, 0, H)
        self.goal_cells = self._cells_in(x, W, 0, H)
        F, N, E = len(cfg.flags), cfg.n_robots, self.n_envs
        if F + 1 + N > len(self.open_cells):
            raise EnvConfigError(
                f"n_robots {N} plus {F + 1} flags and switch exceed the {len(self.open_cells)} "
                f"start cells of the open area (cell_size={cfg.cell_size})"
            )
        if N > len(self.goal_cells):
            raise EnvConfigError(
                f"n_robots {N} exceeds the {len(self.goal_cells)} goal cells of the goal region"
            )
        self.flag_home = np.zeros((E, F, 2))
        self.flag_state = np.zeros((E, F), dtype=np.int8)
        self.flag_carrier = np.zeros((E, F), dtype=np.int64)
        self.switch_pos = np.zeros((E, 2))
        self.goal_pos = np.zeros((E, N, 2))
        self._near_flag = np.zeros((E, N, F), dtype=bool)
        self._at_switch = np.zeros((E, N), dtype=bool)
        self._switch_entered = np.zeros((E, N), dtype=bool)
        self._in_goal = np.zeros((E, N), dtype=bool)
        self._task = np.array([cfg.flags.index(f) for f in cfg.task_flags])
        self._lost_steps = np.array(sorted(set(cfg.flag_lost_steps)), dtype=np.int64)
        self._inject = np.zeros(E, dtype=bool)
        self.points = np.zeros((E, F + 2, 2))
        self.points[:, F + 1] = self.door
        self._goal_dist = np.zeros((E, N))
        self._goal_tail = np.zeros((E, N))
        # Delivered flags sit around the switch, one slot each, so all stay visible.
        angle = 2 * np.pi * np.arange(F) / F
        self._slot = 0.6 * cfg.switch_radius * np.stack([np.cos(angle), np.sin(angle)], axis=1)
        return (W, H), np.array(walls, dtype=float), np.array(gates, dtype=float)

    def inject_flag_lost(self, env_ids=None) -> None:
        """Make carried flags of copies ``env_ids`` (all when None) be lost in the next step."""
        if env_ids is None:
            self._inject[:] = True
        else:
            self._inject[np.asarray(env_ids, dtype=np.int64)] = True

    def flag_positions(self) -> np.ndarray:
        """``(n_envs, n_flags, 2)`` where each flag is now (place, carrier, or switch)."""
        carried = np.take_along_axis(self.physics.pos, self.flag_carrier[..., None], axis=1)
        state = self.flag_state[..., None]
        at_switch = self.switch_pos[:, None, :] + self._slot
        return np.where(
            state == FLAG_CARRIED,
            carried,
            np.where(state == FLAG_DELIVERED, at_switch, self.flag_home),
        )

    def _reset_copies(self, ids):
        F, N = len(self.config.flags), self.n_agents
        k = len(ids)
        objects, robots = self._draw_cells(k, len(self.open_cells), F + 1, N)
        self.flag_home[ids] = self.open_cells[objects[:, :F]]
        self.switch_pos[ids] = self.open_cells[objects[:, F]]
        goals, _ = self._draw_cells(k, len(self.goal_cells), N, 0)
        self.goal_pos[ids] = self.goal_cells[goals]
        self.flag_state[ids] = FLAG_AT_HOME
        self.flag_carrier[ids] = 0
        self._near_flag[ids] = False
        self._at_switch[ids] = False
        self._in_goal[ids] = False
        self._inject[ids] = False
        self.points[ids, :F] = self.flag_home[ids]
        self.points[ids, F] = self.switch_pos[ids]
        self._goal_tail[ids] = norm(self.goal_pos[ids] - self.door)
        return self.open_cells[robots]

    def _move_points(self, previous_pos):
        if (self.flag_state == FLAG_CARRIED).any():
            self.points[:, : len(self.config.flags)] = self.flag_positions()

    def _measure(self):
        goal = self.obs[..., self.observation_layout["goal"]]
        np.subtract(self.goal_pos, self.physics.pos, out=goal)
        self._goal_dist = norm(goal)

    def _update(self, previous_pos):
        cfg = self.config
        F = len(cfg.flags)
        events = self.events
        state = self.flag_state
        near = self.point_dist[..., :F] < cfg.pick_radius
        np.logical_and(near, ~self._near_flag, out=events[..., :F])
        self._near_flag = near
        changed = False
        pick = (state == FLAG_AT_HOME) & near.any(axis=1)
        if pick.any():
            self.flag_carrier[pick] = near.argmax(axis=1)[pick]
            state[pick] = FLAG_CARRIED
            changed = True
        at_switch = self.point_dist[..., F] < cfg.switch_radius
        deliver = state == FLAG_CARRIED
        deliver &= np.take_along_axis(at_switch, self.flag_carrier, axis=1)
        delivered_by = np.zeros_like(at_switch)
        if deliver.any():
            state[deliver] = FLAG_DELIVERED
            e, f = np.nonzero(deliver)
            delivered_by[e, self.flag_carrier[e, f]] = True
            changed = True
        switch_on = (state == FLAG_DELIVERED).any(axis=1)
        entered = at_switch & ~self._at_switch
        events[..., F] = delivered_by | (entered & switch_on[:, None])
        # The "go to switch" sub-task is done on entering the switch region, with or
        # without a flag (the "Switch" event needs a delivery).
        self._switch_entered = entered
        self._at_switch = at_switch
        lost = self._inject.copy()
        if len(self._lost_steps):
            lost |= np.isin(self.step_count, self._lost_steps)
        if cfg.flag_lost_prob > 0:
            lost |= self.rng.random(self.n_envs) < cfg.flag_lost_prob
        self._inject[:] = False
        if lost.any():
            dropped = lost[:, None] & (state == FLAG_CARRIED)
            if dropped.any():
                state[dropped] = FLAG_AT_HOME
                hit = dropped.any(axis=1)
                events[hit, :, F + 1] = True
                self._near_flag[hit] = False  # finding it again fires the flag event again
                changed = True
        self.gate_open[:, 0] = (state[:, self._task] == FLAG_DELIVERED).all(axis=1)
        in_goal = self._goal_dist < cfg.goal_radius
        np.logical_and(in_goal, ~self._in_goal, out=events[..., F + 2])
        self._in_goal = in_goal
        if changed:  # flags moved (picked, delivered, returned): observe them where they are
            self.points[:, :F] = self.flag_positions()
            self._sense()

    def _observe(self):
        layout = self.observation_layout
        N = self.n_agents
        obs = self.obs
        carried = self.flag_state == FLAG_CARRIED
        obs[..., layout["flags_carried"]] = carried[:, None, :]
        obs[..., layout["flags_delivered"]] = (self.flag_state == FLAG_DELIVERED)[:, None, :]
        mine = carried[:, None, :] & (self.flag_carrier[:, None, :] == np.arange(N)[None, :, None])
        obs[..., layout["carrying"]] = mine
        obs[..., layout["gate_open"]] = self.gate_open[:, None, :]

    def _potential(self):
        """Distance to each flag and to the switch; geodesic through the door to the goal."""
        F = len(self.config.flags)
        phi = np.empty((self.n_envs, self.n_agents, F + 2))
        phi[..., : F + 1] = self.point_dist[..., : F + 1]
        outside = self.physics.pos[..., 0] < self.wall_x
        via_door = self.point_dist[..., F + 1] + self._goal_tail
        phi[..., F + 1] = np.where(outside, via_door, self._goal_dist)
        return phi

    def _reached(self):
        F = len(self.config.flags)
        flags = self.events[..., :F]
        goal = self.events[..., F + 2 : F + 3]
        return np.concatenate([flags, self._switch_entered[..., None], goal], axis=-1)

    def _progress(self):
        state = self.flag_state[:, self._task]
        milestones = np.stack([state >= FLAG_CARRIED, state == FLAG_DELIVERED], axis=-1)
        prefix = np.cumprod(milestones.reshape(self.n_envs, -1), axis=1).sum(axis=1)
        return prefix + self._in_goal.sum(axis=1).astype(np.float64)

    def _success(self):
        return self.gate_open[:, 0] & self._in_goal.all(axis=1)

    def _draw(self, canvas, e):
        cfg = self.config
        canvas.square(
            self.switch_pos[e],
            cfg.switch_radius,
            COLOURS["Yellow"],
            filled=bool((self.flag_state[e] == FLAG_DELIVERED).any()),
        )
        for r in range(self.n_agents):
            canvas.circle(
                self.goal_pos[e, r], cfg.goal_radius, COLOURS["Green"], filled=False, width=2
            )
        positions = self.flag_positions()[e]
        for f, colour in enumerate(cfg.flags):
            canvas.flag(positions[f], 0.08, COLOURS[colour])
