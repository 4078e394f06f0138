"""Tests of the teamdfa.envs scenarios: API, determinism, physics, events, rewards, rendering."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from pettingzoo.test import parallel_api_test, parallel_seed_test
from teamdfa.envs import (
    SCENARIOS,
    EnvConfigError,
    RenderError,
    make,
    make_batched,
    make_config,
    make_scenario,
    record_episode,
    save_episode,
)
from teamdfa.envs.render import ffmpeg_available
from teamdfa.envs.retrieve_flag import FLAG_AT_HOME, FLAG_CARRIED, FLAG_DELIVERED
from teamdfa.envs.search_rescue import (
    AVOID_MARGIN,
    TARGET_FOUND,
    TARGET_HIDDEN,
    TARGET_LIFTED,
    TARGET_RESCUED,
)

EVENT_NAMES = {
    "multi_room": ("Yellow switch", "Orange switch", "Violet switch", "Goal", "No event"),
    "retrieve_flag": ("Red", "Green", "Blue", "Purple", "Switch", "Flag lost", "Goal", "No event"),
    "search_rescue": (
        "Target 1 found",
        "Target 2 found",
        "Target 1 lifted",
        "Target 2 lifted",
        "Target 1 rescued",
        "Target 2 rescued",
        "No event",
    ),
}


def _random_rollout(env, seed: int, steps: int):
    """Seeded random actions through the PettingZoo API; returns every output."""
    rng = np.random.default_rng(seed)
    observations, infos = env.reset(seed=seed)
    trace = [observations, infos]
    for _ in range(steps):
        if not env.agents:
            break
        actions = {a: rng.uniform(-1, 1, 2).astype(np.float32) for a in env.agents}
        trace.append(env.step(actions))
    return trace


def _assert_same(a, b):
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for key in a:
            _assert_same(a[key], b[key])
    elif isinstance(a, tuple | list):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            _assert_same(x, y)
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and np.array_equal(a, b)
    else:
        assert a == b


# ----------------------------------------------------------------- API and registry
@pytest.mark.parametrize("name", SCENARIOS)
def test_parallel_api_and_seed_test(name):
    parallel_api_test(make(name), num_cycles=60)
    parallel_seed_test(lambda: make(name))


@pytest.mark.parametrize("name", SCENARIOS)
def test_event_names_and_subtasks(name):
    env = make(name)
    assert env.event_names == EVENT_NAMES[name]
    assert len(env.subtasks) == len(set(env.subtasks)) > 0
    observations, infos = env.reset(seed=0)
    for agent in env.agents:
        assert infos[agent]["event_names"] == ("No event",)
        assert infos[agent]["events"].shape == (len(env.event_names),)
        assert observations[agent].shape == (env.core.obs_dim,)
    layout = env.observation_layout
    assert layout["position"] == slice(0, 2) and layout["velocity"] == slice(2, 4)
    assert max(s.stop for s in layout.values()) == env.core.obs_dim


@pytest.mark.parametrize("name", SCENARIOS)
def test_same_seed_same_trajectory_bit_for_bit(name):
    first = _random_rollout(make(name), seed=7, steps=150)
    second = _random_rollout(make(name), seed=7, steps=150)
    _assert_same(first, second)
    # The same env object reset with the same seed replays it too (no stale contacts).
    env = make(name)
    _random_rollout(env, seed=3, steps=40)
    _assert_same(_random_rollout(env, seed=7, steps=150), first)
    other = _random_rollout(make(name), seed=8, steps=5)
    assert not np.array_equal(other[0][env.possible_agents[0]], first[0][env.possible_agents[0]])


@pytest.mark.parametrize("name", SCENARIOS)
def test_batched_runner_is_deterministic(name):
    def rollout():
        batch = make_batched(name, n_envs=6, seed=1, n_robots=4)
        rng = np.random.default_rng(0)
        out = [batch.reset(seed=5, subtasks="random")]
        for _ in range(60):
            result = batch.step(rng.uniform(-1, 1, (6, 4, 2)))
            out += [result.obs, result.events, result.subtask_reward, result.task_reward]
        return out

    for a, b in zip(rollout(), rollout(), strict=True):
        assert np.array_equal(a, b)


def test_unknown_scenario_key_and_values_are_named():
    with pytest.raises(EnvConfigError, match="unknown scenario 'nope'"):
        make("nope")
    with pytest.raises(EnvConfigError, match=r"unknown multi_room config key\(s\) \['colour'\]"):
        make("multi_room", colour="red")
    with pytest.raises(EnvConfigError, match="comm_radius"):
        make("search_rescue", comm_radius=-1.0)
    with pytest.raises(EnvConfigError, match="robot_radius"):
        make("retrieve_flag", robot_radius=-0.1)
    with pytest.raises(EnvConfigError, match="start cells in room 1"):
        make("multi_room", n_robots=36, start="room1")
    with pytest.raises(EnvConfigError, match="start cells of the open area"):
        make("retrieve_flag", n_robots=300)
    with pytest.raises(EnvConfigError, match="tunnel"):
        make("multi_room", max_speed=5.0)
    with pytest.raises(EnvConfigError, match="unknown start 'room9'"):
        make("multi_room", start="room9")
    with pytest.raises(EnvConfigError, match="task flag 'Pink'"):
        make("retrieve_flag", task_flags=("Pink",))
    with pytest.raises(EnvConfigError, match="carriers_to_lift"):
        make("search_rescue", n_robots=3, n_scouts=2)
    assert issubclass(EnvConfigError, ValueError)


@given(
    name=st.sampled_from(SCENARIOS),
    field=st.sampled_from(["robot_radius", "comm_radius", "dt", "max_speed", "cell_size"]),
    value=st.one_of(st.floats(max_value=0.0), st.just(float("nan")), st.just(float("inf"))),
)
@settings(max_examples=25, deadline=None)
def test_any_non_positive_size_is_rejected_by_name(name, field, value):
    with pytest.raises(EnvConfigError, match=field):
        make_config(name, **{field: value})


@pytest.mark.parametrize("name", SCENARIOS)
def test_team_size_is_one_argument_and_obs_dim_is_fixed(name):
    dims = set()
    for n in (3, 6, 9, 12):
        n_robots = max(n, 4) if name == "search_rescue" else n
        env = make(name, n_robots=n_robots)
        env.reset(seed=0)
        assert len(env.agents) == n_robots
        dims.add(env.core.obs_dim)
    assert len(dims) == 1  # a policy trained with 3 robots runs with 12


# ------------------------------------------------------------------- physics
def _rooms_and_gates(core):
    w = core.config.room_width
    return np.floor(core.pos[..., 0] / w).astype(int), core.gate_open.copy()


@pytest.mark.parametrize("seed", range(3))
def test_robots_never_cross_walls_or_each_other(seed):
    """Random velocity commands: no robot leaves its room except through an open door."""
    core = make_scenario("multi_room", n_envs=8, seed=seed, n_robots=6, start="random")
    cfg = core.config
    r = cfg.robot_radius
    low, high = (cfg.room_height - cfg.door_width) / 2, (cfg.room_height + cfg.door_width) / 2
    rng = np.random.default_rng(seed)
    room, gates = _rooms_and_gates(core)
    command = rng.uniform(-1, 1, (8, 6, 2))
    for step in range(300):
        if step % 10 == 0:  # persistent pushes, so robots really lean on walls and on each other
            command = rng.uniform(-1, 1, (8, 6, 2)) * 3
        core.step(command, autoreset=False)
        new_room, new_gates = _rooms_and_gates(core)
        x, y = core.pos[..., 0], core.pos[..., 1]
        assert (x > 0).all() and (x < cfg.n_rooms * cfg.room_width).all()
        assert (y > 0).all() and (y < cfg.room_height).all()
        moved = np.argwhere(new_room != room)
        for e, i in moved:
            door = min(room[e, i], new_room[e, i])
            assert abs(int(new_room[e, i]) - int(room[e, i])) == 1
            assert gates[e, door] or new_gates[e, door], "crossed a closed gate"
            assert low - r <= y[e, i] <= high + r, "crossed a wall outside the door"
        diff = core.pos[:, :, None] - core.pos[:, None]
        distance = np.sqrt((diff**2).sum(-1)) + np.eye(6) * 10
        # One step moves a robot at most r/2 before contacts exist (config check), so
        # two robots overlap by at most about r: centres stay well apart.
        assert distance.min() > 0.75 * r, "two robots passed into each other"
        room, gates = new_room, new_gates


@given(
    commands=st.lists(st.tuples(st.floats(-1, 1), st.floats(-1, 1)), min_size=2, max_size=2),
    steps=st.integers(10, 60),
)
@settings(max_examples=15, deadline=None)
def test_head_on_robots_do_not_tunnel(commands, steps):
    """Two robots in a closed room pushed with any constant commands stay apart and inside."""
    core = make_scenario("multi_room", n_envs=1, seed=0, n_robots=2, start="room1")
    core.physics.set_state(np.array([0]), np.array([[[0.7, 1.0], [1.3, 1.0]]]))
    action = np.array(commands)[None] * 3
    for _ in range(steps):
        core.step(action, autoreset=False)
        gap = np.linalg.norm(core.pos[0, 0] - core.pos[0, 1])
        assert gap > 0.75 * core.config.robot_radius
        assert (core.pos[0, :, 0] < core.config.room_width).all() or core.gate_open[0, 0]


def test_velocity_command_is_tracked_in_free_space():
    core = make_scenario("search_rescue", n_envs=1, seed=0)
    core.physics.set_state(np.array([0]), np.array([[[1, 1], [1, 3], [3, 1], [3, 3]]], float))
    core.step(np.tile([0.6, -0.8], (1, 4, 1)), autoreset=False)
    np.testing.assert_allclose(core.vel[0], np.tile([0.3, -0.4], (4, 1)), atol=1e-9)
    core.step(np.tile([3.0, 4.0], (1, 4, 1)), autoreset=False)  # clipped to norm 1
    np.testing.assert_allclose(np.linalg.norm(core.vel[0], axis=1), core.config.max_speed)


# ------------------------------------------------------------ scripted episodes
def _toward(rel, gain=4.0):
    return np.clip(rel * gain, -1, 1)


def _multi_room_policy(core):
    cfg, layout = core.config, core.observation_layout
    n = cfg.n_rooms - 1
    obs = core.obs
    stage = int(obs[0, 0, layout["gates_open"]].sum())
    actions = np.zeros((core.n_envs, core.n_agents, 2))
    for i in range(core.n_agents):
        o = obs[0, i]
        room = int(o[0] // cfg.room_width)
        target_room = stage if stage < n else n
        if stage < n:
            target = o[layout["switches"]].reshape(n, 2)[stage]
        else:
            target = o[layout["goal"]]
        if room != target_room:
            door = o[layout["doors"]].reshape(n, 2)[room if room < target_room else room - 1]
            target = door + np.array([0.4 if room < target_room else -0.4, 0.0])
        actions[0, i] = _toward(target)
    return actions


def test_multi_room_scripted_team_opens_every_room_and_reaches_goals():
    env = make("multi_room", n_robots=3, start="room1")
    env.reset(seed=2)
    core = env.core
    seen = set()
    for _ in range(core.config.max_steps):
        _, _rewards, terminations, _, infos = env.step(
            dict(zip(env.possible_agents, _multi_room_policy(core)[0], strict=True))
        )
        for info in infos.values():
            seen.update(info["event_names"])
        if any(terminations.values()):
            break
    assert core.gate_open[0].all()
    assert {"Yellow switch", "Orange switch", "Violet switch", "Goal"} <= seen
    assert any(terminations.values()) and not env.agents
    assert infos["robot_0"]["success"]


@pytest.mark.parametrize("probability", [0.0, 0.5, 1.0])
def test_multi_room_open_gates_start_open_and_the_switch_still_fires(probability):
    core = make_scenario("multi_room", n_envs=64, seed=1, n_robots=2, start="room1",
                         open_gates=probability)  # fmt: skip
    layout = core.observation_layout
    fraction = core.gate_open.mean()
    assert fraction == pytest.approx(probability, abs=0.1)
    assert (core.obs[..., layout["gates_open"]] == core.gate_open[:, None, :]).all()
    # Robot 0 drives onto the yellow switch: its event fires whether or not the gate
    # was already open, and the gate is open afterwards.
    started_open = core.gate_open[:, 0].copy()
    heard = np.zeros(64, dtype=bool)
    for _ in range(200):
        rel = core.switch_pos[:, 0] - core.pos[:, 0]
        actions = np.zeros((64, 2, 2))
        actions[:, 0] = np.clip(rel * 10, -1, 1)
        heard |= core.step(actions, autoreset=False).events[:, 0, 0]
    assert heard.all() and core.gate_open[:, 0].all()
    assert started_open.any() == (probability > 0) and started_open.all() == (probability == 1)


@pytest.mark.parametrize(
    ("name", "field"), [("multi_room", "open_gates"), ("retrieve_flag", "flag_lost_prob")]
)
@pytest.mark.parametrize("value", [1.5, -0.1, float("nan"), "abc", True])
def test_probabilities_must_be_numbers_in_the_unit_interval(name, field, value):
    with pytest.raises(EnvConfigError, match=rf"{field} must be in \[0, 1\]"):
        make(name, **{field: value})


def test_multi_room_geodesic_potential_matches_reference():
    core = make_scenario("multi_room", n_envs=4, seed=3, n_robots=5)
    cfg = core.config
    w = cfg.room_width
    doors = core.doors
    phi = core._potential()
    for e in range(4):
        for i in range(5):
            p = core.pos[e, i]
            room = int(np.clip(p[0] // w, 0, cfg.n_rooms - 1))
            targets = [*core.switch_pos[e], core.goal_pos[e, i]]
            for s, (target, target_room) in enumerate(zip(targets, [0, 1, 2, 3], strict=True)):
                path = [p]
                step = 1 if target_room > room else -1
                for r in range(room, target_room, step):
                    path.append(doors[r if step > 0 else r - 1])
                path.append(target)
                expected = sum(np.linalg.norm(b - a) for a, b in itertools.pairwise(path))
                assert phi[e, i, s] == pytest.approx(expected, abs=1e-9)


def test_retrieve_flag_pick_lose_deliver_and_goal():
    env = make("retrieve_flag", n_robots=3, task_flags=("Purple",), flag_lost_steps=(30,))
    env.reset(seed=4)
    core = env.core
    layout = core.observation_layout
    purple = core.config.flags.index("Purple")
    seen: list[set] = []
    lost_seen = False
    for _ in range(core.config.max_steps):
        obs = core.obs[0]
        actions = {}
        for i, agent in enumerate(env.possible_agents):
            o = obs[i]
            if not core.flag_state[0, purple] >= FLAG_CARRIED:
                target = o[layout["flags"]].reshape(-1, 2)[purple]
            elif core.flag_state[0, purple] == FLAG_CARRIED:
                target = o[layout["switch"]]
            elif o[0] < core.wall_x:
                target = o[layout["door"]] + (0.4, 0.0)
            else:
                target = o[layout["goal"]]
            actions[agent] = _toward(target)
        _, _, terminations, _, infos = env.step(actions)
        seen.append(set().union(*(info["event_names"] for info in infos.values())))
        if "Flag lost" in seen[-1]:
            lost_seen = True
            assert core.flag_state[0, purple] == FLAG_AT_HOME
            np.testing.assert_allclose(core.flag_positions()[0, purple], core.flag_home[0, purple])
        if any(terminations.values()):
            break
    assert lost_seen and len(seen) > 30 and "Flag lost" in seen[29]
    assert core.flag_state[0, purple] == FLAG_DELIVERED and core.gate_open[0, 0]
    order = [
        next(k for k, s in enumerate(seen) if name in s) for name in ("Purple", "Switch", "Goal")
    ]
    assert order == sorted(order)
    assert sum("Purple" in s for s in seen) >= 2  # found again after the loss
    assert infos["robot_0"]["success"]


def test_retrieve_flag_injected_loss_and_sequence_variant():
    core = make_scenario("retrieve_flag", n_envs=3, seed=0, task_flags=("Blue", "Green"))
    blue, green = core.config.flags.index("Blue"), core.config.flags.index("Green")
    core.flag_state[:, blue] = FLAG_CARRIED
    core.flag_carrier[:, blue] = 1
    core.inject_flag_lost([1])
    result = core.step(np.zeros((3, 3, 2)), autoreset=False)
    lost = core.event_index("Flag lost")
    assert result.events[1, :, lost].all() and not result.events[[0, 2], :, lost].any()
    assert core.flag_state[1, blue] == FLAG_AT_HOME and core.flag_state[0, blue] == FLAG_CARRIED
    core.flag_state[0, blue] = FLAG_DELIVERED
    core.step(np.zeros((3, 3, 2)), autoreset=False)
    assert not core.gate_open[0, 0]  # green still missing
    core.flag_state[0, green] = FLAG_DELIVERED
    core.step(np.zeros((3, 3, 2)), autoreset=False)
    assert core.gate_open[0, 0]


def _rescue_team(core):
    """Scripted commands ``(1, 4, 2)`` for copy 0 of a 2-scout, 2-carrier team: rescue the
    first pending target (scouts find it, then stay put; carriers lift it from both sides
    and carry it to its bay); None once both are rescued."""
    pending = [t for t in range(2) if not core.rescued[0, t]]
    if not pending:
        return None
    t = pending[0]
    actions = np.zeros((1, 4, 2))
    for i in range(4):
        if core.is_scout[i]:
            goal = core.target_pos[0, t] if not core.found[0, t] else core.pos[0, i]
        elif not core.lifted[0, t]:
            goal = core.target_pos[0, t] + (0.12 if i == 2 else -0.12, 0.0)
        else:
            goal = core.pos[0, i] + core.bay_pos[0, t] - core.target_pos[0, t]
        actions[0, i] = _toward(goal - core.pos[0, i])
    return actions


def test_search_rescue_hidden_targets_lift_and_rescue():
    core = make_scenario("search_rescue", n_envs=1, seed=5, layout_seed=1)
    layout = core.observation_layout
    assert not core.obs[0, :, layout["targets"]].any()  # hidden at the start
    seen = set()
    for _ in range(core.config.max_steps):
        actions = _rescue_team(core)
        if actions is None:
            break
        t = int(np.flatnonzero(~core.rescued[0])[0])  # the target the team works on
        result = core.step(actions, autoreset=False)
        seen.update(n for n, f in zip(core.event_names, result.events[0].any(0), strict=True) if f)
        if core.found[0, t]:
            rel = core.obs[0, 0, layout["targets"]].reshape(2, 2)[t]
            np.testing.assert_allclose(rel, core.target_pos[0, t] - core.pos[0, 0], atol=1e-5)
        assert not (core.lifted[0] & ~core.found[0]).any()
    assert core.rescued[0].all() and result.success[0]
    assert set(EVENT_NAMES["search_rescue"][:-1]) <= seen


def test_search_rescue_carriers_grasp_a_found_target_beside_a_rescued_one():
    """A rescued target sitting on its bay nearer to the carriers than the found one
    they reach for does not block the grasp: a carrier attaches to its nearest found,
    *unrescued* target (nearest over every target left such episodes unfinishable)."""
    core = make_scenario("search_rescue", n_envs=1, seed=2)
    core.stage_targets([0], [[TARGET_RESCUED, TARGET_FOUND]])
    bay = core.bay_pos[0, 0].copy()
    core.target_pos[0, 1] = bay + np.array([0.3, 0.0])
    core.points[0, 1] = core.target_pos[0, 1]
    carriers = np.flatnonzero(~core.is_scout)
    pos = core.pos.copy()
    pos[0, carriers] = bay + np.array([[0.08, 0.12], [0.08, -0.12]])
    core.physics.set_state(np.array([0]), pos)
    gaps = np.linalg.norm(core.pos[0, carriers, None] - core.target_pos[0, None], axis=-1)
    assert (gaps[:, 0] < gaps[:, 1]).all() and (gaps[:, 1] < core.config.attach_radius).all()
    core.step(np.zeros((1, core.n_agents, 2)), autoreset=False)
    assert core.attached[0, carriers, 1].all() and not core.attached[0, :, 0].any()
    assert core.lifted[0, 1]


def test_search_rescue_a_held_grasp_is_not_stolen_by_a_nearer_target():
    """Mid-carry, a carrier that passes closer to the other found target keeps holding
    the one it lifts (a grasp, within hold_radius): before, the nearest-target rule moved
    its grasp, dropped the lift and fired the other target's "lifted" event."""
    core = make_scenario("search_rescue", n_envs=1, seed=2)
    core.stage_targets([0], [[TARGET_LIFTED, TARGET_FOUND]])
    carriers = np.flatnonzero(core.attached[0, :, 0])
    assert len(carriers) == 2 and core.lifted[0, 0]
    target = core.target_pos[0, 0]
    offset = core.pos[0, carriers[0]] - target
    core.target_pos[0, 1] = core.pos[0, carriers[0]] + 0.1 * offset / np.linalg.norm(offset)
    core.points[0, 1] = core.target_pos[0, 1]
    result = core.step(np.zeros((1, core.n_agents, 2)), autoreset=False)
    gaps = np.linalg.norm(core.pos[0, carriers[0]] - core.target_pos[0], axis=-1)
    assert gaps[1] < gaps[0] < core.config.hold_radius
    assert core.attached[0, carriers, 0].all() and not core.attached[0, :, 1].any()
    assert core.lifted[0, 0] and not core.lifted[0, 1]
    assert not result.events[0, :, core.event_index("Target 2 lifted")].any()


@pytest.mark.parametrize("hold", [None, 0.45])
def test_search_rescue_grasp_holds_within_hold_radius(hold):
    """A lifted target stays lifted while its carriers drift out to 0.4 m (between
    attach_radius 0.3 and hold_radius 0.45), and only then; a new grasp still needs 0.3."""
    core = make_scenario("search_rescue", n_envs=1, seed=2, hold_radius=hold)
    core.stage_targets([0], [[TARGET_LIFTED, TARGET_HIDDEN]])
    assert core.lifted[0, 0]
    carriers = np.flatnonzero(core.attached[0, :, 0])
    target = core.target_pos[0, 0].copy()
    pos = core.pos.copy()
    away = pos[0, carriers] - target
    pos[0, carriers] = target + 0.4 * away / np.linalg.norm(away, axis=-1, keepdims=True)
    core.physics.set_state(np.array([0]), pos)
    core.step(np.zeros((1, core.n_agents, 2)), autoreset=False)
    assert core.lifted[0, 0] == (hold is not None)
    for bad in (0.2, "wide", float("nan")):
        with pytest.raises(EnvConfigError, match="hold_radius"):
            make_scenario("search_rescue", hold_radius=bad)


@pytest.mark.parametrize("clearance", [None, 0.0, 1.2])
def test_search_rescue_scouts_start_clear_of_the_targets(clearance):
    """By default no scout starts within sensing range of a target (nothing is found
    before anyone moves); ``scout_clearance=0`` allows any start."""
    core = make_scenario("search_rescue", n_envs=256, seed=4, scout_clearance=clearance)
    for _ in range(3):  # the first reset and two more of every copy
        scouts = core.pos[:, : core.config.scouts]
        gap = np.linalg.norm(scouts[:, :, None] - core.target_pos[:, None], axis=-1).min((1, 2))
        occupied = np.concatenate([core.report_pos, core.bay_pos], axis=1)
        starts = np.linalg.norm(core.pos[:, :, None] - occupied[:, None], axis=-1)
        assert starts.min() > 1e-9  # robots never start on a report or a bay
        if clearance is None:
            assert gap.min() > core.config.sensing_radius and not core.found.any()
        elif clearance:
            assert gap.min() > clearance
        else:
            assert gap.min() <= core.config.sensing_radius  # some start in sensing range
        core.reset(seed=int(gap.size))
    with pytest.raises(EnvConfigError, match="scout_clearance"):
        make_scenario("search_rescue", scout_clearance=-1.0)


def test_search_rescue_avoid_reward_costs_only_near_the_target():
    """``avoid target 2``: nearing the target inside the band around its sensing disc
    costs, leaving it pays, the far field is flat, and entering the disc earns no bonus."""
    core = make_scenario("search_rescue", n_envs=1, seed=5)
    column = core.subtasks.index("avoid target 2")
    target = core.target_pos[0, 1]
    band = core.config.sensing_radius + AVOID_MARGIN
    rewards = []
    for start, direction in ((band + 1.0, -1.0), (band - 0.05, -1.0), (band - 0.1, 1.0)):
        pos = core.pos.copy()
        away = np.array([1.0, 0.0]) if target[0] < core.config.width / 2 else np.array([-1.0, 0.0])
        pos[0, 0] = target + start * away
        core.physics.set_state(np.array([0]), pos)
        core.step(np.zeros((1, core.n_agents, 2)), autoreset=False)  # settle the potential
        actions = np.zeros((1, core.n_agents, 2))
        actions[0, 0] = direction * away * core.config.max_speed  # -1: toward the target
        total = 0.0
        for _ in range(2):  # a command moves the robot from the step after
            core.step(actions, autoreset=False)
            total += float(core.subtask_rewards()[0, 0, column])
        rewards.append(total)
    far, nearing, leaving = rewards
    assert far == 0.0 and nearing < 0.0 < leaving


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 50), angle=st.floats(-np.pi, np.pi))
def test_search_rescue_load_frame_shows_carriers_the_bay_from_their_load(seed, angle):
    """``carry_frame="load"``: a carrier in a lift observes its target's bay at ``bay -
    target`` (the other robots, and the other bays, stay robot-relative), and carriers
    that only follow that vector deliver the load, from whichever side both grasped it."""
    core = make_scenario("search_rescue", n_envs=1, seed=seed, carry_frame="load")
    core.stage_targets([0], [[TARGET_LIFTED, TARGET_HIDDEN]])
    target = core.target_pos[0, 0]
    side = np.array([np.cos(angle), np.sin(angle)])
    across = np.array([-side[1], side[0]])
    pos = core.pos.copy()
    pos[0, 2] = target + 0.15 * side + 0.11 * across  # both carriers on one side of the load
    pos[0, 3] = target + 0.15 * side - 0.11 * across
    low, high = core.config.robot_radius, core.config.width - core.config.robot_radius
    assume(((pos[0, 2:] > low) & (pos[0, 2:] < high)).all())
    core.physics.set_state(np.array([0]), pos)
    core.step(np.zeros((1, core.n_agents, 2)), autoreset=False)
    assume(core.lifted[0, 0])
    bays = core.observation_layout["bays"]
    for _ in range(300):
        rel = core.obs[0, :, bays].reshape(core.n_agents, 2, 2)
        lifting = core.attached[0, :, 0] & core.lifted[0, 0]
        expected = core.bay_pos[0][None] - core.pos[0][:, None]
        expected[lifting, 0] = core.bay_pos[0, 0] - core.target_pos[0, 0]
        np.testing.assert_allclose(rel, expected, atol=1e-5)
        actions = np.zeros((1, core.n_agents, 2))
        for i in (2, 3):
            actions[0, i] = rel[i, 0] / max(np.linalg.norm(rel[i, 0]), 0.05)
        core.step(actions, autoreset=False)
        if core.rescued[0, 0]:
            break
    assert core.rescued[0, 0]


def test_search_rescue_carry_frame_is_validated():
    with pytest.raises(EnvConfigError, match="carry_frame"):
        make_scenario("search_rescue", carry_frame="world")


@settings(max_examples=12, deadline=None)
@given(angle=st.floats(0.0, 2 * np.pi), fraction=st.floats(0.0, 1.0), seed=st.integers(0, 50))
def test_search_rescue_a_scout_watching_the_bay_sees_the_rescue(angle, fraction, seed):
    """A scout anywhere within ``watch_radius`` of a bay fires that target's ``rescued``
    event itself when the carriers deliver it (real pymunk steps, scripted carriers)."""
    core = make_scenario("search_rescue", n_envs=1, seed=seed)
    core.stage_targets([0], [[TARGET_LIFTED, TARGET_HIDDEN]])
    bay = core.bay_pos[0, 0]
    spot = bay + fraction * core.watch_radius * np.array([np.cos(angle), np.sin(angle)])
    assume((np.abs(spot - core.config.width / 2) < core.config.width / 2 - 0.15).all())
    pos = core.pos.copy()
    pos[0, 0] = spot
    pos[0, 1] = np.where(bay < core.config.width / 2, 5.7, 0.3)  # the other scout far away
    gaps = np.linalg.norm(pos[0, 2:] - spot, axis=1)
    assume((gaps > 0.25).all())
    core.physics.set_state(np.array([0]), pos)
    rescued = core.event_index("Target 1 rescued")
    for _ in range(400):
        actions = np.zeros((1, core.n_agents, 2))
        for i in (2, 3):
            actions[0, i] = _toward(bay - core.target_pos[0, 0])
        result = core.step(actions, autoreset=False)
        if core.rescued[0, 0]:
            break
    assume(core.rescued[0, 0])  # the scripted carry can jam against the scout or a wall
    assert np.linalg.norm(core.pos[0, 0] - bay) < core.config.sensing_radius
    assert result.events[0, 0, rescued]


def test_search_rescue_watch_reward_leads_into_the_watch_disc_and_is_flat_inside():
    core = make_scenario("search_rescue", n_envs=1, seed=5)
    column = core.subtasks.index("watch bay 1")
    bay = core.bay_pos[0, 0]
    away = np.array([1.0, 0.0]) if bay[0] < core.config.width / 2 else np.array([-1.0, 0.0])
    rewards = []
    for start in (core.watch_radius + 0.8, core.watch_radius - 0.2):
        pos = core.pos.copy()
        pos[0, 0] = bay + start * away
        core.physics.set_state(np.array([0]), pos)
        core.step(np.zeros((1, core.n_agents, 2)), autoreset=False)  # settle the potential
        actions = np.zeros((1, core.n_agents, 2))
        actions[0, 0] = -0.5 * away  # toward the bay
        total = 0.0
        for _ in range(3):
            core.step(actions, autoreset=False)
            total += float(core.subtask_rewards()[0, 0, column])
        rewards.append(total)
    outside, inside = rewards
    assert outside > 0.0 and inside == 0.0
    assert core.watch_radius + core.config.bay_radius < core.config.sensing_radius


def test_search_rescue_reports_are_observed_and_a_scout_there_finds_the_target():
    core = make_scenario("search_rescue", n_envs=64, seed=3)
    layout, T = core.observation_layout, core.config.n_targets
    offset = np.linalg.norm(core.target_pos - core.report_pos, axis=-1)
    assert (offset <= core.config.report_radius + 1e-9).all() and offset.std() > 0
    reports = core.obs[:, :, layout["reports"]].reshape(64, core.n_agents, T, 2)
    np.testing.assert_allclose(reports, core.report_pos[:, None] - core.pos[:, :, None], atol=1e-6)
    # A scout put on report 1 finds target 1 in the next step (report_radius < sensing).
    start = core.pos.copy()
    start[:, 0] = core.report_pos[:, 0]
    core.physics.set_state(np.arange(64), start)
    result = core.step(np.zeros((64, core.n_agents, 2)), autoreset=False)
    assert core.found[:, 0].all()
    assert result.events[:, 0, core.event_index("Target 1 found")][~core.found[:, 0]].size == 0
    with pytest.raises(EnvConfigError, match="report_radius"):
        make_scenario("search_rescue", report_radius=-0.1)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10**6), st.floats(0.0, 2 * np.pi), st.booleans())
def test_search_rescue_keep_out_discs_bound_where_a_fatal_event_can_fire(seed, angle, found):
    """A scout whose ``Target 2 found`` is fatal gets a disc around report 2 (widened by
    ``report_radius`` while the target is hidden, its sensing disc once found): just
    outside it the event cannot fire; carriers and other events get no disc."""
    core = make_scenario("search_rescue", n_envs=1, seed=seed)
    cfg, T = core.config, core.config.n_targets
    found_2 = core.event_index("Target 2 found")
    fatal = np.zeros((1, core.n_agents, len(core.event_names)), dtype=bool)
    assert core.keep_out(fatal)[..., 2].max() == 0.0
    fatal[:, :, found_2] = True
    if found:
        core.found[0, 1] = True
    discs = core.keep_out(fatal)
    assert discs.shape == (1, core.n_agents, 2 * T, 3)
    used = discs[..., 2] > 0
    assert used[0, core.is_scout].all(axis=0).tolist() == [False, True, False, False]
    assert not used[0, ~core.is_scout].any()
    centre, radius = discs[0, 0, 1, :2], discs[0, 0, 1, 2]
    if found:
        np.testing.assert_allclose(centre, core.target_pos[0, 1])
        assert radius == cfg.sensing_radius
    else:
        np.testing.assert_allclose(centre, core.report_pos[0, 1])
        assert radius == cfg.sensing_radius + cfg.report_radius
    start = core.pos.copy()
    start[0, 0] = centre + (radius + 0.01) * np.array([np.cos(angle), np.sin(angle)])
    r = cfg.robot_radius
    assume(np.all((start[0, 0] > r) & (start[0, 0] < np.array([cfg.width, cfg.height]) - r)))
    assume(np.linalg.norm(start[0, 1:] - start[0, 0], axis=-1).min() > 2 * r)  # no push
    core.physics.set_state(np.arange(1), start)
    core._in_sense[:] = False  # the scout moved there: entering range would fire
    result = core.step(np.zeros((1, core.n_agents, 2)), autoreset=False)
    assert not result.events[0, 0, found_2]


@pytest.mark.parametrize("name", SCENARIOS)
@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10**6), angle=st.floats(0.0, 2 * np.pi), pick=st.integers(0, 99))
def test_keep_out_discs_bound_where_each_fatal_event_can_fire(name, seed, angle, pick):
    """For every event a robot's own motion fires: marked fatal for robot 0 alone, it
    yields one disc for robot 0, and robot 0 placed just outside it does not fire it."""
    core = make_scenario(name, n_envs=1, seed=seed)
    n_events = len(core.event_names)
    assert core.keep_out(np.zeros((1, core.n_agents, n_events), dtype=bool))[..., 2].max() == 0
    discs_of = {}
    for event in range(n_events):
        fatal = np.zeros((1, core.n_agents, n_events), dtype=bool)
        fatal[0, 0, event] = True
        discs = core.keep_out(fatal)
        assert not (discs[0, 1:, :, 2] > 0).any()  # robot 0's discs only
        used = np.flatnonzero(discs[0, 0, :, 2] > 0)
        if used.size:
            assert used.size == 1
            discs_of[event] = discs[0, 0, used[0]]
    controllable = sorted(discs_of)
    assume(controllable)
    event = controllable[pick % len(controllable)]
    cx, cy, radius = discs_of[event]
    start = core.pos.copy()
    start[0, 0] = (cx, cy) + (radius + 0.02) * np.array([np.cos(angle), np.sin(angle)])
    r, (width, height) = core.config.robot_radius + core.config.wall_radius, core.arena
    assume(np.all((start[0, 0] > r + 0.02) & (start[0, 0] < np.array([width, height]) - r - 0.02)))
    assume(np.linalg.norm(start[0, 1:] - start[0, 0], axis=-1).min() > 2.5 * r)
    segments = np.concatenate([core.walls, core.gates]).reshape(-1, 2, 2)
    a, b = segments[:, 0], segments[:, 1]
    along = np.clip(
        np.einsum("sc,sc->s", start[0, 0] - a, b - a) / np.einsum("sc,sc->s", b - a, b - a), 0, 1
    )
    assume(np.linalg.norm(a + along[:, None] * (b - a) - start[0, 0], axis=1).min() > r + 0.02)
    core.physics.set_state(np.arange(1), start)  # not pushed by a wall or a teammate
    result = core.step(np.zeros((1, core.n_agents, 2)), autoreset=False)
    assert not result.events[0, 0, event], core.event_names[event]


def test_search_rescue_keep_out_keeps_carriers_off_a_found_target_whose_lift_is_fatal():
    core = make_scenario("search_rescue", n_envs=2, seed=0)
    lifted_1 = core.event_index("Target 1 lifted")
    fatal = np.zeros((2, core.n_agents, len(core.event_names)), dtype=bool)
    fatal[..., lifted_1] = True
    core.found[1, 0] = True  # copy 0: target 1 still hidden, nothing to grasp
    radius = core.keep_out(fatal)[..., 2]
    carriers = ~core.is_scout
    assert not radius[0].any() and not radius[1, core.is_scout].any()
    assert (radius[1, carriers, 2] == core.config.attach_radius).all()
    assert not radius[1][:, [0, 1, 3]].any()


# ------------------------------------------------------------------ rewards
@pytest.mark.parametrize("name", SCENARIOS)
def test_subtask_rewards_vectorized_and_shaped(name):
    core = make_scenario(name, n_envs=5, seed=0)
    S = len(core.subtasks)
    result = core.step(np.zeros((5, core.n_agents, 2)))
    all_rewards = core.subtask_rewards()
    assert all_rewards.shape == (5, core.n_agents, S) and all_rewards.dtype == np.float32
    index = np.random.default_rng(0).integers(0, S, (5, core.n_agents))
    np.testing.assert_array_equal(
        core.rewards_for(index), np.take_along_axis(all_rewards, index[..., None], -1)[..., 0]
    )
    assert result.subtask_reward.shape == (5, core.n_agents)
    # Moving straight at a sub-task's landmark is rewarded for that sub-task.
    s = 0  # first sub-task: a switch / flag / target's report
    landmark = 2 * core.config.n_targets if name == "search_rescue" else 0  # report 1
    straight = np.isclose(core._potential()[..., s], core.point_dist[..., landmark])  # no wall
    assert straight.any()
    target = core.points[:, None, landmark]
    for _ in range(2):  # a command moves the robot from the next step on (velocity state)
        core.step(_toward(target - core.pos, gain=100.0), autoreset=False)
    gained = core.rewards_for(np.full((5, core.n_agents), s))
    assert (gained[straight] > 0).mean() > 0.8
    with pytest.raises(EnvConfigError, match="out of range"):
        core.rewards_for(np.full((5, core.n_agents), S))
    with pytest.raises(EnvConfigError, match="unknown sub-task"):
        core.set_subtasks(["nope"] * core.n_agents)


def test_pettingzoo_subtask_reward_mode_and_infos():
    env = make("retrieve_flag", reward="subtask")
    env.reset(seed=0, options={"subtasks": ["find Blue", "go to switch", "go to goal"]})
    _, rewards, _, _, infos = env.step({a: np.array([0.5, 0.0], np.float32) for a in env.agents})
    assert infos["robot_1"]["subtask"] == "go to switch"
    for i, agent in enumerate(env.possible_agents):
        name = infos[agent]["subtask"]
        assert rewards[agent] == pytest.approx(infos[agent]["subtask_rewards"][name])
        assert rewards[agent] == pytest.approx(env.rewards_for([0, 4, 5])[i])
    adjacency = env.adjacency
    assert (adjacency == adjacency.T).all() and not adjacency.diagonal().any()
    for i, agent in enumerate(env.possible_agents):
        expected = tuple(env.possible_agents[j] for j in np.flatnonzero(adjacency[i]))
        assert infos[agent]["neighbours"] == expected


@pytest.mark.parametrize("name", SCENARIOS)
def test_no_event_fires_exactly_when_nothing_else_does(name):
    core = (
        make_scenario(name, n_envs=16, seed=1, flag_lost_prob=0.05)
        if name == "retrieve_flag"
        else (make_scenario(name, n_envs=16, seed=1))
    )
    rng = np.random.default_rng(1)
    fired_any = False
    for _ in range(120):
        result = core.step(rng.uniform(-1, 1, (16, core.n_agents, 2)))
        others = result.events[..., :-1].any(-1)
        np.testing.assert_array_equal(result.events[..., -1], ~others)
        fired_any |= others.any()
    assert fired_any


def _same_but_events(edge, level):
    """Step results of an edge- and a level-triggered copy: equal but for the events,
    whose level bits hold every edge bit and "Flag lost" exactly."""
    for key in ("obs", "adjacency", "task_reward", "subtask_reward", "success", "truncated"):
        np.testing.assert_array_equal(getattr(edge, key), getattr(level, key), err_msg=key)
    assert (level.events >= edge.events)[..., :-1].all()
    np.testing.assert_array_equal(level.events[..., -1], ~level.events[..., :-1].any(-1))


@pytest.mark.parametrize("name", ["multi_room", "retrieve_flag"])
def test_level_events_keep_firing_while_their_condition_holds(name):
    extra = {"flag_lost_prob": 0.02} if name == "retrieve_flag" else {}
    edge = make_scenario(name, n_envs=16, seed=3, **extra)
    level = make_scenario(name, n_envs=16, seed=3, event_trigger="level", **extra)
    rng = np.random.default_rng(3)
    counts = np.zeros((2, len(edge.event_names)), dtype=np.int64)
    for _ in range(300):  # slow random walks: robots linger where they arrive
        actions = 0.3 * rng.uniform(-1, 1, (16, edge.n_agents, 2))
        a, b = edge.step(actions), level.step(actions)
        _same_but_events(a, b)
        counts += a.events.sum((0, 1)), b.events.sum((0, 1))
        if name == "retrieve_flag":
            lost = edge.event_index("Flag lost")
            np.testing.assert_array_equal(a.events[..., lost], b.events[..., lost])
    others = slice(0, -1)
    assert counts[0, others].sum() > 0 and counts[1, others].sum() > 5 * counts[0, others].sum()


def test_level_events_of_search_and_rescue_repeat_found_lifted_and_rescued():
    cores = [
        make_scenario("search_rescue", n_envs=1, seed=5, layout_seed=1, event_trigger=mode)
        for mode in ("edge", "level")
    ]
    core = cores[0]
    counts = np.zeros((2, len(core.event_names)), dtype=np.int64)
    for _ in range(core.config.max_steps):
        actions = _rescue_team(core)  # scouts park on a found target
        if actions is None:
            break
        a, b = (c.step(actions, autoreset=False) for c in cores)
        _same_but_events(a, b)
        counts += a.events.sum((0, 1)), b.events.sum((0, 1))
    assert core.rescued[0].all()
    found, lifted = slice(0, 2), slice(2, 4)
    assert (counts[1, found] > counts[0, found]).all()  # the parked scouts
    assert (counts[1, lifted] > 10 * counts[0, lifted]).all()  # every step of the carry
    assert (counts[0, :-1] > 0).all()


def test_event_trigger_is_validated():
    with pytest.raises(EnvConfigError, match="event_trigger must be 'edge' or 'level'"):
        make_scenario("multi_room", n_envs=1, event_trigger="pulse")


def test_no_event_with_event_rows_longer_than_one_word():
    # 3 targets: 9 events + "No event" span two 8-byte words of the padded event rows.
    core = make_scenario("search_rescue", n_envs=8, seed=2, n_targets=3, n_robots=6)
    assert len(core.event_names) == 10
    rng = np.random.default_rng(2)
    for step in range(60):
        result = core.step(rng.uniform(-1, 1, (8, 6, 2)))
        others = result.events[..., :-1].any(-1)
        np.testing.assert_array_equal(result.events[..., -1], ~others)
        # Events in every column, both words included, through the same marker.
        core.events[...] = rng.random(core.events.shape) < 0.05 * (step % 3)
        core._mark_no_event()
        np.testing.assert_array_equal(core.events[..., -1], ~core.events[..., :-1].any(-1))
    assert core.events[..., 8].any() or core.events[..., :8].any()


def test_retrieve_flag_vectorized_bookkeeping_matches_per_flag_reference():
    core = make_scenario("retrieve_flag", n_envs=6, seed=4, n_robots=4, flag_lost_prob=0.05)
    layout = core.observation_layout
    rng = np.random.default_rng(4)
    F = len(core.config.flags)
    for step in range(120):
        if step % 20 == 0:  # stage random flag states so every branch is exercised
            state = rng.integers(0, 3, (6, F)).astype(np.int8)
            core.stage_flags(np.arange(6), state, rng.integers(0, 4, (6, F)))
        result = core.step(rng.uniform(-1, 1, (6, 4, 2)), autoreset=False)
        positions = core.flag_positions()
        for e, f in itertools.product(range(6), range(F)):
            s, r = core.flag_state[e, f], core.flag_carrier[e, f]
            expected = {
                FLAG_AT_HOME: core.flag_home[e, f],
                FLAG_CARRIED: core.pos[e, r],
                FLAG_DELIVERED: core.switch_pos[e] + core._slot[f],
            }[int(s)]
            np.testing.assert_array_equal(positions[e, f], expected)
            for i in range(4):
                carrying = result.obs[e, i, layout["carrying"]][f]
                assert carrying == float(s == FLAG_CARRIED and r == i)


def test_team_switch_reward_pays_escorts_for_the_carriers_progress_only():
    """``switch_reward="team"``: while robot 0 carries the task flag to the switch, a
    teammate that runs there too and one that stands still both earn exactly the
    carrier's shaping, nothing for entering the switch first, and the delivery's bonus;
    ``"own"`` pays the runner its own approach."""
    runs = {}
    for mode in ("own", "team"):
        core = make_scenario(
            "retrieve_flag", n_envs=1, seed=3, n_robots=3, task_flags=("Red",),
            switch_reward=mode,
        )  # fmt: skip
        F = len(core.config.flags)
        core.stage_flags([0], np.array([[FLAG_CARRIED, 0, 0, 0]]), np.zeros((1, F), int))
        column = core.subtasks.index("go to switch")
        rewards, delivered = [], None
        for k in range(400):
            toward = core.switch_pos[0] - core.pos[0]
            action = np.zeros((1, 3, 2))
            action[0, :2] = toward[:2] / np.linalg.norm(toward[:2], axis=1, keepdims=True)
            core.step(action, autoreset=False)
            rewards.append(core.subtask_rewards()[0, :, column].copy())
            if core.flag_state[0, 0] == FLAG_DELIVERED:
                delivered = k
                break
        assert delivered is not None
        runs[mode] = np.array(rewards)
    team, own = runs["team"], runs["own"]
    before = slice(0, len(team) - 1)
    np.testing.assert_allclose(team[before, 1], team[before, 0], atol=1e-12)
    np.testing.assert_allclose(team[before, 2], team[before, 0], atol=1e-12)
    assert team[-1, 1] == team[-1, 2] == 1.0  # the delivery: no shaping across measures
    assert own[before, 2] == pytest.approx(0.0, abs=1e-9)  # standing still earns nothing
    assert own[:, 1].sum() > 1.0  # the runner is paid its own approach and entry
    with pytest.raises(EnvConfigError, match="switch_reward must be 'own' or 'team'"):
        make_scenario("retrieve_flag", n_envs=1, switch_reward="crowd")


def test_autoreset_returns_final_obs_and_fresh_episode():
    core = make_scenario("multi_room", n_envs=3, seed=0, max_steps=5)
    for _ in range(4):
        result = core.step(np.ones((3, 3, 2)))
        assert result.final_obs is None
    result = core.step(np.ones((3, 3, 2)))
    assert result.truncated.all() and result.final_obs is not None
    assert (core.step_count == 0).all()
    np.testing.assert_array_equal(result.obs, core.obs)
    assert not np.array_equal(result.final_obs, result.obs)


# ------------------------------------------------------------------ batched runner
def test_subprocess_runner_matches_interface_and_is_reproducible():
    with make_batched("search_rescue", n_envs=6, n_workers=2, seed=0) as batch:
        rng = np.random.default_rng(0)
        actions = rng.uniform(-1, 1, (20, 6, 4, 2))
        runs = []
        for _ in range(2):
            out = [batch.reset(seed=11, subtasks="random")]
            for k in range(20):
                result = batch.step(actions[k])
                out += [result.obs, result.events, result.adjacency, result.subtask_reward]
            runs.append(out)
        for a, b in zip(*runs, strict=True):
            assert np.array_equal(a, b)
        assert result.obs.shape == (6, 4, batch.obs_dim)
        assert batch.subtask_rewards().shape == (6, 4, len(batch.subtasks))
        np.testing.assert_array_equal(batch.rewards_for(batch.subtask_index), result.subtask_reward)


# ------------------------------------------------------------------ rendering
@pytest.mark.parametrize("name", SCENARIOS)
def test_render_draws_robots_in_subtask_colours(name, tmp_path):
    env = make(name, render_mode="rgb_array", render_scale=40)
    env.reset(seed=0)
    red = (255, 0, 0)
    frame = env.core.render(0, subtask_colours=np.tile(red, (env.core.n_agents, 1)))
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert (frame == red).all(-1).sum() > env.core.n_agents * 5
    rng = np.random.default_rng(0)
    frames = record_episode(
        env, lambda obs: rng.uniform(-1, 1, (len(obs), 2)), tmp_path / "e.gif", seed=0, max_steps=4
    )
    assert len(frames) == 5
    import imageio

    # Pillow merges identical consecutive frames (adding up their durations).
    assert 2 <= imageio.v3.imread(tmp_path / "e.gif", index=None).shape[0] <= 5
    if ffmpeg_available():
        save_episode(frames, tmp_path / "e.mp4")
        assert (tmp_path / "e.mp4").stat().st_size > 0
    else:
        with pytest.raises(RenderError, match="ffmpeg"):
            save_episode(frames, tmp_path / "e.mp4")
    with pytest.raises(RenderError, match="unknown episode format"):
        save_episode(frames, tmp_path / "e.avi")


def test_config_dataclasses_are_frozen_and_documented():
    import ast
    import inspect

    from teamdfa.envs import base, multi_room, retrieve_flag, search_rescue

    for _module, cls in (
        (base, base.ArenaConfig),
        (multi_room, multi_room.MultiRoomConfig),
        (retrieve_flag, retrieve_flag.RetrieveFlagConfig),
        (search_rescue, search_rescue.SearchRescueConfig),
    ):
        assert cls.__dataclass_params__.frozen
        tree = ast.parse(inspect.getsource(cls))
        body = tree.body[0].body
        documented = {
            node.target.id
            for node, after in itertools.pairwise(body)
            if isinstance(node, ast.AnnAssign)
            and isinstance(after, ast.Expr)
            and isinstance(after.value, ast.Constant)
        }
        own = {f.name for f in dataclasses.fields(cls)} & {
            n.target.id for n in body if isinstance(n, ast.AnnAssign)
        }
        assert own <= documented, own - documented


def test_right_of_way_weighs_the_robots_that_carry_a_load():
    """Retrieve-the-flag: the carrier of a task flag; search-and-rescue: the carriers of
    a lifted target. ``carrier_priority=1`` (or a scenario without loads) gives None."""
    core = make_scenario("search_rescue", n_envs=2, seed=0, carrier_priority=50.0)
    np.testing.assert_array_equal(core.right_of_way(), np.ones((2, 4)))
    assert core.stage_events([0], [[["Target 1 found", "Target 1 lifted"]] * 4]).tolist() == [0]
    lifting = core.attached[0, :, 0]
    assert lifting.sum() == core.config.carriers_to_lift
    np.testing.assert_array_equal(core.right_of_way()[0], np.where(lifting, 50.0, 1.0))
    np.testing.assert_array_equal(core.right_of_way()[1], np.ones(4))
    flag = make_scenario("retrieve_flag", n_envs=1, seed=0, n_robots=3, task_flags=("Red",))
    F = len(flag.config.flags)
    flag.stage_flags([0], np.array([[FLAG_CARRIED, 0, 0, 0]]), np.full((1, F), 2))
    np.testing.assert_array_equal(flag.right_of_way(), [[1.0, 1.0, 100.0]])
    for name in ("retrieve_flag", "search_rescue"):
        assert make_scenario(name, n_envs=1, carrier_priority=1.0).right_of_way() is None
        with pytest.raises(EnvConfigError, match="carrier_priority"):
            make_scenario(name, n_envs=1, carrier_priority=-1.0)
    assert make_scenario("multi_room", n_envs=1).right_of_way() is None
