"""Environment throughput: robot-steps per second per core, teamdfa vs VMAS navigation.

For each scenario at 4 and 12 robots, random velocity commands are stepped through
(a) the PettingZoo ``ParallelEnv`` API (one copy, dicts per agent) and (b) the
batched runner (``n_envs`` copies in one pymunk space, numpy in/out). The peer is
VMAS's ``navigation`` scenario on CPU (torch, one thread), measured in the same
run; ``ratio`` is ours over VMAS at the same team size. Rates use this process's
CPU time (``time.process_time``), i.e. per core, which is robust to other load on
a shared machine; wall-clock rates and the load average are printed too. Batched
rates are the median of ``--repeats`` timings (3 by default).

    python bench/envs.py            # full run (about a minute)
    python bench/envs.py --quick    # CI smoke (a few seconds)
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from dataclasses import dataclass

import numpy as np
from teamdfa.envs import SCENARIOS, make, make_batched

TARGETS = {4: 800_000, 12: 500_000}  # batched robot-steps/s per core (the goal)


@dataclass
class Row:
    """One measurement."""

    scenario: str
    n_robots: int
    path: str
    robot_steps_per_cpu_s: float
    robot_steps_per_wall_s: float


def _timed(fn, steps: int, robots_per_step: int) -> tuple[float, float]:
    cpu, wall = time.process_time(), time.perf_counter()
    fn(steps)
    cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
    total = steps * robots_per_step
    return total / max(cpu, 1e-9), total / max(wall, 1e-9)


def bench_pettingzoo(name: str, n_robots: int, steps: int) -> Row:
    """Random actions through the PettingZoo API (one copy)."""
    env = make(name, n_robots=n_robots)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (64, n_robots, 2)).astype(np.float32)
    env.reset(seed=0)

    def run(k: int) -> None:
        for i in range(k):
            if not env.agents:
                env.reset()
            env.step({a: actions[i % 64, j] for j, a in enumerate(env.agents)})

    run(5)
    cpu, wall = _timed(run, steps, n_robots)
    return Row(name, n_robots, "pettingzoo", cpu, wall)


def bench_batched(name: str, n_robots: int, n_envs: int, steps: int, repeats: int = 1) -> Row:
    """Random actions through the batched runner (one process, one space).

    With ``repeats > 1`` the ``steps`` are timed that many times and the median
    rate is reported (robust to bursts of load on a shared machine).
    """
    env = make_batched(name, n_envs=n_envs, seed=0, n_robots=n_robots)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (16, n_envs, n_robots, 2))
    env.reset(seed=0)

    def run(k: int) -> None:
        for i in range(k):
            env.step(actions[i % 16])

    run(5)
    rates = [_timed(run, steps, n_envs * n_robots) for _ in range(max(1, repeats))]
    cpu = statistics.median(rate[0] for rate in rates)
    wall = statistics.median(rate[1] for rate in rates)
    return Row(name, n_robots, f"batched x{n_envs}", cpu, wall)


def bench_vmas(n_robots: int, n_envs: int, steps: int) -> Row | None:
    """VMAS navigation on CPU, one torch thread; None when VMAS is unavailable."""
    try:
        import torch
        import vmas
    except ImportError:
        return None
    try:
        torch.set_num_threads(1)
        env = vmas.make_env(
            "navigation",
            num_envs=n_envs,
            device="cpu",
            continuous_actions=True,
            n_agents=n_robots,
            seed=0,
        )
        env.reset()
        generator = torch.Generator().manual_seed(0)
        actions = [torch.rand(n_envs, 2, generator=generator) * 2 - 1 for _ in env.agents]

        def run(k: int) -> None:
            for _ in range(k):
                env.step(actions)

        run(2)
        cpu, wall = _timed(run, steps, n_envs * n_robots)
    except Exception as error:  # a peer that will not run is reported, not fatal
        print(f"VMAS navigation failed: {type(error).__name__}: {error}")
        return None
    return Row("vmas navigation", n_robots, f"vmas x{n_envs}", cpu, wall)


def main(argv: list[str] | None = None) -> list[Row]:
    """Run the benchmark, print the table, return the rows."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="tiny CI smoke run")
    parser.add_argument("--n-envs", type=int, default=None, help="batched copies (default 256)")
    parser.add_argument("--scenarios", nargs="*", default=list(SCENARIOS))
    parser.add_argument("--no-vmas", action="store_true", help="skip the VMAS peer")
    parser.add_argument(
        "--repeats", type=int, default=None, help="batched timings per row, median (default 3)"
    )
    args = parser.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    n_envs = args.n_envs or (16 if args.quick else 256)
    pz_steps = 30 if args.quick else 1500
    batch_steps = 5 if args.quick else 200
    repeats = args.repeats or (1 if args.quick else 3)
    vmas_steps = 5 if args.quick else 30
    load_before = os.getloadavg()
    rows: list[Row] = []
    vmas_rows: dict[int, Row | None] = {}
    for n_robots in (4, 12):
        vmas_rows[n_robots] = None if args.no_vmas else bench_vmas(n_robots, n_envs, vmas_steps)
        for name in args.scenarios:
            rows.append(bench_pettingzoo(name, n_robots, pz_steps))
            rows.append(bench_batched(name, n_robots, n_envs, batch_steps, repeats))
    load_after = os.getloadavg()
    print(
        f"load average before {load_before[0]:.2f}, after {load_after[0]:.2f} "
        f"on {os.cpu_count()} cores; rates per CPU-second of this process"
    )
    header = f"{'scenario':<16}{'robots':>7}  {'path':<14}{'robot-steps/s':>15}{'(wall)':>12}{'vs VMAS':>9}{'target':>10}"
    print(header)
    print("-" * len(header))
    for n_robots in (4, 12):
        peer = vmas_rows[n_robots]
        for row in [r for r in rows if r.n_robots == n_robots]:
            ratio = (
                f"{row.robot_steps_per_cpu_s / peer.robot_steps_per_cpu_s:8.1f}x"
                if peer
                else "      n/a"
            )
            target = ""
            if row.path.startswith("batched"):
                ok = row.robot_steps_per_cpu_s >= TARGETS[n_robots]
                target = f"{'met' if ok else 'missed':>10}"
            print(
                f"{row.scenario:<16}{row.n_robots:>7}  {row.path:<14}"
                f"{row.robot_steps_per_cpu_s:>15,.0f}{row.robot_steps_per_wall_s:>12,.0f}{ratio}{target}"
            )
        if peer:
            print(
                f"{peer.scenario:<16}{peer.n_robots:>7}  {peer.path:<14}"
                f"{peer.robot_steps_per_cpu_s:>15,.0f}{peer.robot_steps_per_wall_s:>12,.0f}{'1.0x':>9}"
            )
        else:
            print(f"{'vmas navigation':<16}{n_robots:>7}  unavailable")
    return rows


if __name__ == "__main__":
    main()
