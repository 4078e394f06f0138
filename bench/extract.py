"""Benchmark: DFA extraction from GRUs, ours (batched L*, clustering) against AALpy.

Suites (each GRU is a DFA compiled exactly into distiller weights with
:func:`teamdfa.extract.compile.compile_dfa`, so the true automaton is known):

* ``library``: the built-in tasks (19 events, "No event" included);
* ``random``: random DFAs (2-11 states, 2-4 events, 3 shared labels, so labels alone do
  not give the states);
* ``procedural`` (``--procedural N``): the first N tasks of the procedural library
  (:func:`teamdfa.automata.procedural.generate_tasks`, seed 0, as ``teamdfa distill
  --procedural`` builds it): ours only, reporting the fraction extracted exactly and the
  seconds per task.

Variants, all on the same GRU in float64:

* ``ours-lstar``: :func:`teamdfa.extract.extraction.extract_dfa` with ``method="lstar"``,
  equivalence queries against the spec (the information AALpy's oracle has); membership
  answers are predicted by the spec and all confirmed on the GRU in one batched pass per
  depth (:mod:`teamdfa.extract.lstar`: the same run, queries and GRU steps as on the
  GRU's answers alone, which the queries and steps columns count);
* ``ours-lstar+confirm``: the same, and the spec's final verdict confirmed by the
  abstraction oracle (exploring the GRU: the default of ``extract_dfa``);
* ``ours-cluster``: ``method="cluster"`` (exploration, k-means per label, refinement);
* ``aalpy-lstar`` / ``aalpy-kv``: AALpy's ``run_Lstar`` / ``run_KV`` (``automaton_type=
  "moore"``, Rivest-Schapire, AALpy's cache on) with the GRU wrapped as its SUL (one symbol
  per ``step``) and a perfect-knowledge equivalence oracle on the spec (the same
  information our spec oracle has).

GRU compilation is done before timing. Reported per variant: tasks recovered exactly (equal label traces on every word, minimal),
membership queries (words asked), GRU cell steps, total seconds, and our speed-up over the
variant. ``--model DIR --dataset DIR`` instead extracts every task of a trained distiller
(exactness against the library spec, median / max seconds per task, and whether 10
extractor seeds give one DFA).

Run ``python bench/extract.py`` (library + 1,000 random DFAs; AALpy on a subset, it is
slow) or ``--quick`` (a few seconds); ``--repeats 3`` reports the median seconds of 3 runs
of every variant (the machine's load moves single runs). AALpy is a benchmark-only
dependency (``pip install aalpy``).
"""

from __future__ import annotations

import argparse
import importlib.util
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import torch
from teamdfa.automata.dfa import DFA
from teamdfa.automata.minimize import minimize
from teamdfa.automata.random import random_dfa
from teamdfa.automata.search import find_counterexample
from teamdfa.extract.compile import compile_dfa
from teamdfa.extract.extraction import extract_dfa
from teamdfa.extract.sul import GRUSystem


@dataclass(frozen=True)
class BenchRow:
    """Totals of one variant on one suite."""

    suite: str
    variant: str
    n_tasks: int
    exact: int
    membership_queries: int
    gru_steps: int
    seconds: float
    speedup: float | None = None  # ours-lstar's seconds / this variant's: >1 = we are faster


def library_specs() -> list[tuple[str, DFA]]:
    """The built-in tasks' DFAs (labels = sub-task names)."""
    from teamdfa.automata.library import load_library

    return [(task.id, task.dfa) for task in load_library()]


def random_specs(n: int, seed: int = 0) -> list[tuple[str, DFA]]:
    """``n`` random DFAs with 2-11 states, 2-4 events and 3 shared labels."""
    specs = []
    for k in range(n):
        rng = np.random.default_rng(seed + k)
        states, events = int(rng.integers(2, 12)), int(rng.integers(2, 5))
        dfa = random_dfa(states, [f"e{i}" for i in range(events)], seed=seed + k)
        labels = tuple(f"L{x}" for x in rng.integers(0, 3, size=states))
        specs.append((f"random/{seed + k}", dfa.replace(labels=labels)))
    return specs


def procedural_specs(n: int, seed: int = 0) -> list[tuple[str, DFA]]:
    """The first ``n`` procedural tasks' DFAs (labels = sub-task names)."""
    from teamdfa.automata.procedural import generate_tasks

    return [(task.id, task.dfa) for task in generate_tasks(n, seed=seed)]


def is_exact(got: DFA, spec: DFA) -> bool:
    """Equal label traces on every word and as many states as the minimal spec."""
    a = got.replace(labels=tuple(str(x) for x in got.labels), accepting=frozenset())
    b = spec.replace(labels=tuple(str(x) for x in spec.labels), accepting=frozenset())
    minimal = minimize(b, by="labels")
    return find_counterexample(a, b, by="labels") is None and a.n_states == minimal.n_states


def run_ours(suite: str, specs, method: str, confirm: bool = False) -> BenchRow:
    """Our extraction on every spec's compiled GRU (compilation is not timed)."""
    systems = [GRUSystem(compile_dfa(spec), None, alphabet=_alphabet(spec)) for _, spec in specs]
    exact = queries = steps = 0
    start = time.perf_counter()
    for system, (_, spec) in zip(systems, specs, strict=True):
        result = extract_dfa(system, method=method, spec=spec, confirm=confirm)
        exact += bool(result.exact)
        queries += result.membership_queries
        steps += result.gru_steps
    name = f"ours-{method}" + ("+confirm" if confirm and method == "lstar" else "")
    return BenchRow(suite, name, len(specs), exact, queries, steps, time.perf_counter() - start)


def run_aalpy(suite: str, specs, algorithm: str) -> BenchRow:
    from aalpy.base import SUL
    from aalpy.learning_algs import run_KV, run_Lstar
    from aalpy.oracles import PerfectKnowledgeEqOracle

    class GRUSul(SUL):
        """The same GRU, one symbol per step (AALpy's interface)."""

        def __init__(self, system: GRUSystem) -> None:
            super().__init__()
            self.system = system

        def pre(self) -> None:
            self.system.reset()

        def post(self) -> None:
            pass

        def step(self, letter):
            return self.system.current_label if letter is None else self.system.step(letter)

    learn = run_Lstar if algorithm == "lstar" else run_KV
    systems = [GRUSystem(compile_dfa(spec), None, alphabet=_alphabet(spec)) for _, spec in specs]
    exact = queries = steps = 0
    start = time.perf_counter()
    for system, (_, spec) in zip(systems, specs, strict=True):
        alphabet = list(system.events)
        sul = GRUSul(system)
        oracle = PerfectKnowledgeEqOracle(alphabet, sul, _to_aalpy(spec, alphabet))
        model = learn(alphabet, sul, oracle, automaton_type="moore", print_level=0)
        exact += is_exact(_from_aalpy(model, alphabet), spec)
        queries += sul.num_queries
        steps += system.step_count
    return BenchRow(suite, f"aalpy-{algorithm}", len(specs), exact, queries, steps,
                    time.perf_counter() - start)  # fmt: skip


def run(
    n_random: int = 1000,
    aalpy_random: int = 100,
    library: bool = True,
    peers: Sequence[str] = ("lstar", "kv"),
    seed: int = 0,
    repeats: int = 1,
    n_procedural: int = 0,
) -> list[BenchRow]:
    """All suites and variants; AALpy runs on the first ``aalpy_random`` random DFAs (and
    the library), ours on those too (for the ratio) and on all ``n_random`` and the
    ``n_procedural`` procedural tasks. With ``repeats > 1`` every variant runs that many
    times and reports its median seconds."""

    def timed(measure, *args) -> BenchRow:
        rows = [measure(*args) for _ in range(max(1, repeats))]
        return replace(rows[0], seconds=float(np.median([r.seconds for r in rows])))

    rows: list[BenchRow] = []
    suites = []
    if library:
        lib = library_specs()
        suites.append(("library", lib, lib))
    if n_random:
        specs = random_specs(n_random, seed)
        suites.append((f"random[{min(aalpy_random, n_random)}]", specs[:aalpy_random], None))
        if n_random > aalpy_random:
            suites.append((f"random[{n_random}]", specs, "ours-only"))
    if n_procedural:
        suites.append((f"procedural[{n_procedural}]", procedural_specs(n_procedural), "ours-only"))
    for name, specs, mode in suites:
        if not specs:
            continue
        ours = timed(run_ours, name, specs, "lstar")
        rows += [ours, timed(run_ours, name, specs, "lstar", True)]
        rows.append(timed(run_ours, name, specs, "cluster"))
        if mode == "ours-only":
            continue
        if importlib.util.find_spec("aalpy") is None:
            print("AALpy unavailable (pip install -e .[bench]): peer rows skipped")
            continue
        for peer in peers:
            row = timed(run_aalpy, name, specs, peer)
            rows.append(_with_speedup(row, ours))
    return rows


def run_trained(model_dir: str, dataset_dir: str, seeds: int = 10) -> list[dict]:
    """Extract every task of a trained distiller (first training command of each task)."""
    from teamdfa.automata.library import load_library
    from teamdfa.extract.checkpoint import load_model
    from teamdfa.extract.dataset import load_dataset

    model, data, lib = load_model(model_dir), load_dataset(dataset_dir), load_library()
    out = []
    for index, task_id in enumerate(data.task_ids):
        task = lib[task_id]
        spec = task.dfa.replace(labels=tuple(task.descriptions))
        which = np.flatnonzero(data.command_task == index)[0]
        tokens = {}
        if data.command_tokens is not None:
            tokens = {"tokens": data.command_tokens[which],
                      "token_mask": data.command_token_mask[which]}  # fmt: skip
        row = {"task": task_id}
        for method in ("cluster", "lstar"):
            system = GRUSystem(model, data.command_embeddings[which], **tokens)
            results = [extract_dfa(system, method=method, spec=spec, seed=s)
                       for s in range(seeds if method == "cluster" else 1)]  # fmt: skip
            row[method] = {
                "exact": bool(results[0].exact),
                "seconds": results[0].seconds,
                "states": results[0].dfa.n_states,
                "seed_stable": all(r.dfa == results[0].dfa for r in results),
            }
        out.append(row)
    return out


def _alphabet(spec: DFA) -> tuple[str, ...]:
    return spec.events if "No event" in spec.events else (*spec.events, "No event")


def _with_speedup(row: BenchRow, ours: BenchRow) -> BenchRow:
    return BenchRow(**{**row.__dict__, "speedup": row.seconds / max(ours.seconds, 1e-9)})


def _to_aalpy(spec: DFA, alphabet: list[str]):
    from aalpy.automata import MooreMachine, MooreState

    states = [MooreState(f"q{q}", output=str(spec.labels[q])) for q in range(spec.n_states)]
    for q, state in enumerate(states):
        for event in alphabet:
            target = spec.table[q, spec.event_index(event)] if event in spec.events else q
            state.transitions[event] = states[int(target)]
    return MooreMachine(states[spec.initial], states)


def _from_aalpy(model, alphabet: list[str]) -> DFA:
    index = {id(s): i for i, s in enumerate(model.states)}
    table = [[index[id(s.transitions[e])] for e in alphabet] for s in model.states]
    return DFA.from_table(table, alphabet, initial=index[id(model.initial_state)],
                          labels=[s.output for s in model.states])  # fmt: skip


def format_table(rows: Sequence[BenchRow]) -> str:
    lines = [
        f"{'suite':<17} {'variant':<18} {'tasks':>6} {'exact':>6} {'queries':>10} "
        f"{'GRU steps':>11} {'seconds':>8} {'ms/task':>8} {'ours faster':>11}"
    ]
    for r in rows:
        ratio = f"{r.speedup:.1f}x" if r.speedup is not None else ""
        per_task = 1e3 * r.seconds / max(1, r.n_tasks)
        lines.append(
            f"{r.suite:<17} {r.variant:<18} {r.n_tasks:>6} {r.exact:>6} "
            f"{r.membership_queries:>10} {r.gru_steps:>11} {r.seconds:>8.2f} {per_task:>8.1f} "
            f"{ratio:>11}"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="a few seconds: CI smoke")
    parser.add_argument("--random", type=int, default=1000, help="random DFAs (ours)")
    parser.add_argument("--aalpy-random", type=int, default=100, help="random DFAs (AALpy)")
    parser.add_argument("--no-library", action="store_true")
    parser.add_argument("--procedural", type=int, default=0, help="procedural tasks (ours)")
    parser.add_argument("--model", default=None, help="a trained distiller folder")
    parser.add_argument("--dataset", default=None, help="its dataset folder")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=1, help="median seconds of N runs")
    args = parser.parse_args(argv)
    for name in ("random", "aalpy_random", "procedural"):
        if getattr(args, name) < 0:
            parser.error(f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    torch.set_num_threads(args.threads)
    if args.model:
        # The clustering method imports scikit-learn (and with it scipy.stats) on its
        # first k-means: 1.5-2.5 s once per process, timed apart from the tasks.
        start = time.process_time()
        import sklearn.cluster  # noqa: F401

        print(f"one-time scikit-learn import: {time.process_time() - start:.2f} s CPU "
              "(not in the per-task times)")  # fmt: skip
        rows = run_trained(args.model, args.dataset)
        for method in ("cluster", "lstar"):
            seconds = [r[method]["seconds"] for r in rows]
            print(f"{method}: exact {sum(r[method]['exact'] for r in rows)}/{len(rows)}, "
                  f"median {np.median(seconds):.2f} s, max {max(seconds):.2f} s, "
                  f"seed-stable {sum(r[method]['seed_stable'] for r in rows)}/{len(rows)}")  # fmt: skip
        return 0
    if args.quick:
        rows = run(n_random=4, aalpy_random=4, library=False, n_procedural=2)
    else:
        rows = run(n_random=args.random, aalpy_random=args.aalpy_random,
                   library=not args.no_library, repeats=args.repeats,
                   n_procedural=args.procedural)  # fmt: skip
    print(format_table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
