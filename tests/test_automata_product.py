"""Products: the algebra of ``&``, ``|``, ``^``, ``-``, ``~`` against plain references."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from teamdfa.automata.dfa import DFA
from teamdfa.automata.errors import SpecError
from teamdfa.automata.product import align, compose, explore, product
from teamdfa.automata.random import random_chain, random_dfa
from teamdfa.automata.search import equivalent

from tests.strategies import (
    all_words,
    dfa_pairs,
    dfas,
    reference_accepts,
    reference_bfs_order,
    words,
)

SETTINGS = settings(max_examples=100, deadline=None)

OPERATORS = {
    "and": (lambda a, b: a & b, lambda x, y: x and y),
    "or": (lambda a, b: a | b, lambda x, y: x or y),
    "xor": (lambda a, b: a ^ b, lambda x, y: x != y),
    "diff": (lambda a, b: a - b, lambda x, y: x and not y),
}


@SETTINGS
@given(pair=dfa_pairs(same_alphabet=False), data=st.data(), op=st.sampled_from(sorted(OPERATORS)))
def test_operators_match_brute_force(pair, data, op):
    a, b = pair
    fast, plain = OPERATORS[op]
    p = fast(a, b)
    assert p == product(a, b, accept=op)
    events = tuple(dict.fromkeys(a.events + b.events))
    assert p.events == events
    for word in [*all_words(events, 3), data.draw(words(events, 8))]:
        expected = plain(reference_accepts(a, word), reference_accepts(b, word))
        assert p.accepts(word) == expected
        names = p.run_names(word)[-1]
        assert names == (a.states[_ref_state(a, word)], b.states[_ref_state(b, word)])


def _ref_state(d, word):
    from tests.strategies import reference_run

    return reference_run(d, word)


@SETTINGS
@given(pair=dfa_pairs())
def test_de_morgan(pair):
    a, b = pair
    assert equivalent(~(a | b), ~a & ~b)
    assert equivalent(~(a & b), ~a | ~b)


@SETTINGS
@given(pair=dfa_pairs(), c=st.data())
def test_commutative_and_associative(pair, c):
    a, b = pair
    third = c.draw(dfas(4, a.events))
    for op in ("and", "or", "xor"):
        assert equivalent(product(a, b, accept=op), product(b, a, accept=op))
        left = product(product(a, b, accept=op), third, accept=op)
        right = product(a, product(b, third, accept=op), accept=op)
        assert equivalent(left, right)
        assert equivalent(left, product(a, b, third, accept=op))


@SETTINGS
@given(pair=dfa_pairs())
def test_product_is_reachable_and_in_pair_order(pair):
    a, b = pair
    p = a & b
    # Exactly the reachable pairs (plain BFS over pairs), in lexicographic order.
    seen, queue = {(a.initial, b.initial)}, [(a.initial, b.initial)]
    for x, y in queue:
        for e in range(a.n_events):
            t = (int(a.table[x, e]), int(b.table[y, e]))
            if t not in seen:
                seen.add(t)
                queue.append(t)
    found = [(a.states.index(s[0]), b.states.index(s[1])) for s in p.states]
    assert found == sorted(seen)
    assert found[p.initial] == (a.initial, b.initial)
    # Products of one or of three DFAs keep the breadth-first numbering.
    for other in (product(a), product(a, b, a)):
        assert other.initial == 0
        assert reference_bfs_order(other) == list(range(other.n_states))


@SETTINGS
@given(d=dfas(8))
def test_explore_single_is_fifo_bfs(d):
    found = explore([d.table], [d.initial])
    assert found.codes.tolist() == reference_bfs_order(d)


def test_explore_deep_chain_mixes_scalar_and_vector_paths():
    # A chain that fans out every 50 states exercises both frontier modes.
    n = 3000
    table = np.tile(np.arange(n)[:, None], (1, 4))
    table[:-1, 0] = np.arange(1, n)
    table[::50, 1:] = np.minimum(np.arange(0, n, 50)[:, None] + np.arange(2, 5), n - 1)
    d = DFA.from_table(table, ["a", "b", "c", "d"])
    assert explore([d.table], [0]).codes.tolist() == reference_bfs_order(d)


@pytest.mark.parametrize("make", [random_chain, random_dfa])
def test_large_sparse_product_uses_hash_map(make):
    a = make(5000, 3, seed=0)  # 2.5e7 pairs: above the dense visited-array limit
    p = a & a  # only the diagonal is reachable
    order = sorted(reference_bfs_order(a))  # a product of two: in pair order
    assert p.states == tuple((a.states[q], a.states[q]) for q in order)
    assert np.array_equal(p.table, np.searchsorted(order, a.table[order]))
    assert p.states[p.initial] == (a.states[a.initial],) * 2


@SETTINGS
@given(d=dfas(5), accept=st.sampled_from(["and", "or", "xor", "diff"]))
def test_callable_acceptance_equals_named(d, accept):
    fn = {
        "and": all,
        "or": any,
        "xor": lambda bits: sum(bits) % 2 == 1,
        "diff": lambda bits: bits[0] and not any(bits[1:]),
    }[accept]
    e = ~d
    assert product(d, e, d, accept=fn) == product(d, e, d, accept=accept)


def test_missing_events_self_loop_and_compose_labels():
    r1 = DFA.from_dict(
        {"go": {"A": "done"}, "done": {}},
        initial="go",
        accepting=["done"],
        labels={"go": "fetch A"},
    )
    r2 = DFA.from_dict({"go": {"B": "done"}, "done": {}}, initial="go", accepting=["done"])
    team = compose(r1, r2)
    assert team.events == ("A", "B")
    assert team.accepts(["B", "A"]) and team.accepts(["A", "B"]) and not team.accepts(["A"])
    assert team.labels[team.initial] == ("fetch A", "go")
    assert team.states[team.initial] == ("go", "go")
    _, tables = align([r1, r2])
    assert tables[0][:, 1].tolist() == [0, 1]  # B is a self-loop in r1


def test_alphabet_mismatch_errors_name_both_alphabets():
    a = DFA.from_table([[0]], ["x"])
    b = DFA.from_table([[0]], ["y"])
    with pytest.raises(SpecError, match=r"\['x'\] vs \['y'\]"):
        product(a, b, alphabet="same")
    with pytest.raises(SpecError, match="at least one"):
        product()
    with pytest.raises(SpecError, match="must be DFAs"):
        product(a, "x")
    with pytest.raises(SpecError, match="accept must be"):
        product(a, b, accept="nand")
    assert product(a, b).n_states == 1


def test_product_of_two_random_thousand_state_dfas():
    a, b = random_dfa(200, 4, seed=1), random_dfa(200, 4, seed=2)
    p = a & b
    rng = np.random.default_rng(0)
    w = rng.integers(0, 4, size=(200, 30))
    qa, qb, qp = a.run_batch(w)[:, -1], b.run_batch(w)[:, -1], p.run_batch(w)[:, -1]
    accepted = np.array([q in p.accepting for q in qp])
    expected = a.accepting_mask()[qa] & b.accepting_mask()[qb]
    assert (accepted == expected).all()
