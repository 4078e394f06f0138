"""The distiller benchmark's --quick mode runs and reports sane rows."""

from tests.benchmarks import load_bench


def test_bench_distill_quick(capsys):
    module = load_bench("distill")
    rows = module.run(["--quick"])
    assert "ratio" in capsys.readouterr().out
    by_method = {row["method"].split(" (")[0]: row for row in rows}
    assert by_method["DFA table lookup"]["test_seq_acc"] == 1.0
    assert by_method["compiled GRU"]["test_seq_acc"] == 1.0
    assert 0.0 <= by_method["distiller"]["test_seq_acc"] <= 1.0
