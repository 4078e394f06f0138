"""The policy-inference benchmark's ``--quick`` mode runs in-process and prints its table."""

from tests.benchmarks import load_bench


def test_quick_benchmark_runs_and_reports_every_variant(capsys):
    bench = load_bench("policy")
    assert bench.main(["--quick", "--repeats", "20"]) == 0
    out = capsys.readouterr().out
    for variant in ("ours-numpy", "torch-eager", "torch-jit", "team-batched", "target:"):
        assert variant in out
    rows = bench.run(sizes=(4,), repeats=10, peers=False)
    assert [row.variant for row in rows] == ["ours-numpy"]
    assert rows[0].median_us > 0 and rows[0].p90_us >= rows[0].median_us
