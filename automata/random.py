"""Seeded random DFAs, chains and counters, and batched random words.

All generators take an explicit ``seed`` and use :func:`numpy.random.default_rng`,
so a (size, seed) pair names one automaton. ``events`` is either a sequence of
event names or a count ``k`` (events ``"e0"``, ..., ``"e{k-1}"``).

* :func:`random_dfa`: uniformly random complete transition table, each state
  accepting with probability ``accept_prob``: the usual benchmark family.
* :func:`random_chain`: ``n`` states in a line; on a random non-empty subset of
  the events a state advances, otherwise it stays; only the last state accepts.
  Minimal, with ``n`` Moore rounds needed: the worst case of round-based
  refinement.
* :func:`random_counter`: counter modulo ``n`` on the first event, reset on the
  second, other events self-loop; accepting at 0. Also minimal.
* :func:`random_words`: ``(n, length)`` random event indices (a random walk of
  length ``length`` in any complete DFA over these events), or tuples of names.

Examples:
    >>> d = random_dfa(50, 3, seed=1)
    >>> d.n_states, d.events
    (50, ('e0', 'e1', 'e2'))
    >>> random_dfa(50, 3, seed=1) == d
    True
    >>> random_words(d, 2, 4, seed=0).shape
    (2, 4)
    >>> len(random_words(d, 2, 4, seed=0, names=True)[0])
    4
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .dfa import DFA
from .errors import SpecError

__all__ = ["random_chain", "random_counter", "random_dfa", "random_words"]


def random_dfa(
    n_states: int,
    events: int | Sequence[str],
    *,
    seed: int,
    accept_prob: float = 0.5,
) -> DFA:
    """A random complete DFA: every successor uniform, each state accepting w.p. ``accept_prob``.

    States are named ``0..n_states-1``; state 0 is initial.

    Examples:
        >>> random_dfa(4, ["a", "b"], seed=3).table.shape
        (4, 2)
    """
    names = _events(events)
    n = _positive(n_states)
    rng = np.random.default_rng(seed)
    table = rng.integers(0, n, size=(n, len(names)), dtype=np.int32)
    accepting = np.flatnonzero(rng.random(n) < accept_prob)
    return DFA._unchecked(
        events=names,
        states=tuple(range(n)),
        table=table,
        initial=0,
        accepting=frozenset(accepting.tolist()),
    )


def random_chain(n_states: int, events: int | Sequence[str], *, seed: int) -> DFA:
    """A chain ``0 -> 1 -> ... -> n-1``: each state advances on a random non-empty event subset.

    Other events self-loop; the last state loops on everything and is the only
    accepting state. The chain is minimal: state ``i`` needs ``n-1-i`` steps.

    Examples:
        >>> c = random_chain(5, 2, seed=0)
        >>> c.n_states, sorted(c.accepting)
        (5, [4])
    """
    names = _events(events)
    n = _positive(n_states)
    k = len(names)
    if k == 0:
        raise SpecError("a chain needs at least one event")
    rng = np.random.default_rng(seed)
    advance = rng.random((n, k)) < 0.5
    advance[np.arange(n), rng.integers(0, k, size=n)] = True
    index = np.arange(n, dtype=np.int32)[:, None]
    table = np.where(advance, index + 1, index).astype(np.int32)
    table[n - 1, :] = n - 1
    return DFA._unchecked(
        events=names, states=tuple(range(n)), table=table, initial=0, accepting=frozenset([n - 1])
    )


def random_counter(n_states: int, events: int | Sequence[str], *, seed: int = 0) -> DFA:
    """Counter modulo ``n``: first event increments, second (if any) resets, others self-loop.

    Accepting exactly at 0. ``seed`` shuffles the state numbering (the
    initial state stays 0), so counters of one size differ only in layout.

    Examples:
        >>> c = random_counter(3, ["inc", "reset"], seed=0)
        >>> c.accepts(["inc"] * 3), c.accepts(["inc", "reset"]), c.accepts(["inc"])
        (True, True, False)
    """
    names = _events(events)
    n = _positive(n_states)
    if not names:
        raise SpecError("a counter needs at least one event")
    rng = np.random.default_rng(seed)
    layout = np.concatenate([[0], 1 + rng.permutation(n - 1)]).astype(np.int64)  # value -> row
    table = np.empty((n, len(names)), dtype=np.int32)
    table[layout, :] = layout[:, None]
    table[layout, 0] = layout[(np.arange(n) + 1) % n]
    if len(names) > 1:
        table[layout, 1] = layout[0]
    return DFA._unchecked(
        events=names, states=tuple(range(n)), table=table, initial=0, accepting=frozenset([0])
    )


def random_words(
    d_or_events: DFA | int | Sequence[str],
    n: int,
    length: int,
    *,
    seed: int,
    names: bool = False,
) -> np.ndarray | list[tuple[str, ...]]:
    """``n`` random words of ``length`` events, uniform over the alphabet.

    Args:
        d_or_events: a DFA (its alphabet) or events.
        n: batch size; length: word length.
        names: return a list of tuples of event names instead of indices.

    Returns:
        ``(n, length)`` int64 event indices (batch-first), or ``n`` name tuples.

    Examples:
        >>> random_words(["a", "b"], 3, 2, seed=0, names=True)
        [('b', 'b'), ('b', 'a'), ('a', 'a')]
    """
    events = d_or_events.events if isinstance(d_or_events, DFA) else _events(d_or_events)
    if n < 0 or length < 0:
        raise SpecError(f"need n >= 0 and length >= 0, got n={n}, length={length}")
    if not events and length:
        raise SpecError("cannot draw non-empty words over an empty alphabet")
    rng = np.random.default_rng(seed)
    words = rng.integers(0, max(len(events), 1), size=(n, length), dtype=np.int64)
    if not names:
        return words
    return [tuple(events[i] for i in row) for row in words.tolist()]


def _events(events: int | Sequence[str]) -> tuple[str, ...]:
    if isinstance(events, int | np.integer):
        if events < 0:
            raise SpecError(f"number of events must be >= 0, got {events}")
        return tuple(f"e{i}" for i in range(int(events)))
    names = tuple(events)
    if len(set(names)) != len(names):
        raise SpecError(f"duplicate event names in {list(names)}")
    return names


def _positive(n: int) -> int:
    if int(n) < 1:
        raise SpecError(f"need at least one state, got {n}")
    return int(n)
