"""The procedural-generator benchmark's ``--quick`` mode runs in-process and prints its table."""

from tests.benchmarks import load_bench


def test_quick_benchmark_runs_and_reports_every_variant(capsys):
    bench = load_bench("procedural")
    rows = bench.run(sizes=(20,), peer_n=20)
    assert [row.variant for row in rows] == ["ours", "pairwise-dedupe", "hash-dedupe"]
    assert all(row.seconds > 0 and row.ms_per_task > 0 for row in rows)
    # Both dedupe strategies keep every task: the generator's output is already distinct.
    assert rows[1].notes.startswith("20 kept") and rows[2].notes.startswith("20 kept")
    assert bench.main(["--quick"]) == 0
    out = capsys.readouterr().out
    for variant in ("ours", "pairwise-dedupe", "hash-dedupe", "faster per task"):
        assert variant in out
