"""Tests of the team rollout: GRU copies, aggregation, sub-task maps, safety filter."""

import re

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from teamdfa.automata.library import load_library
from teamdfa.envs import EnvConfigError, make_batched
from teamdfa.extract.compile import compile_dfa
from teamdfa.policies.evaluate import OracleRescue
from teamdfa.policies.gnn import GNNConfig, TeamPolicy
from teamdfa.policies.rollout import (
    EventRelay,
    RelayAggregator,
    RolloutError,
    SubtaskMap,
    TeamReasoner,
    env_subtask_weights,
    or_aggregate,
    run_team,
    safety_config_for,
    scenario_roles,
    task_env_overrides,
)
from teamdfa.policies.safety import SafetyConfig

torch.set_num_threads(1)
LIBRARY = load_library()
SCENARIO_TASKS = [t.id for t in LIBRARY if t.scenario != "none"]


@settings(max_examples=30, deadline=None)
@given(b=st.integers(1, 3), n=st.integers(1, 5), e=st.integers(1, 4), seed=st.integers(0, 999))
def test_or_aggregate_matches_loops(b, n, e, seed):
    rng = np.random.default_rng(seed)
    events, adjacency = rng.random((b, n, e)) < 0.3, rng.random((b, n, n)) < 0.4
    expected = events.copy()
    for i in range(b):
        for r in range(n):
            for j in range(n):
                if adjacency[i, r, j]:
                    expected[i, r] |= events[i, j]
    assert np.array_equal(or_aggregate(events, adjacency), expected)


def _random_episode(rng, b, n, e, steps):
    events = rng.random((steps, b, n, e)) < 0.15
    adjacency = rng.random((steps, b, n, n)) < 0.3
    adjacency |= np.swapaxes(adjacency, -1, -2)
    return events, adjacency


@settings(max_examples=30, deadline=None)
@given(b=st.integers(1, 3), n=st.integers(1, 5), e=st.integers(1, 4), seed=st.integers(0, 999))
def test_relay_delivers_what_or_does_and_each_firing_at_most_once(b, n, e, seed):
    rng = np.random.default_rng(seed)
    events, adjacency = _random_episode(rng, b, n, e, steps=12)
    relay = RelayAggregator()
    delivered = np.zeros((b, n, e), dtype=np.int64)
    for k in range(len(events)):
        heard = relay(events[k], adjacency[k])
        assert not (or_aggregate(events[k], adjacency[k]) & ~heard).any()
        assert (relay.times[heard] == k + 1).sum() == or_aggregate(events[k], adjacency[k]).sum()
        delivered += heard
    # A robot hears an event at most once per step in which it fired somewhere.
    fired_steps = events.any(axis=2).sum(axis=0)  # (b, e)
    assert (delivered <= fired_steps[:, None, :]).all()


@settings(max_examples=20, deadline=None)
@given(n=st.integers(2, 6), hops=st.integers(1, 6), seed=st.integers(0, 999))
def test_relay_floods_a_chain_hops_per_step(n, hops, seed):
    """On a path graph 0 - 1 - ... - n-1, robot r hears robot 0's event after
    ceil(r / hops) - 1 steps."""
    rng = np.random.default_rng(seed)
    adjacency = np.zeros((1, n, n), dtype=bool)
    for r in range(n - 1):
        adjacency[0, r, r + 1] = adjacency[0, r + 1, r] = True
    event = int(rng.integers(3))
    relay = RelayAggregator(hops=hops)
    first = np.full(n, -1)
    for k in range(n + 2):
        events = np.zeros((1, n, 3), dtype=bool)
        events[0, 0, event] = k == 0
        heard = relay(events, adjacency)[0, :, event]
        assert not (heard & (first >= 0)).any()  # once only
        first[heard] = k
    assert first.tolist() == [0] + [-(-r // hops) - 1 for r in range(1, n)]
    with pytest.raises(RolloutError, match="hops"):
        RelayAggregator(hops=0)


@settings(max_examples=30, deadline=None)
@given(n=st.integers(1, 5), e=st.integers(1, 4), seed=st.integers(0, 999))
def test_per_robot_relays_deliver_what_the_team_relay_does(n, e, seed):
    """N EventRelays exchanging records over the same graphs learn exactly the events
    RelayAggregator delivers, step by step, each in firing order."""
    rng = np.random.default_rng(seed)
    events, adjacency = _random_episode(rng, 1, n, e, steps=10)
    team, robots = RelayAggregator(), [EventRelay(e) for _ in range(n)]
    for k in range(len(events)):
        heard = team(events[k], adjacency[k])[0]
        sent = [robot.fire(k + 1, events[k, 0, r]) for r, robot in enumerate(robots)]
        for r, robot in enumerate(robots):
            learned = robot.merge([sent[j] for j in np.flatnonzero(adjacency[k, 0, r])])
            assert sorted(learned) == np.flatnonzero(heard[r]).tolist()
            times = [team.times[0, r, i] for i in learned]
            assert times == sorted(times)
    with pytest.raises(RolloutError, match="event bits"):
        robots[0].fire(11, np.zeros(e + 1, dtype=bool))


def test_relay_forgets_on_reset_of_a_copy():
    relay = RelayAggregator()
    events = np.zeros((2, 2, 1), dtype=bool)
    events[:, 0, 0] = True
    relay(events, np.zeros((2, 2, 2), dtype=bool))
    relay.reset(np.array([1]))
    heard = relay(np.zeros_like(events), np.ones((2, 2, 2), dtype=bool))
    assert heard[:, 1, 0].tolist() == [True, False]


def test_relayed_events_reach_the_gru_in_firing_order():
    """A robot out of range learns five search-and-rescue events at once; in alphabet order
    "Target 2 lifted" would precede "Target 1 rescued" and break 1-first's order."""
    task = LIBRARY["sar/1-first"]
    model = compile_dfa(task.dfa, dtype=torch.float32)
    env_events = model.config.events
    word = ["Target 1 found", "Target 2 found", "Target 1 lifted", "Target 1 rescued",
            "Target 2 lifted"]  # fmt: skip
    for aggregate, expected in (("relay", task.dfa.run_labels(word)[-1]), ("or", None)):
        reasoner = TeamReasoner(model, env_events, aggregate=aggregate)
        reasoner.reset(reasoner.project(np.zeros((1, 2, model.config.embed_dim))))
        apart = np.zeros((1, 2, 2), dtype=bool)
        for event in word:
            events = np.zeros((1, 2, len(env_events)), dtype=bool)
            events[0, 0, env_events.index(event)] = True
            reasoner.step(events, apart)
        quiet = np.zeros((1, 2, len(env_events)), dtype=bool)
        reasoner.step(quiet, ~np.eye(2, dtype=bool)[None])
        names = [model.config.subtasks[int(c)] for c in reasoner.classes()[0]]
        assert names[0] == task.dfa.run_labels(word)[-1]
        if expected is not None:
            assert names[1] == expected
        else:  # "or" never tells robot 1
            assert names[1] == task.dfa.run_labels([])[-1]


@settings(max_examples=15, deadline=None)
@given(word=st.lists(st.sampled_from(["Purple", "Switch", "Flag lost", "Goal", "Red"]), max_size=8))
def test_gru_copies_follow_the_automaton(word):
    """A robot hearing nothing stays put; one stepped on a word follows dfa.run_labels."""
    task = LIBRARY["retrieve-flag/purple"]
    model = compile_dfa(task.dfa, dtype=torch.float32)
    env_events = ("Red", "Green", "Blue", "Purple", "Switch", "Flag lost", "Goal", "No event")
    reasoner = TeamReasoner(model, env_events)
    reasoner.reset(reasoner.project(np.zeros((1, 2, model.config.embed_dim))))
    adjacency = np.zeros((1, 2, 2), dtype=bool)
    labels = task.dfa.run_labels(word)
    names = model.config.subtasks
    assert names[int(reasoner.classes()[0, 0])] == labels[0]
    for k, event in enumerate(word):
        events = np.zeros((1, 2, len(env_events)), dtype=bool)
        events[0, 0, env_events.index(event)] = True
        events[0, 1, -1] = True
        reasoner.step(events, adjacency)
        assert names[int(reasoner.classes()[0, 0])] == labels[k + 1]
        assert names[int(reasoner.classes()[0, 1])] == labels[0]


def test_event_drop_drops_everything_at_probability_one():
    task = LIBRARY["retrieve-flag/purple"]
    model = compile_dfa(task.dfa, dtype=torch.float32)
    reasoner = TeamReasoner(model, ("Purple", "No event"), event_drop=1.0, seed=0)
    reasoner.reset(reasoner.project(np.zeros((1, 1, model.config.embed_dim))))
    reasoner.step(np.array([[[True, False]]]), np.zeros((1, 1, 1), dtype=bool))
    assert model.config.subtasks[int(reasoner.classes()[0, 0])] == "Find purple flag"
    with pytest.raises(RolloutError, match="aggregate"):
        TeamReasoner(model, ("Purple",), aggregate="xor3")


@settings(max_examples=25, deadline=None)
@given(n=st.integers(2, 4), drop=st.sampled_from([0.2, 0.5, 0.8]), seed=st.integers(0, 999))
def test_relay_offers_a_dropped_event_again_while_a_neighbour_holds_it(n, drop, seed):
    """Under event drop, a relay's robot whose delivery was dropped hears the event again
    from its neighbours (each robot's GRU steps on "Purple" exactly once, however late);
    "or" aggregation, with no memory, loses it."""
    task = LIBRARY["retrieve-flag/purple"]
    model = compile_dfa(task.dfa, dtype=torch.float32)
    events = np.zeros((1, n, 2), dtype=bool)
    events[0, 0, 0] = True  # robot 0 sees the purple flag once
    together = np.ones((1, n, n), dtype=bool)
    found = {}
    for aggregate in ("relay", "or"):
        reasoner = TeamReasoner(
            model, ("Purple", "No event"), aggregate, event_drop=drop, seed=seed
        )
        reasoner.reset(reasoner.project(np.zeros((1, n, model.config.embed_dim))))
        delivered = np.zeros(n, dtype=int)
        for k in range(200):
            before = reasoner.classes()[0].clone()
            reasoner.step(events if k == 0 else np.zeros_like(events), together)
            delivered += (reasoner.classes()[0] != before).numpy()
        found[aggregate] = delivered
    # all or none: the sighting is lost only if every robot's delivery dropped at step 0
    assert found["relay"].tolist() in ([1] * n, [0] * n)
    assert found["or"].max() <= 1


def test_relay_withdraw_is_checked():
    relay = RelayAggregator()
    with pytest.raises(RolloutError, match="last delivery"):
        relay.withdraw(np.zeros((1, 2, 1), dtype=bool))


@pytest.mark.parametrize("task_id", SCENARIO_TASKS)
def test_every_library_subtask_maps_to_an_environment_reward(task_id):
    task = LIBRARY[task_id]
    env = make_batched(task.scenario, n_envs=1, seed=0, **task_env_overrides(task))
    classes = tuple(str(label) for label in dict.fromkeys(task.dfa.labels))
    roles = scenario_roles(env)
    sub_map = SubtaskMap.build([task], classes, env.subtasks, env.n_agents, roles, env.config)
    waiting = {"Hold position", "Constraint violated", "Task complete"}
    for c, name in enumerate(classes):
        for r in range(env.n_agents):
            label = (
                task.role_view(task.dfa.states[classes.index(name)])[roles[r]] if roles else name
            )
            weights = dict(zip(env.subtasks, sub_map.weights[0, r, c], strict=True))
            avoided = {s for s, w in weights.items() if s.startswith("avoid") and w > 0}
            total = sum(w for s, w in weights.items() if not s.startswith("avoid"))
            idle = label in waiting or (label == "Wait for a found target" and "Search" not in name)
            # A scout holding while the team lifts or carries target i watches bay i.
            moved = set(re.findall(r"(?:Lift|Carry) target (\d)", name))
            watched = {s for s, w in weights.items() if s.startswith("watch") and w > 0}
            if label == "Hold position" and roles:
                assert watched == {f"watch bay {i}" for i in moved}, (name, label)
                idle = not moved
            else:
                assert not watched, (name, label)
            assert total == pytest.approx(0.0 if (roles and idle) else 1.0), (name, r)
            # A scout kept off a target the team still searches for (the mutex) avoids it.
            team_searches = set(re.findall(r"Search for target (\d)", name))
            scout_searches = set(re.findall(r"\d", label)) if label.startswith("Search") else set()
            kept_off = team_searches - scout_searches
            if not (label == "Hold position" or label.startswith("Search for target ")):
                kept_off = set()
            assert avoided == {f"avoid target {i}" for i in kept_off}, (name, label)
            if label == "Wait for a found target" and "Search for target 1" in name:
                assert sub_map.weights[0, r, c, env.subtasks.index("find target 1")] > 0
    if task.scenario == "retrieve_flag":
        assert set(env.config.task_flags) <= set(env.config.flags)


def test_unknown_subtask_is_named():
    with pytest.raises(RolloutError, match="Dance"):
        env_subtask_weights("Dance", "retrieve_flag", ("go to goal",))


def test_safety_filter_removes_collisions_of_a_random_policy():
    """A policy pushing every robot to one point collides without the filter, not with it."""
    task = LIBRARY["retrieve-flag/purple"]
    model = compile_dfa(task.dfa, embed_dim=8, dtype=torch.float32)
    env = make_batched("retrieve_flag", n_envs=2, seed=0, n_robots=4, max_steps=60)
    policy = TeamPolicy(env.obs_dim, 0, GNNConfig(hidden=8, head_hidden=(8,)))

    class Towards:  # every robot drives at the first robot's position
        def act(self, obs, cond, adjacency, deterministic=True):
            position = obs[..., 0:2]
            return (position[:, :1] - position) * 5.0

    embeddings = np.zeros((2, 4, 8), dtype=np.float32)
    reasoner = TeamReasoner(model, env.event_names)
    unsafe = run_team(Towards(), reasoner, env, embeddings, max_steps=60, conditioning="none")
    assert unsafe.collisions.sum() > 0
    safety = SafetyConfig(safe_distance=0.21, dt=0.1, gamma=10.0, v_max=0.5)
    safe = run_team(
        Towards(), reasoner, env, embeddings, max_steps=60, conditioning="none", safety=safety
    )
    assert safe.collisions.sum() == 0
    assert safe.robot_steps == 2 * 4 * 60 and safe.filter_s > 0
    assert isinstance(policy, TeamPolicy)


def test_robot_controller_matches_the_team_policy():
    """Robots running their own loops compute what the batched team policy computes."""
    from teamdfa.policies.rollout import RobotController

    task = LIBRARY["retrieve-flag/purple"]
    model = compile_dfa(task.dfa, embed_dim=8, dtype=torch.float32)
    env = make_batched("retrieve_flag", n_envs=1, seed=3, n_robots=5)
    obs = env.reset(seed=3)
    torch.manual_seed(0)
    policy = TeamPolicy(env.obs_dim, model.config.hidden, GNNConfig(hidden=16, head_hidden=(16,)))
    with torch.no_grad():
        policy.actor_net.head[-1].weight.normal_()
    reasoner = TeamReasoner(model, env.event_names)
    projected = reasoner.project(np.zeros((1, 5, 8)))
    reasoner.reset(projected)
    robots = [RobotController(policy, model, projected[0, r].numpy()) for r in range(5)]
    rng = np.random.default_rng(0)
    for _ in range(3):
        result = env.step(rng.normal(size=(1, 5, 2)))
        reasoner.step(result.events, result.adjacency)
        from teamdfa.policies.rollout import or_aggregate

        heard = or_aggregate(result.events, result.adjacency)[0]
        for r, robot in enumerate(robots):
            bits = np.zeros(model.config.n_events, np.float32)
            for e, name in enumerate(env.event_names):
                if heard[r, e] and name != "No event":
                    bits[model.config.events.index(name)] = 1.0
            bits[model.config.events.index("No event")] = float(not bits.any())
            robot.step_gru(bits)
        assert np.allclose(np.stack([r.x for r in robots]), reasoner.state[0].numpy(), atol=1e-5)
        messages = [robot.broadcast(result.obs[0, r]) for r, robot in enumerate(robots)]
        expected = (
            policy.actor(
                torch.as_tensor(result.obs),
                reasoner.state.float(),
                torch.as_tensor(result.adjacency),
            )[0][0]
            .detach()
            .numpy()
        )
        for r, robot in enumerate(robots):
            near = np.flatnonzero(result.adjacency[0, r])
            sources = np.array([messages[j][1] for j in near]).reshape(len(near), 16)
            positions = np.array([messages[j][2] for j in near]).reshape(len(near), 2)
            assert np.allclose(robot.act(messages[r], sources, positions), expected[r], atol=1e-4)
    assert obs.shape == (1, 5, env.obs_dim)


@pytest.mark.parametrize("order", [(0, 1), (1, 0)])
def test_success_needs_the_task_automaton_to_accept_the_teams_events(order):
    """Rescuing target 2 first completes the scenario but breaks sar/1-first."""
    env = make_batched("search_rescue", n_envs=2, seed=4, layout_seed=1, max_steps=800)
    outcome = {}
    for family in ("either", "1-first"):
        stats = run_team(
            OracleRescue(env, order, parallel_scouts=False), None, env, np.zeros((2, 4, 1)), max_steps=800,
            seed=4, conditioning="none", spec=LIBRARY[f"sar/{family}"].dfa,
        )  # fmt: skip
        outcome[family] = (stats.success.all(), stats.violated.any())
    assert outcome["either"] == (True, False)
    assert outcome["1-first"] == ((True, False) if order == (0, 1) else (False, True))


@pytest.mark.parametrize(
    ("family", "order", "parallel"), [("1-first", (1, 0), False), ("mutex", (0, 1), True)]
)
def test_the_task_shield_keeps_a_team_from_breaking_its_task(family, order, parallel):
    """A scripted team that rescues target 2 first (1-first), or whose scouts search both
    targets at once (mutex), breaks the task; behind the task shield its robots are kept
    out of the regions where the fatal event would fire, and nothing breaks. The shield
    without the filter, or without an automaton, is an error."""
    env = make_batched("search_rescue", n_envs=3, seed=4, layout_seed=1, max_steps=400)
    spec = LIBRARY[f"sar/{family}"].dfa
    runs = {}
    for shield in (False, True):
        runs[shield] = run_team(
            OracleRescue(env, order, parallel_scouts=parallel), None, env, np.zeros((3, 4, 1)),
            max_steps=400, seed=4, conditioning="none", safety=safety_config_for(env),
            spec=spec, shield=shield,
        )  # fmt: skip
    assert runs[False].violated.all()
    assert not runs[True].violated.any() and runs[True].collisions.sum() == 0
    with pytest.raises(RolloutError, match="shield"):
        run_team(
            OracleRescue(env, order), None, env, np.zeros((3, 4, 1)), max_steps=1,
            conditioning="none", spec=spec, shield=True,
        )  # fmt: skip


def test_the_task_shield_enforces_a_users_own_mutex_in_retrieve_the_flag():
    """A spec of the user's own ("never touch the red flag") on a team driving straight at
    the red flag: without the shield someone touches it, behind it no one does."""
    from teamdfa.automata.dfa import DFA

    never_red = DFA.from_table([[1, 0], [1, 1]], ["Red", "Green"], accepting=[0])
    env = make_batched("retrieve_flag", n_envs=2, seed=0, n_robots=3, max_steps=120)
    red = env.event_index("Red")

    class AtRed:  # every robot drives at the red flag
        def act(self, obs, cond, adjacency, deterministic=True):
            target = env.flag_positions()[:, None, red] - env.pos
            return torch.as_tensor(np.clip(4.0 * target, -1.0, 1.0), dtype=torch.float32)

    counts = {}
    for shield in (False, True):
        stats = run_team(
            AtRed(), None, env, np.zeros((2, 3, 1)), max_steps=120, conditioning="none",
            safety=safety_config_for(env), spec=never_red, shield=shield,
        )  # fmt: skip
        counts[shield] = stats.event_counts[:, red]
    assert (counts[False] > 0).all() and (counts[True] == 0).all()


class _CrowdAtTheSwitch:
    """Robot 0 fetches flag ``flag``; everyone else (and then robot 0) drives at the switch."""

    def __init__(self, env, flag: int) -> None:
        self.env, self.flag = env, flag

    def act(self, obs, cond, adjacency, deterministic=True):
        env = self.env
        target = np.repeat(env.switch_pos[:, None], env.n_agents, axis=1)
        fetch = env.flag_state[:, self.flag] == 0
        target[fetch, 0] = env.flag_positions()[fetch, self.flag]
        return torch.as_tensor(np.clip(4.0 * (target - env.pos), -1.0, 1.0))


def test_the_flag_carrier_has_the_right_of_way_through_a_crowd_at_the_switch():
    """Eleven robots wait on the switch while robot 0 fetches the red flag and brings it:
    with every robot alike the filter keeps the carrier out of the crowd (no delivery in
    300 steps); with ``carrier_priority`` the crowd is moved aside and it delivers, with
    no contact either way."""
    from teamdfa.envs.retrieve_flag import FLAG_CARRIED, FLAG_DELIVERED

    delivered = {}
    for priority in (1.0, 100.0):
        env = make_batched(
            "retrieve_flag", n_envs=3, seed=0, n_robots=12, max_steps=300,
            task_flags=("Red",), carrier_priority=priority,
        )  # fmt: skip
        red = env.config.flags.index("Red")
        stats = run_team(
            _CrowdAtTheSwitch(env, red), None, env, np.zeros((3, 12, 1)), max_steps=300, conditioning="none",
            safety=safety_config_for(env),
        )  # fmt: skip
        assert (stats.collisions == 0).all()
        assert (env.flag_state[:, red] >= FLAG_CARRIED).all()  # the flag was picked
        delivered[priority] = env.flag_state[:, red] == FLAG_DELIVERED
    assert not delivered[1.0].any() and delivered[100.0].all()
    with pytest.raises(EnvConfigError, match="carrier_priority"):
        make_batched("retrieve_flag", n_envs=1, carrier_priority=0.0)
