"""``teamdfa verify`` as a CI gate (exit 0 / 1 / 2) and the report it writes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from teamdfa.automata.library import load_library
from teamdfa.extract.checkpoint import save_model
from teamdfa.extract.compile import compile_dfas
from teamdfa.extract.embed import HashingEmbedder
from teamdfa.verify.cli import main
from teamdfa.verify.faults import mutate_transition

torch.set_num_threads(1)

TASK_IDS = ("T2", "retrieve-flag/blue")
FAST = [
    "--depth",
    "2",
    "--samples",
    "200",
    "--long-factors",
    "10",
    "--embedder",
    "hashing",
    "--no-progress",
]
DIM = 32


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> dict[str, Path]:
    """Compiled two-task models whose command layer maps the tasks' first commands (hashing
    embeddings) to their DFAs: one correct, one with a mutated transition in the second."""
    library = load_library()
    tasks = [library[i] for i in TASK_IDS]
    embeddings = HashingEmbedder(DIM).embed([t.command for t in tasks])
    root = tmp_path_factory.mktemp("models")
    good = save_model(compile_dfas([t.dfa for t in tasks], embeddings), root / "good")
    mutant = mutate_transition(tasks[1].dfa, 1).dfa
    bad = save_model(compile_dfas([tasks[0].dfa, mutant], embeddings), root / "bad")
    return {"good": good, "bad": bad}


def _builtin(*extra: str) -> list[str]:
    out = ["builtin"]
    for task_id in TASK_IDS:
        out += ["--task", task_id]
    return [*out, *extra]


def test_gate_passes_a_correct_model(models, tmp_path, capsys):
    code = main(["verify", str(models["good"]), *_builtin(*FAST, "--report", str(tmp_path))])
    assert code == 0
    out = capsys.readouterr().out
    assert "**VERIFIED**: 2 of 2" in out
    assert "| T2 | yes | 4 / 4 |" in out
    data = json.loads((tmp_path / "report.json").read_text())
    assert data["all_verified"] and data["counts"]["verified"] == 2
    assert not list(tmp_path.glob("*.png"))  # pictures only where spec and extraction differ


def test_gate_fails_a_mutated_model_with_a_counterexample(models, tmp_path, capsys):
    code = main(
        ["verify", str(models["bad"]), *_builtin(*FAST, "--report", str(tmp_path), "--json")]
    )
    assert code == 1
    data = json.loads(capsys.readouterr().out)
    assert data["counts"] == {"verified": 1, "mismatch": 1, "inconclusive": 0}
    bad = data["tasks"][1]
    assert bad["task_id"] == "retrieve-flag/blue" and bad["equivalent"] is False
    cx = bad["counterexample"]
    assert cx["replay_confirmed"] and cx["spec_labels"] != cx["gru_labels"]
    spec = load_library()["retrieve-flag/blue"].dfa
    assert cx["spec_labels"] == list(spec.run_labels(cx["word"]))
    (picture,) = tmp_path.glob("*.png")
    assert picture.name == "retrieve-flag_blue.png" and picture.stat().st_size > 5000
    markdown = (tmp_path / "report.md").read_text()
    assert "retrieve-flag/blue: mismatch" in markdown and "![retrieve-flag_blue]" in markdown


def test_threads_are_restored_after_verifying(models, capsys):
    before = torch.get_num_threads()
    torch.set_num_threads(3)  # neither the default of --threads nor the value asked for
    try:
        assert main(["verify", str(models["good"]), *_builtin(*FAST, "--threads", "2")]) == 0
        assert torch.get_num_threads() == 3
    finally:
        torch.set_num_threads(before)
    assert main(["verify", str(models["good"]), *_builtin(*FAST, "--threads", "0")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == "teamdfa: error: --threads must be >= 1, got 0"


def test_spec_file_with_its_command(models, tmp_path):
    task = load_library()["retrieve-flag/blue"]
    spec = tmp_path / "blue.json"
    spec.write_text(task.to_spec())  # the command is the spec's description
    assert main(["verify", str(models["good"]), str(spec), *FAST]) == 0
    assert main(["verify", str(models["bad"]), str(spec), *FAST]) == 1
    folder = tmp_path / "specs"
    folder.mkdir()
    (folder / "blue.json").write_text(task.to_spec())
    assert main(["verify", str(models["bad"]), str(folder), *FAST]) == 1


def test_bad_input_exits_2(models, tmp_path, capsys):
    no_command = tmp_path / "nocommand.yaml"
    no_command.write_text(
        "events: [Blue, No event]\nsequence:\n  - {task: Find blue flag, "
        "until: Blue}\n  - {task: done}\n"
    )
    broken = tmp_path / "broken.yaml"
    broken.write_text("events: [Blue]\nstates: {a: {Bleu: a}}\ninitial: a\n")
    cases = [
        ["verify", str(tmp_path / "missing-model"), *_builtin(*FAST)],
        ["verify", str(models["good"]), "builtin", "--task", "no-such-task", *FAST],
        ["verify", str(models["good"]), str(tmp_path / "missing.yaml"), *FAST],
        ["verify", str(models["good"]), str(broken), *FAST],
        ["verify", str(models["good"]), str(no_command), *FAST],
        ["verify", str(models["good"]), *_builtin(*FAST, "--depth", "-1")],
    ]
    for argv in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith("teamdfa: error: ") and "Traceback" not in err, err


def test_command_overrides_and_mismatched_command(models, tmp_path):
    task = load_library()["retrieve-flag/blue"]
    spec = tmp_path / "blue.json"
    spec.write_text(task.to_spec())
    # The command of another task selects the other automaton: not equivalent to this spec.
    other = load_library()["T2"].command
    assert main(["verify", str(models["good"]), str(spec), "--command", other, *FAST]) == 1


def test_subprocess_smoke(models):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "teamdfa.verify.cli",
            "verify",
            str(models["bad"]),
            *_builtin(*FAST, "--method", "none", "--long-factors"),
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert result.returncode == 1, result.stderr
    assert "NOT VERIFIED" in result.stdout


def test_certify_flag_gates_on_certificates(models, tmp_path, capsys):
    """``verify --certify``: a correct compiled model verifies and is certified (exit 0, a
    certificate that check-certificate accepts); the mutant is neither (exit 1)."""
    certs = tmp_path / "certs"
    argv = ["verify", str(models["good"]), *_builtin(*FAST, "--json")]
    argv += ["--certify", "--certify-max-radius", "0", "--certificates", str(certs)]
    assert main(argv) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["all_verified"]
    assert data["certification"]["certified"] == len(TASK_IDS)
    written = sorted(certs.glob("*.json"))
    assert len(written) == len(TASK_IDS)
    assert main(["check-certificate", str(written[0]), str(models["good"])]) == 0
    capsys.readouterr()

    bad = ["verify", str(models["bad"]), *_builtin(*FAST, "--json"), "--certify"]
    assert main([*bad, "--certify-max-radius", "0"]) == 1
    data = json.loads(capsys.readouterr().out)
    assert data["certification"]["certified"] < len(TASK_IDS)


def test_json_stays_parseable_with_the_progress_bar_on(models, capsys):
    """Progress bars go to stderr: stdout is exactly the JSON report (the demo parses it)."""
    with_bar = [a for a in FAST if a != "--no-progress"]
    assert main(["verify", str(models["good"]), *_builtin(*with_bar, "--json")]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["counts"]["verified"] == 2


def test_procedural_library_tasks(tmp_path, capsys):
    """TASKS = procedural:N: the generated library of `dataset build --library
    procedural:N`, narrowed with --task; a model compiled from two of its tasks verifies
    on those two and fails on a third it was not compiled for; unknown ids exit 2."""
    from teamdfa.automata.procedural import generate_tasks

    tasks = list(generate_tasks(5, seed=0))
    embeddings = HashingEmbedder(DIM).embed([t.command for t in tasks[:2]])
    model = save_model(compile_dfas([t.dfa for t in tasks[:2]], embeddings), tmp_path / "m")
    picked = ["--task", tasks[0].id, "--task", tasks[1].id]
    assert main(["verify", str(model), "procedural:5", *picked, *FAST]) == 0
    assert "**VERIFIED**: 2 of 2" in capsys.readouterr().out
    assert main(["verify", str(model), "procedural:5", "--task", tasks[2].id, *FAST]) == 1
    capsys.readouterr()
    assert main(["verify", str(model), "procedural:5", "--task", "procedural/nope", *FAST]) == 2
    assert "unknown task ids ['procedural/nope'] in procedural:5" in capsys.readouterr().err
    assert main(["verify", str(model), "procedural:x", *FAST]) == 2
