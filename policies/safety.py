"""Control-barrier-function safety filter for single-integrator robot teams (OSQP, exact 2-D).

Each step the filter returns the command closest to the nominal one that keeps every pair of
robots at least ``safe_distance`` apart, every robot ``wall_distance`` from every wall, and
every robot outside each of its own keep-out discs:

    min_u  sum_i ||u_i - u_nom,i||^2
    s.t.   -2 (p_i - p_j) . (u_i - u_j) <= gamma h_ij,   h_ij = ||p_i - p_j||^2 - D^2
           -2 (p_i - c_iw) . u_i        <= gamma h_iw,   h_iw = ||p_i - c_iw||^2 - r^2
           -2 (p_i - c_ik) . u_i        <= gamma h_ik,   h_ik = ||p_i - c_ik||^2 - R_ik^2
           |u_i|_inf <= v_max                  (speed_set="box"), or
           |n_k . u_i| <= v_max cos(pi/m), k < m/2 (speed_set="polygon": ||u_i|| <= v_max)

with ``c_iw`` the point of wall segment ``w`` closest to robot ``i``, and ``(c_ik, R_ik)`` the
centre and radius of robot ``i``'s keep-out disc ``k`` (``keep_out[i, k]``; a disc constrains
only the robots whose rows list it). This is the barrier
certificate of Wang, Ames and Egerstedt, "Safety barrier certificates for collisions-free
multirobot systems", IEEE T-RO 2017, in the form the Robotarium uses (Wilson et al. 2020). The
barriers are convex, so the same inequality is a *discrete-time* barrier: a step ``p += u dt``
with ``gamma dt <= 1`` gives ``h(p + u dt) >= (1 - gamma dt) h(p) >= 0`` (see
``_safety_geometry``). ``D``, ``r`` and ``R_ik`` are the configured distances and the disc radii
plus a small ``margin`` that absorbs the solver tolerance.

Solving (centralized): the OSQP problem is set up once and each step only its matrix entries,
bounds and linear term are updated, warm-started, and the status checked.

* ``mode="centralized"``: one QP over all ``2 n`` velocities. Rows are kept only for pairs
  whose constraint can bind for some command in the velocity box (``gamma h <= 2 v_max
  ||2 d||_1``; the others are redundant, so the pruning is exact). Rows live in a neighbour
  list: the pattern holds every pair within the largest binding distance plus ``skin`` and is
  rebuilt only when a bindable pair is missing from it (molecular-dynamics Verlet lists). A
  rebuild carries the last primal and the duals of the pairs it keeps over as the warm start,
  and sets OSQP up with that step's data (one factorisation). The polygon's rows are
  ``speed_slots`` face pairs per robot, whose normals change with the values each step (the
  pattern stays): those nearest the robot's last command, and after a solution that crosses
  another face, that face's (solved again until none is crossed).
* ``mode="decentralized"``: each robot solves for its own 2 velocities with its
  ``max_neighbors`` nearest bindable neighbours, taking half of each pair's budget
  (``-2 d_ij . u_i <= gamma h_ij / 2``), as in the Robotarium's decentralized certificate; the
  two halves add up to the centralized constraint, so safety is kept. Walls and keep-out discs
  are static, so their rows keep the whole budget. The ``n`` small QPs are independent, and
  each has 2 variables, so each is solved *exactly* without a solver: the optimum is the
  nominal command, its projection onto one constraint line, or a crossing of two lines,
  whichever is closest among the feasible ones
  (:func:`~teamdfa.policies._safety_geometry.project_onto_halfplanes`), vectorised over the
  team. An empty polygon is an exact infeasibility verdict for that robot. (As one
  block-diagonal OSQP problem the slowest robot set the iteration count for all: at 50 robots
  the median step took 160 ADMM iterations, and some steps with feasible QPs hit the
  iteration limit and stopped the team.)

Right of way (``weights``): with per-robot weights ``w_i`` the objective is ``sum_i w_i ||u_i -
u_nom,i||^2`` (centralized: the QP's diagonal Hessian, updated in place), and decentralized
each robot takes the share ``w_i / (w_i + w_j)`` of a pair's budget. Where robots must give
way, the heavier one keeps more of its command: a carrier that teammates crowd at its
destination is let through (in retrieve-the-flag, 12 robots: 87.5% -> 100% success).
Equal weights are the unweighted QP. Centralized, a heavy robot can push lighter ones aside
(they move away so that it can keep its command); decentralized it only keeps the larger
share, and a lighter robot in its way must not close in on it but need not leave.

Walls and keep-out discs are obstacles of one robot each: per robot, its ``max_walls`` nearest
bindable walls and ``max_keep_out`` nearest bindable discs get obstacle slot rows (pruned like
the pairs). The centralized wall slots join the pattern the first time walls are given, the
disc slots the first time discs are (one rebuild each), and both stay: without obstacles they
would be inert rows that still cost every ADMM iteration and refactorisation.

Fallback: a solve that is not ``solved``, or a command that would bring a pair (or a robot and
a wall, or a robot and one of its discs) below its distance and closer than now (checked on
*all* pairs, walls and discs, after every solve), is replaced by a safe stop and reported in
the result's ``status``; no exception is raised for a bad state (a robot inside one of its
discs may only keep from approaching its centre), only for malformed input
(:class:`SafetyError`).
``fallback="stop_all"`` stops every robot (positions unchanged, always safe);
``"stop_component"`` stops the robots of each group of interacting robots that contains a
violated constraint and keeps the others' commands when they pass the check (otherwise all
stop).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from ._safety_geometry import (
    check_keep_out,
    check_walls,
    max_binding_distance,
    next_step_violations,
    onto_polygon,
    pair_redundant,
    polygon_normals,
    project_onto_halfplanes,
    project_onto_halfplanes_in_polygon,
    segment_geometry,
)
from ._safety_osqp import OSQP_INFINITY, FixedPatternQP

__all__ = [
    "SafetyConfig",
    "SafetyError",
    "SafetyFilter",
    "SafetyResult",
    "cvxpy_reference",
    "polygon_normals",
    "project_onto_polygon",
]

Mode = Literal["centralized", "decentralized"]
Fallback = Literal["stop_all", "stop_component"]
SpeedSet = Literal["box", "polygon"]

_ROW_TOLERANCE = 1e-4
"""Slack (in barrier-rate units) under which a constraint counts as satisfied / active."""

_SLOT_ROUNDS = 8
"""Most repeated solves per step when a solution crosses a face outside the speed slots."""

_BOX_NORMALS = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
"""Rows of the velocity box ``|u|_inf <= v_max`` of one robot."""


class SafetyError(ValueError):
    """Malformed input to the safety filter (bad shapes, non-finite values, bad config)."""


@dataclass(frozen=True)
class SafetyConfig:
    """Settings of :class:`SafetyFilter` (one source of truth; JSON-serialisable)."""

    safe_distance: float = 0.2
    """Smallest allowed centre-to-centre distance between two robots (2 x robot radius)."""
    wall_distance: float | None = None
    """Smallest allowed distance from a robot centre to a wall; ``None`` = ``safe_distance/2``."""
    gamma: float = 10.0
    """Barrier gain: ``h`` may shrink at most by the factor ``1 - gamma dt`` per step."""
    dt: float = 0.05
    """Control period in seconds; ``gamma * dt <= 1`` is required for discrete-time safety."""
    v_max: float | None = 0.5
    """Speed bound: on each velocity component (``|u_i|_inf <= v_max``, ``speed_set="box"``) or
    on the speed (``speed_set="polygon"``); ``None`` = unbounded (then no pair is provably
    redundant and every pair gets a row)."""
    speed_set: SpeedSet = "box"
    """The commands a robot can carry out: ``"box"`` (each component up to ``v_max``, the
    Robotarium's form) or ``"polygon"``, the regular ``speed_sides``-gon inscribed in the disc
    of radius ``v_max`` (``speed_sides / 2`` rows per robot, ``|n_k . u| <= v_max
    cos(pi / speed_sides)``), for robots that scale a faster command down to ``v_max`` (the
    teamdfa scenarios do): a box command's speed reaches ``sqrt 2 v_max``, and scaled down it
    is no longer the certified one (robots touched so at 6-12 robots). Pair pruning keeps
    the box's bound, which holds for the polygon inside it (sound, a few redundant rows)."""
    speed_sides: int = 16
    """Faces of the ``"polygon"`` speed set (even, >= 4): it reaches ``cos(pi / sides)`` of
    ``v_max`` in every direction (8: 92.4%, 16: 98.1%) for ``sides / 2`` rows per robot."""
    speed_slots: int | None = 2
    """Centralized ``"polygon"``: velocity rows per robot in the OSQP problem (>= 2; ``None``
    or ``>= speed_sides / 2``: every face pair). At each solve a robot's slots hold the face pairs
    nearest its previous command's direction (its nominal one's after a stop); a solution
    that leaves the polygon is solved again with the faces it crosses, until none is
    crossed, so the answer is the whole polygon's. A 16-gon's 8 rows per robot were 80% of
    the rows at 50 robots, and every ADMM iteration pays for them (``bench/safety.py``)."""
    margin: float = 1e-3
    """Added to both distances inside the QP, so solver tolerance never eats the real ones."""
    neighbor_radius: float | None = None
    """Also drop pairs farther apart than this; ``None`` keeps every pair that can bind (exact).
    Must be at least ``safe_distance + margin + 2 sqrt(2) v_max dt`` (one step's reach)."""
    max_neighbors: int = 12
    """Decentralized mode: pair slots per robot (nearest bindable neighbours first)."""
    max_walls: int = 4
    """Wall slots per robot (nearest bindable walls first)."""
    max_keep_out: int = 4
    """Keep-out disc slots per robot (nearest bindable discs first, by distance to the rim)."""
    skin: float = 0.1
    """Centralized mode: extra radius of the neighbour list, so its pattern (and the OSQP
    factorisation structure) survives many steps; ``inf`` = all pairs, never rebuilt. Every
    pattern row costs each ADMM iteration and each refactorisation, so a large skin slows every
    step: at 50 robots 0.25 made the pattern about 2.7 times the bindable rows, 0.1 rebuilds
    about one step in 20 and is faster overall (``bench/safety.py``)."""
    mode: Mode = "centralized"
    """``"centralized"`` (one joint QP) or ``"decentralized"`` (one small QP per robot)."""
    eps_abs: float = 1e-4
    """OSQP absolute tolerance (the 1e-3 ``margin`` absorbs the resulting constraint error);
    centralized mode (the decentralized QPs are solved exactly)."""
    eps_rel: float = 1e-4
    """OSQP relative tolerance."""
    max_iter: int = 4000
    """OSQP iteration limit; hitting it is a solver failure (fallback)."""
    check_termination: int = 10
    """OSQP checks convergence every this many iterations (25 by default in OSQP; warm-started
    solves usually converge sooner)."""
    fallback: Fallback = "stop_all"
    """What replaces a failed or unsafe solve: ``"stop_all"`` or ``"stop_component"``."""

    def __post_init__(self) -> None:
        positive = ("safe_distance", "gamma", "dt", "eps_abs", "eps_rel", "skin")
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, int | float) and value > 0 and not math.isnan(value)):
                raise SafetyError(f"SafetyConfig.{name} must be a positive number, got {value!r}")
        for name in ("wall_distance", "v_max", "neighbor_radius"):
            value = getattr(self, name)
            if value is not None and not (isinstance(value, int | float) and 0 < value < math.inf):
                raise SafetyError(
                    f"SafetyConfig.{name} must be None or a positive finite number, got {value!r}"
                )
        if not (isinstance(self.margin, int | float) and 0 <= self.margin < math.inf):
            raise SafetyError(f"SafetyConfig.margin must be >= 0, got {self.margin!r}")
        if self.gamma * self.dt > 1.0 + 1e-12:
            raise SafetyError(
                f"SafetyConfig.gamma * dt must be <= 1 for discrete-time safety, got "
                f"{self.gamma} * {self.dt} = {self.gamma * self.dt}"
            )
        limits = (("max_neighbors", 1), ("max_walls", 0), ("max_keep_out", 0), ("max_iter", 1))
        for name, low in limits:
            value = getattr(self, name)
            if not isinstance(value, int) or value < low:
                raise SafetyError(f"SafetyConfig.{name} must be an integer >= {low}, got {value!r}")
        if not isinstance(self.check_termination, int) or self.check_termination < 1:
            raise SafetyError(
                f"SafetyConfig.check_termination must be an integer >= 1, "
                f"got {self.check_termination!r}"
            )
        if self.mode not in ("centralized", "decentralized"):
            raise SafetyError(
                f"SafetyConfig.mode must be 'centralized' or 'decentralized', got {self.mode!r}"
            )
        if self.speed_set not in ("box", "polygon"):
            raise SafetyError(
                f"SafetyConfig.speed_set must be 'box' or 'polygon', got {self.speed_set!r}"
            )
        sides = self.speed_sides
        if isinstance(sides, bool) or not isinstance(sides, int) or sides < 4 or sides % 2:
            raise SafetyError(f"SafetyConfig.speed_sides must be an even int >= 4, got {sides!r}")
        slots = self.speed_slots
        if slots is not None and (
            isinstance(slots, bool) or not isinstance(slots, int) or slots < 2
        ):
            raise SafetyError(
                f"SafetyConfig.speed_slots must be None or an int >= 2, got {slots!r}"
            )
        if self.speed_set == "polygon" and self.v_max is None:
            raise SafetyError("SafetyConfig.speed_set='polygon' needs a finite v_max")
        if self.fallback not in ("stop_all", "stop_component"):
            raise SafetyError(
                f"SafetyConfig.fallback must be 'stop_all' or 'stop_component', "
                f"got {self.fallback!r}"
            )
        if self.neighbor_radius is not None and self.v_max is not None:
            reach = self.safe_distance + self.margin + 2 * math.sqrt(2) * self.v_max * self.dt
            if self.neighbor_radius < reach:
                raise SafetyError(
                    f"SafetyConfig.neighbor_radius={self.neighbor_radius} is below one step's "
                    f"reach {reach:.6g}: pairs that can collide this step would be dropped"
                )

    @property
    def effective_wall_distance(self) -> float:
        """``wall_distance``, or half of ``safe_distance`` when unset."""
        return self.safe_distance / 2 if self.wall_distance is None else float(self.wall_distance)

    @property
    def binding_distance(self) -> float:
        """Largest centre distance at which a pair constraint can bind (``inf`` if unbounded)."""
        reach = None if self.v_max is None else 2.0 * self.v_max
        limit = max_binding_distance(self.gamma, self.safe_distance + self.margin, reach)
        if self.neighbor_radius is not None:
            limit = min(limit, float(self.neighbor_radius))
        return limit


@dataclass(frozen=True)
class SafetyResult:
    """Filtered command and statistics of one :meth:`SafetyFilter.solve` call."""

    u: np.ndarray
    """Filtered velocity commands ``(n_robots, 2)``."""
    status: str
    """``"solved"``, ``"unconstrained"`` (``u_nom`` clipped to the velocity box already meets
    every barrier row, so it is the exact optimum and OSQP is not called), or a fallback: ``"fallback_infeasible"`` (the QP is infeasible, e.g.
    robots already overlapping and boxed in), ``"fallback_solver"`` (iteration limit or other
    solver failure), ``"fallback_unsafe"`` (the solution failed the next-step distance check)."""
    solver_status: str
    """OSQP's own status text (``"skipped"`` when no solve was needed; decentralized mode:
    ``"solved (exact)"`` or ``"primal infeasible (exact)"``)."""
    fell_back: bool
    """Whether the fallback replaced (part of) the solution."""
    stopped: np.ndarray
    """``(n_robots,)`` bool: robots whose command the fallback set to zero."""
    n_constraints: int
    """Barrier rows with finite bounds in this solve (pairs or pair slots, plus walls and
    keep-out discs)."""
    n_active: int
    """Barrier and box rows active at the returned command."""
    iterations: int
    """OSQP iterations (0 when skipped, and in decentralized mode)."""
    solve_time_s: float
    """Wall time of the whole filter call (geometry, update, solve, check)."""
    solver_time_s: float
    """Wall time spent in OSQP's update and solve (decentralized: in the exact solve)."""
    rebuilt: bool
    """Whether this call had to set the OSQP problem up (first call, walls or keep-out discs
    given for the first time, or neighbour list outgrown in centralized mode)."""
    n_dropped: int
    """Decentralized mode: bindable pairs that found no slot (``max_neighbors`` too small)."""
    n_resolves: int = 0
    """Centralized polygon with ``speed_slots``: solves repeated because the solution crossed
    a face its slots did not hold (their iterations are in ``iterations``)."""


class SafetyFilter:
    """Minimally invasive CBF filter ``u = argmin ||u - u_nom||^2`` over safe commands.

    Args:
        n_robots: team size (fixed: the OSQP problem is sized for it).
        config: settings; defaults to :class:`SafetyConfig`.

    Examples:
        >>> import numpy as np
        >>> safety = SafetyFilter(2, SafetyConfig(safe_distance=0.2, v_max=0.5))
        >>> head_on = np.array([[0.5, 0.0], [-0.5, 0.0]])
        >>> result = safety.solve(np.array([[0.0, 0.0], [0.3, 0.0]]), head_on)
        >>> result.status, bool(result.u[0, 0] < 0.5), result.fell_back
        ('solved', True, False)
        >>> far = safety.filter(np.array([[0.0, 0.0], [5.0, 0.0]]), head_on)
        >>> bool(np.allclose(far, head_on))
        True
    """

    def __init__(self, n_robots: int, config: SafetyConfig | None = None) -> None:
        if not isinstance(n_robots, int | np.integer) or n_robots < 1:
            raise SafetyError(f"n_robots must be a positive integer, got {n_robots!r}")
        self.n_robots = int(n_robots)
        self.config = SafetyConfig() if config is None else config
        cfg = self.config
        self._distance = cfg.safe_distance + cfg.margin
        self._wall_distance = cfg.effective_wall_distance + cfg.margin
        self._pair_reach = None if cfg.v_max is None else 2.0 * cfg.v_max
        self._upper_i, self._upper_j = np.triu_indices(self.n_robots, 1)
        self._settings = dict(
            verbose=False,
            eps_abs=cfg.eps_abs,
            eps_rel=cfg.eps_rel,
            max_iter=cfg.max_iter,
            check_termination=cfg.check_termination,
            polishing=False,
            warm_starting=True,
        )
        self._set_speed_rows()
        self._slots = min(cfg.max_neighbors, self.n_robots - 1)
        # Wall (disc) slot rows join the pattern the first time walls (discs) are given, and
        # then stay: without obstacles they would be inert rows that still cost every ADMM
        # iteration. Per robot its wall slots come first, then its disc slots.
        self._wall_width = 0
        self._disc_width = 0
        self._obstacle_slot_count = 0
        self._no_obstacle_values = np.zeros(0)
        self._no_obstacle_upper = np.zeros(0)
        self._qp: FixedPatternQP | None = None
        self._infeasible_robots = np.zeros(self.n_robots, dtype=bool)
        self._pattern_row = np.full(len(self._upper_i), -1, dtype=np.intp)
        self._pattern_pairs = np.zeros(0, dtype=np.intp)
        self._weights: np.ndarray | None = None  # this call's right of way (None: equal)
        self.n_rebuilds = 0
        """How many times the OSQP problem was set up."""
        self.last_result: SafetyResult | None = None
        """The result of the latest :meth:`solve`."""

    # ------------------------------------------------------------------ public API
    def filter(
        self,
        positions: np.ndarray,
        u_nom: np.ndarray,
        walls: np.ndarray | None = None,
        keep_out: np.ndarray | None = None,
        weights: np.ndarray | None = None,
    ) -> np.ndarray:
        """Safe commands ``(n_robots, 2)`` for ``positions (n_robots, 2)`` and ``u_nom``.

        ``walls``: optional ``(n_walls, 2, 2)`` segment endpoints; ``keep_out``: optional
        ``(n_robots, K, 3)`` discs per robot; ``weights``: optional ``(n_robots,)`` right of
        way. See :meth:`solve`.
        """
        return self.solve(positions, u_nom, walls, keep_out, weights).u

    def solve(
        self,
        positions: np.ndarray,
        u_nom: np.ndarray,
        walls: np.ndarray | None = None,
        keep_out: np.ndarray | None = None,
        weights: np.ndarray | None = None,
    ) -> SafetyResult:
        """Filter ``u_nom`` and return the command with its statistics.

        Args:
            positions: ``(n_robots, 2)`` robot centres.
            u_nom: ``(n_robots, 2)`` nominal velocity commands.
            walls: optional ``(n_walls, 2, 2)`` wall segments (the count may change per call).
            keep_out: optional ``(n_robots, K, 3)`` keep-out discs: row ``keep_out[i, k] = (cx,
                cy, radius)`` is a disc that robot ``i``'s centre must stay outside of (it
                constrains no other robot). Rows with radius ``<= 0`` or NaN are unused
                padding, so robots may have different disc counts; ``K`` may change per call.
                The barrier is ``||p_i - c||^2 - (radius + margin)^2`` with the walls' margin
                band. A robot already inside a disc may not approach its centre (any
                command that does not is allowed: the row is always feasible).
            weights: optional ``(n_robots,)`` positive right of way: the objective becomes
                ``sum_i w_i ||u_i - u_nom,i||^2``, so where robots must give way the ones
                with the larger weight change their command less (a flag carrier that
                its teammates make way for). Centralized: the QP's Hessian. Decentralized
                (no joint objective): robot ``i`` takes the share ``w_i / (w_i + w_j)`` of
                the pair's budget instead of half, so the two shares still add up to the
                centralized constraint. ``None``: all equal (the unweighted QP).

        Returns:
            A :class:`SafetyResult`; never raises for an unsafe or infeasible state.

        Raises:
            SafetyError: for malformed input (shape, non-finite values; for ``keep_out`` a
                wrong shape, or a used disc with a non-finite centre or radius; weights
                that are not positive and finite).
        """
        start = time.perf_counter()
        positions, u_nom, walls, keep_out = self._check_input(positions, u_nom, walls, keep_out)
        self._weights = self._check_weights(weights)
        pairs = self._pair_geometry(positions)
        wall_slots = self._wall_geometry(positions, walls)
        disc_slots = self._disc_geometry(positions, keep_out)
        rows: _Rows | None = None
        solver_status, iterations, solver_time, rebuilt, n_dropped = "skipped", 0, 0.0, False, 0
        n_resolves = 0
        if not (
            pairs.bindable.any()
            or (wall_slots is not None and wall_slots.valid.any())
            or (disc_slots is not None and disc_slots.valid.any())
        ):
            # Every barrier row is redundant: the QP is separable and its solution is the clip.
            u, solved = self._clip(u_nom), True
        else:
            if self.config.mode == "centralized":
                rows, rebuilt = self._centralized_rows(pairs, wall_slots, disc_slots)
            else:
                obstacles = _join_slots((wall_slots, disc_slots))
                rows, n_dropped = self._decentralized_rows(positions, pairs, obstacles)
            nominal = self._clip(u_nom)
            if rows.satisfied_by(nominal):
                # The box-clipped nominal command minimises the objective over the box and
                # meets every row: it is the exact optimum, no solve (and no solver error).
                u, solved = nominal, True
            elif rows.centralized:
                values = rows.values
                if self._slot_axes is not None:  # only a solve reads the slots
                    self._choose_slots(self._slot_reference(u_nom))
                    values = self._with_slot_entries(values)
                outcome, values, n_resolves = self._solve_centralized(
                    values, self._lower, rows.upper, u_nom
                )
                rows = replace(rows, values=values)
                # Within OSQP's tolerance of the velocity set: put it inside exactly (the
                # next-step check below still judges the distances).
                u = self._clip(outcome.x.reshape(self.n_robots, 2))
                solved, solver_status = outcome.solved, outcome.status
                iterations, solver_time = outcome.iterations, outcome.solver_time_s
            else:
                solver_start = time.perf_counter()
                u, feasible = self._solve_decentralized(rows, u_nom)
                solver_time = time.perf_counter() - solver_start
                solved = bool(feasible.all())
                solver_status = "solved (exact)" if solved else "primal infeasible (exact)"
                self._infeasible_robots = ~feasible
        status = "unconstrained" if solver_status == "skipped" else "solved"
        if not solved:
            status = "fallback_infeasible" if "infeasible" in solver_status else "fallback_solver"
        elif self._unsafe(positions, u, pairs, walls, keep_out).any():
            status, solved = "fallback_unsafe", False
        if solved:
            stopped = np.zeros(self.n_robots, dtype=bool)
            n_active = 0 if rows is None else rows.active_count(u)
            if self._n_box_rows:
                lhs = np.abs(u @ self._speed_axes.T)
                n_active += int(np.count_nonzero(lhs >= self._speed_bound - _ROW_TOLERANCE))
        else:
            infeasible = status == "fallback_infeasible"
            u, stopped = self._fallback(
                positions, u, pairs, walls, keep_out, rows, u_nom, infeasible
            )
            n_active = 0
        result = SafetyResult(
            u=u,
            status=status,
            solver_status=solver_status,
            fell_back=bool(stopped.any()),
            stopped=stopped,
            n_constraints=0 if rows is None else rows.n_finite,
            n_active=n_active,
            iterations=iterations,
            solve_time_s=time.perf_counter() - start,
            solver_time_s=solver_time,
            rebuilt=rebuilt,
            n_dropped=n_dropped,
            n_resolves=n_resolves,
        )
        self.last_result = result
        return result

    # ------------------------------------------------------------------ helpers
    def _check_input(
        self, positions: object, u_nom: object, walls: object, keep_out: object
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
        arrays = []
        for name, value in (("positions", positions), ("u_nom", u_nom)):
            array = np.asarray(value, dtype=float)
            if array.shape != (self.n_robots, 2):
                raise SafetyError(f"{name} must have shape ({self.n_robots}, 2), got {array.shape}")
            # One reduction is cheaper than isfinite().all(); NaN and inf both propagate.
            if not math.isfinite(float(np.add.reduce(array.ravel()))):
                finite = np.isfinite(array).all(axis=1)
                if not finite.all():
                    robot = int(np.flatnonzero(~finite)[0])
                    raise SafetyError(f"{name}[{robot}] is not finite: {array[robot].tolist()}")
            arrays.append(array)
        if walls is not None:
            try:
                walls = check_walls(walls)
            except ValueError as error:
                raise SafetyError(str(error)) from None
            if walls.shape[0] == 0:
                walls = None
        if keep_out is not None:
            try:
                keep_out = check_keep_out(keep_out, self.n_robots)
            except ValueError as error:
                raise SafetyError(str(error)) from None
        return arrays[0], arrays[1], walls, keep_out

    def _check_weights(self, weights: object) -> np.ndarray | None:
        """``(n,)`` float weights, or ``None`` when not given or all equal (the same QP)."""
        if weights is None:
            return None
        array = np.asarray(weights, dtype=float)
        if array.shape != (self.n_robots,):
            raise SafetyError(f"weights must have shape ({self.n_robots},), got {array.shape}")
        bad = ~(np.isfinite(array) & (array > 0))
        if bad.any():
            robot = int(np.flatnonzero(bad)[0])
            raise SafetyError(f"weights[{robot}] must be positive and finite, got {array[robot]}")
        if (array == array[0]).all():
            return None
        return array

    def _share(self, robot: np.ndarray, partner: np.ndarray) -> np.ndarray | float:
        """Decentralized: ``robot``'s share of each pair's budget, ``w_r / (w_r + w_p)``
        (``0.5`` without weights; the two robots' shares add up to 1)."""
        if self._weights is None:
            return 0.5
        own = self._weights[robot]
        return own / (own + self._weights[partner])

    def _pair_geometry(self, positions: np.ndarray) -> _Pairs:
        cfg = self.config
        offsets = positions.take(self._upper_i, axis=0) - positions.take(self._upper_j, axis=0)
        squares = offsets * offsets
        distance2 = squares[:, 0] + squares[:, 1]
        budget = self._budget(distance2, self._distance, cfg.safe_distance)
        if self._pair_reach is None:
            bindable = np.ones(budget.shape, dtype=bool)
        else:
            absolute = np.abs(offsets)
            gradient_l1 = 2.0 * (absolute[:, 0] + absolute[:, 1])
            tested = budget
            if self._weights is not None and cfg.mode == "decentralized":
                # A robot's row holds its share of the budget, each robot's velocity half of
                # the reach: redundant when the smaller share is, i.e. budget x 2 min share.
                share = self._share(self._upper_i, self._upper_j)
                tested = budget * (2.0 * np.minimum(share, 1.0 - share))
            bindable = ~pair_redundant(tested, gradient_l1, self._pair_reach)
        if cfg.neighbor_radius is not None:
            bindable &= distance2 <= cfg.neighbor_radius**2
        return _Pairs(offsets=offsets, distance2=distance2, budget=budget, bindable=bindable)

    def _budget(self, distance2: np.ndarray, inflated: float, true: float) -> np.ndarray:
        """Right-hand side ``gamma max(h_inflated, min(h_true, 0))`` of a barrier row.

        Outside the margin band this is the plain ``gamma h``. Inside the band (closer than
        the inflated distance, not closer than the real one) it is 0: approaching is forbidden
        but leaving is not demanded, so standing still stays feasible for a jammed robot (a
        strictly negative bound there would make a squeezed robot infeasible). Below the real
        distance it is ``gamma h_true < 0``: the robots must separate.
        """
        h_true = distance2 - true * true
        return self.config.gamma * np.maximum(
            distance2 - inflated * inflated, np.minimum(h_true, 0)
        )

    def _wall_geometry(
        self, positions: np.ndarray, walls: np.ndarray | None
    ) -> _ObstacleSlots | None:
        """Per robot the ``max_walls`` nearest bindable walls, as fixed slots ``(n, W)``."""
        if walls is None or self.config.max_walls == 0:
            return None
        offsets, distance2 = segment_geometry(positions, walls)
        budget = self._budget(distance2, self._wall_distance, self.config.effective_wall_distance)
        bindable = ~pair_redundant(budget, 2.0 * np.abs(offsets).sum(axis=2), self.config.v_max)
        return _nearest_slots(offsets, budget, bindable, distance2, self.config.max_walls)

    def _disc_geometry(
        self, positions: np.ndarray, keep_out: np.ndarray | None
    ) -> _ObstacleSlots | None:
        """Per robot the ``max_keep_out`` nearest bindable discs (by distance to the rim)."""
        if keep_out is None or self.config.max_keep_out == 0:
            return None
        offsets = positions[:, None, :] - keep_out[..., :2]
        distance2 = np.einsum("rkc,rkc->rk", offsets, offsets)
        radius = keep_out[..., 2]
        # Inside a disc the row asks only that the robot not approach its centre (budget 0,
        # always feasible), not that it leave at the barrier's rate: a disc marks where an
        # event *may* fire, often conservatively, and a robot that starts in one (or whose
        # disc appears around it) must be free to drive out, not be stopped with its team.
        budget = np.maximum(self._budget(distance2, radius + self.config.margin, radius), 0.0)
        bindable = (radius > 0) & ~pair_redundant(
            budget, 2.0 * np.abs(offsets).sum(axis=2), self.config.v_max
        )
        rim = np.sqrt(distance2) - radius
        return _nearest_slots(offsets, budget, bindable, rim, self.config.max_keep_out)

    def _obstacle_values(self, obstacles: _ObstacleSlots | None) -> tuple[np.ndarray, np.ndarray]:
        """Entries and upper bounds of the obstacle slot rows (unused slots: zero, infinite)."""
        if obstacles is None:
            return self._no_obstacle_values, self._no_obstacle_upper
        upper = np.where(obstacles.valid, obstacles.budget, OSQP_INFINITY)
        return (-2.0 * obstacles.offsets).ravel(), upper.ravel()

    # ---- centralized
    def _centralized_rows(
        self,
        pairs: _Pairs,
        wall_slots: _ObstacleSlots | None,
        disc_slots: _ObstacleSlots | None,
    ) -> tuple:
        bindable = pairs.bindable
        rebuilt = False
        if (
            self._qp is None
            or self._obstacles_missing(wall_slots, disc_slots)
            or (self._pattern_row[bindable] < 0).any()
        ):
            self._build_centralized(pairs, wall_slots is not None, disc_slots is not None)
            rebuilt = True
        selected = self._pattern_pairs
        gradient = 2.0 * pairs.offsets.take(selected, axis=0)
        used = bindable.take(selected)
        pair_upper = np.where(used, pairs.budget.take(selected), OSQP_INFINITY)
        obstacles = self._pattern_slots(wall_slots, disc_slots)
        obstacle_values, obstacle_upper = self._obstacle_values(obstacles)
        rows = _Rows(
            centralized=True,
            first=self._upper_i.take(selected),
            second=self._upper_j.take(selected),
            pair_offsets=pairs.offsets.take(selected, axis=0),
            pair_upper=pair_upper,
            pair_used=used,
            obstacles=obstacles,
            gamma=self.config.gamma,
            values=np.concatenate(
                [
                    np.concatenate([-gradient, gradient], axis=1).ravel(),
                    obstacle_values,
                    self._box_values,
                ]
            ),
            upper=np.concatenate([pair_upper, obstacle_upper, self._box_upper]),
            obstacle_slot_count=self._obstacle_slot_count,
            box_robots=self._box_robots,
            n_robots=self.n_robots,
        )
        return rows, rebuilt

    def _pattern_slots(
        self, wall_slots: _ObstacleSlots | None, disc_slots: _ObstacleSlots | None
    ) -> _ObstacleSlots | None:
        """This call's obstacle slots in the pattern's layout, ``None`` when it has none.

        A family the pattern holds but this call lacks (walls given before, not now) fills its
        slots with unused rows.
        """
        if wall_slots is None and disc_slots is None:
            return None
        if wall_slots is None and self._wall_width:
            wall_slots = _ObstacleSlots.unused(self.n_robots, self._wall_width)
        if disc_slots is None and self._disc_width:
            disc_slots = _ObstacleSlots.unused(self.n_robots, self._disc_width)
        return _join_slots((wall_slots, disc_slots))

    def _build_centralized(self, pairs: _Pairs, with_walls: bool, with_discs: bool) -> None:
        cfg = self.config
        radius = cfg.binding_distance + cfg.skin
        in_list = pairs.bindable | (pairs.distance2 <= radius * radius)
        selected = np.flatnonzero(in_list)
        n_pairs = len(selected)
        i, j = self._upper_i[selected], self._upper_j[selected]
        pair_rows = np.repeat(np.arange(n_pairs), 4)
        pair_cols = np.stack([2 * i, 2 * i + 1, 2 * j, 2 * j + 1], axis=1).ravel()
        previous = None if self._qp is None else self._qp.last_solution()
        old_rows = self._pattern_row.copy()
        old_walls, old_discs = self._wall_width, self._disc_width
        self._setup_qp(n_pairs, pair_rows, pair_cols, with_walls, with_discs)
        self._pattern_pairs = selected
        self._pattern_row[:] = -1
        self._pattern_row[selected] = np.arange(n_pairs)
        if previous is None or not (
            np.isfinite(previous[0]).all() and np.isfinite(previous[1]).all()
        ):
            self._qp.warm_start(np.zeros(2 * self.n_robots))  # nothing usable: cold start
            return
        # Carry the last primal and dual over: a rebuild happens on a step like its neighbours,
        # and a cold start there costs several times the usual ADMM iterations.
        x, y = previous
        carried = np.zeros(self._qp.n_rows)
        kept = old_rows[selected]
        carried[:n_pairs][kept >= 0] = y[kept[kept >= 0]]
        # Obstacle duals per robot (wall slots, then disc slots): a family that was in the
        # old pattern keeps its duals, one that just joined starts at zero.
        n, walls, width = self.n_robots, self._wall_width, self._wall_width + self._disc_width
        old_width = old_walls + old_discs
        old_pairs = len(y) - n * old_width - self._n_box_rows
        old_obstacles = y[old_pairs : old_pairs + n * old_width].reshape(n, old_width)
        obstacles = np.zeros((n, width))
        if old_walls == walls:
            obstacles[:, :walls] = old_obstacles[:, :old_walls]
        if old_discs == self._disc_width:
            obstacles[:, walls:] = old_obstacles[:, old_walls:]
        carried[n_pairs : n_pairs + n * width] = obstacles.ravel()
        carried[len(carried) - self._n_box_rows :] = y[old_pairs + n * old_width :]
        self._qp.warm_start(x, carried)

    # ---- decentralized
    def _decentralized_rows(
        self, positions: np.ndarray, pairs: _Pairs, obstacles: _ObstacleSlots | None
    ) -> tuple:
        n = self.n_robots
        partners, valid, n_dropped = self._neighbour_slots(pairs)
        offsets = positions[:, None, :] - positions[partners]  # (n, slots, 2)
        distance2 = np.einsum("rsk,rsk->rs", offsets, offsets)
        budget = self._budget(distance2, self._distance, self.config.safe_distance)
        share = self._share(np.arange(n)[:, None], partners)
        pair_upper = np.where(valid, share * budget, OSQP_INFINITY)
        rows = _Rows(
            centralized=False,
            first=np.broadcast_to(np.arange(n)[:, None], partners.shape),
            second=partners,
            pair_offsets=offsets,
            pair_upper=pair_upper,
            pair_used=valid,
            obstacles=obstacles,
            gamma=self.config.gamma,
            values=np.zeros(0),  # no OSQP problem: solved exactly per robot
            upper=pair_upper.ravel(),
            obstacle_slot_count=0 if obstacles is None else obstacles.valid.size,
            box_robots=self._box_robots,
            n_robots=self.n_robots,
        )
        return rows, n_dropped

    def _solve_decentralized(self, rows: _Rows, u_nom: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Each robot's 2-variable QP solved exactly: ``u (n, 2)`` and ``feasible (n,)``.

        Slot columns that no robot uses (slots fill nearest first, so usually most of them)
        are cut before the candidate enumeration, whose cost grows with the square of the
        row count. For the same reason the polygon's faces are not rows:
        :func:`project_onto_halfplanes_in_polygon` takes the polygon whole, with candidates
        that do not grow with its sides (a 16-gon's faces as rows took 1.7 times as long at 50
        robots). The box's 4 faces are cheaper as rows (by about 20%) than as a polygon.
        """
        n, cfg = self.n_robots, self.config
        used = rows.pair_used
        width = _used_width(used)
        normals = [-2.0 * rows.pair_offsets[:, :width]]
        bounds = [rows.pair_upper[:, :width]]
        valid = [used[:, :width]]
        if rows.obstacles is not None:
            obstacles = rows.obstacles
            width = _used_width(obstacles.valid)
            normals.append(-2.0 * obstacles.offsets[:, :width])
            bounds.append(obstacles.budget[:, :width])
            valid.append(obstacles.valid[:, :width])
        if cfg.speed_set == "box" and cfg.v_max is not None:
            faces = self._speed_faces
            normals.append(np.broadcast_to(faces, (n, len(faces), 2)))
            bounds.append(np.full((n, len(faces)), float(cfg.v_max)))
            valid.append(np.ones((n, len(faces)), dtype=bool))
        halfplanes = (
            u_nom,
            np.concatenate(normals, axis=1),
            np.concatenate(bounds, axis=1),
            np.concatenate(valid, axis=1),
        )
        if cfg.speed_set == "polygon":
            apothem = cfg.v_max * self._speed_apothem
            return project_onto_halfplanes_in_polygon(*halfplanes, cfg.speed_sides, apothem)
        return project_onto_halfplanes(*halfplanes)

    def _neighbour_slots(self, pairs: _Pairs) -> tuple[np.ndarray, np.ndarray, int]:
        """Mutual nearest bindable neighbours per robot: ``partners (n, slots)``, ``valid``.

        A pair is kept only if each robot has the other among its ``slots`` nearest bindable
        neighbours, so both halves of its budget are enforced or neither is.
        """
        n, slots = self.n_robots, self._slots
        keyed = np.full((n, n), np.inf)
        key = np.where(pairs.bindable, pairs.distance2, np.inf)
        keyed[self._upper_i, self._upper_j] = key
        keyed[self._upper_j, self._upper_i] = key
        n_dropped = 0
        if (np.count_nonzero(np.isfinite(keyed), axis=1) > slots).any():
            rank = np.argsort(np.argsort(keyed, axis=1, kind="stable"), axis=1, kind="stable")
            finite = np.isfinite(keyed)
            keep = finite & (rank < slots) & (rank.T < slots)
            n_dropped = int(np.count_nonzero(finite & ~keep) // 2)
            keyed = np.where(keep, keyed, np.inf)
        partners = np.argsort(keyed, axis=1, kind="stable")[:, :slots]
        valid = np.isfinite(np.take_along_axis(keyed, partners, axis=1))
        partners = np.where(valid, partners, np.arange(n)[:, None])
        return partners, valid, n_dropped

    # ---- shared pieces
    def _obstacles_missing(
        self, wall_slots: _ObstacleSlots | None, disc_slots: _ObstacleSlots | None
    ) -> bool:
        """Whether walls (discs) are given but the pattern has no wall (disc) slot rows yet."""
        return (wall_slots is not None and self._wall_width == 0) or (
            disc_slots is not None and self._disc_width == 0
        )

    def _setup_qp(
        self,
        n_pair_rows: int,
        pair_rows: np.ndarray,
        pair_cols: np.ndarray,
        with_walls: bool,
        with_discs: bool,
    ) -> None:
        """Set the OSQP problem up: pair rows, then obstacle slots (if any), then the box.

        Wall (disc) slots join when ``with_walls`` (``with_discs``) and stay once joined.
        """
        n = self.n_robots
        if with_walls:
            self._wall_width = self.config.max_walls
        if with_discs:
            self._disc_width = self.config.max_keep_out
        width = self._wall_width + self._disc_width
        self._obstacle_slot_count = n * width
        self._no_obstacle_values = np.zeros(2 * self._obstacle_slot_count)
        self._no_obstacle_upper = np.full(self._obstacle_slot_count, OSQP_INFINITY)
        obstacle_rows = n_pair_rows + np.repeat(np.arange(n * width), 2)
        obstacle_cols = (2 * np.repeat(np.arange(n), width)[:, None] + np.arange(2)).ravel()
        box_rows, box_cols = self._box_pattern
        box_first = n_pair_rows + n * width
        pattern = (
            2 * n,
            np.concatenate([pair_rows, obstacle_rows, box_first + box_rows]),
            np.concatenate([pair_cols, obstacle_cols, box_cols]),
            box_first + self._n_box_rows,
        )
        if self._qp is None:
            self._qp = FixedPatternQP(*pattern, **self._settings)
        else:
            self._qp.set_pattern(*pattern)
        self._lower = np.concatenate([np.full(box_first, -OSQP_INFINITY), self._box_lower])
        self.n_rebuilds += 1

    def _set_speed_rows(self) -> None:
        """The velocity-set rows per robot (robot-major, after the barrier rows): the box's
        ``u_x, u_y``, or rows ``n_k . u`` of the polygon, one per pair of opposite faces (all
        of them, or ``speed_slots`` whose normals :meth:`_choose_slots` sets); their pattern
        ``(rows, cols)`` relative to the first, entries and bounds."""
        n, cfg = self.n_robots, self.config
        self._speed_faces, self._speed_apothem = _BOX_NORMALS, 1.0
        self._slot_axes: np.ndarray | None = None
        if cfg.v_max is None:
            axes = np.zeros((0, 2))
            per = 0
        elif cfg.speed_set == "box":
            axes, per = np.eye(2), 2
        else:
            self._speed_faces = polygon_normals(cfg.speed_sides)
            self._speed_apothem = math.cos(math.pi / cfg.speed_sides)
            axes = self._speed_faces[: cfg.speed_sides // 2]
            per = len(axes)
            slots = cfg.speed_slots
            if cfg.mode == "centralized" and slots is not None and slots < per:
                per = slots
                self._slot_offsets = np.arange(per)
                self._slot_axes = np.tile(self._slot_offsets, (n, 1))
                self._slot_tolerance = 2.0 * (cfg.eps_abs + cfg.eps_rel * cfg.v_max)
        self._speed_axes = axes
        """``(k, 2)``: robot ``i``'s velocity set is ``|axes @ u_i| <= speed_bound``."""
        self._speed_bound = (cfg.v_max or 0.0) * self._speed_apothem
        if cfg.speed_set == "box":
            rows, cols = np.arange(2 * n), np.arange(2 * n)  # one entry per row: the identity
            self._box_values = np.ones(2 * n)
        else:
            rows = np.repeat(np.arange(per * n), 2)  # two entries (x, y) per row
            cols = (2 * np.arange(n)[:, None] + np.tile([0, 1], per)).ravel()
            self._box_values = np.tile(axes[:per].ravel(), n)
        self._speed_per_robot = per
        self._box_pattern = (rows, cols)
        self._box_upper = np.full(per * n, self._speed_bound)
        self._box_lower = -self._box_upper
        self._n_box_rows = per * n
        self._box_robots = np.repeat(np.arange(n), per)

    def _slot_reference(self, u_nom: np.ndarray) -> np.ndarray:
        """The directions the speed slots are chosen for: each robot's previous command, or
        its nominal one where that command was under half the speed bound."""
        last = self.last_result
        if last is None:
            return u_nom
        slow = np.einsum("rk,rk->r", last.u, last.u) < (0.5 * self._speed_bound) ** 2
        return np.where(slow[:, None], u_nom, last.u)

    def _choose_slots(self, directions: np.ndarray) -> None:
        """Give each robot the face pairs whose normals are nearest its ``directions (n, 2)``
        row: the faces a command in that direction reaches first.

        The axes lie at angles ``j pi / k`` (``k`` face pairs), so the ``S`` nearest to the
        angle ``t pi / k`` are the run of ``S`` consecutive ones centred on ``t``, modulo
        ``k`` (an axis and its opposite are one row)."""
        k, per = len(self._speed_axes), self._speed_per_robot
        turns = np.arctan2(directions[:, 1], directions[:, 0]) * (k / math.pi)
        first = np.floor(turns - 0.5 * (per - 1) + 0.5).astype(np.intp)
        self._slot_axes = (first[:, None] + self._slot_offsets) % k
        self._box_values = self._speed_axes[self._slot_axes].ravel()

    def _with_slot_entries(self, values: np.ndarray) -> np.ndarray:
        """A copy of the pattern's entry ``values`` whose velocity rows are the slots' now."""
        values = values.copy()
        values[len(values) - len(self._box_values) :] = self._box_values
        return values

    def _take_in_crossed(self, x: np.ndarray, robots: np.ndarray) -> bool:
        """Each of ``robots`` swaps the held face pair that ``x`` lies farthest inside for the
        one it crosses most (whose normal is nearest ``x``'s direction), so the faces it
        presses on stay: an optimum on a vertex needs both of its faces, and re-choosing
        every slot from ``x``'s direction alone can alternate between the two sides of it.
        Returns whether any slot changed."""
        reach = np.abs(x[robots] @ self._speed_axes.T)  # (m, k)
        crossed = reach.argmax(axis=1)
        held = self._slot_axes[robots]
        new = ~(held == crossed[:, None]).any(axis=1)
        if not new.any():
            return False
        robots, crossed, held, reach = robots[new], crossed[new], held[new], reach[new]
        slack = np.take_along_axis(reach, held, axis=1).argmin(axis=1)
        held[np.arange(len(robots)), slack] = crossed
        self._slot_axes[robots] = held
        self._box_values = self._speed_axes[self._slot_axes].ravel()
        return True

    def _solve_centralized(
        self, values: np.ndarray, lower: np.ndarray, upper: np.ndarray, u_nom: np.ndarray
    ):
        """OSQP's solve; with speed slots, solved again while the solution crosses a face the
        slots do not hold (those robots' slots move to the faces it crosses).

        Returns the outcome (iterations and solver time summed over the solves), the entry
        values of the last solve and the number of repeats. A solution of the slots' QP that
        meets every face is the optimum of the whole polygon's QP too, whose feasible set
        lies inside the slots' one. Each repeat takes the most crossed face in
        (:meth:`_take_in_crossed`); the repeats are capped at ``_SLOT_ROUNDS``, and a
        solution that still crosses a face is clipped into the polygon and judged by the
        next-step check.
        """
        weights, hessian = self._weights, None
        q = -u_nom.ravel()
        if weights is not None:
            hessian = np.repeat(weights, 2)
            q = q * hessian
        outcome = self._qp.solve(values, q, lower, upper, hessian)
        if self._slot_axes is None:
            return outcome, values, 0
        iterations, solver_time, rounds = outcome.iterations, outcome.solver_time_s, 0
        while outcome.solved and rounds < _SLOT_ROUNDS:
            x = outcome.x.reshape(self.n_robots, 2)
            crossing = np.abs(x @ self._speed_axes.T).max(axis=1) > (
                self._speed_bound + self._slot_tolerance
            )
            if not (crossing.any() and self._take_in_crossed(x, np.flatnonzero(crossing))):
                break
            values = self._with_slot_entries(values)
            outcome = self._qp.solve(values, q, lower, upper, hessian)
            iterations += outcome.iterations
            solver_time += outcome.solver_time_s
            rounds += 1
        outcome = replace(outcome, iterations=iterations, solver_time_s=solver_time)
        return outcome, values, rounds

    def _clip(self, u: np.ndarray) -> np.ndarray:
        """The closest command in the velocity set (its Euclidean projection)."""
        v_max = self.config.v_max
        if v_max is None:
            return u.copy()
        if self.config.speed_set == "box":
            return np.minimum(np.maximum(u, -v_max), v_max)
        return project_onto_polygon(u, v_max, self.config.speed_sides)

    def _unsafe(
        self,
        positions: np.ndarray,
        u: np.ndarray,
        pairs: _Pairs,
        walls: np.ndarray | None,
        keep_out: np.ndarray | None,
    ) -> np.ndarray:
        cfg = self.config
        return next_step_violations(
            positions,
            u,
            cfg.dt,
            cfg.safe_distance,
            self._upper_i,
            self._upper_j,
            pairs.offsets,
            pairs.distance2,
            walls,
            cfg.effective_wall_distance,
            keep_out,
        )

    def _fallback(
        self,
        positions: np.ndarray,
        u: np.ndarray,
        pairs: _Pairs,
        walls: np.ndarray | None,
        keep_out: np.ndarray | None,
        rows: _Rows | None,
        u_nom: np.ndarray,
        infeasible: bool,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Stop everyone, or (``stop_component``) stop the groups in trouble and re-solve."""
        n = self.n_robots
        stop_all = (np.zeros((n, 2)), np.ones(n, dtype=bool))
        if self.config.fallback == "stop_all" or rows is None:
            return stop_all
        if not rows.centralized:
            # The robots' QPs are independent: stop the groups in trouble, keep the others.
            culprits = self._infeasible_robots.copy() if infeasible else np.zeros(n, dtype=bool)
            clipped = np.where(culprits[:, None], 0.0, self._clip(u))
            culprits |= rows.violating_robots(clipped) | self._unsafe(
                positions, clipped, pairs, walls, keep_out
            )
            if not culprits.any():
                return stop_all
            stopped = _components_touching(n, rows.interaction_edges(), culprits)
            kept = np.where(stopped[:, None], 0.0, u)
            if self._unsafe(positions, kept, pairs, walls, keep_out).any():
                return stop_all
            return kept, stopped
        if not self._n_box_rows:
            return stop_all
        if infeasible:
            # Rows that OSQP's infeasibility certificate uses: the contradicting constraints.
            certificate = np.abs(self._qp.infeasibility_certificate())
            culprits = rows.robots_of_rows(certificate > 1e-6 * max(certificate.max(), 1e-300))
        else:
            clipped = self._clip(u) if np.all(np.isfinite(u)) else np.zeros((n, 2))
            culprits = rows.violating_robots(clipped) | self._unsafe(
                positions, clipped, pairs, walls, keep_out
            )
        if not culprits.any():
            return stop_all
        stopped = _components_touching(n, rows.interaction_edges(), culprits)
        # Same pattern: pin the stopped robots' velocities to zero and free their rows.
        upper = rows.without_robots(stopped)
        fixed = np.repeat(stopped, self._speed_per_robot)
        box_count = self._n_box_rows
        upper[-box_count:] = np.where(fixed, 0.0, self._box_upper)
        lower = self._lower.copy()
        lower[-box_count:] = np.where(fixed, 0.0, self._box_lower)
        outcome, _, _ = self._solve_centralized(rows.values, lower, upper, u_nom)
        if not outcome.solved:
            return stop_all
        kept = self._clip(outcome.x.reshape(n, 2))
        kept[stopped] = 0.0
        if self._unsafe(positions, kept, pairs, walls, keep_out).any():
            return stop_all
        return kept, stopped


def cvxpy_reference(n_robots: int, config: SafetyConfig | None = None, **options: object):
    """The same QP written in cvxpy with Parameters (DPP): a slow, plain reference.

    Builds ``teamdfa.policies._safety_reference.CvxpySafetyFilter`` (needs ``cvxpy``); every
    pair, every wall and every used keep-out disc gets a row, nothing is pruned. ``options``
    go to its constructor (``n_walls``, ``solver``).
    """
    from ._safety_reference import CvxpySafetyFilter

    return CvxpySafetyFilter(n_robots, SafetyConfig() if config is None else config, **options)


# ---------------------------------------------------------------------- private data
@dataclass(frozen=True)
class _Pairs:
    """Geometry of all unordered pairs ``i < j`` (upper-triangle order)."""

    offsets: np.ndarray  # (n_pairs, 2) p_i - p_j
    distance2: np.ndarray  # (n_pairs,)
    budget: np.ndarray  # (n_pairs,) right-hand side gamma h of the row (see _budget)
    bindable: np.ndarray  # (n_pairs,) bool: the row can bind


@dataclass(frozen=True)
class _ObstacleSlots:
    """Obstacle rows per robot (walls, keep-out discs): ``offsets (n, W, 2)`` = p - closest
    obstacle point (a wall's nearest point, a disc's centre), ``budget``, ``valid``."""

    offsets: np.ndarray
    budget: np.ndarray
    valid: np.ndarray

    @classmethod
    def unused(cls, n: int, width: int) -> _ObstacleSlots:
        """``width`` slots per robot, none of them used."""
        return cls(np.zeros((n, width, 2)), np.zeros((n, width)), np.zeros((n, width), bool))


@dataclass(frozen=True)
class _Rows:
    """The barrier rows of one solve: OSQP data, and enough to check a command against them.

    Pair rows (shape ``S``: ``(m,)`` centralized, ``(n, slots)`` decentralized) read
    ``-2 offset . (u[first] - u[second]) <= upper`` centralized and ``-2 offset . u[first] <=
    upper`` decentralized; ``pair_used`` is False for rows left unbounded this step.
    """

    centralized: bool
    first: np.ndarray  # S, robot of each pair row
    second: np.ndarray  # S, its partner
    pair_offsets: np.ndarray  # S + (2,), p_first - p_second
    pair_upper: np.ndarray  # S
    pair_used: np.ndarray  # S, bool
    obstacles: _ObstacleSlots | None
    gamma: float
    values: np.ndarray  # centralized: entries of A in pattern order (decentralized: empty)
    upper: np.ndarray  # all row upper bounds
    obstacle_slot_count: int  # obstacle rows in the pattern (n * slot width), used or not
    box_robots: np.ndarray  # robot of each velocity-set row
    n_robots: int

    @property
    def n_finite(self) -> int:
        obstacles = 0 if self.obstacles is None else np.count_nonzero(self.obstacles.valid)
        return int(np.count_nonzero(self.pair_used) + obstacles)

    def slacks(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Upper bound minus left-hand side of used pair and obstacle rows (< 0: violated)."""
        relative = u[self.first] - u[self.second] if self.centralized else u[self.first]
        pair_lhs = -2.0 * np.einsum("...k,...k->...", self.pair_offsets, relative)
        pair_slack = np.where(self.pair_used, self.pair_upper - pair_lhs, np.inf)
        if self.obstacles is None:
            return pair_slack, np.zeros((0, 0))
        obstacle_lhs = -2.0 * np.einsum("rsk,rk->rs", self.obstacles.offsets, u)
        obstacle_slack = np.where(
            self.obstacles.valid, self.obstacles.budget - obstacle_lhs, np.inf
        )
        return pair_slack, obstacle_slack

    def violating_robots(self, u: np.ndarray) -> np.ndarray:
        """``(n,)`` bool: robots in a row that ``u`` violates by more than the tolerance."""
        pair_slack, obstacle_slack = self.slacks(u)
        bad = np.zeros(u.shape[0], dtype=bool)
        if obstacle_slack.size:
            bad |= (obstacle_slack < -_ROW_TOLERANCE).any(axis=1)
        violated = pair_slack < -_ROW_TOLERANCE
        bad[self.first[violated]] = True
        bad[self.second[violated]] = True
        return bad

    def satisfied_by(self, u: np.ndarray) -> bool:
        """Whether ``u`` meets every used row exactly (no tolerance)."""
        pair_slack, obstacle_slack = self.slacks(u)
        return bool((pair_slack >= 0).all() and (obstacle_slack >= 0).all())

    def active_count(self, u: np.ndarray) -> int:
        pair_slack, obstacle_slack = self.slacks(u)
        return int(
            np.count_nonzero(pair_slack <= _ROW_TOLERANCE)
            + np.count_nonzero(obstacle_slack <= _ROW_TOLERANCE)
        )

    def robots_of_rows(self, selected: np.ndarray) -> np.ndarray:
        """``(n,)`` bool: robots touched by the selected rows (pair, obstacle, box order)."""
        n_pairs, n_obstacles = self.pair_used.size, self.obstacle_slot_count
        bad = np.zeros(self.n_robots, dtype=bool)
        pair_rows = selected[:n_pairs].reshape(self.pair_used.shape)
        bad[self.first[pair_rows]] = True
        bad[self.second[pair_rows]] = True
        if n_obstacles:
            obstacle_rows = selected[n_pairs : n_pairs + n_obstacles]
            bad |= obstacle_rows.reshape(bad.size, -1).any(axis=1)
        bad[self.box_robots[selected[n_pairs + n_obstacles :]]] = True
        return bad

    def without_robots(self, stopped: np.ndarray) -> np.ndarray:
        """Upper bounds with every barrier row of the ``stopped`` robots made infinite."""
        upper = self.upper.copy()
        n_pairs, n_obstacles = self.pair_used.size, self.obstacle_slot_count
        pair_rows = (stopped[self.first] | stopped[self.second]).ravel()
        upper[:n_pairs][pair_rows] = OSQP_INFINITY
        obstacle_rows = np.repeat(stopped, n_obstacles // stopped.size)
        upper[n_pairs : n_pairs + n_obstacles][obstacle_rows] = OSQP_INFINITY
        return upper

    def interaction_edges(self) -> tuple[np.ndarray, np.ndarray]:
        return self.first[self.pair_used], self.second[self.pair_used]


def _nearest_slots(
    offsets: np.ndarray, budget: np.ndarray, bindable: np.ndarray, key: np.ndarray, slots: int
) -> _ObstacleSlots:
    """Per robot its ``slots`` bindable obstacles of smallest ``key`` (arrays ``(n, m)``)."""
    n, m = key.shape
    chosen = _ObstacleSlots.unused(n, slots)
    if bindable.any():
        keyed = np.where(bindable, key, np.inf)
        take = min(slots, m)
        order = np.argsort(keyed, axis=1, kind="stable")[:, :take]
        robots = np.arange(n)[:, None]
        chosen.offsets[:, :take] = offsets[robots, order]
        chosen.budget[:, :take] = budget[robots, order]
        chosen.valid[:, :take] = bindable[robots, order]
    return chosen


def _join_slots(parts: tuple[_ObstacleSlots | None, ...]) -> _ObstacleSlots | None:
    """The given slot families side by side per robot (``None`` when none is given)."""
    given = [part for part in parts if part is not None]
    if len(given) <= 1:
        return given[0] if given else None
    return _ObstacleSlots(
        offsets=np.concatenate([part.offsets for part in given], axis=1),
        budget=np.concatenate([part.budget for part in given], axis=1),
        valid=np.concatenate([part.valid for part in given], axis=1),
    )


def _used_width(used: np.ndarray) -> int:
    """One past the last slot column that some robot uses (``used``: ``(n, slots)`` bool)."""
    columns = np.flatnonzero(used.any(axis=0))
    return int(columns[-1]) + 1 if columns.size else 0


def _components_touching(n: int, edges: tuple[np.ndarray, np.ndarray], seeds: np.ndarray):
    """Robots in a connected component (of the interaction graph) holding a seed robot."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    first, second = edges
    graph = coo_matrix((np.ones(len(first)), (first, second)), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    return np.isin(labels, np.unique(labels[seeds]))


def project_onto_polygon(u: np.ndarray, v_max: float, sides: int) -> np.ndarray:
    """Rows of ``u (n, 2)`` projected onto the regular ``sides``-gon inscribed in the disc of
    radius ``v_max`` (:func:`polygon_normals`): inside rows unchanged, the others onto the
    nearest point of the nearest face segment.

    Examples:
        >>> project_onto_polygon(np.array([[0.1, 0.0], [3.0, 0.0]]), 1.0, 4).round(4).tolist()
        [[0.1, 0.0], [0.7071, 0.0]]
    """
    face = v_max * math.cos(math.pi / sides)
    outside = (u @ polygon_normals(sides).T > face).any(axis=1)
    out = u.copy()
    if outside.any():
        w = u[outside]
        out[outside] = np.concatenate(onto_polygon(w[:, :1], w[:, 1:], sides, face), axis=1)
    return out
