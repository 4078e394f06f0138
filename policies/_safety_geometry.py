"""Geometry of the barrier constraints of the safety filter (plain numpy, no solver).

The pairwise barrier of robots ``i`` and ``j`` is ``h_ij = ||p_i - p_j||^2 - D^2`` and the
barrier of robot ``i`` and a wall segment is ``h = dist(p_i, segment)^2 - r^2``. Both are convex
in the positions, so their tangent at ``p`` is a lower bound: ``h(p + u dt) >= h(p) + dt grad(h)
. u``. The constraint ``-grad(h) . u <= gamma h`` therefore gives ``h(p + u dt) >= (1 - gamma
dt) h(p)``: with ``gamma dt <= 1`` the discrete-time step can never leave the safe set. This
module computes gradients, barrier values, and which constraints can bind at all.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "check_walls",
    "max_binding_distance",
    "next_step_violations",
    "pair_redundant",
    "segment_geometry",
]

# Relative slack when deciding that a constraint can never bind: keep borderline rows.
_REDUNDANCY_SLACK = 1e-9


def check_walls(walls: object) -> np.ndarray:
    """Return ``walls`` as a float array of shape ``(n_walls, 2, 2)`` (segment endpoints).

    Raises ``ValueError`` naming the problem; the caller wraps it in its own error class.
    """
    array = np.asarray(walls, dtype=float)
    if array.ndim == 2 and array.shape[1] == 4:
        array = array.reshape(-1, 2, 2)
    if array.ndim != 3 or array.shape[1:] != (2, 2):
        raise ValueError(
            f"walls must have shape (n_walls, 2, 2) (two endpoints per segment), got {array.shape}"
        )
    if not np.all(np.isfinite(array)):
        bad = int(np.flatnonzero(~np.isfinite(array).all(axis=(1, 2)))[0])
        raise ValueError(f"wall {bad} has a non-finite endpoint: {array[bad].tolist()}")
    return array


def segment_geometry(positions: np.ndarray, walls: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Offsets from the closest wall points to each robot and their squared lengths.

    Args:
        positions: ``(n_robots, 2)``.
        walls: ``(n_walls, 2, 2)`` segment endpoints; a zero-length segment is a point obstacle.

    Returns:
        ``offsets (n_robots, n_walls, 2)`` = ``p - closest_point`` (half the barrier gradient)
        and ``squared_distances (n_robots, n_walls)``.
    """
    start = walls[None, :, 0, :]
    direction = walls[None, :, 1, :] - start
    length2 = np.einsum("rwk,rwk->rw", direction, direction)
    relative = positions[:, None, :] - start
    along = np.einsum("rwk,rwk->rw", relative, direction)
    t = np.clip(np.divide(along, length2, out=np.zeros_like(along), where=length2 > 0), 0.0, 1.0)
    offsets = relative - t[..., None] * direction
    return offsets, np.einsum("rwk,rwk->rw", offsets, offsets)


def pair_redundant(budget: np.ndarray, gradient_l1: np.ndarray, reach: float | None) -> np.ndarray:
    """Which constraints ``-g . u <= budget`` hold for *every* command in the velocity box.

    ``max over |u|_inf <= reach of (-g . u)`` is ``reach * ||g||_1``, so a row with ``budget >
    reach ||g||_1`` can never bind and dropping it leaves the QP solution unchanged (exact
    pruning). Without a velocity bound (``reach is None``) nothing is redundant.
    """
    if reach is None:
        return np.zeros(budget.shape, dtype=bool)
    return budget > reach * gradient_l1 * (1.0 + _REDUNDANCY_SLACK) + _REDUNDANCY_SLACK


def max_binding_distance(gamma: float, distance: float, reach: float | None) -> float:
    """Largest centre distance at which a pair constraint can still bind (``inf`` if unbounded).

    Solves ``gamma (r^2 - D^2) = reach * 2 sqrt(2) r`` for ``r`` (``||2d||_1 <= 2 sqrt(2) ||d||``),
    where ``reach`` bounds ``|u_i - u_j|_inf``.
    """
    if reach is None:
        return float("inf")
    b = 2.0 * np.sqrt(2.0) * reach
    return float((b + np.sqrt(b * b + 4.0 * gamma * gamma * distance * distance)) / (2.0 * gamma))


def next_step_violations(
    positions: np.ndarray,
    u: np.ndarray,
    dt: float,
    safe_distance: float,
    upper_i: np.ndarray,
    upper_j: np.ndarray,
    offsets: np.ndarray,
    distance2: np.ndarray,
    walls: np.ndarray | None,
    wall_distance: float,
) -> np.ndarray:
    """Robots whose step ``p + u dt`` breaks or worsens a safety distance, ``(n_robots,)`` bool.

    A pair (or robot and wall) is at fault when after the step it is closer than its safety
    distance *and* closer than it is now: a pair that starts too close may stay or separate.
    All pairs ``(upper_i, upper_j)`` are checked (``offsets = p_i - p_j`` and ``distance2`` of
    the current step are passed in), so this does not rely on the neighbour pruning.
    """
    bad = np.zeros(positions.shape[0], dtype=bool)
    if upper_i.size:
        after = offsets + dt * (u.take(upper_i, axis=0) - u.take(upper_j, axis=0))
        squares = after * after
        after2 = squares[:, 0] + squares[:, 1]
        faulty = (after2 < safe_distance**2) & (after2 < distance2 - 1e-12)
        if faulty.any():
            bad[upper_i[faulty]] = True
            bad[upper_j[faulty]] = True
    if walls is not None and walls.shape[0]:
        _, before2 = segment_geometry(positions, walls)
        _, after2 = segment_geometry(positions + u * dt, walls)
        faulty = (after2 < wall_distance**2) & (after2 < before2 - 1e-12)
        bad |= faulty.any(axis=1)
    return bad
