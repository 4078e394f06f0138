"""The shipped ternary distiller (``extract/pretrained/distiller-ternary``): its hidden state
is rounded to {-1, 0, 1} after every step, and ``teamdfa verify --certify`` certifies it
exactly (the reachable grid points) on the tasks in ``CERTIFIED``; on every other task the
search stops at a real counterexample, which replays wrong on the torch model.

Both lists are strict: a listed task that stops certifying fails, and so does an unlisted
one that starts (update the list and the README).
"""

import json

import numpy as np
import pytest
import torch
from teamdfa.automata.library import load_library
from teamdfa.extract.distill import load_pretrained, pretrained_commands, pretrained_path
from teamdfa.verify import certify as certify_module
from teamdfa.verify.certify import CertifyConfig, certify_task, check_certificate

torch.set_num_threads(1)

NAME = "distiller-ternary"
LIBRARY = load_library()
#: Tasks certified under the first command of each task (``CONFIG``; measured 2026-12-24).
CERTIFIED = frozenset(
    json.loads((pretrained_path(NAME) / "ORIGIN.json").read_text())["certified_tasks"]
)
CONFIG = CertifyConfig(radius=False, time_limit_s=30.0)


@pytest.fixture(scope="module")
def model():
    return load_pretrained(NAME).double()


@pytest.fixture(scope="module")
def commands():
    return pretrained_commands(NAME)


def test_loads_small_with_a_ternary_state(model, commands):
    assert model.parameter_count() <= 160_000 and model.config.hidden <= 256
    assert model.config.state_levels == 1
    assert set(commands) == set(LIBRARY.ids)
    assert len(CERTIFIED) >= 1 and CERTIFIED <= set(LIBRARY.ids)


@pytest.mark.parametrize("task_id", LIBRARY.ids)
def test_certified_exactly_where_recorded(model, commands, task_id):
    command = commands[task_id]
    spec, _ = certify_module._spec_of(LIBRARY[task_id], task_id)
    texts = certify_module._state_texts(LIBRARY[task_id], spec)
    result = certify_task(model, LIBRARY[task_id], command.embedding, CONFIG, task_id=task_id,
                          tokens=command.tokens, token_mask=command.token_mask)  # fmt: skip
    if task_id in CERTIFIED:
        assert result.certified, result.failure
        check = check_certificate(result.certificate, model, spec=spec, state_texts=texts)
        assert check.valid, check.problems
        regions = result.certificate.regions
        assert (regions.hi == regions.lo).all()
        for q in np.unique(regions.state):  # one region per grid point (-0.0 is 0.0)
            points = regions.lo[regions.state == q] + 0.0
            assert len(np.unique(points, axis=0)) == len(points)
        return
    assert not result.certified
    failure = result.failure
    if failure.reason != "mismatch":
        assert failure.reason in ("too many regions", "time limit", "rounding threshold")
        return
    # A mismatch is a real counterexample: replay it on the torch model.
    letters = certify_module._letters(spec, model, CONFIG, texts)
    q = letters.initial
    for name in failure.word:
        q = letters.table[q, letters.names.index(name)]
    events = model.config.events
    codes = [events.index("No event")] + [events.index(e) for e in failure.word]
    with torch.no_grad():
        logits, _ = model(model.one_hot(torch.tensor([codes])),
                          torch.as_tensor(command.embedding, dtype=torch.float64)[None],
                          tokens=torch.as_tensor(command.tokens, dtype=torch.float64)[None],
                          token_mask=torch.as_tensor(command.token_mask)[None])  # fmt: skip
    assert int(logits[0, -1].argmax()) != letters.classes[q]
