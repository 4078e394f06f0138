"""The procedural-generator benchmark's ``--quick`` mode runs in-process and prints its table."""

import importlib.util
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "bench" / "procedural.py"


def _load_bench():
    spec = importlib.util.spec_from_file_location("bench_procedural", BENCH)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve annotations through sys.modules
    spec.loader.exec_module(module)
    return module


def test_quick_benchmark_runs_and_reports_every_variant(capsys):
    bench = _load_bench()
    rows = bench.run(sizes=(20,), peer_n=20)
    assert [row.variant for row in rows] == ["ours", "pairwise-dedupe", "hash-dedupe"]
    assert all(row.seconds > 0 and row.ms_per_task > 0 for row in rows)
    # Both dedupe strategies keep every task: the generator's output is already distinct.
    assert rows[1].notes.startswith("20 kept") and rows[2].notes.startswith("20 kept")
    assert bench.main(["--quick"]) == 0
    out = capsys.readouterr().out
    for variant in ("ours", "pairwise-dedupe", "hash-dedupe", "faster per task"):
        assert variant in out
