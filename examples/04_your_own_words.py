"""Say a library task in your own words and check that the shipped GRU still runs its automaton.

The distiller reads the command's sentence embedding (MiniLM, offline); a paraphrase it
never saw may land on the right automaton, on a neighbour's (the word order of two flags),
or between them. `verify_task` tells which, with a counterexample word when it is wrong.
The same from the shell: teamdfa verify extract/pretrained/distiller builtin --task ID
--command "your words"
Run: .venv/bin/python examples/04_your_own_words.py   (TEAMDFA_EXAMPLE_QUICK=1: smaller checks)
"""

import os

import numpy as np
from teamdfa.automata.library import load_library
from teamdfa.extract.distill import load_pretrained
from teamdfa.extract.embed import embedder_for_model
from teamdfa.verify.checks import VerifyConfig, verify_task

quick = os.environ.get("TEAMDFA_EXAMPLE_QUICK") == "1"
model = load_pretrained().double().eval()
embedder = embedder_for_model("minilm", model.config.embed_dim, "")
library = load_library()

# Commands written for this example: none of them is in the training data.
MINE = [
    ("retrieve-flag/blue-green", "Blue flag first, green flag second, then the goal."),
    (
        "retrieve-flag/red-green-blue",
        "Fetch red first, green next, blue last, then go to the goal.",
    ),
    ("sar/mutex", "Do not even look for target two until target one is in its bay."),
    ("retrieve-flag/blue-green", "Start with blue, follow with green, finish at the goal."),
]
cfg = VerifyConfig(
    depth=3, samples=500, extraction="lstar", long_factors=(10,), long_samples=4 if quick else 8,
    progress=False,
)  # fmt: skip
for task_id, words in MINE:
    task = library[task_id]
    assert words not in task.texts("all")  # really new wording
    embedding = np.asarray(embedder.embed([words])[0], dtype=np.float64)
    tokens = embedder.embed_tokens([words])
    verdict = verify_task(
        model, task, embedding, cfg, task_id=task_id, command=words,
        tokens=tokens.vectors[0], token_mask=tokens.mask[0],
    )  # fmt: skip
    print(f"{verdict.status:9s} {task_id}: {words!r}")
    if verdict.counterexample is not None:
        # The word, the spec's sub-task and the GRU's at every step, '*' at the first split.
        print(verdict.counterexample.format())
