"""teamdfa.verify.checks: the gate passes correct models and catches wrong ones with real words.

Ground truth comes from compiled models (:func:`teamdfa.extract.compile.compile_dfa`, whose
GRU implements its DFA exactly): a model compiled from a mutated DFA is known to be wrong,
with the mutant's shortest distinguishing word known from the DFA algebra.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from teamdfa.automata.dfa import DFA
from teamdfa.automata.library import load_library
from teamdfa.automata.search import find_counterexample
from teamdfa.extract.compile import compile_dfa
from teamdfa.extract.model import Distiller, DistillerConfig
from teamdfa.extract.sul import GRUSystem
from teamdfa.verify.checks import (
    LetterSpec,
    VerifyConfig,
    VerifyError,
    bounded_check,
    pac_epsilon,
    samples_for,
    verify_task,
)
from teamdfa.verify.faults import FaultError, mutate_transition, perturb_weights

from tests.strategies import dfas

torch.set_num_threads(1)

FAST = VerifyConfig(
    depth=3,
    samples=300,
    extraction="cluster",
    extraction_options=(("max_states", 300),),
    long_factors=(10,),
    long_samples=4,
    drop_samples=50,
    progress=False,
)
LIBRARY = load_library()
SMALL_TASKS = ("T2", "retrieve-flag/blue", "multi-room/from-room-3")


def _labels_only(d: DFA) -> DFA:
    return d.replace(labels=tuple(str(x) for x in d.labels), accepting=frozenset())


def _gru_labels(model, word) -> tuple[str, ...]:
    """An independent replay: the batched white-box system, float64."""
    return GRUSystem(model, None, dtype=torch.float64).run_labels(word)


# ------------------------------------------------------------------ the gate
@pytest.mark.parametrize("task_id", SMALL_TASKS)
def test_correct_compiled_model_verifies(task_id):
    task = LIBRARY[task_id]
    verdict = verify_task(compile_dfa(task.dfa), task, None, FAST)
    assert verdict.status == "verified", verdict.notes
    assert verdict.counterexample is None
    assert verdict.extracted_states == verdict.spec_states
    assert verdict.bounded.passed and verdict.statistical.passed
    assert verdict.methods == ("equivalence", "bounded", "statistical", "long x10")
    assert verdict.robustness.drop_agreement == 1.0  # a compiled GRU ignores dropped events
    assert not verdict.sampling_only


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("task_id", SMALL_TASKS)
def test_mutated_model_caught_with_a_real_counterexample(task_id, seed):
    task = LIBRARY[task_id]
    mutation = mutate_transition(task.dfa, seed)
    model = compile_dfa(mutation.dfa)
    verdict = verify_task(model, task, None, FAST)
    assert verdict.status == "mismatch"
    cx = verdict.counterexample
    assert cx.replay_confirmed and cx.first_difference is not None
    # The word really separates the GRU from the spec: on the spec, on the mutant DFA the GRU
    # implements, and on an independent float64 run of the GRU.
    assert cx.spec_labels == tuple(str(x) for x in task.dfa.run_labels(cx.word))
    assert cx.gru_labels == tuple(str(x) for x in mutation.dfa.run_labels(cx.word))
    assert _gru_labels(model, cx.word) == cx.gru_labels
    assert cx.spec_labels != cx.gru_labels
    # The equivalence check's word is a shortest one (the algebra's witness).
    assert len(verdict.equivalence.counterexample.word) == len(mutation.witness)


def test_perturbed_weights_caught():
    task = LIBRARY["T2"]
    model = perturb_weights(compile_dfa(task.dfa), scale=1.0, seed=0)
    verdict = verify_task(model, task, None, FAST)
    assert verdict.status == "mismatch"
    cx = verdict.counterexample
    assert cx.replay_confirmed
    assert _gru_labels(model, cx.word) == cx.gru_labels != cx.spec_labels


def test_untrained_model_caught():
    task = LIBRARY["retrieve-flag/blue"]
    config = DistillerConfig(
        events=task.dfa.events,
        subtasks=tuple(str(x) for x in task.dfa.labels),
        embed_dim=8,
        hidden=16,
        command_hidden=(8,),
        command_dim=4,
    )
    torch.manual_seed(0)
    model = Distiller(config).double().eval()
    cfg = VerifyConfig(
        depth=2,
        samples=200,
        extraction="cluster",
        extraction_options=(("max_states", 200),),
        long_factors=(),
        drop_samples=0,
        progress=False,
    )
    verdict = verify_task(model, task, np.ones(8), cfg)
    assert verdict.status == "mismatch"
    assert verdict.counterexample.replay_confirmed


def test_float32_model_replayed_in_float64():
    task = LIBRARY["T2"]
    mutation = mutate_transition(task.dfa, 5)
    model = compile_dfa(mutation.dfa, dtype=torch.float32)
    verdict = verify_task(model, task, None, FAST)
    assert verdict.status == "mismatch" and verdict.counterexample.replay_confirmed
    assert next(model.parameters()).dtype == torch.float32  # the model itself is untouched


# ----------------------------------------------------- the individual checks
@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    dfas(max_states=4, events=("a", "b", "Blue"), labels=True, initial_zero=True),
    st.integers(0, 2**16),
    st.booleans(),
)
def test_bounded_check_finds_a_shortest_counterexample(spec, seed, dedupe):
    """Against the algebra: the first failing word has the witness's length, or none.

    (The specs' alphabets leave out "No event": the GRU reads it before step 0, so a spec
    where it moves the initial state differs from its compiled GRU on the empty word.)"""
    try:
        mutant = mutate_transition(spec, seed).dfa
    except FaultError:
        return
    model = compile_dfa(mutant)
    cfg = VerifyConfig(dedupe_states=dedupe, progress=False)
    letters = LetterSpec.build(spec, model.config.events, model.config.subtasks, cfg)
    system = GRUSystem(model, None, alphabet=letters.symbols)
    witness = find_counterexample(_labels_only(mutant), _labels_only(spec), by="labels")
    result = bounded_check(system, letters, 4, cfg)
    if witness is None or len(witness) > 4:
        assert result.passed
        return
    assert not result.passed
    word = result.first_failing_word
    assert len(word) == len(witness)
    assert spec.run_labels(word) != mutant.run_labels(word)
    assert result.words_covered == sum(len(letters.symbols) ** k for k in range(1, len(word)))


def test_bounded_check_dedupes_exact_states_only():
    task = LIBRARY["T2"]
    model = compile_dfa(task.dfa)
    results = {}
    for dedupe in (True, False):
        cfg = VerifyConfig(dedupe_states=dedupe, progress=False)
        letters = LetterSpec.build(task.dfa, model.config.events, model.config.subtasks, cfg)
        system = GRUSystem(model, None, alphabet=letters.symbols)
        results[dedupe] = bounded_check(system, letters, 3, cfg)
    assert results[True].passed and results[False].passed
    n = len(model.config.events)
    assert results[False].gru_steps == n + n**2 + n**3
    assert results[True].gru_steps < results[False].gru_steps / 10
    assert results[True].words_covered == results[False].words_covered == n + n**2 + n**3


@given(st.integers(1, 10**6), st.floats(1e-6, 0.5))
def test_pac_bound(samples, delta):
    epsilon = pac_epsilon(samples, delta)
    assert 0 < epsilon <= 1
    if epsilon < 1:
        assert (1 - epsilon) ** samples <= delta * (1 + 1e-9)
    assert pac_epsilon(samples_for(epsilon, delta), delta) <= epsilon * (1 + 1e-9)


def test_sampling_only_pass_says_so_and_misses_what_it_never_draws():
    """A fault on an event the distribution never draws: sampling passes (and says that
    the pass rests on sampling alone); the bounded check catches it."""
    task = LIBRARY["T3"]
    irrelevant = [e for e in task.dfa.events if e not in task.relevant_events]
    mutation = mutate_transition(task.dfa, 0, events=tuple(irrelevant))
    model = compile_dfa(mutation.dfa)
    sampling = VerifyConfig(
        depth=0,
        samples=500,
        extraction="none",
        relevant_weight=1.0,
        long_factors=(),
        drop_samples=0,
        progress=False,
    )
    verdict = verify_task(model, task, None, sampling)
    assert verdict.status == "verified" and verdict.sampling_only
    (note,) = verdict.notes
    assert "sampling alone" in note and "epsilon" in note and "delta=0.01" in note
    assert "uniform over the" in verdict.statistical.distribution
    assert math.isclose(verdict.statistical.epsilon, math.log(100) / 500)
    bounded = VerifyConfig(
        depth=len(mutation.witness),
        samples=0,
        extraction="none",
        long_factors=(),
        drop_samples=0,
        progress=False,
    )
    caught = verify_task(model, task, None, bounded)
    assert caught.status == "mismatch" and caught.counterexample.found_by == "bounded"


def test_extraction_bug_is_reported_not_verified():
    """An extraction with a starved budget returns a wrong DFA: its counterexample does not
    replay on the GRU, which is reported as an extraction bug; the task is not verified."""
    task = LIBRARY["retrieve-flag/blue"]
    cfg = VerifyConfig(
        depth=2,
        samples=100,
        extraction="cluster",
        extraction_options=(("max_states", 2),),
        long_factors=(),
        drop_samples=0,
        progress=False,
    )
    verdict = verify_task(compile_dfa(task.dfa), task, None, cfg)
    assert verdict.status == "inconclusive" and not verdict.equivalent
    assert verdict.equivalence.spurious
    assert not verdict.counterexample.replay_confirmed
    assert any(note.startswith("extraction bug") for note in verdict.notes)


def test_lstar_extraction_verifies_and_catches():
    task = LIBRARY["T2"]
    cfg = VerifyConfig(
        depth=2, samples=100, extraction="lstar", long_factors=(), drop_samples=0, progress=False
    )
    assert verify_task(compile_dfa(task.dfa), task, None, cfg).status == "verified"
    wrong = compile_dfa(mutate_transition(task.dfa, 2).dfa)
    verdict = verify_task(wrong, task, None, cfg)
    assert verdict.status == "mismatch" and verdict.counterexample.replay_confirmed


def test_simultaneous_letters_sequential_semantics():
    spec = DFA.from_dict(
        {"find": {"Blue": "carry"}, "carry": {"Switch": "goal"}, "goal": {}},
        events=["Blue", "Switch", "No event"],
        initial="find",
    )
    cfg = VerifyConfig(simultaneous="sequential", progress=False)
    model = compile_dfa(spec)
    letters = LetterSpec.build(spec, model.config.events, model.config.subtasks, cfg)
    assert letters.names == ("Blue", "Switch", "No event", "Blue+Switch")
    # In the spec's alphabet order: Blue, then Switch.
    assert letters.dfa.run_labels(["Blue+Switch"]) == ("find", "goal")
    # The compiled construction does not cover multi-hot inputs: verification says so with a
    # multi-hot counterexample that replays.
    verdict = verify_task(
        model,
        spec,
        None,
        VerifyConfig(
            depth=1,
            samples=50,
            extraction="none",
            simultaneous="sequential",
            long_factors=(),
            drop_samples=0,
            progress=False,
        ),
    )
    assert verdict.status == "mismatch"
    assert verdict.counterexample.word == ("Blue+Switch",)
    assert verdict.counterexample.replay_confirmed


def test_long_sequences_100x():
    task = LIBRARY["multi-room/from-room-3"]
    cfg = VerifyConfig(
        depth=1,
        samples=20,
        extraction="none",
        train_length=5,
        long_factors=(10, 100),
        long_samples=3,
        drop_samples=0,
        progress=False,
    )
    verdict = verify_task(compile_dfa(task.dfa), task, None, cfg)
    assert verdict.status == "verified"
    assert [r.length for r in verdict.long] == [50, 500]
    assert all(r.agreement == 1.0 and r.first_failure_step is None for r in verdict.long)


def test_bad_input_is_a_verify_error():
    task = LIBRARY["T2"]
    model = compile_dfa(DFA.from_table([[0]], ["Blue"]))
    with pytest.raises(VerifyError, match="not inputs of the model"):
        verify_task(model, task, None, FAST)
    with pytest.raises(VerifyError, match="delta"):
        VerifyConfig(delta=0.0)
    with pytest.raises(VerifyError, match="max_length"):
        VerifyConfig(min_length=5, max_length=3)


def test_spec_labels_unknown_to_the_model_are_mismatches():
    spec = DFA.from_dict(
        {"find": {"Blue": "carry"}, "carry": {}}, events=["Blue", "No event"], initial="find"
    )
    model = compile_dfa(spec.replace(labels=("find", "other")))
    cfg = VerifyConfig(
        depth=2, samples=50, extraction="none", long_factors=(), drop_samples=0, progress=False
    )
    verdict = verify_task(model, spec, None, cfg)
    assert verdict.status == "mismatch"
    assert verdict.counterexample.word == ("Blue",)
    assert verdict.counterexample.spec_labels[1] == "carry (not a model sub-task)"


def test_under_trained_model_on_a_mutated_spec_caught():
    """A distiller trained for a few steps on dataset D of a mutated spec
    (:func:`fine_tune_on_mutated`; classes named by the sub-task sentences) is caught with a
    counterexample that replays."""
    from teamdfa.extract.dataset import DatasetConfig
    from teamdfa.extract.distill import TrainConfig
    from teamdfa.extract.embed import HashingEmbedder
    from teamdfa.verify.faults import fine_tune_on_mutated

    task = LIBRARY["retrieve-flag/blue"]
    embedder = HashingEmbedder(16)
    mutation = mutate_transition(task.dfa, 0, events=task.relevant_events)
    result = fine_tune_on_mutated(
        task,
        mutation,
        embedder,
        dataset_config=DatasetConfig(sequences_per_task=32, heldout_per_task=4, length=10),
        train_config=TrainConfig(
            steps=15,
            batch_size=16,
            fresh_batch_size=0,
            mine_every=0,
            eval_every=1000,
            val_long_factor=0,
            progress=False,
            threads=1,
        ),
        model_config=DistillerConfig(
            events=task.dfa.events,
            subtasks=tuple(dict.fromkeys(task.descriptions)),
            embed_dim=16,
            hidden=24,
            command_hidden=(16,),
            command_dim=8,
        ),
    )
    cfg = VerifyConfig(
        depth=2,
        samples=200,
        extraction="cluster",
        extraction_options=(("max_states", 200),),
        long_factors=(),
        drop_samples=0,
        paraphrase_samples=20,
        paraphrase_depth=1,
        progress=False,
    )
    verdict = verify_task(
        result.model,
        task,
        embedder.embed([task.command])[0],
        cfg,
        held_out_embeddings=embedder.embed(task.held_out),
        held_out=task.held_out,
    )
    assert verdict.status == "mismatch"
    cx = verdict.counterexample
    assert cx.replay_confirmed
    # Spec states map to the model's classes through their descriptions.
    assert cx.spec_labels[0] == task.descriptions[task.dfa.initial]
    assert len(verdict.robustness.paraphrases) == len(task.held_out)


@pytest.mark.parametrize("encoder", ["tokens", "attention"])
def test_verify_library_with_a_token_encoder_and_progress_bar(encoder):
    """The library entry embeds each task's command (and tokens for an order-aware encoder),
    shows a progress bar, and replays counterexamples with the same tokens."""
    from teamdfa.extract.embed import HashingEmbedder
    from teamdfa.verify.checks import verify_library

    tasks = [LIBRARY["T2"], LIBRARY["T3"]]
    config = DistillerConfig(
        events=tasks[0].dfa.events,
        subtasks=tuple(dict.fromkeys(str(x) for t in tasks for x in t.dfa.labels)),
        embed_dim=8,
        hidden=12,
        command_hidden=(8,),
        command_dim=4,
        command_encoder=encoder,
        token_dim=4,
    )
    torch.manual_seed(1)
    model = Distiller(config).double().eval()
    cfg = VerifyConfig(
        depth=1, samples=50, extraction="none", long_factors=(), drop_samples=0, progress=True
    )
    report = verify_library(model, tasks, HashingEmbedder(8), cfg, model_name="random")
    assert [v.task_id for v in report.verdicts] == ["T2", "T3"]
    assert not report.all_verified
    for verdict in report.verdicts:
        assert verdict.status == "mismatch" and verdict.counterexample.replay_confirmed
        assert verdict.counterexample.command == LIBRARY[verdict.task_id].command
        assert len(verdict.robustness.paraphrases) == len(LIBRARY[verdict.task_id].held_out)
    data = report.to_dict()
    assert data["counts"]["mismatch"] == 2 and data["config"]["depth"] == 1


@settings(max_examples=40, deadline=None)
@given(st.data())
def test_letter_spec_against_plain_runs(data):
    """Letters (single events, sets, drops) step the spec as a plain loop over its events."""
    spec = data.draw(dfas(max_states=4, events=("a", "b", "Blue"), labels=True))
    model_events = ("a", "b", "Blue", "c", "No event")
    pairs = (("a", "b"), ("b", "Blue"), ("a", "c"))
    cfg = VerifyConfig(simultaneous="sequential", simultaneous_events=pairs, progress=False)
    subtasks = tuple(dict.fromkeys(str(x) for x in spec.labels))
    letters = LetterSpec.build(spec, model_events, subtasks, cfg)
    assert len(letters.symbols) == len(model_events) + len(pairs)
    n = len(letters.symbols)
    word = data.draw(st.lists(st.integers(-1, n - 1), max_size=6))  # -1 = dropped
    q, expected = spec.initial, [spec.labels[spec.initial]]
    for k in word:
        if k >= 0:
            symbol = letters.symbols[k]
            members = {symbol} if isinstance(symbol, str) else symbol
            for event in spec.events:  # the policy: in the spec's alphabet order
                if event in members:  # events the spec lacks ("c", "No event") self-loop
                    q = int(spec.table[q, spec.event_index(event)])
        expected.append(spec.labels[q])
    got = letters.expected(np.array([word], dtype=np.int64).reshape(1, -1), np.array([len(word)]))
    assert [subtasks[c] for c in got[0]] == [str(x) for x in expected]
    names = ["(none)" if k < 0 else letters.names[k] for k in word]
    assert letters.labels_along(names) == tuple(str(x) for x in expected)


def test_shrink_counterexample_drops_irrelevant_letters():
    from teamdfa.verify.checks import shrink_counterexample

    task = LIBRARY["retrieve-flag/blue"]
    mutation = mutate_transition(task.dfa, 3, events=task.relevant_events)
    model = compile_dfa(mutation.dfa)
    cfg = VerifyConfig(progress=False)
    letters = LetterSpec.build(task.dfa, model.config.events, model.config.subtasks, cfg)
    system = GRUSystem(model, None, alphabet=letters.symbols)
    padded = []
    for event in mutation.witness:
        padded += ["Yellow switch", event, "No event"]
    shrunk = shrink_counterexample(system, letters, padded)
    assert len(shrunk) <= len(mutation.witness)
    assert system.run_labels(shrunk) != letters.labels_along(shrunk)


def test_paraphrases_gate_only_with_require_robustness():
    """Compiled command layers are exact on the given embeddings only: held-out paraphrases
    of a two-task model need not map to the right automaton. That is reported; with
    ``require_robustness`` it fails the task with a replayed paraphrase counterexample."""
    from teamdfa.extract.compile import compile_dfas
    from teamdfa.extract.embed import HashingEmbedder

    tasks = [LIBRARY["T2"], LIBRARY["retrieve-flag/blue"]]
    embedder = HashingEmbedder(32)
    model = compile_dfas([t.dfa for t in tasks], embedder.embed([t.command for t in tasks]))
    task = tasks[1]
    base = VerifyConfig(
        depth=2,
        samples=100,
        extraction="none",
        long_factors=(),
        drop_samples=20,
        paraphrase_samples=50,
        paraphrase_depth=1,
        progress=False,
    )
    kwargs = {
        "held_out_embeddings": embedder.embed(task.held_out),
        "held_out": task.held_out,
        "command": task.command,
    }
    embedding = embedder.embed([task.command])[0]
    reported = verify_task(model, task, embedding, base, **kwargs)
    assert reported.status == "verified"
    accuracy = reported.robustness.paraphrase_accuracy
    assert accuracy is not None and accuracy < 1
    gated = verify_task(model, task, embedding, replace(base, require_robustness=True), **kwargs)
    assert gated.status == "mismatch" and "robustness" in gated.methods
    cx = gated.counterexample
    assert cx.found_by == "paraphrase" and cx.replay_confirmed and cx.command in task.held_out
