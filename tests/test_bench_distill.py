"""The distiller benchmark's --quick mode runs and reports sane rows."""

import importlib.util
from pathlib import Path


def test_bench_distill_quick(capsys):
    path = Path(__file__).resolve().parents[1] / "bench" / "distill.py"
    spec = importlib.util.spec_from_file_location("bench_distill", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    rows = module.run(["--quick"])
    assert "ratio" in capsys.readouterr().out
    by_method = {row["method"].split(" (")[0]: row for row in rows}
    assert by_method["DFA table lookup"]["test_seq_acc"] == 1.0
    assert by_method["compiled GRU"]["test_seq_acc"] == 1.0
    assert 0.0 <= by_method["distiller"]["test_seq_acc"] <= 1.0
