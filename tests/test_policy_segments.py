"""Tests of what made retrieve-the-flag unlearnable: the task must be solvable by a scripted
rule that follows the true sub-task, GRU copies must follow the automaton when several
events arrive at once, and training segments must start in every sub-task with the
scenario staged to match (flag carried, gate open)."""

import dataclasses

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from teamdfa.automata.library import load_library
from teamdfa.envs import make_batched
from teamdfa.envs.base import EnvConfigError
from teamdfa.envs.retrieve_flag import FLAG_AT_HOME, FLAG_CARRIED, FLAG_DELIVERED
from teamdfa.extract.compile import compile_dfa
from teamdfa.policies.mappo import START_RATE, MAPPOConfig, _Setup
from teamdfa.policies.rollout import TeamReasoner, shortest_words, task_env_overrides

torch.set_num_threads(1)
LIBRARY = load_library()
SINGLE_FLAG = [
    "retrieve-flag/red",
    "retrieve-flag/green",
    "retrieve-flag/blue",
    "retrieve-flag/purple",
]
ENV_EVENTS = ("Red", "Green", "Blue", "Purple", "Switch", "Flag lost", "Goal", "No event")


def scripted_actions(env, obs: np.ndarray, subtasks: list[list[str]]) -> np.ndarray:
    """Head for the target of each robot's sub-task (through the door for the goal)."""
    layout, flags = env.observation_layout, env.config.flags
    actions = np.zeros((*obs.shape[:2], 2))
    for b in range(obs.shape[0]):
        for r in range(obs.shape[1]):
            o, name = obs[b, r], subtasks[b][r]
            door = o[layout["door"]]
            if name.startswith("Find"):
                colour = name.split()[1].capitalize()
                target = o[layout["flags"]].reshape(-1, 2)[flags.index(colour)]
            elif name.startswith("Bring"):
                target = o[layout["switch"]]
            elif o[0] < env.wall_x - 0.05 and abs(door[1]) > 0.12:
                target = door + np.array([-0.3, 0.0])  # line up with the door first
            elif o[0] < env.wall_x + 0.15:
                target = door + np.array([0.3, 0.0])
            else:
                target = o[layout["goal"]]
            distance = np.linalg.norm(target)
            actions[b, r] = target / max(distance, 1e-6) * min(1.0, distance / 0.05)
    return actions


@pytest.mark.parametrize("task_id", SINGLE_FLAG)
def test_a_scripted_rule_following_the_true_subtask_solves_the_task(task_id):
    """Before the fixes this rule solved 68-72%: distractor flags were picked and their
    delivery fired "Switch" with the gate shut, multi-hot inputs drove the compiled GRU off
    its automaton, and a robot that found the delivered flag inside the switch region
    waited there for a "Switch" that never came."""
    task = LIBRARY[task_id]
    model = compile_dfa(task.dfa, embed_dim=8, dtype=torch.float32)
    episodes = 24
    env = make_batched(
        "retrieve_flag", n_envs=episodes, seed=0, max_steps=400, **task_env_overrides(task)
    )
    reasoner = TeamReasoner(model, env.event_names)
    obs = env.reset(seed=0)
    reasoner.reset(reasoner.project(np.zeros((episodes, env.n_agents, 8))))
    names = model.config.subtasks
    success = np.zeros(episodes, dtype=bool)
    for _ in range(400):
        subtasks = [[names[c] for c in row] for row in reasoner.classes().tolist()]
        result = env.step(scripted_actions(env, obs, subtasks), autoreset=False)
        success |= result.success
        reasoner.step(result.events, result.adjacency)
        obs = result.obs
        if success.all():
            break
    assert success.mean() >= 0.9, success.mean()


def test_distractor_flags_stay_in_place():
    env = make_batched("retrieve_flag", n_envs=1, seed=0, task_flags=("Purple",))
    env.reset(seed=0)
    red = env.config.flags.index("Red")
    home = env.flag_home[0, red].copy()
    env.physics.set_state(
        np.array([0]),
        np.stack([home, home + np.array([0.0, 0.5]), home + np.array([0.0, 1.0])])[None],
    )
    result = env.step(np.zeros((1, 3, 2)), autoreset=False)
    assert result.events[0, 0, env.event_index("Red")]  # found: the event fires
    assert env.flag_state[0, red] == FLAG_AT_HOME  # but it is not picked


def test_finding_the_delivered_flag_inside_the_switch_region_fires_switch():
    env = make_batched("retrieve_flag", n_envs=1, seed=0, task_flags=("Purple",))
    env.reset(seed=0)
    purple = env.config.flags.index("Purple")
    state = np.full((1, len(env.config.flags)), FLAG_AT_HOME)
    state[0, purple] = FLAG_DELIVERED
    env.stage_flags([0], state, np.zeros_like(state))
    flag = env.flag_positions()[0, purple]
    switch = env.switch_pos[0]
    inside = switch + 0.95 * env.config.switch_radius * (switch - flag) / np.linalg.norm(
        switch - flag
    )
    far = np.array([[0.3, 0.3], [0.3, 3.7]])
    env.physics.set_state(np.array([0]), np.concatenate([inside[None], far])[None])
    env.step(np.zeros((1, 3, 2)), autoreset=False)  # robot 0 is in the region, not at the flag
    toward = (flag - env.pos[0, 0]) / np.linalg.norm(flag - env.pos[0, 0])
    fired = False
    for _ in range(30):
        actions = np.zeros((1, 3, 2))
        actions[0, 0] = 0.3 * toward
        result = env.step(actions, autoreset=False)
        if result.events[0, 0, env.event_index("Purple")]:
            fired = result.events[0, 0, env.event_index("Switch")]
            break
    assert fired


def test_stage_flags_sets_gate_observations_and_reward_baselines():
    env = make_batched("retrieve_flag", n_envs=3, seed=1, task_flags=("Blue",))
    env.reset(seed=1)
    layout, blue = env.observation_layout, env.config.flags.index("Blue")
    state = np.full((2, len(env.config.flags)), FLAG_AT_HOME)
    carrier = np.zeros_like(state)
    state[0, blue], carrier[0, blue] = FLAG_CARRIED, 2
    state[1, blue] = FLAG_DELIVERED
    obs = env.stage_flags([0, 2], state, carrier)
    assert not env.gate_open[0, 0] and env.gate_open[2, 0] and not env.gate_open[1, 0]
    assert obs[0, 2, layout["carrying"]][blue] == 1 and obs[0, 0, layout["carrying"]].sum() == 0
    assert (obs[2, :, layout["gate_open"]] == 1).all() and (
        obs[1, :, layout["gate_open"]] == 0
    ).all()
    result = env.step(np.zeros((3, 3, 2)), autoreset=False)
    # Standing still after staging earns nothing: the baselines moved with the state.
    assert np.abs(env.subtask_rewards()).max() < 1e-6
    assert result.task_reward.tolist() == [0.0, 0.0, 0.0]
    with pytest.raises(EnvConfigError, match="shape"):
        env.stage_flags([0], state, carrier)
    with pytest.raises(EnvConfigError, match="carrier"):
        env.stage_flags([0], state[:1], carrier[:1] + 7)


@settings(max_examples=25, deadline=None)
@given(
    steps=st.lists(
        st.sets(st.sampled_from(["Purple", "Switch", "Flag lost", "Goal", "Red"]), max_size=3),
        max_size=6,
    )
)
def test_simultaneous_events_step_the_gru_once_each_in_alphabet_order(steps):
    """Several events heard in one step (own and neighbours') follow the automaton."""
    task = LIBRARY["retrieve-flag/purple"]
    model = compile_dfa(task.dfa, embed_dim=8, dtype=torch.float32)
    reasoner = TeamReasoner(model, ENV_EVENTS)
    reasoner.reset(reasoner.project(np.zeros((1, 1, 8))))
    order = model.config.events
    word = []
    for heard in steps:
        events = np.zeros((1, 1, len(ENV_EVENTS)), dtype=bool)
        for name in heard:
            events[0, 0, ENV_EVENTS.index(name)] = True
        events[0, 0, -1] = not heard
        reasoner.step(events, np.zeros((1, 1, 1), dtype=bool))
        word += sorted(heard, key=order.index)
    assert model.config.subtasks[int(reasoner.classes()[0, 0])] == task.dfa.run_labels(word)[-1]


@pytest.mark.parametrize("task_id", [t.id for t in LIBRARY if t.scenario != "none"])
def test_shortest_words_reach_their_states(task_id):
    dfa = LIBRARY[task_id].dfa
    words = shortest_words(dfa)
    for state, word in words.items():
        assert dfa.run(list(word))[-1] == state if word else state == dfa.initial
    assert set(shortest_words(dfa, max_length=1)) <= set(words)


def _setup(**overrides):
    cfg = MAPPOConfig(
        scenario="retrieve_flag",
        tasks=tuple(SINGLE_FLAG),
        n_envs=64,
        n_minibatches=1,
        embedder="hashing",
        progress=False,
        **overrides,
    )
    return _Setup(cfg, None)


def test_segments_start_in_every_subtask_with_the_scenario_staged_to_match():
    setup = _setup(independent_subtask_prob=0.0)
    obs, _ = setup.reset_all(0, np.random.default_rng(0))
    names = setup.model.config.subtasks
    classes = setup.reasoner.classes().numpy()
    # Every sub-task starts segments, the accepting one too: "Task complete" still means
    # "reach your goal" (a robot that heard a teammate's Goal must carry on).
    assert {names[c] for c in classes.ravel()} == set(names)
    layout = setup.envs.parts[0].observation_layout
    gate = np.concatenate([p.gate_open[:, 0] for p in setup.envs.parts])
    for e in range(setup.n_envs):
        label = names[classes[e, 0]]
        late = label in ("Go to goal", "Task complete")
        assert gate[e] == late and (obs[e, :, layout["gate_open"]] == late).all()
        carrying = obs[e, :, layout["carrying"]].sum()
        assert carrying == (label == "Bring flag to switch")
    assert setup.envs.parts[0].config.reach_bonus == 0.0


def test_advance_bonus_pays_only_robots_whose_automaton_advanced():
    setup = _setup(independent_subtask_prob=1.0, advance_bonus=2.0)
    setup.reset_all(0, np.random.default_rng(0))
    names = setup.model.config.subtasks
    before = setup.reasoner.classes().numpy()
    result = setup.envs.step(np.zeros((setup.n_envs, 3, 2)))
    events = np.zeros_like(result.events)
    events[..., -1] = True
    purple = list(setup.envs.event_names).index("Purple")
    events[:, 0, purple], events[:, 0, -1] = True, False  # robot 0 finds the purple flag
    result.events = events
    result.adjacency = np.zeros_like(result.adjacency)
    bonus = setup.step_gru(result)
    after = setup.reasoner.classes().numpy()
    moved = (before != after) & (
        np.array([names[c] for c in before.ravel()]).reshape(before.shape) == "Find purple flag"
    )
    assert np.array_equal(bonus == 2.0, moved) and set(np.unique(bonus)) <= {0.0, 2.0}
    assert moved[:, 0].any() and not moved[:, 1:].any()


def test_segment_outcomes_update_the_start_state_rates():
    setup = _setup(independent_subtask_prob=1.0)
    setup.reset_all(0, np.random.default_rng(0))
    ids = np.arange(8)
    setup.advanced[ids] = False
    setup.advanced[ids[:4], 0] = True  # robot 0 of copies 0-3 advanced
    setup.finish_segments(ids, np.zeros(8, dtype=bool))
    counts = {}
    for e in ids:
        for r in range(setup.n_agents):
            key = (setup.task_index[e, r], setup.start_choice[e, r])
            counts.setdefault(key, []).append(e < 4 and r == 0)
    for (task, choice), outcomes in counts.items():
        assert setup.start_count[task][choice] == len(outcomes)
        assert setup.start_success[task][choice] == pytest.approx(np.mean(outcomes))
    # Team success counts for every robot of the copy: each one's rate steps toward 1.
    keys = [(setup.task_index[4, r], setup.start_choice[4, r]) for r in range(setup.n_agents)]
    expected = {}
    for task, choice in keys:
        rate, count = expected.get(
            (task, choice), (setup.start_success[task][choice], setup.start_count[task][choice])
        )
        count += 1
        expected[(task, choice)] = (rate + max(START_RATE, 1 / count) * (1 - rate), count)
    setup.finish_segments(ids[4:5], np.ones(1, dtype=bool))
    for (task, choice), (rate, count) in expected.items():
        assert setup.start_count[task][choice] == count
        assert setup.start_success[task][choice] == pytest.approx(rate)
    seen = zip(setup.start_success, setup.start_count, strict=True)
    rates = np.concatenate([rate[count > 0] for rate, count in seen])
    assert setup.worst_start() == rates.min()


@pytest.fixture(scope="module")
def priority_setup():
    return _setup(start_priority=0.5)


@given(rates=st.lists(st.floats(0.0, 1.0), min_size=2, max_size=8), priority=st.floats(0.0, 1.0))
@settings(max_examples=50, deadline=None)
def test_start_probabilities_mix_uniform_and_failing(priority_setup, rates, priority):
    setup = priority_setup
    setup.cfg = dataclasses.replace(setup.cfg, start_priority=priority)
    task = 0
    n = len(setup.start_words[task])
    padded = (rates * n)[:n]
    setup.start_success[task][:] = padded
    p = setup._start_probabilities(task)
    assert p.sum() == pytest.approx(1.0) and (p >= (1.0 - priority) / n - 1e-12).all()
    # A start state the policy fails more is never drawn less often.
    order = np.argsort(padded)
    assert (np.diff(p[order]) <= 1e-12).all()


def test_prioritized_starts_draw_the_failing_state_more():
    setup = _setup(independent_subtask_prob=1.0, start_priority=1.0)
    task = 0
    n = len(setup.start_words[task])
    setup.start_success[task][:] = 1.0
    setup.start_success[task][0] = 0.0
    tasks = np.zeros((400, setup.n_agents), dtype=np.int64)
    _, choices = setup._prefixes(tasks, np.random.default_rng(0))
    expected = 1.05 / (1.05 + 0.05 * (n - 1))
    assert (choices == 0).mean() == pytest.approx(expected, abs=0.05)
    uniform = _setup(independent_subtask_prob=1.0)
    uniform.start_success[task][:] = setup.start_success[task]
    _, choices = uniform._prefixes(tasks, np.random.default_rng(0))
    assert (choices == 0).mean() == pytest.approx(1 / n, abs=0.05)


def test_multi_room_segments_train_every_room_task_the_goal_room_included():
    def trained(**overrides):
        cfg = MAPPOConfig(
            scenario="multi_room", n_envs=32, embedder="hashing", progress=False, **overrides
        )
        setup = _Setup(cfg, None)
        setup.reset_all(0, np.random.default_rng(0))
        return {setup.tasks[t].id for t in np.unique(setup.task_index)}, setup

    ids, setup = trained()
    assert ids == {task.id for task in setup.tasks} and "multi-room/from-room-4" in ids
    # The environment's own default (rooms 1-3) never starts a robot in the goal room.
    ids, _ = trained(env_overrides=(("random_rooms", (1, 2, 3)),))
    assert "multi-room/from-room-4" not in ids


def test_goal_observation_is_the_next_waypoint_through_the_door():
    env = make_batched("retrieve_flag", n_envs=1, seed=0)
    env.reset(seed=0)
    goal = env.observation_layout["goal"]
    inside = env.goal_pos[0, 0] + (0.2, 0.0)
    env.physics.set_state(np.array([0]), np.stack([inside, [1.0, 1.0], [2.0, 3.0]])[None])
    result = env.step(np.zeros((1, 3, 2)), autoreset=False)
    np.testing.assert_allclose(
        result.obs[0, 0, goal], env.goal_pos[0, 0] - env.pos[0, 0], atol=1e-6
    )
    np.testing.assert_allclose(result.obs[0, 1:, goal], env.door - env.pos[0, 1:], atol=1e-6)


def test_pointer_head_steers_toward_the_attended_target_and_matches_the_robot_loop():
    from teamdfa.policies.gnn import GNNConfig, TeamPolicy
    from teamdfa.policies.rollout import RobotController

    torch.manual_seed(0)
    obs_dim, cond_dim = 9, 4
    cfg = GNNConfig(hidden=8, head_hidden=(8,), target_columns=(4, 6), actor_ignores=(2, 3))
    policy = TeamPolicy(obs_dim, cond_dim, cfg)
    head = policy.actor_net.head[-1]
    with torch.no_grad():  # all attention on target 0, no residual
        head.weight.zero_()
        head.bias.copy_(torch.tensor([0.0, 0.0, 20.0, -20.0]))
    obs = torch.zeros(1, 2, obs_dim)
    obs[0, 0, 4:6] = torch.tensor([3.0, 4.0])  # far: unit direction
    obs[0, 1, 4:6] = torch.tensor([0.01, 0.0])  # inside the slowdown radius: proportional
    mean, _ = policy.actor(obs, torch.zeros(1, 2, cond_dim), torch.ones(1, 2, 2, dtype=torch.bool))
    np.testing.assert_allclose(mean[0].detach().numpy(), [[0.6, 0.8], [0.2, 0.0]], atol=1e-5)
    with torch.no_grad():
        head.weight.normal_()
    mean, _ = policy.actor(obs, torch.zeros(1, 2, cond_dim), None)
    # Only act() matters here (the GRU half is tested elsewhere): fill its weights by hand.
    controller = RobotController.__new__(RobotController)
    net = policy.actor_net
    controller.head = [
        (m.weight.detach().numpy(), m.bias.detach().numpy())
        for m in net.head
        if hasattr(m, "weight")
    ]
    controller.gain = 1.0
    controller.targets = np.array([[4, 5], [6, 7]])
    controller.slowdown = cfg.target_slowdown
    controller.slope = net.attention.negative_slope
    with torch.no_grad():
        scale, shift = net.modulation(net.cond_projection(torch.zeros(1, 2, cond_dim))).chunk(2, -1)
        h = torch.tanh(net.observation(obs) * (1.0 + scale) + shift)
    # Build the messages as RobotController.broadcast would and compare one robot's act.
    attention = net.attention
    controller.w_tgt = attention.target.weight.detach().numpy()
    controller.w_edge = attention.edge.weight.detach().numpy()
    controller.a = attention.score.weight.detach().numpy()[0]
    hs = h[0].numpy()
    sources = (
        hs @ attention.source.weight.detach().numpy().T
    ) + attention.source.bias.detach().numpy()
    positions = obs[0, :, 0:2].numpy()
    own = (hs[0], sources[0], positions[0])
    got = controller.act(own, sources[1:], positions[1:], obs=obs[0, 0].numpy())
    np.testing.assert_allclose(got, mean[0, 0].detach().numpy(), atol=1e-5)
    with pytest.raises(Exception, match="obs"):
        controller.act(own, sources[1:], positions[1:])


def test_the_actor_never_reads_ignored_columns():
    from teamdfa.policies.gnn import GNNConfig, TeamPolicy

    policy = TeamPolicy(6, 0, GNNConfig(hidden=8, head_hidden=(8,), actor_ignores=(2, 3)))
    optimizer = torch.optim.Adam(policy.parameters(), lr=0.1)
    obs = torch.randn(4, 3, 6)
    for _ in range(3):
        loss = policy.actor(obs, None, None)[0].square().sum() + policy.critic(obs, None).sum()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert policy.actor_net.encoder[0].weight[:, 2:4].abs().max() == 0
    assert policy.critic_net.encoder[0].weight[:, 2:4].abs().max() > 0
    changed = obs.clone()
    changed[..., 2:4] += 5.0
    assert torch.equal(policy.actor(obs, None, None)[0], policy.actor(changed, None, None)[0])


def test_train_config_flag_parses_nested_fields_and_names_unknown_ones():
    from teamdfa.policies.cli import _train_config
    from teamdfa.verify.cli import CommandError

    kwargs = _train_config(["gamma=0.9", "pointer_head=true", "gnn.hidden=32"])
    assert kwargs["gamma"] == 0.9 and kwargs["pointer_head"] is True
    assert kwargs["gnn"].hidden == 32
    with pytest.raises(CommandError, match="gama"):
        _train_config(["gama=0.9"])
    with pytest.raises(CommandError, match="hiden"):
        _train_config(["gnn.hiden=3"])
    with pytest.raises(CommandError, match=r"--config: GNNConfig\.hidden must be a positive int"):
        _train_config(["gnn.hidden=-1"])
    with pytest.raises(CommandError, match=r"gnn\.pointer_sampling expects true or false"):
        _train_config(["gnn.pointer_sampling=maybe"])
    with pytest.raises(CommandError, match="pointer_head expects true or false, got 1"):
        _train_config(["pointer_head=1"])
    assert _train_config(["gnn.pointer_sampling=false"])["gnn"].pointer_sampling is False


# ---- staging search-and-rescue and multi-room segments (Scenario.stage_events)
SAR_EVENTS = [f"Target {t} {what}" for what in ("found", "lifted", "rescued") for t in (1, 2)]


def test_stage_targets_lifts_with_free_carriers_and_the_lift_holds():
    from teamdfa.envs.search_rescue import (
        TARGET_FOUND,
        TARGET_HIDDEN,
        TARGET_LIFTED,
        TARGET_RESCUED,
    )

    env = make_batched("search_rescue", n_envs=3, seed=2)
    env.reset(seed=2)
    layout = env.observation_layout
    status = np.array([[TARGET_LIFTED, TARGET_FOUND], [TARGET_RESCUED, TARGET_HIDDEN]])
    obs = env.stage_targets([0, 2], status)
    assert env.lifted[0].tolist() == [True, False] and env.found[0].all()
    assert env.attached[0, 2:, 0].all() and not env.attached[0, :2].any()
    assert env.rescued[2].tolist() == [True, False] and not env.found[2, 1]
    np.testing.assert_allclose(env.target_pos[2, 0], env.bay_pos[2, 0])
    assert not env.found[1].any()  # copy 1 was not staged
    assert (obs[0, :, layout["lifted"]] == [1, 0]).all()
    assert (obs[2, :, layout["targets"]][:, 2:] == 0).all()  # target 2 still hidden
    # The next still step fires nothing staged and earns nothing.
    result = env.step(np.zeros((3, 4, 2)), autoreset=False)
    assert not result.events[[0, 2], :, :-1].any()
    assert np.abs(env.subtask_rewards()[[0, 2]]).max() < 1e-6
    assert env.lifted[0, 0]
    # Both carriers moving together carry the target.
    before = env.target_pos[0, 0].copy()
    actions = np.zeros((3, 4, 2))
    actions[0, 2:] = (0.5, 0.0) if before[0] < 3 else (-0.5, 0.0)
    for _ in range(10):
        env.step(actions, autoreset=False)
    assert env.lifted[0, 0] and abs(env.target_pos[0, 0, 0] - before[0]) > 0.1
    with pytest.raises(EnvConfigError, match="carriers cannot hold"):
        env.stage_targets([1], [[TARGET_LIFTED, TARGET_LIFTED]])
    with pytest.raises(EnvConfigError, match="shape"):
        env.stage_targets([1], [[TARGET_LIFTED]])


@settings(max_examples=30, deadline=None)
@given(word=st.lists(st.sampled_from([*SAR_EVENTS, "No event", "Red"]), max_size=8))
def test_staged_search_rescue_state_is_consistent_with_any_event_word(word):
    env = make_batched("search_rescue", n_envs=1, seed=3)
    env.reset(seed=3)
    changed = env.stage_events([0], [[word, [], [], []]])
    found = {int(n.split()[1]) - 1 for n in word if n.endswith("found")}
    assert set(np.flatnonzero(env.found[0])) == found
    assert len(changed) == (1 if found else 0)
    assert not (env.lifted[0] & env.rescued[0]).any()
    assert env.lifted[0].sum() <= 1  # two carriers hold one target at a time
    for t in np.flatnonzero(env.rescued[0]):
        np.testing.assert_allclose(env.target_pos[0, t], env.bay_pos[0, t])
    result = env.step(np.zeros((1, 4, 2)), autoreset=False)
    staged = [env.event_index(f"Target {t + 1} found") for t in found]
    assert not result.events[0][:, staged].any()


def test_multi_room_stage_events_opens_the_switched_gates():
    env = make_batched("multi_room", n_envs=2, seed=0, start="room1", n_robots=3)
    env.reset(seed=0)
    layout = env.observation_layout
    words = [[["Yellow switch"], [], ["Yellow switch", "Orange switch"]], [["Goal"], [], []]]
    changed = env.stage_events([0, 1], words)
    assert changed.tolist() == [0]
    assert env.gate_open.tolist() == [[True, True, False], [False, False, False]]
    obs = env.step(np.zeros((2, 3, 2)), autoreset=False).obs
    assert (obs[0, :, layout["gates_open"]] == [1, 1, 0]).all()
    assert np.abs(env.subtask_rewards()).max() < 1e-6


@pytest.mark.parametrize("scenario", ["search_rescue", "multi_room"])
def test_segments_of_every_scenario_start_staged(scenario):
    ids = [t.id for t in LIBRARY if t.scenario == scenario]
    overrides = {"env_overrides": (("start", "room1"),)} if scenario == "multi_room" else {}
    cfg = MAPPOConfig(
        scenario=scenario,
        tasks=tuple(ids),
        n_envs=32,
        n_minibatches=1,
        embedder="hashing",
        progress=False,
        independent_subtask_prob=0.0,
        **overrides,
    )
    setup = _Setup(cfg, None)
    obs, _ = setup.reset_all(0, np.random.default_rng(0))
    names = setup.model.config.subtasks
    classes = setup.reasoner.classes().numpy()
    part = setup.envs.parts[0]
    layout = part.observation_layout
    labels = {names[c] for c in classes.ravel()}
    if scenario == "search_rescue":
        # Dead states (a broken ordering) and the rewardless accepting state start none.
        assert not labels & {"Constraint violated", "Task complete"}
        found = obs[..., layout["found"]][:, 0]
        searching = np.array([names[c].count("Search for target") for c in classes[:, 0]])
        # A target the automaton no longer searches for has been found (or rescued).
        assert (found.sum(axis=1) >= 2 - searching).all() and found.any()
        lifting = np.array(["Carry target" in names[c] for c in classes[:, 0]])
        assert (obs[lifting][..., layout["lifted"]].sum(axis=-1) >= 1).all()
    else:
        gates = obs[..., layout["gates_open"]][:, 0]
        pressed = {"Press yellow switch": 0, "Press orange switch": 1, "Press violet switch": 2}
        for e in range(setup.n_envs):
            label = names[classes[e, 0]]
            assert gates[e].sum() == pressed.get(label, 3)


def test_entering_a_violated_constraint_is_penalized_not_paid_as_progress():
    """``sar/2-first``: finding target 1 is progress; lifting it before target 2 is
    rescued breaks the order. The violated state is two events from the start, deeper
    than where it came from, and used to earn the advance bonus like real progress."""
    setup = _Setup(
        MAPPOConfig(
            scenario="search_rescue", tasks=("sar/2-first",), n_envs=4, n_minibatches=1,
            max_prefix=0, embedder="hashing", progress=False, advance_bonus=1.0,
            violation_penalty=3.0,
        ),
        None,
    )  # fmt: skip
    setup.reset_all(0, np.random.default_rng(0))
    names = setup.model.config.subtasks
    result = setup.envs.step(np.zeros((setup.n_envs, setup.n_agents, 2)))
    result.adjacency = np.zeros_like(result.adjacency)
    events = list(setup.envs.event_names)
    rewards, labels = [], []
    for event in ("Target 1 found", "Target 1 lifted", "Target 2 found"):
        bits = np.zeros_like(result.events)
        bits[..., events.index(event)] = True
        result.events = bits
        rewards.append(setup.step_gru(result))
        labels.append({names[c] for c in setup.reasoner.classes().numpy().ravel()})
    assert labels[1] == labels[2] == {"Constraint violated"}
    np.testing.assert_array_equal(rewards[0], 1.0)  # progress
    np.testing.assert_array_equal(rewards[1], -3.0)  # the order broken: no bonus
    np.testing.assert_array_equal(rewards[2], 0.0)  # nothing left to gain or lose
