"""Data-parallel distiller training: a real gloo group of processes on this machine."""

import dataclasses
import json
import time
from pathlib import Path

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from teamdfa.extract.dataset import DatasetConfig, build_dataset, save_dataset
from teamdfa.extract.distill import TrainConfig, TrainConfigError, _share, model_config_for, train
from teamdfa.extract.embed import HashingEmbedder
from teamdfa.extract.peers import PeerError, run_peers
from teamdfa.verify.cli import main

from tests.peer_workers import (
    LoadsOnlyInTheLeader,
    failing_worker,
    group_ops,
    waiting_worker,
    worker_checks,
)
from tests.test_distill import FAST, SHAPE, TASKS

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def data():
    cfg = DatasetConfig(sequences_per_task=120, length=10, heldout_per_task=20, seed=1)
    return build_dataset(TASKS, cfg, embedder=HashingEmbedder(dim=32))


@pytest.fixture
def importable_tests(monkeypatch):
    """The worker process imports ``tests.peer_workers`` by name: give it the repository
    root (pytest's importlib mode imports the test modules without it)."""
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1]))


def test_a_group_of_two_averages_sums_and_broadcasts(importable_tests):
    seen = run_peers(2, group_ops, worker_checks)
    # the worker raised nothing: its view matched; the leader's:
    assert seen["weight_grad"] == [15.0]  # (10 + 20) / 2
    assert seen["bias_grad"] == [5.0]  # (10 + 0) / 2: a missing gradient counts as zeros
    assert seen["weight"] == [1.0] and seen["total"] == [1.0, 3.0]
    assert seen["any"] == [True, False]


def test_a_failing_worker_is_named_not_a_hang(importable_tests):
    with pytest.raises(PeerError, match="worker 1 failed: ValueError: boom"):
        run_peers(2, lambda peers: peers.total(1.0), failing_worker)


def _leader_fails(peers):
    raise KeyError("the leader's own error")


def test_a_failing_leader_raises_its_own_error_and_stops_the_workers(importable_tests):
    start = time.perf_counter()
    with pytest.raises(KeyError, match="the leader's own error"):
        run_peers(2, _leader_fails, waiting_worker)
    assert time.perf_counter() - start < 60  # the blocked worker did not hold it


def test_a_worker_that_cannot_load_its_function_is_named_not_a_hang():
    # without the repository root on the path the worker cannot import its function
    with pytest.raises(PeerError, match=r"worker 1 failed: ModuleNotFoundError: .*'tests'"):
        run_peers(2, lambda peers: peers.total(1.0), failing_worker)


def test_a_worker_that_cannot_load_large_arguments_is_named_not_a_hang(importable_tests):
    # Arguments far beyond a pipe's buffer (a dataset built in memory). Handed to the
    # process itself, a worker that died while loading them left the leader's write to
    # the bootstrap pipe blocked for good.
    large = (LoadsOnlyInTheLeader(), bytes(16 << 20))
    with pytest.raises(PeerError, match="worker 1 failed: ValueError: this argument does not"):
        run_peers(2, lambda peers: peers.total(1.0), waiting_worker, large)


@given(n=st.integers(0, 5000), world=st.integers(1, 8))
def test_the_shares_of_a_batch_add_up_to_it(n, world):
    cfg = TrainConfig(batch_size=n, mine_walks=n, workers=world)
    parts = [_share(cfg, rank, world) for rank in range(world)]
    for name in ("batch_size", "mine_walks"):
        sizes = [getattr(p, name) for p in parts]
        assert max(sizes) - min(sizes) <= 1
        assert sum(sizes) == (n if n >= world or n == 0 else world)
        assert all(s >= 1 for s in sizes) or n == 0


def test_two_workers_learn_the_tiny_library_reproducibly_and_resume(tmp_path, data):
    cfg = dataclasses.replace(FAST, workers=2, threads=2, checkpoint_every=30)
    shape = model_config_for(data, **SHAPE)
    own = time.process_time()
    full = train(cfg, data, model_config=shape)
    own = time.process_time() - own
    assert full.stopped_early and full.val_sequence_accuracy == 1.0
    # Two processes worked: the run's CPU time, summed over them from their first step, is
    # above this (the leader's) process's whole call, set-up included; one process alone
    # stays below it. CPU time, not wall time: against wall time this failed on a busy host.
    assert full.cpu_s > 1.1 * own, (full.cpu_s, own)

    cut = train(cfg, data, model_config=shape, output=tmp_path / "a", should_stop=lambda s: s == 60)
    again = train(
        cfg, data, model_config=shape, output=tmp_path / "b", should_stop=lambda s: s == 60
    )
    assert cut.interrupted and cut.steps == again.steps == 60
    for (name, a), b in zip(
        cut.model.state_dict().items(), again.model.state_dict().values(), strict=True
    ):
        assert torch.equal(a, b), name  # seeded: the same run twice
    resumed = train(cfg, data, output=tmp_path / "a", resume=True)
    assert not resumed.interrupted and resumed.steps > 60
    assert resumed.val_sequence_accuracy == 1.0
    assert [h["step"] for h in resumed.history][:1] == [cut.history[0]["step"]]


def test_workers_from_the_cli(tmp_path, data, capsys):
    save_dataset(data, tmp_path / "ds")
    code = main(
        ["distill", str(tmp_path / "ds"), "-o", str(tmp_path / "m"), "--workers", "2",
         "--steps", "30", "--hidden", "16", "--no-progress", "--json",
         "--command-pretrain", "20"]
    )  # fmt: skip
    assert code == 0
    report = json.loads(capsys.readouterr().out)
    assert report["train"]["steps"] == 30 and report["train"]["cpu_s"] > 0
    # each process pre-trained on its share of the command batches, gradients averaged
    assert report["train"]["command_pretrain"]["steps"] == 20
    saved = json.loads((tmp_path / "m" / "config.json").read_text())
    assert saved["train"]["workers"] == 2


def test_workers_must_be_positive():
    with pytest.raises(TrainConfigError, match="workers must be >= 1"):
        TrainConfig(workers=0)
