"""Reachable products of DFAs: the one helper behind ``&``, ``|``, ``^``, ``-`` and ``compose``.

Algorithm: breadth-first exploration of the synchronous product from the tuple of
initial states. A product state ``(q_1, ..., q_k)`` is encoded as one mixed-radix
integer code ``sum(q_i * stride_i)``. The FIFO queue is expanded in batches of a
few thousand states: a batch's successor codes are computed for all events at
once with numpy (one gather per component, from the component states every found
state keeps), looked up in a visited map (a dense array when the code space is
small, else an open-addressing hash table probed in numpy) straight into the
product table, and the new ones are numbered in order of first appearance.
Queues of a few states (long chains) are handled by a scalar loop, so deep
products do not pay numpy's per-call overhead once per layer. The numbering is
exactly the one of a FIFO breadth-first search that tries events in alphabet
order, so product state ``i`` is the ``i``-th state in shortlex order of its
least access word: the same exploration gives :mod:`.search` its shortest,
lexicographically least counterexamples and :func:`.ops.canonical` its numbering.

:func:`product` of two DFAs (the common case: ``&``, ``|``, ``^``, ``-``) numbers
its states differently: in code order, i.e. in lexicographic order of the pairs
of component states (:func:`_pairs_in_code_order`). That numbering needs no
breadth-first order, so the compiled kernels can find the reachable pairs and
fill the table one first-component row at a time: the successors of the states
``(p, q)`` on an event ``e`` all lie in the row ``first[p, e]``, whose few
visited and id entries stay in cache, where a breadth-first loop reads a map
over all ``n_first * n_second`` codes at random (memory-bound). Without numba,
numpy marks the reachable codes level by level and numbers them the same way.

With numba installed (the ``fast`` extra), a search of one or two components
over a dense visited array that has found :data:`_COMPILED_AFTER` states hands
its queue to a compiled loop (:mod:`._kernels`) that expands the states one by
one, in the same order: the numbering, table and parents are the numpy path's,
which remains the fallback (``TEAMDFA_NO_NUMBA=1`` forces it) and the only path
for more components and for hashed visited sets. numba is loaded (about a second,
once) only after the process has done about a second of such work with numpy
(:data:`_COMPILED_LOAD`), or by :func:`._kernels.load`.

The product's state names and labels (tuples of the components') and its
accepting set are lazy (:class:`~.dfa.TupleNames`, :class:`~.dfa.IndexSet`):
equal to, hashing and printing like the tuples and the frozenset, and built on
first use, since a million small tuples cost more than the exploration.

Alphabets are aligned by name: the product's events are the union of the
operands' events in order of first appearance, and an event missing from an
operand leaves that operand where it is (a self-loop), which is the semantics
of parallel composition of sub-task automata.

Examples:
    >>> from teamdfa.automata.dfa import DFA
    >>> blue = DFA.from_dict({0: {"Blue": 1}, 1: {}}, initial=0, accepting=[1])
    >>> red = DFA.from_dict({0: {"Red": 1}, 1: {}}, initial=0, accepting=[1])
    >>> both = product(blue, red, accept="and")
    >>> both.events, both.n_states
    (('Blue', 'Red'), 4)
    >>> both.accepts(["Red", "Blue"]), both.accepts(["Red"])
    (True, False)
    >>> both.states[both.initial]
    (0, 0)
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from . import _kernels
from .dfa import DFA, IndexSet, TupleNames
from .errors import SpecError

__all__ = ["Accept", "Exploration", "align", "compose", "explore", "product"]

Accept = Literal["and", "or", "xor", "diff"] | Callable[[tuple[bool, ...]], bool]

#: Code spaces up to this size use a dense ``int32`` visited array (64 MiB at most).
_DENSE_LIMIT = 1 << 24
#: A frontier with at most this many ``state x event`` successors is run by the scalar loop.
_SCALAR_FRONTIER = 256
#: Stop predicates are evaluated on batches of at least this many scalar-found states.
_STOP_BATCH = 4096
#: The vectorized search expands batches of about this many ``state x event`` successors.
_BATCH_SUCCESSORS = 1 << 16
#: A dense search allocates its product table for at most this many bytes up front.
_PREALLOCATE_BYTES = 1 << 28
#: A dense search of one or two components hands its queue to the compiled kernel
#: (:mod:`._kernels`, with numba installed) once it has found this many states.
_COMPILED_AFTER = 1 << 12
#: numba is loaded once this process's two-component searches have found this many
#: states with numpy (about a second of numpy work): importing it and loading the
#: cached kernel cost about a second once (compiling it, the first time, about
#: two) and the kernel saves about a third, so a process that explores less never
#: pays for it and one that explores more pays at most about twice the best choice.
_COMPILED_LOAD = 1 << 23
#: States found with numpy so far by searches the kernel could have taken (see above).
_numpy_work = 0
_NEVER = 1 << 62
_NO_STATES = np.empty(0, dtype=np.int32)


def product(
    *dfas: DFA,
    accept: Accept = "and",
    alphabet: Literal["union", "same"] = "union",
) -> DFA:
    """The reachable part of the synchronous product of ``dfas``.

    Args:
        dfas: one or more DFAs.
        accept: ``"and"`` (intersection), ``"or"`` (union), ``"xor"`` (odd number
            of operands accept), ``"diff"`` (the first accepts and no other does) or
            a callable from the tuple of the operands' acceptance to a bool.
        alphabet: ``"union"`` aligns alphabets by name (a missing event self-loops);
            ``"same"`` requires equal event sets and raises :class:`SpecError`
            naming both alphabets otherwise.

    Returns:
        A DFA whose states are the reachable tuples of component states, named
        and labelled by the tuples of the components' names and labels. The
        states of a product of two DFAs are numbered in lexicographic order of
        their pairs of component states (so the initial pair is in general not
        state 0); those of other products in breadth-first order from the tuple
        of initial states (events in alphabet order).

    Examples:
        >>> from teamdfa.automata.dfa import DFA
        >>> a = DFA.from_table([[1, 0], [1, 1]], ["x", "y"], accepting=[1])
        >>> b = DFA.from_table([[0, 1], [1, 0]], ["x", "y"], accepting=[0])
        >>> p = product(a, b, accept="diff")
        >>> p.accepts(["x", "y"]), p.accepts(["x"])
        (True, False)
        >>> product(a, b, accept=lambda bits: bits[0] and not bits[1]) == p
        True
    """
    if not dfas:
        raise SpecError("product needs at least one DFA")
    for d in dfas:
        if not isinstance(d, DFA):
            raise SpecError(f"product operands must be DFAs, got {type(d).__name__}", item=d)
    events, tables = align(dfas, alphabet=alphabet)
    accept_fn = _acceptance(accept, len(dfas))
    initials = [d.initial for d in dfas]
    sizes = [d.n_states for d in dfas]
    if len(dfas) == 2:
        # The acceptance of a pair, at 2 * a_first + a_second: found with the pairs.
        truth = accept_fn([np.array([False, False, True, True]), np.array([False, True] * 2)])
        table, components, initial, accepting_mask = _pairs_in_code_order(
            tables, initials, [d.accepting_mask() for d in dfas], np.asarray(truth, dtype=bool)
        )
    else:
        result = explore(tables, initials, parents=False)
        table, components, initial = result.table, result.components(sizes), 0
        masks = [np.take(d.accepting_mask(), c) for d, c in zip(dfas, components, strict=True)]
        accepting_mask = np.array(accept_fn(masks), dtype=bool)
    accepting_mask.setflags(write=False)
    # Names, labels and the accepting frozenset are built on first use: a million
    # tuples cost more than the exploration. Product states are distinct tuples
    # of component states.
    names = TupleNames._owned([d.states for d in dfas], components, distinct=True)
    if all(d.labels is d.states for d in dfas):
        labels = names
    else:
        labels = TupleNames._owned([d.labels for d in dfas], components, distinct=False)
    return DFA._unchecked(
        events=events,
        states=names,
        table=table,
        initial=initial,
        accepting=IndexSet(accepting_mask),
        labels=labels,
    )


def compose(*dfas: DFA) -> DFA:
    """Parallel composition of sub-task automata: :func:`product` with ``accept="and"``.

    Each component moves on its own events and stays put on the others; the
    composite state (and label) is the tuple of the components' states (labels).

    Examples:
        >>> from teamdfa.automata.dfa import DFA
        >>> r1 = DFA.from_dict({"go": {"A": "done"}, "done": {}}, initial="go", accepting=["done"])
        >>> r2 = DFA.from_dict({"go": {"B": "done"}, "done": {}}, initial="go", accepting=["done"])
        >>> team = compose(r1, r2)
        >>> team.run_labels(["B", "A"])
        (('go', 'go'), ('go', 'done'), ('done', 'done'))
    """
    return product(*dfas, accept="and")


# --------------------------------------------------------------------- alignment
def align(
    dfas: Sequence[DFA], *, alphabet: Literal["union", "same"] = "union"
) -> tuple[tuple[str, ...], list[np.ndarray]]:
    """The union alphabet (first-appearance order) and each DFA's table over it.

    An event missing from a DFA becomes a self-loop column in its table.

    Returns:
        ``(events, tables)``: ``tables[i]`` is ``(dfas[i].n_states, len(events))``.
    """
    if alphabet not in ("union", "same"):
        raise SpecError(f"alphabet must be 'union' or 'same', got {alphabet!r}")
    order: dict[str, None] = {}
    for d in dfas:
        order.update(dict.fromkeys(d.events))
    events = tuple(order)
    if alphabet == "same":
        for d in dfas[1:]:
            if set(d.events) != set(dfas[0].events):
                raise SpecError(
                    f"alphabets differ: {list(dfas[0].events)} vs {list(d.events)}",
                    item=(dfas[0].events, d.events),
                )
    tables = []
    for d in dfas:
        if d.events == events:
            tables.append(d.table)
            continue
        table = np.empty((d.n_states, len(events)), dtype=d.table.dtype)
        lookup = d._event_lookup()
        identity = np.arange(d.n_states, dtype=d.table.dtype)
        for j, event in enumerate(events):
            column = lookup.get(event)
            table[:, j] = identity if column is None else d.table[:, column]
        tables.append(table)
    return events, tables


def _pairs_in_code_order(
    tables: Sequence[np.ndarray],
    initials: Sequence[int],
    masks: Sequence[np.ndarray],
    truth: np.ndarray,
) -> tuple[np.ndarray, list[np.ndarray], int, np.ndarray]:
    """The reachable part of a product of two DFAs, its states in code order.

    State ``i`` is the ``i``-th reachable pair ``(p, q)`` in lexicographic order
    (ascending code ``p * n_second + q``), so the initial pair is in general not
    state 0. Over a dense code space the compiled kernels
    (:func:`._kernels._reach_pairs`, :func:`._kernels._number_pairs`) expand one
    first-component row at a time; without them numpy marks the reachable codes
    level by level (:func:`_reachable_codes`) and numbers them the same way. A
    hashed code space takes the breadth-first :func:`explore` and sorts.

    Args:
        tables: the two aligned ``(n_i, n_events)`` tables.
        initials: the two initial states.
        masks: the two boolean acceptance masks.
        truth: ``(4,)`` bool: whether a pair accepts, at ``2 * a_first + a_second``.

    Returns:
        ``(table, [first_states, second_states], initial, accepting)``: the
        ``(n, n_events)`` ``int32`` product table, the read-only ``int32``
        component states of every product state, the number of the initial pair,
        and the ``(n,)`` boolean acceptance of every product state.
    """
    global _numpy_work
    n_first, n_second = (int(t.shape[0]) for t in tables)
    n_events = int(tables[0].shape[1])
    universe = n_first * n_second
    if universe > _DENSE_LIMIT:
        table, states, initial = _sorted_exploration(explore(tables, initials, parents=False))
        return table, states, initial, _pair_acceptance(masks, truth, states)
    initial_code = int(initials[0]) * n_second + int(initials[1])
    ids = np.empty(universe, dtype=np.int32)  # the number of every reachable code
    kernels = _pair_kernels()
    if kernels is not None:
        reach, number = kernels
        first, second = (_read_only_flat(t) for t in tables)
        visited = np.zeros(universe, dtype=np.uint8)
        count = reach(
            first,
            second,
            n_events,
            n_first,
            n_second,
            int(initials[0]),
            int(initials[1]),
            visited,
            np.zeros(n_first * ((n_second + 63) // 64), dtype=np.uint64),
            np.zeros(n_first, dtype=np.uint8),
            np.empty(n_first, dtype=np.int32),
        )
        states = [np.empty(count, dtype=np.int32) for _ in range(2)]
        table = np.empty((count, n_events), dtype=np.int32)
        accepting = np.empty(count, dtype=bool)
        number(
            first,
            second,
            n_events,
            n_first,
            n_second,
            visited,
            ids,
            *(_read_only_flat(m, np.uint8) for m in (*masks, truth)),
            *states,
            table.reshape(-1),
            accepting.view(np.uint8),
        )
    else:
        first = np.asarray(tables[0], dtype=np.int64) * n_second
        second = np.asarray(tables[1], dtype=np.int64)
        buffers = _Buffers(n_events)
        reachable = _reachable_codes(first, second, initial_code, buffers)
        np.cumsum(reachable, dtype=np.int32, out=ids)
        ids -= 1  # at a reachable code: the number of reachable codes before it
        codes = np.flatnonzero(reachable)
        count = codes.size
        rows = codes // n_second
        columns = codes - rows * n_second
        # Successor codes batch by batch, their ids straight into the table; the
        # states are sorted, so a batch reads few rows of ``ids``.
        table = np.empty((count, n_events), dtype=np.int32)
        for lo in range(0, count, buffers.batch):
            hi = min(count, lo + buffers.batch)
            successors = buffers.successors(first, second, rows[lo:hi], columns[lo:hi])
            np.take(ids, successors, out=table[lo:hi], mode="clip")
        states = [rows.astype(np.int32), columns.astype(np.int32)]
        accepting = _pair_acceptance(masks, truth, states)
        if not _kernels.disabled():
            _numpy_work += count  # unlocked: a lost update only delays loading numba
    for array in states:
        array.setflags(write=False)
    return table, states, int(ids[initial_code]), accepting


def _pair_acceptance(
    masks: Sequence[np.ndarray], truth: np.ndarray, states: Sequence[np.ndarray]
) -> np.ndarray:
    """Whether each pair accepts: ``truth[2 * a_first + a_second]``."""
    index = np.take(masks[0], states[0]).astype(np.intp) << 1
    index |= np.take(masks[1], states[1])
    return np.take(truth, index)


def _reachable_codes(
    first: np.ndarray, second: np.ndarray, initial: int, buffers: _Buffers
) -> np.ndarray:
    """``(n_first * n_second,)`` bool mask of the codes reachable from ``initial``.

    Args:
        first: ``(n_first, n_events)`` ``int64`` successor table times ``n_second``.
        second: ``(n_second, n_events)`` ``int64`` successor table.
        buffers: scratch for the batches.

    Breadth-first by levels in numpy, in batches; a level small enough for
    :data:`_SCALAR_FRONTIER` is expanded by a scalar loop instead (depth first,
    while the pending states stay few), so deep products do not pay numpy's
    per-call overhead once per level. Only the set matters, not the order.
    """
    n_second, n_events = second.shape
    universe = first.shape[0] * n_second
    visited = np.zeros(universe, dtype=bool)
    visited[initial] = True
    fresh = None  # the successors of a large level
    frontier = np.array([initial], dtype=np.int64)
    limit = _SCALAR_FRONTIER // max(n_events, 1) + 1
    while frontier.size:
        if frontier.size <= limit:
            frontier = _reach_scalar(first, second, visited, frontier.tolist(), limit)
            continue
        if frontier.size * n_events * 16 >= universe:
            # A large level: mark every successor, then take the marked codes not
            # yet visited with a few passes over the code space (no compaction).
            if fresh is None:
                fresh = np.zeros(universe, dtype=bool)
            for lo in range(0, frontier.size, buffers.batch):
                codes = frontier[lo : lo + buffers.batch]
                rows = codes // n_second
                successors = buffers.successors(first, second, rows, codes - rows * n_second)
                fresh[successors.reshape(-1)] = True
            np.greater(fresh, visited, out=fresh)  # marked and not visited
            frontier = np.flatnonzero(fresh)
            visited |= fresh
            fresh[:] = False
            continue
        found = []
        for lo in range(0, frontier.size, buffers.batch):
            codes = frontier[lo : lo + buffers.batch]
            rows = codes // n_second
            successors = buffers.successors(first, second, rows, codes - rows * n_second)
            successors = successors.reshape(-1)
            unseen = np.logical_not(np.take(visited, successors))
            new = np.compress(unseen, successors)
            visited[new] = True  # later batches skip them; this one may repeat them
            found.append(new)
        new = np.concatenate(found)
        new.sort()  # then drop repeats (np.unique hashes first: slower on many small levels)
        frontier = new[np.concatenate(([True], new[1:] != new[:-1]))] if new.size else new
    return visited


class _Buffers:
    """Scratch rows for the successor codes of batches of pairs, reused by every batch."""

    def __init__(self, n_events: int) -> None:
        self.batch = max(1, _BATCH_SUCCESSORS // max(n_events, 1))
        self.rows = np.empty((self.batch, n_events), dtype=np.int64)
        self.other = np.empty((self.batch, n_events), dtype=np.int64)

    def successors(self, first, second, rows: np.ndarray, columns: np.ndarray) -> np.ndarray:
        """``(m, n_events)`` codes of the successors of pairs ``(rows, columns)`` (m <= batch)."""
        m = rows.shape[0]
        out, other = self.rows[:m], self.other[:m]
        # mode="clip": the states are in range, and "raise" gathers into a temporary.
        np.take(first, rows, axis=0, out=out, mode="clip")
        np.take(second, columns, axis=0, out=other, mode="clip")
        out += other
        return out


def _reach_scalar(first, second, visited, pending: list[int], limit: int) -> np.ndarray:
    """Mark what ``pending`` reaches, depth first, until more than ``limit`` states pend."""
    n_second, n_events = second.shape
    first_view = memoryview(np.ascontiguousarray(first).reshape(-1))
    second_view = memoryview(np.ascontiguousarray(second).reshape(-1))
    seen = memoryview(visited)
    while pending and len(pending) <= limit:
        row, column = divmod(pending.pop(), n_second)
        a, b = row * n_events, column * n_events
        for e in range(n_events):
            code = first_view[a + e] + second_view[b + e]
            if not seen[code]:
                seen[code] = True
                pending.append(code)
    return np.array(pending, dtype=np.int64)


def _sorted_exploration(found: Exploration) -> tuple[np.ndarray, list[np.ndarray], int]:
    """:func:`_pairs_in_code_order`'s result from a breadth-first exploration (sorting it)."""
    order = np.argsort(found.codes, kind="stable")
    renumber = np.empty(order.size, dtype=np.int32)
    renumber[order] = np.arange(order.size, dtype=np.int32)
    table = renumber[found.table[order]]
    states = [c[order] for c in found.states]
    for array in states:
        array.setflags(write=False)
    return table, states, int(renumber[0])


def _pair_kernels():
    """The compiled code-order kernels, or None while numpy is the better choice.

    As for the breadth-first kernel (:data:`_COMPILED_LOAD`), numba is loaded once
    this process has found enough states with numpy; the choice is made before
    the search, which then runs on one path.
    """
    if _kernels.disabled() or (not _kernels.loaded() and _numpy_work < _COMPILED_LOAD):
        return None
    return _kernels.load_pairs()


def _read_only_flat(array: np.ndarray, dtype: type = np.int32) -> np.ndarray:
    flat = np.ascontiguousarray(array, dtype=dtype).reshape(-1)  # a view when possible
    flat.setflags(write=False)  # the kernels' signature: read-only tables
    return flat


# ------------------------------------------------------------------- exploration
@dataclass
class Exploration:
    """What a breadth-first product exploration found.

    Attributes:
        codes: ``(n,)`` int64 mixed-radix codes of the states found, in BFS order.
        strides: the radix of each component.
        table: ``(n, n_events)`` product successor table (rows of states that were
            expanded; complete when ``hit < 0``); ``None`` unless requested.
        parent: ``(n,)`` index of the state each was first reached from (-1:
            initial); ``None`` unless requested.
        parent_event: ``(n,)`` event index of that transition (-1: initial);
            ``None`` unless requested.
        hit: index of the first state (in BFS order) where ``stop`` held, or -1.
        states: one ``(n,)`` integer array per component (int32; for a single
            component, ``codes`` itself): the component state of every found state
            (the decoded ``codes``).
        compiled: whether the compiled kernel (:mod:`._kernels`, numba) expanded
            part of the queue; the result is the same either way.
    """

    codes: np.ndarray
    strides: tuple[int, ...]
    table: np.ndarray | None
    parent: np.ndarray | None
    parent_event: np.ndarray | None
    hit: int = -1
    states: list[np.ndarray] | None = None
    compiled: bool = False

    def components(self, sizes: Sequence[int]) -> list[np.ndarray]:
        """One ``(n,)`` state-index array per component (``sizes``: the components' sizes)."""
        if self.states is not None:
            return list(self.states)
        return _decode(self.codes, self.strides, sizes)

    def word(self, index: int) -> list[int]:
        """Event indices of the BFS (shortlex-least) word reaching state ``index``."""
        if self.parent is None or self.parent_event is None:
            raise SpecError("this exploration did not record parents (explore(parents=False))")
        out = []
        parent, parent_event = self.parent, self.parent_event
        while parent[index] >= 0:
            out.append(int(parent_event[index]))
            index = int(parent[index])
        out.reverse()
        return out


def explore(
    tables: Sequence[np.ndarray],
    initials: Sequence[int],
    *,
    stop: Callable[[list[np.ndarray]], np.ndarray] | None = None,
    build_table: bool = True,
    parents: bool = True,
) -> Exploration:
    """Breadth-first search of the product of aligned ``tables`` from ``initials``.

    Args:
        tables: one ``(n_i, n_events)`` successor table per component, all with
            the same number of columns.
        initials: the initial state index of each component.
        stop: optional vectorized predicate on the component state arrays of a
            batch of found states; the search ends once a found state satisfies it,
            and ``hit`` is the least such index (shortlex-least access word).
        build_table: whether to record the product's successor table.
        parents: whether to record each state's BFS parent and event (needed by
            :meth:`Exploration.word`).

    Returns:
        An :class:`Exploration`.

    Examples:
        >>> found = explore([np.array([[1], [0]]), np.array([[1], [2], [0]])], [0, 0])
        >>> found.table[:, 0].tolist()
        [1, 2, 3, 4, 5, 0]
        >>> [s.tolist() for s in found.states], found.word(3)
        ([[0, 1, 0, 1, 0, 1], [0, 1, 2, 0, 1, 2]], [0, 0, 0])
    """
    sizes = [int(t.shape[0]) for t in tables]
    n_events = int(tables[0].shape[1])
    strides, universe = [], 1
    for size in reversed(sizes):
        strides.append(universe)
        universe *= size
    strides.reverse()
    if universe >= 1 << 62:
        raise SpecError(f"product of {len(sizes)} DFAs with {sizes} states is too large to explore")
    search = _Search(tables, tuple(strides), sizes, n_events, universe, stop, build_table, parents)
    return search.run([int(q) for q in initials])


class _Search:
    """The state of one exploration: growable arrays plus a visited map.

    The queue is expanded first in, first out, in batches of about
    :data:`_BATCH_SUCCESSORS` successors, so that the temporaries stay in cache:
    a batch's successor codes are one gather per component (from the component
    states every found state keeps, so nothing is ever decoded twice), their ids
    one gather from the visited map, written straight into the product table.
    """

    def __init__(self, tables, strides, sizes, n_events, universe, stop, build_table, parents):
        # Successor tables pre-multiplied by their stride, so a successor code is a
        # sum of row gathers. The codes index the visited map, and numpy gathers
        # convert any index type but int64 first, so the codes are summed into
        # int64; the tables themselves are int32 when the codes fit (half the
        # memory traffic of the gathers), and one table is gathered straight as int64.
        code_dtype = np.int32 if universe < 1 << 31 and len(tables) > 1 else np.int64
        self.scaled = [
            np.ascontiguousarray(t, dtype=code_dtype) * code_dtype(s)
            if s != 1
            else np.ascontiguousarray(t, dtype=code_dtype)
            for t, s in zip(tables, strides, strict=True)
        ]
        self.flat = [
            memoryview(np.ascontiguousarray(t, dtype=code_dtype).reshape(-1)) for t in tables
        ]
        self.strides = strides
        self.sizes = sizes
        self.n_events = n_events
        self.universe = universe
        self.stop = stop
        self.build_table = build_table
        self.parents = parents
        self.batch = max(1, _BATCH_SUCCESSORS // max(n_events, 1))
        # Scratch rows for a batch's successor codes (and partial sums), reused by
        # every batch: fresh arrays of this size would be fresh pages each time.
        self.buffers: tuple[np.ndarray, ...] | None = None
        self.visited = _DenseMap(universe) if universe <= _DENSE_LIMIT else _HashMap()
        self.tables = tables
        self.compiled_after = self._compiled_after()
        self.compiled_tables: list[np.ndarray] | None = None
        self.compiled = False
        # A dense search finds at most ``universe`` states: allocate for (up to
        # 2**20 of) them at once instead of growing by copies; pages of an
        # np.empty array that are never written cost no memory.
        dense = isinstance(self.visited, _DenseMap)
        rows = max(1024, _PREALLOCATE_BYTES // (4 * max(n_events, 1)))
        capacity = min(universe, 1 << 20, rows) if dense else 1024
        self.codes = np.empty(capacity, dtype=np.int64)
        # Component states of every found state (one component: the codes themselves),
        # int32 like DFA tables: they become the index arrays of the product's names.
        self.comps = [np.empty(capacity, dtype=np.int32) for _ in sizes] if len(sizes) > 1 else []
        self.parent = np.empty(capacity if parents else 0, dtype=np.int64)
        self.parent_event = np.empty(capacity if parents else 0, dtype=np.int64)
        self.table = np.empty((capacity if build_table else 0, n_events), dtype=np.int32)
        self.count = 0
        self.scalar_ranges: list[tuple[int, int]] = []
        self.checked = 0  # states [0, checked) have been tested against ``stop``
        self.hit = -1

    # ----------------------------------------------------------------- storage
    def _components(self, lo: int, hi: int) -> list[np.ndarray]:
        """The component states of found states ``[lo, hi)``."""
        if not self.comps:
            return [self.codes[lo:hi]]
        return [c[lo:hi] for c in self.comps]

    def _reserve(self, needed: int) -> None:
        capacity = self.codes.shape[0]
        if needed <= capacity:
            return
        while capacity < needed:
            capacity *= 2
        capacity = min(capacity, self.universe)
        names = ["codes", "parent", "parent_event"] if self.parents else ["codes"]
        for name in names:
            old = getattr(self, name)
            new = np.empty(capacity, dtype=old.dtype)
            new[: self.count] = old[: self.count]
            setattr(self, name, new)
        for j, old in enumerate(self.comps):
            new = np.empty(capacity, dtype=old.dtype)
            new[: self.count] = old[: self.count]
            self.comps[j] = new
        if self.build_table:
            new = np.empty((capacity, self.n_events), dtype=np.int32)
            new[: self.table.shape[0]] = self.table[: min(self.table.shape[0], capacity)]
            self.table = new

    def _append(self, codes: np.ndarray) -> None:
        """Record newly found ``codes`` (already numbered) after the ``count`` found ones."""
        start, m = self.count, codes.shape[0]
        self.codes[start : start + m] = codes
        if self.comps:
            # code = sum(q_j * stride_j) with q_j < size_j: peel the components off
            # from the most significant one (integer division by a constant is
            # cheap; a remainder is not). Quotients go straight into the int32
            # component arrays; the rest stays int64.
            rows = slice(start, start + m)
            rest = codes
            for comp, stride in zip(self.comps[:-1], self.strides[:-1], strict=True):
                q = comp[rows]
                np.floor_divide(rest, stride, out=q)
                rest = rest - np.multiply(q, stride, dtype=np.int64)
            self.comps[-1][rows] = rest
        self.count = start + m

    def _check_stop(self, upto: int) -> bool:
        """Test states ``[checked, upto)`` against ``stop``; True once a hit is known."""
        if self.stop is None or upto <= self.checked:
            return False
        mask = np.asarray(self.stop(self._components(self.checked, upto)), dtype=bool)
        where = np.flatnonzero(mask)
        if where.size:
            self.hit = self.checked + int(where[0])
            return True
        self.checked = upto
        return False

    # ------------------------------------------------------------------ search
    def run(self, initials: list[int]) -> Exploration:
        global _numpy_work
        code = sum(q * s for q, s in zip(initials, self.strides, strict=True))
        self._reserve(1)
        if self.parents:
            self.parent[0] = -1
            self.parent_event[0] = -1
        self._append(np.array([code], dtype=np.int64))
        self.visited.set(code, 0)
        done = 0  # states [0, done) are expanded
        if not self._check_stop(1):
            while done < self.count:
                if self.count >= self.compiled_after:
                    done = self._compiled(done)
                elif (self.count - done) * self.n_events <= _SCALAR_FRONTIER:
                    done = self._scalar(done)
                else:
                    done = self._expand(done, min(self.count, done + self.batch))
                if self.hit >= 0 or self._check_stop(self.count):
                    break
        n = self.count
        if not self.compiled and self.compiled_after < _NEVER:
            _numpy_work += n  # unlocked: a lost update only delays loading numba
        table = None
        if self.build_table:
            self._fill_rows(n)
            table = self.table[:n]
        states = [c[:n] for c in self.comps] if self.comps else [self.codes[:n]]
        for array in states:
            array.setflags(write=False)
        return Exploration(
            codes=self.codes[:n],
            strides=self.strides,
            table=table,
            parent=self.parent[:n] if self.parents else None,
            parent_event=self.parent_event[:n] if self.parents else None,
            hit=self.hit,
            states=states,
            compiled=self.compiled,
        )

    def _compiled_after(self) -> int:
        """How many found states hand the queue to the compiled kernel (:data:`_NEVER`: none).

        The kernel covers a dense visited map with one or two components. Before it
        is loaded, a two-component search loads it once the process's numpy work
        reaches :data:`_COMPILED_LOAD` states (counting this search's); a single
        component (canonical form, reachability) gains less and only uses a kernel
        already loaded.
        """
        if len(self.sizes) > 2 or not isinstance(self.visited, _DenseMap) or _kernels.disabled():
            return _NEVER
        if _kernels.loaded():
            return _COMPILED_AFTER
        if len(self.sizes) == 1:
            return _NEVER
        return max(_COMPILED_AFTER, _COMPILED_LOAD - _numpy_work)

    def _compiled(self, done: int) -> int:
        """Expand the queue from ``done`` with the compiled kernel; returns the new ``done``.

        Returns when the queue is empty or, with a stop predicate, after about
        :data:`_STOP_BATCH` new states; grows the storage as needed. If the kernel
        cannot be loaded, the search stays with numpy.
        """
        kernel = _kernels.load()
        if kernel is None:
            self.compiled_after = _NEVER
            return done
        self.compiled = True
        if self.compiled_tables is None:
            self.compiled_tables = []
            for t in self.tables:
                flat = np.ascontiguousarray(t, dtype=np.int32).reshape(-1)  # a view: no copy
                flat.setflags(write=False)  # the kernel's signature: read-only tables
                self.compiled_tables.append(flat)
        single = len(self.sizes) == 1
        first = self.compiled_tables[0]
        second = first if single else self.compiled_tables[1]
        stride = 1 if single else self.strides[0]
        until = self.count + _STOP_BATCH if self.stop is not None else _NEVER
        while True:
            # One component: its states are the codes; the component arrays are unused.
            first_states, second_states = (_NO_STATES, _NO_STATES) if single else self.comps
            done, self.count = kernel(
                first,
                second,
                self.n_events,
                stride,
                self.visited.values,
                self.codes,
                first_states,
                second_states,
                self.parent,
                self.parent_event,
                self.table.reshape(-1),
                done,
                self.count,
                until,
                single,
                self.build_table,
                self.parents,
            )
            if done >= self.count or self.count >= until:
                return done
            self._reserve(min(self.count + self.n_events, self.universe))

    def _expand(self, lo: int, hi: int) -> int:
        """Expand states ``[lo, hi)`` with numpy; returns ``hi``."""
        n_events = self.n_events
        # At most one new state per successor: no reallocation within the batch.
        self._reserve(min(self.count + (hi - lo) * n_events, self.universe))
        flat = self._successor_codes(self._components(lo, hi), scratch=True).reshape(-1)
        visited = self.visited
        if self.build_table and isinstance(visited, _DenseMap):
            ids = self.table[lo:hi].reshape(-1)  # the ids go straight into the table
            visited.lookup_into(flat, ids)
        else:
            ids = visited.lookup(flat)
        new_positions = np.flatnonzero(ids < 0)
        if new_positions.size:
            new_codes = flat[new_positions]
            start = self.count
            # Number new codes by first appearance without sorting: give the j-th
            # new successor the provisional number start + j and write them in
            # reverse, so each code keeps the number of its first occurrence; an
            # occurrence that reads its own number back is the first one.
            provisional = np.arange(start, start + new_codes.size, dtype=visited.dtype)
            visited.assign(new_codes[::-1], provisional[::-1])
            seen = visited.lookup(new_codes)
            first = seen == provisional
            found_positions = new_positions
            if first.all():  # no code found twice (the common case): numbers are final
                found_codes = new_codes
                ids[new_positions] = provisional
            else:
                found_codes = new_codes[first]
                if self.parents:
                    found_positions = new_positions[first]
                # Renumber the first occurrences consecutively; every occurrence
                # then reads its code's final number back.
                visited.assign(
                    found_codes, np.arange(start, start + found_codes.size, dtype=visited.dtype)
                )
                ids[new_positions] = visited.lookup(new_codes)
            m = found_codes.size
            if self.parents:
                rows = found_positions // n_events
                self.parent[start : start + m] = rows + lo
                self.parent_event[start : start + m] = found_positions - rows * n_events
            self._append(found_codes)
        if self.build_table and not isinstance(visited, _DenseMap):
            self.table[lo:hi] = ids.reshape(hi - lo, n_events)
        return hi

    def _scalar(self, lo: int) -> int:
        """Expand states one by one while the queue stays short; returns the new ``done``.

        Only discovery happens here; the table rows of these states are filled in
        by one vectorized pass at the end (:meth:`_fill_rows`).
        """
        n_events = self.n_events
        flat, strides, sizes = self.flat, self.strides, self.sizes
        single = flat[0] if len(flat) == 1 else None
        codes, parents, events = [], [], []
        queue = self.codes[lo : self.count].tolist()
        head = 0
        count = self.count
        index = lo
        visited_get, visited_set = self.visited.scalar()
        limit = _SCALAR_FRONTIER // max(n_events, 1) + 1
        batch = _STOP_BATCH if self.stop is not None else 1 << 62
        dense = self.visited.view if isinstance(self.visited, _DenseMap) else None
        if single is not None and dense is not None:
            # The common case (canonical form, emptiness): plain subscripts only.
            while head < len(queue) and len(queue) - head <= limit:
                base = queue[head] * n_events
                head += 1
                for e in range(n_events):
                    succ = single[base + e]
                    if dense[succ] < 0:
                        dense[succ] = count
                        count += 1
                        queue.append(succ)
                        codes.append(succ)
                        parents.append(index)
                        events.append(e)
                index += 1
                if len(codes) >= batch:
                    break
        while dense is None or single is None:
            if head >= len(queue) or len(queue) - head > limit:
                break
            code = queue[head]
            head += 1
            bases = [
                (code // stride % size) * n_events
                for stride, size in zip(strides, sizes, strict=True)
            ]
            for e in range(n_events):
                succ = 0
                for view, base, stride in zip(flat, bases, strides, strict=True):
                    succ += view[base + e] * stride
                if visited_get(succ) < 0:
                    visited_set(succ, count)
                    count += 1
                    queue.append(succ)
                    codes.append(succ)
                    parents.append(index)
                    events.append(e)
            index += 1
            if len(codes) >= batch:
                break
        start = self.count
        m = len(codes)
        self._reserve(start + m)
        if m:
            if self.parents:
                self.parent[start : start + m] = parents
                self.parent_event[start : start + m] = events
            self._append(np.array(codes, dtype=np.int64))
        if index > lo:
            self.scalar_ranges.append((lo, index))
        self._check_stop(self.count)
        return index

    def _successor_codes(self, components: list[np.ndarray], scratch: bool = False) -> np.ndarray:
        """``(m, n_events)`` int64 codes of the successors of ``m`` states, given by components.

        With ``scratch``, the codes are written into this search's batch buffers
        (valid until the next call with ``scratch``).
        """
        m, scaled = components[0].shape[0], self.scaled
        shape = (m, self.n_events)
        if scratch and m <= self.batch:
            if self.buffers is None:
                rows = (self.batch, self.n_events)
                self.buffers = (
                    np.empty(rows, np.int64),
                    np.empty(rows, scaled[0].dtype),
                    np.empty(rows, scaled[0].dtype),
                )
            succ, part, other = (buffer[:m] for buffer in self.buffers)
        else:
            succ = np.empty(shape, np.int64)
            part, other = np.empty(shape, scaled[0].dtype), np.empty(shape, scaled[0].dtype)
        # mode="clip": the component states are in range, and "raise" would
        # gather into a temporary and copy it into ``out``.
        if len(scaled) == 1:
            np.take(scaled[0], components[0], axis=0, out=succ, mode="clip")
            return succ
        np.take(scaled[0], components[0], axis=0, out=part, mode="clip")
        np.take(scaled[1], components[1], axis=0, out=other, mode="clip")
        np.add(part, other, out=succ)
        for table, states in zip(scaled[2:], components[2:], strict=True):
            np.take(table, states, axis=0, out=part, mode="clip")
            succ += part
        return succ

    def _fill_rows(self, n: int) -> None:
        """Table rows of the states the scalar loop expanded, in one vectorized pass."""
        if not self.scalar_ranges:
            return
        # The ranges are disjoint and increasing (each starts where expansion stood).
        rows = np.concatenate([np.arange(lo, min(hi, n)) for lo, hi in self.scalar_ranges])
        columns = self.comps or [self.codes]
        for chunk in range(0, rows.size, 1 << 20):
            index = rows[chunk : chunk + (1 << 20)]
            succ = self._successor_codes([c[index] for c in columns])
            ids = self.visited.lookup(succ.reshape(-1))
            self.table[index] = ids.reshape(index.size, self.n_events)


class _DenseMap:
    """Visited map over a small code space: one ``int32`` slot per code (-1: unseen)."""

    dtype = np.int32  # of the ids: product states are numbered below 2**31

    def __init__(self, universe: int) -> None:
        self.values = np.full(universe, -1, dtype=np.int32)
        self.view = memoryview(self.values)

    def lookup(self, codes: np.ndarray) -> np.ndarray:
        return np.take(self.values, codes)

    def lookup_into(self, codes: np.ndarray, out: np.ndarray) -> None:
        """``out[:] = lookup(codes)`` (``out``: contiguous ``int32``); codes are in range."""
        np.take(self.values, codes, out=out, mode="clip")  # "raise" with out= buffers

    def assign(self, codes: np.ndarray, values: np.ndarray) -> None:
        self.values[codes] = values  # repeated codes: the last value wins

    def set(self, code: int, value: int) -> None:
        self.view[code] = value

    def scalar(self):
        view = self.view
        return view.__getitem__, view.__setitem__


class _HashMap:
    """Visited map over a large code space: open addressing with linear probing, in numpy.

    Batches are probed in lock step (one vectorized pass per probe distance), so
    a lookup of ``m`` codes costs a few passes over ``m``; the load stays below 1/2.
    """

    _MULTIPLIER = 0x9E3779B97F4A7C15  # Fibonacci hashing
    dtype = np.int64  # of the ids

    def __init__(self, bits: int = 12) -> None:
        self._allocate(bits)
        self.count = 0

    def _allocate(self, bits: int) -> None:
        self.bits = bits
        self.mask = (1 << bits) - 1
        self.keys = np.full(1 << bits, -1, dtype=np.int64)
        self.values = np.full(1 << bits, -1, dtype=np.int64)
        self.key_view = memoryview(self.keys)
        self.value_view = memoryview(self.values)

    def _slots(self, codes: np.ndarray) -> np.ndarray:
        with np.errstate(over="ignore"):
            hashed = codes.astype(np.uint64) * np.uint64(self._MULTIPLIER)
        return (hashed >> np.uint64(64 - self.bits)).astype(np.int64)

    def _slot(self, code: int) -> int:
        return ((code * self._MULTIPLIER) & 0xFFFFFFFFFFFFFFFF) >> (64 - self.bits)

    def lookup(self, codes: np.ndarray) -> np.ndarray:
        out = np.full(codes.shape[0], -1, dtype=np.int64)
        pending = np.arange(codes.shape[0])
        slots = self._slots(codes)
        wanted = codes
        while pending.size:
            keys = self.keys[slots]
            hit = keys == wanted
            out[pending[hit]] = self.values[slots[hit]]
            more = ~hit & (keys != -1)
            pending, wanted = pending[more], wanted[more]
            slots = (slots[more] + 1) & self.mask
        return out

    def assign(self, codes: np.ndarray, values: np.ndarray) -> None:
        """Insert or overwrite; among repeated codes the last value wins."""
        if (self.count + codes.shape[0]) * 2 > self.mask + 1:
            self._grow(self.count + codes.shape[0])
        slots = self._slots(codes)
        while codes.size:
            keys = self.keys[slots]
            empty = keys == -1
            self.keys[slots[empty]] = codes[empty]  # claim; equal codes claim together
            keys = self.keys[slots]
            placed = keys == codes
            self.count += int(np.count_nonzero(empty & placed))
            self.values[slots[placed]] = values[placed]
            more = ~placed
            codes, values = codes[more], values[more]
            slots = (slots[more] + 1) & self.mask

    def _grow(self, needed: int) -> None:
        keys, values = self.keys, self.values
        used = keys != -1
        bits = self.bits
        while (1 << bits) < 2 * needed + 2:
            bits += 1
        self._allocate(bits)
        self.count = 0
        self.assign(keys[used], values[used])

    def set(self, code: int, value: int) -> None:
        self.assign(np.array([code], dtype=np.int64), np.array([value], dtype=np.int64))

    def scalar(self):
        """Scalar ``get(code) -> value or -1`` and ``set(code, value)`` for the queue loop."""

        def get(code: int) -> int:
            keys, mask = self.key_view, self.mask
            slot = self._slot(code)
            while True:
                key = keys[slot]
                if key == code:
                    return self.value_view[slot]
                if key == -1:
                    return -1
                slot = (slot + 1) & mask

        def set_(code: int, value: int) -> None:
            if (self.count + 1) * 2 > self.mask + 1:
                self._grow(self.count + 1)
            keys, mask = self.key_view, self.mask
            slot = self._slot(code)
            while True:
                key = keys[slot]
                if key == -1:
                    keys[slot] = code
                    self.count += 1
                    break
                if key == code:
                    break
                slot = (slot + 1) & mask
            self.value_view[slot] = value

        return get, set_


def _decode(codes: np.ndarray, strides: Sequence[int], sizes: Sequence[int]) -> list[np.ndarray]:
    out = []
    for stride, size in zip(strides, sizes, strict=True):
        out.append(codes // stride % size if stride != 1 else codes % size)
    return out


# ---------------------------------------------------------------------- helpers
def _acceptance(accept: Accept, k: int) -> Callable[[list[np.ndarray]], np.ndarray]:
    """A vectorized acceptance over the components' boolean masks."""
    if callable(accept):
        if k <= 16:
            combos = np.arange(1 << k)
            truth = np.array(
                [bool(accept(tuple(bool(c >> i & 1) for i in range(k)))) for c in combos.tolist()]
            )

            def table_accept(masks: list[np.ndarray]) -> np.ndarray:
                bits = np.zeros(masks[0].shape, dtype=np.int64)
                for i, mask in enumerate(masks):
                    bits |= mask.astype(np.int64) << i
                return truth[bits]

            return table_accept

        def scalar_accept(masks: list[np.ndarray]) -> np.ndarray:
            return np.array(
                [bool(accept(tuple(map(bool, bits)))) for bits in zip(*masks, strict=True)]
            )

        return scalar_accept
    # Pairwise ufunc calls: ``ufunc.reduce`` of a list first stacks it into a copy.
    if accept == "and":
        return lambda masks: functools.reduce(np.logical_and, masks)
    if accept == "or":
        return lambda masks: functools.reduce(np.logical_or, masks)
    if accept == "xor":
        return lambda masks: functools.reduce(np.logical_xor, masks)
    if accept == "diff":
        if k == 1:
            return lambda masks: masks[0].copy()
        return lambda masks: masks[0] & ~functools.reduce(np.logical_or, masks[1:])
    raise SpecError(
        f"accept must be 'and', 'or', 'xor', 'diff' or a callable, got {accept!r}", item=accept
    )
