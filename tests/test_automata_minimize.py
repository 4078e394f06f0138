"""Minimization against brute-force Myhill-Nerode classes, on both refinement paths."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from teamdfa.automata.dfa import DFA
from teamdfa.automata.errors import SpecError
from teamdfa.automata.minimize import _refine, is_minimal, minimize, partition
from teamdfa.automata.ops import canonical, reachable
from teamdfa.automata.random import random_chain, random_counter, random_dfa
from teamdfa.automata.search import equivalent

from tests.strategies import all_words, dfas, reference_accepts, reference_bfs_order

SETTINGS = settings(max_examples=100, deadline=None)


def brute_classes(d: DFA, by: str = "language") -> int:
    """Number of Myhill-Nerode (or Moore) classes of reachable states, by word enumeration."""
    n = d.n_states
    signatures = set()
    for q in reference_bfs_order(d):
        signature = []
        for word in all_words(d.events, max(n - 1, 0)):
            if by == "labels":
                from tests.strategies import reference_run

                trace, state = [], q
                for e in word:
                    state = reference_run(d, [e], state)
                    trace.append(d.labels[state])
                signature.append((d.labels[q], tuple(trace), reference_accepts(d, word, q)))
            else:
                signature.append(reference_accepts(d, word, q))
        signatures.add(tuple(signature))
    return len(signatures)


@SETTINGS
@given(d=dfas(5))
def test_minimize_is_minimal_and_language_preserving(d):
    m = minimize(d)
    assert m.n_states == brute_classes(d)
    for word in all_words(d.events, 4):
        assert m.accepts(word) == reference_accepts(d, word)
    assert is_minimal(m)
    assert minimize(m) == m  # idempotent, exactly
    assert reference_bfs_order(m) == list(range(m.n_states))  # canonical order
    assert m.states[m.initial] == d.states[d.initial]
    assert set(m.states) <= set(d.states)


@SETTINGS
@given(d=dfas(5, labels=True))
def test_minimize_by_labels_keeps_label_traces(d):
    m = minimize(d, by="labels")
    assert m.n_states == brute_classes(d, by="labels")
    assert equivalent(m, d, by="labels")
    assert minimize(m, by="labels") == m
    assert minimize(d).n_states <= m.n_states


@SETTINGS
@given(d=dfas(7), switch=st.integers(-1, 4), names=st.booleans())
def test_moore_and_hopcroft_paths_agree(d, switch, names):
    c = canonical(d)
    initial = c.accepting_mask().astype(np.int64)
    if initial.all():
        initial[:] = 0
    reference = _refine(c.table, initial, hopcroft_after=-1)
    other = _refine(c.table, initial, hopcroft_after=switch)
    # same partition up to renaming of blocks
    pairs = set(zip(reference.tolist(), other.tolist(), strict=True))
    assert len(pairs) == len(set(reference.tolist())) == len(set(other.tolist()))


@pytest.mark.parametrize("n", [1, 2, 57, 2000])
@pytest.mark.parametrize("make", [random_chain, random_counter])
def test_chains_and_counters_are_minimal(make, n):
    d = make(n, 3, seed=n)
    m = minimize(d)
    assert m.n_states == n
    assert equivalent(m, d)
    doubled = make(n, 3, seed=n) | make(n, 3, seed=n)  # n states, tuple names
    assert minimize(doubled).n_states == n


def test_hopcroft_merges_inside_long_chains():
    # chain of 3000 whose last 1500 states are all accepting: 1501 classes
    n = 3000
    d = random_chain(n, 2, seed=0).replace(accepting=frozenset(range(1500, n)))
    m = minimize(d)
    assert m.n_states == 1501
    assert equivalent(m, d)


@pytest.mark.parametrize("n", [300, 5000])
def test_random_dfa_minimization_agrees_with_pure_moore(n):
    d = random_dfa(n, 4, seed=n, accept_prob=0.3)
    m = minimize(d)
    c = canonical(d)
    blocks = _refine(c.table, c.accepting_mask().astype(np.int64), hopcroft_after=-1)
    assert m.n_states == len(set(blocks.tolist()))
    assert equivalent(m, d)


def test_unreachable_states_are_dropped_and_errors():
    d = DFA.from_table([[0], [0], [1]], ["a"], accepting=[0, 1])
    assert minimize(d).n_states == 1
    assert not is_minimal(d)
    with pytest.raises(SpecError, match="by must be"):
        minimize(d, by="names")
    with pytest.raises(SpecError, match="unreachable"):
        partition(d)
    assert partition(reachable(d)).tolist() == [0]
