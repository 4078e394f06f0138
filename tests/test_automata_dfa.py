"""The DFA value type against the plain reference: runs, batches, operators, builders."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from teamdfa.automata.dfa import DFA, pick

from tests.strategies import dfas, reference_accepts, reference_run, words

SETTINGS = settings(max_examples=80, deadline=None)


@SETTINGS
@given(d=dfas(6, names="str", labels=True), data=st.data())
def test_runs_match_the_reference(d, data):
    batch = [data.draw(words(d, 7, min_len=7)) for _ in range(4)]
    for word in batch:
        assert d.accepts(word) == reference_accepts(d, word)
        assert d.run(word)[-1] == reference_run(d, word)
        assert d.run_labels(word)[-1] == d.labels[reference_run(d, word)]
    encoded = np.array([d.encode(w) for w in batch]).reshape(len(batch), 7)
    runs = d.run_batch(encoded)
    assert runs.shape == (4, 8)
    assert runs.tolist() == [list(d.run(w)) for w in batch]


@SETTINGS
@given(d=dfas(6, names="tuple", labels=True))
def test_unchecked_builder_equals_validated_one(d):
    fast = DFA._unchecked(d.events, d.states, d.table.copy(), d.initial, d.accepting, d.labels)
    assert fast == d and hash(fast) == hash(d)
    assert not fast.table.flags.writeable
    assert (~fast).accepting_mask().tolist() == [not x for x in d.accepting_mask().tolist()]


def test_pick_and_accepting_mask_cache():
    assert pick(("a", "b", "c"), np.array([2, 0])) == ("c", "a")
    assert pick(("a", "b"), [1]) == ("b",) and pick(("a",), []) == ()
    d = DFA.from_table([[0], [1]], ["e"], accepting=[1])
    mask = d.accepting_mask()
    mask[:] = True  # callers get a copy: the cache is not corrupted
    assert d.accepting_mask().tolist() == [False, True]
