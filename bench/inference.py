"""Benchmark: one robot's onboard step (GRU + GATv2 policy), torch vs the ONNX export.

One robot's control loop at batch 1 on one thread: its own GRU step on its aggregated
events fused with its node encoder (``robot_update``), then the GATv2 attention over its
``N - 1`` neighbours' messages and the head (``robot_act``), i.e. the two graphs
:func:`teamdfa.policies.export.export_onnx` writes. Sizes: the distiller of the paper
(the library's 19 events, hidden 128, command 32), the default
:class:`teamdfa.policies.gnn.GNNConfig`, the scenarios' 31-dim observation; teams of
3, 6, 9, 12 robots on a complete graph. Variants (all the same per-robot modules):

* ``torch-eager`` (the peer: the prototype's way), ``torch.no_grad`` eager calls;
* ``torch-jit``: each module ``torch.jit.trace`` d and ``torch.jit.freeze`` d;
* ``onnxruntime``: the exported graphs, one thread, sequential execution, every graph
  optimization on (:func:`teamdfa.policies.export.session_options`), ``session.run``
  with preallocated numpy inputs (the plain way to call onnxruntime);
* ``onnx-robot``: the same graphs through :class:`teamdfa.policies.export.OnnxRobot`, the
  onboard runtime (buffers allocated once and bound with onnxruntime I/O binding, the
  first graph's outputs feeding the second without a copy);
* ``numpy``: :class:`teamdfa.policies.rollout.RobotController` (the policy engineer's
  hand-written numpy loop), for reference, when available.

Median and p95 over many steps; ratios are eager's median over the variant's (higher is
faster). Target (policy issue): under 50 us per robot step at 12 robots on one core.

Run ``python bench/inference.py`` (about 30 s) or ``--quick`` (a few seconds).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

OBS_DIM = 31
HIDDEN = 128
COMMAND_DIM = 32
TARGET_US = 50.0
VARIANTS = ("torch-eager", "torch-jit", "onnxruntime", "onnx-robot", "numpy")


@dataclass(frozen=True)
class BenchRow:
    """One variant at one team size: per-robot step latency in microseconds."""

    variant: str
    n_robots: int
    median_us: float
    p95_us: float


def time_call(fn: Callable[[], object], steps: int, warmup: int = 50) -> tuple[float, float]:
    """Median and p95 wall time of ``fn()`` in microseconds over ``steps`` calls."""
    for _ in range(warmup):
        fn()
    samples = np.empty(steps)
    clock = time.perf_counter
    for i in range(steps):
        start = clock()
        fn()
        samples[i] = clock() - start
    return float(np.median(samples)) * 1e6, float(np.percentile(samples, 95)) * 1e6


def build_models(seed: int = 0):
    """A distiller of the paper's size over the library's alphabet and a default policy."""
    import torch
    from teamdfa.automata.library import load_library
    from teamdfa.extract.dataset import global_alphabet
    from teamdfa.extract.model import Distiller, DistillerConfig
    from teamdfa.policies.gnn import GNNConfig, TeamPolicy

    tasks = list(load_library())
    events = global_alphabet([t.dfa for t in tasks])
    subtasks = tuple(dict.fromkeys(str(label) for t in tasks for label in t.dfa.labels))
    torch.manual_seed(seed)
    config = DistillerConfig(
        events=events, subtasks=subtasks, hidden=HIDDEN, command_dim=COMMAND_DIM
    )
    model = Distiller(config).eval()
    policy = TeamPolicy(OBS_DIM, HIDDEN, GNNConfig()).eval()
    with torch.no_grad():  # a trained-looking head (the initial one is scaled by 0.01)
        policy.actor_net.head[-1].weight.normal_(0, 0.1)
    return model, policy


def run(
    sizes: Sequence[int] = (3, 6, 9, 12),
    steps: int = 3000,
    variants: Sequence[str] = VARIANTS,
    export_dir: str | None = None,
) -> list[BenchRow]:
    """Measure every variant at every team size; returns the rows."""
    import torch
    from teamdfa.policies.export import export_onnx, robot_modules

    torch.set_num_threads(1)
    model, policy = build_models()
    modules = robot_modules(model.float(), policy)
    update, act = modules["robot_update"], modules["robot_act"]
    rng = np.random.default_rng(0)
    E, F = model.config.n_events, policy.config.hidden
    with tempfile.TemporaryDirectory() as scratch:
        folder = export_dir or scratch
        if {"onnxruntime", "onnx-robot"} & set(variants):
            export_onnx(model, policy, folder)
        rows: list[BenchRow] = []
        for n in sizes:
            k = n - 1
            own = {
                "hidden": rng.uniform(-1, 1, (1, HIDDEN)).astype(np.float32),
                "events": np.eye(E, dtype=np.float32)[[-1]],
                "projected": rng.normal(size=(1, COMMAND_DIM)).astype(np.float32),
                "obs": rng.normal(size=(1, OBS_DIM)).astype(np.float32),
            }
            received = {
                "neighbour_messages": rng.normal(size=(1, k, F)).astype(np.float32),
                "neighbour_positions": rng.normal(size=(1, k, 2)).astype(np.float32),
                "neighbour_mask": np.ones((1, k), np.float32),
            }
            for variant in variants:
                step = _step_function(
                    variant, update, act, model, policy, own, received, folder, torch
                )
                if step is not None:
                    rows.append(BenchRow(variant, n, *time_call(step, steps)))
    return rows


def _step_function(variant, update, act, model, policy, own, received, folder, torch):
    if variant in ("torch-eager", "torch-jit"):
        own_t = tuple(
            torch.as_tensor(own[name]) for name in ("hidden", "events", "projected", "obs")
        )
        recv_t = tuple(torch.as_tensor(v) for v in received.values())
        first, second = update, act
        if variant == "torch-jit":
            with torch.no_grad(), warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)  # jit.freeze: "use compile"
                _, _, node, message, position = update(*own_t)
                first = torch.jit.freeze(torch.jit.trace(update, own_t, check_trace=False))
                second = torch.jit.freeze(
                    torch.jit.trace(act, (node, message, position, *recv_t), check_trace=False)
                )

        def torch_step():
            with torch.no_grad():
                _, _, node, message, position = first(*own_t)
                return second(node, message, position, *recv_t)

        return torch_step
    if variant == "onnxruntime":
        import onnxruntime as ort
        from teamdfa.policies.export import session_options

        options = session_options(ort, 1)
        first = ort.InferenceSession(os.path.join(folder, "robot_update.onnx"), options)
        second = ort.InferenceSession(os.path.join(folder, "robot_act.onnx"), options)
        feeds = dict(received)

        def ort_step():
            _, _, feeds["node"], feeds["message"], feeds["position"] = first.run(None, own)
            return second.run(None, feeds)

        return ort_step
    if variant == "onnx-robot":
        from teamdfa.policies.export import OnnxRobot

        robot = OnnxRobot(folder, threads=1, max_neighbours=received["neighbour_mask"].shape[1])
        robot.reset(own["projected"][0])
        sources = received["neighbour_messages"][0]
        positions = received["neighbour_positions"][0]
        bits, obs = own["events"][0], own["obs"][0]

        def bound_step():
            robot.step(bits, obs)
            return robot.act(sources, positions)

        return bound_step
    if variant == "numpy":
        try:
            from teamdfa.policies.rollout import RobotController
        except ImportError:
            return None
        robot = RobotController(policy, model, own["projected"][0])
        sources = received["neighbour_messages"][0]
        positions = received["neighbour_positions"][0]
        bits, obs = own["events"][0], own["obs"][0]

        def numpy_step():
            robot.step_gru(bits)
            return robot.act(robot.broadcast(obs), sources, positions)

        return numpy_step
    raise ValueError(f"unknown variant {variant!r}")


def format_table(rows: Sequence[BenchRow]) -> str:
    """The table, with every variant's speed-up over eager torch at the same size."""
    eager = {r.n_robots: r.median_us for r in rows if r.variant == "torch-eager"}
    lines = [f"{'variant':12s} {'robots':>6s} {'median us':>10s} {'p95 us':>8s} {'vs eager':>9s}"]
    for row in rows:
        ratio = eager.get(row.n_robots, float("nan")) / row.median_us
        lines.append(
            f"{row.variant:12s} {row.n_robots:6d} {row.median_us:10.1f} {row.p95_us:8.1f} "
            f"{ratio:8.2f}x"
        )
    largest = max((r.n_robots for r in rows), default=0)
    for row in rows:
        if row.n_robots == largest and row.variant != "torch-eager":
            verdict = "meets" if row.median_us < TARGET_US else "misses"
            lines.append(
                f"target: {row.variant} at {largest} robots {row.median_us:.1f} us per robot "
                f"step (< {TARGET_US:.0f} us: {verdict})"
            )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Print the table; ``--quick`` for a CI smoke run."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="few steps, sizes 3 and 12")
    parser.add_argument("--steps", type=int, default=None, help="timed steps per row")
    parser.add_argument("--sizes", type=int, nargs="+", default=None, help="team sizes")
    args = parser.parse_args(argv)
    steps = args.steps or (200 if args.quick else 3000)
    sizes = tuple(args.sizes or ((3, 12) if args.quick else (3, 6, 9, 12)))
    print(format_table(run(sizes=sizes, steps=steps)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
