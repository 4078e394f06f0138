"""The safety-filter benchmark's ``--quick`` mode runs in-process and prints its table."""

import numpy as np

from tests.benchmarks import load_bench


def test_quick_benchmark_runs_and_reports_every_variant(capsys):
    bench = load_bench("safety")
    assert bench.main(["--quick", "--steps", "8"]) == 0
    out = capsys.readouterr().out
    variants = (
        "ours-central",
        "ours-decentral",
        "ours-central-16gon",
        "ours-central-16gon-all",
        "ours-decentral-16gon",
        "ours-central-16gon-w",
    )
    for variant in (*variants, "cvxpy-param", "osqp-rebuild"):
        assert variant in out
    rows = bench.run(sizes=(3,), steps=5, peers=False)
    assert {row.variant for row in rows} == set(variants)
    assert all(row.median_ms > 0 and row.p95_ms >= row.median_ms for row in rows)


def test_recorded_scene_is_collision_free():
    bench = load_bench("safety")
    frames = bench.record_scene(12, 60)
    for positions, _ in frames:
        i, j = np.triu_indices(len(positions), 1)
        gaps = ((positions[i] - positions[j]) ** 2).sum(axis=1) ** 0.5
        assert gaps.min() >= bench.CONFIG.safe_distance - 1e-6
