"""The safety-filter benchmark's ``--quick`` mode runs in-process and prints its table."""

import importlib.util
import sys
from pathlib import Path

import numpy as np

BENCH = Path(__file__).resolve().parents[1] / "bench" / "safety.py"


def _load_bench():
    spec = importlib.util.spec_from_file_location("bench_safety", BENCH)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while being built
    spec.loader.exec_module(module)
    return module


def test_quick_benchmark_runs_and_reports_every_variant(capsys):
    bench = _load_bench()
    assert bench.main(["--quick", "--steps", "8"]) == 0
    out = capsys.readouterr().out
    for variant in ("ours-central", "ours-decentral", "cvxpy-param", "osqp-rebuild"):
        assert variant in out
    rows = bench.run(sizes=(3,), steps=5, peers=False)
    assert {row.variant for row in rows} == {"ours-central", "ours-decentral"}
    assert all(row.median_ms > 0 and row.p95_ms >= row.median_ms for row in rows)


def test_recorded_scene_is_collision_free():
    bench = _load_bench()
    frames = bench.record_scene(12, 60)
    for positions, _ in frames:
        i, j = np.triu_indices(len(positions), 1)
        gaps = ((positions[i] - positions[j]) ** 2).sum(axis=1) ** 0.5
        assert gaps.min() >= bench.CONFIG.safe_distance - 1e-6
