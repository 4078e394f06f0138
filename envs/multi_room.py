"""The multi-room scenario (paper, Sec. V-B, Fig. 4).

Rooms in a row, divided by walls with one passage each, closed by a gate. Each room
but the rightmost has a coloured switch; a robot reaching a switch opens the passage
from that room to the next one (for good). Every robot has its own goal in the
rightmost room. Robots start in the paper's six initial configurations: all in room
1, 2, 3 or 4 (``start="room1"`` ...), ``"random"`` (each robot in a random room of
``random_rooms``) or ``"even"`` (robot ``r`` in room ``random_rooms[r % len]``).

Events (per robot, in the step it *enters* the region): ``"<Colour> switch"`` per
switch (default ``"Yellow switch"``, ``"Orange switch"``, ``"Violet switch"``),
``"Goal"`` (its own goal), and ``"No event"``. Sub-tasks: ``"go to room k switch"``
for each switch room and ``"go to goal"``; their distance-to-go is geodesic through
the doors. Task milestones: gates opened plus robots at their goals; success: every
robot at its goal.

Examples:
    >>> import numpy as np
    >>> env = MultiRoom(MultiRoomConfig(n_robots=3, start="room1"), n_envs=2, seed=0)
    >>> env.event_names
    ('Yellow switch', 'Orange switch', 'Violet switch', 'Goal', 'No event')
    >>> env.subtasks
    ('go to room 1 switch', 'go to room 2 switch', 'go to room 3 switch', 'go to goal')
    >>> result = env.step(np.zeros((2, 3, 2)))
    >>> result.obs.shape, result.events.shape, result.adjacency.shape
    ((2, 3, 21), (2, 3, 5), (2, 3, 3))
    >>> bool(result.events[..., -1].all())  # nobody moved: "No event" everywhere
    True
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from .base import (
    ArenaConfig,
    EnvConfigError,
    Scenario,
    _check_int,
    _check_positive,
    _check_probability,
    norm,
)
from .render import COLOURS

__all__ = ["MultiRoom", "MultiRoomConfig"]


@dataclass(frozen=True)
class MultiRoomConfig(ArenaConfig):
    """Multi-room scenario settings (plus the shared :class:`ArenaConfig` fields)."""

    training_only: ClassVar[tuple[str, ...]] = ("open_gates",)

    n_rooms: int = 4
    """Rooms in the row; every room but the last has a switch."""
    room_width: float = 2.0
    """Width of one room in metres."""
    room_height: float = 2.0
    """Height of the rooms in metres."""
    door_width: float = 0.5
    """Width of the passage in each dividing wall, metres."""
    switch_colours: tuple[str, ...] = ("Yellow", "Orange", "Violet")
    """Colour of each room's switch, left to right (names the switch events)."""
    switch_radius: float = 0.2
    """A robot whose centre is this close to a switch hits it (metres)."""
    goal_radius: float = 0.15
    """A robot whose centre is this close to its goal is at the goal (metres)."""
    start: str = "random"
    """Initial configuration: ``"room1"`` .. ``"room<n_rooms>"``, ``"random"`` or ``"even"``."""
    random_rooms: tuple[int, ...] = (1, 2, 3)
    """Rooms (1-based) that ``"random"`` and ``"even"`` starts use."""
    max_steps: int = 500
    """Steps after which an episode is truncated."""
    open_gates: float = 0.0
    """Probability that each gate starts open (its switch unpressed, no event heard): a
    training augmentation for a team member who opened a robot's gate out of its range,
    so the robot must still reach its switch to hear the event its task waits for."""

    def validate(self) -> None:
        """Raise :class:`EnvConfigError` naming the first invalid field."""
        super().validate()
        _check_int(self, "n_rooms", minimum=2)
        for name in ("room_width", "room_height", "door_width", "switch_radius", "goal_radius"):
            _check_positive(self, name)
        if len(self.switch_colours) != self.n_rooms - 1:
            raise EnvConfigError(
                f"switch_colours needs {self.n_rooms - 1} colours (one per room but the "
                f"last), got {len(self.switch_colours)}"
            )
        for colour in self.switch_colours:
            if colour not in COLOURS:
                raise EnvConfigError(f"unknown switch colour {colour!r}; known: {sorted(COLOURS)}")
        if len(set(self.switch_colours)) != len(self.switch_colours):
            raise EnvConfigError(f"switch_colours repeat a colour: {self.switch_colours}")
        if self.door_width <= 2 * (self.robot_radius + self.wall_radius):
            raise EnvConfigError(
                f"door_width {self.door_width} is too narrow for a robot of radius "
                f"{self.robot_radius}"
            )
        if self.door_width >= self.room_height - 4 * self.wall_radius:
            raise EnvConfigError(f"door_width {self.door_width} must be below room_height")
        starts = (*(f"room{k}" for k in range(1, self.n_rooms + 1)), "random", "even")
        if self.start not in starts:
            raise EnvConfigError(f"unknown start {self.start!r}; known: {starts}")
        _check_probability(self, "open_gates")
        if not self.random_rooms:
            raise EnvConfigError("random_rooms must name at least one room")
        for room in self.random_rooms:
            if not isinstance(room, int) or not 1 <= room <= self.n_rooms:
                raise EnvConfigError(f"random_rooms entry {room!r} is not a room 1..{self.n_rooms}")


class MultiRoom(Scenario):
    """Batched multi-room scenario; see the module docstring."""

    name = "multi_room"
    config_class = MultiRoomConfig
    points_fields = ("switches", "doors")
    _extra_dist_columns = 1  # the distance to the robot's own goal

    def _event_names(self):
        return (*(f"{c} switch" for c in self.config.switch_colours), "Goal")

    def _subtask_names(self):
        n = self.config.n_rooms - 1
        return (*(f"go to room {k} switch" for k in range(1, n + 1)), "go to goal")

    def _observation_fields(self):
        n = self.config.n_rooms - 1
        return (("switches", 2 * n), ("doors", 2 * n), ("gates_open", n), ("goal", 2))

    def _build(self):
        cfg = self.config
        R, w, h = cfg.n_rooms, cfg.room_width, cfg.room_height
        width = R * w
        walls = [(0, 0, width, 0), (width, 0, width, h), (width, h, 0, h), (0, h, 0, 0)]
        low, high = (h - cfg.door_width) / 2, (h + cfg.door_width) / 2
        gates = []
        for k in range(1, R):
            x = k * w
            walls += [(x, 0, x, low), (x, high, x, h)]
            gates.append((x, low, x, high))
        self.doors = np.array([(k * w, h / 2) for k in range(1, R)])
        self.room_cells = self._cells_in(0, w, 0, h)  # cells of room 1; room k adds (k-1)*w
        n_cells = len(self.room_cells)
        # Capacity: a switch room loses one cell to its switch, the last room loses
        # n_robots cells to the goals.
        N = cfg.n_robots
        reserved = [1] * (R - 1) + [N]
        if N > n_cells:
            raise EnvConfigError(f"n_robots {N} exceeds the {n_cells} goal cells of the last room")
        if cfg.start == "random":
            used = sorted(set(cfg.random_rooms))
            need = {room: N for room in used}
        elif cfg.start == "even":
            need = {}
            for r in range(N):
                room = cfg.random_rooms[r % len(cfg.random_rooms)]
                need[room] = need.get(room, 0) + 1
        else:
            need = {int(cfg.start[4:]): N}
        for room, count in need.items():
            free = n_cells - reserved[room - 1]
            if count > free:
                raise EnvConfigError(
                    f"n_robots {N} needs {count} start cells in room {room} but it has {free} "
                    f"(start={cfg.start!r}, cell_size={cfg.cell_size})"
                )
        E = self.n_envs
        self.switch_pos = np.zeros((E, R - 1, 2))
        self.goal_pos = np.zeros((E, N, 2))
        self._in_switch = np.zeros((E, N, R - 1), dtype=bool)
        self._in_goal = np.zeros((E, N), dtype=bool)
        self.points = np.zeros((E, 2 * (R - 1), 2))
        self.points[:, R - 1 :] = self.doors
        # Geodesic distance-to-go, per robot row q = e * N + i, room r and sub-task t
        # (switch 0..n-1, goal n): dist[q, source[r, t]] + rest[q, r, t], where dist
        # holds the robot's distances [switches (n), doors (n), own goal] and source
        # picks the switch itself (r == t, the goal in the last room), else the door
        # the path leaves the room by. Both tables are gathered by row (q * R + r).
        n = R - 1
        r, t = np.arange(R)[:, None], np.arange(R)[None, :]
        source = np.where(r < t, n + r, n + r - 1)
        source[r == t] = t.repeat(R, axis=0)[r == t]
        source[:, n] = np.where(np.arange(R) == n, 2 * n, n + np.arange(R).clip(0, n - 1))
        # Flat indices into the distance store: landmarks at q * 2n + column, the own
        # goal (column 2n, the one extra column) after every landmark row, at E N 2n + q.
        q = np.arange(E * N)[:, None, None]
        flat = np.where(source[None] == 2 * n, E * N * 2 * n + q, q * (2 * n) + source[None])
        self._source = flat.reshape(E * N * R, R)
        self._rest = np.zeros((E, N, R, R))
        self._room_rows = np.arange(E * N) * R
        self._room_index = np.zeros(E * N, dtype=np.int64)
        self._room_starts = _room_starts(w, R)
        self._observed_gates = b""
        self._goal_rel = np.zeros((E, N, 2))
        self._goal_rel_c = self._goal_rel.view(np.complex128)[..., 0]
        self._goal_sq = np.zeros((E, N, 2))
        return (width, h), np.array(walls, dtype=float), np.array(gates, dtype=float)

    def _reset_copies(self, ids):
        cfg = self.config
        R, N, w = cfg.n_rooms, self.n_agents, cfg.room_width
        k, C = len(ids), len(self.room_cells)
        # Object cells: switch k takes one cell in room k, goals take N cells in the
        # last room; robots take distinct remaining cells of their start room.
        objects = []
        robot_orders = []
        for room in range(R):
            n_obj = 1 if room < R - 1 else N
            obj, rob = self._draw_cells(k, C, n_obj, C - n_obj)
            objects.append(obj)
            padded = np.zeros((k, C), dtype=np.int64)  # validation keeps ranks in range
            padded[:, : C - n_obj] = rob
            robot_orders.append(padded)
        cells = self.room_cells
        for room in range(R - 1):
            self.switch_pos[ids, room] = cells[objects[room][:, 0]] + (room * w, 0.0)
        self.goal_pos[ids] = cells[objects[R - 1]] + ((R - 1) * w, 0.0)
        if cfg.start == "random":
            rooms = np.asarray(cfg.random_rooms)[
                self.rng.integers(0, len(cfg.random_rooms), (k, N))
            ]
        elif cfg.start == "even":
            rooms = np.broadcast_to(
                np.asarray([cfg.random_rooms[r % len(cfg.random_rooms)] for r in range(N)]), (k, N)
            )
        else:
            rooms = np.full((k, N), int(cfg.start[4:]))
        rooms = rooms - 1
        one_hot = rooms[..., None] == np.arange(R)
        rank = (np.cumsum(one_hot, axis=1) - 1)[one_hot].reshape(k, N)
        orders = np.stack(robot_orders, axis=1)  # (k, R, C)
        cell = orders[np.arange(k)[:, None], rooms, rank]
        start = cells[cell] + np.stack([rooms * w, np.zeros_like(rooms)], axis=-1)
        self._in_switch[ids] = False
        self._in_goal[ids] = False
        if cfg.open_gates > 0:
            self.gate_open[ids] = self.rng.random((k, R - 1)) < cfg.open_gates
        self.points[ids, : R - 1] = self.switch_pos[ids]
        # Geodesic table: from room j to switch t the path leaves through the room's
        # right (j < t) or left door, then covers rest[e, j, t] metres (door to door,
        # last door to switch).
        doors, target = self.doors, np.arange(R - 1)
        j = np.arange(R)[:, None]
        last = np.where(j < target, target - 1, target).clip(0, R - 2)
        hops = np.maximum(np.abs(j - target) - 1, 0) * w
        tail = norm(self.switch_pos[ids][:, None, :, :] - doors[last][None])
        rest = np.zeros((k, N, R, R))
        rest[..., : R - 1] = np.where(j == target, 0.0, hops + tail)[:, None]
        goal_tail = norm(self.goal_pos[ids] - doors[R - 2])  # (k, N)
        rest[:, :, : R - 1, R - 1] = (R - 2 - np.arange(R - 1)) * w + goal_tail[..., None]
        self._rest[ids] = rest
        return start

    @property
    def _goal_dist(self):
        """``(n_envs, n_agents)`` distance of each robot to its own goal."""
        return self._extra_dist[..., 0]

    def _measure(self):
        goal = np.subtract(self.goal_pos, self.physics.pos, out=self._goal_rel)
        np.copyto(self._obs_vectors["goal"][..., 0], self._goal_rel_c, casting="same_kind")
        square = np.multiply(goal, goal, out=self._goal_sq)
        distance = np.add(square[..., 0], square[..., 1], out=self._extra_dist[..., 0])
        np.sqrt(distance, out=distance)

    def _update(self, previous_pos):
        cfg = self.config
        n = cfg.n_rooms - 1
        inside = self.point_dist[..., :n] < cfg.switch_radius
        np.logical_and(inside, ~self._in_switch, out=self.events[..., :n])
        self._in_switch = inside
        # Any robot in the switch region, as a count over robots (numpy's ``any``
        # over a short middle axis is several times slower than this sum).
        hits = np.einsum("ent->et", inside.view(np.int8))
        np.logical_or(self.gate_open, hits, out=self.gate_open)
        in_goal = self._goal_dist < cfg.goal_radius
        np.logical_and(in_goal, ~self._in_goal, out=self.events[..., n])
        self._in_goal = in_goal

    def _hold_events(self):
        n = self.config.n_rooms - 1
        self.events[..., :n] |= self._in_switch
        self.events[..., n] |= self._in_goal

    def keep_out(self, fatal):
        """Discs per robot (see :meth:`Scenario.keep_out`): ``switch_radius`` around each
        switch whose event is fatal for the robot, ``goal_radius`` around its own goal.
        ``(n_envs, n_agents, n_rooms, 3)``."""
        cfg = self.config
        n = cfg.n_rooms - 1
        shape = (self.n_envs, self.n_agents, n, 2)
        centres = np.concatenate(
            [np.broadcast_to(self.switch_pos[:, None], shape), self.goal_pos[:, :, None]], axis=2
        )
        radius = np.array([cfg.switch_radius] * n + [cfg.goal_radius])
        return self._landmark_discs(fatal[..., : n + 1], centres, radius)

    def stage_events(self, env_ids, words) -> np.ndarray:
        """Replay every robot's events on the gates (see :meth:`Scenario.stage_events`): a
        ``"<Colour> switch"`` event any robot has seen opens that switch's passage; robots
        stay where they are."""
        ids = np.asarray(env_ids, dtype=np.int64)
        column = {f"{c} switch": k for k, c in enumerate(self.config.switch_colours)}
        opened = np.zeros((len(ids), len(column)), dtype=bool)
        for row, team in enumerate(words):
            for name in (name for word in team for name in word):
                if name in column:
                    opened[row, column[name]] = True
        moved = opened.any(axis=1) & (opened & ~self.gate_open[ids]).any(axis=1)
        if moved.any():
            self.gate_open[ids[moved]] |= opened[moved]
            self.physics.set_gates(self.gate_open)
            self._restaged(ids[moved])
        return ids[moved]

    def _observe(self):
        # The gates change in few steps: rewrite their (slow, per-robot) field only then.
        gates = self.gate_open.tobytes()
        if gates != self._observed_gates:
            self.obs[..., self.observation_layout["gates_open"]] = self.gate_open[:, None, :]
            self._observed_gates = gates

    def _potential(self):
        """Geodesic distance through the doors to each switch and to the own goal."""
        R = self.config.n_rooms
        # The room, floor(x / room_width) clipped to 0..R-1, as the number of room starts
        # at or left of x (the same integer; one search instead of a slow floor_divide).
        room = self._room_starts.searchsorted(self.physics.pos[..., 0].reshape(-1), "right")
        key = np.add(self._room_rows, room, out=self._room_index)
        phi = self._dist_store.reshape(-1).take(self._source.take(key, axis=0))
        phi += self._rest.reshape(-1, R).take(key, axis=0)
        return phi.reshape(self.n_envs, self.n_agents, R)

    def _reached(self):
        return self.events[..., : len(self.subtasks)]

    def _progress(self):
        # Counts as einsums over int8 views: numpy's ``sum`` over a short axis is slower.
        gates = np.einsum("eg->e", self.gate_open.view(np.int8), dtype=np.int64)
        goals = np.einsum("en->e", self._in_goal.view(np.int8), dtype=np.int64)
        return (gates + goals).astype(np.float64)

    def _success(self):
        return self._in_goal.all(axis=1)

    def _draw(self, canvas, e):
        cfg = self.config
        for room, colour in enumerate(cfg.switch_colours):
            hit = self.gate_open[e, room]
            canvas.square(self.switch_pos[e, room], cfg.switch_radius, COLOURS[colour], filled=hit)
        for r in range(self.n_agents):
            canvas.circle(
                self.goal_pos[e, r], cfg.goal_radius, COLOURS["Green"], filled=False, width=2
            )


def _room_starts(room_width: float, n_rooms: int) -> np.ndarray:
    """``(n_rooms - 1,)`` the least x with ``floor_divide(x, room_width) >= k``, k = 1..n-1.

    Found by stepping ulps from ``k * room_width``, so a search over them reproduces
    numpy's floor division exactly, rounding at the room edges included.
    """
    starts = []
    for k in range(1, n_rooms):
        x = k * room_width
        while np.floor_divide(x, room_width) < k:
            x = np.nextafter(x, np.inf)
        while np.floor_divide(np.nextafter(x, -np.inf), room_width) >= k:
            x = np.nextafter(x, -np.inf)
        starts.append(x)
    return np.array(starts)
