"""Structural operations on DFAs: complement, trimming, sub-alphabets, renaming, canonical form.

Every operation returns a new :class:`~teamdfa.automata.dfa.DFA` and keeps it
complete. Reachability is the breadth-first exploration of :mod:`.product` with
one operand; co-reachability is a backward breadth-first search over the
inverse transitions. :func:`canonical` numbers states in FIFO breadth-first
order from the initial state, trying events in alphabet order, so that two
DFAs that differ only in the order of their rows have equal canonical forms.

Examples:
    >>> from teamdfa.automata.dfa import DFA
    >>> d = DFA.from_table([[1, 2], [1, 1], [2, 2]], ["a", "b"], accepting=[1], states="xyz")
    >>> canonical(d).states
    ('x', 'y', 'z')
    >>> coreachable(d).states  # z is dead: it becomes the one sink
    ('x', 'y', 'z')
    >>> complement(d).accepting
    frozenset({0, 2})
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Iterable, Mapping

import numpy as np

from .dfa import DFA, StateName, pick
from .errors import SpecError
from .product import explore

__all__ = [
    "canonical",
    "complement",
    "coreachable",
    "fatal_events",
    "isomorphic",
    "live_mask",
    "reachable",
    "relabel",
    "rename_events",
    "repeat_counterexample",
    "restrict",
    "trim",
]


def complement(d: DFA) -> DFA:
    """The DFA accepting exactly the words ``d`` rejects (same states, flipped acceptance).

    Examples:
        >>> from teamdfa.automata.dfa import DFA
        >>> d = DFA.from_table([[1], [1]], ["a"], accepting=[1])
        >>> complement(d).accepts([]), complement(d).accepts(["a"])
        (True, False)
    """
    mask = ~d.accepting_mask()
    return d.replace(accepting=frozenset(np.flatnonzero(mask).tolist()))


def reachable(d: DFA) -> DFA:
    """``d`` without the states unreachable from the initial state (order kept).

    Examples:
        >>> from teamdfa.automata.dfa import DFA
        >>> reachable(DFA.from_table([[0], [0]], ["a"])).states
        (0,)
    """
    keep = np.zeros(d.n_states, dtype=bool)
    keep[reachable_order(d)] = True
    if keep.all():
        return d
    return _subset(d, np.flatnonzero(keep))


def coreachable(d: DFA, *, sink: StateName = "sink") -> DFA:
    """Merge the dead states of ``d`` (those that cannot reach acceptance) into one sink.

    The result stays complete: every transition into a dead state goes to the
    single surviving sink, which loops on every event. The survivor is the dead
    state named ``sink`` if there is one, else the initial state if it is dead,
    else the dead state of lowest index; it keeps its name and label. Live
    states keep their order.

    Examples:
        >>> from teamdfa.automata.dfa import DFA
        >>> d = DFA.from_table([[1, 2], [3, 3], [0, 0], [3, 3]], ["a", "b"],
        ...                    accepting=[0], states=["start", "dead1", "ok", "sink"])
        >>> coreachable(d).states
        ('start', 'ok', 'sink')
    """
    live = live_mask(d)
    if live.all():
        return d
    dead = np.flatnonzero(~live)
    survivor = int(dead[0])
    if sink in d._state_lookup() and not live[d.state_index(sink)]:
        survivor = d.state_index(sink)
    elif not live[d.initial]:
        survivor = d.initial
    if dead.size == 1:
        return d
    keep = live.copy()
    keep[survivor] = True
    remap = np.full(d.n_states, -1, dtype=np.int64)
    kept = np.flatnonzero(keep)
    remap[kept] = np.arange(kept.size)
    remap[dead] = remap[survivor]
    table = remap[d.table[kept]]
    table[remap[survivor]] = remap[survivor]
    return DFA._unchecked(
        events=d.events,
        states=pick(d.states, kept),
        table=table,
        initial=int(remap[d.initial]),
        accepting=frozenset(int(remap[q]) for q in d.accepting),
        labels=pick(d.labels, kept),
    )


def trim(d: DFA, *, sink: StateName = "sink") -> DFA:
    """Reachable and co-reachable part of ``d``, kept complete with one sink (see :func:`coreachable`).

    Examples:
        >>> from teamdfa.automata.dfa import DFA
        >>> d = DFA.from_table([[1], [2], [2], [0]], ["a"], accepting=[1])
        >>> trim(d).n_states  # state 3 is unreachable, state 2 is the sink
        3
    """
    return coreachable(reachable(d), sink=sink)


def restrict(d: DFA, events: Iterable[str]) -> DFA:
    """``d`` over a sub-alphabet: the columns of the other events are dropped.

    The kept events stay in ``d``'s order; states that become unreachable are
    kept (apply :func:`reachable` to drop them).

    Examples:
        >>> from teamdfa.automata.dfa import DFA
        >>> d = DFA.from_table([[1, 0], [1, 1]], ["a", "b"], accepting=[1])
        >>> restrict(d, ["b"]).events, restrict(d, ["b"]).accepts(["b"])
        (('b',), False)
    """
    wanted = set()
    for event in events:
        d.event_index(event)  # raises SpecError naming an unknown event
        wanted.add(event)
    columns = [i for i, e in enumerate(d.events) if e in wanted]
    return d.replace(events=tuple(d.events[i] for i in columns), table=d.table[:, columns])


def rename_events(d: DFA, mapping: Mapping[str, str] | Callable[[str], str]) -> DFA:
    """``d`` with its events renamed by a mapping (unlisted events keep their names) or a function.

    Raises:
        SpecError: a mapping key that is not an event, or two events renamed alike.

    Examples:
        >>> from teamdfa.automata.dfa import DFA
        >>> rename_events(DFA.from_table([[0, 0]], ["a", "b"]), {"a": "Blue"}).events
        ('Blue', 'b')
    """
    if callable(mapping):
        new = tuple(mapping(e) for e in d.events)
    else:
        for key in mapping:
            if key not in d._event_lookup():
                raise SpecError(
                    f"cannot rename unknown event {key!r} (alphabet: {list(d.events)})", item=key
                )
        new = tuple(mapping.get(e, e) for e in d.events)
    if len(set(new)) != len(new):
        clash = next(n for n in new if new.count(n) > 1)
        raise SpecError(f"renaming maps several events to {clash!r}", item=clash)
    return d.replace(events=new)


def relabel(d: DFA, mapping: Mapping[StateName, Hashable] | Callable[[Hashable], Hashable]) -> DFA:
    """``d`` with new state labels (sub-tasks).

    Args:
        mapping: ``{state name: label}`` (unlisted states keep their label), or a
            function applied to every current label.

    Examples:
        >>> from teamdfa.automata.dfa import DFA
        >>> d = DFA.from_table([[1], [1]], ["a"], states=["s", "t"])
        >>> relabel(d, {"t": "carry flag"}).labels
        ('s', 'carry flag')
        >>> relabel(d, str.upper).labels
        ('S', 'T')
    """
    if callable(mapping):
        return d.replace(labels=tuple(mapping(label) for label in d.labels))
    lookup = d._state_lookup()
    for key in mapping:
        if key not in lookup:
            raise SpecError(f"label given for unknown state {key!r}", item=key)
    labels = tuple(mapping.get(q, label) for q, label in zip(d.states, d.labels, strict=True))
    return d.replace(labels=labels)


def canonical(d: DFA) -> DFA:
    """The canonical form of ``d``: reachable states renumbered in breadth-first order.

    States are numbered from the initial state (0) in FIFO breadth-first order,
    successors taken in alphabet order; unreachable states are dropped; names,
    labels and the alphabet are kept. Two DFAs equal up to a permutation of
    their states have equal canonical forms.

    Examples:
        >>> from teamdfa.automata.dfa import DFA
        >>> a = DFA.from_table([[1], [0]], ["e"], initial=1, states=["p", "q"])
        >>> canonical(a).states, canonical(a).initial
        (('q', 'p'), 0)
    """
    found = explore([d.table], [d.initial])
    order = found.codes
    if order.size == d.n_states and np.array_equal(order, np.arange(d.n_states)):
        return d
    return _renumbered(d, order, found.table)


def isomorphic(a: DFA, b: DFA, *, names: bool = False, labels: bool = False) -> bool:
    """Whether the reachable parts of ``a`` and ``b`` are equal up to renumbering states.

    Events are matched by name (their order may differ). Acceptance must
    correspond; with ``names=True`` corresponding states must share names and
    with ``labels=True`` labels.

    Examples:
        >>> from teamdfa.automata.dfa import DFA
        >>> a = DFA.from_table([[1], [0]], ["e"], accepting=[0])
        >>> b = DFA.from_table([[1], [0]], ["e"], accepting=[1], initial=1, states="xy")
        >>> isomorphic(a, b), isomorphic(a, b, names=True)
        (True, False)
    """
    if set(a.events) != set(b.events):
        return False
    if b.events != a.events:
        b = b.replace(events=a.events, table=b.table[:, [b.event_index(e) for e in a.events]])
    ca, cb = canonical(a), canonical(b)
    if ca.n_states != cb.n_states or ca.accepting != cb.accepting:
        return False
    if not np.array_equal(ca.table, cb.table):
        return False
    if names and ca.states != cb.states:
        return False
    return not (labels and ca.labels != cb.labels)


# ---------------------------------------------------------------------- helpers
def reachable_order(d: DFA) -> np.ndarray:
    """Indices of the states reachable from the initial state, in breadth-first order."""
    return explore([d.table], [d.initial], build_table=False).codes


def _renumbered(d: DFA, order: np.ndarray, table: np.ndarray) -> DFA:
    """``d`` restricted to ``order`` (old indices), with ``table`` already in new indices."""
    position = np.full(d.n_states, -1, dtype=np.int64)
    position[order] = np.arange(order.size)
    accepting = np.flatnonzero(d.accepting_mask()[order])
    index = order.tolist()
    new_states = pick(d.states, index)
    new_labels = new_states if d.labels is d.states else pick(d.labels, index)
    return DFA._unchecked(
        events=d.events,
        states=new_states,
        table=table,
        initial=int(position[d.initial]),
        accepting=frozenset(accepting.tolist()),
        labels=new_labels,
    )


def _subset(d: DFA, kept: np.ndarray) -> DFA:
    """``d`` restricted to the closed set of states ``kept`` (sorted old indices)."""
    position = np.full(d.n_states, -1, dtype=np.int64)
    position[kept] = np.arange(kept.size)
    return _renumbered(d, kept, position[d.table[kept]])


def live_mask(d: DFA) -> np.ndarray:
    """Boolean ``(n_states,)``: True where some word leads to an accepting state.

    Examples:
        >>> from teamdfa.automata.dfa import DFA
        >>> live_mask(DFA.from_table([[1, 2], [1, 1], [2, 2]], ["a", "b"], accepting=[1])).tolist()
        [True, True, False]
    """
    live = d.accepting_mask()
    if not live.any():
        return live
    n, n_events = d.table.shape
    sources = np.repeat(np.arange(n, dtype=np.int64), n_events)
    targets = d.table.reshape(-1).astype(np.int64)
    order = np.argsort(targets, kind="stable")
    sources = sources[order]
    offsets = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(targets, minlength=n), out=offsets[1:])
    frontier = np.flatnonzero(live)
    while frontier.size:
        starts, stops = offsets[frontier], offsets[frontier + 1]
        lengths = stops - starts
        total = int(lengths.sum())
        if total == 0:
            break
        base = np.repeat(starts - np.cumsum(lengths) + lengths, lengths)
        preds = sources[base + np.arange(total)]
        preds = preds[~live[preds]]
        frontier = np.unique(preds)
        live[frontier] = True
    return live


def fatal_events(d: DFA) -> np.ndarray:
    """Boolean ``(n_states, n_events)``: event ``e`` in state ``q`` is *fatal* when ``q`` is
    live and ``e`` leads to a dead state (no word accepts from there): the events a
    controller in state ``q`` must keep from happening. A dead state has no fatal event
    (nothing is left to protect).

    Examples:
        >>> from teamdfa.automata.dfa import DFA
        >>> d = DFA.from_table([[1, 2], [1, 1], [2, 2]], ["a", "b"], accepting=[1])
        >>> fatal_events(d).tolist()
        [[False, True], [False, False], [False, False]]
    """
    live = live_mask(d)
    return live[:, None] & ~live[d.table]


def repeat_counterexample(d: DFA, resets: Iterable[str] = ()) -> tuple[tuple[str, ...], str] | None:
    """A shortest word after which repeating an event moves ``d`` though no reset happened
    since that event last moved it; ``None`` when there is none.

    Returns ``(word, event)``: ``event`` moved ``d`` somewhere in ``word``, no event of
    ``resets`` came after, and ``event`` read once more after ``word`` changes the state.
    ``None`` means ``d`` is *repeat-stable*: an event that fired keeps the state it led to,
    whatever came between, until a reset. Such a task reads the same states whether its
    events fire in the step their condition begins (edge) or in every step it holds
    (level; an event dropped once fires again): see ``ArenaConfig.event_trigger``.
    Searched breadth-first over (state, event since the last reset): time
    ``O(n_states * n_events^2)``.

    Examples:
        >>> from teamdfa.automata.dfa import DFA
        >>> toggle = DFA.from_table([[1, 0], [0, 1]], ["press", "wait"], accepting=[1])
        >>> repeat_counterexample(toggle)
        (('press',), 'press')
        >>> latch = DFA.from_table([[1, 0], [1, 1]], ["press", "wait"], accepting=[1])
        >>> repeat_counterexample(latch) is None
        True
    """
    reset = np.isin(np.asarray(d.events, dtype=object), list(resets))
    unknown = sorted(set(resets) - set(d.events))
    if unknown:
        raise SpecError(f"reset events {unknown} are not in the alphabet", item=unknown)
    moves = d.table != np.arange(d.n_states)[:, None]
    found = [_repeat_word(d, int(e), moves, reset) for e in np.flatnonzero(moves.any(0) & ~reset)]
    found = [word for word in found if word is not None]
    return min(found, key=lambda item: len(item[0])) if found else None


def _repeat_word(d: DFA, e: int, moves: np.ndarray, reset: np.ndarray):
    """Shortest ``(word, event e)`` of :func:`repeat_counterexample` for one event."""
    table = d.table
    n, n_events = table.shape
    # Breadth-first over (state, e moved it since the last reset); parents for the word.
    parent = np.full((n, 2, 2), -1, dtype=np.int64)  # (previous node 2 q + armed, event)
    seen = np.zeros((n, 2), dtype=bool)
    seen[d.initial, 0] = True
    frontier = [(d.initial, 0)]
    while frontier:
        following = []
        for q, armed in frontier:
            if armed and moves[q, e]:
                word = []
                node = (q, armed)
                while parent[node][0] >= 0:
                    word.append(d.events[parent[node][1]])
                    node = divmod(int(parent[node][0]), 2)
                return tuple(reversed(word)), d.events[e]
            for f in range(n_events):
                r = int(table[q, f])
                flag = 0 if reset[f] else (1 if f == e and moves[q, e] else armed)
                if not seen[r, flag]:
                    seen[r, flag] = True
                    parent[r, flag] = (2 * q + armed, f)
                    following.append((r, flag))
        frontier = following
    return None
