"""Hypothesis strategies for automata: alphabets, DFAs and words.

Every strategy draws its sizes first (number of states, number of events,
word length) and the contents after, so failing examples shrink to the
smallest automaton and the shortest word. Shared by all test files: import as
``from tests.strategies import dfas, words``.
"""

from __future__ import annotations

from collections.abc import Sequence

from hypothesis import strategies as st
from teamdfa.automata.dfa import DFA

__all__ = ["EVENT_POOL", "LABEL_POOL", "alphabets", "dfa_pairs", "dfas", "words"]

#: Event names the strategies pick from (mixed short and task-like names).
EVENT_POOL = ("a", "b", "c", "Blue", "Switch", "No event")
#: Labels for ``labels=True`` DFAs: few values, so states share labels.
LABEL_POOL = ("find", "carry", "done")


@st.composite
def alphabets(
    draw: st.DrawFn, min_size: int = 1, max_size: int = 3, pool: Sequence[str] = EVENT_POOL
) -> tuple[str, ...]:
    """A tuple of distinct event names from ``pool``, size drawn first."""
    size = draw(st.integers(min_size, min(max_size, len(pool))))
    chosen = draw(st.permutations(list(pool)))
    return tuple(chosen[:size])


@st.composite
def dfas(
    draw: st.DrawFn,
    max_states: int = 6,
    events: Sequence[str] | None = None,
    *,
    min_states: int = 1,
    names: str = "int",
    labels: bool = False,
    initial_zero: bool = False,
) -> DFA:
    """A complete DFA with up to ``max_states`` states.

    Args:
        max_states, min_states: bounds on the number of states (drawn first).
        events: a fixed alphabet, or ``None`` to draw one with :func:`alphabets`.
        names: ``"int"`` (0..n-1), ``"str"`` ("q0"...) or ``"tuple"`` (("q", i)).
        labels: draw labels from :data:`LABEL_POOL` instead of the default names.
        initial_zero: always start in state 0 (else the initial state is drawn).
    """
    n = draw(st.integers(min_states, max_states))
    alphabet = tuple(events) if events is not None else draw(alphabets())
    k = len(alphabet)
    row = st.lists(st.integers(0, n - 1), min_size=k, max_size=k)
    table = draw(st.lists(row, min_size=n, max_size=n))
    initial = 0 if initial_zero else draw(st.integers(0, n - 1))
    accepting = draw(st.sets(st.integers(0, n - 1), max_size=n))
    state_names: list = list(range(n))
    if names == "str":
        state_names = [f"q{i}" for i in range(n)]
    elif names == "tuple":
        state_names = [("q", i) for i in range(n)]
    state_labels = None
    if labels:
        state_labels = draw(st.lists(st.sampled_from(LABEL_POOL), min_size=n, max_size=n))
    return DFA.from_table(
        table if n and k else [[] for _ in range(n)],
        alphabet,
        initial=initial,
        accepting=accepting,
        states=state_names,
        labels=state_labels,
    )


@st.composite
def dfa_pairs(
    draw: st.DrawFn, max_states: int = 5, same_alphabet: bool = True, **kwargs
) -> tuple[DFA, DFA]:
    """Two DFAs over one drawn alphabet (or over overlapping ones if not ``same_alphabet``)."""
    alphabet = draw(alphabets(max_size=3))
    a = draw(dfas(max_states, alphabet, **kwargs))
    other = alphabet if same_alphabet else draw(alphabets(max_size=3))
    b = draw(dfas(max_states, other, **kwargs))
    return a, b


def words(
    dfa_or_events: DFA | Sequence[str], max_len: int = 6, min_len: int = 0
) -> st.SearchStrategy[tuple[str, ...]]:
    """Words (tuples of event names) over a DFA's alphabet or given events."""
    events = dfa_or_events.events if isinstance(dfa_or_events, DFA) else tuple(dfa_or_events)
    if not events:
        return st.just(())
    return st.lists(st.sampled_from(events), min_size=min_len, max_size=max_len).map(tuple)


# ------------------------------------------------------------ plain references
# Deliberately naive re-implementations (lists and loops, no numpy) that the
# fast algorithms are compared against.
def reference_run(d: DFA, word: Sequence[str], start: int | None = None) -> int:
    """Final state of ``word`` by a plain loop; an event ``d`` lacks is a self-loop."""
    q = d.initial if start is None else start
    rows = d.table.tolist()
    for event in word:
        if event in d.events:
            q = rows[q][d.events.index(event)]
    return q


def reference_accepts(d: DFA, word: Sequence[str], start: int | None = None) -> bool:
    """Whether ``d`` accepts ``word`` (from ``start``), by :func:`reference_run`."""
    return reference_run(d, word, start) in d.accepting


def all_words(events: Sequence[str], max_len: int):
    """Every word of length ``0..max_len`` in shortlex order (events in the given order)."""
    layer: list[tuple[str, ...]] = [()]
    for _ in range(max_len + 1):
        yield from layer
        layer = [(*w, e) for w in layer for e in events]


def reference_bfs_order(d: DFA) -> list[int]:
    """Reachable states in FIFO breadth-first order, events in alphabet order."""
    rows = d.table.tolist()
    order, seen = [d.initial], {d.initial}
    for q in order:
        for target in rows[q]:
            if target not in seen:
                seen.add(target)
                order.append(target)
    return order


def reference_shortest(dfas_: Sequence[DFA], bad) -> tuple[str, ...] | None:
    """Shortlex-least word to a product state where ``bad(states)`` holds, by a plain BFS."""
    events: list[str] = []
    for d in dfas_:
        events += [e for e in d.events if e not in events]
    start = tuple(d.initial for d in dfas_)
    parent = {start: None}
    queue = [start]
    for state in queue:
        if bad(state):
            word = []
            while parent[state] is not None:
                state, event = parent[state]
                word.append(event)
            return tuple(reversed(word))
        for event in events:
            target = tuple(reference_run(d, [event], q) for d, q in zip(dfas_, state, strict=True))
            if target not in parent:
                parent[target] = (state, event)
                queue.append(target)
    return None
