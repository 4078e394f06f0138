"""Training the distiller: reaches 100% on a tiny library, resumes without losing progress,
evaluates, plots, and runs from the CLI."""

import json

import numpy as np
import pytest
import torch
from teamdfa.automata.dfa import DFA
from teamdfa.extract.checkpoint import load_model
from teamdfa.extract.dataset import DatasetConfig, TaskSpec, build_dataset, save_dataset
from teamdfa.extract.distill import TrainConfig, model_config_for, train
from teamdfa.extract.distill_eval import EvalConfig, evaluate, plot_rollouts, rollout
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
    assert main(["distill-eval", str(tmp_path / "nowhere"), str(tmp_path / "data")]) == 2


def test_dataset_build_cli(tmp_path, capsys):
    code = main(
        [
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
            "-o",
            str(tmp_path / "d"),
            "--no-progress",
            "--json",
        ]
    )
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    assert out["tasks"] >= 17 and out["counts"]["heldout"] == 2 * out["tasks"]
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
