"""The seeded-fault benchmark's ``--quick`` mode runs in-process and meets its targets."""

from tests.benchmarks import load_bench


def test_quick_fault_benchmark_catches_every_fault(capsys):
    bench = load_bench("faults")
    assert bench.main(["--quick", "--mutations", "4", "--perturbations", "1"]) == 0
    out = capsys.readouterr().out
    for text in ("teamdfa verify", "sampling only (peer)", "false alarms: 0", "ratio"):
        assert text in out
    ours, peer, perturbed, control = bench.run(2, 0, quick=True, seed=7, n_controls=1)
    assert ours.injected == 2 and ours.caught == 2 and ours.false_equivalent == 0
    assert peer.injected == 2 and perturbed.injected == 0
    assert control.benign == 1 and control.injected == 0
