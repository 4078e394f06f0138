"""Products with lazy names, labels and accepting sets against an eager, plain-Python product.

:func:`teamdfa.automata.product.product` keeps the state names and labels of a product
as :class:`~teamdfa.automata.dfa.TupleNames` and its accepting set as an
:class:`~teamdfa.automata.dfa.IndexSet`, built on first use. These tests check that
such a DFA is observably the DFA a plain product with tuples and a frozenset
builds (equality both ways, hashing, JSON, spec text, pickling,
minimization), and they force the vectorized exploration (batches, duplicate
successors, the hash-map visited set) onto the small automata hypothesis draws, which
the scalar path would otherwise take.
"""

import importlib
import pickle
from contextlib import contextmanager
from unittest import mock

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from teamdfa.automata.dfa import DFA, IndexSet, TupleNames, pick
from teamdfa.automata.errors import SpecError
from teamdfa.automata.io import from_json, to_json
from teamdfa.automata.minimize import minimize
from teamdfa.automata.ops import canonical
from teamdfa.automata.random import random_chain, random_dfa
from teamdfa.automata.search import find_counterexample
from teamdfa.automata.spec import dumps_spec

from tests.strategies import dfa_pairs, dfas

# ``teamdfa.automata.product`` the attribute is the function; the module holds the knobs.
product_module = importlib.import_module("teamdfa.automata.product")
product, explore, align = product_module.product, product_module.explore, product_module.align

SETTINGS = settings(max_examples=60, deadline=None)
ACCEPT = {
    "and": all,
    "or": any,
    "xor": lambda bits: sum(bits) % 2 == 1,
    "diff": lambda bits: bits[0] and not any(bits[1:]),
}


@contextmanager
def vector_path(batch: int = 3, hashed: bool = False):
    """Run products through the numpy batches (``batch`` successors each), even tiny ones."""
    with (
        mock.patch.object(product_module, "_SCALAR_FRONTIER", 0),
        mock.patch.object(product_module, "_BATCH_SUCCESSORS", batch),
        mock.patch.object(product_module, "_DENSE_LIMIT", 0 if hashed else 1 << 24),
    ):
        yield


def eager_product(dfas_, accept="and") -> DFA:
    """The reachable product by a plain FIFO BFS over tuples, through the public constructor.

    Numbered as :func:`product` documents: a product of two DFAs in lexicographic
    order of its pairs of state indices, any other in FIFO breadth-first order.
    """
    events = tuple(dict.fromkeys(e for d in dfas_ for e in d.events))
    rows = [d.table.tolist() for d in dfas_]

    def step(q, event):
        return tuple(
            rows[j][q[j]][d.events.index(event)] if event in d.events else q[j]
            for j, d in enumerate(dfas_)
        )

    start = tuple(d.initial for d in dfas_)
    order, found = [start], {start}
    for q in order:  # grows while iterating: FIFO
        for event in events:
            target = step(q, event)
            if target not in found:
                found.add(target)
                order.append(target)
    if len(dfas_) == 2:
        order.sort()
    index = {q: i for i, q in enumerate(order)}
    table = [[index[step(q, event)] for event in events] for q in order]
    fn = ACCEPT[accept] if isinstance(accept, str) else accept
    accepting = [
        i
        for i, q in enumerate(order)
        if fn(tuple(q[j] in d.accepting for j, d in enumerate(dfas_)))
    ]
    names = [tuple(d.states[q[j]] for j, d in enumerate(dfas_)) for q in order]
    labels = [tuple(d.labels[q[j]] for j, d in enumerate(dfas_)) for q in order]
    return DFA(
        events=events,
        states=tuple(names),
        table=np.array(table, dtype=np.int32).reshape(len(order), len(events)),
        initial=index[start],
        accepting=frozenset(accepting),
        labels=tuple(labels),
    )


def _check_equal_to_eager(make, eager: DFA) -> None:
    """Every observation of a fresh ``make()`` (lazy parts not yet built) equals ``eager``'s."""
    assert make() == eager and eager == make()
    assert hash(make()) == hash(eager)
    assert to_json(make()) == to_json(eager)
    assert from_json(to_json(make())) == eager
    assert dumps_spec(make()) == dumps_spec(eager)
    assert pickle.loads(pickle.dumps(make())) == eager
    p = make()
    assert isinstance(p.states, TupleNames) and isinstance(p.accepting, IndexSet)
    assert p.states == eager.states and eager.states == p.states
    assert not (p.states != eager.states) and hash(p.states) == hash(eager.states)
    assert p.labels == eager.labels and hash(make().labels) == hash(eager.labels)
    assert (p.labels is p.states) == (eager.labels == eager.states and p.labels is p.states)
    p = make()
    assert p.accepting == eager.accepting and eager.accepting == p.accepting
    assert len(p.accepting) == len(eager.accepting)
    assert all((q in p.accepting) == (q in eager.accepting) for q in range(-1, p.n_states + 1))
    # Iteration order: that of the frozenset of the sorted indices (what an eager product
    # builds; a frozenset's order depends on how it was built, not only on its members).
    assert list(p.accepting) == list(frozenset(sorted(eager.accepting)))
    assert sorted(p.accepting) == sorted(eager.accepting)
    assert hash(make().accepting) == hash(eager.accepting)
    assert make().accepting_mask().tolist() == eager.accepting_mask().tolist()
    p = make()
    n = p.n_states
    for i in {0, n - 1, -1, -n, n // 2}:
        assert p.states[i] == eager.states[i] and p.labels[i] == eager.labels[i]
    assert make().states[1:3] == eager.states[1:3] and make().states[::-1] == eager.states[::-1]
    assert make().run_names(eager.events[:1] * 3) == eager.run_names(eager.events[:1] * 3)
    assert make().state_index(eager.states[-1]) == n - 1
    assert repr(make().states) == repr(eager.states)
    assert minimize(make()) == minimize(eager)
    assert minimize(make(), by="labels") == minimize(eager, by="labels")
    assert canonical(make()) == canonical(eager)
    assert make().replace(labels=None) == eager.replace(labels=None)
    assert ~make() == ~eager


@SETTINGS
@given(
    pair=dfa_pairs(same_alphabet=False, names="str", labels=True),
    accept=st.sampled_from(sorted(ACCEPT)),
    batch=st.sampled_from([1, 3, 16, 1 << 16]),
)
def test_vectorized_product_equals_eager_construction(pair, accept, batch):
    eager = eager_product(pair, accept)
    _check_equal_to_eager(lambda: product(*pair, accept=accept), eager)  # scalar path
    for hashed in (False, True):
        with vector_path(batch, hashed=hashed):
            _check_equal_to_eager(lambda: product(*pair, accept=accept), eager)


@settings(max_examples=25, deadline=None)
@given(pair=dfa_pairs(max_states=4, names="tuple"), third=st.data())
def test_three_way_products_through_the_hash_map(pair, third):
    c = third.draw(dfas(3, pair[0].events))
    eager = eager_product([*pair, c], "xor")
    for hashed in (False, True):
        with vector_path(batch=5, hashed=hashed):
            _check_equal_to_eager(lambda: product(*pair, c, accept="xor"), eager)


@SETTINGS
@given(pair=dfa_pairs(labels=True))
def test_products_of_products_nest_lazily(pair):
    a, b = pair
    inner = a & b
    with vector_path(batch=4):
        outer = product(inner, b, accept="or")
    assert isinstance(inner.states, TupleNames)  # the outer product's columns are lazy too
    eager_inner = eager_product([a, b])
    assert inner == eager_inner
    assert outer == eager_product([eager_inner, b], "or")
    assert product(a, b) == product(a, b)  # fast path: same columns, same index arrays
    assert (a & b).states == (a & b).states


@SETTINGS
@given(d=dfas(6), batch=st.sampled_from([1, 2, 8]))
def test_explore_batches_match_the_scalar_search(d, batch):
    e = ~d
    _, tables = align([d, e, d])
    expected = explore(tables, [d.initial, e.initial, 0])
    with vector_path(batch):
        for parents in (True, False):
            found = explore(tables, [d.initial, e.initial, 0], parents=parents)
            assert found.codes.tolist() == expected.codes.tolist()
            assert found.table.tolist() == expected.table.tolist()
            decoded = product_module._decode(found.codes, found.strides, [d.n_states] * 3)
            assert [s.tolist() for s in found.states] == [s.tolist() for s in decoded]
            if parents:
                assert [found.word(i) for i in range(len(found.codes))] == [
                    expected.word(i) for i in range(len(expected.codes))
                ]
            else:
                assert found.parent is None
                with pytest.raises(SpecError, match="parents"):
                    found.word(0)


@SETTINGS
@given(pair=dfa_pairs(max_states=6, same_alphabet=False))
def test_counterexamples_over_the_vector_path(pair):
    a, b = pair
    expected = find_counterexample(a, b)
    with vector_path(batch=2):
        assert find_counterexample(a, b) == expected


def test_product_of_two_thousand_state_dfas_equals_eager_tuples():
    a, b = random_dfa(300, 5, seed=3), random_chain(200, 5, seed=4)
    p = product(a, b, accept="diff")
    assert p.n_states > 20_000  # several batches, duplicates within batches
    eager_names = tuple(zip(p.states._index[0].tolist(), p.states._index[1].tolist(), strict=True))
    assert p.states == eager_names
    assert list(eager_names) == sorted(eager_names)  # the states are indices: pair order
    assert eager_names[p.initial] == (a.initial, b.initial)
    fresh = product(a, b, accept="diff")
    assert fresh == DFA(
        events=p.events,
        states=eager_names,
        table=p.table.copy(),
        initial=p.initial,
        accepting=frozenset(np.flatnonzero(p.accepting_mask()).tolist()),
    )
    # the same numbering through the numpy batches and through the sorted exploration
    for hashed in (False, True):
        with vector_path(batch=1 << 16, hashed=hashed):
            assert product(a, b, accept="diff") == fresh


# ------------------------------------------------------------- the lazy containers
def test_tuple_names_behave_like_the_tuple():
    columns = (("a", "b", "c"), (0, 1))
    names = TupleNames(columns, (np.array([2, 0, 1]), np.array([1, 1, 0])), distinct=True)
    plain = (("c", 1), ("a", 1), ("b", 0))
    assert names == plain and plain == names and names != plain[:2] and names != list(plain)
    assert names[np.int64(1)] == ("a", 1) and names[-1] == ("b", 0) and names[:2] == plain[:2]
    with pytest.raises(IndexError):
        names[3]
    with pytest.raises(TypeError):
        names["x"]
    assert len(names) == 3 and ("a", 1) in names and ("a", 0) not in names
    assert names.index(("b", 0)) == 2 and names.count(("c", 1)) == 1
    assert list(reversed(names)) == list(reversed(plain))
    tail = (("z", 9),)
    assert names + tail == plain + tail and tail + names == tail + plain
    assert names * 2 == plain * 2 and 2 * names == plain * 2
    assert names < (("d", 0),) and names > (("a", 0),) and names <= plain and names >= plain
    assert pick(names, [2, 0]) == (plain[2], plain[0]) and isinstance(pick(names, [1]), TupleNames)
    assert pickle.loads(pickle.dumps(names)) == plain and repr(names) == repr(plain)
    assert {names: 1}[plain] == 1  # equal hash, equal key
    index = np.array([0, 1])
    mine = TupleNames((("x", "y"),), (index,))
    index[0] = 1  # the caller's array is copied, not aliased
    assert mine == (("x",), ("y",))
    with pytest.raises(ValueError):
        TupleNames((("x",),), (np.array([0]), np.array([0])))


def test_dfa_validates_lazy_parts_it_cannot_trust():
    repeated = TupleNames((("a", "b"),), (np.array([0, 0]),))  # not known to be distinct
    with pytest.raises(SpecError, match="duplicate state name"):
        DFA(events=("e",), states=repeated, table=[[0], [1]])
    ok = DFA(
        events=("e",), states=repeated.take([0]), table=[[0]], accepting=IndexSet(np.ones(1, bool))
    )
    assert ok == DFA.from_table([[0]], ["e"], states=[("a",)], accepting=[0])
    with pytest.raises(SpecError, match="accepting mask"):
        DFA(events=("e",), states=("s",), table=[[0]], accepting=IndexSet(np.ones(2, bool)))


def test_index_set_behaves_like_the_frozenset():
    mask = np.zeros(8, bool)
    mask[[1, 4, 5]] = True
    lazy, plain = IndexSet(mask), frozenset({1, 4, 5})
    mask[0] = True  # copied: the set does not change with the caller's array
    assert lazy == plain and plain == lazy and lazy != {1} and lazy != [1, 4, 5]
    assert lazy == IndexSet(np.array([False, True, False, False, True, True]))
    assert hash(lazy) == hash(plain) and repr(lazy) == repr(plain) and len(lazy) == 3
    for value in (1, np.int64(4), True, 1.0, -1, 0, 8, 100, "1", None):
        assert (value in lazy) == (value in plain), value
    assert lazy & {1, 2} == plain & {1, 2} and {1, 2} & lazy == {1, 2} & plain
    assert type({1, 2} & lazy) is type({1, 2} & plain)  # set & frozenset is a set
    assert lazy | {9} == plain | {9} and {9} | lazy == {9} | plain
    assert lazy - {4} == plain - {4} and {4, 7} - lazy == {4, 7} - plain
    assert lazy ^ {4, 7} == plain ^ {4, 7} and {4, 7} ^ lazy == {4, 7} ^ plain
    assert lazy <= plain and lazy >= plain and not lazy < plain and {1} < lazy and lazy > {1}
    assert lazy.issubset(range(6)) and lazy.issuperset([1]) and lazy.isdisjoint([0, 2])
    assert lazy.union([0]) == {0, 1, 4, 5} and lazy.intersection([4]) == {4}
    assert lazy.difference([4]) == {1, 5} and lazy.symmetric_difference([1]) == {4, 5}
    assert lazy.copy() == plain and sorted(lazy) == [1, 4, 5] and list(lazy) == list(plain)
    assert pickle.loads(pickle.dumps(lazy)) == plain
    with pytest.raises(TypeError):
        lazy & [1]
    with pytest.raises(ValueError):
        IndexSet(np.array([1, 0]))


# ----------------------------------------------------------------- the benchmark row
def test_benchmark_reports_the_product_target(capsys):
    from tests.benchmarks import load_bench

    bench = load_bench("automata")
    assert [c.title for c in bench.plan(False, ("product",))] == [
        "product random 200 x 200",
        "product random 1,000 x 1,000",
    ]
    target = bench.Case("product", "random", 1_000)
    assert target.target == 0.050 and bench.Case("product", "random", 200).target is None
    rows = [
        bench.Row(target, 0.040, 1, {"automata-lib": "timeout > 60s"}),
        bench.Row(bench.Case("minimize", "random", 1_000), 0.001, 1, {"automata-lib": 0.05}),
    ]
    bench.print_table(rows, ("automata-lib",))
    out = capsys.readouterr().out
    assert "50.0 ms: 0.80 of it, met" in out and "50.0x" in out
    assert bench.target_cell(bench.Row(target, 0.060, 1)) == "50.0 ms: 1.20 of it, missed"
