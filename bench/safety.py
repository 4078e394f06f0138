"""Benchmark: per-step solve time of the CBF safety filter at 4, 12 and 50 robots.

A scene sequence is recorded once per team size: robots start on a jittered grid and drive
(at twice ``v_max``, so the velocity box binds) towards the mirror image of their start, all
crossing the centre, with our centralized filter keeping them apart. Every variant then
re-solves the *same* sequence of (positions, nominal commands):

* ``ours-central``: :class:`teamdfa.policies.safety.SafetyFilter`, centralized, OSQP set up
  once (neighbour list) and warm-started; time of the whole ``solve`` call.
* ``ours-central-16gon`` / ``-all``: the same with the 16-gon velocity set, its rows 2 face
  pairs per robot (``speed_slots``, the default) or all 8.
* ``ours-central-16gon-w``: the 16-gon with right of way (``weights``: every third robot
  100, the others 1), the objective's Hessian set once and kept.
* ``ours-decentral``: the decentralized mode (one 2-variable QP per robot, each solved
  exactly, vectorised over the team); total time and time per robot.
* ``cvxpy-param``: the peer, the same QP in cvxpy with Parameters (DPP, built once,
  ``warm_start=True``, OSQP as the solver), every pair a row, as in the Robotarium.
* ``osqp-rebuild``: the naive peer, a fresh OSQP problem with every pair set up each step.

Run ``python bench/safety.py`` (about a minute) or ``--quick`` (a few seconds).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from teamdfa.policies.safety import SafetyConfig, SafetyFilter, cvxpy_reference

CONFIG = SafetyConfig(safe_distance=0.2, gamma=10.0, dt=0.05, v_max=0.5)


@dataclass(frozen=True)
class BenchRow:
    """Timing of one variant at one team size (milliseconds per step)."""

    variant: str
    n_robots: int
    median_ms: float
    p95_ms: float
    per_robot_ms: float | None
    """Decentralized: median time divided by the team size."""
    steps: int
    notes: str = ""


def record_scene(n_robots: int, steps: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """``steps`` pairs ``(positions (n, 2), u_nom (n, 2))`` of robots crossing the centre."""
    rng = np.random.default_rng(seed)
    side = 2.5 * CONFIG.safe_distance * np.sqrt(n_robots)
    cells = int(np.ceil(np.sqrt(n_robots)))
    ticks = (np.arange(cells) + 0.5) * side / cells - side / 2
    grid = np.stack(np.meshgrid(ticks, ticks), axis=-1).reshape(-1, 2)
    positions = grid[rng.permutation(len(grid))[:n_robots]] + rng.uniform(
        -0.03, 0.03, (n_robots, 2)
    )
    goals = -positions + rng.uniform(-0.05, 0.05, (n_robots, 2))
    safety = SafetyFilter(n_robots, CONFIG)
    frames = []
    for _ in range(steps):
        direction = goals - positions
        norm = np.linalg.norm(direction, axis=1, keepdims=True)
        u_nom = 2 * CONFIG.v_max * direction / np.maximum(norm, 2 * CONFIG.v_max)
        frames.append((positions.copy(), u_nom))
        positions = positions + safety.filter(positions, u_nom) * CONFIG.dt
    return frames


def _time_steps(solve, frames, clock) -> np.ndarray:
    times = np.empty(len(frames))
    for k, (positions, u_nom) in enumerate(frames):
        start = clock()
        solve(positions, u_nom)
        times[k] = clock() - start
    return times * 1e3


def _right_of_way(n_robots: int) -> np.ndarray:
    """Weights of the ``-w`` variant: 100 for every third robot, 1 for the others."""
    return np.where(np.arange(n_robots) % 3 == 0, 100.0, 1.0)


def _rebuild_osqp(n_robots: int):
    """The naive peer: set up a fresh OSQP problem (all pairs, box) every step."""
    import osqp
    import scipy.sparse as sparse

    first, second = np.triu_indices(n_robots, 1)
    m = len(first)
    rows = np.repeat(np.arange(m), 4)
    cols = np.stack([2 * first, 2 * first + 1, 2 * second, 2 * second + 1], axis=1).ravel()
    distance = CONFIG.safe_distance + CONFIG.margin

    def solve(positions, u_nom):
        offsets = positions[first] - positions[second]
        values = np.concatenate([-2 * offsets, 2 * offsets], axis=1).ravel()
        pairs = sparse.coo_matrix((values, (rows, cols)), shape=(m, 2 * n_robots))
        a = sparse.vstack([pairs, sparse.identity(2 * n_robots)], format="csc")
        h = (offsets**2).sum(axis=1) - distance**2
        upper = np.concatenate([CONFIG.gamma * h, np.full(2 * n_robots, CONFIG.v_max)])
        lower = np.concatenate([np.full(m, -np.inf), np.full(2 * n_robots, -CONFIG.v_max)])
        solver = osqp.OSQP()
        solver.setup(
            sparse.identity(2 * n_robots, format="csc"),
            -u_nom.ravel(),
            a,
            lower,
            upper,
            verbose=False,
            eps_abs=CONFIG.eps_abs,
            eps_rel=CONFIG.eps_rel,
        )
        return solver.solve(raise_error=False).x

    return solve


def run(
    sizes: Sequence[int] = (4, 12, 50),
    steps: int = 200,
    seed: int = 0,
    peers: bool = True,
    clock: str = "wall",
) -> list[BenchRow]:
    """Time every variant on one recorded scene per team size.

    ``clock="cpu"`` times with this thread's CPU time, which a loaded machine disturbs less
    than wall time (both exclude nothing the solve itself does: it is single-threaded).
    """
    timer = time.perf_counter if clock == "wall" else time.thread_time
    rows: list[BenchRow] = []
    for n in sizes:
        frames = record_scene(n, steps, seed)
        central = SafetyFilter(n, CONFIG)
        decentral = SafetyFilter(n, dataclasses.replace(CONFIG, mode="decentralized"))
        polygon = dataclasses.replace(CONFIG, speed_set="polygon")
        variants = {
            "ours-central": central.solve,
            "ours-decentral": decentral.solve,
            # The velocity set of speed-limited robots (what the scenarios' rollouts use).
            "ours-central-16gon": SafetyFilter(n, polygon).solve,
            # Every face pair of the 16-gon as a row (no speed slots).
            "ours-central-16gon-all": SafetyFilter(
                n, dataclasses.replace(polygon, speed_slots=None)
            ).solve,
            "ours-decentral-16gon": SafetyFilter(
                n, dataclasses.replace(polygon, mode="decentralized")
            ).solve,
            # Right of way: every third robot weighs 100 (a carrier among teammates).
            "ours-central-16gon-w": functools.partial(
                SafetyFilter(n, polygon).solve, weights=_right_of_way(n)
            ),
        }
        if peers:
            reference = cvxpy_reference(n, CONFIG, solver="OSQP")
            variants["cvxpy-param"] = reference.filter
            variants["osqp-rebuild"] = _rebuild_osqp(n)
        for name, solve in variants.items():
            solve(*frames[0])  # set-up and canonicalization are not per-step costs
            times = _time_steps(solve, frames, timer)
            notes = ""
            if name == "ours-central":
                notes = f"rebuilds {central.n_rebuilds - 1}/{len(frames)}"
            rows.append(
                BenchRow(
                    variant=name,
                    n_robots=n,
                    median_ms=float(np.median(times)),
                    p95_ms=float(np.percentile(times, 95)),
                    per_robot_ms=float(np.median(times)) / n
                    if name.startswith("ours-decentral")
                    else None,
                    steps=len(frames),
                    notes=notes,
                )
            )
    return rows


def format_table(rows: Sequence[BenchRow]) -> str:
    """Plain-text table with each variant's median ratio to ``ours-central``."""
    ours = {row.n_robots: row.median_ms for row in rows if row.variant == "ours-central"}
    lines = [
        f"{'variant':<22}{'robots':>7}{'median ms':>11}{'p95 ms':>9}{'per robot':>11}"
        f"{'x ours':>8}  notes"
    ]
    for row in rows:
        per_robot = "" if row.per_robot_ms is None else f"{row.per_robot_ms:.4f}"
        ratio = row.median_ms / ours[row.n_robots] if row.n_robots in ours else float("nan")
        lines.append(
            f"{row.variant:<22}{row.n_robots:>7}{row.median_ms:>11.3f}{row.p95_ms:>9.3f}"
            f"{per_robot:>11}{ratio:>8.2f}  {row.notes}"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Command line entry point; returns the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="CI smoke: 4 and 12 robots, 20 steps")
    parser.add_argument("--robots", type=int, nargs="+", default=None, help="team sizes")
    parser.add_argument("--steps", type=int, default=None, help="steps per scene")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-peers", action="store_true", help="time only our filter")
    parser.add_argument(
        "--clock", choices=("wall", "cpu"), default="wall", help="wall time or thread CPU time"
    )
    args = parser.parse_args(argv)
    sizes = args.robots or ((4, 12) if args.quick else (4, 12, 50))
    steps = args.steps or (20 if args.quick else 200)
    rows = run(sizes, steps, args.seed, peers=not args.no_peers, clock=args.clock)
    print(f"clock: {args.clock}; {steps} steps per team size")
    print(format_table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
