"""The onboard-inference benchmark's ``--quick`` mode runs in-process and prints its table.

Runtime about 5 s.
"""

import pytest

from tests.benchmarks import load_bench

pytest.importorskip("torch")
pytest.importorskip("onnxruntime")


def test_quick_benchmark_reports_every_variant_with_ratios(capsys):
    bench = load_bench("inference")
    assert bench.main(["--quick", "--steps", "20", "--sizes", "3", "12"]) == 0
    out = capsys.readouterr().out
    for variant in ("torch-eager", "torch-jit", "onnxruntime", "numpy", "target:", "vs eager"):
        assert variant in out
    assert out.count("onnxruntime") >= 2  # one row per size (plus the target line)


def test_rows_are_positive_per_size_and_variant(tmp_path):
    bench = load_bench("inference")
    rows = bench.run(sizes=(4,), steps=10, variants=("onnxruntime",), export_dir=str(tmp_path))
    assert [(r.variant, r.n_robots) for r in rows] == [("onnxruntime", 4)]
    assert 0 < rows[0].median_us <= rows[0].p95_us
    assert (tmp_path / "robot_act.onnx").is_file()
    table = bench.format_table(rows)
    assert "onnxruntime" in table and "target: onnxruntime at 4 robots" in table
