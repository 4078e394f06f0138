"""Benchmark: how fast the procedural generator "imagines" distinct task automata.

Variants:

* ``ours``: :func:`teamdfa.automata.procedural.generate_tasks` for ``n`` tasks (draw a
  structure, compile it with products for parallel blocks and constraint monitors,
  minimize by labels, dedupe by the hash of the canonical language-minimal form,
  template 26 commands). Reported: total seconds and milliseconds per task.
* ``pairwise-dedupe``: the peer, deduplication without canonical hashes: each new task
  is checked against every task kept so far with
  :func:`teamdfa.automata.search.equivalent` (what one does with only an equivalence
  check). Timed on the first ``peer_n`` of our tasks (quadratic, so fewer); only the
  dedupe is timed, so the ratio compares dedupe strategies, per task.

Run ``python bench/procedural.py`` (1,000 and 5,000 tasks, about a minute on a loaded
2-core machine) or ``--quick`` (a few seconds).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from dataclasses import dataclass

from teamdfa.automata.procedural import generate_tasks, language_key
from teamdfa.automata.search import equivalent


@dataclass(frozen=True)
class BenchRow:
    """Timing of one variant."""

    variant: str
    n_tasks: int
    seconds: float
    ms_per_task: float
    notes: str = ""


def run(sizes: Sequence[int] = (1000, 5000), peer_n: int = 300, seed: int = 0) -> list[BenchRow]:
    """Time ``generate_tasks`` at each size, then the pairwise-dedupe peer on ``peer_n`` tasks."""
    rows = []
    tasks = []
    for n in sizes:
        start = time.perf_counter()
        tasks = generate_tasks(n, seed=seed)
        seconds = time.perf_counter() - start
        states = sum(t.dfa.n_states for t in tasks) / n
        failing = sum("Task failed" in t.dfa.labels for t in tasks) / n
        parallel = sum(any(" + " in str(q) for q in t.dfa.labels) for t in tasks) / n
        notes = f"mean {states:.1f} states, {parallel:.0%} parallel, {failing:.0%} constrained"
        rows.append(BenchRow("ours", n, seconds, 1000 * seconds / n, notes))
    if peer_n:
        sample = tasks[:peer_n] if len(tasks) >= peer_n else generate_tasks(peer_n, seed=seed)
        start = time.perf_counter()
        kept = []
        for task in sample:
            if not any(equivalent(task.dfa, other.dfa) for other in kept):
                kept.append(task)
        seconds = time.perf_counter() - start
        rows.append(
            BenchRow("pairwise-dedupe", len(sample), seconds, 1000 * seconds / len(sample),
                     f"{len(kept)} kept (dedupe only)")
        )  # fmt: skip
        start = time.perf_counter()
        keys = {language_key(task.dfa) for task in sample}
        seconds = time.perf_counter() - start
        rows.append(
            BenchRow("hash-dedupe", len(sample), seconds, 1000 * seconds / len(sample),
                     f"{len(keys)} kept (dedupe only, ours)")
        )  # fmt: skip
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark and print its table; returns the exit code."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes (a few seconds)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    sizes, peer_n = ((100, 300), 60) if args.quick else ((1000, 5000), 300)
    rows = run(sizes, peer_n, seed=args.seed)
    print(f"{'variant':<16} {'n':>6} {'seconds':>9} {'ms/task':>9}  notes")
    for row in rows:
        print(
            f"{row.variant:<16} {row.n_tasks:>6} {row.seconds:>9.3f} "
            f"{row.ms_per_task:>9.3f}  {row.notes}"
        )
    by_variant = {row.variant: row for row in rows}
    if "pairwise-dedupe" in by_variant:
        ratio = by_variant["pairwise-dedupe"].ms_per_task / by_variant["hash-dedupe"].ms_per_task
        print(f"dedupe: hashing is {ratio:.1f}x faster per task than pairwise equivalence")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
