"""The embedding benchmark's ``--quick`` mode runs in-process and prints its table."""

import importlib.util
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "bench" / "embed.py"


def _load_bench():
    spec = importlib.util.spec_from_file_location("bench_embed", BENCH)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while being built
    spec.loader.exec_module(module)
    return module


def test_quick_benchmark_runs_and_reports_every_variant(capsys):
    bench = _load_bench()
    assert bench.main(["--quick", "--sentences", "16"]) == 0
    out = capsys.readouterr().out
    assert "MiniLM import + load" in out
    for variant in (
        "peer-st-encode",
        "ours-minilm",
        "ours-minilm-tokens",
        "ours-cached-cold",
        "ours-cached-hit",
        "ours-hashing",
    ):
        assert variant in out


def test_generated_commands_are_distinct_and_seeded():
    bench = _load_bench()
    texts = bench.commands(50, seed=3)
    assert len(set(texts)) == 50 and texts == bench.commands(50, seed=3)
    assert all(t[0].isupper() and t.endswith(".") for t in texts)
