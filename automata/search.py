"""Decision procedures with witnesses: equivalence, inclusion, emptiness.

Algorithm: every procedure is one breadth-first search of the reachable
product (:func:`.product.explore`, vectorized by layer, with parent pointers)
that stops at the first product state that is "bad": acceptance differs
(equivalence), ``a`` accepts and ``b`` does not (inclusion), or the state
accepts (emptiness). Product states are found in shortlex order of their least
access word (events compared in the order of the aligned alphabet, i.e. first
appearance across the operands), so the witness returned is the shortest word,
and among the shortest the lexicographically least: deterministic. With
``by="labels"`` a state is also bad when the two machines' labels (sub-tasks)
differ, so the witness is the first step where the label traces part (Moore
equivalence). Alphabets are aligned by name as in :func:`.product.product`.

:func:`explain` replays a word on both machines, for reports and ``teamdfa diff``.

Examples:
    >>> from teamdfa.automata.dfa import DFA
    >>> even = DFA.from_table([[1], [0]], ["a"], accepting=[0])
    >>> mod4 = DFA.from_table([[1], [2], [3], [0]], ["a"], accepting=[0, 2])
    >>> equivalent(even, mod4)
    True
    >>> find_counterexample(even, DFA.from_table([[1], [2], [0]], ["a"], accepting=[0]))
    ('a', 'a')
    >>> shortest_accepted(DFA.from_table([[1], [2], [2]], ["a"], accepting=[2]))
    ('a', 'a')
"""

from __future__ import annotations

from collections.abc import Hashable
from dataclasses import dataclass
from typing import Literal

import numpy as np

from .dfa import DFA, StateName, Word
from .errors import SpecError
from .product import align, explore

__all__ = [
    "Trace",
    "equivalent",
    "explain",
    "find_counterexample",
    "find_inclusion_counterexample",
    "is_empty",
    "is_subset",
    "shortest_accepted",
]

By = Literal["language", "labels"]


def find_counterexample(a: DFA, b: DFA, by: By = "language") -> Word | None:
    """The shortest (then lexicographically least) word on which ``a`` and ``b`` differ.

    Args:
        a, b: DFAs; alphabets are aligned by name (a missing event self-loops).
        by: ``"language"``: the word is accepted by exactly one of them;
            ``"labels"``: in addition, a word after which their labels differ.

    Returns:
        The word as a tuple of event names, or ``None`` if they are equivalent.

    Examples:
        >>> from teamdfa.automata.dfa import DFA
        >>> a = DFA.from_table([[1, 0], [1, 1]], ["x", "y"], accepting=[1])
        >>> b = DFA.from_table([[0, 1], [1, 1]], ["x", "y"], accepting=[1])
        >>> find_counterexample(a, b)
        ('x',)
        >>> find_counterexample(a, a) is None
        True
    """
    if by not in ("language", "labels"):
        raise SpecError(f"by must be 'language' or 'labels', got {by!r}", item=by)
    accept_a, accept_b = a.accepting_mask(), b.accepting_mask()
    if by == "labels":
        ids: dict[Hashable, int] = {}
        label_a = np.fromiter((ids.setdefault(x, len(ids)) for x in a.labels), np.int64, a.n_states)
        label_b = np.fromiter((ids.setdefault(x, len(ids)) for x in b.labels), np.int64, b.n_states)

        def bad(states: list[np.ndarray]) -> np.ndarray:
            p, q = states
            return (accept_a[p] != accept_b[q]) | (label_a[p] != label_b[q])

    else:

        def bad(states: list[np.ndarray]) -> np.ndarray:
            return accept_a[states[0]] != accept_b[states[1]]

    return _shortest([a, b], bad)


def equivalent(a: DFA, b: DFA, by: By = "language") -> bool:
    """Whether ``a`` and ``b`` accept the same words (and, ``by="labels"``, output the same labels).

    Examples:
        >>> from teamdfa.automata.dfa import DFA
        >>> equivalent(DFA.from_table([[0]], ["a"]), DFA.from_table([[1], [0]], ["a"]))
        True
    """
    return find_counterexample(a, b, by=by) is None


def find_inclusion_counterexample(a: DFA, b: DFA) -> Word | None:
    """The shortest (then least) word accepted by ``a`` but not by ``b``; ``None`` if L(a) ⊆ L(b).

    Examples:
        >>> from teamdfa.automata.dfa import DFA
        >>> everything = DFA.from_table([[0]], ["a"], accepting=[0])
        >>> odd = DFA.from_table([[1], [0]], ["a"], accepting=[1])
        >>> find_inclusion_counterexample(odd, everything) is None
        True
        >>> find_inclusion_counterexample(everything, odd)
        ()
    """
    accept_a, accept_b = a.accepting_mask(), b.accepting_mask()
    return _shortest([a, b], lambda s: accept_a[s[0]] & ~accept_b[s[1]])


def is_subset(a: DFA, b: DFA) -> bool:
    """Whether every word accepted by ``a`` is accepted by ``b``.

    Examples:
        >>> from teamdfa.automata.dfa import DFA
        >>> is_subset(DFA.from_table([[0]], ["a"]), DFA.from_table([[0]], ["a"], accepting=[0]))
        True
    """
    return find_inclusion_counterexample(a, b) is None


def shortest_accepted(d: DFA) -> Word | None:
    """The shortest (then least) word ``d`` accepts, or ``None`` if its language is empty.

    Examples:
        >>> from teamdfa.automata.dfa import DFA
        >>> shortest_accepted(DFA.from_table([[1, 0], [1, 1]], ["x", "y"], accepting=[1]))
        ('x',)
    """
    accepting = d.accepting_mask()
    return _shortest([d], lambda s: accepting[s[0]])


def is_empty(d: DFA) -> bool:
    """Whether ``d`` accepts no word.

    Examples:
        >>> from teamdfa.automata.dfa import DFA
        >>> is_empty(DFA.from_table([[0], [1]], ["a"], accepting=[1]))
        True
    """
    return shortest_accepted(d) is None


@dataclass(frozen=True)
class Trace:
    """A word replayed on two machines, step by step.

    Attributes:
        word: the events, ``len(word) = k``.
        states_a, states_b: the ``k + 1`` state names visited in each machine.
        labels_a, labels_b: the ``k + 1`` labels (sub-tasks) visited.
        accepted_a, accepted_b: whether each machine accepts the word.
        first_difference: the first step ``i`` (0 = before any event) where
            acceptance or label differ, per ``by``; ``None`` if the machines agree
            along the whole word.
    """

    word: Word
    states_a: tuple[StateName, ...]
    states_b: tuple[StateName, ...]
    labels_a: tuple[Hashable, ...]
    labels_b: tuple[Hashable, ...]
    accepted_a: bool
    accepted_b: bool
    first_difference: int | None

    def format(self, names: tuple[str, str] = ("a", "b")) -> str:
        """A human-readable table: one line per step, a ``*`` where the machines differ."""
        lines = [f"word: {' '.join(self.word) if self.word else '(empty)'}"]
        width = max(len(repr(s)) for s in self.states_a)
        for i, (qa, qb) in enumerate(zip(self.states_a, self.states_b, strict=True)):
            event = "" if i == 0 else self.word[i - 1]
            mark = "*" if i == self.first_difference else " "
            lines.append(
                f"{mark} {i:>3} {event:<12} {names[0]}: {qa!r:<{width}}  {names[1]}: {qb!r}"
            )
        lines.append(f"accepted: {names[0]}={self.accepted_a} {names[1]}={self.accepted_b}")
        return "\n".join(lines)


def explain(a: DFA, b: DFA, word: Word, by: By = "language") -> Trace:
    """Replay ``word`` on ``a`` and ``b`` (events missing from a machine self-loop there).

    Examples:
        >>> from teamdfa.automata.dfa import DFA
        >>> a = DFA.from_table([[1], [0]], ["a"], accepting=[0], states=["even", "odd"])
        >>> b = DFA.from_table([[0]], ["a"], accepting=[0], states=["any"])
        >>> t = explain(a, b, find_counterexample(a, b))
        >>> t.states_a, t.states_b, t.first_difference
        (('even', 'odd'), ('any', 'any'), 1)
    """
    word = tuple(word)
    events, (table_a, table_b) = align([a, b])
    lookup = {e: i for i, e in enumerate(events)}
    for event in word:
        if event not in lookup:
            raise SpecError(f"unknown event {event!r} (alphabet: {list(events)})", item=event)
    pa, pb = [a.initial], [b.initial]
    for event in word:
        e = lookup[event]
        pa.append(int(table_a[pa[-1], e]))
        pb.append(int(table_b[pb[-1], e]))
    first = None
    for i, (p, q) in enumerate(zip(pa, pb, strict=True)):
        differs = (p in a.accepting) != (q in b.accepting)
        if by == "labels":
            differs = differs or a.labels[p] != b.labels[q]
        if differs:
            first = i
            break
    return Trace(
        word=word,
        states_a=tuple(a.states[p] for p in pa),
        states_b=tuple(b.states[q] for q in pb),
        labels_a=tuple(a.labels[p] for p in pa),
        labels_b=tuple(b.labels[q] for q in pb),
        accepted_a=pa[-1] in a.accepting,
        accepted_b=pb[-1] in b.accepting,
        first_difference=first,
    )


def _shortest(dfas: list[DFA], bad) -> Word | None:
    """The shortlex-least word leading the product of ``dfas`` into a ``bad`` state."""
    events, tables = align(dfas)
    found = explore(tables, [d.initial for d in dfas], stop=bad, build_table=False)
    if found.hit < 0:
        return None
    return tuple(events[e] for e in found.word(found.hit))
