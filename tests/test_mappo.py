"""Tests of MAPPO training (teamdfa.policies.mappo): learning, seeding, checkpoints, resume."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from teamdfa.policies.gnn import GNNConfig
from teamdfa.policies.mappo import MAPPOConfig, TrainError, load_policy, train
from teamdfa.policies.rollout import rollout_command

torch.set_num_threads(1)

TINY = dict(
    scenario="multi_room",
    tasks=("multi-room/from-room-4",),
    env_overrides=(("start", "room4"),),
    n_envs=16,
    rollout_steps=32,
    embedder="hashing",
    progress=False,
    segment_steps=64,
    learning_rate=3e-3,
    update_epochs=4,
    n_minibatches=2,
    max_prefix=0,
    gnn=GNNConfig(hidden=32, head_hidden=(32,)),
)


def _parameters(policy):
    return torch.cat([p.detach().reshape(-1) for p in policy.parameters()])


def test_training_improves_return():
    result = train(MAPPOConfig(total_frames=16 * 32 * 10, **TINY))
    returns = [
        row["episode_return"] for row in result.history if not math.isnan(row["episode_return"])
    ]
    assert returns[-1] > returns[0] + 0.08, returns
    assert result.frames == 16 * 32 * 10 and result.frames_per_s > 0


def test_same_seed_same_policy_other_seed_differs():
    cfg = MAPPOConfig(total_frames=16 * 32 * 2, **TINY)
    first, second = train(cfg), train(cfg)
    assert torch.equal(_parameters(first.policy), _parameters(second.policy))
    other = train(MAPPOConfig(total_frames=16 * 32 * 2, seed=1, **TINY))
    assert not torch.equal(_parameters(first.policy), _parameters(other.policy))


def test_checkpoint_and_resume_after_interrupt_is_exact(tmp_path):
    base = dict(TINY, total_frames=16 * 32 * 3, checkpoint_every=1)
    straight = train(MAPPOConfig(log_dir=str(tmp_path / "straight"), **base))
    interrupted = train(MAPPOConfig(log_dir=str(tmp_path / "resumed"), time_limit_s=0.0, **base))
    assert interrupted.frames == 16 * 32  # stopped after one update, checkpointed
    resumed = train(MAPPOConfig(log_dir=str(tmp_path / "resumed"), **base))
    assert resumed.frames == straight.frames and len(resumed.history) == 2
    assert torch.equal(_parameters(straight.policy), _parameters(resumed.policy))
    # Logs, config and the checkpoint itself (safetensors + JSON only).
    rows = (tmp_path / "resumed" / "scalars.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 3 and rows[0].startswith("update,frames")
    config = json.loads((tmp_path / "resumed" / "config.json").read_text())
    assert config["schema"] == "teamdfa.policy/1" and config["mappo"]["scenario"] == "multi_room"
    loaded = load_policy(tmp_path / "resumed")
    # The same function (load_policy folds the conditioning normalization into weights).
    torch.manual_seed(0)
    obs = torch.randn(3, 4, loaded.policy.obs_dim)
    cond = torch.randn(3, 4, loaded.policy.cond_dim)
    with torch.no_grad():
        for net in ("actor_net", "critic_net"):
            want = getattr(resumed.policy, net)(obs, cond, None)
            got = getattr(loaded.policy, net)(obs, cond, None)
            torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    assert resumed.policy.actor_net.cond_shift.abs().sum() > 0  # statistics were set
    # A changed setting refuses to resume into the same folder.
    with pytest.raises(TrainError, match="learning_rate"):
        train(MAPPOConfig(log_dir=str(tmp_path / "resumed"), **dict(base, learning_rate=1e-4)))
    # The checkpoint runs from a natural-language command behind the safety filter.
    stats = rollout_command(
        "Go to the goal.", str(tmp_path / "resumed"), n_episodes=2, max_steps=20
    )
    assert stats.success.shape == (2,) and stats.collisions.sum() == 0
    assert stats.subtask_trace and stats.subtask_trace[0][0] == "Go to goal"


def test_init_starts_from_another_checkpoints_weights(tmp_path):
    base = dict(TINY, total_frames=16 * 32, checkpoint_every=1)
    first = train(MAPPOConfig(log_dir=str(tmp_path / "first"), **base))
    # With a zero learning rate a fine-tune keeps exactly the weights it started from,
    # even with other start states and segment length.
    frozen = dict(base, learning_rate=0.0, segment_steps=32, max_prefix=1)
    same = train(MAPPOConfig(init=str(tmp_path / "first"), **frozen))
    assert torch.equal(_parameters(same.policy), _parameters(first.policy))
    fresh = train(MAPPOConfig(**frozen))
    assert not torch.equal(_parameters(fresh.policy), _parameters(first.policy))
    with pytest.raises(TrainError, match=r"no policy\.safetensors"):
        train(MAPPOConfig(init=str(tmp_path / "missing"), **base))
    with pytest.raises(TrainError, match="shape differs"):
        wide = dict(base, gnn=GNNConfig(hidden=16, head_hidden=(16,)))
        train(MAPPOConfig(init=str(tmp_path / "first"), **wide))
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "policy.safetensors").write_bytes(b"garbage")
    with pytest.raises(TrainError, match="unreadable"):
        train(MAPPOConfig(init=str(tmp_path / "broken"), **base))


def test_bad_config_is_named():
    with pytest.raises(TrainError, match="method"):
        MAPPOConfig(method="magic")
    with pytest.raises(TrainError, match="n_minibatches"):
        MAPPOConfig(n_envs=10, n_minibatches=4)
    with pytest.raises(TrainError, match="runs in"):
        train(MAPPOConfig(**dict(TINY, tasks=("retrieve-flag/red",), total_frames=32)))


@pytest.mark.parametrize("method", ["no-language", "tuned-rewards", "vanilla-rl"])
def test_baselines_train_in_the_same_harness(method):
    cfg = dict(
        TINY,
        scenario="retrieve_flag",
        tasks=("retrieve-flag/red", "retrieve-flag/blue"),
        env_overrides=(),
        max_prefix=2,
        n_envs=4,
    )
    result = train(MAPPOConfig(method=method, total_frames=4 * 32, **cfg))
    assert np.isfinite(result.history[-1]["value_loss"])
    expected = 0 if method != "no-language" else result.policy.cond_dim
    assert result.policy.cond_dim == expected


@pytest.mark.parametrize(
    ("scenario", "overrides"),
    [("multi_room", (("start", "even"),)), ("search_rescue", ())],
)
def test_every_scenario_trains_with_its_whole_task_family(scenario, overrides):
    """Multi-room robots get their start room's command; search-and-rescue uses role views."""
    cfg = MAPPOConfig(
        scenario=scenario,
        env_overrides=overrides,
        n_envs=4,
        rollout_steps=8,
        total_frames=32,
        n_minibatches=2,
        embedder="hashing",
        progress=False,
        gnn=GNNConfig(hidden=8, head_hidden=(8,)),
    )
    result = train(cfg)
    assert result.frames == 32 and np.isfinite(result.history[-1]["value_loss"])


def test_cli_train_rollout_and_report_files(tmp_path, capsys):
    from teamdfa.policies.evaluate import EvalRow, plot_learning_curves, write_report
    from teamdfa.verify.cli import main

    out = tmp_path / "run"
    argv = [
        "train",
        "--scenario",
        "multi_room",
        "--tasks",
        "multi-room/from-room-4",
        "--frames",
        "64",
        "--envs",
        "4",
        "--embedder",
        "hashing",
        "--set",
        "start=room4",
        "-o",
        str(out),
        "--json",
    ]
    assert main(argv) == 0
    assert json.loads(capsys.readouterr().out)["frames"] == 4 * 64
    assert (
        main(["rollout", str(out), "--command", "Head to the goal.", "--steps", "5", "--json"]) == 0
    )
    data = json.loads(capsys.readouterr().out)
    assert data["subtasks_robot0"][0] == [0, "Go to goal"] and data["contacts_per_1000"] == 0
    argv = ["rollout", str(out), "--command", "Head to the goal.", "--steps", "5", "--json"]
    assert main([*argv, "--set", "event_trigger=level"]) == 0
    assert json.loads(capsys.readouterr().out)["subtasks_robot0"][0] == [0, "Go to goal"]
    assert main([*argv, "--set", "event_trigger=pulse"]) == 2
    assert "event_trigger" in capsys.readouterr().err
    assert main([*argv, "--filter", "decentralized"]) == 0
    assert json.loads(capsys.readouterr().out)["contacts_per_1000"] == 0
    assert main([*argv, "--filter", "decentralized", "--no-filter"]) == 2
    assert "not allowed with argument" in capsys.readouterr().err
    assert main(["train", "--set", "oops", "-o", str(tmp_path / "x")]) == 2
    row = EvalRow(
        task="t",
        split="train",
        n_robots=3,
        max_steps=5,
        episodes=1,
        success=1.0,
        mean_steps=3.0,
        contacts_per_1000=0.0,
        recovery=None,
        inference_ms_per_robot=0.1,
        safety=True,
        event_drop=0.0,
    )
    markdown = write_report({"success": [row]}, tmp_path / "eval", "demo")
    assert "| t |" in markdown.read_text()
    assert json.loads((tmp_path / "eval" / "demo.json").read_text())["success"][0]["success"] == 1
    png = plot_learning_curves(
        {"ours": str(out)}, tmp_path / "eval" / "curve.png", "episode_return"
    )
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_cli_eval_compares_methods_side_by_side(tmp_path, capsys):
    """`teamdfa eval A B`: a report per checkpoint, the comparison table (one success
    column per method, rows shared by both), its bar chart and the learning curves."""
    from teamdfa.verify.cli import main

    runs = []
    for method in ("ours", "vanilla-rl"):
        out = tmp_path / method
        argv = ["train", "--scenario", "multi_room", "--tasks", "multi-room/from-room-4",
                "--frames", "64", "--envs", "4", "--embedder", "hashing", "--method", method,
                "--set", "start=room4", "-o", str(out), "--no-progress"]  # fmt: skip
        assert main(argv) == 0
        runs.append(str(out))
    capsys.readouterr()
    report = tmp_path / "cmp"
    argv = ["eval", *runs, "--episodes", "2", "-o", str(report), "--json"]
    assert main(argv) == 0
    data = json.loads(capsys.readouterr().out)
    rows = json.loads((report / "comparison.json").read_text())
    assert len(rows) == 6 and {r["row"] for r in rows} >= {"multi-room room4", "multi-room even"}
    for row in rows:
        assert set(row["success"]) == {"ours", "vanilla-rl"}
        assert all(0.0 <= v <= 1.0 for v in row["success"].values())
    own = json.loads((report / "vanilla-rl" / "multi_room.json").read_text())["configurations"]
    assert [r["success"] for r in own] == [r["success"]["vanilla-rl"] for r in rows]
    assert "| configurations | multi-room room1 |" in (report / "comparison.md").read_text()
    for png in data["plots"]:
        assert Path(png).read_bytes()[:4] == b"\x89PNG"
    assert {Path(p).name for p in data["plots"]} >= {"comparison.png", "learning_success_rate.png"}
    assert main(["eval", runs[0], str(tmp_path / "missing")]) == 2
    assert main(["eval", runs[0], "--aggregate", "xor"]) == 2
    assert "aggregate" in capsys.readouterr().err
    argv = ["eval", runs[0], "--aggregate", "relay", "--episodes", "1", "-o", str(report / "r")]
    assert main([*argv, "--json"]) == 0
    rows = json.loads((report / "r" / "multi_room.json").read_text())["configurations"]
    assert {r["aggregate"] for r in rows} == {"relay"}
    # Multi-room has no team automaton (each robot follows its room's task): no shield.
    argv = ["eval", runs[0], "--shield", "--episodes", "1", "-o", str(report / "s"), "--json"]
    assert main(argv) == 0
    rows = json.loads((report / "s" / "multi_room.json").read_text())["configurations"]
    assert {r["shield"] for r in rows} == {False}
    assert {r["event_trigger"] for r in rows} == {"edge"}
    argv = ["eval", runs[0], "--episodes", "1", "-o", str(report / "l"), "--json"]
    assert main([*argv, "--set", "event_trigger=level"]) == 0
    written = json.loads((report / "l" / "multi_room.json").read_text())
    assert {r["event_trigger"] for r in written["configurations"]} == {"level"}
    # The report says what it was measured with: the --set over the checkpoint's own.
    assert written["run"]["scenario settings"] == {"start": "room4", "event_trigger": "level"}
    assert written["run"]["seed"] == 0 and written["run"]["checkpoint"] == runs[0]
    assert written["run"]["filter"] == "centralized"
    assert {r["safety_mode"] for r in written["configurations"]} == {"centralized"}
    argv_d = ["eval", runs[0], "--episodes", "1", "-o", str(report / "d"), "--json"]
    assert main([*argv_d, "--filter", "decentralized"]) == 0
    rows = json.loads((report / "d" / "multi_room.json").read_text())["configurations"]
    assert {r["safety_mode"] for r in rows} == {"decentralized"}
    assert "scenario settings: start=room4 event_trigger=level" in (
        report / "l" / "multi_room.md"
    ).read_text()
    capsys.readouterr()
    assert main([*argv, "--set", "event_trigger=pulse"]) == 2
    assert "event_trigger must be 'edge' or 'level'" in capsys.readouterr().err
    # A report counts its rows as it goes (the CLI's bar), with the same rows.
    from teamdfa.policies.evaluate import multi_room_report
    from teamdfa.policies.mappo import load_policy

    loaded, calls = load_policy(runs[0]), []
    counted = multi_room_report(loaded, episodes=1, progress=lambda *c: calls.append(c))
    assert calls == [(k, 6) for k in range(1, 7)]
    plain = multi_room_report(loaded, episodes=1)["configurations"]
    assert [r.success for r in counted["configurations"]] == [r.success for r in plain]
    capsys.readouterr()
    assert main(["eval", runs[0], "--episodes", "1", "-o", str(report / "b")]) == 0
    assert "eval ours" in capsys.readouterr().err
    assert main(["eval", runs[0], "--episodes", "1", "-o", str(report / "q"), "--no-progress"]) == 0
    assert "eval ours" not in capsys.readouterr().err
    assert main([*argv, "--set", "colour=red"]) == 2


def test_the_shipped_multi_room_policy_loads_and_solves_room_four():
    """The packaged multi-room policy (ORIGIN.json says how it was trained): from room 4
    (next to the goal) it reaches the goal in every episode, with no contact."""
    from importlib.resources import files

    from teamdfa.policies.evaluate import evaluate_tasks

    folder = files("teamdfa.policies") / "pretrained" / "multi-room"
    origin = json.loads((folder / "ORIGIN.json").read_text())
    assert (
        origin["frames"] > 1_000_000 and "teamdfa train --scenario multi_room" in origin["command"]
    )
    loaded = load_policy(str(folder))
    assert loaded.config.scenario == "multi_room"
    (row,) = evaluate_tasks(
        loaded, ["multi-room"], episodes=4, max_steps=80, env_overrides={"start": "room4"}
    )
    assert row.success == 1.0 and row.contacts_per_1000 == 0.0


def test_the_oracle_rows_bound_what_a_budget_allows_in_search_and_rescue():
    """The scripted true-state team in the evaluation's own episodes: it rescues both
    targets in every family's order within 800 steps, and nothing within 60 (the arena
    is 6 m across at 0.05 m per step): the report's ceiling is measured, not assumed."""
    from importlib.resources import files

    from teamdfa.policies.evaluate import oracle_rows

    loaded = load_policy(str(files("teamdfa.policies") / "pretrained" / "search-rescue"))
    families = ["sar/1-first", "sar/2-first"]
    rows = oracle_rows(loaded, families, episodes=4, max_steps=800, seed=1)
    assert [r.task for r in rows] == families and {r.setting for r in rows} == {"oracle"}
    assert all(r.success == 1.0 and r.violated == 0.0 for r in rows)
    assert all(60 < r.mean_steps < 800 for r in rows)
    short = oracle_rows(loaded, families[:1], episodes=4, max_steps=60, seed=1)
    assert short[0].success == 0.0


def test_the_oracle_takes_the_shorter_carry_route_when_the_order_is_free():
    """``order=None`` (sar/either): per episode, the rescue order whose carry route is
    shortest; a fixed order is kept as given."""
    from teamdfa.envs import make_batched
    from teamdfa.policies.evaluate import OracleRescue

    env = make_batched("search_rescue", n_envs=2, seed=0)
    env.reset(seed=0)
    centre = env.pos[:, ~np.asarray(env.is_scout)].mean(axis=1)
    far = np.array([5.5, 5.5])
    for b, near in ((0, 1), (1, 0)):
        env.target_pos[b, near] = centre[b] + (0.3, 0.0)
        env.bay_pos[b, near] = centre[b] + (0.6, 0.0)
        env.target_pos[b, 1 - near] = far
        env.bay_pos[b, 1 - near] = far - (0.3, 0.0)
    oracle = OracleRescue(env, None)
    oracle.act(None, None, None)
    assert oracle._orders == [(1, 0), (0, 1)]
    fixed = OracleRescue(env, (0, 1))
    fixed.act(None, None, None)
    assert fixed._orders == [(0, 1), (0, 1)]


def test_training_only_augmentations_are_left_out_of_evaluation():
    from teamdfa.automata.library import load_library
    from teamdfa.envs import make_batched
    from teamdfa.policies.evaluate import _task_env
    from teamdfa.policies.rollout import deployment_overrides

    cfg = MAPPOConfig(**{**TINY, "env_overrides": (("start", "room4"), ("open_gates", 1.0))})
    assert deployment_overrides(cfg) == {"start": "room4"}
    training = make_batched("multi_room", n_envs=4, seed=0, **dict(cfg.env_overrides))
    training.reset(seed=0)
    assert training.gate_open.all()  # what training sees
    task = load_library()["multi-room/from-room-4"]
    evaluation = _task_env(cfg, task, episodes=4, max_steps=50)
    assert not evaluation.gate_open.any()


def test_the_task_shield_keeps_the_shipped_policy_from_breaking_the_mutex():
    """The shipped search-and-rescue policy breaks sar/mutex (a scout finds target 2 before
    target 1 is rescued) in these episodes; behind the task shield it does not, and more
    episodes succeed."""
    from importlib.resources import files

    from teamdfa.policies.evaluate import evaluate_tasks

    loaded = load_policy(str(files("teamdfa.policies") / "pretrained" / "search-rescue"))
    rows = {
        shield: evaluate_tasks(
            loaded, ["sar/mutex"], episodes=10, max_steps=800, seed=1, shield=shield
        )[0]
        for shield in (False, True)
    }
    assert rows[False].violated > 0 and not rows[False].shield
    assert rows[True].violated == 0.0 and rows[True].shield
    assert rows[True].success > rows[False].success and rows[True].contacts_per_1000 == 0.0


def test_the_pointer_entropy_bonus_keeps_the_target_choice_spread():
    """``pointer_entropy_coef`` pays for entropy of the pointer head's softmax over the
    candidate targets: with a large bonus the trained softmax is flatter than without."""
    gaussian = GNNConfig(hidden=32, head_hidden=(32,), pointer_sampling=False)
    base = dict(TINY, pointer_head=True, total_frames=16 * 32 * 4, learning_rate=3e-2, gnn=gaussian)

    def spread(coef: float) -> float:
        policy = train(MAPPOConfig(pointer_entropy_coef=coef, **base)).policy.train()
        generator = torch.Generator().manual_seed(0)
        obs = torch.randn(64, 3, policy.obs_dim, generator=generator)
        cond = torch.randn(64, 3, policy.cond_dim, generator=generator)
        with torch.no_grad():
            policy.actor(obs, cond, None)
        logp = torch.log_softmax(policy.actor_net.pointer_logits, dim=-1)
        return float(-(logp.exp() * logp).sum(-1).mean())

    assert spread(1.0) > spread(0.0) + 0.2  # measured: 1.94 against 1.55
    with pytest.raises(TrainError, match="needs pointer_head=true"):
        MAPPOConfig(**dict(TINY, pointer_entropy_coef=0.1))
    with pytest.raises(TrainError, match="pointer_entropy_coef must be a finite number"):
        MAPPOConfig(**dict(base, pointer_entropy_coef=-1.0))


def test_resume_names_the_setting_that_differs_and_reads_older_checkpoints(tmp_path):
    base = dict(TINY, total_frames=16 * 32 * 2, checkpoint_every=1, time_limit_s=0.0)
    train(MAPPOConfig(log_dir=str(tmp_path / "run"), **base))
    config_file = tmp_path / "run" / "config.json"
    config = json.loads(config_file.read_text())
    # A checkpoint from before start_priority and gnn.pointer_sampling were saved.
    del config["mappo"]["start_priority"], config["mappo"]["gnn"]["pointer_sampling"]
    config_file.write_text(json.dumps(config))
    with pytest.raises(TrainError, match=r"config differs in \['gnn.pointer_sampling'\]"):
        train(MAPPOConfig(log_dir=str(tmp_path / "run"), **base))
    older = dict(base, gnn=GNNConfig(hidden=32, head_hidden=(32,), pointer_sampling=False))
    resumed = train(MAPPOConfig(log_dir=str(tmp_path / "run"), **dict(older, time_limit_s=None)))
    assert resumed.frames == 16 * 32 * 2 and len(resumed.history) == 1
    with pytest.raises(TrainError, match=r"config differs in \['gamma'\]"):
        train(MAPPOConfig(log_dir=str(tmp_path / "run"), **dict(older, gamma=0.5)))


def test_scalar_log_keeps_the_columns_a_resumed_run_started_with(tmp_path):
    from teamdfa.policies.mappo import _ScalarLog

    _ScalarLog(tmp_path).write({"update": 1, "frames": 10})
    later = _ScalarLog(tmp_path)  # resumed by a version that logs one scalar more
    later.write({"update": 2, "frames": 20, "worst_start_success": 0.5})
    rows = (tmp_path / "scalars.csv").read_text().split()
    assert rows == ["update,frames", "1,10", "2,20"]
    lines = (tmp_path / "scalars.jsonl").read_text().splitlines()
    assert json.loads(lines[-1])["worst_start_success"] == 0.5
