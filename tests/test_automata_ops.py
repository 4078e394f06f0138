"""Structural operations: complement, trim, restrict, rename, relabel, canonical form."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from teamdfa.automata.dfa import DFA
from teamdfa.automata.errors import SpecError
from teamdfa.automata.ops import (
    canonical,
    complement,
    coreachable,
    fatal_events,
    isomorphic,
    reachable,
    relabel,
    rename_events,
    repeat_counterexample,
    restrict,
    trim,
)

from tests.strategies import (
    all_words,
    dfas,
    reference_accepts,
    reference_bfs_order,
    reference_run,
)

SETTINGS = settings(max_examples=100, deadline=None)


def permuted(d: DFA, seed: int) -> DFA:
    """``d`` with its rows shuffled (names, labels and acceptance carried along)."""
    perm = np.random.default_rng(seed).permutation(d.n_states)  # new row i = old perm[i]
    inverse = np.argsort(perm)
    return DFA.from_table(
        inverse[d.table[perm]],
        d.events,
        initial=int(inverse[d.initial]),
        accepting=[int(inverse[q]) for q in d.accepting],
        states=[d.states[q] for q in perm],
        labels=[d.labels[q] for q in perm],
    )


@SETTINGS
@given(d=dfas(6, labels=True))
def test_complement_involution_and_language(d):
    assert complement(complement(d)) == d
    assert ~~d == d
    for word in all_words(d.events, 3):
        assert (~d).accepts(word) != d.accepts(word)


@SETTINGS
@given(d=dfas(7, names="tuple", labels=True), seed=st.integers(0, 2**16))
def test_canonical_of_permuted_dfa_is_equal(d, seed):
    p = permuted(d, seed)
    assert canonical(p) == canonical(d)
    assert isomorphic(p, d, names=True, labels=True)
    c = canonical(d)
    assert c.initial == 0
    assert reference_bfs_order(c) == list(range(c.n_states))
    assert canonical(c) == c


@SETTINGS
@given(d=dfas(6))
def test_isomorphic_ignores_names_and_event_order(d):
    renamed = d.replace(states=tuple(f"s{i}" for i in range(d.n_states)), labels=None)
    assert isomorphic(d, renamed)
    assert isomorphic(d, renamed, names=True) == (canonical(d).states == canonical(renamed).states)
    flipped = d.replace(events=d.events[::-1], table=d.table[:, ::-1])
    assert isomorphic(d, flipped)


@SETTINGS
@given(d=dfas(7, names="str"))
def test_reachable_coreachable_trim_keep_language_and_completeness(d):
    r, c, t = reachable(d), coreachable(d), trim(d)
    assert r.n_states == len(reference_bfs_order(d))
    for word in all_words(d.events, 4):
        assert r.accepts(word) == c.accepts(word) == t.accepts(word) == reference_accepts(d, word)
    # complete tables, at most one dead state, and it loops on everything
    for x in (c, t):
        assert x.table.shape == (x.n_states, x.n_events)
        live = [q for q in range(x.n_states) if _can_accept(x, q)]
        dead = sorted(set(range(x.n_states)) - set(live))
        assert len(dead) <= 1
        for q in dead:
            assert (x.table[q] == q).all()
    assert set(t.states) <= set(d.states)


def _can_accept(d, q):
    seen, stack = {q}, [q]
    while stack:
        x = stack.pop()
        if x in d.accepting:
            return True
        for y in d.table[x].tolist():
            if y not in seen:
                seen.add(y)
                stack.append(y)
    return False


def test_coreachable_keeps_the_named_sink():
    d = DFA.from_dict(
        {"s": {"a": "t", "b": "trap"}, "t": {}, "trap": {}},
        events=["a", "b"],
        initial="s",
        accepting=["t"],
        unlisted="sink",
    )
    c = coreachable(d)
    assert c.states == ("s", "t", "sink")
    assert c.accepts(["a"]) and not c.accepts(["b"])
    dead_initial = DFA.from_table([[1], [1]], ["a"], states=["start", "x"])
    assert coreachable(dead_initial).states == ("start",)


@SETTINGS
@given(d=dfas(5), data=st.data())
def test_restrict_drops_columns(d, data):
    keep = data.draw(st.lists(st.sampled_from(d.events), unique=True))
    r = restrict(d, keep)
    assert set(r.events) == set(keep)
    assert list(r.events) == [e for e in d.events if e in keep]
    for word in all_words(r.events, 3):
        assert r.accepts(word) == d.accepts(word)


def test_restrict_rename_relabel_errors():
    d = DFA.from_table([[0, 1], [1, 0]], ["a", "b"], states=["p", "q"])
    with pytest.raises(SpecError, match="unknown event 'z'"):
        restrict(d, ["z"])
    with pytest.raises(SpecError, match="several events to 'b'"):
        rename_events(d, {"a": "b"})
    with pytest.raises(SpecError, match="unknown event 'z'"):
        rename_events(d, {"z": "y"})
    with pytest.raises(SpecError, match="unknown state 'r'"):
        relabel(d, {"r": "x"})
    assert rename_events(d, str.upper).events == ("A", "B")
    assert relabel(d, {"q": "carry"}).labels == ("p", "carry")
    assert relabel(d, lambda label: f"do {label}").labels == ("do p", "do q")


@SETTINGS
@given(dfas(max_states=5))
def test_fatal_events_are_the_steps_from_a_live_state_to_a_dead_one(d):
    """``fatal_events(d)[q, e]`` iff some word is accepted from ``q`` and none is from
    ``q``'s ``e``-successor (brute force: a shortest accepted word from a state of an
    ``n``-state DFA has fewer than ``n`` letters)."""

    def live(q: int) -> bool:
        return any(reference_accepts(d, w, q) for w in all_words(d.events, d.n_states - 1))

    fatal = fatal_events(d)
    assert fatal.shape == (d.n_states, len(d.events))
    for q in range(d.n_states):
        for e, event in enumerate(d.events):
            successor = int(d.table[q, e])
            assert fatal[q, e] == (live(q) and not live(successor)), (q, event)


# ------------------------------------------------------------ repeat stability
def _reference_repeat(d: DFA, resets: set, max_len: int):
    """Shortest word of :func:`repeat_counterexample` by brute force: every word, every
    event that moved the run and was followed by no reset."""
    for word in all_words(d.events, max_len):
        q, armed = d.initial, set()
        rows = d.table.tolist()
        for event in word:
            r = rows[q][d.events.index(event)]
            if event in resets:
                armed.clear()
            elif r != q:
                armed.add(event)
            q = r
        for event in sorted(armed, key=d.events.index):
            if rows[q][d.events.index(event)] != q:
                return word, event
    return None


@SETTINGS
@given(dfas(max_states=4), st.data())
def test_repeat_counterexample_is_a_shortest_witness_and_none_means_stable(d, data):
    resets = set(data.draw(st.sets(st.sampled_from(d.events), max_size=1)))
    found = repeat_counterexample(d, resets)
    # The (state, armed) search has 2 n nodes: a witness, if any, is at most that long.
    expected = _reference_repeat(d, resets, 2 * d.n_states)
    assert (found is None) == (expected is None)
    if found is not None:
        word, event = found
        assert len(word) == len(expected[0])
        assert _reference_repeat(d, resets, len(word)) is not None
        q = reference_run(d, word)
        assert d.table[q, d.events.index(event)] != q
        last_reset = max((i for i, e in enumerate(word) if e in resets), default=-1)
        states = [d.initial]
        for e in word:
            states.append(reference_run(d, [e], states[-1]))
        moved = [i for i, e in enumerate(word) if e == event and states[i + 1] != states[i]]
        assert moved and moved[-1] > last_reset


def test_repeat_counterexample_names_unknown_resets():
    d = DFA.from_table([[1, 0], [1, 1]], ["press", "wait"])
    with pytest.raises(SpecError, match="reset events \\['lost'\\]"):
        repeat_counterexample(d, ["lost"])
