"""CBF safety filter: safety by simulation, minimality, agreement with cvxpy, fallbacks.

Every test runs real OSQP solves (and real cvxpy/Clarabel solves for the reference).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from teamdfa.policies import safety as safety_module
from teamdfa.policies._safety_geometry import (
    project_onto_halfplanes,
    project_onto_halfplanes_in_polygon,
    segment_geometry,
)
from teamdfa.policies.safety import (
    SafetyConfig,
    SafetyError,
    SafetyFilter,
    SafetyResult,
    cvxpy_reference,
    polygon_normals,
)

RADIUS = 0.1
CONFIG = SafetyConfig(safe_distance=2 * RADIUS, gamma=10.0, dt=0.05, v_max=0.5)
MODES = ("centralized", "decentralized")
SPEED_SETS = ("box", "polygon")
ARENA = 1.2  # half side of the walled square used by the dense scenes


def _box_walls(half: float) -> np.ndarray:
    corners = np.array([[-half, -half], [half, -half], [half, half], [-half, half]])
    return np.stack([corners, np.roll(corners, -1, axis=0)], axis=1)


def _min_pair_distance(positions: np.ndarray) -> float:
    i, j = np.triu_indices(len(positions), 1)
    if not len(i):
        return np.inf
    return float(np.sqrt(((positions[i] - positions[j]) ** 2).sum(axis=1)).min())


def _weights(draw_seed: int, n: int, equal: bool) -> np.ndarray:
    """Log-uniform weights in [1, 100] (or all 3.0): a few heavy robots among light ones."""
    if equal:
        return np.full(n, 3.0)
    return 10.0 ** np.random.default_rng(draw_seed).uniform(0.0, 2.0, n)


@st.composite
def dense_scenes(draw, min_robots=2, max_robots=12, spread=ARENA - 0.15):
    """Random non-overlapping positions in a square: ``(positions (n, 2), seed)``.

    Draws the team size first and places robots by rejection on a fine grid, so scenes
    shrink to few robots.
    """
    n = draw(st.integers(min_robots, max_robots))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    positions: list[np.ndarray] = []
    spacing = 2 * RADIUS + 0.01
    while len(positions) < n:
        candidate = rng.uniform(-spread, spread, size=2)
        if all(np.linalg.norm(candidate - other) >= spacing for other in positions):
            positions.append(candidate)
    return np.array(positions), seed


def _adversarial_command(kind: str, positions: np.ndarray, rng: np.random.Generator, step: int):
    """Nominal commands that push robots into each other or into the walls (at 2 v_max)."""
    n = len(positions)
    if kind == "center":
        target = np.zeros((n, 2))
    elif kind == "swap":
        target = -positions[::-1]
    elif kind == "wall":
        target = np.tile([[3.0, 0.4]], (n, 1))
    else:  # random targets that change every 10 steps
        target = np.random.default_rng(step // 10 + int(rng.integers(1 << 30))).uniform(
            -2, 2, (n, 2)
        )
    direction = target - positions
    norm = np.linalg.norm(direction, axis=1, keepdims=True)
    return 1.0 * direction / np.maximum(norm, 1e-9)


# ---------------------------------------------------------------------- safety property
@settings(max_examples=16, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    scene=dense_scenes(),
    kind=st.sampled_from(["center", "swap", "wall", "random"]),
    mode=st.sampled_from(MODES),
    with_walls=st.booleans(),
    speed=st.sampled_from(SPEED_SETS),
)
def test_no_collision_ever_in_dense_scenes(scene, kind, mode, with_walls, speed):
    positions, seed = scene
    rng = np.random.default_rng(seed)
    walls = _box_walls(ARENA) if with_walls else None
    config = dataclasses.replace(CONFIG, mode=mode, speed_set=speed)
    safety = SafetyFilter(len(positions), config)
    for step in range(50):
        u_nom = _adversarial_command(kind, positions, rng, step)
        result = safety.solve(positions, u_nom, walls)
        assert result.u.shape == positions.shape
        if speed == "polygon":  # a command a speed-limited robot carries out as it is
            assert np.linalg.norm(result.u, axis=1).max() <= config.v_max + 1e-9
        positions = positions + result.u * config.dt
        assert _min_pair_distance(positions) >= 2 * RADIUS - 1e-6, (step, result.status)
        if walls is not None:
            _, wall2 = segment_geometry(positions, walls)
            assert np.sqrt(wall2.min()) >= RADIUS - 1e-6, (step, result.status)


@pytest.mark.parametrize("mode", MODES)
def test_head_on_pair_slows_down_and_never_touches(mode):
    safety = SafetyFilter(2, dataclasses.replace(CONFIG, mode=mode))
    positions = np.array([[-0.5, 0.0], [0.5, 0.0]])
    u_nom = np.array([[0.5, 0.0], [-0.5, 0.0]])
    statuses = set()
    for _ in range(100):
        result = safety.solve(positions, u_nom)
        statuses.add(result.status)
        positions = positions + result.u * CONFIG.dt
    gap = np.linalg.norm(positions[0] - positions[1])
    assert 2 * RADIUS <= gap < 2 * RADIUS + 0.01  # they close in, but stop at the margin
    assert "solved" in statuses and not any(s.startswith("fallback") for s in statuses)


# ---------------------------------------------------------------------- minimality
@settings(max_examples=20, deadline=None)
@given(
    n=st.integers(1, 10),
    seed=st.integers(0, 2**31 - 1),
    mode=st.sampled_from(MODES),
    speed=st.sampled_from(SPEED_SETS),
)
def test_safe_nominal_command_is_returned_unchanged(n, seed, mode, speed):
    rng = np.random.default_rng(seed)
    positions = np.stack([np.arange(n) * 3.0, rng.uniform(-1, 1, n)], axis=1)
    u_nom = rng.uniform(-CONFIG.v_max, CONFIG.v_max, (n, 2))
    if speed == "polygon":  # inside the 16-gon's inscribed circle
        u_nom *= np.cos(np.pi / 16) / np.sqrt(2)
    walls = np.array([[[-5.0, -20.0], [-5.0, 20.0]]])
    config = dataclasses.replace(CONFIG, mode=mode, speed_set=speed)
    result = SafetyFilter(n, config).solve(positions, u_nom, walls)
    np.testing.assert_allclose(result.u, u_nom, atol=1e-6)
    assert result.status == "unconstrained" and not result.fell_back


@pytest.mark.parametrize("mode", MODES)
def test_close_but_diverging_robots_keep_their_command(mode):
    # Close enough for the rows to bind, but the nominal command already satisfies them.
    positions = np.array([[0.0, 0.0], [0.25, 0.0]])
    u_nom = np.array([[-0.2, 0.1], [0.3, 0.0]])
    result = SafetyFilter(2, dataclasses.replace(CONFIG, mode=mode)).solve(positions, u_nom)
    assert result.status == "unconstrained" and result.n_constraints >= 1
    np.testing.assert_allclose(result.u, u_nom, atol=1e-6)


# ---------------------------------------------------------------------- cvxpy reference
@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    scene=dense_scenes(max_robots=9, spread=0.8),
    mode=st.sampled_from(MODES),
    with_walls=st.booleans(),
    speed=st.sampled_from(SPEED_SETS),
    weights=st.sampled_from(["none", "equal", "log-uniform"]),
)
def test_osqp_agrees_with_cvxpy_reference(scene, mode, with_walls, speed, weights):
    """Unweighted, and with right of way: log-uniform weights in [1, 100], or all 3.0
    (the weighted reference's objective form, which must give the unweighted QP)."""
    positions, seed = scene
    rng = np.random.default_rng(seed)
    n = len(positions)
    config = dataclasses.replace(
        CONFIG, mode=mode, eps_abs=1e-8, eps_rel=1e-8, max_neighbors=11, speed_set=speed
    )
    walls = _box_walls(0.9) if with_walls else None
    u_nom = rng.uniform(-2 * config.v_max, 2 * config.v_max, (n, 2))
    w = None if weights == "none" else _weights(seed, n, equal=weights == "equal")
    result = SafetyFilter(n, config).solve(positions, u_nom, walls, weights=w)
    reference = cvxpy_reference(n, config)
    expected = reference.filter(positions, u_nom, walls, weights=w)
    assert reference.status == "optimal"
    assert result.status in ("solved", "unconstrained") and result.n_dropped == 0
    np.testing.assert_allclose(result.u, expected, atol=1e-3)
    if weights == "equal":
        np.testing.assert_allclose(expected, reference.filter(positions, u_nom, walls), atol=1e-4)


#: A scene whose fifth step has its optimum on a vertex: re-choosing both slots from the
#: solution's direction alternated between the vertex's two sides until the repeat cap.
_VERTEX_SCENE = (
    np.array(
        [[0.59914288, -0.7361772], [0.61963182, 0.18320887], [0.2680478, 0.43103038],
         [0.76979179, 0.35632896], [-0.4477126, 0.12929173], [-0.18934507, 0.2492337]]
    ),
    835208,
)  # fmt: skip


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scene=dense_scenes(max_robots=9, spread=0.8), slots=st.sampled_from([2, 3]))
@example(scene=_VERTEX_SCENE, slots=2)
def test_speed_slots_give_the_whole_polygons_answer(scene, slots):
    """Centralized 16-gon with a few face pairs per robot as rows: nominal commands turn to a
    new random direction every step, so the slots (chosen from the last command) often miss
    the face that binds; the answer still agrees with cvxpy's whole polygon at every step."""
    positions, seed = scene
    rng = np.random.default_rng(seed)
    n = len(positions)
    config = dataclasses.replace(
        CONFIG, eps_abs=1e-7, eps_rel=1e-7, speed_set="polygon", speed_slots=slots
    )
    safety = SafetyFilter(n, config)
    reference = cvxpy_reference(n, config)
    for _ in range(6):
        u_nom = rng.uniform(-2 * config.v_max, 2 * config.v_max, (n, 2))
        result = safety.solve(positions, u_nom)
        assert result.status in ("solved", "unconstrained")
        np.testing.assert_allclose(result.u, reference.filter(positions, u_nom), atol=1e-3)
        positions = positions + result.u * config.dt


def test_a_solution_across_a_face_outside_the_slots_is_solved_again():
    """Two robots that drove along x now head along y while closing in along x: their slots
    hold the faces near x, the barrier's answer leaves the polygon along y, and the repeat
    solve puts it on the polygon, where the filter with every face pair as a row puts it."""
    config = dataclasses.replace(CONFIG, speed_set="polygon", eps_abs=1e-7, eps_rel=1e-7)
    whole = dataclasses.replace(config, speed_slots=None)
    positions = np.array([[0.0, 0.0], [0.25, 0.0]])
    along_x = np.array([[1.0, 0.0], [1.0, 0.0]])
    closing = np.array([[1.0, 2.0], [-1.0, 2.0]])
    slotted, everything = SafetyFilter(2, config), SafetyFilter(2, whole)
    for safety in (slotted, everything):
        safety.solve(positions * 20.0, along_x)
    result = slotted.solve(positions, closing)
    assert result.status == "solved" and result.n_resolves >= 1
    assert everything.solve(positions, closing).n_resolves == 0
    np.testing.assert_allclose(result.u, everything.last_result.u, atol=1e-5)
    reference = cvxpy_reference(2, config).filter(positions, closing)
    np.testing.assert_allclose(result.u, reference, atol=1e-4)


def test_reference_agrees_along_a_trajectory_with_rebuilds():
    """Warm starts and neighbour-list rebuilds do not change the solution."""
    n = 8
    rng = np.random.default_rng(3)
    positions = np.stack([np.linspace(-1.5, 1.5, n), rng.uniform(-0.05, 0.05, n)], axis=1)
    config = dataclasses.replace(CONFIG, eps_abs=1e-7, eps_rel=1e-7, skin=0.05)
    safety = SafetyFilter(n, config)
    reference = cvxpy_reference(n, config)
    for _ in range(40):
        u_nom = -positions + rng.normal(0, 0.1, (n, 2))
        u = safety.filter(positions, u_nom)
        np.testing.assert_allclose(u, reference.filter(positions, u_nom), atol=1e-3)
        positions = positions + u * config.dt
    assert safety.n_rebuilds >= 2


def test_rebuild_is_warm_started_from_the_last_solution():
    """A neighbour-list rebuild keeps the last primal and duals: fewer iterations, same answer."""
    config = dataclasses.replace(CONFIG, skin=0.01, eps_abs=1e-7, eps_rel=1e-7)
    # A jammed cluster (many active rows) plus a far pair that comes into range next step.
    cluster = np.array(
        [[0, 0], [0.21, 0], [0.105, 0.19], [-0.105, 0.19], [-0.21, 0], [0.105, -0.19]]
    )
    u_cluster = -0.5 * cluster / np.maximum(np.linalg.norm(cluster, axis=1, keepdims=True), 1e-9)
    u_cluster[0] = [0.5, 0.5]
    u_nom = np.vstack([u_cluster, [[0.5, 0.0], [-0.5, 0.0]]])
    before = np.vstack([cluster, [[3.0, 0.0], [3.5, 0.0]]])
    after = np.vstack([cluster + 0.001, [[3.0, 0.0], [3.3, 0.0]]])
    safety = SafetyFilter(8, config)
    assert safety.solve(before, u_nom).status == "solved"
    carried = safety.solve(after, u_nom)
    cold = SafetyFilter(8, config).solve(after, u_nom)
    assert carried.rebuilt and carried.status == cold.status == "solved"
    assert carried.iterations < cold.iterations
    np.testing.assert_allclose(carried.u, cold.u, atol=1e-5)


def test_wall_rows_join_the_pattern_when_walls_first_appear():
    config = dataclasses.replace(CONFIG, eps_abs=1e-7, eps_rel=1e-7)
    positions = np.array([[0.0, 0.0], [0.25, 0.0], [0.6, 0.3]])
    u_nom = np.array([[0.5, 0.0], [-0.5, 0.0], [0.5, 0.2]])
    safety = SafetyFilter(3, config)
    assert safety.solve(positions, u_nom).status == "solved"
    pair_rows = safety._qp.n_rows - 2 * 3
    walls = np.array([[[0.75, -1.0], [0.75, 1.0]]])
    result = safety.solve(positions, u_nom, walls)
    assert result.rebuilt and result.status == "solved"
    assert safety._qp.n_rows - 2 * 3 - pair_rows == 3 * config.max_walls
    reference = cvxpy_reference(3, config)
    np.testing.assert_allclose(result.u, reference.filter(positions, u_nom, walls), atol=1e-3)
    # the slots stay: dropping the walls again is no rebuild
    assert not safety.solve(positions, u_nom).rebuilt


def test_public_osqp_wrapper_path_gives_the_same_answer():
    positions = np.array([[0.0, 0.0], [0.25, 0.0], [0.1, 0.22]])
    u_nom = np.array([[0.5, 0.0], [-0.5, 0.0], [0.0, -0.5]])
    config = dataclasses.replace(CONFIG, eps_abs=1e-7, eps_rel=1e-7)
    fast = SafetyFilter(3, config)
    slow = SafetyFilter(3, config)
    slow.solve(positions, u_nom)
    slow._qp.use_public_api()
    assert fast._qp is None or fast._qp.fast_path
    np.testing.assert_allclose(
        fast.filter(positions, u_nom), slow.filter(positions, u_nom), atol=1e-5
    )


@settings(max_examples=60, deadline=None)
@given(
    n_rows=st.integers(0, 7),
    seed=st.integers(0, 2**31 - 1),
    scale=st.sampled_from([1e-3, 1.0, 1e3]),
)
def test_exact_planar_projection_agrees_with_clarabel(n_rows, seed, scale):
    """The decentralized mode's exact 2-variable solver, against an interior-point solver."""
    import cvxpy as cp

    rng = np.random.default_rng(seed)
    normals = scale * rng.normal(size=(1, n_rows, 2))
    bounds = scale * rng.normal(size=(1, n_rows))
    used = rng.random((1, n_rows)) < 0.8
    target = rng.normal(size=(1, 2)) * 2
    u, feasible = project_onto_halfplanes(target, normals, bounds, used)
    x = cp.Variable(2)
    rows = [normals[0][used[0]] @ x <= bounds[0][used[0]]] if used.any() else []
    problem = cp.Problem(cp.Minimize(cp.sum_squares(x - target[0])), rows)
    problem.solve(solver="CLARABEL")
    if problem.status == cp.OPTIMAL:
        assert feasible[0]
        np.testing.assert_allclose(u[0], x.value, atol=1e-5)
    elif problem.status == cp.INFEASIBLE:
        assert not feasible[0] and np.all(u == 0.0)


@settings(max_examples=50, deadline=None)
@given(
    st.lists(st.tuples(st.floats(-3, 3), st.floats(-3, 3)), min_size=1, max_size=6),
    st.floats(0.01, 2.0),
    st.sampled_from([4, 8, 16, 32]),
)
def test_polygon_projection_is_the_closest_point_of_the_polygon(points, v_max, sides):
    """The unconstrained path's projection: inside the disc of radius v_max, and no vertex
    of the polygon lies on the far side of the normal through it (the variational
    inequality of a projection onto a convex polygon); points inside stay."""
    u = np.array(points)
    config = dataclasses.replace(CONFIG, v_max=v_max, speed_set="polygon", speed_sides=sides)
    apart = np.stack([np.arange(len(u)) * 1e3, np.zeros(len(u))], axis=1)
    projected = SafetyFilter(len(u), config).solve(apart, u).u
    assert np.linalg.norm(projected, axis=1).max() <= v_max * (1 + 1e-9)
    angles = np.pi / sides + 2 * np.pi * np.arange(sides) / sides
    vertices = v_max * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    for w, p in zip(u, projected, strict=True):
        assert ((vertices - p) @ (w - p) <= 1e-9 * max(1.0, np.abs(w).max())).all()
        if np.linalg.norm(w) <= v_max * np.cos(np.pi / sides):
            np.testing.assert_array_equal(p, w)


def _polygon_as_rows(targets, normals, bounds, valid, sides, apothem):
    """The reference for the polygon solver: its faces appended as rows of the enumeration."""
    n = len(targets)
    faces = np.broadcast_to(polygon_normals(sides), (n, sides, 2))
    return project_onto_halfplanes(
        targets,
        np.concatenate([normals, faces], axis=1),
        np.concatenate([bounds, np.full((n, sides), apothem)], axis=1),
        np.concatenate([valid, np.ones((n, sides), dtype=bool)], axis=1),
    )


@settings(max_examples=60, deadline=None)
@given(
    n_rows=st.integers(0, 8),
    seed=st.integers(0, 2**31 - 1),
    sides=st.sampled_from([4, 8, 16, 32]),
    scale=st.sampled_from([1e-3, 1.0, 1e3]),
    reach=st.sampled_from([0.1, 1.0, 1e3]),
)
def test_polygon_solver_agrees_with_its_faces_as_rows(n_rows, seed, sides, scale, reach):
    """The polygon solver against the full enumeration with the polygon's faces as rows: the
    same optimum and the same verdict, 32 robots per example. Rows are random, or copies of
    a face (as a wall along it gives), some on the face itself; targets reach far outside the
    polygon; about a third of the robots are infeasible."""
    rng = np.random.default_rng(seed)
    n = 32
    apothem = rng.uniform(0.1, 2.0)
    normals = scale * rng.normal(size=(n, n_rows, 2))
    bounds = scale * apothem * rng.normal(0.3, 1.0, (n, n_rows))
    copies = rng.random((n, n_rows)) < 0.2
    face = polygon_normals(sides)[rng.integers(0, sides, (n, n_rows))]
    normals = np.where(copies[..., None], scale * face, normals)
    bounds = np.where(copies & (rng.random((n, n_rows)) < 0.5), scale * apothem, bounds)
    valid = rng.random((n, n_rows)) < 0.8
    targets = reach * rng.normal(size=(n, 2))
    u, feasible = project_onto_halfplanes_in_polygon(
        targets, normals, bounds, valid, sides, apothem
    )
    expected_u, expected_feasible = _polygon_as_rows(
        targets, normals, bounds, valid, sides, apothem
    )
    np.testing.assert_array_equal(feasible, expected_feasible)
    np.testing.assert_allclose(u, expected_u, rtol=0, atol=1e-7)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    scene=dense_scenes(),
    kind=st.sampled_from(["center", "swap", "wall", "random"]),
    with_walls=st.booleans(),
    with_discs=st.booleans(),
    sides=st.sampled_from([4, 8, 16, 32]),
)
def test_decentralized_polygon_filter_agrees_with_the_faces_as_rows(
    scene, kind, with_walls, with_discs, sides
):
    """Along a dense trajectory the decentralized filter's polygon solver gives the commands,
    statuses and stops of the enumeration with the faces as rows (patched in)."""
    positions, seed = scene
    rng = np.random.default_rng(seed)
    n = len(positions)
    walls = _box_walls(ARENA) if with_walls else None
    keep_out = _discs_near(positions, rng, 3) if with_discs else None
    config = dataclasses.replace(
        CONFIG, mode="decentralized", speed_set="polygon", speed_sides=sides
    )
    fast, reference = SafetyFilter(n, config), SafetyFilter(n, config)
    for step in range(30):
        u_nom = _adversarial_command(kind, positions, rng, step)
        result = fast.solve(positions, u_nom, walls, keep_out)
        with pytest.MonkeyPatch.context() as patch:
            patch.setattr(safety_module, "project_onto_halfplanes_in_polygon", _polygon_as_rows)
            expected = reference.solve(positions, u_nom, walls, keep_out)
        assert result.status == expected.status, step
        np.testing.assert_array_equal(result.stopped, expected.stopped)
        np.testing.assert_allclose(result.u, expected.u, rtol=0, atol=1e-7)
        positions = positions + result.u * config.dt


@pytest.mark.parametrize("speed", SPEED_SETS)
def test_filtered_commands_are_ones_a_real_team_carries_out(speed):
    """Twelve robots of a pymunk scenario crowding a moving point: the robots scale a
    command faster than max_speed down, so only commands within that speed are the ones
    the filter certified. The polygon's always are (and nobody touches); the box's corners
    are not (the robots touched so in team rollouts at 6-12 robots)."""
    from teamdfa.envs import make_scenario
    from teamdfa.policies.rollout import safety_config_for

    env = make_scenario("retrieve_flag", n_envs=1, seed=2, n_robots=12, max_steps=400)
    config = dataclasses.replace(safety_config_for(env), speed_set=speed)
    safety = SafetyFilter(12, config)
    touching = too_fast = 0
    for step in range(150):
        centre = np.array([2.2, 2.0]) + 0.4 * np.array([np.cos(step / 10), np.sin(step / 10)])
        direction = centre - env.pos[0]
        u_nom = config.v_max * direction / np.linalg.norm(direction, axis=1, keepdims=True)
        predicted = env.pos[0] + env.vel[0] * env.config.dt  # the command acts a step later
        u = safety.filter(predicted, u_nom, np.concatenate([env.walls, env.gates]))
        too_fast += int((np.linalg.norm(u, axis=1) > config.v_max * (1 + 1e-12)).sum())
        env.step((u / env.config.max_speed)[None], autoreset=False)
        gap = np.linalg.norm(env.pos[0][:, None] - env.pos[0][None], axis=-1)
        touching += int(
            ((gap < 2 * env.config.robot_radius - 1e-3) & ~np.eye(12, dtype=bool)).sum()
        )
    if speed == "polygon":
        assert too_fast == 0 and touching == 0
    else:
        assert too_fast > 0


# ---------------------------------------------------------------------- fallbacks
@pytest.mark.parametrize("mode", MODES)
def test_squeezed_overlapping_robots_fall_back_to_a_stop(mode):
    # Two overlapping robots in a corridor narrower than their diameter: no command separates
    # them, so the QP is infeasible.
    positions = np.array([[0.0, 0.0], [0.0, 0.05]])
    walls = np.array([[[-1.0, -0.1], [1.0, -0.1]], [[-1.0, 0.15], [1.0, 0.15]]])
    config = dataclasses.replace(CONFIG, mode=mode, wall_distance=0.05)
    result = SafetyFilter(2, config).solve(positions, np.ones((2, 2)), walls)
    assert isinstance(result, SafetyResult)
    assert result.status.startswith("fallback") and result.fell_back
    assert result.stopped.all()
    np.testing.assert_array_equal(result.u, 0.0)


@pytest.mark.parametrize("mode", MODES)
def test_coincident_robots_fall_back(mode):
    positions = np.array([[0.0, 0.0], [0.0, 0.0], [2.0, 0.0]])
    result = SafetyFilter(3, dataclasses.replace(CONFIG, mode=mode)).solve(
        positions, np.ones((3, 2)) * 0.1
    )
    assert result.status == "fallback_infeasible", result.solver_status
    np.testing.assert_array_equal(result.u, 0.0)


@pytest.mark.parametrize("mode", MODES)
def test_stop_component_keeps_robots_that_are_not_involved(mode):
    positions = np.array([[0.0, 0.0], [0.0, 0.0], [3.0, 0.0], [3.3, 0.0]])
    u_nom = np.array([[0.1, 0.0], [0.1, 0.0], [0.0, 0.2], [-0.2, 0.0]])
    config = dataclasses.replace(CONFIG, fallback="stop_component", mode=mode)
    result = SafetyFilter(4, config).solve(positions, u_nom)
    assert result.status == "fallback_infeasible"
    np.testing.assert_array_equal(result.stopped, [True, True, False, False])
    np.testing.assert_array_equal(result.u[:2], 0.0)
    # the other pair still gets a safe, filtered command
    after = positions[2:] + result.u[2:] * config.dt
    assert np.linalg.norm(after[0] - after[1]) >= config.safe_distance


def test_iteration_limit_is_a_solver_fallback_not_an_exception():
    positions = np.array([[0.0, 0.0], [0.21, 0.0], [0.1, 0.19]])
    config = dataclasses.replace(CONFIG, max_iter=1, check_termination=1)
    result = SafetyFilter(3, config).solve(positions, np.array([[1.0, 0], [-1, 0], [0, -1]]))
    assert result.status == "fallback_solver" and result.solver_status != "solved"
    np.testing.assert_array_equal(result.u, 0.0)


def test_unsafe_solution_is_caught_by_the_next_step_check():
    # A neighbour radius that drops a fast pair is rejected by the config ...
    with pytest.raises(SafetyError, match="neighbor_radius"):
        dataclasses.replace(CONFIG, neighbor_radius=0.25)
    # ... and with no margin and a loose tolerance the post-solve check is the last guard:
    # whatever the solver returns, the step never brings a pair below the safe distance.
    config = dataclasses.replace(CONFIG, margin=0.0, eps_abs=1e-2, eps_rel=1e-2)
    safety = SafetyFilter(2, config)
    positions = np.array([[0.0, 0.0], [0.2 + 1e-7, 0.0]])
    for _ in range(20):
        result = safety.solve(positions, np.array([[0.5, 0.0], [-0.5, 0.0]]))
        assert result.status in ("solved", "fallback_unsafe")
        positions = positions + result.u * config.dt
        assert np.linalg.norm(positions[0] - positions[1]) >= 0.2 - 1e-9


def test_walls_stop_a_robot_at_the_wall_distance():
    walls = np.array([[[1.0, -1.0], [1.0, 1.0]]])
    safety = SafetyFilter(1, CONFIG)
    position = np.array([[0.0, 0.0]])
    for _ in range(100):
        position = position + safety.filter(position, np.array([[0.5, 0.0]]), walls) * CONFIG.dt
    assert RADIUS <= 1.0 - position[0, 0] < RADIUS + 0.01


# ---------------------------------------------------------------------- input errors
@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("gamma", 30.0, "gamma \\* dt"),
        ("safe_distance", -1.0, "safe_distance"),
        ("mode", "swarm", "mode"),
        ("fallback", "explode", "fallback"),
        ("max_neighbors", 0, "max_neighbors"),
        ("v_max", float("inf"), "v_max"),
        ("speed_set", "disc", "speed_set"),
        ("speed_slots", 1, "speed_slots must be None or an int >= 2"),
    ],
)
def test_bad_config_names_the_field(field, value, match):
    with pytest.raises(SafetyError, match=match):
        dataclasses.replace(CONFIG, **{field: value})
    with pytest.raises(SafetyError, match="speed_set='polygon' needs a finite v_max"):
        SafetyConfig(v_max=None, speed_set="polygon")
    with pytest.raises(SafetyError, match="speed_sides must be an even int >= 4"):
        SafetyConfig(speed_set="polygon", speed_sides=7)


def test_bad_input_names_the_problem():
    safety = SafetyFilter(2, CONFIG)
    good = np.zeros((2, 2))
    with pytest.raises(SafetyError, match=r"positions must have shape \(2, 2\)"):
        safety.solve(np.zeros((3, 2)), good)
    with pytest.raises(SafetyError, match=r"u_nom\[1\] is not finite"):
        safety.solve(good, np.array([[0.0, 0.0], [np.nan, 0.0]]))
    with pytest.raises(SafetyError, match="walls must have shape"):
        safety.solve(good, good, walls=np.zeros((2, 3)))
    with pytest.raises(SafetyError, match="n_robots"):
        SafetyFilter(0, CONFIG)


def test_config_is_frozen_and_json_friendly():
    import json

    config = SafetyConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.gamma = 1.0  # type: ignore[misc]
    assert SafetyConfig(**json.loads(json.dumps(dataclasses.asdict(config)))) == config


# ---------------------------------------------------------------------- keep-out discs
def _disc_gaps(positions: np.ndarray, keep_out: np.ndarray) -> np.ndarray:
    """``(n, K)`` distance from each robot to the rim of each of its discs (+inf: unused row)."""
    distance = np.linalg.norm(positions[:, None, :] - keep_out[..., :2], axis=2)
    used = np.nan_to_num(keep_out[..., 2], nan=0.0) > 0
    return np.where(used, distance - keep_out[..., 2], np.inf)


def _discs_near(positions: np.ndarray, rng: np.random.Generator, k: int) -> np.ndarray:
    """``k`` discs per robot, each just outside it (gap 0 to 0.2), padded rows mixed in."""
    n = len(positions)
    angle = rng.uniform(0, 2 * np.pi, (n, k))
    radius = rng.uniform(0.05, 0.4, (n, k))
    reach = radius + rng.uniform(0.0, 0.2, (n, k))
    centres = positions[:, None, :] + reach[..., None] * np.stack(
        [np.cos(angle), np.sin(angle)], axis=2
    )
    padding = rng.random((n, k)) < 0.2
    radius = np.where(padding, rng.choice([0.0, -1.0, np.nan], (n, k)), radius)
    return np.concatenate([centres, radius[..., None]], axis=2)


@settings(max_examples=16, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    scene=dense_scenes(min_robots=1, max_robots=6),
    n_discs=st.integers(1, 6),
    mode=st.sampled_from(MODES),
    fallback=st.sampled_from(["stop_all", "stop_component"]),
)
def test_no_robot_ever_enters_its_keep_out_discs(scene, n_discs, mode, fallback):
    positions, seed = scene
    rng = np.random.default_rng(seed)
    n = len(positions)
    keep_out = _discs_near(positions, rng, n_discs)
    # A disc of robot 0 that robot 1 starts outside of too, shared by both.
    if n > 1 and _disc_gaps(positions[1:2], keep_out[:1, :1])[0, 0] > 0:
        keep_out = np.concatenate([keep_out, keep_out[:1, :1].repeat(n, axis=0)], axis=1)
        keep_out[2:, -1, 2] = np.nan
    assert (_disc_gaps(positions, keep_out) >= 0).all()
    config = dataclasses.replace(CONFIG, mode=mode, fallback=fallback)
    safety = SafetyFilter(n, config)
    # Every robot heads for the centre of one of its discs (at twice the speed limit).
    targets = keep_out[np.arange(n), rng.integers(0, keep_out.shape[1], n), :2]
    for step in range(40):
        u_nom = 2 * config.v_max * (targets - positions + rng.normal(0, 0.1, (n, 2)))
        # K changes from call to call: extra padding rows on every other step.
        padded = np.concatenate([keep_out, np.zeros((n, step % 2, 3))], axis=1)
        result = safety.solve(positions, u_nom, keep_out=padded)
        positions = positions + result.u * config.dt
        assert _disc_gaps(positions, keep_out).min() >= -1e-6, (step, result.status)
        assert _min_pair_distance(positions) >= 2 * RADIUS - 1e-6, (step, result.status)


@settings(max_examples=20, deadline=None)
@given(n=st.integers(1, 8), seed=st.integers(0, 2**31 - 1), mode=st.sampled_from(MODES))
def test_nominal_command_that_respects_the_discs_is_returned_unchanged(n, seed, mode):
    rng = np.random.default_rng(seed)
    positions = np.stack([np.arange(n) * 3.0, rng.uniform(-1, 1, n)], axis=1)
    heading = rng.uniform(0, 2 * np.pi, n)
    direction = np.stack([np.cos(heading), np.sin(heading)], axis=1)
    radius = rng.uniform(0.1, 0.4, n)
    # A bindable disc right behind each robot (it drives within 60 degrees of straight away
    # from it), and a far one ahead.
    behind = positions - (radius + 0.05)[:, None] * direction
    ahead = positions + (radius + 1.0)[:, None] * direction
    keep_out = np.stack(
        [np.column_stack([behind, radius]), np.column_stack([ahead, radius])], axis=1
    )
    turn = heading + rng.uniform(-np.pi / 3, np.pi / 3, n)
    u_nom = (
        rng.uniform(0.05, 1.0, (n, 1))
        * CONFIG.v_max
        * np.column_stack([np.cos(turn), np.sin(turn)])
    )
    safety = SafetyFilter(n, dataclasses.replace(CONFIG, mode=mode))
    result = safety.solve(positions, u_nom, keep_out=keep_out)
    np.testing.assert_array_equal(result.u, u_nom)
    assert result.status == "unconstrained" and not result.fell_back
    assert result.n_constraints >= n  # the discs behind can bind: their rows were checked


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    scene=dense_scenes(max_robots=7, spread=0.8),
    n_discs=st.integers(1, 4),
    mode=st.sampled_from(MODES),
    with_walls=st.booleans(),
)
def test_osqp_agrees_with_cvxpy_reference_with_keep_out_discs(scene, n_discs, mode, with_walls):
    positions, seed = scene
    rng = np.random.default_rng(seed)
    n = len(positions)
    config = dataclasses.replace(
        CONFIG, mode=mode, eps_abs=1e-7, eps_rel=1e-7, max_neighbors=11, max_keep_out=n_discs
    )
    walls = _box_walls(0.9) if with_walls else None
    keep_out = _discs_near(positions, rng, n_discs)
    # Straight at the first disc, so its row binds whenever it is a used one.
    u_nom = 2 * config.v_max * (keep_out[:, 0, :2] - positions) + rng.normal(0, 0.2, (n, 2))
    result = SafetyFilter(n, config).solve(positions, u_nom, walls, keep_out)
    reference = cvxpy_reference(n, config)
    expected = reference.filter(positions, u_nom, walls, keep_out)
    assert reference.status == "optimal"
    assert result.status in ("solved", "unconstrained") and result.n_dropped == 0
    np.testing.assert_allclose(result.u, expected, atol=1e-3)


def test_disc_rows_join_the_pattern_once_and_agree_with_cvxpy_along_a_trajectory():
    """Discs join with one rebuild, K may change, walls join later; the answer stays exact."""
    config = dataclasses.replace(CONFIG, eps_abs=1e-7, eps_rel=1e-7)
    positions = np.array([[0.0, 0.0], [0.25, 0.0], [-0.6, 0.3]])
    u_nom = np.array([[0.5, 0.1], [-0.5, 0.0], [0.5, 0.2]])
    discs = np.array([[[0.5, 0.05, 0.2]], [[0.0, -0.4, 0.25]], [[-0.2, 0.5, 0.15]]])
    walls = np.array([[[-2.0, 0.45], [2.0, 0.45]]])
    safety = SafetyFilter(3, config)
    reference = cvxpy_reference(3, config)
    assert safety.solve(positions, u_nom).status == "solved"
    base_rows = safety._qp.n_rows
    calls = [
        (None, discs, True),  # discs first appear: their slots join
        (None, np.concatenate([discs, np.full((3, 2, 3), np.nan)], axis=1), False),
        (None, None, False),  # slots stay without discs
        (walls, discs, True),  # walls join after the discs
        (walls, discs * [1, 1, 0], False),  # all rows padding: no discs
    ]
    for walls_now, keep_out, rebuilt in calls:
        result = safety.solve(positions, u_nom, walls_now, keep_out)
        assert result.rebuilt == rebuilt and result.status == "solved"
        expected = reference.filter(positions, u_nom, walls_now, keep_out)
        np.testing.assert_allclose(result.u, expected, atol=1e-3)
    assert safety._qp.n_rows - base_rows == 3 * (config.max_keep_out + config.max_walls)
    for _ in range(30):
        u = safety.filter(positions, u_nom, walls, discs)
        np.testing.assert_allclose(u, reference.filter(positions, u_nom, walls, discs), atol=1e-3)
        positions = positions + u * config.dt
    assert (_disc_gaps(positions, discs) >= 0).all()
    assert _disc_gaps(positions, discs)[0, 0] < 0.01  # robot 0 pressed against its disc


@pytest.mark.parametrize("mode", MODES)
def test_disc_of_one_robot_does_not_constrain_another(mode):
    # Robot 0 drives at a disc and stops at its rim; robot 1 drives straight through it.
    config = dataclasses.replace(CONFIG, mode=mode, eps_abs=1e-7, eps_rel=1e-7)
    disc = [1.5, 1.0, 0.5]
    keep_out = np.array([[disc], [[0.0, 0.0, np.nan]]])
    positions = np.array([[0.0, 1.0], [1.5, -0.5]])
    u_nom = np.array([[0.5, 0.0], [0.0, 0.5]])
    safety = SafetyFilter(2, config)
    closest = np.inf
    for _ in range(120):
        result = safety.solve(positions, u_nom, keep_out=keep_out)
        assert not result.fell_back
        np.testing.assert_allclose(result.u[1], u_nom[1], atol=1e-5)
        positions = positions + result.u * config.dt
        closest = min(closest, float(np.linalg.norm(positions[1] - disc[:2])))
    assert closest < 0.05 and positions[1, 1] > 2.0  # robot 1 crossed the disc's centre
    gap = np.linalg.norm(positions[0] - disc[:2]) - disc[2]
    assert 0 <= gap < 0.01  # robot 0 stopped at the rim


@pytest.mark.parametrize(
    ("keep_out", "match"),
    [
        (np.zeros((2, 3)), r"keep_out must have shape \(2, K, 3\)"),
        (np.zeros((3, 1, 3)), r"keep_out must have shape \(2, K, 3\).*\(3, 1, 3\)"),
        (np.zeros((2, 1, 2)), r"keep_out must have shape \(2, K, 3\)"),
        ([[[np.nan, 0.0, 0.3]], [[0.0, 0.0, 0.0]]], r"keep_out\[0, 0\].*non-finite"),
        ([[[0.0, 0.0, 0.0]], [[1.0, np.inf, 0.3]]], r"keep_out\[1, 0\].*non-finite"),
        ([[[0.0, 0.0, np.inf]], [[0.0, 0.0, 0.0]]], r"keep_out\[0, 0\].*non-finite"),
        ([[[0.0, 0.0, 0.3]], [[0.0, 0.0]]], "keep_out must be a float array"),
    ],
)
def test_malformed_keep_out_names_keep_out(keep_out, match):
    safety = SafetyFilter(2, CONFIG)
    with pytest.raises(SafetyError, match=match) as caught:
        safety.solve(np.zeros((2, 2)), np.zeros((2, 2)), keep_out=keep_out)
    assert "\n" not in str(caught.value)


def test_padding_rows_may_have_any_centre():
    keep_out = np.array([[[np.nan, np.inf, 0.0], [np.nan, np.nan, np.nan], [5.0, 5.0, -1.0]]])
    result = SafetyFilter(1, CONFIG).solve(np.zeros((1, 2)), np.ones((1, 2)), keep_out=keep_out)
    assert result.status == "unconstrained" and result.n_constraints == 0


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("fallback", ["stop_all", "stop_component"])
def test_robot_inside_a_disc_may_leave_but_not_approach_its_centre(mode, fallback):
    """Inside a disc the row is ``-2 (p - c) . u <= 0``: always feasible, no stop; a command
    straight at the centre loses its inward part, one leading out passes unchanged."""
    config = dataclasses.replace(CONFIG, mode=mode, fallback=fallback)
    positions = np.array([[0.0, 0.0], [2.0, 0.0]])
    for centre in ([0.29, 0.0], [0.1, 0.0], [0.1, 0.05]):
        disc = np.array([[[*centre, 0.3]], [[0.0, 0.0, 0.0]]])
        inward = np.array([[0.5, 0.0], [0.0, 0.5]])  # robot 0 drives at the centre
        result = SafetyFilter(2, config).solve(positions, inward, keep_out=disc)
        assert result.status == "solved" and not result.stopped.any()
        after = positions + result.u * config.dt
        assert _disc_gaps(after, disc)[0, 0] >= _disc_gaps(positions, disc)[0, 0] - 1e-5
        np.testing.assert_allclose(result.u[1], inward[1], atol=1e-4)
        outward = np.array([[-0.5, 0.0], [0.0, 0.5]])
        result = SafetyFilter(2, config).solve(positions, outward, keep_out=disc)
        np.testing.assert_allclose(result.u, outward, atol=1e-4)
    # On the centre itself every direction leads out.
    disc = np.array([[[0.0, 0.0, 0.3]], [[0.0, 0.0, 0.0]]])
    result = SafetyFilter(2, config).solve(
        positions, np.array([[0.5, 0.0], [0.0, 0.5]]), keep_out=disc
    )
    assert result.status in ("solved", "unconstrained") and not result.stopped.any()


@pytest.mark.parametrize("mode", MODES)
def test_next_step_check_catches_a_disc_the_slots_left_out(mode):
    # No disc slots (max_keep_out=0): only the post-solve check sees the disc.
    config = dataclasses.replace(CONFIG, mode=mode, max_keep_out=0, fallback="stop_component")
    positions = np.array([[0.0, 0.0], [0.0, 3.0]])
    u_nom = np.array([[0.5, 0.0], [0.5, 0.0]])
    keep_out = np.array([[[0.32, 0.0, 0.3]], [[0.0, 0.0, 0.0]]])
    result = SafetyFilter(2, config).solve(positions, u_nom, keep_out=keep_out)
    assert result.status == "fallback_unsafe"
    np.testing.assert_array_equal(result.u, 0.0)  # no QP rows at all: everyone stops
    # With a pair row in play the stop is per component: robot 1 and its partner keep going.
    positions = np.array([[0.0, 0.0], [0.0, 3.0], [0.0, 3.25]])
    u_nom = np.array([[0.5, 0.0], [0.5, 0.0], [0.5, 0.0]])
    keep_out = np.concatenate([keep_out, np.zeros((1, 1, 3))])
    result = SafetyFilter(3, config).solve(positions, u_nom, keep_out=keep_out)
    assert result.status == "fallback_unsafe"
    np.testing.assert_array_equal(result.stopped, [True, False, False])
    np.testing.assert_allclose(result.u[1:], u_nom[1:], atol=1e-4)


# ---------------------------------------------------------------------- right of way
@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    scene=dense_scenes(),
    kind=st.sampled_from(["center", "swap", "random"]),
    mode=st.sampled_from(MODES),
)
def test_no_collision_ever_with_changing_weights(scene, kind, mode):
    """Weights that change every few steps (the Hessian updated in place) keep every gap."""
    positions, seed = scene
    rng = np.random.default_rng(seed)
    n = len(positions)
    walls = _box_walls(ARENA)
    config = dataclasses.replace(CONFIG, mode=mode, speed_set="polygon")
    safety = SafetyFilter(n, config)
    for step in range(50):
        weights = _weights(seed + step // 7, n, equal=step % 21 >= 14)
        u_nom = _adversarial_command(kind, positions, rng, step)
        result = safety.solve(positions, u_nom, walls, weights=weights)
        positions = positions + result.u * config.dt
        assert _min_pair_distance(positions) >= 2 * RADIUS - 1e-6, (step, result.status)
        _, wall2 = segment_geometry(positions, walls)
        assert np.sqrt(wall2.min()) >= RADIUS - 1e-6, (step, result.status)


@pytest.mark.parametrize("mode", MODES)
def test_the_heavier_robot_keeps_more_of_its_command(mode):
    """A robot driving at a standing one: with the right of way it is slowed far less."""
    positions = np.array([[0.0, 0.0], [0.22, 0.0]])
    u_nom = np.array([[0.5, 0.0], [0.0, 0.0]])
    config = dataclasses.replace(CONFIG, mode=mode, eps_abs=1e-8, eps_rel=1e-8)
    plain = SafetyFilter(2, config).filter(positions, u_nom)
    heavy = SafetyFilter(2, config).filter(positions, u_nom, weights=np.array([100.0, 1.0]))
    assert heavy[0, 0] > plain[0, 0] + 0.05  # it keeps more of its speed
    if mode == "centralized":  # the light robot moves out of the way
        assert heavy[1, 0] > 0.1 and heavy[0, 0] > 0.45
    else:  # it only keeps the larger share: the light one need not leave
        np.testing.assert_allclose(heavy[1], 0.0, atol=1e-9)
    light = SafetyFilter(2, config).filter(positions, u_nom, weights=np.array([1.0, 100.0]))
    assert light[0, 0] < plain[0, 0] - 0.05  # without the right of way it gives way


def test_public_osqp_wrapper_path_updates_the_weights_too():
    positions = np.array([[0.0, 0.0], [0.25, 0.0], [0.1, 0.22]])
    u_nom = np.array([[0.5, 0.0], [-0.5, 0.0], [0.0, -0.5]])
    config = dataclasses.replace(CONFIG, eps_abs=1e-7, eps_rel=1e-7)
    fast, slow = SafetyFilter(3, config), SafetyFilter(3, config)
    slow.solve(positions, u_nom)
    slow._qp.use_public_api()
    for weights in (np.array([20.0, 1.0, 1.0]), None, np.array([1.0, 1.0, 50.0])):
        np.testing.assert_allclose(
            fast.filter(positions, u_nom, weights=weights),
            slow.filter(positions, u_nom, weights=weights),
            atol=1e-5,
        )


@pytest.mark.parametrize(
    "weights, match",
    [
        (np.ones(3), r"weights must have shape \(2,\)"),
        (np.array([1.0, 0.0]), r"weights\[1\] must be positive and finite"),
        (np.array([np.nan, 1.0]), r"weights\[0\] must be positive and finite"),
        (np.array([1.0, -np.inf]), r"weights\[1\] must be positive and finite"),
    ],
)
def test_bad_weights_name_the_problem(weights, match):
    with pytest.raises(SafetyError, match=match):
        SafetyFilter(2, CONFIG).solve(
            np.array([[0.0, 0.0], [0.3, 0.0]]), np.zeros((2, 2)), weights=weights
        )
