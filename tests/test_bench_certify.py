"""The certificate benchmark's --quick mode: compiled tasks certified, no fault certified."""

import importlib.util
from pathlib import Path

import torch

torch.set_num_threads(1)


def test_bench_certify_quick(capsys):
    path = Path(__file__).resolve().parents[1] / "bench" / "certify.py"
    spec = importlib.util.spec_from_file_location("bench_certify", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.main(["--quick", "--threads", "1", "--faults", "1"]) == 0
    out = capsys.readouterr().out
    assert "compiled: 3/3 certified" in out
    assert "ratio" in out
    fault_row = next(line for line in out.splitlines() if line.startswith("| mutated transition"))
    assert fault_row.rstrip(" |").endswith("| 0")
