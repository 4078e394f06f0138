"""The seeded-fault benchmark's ``--quick`` mode runs in-process and meets its targets."""

import importlib.util
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "bench" / "faults.py"


def _load_bench():
    spec = importlib.util.spec_from_file_location("bench_faults", BENCH)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve annotations through sys.modules
    spec.loader.exec_module(module)
    return module


def test_quick_fault_benchmark_catches_every_fault(capsys):
    bench = _load_bench()
    assert bench.main(["--quick", "--mutations", "4", "--perturbations", "1"]) == 0
    out = capsys.readouterr().out
    for text in ("teamdfa verify", "sampling only (peer)", "false alarms: 0", "ratio"):
        assert text in out
    ours, peer, perturbed, control = bench.run(2, 0, quick=True, seed=7, n_controls=1)
    assert ours.injected == 2 and ours.caught == 2 and ours.false_equivalent == 0
    assert peer.injected == 2 and perturbed.injected == 0
    assert control.benign == 1 and control.injected == 0
