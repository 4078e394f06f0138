"""The DFA value type: an immutable automaton over named events and named states.

A task automaton (paper, Sec. III) is ``A = (H, Sigma, delta, h0, F)``: states are
sub-tasks ("find the blue flag"), the alphabet is a set of event propositions
("Blue", "Switch", "Flag lost", "No event"). Here a DFA is a frozen dataclass with
explicit tables, so equality, hashing and JSON stay cheap and structural:

* ``events``: the alphabet, a tuple of unique event names (column order of ``table``);
* ``states``: unique state names (row order of ``table``); a name is a string, an
  int, or, for product automata, a tuple of component names (held as a lazy
  :class:`TupleNames`, equal to the plain tuple of tuples and built on first use);
* ``labels``: the output of each state (the sub-task a robot pursues there);
  defaults to the state names. Several states may share a label;
* ``table``: read-only ``(n_states, n_events)`` integer array, ``table[q, e]`` is
  the successor of state ``q`` on event ``e``; the DFA is always complete;
* ``initial``: index of the initial state; ``accepting``: frozenset of indices.

Changes make a new value (``dataclasses.replace`` or the algebra in this package).

Examples:
    >>> d = DFA.from_dict(
    ...     {"find": {"Blue": "carry"}, "carry": {"Switch": "goal"}, "goal": {}},
    ...     events=["Blue", "Switch", "No event"],
    ...     initial="find",
    ...     accepting=["goal"],
    ... )
    >>> d.n_states, d.n_events
    (3, 3)
    >>> d.run_labels(["No event", "Blue", "Switch"])
    ('find', 'find', 'carry', 'goal')
    >>> d.accepts(["Blue", "Switch"])
    True
"""

from __future__ import annotations

import contextlib
import dataclasses
import gc
import operator
import sys
from collections.abc import Hashable, Iterable, Iterator, Mapping, Sequence
from collections.abc import Set as AbstractSet
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from .errors import SpecError

__all__ = ["DFA", "StateName", "Word"]

StateName = Hashable
Word = tuple[str, ...]

#: Dtype of transition tables: 1e6 states x 8 events fit in 32 MB.
TABLE_DTYPE = np.int32


@dataclass(frozen=True, eq=False, repr=False)
class DFA:
    """An immutable, complete DFA with named events and named, labelled states.

    Build one with :meth:`from_table` or :meth:`from_dict` (or the spec format in
    :mod:`teamdfa.automata.spec`); the raw constructor validates its arguments
    and freezes the table.
    """

    events: tuple[str, ...]
    states: tuple[StateName, ...]
    table: np.ndarray
    initial: int = 0
    accepting: frozenset[int] = frozenset()
    labels: tuple[Hashable, ...] | None = None
    _hash: list = field(default_factory=list, compare=False)

    def __post_init__(self) -> None:
        events = tuple(self.events)
        states = _as_names(self.states)
        table = np.asarray(self.table)
        if table.dtype != TABLE_DTYPE or not table.flags.c_contiguous:
            table = np.ascontiguousarray(table, dtype=TABLE_DTYPE)
        elif table.flags.writeable:
            table = table.copy()
        if table.ndim != 2 or table.shape != (len(states), len(events)):
            raise SpecError(
                f"transition table has shape {table.shape}, expected "
                f"(n_states={len(states)}, n_events={len(events)})"
            )
        if len(states) == 0:
            raise SpecError("a DFA needs at least one state")
        if table.size and (table.min() < 0 or table.max() >= len(states)):
            bad = np.argwhere((table < 0) | (table >= len(states)))[0]
            raise SpecError(
                f"transition from state {states[bad[0]]!r} on event {events[bad[1]]!r} "
                f"goes to index {int(table[bad[0], bad[1]])}, not a state",
                item=(states[bad[0]], events[bad[1]]),
            )
        _check_unique(events, "event")
        if not (isinstance(states, TupleNames) and states.distinct):
            _check_unique(states, "state")
        for name in events:
            if not isinstance(name, str) or not name:
                raise SpecError(f"event names must be non-empty strings, got {name!r}", item=name)
        initial = int(self.initial)
        if not 0 <= initial < len(states):
            raise SpecError(f"initial state index {initial} is out of range", item=initial)
        if isinstance(self.accepting, IndexSet):  # a lazy set: in range iff its mask fits
            accepting = self.accepting
            if accepting.size != len(states):
                raise SpecError(
                    f"accepting mask over {accepting.size} states for {len(states)} states"
                )
        else:
            accepting = frozenset(int(q) for q in self.accepting)
            if any(not 0 <= q < len(states) for q in accepting):
                raise SpecError("accepting state index out of range", item=sorted(accepting))
        labels = states if self.labels is None else _as_names(self.labels)
        if len(labels) != len(states):
            raise SpecError(f"{len(labels)} labels for {len(states)} states")
        table.setflags(write=False)
        object.__setattr__(self, "events", events)
        object.__setattr__(self, "states", states)
        object.__setattr__(self, "table", table)
        object.__setattr__(self, "initial", initial)
        object.__setattr__(self, "accepting", accepting)
        object.__setattr__(self, "labels", labels)

    # ------------------------------------------------------------------ builders
    @classmethod
    def from_table(
        cls,
        table: np.ndarray | Sequence[Sequence[int]],
        events: Sequence[str],
        *,
        initial: int = 0,
        accepting: Iterable[int] = (),
        states: Sequence[StateName] | None = None,
        labels: Sequence[Hashable] | None = None,
    ) -> DFA:
        """A DFA from a dense ``(n_states, n_events)`` successor table.

        States default to their indices ``0..n-1``.

        Examples:
            >>> DFA.from_table([[1, 0], [1, 1]], ["a", "b"], accepting=[1]).accepts(["b", "a"])
            True
        """
        table = np.asarray(table, dtype=TABLE_DTYPE)
        if table.ndim != 2:
            raise SpecError(f"transition table must be 2-D, got shape {table.shape}")
        if states is None:
            states = tuple(range(table.shape[0]))
        return cls(
            events=tuple(events),
            states=tuple(states),
            table=table,
            initial=initial,
            accepting=frozenset(accepting),
            labels=None if labels is None else tuple(labels),
        )

    @classmethod
    def from_dict(
        cls,
        transitions: Mapping[StateName, Mapping[str, StateName]],
        *,
        events: Sequence[str] | None = None,
        initial: StateName,
        accepting: Iterable[StateName] = (),
        labels: Mapping[StateName, Hashable] | None = None,
        unlisted: Literal["self-loop", "sink"] = "self-loop",
        sink: StateName = "sink",
    ) -> DFA:
        """A DFA from ``{state: {event: successor}}``, completing what is unlisted.

        ``unlisted="self-loop"`` (the common case for robot tasks: an irrelevant
        event must not change the sub-task) or ``"sink"`` (a named, rejecting
        sink state ``sink`` is added and takes every unlisted transition).
        Events default to those mentioned, in order of first mention. States are
        ordered as listed, then successors in order of first mention.
        """
        if events is None:
            seen: dict[str, None] = {}
            for row in transitions.values():
                seen.update(dict.fromkeys(row))
            events = tuple(seen)
        events = tuple(events)
        event_index = {e: i for i, e in enumerate(events)}
        if len(event_index) != len(events):
            _check_unique(events, "event")
        order: dict[StateName, int] = {}
        for q in transitions:
            order.setdefault(q, len(order))
        for row in transitions.values():
            for target in row.values():
                order.setdefault(target, len(order))
        if initial not in order:
            raise SpecError(f"initial state {initial!r} is not a state", item=initial)
        accepting = list(accepting)
        for q in accepting:
            if q not in order:
                raise SpecError(f"accepting state {q!r} is not a state", item=q)
        needs_sink = unlisted == "sink" and any(
            len(transitions.get(q, {})) < len(events) for q in order
        )
        if unlisted not in ("self-loop", "sink"):
            raise SpecError(f"unlisted must be 'self-loop' or 'sink', got {unlisted!r}")
        if needs_sink:
            if sink in order:
                raise SpecError(f"sink name {sink!r} is already a state", item=sink)
            order[sink] = len(order)
        n = len(order)
        table = np.empty((n, len(events)), dtype=TABLE_DTYPE)
        for q, i in order.items():
            table[i, :] = order[sink] if needs_sink else i
            for event, target in transitions.get(q, {}).items():
                if event not in event_index:
                    raise SpecError(
                        f"state {q!r}: unknown event {event!r} (alphabet: {list(events)})",
                        item=event,
                    )
                table[i, event_index[event]] = order[target]
        states = tuple(order)
        label_tuple = None
        if labels is not None:
            for q in labels:
                if q not in order:
                    raise SpecError(f"label given for unknown state {q!r}", item=q)
            label_tuple = tuple(labels.get(q, q) for q in states)
        return cls(
            events=events,
            states=states,
            table=table,
            initial=order[initial],
            accepting=frozenset(order[q] for q in accepting),
            labels=label_tuple,
        )

    # ----------------------------------------------------------------- accessors
    @property
    def n_states(self) -> int:
        return self.table.shape[0]

    @property
    def n_events(self) -> int:
        return self.table.shape[1]

    @property
    def initial_name(self) -> StateName:
        return self.states[self.initial]

    def event_index(self, event: str) -> int:
        """Column of ``event``; raises :class:`SpecError` naming an unknown one."""
        index = self._event_lookup().get(event)
        if index is None:
            raise SpecError(f"unknown event {event!r} (alphabet: {list(self.events)})", item=event)
        return index

    def state_index(self, state: StateName) -> int:
        """Row of the state named ``state``; raises :class:`SpecError` if unknown."""
        index = self._state_lookup().get(state)
        if index is None:
            raise SpecError(f"unknown state {state!r}", item=state)
        return index

    def encode(self, word: Iterable[str]) -> np.ndarray:
        """Event names to column indices (int array)."""
        lookup = self._event_lookup()
        out = []
        for event in word:
            index = lookup.get(event)
            if index is None:
                raise SpecError(
                    f"unknown event {event!r} (alphabet: {list(self.events)})", item=event
                )
            out.append(index)
        return np.asarray(out, dtype=np.int64)

    def accepting_mask(self) -> np.ndarray:
        """Boolean ``(n_states,)`` array, True at accepting states."""
        cache = self.__dict__.get("_accepting_mask")
        if cache is None and isinstance(self.accepting, IndexSet):
            cache = self.accepting.mask
        if cache is None:
            cache = np.zeros(self.n_states, dtype=bool)
            if self.accepting:
                cache[np.fromiter(self.accepting, dtype=np.int64, count=len(self.accepting))] = True
            object.__setattr__(self, "_accepting_mask", cache)
        return cache.copy()

    # ---------------------------------------------------------------- semantics
    def run(self, word: Iterable[str], start: int | None = None) -> tuple[int, ...]:
        """State indices visited on ``word``: ``len(word) + 1`` of them, initial first."""
        q = self.initial if start is None else int(start)
        trace = [q]
        for e in self.encode(word):
            q = int(self.table[q, e])
            trace.append(q)
        return tuple(trace)

    def run_names(self, word: Iterable[str]) -> tuple[StateName, ...]:
        """State names visited on ``word``, initial first."""
        return tuple(self.states[q] for q in self.run(word))

    def run_labels(self, word: Iterable[str]) -> tuple[Hashable, ...]:
        """Labels (sub-tasks) visited on ``word``, initial first."""
        return tuple(self.labels[q] for q in self.run(word))

    def run_batch(self, words: np.ndarray) -> np.ndarray:
        """Vectorized runs of encoded words.

        Args:
            words: ``(batch, length)`` int array of event indices.

        Returns:
            ``(batch, length + 1)`` state indices, initial state in column 0.
        """
        words = np.asarray(words, dtype=np.int64)
        out = np.empty((words.shape[0], words.shape[1] + 1), dtype=np.int64)
        out[:, 0] = self.initial
        for k in range(words.shape[1]):
            out[:, k + 1] = self.table[out[:, k], words[:, k]]
        return out

    def accepts(self, word: Iterable[str]) -> bool:
        """Whether ``word`` ends in an accepting state."""
        return self.run(word)[-1] in self.accepting

    # ----------------------------------------------------------------- identity
    def _key(self) -> tuple:
        return (
            self.events,
            self.states,
            self.labels,
            self.initial,
            _sorted_indices(self.accepting),
            self.table.shape,
        )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, DFA):
            return NotImplemented
        return self._key() == other._key() and np.array_equal(self.table, other.table)

    def __hash__(self) -> int:
        if not self._hash:
            self._hash.append(hash((self._key(), self.table.tobytes())))
        return self._hash[0]

    def __repr__(self) -> str:
        return (
            f"DFA(n_states={self.n_states}, events={list(self.events)!r}, "
            f"initial={self.initial_name!r}, accepting={len(self.accepting)})"
        )

    # ----------------------------------------------------------------- algebra
    def __and__(self, other: DFA) -> DFA:
        """Intersection: the reachable product accepting where both accept."""
        from .product import product

        return product(self, other, accept="and") if isinstance(other, DFA) else NotImplemented

    def __or__(self, other: DFA) -> DFA:
        """Union: the reachable product accepting where either accepts."""
        from .product import product

        return product(self, other, accept="or") if isinstance(other, DFA) else NotImplemented

    def __xor__(self, other: DFA) -> DFA:
        """Symmetric difference: accepting where exactly one accepts."""
        from .product import product

        return product(self, other, accept="xor") if isinstance(other, DFA) else NotImplemented

    def __sub__(self, other: DFA) -> DFA:
        """Difference: accepting where ``self`` accepts and ``other`` does not."""
        from .product import product

        return product(self, other, accept="diff") if isinstance(other, DFA) else NotImplemented

    def __invert__(self) -> DFA:
        """Complement (same states, accepting set flipped)."""
        from .ops import complement

        return complement(self)

    @classmethod
    def _unchecked(
        cls,
        events: tuple[str, ...],
        states: tuple[StateName, ...],
        table: np.ndarray,
        initial: int,
        accepting: frozenset[int],
        labels: tuple[Hashable, ...] | None = None,
    ) -> DFA:
        """A DFA built by this package's algorithms, whose parts are valid by construction.

        Skips the validation of the public constructor (uniqueness of a million
        tuple names costs more than the algorithm that made them); the table is
        still frozen. ``states`` and ``labels`` may be :class:`TupleNames` and
        ``accepting`` an :class:`IndexSet` (kept as they are, built on first use).
        """
        table = np.ascontiguousarray(table, dtype=TABLE_DTYPE)
        if table.flags.writeable:
            table.setflags(write=False)
        self = object.__new__(cls)
        object.__setattr__(self, "events", tuple(events))
        object.__setattr__(self, "states", _as_names(states))
        object.__setattr__(self, "table", table)
        object.__setattr__(self, "initial", int(initial))
        if not isinstance(accepting, IndexSet):
            accepting = frozenset(accepting)
        object.__setattr__(self, "accepting", accepting)
        object.__setattr__(self, "labels", self.states if labels is None else _as_names(labels))
        object.__setattr__(self, "_hash", [])
        return self

    def replace(self, **changes: object) -> DFA:
        """``dataclasses.replace`` that resets cached lookups."""
        changes.setdefault("_hash", [])
        return dataclasses.replace(self, **changes)

    # ------------------------------------------------------------ cached lookups
    def _event_lookup(self) -> dict[str, int]:
        cache = self.__dict__.get("_events_ix")
        if cache is None:
            cache = {e: i for i, e in enumerate(self.events)}
            object.__setattr__(self, "_events_ix", cache)
        return cache

    def _state_lookup(self) -> dict[StateName, int]:
        cache = self.__dict__.get("_states_ix")
        if cache is None:
            cache = {q: i for i, q in enumerate(self.states)}
            object.__setattr__(self, "_states_ix", cache)
        return cache


def pick(values: Sequence, index: np.ndarray | Sequence[int]) -> tuple | TupleNames:
    """``tuple(values[i] for i in index)`` at C speed (names of a million states).

    Lazy product names (:class:`TupleNames`) stay lazy: the result is an equal
    :class:`TupleNames` over the picked rows.
    """
    if isinstance(values, TupleNames):
        return values.take(index)
    index = index.tolist() if isinstance(index, np.ndarray) else list(index)
    if not index:
        return ()
    if len(index) == 1:
        return (values[index[0]],)
    return operator.itemgetter(*index)(values)


@contextlib.contextmanager
def gc_paused() -> Iterator[None]:
    """Pause the cyclic garbage collector while building millions of small tuples.

    Tuples are GC-tracked, so building a million state names would otherwise
    trigger a few hundred collections (4x the cost of building them).
    """
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


class TupleNames(Sequence):
    """The tuple ``((c_1[i_1[r]], ..., c_k[i_k[r]]) for r in range(n))``, built on first use.

    The state names (and labels) of a product automaton are the tuples of its
    components' names. Building a million small tuples costs more than exploring
    the product, and most products are never asked for their names (they are
    minimized, searched or run). This sequence holds the components' name
    sequences and one ``(n,)`` index array per component instead, answers single
    items directly and builds (and caches) the plain tuple the first time it is
    iterated, hashed, compared or printed. It equals, hashes and prints like that
    tuple, so a DFA holding it is observably the DFA holding the tuple.

    Args:
        columns: the components' names (or labels), one sequence per component.
        index: one ``(n,)`` integer array per component: row ``r`` is the tuple
            of ``columns[j][index[j][r]]``.
        distinct: the rows are known to be pairwise different tuples (product
            states, whose component names are unique): the DFA constructor then
            skips its uniqueness check.

    Examples:
        >>> names = TupleNames((("a", "b"), (0, 1, 2)), (np.array([1, 0]), np.array([2, 2])))
        >>> names[0], len(names), names == (("b", 2), ("a", 2))
        (('b', 2), 2, True)
        >>> hash(names) == hash((("b", 2), ("a", 2))), names
        (True, (('b', 2), ('a', 2)))
    """

    __slots__ = ("_columns", "_index", "_tuple", "distinct")

    def __init__(
        self,
        columns: Sequence[Sequence[Hashable]],
        index: Sequence[np.ndarray],
        *,
        distinct: bool = False,
    ) -> None:
        if len(columns) != len(index) or not columns:
            raise ValueError("TupleNames needs one index array per column (at least one)")
        arrays = []
        for array in index:
            array = np.asarray(array)
            if array.ndim != 1 or array.shape[0] != np.shape(index[0])[0]:
                raise ValueError("TupleNames index arrays must be 1-D and of equal length")
            if array.flags.writeable:
                array = array.copy()  # a view of a caller's buffer would see its changes
                array.setflags(write=False)
            arrays.append(array)
        self._columns = tuple(columns)
        self._index = tuple(arrays)
        self._tuple: tuple | None = None
        self.distinct = bool(distinct)

    @classmethod
    def _owned(cls, columns, index, *, distinct: bool) -> TupleNames:
        """Like the constructor, for read-only index arrays this package owns (no copy)."""
        self = object.__new__(cls)
        self._columns = tuple(columns)
        self._index = tuple(index)
        self._tuple = None
        self.distinct = distinct
        return self

    # ------------------------------------------------------------- sequence
    def __len__(self) -> int:
        return self._index[0].shape[0]

    def __getitem__(self, item):
        if self._tuple is not None:
            return self._tuple[item]
        if isinstance(item, slice):
            return self.tuple()[item]
        row = operator.index(item)
        n = len(self)
        if row < 0:
            row += n
        if not 0 <= row < n:
            raise IndexError("tuple index out of range")
        return tuple(
            column[int(index[row])]
            for column, index in zip(self._columns, self._index, strict=True)
        )

    def __iter__(self) -> Iterator:
        return iter(self.tuple())

    def __reversed__(self) -> Iterator:
        return reversed(self.tuple())

    def __contains__(self, value: object) -> bool:
        return value in self.tuple()

    def index(self, value: object, start: int = 0, stop: int = sys.maxsize) -> int:
        return self.tuple().index(value, start, stop)

    def count(self, value: object) -> int:
        return self.tuple().count(value)

    def take(self, rows: np.ndarray | Sequence[int]) -> TupleNames:
        """The names of ``rows`` (``tuple(self[r] for r in rows)``, lazily)."""
        rows = np.asarray(rows, dtype=np.int64).reshape(-1)
        picked = []
        for index in self._index:
            array = index[rows]
            array.setflags(write=False)
            picked.append(array)
        return TupleNames._owned(self._columns, picked, distinct=False)

    def tuple(self) -> tuple:
        """The plain tuple of names (built once, then cached)."""
        if self._tuple is None:
            picked = []
            for column, index in zip(self._columns, self._index, strict=True):
                values = np.fromiter(column, dtype=object, count=len(column))
                picked.append(values[index].tolist())
            with gc_paused():
                self._tuple = tuple(zip(*picked, strict=True))
        return self._tuple

    # ------------------------------------------------------- tuple behaviour
    def __eq__(self, other: object) -> bool:
        if other is self:
            return True
        if isinstance(other, TupleNames):
            if len(other) != len(self):
                return False
            if (
                len(self._columns) == len(other._columns)
                and all(
                    a is b or np.array_equal(a, b)
                    for a, b in zip(self._index, other._index, strict=True)
                )
                and self._columns == other._columns
            ):
                return True
            return self.tuple() == other.tuple()
        if isinstance(other, tuple):
            return len(other) == len(self) and self.tuple() == other
        return NotImplemented

    def __hash__(self) -> int:
        return hash(self.tuple())

    def __lt__(self, other: object) -> bool:
        return self.tuple() < _plain(other)

    def __le__(self, other: object) -> bool:
        return self.tuple() <= _plain(other)

    def __gt__(self, other: object) -> bool:
        return self.tuple() > _plain(other)

    def __ge__(self, other: object) -> bool:
        return self.tuple() >= _plain(other)

    def __add__(self, other: object) -> tuple:
        return self.tuple() + _plain(other)

    def __radd__(self, other: object) -> tuple:
        return _plain(other) + self.tuple()

    def __mul__(self, times: int) -> tuple:
        return self.tuple() * times

    __rmul__ = __mul__

    def __repr__(self) -> str:
        return repr(self.tuple())

    def __reduce__(self):
        return (_rebuild_names, (self._columns, self._index, self.distinct))


class IndexSet(AbstractSet):
    """The frozenset ``{q for q in range(len(mask)) if mask[q]}``, built on first use.

    The accepting states of a product with a million states are a few hundred
    thousand indices; a frozenset of them costs a third of the product. This set
    holds the boolean mask instead: membership, size and the DFA's
    :meth:`~DFA.accepting_mask` read the mask, and the plain frozenset is built
    (and cached) the first time the set is iterated, hashed or combined, so
    iteration order, equality and hashing are the frozenset's.

    Args:
        mask: ``(n_states,)`` booleans, True at the members.

    Examples:
        >>> accepting = IndexSet(np.array([False, True, True]))
        >>> 2 in accepting, 0 in accepting, len(accepting), accepting == frozenset({1, 2})
        (True, False, 2, True)
        >>> hash(accepting) == hash(frozenset({1, 2})), sorted(accepting), accepting
        (True, [1, 2], frozenset({1, 2}))
    """

    __slots__ = ("_frozen", "_len", "mask")

    def __init__(self, mask: np.ndarray) -> None:
        mask = np.asarray(mask)
        if mask.ndim != 1 or mask.dtype != np.bool_:
            raise ValueError("IndexSet needs a 1-D boolean mask")
        if mask.flags.writeable:
            mask = mask.copy()
            mask.setflags(write=False)
        self.mask = mask
        self._len: int | None = None
        self._frozen: frozenset[int] | None = None

    @property
    def size(self) -> int:
        """Length of the mask (the number of states the set is drawn from)."""
        return self.mask.shape[0]

    def indices(self) -> np.ndarray:
        """The members in increasing order, as an int64 array."""
        return np.flatnonzero(self.mask)

    def frozen(self) -> frozenset[int]:
        """The plain frozenset (built once, then cached)."""
        if self._frozen is None:
            self._frozen = frozenset(self.indices().tolist())
        return self._frozen

    def __len__(self) -> int:
        if self._len is None:
            self._len = int(np.count_nonzero(self.mask))
        return self._len

    def __contains__(self, value: object) -> bool:
        if isinstance(value, (int, np.integer)):
            q = int(value)
            return 0 <= q < self.mask.shape[0] and bool(self.mask[q])
        return value in self.frozen()  # 1.0, Fraction(1), ...: the frozenset's own rules

    def __iter__(self) -> Iterator[int]:
        return iter(self.frozen())

    def __eq__(self, other: object) -> bool:
        if isinstance(other, IndexSet):
            return len(self) == len(other) and np.array_equal(self.indices(), other.indices())
        if isinstance(other, (set, frozenset)):
            return len(self) == len(other) and self.frozen() == other
        return NotImplemented

    def __hash__(self) -> int:
        return hash(self.frozen())

    def __repr__(self) -> str:
        return repr(self.frozen())

    def __reduce__(self):
        return (IndexSet, (np.array(self.mask),))

    # Set algebra and comparisons: the frozenset's (results are frozensets or sets).
    def __le__(self, other):
        return self.frozen() <= _plain_set(other)

    def __lt__(self, other):
        return self.frozen() < _plain_set(other)

    def __ge__(self, other):
        return self.frozen() >= _plain_set(other)

    def __gt__(self, other):
        return self.frozen() > _plain_set(other)

    def __and__(self, other):
        return self.frozen() & _plain_set(other)

    def __or__(self, other):
        return self.frozen() | _plain_set(other)

    def __sub__(self, other):
        return self.frozen() - _plain_set(other)

    def __xor__(self, other):
        return self.frozen() ^ _plain_set(other)

    def __rand__(self, other):
        return _plain_set(other) & self.frozen()

    def __ror__(self, other):
        return _plain_set(other) | self.frozen()

    def __rsub__(self, other):
        return _plain_set(other) - self.frozen()

    def __rxor__(self, other):
        return _plain_set(other) ^ self.frozen()

    def isdisjoint(self, other) -> bool:
        return self.frozen().isdisjoint(other)

    def issubset(self, other) -> bool:
        return self.frozen().issubset(other)

    def issuperset(self, other) -> bool:
        return self.frozen().issuperset(other)

    def union(self, *others) -> frozenset:
        return self.frozen().union(*others)

    def intersection(self, *others) -> frozenset:
        return self.frozen().intersection(*others)

    def difference(self, *others) -> frozenset:
        return self.frozen().difference(*others)

    def symmetric_difference(self, other) -> frozenset:
        return self.frozen().symmetric_difference(other)

    def copy(self) -> frozenset:
        return self.frozen()


def _plain_set(value: object) -> object:
    if isinstance(value, IndexSet):
        return value.frozen()
    if isinstance(value, (set, frozenset)):
        return value
    raise TypeError(f"unsupported operand type for set operation: {type(value).__name__!r}")


def _sorted_indices(accepting: frozenset[int] | IndexSet) -> tuple[int, ...]:
    """``tuple(sorted(accepting))`` (for an :class:`IndexSet`, from its mask)."""
    if isinstance(accepting, IndexSet):
        return tuple(accepting.indices().tolist())
    return tuple(sorted(accepting))


def _rebuild_names(columns, index, distinct) -> TupleNames:
    return TupleNames(columns, index, distinct=distinct)


def _plain(value: object) -> object:
    return value.tuple() if isinstance(value, TupleNames) else value


def _as_names(values: Iterable[Hashable]) -> tuple | TupleNames:
    """``tuple(values)``, except that lazy :class:`TupleNames` stay lazy."""
    return values if isinstance(values, TupleNames) else tuple(values)


def _check_unique(names: Sequence[Hashable], kind: str) -> None:
    if len(set(names)) == len(names):
        return
    seen: set[Hashable] = set()
    for name in names:
        if name in seen:
            raise SpecError(f"duplicate {kind} name {name!r}", item=name)
        seen.add(name)
