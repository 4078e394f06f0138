"""The automata benchmark's ``--quick`` mode runs in-process and prints its table."""

from tests.benchmarks import load_bench


def test_quick_benchmark_prints_the_table(capsys):
    bench = load_bench("automata")
    assert bench.main(["--quick"]) == 0
    out = capsys.readouterr().out
    assert "minimize random 1,000" in out and "equivalence random 1,000" in out
    table = out.split("peer time / our time")[1]
    assert "automata-lib" in table
    # every row has our time and either a peer ratio or the reason there is none
    rows = [line for line in table.splitlines() if line.startswith(("minimize", "product", "equ"))]
    assert len(rows) == 6
    for line in rows:
        assert "x)" in line or "not installed" in line or "timeout" in line


def test_workloads_are_what_they_claim():
    bench = load_bench("automata")
    from teamdfa.automata.search import equivalent

    a, b = bench.build(bench.Case("equivalence", "random", 300))
    assert a != b and equivalent(a, b)
    (chain,) = bench.build(bench.Case("minimize", "chain", 100))
    assert bench.run_ours(bench.Case("minimize", "chain", 100), (chain,)) == 100
