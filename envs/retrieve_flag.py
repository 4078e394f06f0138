"""The retrieve-the-flag scenario (paper, Sec. V-D, Figs. 1, 6, 7, 8).

An open area holds coloured flags and a switch; a wall with a gated door separates
the goal region on the right, where every robot has its own goal. A flag of
``task_flags`` is *picked* by the first robot that reaches it and then travels with
that robot; it is *delivered* when its carrier reaches the switch. The other flags
are distractors: reaching one fires its event, but it stays in place (a robot that
carried a distractor to the switch would fire ``"Switch"`` with the gate still shut).
The gate opens once every flag of ``task_flags`` has been delivered (several flags
make the paper's "series of flags"; the order is the task automaton's business, the
task reward counts milestones in ``task_flags`` order). A ``"Flag lost"`` disruption
sends every carried flag back to its place: scheduled (``flag_lost_steps``), random
(``flag_lost_prob`` per step) or injected (:meth:`RetrieveFlag.inject_flag_lost`).

Events (per robot): ``"<Colour>"`` when it comes within ``pick_radius`` of that
flag (wherever the flag is: at its place or with a teammate; a carried flag sits at its
carrier's centre, so with the default 0.2 m a teammate's centre would have to come closer
than the safety filter's 2 robot radii plus clearance allow: behind the filter only the
carrier sees a carried flag, and teammates learn of it from the carrier), ``"Switch"`` when it
delivers a flag, or enters the switch region (or, inside it, finds a flag lying
there) once a flag was delivered, ``"Flag lost"`` (every robot of the copy, in the
step of the disruption), ``"Goal"``, ``"No event"``. Sub-tasks: ``"find <Colour>"``
per flag, ``"go to switch"``, ``"go to goal"`` (geodesic through the door). The ``goal`` observation is the next
waypoint of that geodesic: the door while outside the goal region, the own goal inside.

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

from .base import (
    ArenaConfig,
    EnvConfigError,
    Scenario,
    _check_positive,
    _check_probability,
    norm,
)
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
    switch_reward: str = "own"
    """The ``go to switch`` sub-task's reward for a robot that carries no task flag while a
    teammate carries one: ``"own"``, its own distance to the switch and entering it (every
    robot runs for the switch); ``"team"``, the carrier's distance and the delivery (it
    gains only what the carrier gains, so a crowd at the switch that keeps the carrier
    out earns nothing). Otherwise, and for the carrier, both are the own distance. The
    shaping of a robot whose measure changes in a step is zero in that step."""
    carrier_priority: float = 100.0
    """Right of way of a robot that carries a task flag, in the safety filter
    (:meth:`RetrieveFlag.right_of_way`): a change to its command costs this many times a
    teammate's, so teammates crowding the switch make way for it (1: no right of way)."""

    def validate(self) -> None:
        """Raise :class:`EnvConfigError` naming the first invalid field."""
        super().validate()
        for name in ("width", "height", "goal_region_width", "door_width"):
            _check_positive(self, name)
        for name in ("pick_radius", "switch_radius", "goal_radius", "carrier_priority"):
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
        _check_probability(self, "flag_lost_prob")
        if self.switch_reward not in ("own", "team"):
            raise EnvConfigError(
                f"switch_reward must be 'own' or 'team', got {self.switch_reward!r}"
            )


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
        self._switch_on = np.zeros(E, dtype=bool)
        self._switch_entered = np.zeros((E, N), dtype=bool)
        self._delivered_now = np.zeros(E, dtype=bool)
        self._escorting = np.zeros((E, N), dtype=bool)  # measured by the carrier (team)
        self._was_escorting = np.zeros((E, N), dtype=bool)  # ... before the last step
        self._in_goal = np.zeros((E, N), dtype=bool)
        self._task = np.array([cfg.flags.index(f) for f in cfg.task_flags])
        self._is_task = np.isin(np.arange(F), self._task)
        self._lost_steps = np.array(sorted(set(cfg.flag_lost_steps)), dtype=np.int64)
        self._inject = np.zeros(E, dtype=bool)
        self.points = np.zeros((E, F + 2, 2))
        self.points[:, F + 1] = self.door
        self._goal_dist = np.zeros((E, N))
        self._goal_tail = np.zeros((E, N))
        # Delivered flags sit around the switch, one slot each, so all stay visible.
        angle = 2 * np.pi * np.arange(F) / F
        self._slot = 0.6 * cfg.switch_radius * np.stack([np.cos(angle), np.sin(angle)], axis=1)
        self._slot_pos = np.zeros((E, F, 2))  # switch_pos + slot, per episode
        # Flat indices for the hot path: robot row of each flag's carrier is
        # ``_flag_rows + carrier``; the (e, carrier, f) cell of ``carrying`` is
        # ``_carry_base + carrier * F``.
        self._flag_rows = np.repeat(np.arange(E) * N, F)
        self._carry_base = (np.arange(E)[:, None] * N * F + np.arange(F)).reshape(-1)
        self._flag_status = np.zeros((E, 2 * F), dtype=bool)  # carried, delivered
        self._carrying = np.zeros(E * N * F, dtype=bool)
        self._goal_rel = np.zeros((E, N, 2))
        # Complex x + iy views (see ``Scenario``): per-robot vector work in one inner loop.
        self._goal_pos_c = self.goal_pos.view(np.complex128)[..., 0]
        self._goal_rel_c = self._goal_rel.view(np.complex128)[..., 0]
        self._goal_square = np.zeros((E, N, 2))
        self._outside = np.zeros((E, N), dtype=bool)
        self._waypoint_c = np.zeros((E, N), dtype=np.complex128)
        self._door_c = complex(self.door[0], self.door[1])
        self._observed_flags = b""
        return (W, H), np.array(walls, dtype=float), np.array(gates, dtype=float)

    def inject_flag_lost(self, env_ids=None) -> None:
        """Make carried flags of copies ``env_ids`` (all when None) be lost in the next step."""
        if env_ids is None:
            self._inject[:] = True
        else:
            self._inject[np.asarray(env_ids, dtype=np.int64)] = True

    def stage_flags(self, env_ids, state, carrier) -> np.ndarray:
        """Start copies ``env_ids`` mid-task: their flags in ``state``, carried by ``carrier``.

        For training segments that begin in a later sub-task (a flag already carried, or
        delivered and the gate open). The gate, the observations and the reward baselines
        follow, so the first step's rewards measure only that step's progress.

        Args:
            env_ids: ``(k,)`` copies to stage (typically just reset).
            state: ``(k, n_flags)`` ``FLAG_AT_HOME``, ``FLAG_CARRIED`` or ``FLAG_DELIVERED``.
            carrier: ``(k, n_flags)`` robot carrying each carried flag (ignored otherwise).

        Returns:
            ``(n_envs, n_agents, obs_dim)`` observations of every copy.
        """
        ids = np.asarray(env_ids, dtype=np.int64)
        state = np.asarray(state, dtype=np.int8)
        carrier = np.asarray(carrier, dtype=np.int64)
        if state.shape != (len(ids), len(self.config.flags)) or carrier.shape != state.shape:
            raise EnvConfigError(
                f"stage_flags needs state and carrier of shape {(len(ids), len(self.config.flags))}"
            )
        if not np.isin(state, (FLAG_AT_HOME, FLAG_CARRIED, FLAG_DELIVERED)).all():
            raise EnvConfigError(f"stage_flags: unknown flag state in {np.unique(state)}")
        if ((state == FLAG_CARRIED) & ((carrier < 0) | (carrier >= self.n_agents))).any():
            raise EnvConfigError(f"stage_flags: a carrier is not a robot 0..{self.n_agents - 1}")
        self.flag_state[ids] = state
        self.flag_carrier[ids] = np.where(state == FLAG_CARRIED, carrier, 0)
        self.gate_open[ids, 0] = (state[:, self._task] == FLAG_DELIVERED).all(axis=1)
        self.physics.set_gates(self.gate_open)
        self.points[:, : len(self.config.flags)] = self.flag_positions()
        self._refresh()
        F = len(self.config.flags)
        self._near_flag[ids] = self.point_dist[ids, :, :F] < self.config.pick_radius
        self._at_switch[ids] = self.point_dist[ids, :, F] < self.config.switch_radius
        self._restaged(ids)
        return self.obs.copy()

    def keep_out(self, fatal):
        """Discs per robot (see :meth:`Scenario.keep_out`): ``pick_radius`` around each
        flag whose colour event is fatal for the robot (wherever the flag is now),
        ``switch_radius`` around the switch, ``goal_radius`` around the robot's own goal.
        ``(n_envs, n_agents, n_flags + 2, 3)``; ``"Flag lost"`` is no robot's doing."""
        cfg = self.config
        F = len(cfg.flags)
        columns = [*range(F), self.event_index("Switch"), self.event_index("Goal")]
        centres = np.concatenate(
            [
                np.broadcast_to(self.flag_positions()[:, None], (self.n_envs, self.n_agents, F, 2)),
                np.broadcast_to(self.switch_pos[:, None, None], (self.n_envs, self.n_agents, 1, 2)),
                self.goal_pos[:, :, None],
            ],
            axis=2,
        )
        radius = np.array([cfg.pick_radius] * F + [cfg.switch_radius, cfg.goal_radius])
        return self._landmark_discs(fatal[..., columns], centres, radius)

    def stage_events(self, env_ids, words) -> np.ndarray:
        """Replay the events of each copy's robot that has seen the most on its flags
        (see :meth:`Scenario.stage_events`): a task flag's event makes that robot carry
        it, ``"Switch"`` delivers the carried flags (the gate opens once every task flag
        is delivered), ``"Flag lost"`` sends them home."""
        ids = np.asarray(env_ids, dtype=np.int64)
        flags = self.config.flags
        task = set(self._task.tolist())
        state = np.full((len(ids), len(flags)), FLAG_AT_HOME, dtype=np.int8)
        carrier = np.zeros((len(ids), len(flags)), dtype=np.int64)
        for row, (robot, word) in enumerate(self._deepest(words)):
            for name in word:
                f = flags.index(name) if name in flags else -1
                if f in task and state[row, f] == FLAG_AT_HOME:
                    state[row, f], carrier[row, f] = FLAG_CARRIED, int(robot)
                elif name == "Switch":
                    state[row][state[row] == FLAG_CARRIED] = FLAG_DELIVERED
                elif name == "Flag lost":
                    state[row][state[row] == FLAG_CARRIED] = FLAG_AT_HOME
        moved = (state != FLAG_AT_HOME).any(axis=1)
        if moved.any():
            self.stage_flags(ids[moved], state[moved], carrier[moved])
        return ids[moved]

    def flag_positions(self) -> np.ndarray:
        """``(n_envs, n_flags, 2)`` where each flag is now (place, carrier, or switch)."""
        return self._flag_positions_c().view(np.float64).reshape(self.flag_home.shape)

    def _flag_positions_c(self) -> np.ndarray:
        """``(n_envs, n_flags)`` flag positions as complex x + iy."""
        state = self.flag_state
        rows = np.add(self._flag_rows, self.flag_carrier.reshape(-1))
        carried = self._pos_c.reshape(-1).take(rows).reshape(state.shape)
        home = self.flag_home.view(np.complex128)[..., 0]
        slot = self._slot_pos.view(np.complex128)[..., 0]
        out = np.where(state == FLAG_DELIVERED, slot, home)
        np.copyto(out, carried, where=state == FLAG_CARRIED)
        return out

    def _reset_copies(self, ids):
        F, N = len(self.config.flags), self.n_agents
        k = len(ids)
        objects, robots = self._draw_cells(k, len(self.open_cells), F + 1, N)
        self.flag_home[ids] = self.open_cells[objects[:, :F]]
        self.switch_pos[ids] = self.open_cells[objects[:, F]]
        self._slot_pos[ids] = self.switch_pos[ids][:, None, :] + self._slot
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
            self._points_c[:, : len(self.config.flags)] = self._flag_positions_c()

    def _measure(self):
        pos_c = self._pos_c
        goal = np.subtract(self._goal_pos_c, pos_c, out=self._goal_rel_c)
        square = np.multiply(self._goal_rel, self._goal_rel, out=self._goal_square)
        np.add(square[..., 0], square[..., 1], out=self._goal_dist)
        np.sqrt(self._goal_dist, out=self._goal_dist)
        # The goal field is the next waypoint of the geodesic the "go to goal" reward
        # measures: the door while outside the goal region, the own goal inside. Which
        # sub-task is current stays the policy's business; steering around the wall toward
        # a goal seen through it was what learned policies failed at.
        outside = np.less(self.physics.pos[..., 0], self.wall_x, out=self._outside)
        waypoint = np.subtract(self._door_c, pos_c, out=self._waypoint_c)
        np.copyto(waypoint, goal, where=~outside)
        np.copyto(self._obs_vectors["goal"][..., 0], waypoint, casting="same_kind")

    def _update(self, previous_pos):
        cfg = self.config
        F = len(cfg.flags)
        events = self.events
        state = self.flag_state
        near = self.point_dist[..., :F] < cfg.pick_radius
        np.logical_and(near, ~self._near_flag, out=events[..., :F])
        self._near_flag = near
        changed = False
        # Any robot near each flag, as a count over robots (faster than ``any``).
        near_any = np.einsum("enf->ef", near.view(np.int8))
        pick = (state == FLAG_AT_HOME) & self._is_task
        pick &= near_any > 0
        if pick.any():
            self.flag_carrier[pick] = near.argmax(axis=1)[pick]
            state[pick] = FLAG_CARRIED
            changed = True
        at_switch = self.point_dist[..., F] < cfg.switch_radius
        deliver = state == FLAG_CARRIED
        carrier_rows = np.add(self._flag_rows, self.flag_carrier.reshape(-1))
        deliver &= at_switch.reshape(-1).take(carrier_rows).reshape(deliver.shape)
        delivered_by = np.zeros_like(at_switch)
        if deliver.any():
            state[deliver] = FLAG_DELIVERED
            e, f = np.nonzero(deliver)
            delivered_by[e, self.flag_carrier[e, f]] = True
            changed = True
        delivered = state == FLAG_DELIVERED
        switch_on = np.einsum("ef->e", delivered.view(np.int8)) > 0
        entered = at_switch & ~self._at_switch
        # A robot inside the switch region that finds a flag lying delivered there sees
        # the delivery too: without this it would enter the region (event ignored while
        # it still searches), find the flag, and wait for a "Switch" that never comes.
        sees = np.einsum("enf,ef->en", events[..., :F].view(np.int8), delivered.view(np.int8))
        sees = sees > 0
        events[..., F] = delivered_by | ((entered | sees) & at_switch & switch_on[:, None])
        # The "go to switch" sub-task is done on entering the switch region, with or
        # without a flag (the "Switch" event needs a delivery).
        self._switch_entered = entered
        self._delivered_now = delivered_by.any(axis=1)
        self._at_switch = at_switch
        self._switch_on = switch_on
        lost = self._inject.copy()
        if len(self._lost_steps):
            last = len(self._lost_steps) - 1
            slot = np.minimum(np.searchsorted(self._lost_steps, self.step_count), last)
            lost |= self._lost_steps[slot] == self.step_count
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
        if len(self._task) == 1:
            np.equal(state[:, self._task[0]], FLAG_DELIVERED, out=self.gate_open[:, 0])
        else:
            self.gate_open[:, 0] = (state[:, self._task] == FLAG_DELIVERED).all(axis=1)
        in_goal = self._goal_dist < cfg.goal_radius
        np.logical_and(in_goal, ~self._in_goal, out=events[..., F + 2])
        self._in_goal = in_goal
        if changed:  # flags moved (picked, delivered, returned): observe them where they are
            self._points_c[:, :F] = self._flag_positions_c()
            self._sense()

    def _hold_events(self):
        # A lost flag's copies cleared ``_near_flag``: its finder sees it again at its place.
        F = len(self.config.flags)
        events = self.events
        events[..., :F] |= self._near_flag
        events[..., F] |= self._at_switch & self._switch_on[:, None]
        events[..., F + 2] |= self._in_goal

    def _observe(self):
        # These fields follow the flags and the gate, which change in few steps: rewrite
        # their (slow, per-robot) fields only then.
        key = self.flag_state.tobytes() + self.flag_carrier.tobytes() + self.gate_open.tobytes()
        if key == self._observed_flags:
            return
        self._observed_flags = key
        layout = self.observation_layout
        F = len(self.config.flags)
        obs = self.obs
        status = self._flag_status  # (E, 2F): carried, delivered (adjacent fields)
        carried = np.equal(self.flag_state, FLAG_CARRIED, out=status[:, :F])
        np.equal(self.flag_state, FLAG_DELIVERED, out=status[:, F:])
        start = layout["flags_carried"].start
        obs[..., start : start + 2 * F] = status[:, None, :]
        # carrying[e, i, f] = flag f carried by robot i: scatter the carried bits.
        mine = self._carrying
        mine[...] = False
        np.put(mine, self._carry_base + self.flag_carrier.reshape(-1) * F, carried.reshape(-1))
        obs[..., layout["carrying"]] = mine.reshape(self.n_envs, self.n_agents, F)
        obs[..., layout["gate_open"]] = self.gate_open[:, None, :]

    def _potential(self):
        """Distance to each flag and to the switch; geodesic through the door to the goal."""
        F = len(self.config.flags)
        phi = np.empty((self.n_envs, self.n_agents, F + 2))
        phi[..., : F + 1] = self.point_dist[..., : F + 1]
        outside = self.physics.pos[..., 0] < self.wall_x
        via_door = self.point_dist[..., F + 1] + self._goal_tail
        phi[..., F + 1] = np.where(outside, via_door, self._goal_dist)
        if self.config.switch_reward == "team":
            self._team_switch_potential(phi[..., F])
        return phi

    def _team_switch_potential(self, switch: np.ndarray) -> None:
        """``switch_reward="team"``: robots without a task flag while a teammate carries one
        take the nearest carrier's distance to the switch (in place, ``(E, N)``)."""
        F = len(self.config.flags)
        carrying = self._carriers()
        distance = self.point_dist[..., F]
        nearest = np.where(carrying, distance, np.inf).min(axis=1)  # inf: nobody carries
        escorting = ~carrying & np.isfinite(nearest)[:, None]
        changed = escorting != self._escorting
        np.copyto(switch, np.broadcast_to(nearest[:, None], switch.shape), where=escorting)
        if changed.any():  # a new measure: no shaping across the switch of measures
            self._phi[..., F][changed] = switch[changed]
        self._was_escorting, self._escorting = self._escorting, escorting

    def _carriers(self) -> np.ndarray:
        """``(E, N)`` bool: the robots that carry a task flag."""
        carried = (self.flag_state == FLAG_CARRIED) & self._is_task  # (E, F)
        carrying = np.zeros((self.n_envs, self.n_agents), dtype=bool)
        e, f = np.nonzero(carried)
        carrying[e, self.flag_carrier[e, f]] = True
        return carrying

    def right_of_way(self) -> np.ndarray | None:
        """Safety-filter weights: ``carrier_priority`` for a robot carrying a task flag, 1
        for the others (``None`` when ``carrier_priority`` is 1). Each robot knows whether
        it carries a flag, so a decentralized filter has the weights of its neighbours by
        the same messages that carry their positions."""
        if self.config.carrier_priority == 1.0:
            return None
        return np.where(self._carriers(), self.config.carrier_priority, 1.0)

    def _reached(self):
        F = len(self.config.flags)
        flags = self.events[..., :F]
        goal = self.events[..., F + 2 : F + 3]
        switch = self._switch_entered
        if self.config.switch_reward == "team":  # an escort's goal is the delivery
            switch = np.where(self._was_escorting, self._delivered_now[:, None], switch)
        return np.concatenate([flags, switch[..., None], goal], axis=-1)

    def _progress(self):
        if len(self._task) == 1:  # milestones picked, delivered: the flag state itself
            state = self.flag_state[:, self._task[0]].astype(np.float64)
            return state + self._in_goal.sum(axis=1)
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
