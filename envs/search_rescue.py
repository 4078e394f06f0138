"""The search-and-rescue scenario (paper, Sec. V-C, Table I).

A heterogeneous team (by default 2 scouts and 2 carriers; robots ``0..n_scouts-1``
are the scouts) must discover targets hidden in an open arena and carry each to its
assigned bay. Every target has a *report*, a position every robot observes from the
start (a casualty call), and lies hidden within ``report_radius`` of it. A target is
*found* for good once a scout comes within ``sensing_radius``; until then no robot
observes the target itself. A carrier within
``attach_radius`` of a found target is attached to it (to its nearest one only) and
stays attached within ``hold_radius`` (a grasp, not a proximity test); a
target is *lifted* while ``carriers_to_lift`` carriers are attached together, and
then moves with the mean displacement of its attached carriers. A lifted target
within ``bay_radius`` of its bay is *rescued* and stays there.

Events: ``"Target i found"`` (a scout entering sensing range of target i),
``"Target i lifted"`` (a carrier that becomes part of a lift of target i),
``"Target i rescued"`` (every robot within sensing range of target i when it is
rescued), ``"No event"``. Sub-tasks: ``"find target i"``, ``"lift target i"``,
``"carry target i to bay"``, ``"avoid target i"``, ``"watch bay i"``. Shaped rewards:
finding is rewarded for nearing the report (what the scouts observe), lifting and carrying
for nearing the true target and its bay (observed once found); avoiding costs for nearing
the target within ``AVOID_MARGIN`` of its sensing disc (a scout that must not find it
yet); watching for nearing bay i until within :meth:`SearchRescue.watch_radius` of it,
from where a robot sees the target's rescue itself (a waiting scout that hears of it only
from a teammate in range may never hear).

Examples:
    >>> import numpy as np
    >>> env = SearchRescue(SearchRescueConfig(), seed=0)
    >>> env.agents
    ('scout_0', 'scout_1', 'carrier_0', 'carrier_1')
    >>> env.event_names[:3]
    ('Target 1 found', 'Target 2 found', 'Target 1 lifted')
    >>> env.step(np.zeros((1, 4, 2))).obs.shape
    (1, 4, 25)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .base import ArenaConfig, EnvConfigError, Scenario, _check_int, _check_positive, norm
from .render import COLOURS

__all__ = [
    "TARGET_FOUND",
    "TARGET_HIDDEN",
    "TARGET_LIFTED",
    "TARGET_RESCUED",
    "SearchRescue",
    "SearchRescueConfig",
]

TARGET_HIDDEN, TARGET_FOUND, TARGET_LIFTED, TARGET_RESCUED = 0, 1, 2, 3

#: The band (metres) beyond ``sensing_radius`` in which ``"avoid target i"`` costs.
AVOID_MARGIN = 0.3
_TARGET_COLOURS = ("Orange", "Magenta", "Cyan", "Brown")


@dataclass(frozen=True)
class SearchRescueConfig(ArenaConfig):
    """Search-and-rescue settings (plus the shared :class:`ArenaConfig` fields)."""

    n_robots: int = 4
    """Number of robots: ``n_scouts`` scouts, the others carriers."""
    n_scouts: int | None = None
    """Number of scouts (robots ``0..n_scouts-1``); None means ``n_robots // 2``."""
    n_targets: int = 2
    """Number of targets (and of bays, one assigned to each target)."""
    width: float = 6.0
    """Arena width in metres."""
    height: float = 6.0
    """Arena height in metres."""
    sensing_radius: float = 0.8
    """A scout this close to a target finds it; robots this close see a rescue."""
    attach_radius: float = 0.3
    """A carrier this close to a found target is attached to it (metres)."""
    hold_radius: float | None = 0.45
    """An attached carrier stays attached while this close (metres; grasp hysteresis:
    a carrier that drifts a few centimetres mid-carry does not drop the target, as the
    carry needs the carriers' velocities in step). None: ``attach_radius``, attachment
    recomputed from scratch every step."""
    carriers_to_lift: int = 2
    """Carriers that must be attached together for a target to move."""
    bay_radius: float = 0.3
    """A lifted target this close to its bay is rescued (metres)."""
    report_radius: float = 0.6
    """Each target lies uniformly within this distance of its report (metres; 0: on it).
    Below ``sensing_radius``, a scout at the report always finds the target."""
    max_steps: int = 800
    """Steps after which an episode is truncated."""
    scout_clearance: float | None = None
    """Scouts start farther than this from every target (metres), where the free start
    cells allow; None: ``sensing_radius``, so that no target is found before anyone
    moves (a scout starting on target 2 made a ``mutex`` episode fail at step 0 in about
    one episode in ten); 0: anywhere."""

    carry_frame: str = "robot"
    """Where a carrier in a lift observes each bay: ``"robot"``, relative to itself like
    every other landmark; ``"load"``, relative to the target it carries (``bay - target``),
    the displacement that puts the load on the bay. In the robot frame carriers that steer
    themselves onto the bay can park the load short of it: when both grasped it from one
    side, the first to reach the bay stops there and the safety filter holds the other
    back (13 of 400 episodes of a policy trained in the robot frame, 2026-12-24)."""
    carrier_priority: float = 100.0
    """Right of way of a carrier in a lift, in the safety filter
    (:meth:`SearchRescue.right_of_way`): a change to its command costs this many times
    that of a robot carrying nothing, so others make way for the load (1: no right of
    way)."""

    def validate(self) -> None:
        """Raise :class:`EnvConfigError` naming the first invalid field."""
        super().validate()
        _check_int(self, "n_targets", minimum=1)
        if self.carry_frame not in ("robot", "load"):
            raise EnvConfigError(f"carry_frame must be 'robot' or 'load', got {self.carry_frame!r}")
        if self.scout_clearance is not None:
            _check_positive(self, "scout_clearance", allow_zero=True)
        _check_int(self, "carriers_to_lift", minimum=1)
        for name in (
            "width", "height", "sensing_radius", "attach_radius", "bay_radius",
            "carrier_priority",
        ):  # fmt: skip
            _check_positive(self, name)
        _check_positive(self, "report_radius", allow_zero=True)
        if self.n_targets > len(_TARGET_COLOURS):
            raise EnvConfigError(
                f"n_targets must be at most {len(_TARGET_COLOURS)}, got {self.n_targets}"
            )
        scouts = self.scouts
        if isinstance(scouts, bool) or not isinstance(scouts, int) or scouts < 1:
            raise EnvConfigError(f"n_scouts must be an int >= 1, got {self.n_scouts!r}")
        if self.n_robots - scouts < self.carriers_to_lift:
            raise EnvConfigError(
                f"n_robots {self.n_robots} with {scouts} scouts leaves fewer carriers than "
                f"carriers_to_lift={self.carriers_to_lift}"
            )
        if self.hold_radius is not None:
            _check_positive(self, "hold_radius")
        if self.hold_radius is not None and not self.hold_radius >= self.attach_radius:
            raise EnvConfigError(
                f"hold_radius {self.hold_radius} must be at least attach_radius "
                f"{self.attach_radius} (or None)"
            )
        if self.attach_radius <= self.robot_radius:
            raise EnvConfigError(
                f"attach_radius {self.attach_radius} must exceed robot_radius {self.robot_radius}"
            )

    @property
    def scouts(self) -> int:
        """The number of scouts (``n_scouts`` resolved)."""
        return self.n_robots // 2 if self.n_scouts is None else self.n_scouts


class SearchRescue(Scenario):
    """Batched search-and-rescue scenario; see the module docstring."""

    name = "search_rescue"
    config_class = SearchRescueConfig
    points_fields = ("targets", "bays", "reports")
    _needs_previous_pos = True

    def _agent_names(self):
        s = self.config.scouts
        return (
            *(f"scout_{i}" for i in range(s)),
            *(f"carrier_{i}" for i in range(self.n_agents - s)),
        )

    def _event_names(self):
        T = range(1, self.config.n_targets + 1)
        return (
            *(f"Target {i} found" for i in T),
            *(f"Target {i} lifted" for i in T),
            *(f"Target {i} rescued" for i in T),
        )

    def _subtask_names(self):
        T = range(1, self.config.n_targets + 1)
        return (
            *(f"find target {i}" for i in T),
            *(f"lift target {i}" for i in T),
            *(f"carry target {i} to bay" for i in T),
            *(f"avoid target {i}" for i in T),
            *(f"watch bay {i}" for i in T),
        )

    @property
    def watch_radius(self) -> float:
        """Metres: a robot this close to a bay is within ``sensing_radius`` of any target
        rescued there (``sensing_radius - bay_radius``, less 0.05 m of margin)."""
        cfg = self.config
        return max(cfg.sensing_radius - cfg.bay_radius - 0.05, 0.0)

    def _observation_fields(self):
        T = self.config.n_targets
        return (
            ("targets", 2 * T),
            ("bays", 2 * T),
            ("reports", 2 * T),
            ("is_scout", 1),
            ("found", T),
            ("lifted", T),
            ("rescued", T),
            ("attached", T),
        )

    def _build(self):
        cfg = self.config
        W, H = cfg.width, cfg.height
        walls = [(0, 0, W, 0), (W, 0, W, H), (W, H, 0, H), (0, H, 0, 0)]
        self.cells = self._cells_in(0, W, 0, H)
        T, N, E = cfg.n_targets, cfg.n_robots, self.n_envs
        if 2 * T + N > len(self.cells):
            raise EnvConfigError(
                f"n_robots {N} plus {2 * T} targets and bays exceed the {len(self.cells)} start "
                f"cells (cell_size={cfg.cell_size})"
            )
        self.is_scout = np.arange(N) < cfg.scouts
        self.target_pos = np.zeros((E, T, 2))
        self.bay_pos = np.zeros((E, T, 2))
        self.report_pos = np.zeros((E, T, 2))
        self.found = np.zeros((E, T), dtype=bool)
        self.lifted = np.zeros((E, T), dtype=bool)
        self.rescued = np.zeros((E, T), dtype=bool)
        self.attached = np.zeros((E, N, T), dtype=bool)
        self._in_sense = np.zeros((E, N, T), dtype=bool)
        self._lifting = np.zeros((E, N, T), dtype=bool)
        self._entered = np.zeros((E, N, T), dtype=bool)
        self._no_bonus = np.zeros((E, N, T), dtype=bool)  # avoid and watch: no reach bonus
        self.points = np.zeros((E, 3 * T, 2))
        self._low = np.full(2, cfg.robot_radius)
        # Per-copy status rows, [found, lifted, rescued] (adjacent observation fields).
        self._status = np.zeros((E, 3 * T), dtype=bool)
        self._progress_weight = np.array([1] * T + [1] * T + [2] * T, dtype=np.int8)
        self._to_bay = np.zeros((E, T))
        self._high = np.array([W, H]) - cfg.robot_radius
        self._point_mask = np.ones((E, N, 2 * 3 * T))
        self._target_dist = np.zeros((E, N, T))
        self._is_carrier = np.zeros((E, N, T), dtype=bool)
        self._is_carrier[:, cfg.scouts :] = True
        self._mask_found = b""
        self._observed_status = b""
        return (W, H), np.array(walls, dtype=float), np.zeros((0, 4))

    def _reset_copies(self, ids):
        T = self.config.n_targets
        objects, robots = self._draw_cells(len(ids), len(self.cells), 2 * T, self.n_agents)
        self.report_pos[ids] = self.cells[objects[:, :T]]
        self.bay_pos[ids] = self.cells[objects[:, T:]]
        # Uniform in the report's disc, kept inside the arena.
        radius = self.config.report_radius * np.sqrt(self.rng.random((len(ids), T)))
        angle = self.rng.uniform(0.0, 2 * np.pi, (len(ids), T))
        offset = radius[..., None] * np.stack([np.cos(angle), np.sin(angle)], axis=-1)
        self.target_pos[ids] = np.clip(self.report_pos[ids] + offset, self._low, self._high)
        clearance = self.config.scout_clearance
        if clearance is None:
            clearance = self.config.sensing_radius
        if clearance > 0:
            robots = self._clear_scouts(objects, self.target_pos[ids], clearance)
        for array in (
            self.found,
            self.lifted,
            self.rescued,
            self.attached,
            self._in_sense,
            self._lifting,
        ):
            array[ids] = False
        self.points[ids, :T] = self.target_pos[ids]
        self.points[ids, T : 2 * T] = self.bay_pos[ids]
        self.points[ids, 2 * T :] = self.report_pos[ids]
        return self.cells[robots]

    def _clear_scouts(self, objects: np.ndarray, targets: np.ndarray, clearance: float):
        """Robot cells ``(k, n_agents)``, scouts first on free cells farther than
        ``clearance`` from every target (nearer ones only when no other is free)."""
        k, n_cells = objects.shape[0], len(self.cells)
        rows = np.arange(k)[:, None]
        keys = self.rng.random((k, n_cells))
        keys[rows, objects] = np.inf  # reports and bays
        gap = np.linalg.norm(self.cells[None, :, None, :] - targets[:, None, :, :], axis=-1)
        near = gap.min(axis=2) <= clearance
        scouts = np.argsort(keys + 2.0 * near, axis=1, kind="stable")[:, : self.config.scouts]
        keys[rows, scouts] = np.inf
        others = np.argsort(keys, axis=1, kind="stable")[:, : self.n_agents - scouts.shape[1]]
        return np.concatenate([scouts, others], axis=1)

    def _move_points(self, previous_pos):
        # Lifted targets follow their carriers (attachment as of the previous step).
        if self.lifted.any():
            weight = (self.attached & self.lifted[:, None, :]).astype(np.float64)
            moved = np.einsum("ent,enc->etc", weight, self.physics.pos - previous_pos)
            count = np.maximum(weight.sum(axis=1), 1.0)[..., None]
            np.clip(self.target_pos + moved / count, self._low, self._high, out=self.target_pos)
            self.points[:, : self.config.n_targets] = self.target_pos

    def _hide_points(self, rel):
        # Hidden (not yet found) targets are not observed: zero their relative position
        # (times 0, which keeps the sign of zero a float32 product had). The mask over
        # every point (1 elsewhere) makes it one contiguous product; it changes only when
        # a target is found or an episode starts.
        found = self.found.tobytes()
        if found != self._mask_found:
            T = self.config.n_targets
            self._point_mask[:, :, : 2 * T] = np.repeat(self.found, 2, axis=1)[:, None, :]
            self._mask_found = found
        np.multiply(rel, self._point_mask, out=rel)

    def _measure(self):
        # Target-to-bay distances, for rescue and shaping (targets move only before this).
        self._to_bay = norm(self.target_pos - self.bay_pos)

    def _update(self, previous_pos):
        cfg = self.config
        T = cfg.n_targets
        events = self.events
        S = cfg.scouts  # robots 0..S-1 are the scouts, the others carriers
        # (E, N, T), copied out of the wider point rows once so what follows runs contiguous.
        distance = self._target_dist
        np.copyto(distance, self.point_dist[..., :T])
        sense = distance < cfg.sensing_radius
        self._entered = sense & ~self._in_sense
        events[:, :S, :T] = self._entered[:, :S]
        self._in_sense = sense
        # Counts over robots stand in for ``any``/``sum`` over the short robot axis,
        # which numpy reduces several times slower.
        scouts_in = np.einsum("ent->et", sense[:, :S].view(np.int8))
        newly_found = (scouts_in > 0) & ~self.found
        self.found |= newly_found
        attached, lifted = self._attachment(distance)
        lifting = attached & lifted[:, None, :]
        events[..., T : 2 * T] = lifting & ~self._lifting
        self._lifting = lifting
        at_bay = self._to_bay < cfg.bay_radius
        rescued_now = lifted & at_bay
        if rescued_now.any():
            self.rescued |= rescued_now
            events[..., 2 * T : 3 * T] = sense & rescued_now[:, None, :]
            lifted &= ~rescued_now
            attached &= ~rescued_now[:, None, :]
        self.lifted = lifted
        self.attached = attached
        if newly_found.any():  # reveal the found targets in this step's observation
            self._sense()

    def _hold_events(self):
        T, S = self.config.n_targets, self.config.scouts
        events = self.events
        events[:, :S, :T] |= self._in_sense[:, :S]
        events[..., T : 2 * T] |= self._lifting & self.lifted[:, None, :]
        events[..., 2 * T : 3 * T] |= self._in_sense & self.rescued[:, None, :]

    def _attachment(self, distance):
        """``(attached (E, N, T), lifted (E, T))`` from the robot-target distances: a
        carrier is attached to its nearest found, unrescued target within reach
        (``attach_radius``, or ``hold_radius`` for one attached already), except that a
        carrier in a lift keeps its target while within ``hold_radius`` even where another
        is nearer (a grasp mid-carry is not taken over; ``hold_radius`` None: every
        attachment is the ``attach_radius`` proximity test, every step)."""
        cfg = self.config
        T = cfg.n_targets
        # Per copy, repeated per robot: one row copy, not a broadcast over a short axis.
        eligible = self.found & ~self.rescued
        eligible = np.repeat(eligible, self.n_agents, axis=0).reshape(distance.shape)
        eligible &= self._is_carrier
        # Nearest among the eligible targets only: a rescued target on its bay, or a
        # hidden one, beside the found target must not block the grasp.
        reach = np.where(eligible, distance, np.inf)
        attached = np.less(reach, cfg.attach_radius)
        hold = cfg.hold_radius is not None and cfg.hold_radius > cfg.attach_radius
        if hold:
            attached |= self.attached & np.less(reach, cfg.hold_radius)
        if T > 1:
            nearest = reach[..., 0].copy()
            for t in range(1, T):  # over targets, not robots
                np.minimum(nearest, reach[..., t], out=nearest)
            is_nearest = np.empty_like(attached)
            for t in range(T):
                np.less_equal(reach[..., t], nearest, out=is_nearest[..., t])
            attached &= is_nearest
            if hold:  # a carrier in a lift keeps that target, nearest or not
                carrying = self.attached & self.lifted[:, None, :] & np.less(reach, cfg.hold_radius)
                in_lift = carrying[..., 0].copy()
                for t in range(1, T):
                    in_lift |= carrying[..., t]
                attached = np.where(in_lift[..., None], carrying, attached)
        carriers = np.einsum("ent->et", attached.view(np.int8), dtype=np.int64)
        return attached, carriers >= cfg.carriers_to_lift

    def stage_targets(self, env_ids, status) -> np.ndarray:
        """Start copies ``env_ids`` mid-task with each target in a given ``status``.

        ``status`` is ``(k, n_targets)``: ``TARGET_HIDDEN``, ``TARGET_FOUND``,
        ``TARGET_LIFTED`` (the ``carriers_to_lift`` free carriers nearest to it are moved
        around it and hold it) or ``TARGET_RESCUED`` (it sits on its bay). Observations,
        event detectors and reward baselines follow, so the next step fires only its own
        events. Returns ``(n_envs, n_agents, obs_dim)`` observations of every copy.

        Raises:
            EnvConfigError: a status of the wrong shape or value, or more lifted targets
                in a copy than its carriers can hold.
        """
        cfg = self.config
        ids = np.asarray(env_ids, dtype=np.int64)
        status = np.asarray(status, dtype=np.int8)
        T, S, need = cfg.n_targets, cfg.scouts, cfg.carriers_to_lift
        if status.shape != (len(ids), T):
            raise EnvConfigError(f"stage_targets needs status of shape {(len(ids), T)}")
        if not np.isin(status, (TARGET_HIDDEN, TARGET_FOUND, TARGET_LIFTED, TARGET_RESCUED)).all():
            raise EnvConfigError(f"stage_targets: unknown target status in {np.unique(status)}")
        lifted = status == TARGET_LIFTED
        if (lifted.sum(axis=1) * need > self.n_agents - S).any():
            raise EnvConfigError(
                f"stage_targets: {self.n_agents - S} carriers cannot hold "
                f"{int(lifted.sum(axis=1).max())} lifted targets ({need} each)"
            )
        rescued = status == TARGET_RESCUED
        self.found[ids] = status != TARGET_HIDDEN
        self.rescued[ids] = rescued
        self.target_pos[ids] = np.where(rescued[..., None], self.bay_pos[ids], self.target_pos[ids])
        pos = self.physics.pos[ids].copy()
        ring = 0.6 * cfg.attach_radius
        busy: dict[int, set[int]] = {}
        for row, t in zip(*np.nonzero(lifted), strict=True):
            taken = busy.setdefault(int(row), set())
            free = [r for r in range(S, self.n_agents) if r not in taken]
            gap = np.linalg.norm(pos[row, free] - self.target_pos[ids[row], t], axis=1)
            chosen = [free[j] for j in np.argsort(gap, kind="stable")[:need]]
            angle = self.rng.uniform(0, 2 * np.pi) + 2 * np.pi * np.arange(need) / need
            around = ring * np.stack([np.cos(angle), np.sin(angle)], axis=1)
            pos[row, chosen] = np.clip(self.target_pos[ids[row], t] + around, self._low, self._high)
            taken.update(chosen)
        self.points[ids, :T] = self.target_pos[ids]
        self.physics.set_state(ids, pos)
        self._sense()
        self.attached[ids] = False  # staged from scratch: no grasp held over
        attached, now_lifted = self._attachment(self.point_dist[..., :T])
        self.attached[ids] = attached[ids]
        self.lifted[ids] = now_lifted[ids]
        self._lifting[ids] = attached[ids] & now_lifted[ids][:, None, :]
        self._in_sense[ids] = self.point_dist[ids, :, :T] < cfg.sensing_radius
        self._restaged(ids)
        return self.obs.copy()

    def right_of_way(self) -> np.ndarray | None:
        """Safety-filter weights: ``carrier_priority`` for a carrier attached to a lifted
        target, 1 for the other robots (``None`` when ``carrier_priority`` is 1)."""
        if self.config.carrier_priority == 1.0:
            return None
        lifting = (self.attached & self.lifted[:, None, :]).any(axis=2)
        return np.where(lifting, self.config.carrier_priority, 1.0)

    def keep_out(self, fatal):
        """Discs per robot (see :meth:`Scenario.keep_out`): a scout for which ``Target i
        found`` is fatal stays out of the target's sensing disc, widened by
        ``report_radius`` around its report while the target is hidden (the event fires on
        every entry, found or not); a carrier for which ``Target i lifted`` is fatal stays
        beyond ``attach_radius`` of the found target. ``(n_envs, n_agents, 2 T, 3)``."""
        cfg = self.config
        T = cfg.n_targets
        scout = self.is_scout[None, :, None]
        seen = np.where(self.found[..., None], self.target_pos, self.report_pos)[:, None]
        sensed = np.where(self.found, cfg.sensing_radius, cfg.sensing_radius + cfg.report_radius)
        graspable = (self.found & ~self.rescued)[:, None, :] & ~scout
        finding = self._landmark_discs(fatal[..., :T] & scout, seen, sensed[:, None])
        lifting = self._landmark_discs(
            fatal[..., T : 2 * T] & graspable, self.target_pos[:, None], cfg.attach_radius
        )
        return np.concatenate([finding, lifting], axis=2)

    def stage_events(self, env_ids, words) -> np.ndarray:
        """Replay the events of each copy's robot that has seen the most on its targets
        (see :meth:`Scenario.stage_events`): ``"Target i found"`` finds target i,
        ``"... lifted"`` lifts a found target (while free carriers remain),
        ``"... rescued"`` puts a found target on its bay."""
        cfg = self.config
        ids = np.asarray(env_ids, dtype=np.int64)
        T, need = cfg.n_targets, cfg.carriers_to_lift
        capacity = (self.n_agents - cfg.scouts) // need
        status = np.full((len(ids), T), TARGET_HIDDEN, dtype=np.int8)
        for row, (_, word) in enumerate(self._deepest(words)):
            for name in word:
                parts = name.split()
                if len(parts) != 3 or parts[0] != "Target" or not parts[1].isdigit():
                    continue
                t, what = int(parts[1]) - 1, parts[2]
                if not 0 <= t < T:
                    continue
                current = status[row, t]
                if what == "found" and current == TARGET_HIDDEN:
                    status[row, t] = TARGET_FOUND
                elif what == "lifted" and current == TARGET_FOUND:
                    if (status[row] == TARGET_LIFTED).sum() < capacity:
                        status[row, t] = TARGET_LIFTED
                elif what == "rescued" and current in (TARGET_FOUND, TARGET_LIFTED):
                    status[row, t] = TARGET_RESCUED
        moved = (status != TARGET_HIDDEN).any(axis=1)
        if moved.any():
            self.stage_targets(ids[moved], status[moved])
        return ids[moved]

    def _observe(self):
        if self.config.carry_frame == "load":
            self._observe_load_frame()
        # These fields change in few steps: rewrite their (slow, per-robot) fields only then.
        key = b"".join(a.tobytes() for a in (self.found, self.lifted, self.rescued, self.attached))
        if key == self._observed_status:
            return
        self._observed_status = key
        layout = self.observation_layout
        obs = self.obs
        obs[..., layout["is_scout"]] = self.is_scout[None, :, None]
        start = layout["found"].start  # found, lifted, rescued are adjacent fields
        obs[..., start : start + 3 * self.config.n_targets] = self._status_rows()[:, None, :]
        obs[..., layout["attached"]] = self.attached

    def _observe_load_frame(self):
        # After _sense wrote every bay relative to the robot: a carrier in a lift of target
        # t sees bay t relative to the target instead (the load frame), written in place
        # through the complex view of the observed points that _sense fills.
        carrying = self.attached & self.lifted[:, None, :]
        if carrying.any():
            T = self.config.n_targets
            load = self._points_c[:, None, T : 2 * T] - self._points_c[:, None, :T]  # bay - target
            np.copyto(self._obs_points[:, :, T : 2 * T], load, casting="same_kind", where=carrying)

    def _status_rows(self):
        """``(n_envs, 3 n_targets)`` bool: found, lifted, rescued."""
        T = self.config.n_targets
        status = self._status
        status[:, :T] = self.found
        status[:, T : 2 * T] = self.lifted
        status[:, 2 * T :] = self.rescued
        return status

    def _potential(self):
        T = self.config.n_targets
        to_target = self.point_dist[..., :T]  # (E, N, T), true positions
        to_report = self.point_dist[..., 2 * T :]
        to_bay = self._to_bay[:, None, :]
        # "avoid target i": the depth inside a band around the target's sensing disc, so
        # that nearing it costs and leaving it pays, and the far field is flat.
        depth = np.maximum(self.config.sensing_radius + AVOID_MARGIN - to_target, 0.0)
        # "watch bay i": the way still to go into the disc from which a rescue is seen.
        watch = np.maximum(self.point_dist[..., T : 2 * T] - self.watch_radius, 0.0)
        return np.concatenate([to_report, to_target, to_target + to_bay, depth, watch], axis=-1)

    def _reached(self):
        T = self.config.n_targets
        # Entering the sensing disc ends an avoid sub-task with no bonus (the violation
        # is the task automaton's to punish).
        # Watching has no end either: no bonus.
        bonus = [self._entered, self.events[..., T : 3 * T], self._no_bonus, self._no_bonus]
        return np.concatenate(bonus, axis=-1)

    def _progress(self):
        # found + (lifted or rescued) + rescued; a rescued target is never lifted.
        milestones = np.einsum("et,t->e", self._status_rows().view(np.int8), self._progress_weight)
        return milestones.astype(np.float64)

    def _success(self):
        return self.rescued.all(axis=1)

    def _draw(self, canvas, e):
        cfg = self.config
        for t in range(cfg.n_targets):
            colour = COLOURS[_TARGET_COLOURS[t]]
            canvas.square(self.bay_pos[e, t], cfg.bay_radius, colour, filled=False)
            if not self.found[e, t]:
                canvas.circle(
                    self.report_pos[e, t], max(cfg.report_radius, 0.05), colour, filled=False
                )
            if self.found[e, t]:
                canvas.cross(self.target_pos[e, t], 0.12, colour, width=3)
            else:
                canvas.cross(self.target_pos[e, t], 0.08, (215, 215, 215), width=1)
            canvas.circle(self.target_pos[e, t], cfg.attach_radius, (230, 230, 230), filled=False)
        for r in range(self.n_agents):
            if self.is_scout[r]:
                canvas.circle(
                    self.physics.pos[e, r], cfg.sensing_radius, (225, 235, 250), filled=False
                )
