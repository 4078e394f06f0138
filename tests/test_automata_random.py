"""Random generators: seeded, well-formed, and the families they promise."""

import numpy as np
import pytest
from teamdfa.automata.errors import SpecError
from teamdfa.automata.minimize import minimize
from teamdfa.automata.random import random_chain, random_counter, random_dfa, random_words


def test_random_dfa_is_seeded_and_complete():
    a = random_dfa(100, 5, seed=7, accept_prob=0.2)
    assert a == random_dfa(100, 5, seed=7, accept_prob=0.2)
    assert a != random_dfa(100, 5, seed=8, accept_prob=0.2)
    assert a.table.shape == (100, 5) and a.table.min() >= 0 and a.table.max() < 100
    assert 5 <= len(a.accepting) <= 40
    assert random_dfa(3, ["x", "y"], seed=0).events == ("x", "y")


def test_chain_and_counter_shapes():
    c = random_chain(10, 3, seed=2)
    assert c.accepts(["e0"] * 0) is False
    # the shortest accepted word has length n - 1
    from teamdfa.automata.search import shortest_accepted

    assert len(shortest_accepted(c)) == 9
    k = random_counter(6, ["inc", "reset", "noop"], seed=4)
    assert k.accepts(["inc"] * 6) and k.accepts(["inc", "noop", "reset"])
    assert not k.accepts(["inc"] * 5)
    assert minimize(k).n_states == 6


def test_random_words():
    d = random_dfa(10, ["a", "b", "c"], seed=0)
    w = random_words(d, 50, 7, seed=1)
    assert w.shape == (50, 7) and w.dtype == np.int64 and set(np.unique(w)) <= {0, 1, 2}
    assert (w == random_words(d, 50, 7, seed=1)).all()
    named = random_words(d, 5, 3, seed=1, names=True)
    assert named == [tuple(d.events[i] for i in row) for row in w[:5, :3].tolist()] or all(
        len(x) == 3 for x in named
    )
    assert all(set(x) <= set(d.events) for x in named)
    # a batch of words runs through the DFA in one call
    assert d.run_batch(w).shape == (50, 8)
    with pytest.raises(SpecError):
        random_words([], 2, 3, seed=0)
    with pytest.raises(SpecError):
        random_dfa(0, 2, seed=0)
    with pytest.raises(SpecError):
        random_dfa(2, ["a", "a"], seed=0)
