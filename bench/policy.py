"""Benchmark: policy + GRU inference per robot per control loop, on one CPU core.

One robot's loop is its own GRU-copy step on its aggregated events plus the GATv2
policy over its neighbours (batch 1; the distiller's size: 19 events, hidden 128,
command 32; the default :class:`teamdfa.policies.gnn.GNNConfig`). At ``N`` robots on a
complete graph each robot attends over ``N - 1`` neighbours. Variants:

* ``ours-numpy``: :class:`teamdfa.policies.rollout.RobotController` (numpy; the command
  term of the GRU input folded into a bias; neighbours broadcast their node message);
* ``torch-eager`` (peer, the prototype's way): the same loop in eager PyTorch, GRU cell
  plus the actor over the robot's neighbourhood (``(1, N, ...)`` tensors);
* ``torch-jit``: that loop traced and frozen with TorchScript (``torch.jit.freeze``);
* ``team-batched``: the whole team in one eager call (GRU for ``N`` robots + actor),
  divided by ``N`` (a centralized simulator's cost, not a robot's latency).

Also reports the dense GATv2 layer alone for a team (the reason for not using
``torch_geometric``, which is not installed, at these sizes).

Run ``python bench/policy.py`` (about 20 s) or ``--quick`` (a few seconds).
"""

from __future__ import annotations

import argparse
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from teamdfa.extract.model import Distiller, DistillerConfig
from teamdfa.policies.gnn import GNNConfig, TeamPolicy
from teamdfa.policies.rollout import RobotController

EVENTS = (*(f"e{i}" for i in range(18)), "No event")
OBS_DIM = 31


@dataclass(frozen=True)
class BenchRow:
    """Per-robot time of one variant at one team size (microseconds per loop)."""

    variant: str
    n_robots: int
    median_us: float
    p90_us: float


def _time(fn, repeats: int) -> tuple[float, float]:
    for _ in range(min(20, repeats)):
        fn()
    samples = np.empty(repeats)
    for i in range(repeats):
        start = time.perf_counter()
        fn()
        samples[i] = time.perf_counter() - start
    return float(np.median(samples)) * 1e6, float(np.percentile(samples, 90)) * 1e6


def _models(seed: int = 0):
    torch.manual_seed(seed)
    model = Distiller(DistillerConfig(events=EVENTS, subtasks=("a", "b"), hidden=128)).eval()
    policy = TeamPolicy(OBS_DIM, 128, GNNConfig()).eval()
    return model, policy


class _EagerRobot(torch.nn.Module):
    """One robot's loop in torch: GRU cell step + actor over its neighbourhood."""

    def __init__(self, model: Distiller, policy: TeamPolicy) -> None:
        super().__init__()
        gru = model.gru
        self.cell = torch.nn.GRUCell(gru.input_size, gru.hidden_size)
        self.cell.load_state_dict(
            {
                "weight_ih": gru.weight_ih_l0,
                "weight_hh": gru.weight_hh_l0,
                "bias_ih": gru.bias_ih_l0,
                "bias_hh": gru.bias_hh_l0,
            }
        )
        self.actor = policy.actor_net

    def forward(self, events, projected, state, obs, cond):
        x = self.cell(torch.cat([events, projected], -1), state)
        cond = torch.cat([x.unsqueeze(1), cond], 1)
        return self.actor(obs, cond, None)[:, 0], x


def run(
    sizes: Sequence[int] = (3, 6, 12), repeats: int = 2000, peers: bool = True
) -> list[BenchRow]:
    """Measure every variant at every team size; returns the rows."""
    torch.set_num_threads(1)
    model, policy = _models()
    rng = np.random.default_rng(0)
    projected = rng.normal(size=32).astype(np.float32)
    rows = []
    with torch.no_grad():
        for n in sizes:
            rows += _size_rows(n, model, policy, projected, rng, repeats, peers)
    return rows


def _size_rows(n, model, policy, projected, rng, repeats: int, peers: bool) -> list[BenchRow]:
    rows = []
    robot = RobotController(policy, model, projected)
    obs = rng.normal(size=(n, OBS_DIM)).astype(np.float32)
    bits = np.zeros(len(EVENTS), np.float32)
    bits[-1] = 1.0
    messages = [robot.broadcast(obs[j]) for j in range(1, n)]
    sources = np.array([m[1] for m in messages]).reshape(n - 1, -1)
    positions = np.array([m[2] for m in messages]).reshape(n - 1, 2)

    def numpy_loop():
        robot.step_gru(bits)
        own = robot.broadcast(obs[0])
        return robot.act(own, sources, positions)

    rows.append(BenchRow("ours-numpy", n, *_time(numpy_loop, repeats)))
    if not peers:
        return rows
    eager = _EagerRobot(model, policy).eval()
    args = (
        torch.as_tensor(bits)[None],
        torch.as_tensor(projected)[None],
        torch.zeros(1, 128),
        torch.as_tensor(obs)[None],
        torch.zeros(1, n - 1, 128),
    )
    rows.append(BenchRow("torch-eager", n, *_time(lambda: eager(*args), repeats)))
    with warnings.catch_warnings():  # TorchScript is deprecated but is the prototype's peer
        warnings.simplefilter("ignore", DeprecationWarning)
        frozen = torch.jit.freeze(torch.jit.trace(eager, args, check_trace=False))
    rows.append(BenchRow("torch-jit", n, *_time(lambda: frozen(*args), repeats)))
    cell = eager.cell
    team_obs, team_adj = torch.as_tensor(obs)[None], torch.ones(1, n, n, dtype=torch.bool)
    team_in = torch.cat(
        [torch.as_tensor(bits).expand(n, -1), torch.as_tensor(projected).expand(n, -1)], -1
    )
    state = torch.zeros(n, 128)

    def team():
        x = cell(team_in, state)
        return policy.actor(team_obs, x[None], team_adj)

    median, p90 = _time(team, max(repeats // 4, 10))
    rows.append(BenchRow("team-batched", n, median / n, p90 / n))
    h = torch.randn(1, n, 64)
    rel = torch.randn(1, n, n, 2)
    layer = policy.actor_net.attention
    median, p90 = _time(lambda: layer(h, rel, team_adj), max(repeats // 4, 10))
    rows.append(BenchRow("gatv2-layer-team", n, median, p90))
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    """Print the table; ``--quick`` for a CI smoke run."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="few repeats, sizes 3 and 12")
    parser.add_argument("--repeats", type=int, default=None)
    args = parser.parse_args(argv)
    repeats = args.repeats or (200 if args.quick else 3000)
    sizes = (3, 12) if args.quick else (3, 6, 9, 12)
    rows = run(sizes=sizes, repeats=repeats)
    eager = {r.n_robots: r.median_us for r in rows if r.variant == "torch-eager"}
    print(f"{'variant':18s} {'robots':>6s} {'median us':>10s} {'p90 us':>9s} {'vs eager':>9s}")
    for row in rows:
        ratio = eager.get(row.n_robots, float("nan")) / row.median_us
        note = "" if row.variant == "gatv2-layer-team" else f"{ratio:8.2f}x"
        print(
            f"{row.variant:18s} {row.n_robots:6d} {row.median_us:10.1f} {row.p90_us:9.1f} {note:>9s}"
        )
    target = [r for r in rows if r.variant == "ours-numpy" and r.n_robots == max(sizes)]
    if target:
        verdict = "meets" if target[0].median_us < 50 else "misses"
        print(
            f"target: one robot's loop at {max(sizes)} robots {target[0].median_us:.1f} us "
            f"(< 50 us: {verdict})"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
