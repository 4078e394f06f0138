"""Decision procedures: witnesses are real, shortest and shortlex-least."""

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from teamdfa.automata.dfa import DFA
from teamdfa.automata.errors import SpecError
from teamdfa.automata.minimize import minimize
from teamdfa.automata.random import random_chain, random_dfa
from teamdfa.automata.search import (
    equivalent,
    explain,
    find_counterexample,
    find_inclusion_counterexample,
    is_empty,
    is_subset,
    shortest_accepted,
)

from tests.strategies import (
    all_words,
    dfa_pairs,
    dfas,
    reference_accepts,
    reference_run,
    reference_shortest,
)

SETTINGS = settings(max_examples=100, deadline=None)


def union_events(*ds):
    return tuple(dict.fromkeys(e for d in ds for e in d.events))


def _first_separating(a, b, max_len, differs):
    for word in all_words(union_events(a, b), max_len):
        if differs(word):
            return word
    return None


@SETTINGS
@given(pair=dfa_pairs(max_states=4, same_alphabet=False))
def test_counterexample_is_shortest_and_least(pair):
    a, b = pair
    word = find_counterexample(a, b)
    assert equivalent(a, b) == (word is None)

    def differs(w):
        return reference_accepts(a, w) != reference_accepts(b, w)

    expected = reference_shortest([a, b], lambda s: (s[0] in a.accepting) != (s[1] in b.accepting))
    assert word == expected
    if word is not None:
        assert differs(word)
    # brute force over every word up to length 5 (in shortlex order)
    brute = _first_separating(a, b, 5, differs)
    if word is None or len(word) <= 5:
        assert brute == word
    else:
        assert brute is None


@SETTINGS
@given(pair=dfa_pairs(max_states=4, labels=True))
def test_label_counterexample(pair):
    a, b = pair
    word = find_counterexample(a, b, by="labels")

    def differs(w):
        qa, qb = reference_run(a, w), reference_run(b, w)
        return a.labels[qa] != b.labels[qb] or (qa in a.accepting) != (qb in b.accepting)

    brute = _first_separating(a, b, 4, differs)
    if word is None or len(word) <= 4:
        assert brute == word
    if word is not None:
        assert differs(word)
        trace = explain(a, b, word, by="labels")
        assert trace.first_difference == len(word)
    if find_counterexample(a, b) is not None:
        assert word is not None and len(word) <= len(find_counterexample(a, b))


@SETTINGS
@given(pair=dfa_pairs(max_states=4))
def test_inclusion(pair):
    a, b = pair
    word = find_inclusion_counterexample(a, b)
    assert is_subset(a, b) == (word is None)
    expected = reference_shortest([a, b], lambda s: s[0] in a.accepting and s[1] not in b.accepting)
    assert word == expected
    if word is not None:
        assert a.accepts(word) and not b.accepts(word)
    assert is_subset(a & b, a) and is_subset(a, a | b)
    assert equivalent(a, b) == (is_subset(a, b) and is_subset(b, a))


@SETTINGS
@given(d=dfas(6))
def test_emptiness_and_shortest_accepted(d):
    word = shortest_accepted(d)
    assert is_empty(d) == (word is None)
    assert word == reference_shortest([d], lambda s: s[0] in d.accepting)
    assert is_empty(d - d) and is_empty(d & ~d)


@SETTINGS
@given(d=dfas(6), data=st.data())
def test_minimized_and_random_words(d, data):
    assert find_counterexample(d, minimize(d)) is None
    assert find_counterexample(d, ~d) == ()


def test_explain_trace_and_format():
    a = DFA.from_table([[1], [0]], ["a"], accepting=[0], states=["even", "odd"])
    b = DFA.from_table([[1], [2], [0]], ["a"], accepting=[0], states=["r0", "r1", "r2"])
    word = find_counterexample(a, b)
    assert word == ("a", "a")
    trace = explain(a, b, word)
    assert trace.states_a == ("even", "odd", "even")
    assert trace.states_b == ("r0", "r1", "r2")
    assert (trace.accepted_a, trace.accepted_b, trace.first_difference) == (True, False, 2)
    text = trace.format(("spec", "model"))
    assert "spec: 'even'" in text and "model: 'r2'" in text and "*   2" in text
    with pytest.raises(SpecError, match="unknown event 'z'"):
        explain(a, b, ("z",))
    with pytest.raises(SpecError, match="by must be"):
        find_counterexample(a, b, by="names")


def test_large_equivalence_and_deep_counterexample():
    d = random_dfa(20000, 4, seed=3)
    assert find_counterexample(d, minimize(d)) is None
    chain = random_chain(3000, 2, seed=1)
    shorter = chain.replace(accepting=frozenset([2998]))
    word = find_counterexample(chain, shorter)
    assert len(word) == 2998
    assert chain.accepts(word) != shorter.accepts(word)
