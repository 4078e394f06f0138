"""Query-based DFA extraction: L* for Moore machines with batched membership queries.

Algorithm: Angluin's L* (1987) in its Moore-machine form (the output of a word is the
sub-task after it), with Rivest & Schapire's (1993) counterexample analysis, as used on
RNNs by Weiss, Goldberg & Yahav (ICML 2018, "Extracting automata from recurrent neural
networks using queries and counterexamples"):

* the observation table has rows = access words ``S`` (pairwise distinct rows, so the
  table is always consistent) and their one-symbol extensions, columns = a prefix-closed
  set of suffixes; an entry is the GRU's label after ``row + column``. Every membership
  query of a round goes to the GRU in ONE batched :meth:`GRUSystem.run_words` call (a
  trie shares prefixes), and answers are cached by word;
* a counterexample ``w`` is analysed in one batched call too: all ``|w| + 1`` words
  ``u_i w[i:]`` (``u_i`` the access word of the hypothesis state after ``w[:i]``) are
  asked at once and the suffix at the first output change is added to the columns;
* equivalence queries go to the spec (:class:`~.sul.SpecOracle`) when one is given, and
  to :class:`AbstractionOracle` otherwise (or to confirm the spec's verdict): a parallel
  exploration of the GRU's hidden states and the hypothesis, with a partition of the
  hidden space (nearest prototype within a distance, per decoded label) refined whenever
  two hidden states in one part are distinguished by the GRU itself; a spec
  counterexample on which the GRU agrees with the hypothesis is recorded as a spec
  disagreement (the GRU differs from its spec there), never learned from.

Examples:
    >>> from teamdfa.automata.dfa import DFA
    >>> from teamdfa.extract.compile import compile_dfa
    >>> from teamdfa.extract.sul import GRUSystem
    >>> spec = DFA.from_table([[1, 0], [2, 0], [2, 2]], ["a", "b"], labels=["p", "p", "q"])
    >>> outcome = lstar_extract(GRUSystem(compile_dfa(spec), None, alphabet=["a", "b"]))
    >>> outcome.dfa.n_states, outcome.dfa.run_labels(["a", "a", "b"])
    (3, ('p', 'p', 'q', 'q'))
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from teamdfa.automata.dfa import DFA, Word
from teamdfa.automata.minimize import minimize
from teamdfa.automata.ops import canonical
from teamdfa.automata.search import find_counterexample

from .cluster import _nearest
from .sul import EquivalenceOracle, ExtractionError, GRUSystem, SpecOracle

__all__ = ["AbstractionOracle", "LStarOutcome", "lstar_extract"]


@dataclass
class LStarOutcome:
    """What :func:`lstar_extract` found (wrapped by :class:`~.extraction.ExtractionResult`)."""

    dfa: DFA
    rounds: int
    """Equivalence queries asked."""
    n_rows: int
    """Access words (states of the last hypothesis)."""
    n_columns: int
    """Distinguishing suffixes (prefix-closed)."""
    spec_disagreements: list[Word] = field(default_factory=list)
    """Spec counterexamples on which the GRU agreed with the hypothesis: words where the
    GRU differs from the spec."""
    abstraction_closed: bool | None = None
    """Whether the last abstraction-oracle exploration closed within its budget (None: not
    used)."""
    abstraction_states: int = 0
    """Parts of the hidden-space partition in the last abstraction exploration."""
    converged: bool = True
    """False when ``max_rounds`` was reached with a counterexample outstanding."""


def lstar_extract(
    system: GRUSystem,
    *,
    spec: DFA | None = None,
    oracle: EquivalenceOracle | None = None,
    confirm: bool = True,
    merge_distance: float = 1e-3,
    max_states: int = 2000,
    max_rounds: int = 50,
    max_rows: int = 256,
) -> LStarOutcome:
    """Learn the GRU's DFA (labels = sub-task names, no accepting states) with L*.

    Args:
        system: the GRU for one command; its alphabet is the learned DFA's.
        spec: answer equivalence queries against this DFA first (labels compared).
        oracle: a custom equivalence oracle (instead of the spec / abstraction).
        confirm: when the spec (or custom oracle) finds no counterexample, also ask the
            abstraction oracle, so the result is the GRU's behaviour, not the spec's.
        merge_distance, max_states: the abstraction oracle's partition radius and budget.
        max_rounds: at most this many equivalence queries.
        max_rows: stop (``converged=False``) once the hypothesis has more states: a GRU
            that drifts on long words is not finite-state and would grow the table forever.
    """
    learner = _Learner(system)
    abstraction = AbstractionOracle(system, merge_distance=merge_distance, max_states=max_states)
    primary: EquivalenceOracle | None = oracle
    if primary is None and spec is not None:
        primary = SpecOracle(spec)
    outcome = LStarOutcome(dfa=learner.hypothesis(), rounds=0, n_rows=0, n_columns=0)
    used_abstraction = False
    for _ in range(max_rounds):
        hypothesis = learner.hypothesis()
        outcome.rounds += 1
        word = None
        if primary is not None:
            word = primary.find_counterexample(hypothesis)
            if word is not None and not learner.is_counterexample(word, hypothesis):
                outcome.spec_disagreements.append(tuple(word))
                primary = None  # the GRU is not its spec: learn the GRU from now on
                word = None
            if word is None and primary is not None and not confirm:
                break
        if word is None:
            used_abstraction = True
            word = abstraction.find_counterexample(hypothesis)
            if word is None:
                break
        learner.process_counterexample(word, hypothesis)
        if len(learner.rows) > max_rows:
            outcome.converged = False
            break
    else:
        outcome.converged = False
    hypothesis = learner.hypothesis()
    dfa = minimize(hypothesis, by="labels")
    outcome.dfa = canonical(dfa.replace(states=tuple(range(dfa.n_states))))
    outcome.n_rows = len(learner.rows)
    outcome.n_columns = len(learner.columns)
    if used_abstraction:
        outcome.abstraction_closed = abstraction.last_closed
        outcome.abstraction_states = abstraction.last_states
    return outcome


class AbstractionOracle:
    """Equivalence queries by exploring the GRU and the hypothesis in parallel (Weiss et al.).

    The hidden space is partitioned into parts (each represented by a prototype hidden
    state; a state belongs to the nearest prototype of its decoded label within
    ``merge_distance``, else opens a new part). Exploring breadth-first from the initial
    state, each part is mapped to the hypothesis state of the first word reaching it.

    * a word after which the GRU's label differs from the hypothesis's is returned;
    * a hidden state whose part maps to another hypothesis state is a conflict: the
      hypothesis's shortest distinguishing suffix is asked from both words; if the GRU
      disagrees with the hypothesis on one of them, that word is returned, else the GRU
      does distinguish the two states and the part is split (a new prototype).

    Returns ``None`` when the exploration closes with no counterexample, or when
    ``max_states`` parts were explored (``last_closed`` then says False).

    Args:
        system: the GRU.
        merge_distance: radius of a part around its prototype (Euclidean).
        max_states: budget of parts explored per query.
    """

    def __init__(
        self, system: GRUSystem, *, merge_distance: float = 1e-3, max_states: int = 2000
    ) -> None:
        self.system = system
        self.threshold = float(merge_distance) ** 2
        self.max_states = int(max_states)
        self.last_closed: bool | None = None
        self.last_states = 0
        self.query_count = 0

    def find_counterexample(self, hypothesis: DFA) -> Word | None:
        """A word where the GRU and ``hypothesis`` differ (labels), or ``None``."""
        self.query_count += 1
        system = self.system
        n_symbols = len(system.events)
        column = np.array([hypothesis.event_index(e) for e in system.events], dtype=np.int64)
        class_of = {name: c for c, name in enumerate(system.subtasks)}
        hyp_label = np.array([class_of.get(str(x), -2) for x in hypothesis.labels])
        distinguishers: dict[tuple[int, int], tuple[int, ...]] = {}

        protos = [system.initial_hidden()]
        proto_label = [int(system.labels(protos[0][None])[0])]
        proto_state = [hypothesis.initial]
        proto_word: list[tuple[int, ...]] = [()]
        if proto_label[0] != hyp_label[hypothesis.initial]:
            return ()
        frontier = [0]
        while frontier:
            if len(protos) >= self.max_states:
                self.last_closed, self.last_states = False, len(protos)
                return None
            sources = np.repeat(frontier, n_symbols)
            symbols = np.tile(np.arange(n_symbols), len(frontier))
            nxt = system.step_symbols(np.stack(protos)[sources], symbols)
            nxt_labels = system.labels(nxt)
            q_next = hypothesis.table[np.asarray(proto_state)[sources], column[symbols]]
            words = [proto_word[s] + (int(a),) for s, a in zip(sources, symbols, strict=True)]
            wrong = np.flatnonzero(nxt_labels != hyp_label[q_next])
            if wrong.size:
                return self._names(words[int(wrong[0])])
            part, _ = _nearest(
                nxt, nxt_labels, np.stack(protos), np.asarray(proto_label), self.threshold
            )
            new_frontier: list[int] = []
            conflicts: list[tuple[int, int]] = []  # (candidate, part)
            for i in range(len(words)):
                c = int(part[i])
                if c < 0:
                    # New part (later candidates within reach join it).
                    c = len(protos)
                    protos.append(nxt[i])
                    proto_label.append(int(nxt_labels[i]))
                    proto_state.append(int(q_next[i]))
                    proto_word.append(words[i])
                    new_frontier.append(c)
                    pending = np.flatnonzero(part < 0)
                    pending = pending[(pending > i) & (nxt_labels[pending] == nxt_labels[i])]
                    close = ((nxt[pending] - nxt[i]) ** 2).sum(1) <= self.threshold
                    part[pending[close]] = c
                elif proto_state[c] != int(q_next[i]):
                    conflicts.append((i, c))
            if conflicts:
                found, split = self._resolve(
                    conflicts, words, q_next, proto_word, proto_state, hypothesis,
                    column, hyp_label, distinguishers,
                )  # fmt: skip
                if found is not None:
                    return self._names(found)
                for i in split:
                    c = len(protos)
                    protos.append(nxt[i])
                    proto_label.append(int(nxt_labels[i]))
                    proto_state.append(int(q_next[i]))
                    proto_word.append(words[i])
                    new_frontier.append(c)
            frontier = new_frontier
        self.last_closed, self.last_states = True, len(protos)
        return None

    def _resolve(
        self, conflicts, words, q_next, proto_word, proto_state, hypothesis, column,
        hyp_label, distinguishers,
    ):  # fmt: skip
        """Ask, in one batch, both words of every conflict extended by the hypothesis's
        distinguishing suffix; a disagreement is a counterexample, else split the part."""
        queries: list[tuple[int, ...]] = []
        for i, c in conflicts:
            suffix = self._distinguisher(hypothesis, int(q_next[i]), proto_state[c], column,
                                         distinguishers)  # fmt: skip
            queries += [words[i] + suffix, proto_word[c] + suffix]
        got = self._run(queries)
        index_of_symbol = column
        for k, word in enumerate(queries):
            states = hypothesis.run_batch(index_of_symbol[np.asarray(word, dtype=np.int64)][None])
            expected = hyp_label[states[0]]
            differ = np.flatnonzero(got[k, : len(word) + 1] != expected)
            if differ.size:
                return word[: int(differ[0])], []
        # The GRU separates each conflicting pair as the hypothesis does: split the parts,
        # one new part per distinct candidate (the first of each is the prototype).
        split, seen = [], set()
        for i, _c in conflicts:
            key = (words[i][:-1], q_next[i])
            if key not in seen:
                seen.add(key)
                split.append(i)
        return None, split

    def _distinguisher(self, hypothesis, p, q, column, cache) -> tuple[int, ...]:
        key = (min(p, q), max(p, q))
        if key not in cache:
            a = hypothesis.replace(initial=p, accepting=frozenset(),
                                   labels=tuple(str(x) for x in hypothesis.labels))  # fmt: skip
            b = a.replace(initial=q)
            word = find_counterexample(a, b, by="labels")
            if word is None:  # pragma: no cover - hypotheses are minimal-by-construction
                raise ExtractionError(f"hypothesis states {p} and {q} are not distinguishable")
            symbol_of = {hypothesis.events[int(col)]: s for s, col in enumerate(column)}
            cache[key] = tuple(symbol_of[e] for e in word)
        return cache[key]

    def _run(self, words: list[tuple[int, ...]]) -> np.ndarray:
        longest = max(len(w) for w in words)
        codes = np.full((len(words), longest), -1, dtype=np.int64)
        for row, word in enumerate(words):
            codes[row, : len(word)] = self.system.alphabet_codes[list(word)]
        return self.system.run_words(codes)

    def _names(self, word: tuple[int, ...]) -> Word:
        return tuple(self.system.events[s] for s in word)


class _Learner:
    """The observation table and its cache of GRU answers."""

    def __init__(self, system: GRUSystem) -> None:
        self.system = system
        self.symbol_index = {e: i for i, e in enumerate(system.events)}
        self.cache: dict[tuple[int, ...], int] = {}
        self.rows: list[tuple[int, ...]] = [()]
        self.columns: list[tuple[int, ...]] = [()]
        self._column_set = {()}
        self._hidden = system.initial_hidden()[None]  # (n_cached, H)
        self._hidden_of: dict[tuple[int, ...], int] = {(): 0}
        self._row_of: dict[tuple[int, ...], int] = {}
        self._stale = True

    # ------------------------------------------------------------------- queries
    def ask(self, words: list[tuple[int, ...]]) -> None:
        """Query the uncached words in one batched call; cache every prefix's label.

        Each word continues from the hidden state of its longest cached prefix (kept from
        earlier rounds), so a prefix is never stepped twice.
        """
        missing = list(dict.fromkeys(w for w in words if w not in self.cache))
        if not missing:
            return
        hidden_of = self._hidden_of
        starts = np.empty(len(missing), dtype=np.int64)
        remainders = []
        for row, word in enumerate(missing):
            k = len(word) - 1
            while k > 0 and word[:k] not in hidden_of:
                k -= 1
            starts[row] = hidden_of.get(word[:k], 0)
            remainders.append(word[k:])
        longest = max(len(r) for r in remainders)
        codes = np.full((len(missing), longest), -1, dtype=np.int64)
        for row, rest in enumerate(remainders):
            codes[row, : len(rest)] = self.system.alphabet_codes[list(rest)]
        used, start_index = np.unique(starts, return_inverse=True)
        labels, hidden = self.system.run_words(
            codes, return_hidden=True, start=self._hidden[used], start_index=start_index
        )
        labels = labels.tolist()
        cache = self.cache
        new_hidden = []
        for row, (word, rest) in enumerate(zip(missing, remainders, strict=True)):
            offset = len(word) - len(rest)
            trace = labels[row]
            for k in range(len(rest) + 1):
                prefix = word[: offset + k]
                cache[prefix] = trace[k]
                if prefix not in hidden_of:
                    hidden_of[prefix] = len(self._hidden) + len(new_hidden)
                    new_hidden.append(hidden[row, k])
        if new_hidden:
            self._hidden = np.concatenate([self._hidden, np.stack(new_hidden)])

    def row(self, word: tuple[int, ...]) -> tuple[int, ...]:
        cache = self.cache
        return tuple(cache[word + c] for c in self.columns)

    # ---------------------------------------------------------------- the table
    def hypothesis(self) -> DFA:
        """Close the table (adding rows) and return its hypothesis DFA."""
        if not self._stale:
            return self._hypothesis
        n_symbols = len(self.system.events)
        long_columns = [c for c in self.columns if not any(
            len(d) > len(c) and d[: len(c)] == c for d in self.columns)]  # fmt: skip
        while True:
            extensions = [(*r, a) for r in self.rows for a in range(n_symbols)]
            self.ask([w + c for w in self.rows + extensions for c in long_columns])
            self._row_of = {}
            for index, r in enumerate(self.rows):
                self._row_of.setdefault(self.row(r), index)
            added = False
            for word in extensions:
                signature = self.row(word)
                if signature not in self._row_of:
                    self._row_of[signature] = len(self.rows)
                    self.rows.append(word)
                    added = True
            if not added:
                break
        table = np.array(
            [[self._row_of[self.row((*r, a))] for a in range(n_symbols)] for r in self.rows],
            dtype=np.int64,
        ).reshape(len(self.rows), n_symbols)
        subtasks = self.system.subtasks
        self._hypothesis = DFA._unchecked(
            events=self.system.events,
            states=tuple(range(len(self.rows))),
            table=table,
            initial=0,
            accepting=frozenset(),
            labels=tuple(subtasks[self.cache[r]] for r in self.rows),
        )
        self._stale = False
        return self._hypothesis

    def is_counterexample(self, word: Word, hypothesis: DFA) -> bool:
        """Whether the GRU's labels along ``word`` differ from the hypothesis's."""
        symbols = self._symbols(word)
        self.ask([symbols])
        return self._first_difference(symbols, hypothesis) is not None

    def process_counterexample(self, word: Word, hypothesis: DFA) -> None:
        """Rivest-Schapire: add the suffix where the outputs of ``u_i w[i:]`` change."""
        symbols = self._symbols(word)
        self.ask([symbols])
        end = self._first_difference(symbols, hypothesis)
        if end is None:
            raise ExtractionError(f"{tuple(word)!r} is not a counterexample for the GRU")
        symbols = symbols[:end]
        states = hypothesis.run_batch(np.asarray(symbols, dtype=np.int64)[None])[0]
        candidates = [self.rows[int(states[i])] + symbols[i:] for i in range(end + 1)]
        self.ask(candidates)
        outputs = [self.cache[w] for w in candidates]
        added = False
        for i in range(end):
            if outputs[i] != outputs[i + 1]:
                added = self._add_column(symbols[i + 1 :])
                if added:
                    break
        if not added:
            # Cannot happen for a closed table (o_0 != o_end); kept as a safe fallback.
            for i in range(end + 1):
                added |= self._add_column(symbols[i:])
        self._stale = True

    # ------------------------------------------------------------------ helpers
    def _add_column(self, suffix: tuple[int, ...]) -> bool:
        added = False
        for k in range(1, len(suffix) + 1):
            if suffix[:k] not in self._column_set:
                self._column_set.add(suffix[:k])
                self.columns.append(suffix[:k])
                added = True
        return added

    def _symbols(self, word: Word) -> tuple[int, ...]:
        try:
            return tuple(self.symbol_index[e] for e in word)
        except KeyError as error:
            raise ExtractionError(
                f"counterexample event {error.args[0]!r} is not in the alphabet "
                f"{list(self.system.events)}"
            ) from None

    def _first_difference(self, symbols: tuple[int, ...], hypothesis: DFA) -> int | None:
        """Length of the shortest prefix of ``symbols`` where the labels differ, or None."""
        states = hypothesis.run_batch(np.asarray(symbols, dtype=np.int64)[None])[0]
        subtasks = self.system.subtasks
        for k in range(len(symbols) + 1):
            if subtasks[self.cache[symbols[:k]]] != str(hypothesis.labels[states[k]]):
                return k
        return None
