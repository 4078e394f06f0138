"""The embedding benchmark's ``--quick`` mode runs in-process and prints its table."""

from tests.benchmarks import load_bench


def test_quick_benchmark_runs_and_reports_every_variant(capsys):
    bench = load_bench("embed")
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
    bench = load_bench("embed")
    texts = bench.commands(50, seed=3)
    assert len(set(texts)) == 50 and texts == bench.commands(50, seed=3)
    assert all(t[0].isupper() and t.endswith(".") for t in texts)
