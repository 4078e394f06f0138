"""Reachable products of DFAs: the one helper behind ``&``, ``|``, ``^``, ``-`` and ``compose``.

Algorithm: breadth-first exploration of the synchronous product from the tuple of
initial states, layer by layer. A product state ``(q_1, ..., q_k)`` is encoded
as one mixed-radix integer code ``sum(q_i * stride_i)``; a layer's successor
codes are computed for all events at once with numpy, looked up in a visited map
(a dense array when the code space is small, else an open-addressing hash table
probed in numpy) and the new ones are numbered in order of first appearance.
Frontiers of a few states (long chains) are handled by a scalar loop, so deep
products do not pay numpy's per-call overhead once per layer. The numbering is exactly the one of a FIFO
breadth-first search that tries events in alphabet order, so product state ``i``
is the ``i``-th state in shortlex order of its least access word: the same
exploration gives :mod:`.search` its shortest, lexicographically least
counterexamples and :func:`.ops.canonical` its numbering.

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

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from .dfa import DFA, gc_paused
from .errors import SpecError

__all__ = ["Accept", "Exploration", "align", "compose", "explore", "product"]

Accept = Literal["and", "or", "xor", "diff"] | Callable[[tuple[bool, ...]], bool]

#: Code spaces up to this size use a dense ``int32`` visited array (64 MiB at most).
_DENSE_LIMIT = 1 << 24
#: A frontier with at most this many ``state x event`` successors is run by the scalar loop.
_SCALAR_FRONTIER = 256
#: Stop predicates are evaluated on batches of at least this many scalar-found states.
_STOP_BATCH = 4096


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
        and labelled by the tuples of the components' names and labels, numbered in
        breadth-first order from the tuple of initial states.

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
    result = explore(tables, [d.initial for d in dfas])
    components = result.components([d.n_states for d in dfas])
    masks = [d.accepting_mask()[c] for d, c in zip(dfas, components, strict=True)]
    accepting = np.flatnonzero(accept_fn(masks))
    names = _tuples([d.states for d in dfas], components)
    if all(d.labels is d.states for d in dfas):
        labels = names
    else:
        labels = _tuples([d.labels for d in dfas], components)
    return DFA._unchecked(
        events=events,
        states=names,
        table=result.table,
        initial=0,
        accepting=frozenset(accepting.tolist()),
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


# ------------------------------------------------------------------- exploration
@dataclass
class Exploration:
    """What a breadth-first product exploration found.

    Attributes:
        codes: ``(n,)`` int64 mixed-radix codes of the states found, in BFS order.
        strides: the radix of each component.
        table: ``(n, n_events)`` product successor table (rows of states that were
            expanded; complete when ``hit < 0``); ``None`` unless requested.
        parent: ``(n,)`` index of the state each was first reached from (-1: initial).
        parent_event: ``(n,)`` event index of that transition (-1: initial).
        hit: index of the first state (in BFS order) where ``stop`` held, or -1.
    """

    codes: np.ndarray
    strides: tuple[int, ...]
    table: np.ndarray | None
    parent: np.ndarray
    parent_event: np.ndarray
    hit: int = -1

    def components(self, sizes: Sequence[int]) -> list[np.ndarray]:
        """Decode the codes into one ``(n,)`` state-index array per component."""
        return _decode(self.codes, self.strides, sizes)

    def word(self, index: int) -> list[int]:
        """Event indices of the BFS (shortlex-least) word reaching state ``index``."""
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

    Returns:
        An :class:`Exploration`.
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
    search = _Search(tables, tuple(strides), sizes, n_events, universe, stop, build_table)
    return search.run([int(q) for q in initials])


class _Search:
    """The state of one exploration: growable arrays plus a visited map."""

    def __init__(self, tables, strides, sizes, n_events, universe, stop, build_table):
        # Successor tables pre-multiplied by their stride, so a successor code is a
        # sum of gathers; int32 when the codes fit (half the memory traffic).
        code_dtype = np.int32 if universe < 1 << 31 else np.int64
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
        self.stop = stop
        self.build_table = build_table
        self.visited = _DenseMap(universe) if universe <= _DENSE_LIMIT else _HashMap()
        capacity = 1024
        self.codes = np.empty(capacity, dtype=np.int64)
        self.parent = np.empty(capacity, dtype=np.int64)
        self.parent_event = np.empty(capacity, dtype=np.int64)
        self.table = np.empty((capacity if build_table else 0, n_events), dtype=np.int32)
        self.count = 0
        self.scalar_ranges: list[tuple[int, int]] = []
        self.checked = 0  # states [0, checked) have been tested against ``stop``
        self.hit = -1

    # ----------------------------------------------------------------- storage
    def _reserve(self, needed: int) -> None:
        capacity = self.codes.shape[0]
        if needed <= capacity:
            return
        while capacity < needed:
            capacity *= 2
        for name in ("codes", "parent", "parent_event"):
            old = getattr(self, name)
            new = np.empty(capacity, dtype=old.dtype)
            new[: self.count] = old[: self.count]
            setattr(self, name, new)
        if self.build_table:
            new = np.empty((capacity, self.n_events), dtype=np.int32)
            new[: self.table.shape[0]] = self.table[: min(self.table.shape[0], capacity)]
            self.table = new

    def _check_stop(self, upto: int) -> bool:
        """Test states ``[checked, upto)`` against ``stop``; True once a hit is known."""
        if self.stop is None or upto <= self.checked:
            return False
        codes = self.codes[self.checked : upto]
        mask = np.asarray(self.stop(_decode(codes, self.strides, self.sizes)), dtype=bool)
        where = np.flatnonzero(mask)
        if where.size:
            self.hit = self.checked + int(where[0])
            return True
        self.checked = upto
        return False

    # ------------------------------------------------------------------ search
    def run(self, initials: list[int]) -> Exploration:
        code = sum(q * s for q, s in zip(initials, self.strides, strict=True))
        self._reserve(1)
        self.codes[0] = code
        self.parent[0] = -1
        self.parent_event[0] = -1
        self.count = 1
        self._visit_set(code, 0)
        done = 0  # states [0, done) are expanded
        if not self._check_stop(1):
            while done < self.count:
                if (self.count - done) * self.n_events <= _SCALAR_FRONTIER:
                    done = self._scalar(done)
                else:
                    done = self._layer(done, self.count)
                if self.hit >= 0 or self._check_stop(self.count):
                    break
        n = self.count
        table = None
        if self.build_table:
            self._fill_rows(n)
            table = self.table[:n].copy()
        return Exploration(
            codes=self.codes[:n],
            strides=self.strides,
            table=table,
            parent=self.parent[:n],
            parent_event=self.parent_event[:n],
            hit=self.hit,
        )

    def _visit_set(self, code: int, index: int) -> None:
        self.visited.set(code, index)

    def _layer(self, lo: int, hi: int) -> int:
        """Expand states ``[lo, hi)`` with numpy; returns ``hi``."""
        n_events = self.n_events
        frontier = self.codes[lo:hi]
        flat = self._successor_codes(frontier).reshape(-1)
        visited = self.visited
        ids = visited.lookup(flat)
        new_positions = np.flatnonzero(ids < 0)
        if new_positions.size:
            new_codes = flat[new_positions]
            start = self.count
            # Number new codes by first appearance without sorting: write the
            # (negative-coded) positions in reverse so the first occurrence is
            # written last, then keep the occurrences that won.
            marker = -2 - new_positions
            visited.assign(new_codes[::-1], marker[::-1])
            winners = visited.lookup(new_codes) == marker
            found_codes = new_codes[winners]
            found_positions = new_positions[winners]
            m = found_codes.size
            visited.assign(found_codes, np.arange(start, start + m, dtype=np.int64))
            ids[new_positions] = visited.lookup(new_codes)
            self._reserve(start + m)
            self.codes[start : start + m] = found_codes
            self.parent[start : start + m] = lo + found_positions // n_events
            self.parent_event[start : start + m] = found_positions % n_events
            self.count = start + m
        if self.build_table:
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
            self.codes[start : start + m] = codes
            self.parent[start : start + m] = parents
            self.parent_event[start : start + m] = events
        if index > lo:
            self.scalar_ranges.append((lo, index))
        self.count = count
        self._check_stop(count)
        return index

    def _successor_codes(self, frontier: np.ndarray) -> np.ndarray:
        """``(len(frontier), n_events)`` codes of the successors of the coded states."""
        if len(self.scaled) == 1:
            return self.scaled[0][frontier]
        succ = None
        for scaled, stride, size in zip(self.scaled, self.strides, self.sizes, strict=True):
            component = frontier % size if stride == 1 else frontier // stride % size
            if succ is None:
                succ = scaled[component]
            else:
                succ += scaled[component]
        return succ

    def _fill_rows(self, n: int) -> None:
        """Table rows of the states the scalar loop expanded, in one vectorized pass."""
        if not self.scalar_ranges:
            return
        marks = np.zeros(n + 1, dtype=np.int64)
        for lo, hi in self.scalar_ranges:
            marks[lo] += 1
            marks[hi] -= 1
        rows = np.flatnonzero(np.cumsum(marks[:n]) > 0)
        for chunk in range(0, rows.size, 1 << 20):
            index = rows[chunk : chunk + (1 << 20)]
            succ = self._successor_codes(self.codes[index])
            ids = self.visited.lookup(succ.reshape(-1))
            self.table[index] = ids.reshape(index.size, self.n_events)


class _DenseMap:
    """Visited map over a small code space: one ``int32`` slot per code (-1: unseen)."""

    def __init__(self, universe: int) -> None:
        self.values = np.full(universe, -1, dtype=np.int32)
        self.view = memoryview(self.values)

    def lookup(self, codes: np.ndarray) -> np.ndarray:
        return self.values[codes]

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
    if accept == "and":
        return lambda masks: np.logical_and.reduce(masks)
    if accept == "or":
        return lambda masks: np.logical_or.reduce(masks)
    if accept == "xor":
        return lambda masks: np.logical_xor.reduce(masks)
    if accept == "diff":
        if k == 1:
            return lambda masks: masks[0].copy()
        return lambda masks: masks[0] & ~np.logical_or.reduce(masks[1:])
    raise SpecError(
        f"accept must be 'and', 'or', 'xor', 'diff' or a callable, got {accept!r}", item=accept
    )


def _tuples(columns: Sequence[Sequence], components: Sequence[np.ndarray]) -> tuple:
    """Tuples ``(columns[0][c0[i]], columns[1][c1[i]], ...)`` for every found state ``i``."""
    picked = []
    for column, index in zip(columns, components, strict=True):
        values = np.fromiter(column, dtype=object, count=len(column))
        picked.append(values[index].tolist())
    with gc_paused():
        return tuple(zip(*picked, strict=True))
