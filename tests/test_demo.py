"""`teamdfa demo` end to end on a small budget: every stage runs, then a re-run skips them all."""

import json

import pytest

pytest.importorskip("torch")

from teamdfa.verify.cli import main
from teamdfa.verify.cli_demo import TEAMS


def test_demo_runs_every_stage_and_resumes(tmp_path, capsys):
    out = tmp_path / "report"
    argv = [
        "demo", "-o", str(out), "--embedder", "hashing", "--distill-seconds", "5",
        "--samples", "50", "--depth", "2", "--task", "T2", "--task", "retrieve-flag/blue",
        "--no-shipped", "--no-progress", "--json",
    ]  # fmt: skip
    assert main(argv) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["library"]["tasks"] >= 27
    assert summary["verify"]["fresh"]["tasks"] == 2
    assert (out / "README.md").exists()
    assert (out / "verify-fresh" / "report.md").exists()
    manifest = json.loads((out / "pipeline.json").read_text())
    assert {"library", "dataset", "distill", "verify-fresh", "report"} <= set(manifest["stages"])

    assert main(argv) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out)["verify"] == summary["verify"]
    assert "running" not in captured.err
    assert captured.err.count("skipped") == len(manifest["stages"])


@pytest.mark.parametrize("run", [r.stage for r in TEAMS])
def test_team_stages_roll_out_the_shipped_policies(tmp_path, run):
    """The demo's team stages: each shipped policy, filter on, GIF + PNG + JSON."""
    from teamdfa.verify.cli_demo import _shipped_policy, _team_stage

    run = next(r for r in TEAMS if r.stage == run)
    policy = _shipped_policy(run.policy)
    assert policy is not None, f"the package ships the {run.policy} policy"
    result = _team_stage(tmp_path, policy, run, episodes=2, steps=40)
    assert result["episodes"] == 2 and len(result["success"]) == 2
    assert result["scenario"] == run.scenario
    assert result["contacts_per_1000"] == 0.0  # the safety filter is on
    assert result["subtasks_robot0"][0][0] == 0
    for name in ("episode.gif", "trajectory.png", "team.json"):
        assert (tmp_path / name).stat().st_size > 0, name


def test_the_shipped_distiller_is_verified_on_its_own_embedder(tmp_path):
    """`demo --embedder hashing` builds the fresh dataset with the hashing embedder; the
    shipped distiller was trained on MiniLM's vectors and is verified on those."""
    from teamdfa.verify.cli_demo import _model_embedder, _shipped_distiller

    shipped = _shipped_distiller()
    assert shipped is not None
    assert _model_embedder(shipped, "hashing") == "minilm"
    (tmp_path / "ORIGIN.json").write_text(json.dumps({"embedder": "hashing-64"}))
    assert _model_embedder(tmp_path, "minilm") == "hashing"
    (tmp_path / "ORIGIN.json").write_text("{not json")
    assert _model_embedder(tmp_path, "minilm") == "minilm"
    assert _model_embedder(tmp_path / "missing", "hashing") == "hashing"


def test_certify_stage_writes_checkable_certificates_and_names_the_failures(tmp_path):
    """The demo's certify-ternary stage: a certificate per certified task, valid under
    `teamdfa check-certificate`, and for sar/either the counterexample word."""
    from teamdfa.verify.cli import main
    from teamdfa.verify.cli_demo import _certify_stage, _shipped_distiller

    model = _shipped_distiller("distiller-ternary")
    only = ["--task", "T2", "--task", "sar/either"]
    out = _certify_stage(tmp_path, model, "minilm", only, ["--no-progress"])
    assert out["tasks"] == 2 and out["certified_tasks"] == ["T2"]
    assert out["failures"]["sar/either"].startswith("mismatch: ")
    assert main(["check-certificate", str(tmp_path / "certificates" / "T2.json"), str(model)]) == 0
