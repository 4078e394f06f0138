"""The onboard-inference benchmark's ``--quick`` mode runs in-process and prints its table.

Runtime about 15 s on a loaded 2-core machine.
"""

import numpy as np
import pytest

from tests.benchmarks import load_bench

pytest.importorskip("torch")
pytest.importorskip("onnxruntime")


def test_quick_benchmark_reports_every_variant_with_ratios(capsys):
    bench = load_bench("inference")
    assert bench.main(["--quick", "--steps", "20", "--sizes", "3", "12"]) == 0
    out = capsys.readouterr().out
    for variant in (*bench.VARIANTS, "target:", "vs eager", "cpu med", "wall p95"):
        assert variant in out
    assert out.count("onboard") >= 3  # one row per size, plus the target line


def test_rows_are_positive_per_size_and_variant_and_summarize_the_repeats(tmp_path):
    bench = load_bench("inference")
    rows = bench.run(
        sizes=(4,), steps=10, variants=("onnxruntime", "onboard"), export_dir=str(tmp_path),
        repeats=2,
    )  # fmt: skip
    assert [(r.variant, r.n_robots, r.repeats) for r in rows] == [
        ("onnxruntime", 4, 2),
        ("onboard", 4, 2),
    ]
    for row in rows:
        assert 0 < row.median_us <= row.p95_us
        assert 0 < row.wall_median_us <= row.wall_p95_us
    assert (tmp_path / "robot_act.onnx").is_file()
    table = bench.format_table(rows)
    assert "onnxruntime" in table and "target: onboard at 4 robots" in table


def test_timing_measures_each_step_on_both_clocks():
    bench = load_bench("inference")
    calls = []
    timing = bench.time_call(lambda: calls.append(sum(range(2000))), steps=30, warmup=5)
    assert len(calls) == 35 and timing.cpu_us.shape == timing.wall_us.shape == (30,)
    assert np.all(timing.cpu_us >= 0) and np.median(timing.cpu_us) > 0
    row = bench.summarize("x", 3, [timing, timing])
    assert row.repeats == 2 and row.median_us == pytest.approx(np.median(timing.cpu_us))


def test_pointer_head_policy_runs_in_every_variant(tmp_path):
    bench = load_bench("inference")
    rows = bench.run(sizes=(3,), steps=5, export_dir=str(tmp_path), pointer=True)
    assert {r.variant for r in rows} == set(bench.VARIANTS)
    assert all(r.median_us > 0 for r in rows)
