"""Reference safety filter: the same barrier QP written in cvxpy with Parameters (DPP).

Slow and plain on purpose: every pair (or, decentralized, every ordered pair with half the
budget), every robot-wall pair and every robot's used keep-out disc gets a row (walls and discs
with the whole budget in both modes), nothing is pruned or slotted. The problem is built once
per wall count and disc row count and re-solved with new parameter values, the way cvxpy's DPP guide
recommends, so it doubles as the "cvxpy with parameters" peer in ``bench/safety.py``.
"""

from __future__ import annotations

import numpy as np

try:
    import cvxpy as cp
except ImportError as error:  # pragma: no cover - optional extra
    raise ImportError("the cvxpy reference needs cvxpy: pip install 'teamdfa[sim]'") from error

from ._safety_geometry import check_keep_out, check_walls, segment_geometry
from .safety import SafetyConfig

__all__ = ["CvxpySafetyFilter"]


class CvxpySafetyFilter:
    """cvxpy formulation of :class:`teamdfa.policies.safety.SafetyFilter` (same config).

    Args:
        n_robots: team size.
        config: the :class:`SafetyConfig` whose ``mode``, distances, ``gamma`` and ``v_max``
            are used (pruning, slots and OSQP settings are not: this is the unpruned QP).
        solver: cvxpy solver name (``"CLARABEL"``: interior point, accurate; ``"OSQP"``).
    """

    def __init__(self, n_robots: int, config: SafetyConfig, solver: str = "CLARABEL") -> None:
        self.n_robots = n_robots
        self.config = config
        self.solver = solver
        self.status = "unsolved"
        """cvxpy status of the latest solve."""
        self._problems: dict[tuple[int, int], tuple] = {}
        if config.mode == "centralized":
            self._first, self._second = np.triu_indices(n_robots, 1)
        else:
            first, second = np.nonzero(~np.eye(n_robots, dtype=bool))
            self._first, self._second = first, second

    def filter(
        self,
        positions: np.ndarray,
        u_nom: np.ndarray,
        walls: np.ndarray | None = None,
        keep_out: np.ndarray | None = None,
        weights: np.ndarray | None = None,
    ) -> np.ndarray:
        """Filtered commands ``(n_robots, 2)``; a failed solve returns zeros (stop all).

        ``walls``, ``keep_out`` and ``weights`` as in
        :meth:`teamdfa.policies.safety.SafetyFilter.solve` (weights: the objective
        ``sum_i w_i ||u_i - u_nom,i||^2``, decentralized the budget shares ``w_i / (w_i +
        w_j)``).
        """
        cfg = self.config
        positions = np.asarray(positions, dtype=float)
        walls = None if walls is None else check_walls(walls)
        keep_out = None if keep_out is None else check_keep_out(keep_out, self.n_robots)
        n_walls = 0 if walls is None else walls.shape[0]
        n_discs = 0 if keep_out is None else keep_out.shape[1]
        weighted = weights is not None
        problem, u, parameters = self._problem(n_walls, n_discs, weighted)
        offsets = positions[self._first] - positions[self._second]
        share = 1.0 if cfg.mode == "centralized" else 0.5
        u_nom = np.asarray(u_nom, dtype=float)
        if weighted:
            w = np.asarray(weights, dtype=float)
            if cfg.mode == "decentralized":
                share = w[self._first] / (w[self._first] + w[self._second])
            parameters["weight"].value = np.repeat(w[:, None], 2, axis=1)
            parameters["weighted_nominal"].value = w[:, None] * u_nom
        else:
            parameters["u_nom"].value = u_nom
        parameters["pair_gradient"].value = -2.0 * offsets
        parameters["pair_budget"].value = share * self._budget(
            (offsets**2).sum(axis=1), cfg.safe_distance
        )
        if n_walls:
            wall_offsets, distance2 = segment_geometry(positions, walls)
            parameters["wall_gradient"].value = -2.0 * wall_offsets.reshape(-1, 2)
            parameters["wall_budget"].value = self._budget(
                distance2.ravel(), cfg.effective_wall_distance
            )
        if n_discs:
            # Padding rows (radius 0) become the inert row 0 . u <= 0.
            used = (keep_out[..., 2] > 0).ravel()
            disc_offsets = (positions[:, None, :] - keep_out[..., :2]).reshape(-1, 2)
            budget = self._budget((disc_offsets**2).sum(axis=1), keep_out[..., 2].ravel())
            parameters["disc_gradient"].value = np.where(used[:, None], -2.0 * disc_offsets, 0.0)
            parameters["disc_budget"].value = np.where(used, budget, 0.0)
        try:
            problem.solve(solver=self.solver, warm_start=True)
        except cp.error.SolverError:
            self.status = "solver_error"
            return np.zeros((self.n_robots, 2))
        self.status = problem.status
        if problem.status != cp.OPTIMAL or u.value is None:
            return np.zeros((self.n_robots, 2))
        return np.array(u.value)

    def _budget(self, distance2: np.ndarray, distance: float | np.ndarray) -> np.ndarray:
        inflated = distance + self.config.margin
        return self.config.gamma * np.maximum(
            distance2 - inflated**2, np.minimum(distance2 - distance**2, 0.0)
        )

    def _problem(self, n_walls: int, n_discs: int, weighted: bool = False) -> tuple:
        key = (n_walls, n_discs, weighted)
        if key in self._problems:
            return self._problems[key]
        n, cfg = self.n_robots, self.config
        u = cp.Variable((n, 2))
        parameters = {
            "pair_gradient": cp.Parameter((len(self._first), 2)),
            "pair_budget": cp.Parameter(len(self._first)),
        }
        if weighted:
            # sum_i w_i ||u_i - u_nom,i||^2 up to a constant, in DPP form (a parameter times
            # a parameter-free expression): sum w u^2 - 2 sum (w u_nom) u.
            parameters["weight"] = cp.Parameter((n, 2), nonneg=True)
            parameters["weighted_nominal"] = cp.Parameter((n, 2))
            objective = cp.sum(cp.multiply(parameters["weight"], cp.square(u))) - 2 * cp.sum(
                cp.multiply(parameters["weighted_nominal"], u)
            )
        else:
            parameters["u_nom"] = cp.Parameter((n, 2))
            objective = cp.sum_squares(u - parameters["u_nom"])
        if cfg.mode == "centralized":
            moved = u[self._first] - u[self._second]
        else:
            moved = u[self._first]
        constraints = []
        if len(self._first):
            constraints.append(
                cp.sum(cp.multiply(parameters["pair_gradient"], moved), axis=1)
                <= parameters["pair_budget"]
            )
        for kind, count in (("wall", n_walls), ("disc", n_discs)):  # obstacle rows per robot
            if count:
                robots = np.repeat(np.arange(n), count)
                parameters[f"{kind}_gradient"] = cp.Parameter((n * count, 2))
                parameters[f"{kind}_budget"] = cp.Parameter(n * count)
                constraints.append(
                    cp.sum(cp.multiply(parameters[f"{kind}_gradient"], u[robots]), axis=1)
                    <= parameters[f"{kind}_budget"]
                )
        if cfg.v_max is not None and cfg.speed_set == "polygon":
            sides = cfg.speed_sides
            angles = 2 * np.pi * np.arange(sides) / sides
            normals = np.stack([np.cos(angles), np.sin(angles)])  # (2, sides), written anew
            constraints.append(u @ normals <= cfg.v_max * np.cos(np.pi / sides))
        elif cfg.v_max is not None:
            constraints += [u <= cfg.v_max, u >= -cfg.v_max]
        problem = cp.Problem(cp.Minimize(objective), constraints)
        if not problem.is_dpp():  # pragma: no cover - guards the formulation
            raise RuntimeError("the reference safety QP is not DPP: it would be re-canonicalized")
        self._problems[key] = (problem, u, parameters)
        return problem, u, parameters
