"""GRUSystem (batched white-box SUL), SpecOracle and SamplingOracle."""

import copy
import dataclasses

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from teamdfa.automata.dfa import DFA
from teamdfa.automata.random import random_dfa
from teamdfa.extract.compile import compile_dfa
from teamdfa.extract.model import Distiller, DistillerConfig
from teamdfa.extract.sul import (
    NO_EVENT,
    EquivalenceOracle,
    ExtractionError,
    GRUSystem,
    SamplingOracle,
    SpecOracle,
    SystemUnderLearning,
)

from tests.strategies import dfa_pairs, dfas

torch.set_num_threads(1)
EVENTS = ("a", "b", "c", NO_EVENT)


@pytest.fixture(scope="module")
def random_model():
    torch.manual_seed(0)
    config = DistillerConfig(
        events=EVENTS, subtasks=("x", "y", "z"), embed_dim=8, hidden=16,
        command_hidden=(12,), command_dim=4,
    )  # fmt: skip
    return Distiller(config), torch.randn(8)


def _forward_reference(model, command, codes):
    """Hidden states and labels by the model's own forward pass (nn.GRU), in float64."""
    model = model.double()
    full = np.concatenate([np.full((codes.shape[0], 1), EVENTS.index(NO_EVENT)), codes], 1)
    batch_command = torch.as_tensor(command, dtype=torch.float64)[None].expand(len(codes), -1)
    logits, hidden = model(model.one_hot(torch.as_tensor(full)), batch_command)
    return logits.argmax(-1).numpy(), hidden.detach().numpy()


def test_batched_runs_equal_the_model_forward_pass(random_model):
    model, command = random_model
    system = GRUSystem(model, command)
    codes = np.random.default_rng(0).integers(0, len(EVENTS), size=(40, 9))
    labels, hidden = system.run_words(codes, return_hidden=True)
    want_labels, want_hidden = _forward_reference(model, command.numpy(), codes)
    np.testing.assert_allclose(hidden, want_hidden, atol=1e-12)
    np.testing.assert_array_equal(labels, want_labels)
    np.testing.assert_allclose(system.initial_hidden(), want_hidden[0, 0], atol=1e-12)


@pytest.mark.parametrize("levels", [1, 2, 4])
def test_quantized_runs_equal_the_model_forward_pass(random_model, levels):
    """The white-box system rounds the state to the model's grid after every step, as
    the model's own forward pass does."""
    model, command = random_model
    model = copy.deepcopy(model)
    model.config = dataclasses.replace(model.config, state_levels=levels)
    system = GRUSystem(model, command)
    codes = np.random.default_rng(levels).integers(0, len(EVENTS), size=(40, 9))
    labels, hidden = system.run_words(codes, return_hidden=True)
    want_labels, want_hidden = _forward_reference(model, command.numpy(), codes)
    np.testing.assert_array_equal(hidden * levels, np.round(hidden * levels))
    np.testing.assert_allclose(hidden, want_hidden, atol=1e-12)
    np.testing.assert_array_equal(labels, want_labels)


def test_white_box_steps_agree_with_runs(random_model):
    model, command = random_model
    system = GRUSystem(model, command)
    h0 = system.initial_hidden()[None].repeat(3, 0)
    by_index = system.step_events(h0, np.array([0, 1, 2]))
    by_vector = system.step_hidden(h0, np.eye(len(EVENTS))[[0, 1, 2]])
    by_symbol = system.step_symbols(h0, np.array([0, 1, 2]))  # default alphabet = events
    np.testing.assert_allclose(by_index, by_vector, atol=1e-12)
    np.testing.assert_array_equal(by_index, by_symbol)
    labels = system.run_words([("a",), ("b",), ("c",)])[:, 1]
    np.testing.assert_array_equal(system.labels(by_index), labels)
    assert system.logits(by_index).shape == (3, 3)


def test_one_symbol_interface_matches_batched_runs(random_model):
    model, command = random_model
    system = GRUSystem(model, command)
    assert isinstance(system, SystemUnderLearning)
    word = ("a", "c", NO_EVENT, "b", "b")
    outputs = [system.reset()] + [system.step(e) for e in word]
    assert tuple(outputs) == system.run_labels(word)
    assert system.query_count == 2 and system.step_count == 2 * len(word)


def test_prefixes_are_stepped_once(random_model):
    model, command = random_model
    system = GRUSystem(model, command)
    words = [("a", "b", "c"), ("a", "b"), ("a", "c"), ("b",), ()]
    labels = system.run_words(words)
    distinct_prefixes = {w[:k] for w in words for k in range(1, len(w) + 1)}
    assert system.step_count == len(distinct_prefixes)
    assert system.query_count == len(words)
    assert labels.shape == (5, 4)
    assert (labels[1, 3:] == -1).all() and (labels[4, 1:] == -1).all()
    for word, row in zip(words, labels, strict=True):
        assert system.label_names(row[: len(word) + 1]) == system.run_labels(word)


def test_multi_hot_symbols(random_model):
    model, command = random_model
    both = frozenset({"a", "b"})
    system = GRUSystem(model, command, alphabet=["a", both, frozenset()])
    assert system.events == ("a", "a+b", "(none)")
    h0 = system.initial_hidden()[None]
    multi = system.step_hidden(h0, system.event_vector(both)[None])
    np.testing.assert_allclose(system.step_symbols(h0, np.array([1])), multi, atol=1e-12)
    # An all-zero input is a legal symbol too (a dropped event).
    dropped = system.step_symbols(h0, np.array([2]))
    np.testing.assert_allclose(dropped, system.step_hidden(h0, np.zeros((1, len(EVENTS)))))
    assert system.run_labels(["a+b"]) == system.run_labels([both])


def test_float32_is_an_option_and_the_model_is_not_modified(random_model):
    model, command = random_model
    model = model.float()
    system = GRUSystem(model, command.numpy(), dtype=torch.float32)
    assert system.initial_hidden().dtype == np.float32
    GRUSystem(model, command)  # float64 copy
    assert model.decoder.weight.dtype == torch.float32


@settings(max_examples=25, deadline=None)
@given(dfas(max_states=5, events=("a", "b", "c"), labels=True), st.data())
def test_compiled_dfa_labels_equal_run_labels(dfa, data):
    system = GRUSystem(compile_dfa(dfa), None)
    words = data.draw(st.lists(st.lists(st.sampled_from(dfa.events), max_size=6), max_size=6))
    labels = system.run_words([tuple(w) for w in words])
    for word, row in zip(words, labels, strict=True):
        want = tuple(str(x) for x in dfa.run_labels(word))
        assert system.label_names(row[: len(word) + 1]) == want


def test_bad_input_names_the_item(random_model):
    model, command = random_model
    with pytest.raises(ExtractionError, match="'Bleu'"):
        GRUSystem(model, command, alphabet=["a", "Bleu"])
    with pytest.raises(ExtractionError, match="shape"):
        GRUSystem(model, torch.zeros(5))
    system = GRUSystem(model, command)
    with pytest.raises(ExtractionError, match="'zz'"):
        system.run_words([("a", "zz")])
    with pytest.raises(ExtractionError, match="out of range"):
        system.step_events(system.initial_hidden()[None], np.array([9]))
    config = DistillerConfig(events=("a",), subtasks=("x",), embed_dim=2, hidden=2,
                             command_hidden=(), command_dim=1)  # fmt: skip
    with pytest.raises(ExtractionError, match="No event"):
        GRUSystem(Distiller(config), None)


def _flag_spec():
    return DFA.from_dict(
        {"find": {"Blue": "carry"}, "carry": {"Switch": "goal", "Lost": "find"}, "goal": {}},
        events=["Blue", "Switch", "Lost", NO_EVENT],
        initial="find",
        accepting=["goal"],
    )


def test_spec_oracle_finds_the_shortest_witness_and_ignores_acceptance():
    spec = _flag_spec()
    oracle = SpecOracle(spec)
    assert isinstance(oracle, EquivalenceOracle)
    assert oracle.find_counterexample(spec.replace(accepting=frozenset())) is None
    table = spec.table.copy()
    table[1, spec.event_index("Lost")] = 1  # carry ignores "Lost"
    wrong = spec.replace(table=table)
    assert oracle.find_counterexample(wrong) == ("Blue", "Lost")
    # A hypothesis over fewer events is compared over its events only.
    assert (
        SpecOracle(spec).find_counterexample(DFA.from_table([[0]], ["Switch"], labels=["find"]))
        is None
    )
    assert SpecOracle(spec, by="language").find_counterexample(spec) is None


def test_sampling_oracle_finds_a_failing_prefix_deterministically():
    spec = random_dfa(6, ["a", "b", "c"], seed=3).replace(labels=tuple(f"s{q}" for q in range(6)))
    system = GRUSystem(compile_dfa(spec), None, alphabet=["a", "b", "c"])
    assert SamplingOracle(system, 300, (0, 8), seed=1).find_counterexample(spec) is None
    table = spec.table.copy()
    table[spec.run(["b", "a"])[-1], 2] = (table[spec.run(["b", "a"])[-1], 2] + 1) % 6
    wrong = spec.replace(table=table)
    found = SamplingOracle(system, 300, (0, 8), seed=1).find_counterexample(wrong)
    again = SamplingOracle(system, 300, (0, 8), seed=1).find_counterexample(wrong)
    assert found is not None and found == again
    assert system.run_labels(found)[-1] != str(wrong.run_labels(found)[-1])
    assert system.run_labels(found)[:-1] == tuple(str(x) for x in wrong.run_labels(found)[:-1])


def _generic_label_counterexample(hypothesis: DFA, spec: DFA):
    """SpecOracle's answer through the product search (the reference for its fast path)."""
    from teamdfa.automata.ops import restrict
    from teamdfa.automata.search import find_counterexample
    from teamdfa.extract.sul import _with_self_loops

    unknown = [e for e in hypothesis.events if e not in spec.events]
    if unknown:
        spec = _with_self_loops(spec, unknown)
    spec = restrict(spec, [e for e in hypothesis.events])
    a = hypothesis.replace(labels=tuple(str(x) for x in hypothesis.labels), accepting=frozenset())
    b = spec.replace(labels=tuple(str(x) for x in spec.labels), accepting=frozenset())
    return find_counterexample(a, b, by="labels")


@settings(max_examples=150, deadline=None)
@given(dfa_pairs(max_states=6, same_alphabet=False, labels=True))
def test_spec_oracle_fast_search_equals_the_product_search(pair):
    hypothesis, spec = pair
    assert SpecOracle(spec).find_counterexample(hypothesis) == _generic_label_counterexample(
        hypothesis, spec
    )
    assert SpecOracle(spec).find_counterexample(spec) is None


def test_step_labels_is_one_step_and_its_labels(random_model):
    model, command = random_model
    system = GRUSystem(model, command)
    rng = np.random.default_rng(0)
    hidden = system.step_codes(
        np.repeat(system.initial_hidden()[None], 6, 0), rng.integers(0, len(EVENTS), 6)
    )
    codes = rng.integers(0, len(EVENTS), 6)
    steps = system.step_count
    got_hidden, got_labels = system.step_labels(hidden, codes)
    assert system.step_count == steps + 6
    np.testing.assert_array_equal(got_hidden, system.step_codes(hidden, codes))
    np.testing.assert_array_equal(got_labels, system.labels(got_hidden))
    queries = system.query_count
    system.record_queries(3)
    assert system.query_count == queries + 3
