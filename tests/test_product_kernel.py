"""The compiled product search (numba) against the numpy path it stands in for.

:mod:`teamdfa.automata._kernels` expands a large search's queue in a compiled loop
once numba is installed. These tests hand every search to it from the first state
(the thresholds patched to 0) and check that it finds exactly what the numpy path
finds with ``TEAMDFA_NO_NUMBA=1``: numbering, tables, parents, component states,
names, labels and accepting sets, on random pairs over aligned alphabets (events
missing from one operand), with the storage grown mid-search, and with a stop
predicate; and that the kernels behind products of two DFAs (numbered in pair
order) build what numpy builds. Skipped without numba.
"""

import importlib
from contextlib import ExitStack, contextmanager
from unittest import mock

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from teamdfa.automata import _kernels
from teamdfa.automata.ops import canonical
from teamdfa.automata.random import random_dfa
from teamdfa.automata.search import find_counterexample

from tests.strategies import dfa_pairs, dfas

pytest.importorskip("numba")

product_module = importlib.import_module("teamdfa.automata.product")
product, explore, align = product_module.product, product_module.explore, product_module.align

SETTINGS = settings(max_examples=60, deadline=None)
EVENTS = ("a", "b", "c", "d", "e")


@pytest.fixture(autouse=True)
def _kernel_allowed(monkeypatch):
    monkeypatch.delenv("TEAMDFA_NO_NUMBA", raising=False)
    if _kernels.load() is None:
        pytest.skip("numba is installed but its kernel did not load")


@contextmanager
def compiled_path(preallocate: int | None = None):
    """Hand every search to the compiled kernel from its first state (optionally tiny storage)."""
    with ExitStack() as stack:
        stack.enter_context(mock.patch.object(product_module, "_COMPILED_AFTER", 0))
        stack.enter_context(mock.patch.object(product_module, "_COMPILED_LOAD", 0))
        if preallocate is not None:
            stack.enter_context(
                mock.patch.object(product_module, "_PREALLOCATE_BYTES", preallocate)
            )
        yield


@contextmanager
def numpy_path():
    with mock.patch.dict("os.environ", {"TEAMDFA_NO_NUMBA": "1"}):
        yield


def assert_same_exploration(fast, slow) -> None:
    assert fast.compiled and not slow.compiled
    assert fast.hit == slow.hit
    for name in ("codes", "table", "parent", "parent_event"):
        a, b = getattr(fast, name), getattr(slow, name)
        assert (a is None) == (b is None), name
        if a is not None:
            assert a.dtype == b.dtype and np.array_equal(a, b), name
    assert len(fast.states) == len(slow.states)
    for a, b in zip(fast.states, slow.states, strict=True):
        assert a.dtype == b.dtype and np.array_equal(a, b)


def assert_same_dfa(fast, slow) -> None:
    assert fast.events == slow.events and fast.initial == slow.initial
    assert fast.table.dtype == slow.table.dtype and np.array_equal(fast.table, slow.table)
    assert fast.states == slow.states and fast.labels == slow.labels
    assert fast.accepting == slow.accepting
    assert fast == slow


def both_paths(fn, **kwargs):
    with compiled_path(**kwargs):
        fast = fn()
    with numpy_path():
        slow = fn()
    return fast, slow


@SETTINGS
@given(
    pair=dfa_pairs(max_states=6, same_alphabet=False, names="str", labels=True),
    accept=st.sampled_from(["and", "or", "xor", "diff", lambda bits: not bits[0] or bits[1]]),
)
def test_products_match_the_numpy_path(pair, accept):
    fast, slow = both_paths(lambda: product(*pair, accept=accept))
    assert_same_dfa(fast, slow)
    _, tables = align(pair)
    for build_table in (True, False):
        for parents in (True, False):
            fast, slow = both_paths(
                lambda bt=build_table, p=parents: explore(
                    tables, [d.initial for d in pair], build_table=bt, parents=p
                )
            )
            assert_same_exploration(fast, slow)


@settings(max_examples=25, deadline=None)
@given(
    sizes=st.tuples(st.integers(1, 90), st.integers(1, 90)),
    alphabets=st.tuples(
        st.lists(st.sampled_from(EVENTS), min_size=1, max_size=4, unique=True),
        st.lists(st.sampled_from(EVENTS), min_size=1, max_size=4, unique=True),
    ),
    seed=st.integers(0, 2**16),
)
def test_large_products_grow_the_storage_mid_search(sizes, alphabets, seed):
    # Products of up to 8,100 states found with room for 1,024 at first: the kernel
    # returns to grow the arrays and resumes where it stood.
    a = random_dfa(sizes[0], alphabets[0], seed=seed)
    b = random_dfa(sizes[1], alphabets[1], seed=seed + 1)
    fast, slow = both_paths(lambda: product(a, b, accept="xor"), preallocate=1)
    assert_same_dfa(fast, slow)
    _, tables = align([a, b])
    fast, slow = both_paths(lambda: explore(tables, [a.initial, b.initial]), preallocate=1)
    assert_same_exploration(fast, slow)


@SETTINGS
@given(d=dfas(8))
def test_single_component_searches_match(d):
    fast, slow = both_paths(lambda: explore([d.table], [d.initial]))
    assert_same_exploration(fast, slow)
    fast, slow = both_paths(lambda: canonical(d))
    assert_same_dfa(fast, slow)


@SETTINGS
@given(pair=dfa_pairs(max_states=6, same_alphabet=False), data=st.data())
def test_stop_predicates_find_the_same_state(pair, data):
    a, b = pair
    for x, y in ((a, b), (b, a)):
        fast, slow = both_paths(lambda x=x, y=y: find_counterexample(x, y))
        assert fast == slow
    _, tables = align(pair)
    target = data.draw(st.tuples(st.integers(0, a.n_states - 1), st.integers(0, b.n_states - 1)))

    def stop(states):
        return (states[0] == target[0]) & (states[1] == target[1])

    fast, slow = both_paths(lambda: explore(tables, [a.initial, b.initial], stop=stop))
    assert fast.compiled or fast.hit == 0  # a hit on the initial state: nothing to expand
    assert fast.hit == slow.hit
    if fast.hit >= 0:
        assert fast.word(fast.hit) == slow.word(slow.hit)
    # Up to the hit, everything found agrees (the numpy path may find more after it).
    n = min(fast.codes.size, slow.codes.size)
    assert np.array_equal(fast.codes[:n], slow.codes[:n])


@settings(max_examples=25, deadline=None)
@given(
    sizes=st.tuples(st.integers(1, 200), st.integers(1, 200)),
    events=st.integers(1, 5),
    initials=st.tuples(st.integers(0, 199), st.integers(0, 199)),
    seed=st.integers(0, 2**16),
)
def test_pair_kernels_match_the_numpy_path(sizes, events, initials, seed):
    # Rows of up to four 64-bit words, partial last words, any initial pair.
    a = random_dfa(sizes[0], events, seed=seed)
    b = random_dfa(sizes[1], events, seed=seed + 1)
    a = a.replace(initial=initials[0] % a.n_states)
    b = b.replace(initial=initials[1] % b.n_states)
    calls = []
    reach, number = _kernels.load_pairs()

    def spy(name, kernel):
        def call(*args):
            calls.append(name)
            return kernel(*args)

        return call

    with mock.patch.object(_kernels, "_pair_kernels", (spy("reach", reach), spy("number", number))):
        fast, slow = both_paths(lambda: product(a, b, accept="or"))
    assert calls == ["reach", "number"]  # the compiled path ran, once
    assert_same_dfa(fast, slow)
    assert slow.states[slow.initial] == (a.initial, b.initial)


def test_large_seeded_product_uses_the_kernel_by_default():
    a, b = random_dfa(300, 8, seed=1), random_dfa(300, 8, seed=2)
    _, tables = align([a, b])
    found = explore(tables, [a.initial, b.initial], parents=False)
    assert found.compiled  # 300 x 300: past the default hand-over once numba is loaded
    with numpy_path():
        assert_same_exploration(found, explore(tables, [a.initial, b.initial], parents=False))
    _, tables = align([random_dfa(20, 2, seed=3)] * 2)
    assert not explore(tables, [0, 0]).compiled  # 400 possible states: never handed over


def test_three_components_and_hashed_sets_stay_with_numpy():
    d = random_dfa(40, 3, seed=4)
    with compiled_path():
        assert not explore([d.table] * 3, [0, 0, 0]).compiled
        with mock.patch.object(product_module, "_DENSE_LIMIT", 0):
            assert not explore([d.table] * 2, [0, 0]).compiled


def test_a_kernel_that_fails_to_compile_falls_back_to_numpy(monkeypatch):
    def broken():
        raise ValueError("no compiler today")

    monkeypatch.setattr(_kernels, "_kernel", None)
    monkeypatch.setattr(_kernels, "_compile", broken)
    a, b = random_dfa(30, 2, seed=5), random_dfa(30, 2, seed=6)
    with compiled_path(), pytest.warns(RuntimeWarning, match="no compiler today"):
        fallback = product(a, b)
    assert _kernels.load() is None and not _kernels.loaded()  # remembered: no retry
    monkeypatch.undo()
    with numpy_path():
        assert_same_dfa(fallback, product(a, b))


def test_the_environment_switch_turns_the_kernel_off(monkeypatch):
    monkeypatch.setenv("TEAMDFA_NO_NUMBA", "1")
    assert _kernels.disabled() and not _kernels.loaded() and _kernels.load() is None
    d = random_dfa(40, 3, seed=7)
    with compiled_path():
        assert not explore([d.table, d.table], [0, 1]).compiled
    monkeypatch.setenv("TEAMDFA_NO_NUMBA", "0")
    assert not _kernels.disabled()


def test_numba_is_loaded_after_enough_numpy_work(monkeypatch):
    # Before the kernel is loaded, products run with numpy until the states they
    # found add up to _COMPILED_LOAD; the one that crosses it loads the kernel.
    a, b = random_dfa(30, 3, seed=8), random_dfa(30, 3, seed=9)
    _, tables = align([a, b])
    with numpy_path():
        expected = explore(tables, [0, 0])  # a disabled kernel counts no work
    n = expected.codes.size
    assert n > 200
    monkeypatch.setattr(_kernels, "_kernel", None)
    monkeypatch.setattr(product_module, "_numpy_work", 0)
    monkeypatch.setattr(product_module, "_COMPILED_AFTER", 100)
    monkeypatch.setattr(product_module, "_COMPILED_LOAD", 3 * n + 100)
    d = random_dfa(2000, 3, seed=10)
    assert not explore([d.table], [0]).compiled  # one component never loads numba
    assert product_module._numpy_work == 0
    found = [explore(tables, [0, 0]) for _ in range(4)]
    assert [f.compiled for f in found] == [False, False, False, True]
    assert _kernels.loaded() and product_module._numpy_work == 3 * n
    assert_same_exploration(found[-1], expected)
    for f in found[:3]:
        assert np.array_equal(f.codes, expected.codes) and np.array_equal(f.table, expected.table)
    assert explore([d.table], [0]).compiled  # once loaded, single components use it too
