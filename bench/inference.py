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
  hand-written numpy loop), for reference, when available;
* ``onboard``: :class:`teamdfa.policies.onboard.OnboardRobot`, the fused float32 numpy
  step (re-laid-out weights, preallocated buffers, one product per layer group).

Every step is timed on its own with two clocks: the calling thread's CPU time
(``time.thread_time_ns``, what the step cost one core, blind to the other processes that
share the machine; every variant runs on this one thread: torch and onnxruntime are set to
one thread and numpy's BLAS is limited to one with threadpoolctl) and wall time
(``time.perf_counter_ns``, which a loaded machine inflates); the clocks' own cost is
measured and subtracted. Each variant and size is measured ``--repeats`` times,
interleaved; a row gives the median over repeats of each repeat's median and p95. Ratios
are eager's CPU median over the variant's (higher is faster). Target (policy issue): under
50 us per robot step at 12 robots on one core.

Run ``python bench/inference.py`` (about a minute) or ``--quick`` (a few seconds).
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
VARIANTS = ("torch-eager", "torch-jit", "onnxruntime", "onnx-robot", "numpy", "onboard")


@dataclass(frozen=True)
class BenchRow:
    """One variant at one team size: per-robot step latency in microseconds."""

    variant: str
    n_robots: int
    median_us: float
    """CPU time of the calling thread per step: median (over repeats) of the medians."""
    p95_us: float
    """CPU time per step: median (over repeats) of the 95th percentiles."""
    wall_median_us: float = float("nan")
    """Wall time per step: median of the medians (inflated when the machine is loaded)."""
    wall_p95_us: float = float("nan")
    """Wall time per step: median of the 95th percentiles."""
    repeats: int = 1
    """Independent measurements the row summarizes."""


@dataclass(frozen=True)
class Timing:
    """Per-step samples of one measurement, in microseconds."""

    cpu_us: np.ndarray
    wall_us: np.ndarray


def time_call(fn: Callable[[], object], steps: int, warmup: int = 50) -> Timing:
    """CPU (calling thread) and wall time of each of ``steps`` calls of ``fn()``, minus the
    clocks' own cost (the median of empty intervals)."""
    for _ in range(warmup):
        fn()
    cpu, wall = np.empty(steps), np.empty(steps)
    thread, perf = time.thread_time_ns, time.perf_counter_ns
    for i in range(steps):
        w0 = perf()
        c0 = thread()
        fn()
        c1 = thread()
        w1 = perf()
        cpu[i], wall[i] = c1 - c0, w1 - w0
    empty_cpu, empty_wall = np.empty(200), np.empty(200)
    for i in range(200):
        w0 = perf()
        c0 = thread()
        c1 = thread()
        w1 = perf()
        empty_cpu[i], empty_wall[i] = c1 - c0, w1 - w0
    cpu = np.maximum(cpu - np.median(empty_cpu), 0.0) / 1e3
    wall = np.maximum(wall - np.median(empty_wall), 0.0) / 1e3
    return Timing(cpu, wall)


def summarize(variant: str, n_robots: int, timings: Sequence[Timing]) -> BenchRow:
    """One row from the repeats of one variant at one size."""

    def median_of(values):
        return float(np.median(values))

    return BenchRow(
        variant,
        n_robots,
        median_of([np.median(t.cpu_us) for t in timings]),
        median_of([np.percentile(t.cpu_us, 95) for t in timings]),
        median_of([np.median(t.wall_us) for t in timings]),
        median_of([np.percentile(t.wall_us, 95) for t in timings]),
        len(timings),
    )


POINTER_COLUMNS = (4, 6, 8, 10, 12, 14, 16)  # seven candidate targets, as the scenarios


def build_models(seed: int = 0, pointer: bool = False):
    """A distiller of the paper's size over the library's alphabet and a default policy
    (with a pointer head over seven targets when ``pointer``)."""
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
    gnn = GNNConfig(target_columns=POINTER_COLUMNS if pointer else ())
    policy = TeamPolicy(OBS_DIM, HIDDEN, gnn).eval()
    with torch.no_grad():  # a trained-looking head (the initial one is scaled by 0.01)
        policy.actor_net.head[-1].weight.normal_(0, 0.1)
    return model, policy


def run(
    sizes: Sequence[int] = (3, 6, 9, 12),
    steps: int = 3000,
    variants: Sequence[str] = VARIANTS,
    export_dir: str | None = None,
    repeats: int = 1,
    pointer: bool = False,
) -> list[BenchRow]:
    """Measure every variant at every team size ``repeats`` times (interleaved, so a change
    of load touches every variant alike); returns one row per variant and size."""
    import torch

    torch.set_num_threads(1)
    with _one_blas_thread():
        return _run(torch, sizes, steps, variants, export_dir, repeats, pointer)


def _run(torch, sizes, steps, variants, export_dir, repeats, pointer) -> list[BenchRow]:
    from teamdfa.policies.export import export_onnx, robot_modules

    model, policy = build_models(pointer=pointer)
    modules = robot_modules(model.float(), policy)
    update, act = modules["robot_update"], modules["robot_act"]
    rng = np.random.default_rng(0)
    E, F = model.config.n_events, policy.config.hidden
    with tempfile.TemporaryDirectory() as scratch:
        folder = export_dir or scratch
        if {"onnxruntime", "onnx-robot"} & set(variants):
            export_onnx(model, policy, folder)
        steppers = {}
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
                    steppers[variant, n] = step
        timings: dict[tuple[str, int], list[Timing]] = {key: [] for key in steppers}
        for _ in range(repeats):
            for key, step in steppers.items():
                timings[key].append(time_call(step, steps))
    return [summarize(variant, n, timings[variant, n]) for variant, n in steppers]


class _one_blas_thread:
    """numpy's BLAS limited to one thread (threadpoolctl, when installed)."""

    def __enter__(self):
        try:
            from threadpoolctl import threadpool_limits
        except ImportError:
            self.limits = None
        else:
            self.limits = threadpool_limits(1)
        return self

    def __exit__(self, *exc) -> None:
        if self.limits is not None:
            self.limits.unregister()


def _step_function(variant, update, act, model, policy, own, received, folder, torch):
    if variant in ("torch-eager", "torch-jit"):
        own_t = tuple(
            torch.as_tensor(own[name]) for name in ("hidden", "events", "projected", "obs")
        )
        recv_t = tuple(torch.as_tensor(v) for v in received.values())
        if act.pointer:  # a pointer head's robot_act also reads the observation
            recv_t = (*recv_t, own_t[3])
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
        if "obs" in {i.name for i in second.get_inputs()}:
            feeds["obs"] = own["obs"]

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

        extra = {"obs": obs} if len(getattr(robot, "targets", ())) else {}  # pointer head

        def numpy_step():
            robot.step_gru(bits)
            return robot.act(robot.broadcast(obs), sources, positions, **extra)

        return numpy_step
    if variant == "onboard":
        from teamdfa.policies.onboard import OnboardRobot

        robot = OnboardRobot.from_torch(model, policy)
        robot.reset(own["projected"][0])
        sources = received["neighbour_messages"][0]
        positions = received["neighbour_positions"][0]
        bits, obs = own["events"][0], own["obs"][0]

        def onboard_step():
            robot.step(bits, obs)
            return robot.act(sources, positions)

        return onboard_step
    raise ValueError(f"unknown variant {variant!r}")


def format_table(rows: Sequence[BenchRow]) -> str:
    """The table, with every variant's speed-up over eager torch at the same size."""
    eager = {r.n_robots: r.median_us for r in rows if r.variant == "torch-eager"}
    repeats = max((r.repeats for r in rows), default=1)
    lines = [
        f"per robot step, us; cpu = calling thread's CPU time, wall = elapsed; "
        f"median of {repeats} repeat(s)",
        f"{'variant':12s} {'robots':>6s} {'cpu med':>8s} {'cpu p95':>8s} {'wall med':>9s} "
        f"{'wall p95':>9s} {'vs eager':>9s}",
    ]
    for row in rows:
        ratio = eager.get(row.n_robots, float("nan")) / row.median_us
        lines.append(
            f"{row.variant:12s} {row.n_robots:6d} {row.median_us:8.1f} {row.p95_us:8.1f} "
            f"{row.wall_median_us:9.1f} {row.wall_p95_us:9.1f} {ratio:8.2f}x"
        )
    largest = max((r.n_robots for r in rows), default=0)
    for row in rows:
        if row.n_robots == largest and row.variant != "torch-eager":
            verdict = "meets" if row.median_us < TARGET_US else "misses"
            lines.append(
                f"target: {row.variant} at {largest} robots {row.median_us:.1f} us CPU per "
                f"robot step (< {TARGET_US:.0f} us: {verdict})"
            )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Print the table; ``--quick`` for a CI smoke run."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="few steps, sizes 3 and 12")
    parser.add_argument("--steps", type=int, default=None, help="timed steps per row")
    parser.add_argument("--sizes", type=int, nargs="+", default=None, help="team sizes")
    parser.add_argument(
        "--repeats", type=int, default=None, help="measurements per row (default 3, quick 1)"
    )
    parser.add_argument(
        "--variants", nargs="+", default=None, choices=VARIANTS, help="variants (default all)"
    )
    parser.add_argument(
        "--pointer", action="store_true", help="a policy with a pointer head over 7 targets"
    )
    args = parser.parse_args(argv)
    steps = args.steps or (200 if args.quick else 2000)
    sizes = tuple(args.sizes or ((3, 12) if args.quick else (3, 6, 9, 12)))
    repeats = args.repeats or (1 if args.quick else 3)
    variants = tuple(args.variants or VARIANTS)
    rows = run(sizes=sizes, steps=steps, variants=variants, repeats=repeats, pointer=args.pointer)
    print(format_table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
