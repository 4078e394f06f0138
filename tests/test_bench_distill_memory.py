"""The distiller memory benchmark's --quick mode: both measurements, ours and the peer agree."""

from tests.benchmarks import load_bench


def test_bench_distill_memory_quick(capsys):
    rows = load_bench("distill_memory").run(["--quick"])
    assert "ratio" in capsys.readouterr().out
    assert {(r["kind"], r["variant"]) for r in rows} == {
        ("encode", "ours"),
        ("encode", "one-pass"),
        ("similar", "ours"),
        ("similar", "whole-matrix"),
    }
    assert all(r["commands"] == 1200 and r["peak_gb"] > 0 and r["ratio"] > 0 for r in rows)
