"""The policy-inference benchmark's ``--quick`` mode runs in-process and prints its table."""

import importlib.util
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "bench" / "policy.py"


def _load_bench():
    spec = importlib.util.spec_from_file_location("bench_policy", BENCH)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while being built
    spec.loader.exec_module(module)
    return module


def test_quick_benchmark_runs_and_reports_every_variant(capsys):
    bench = _load_bench()
    assert bench.main(["--quick", "--repeats", "20"]) == 0
    out = capsys.readouterr().out
    for variant in ("ours-numpy", "torch-eager", "torch-jit", "team-batched", "target:"):
        assert variant in out
    rows = bench.run(sizes=(4,), repeats=10, peers=False)
    assert [row.variant for row in rows] == ["ours-numpy"]
    assert rows[0].median_us > 0 and rows[0].p90_us >= rows[0].median_us
