"""The shipped distiller (``extract/pretrained/distiller``): loads, is small, and implements
the built-in tasks, checked against each task's spec by extraction (the verifier's
equivalence check on the extracted DFA, plus a bounded exhaustive check to depth 2).

Tasks known not to verify are listed in ``KNOWN_FAILING`` with what fails; they are
strict ``xfail``s, so a listed task that starts verifying fails the test too (update the
list), and a task that verified and stops verifying fails it.
"""

import json

import numpy as np
import pytest
import torch
from teamdfa.automata.library import load_library
from teamdfa.extract.distill import load_pretrained, pretrained_commands, pretrained_path
from teamdfa.verify.checks import VerifyConfig, verify_task

torch.set_num_threads(1)

LIBRARY = load_library()
#: task id -> why it does not verify under ``CHECK`` (measured with L* extraction, the
#: verifier's default): none, all 27 verify. The heavier check (``teamdfa verify MODEL
#: builtin --seed S``: 2,000 sampled words, depth 4, 10x and 100x words) still finds a real
#: mismatch on 5-6 tasks per held-back seed (4, 5): the model is not exact on every
#: sampled word.
KNOWN_FAILING: dict[str, str] = {}
#: Fast settings: L* extraction (its confirming abstraction merges hidden states closer
#: than 0.05, coarser than the verifier's default 1e-3) and a bounded exhaustive check of
#: every word up to length 2. The per-task results of this check are in the pretrained
#: folder's ``metrics.json`` under ``"verify"``.
CHECK = VerifyConfig(
    depth=2,
    samples=0,
    long_factors=(),
    drop_samples=0,
    paraphrase_samples=0,
    progress=False,
    extraction_options=(("merge_distance", 0.05), ("max_states", 400)),
)


@pytest.fixture(scope="module")
def model():
    return load_pretrained().double()


@pytest.fixture(scope="module")
def commands():
    return pretrained_commands()


def test_loads_small_and_with_the_librarys_vocabulary(model, commands):
    assert model.parameter_count() <= 160_000
    assert model.config.hidden <= 256
    events = set(LIBRARY[LIBRARY.ids[0]].dfa.events)
    assert set(model.config.events) == events
    assert set(commands) == set(LIBRARY.ids)
    for task_id, command in commands.items():
        assert command.text == LIBRARY[task_id].commands[0]
        assert command.embedding.shape == (model.config.embed_dim,)
        assert command.tokens.shape == (len(command.token_mask), model.config.embed_dim)


def test_origin_records_how_it_was_made():
    origin = json.loads((pretrained_path() / "ORIGIN.json").read_text())
    assert origin["command"].startswith("teamdfa distill ")
    for key in ("seed", "dataset_tensor_sha256", "git_commit", "wall_s", "machine"):
        assert key in origin, key
    metrics = json.loads((pretrained_path() / "metrics.json").read_text())
    assert metrics["eval"]["parameters"] == load_pretrained().parameter_count()


@pytest.mark.parametrize(
    "task_id",
    [
        pytest.param(t, marks=pytest.mark.xfail(strict=True, reason=KNOWN_FAILING[t]))
        if t in KNOWN_FAILING
        else t
        for t in LIBRARY.ids
    ],
)
def test_extraction_is_equivalent_to_the_spec(model, commands, task_id):
    command = commands[task_id]
    verdict = verify_task(
        model,
        LIBRARY[task_id],
        command.embedding.astype(np.float64),
        CHECK,
        tokens=command.tokens,
        token_mask=command.token_mask,
    )
    assert verdict.status == "verified", (verdict.counterexample, verdict.notes)
    assert verdict.extracted_states is not None
