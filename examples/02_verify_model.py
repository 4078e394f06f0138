"""Verify a GRU against a task spec, and read the counterexample when it fails.

A known-correct model comes from compiling the spec into GRU weights exactly; a broken one
from compiling a spec with one transition changed (the team ignores losing the flag).
Run: .venv/bin/python examples/02_verify_model.py   (TEAMDFA_EXAMPLE_QUICK=1: smaller checks)
"""

import os

from teamdfa.automata import explain, find_counterexample
from teamdfa.automata.library import load_library
from teamdfa.extract.compile import compile_dfa
from teamdfa.verify.checks import VerifyConfig, verify_task

quick = os.environ.get("TEAMDFA_EXAMPLE_QUICK") == "1"
task = load_library()["retrieve-flag/purple"]
spec = task.dfa
print(f"task {task.id!r}: {task.command!r}")
print(f"spec: {spec.n_states} states over {len(spec.events)} events")

# Corrupt one transition: on "Flag lost" while carrying, stay instead of searching again.
carrying = next(q for q, label in enumerate(spec.labels) if "Bring" in str(label))
table = spec.table.copy()
table[carrying, spec.event_index("Flag lost")] = carrying
broken = spec.replace(table=table)

# Checks: extraction + equivalence, every word up to `depth`, `samples` random words with a
# PAC bound, and words 10x and 100x longer. A compiled model ignores its command: None.
cfg = VerifyConfig(
    depth=3 if quick else 5,
    samples=200 if quick else 2000,
    long_samples=2 if quick else 20,
    progress=False,
)
for name, dfa in (("correct", spec), ("broken", broken)):
    verdict = verify_task(compile_dfa(dfa), spec, None, cfg, task_id=f"{task.id} ({name})")
    print(f"\n{name} model: {verdict.status} (checks: {', '.join(verdict.methods)})")
    stats = verdict.statistical
    if stats is not None:  # the PAC statement holds for the stated word distribution only
        print(
            f"  {stats.samples} random words, {stats.failures} failed; if none fail, the error "
            f"rate is <= {stats.epsilon:.3f} with confidence {1 - stats.delta:.2f}"
        )
    if verdict.counterexample is not None:
        # The word, the spec's sub-task at every step, the GRU's, '*' at the first difference.
        print(verdict.counterexample.format())

# The same diff at the automaton level: the shortest word on which the sub-task traces of
# the two DFAs differ, replayed on both.
word = find_counterexample(spec, broken, by="labels")
print("\nDFA diff by sub-task labels:")
print(explain(spec, broken, word, by="labels").format(names=("spec", "broken")))
