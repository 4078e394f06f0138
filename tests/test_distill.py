"""Training the distiller: reaches 100% on a tiny library, resumes without losing progress,
evaluates, plots, and runs from the CLI."""

import dataclasses
import json

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from teamdfa.automata.dfa import DFA
from teamdfa.extract.checkpoint import load_model
from teamdfa.extract.dataset import (
    DatasetConfig,
    DatasetError,
    TaskSpec,
    build_dataset,
    load_dataset,
    save_dataset,
)
from teamdfa.extract.distill import TrainConfig, model_config_for, train
from teamdfa.extract.distill_eval import (
    EvalConfig,
    evaluate,
    plot_rollouts,
    predict,
    rollout,
)
from teamdfa.extract.embed import HashingEmbedder
from teamdfa.verify.cli import main

torch.set_num_threads(1)

RED = DFA.from_dict(
    {"find red": {"Red": "switch"}, "switch": {"Switch": "goal", "Lost": "find red"}, "goal": {}},
    events=["Red", "Switch", "Lost"],
    initial="find red",
)
BLUE = DFA.from_dict(
    {
        "find blue": {"Blue": "switch"},
        "switch": {"Switch": "goal", "Lost": "find blue"},
        "goal": {},
    },
    events=["Blue", "Switch", "Lost"],
    initial="find blue",
)
DEFEND = DFA.from_dict(
    {"wide": {"Enemy": "tight"}, "tight": {"Clear": "wide"}},
    events=["Enemy", "Clear"],
    initial="wide",
)
TASKS = [
    TaskSpec(
        "red",
        RED,
        commands=("find the red flag then the switch", "red flag, switch"),
        held_out=("red then switch",),
    ),
    TaskSpec(
        "blue",
        BLUE,
        commands=("find the blue flag then the switch", "blue flag, switch"),
        held_out=("blue then switch",),
    ),
    TaskSpec(
        "defend",
        DEFEND,
        commands=("defend and tighten on enemies", "hold and adapt"),
        held_out=("defend, adapt",),
    ),
]
SHAPE = {"hidden": 24, "command_hidden": (16,), "command_dim": 8}
FAST = TrainConfig(
    steps=600,
    batch_size=32,
    fresh_batch_size=8,
    max_length=20,
    eval_every=50,
    val_long_factor=3,
    val_long_per_task=4,
    progress=False,
    threads=1,
    lr=1e-2,
    # The tiny library's settings predate the from-scratch defaults; kept as measured.
    curriculum_fraction=0.5,
    warmup_fraction=0.03,
    mine_every=0,
    anywhere_relevant_fraction=0.0,
    command_pretrain_steps=0,
)


@pytest.fixture(scope="module")
def data():
    cfg = DatasetConfig(sequences_per_task=120, length=10, heldout_per_task=20, seed=1)
    return build_dataset(TASKS, cfg, embedder=HashingEmbedder(dim=32))


@pytest.fixture(scope="module")
def trained(data):
    return train(FAST, data, model_config=model_config_for(data, **SHAPE))


def test_training_reaches_100_percent(data, trained):
    assert trained.stopped_early
    assert trained.val_sequence_accuracy == 1.0
    report = evaluate(
        trained.model, data, EvalConfig(long_factors=(3,), long_per_task=10, threads=1)
    )
    assert report.splits["train"]["seq_acc"] == 1.0
    assert report.splits["test"]["seq_acc"] == 1.0  # judged on a split never trained on
    assert report.initial["train_commands"] == 1.0
    assert report.parameters == trained.parameters == trained.model.parameter_count()
    assert set(report.splits["test"]["per_task"]) == {"red", "blue", "defend"}
    word = ["No event", "Enemy", "Red", "Switch", "Lost"]
    # "Enemy" self-loops in RED; "Lost" after the goal changes nothing
    expected = ("find red", "find red", "switch", "goal", "goal")
    assert rollout(trained.model, word, data.command_embeddings[0]) == expected


def test_resume_continues_identically(tmp_path, data):
    cfg = TrainConfig(**{**FAST.__dict__, "steps": 90, "checkpoint_every": 30, "patience": 99})
    shape = model_config_for(data, **SHAPE)
    full = train(cfg, data, model_config=shape, output=tmp_path / "full")
    cut = train(
        cfg, data, model_config=shape, output=tmp_path / "cut", should_stop=lambda step: step == 40
    )
    assert cut.interrupted and cut.steps == 40
    resumed = train(cfg, data, output=tmp_path / "cut", resume=True)
    assert resumed.steps == full.steps == 90
    for (name, a), b in zip(
        full.model.state_dict().items(), resumed.model.state_dict().values(), strict=True
    ):
        assert torch.equal(a, b), name
    assert [h["step"] for h in resumed.history] == [h["step"] for h in full.history]
    again = load_model(tmp_path / "cut")
    assert torch.equal(again.decoder.weight, full.model.decoder.weight)


def test_plot_and_cli(tmp_path, data, trained):
    png = plot_rollouts(trained.model, data, tmp_path / "rollouts.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    save_dataset(data, tmp_path / "data")
    code = main(
        [
            "distill",
            str(tmp_path / "data"),
            "-o",
            str(tmp_path / "model"),
            "--steps",
            "20",
            "--hidden",
            "8",
            "--threads",
            "1",
            "--no-progress",
            "--json",
        ]
    )
    assert code == 0
    metrics = json.loads((tmp_path / "model" / "metrics.json").read_text())
    assert metrics["train"]["steps"] == 20
    assert {"train", "val", "test", "heldout"} <= set(metrics["eval"]["splits"])
    assert main(["distill-eval", str(tmp_path / "model"), str(tmp_path / "data"), "--json"]) == 0
    # Re-evaluating replaces the eval section and keeps what training wrote.
    again = json.loads((tmp_path / "model" / "metrics.json").read_text())
    assert again["train"] == metrics["train"] and set(again["eval"]) == set(metrics["eval"])
    assert main(["distill-eval", str(tmp_path / "nowhere"), str(tmp_path / "data")]) == 2


def test_dataset_build_cli(tmp_path, capsys):
    args = [
        "dataset",
        "build",
        "--embedder",
        "hashing",
        "--cache",
        "",
        "--sequences",
        "10",
        "--length",
        "5",
        "--heldout",
        "2",
        "--no-progress",
        "-o",
        str(tmp_path / "d"),
        "--json",
    ]
    code = main(args)
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    assert out["tasks"] >= 17 and out["counts"]["heldout"] == 2 * out["tasks"]
    assert out["val_paraphrases"] == 0
    apart = [*args[:-3], "--val-paraphrases", "3", "-o", str(tmp_path / "v"), "--json"]
    assert main(apart) == 0
    assert json.loads(capsys.readouterr().out)["val_paraphrases"] == 3 * out["tasks"]
    assert main(["dataset", "build", "--library", "nonsense"]) == 2


def test_event_drop_and_long_metrics_are_measured(data, trained):
    report = evaluate(
        trained.model,
        data,
        EvalConfig(long_factors=(2,), long_per_task=5, drop_prob=0.5, threads=1),
    )
    assert report.event_drop["p"] == 0.5 and 0.0 <= report.event_drop["seq_acc"] <= 1.0
    assert report.length["2"]["length"] == 2 * data.length
    assert np.isfinite(report.splits["heldout"]["step_acc"])


def test_misread_paraphrases_are_named_with_their_walks(data, trained):
    # The red task's held-out paraphrase now embeds as a blue training command: its walks
    # start in "find blue", so the report must name it, with the accuracy of its walks.
    held = int(np.flatnonzero(data.command_heldout & (data.command_task == 0))[0])
    blue = int(np.flatnonzero(~data.command_heldout & (data.command_task == 1))[0])
    embeddings = data.command_embeddings.copy()
    embeddings[held] = embeddings[blue]
    swapped = dataclasses.replace(data, command_embeddings=embeddings)
    report = evaluate(trained.model, swapped, EvalConfig(long_factors=(), threads=1))
    rows = swapped.indices("heldout")
    right = (predict(trained.model, swapped, swapped.events[rows], swapped.command[rows])
             == swapped.subtasks[rows]).all(1)  # fmt: skip
    mine = swapped.command[rows] == held
    entry = next(c for c in report.misread_commands if c["command"] == data.command_texts[held])
    assert entry["task"] == "red" and entry["n"] == int(mine.sum())
    assert entry["seq_acc"] == pytest.approx(right[mine].mean()) and entry["seq_acc"] < 0.5
    accuracies = [c["seq_acc"] for c in report.misread_commands]
    assert accuracies == sorted(accuracies) and max(accuracies) < 1.0
    # the listed commands hold every wrong walk of the split
    wrong = sum(round((1 - c["seq_acc"]) * c["n"]) for c in report.misread_commands)
    assert wrong == int((~right).sum()) > 0
    assert "misread: heldout red" in report.summary()


def test_cli_resume_keeps_the_run_settings(tmp_path, data):
    save_dataset(data, tmp_path / "data")
    args = [
        "distill",
        str(tmp_path / "data"),
        "-o",
        str(tmp_path / "m"),
        "--hidden",
        "8",
        "--threads",
        "1",
        "--no-progress",
        "--batch-size",
        "8",
    ]
    assert main([*args, "--steps", "10"]) == 0
    assert (
        main(
            [
                "distill",
                str(tmp_path / "data"),
                "-o",
                str(tmp_path / "m"),
                "--resume",
                "--steps",
                "15",
                "--no-progress",
            ]
        )
        == 0
    )
    saved = json.loads((tmp_path / "m" / "config.json").read_text())
    assert saved["train"]["batch_size"] == 8 and saved["train"]["steps"] == 15
    assert json.loads((tmp_path / "m" / "metrics.json").read_text())["train"]["steps"] == 15


def test_cli_subprocess_smoke():
    import subprocess
    import sys

    done = subprocess.run(
        [sys.executable, "-m", "teamdfa.verify.cli", "distill", "--help"],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert done.returncode == 0 and "--resume" in done.stdout


# ------------------------------------------------------------------ second distiller pass
def _token_model(seed=0, encoder="tokens"):
    from teamdfa.extract.model import Distiller, DistillerConfig

    torch.manual_seed(seed)
    cfg = DistillerConfig(
        events=("a", "b", "No event"),
        subtasks=("s0", "s1"),
        embed_dim=6,
        hidden=10,
        command_hidden=(8,),
        command_dim=4,
        command_encoder=encoder,
        token_dim=6,
    )
    return Distiller(cfg).double()


@pytest.mark.parametrize("encoder", ["tokens", "attention"])
@pytest.mark.parametrize("padding", [0, 1, 7])
def test_token_encoder_ignores_padding(padding, encoder):
    """A command padded (as in a dataset) and alone (as the verifier embeds it) encode alike."""
    model = _token_model(encoder=encoder)
    rng = np.random.default_rng(padding)
    lengths = [3, 5, 1]
    real = [torch.as_tensor(rng.standard_normal((n, 6))) for n in lengths]
    width = max(lengths) + padding
    tokens = torch.zeros(3, width, 6, dtype=torch.float64)
    mask = torch.zeros(3, width, dtype=torch.bool)
    for i, t in enumerate(real):
        tokens[i, : len(t)] = t
        mask[i, : len(t)] = True
    command = torch.as_tensor(rng.standard_normal((3, 6)))
    batched = model.encode_command(command, tokens, mask)
    for i, t in enumerate(real):
        alone = model.encode_command(command[i : i + 1], t[None], torch.ones(1, len(t), dtype=bool))
        torch.testing.assert_close(batched[i : i + 1], alone, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("encoder", ["tokens", "attention"])
def test_token_encoder_in_passes_matches_one_pass(monkeypatch, encoder):
    """A table larger than one pass (`TOKEN_PASS` commands) encodes in passes, with and
    without `rows=`, to what one pass gives, gradients included: a 1,000-task table read
    at once took 11 GB."""
    from teamdfa.extract import model as model_module

    model = _token_model(encoder=encoder)
    rng = np.random.default_rng(3)
    lengths = rng.integers(1, 8, size=11)
    tokens = torch.as_tensor(rng.standard_normal((11, 8, 6)))
    mask = torch.as_tensor(np.arange(8)[None] < lengths[:, None])
    command = torch.as_tensor(rng.standard_normal((11, 6)))
    rows = torch.as_tensor([4, 0, 10, 4, 7, 2, 2, 9, 1, 3, 5, 6, 8, 0])

    def encode():
        model.zero_grad()
        whole = model.encode_command(command, tokens, mask)
        picked = model.encode_command(command[rows], tokens, mask, rows=rows)
        (whole.sum() + picked.square().sum()).backward()
        return whole, picked, [p.grad.clone() for p in model.token_projection.parameters()]

    once = encode()
    monkeypatch.setattr(model_module, "TOKEN_PASS", 3)
    passes = encode()
    for a, b in zip(once[:2] + tuple(once[2]), passes[:2] + tuple(passes[2]), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_confusable_pairs_in_blocks_match_the_whole_matrix(monkeypatch):
    """`_confusable` compares commands a block of rows at a time (the whole matrix of a
    1,000-task library is 2.7 GB) and finds the same task pairs and cosines."""
    import types

    from teamdfa.extract import distill_eval

    rng = np.random.default_rng(0)
    centers = rng.standard_normal((6, 8))
    owner = np.repeat(np.arange(6), 5)
    vectors = centers[owner] + 0.02 * rng.standard_normal((30, 8))
    vectors[7] = vectors[21] + 1e-3  # task 1 and task 4 share a command
    data = types.SimpleNamespace(
        command_embeddings=vectors, command_task=owner, task_ids=[f"t{i}" for i in range(6)]
    )
    unit = vectors / np.linalg.norm(vectors, axis=1, keepdims=True)
    similarity = unit @ unit.T
    expected = {}
    for a in range(30):
        for b in range(30):
            if owner[a] < owner[b] and similarity[a, b] >= 0.98:
                key = (f"t{owner[a]}", f"t{owner[b]}")
                expected[key] = max(expected.get(key, -1.0), similarity[a, b])
    assert ("t1", "t4") in expected
    for rows in (1024, 4, 1):
        monkeypatch.setattr(distill_eval, "_SIMILARITY_ROWS", rows)
        got = {p["tasks"]: p["max_cosine"] for p in distill_eval._confusable(data, None, 0.98)}
        assert got.keys() == expected.keys()
        assert all(abs(got[k] - expected[k]) < 1e-12 for k in got)


@pytest.mark.parametrize("encoder", ["tokens", "attention"])
def test_token_encoders_read_word_order(encoder):
    """Two commands with the same tokens in another order encode apart (a pooled sentence
    embedding nearly cannot tell "red then blue" from "blue then red")."""
    model = _token_model(encoder=encoder)
    tokens = torch.as_tensor(np.random.default_rng(0).standard_normal((1, 5, 6)))
    swapped = tokens[:, [0, 3, 2, 1, 4]]
    mask = torch.ones(1, 5, dtype=torch.bool)
    command = torch.zeros(1, 6, dtype=torch.float64)
    a, b = model.encode_command(command, tokens, mask), model.encode_command(command, swapped, mask)
    assert (a - b).abs().max() > 1e-4


def test_attention_encoder_config_is_checked():
    from teamdfa.extract.model import COMMAND_ENCODERS, DistillerConfig

    with pytest.raises(ValueError, match="token_heads"):
        DistillerConfig(events=("a",), subtasks=("s",), command_encoder="attention",
                        token_dim=6, token_heads=4)  # fmt: skip
    with pytest.raises(ValueError, match="command_encoder must be one of mlp, tokens, attention"):
        DistillerConfig(events=("a",), subtasks=("s",), command_encoder="lstm")
    import argparse

    from teamdfa.extract.cli import register

    commands = argparse.ArgumentParser().add_subparsers()
    register(commands)
    distill = commands.choices["distill"]
    choices = next(a.choices for a in distill._actions if a.dest == "encoder")
    assert tuple(choices) == COMMAND_ENCODERS  # the CLI lists them without importing torch


def test_float16_token_storage_trains_and_predicts_like_float32(tmp_path):
    """``DatasetConfig.token_dtype="float16"`` halves the token table; training, prediction
    and the saved dataset read it, and a model decodes the same on either storage."""
    from teamdfa.extract.distill_eval import predict

    cfg = DatasetConfig(sequences_per_task=60, length=10, heldout_per_task=10, seed=1,
                        token_embeddings=True)  # fmt: skip
    full = build_dataset(TASKS, cfg, embedder=HashingEmbedder(dim=32))
    half = build_dataset(TASKS, dataclasses.replace(cfg, token_dtype="float16"),
                         embedder=HashingEmbedder(dim=32))  # fmt: skip
    assert half.command_tokens.dtype == np.float16
    assert half.command_tokens.nbytes * 2 == full.command_tokens.nbytes
    save_dataset(half, tmp_path / "half")
    assert load_dataset(tmp_path / "half").command_tokens.dtype == np.float16
    fast = TrainConfig(**{**FAST.__dict__, "steps": 150})
    model = train(fast, half, model_config=model_config_for(half, command_encoder="tokens",
                                                            **SHAPE)).model  # fmt: skip
    rows = full.indices("test")
    on_half = predict(model, half, half.events[rows], half.command[rows])
    on_full = predict(model, full, full.events[rows], full.command[rows])
    assert (on_half == on_full).mean() >= 0.99
    with pytest.raises(DatasetError, match="token_dtype"):
        build_dataset(TASKS, dataclasses.replace(cfg, token_dtype="int8"),
                      embedder=HashingEmbedder(dim=32))  # fmt: skip


def test_gates_reproduce_the_gru_step():
    """``x_k = (1 - z_k) n_k + z_k x_{k-1}`` with the gates recomputed from the weights."""
    model = _token_model(1)
    events = model.one_hot(torch.tensor([[2, 0, 1, 1, 0]]))
    projected = torch.randn(1, 4, dtype=torch.float64)
    _, hidden = model(events, None, projected=projected)
    inputs = torch.cat([events, projected[:, None].expand(1, 5, 4)], dim=-1)
    previous = torch.cat([model.initial_state.expand(1, 1, -1), hidden[:, :-1]], dim=1)
    _, update, candidate = model.gates(inputs, previous)
    torch.testing.assert_close((1 - update) * candidate + update * previous, hidden)


@pytest.mark.parametrize("levels", [1, 2, 8])
def test_quantized_state_is_on_the_grid_and_trains_straight_through(levels):
    """``state_levels = L``: every hidden state is the GRU step rounded to k / L (the same
    gates as the continuous cell), and the rounding passes gradients unchanged."""
    model = _token_model(levels)
    model.config = dataclasses.replace(model.config, state_levels=levels)
    events = model.one_hot(torch.tensor([[2, 0, 1, 1, 0, 2, 1]]))
    projected = torch.randn(1, 4, dtype=torch.float64, requires_grad=True)
    logits, hidden = model(events, None, projected=projected)
    assert torch.equal(hidden * levels, torch.round(hidden * levels))
    inputs = torch.cat([events, projected[:, None].expand(1, 7, 4)], dim=-1)
    previous = torch.cat([model.initial_state.expand(1, 1, -1), hidden[:, :-1]], dim=1)
    _, update, candidate = model.gates(inputs, previous)
    step = (1 - update) * candidate + update * previous
    torch.testing.assert_close(hidden, torch.round(step * levels) / levels)
    logits.sum().backward()
    assert model.gru.weight_ih_l0.grad.abs().sum() > 0 and projected.grad.abs().sum() > 0
    no_logits, no_hidden = model(events[:, :0], None, projected=projected)
    assert no_logits.shape == (1, 0, 2) and no_hidden.shape == (1, 0, 10)


def test_self_loop_drift_of_a_quantized_state_is_taken_before_the_rounding():
    """On steps that keep the spec state, the drift is the cell's value against x_{k-1}
    (what decides whether the rounding lands back on x_{k-1}), so it has a gradient even
    where the rounded states are already equal; steps that move the spec are free."""
    from teamdfa.extract.distill import _self_loop_drift

    model = _token_model(3)
    model.config = dataclasses.replace(model.config, state_levels=1)
    events = model.one_hot(torch.tensor([[2, 0, 1, 1, 0, 0]]))
    projected = torch.randn(1, 4, dtype=torch.float64)
    _, hidden = model(events, None, projected=projected)
    states = np.array([[0, 0, 1, 1, 1, 2]])
    drift = _self_loop_drift(model, events, projected, hidden, None, states)
    inputs = torch.cat([events, projected[:, None].expand(1, 6, 4)], dim=-1)
    previous = torch.cat([model.initial_state.expand(1, 1, -1), hidden[:, :-1]], dim=1)
    _, z, n = model.gates(inputs, previous)
    value = (1 - z) * n + z * previous
    per_step = (value - previous).pow(2).sum(-1)[0, 1:]
    keep = torch.tensor([1.0, 0.0, 1.0, 1.0, 0.0], dtype=torch.float64)
    torch.testing.assert_close(drift, (keep * per_step).sum() / 5)
    drift.backward()
    assert model.gru.weight_ih_l0.grad.abs().sum() > 0


def test_state_levels_are_a_power_of_two_and_saved(tmp_path, data):
    from teamdfa.extract.checkpoint import save_model
    from teamdfa.extract.model import Distiller

    with pytest.raises(ValueError, match="power of two"):
        model_config_for(data, state_levels=3)
    model = Distiller(model_config_for(data, **SHAPE, state_levels=2))
    save_model(model, tmp_path / "m")
    assert load_model(tmp_path / "m").config.state_levels == 2
    save_dataset(data, tmp_path / "d")
    out = tmp_path / "bad"
    assert main(["distill", str(tmp_path / "d"), "-o", str(out), "--state-levels", "3"]) == 2
    assert not out.exists()


def test_fine_tune_quantizes_the_init_model(tmp_path, data, trained):
    """``--init M --state-levels L``: the fine-tuned model keeps M's weights as its start
    and rounds its state; the result's hidden states are grid points."""
    cfg = dataclasses.replace(FAST, steps=30, eval_every=10)
    result = train(cfg, data, init=trained.output or _saved(trained, tmp_path), state_levels=1,
                   output=tmp_path / "q")  # fmt: skip
    model = load_model(tmp_path / "q")
    assert model.config.state_levels == 1 and result.model.config.state_levels == 1
    rows = data.indices("test")[:16]
    command = torch.as_tensor(data.command_embeddings[data.command[rows]], dtype=torch.float32)
    with torch.no_grad():
        _, hidden = model(model.one_hot(torch.as_tensor(data.events[rows])), command)
    assert torch.equal(hidden, torch.round(hidden))


def test_freeze_command_trains_the_cell_only(tmp_path, data, trained):
    cfg = dataclasses.replace(FAST, steps=20, eval_every=10, freeze_command=True)
    init = _saved(trained, tmp_path)
    before = load_model(init).state_dict()
    after = train(cfg, data, init=init).model.state_dict()
    for name, value in after.items():
        same = torch.equal(value, before[name])
        assert same == name.startswith("command_mlp."), name


def _saved(trained, tmp_path):
    from teamdfa.extract.checkpoint import save_model

    save_model(trained.model, tmp_path / "init")
    return tmp_path / "init"


def test_saturation_penalty_saturates_hidden_states(data, trained):
    """The certification-oriented option: hidden states end nearer the cube's corners."""
    cfg = TrainConfig(**{**FAST.__dict__, "saturation_weight": 0.5, "patience": 99})
    saturated = train(cfg, data, model_config=model_config_for(data, **SHAPE))
    rows = data.indices("test")

    def unsaturation(model):
        with torch.no_grad():
            _, hidden = model(
                model.one_hot(torch.as_tensor(data.events[rows])),
                torch.as_tensor(data.command_embeddings[data.command[rows]]),
            )
        return float((1 - hidden.pow(2)).mean())

    assert unsaturation(saturated.model) < 0.5 * unsaturation(trained.model)
    report = evaluate(saturated.model, data, EvalConfig(long_factors=(3,), threads=1))
    assert report.splits["test"]["seq_acc"] == 1.0
    assert saturated.cpu_s > 0 and "cpu_s" in saturated.history[-1]


def test_contraction_term_is_the_jacobian_gain():
    """The finite-difference gain matches |J v|^2 from autograd (v drawn with the same seed)."""
    from teamdfa.extract.distill import _attractor_terms

    model = _token_model(2)
    events = model.one_hot(torch.tensor([[2, 0, 1]]))
    projected = torch.randn(1, 4, dtype=torch.float64)
    _, hidden = model(events, None, projected=projected)
    torch.manual_seed(5)
    _, gain = _attractor_terms(model, events, projected, hidden, target=0.0)
    torch.manual_seed(5)
    previous = torch.cat([model.initial_state.expand(1, 1, -1), hidden[:, :-1]], dim=1)
    direction = torch.randn_like(previous)
    direction = direction / direction.norm(dim=-1, keepdim=True)
    inputs = torch.cat([events, projected[:, None].expand(1, 3, 4)], dim=-1)

    def cell(x):
        _, z, n = model.gates(inputs, x)
        return (1 - z) * n + z * x

    _, jv = torch.func.jvp(cell, (previous,), (direction,))
    torch.testing.assert_close(gain, jv.pow(2).sum(-1).mean(), rtol=0.05, atol=1e-4)


def test_update_excess_is_the_update_gate_above_its_cap():
    from teamdfa.extract.distill import _update_excess

    model = _token_model(2)
    projected = torch.randn(1, 4, dtype=torch.float64)
    events = model.one_hot(torch.tensor([[2, 0, 1, 1]]))
    _, hidden = model(events, None, projected=projected)
    previous = torch.cat([model.initial_state.expand(1, 1, -1), hidden[:, :-1]], dim=1)
    inputs = torch.cat([events, projected[:, None].expand(1, 4, 4)], dim=-1)
    _, update, _ = model.gates(inputs, previous)
    assert _update_excess(model, events, projected, hidden, None, 1.0) == 0.0
    for cap in (0.0, float(update.median())):
        expected = torch.relu(update - cap).pow(2).mean()
        torch.testing.assert_close(_update_excess(model, events, projected, hidden, None, cap),
                                   expected)  # fmt: skip
    # Its gradient closes the update gates: it lowers the update-gate biases.
    model.zero_grad()
    _update_excess(model, events, projected, hidden.detach(), None, 0.0).backward()
    size = model.config.hidden
    assert (model.gru.bias_hh_l0.grad[size : 2 * size] >= 0).all()
    assert model.gru.bias_hh_l0.grad[size : 2 * size].abs().sum() > 0


@pytest.mark.parametrize(
    ("field", "value"),
    [("update_cap_weight", -1.0), ("saturation_weight", float("nan")), ("box_weight", -0.1),
     ("update_cap", 1.5), ("update_cap", -0.2)],
)  # fmt: skip
def test_bad_penalty_settings_are_named(field, value, tmp_path, data):
    from teamdfa.extract.distill import TrainConfigError

    with pytest.raises(TrainConfigError, match=field):
        TrainConfig(**{field: value})
    save_dataset(data, tmp_path / "d")
    flag = "--" + field.replace("_", "-")
    done = main(["distill", str(tmp_path / "d"), "-o", str(tmp_path / "m"), flag, str(value)])
    assert done != 0 and not (tmp_path / "m").exists()


def test_penalties_after_a_prefix_start_where_the_prefix_left_the_state():
    """A part that starts after a no-gradient prefix (burn-in, hard words): the saturation
    term's candidates at step 0 are computed from that start, not from ``x_init``."""
    from teamdfa.extract.distill import _attractor_terms

    model = _token_model(2)
    projected = torch.randn(1, 4, dtype=torch.float64)
    _, prefix = model(model.one_hot(torch.tensor([[1, 1, 0]])), None, projected=projected)
    start = prefix[:, -1]
    events = model.one_hot(torch.tensor([[2, 0, 1]]))
    _, hidden = model(events, None, start, projected=projected)
    unsaturated, _ = _attractor_terms(model, events, projected, hidden, 0.0, start=start)
    previous = torch.cat([start[:, None], hidden[:, :-1]], dim=1)
    inputs = torch.cat([events, projected[:, None].expand(1, 3, 4)], dim=-1)
    _, _, candidate = model.gates(inputs, previous)
    expected = (1 - hidden.pow(2)).mean() + (1 - candidate.pow(2)).mean()
    torch.testing.assert_close(unsaturated, expected)
    stale, _ = _attractor_terms(model, events, projected, hidden, 0.0)
    assert not torch.allclose(stale, expected)  # x_init in place of the start differs


def test_box_gain_uses_the_exact_jacobian():
    """``_jacobian`` equals autograd's Jacobian of the cell; the linf penalty is its
    row sums of |J| above the target."""
    from teamdfa.extract.distill import _attractor_terms, _jacobian

    model = _token_model(2)
    events = model.one_hot(torch.tensor([[2, 0, 1]]))
    projected = torch.randn(1, 4, dtype=torch.float64)
    _, hidden = model(events, None, projected=projected)
    previous = torch.cat([model.initial_state.expand(1, 1, -1), hidden[:, :-1]], dim=1)[0]
    inputs = torch.cat([events, projected[:, None].expand(1, 3, 4)], dim=-1)[0]

    def cell(x, k):
        _, z, n = model.gates(inputs[k], x)
        return (1 - z) * n + z * x

    exact = _jacobian(model, inputs, previous)
    for k in range(3):
        auto = torch.func.jacrev(cell)(previous[k], k)
        torch.testing.assert_close(exact[k], auto, rtol=1e-6, atol=1e-9)
    rows = exact.detach().abs().sum(-1)
    rng = np.random.default_rng(0)
    _, gain = _attractor_terms(model, events, projected, hidden, 0.5, "linf", 10**6, rng)
    excess = torch.relu(rows - 0.5).sum(-1)  # per step; the penalty averages draws of it
    gain = float(gain.detach())
    assert float(excess.min()) - 1e-12 <= gain <= float(excess.max()) + 1e-12
    _, zero = _attractor_terms(
        model, events, projected, hidden, float(rows.max()) + 1, "linf", 64, rng
    )
    assert float(zero.detach()) == 0.0


def test_attractor_penalty_collapses_each_state_to_a_point(data, trained):
    """Hidden states of one (task, spec state) end much closer together, accuracy kept."""
    from teamdfa.extract.distill import _spread

    cfg = TrainConfig(**{**FAST.__dict__, "attractor_weight": 0.5, "patience": 99})
    tight = train(cfg, data, model_config=model_config_for(data, **SHAPE))
    rows = data.indices("test")
    states, _ = data.walk.run(data.task[rows], data.events[rows])
    groups = data.task[rows][:, None] * data.walk.table.shape[1] + states

    def spread(model):
        with torch.no_grad():
            _, hidden = model(
                model.one_hot(torch.as_tensor(data.events[rows])),
                torch.as_tensor(data.command_embeddings[data.command[rows]]),
            )
        return float(_spread(hidden, groups))

    assert spread(tight.model) < 0.25 * spread(trained.model)
    report = evaluate(tight.model, data, EvalConfig(long_factors=(3,), threads=1))
    assert report.splits["test"]["seq_acc"] == 1.0


def test_spread_is_the_within_group_variance():
    from teamdfa.extract.distill import _spread

    hidden = torch.tensor([[[0.0, 0.0], [2.0, 0.0], [5.0, 5.0]]])
    groups = np.array([[3, 3, 9]])
    assert float(_spread(hidden, groups)) == pytest.approx((1 + 1 + 0) / 3)


def test_mining_keeps_exactly_the_walks_the_model_gets_wrong(data):
    """An untrained model: the mined walks are wrong somewhere, the rest right everywhere;
    the buffer survives a checkpoint round trip."""
    from teamdfa.extract.distill import _command_table, _HardBuffer, _mine

    model = train(
        TrainConfig(**{**FAST.__dict__, "steps": 1}),
        data,
        model_config=model_config_for(data, **SHAPE),
    ).model
    cfg = TrainConfig(**{**FAST.__dict__, "mine_walks": 64, "event_drop_prob": 0.0})
    rng = np.random.default_rng(0)
    tensors = (torch.as_tensor(data.command_embeddings), None, None)
    mined = _mine(cfg, model, data, rng, 0, _command_table(data), tensors)
    assert 0 < len(mined.task) <= 64
    with torch.no_grad():
        logits, _ = model(
            model.one_hot(torch.as_tensor(mined.events)),
            tensors[0][torch.as_tensor(mined.command)],
        )
    assert (logits.argmax(-1).numpy() != mined.targets).any(1).all()
    buffer = _HardBuffer(capacity=len(mined.task) + 5)
    buffer.add(mined)
    buffer.add(mined)  # over capacity: the oldest chunk goes
    assert len(buffer) == len(mined.task)
    again = _HardBuffer.from_aux(buffer.capacity, buffer.to_aux())
    sample = again.sample(np.random.default_rng(1), 7)
    assert sample.events.shape == (7, mined.events.shape[1])


def test_a_small_logit_budget_changes_passes_not_answers(data, monkeypatch):
    """Prediction, validation and mining split their walks into passes of bounded logits
    (a 1,000-task library would otherwise ask for 10 GB at once): the same answers."""
    from teamdfa.extract import distill_eval
    from teamdfa.extract.distill import _command_table, _mine

    half_trained = TrainConfig(**{**FAST.__dict__, "steps": 60})
    model = train(half_trained, data, model_config=model_config_for(data, **SHAPE)).model
    rows = data.indices("test")
    cfg = TrainConfig(**{**FAST.__dict__, "mine_walks": 96, "event_drop_prob": 0.0})
    tensors = (torch.as_tensor(data.command_embeddings), None, None)

    def run():
        predicted = distill_eval.predict(model, data, data.events[rows], data.command[rows])
        mined = _mine(cfg, model, data, np.random.default_rng(0), 5, _command_table(data),
                      tensors, length=30)  # fmt: skip
        return predicted, mined

    whole = run()
    assert 0 < len(whole[1].task) < 96  # some walks right, some wrong
    steps_x_classes = 30 * data.n_subtasks
    monkeypatch.setattr(distill_eval, "_LOGIT_BUDGET", 7 * steps_x_classes)  # 7 rows a pass
    assert distill_eval.rows_per_pass(model, 30) == 7
    split = run()
    assert np.array_equal(whole[0], split[0])
    assert all(np.array_equal(a, b) for a, b in zip(whole[1], split[1], strict=True))


def test_fine_tune_with_mining_from_the_cli(tmp_path, data, trained):
    """`--init` starts from a model's weights; mining runs and is logged in the history."""
    from teamdfa.extract.checkpoint import save_model

    save_dataset(data, tmp_path / "ds")
    save_model(trained.model, tmp_path / "base")
    code = main(
        [
            "distill",
            str(tmp_path / "ds"),
            "-o",
            str(tmp_path / "ft"),
            "--init",
            str(tmp_path / "base"),
            "--steps",
            "40",
            "--eval-every",
            "20",
            "--mine-every",
            "10",
            "--mine-walks",
            "32",
            "--hard-batch-size",
            "8",
            "--attractor-weight",
            "0.1",
            "--threads",
            "1",
            "--no-progress",
            "--json",
        ]
    )
    assert code == 0
    history = json.loads((tmp_path / "ft" / "metrics.json").read_text())["train"]["history"]
    assert {"mined_wrong", "hard_buffer"} <= set(history[-1])
    assert history[0]["val_seq"] == 1.0  # started from the trained weights, not from scratch


def test_burn_in_walks_continue_from_the_prefix(data):
    """A burn-in walk's targets and states continue the spec run of its prefix."""
    from teamdfa.extract.distill import _command_table, _fresh_walks

    cfg = TrainConfig(**{**FAST.__dict__, "burn_in": 30, "event_drop_prob": 0.0})
    rng = np.random.default_rng(3)
    batch = _fresh_walks(cfg, data, rng, 0, _command_table(data), n=16)
    assert batch.prefix.shape[0] == 16 and batch.prefix.shape[1] > 0  # seed 3: 21 steps
    full = np.concatenate([batch.prefix, batch.events], axis=1)
    states, targets = data.walk.run(batch.task, full)
    assert (states[:, batch.prefix.shape[1] :] == batch.states).all()
    assert (targets[:, batch.prefix.shape[1] :] == batch.targets).all()
    result = train(
        TrainConfig(**{**FAST.__dict__, "steps": 30, "burn_in": 40, "mine_every": 10}),
        data,
        model_config=model_config_for(data, **SHAPE),
    )
    assert result.steps == 30 and np.isfinite(result.history[-1]["loss"])


def test_anywhere_relevant_walks_repeat_events_that_matter_elsewhere(data):
    """With every step guided: D's walks only take events that move the current state;
    verifier-like walks take events that move the task from some state, including ones
    that self-loop where they are taken (e.g. "Lost" before the flag)."""
    from teamdfa.extract.distill import _command_table, _fresh_walks

    table = data.walk.table
    for anywhere, expect_self_loops in ((0.0, False), (1.0, True)):
        cfg = TrainConfig(
            **{
                **FAST.__dict__,
                "anywhere_relevant_fraction": anywhere,
                "event_drop_prob": 0.0,
                "max_length": 30,
            }
        )
        rng = np.random.default_rng(0)
        batch = _fresh_walks(cfg, data, rng, 10_000, _command_table(data), n=200, relevant=1.0)
        previous = batch.states[:, :-1]  # the state each later step is taken in
        taken = batch.events[:, 1:]
        moved = batch.states[:, 1:] != previous
        moves_anywhere = np.stack(
            [
                (
                    table[t, : data.walk.n_states[t]] != np.arange(data.walk.n_states[t])[:, None]
                ).any(0)
                for t in range(data.n_tasks)
            ]
        )
        can_move = (table[batch.task[:, None], previous] != previous[..., None]).any(-1)
        # where the state can move, every step is guided: never an irrelevant event
        assert moves_anywhere[batch.task[:, None], taken][can_move].all()
        if not expect_self_loops:
            assert moved[can_move].all()
        else:
            assert not moved[can_move].all()


def test_hard_words_seed_every_batch_with_the_known_counterexamples(tmp_path, data, trained):
    """Words from a verify report or a plain list: each drawn row replays its word, then
    a walk; a long word's early part becomes a no-gradient prefix; bad files are clear
    errors; a fine-tune from the CLI reads them."""
    from teamdfa.extract.dataset import DatasetError
    from teamdfa.extract.distill import _command_table, _hard_word_walks, load_hard_words

    report = {
        "tasks": [
            {"task_id": "red", "counterexample": {"word": ["Red", "Lost", "Lost"]}},
            {"task_id": "blue", "counterexample": {"word": ["Red"], "replay_confirmed": False}},
            {"task_id": "defend", "counterexample": None},
        ]
    }
    (tmp_path / "report.json").write_text(json.dumps(report))
    words = load_hard_words(tmp_path / "report.json", data)
    assert words.task.tolist() == [0]  # the unconfirmed and the missing ones are skipped
    # With --certify: every counterexample word of the certificate searches, too.
    report["certification"] = {"results": [
        {"task_id": "blue", "counterexamples": [["Blue", "Lost"], ["Lost"]]},
        {"task_id": "red", "counterexamples": []},
    ]}  # fmt: skip
    (tmp_path / "report.json").write_text(json.dumps(report))
    words = load_hard_words(tmp_path / "report.json", data)
    assert words.task.tolist() == [0, 1, 1] and words.lengths.tolist() == [4, 3, 2]
    report["certification"]["results"][0]["counterexamples"] = [5]
    (tmp_path / "bad.json").write_text(json.dumps(report))
    with pytest.raises(DatasetError, match="malformed verify report"):
        load_hard_words(tmp_path / "bad.json", data)
    long_word = ["Enemy", "Clear"] * 30
    listed = [{"task": "red", "word": ["Red", "Lost"]}, {"task": "defend", "word": long_word}]
    (tmp_path / "list.json").write_text(json.dumps(listed))
    words = load_hard_words(tmp_path / "list.json", data)
    assert words.lengths.tolist() == [3, 61]
    cfg = TrainConfig(**{**FAST.__dict__, "hard_words_batch_size": 6})
    rng = np.random.default_rng(0)
    seen_long = seen_short = False
    for _ in range(20):
        batch = _hard_word_walks(cfg, data, rng, words, _command_table(data))
        full = np.concatenate([batch.prefix, batch.events], axis=1)
        states, targets = data.walk.run(batch.task, full)
        assert (targets[:, batch.prefix.shape[1] :] == batch.targets).all()
        assert (states[:, batch.prefix.shape[1] :] == batch.states).all()
        for row, task in zip(full, batch.task, strict=True):
            k = int(np.flatnonzero(words.task == task)[0])
            assert (row[: words.lengths[k]] == words.events[k, : words.lengths[k]]).all()
        if batch.prefix.shape[1]:
            seen_long = True
            assert batch.prefix.shape[1] == 61 - data.length and (batch.task == 2).all()
        else:
            seen_short = True
    assert seen_long and seen_short
    for bad, message in (
        ([{"task": "nope", "word": ["Red"]}], "unknown task"),
        ([{"task": "red", "word": ["Red+Lost"]}], "not one model event"),
        ([], "no word"),
    ):
        (tmp_path / "bad.json").write_text(json.dumps(bad))
        with pytest.raises(DatasetError, match=message):
            load_hard_words(tmp_path / "bad.json", data)
    from teamdfa.extract.checkpoint import save_model

    save_dataset(data, tmp_path / "ds")
    save_model(trained.model, tmp_path / "base")
    argv = ["distill", str(tmp_path / "ds"), "-o", str(tmp_path / "ft"), "--init"]
    argv += [str(tmp_path / "base"), "--steps", "10", "--eval-every", "10", "--threads", "1"]
    argv += ["--hard-words", str(tmp_path / "list.json"), "--anywhere-relevant", "0.5"]
    assert main([*argv, "--no-progress", "--json"]) == 0
    saved = json.loads((tmp_path / "ft" / "config.json").read_text())["train"]
    assert saved["hard_words"] == str(tmp_path / "list.json")
    assert saved["anywhere_relevant_fraction"] == 0.5


def test_token_dropout_keeps_a_nonempty_prefix_in_order():
    from teamdfa.extract.distill import _drop_tokens

    rng = np.random.default_rng(0)
    tokens = torch.arange(4 * 6, dtype=torch.float32).reshape(4, 6, 1)
    mask = torch.tensor([[True] * 6, [True] * 3 + [False] * 3, [True] + [False] * 5, [True] * 6])
    same, same_mask = _drop_tokens(rng, tokens, mask, 0.0)
    assert torch.equal(same, tokens) and torch.equal(same_mask, mask)
    for _ in range(20):
        moved, kept = _drop_tokens(rng, tokens, mask, 0.6)
        assert kept.any(1).all()
        lengths = kept.sum(1)
        assert torch.equal(kept, torch.arange(6)[None, :] < lengths[:, None])  # a prefix
        for row in range(4):
            values = moved[row, : lengths[row], 0]
            assert (values[1:] > values[:-1]).all()  # original order
            assert mask[row][(values - 6 * row).long()].all()  # only real tokens


def test_predict_caps_the_logits_it_holds(data, trained, monkeypatch):
    """A large library's long walks are decoded in row batches that fit the logit budget;
    the predictions do not depend on the batching."""
    from teamdfa.extract import distill_eval

    rows = data.indices("test")[:40]
    whole = distill_eval.predict(trained.model, data, data.events[rows], data.command[rows])
    monkeypatch.setattr(distill_eval, "_LOGIT_BUDGET", 3 * data.events.shape[1])
    calls = []
    forward = type(trained.model).forward

    def counted(self, *args, **kwargs):
        calls.append(args[0].shape[0])
        return forward(self, *args, **kwargs)

    monkeypatch.setattr(type(trained.model), "forward", counted)
    capped = distill_eval.predict(trained.model, data, data.events[rows], data.command[rows])
    np.testing.assert_array_equal(capped, whole)
    n_classes = len(trained.model.config.subtasks)
    assert max(calls) == max(1, 3 // n_classes) and sum(calls) == len(rows)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10**6), eps=st.floats(1e-3, 0.5))
def test_box_image_encloses_the_step_as_the_verifier_does(seed, eps):
    """The certified-training term's interval image contains the GRU step of every point
    of the box and equals the verifier's enclosure (which only adds rounding margins)."""
    from teamdfa.extract.distill import _box_image
    from teamdfa.verify._bounds import CellWeights, interval_step

    model = _token_model(seed % 97)
    rng = np.random.default_rng(seed)
    x = torch.as_tensor(rng.uniform(-1, 1, size=(3, 10)))
    letters = np.eye(3)[rng.integers(0, 3, size=3)]
    command = rng.normal(size=4)
    u = torch.as_tensor(np.concatenate([letters, np.broadcast_to(command, (3, 4))], 1))
    with torch.no_grad():
        lo, hi = (t.numpy() for t in _box_image(model, x, u, eps))
    points = x.numpy()[:, None] + rng.uniform(-eps, eps, size=(3, 200, 10))
    points[:, 0] = x.numpy() - eps  # the corners too
    points[:, 1] = x.numpy() + eps
    cell = CellWeights.from_model(model)
    gates = cell.input_gates(letters, command)
    for row in range(3):
        images = cell.step(points[row], np.broadcast_to(gates[row], (200, gates.shape[1])))
        assert np.all(images >= lo[row] - 1e-12) and np.all(images <= hi[row] + 1e-12)
        center, radius = cell.input_gate_bounds(letters[row : row + 1], command, None, 2.0**-53)
        v_lo, v_hi = interval_step(cell, x.numpy()[row : row + 1] - eps,
                                   x.numpy()[row : row + 1] + eps, center, radius, 2.0**-53)  # fmt: skip
        np.testing.assert_allclose(lo[row], v_lo[0, 0], atol=1e-9)
        np.testing.assert_allclose(hi[row], v_hi[0, 0], atol=1e-9)


def test_box_term_trains_contracting_boxes_with_the_right_subtask(data, trained):
    """With the certified-training term the interval images of small boxes around the
    visited states shrink and keep the sub-task's decoder margin, at little accuracy cost
    (weight 1 here costs half the test sequences: the summed growth term is strong)."""
    from teamdfa.extract.distill import _box_terms

    cfg = TrainConfig(**{**FAST.__dict__, "box_weight": 0.1, "box_radius": 0.05, "patience": 99})
    boxed = train(cfg, data, model_config=model_config_for(data, **SHAPE))
    rows = data.indices("test")

    def term(model):
        with torch.no_grad():
            events = model.one_hot(torch.as_tensor(data.events[rows]))
            projected = model.encode_command(
                torch.as_tensor(data.command_embeddings[data.command[rows]])
            )
            _, hidden = model(events, None, projected=projected)
            targets = torch.as_tensor(data.subtasks[rows].astype(np.int64))
            probe = TrainConfig(box_radius=0.05, box_samples=10**6)
            return float(_box_terms(model, events, projected, hidden, None, targets, probe,
                                    np.random.default_rng(0)))  # fmt: skip

    assert term(boxed.model) < 0.2 * term(trained.model)
    report = evaluate(boxed.model, data, EvalConfig(long_factors=(3,), threads=1))
    assert report.splits["test"]["seq_acc"] >= 0.95


@settings(max_examples=25, deadline=None)
@given(
    lengths=st.lists(st.integers(1, 12), min_size=1, max_size=4),
    prefixes=st.lists(st.integers(0, 3), min_size=4, max_size=4),
    seed=st.integers(0, 2**16),
)
def test_parts_run_together_as_they_run_alone(lengths, prefixes, seed):
    """Training runs a minibatch's parts in few GRU calls, padded: each part's logits,
    hidden states and start are what one call on that part alone gives (after its prefix)."""
    from teamdfa.extract.distill import _Batch, _forward_parts

    model = _token_model(3)
    rng = np.random.default_rng(seed)
    parts = []
    for length, prefix in zip(lengths, prefixes, strict=False):
        n = int(rng.integers(1, 4))
        parts.append(
            _Batch(
                rng.integers(0, 3, (n, length)),
                np.zeros((n, length), dtype=np.int64),
                rng.random((n, length)) > 0.2,
                np.zeros(n, dtype=np.int64),
                np.zeros(n, dtype=np.int64),
                np.zeros((n, length), dtype=np.int64),
                rng.integers(0, 3, (n, prefix)),
                np.ones((n, prefix), dtype=bool),
            )
        )
    projected = torch.as_tensor(rng.standard_normal((sum(len(p.task) for p in parts), 4)))
    together = _forward_parts(model, parts, projected)
    offset = 0
    for part, (proj, inputs, start, logits, hidden) in zip(parts, together, strict=True):
        mine = projected[offset : offset + len(part.task)]
        offset += len(part.task)
        torch.testing.assert_close(proj, mine)
        state = None
        if part.prefix.shape[1]:
            before = model.one_hot(torch.as_tensor(part.prefix))
            state = model(before, None, projected=mine)[1][:, -1]
            torch.testing.assert_close(start, state)
        else:
            assert start is None
        alone = model.one_hot(torch.as_tensor(part.events))
        alone = alone * torch.as_tensor(part.keep).unsqueeze(-1)
        torch.testing.assert_close(inputs, alone)
        want_logits, want_hidden = model(alone, None, state, projected=mine)
        torch.testing.assert_close(logits, want_logits)
        torch.testing.assert_close(hidden, want_hidden)


def test_encoding_a_command_table_by_rows_equals_indexing_it():
    """``encode_command(..., rows=r)`` reads table rows ``r`` (repeats included) and gives
    what encoding the indexed batch does."""
    model = _token_model(4)
    rng = np.random.default_rng(4)
    tokens = torch.as_tensor(rng.standard_normal((5, 7, 6)))
    mask = torch.as_tensor(np.arange(7)[None, :] < np.array([[1], [7], [3], [4], [2]]))
    rows = torch.tensor([3, 0, 3, 4, 1, 1, 2])
    command = torch.as_tensor(rng.standard_normal((len(rows), 6)))
    torch.testing.assert_close(
        model.encode_command(command, tokens, mask, rows=rows),
        model.encode_command(command, tokens[rows], mask[rows]),
    )


def test_training_restores_the_thread_count_even_when_it_fails_to_start(data):
    """Torch's thread count is the run's only while it runs: a resume that cannot start
    (no output folder) raises, and the caller's count is back."""
    from teamdfa.extract.checkpoint import CheckpointError

    before = torch.get_num_threads()
    torch.set_num_threads(3)  # neither the test default nor the run's count
    try:
        with pytest.raises(CheckpointError, match="resume needs an output folder"):
            train(TrainConfig(**{**FAST.__dict__, "threads": 2}), data, resume=True)
        assert torch.get_num_threads() == 3
    finally:
        torch.set_num_threads(before)


def test_package_pretrained_records_the_datasets_hash_and_each_tasks_first_command(tmp_path, data):
    """A packaged model folder: weights copied, ORIGIN.json with the dataset file's sha256
    (the one load_dataset checked), and each task's first training command read back by
    pretrained_commands; a corrupted dataset is refused."""
    from teamdfa.extract.cache import file_sha256
    from teamdfa.extract.checkpoint import write_metrics
    from teamdfa.extract.dataset import TENSOR_FILE, DatasetError
    from teamdfa.extract.distill import package_pretrained, pretrained_commands

    folder = save_dataset(data, tmp_path / "ds")
    cfg = TrainConfig(**{**FAST.__dict__, "steps": 10, "checkpoint_every": 10})
    train(cfg, data, model_config=model_config_for(data, **SHAPE), output=tmp_path / "m")
    write_metrics(tmp_path / "m", {"steps": 10})  # as `teamdfa distill` writes beside it
    out = package_pretrained(tmp_path / "m", folder, tmp_path / "pkg", origin={"command": "x"})
    origin = json.loads((out / "ORIGIN.json").read_text())
    assert origin["command"] == "x" and origin["task_ids"] == list(data.task_ids)
    assert origin["dataset_tensor_sha256"] == file_sha256(folder / TENSOR_FILE)
    commands = pretrained_commands(path=out)
    for t, task_id in enumerate(data.task_ids):
        first = int(data.train_commands(t)[0])
        assert commands[task_id].text == data.command_texts[first]
        np.testing.assert_array_equal(commands[task_id].embedding, data.command_embeddings[first])
        assert commands[task_id].tokens is None  # this dataset has no token embeddings
    assert (out / "weights.safetensors").read_bytes() == (
        tmp_path / "m" / "weights.safetensors"
    ).read_bytes()
    blob = bytearray((folder / TENSOR_FILE).read_bytes())
    blob[-1] ^= 0xFF
    (folder / TENSOR_FILE).write_bytes(bytes(blob))
    with pytest.raises(DatasetError, match="sha256"):
        package_pretrained(tmp_path / "m", folder, tmp_path / "pkg2", origin={})


@pytest.mark.parametrize("encoder", ["mlp", "tokens", "attention"])
def test_command_pretraining_trains_only_the_encoder_to_tell_the_tasks_apart(encoder):
    cfg = DatasetConfig(sequences_per_task=60, length=10, heldout_per_task=10, seed=1,
                        token_embeddings=encoder != "mlp")  # fmt: skip
    data = build_dataset(TASKS, cfg, embedder=HashingEmbedder(dim=32))
    shape = model_config_for(data, command_encoder=encoder, **SHAPE)
    none = dataclasses.replace(FAST, steps=0)
    fresh = train(none, data, model_config=shape)
    pretrained = train(
        dataclasses.replace(none, command_pretrain_steps=60, command_pretrain_batch_size=16),
        data,
        model_config=shape,
    )
    assert fresh.command_pretrain is None
    report = pretrained.command_pretrain
    assert report["steps"] == 60 and report["task_accuracy"] == 1.0
    encoder_names = ("token_projection.", "token_gru.", "token_attention.", "command_mlp.")
    before = fresh.model.state_dict()
    for name, value in pretrained.model.state_dict().items():
        # the same seeded initialisation: only the encoder moved
        assert torch.equal(value, before[name]) != name.startswith(encoder_names), name


def test_command_pretraining_runs_from_scratch_only_and_is_checked(tmp_path, data, trained):
    from teamdfa.extract.distill import TrainConfigError

    with pytest.raises(TrainConfigError, match="command_pretrain_steps must be >= 0"):
        TrainConfig(command_pretrain_steps=-1)
    for name in ("lr", "command_pretrain_lr", "command_contrast_temperature"):
        for bad in (0.0, -1e-2, float("nan")):
            with pytest.raises(TrainConfigError, match=f"{name} must be a finite number > 0"):
                TrainConfig(**{name: bad})
    fine_tune = dataclasses.replace(FAST, steps=0, command_pretrain_steps=20)
    assert train(fine_tune, data, init=_saved(trained, tmp_path)).command_pretrain is None
    save_dataset(data, tmp_path / "d")
    args = ["distill", str(tmp_path / "d"), "-o", str(tmp_path / "m"), "--command-pretrain"]
    assert main([*args, "-5"]) != 0 and not (tmp_path / "m").exists()
    assert main([*args, "20", "--command-pretrain-lr", "-1"]) != 0
    assert main([*args, "20", "--command-contrast", "-1"]) != 0
    assert not (tmp_path / "m").exists()
    assert main([*args, "20", "--steps", "0", "--json"]) == 0
    metrics = json.loads((tmp_path / "m" / "metrics.json").read_text())
    assert metrics["train"]["command_pretrain"]["steps"] == 20


def _contrast_by_hand(features, labels, temperature):
    """The supervised contrastive loss written out row by row (the reference)."""
    unit = [f / f.norm() for f in features]
    rows = []
    for i, anchor in enumerate(unit):
        others = [j for j in range(len(unit)) if j != i]
        positives = [j for j in others if labels[j] == labels[i]]
        if not positives:
            continue
        scores = {j: float(anchor @ unit[j]) / temperature for j in others}
        norm = np.log(sum(np.exp(v) for v in scores.values()))
        rows.append(-sum(scores[j] - norm for j in positives) / len(positives))
    return float(np.mean(rows)) if rows else 0.0


@settings(max_examples=60, deadline=None)
@given(
    st.integers(1, 12).flatmap(
        lambda n: st.tuples(
            st.lists(st.lists(st.floats(-3, 3), min_size=3, max_size=3), min_size=n,
                     max_size=n).filter(lambda f: all(np.linalg.norm(r) > 0.1 for r in f)),
            st.lists(st.integers(0, 3), min_size=n, max_size=n),
        )
    ),
    st.sampled_from([0.05, 0.1, 0.5]),
    st.floats(0.5, 4.0),
)  # fmt: skip
def test_supervised_contrast_is_the_row_by_row_loss_and_ignores_scale(case, temperature, scale):
    from teamdfa.extract.distill import supervised_contrast

    rows, classes = case
    features = torch.tensor(rows, dtype=torch.float64, requires_grad=True)
    labels = torch.tensor(classes)
    loss = supervised_contrast(features, labels, temperature)
    expected = _contrast_by_hand(features.detach(), classes, temperature)
    assert float(loss.detach()) == pytest.approx(expected, rel=1e-6, abs=1e-9)
    scaled = supervised_contrast(features.detach() * scale, labels, temperature)
    assert float(scaled) == pytest.approx(float(loss.detach()), rel=1e-6, abs=1e-9)
    loss.backward()  # a batch without any positive pair still has a finite gradient
    assert torch.isfinite(features.grad).all()


def test_the_contrast_term_tightens_each_tasks_commands_in_the_pretraining():
    """With the contrast term, the pre-trained projections of a task's commands form
    tighter clusters (a lower contrastive loss over all training commands) than with the
    probe alone, from the same initialisation."""
    from teamdfa.extract.distill import supervised_contrast

    cfg = DatasetConfig(sequences_per_task=60, length=10, heldout_per_task=10, seed=1,
                        token_embeddings=True)  # fmt: skip
    data = build_dataset(TASKS, cfg, embedder=HashingEmbedder(dim=32))
    shape = model_config_for(data, command_encoder="tokens", **SHAPE)
    rows = torch.as_tensor(data.train_commands())
    commands = torch.as_tensor(data.command_embeddings)[rows]
    tokens = torch.as_tensor(data.command_tokens)[rows]
    mask = torch.as_tensor(data.command_token_mask)[rows]
    task = torch.as_tensor(data.command_task, dtype=torch.long)[rows]

    def contrast(weight):
        run = dataclasses.replace(FAST, steps=0, command_pretrain_steps=80,
                                  command_pretrain_batch_size=32, command_contrast_weight=weight)  # fmt: skip
        model = train(run, data, model_config=shape).model
        with torch.no_grad():
            return float(supervised_contrast(model.encode_command(commands, tokens, mask), task))

    assert contrast(3.0) < 0.8 * contrast(0.0)


def test_the_progress_bar_shows_a_note_at_once_beside_the_last_loss():
    from teamdfa.extract.distill import _Progress

    bar = _Progress(10, enabled=True)
    try:
        info = lambda: bar._bar.tasks[0].fields["info"]  # noqa: E731
        bar.note("pre-training the command encoder (300 steps)")  # before any step
        assert info() == "pre-training the command encoder (300 steps)"
        bar.update(10, loss=0.5, seq=0.25)
        bar.note("val 1.0000")
        assert info() == "loss 0.5000 seq 0.250 val 1.0000"
    finally:
        bar.close()


@settings(max_examples=80, deadline=None)
@given(
    st.lists(st.integers(1, 6), min_size=1, max_size=6),
    st.integers(1, 4),
    st.integers(0, 2**32 - 1),
)
def test_a_steps_command_pool_draws_distinct_commands_of_each_task(counts, k, seed):
    from teamdfa.extract.distill import _command_pool, _pick_commands

    counts = np.array(counts)
    table = np.zeros((len(counts), counts.max()), dtype=np.int64)
    start = 0
    for task, n in enumerate(counts):  # task t owns commands start..start+n-1
        table[task, :n] = np.arange(start, start + n)
        start += n
    rng = np.random.default_rng(seed)
    pool, chosen = _command_pool(rng, (table, counts), k)
    assert pool.shape == (len(counts), min(k, counts.max())) and list(chosen) == list(
        np.minimum(counts, k)
    )
    for task, n in enumerate(counts):
        drawn = pool[task, : chosen[task]]
        assert len(set(drawn)) == len(drawn)
        assert set(drawn) <= set(table[task, :n])
    tasks = rng.integers(0, len(counts), size=50)
    picked = _pick_commands(rng, (pool, chosen), tasks)
    for task, command in zip(tasks, picked, strict=True):
        assert command in pool[task, : chosen[task]]


def test_a_step_command_pool_trains_every_command_to_100_percent(data, trained):
    from teamdfa.extract.distill import TrainConfigError

    with pytest.raises(TrainConfigError, match="commands_per_task must be >= 0"):
        TrainConfig(commands_per_task=-1)
    pooled = train(
        dataclasses.replace(FAST, commands_per_task=1),
        data,
        model_config=model_config_for(data, **SHAPE),
    )
    # the same seed without the pool trains other rows: other weights
    assert not torch.equal(pooled.model.decoder.weight, trained.model.decoder.weight)
    report = evaluate(pooled.model, data, EvalConfig(long_factors=(3,), threads=1))
    assert report.splits["test"]["seq_acc"] == 1.0
    assert report.initial["train_commands"] == 1.0


def test_validation_paraphrases_judge_early_stopping_and_never_train():
    """With validation paraphrases the early-stopping batch is paired with them, every
    training-command table leaves them out, and the report scores them apart."""
    from teamdfa.extract.distill import _command_table, _validation_batches

    specs = [
        dataclasses.replace(s, commands=(*s.commands, f"{s.commands[0]}, please", f"go: {s.id}"))
        for s in TASKS
    ]
    config = DatasetConfig(
        sequences_per_task=40, length=8, heldout_per_task=6, seed=1, val_paraphrases=1
    )
    data = build_dataset(specs, config, embedder=HashingEmbedder(dim=16))
    cfg = dataclasses.replace(FAST, steps=20, eval_every=10)
    val_commands = data.val_commands()
    assert len(val_commands) == len(specs)
    batches = _validation_batches(cfg, data)
    assert set(batches["val"][2]) <= set(val_commands)
    assert not set(batches["val_long"][2]) & set(val_commands)  # long walks: training ones
    table, counts = _command_table(data)
    used = {int(table[t, i]) for t in range(data.n_tasks) for i in range(counts[t])}
    assert used == set(data.train_commands()) and not used & set(val_commands)
    model = train(cfg, data, model_config=model_config_for(data, **SHAPE)).model
    report = evaluate(model, data, EvalConfig(long_factors=(2,), long_per_task=2))
    assert "val_commands" in report.initial and report.splits["val"]["n"] == 4 * len(specs)
