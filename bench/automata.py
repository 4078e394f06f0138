"""Benchmark the DFA algebra against Python peers: minimization, product, equivalence.

Workloads (all seeded, 8 events unless noted):

* ``minimize``: random complete DFAs (n = 1e3, 1e4, 1e5, 1e6), chains and
  counters (2,000 and 100,000 states; the worst case of round-based refinement);
* ``product``: the reachable intersection of two random 200- and 1e3-state DFAs;
  with numba installed (``teamdfa[fast]``) a large product runs in a compiled
  kernel: the row gives the time of the path used and, beside it, the numpy
  fallback's (``TEAMDFA_NO_NUMBA=1``); the kernel is loaded before the first
  product large enough for it (numba import, then compile or on-disk cache
  load, reported once) and an untimed first call precedes the timed ones;
* ``equivalence``: a random DFA against a shuffled copy of itself (equivalent, so
  every procedure explores everything); ours returns the shortest counterexample
  (here: None), the peers their plain answer or any counterexample.

Peers, each in a subprocess with a timeout (their DFA is built before the clock
starts): automata-lib (``pip install automata-lib``), mvcisback's ``dfa`` and
AALpy. A peer that is not installed is reported as such; benchmark-only
dependencies, never imported by teamdfa. Times are medians of a few repeats,
measured in this run; the ratio is peer time / our time. The peak memory of the
1e6-state minimization is measured in a fresh subprocess (``ru_maxrss`` and
``tracemalloc``).

Usage::

    python bench/automata.py            # full table (several minutes)
    python bench/automata.py --quick    # small sizes, automata-lib only, a few seconds
    python bench/automata.py --only product   # the product rows only (issue #2 target: 50 ms)
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
import tracemalloc
from dataclasses import dataclass, field

import numpy as np

PEERS = ("automata-lib", "dfa", "aalpy")
N_EVENTS = 8
#: Issue #2's speed targets (seconds of our time) for the cases that have one.
TARGETS = {("product", "random", 1_000): 0.050}


@dataclass(frozen=True)
class Case:
    """One benchmark measurement: a task on one seeded workload."""

    task: str  # "minimize" | "product" | "equivalence"
    family: str  # "random" | "chain" | "counter"
    n: int
    seed: int = 1

    @property
    def target(self) -> float | None:
        """Our time this case must stay within, or None."""
        return TARGETS.get((self.task, self.family, self.n))

    @property
    def title(self) -> str:
        if self.task == "product":
            return f"product {self.family} {self.n:,} x {self.n:,}"
        return f"{self.task} {self.family} {self.n:,}"


@dataclass
class Row:
    """Our time and each peer's time (or why there is none) for one case."""

    case: Case
    ours: float
    ours_result: object
    peers: dict[str, str | float] = field(default_factory=dict)
    #: Our time on the numpy path when ``ours`` was measured with the compiled kernel.
    fallback: float | None = None


# ------------------------------------------------------------------- workloads
def build(case: Case):
    """The teamdfa DFA(s) of ``case``."""
    from teamdfa.automata.random import random_chain, random_counter, random_dfa

    make = {"random": random_dfa, "chain": random_chain, "counter": random_counter}[case.family]
    a = make(case.n, N_EVENTS, seed=case.seed)
    if case.task == "minimize":
        return (a,)
    if case.task == "product":
        return a, make(case.n, N_EVENTS, seed=case.seed + 1)
    return a, shuffled(a, case.seed + 2)


def shuffled(d, seed: int):
    """``d`` with its rows permuted and its states renamed: equivalent, not equal."""
    from teamdfa.automata.dfa import DFA

    perm = np.random.default_rng(seed).permutation(d.n_states)
    inverse = np.argsort(perm)
    return DFA._unchecked(
        events=d.events,
        states=tuple(range(d.n_states)),
        table=inverse[d.table[perm]],
        initial=int(inverse[d.initial]),
        accepting=frozenset(int(inverse[q]) for q in d.accepting),
    )


def run_ours(case: Case, dfas) -> object:
    from teamdfa.automata.minimize import minimize
    from teamdfa.automata.product import product
    from teamdfa.automata.search import find_counterexample

    if case.task == "minimize":
        return minimize(dfas[0]).n_states
    if case.task == "product":
        return product(*dfas, accept="and").n_states
    return find_counterexample(*dfas)


def kernel_used(case: Case, dfas) -> bool:
    """Whether our ``case`` runs in the compiled kernel, after an untimed first call.

    With numba installed and a product large enough for the kernel, the kernel
    is loaded first (in a process of its own, teamdfa loads it after about a
    second of numpy product work) and the time that took (numba import plus
    compile or cache load) is printed once.
    """
    if case.task != "product":
        return False
    from teamdfa.automata import _kernels
    from teamdfa.automata.product import _COMPILED_AFTER, align, explore

    _, tables = align(dfas)
    initials = [d.initial for d in dfas]
    found = explore(tables, initials, parents=False)
    if found.compiled or found.codes.size < _COMPILED_AFTER or _kernels.loaded():
        return found.compiled
    kernel = _kernels.load()
    if kernel is None:
        return False
    how = "cache load" if sum(kernel.stats.cache_hits.values()) else "compile"
    print(
        f"  numba kernel loaded in {_kernels.load_seconds():.2f} s wall "
        f"(numba import + {how}; not in the times below)",
        flush=True,
    )
    return explore(tables, initials, parents=False).compiled


def numpy_fallback_time(case: Case, dfas, repeats: int, clock: str) -> float:
    """Our time for ``case`` with the compiled kernel turned off (``TEAMDFA_NO_NUMBA=1``)."""
    previous = os.environ.get("TEAMDFA_NO_NUMBA")
    os.environ["TEAMDFA_NO_NUMBA"] = "1"
    try:
        seconds, _ = median_time(lambda: run_ours(case, dfas), repeats, clock=clock)
    finally:
        if previous is None:
            del os.environ["TEAMDFA_NO_NUMBA"]
        else:
            os.environ["TEAMDFA_NO_NUMBA"] = previous
    return seconds


#: ``"cpu"``: process CPU time (robust on a shared, loaded machine: every
#: measured operation is single-threaded); ``"wall"``: elapsed time.
CLOCKS = {"cpu": time.process_time, "wall": time.perf_counter}


def median_time(fn, repeats: int, budget: float = 20.0, clock: str = "cpu") -> tuple[float, object]:
    """Median time of ``fn()`` over ``repeats`` runs (fewer if one run is slow)."""
    now = CLOCKS[clock]
    times, result = [], None
    for _ in range(repeats):
        start = now()
        result = fn()
        times.append(now() - start)
        if sum(times) > budget:
            break
    return statistics.median(times), result


# ----------------------------------------------------------------------- peers
def to_peer(peer: str, d):
    """Convert a teamdfa DFA to the peer's representation (not timed)."""
    events = d.events
    rows = d.table.tolist()
    accepting = d.accepting
    if peer == "automata-lib":
        from automata.fa.dfa import DFA as AutomataDFA

        transitions = {q: dict(zip(events, row, strict=True)) for q, row in enumerate(rows)}
        return AutomataDFA(
            states=frozenset(range(d.n_states)),
            input_symbols=frozenset(events),
            transitions=transitions,
            initial_state=d.initial,
            final_states=frozenset(accepting),
        )
    if peer == "dfa":
        from dfa.utils import dict2dfa

        table = {
            q: (q in accepting, dict(zip(events, row, strict=True))) for q, row in enumerate(rows)
        }
        return dict2dfa(table, d.initial)
    if peer == "aalpy":
        from aalpy.automata import Dfa, DfaState

        states = [DfaState(q, q in accepting) for q in range(d.n_states)]
        for state, row in zip(states, rows, strict=True):
            state.transitions = {e: states[t] for e, t in zip(events, row, strict=True)}
        return Dfa(states[d.initial], states)
    raise ValueError(peer)


def run_peer(peer: str, task: str, dfas):
    """The peer's operation; returns something small that shows it was done."""
    if peer == "automata-lib":
        if task == "minimize":
            return len(dfas[0].minify().states)
        if task == "product":
            return len((dfas[0] & dfas[1]).states)
        return dfas[0] == dfas[1]
    if peer == "dfa":
        from dfa.utils import dfa2dict, find_equiv_counterexample

        if task == "minimize":
            return len(dfas[0].minimize().states())
        if task == "product":
            return len(dfa2dict(dfas[0] & dfas[1])[0])  # force the lazy product
        return find_equiv_counterexample(dfas[0], dfas[1])
    if peer == "aalpy":
        from aalpy.utils import bisimilar

        if task == "minimize":
            dfas[0].minimize()
            return len(dfas[0].states)
        if task == "product":
            raise NotImplementedError("AALpy has no DFA product")
        return bisimilar(dfas[0], dfas[1], return_cex=True)
    raise ValueError(peer)


def worker(spec: dict) -> dict:
    """Run ``spec["cases"]`` for ``spec["peer"]`` in this (fresh) process."""
    out = []
    for raw in spec["cases"]:
        case = Case(**raw)
        try:
            ours = build(case)
            if spec["peer"] == "memory":
                out.append(_memory(ours))
                continue
            converted = [to_peer(spec["peer"], d) for d in ours]
            if case.task == "minimize" and spec["peer"] == "aalpy":
                # AALpy minimizes in place: convert afresh for every repeat
                def fn(ours=ours, task=case.task):
                    return run_peer("aalpy", task, [to_peer("aalpy", ours[0])])

                seconds, result = median_time(fn, 1, clock=spec["clock"])
            else:
                seconds, result = median_time(
                    lambda c=converted, t=case.task: run_peer(spec["peer"], t, c),
                    spec["repeats"],
                    clock=spec["clock"],
                )
            out.append({"seconds": seconds, "result": repr(result)[:40]})
        except ImportError as error:
            out.append({"error": f"not installed ({error.name})"})
        except NotImplementedError:
            out.append({"error": "n/a"})
    return {"results": out}


def _memory(dfas) -> dict:
    from teamdfa.automata.minimize import minimize

    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    start = time.process_time()
    n = minimize(dfas[0]).n_states
    seconds = time.process_time() - start
    rss_peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    tracemalloc.start()
    minimize(dfas[0])
    _, traced_peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return {
        "seconds": seconds,
        "result": n,
        "rss_before_mib": before / 1024,
        "rss_peak_mib": rss_peak / 1024,
        "traced_peak_mib": traced_peak / 2**20,
    }


def in_subprocess(
    peer: str, cases: list[Case], repeats: int, timeout: float, clock: str = "cpu"
) -> list[dict]:
    """Run a peer's cases in a fresh interpreter with a wall-clock ``timeout``."""
    spec = {"peer": peer, "cases": [c.__dict__ for c in cases], "repeats": repeats, "clock": clock}
    # -P and a neutral cwd: this file is named automata.py, and so is automata-lib's package.
    command = [sys.executable, "-P", os.path.abspath(__file__), "--worker", json.dumps(spec)]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    with tempfile.TemporaryDirectory() as cwd:
        try:
            done = subprocess.run(
                command, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout
            )
        except subprocess.TimeoutExpired:
            return [{"error": f"timeout > {timeout:g}s"} for _ in cases]
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or ["?"])[-1]
        return [{"error": f"failed: {last[:60]}"} for _ in cases]
    return json.loads(done.stdout.strip().splitlines()[-1])["results"]


# ------------------------------------------------------------------------ main
def plan(quick: bool, only: tuple[str, ...] = ()) -> list[Case]:
    """The cases of a run, restricted to the tasks in ``only`` when it is not empty."""
    cases = _plan(quick)
    return [c for c in cases if c.task in only] if only else cases


def _plan(quick: bool) -> list[Case]:
    if quick:
        return [
            Case("minimize", "random", 1_000),
            Case("minimize", "random", 3_000),
            Case("minimize", "chain", 500),
            Case("minimize", "counter", 500),
            Case("product", "random", 50),
            Case("equivalence", "random", 1_000),
        ]
    cases = [Case("minimize", "random", n) for n in (1_000, 10_000, 100_000, 1_000_000)]
    for family in ("chain", "counter"):
        cases += [Case("minimize", family, n) for n in (2_000, 100_000)]
    cases += [Case("product", "random", n) for n in (200, 1_000)]
    cases += [Case("equivalence", "random", n) for n in (1_000, 10_000, 100_000)]
    return cases


def format_seconds(value: float) -> str:
    if value < 1e-3:
        return f"{value * 1e6:.0f} us"
    if value < 1:
        return f"{value * 1e3:.1f} ms"
    return f"{value:.2f} s"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="small sizes, a few seconds")
    parser.add_argument(
        "--peers", default=None, help='comma-separated peers (default: all; "": none)'
    )
    parser.add_argument("--timeout", type=float, default=60.0, help="seconds per peer and case")
    parser.add_argument("--repeats", type=int, default=5, help="repeats (median) for small cases")
    parser.add_argument("--no-memory", action="store_true", help="skip the 1e6 memory run")
    parser.add_argument(
        "--clock", choices=sorted(CLOCKS), default="cpu", help="cpu (default) or wall time"
    )
    parser.add_argument(
        "--only", default="", help="comma-separated tasks to run (minimize,product,equivalence)"
    )
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(json.loads(args.worker))))
        return 0
    only = tuple(t for t in args.only.split(",") if t)
    unknown = sorted(set(only) - {"minimize", "product", "equivalence"})
    if unknown:
        parser.error(f"unknown task(s) in --only: {', '.join(unknown)}")
    cases = plan(args.quick, only)
    default_peers = ("automata-lib",) if args.quick else PEERS
    peers = tuple(p for p in (default_peers if args.peers is None else args.peers.split(",")) if p)
    rows = []
    for case in cases:
        dfas = build(case)
        repeats = args.repeats if case.n <= 10_000 else 3
        compiled = kernel_used(case, dfas)
        seconds, result = median_time(
            lambda c=case, d=dfas: run_ours(c, d), repeats, clock=args.clock
        )
        row = Row(case, seconds, result)
        if compiled:
            row.fallback = numpy_fallback_time(case, dfas, repeats, args.clock)
        rows.append(row)
        print(f"  ours  {case.title:<34} {ours_cell(row):>10}", flush=True)
    for peer in peers:
        if args.quick:
            results = in_subprocess(peer, cases, 1, args.timeout, args.clock)
            for row, result in zip(rows, results, strict=True):
                row.peers[peer] = result.get("seconds", result.get("error"))
            continue
        timed_out: set[tuple[str, str]] = set()
        for row in rows:
            family = (row.case.task, row.case.family)
            if family in timed_out:
                row.peers[peer] = "skipped (timed out on a smaller size)"
                continue
            repeats = 3 if row.case.n <= 10_000 else 1
            (result,) = in_subprocess(peer, [row.case], repeats, args.timeout, args.clock)
            value = result.get("seconds", result.get("error"))
            row.peers[peer] = value
            if isinstance(value, str) and value.startswith("timeout"):
                timed_out.add(family)
            shown = format_seconds(value) if isinstance(value, float) else value
            print(f"  {peer:<12} {row.case.title:<34} {shown:>10}", flush=True)
    print_table(rows, peers, args.clock)
    if not args.quick and not args.no_memory and (not only or "minimize" in only):
        (memory,) = in_subprocess("memory", [Case("minimize", "random", 1_000_000)], 1, 600)
        if "error" in memory:
            print(f"memory of minimize random 1,000,000: {memory['error']}")
        else:
            print(
                "memory of minimize random 1,000,000 (fresh process): peak RSS of the process "
                f"{memory['rss_peak_mib']:.0f} MiB (input built: {memory['rss_before_mib']:.0f} "
                f"MiB), tracemalloc peak during minimize {memory['traced_peak_mib']:.0f} MiB, "
                f"CPU time {memory['seconds']:.2f} s"
            )
    return 0


def print_table(rows: list[Row], peers: tuple[str, ...], clock: str = "cpu") -> None:
    """The result table: one line per case, our time and each peer's with the ratio.

    Cases with a target (:data:`TARGETS`) get a last column: the target, our time
    divided by it (<= 1: met) and the verdict.
    """
    with_targets = any(row.case.target is not None for row in rows)
    header = ["case", "ours", *peers, *(["target"] if with_targets else [])]
    lines = [header]
    for row in rows:
        cells = [row.case.title, ours_cell(row)]
        for peer in peers:
            value = row.peers.get(peer, "-")
            if isinstance(value, float):
                cells.append(f"{format_seconds(value)} ({value / row.ours:.1f}x)")
            else:
                cells.append(str(value))
        if with_targets:
            cells.append(target_cell(row))
        lines.append(cells)
    widths = [max(len(line[i]) for line in lines) for i in range(len(header))]
    print()
    print(
        f"{'CPU' if clock == 'cpu' else 'wall'} time (median); in parentheses: "
        "peer time / our time (> 1: we are faster)"
    )
    for i, line in enumerate(lines):
        print("  ".join(cell.ljust(w) for cell, w in zip(line, widths, strict=True)).rstrip())
        if i == 0:
            print("  ".join("-" * w for w in widths))
    if any(row.fallback is not None for row in rows):
        print(
            "ours (numba; numpy T: r): the compiled kernel's time, the numpy fallback's "
            "(TEAMDFA_NO_NUMBA=1) and fallback / kernel"
        )


def ours_cell(row: Row) -> str:
    """``"70.2 ms"``, or with the kernel ``"70.2 ms (numba; numpy 121.0 ms: 1.7x)"``."""
    if row.fallback is None:
        return format_seconds(row.ours)
    return (
        f"{format_seconds(row.ours)} (numba; numpy {format_seconds(row.fallback)}: "
        f"{row.fallback / row.ours:.1f}x)"
    )


def target_cell(row: Row) -> str:
    """``"50.0 ms: 0.82 of it, met"`` for a case with a target, else ``"-"``."""
    target = row.case.target
    if target is None:
        return "-"
    ratio = row.ours / target
    return f"{format_seconds(target)}: {ratio:.2f} of it, {'met' if ratio <= 1 else 'missed'}"


if __name__ == "__main__":
    sys.exit(main())
