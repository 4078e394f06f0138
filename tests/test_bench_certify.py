"""The certificate benchmark's --quick mode: compiled tasks certified, no fault certified."""

import torch

from tests.benchmarks import load_bench

torch.set_num_threads(1)


def test_bench_certify_quick(capsys):
    module = load_bench("certify")
    assert module.main(["--quick", "--threads", "1", "--faults", "1"]) == 0
    out = capsys.readouterr().out
    assert "compiled: 3/3 certified" in out
    assert "ratio" in out
    fault_row = next(line for line in out.splitlines() if line.startswith("| mutated transition"))
    assert fault_row.rstrip(" |").endswith("| 0")
