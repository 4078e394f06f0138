"""Smoke test: ``bench/envs.py --quick`` runs in-process and reports every path."""

from __future__ import annotations

from tests.benchmarks import load_bench


def test_bench_envs_quick(capsys):
    bench = load_bench("envs")
    rows = bench.main(["--quick", "--n-envs", "8", "--no-vmas"])
    printed = capsys.readouterr().out
    assert "robot-steps/s" in printed and "unavailable" in printed
    paths = {(row.scenario, row.n_robots, row.path.split()[0]) for row in rows}
    for name in ("multi_room", "retrieve_flag", "search_rescue"):
        for n in (4, 12):
            assert {(name, n, "pettingzoo"), (name, n, "batched")} <= paths
    assert all(row.robot_steps_per_cpu_s > 0 for row in rows)


def test_bench_envs_vmas_peer_is_measured_or_reported(capsys):
    bench = load_bench("envs")
    row = bench.bench_vmas(4, 4, 2)
    assert row is None or row.robot_steps_per_cpu_s > 0
