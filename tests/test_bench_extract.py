"""The extraction benchmark's --quick mode runs in-process and every variant is exact."""

import importlib.util

import pytest
import torch

from tests.benchmarks import load_bench

torch.set_num_threads(1)
HAVE_AALPY = importlib.util.find_spec("aalpy") is not None


def test_quick_mode_runs(capsys):
    bench = load_bench("extract")
    assert bench.main(["--quick"]) == 0
    out = capsys.readouterr().out
    assert "ours-lstar" in out and "procedural[2]" in out
    if HAVE_AALPY:
        assert "aalpy-lstar" in out and "aalpy-kv" in out
    else:
        assert "AALpy unavailable" in out


@pytest.mark.skipif(not HAVE_AALPY, reason="AALpy (the peer) is in the 'bench' extra")
def test_every_variant_is_exact_on_small_random_dfas():
    bench = load_bench("extract")
    rows = bench.run(n_random=3, aalpy_random=3, library=False)
    assert {r.variant for r in rows} >= {"ours-lstar", "ours-cluster", "aalpy-lstar", "aalpy-kv"}
    assert all(r.exact == r.n_tasks for r in rows)
    assert all(r.speedup is None or r.speedup > 0 for r in rows)


def test_negative_suite_sizes_are_rejected(capsys):
    bench = load_bench("extract")
    with pytest.raises(SystemExit) as exit_info:
        bench.main(["--procedural", "-1"])
    assert exit_info.value.code == 2
    assert "--procedural must be >= 0, got -1" in capsys.readouterr().err
