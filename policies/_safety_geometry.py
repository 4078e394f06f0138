"""Geometry of the barrier constraints of the safety filter (plain numpy, no solver).

The pairwise barrier of robots ``i`` and ``j`` is ``h_ij = ||p_i - p_j||^2 - D^2``, the barrier
of robot ``i`` and a wall segment is ``h = dist(p_i, segment)^2 - r^2`` and that of robot ``i``
and a keep-out disc ``(c, R)`` is ``h = ||p_i - c||^2 - R^2``. All are convex in the
positions, so their tangent at ``p`` is a lower bound: ``h(p + u dt) >= h(p) + dt grad(h)
. u``. The constraint ``-grad(h) . u <= gamma h`` therefore gives ``h(p + u dt) >= (1 - gamma
dt) h(p)``: with ``gamma dt <= 1`` the discrete-time step can never leave the safe set. This
module computes gradients, barrier values, which constraints can bind at all, and the exact
solution of the decentralized mode's 2-variable QPs (:func:`project_onto_halfplanes`, and
:func:`project_onto_halfplanes_in_polygon` for the polygon speed set).
"""

from __future__ import annotations

import functools

import numpy as np

__all__ = [
    "check_keep_out",
    "check_walls",
    "max_binding_distance",
    "next_step_violations",
    "onto_polygon",
    "pair_redundant",
    "polygon_normals",
    "project_onto_halfplanes",
    "project_onto_halfplanes_in_polygon",
    "segment_geometry",
]

# Relative slack when deciding that a constraint can never bind: keep borderline rows.
_REDUNDANCY_SLACK = 1e-9
# Rounding slack when checking that a candidate point meets a half-plane (the constraints'
# margin is 1e-3; this only absorbs floating-point error of the candidate itself).
_CANDIDATE_SLACK = 1e-9
# Candidate arrays per chunk of robots (memory bound for many slots).
_CANDIDATE_BUDGET = 1 << 21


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


def check_keep_out(keep_out: object, n_robots: int) -> np.ndarray | None:
    """Return ``keep_out`` as ``(n_robots, K, 3)`` discs ``(cx, cy, radius)`` per robot.

    Rows with radius ``<= 0`` or NaN are padding: they come back as ``(0, 0, 0)`` whatever
    their centre, so every used row has radius ``> 0``. ``None`` when no row is used. Raises
    ``ValueError`` naming the problem; the caller wraps it in its own error class.
    """
    try:
        array = np.array(keep_out, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(
            f"keep_out must be a float array of shape ({n_robots}, K, 3), got {keep_out!r:.80}"
        ) from None
    if array.ndim != 3 or array.shape[0] != n_robots or array.shape[2] != 3:
        raise ValueError(
            f"keep_out must have shape ({n_robots}, K, 3) (discs (cx, cy, radius) per robot), "
            f"got {array.shape}"
        )
    used = array[..., 2] > 0
    bad = used & ~np.isfinite(array).all(axis=2)
    if bad.any():
        robot, row = (int(index[0]) for index in np.nonzero(bad))
        raise ValueError(
            f"keep_out[{robot}, {row}] is a disc with a non-finite centre or radius: "
            f"{array[robot, row].tolist()}"
        )
    if not used.any():
        return None
    array[~used] = 0.0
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
    keep_out: np.ndarray | None = None,
) -> np.ndarray:
    """Robots whose step ``p + u dt`` breaks or worsens a safety distance, ``(n_robots,)`` bool.

    A pair (or robot and wall, or robot and keep-out disc) is at fault when after the step it
    is closer than its safety distance *and* closer than it is now: a pair that starts too
    close may stay or separate. All pairs ``(upper_i, upper_j)`` are checked (``offsets = p_i
    - p_j`` and ``distance2`` of the current step are passed in), and all walls and discs, so
    this does not rely on the neighbour pruning or the slots. ``keep_out`` is ``(n_robots, K,
    3)`` as :func:`check_keep_out` returns it (the true radii; padding rows have radius 0).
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
    if keep_out is not None:
        before = positions[:, None, :] - keep_out[..., :2]
        after = before + dt * u[:, None, :]
        before2 = np.einsum("rkc,rkc->rk", before, before)
        after2 = np.einsum("rkc,rkc->rk", after, after)
        # Inside a disc its row is "do not approach" (budget 0), met by OSQP only to its
        # tolerance: a squared distance 1e-6 below the current one is solver noise, not an
        # approach (it moves a robot 0.5 m from the centre by 1e-6 m).
        faulty = (after2 < keep_out[..., 2] ** 2) & (after2 < before2 - 1e-6)
        bad |= faulty.any(axis=1)
    return bad


def project_onto_halfplanes(
    targets: np.ndarray, normals: np.ndarray, bounds: np.ndarray, valid: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Exact Euclidean projection of each target onto its polygon ``{u : g_k . u <= b_k}``.

    This solves ``min ||u - target||^2`` s.t. the robot's half-planes, one 2-variable QP per
    robot, without iterations: the optimum is the target itself, the projection onto one
    constraint line, or the crossing of two lines (the active set at the optimum has rank 0,
    1 or 2, and any rows spanning it give the point). So it is the closest *feasible* point of
    that finite candidate set, and no feasible candidate means the polygon is empty.

    Args:
        targets: ``(n, 2)`` points to project.
        normals: ``(n, K, 2)`` row normals ``g_k``.
        bounds: ``(n, K)`` right-hand sides ``b_k``.
        valid: ``(n, K)`` bool: rows that apply (others are ignored).

    Returns:
        ``u (n, 2)`` (zero where infeasible) and ``feasible (n,)`` bool.

    Examples:
        >>> square = np.array([[[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]]])
        >>> u, ok = project_onto_halfplanes(
        ...     np.array([[2.0, 0.5]]), square, np.ones((1, 4)), np.ones((1, 4), dtype=bool)
        ... )
        >>> u.tolist(), ok.tolist()
        ([[1.0, 0.5]], [True])
    """
    return _project(targets, normals, bounds, valid, None)


def project_onto_halfplanes_in_polygon(
    targets: np.ndarray,
    normals: np.ndarray,
    bounds: np.ndarray,
    valid: np.ndarray,
    sides: int,
    apothem: float,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`project_onto_halfplanes` with every robot's half-planes cut by one regular polygon.

    The polygon is ``{u : n_k . u <= apothem}`` with the unit face normals ``n_k`` at angles
    ``2 pi k / sides`` (those of :func:`polygon_normals`; ``sides=4``
    and ``apothem=v`` is the box ``|u|_inf <= v``). Its faces are not enumerated as rows: with
    them the candidates grow with ``(K + sides)^2`` and each is checked against ``K + sides``
    rows (a 16-gon's faces as rows took 1.7 times as long at 50 robots). The active set at
    the optimum instead holds

    * no row ``g_k``: the optimum is the projection of the target onto the polygon (the
      target itself when it is inside), found from its nearest face in O(1);
    * rows ``g_k`` of rank 1 (with or without faces): it minimises the distance over the
      chord that the polygon cuts from that line (the KKT conditions of the projection onto
      the half-plane and the polygon hold there), so it is the target's projection onto the
      line clipped to the chord's ends;
    * two independent rows ``g_k``: their crossing.

    That is ``1 + K + K (K - 1) / 2`` candidates (plus the target), each checked against the
    ``K`` rows and against the polygon in O(1): ``max_k n_k . u`` is ``|u| cos`` of the angle
    to the nearest face normal. The optimum is the closest feasible candidate, as in
    :func:`project_onto_halfplanes`, whose answer this is (to rounding) for the same rows
    with the polygon's faces appended.

    Args:
        targets, normals, bounds, valid: as for :func:`project_onto_halfplanes`.
        sides: face count of the polygon (>= 3).
        apothem: distance of its faces from the origin (> 0).

    Returns:
        ``u (n, 2)`` (zero where infeasible) and ``feasible (n,)`` bool.

    Examples:
        >>> u, ok = project_onto_halfplanes_in_polygon(
        ...     np.array([[2.0, 0.5]]), np.array([[[0.0, 1.0]]]), np.array([[0.25]]),
        ...     np.ones((1, 1), dtype=bool), sides=4, apothem=1.0,
        ... )
        >>> u.tolist(), ok.tolist()
        ([[1.0, 0.25]], [True])
    """
    return _project(targets, normals, bounds, valid, (sides, float(apothem)))


def _project(targets, normals, bounds, valid, polygon):
    """Both projections: candidates in chunks of robots (``polygon``: ``(sides, apothem)``)."""
    n, k = bounds.shape
    first, second = _line_pairs(k)
    per_robot = (1 + k + len(first)) * max(k, 1)
    if polygon is not None:
        per_robot += k * polygon[0]  # the chord ends' bounds, one per row and face
    chunk = max(1, _CANDIDATE_BUDGET // per_robot)
    u = np.zeros((n, 2))
    feasible = np.zeros(n, dtype=bool)
    for begin in range(0, n, chunk):
        part = slice(begin, min(n, begin + chunk))
        u[part], feasible[part] = _project_chunk(
            targets[part], normals[part], bounds[part], valid[part], first, second, polygon
        )
    return u, feasible


@functools.lru_cache(maxsize=64)
def _line_pairs(k: int) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs ``i < j`` of ``k`` lines (cached: ``triu_indices`` costs more than a solve)."""
    return np.triu_indices(k, 1)


@functools.lru_cache(maxsize=8)
def polygon_normals(sides: int) -> np.ndarray:
    """``(sides, 2)`` outward unit normals of the faces of the regular ``sides``-gon inscribed
    in the unit circle with vertices at ``pi/sides + 2 pi k/sides`` (a face normal on the x
    axis); its faces lie at distance ``cos(pi / sides)``. Read-only, made once per ``sides``
    (the filter's unconstrained path projects onto the polygon every step)."""
    angles = 2 * np.pi * np.arange(sides) / sides
    normals = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    normals.setflags(write=False)
    return normals


def _polygon_support(x: np.ndarray, y: np.ndarray, sides: int) -> np.ndarray:
    """``max_k n_k . u`` over the faces of the regular polygon, in O(1) per point.

    ``n_k . u = |u| cos(angle(u) - 2 pi k / sides)`` is largest for the face normal nearest in
    angle to ``u``.
    """
    turns = np.arctan2(y, x) * (sides / (2 * np.pi))
    return np.hypot(x, y) * np.cos((turns - np.rint(turns)) * (2 * np.pi / sides))


def onto_polygon(tx: np.ndarray, ty: np.ndarray, sides: int, apothem: float):
    """Projection of the points ``(tx, ty)`` onto the regular polygon.

    A point outside projects onto the segment of the face whose normal is nearest to it in
    angle (past that face's ends lie the normal cones of its vertices, reached by clipping
    along the face; the next face's strip starts past the vertex's angle): its component
    along that normal is cut to the apothem and the one along the face to half its length.
    A point inside keeps both components.
    """
    step = 2 * np.pi / sides
    angle = np.rint(np.arctan2(ty, tx) / step) * step
    nx, ny = np.cos(angle), np.sin(angle)
    half = apothem * np.tan(np.pi / sides)
    normal = np.minimum(nx * tx + ny * ty, apothem)
    along = np.clip(nx * ty - ny * tx, -half, half)
    return normal * nx - along * ny, normal * ny + along * nx


def _nearest_on_chords(tx, ty, gx, gy, bounds, norm2, usable, sides, apothem):
    """Per line ``g . u = b`` the point of its chord in the polygon nearest to the target.

    The line is ``u = (b g + s d) / |g|^2`` with ``d = (-g_y, g_x)``, and the target's
    projection onto it has ``s = d . target``; face ``k`` bounds ``s`` above where ``n_k . d
    > 0`` and below where ``< 0``, so the chord is ``lower <= s <= upper``. A face (nearly)
    parallel to the line bounds nothing (the crossing test of :func:`_project_chunk`): if the
    line is outside it, every point of the line fails the polygon check. Where the polygon
    misses the line, ``lower > upper`` and the point (at ``upper``) fails it too.
    """
    faces = polygon_normals(sides)
    face_x, face_y = faces[:, 0], faces[:, 1]
    gx3, gy3 = gx[..., None], gy[..., None]
    b = np.where(usable, bounds, 0.0)
    det = gx3 * face_y - gy3 * face_x  # n_k . d
    rhs = apothem * norm2[..., None] - b[..., None] * (gx3 * face_x + gy3 * face_y)
    crossing = np.abs(det) > 1e-12 * np.sqrt(norm2)[..., None]
    s = rhs / np.where(crossing, det, 1.0)
    upper = np.where(crossing & (det > 0), s, np.inf).min(axis=2)
    lower = np.where(crossing & (det < 0), s, -np.inf).max(axis=2)
    along = np.minimum(np.maximum(gx * ty - gy * tx, lower), upper)
    safe_norm2 = np.where(usable, norm2, 1.0)
    return (b * gx - along * gy) / safe_norm2, (b * gy + along * gx) / safe_norm2


def _project_chunk(targets, normals, bounds, valid, first, second, polygon):
    # Components kept apart: einsum over a length-2 axis is several times slower here.
    gx = np.where(valid, normals[..., 0], 0.0)
    gy = np.where(valid, normals[..., 1], 0.0)
    bounds = np.where(valid, bounds, np.inf)
    tx, ty = targets[:, :1], targets[:, 1:]
    norm2 = gx * gx + gy * gy
    usable = valid & (norm2 > 0)
    # Candidates: the target, a point of each line (the target's projection onto it; with a
    # polygon, onto its chord), each crossing of two lines; with a polygon also the
    # target's projection onto the polygon.
    if polygon is None:
        excess = gx * tx + gy * ty - bounds
        step = np.divide(excess, norm2, out=np.zeros_like(excess), where=usable)
        line_x, line_y = tx - step * gx, ty - step * gy
    else:
        sides, apothem = polygon
        line_x, line_y = _nearest_on_chords(tx, ty, gx, gy, bounds, norm2, usable, sides, apothem)
    g1x, g1y, g2x, g2y = gx[:, first], gy[:, first], gx[:, second], gy[:, second]
    det = g1x * g2y - g1y * g2x
    crossing = usable[:, first] & usable[:, second]
    crossing &= np.abs(det) > 1e-12 * np.sqrt(norm2[:, first] * norm2[:, second])
    safe_det = np.where(crossing, det, 1.0)
    b1 = np.where(crossing, bounds[:, first], 0.0)
    b2 = np.where(crossing, bounds[:, second], 0.0)
    corner_x = (b1 * g2y - b2 * g1y) / safe_det
    corner_y = (g1x * b2 - g2x * b1) / safe_det
    cand_x = [tx, line_x, corner_x]
    cand_y = [ty, line_y, corner_y]
    allowed = [np.ones_like(tx, dtype=bool), usable, crossing]
    if polygon is not None:
        near_x, near_y = onto_polygon(tx, ty, sides, apothem)
        cand_x.append(near_x)
        cand_y.append(near_y)
        allowed.append(np.ones_like(tx, dtype=bool))
    cand_x = np.concatenate(cand_x, axis=1)
    cand_y = np.concatenate(cand_y, axis=1)
    allowed = np.concatenate(allowed, axis=1)
    if polygon is not None:
        support = _polygon_support(cand_x, cand_y, sides)
        allowed &= support <= apothem + _CANDIDATE_SLACK * (1.0 + apothem)
    limit = bounds + _CANDIDATE_SLACK * (1.0 + np.abs(np.where(valid, bounds, 0.0)))
    # Rows by candidates, reduced over the rows: a stacked product and a reduction across
    # contiguous rows of candidates are several times faster than broadcasting over a short
    # last axis of rows.
    lhs = np.stack([gx, gy], axis=2) @ np.stack([cand_x, cand_y], axis=1)
    allowed &= (lhs <= limit[:, :, None]).all(axis=1)
    distance2 = (cand_x - tx) ** 2 + (cand_y - ty) ** 2
    distance2 = np.where(allowed, distance2, np.inf)
    best = np.argmin(distance2, axis=1)
    robots = np.arange(len(targets))
    feasible = np.isfinite(distance2[robots, best])
    u = np.stack([cand_x[robots, best], cand_y[robots, best]], axis=1)
    return np.where(feasible[:, None], u, 0.0), feasible
