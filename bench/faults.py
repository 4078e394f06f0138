"""Seeded-fault benchmark: does ``teamdfa verify`` catch injected faults, with real words?

Faults, all on compiled models (:func:`teamdfa.extract.compile.compile_dfa`, whose GRU
implements its DFA exactly, so the ground truth is known):

* ``mutation``: one transition of a built-in task's DFA retargeted
  (:func:`teamdfa.verify.faults.mutate_transition`, seed ``i``, task ``i mod 27``), then
  compiled. Ground truth from the DFA algebra: the GRU implements the mutant (started in
  its state after the leading ``"No event"``), which differs from the spec on some word; a
  mutant the GRU cannot show (none, by construction) would be skipped.
* ``perturbation``: seeded Gaussian noise on every weight of a correct compiled model
  (:func:`teamdfa.verify.faults.perturb_weights`, scales 0.002-1 of each tensor's RMS).
  The effect is not known in advance: a perturbation counts as a fault when a
  counterexample confirmed on the raw GRU is found by verify or by a stronger reference
  check (depth + 1, 5x the words, 100x long words); the others are "benign".
* ``control``: the correct compiled model of every task, which must verify (false alarms).

A fault is *caught* when verify's verdict is ``mismatch`` with a counterexample that
replays on the raw GRU (``model.forward``, float64) *and* on an independent float64 run
(:class:`teamdfa.extract.sul.GRUSystem`), with the spec's trace differing. A *false
equivalent* is a ``verified`` verdict on a faulty model. Targets: >= 99% caught, 0 false
equivalents.

Peer, measured in the same run on the same mutation faults: a sampling-only check (the PAC
random-word oracle that published comparisons found to accept wrong models) with the same
number of words and no extraction or bounded check.

Run ``python bench/faults.py`` (200 mutations + 40 perturbations + 27 controls; several
minutes on a loaded 2-core machine) or ``--quick`` (a few seconds).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace

import torch
from teamdfa.automata.library import load_library
from teamdfa.automata.search import find_counterexample
from teamdfa.extract.compile import compile_dfa
from teamdfa.extract.sul import NO_EVENT, GRUSystem
from teamdfa.verify.checks import VerifyConfig, verify_task
from teamdfa.verify.faults import mutate_transition, perturb_weights

CONFIG = VerifyConfig(
    depth=3,
    samples=1000,
    extraction="cluster",
    extraction_options=(("max_states", 600),),
    long_factors=(10,),
    long_samples=4,
    drop_samples=0,
    progress=False,
)
QUICK = replace(CONFIG, depth=2, samples=200)
SCALES = (0.002, 0.01, 0.05, 0.2, 1.0)


@dataclass
class FaultRow:
    """Outcome of one family of faults."""

    kind: str
    checker: str
    injected: int = 0
    caught: int = 0
    false_equivalent: int = 0
    inconclusive: int = 0
    benign: int = 0
    benign_verified: int = 0
    seconds: list[float] = field(default_factory=list)
    found_by: dict[str, int] = field(default_factory=dict)
    detected_by: dict[str, int] = field(default_factory=dict)
    missed: list[str] = field(default_factory=list)

    @property
    def caught_fraction(self) -> float:
        return self.caught / self.injected if self.injected else 1.0

    def add(self, fault: str, verdict, model, spec, faulty: bool) -> None:
        self.seconds.append(verdict.seconds)
        if not faulty:
            self.benign += 1
            self.benign_verified += verdict.status == "verified"
            return
        self.injected += 1
        if _caught(verdict, model, spec):
            self.caught += 1
            by = verdict.counterexample.found_by
            self.found_by[by] = self.found_by.get(by, 0) + 1
            for check in _detections(verdict):
                self.detected_by[check] = self.detected_by.get(check, 0) + 1
            return
        self.missed.append(fault)
        if verdict.status == "verified":
            self.false_equivalent += 1
        elif verdict.status == "inconclusive":
            self.inconclusive += 1

    def to_dict(self) -> dict:
        out = asdict(self)
        out["caught_fraction"] = self.caught_fraction
        out["median_seconds"] = statistics.median(self.seconds) if self.seconds else 0.0
        del out["seconds"]
        return out


def run(
    n_mutations: int = 200,
    n_perturbations: int = 40,
    *,
    quick: bool = False,
    seed: int = 0,
    n_controls: int | None = None,
) -> list[FaultRow]:
    """Inject the faults, verify each, and tally; see the module docstring."""
    torch.set_num_threads(1)
    cfg = QUICK if quick else CONFIG
    peer_cfg = replace(cfg, depth=0, extraction="none", long_factors=())
    reference_cfg = replace(
        cfg, depth=cfg.depth + 1, samples=5 * cfg.samples, long_factors=(10, 100), extraction="none"
    )
    tasks = list(load_library())
    if quick:
        tasks = [t for t in tasks if t.dfa.n_states <= 5]
    ours = FaultRow("mutation", "teamdfa verify")
    peer = FaultRow("mutation", "sampling only (peer)")
    for i in range(n_mutations):
        task = tasks[i % len(tasks)]
        mutation = mutate_transition(task.dfa, seed + i)
        model = compile_dfa(mutation.dfa)
        faulty = _observable(mutation.dfa, task.dfa)
        name = (
            f"{task.id} seed={seed + i}: {mutation.state!r} -{mutation.event}-> "
            f"{mutation.new_target!r} (was {mutation.old_target!r})"
        )
        ours.add(name, verify_task(model, task, None, cfg), model, task.dfa, faulty)
        peer.add(name, verify_task(model, task, None, peer_cfg), model, task.dfa, faulty)
    perturbed = FaultRow("perturbation", "teamdfa verify")
    for i in range(n_perturbations):
        task = tasks[i % len(tasks)]
        scale = SCALES[i % len(SCALES)]
        model = perturb_weights(compile_dfa(task.dfa), scale, seed + i)
        verdict = verify_task(model, task, None, cfg)
        faulty = _confirmed(verdict)
        if not faulty:
            faulty = _confirmed(verify_task(model, task, None, reference_cfg))
        perturbed.add(f"{task.id} scale={scale} seed={seed + i}", verdict, model, task.dfa, faulty)
    control = FaultRow("control (correct)", "teamdfa verify")
    if n_controls is None:
        n_controls = 3 if quick else len(tasks)
    for task in tasks[:n_controls]:
        verdict = verify_task(compile_dfa(task.dfa), task, None, cfg)
        control.seconds.append(verdict.seconds)
        control.benign += 1
        if verdict.status != "verified":  # a false alarm
            control.injected += 1
            control.missed.append(f"{task.id}: {verdict.status} {verdict.notes}")
    return [ours, peer, perturbed, control]


def format_table(rows: Sequence[FaultRow]) -> str:
    """The result table, with our caught fraction over the peer's."""
    header = (
        f"{'faults':<18} {'checker':<22} {'injected':>8} {'caught':>7} {'caught%':>8} "
        f"{'false eq':>8} {'inconcl':>7} {'benign(ok)':>10} {'median s':>8}  found by"
    )
    lines = [header, "-" * len(header)]
    for r in rows:
        median = statistics.median(r.seconds) if r.seconds else 0.0
        found = ", ".join(f"{k}:{v}" for k, v in sorted(r.found_by.items()))
        if r.kind.startswith("control"):
            lines.append(
                f"{r.kind:<18} {r.checker:<22} {r.benign:>8} {'-':>7} {'-':>8} "
                f"{'-':>8} {'-':>7} {'-':>10} {median:>8.2f}  false alarms: "
                f"{r.injected}"
            )
            continue
        lines.append(
            f"{r.kind:<18} {r.checker:<22} {r.injected:>8} {r.caught:>7} "
            f"{100 * r.caught_fraction:>7.1f}% {r.false_equivalent:>8} "
            f"{r.inconclusive:>7} {f'{r.benign}({r.benign_verified})':>10} {median:>8.2f}  {found}"
        )
    lines.append("")
    for r in rows:
        if r.detected_by:
            share = ", ".join(
                f"{k} {100 * v / r.caught:.1f}%" for k, v in sorted(r.detected_by.items())
            )
            lines.append(f"{r.kind} / {r.checker}: caught faults detected by each check: {share}")
    ours, peer = rows[0], rows[1]
    ratio = ours.caught_fraction / peer.caught_fraction if peer.caught_fraction else float("inf")
    lines.append(
        f"\nmutations caught: teamdfa verify {100 * ours.caught_fraction:.1f}% vs "
        f"sampling only {100 * peer.caught_fraction:.1f}% (ratio {ratio:.2f}x); "
        f"false equivalents {ours.false_equivalent} vs {peer.false_equivalent}"
    )
    for r in rows:
        for miss in r.missed[:5]:
            lines.append(f"  missed ({r.kind}, {r.checker}): {miss}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark and print its table; exit 1 if a target is missed (not for the
    peer, whose misses are the point)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a few faults (a few seconds)")
    parser.add_argument("--mutations", type=int, default=None)
    parser.add_argument("--perturbations", type=int, default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print the rows as JSON")
    args = parser.parse_args(argv)
    n_mut = args.mutations if args.mutations is not None else (6 if args.quick else 200)
    n_per = args.perturbations if args.perturbations is not None else (2 if args.quick else 40)
    start = time.perf_counter()
    rows = run(n_mut, n_per, quick=args.quick, seed=args.seed)
    if args.json:
        json.dump([r.to_dict() for r in rows], sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print(format_table(rows))
        print(f"\n{time.perf_counter() - start:.1f} s in all")
    ours, _, perturbed, control = rows
    ok = (
        ours.caught_fraction >= 0.99
        and ours.false_equivalent == 0
        and perturbed.false_equivalent == 0
        and control.injected == 0
    )
    return 0 if ok else 1


# ---------------------------------------------------------------------- helpers
def _observable(mutant, spec) -> bool:
    """Whether the compiled mutant's GRU differs from the spec on some word: the GRU runs
    the mutant from its state after the leading "No event" (the step convention)."""
    start = mutant.initial
    if NO_EVENT in mutant.events:
        start = int(mutant.table[mutant.initial, mutant.event_index(NO_EVENT)])

    def plain(d):
        return d.replace(labels=tuple(str(x) for x in d.labels), accepting=frozenset())

    return (
        find_counterexample(plain(mutant.replace(initial=start)), plain(spec), "labels") is not None
    )


def _detections(verdict) -> list[str]:
    """Every check that found a difference on its own (not only the first reported)."""
    out = []
    if verdict.equivalence is not None and verdict.equivalence.counterexample is not None:
        out.append("equivalence")
    if verdict.bounded is not None and not verdict.bounded.passed:
        out.append("bounded")
    if verdict.statistical is not None and not verdict.statistical.passed:
        out.append("statistical")
    if any(r.agreement < 1 for r in verdict.long):
        out.append("long")
    return out


def _confirmed(verdict) -> bool:
    return verdict.counterexample is not None and verdict.counterexample.replay_confirmed


def _caught(verdict, model, spec) -> bool:
    """A mismatch verdict whose word replays on the raw GRU and on an independent run."""
    if verdict.status != "mismatch" or not _confirmed(verdict):
        return False
    cx = verdict.counterexample
    independent = GRUSystem(model, None, dtype=torch.float64).run_labels(cx.word)
    spec_labels = tuple(str(x) for x in spec.run_labels(cx.word))
    return independent == cx.gru_labels and spec_labels == cx.spec_labels != cx.gru_labels


if __name__ == "__main__":
    sys.exit(main())
