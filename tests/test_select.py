"""Best of several training seeds (teamdfa.policies.select): the choice, the copy, resume."""

import json

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from safetensors.torch import load_file
from teamdfa.policies.gnn import GNNConfig
from teamdfa.policies.mappo import MAPPOConfig, TrainError, load_policy
from teamdfa.policies.select import Candidate, choose, train_seeds
from teamdfa.verify.cli import main

torch.set_num_threads(1)

TINY = dict(
    scenario="multi_room",
    tasks=("multi-room/from-room-4",),
    env_overrides=(("start", "room4"),),
    n_envs=8,
    rollout_steps=16,
    total_frames=8 * 16 * 2,
    embedder="hashing",
    progress=False,
    segment_steps=32,
    n_minibatches=2,
    max_prefix=0,
    gnn=GNNConfig(hidden=16, head_hidden=(16,)),
)


@given(
    st.lists(
        st.tuples(st.floats(0, 1), st.floats(0, 1), st.booleans()),
        min_size=1,
        max_size=6,
    )
)
def test_the_choice_is_the_best_mean_then_the_best_worst_row_then_the_lower_seed(entries):
    candidates = [
        Candidate(
            seed, f"s{seed}", success=mean, worst=min(worst, mean), error="x" if bad else None
        )
        for seed, (mean, worst, bad) in enumerate(entries)
    ]
    ran = [c for c in candidates if c.error is None]
    if not ran:
        with pytest.raises(TrainError, match="every training seed failed"):
            choose(candidates)
        return
    best = choose(candidates)
    assert best.error is None
    for c in ran:
        assert (c.success, c.worst) <= (best.success, best.worst)
        if (c.success, c.worst) == (best.success, best.worst):
            assert best.seed <= c.seed


def test_two_seeds_train_side_by_side_and_the_best_is_kept(tmp_path):
    out = tmp_path / "best"
    seen = []
    selection = train_seeds(
        MAPPOConfig(**TINY), [3, 5], out, episodes=1, workers=2, progress=False,
        on_candidate=seen.append,
    )  # fmt: skip
    assert sorted(c.seed for c in seen) == [3, 5]
    assert [c.seed for c in selection.candidates] == [3, 5]
    for c in selection.candidates:
        assert c.error is None and c.frames == TINY["total_frames"]
        assert [r["setting"] for r in c.rows] == [
            "room1",
            "room2",
            "room3",
            "room4",
            "random",
            "even",
        ]
        assert c.success == pytest.approx(sum(r["success"] for r in c.rows) / 6)
        assert c.worst == min(r["success"] for r in c.rows)
        assert (out / f"seed-{c.seed}" / "resume").is_dir()
    assert selection.chosen is choose(selection.candidates)
    # The output folder is the chosen candidate's checkpoint, loadable as any other.
    chosen = out / f"seed-{selection.chosen.seed}"
    assert load_policy(out).config.seed == selection.chosen.seed
    for key, value in load_file(str(out / "policy.safetensors")).items():
        assert torch.equal(value, load_file(str(chosen / "policy.safetensors"))[key])
    record = json.loads((out / "selection.json").read_text())
    assert record["chosen_seed"] == selection.chosen.seed and len(record["candidates"]) == 2
    # Again: both resume finished (no frame more) and validate to the same numbers.
    # The shield acts where a task has a team automaton; multi-room has none.
    again = train_seeds(
        MAPPOConfig(**TINY), [3, 5], out, episodes=1, workers=0, shield=True, progress=False
    )
    assert [c.frames for c in again.candidates] == [c.frames for c in selection.candidates]
    assert [c.rows for c in again.candidates] == [c.rows for c in selection.candidates]
    assert again.chosen.seed == selection.chosen.seed
    assert json.loads((out / "selection.json").read_text())["shield"] is True


def test_failed_seeds_are_named_and_bad_settings_are_errors(tmp_path):
    cfg = MAPPOConfig(**dict(TINY, init=str(tmp_path / "missing")))
    with pytest.raises(
        TrainError, match=r"every training seed failed \(seed 0: .*policy\.safetensors"
    ):
        train_seeds(cfg, [0, 1], tmp_path / "out", episodes=1, workers=0, progress=False)
    with pytest.raises(TrainError, match="distinct"):
        train_seeds(MAPPOConfig(**TINY), [1, 1], tmp_path / "o", workers=0)
    with pytest.raises(TrainError, match="validation episodes must be >= 1"):
        train_seeds(MAPPOConfig(**TINY), [1], tmp_path / "o", episodes=0, workers=0)


def test_the_cli_refuses_seed_with_seeds(tmp_path, capsys):
    args = ["train", "--scenario", "multi_room", "-o", str(tmp_path / "o"), "--seeds", "0", "1"]
    assert main([*args, "--seed", "3"]) == 2
    assert "--seed and --seeds are exclusive" in capsys.readouterr().err
    assert main([*args, "--select-episodes", "0", "--embedder", "hashing", "--frames", "1"]) == 2
    assert "validation episodes must be >= 1" in capsys.readouterr().err
    single = ["train", "--scenario", "multi_room", "-o", str(tmp_path / "one")]
    assert main([*single, "--select-shield", "--select-seed", "3", "--embedder", "hashing"]) == 2
    assert "--select-seed, --select-shield only apply with --seeds" in capsys.readouterr().err
    assert not (tmp_path / "one").exists()
