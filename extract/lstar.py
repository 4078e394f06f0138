"""Query-based DFA extraction: L* for Moore machines with batched membership queries.

Algorithm: Angluin's L* (1987) in its Moore-machine form (the output of a word is the
sub-task after it), with Rivest & Schapire's (1993) counterexample analysis, as used on
RNNs by Weiss, Goldberg & Yahav (ICML 2018, "Extracting automata from recurrent neural
networks using queries and counterexamples"):

* the observation table has rows = access words ``S`` (pairwise distinct rows, so the
  table is always consistent) and their one-symbol extensions, columns = a prefix-closed
  set of suffixes; an entry is the GRU's label after ``row + column``. Answers live in a
  trie of words (:class:`_Trie`): a word's hidden state is computed once, from its
  parent's, so every table cell costs at most one GRU step, and a batch of words costs
  one batched GRU step per depth (:meth:`GRUSystem.step_labels`);
* a counterexample ``w`` is analysed in one batch too: all ``|w| + 1`` words
  ``u_i w[i:]`` (``u_i`` the access word of the hypothesis state after ``w[:i]``) are
  asked at once and the suffix at the first output change is added to the columns;
* equivalence queries go to the spec (:class:`~.sul.SpecOracle`) when one is given, and
  to :class:`AbstractionOracle` otherwise (or to confirm the spec's verdict): a parallel
  exploration of the GRU's hidden states and the hypothesis, with a partition of the
  hidden space (nearest prototype within a distance, per decoded label) refined whenever
  two hidden states in one part are distinguished by the GRU itself; a spec
  counterexample on which the GRU agrees with the hypothesis is recorded as a spec
  disagreement (the GRU differs from its spec there), never learned from.

Speculative membership queries: with a spec as the oracle, the answers are first
*predicted* by running the spec, and once the spec has no counterexample left, every word
asked is run on the GRU at once (one batched step per depth of the trie). L* is
deterministic given its answers, so when the GRU gave every predicted answer the run is
exactly the run on the GRU's answers (same tables, hypotheses, counterexamples, queries
and GRU steps), in a handful of GRU calls instead of a few per round; when it did not,
learning restarts on the GRU's answers (the computed states are kept). Every answer the
result rests on is the GRU's, in the GRU's dtype (float64 by default).

Examples:
    >>> from teamdfa.automata.dfa import DFA
    >>> from teamdfa.extract.compile import compile_dfa
    >>> from teamdfa.extract.sul import GRUSystem
    >>> spec = DFA.from_table([[1, 0], [2, 0], [2, 2]], ["a", "b"], labels=["p", "p", "q"])
    >>> outcome = lstar_extract(GRUSystem(compile_dfa(spec), None, alphabet=["a", "b"]))
    >>> outcome.dfa.n_states, outcome.dfa.run_labels(["a", "a", "b"])
    (3, ('p', 'p', 'q', 'q'))
    >>> system = GRUSystem(compile_dfa(spec), None, alphabet=["a", "b"])
    >>> lstar_extract(system, spec=spec).dfa == outcome.dfa  # predicted, then confirmed
    True
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np
from teamdfa.automata.dfa import DFA, Word
from teamdfa.automata.search import find_counterexample

from .cluster import _leaders, _nearest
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
        spec: answer equivalence queries against this DFA first (labels compared); with
            no custom ``oracle`` and labels that are sub-tasks of the GRU, it also
            predicts the membership answers, all confirmed on the GRU (module doc).
        oracle: a custom equivalence oracle (instead of the spec / abstraction).
        confirm: when the spec (or custom oracle) finds no counterexample, also ask the
            abstraction oracle, so the result is the GRU's behaviour, not the spec's.
        merge_distance, max_states: the abstraction oracle's partition radius and budget.
        max_rounds: at most this many equivalence queries.
        max_rows: stop (``converged=False``) once the hypothesis has more states: a GRU
            that drifts on long words is not finite-state and would grow the table forever.
    """
    abstraction = AbstractionOracle(system, merge_distance=merge_distance, max_states=max_states)
    # With the spec as the oracle, membership answers are first predicted by the spec and
    # then confirmed on the GRU all at once (one batched step per depth of the trie); if
    # the GRU disagrees anywhere, learning restarts on the GRU's answers (kept in the trie).
    predict = (
        oracle is None
        and spec is not None
        and {str(x) for x in spec.labels} <= set(system.subtasks)
    )
    trie = _Trie(system, predictor=spec if predict else None)
    while True:
        learner = _Learner(system, trie)
        primary: EquivalenceOracle | None = oracle
        if primary is None and spec is not None:
            primary = SpecOracle(spec)
        outcome = _learn(learner, primary, abstraction, confirm, max_rounds, max_rows)
        if outcome is not None:
            break
        # The GRU disagreed with a prediction: learn again from its answers.
    return outcome


def _learn(
    learner: _Learner,
    primary: EquivalenceOracle | None,
    abstraction: AbstractionOracle,
    confirm: bool,
    max_rounds: int,
    max_rows: int,
) -> LStarOutcome | None:
    """The L* loop; ``None`` when the trie's predicted answers were not the GRU's."""
    trie = learner.trie
    outcome = LStarOutcome(dfa=learner.hypothesis(), rounds=0, n_rows=0, n_columns=0)
    used_abstraction = False
    for _ in range(max_rounds):
        hypothesis = learner.hypothesis()
        outcome.rounds += 1
        word = None
        if primary is not None:
            word = primary.find_counterexample(hypothesis)
            if word is None and not trie.confirm():
                return None
            if word is not None and not learner.process_counterexample(word, hypothesis):
                if not trie.confirm():  # pragma: no cover - predictions follow the spec
                    return None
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
            if not learner.process_counterexample(word, hypothesis):
                raise ExtractionError(f"{tuple(word)!r} is not a counterexample for the GRU")
        if len(learner.rows) > max_rows:
            outcome.converged = False
            break
    else:
        outcome.converged = False
    if not trie.confirm():
        return None
    # Distinct rows are distinguishable and every row is reachable by its access word:
    # the hypothesis is minimal already; renumber it breadth-first.
    outcome.dfa = _breadth_first(learner.hypothesis())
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
            # Candidates no part holds open new parts, greedily in order: the first one
            # is a prototype and later ones within reach (same label) join it.
            unassigned = np.flatnonzero(part < 0)
            leader = _leaders(nxt, nxt_labels, unassigned, self.threshold)
            leaders = unassigned[leader == unassigned]
            new_frontier = list(range(len(protos), len(protos) + leaders.size))
            part[unassigned] = len(protos) + np.searchsorted(leaders, leader)
            for i in leaders.tolist():
                protos.append(nxt[i])
                proto_label.append(int(nxt_labels[i]))
                proto_state.append(int(q_next[i]))
                proto_word.append(words[i])
            # A candidate in a part mapped to another hypothesis state is a conflict.
            differs = np.asarray(proto_state)[part] != q_next
            differs[leaders] = False
            conflicts = [(i, int(part[i])) for i in np.flatnonzero(differs).tolist()]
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


def _breadth_first(d: DFA) -> DFA:
    """``d`` (every state reachable) with states renumbered ``0..n-1`` in breadth-first
    order from the initial state, successors in alphabet order (as :func:`canonical`)."""
    table = d.table.tolist()
    order = [d.initial]
    number = {d.initial: 0}
    for state in order:
        for succ in table[state]:
            if succ not in number:
                number[succ] = len(order)
                order.append(succ)
    if len(order) != d.n_states:  # pragma: no cover - hypotheses are reachable by construction
        raise ExtractionError(f"hypothesis has {d.n_states - len(order)} unreachable states")
    renumbered = np.array([[number[s] for s in table[q]] for q in order], dtype=np.int64)
    return DFA._unchecked(
        events=d.events,
        states=tuple(range(len(order))),
        table=renumbered.reshape(len(order), d.n_events),
        initial=0,
        accepting=frozenset(),
        labels=tuple(d.labels[q] for q in order),
    )


class _Trie:
    """Every word whose label is known: a trie of decoded labels (and GRU hidden states).

    Node 0 is the empty word; ``children[node][symbol]`` is the node of ``word + (symbol,)``
    (``-1``: not computed yet). A word's state is computed once, from its parent's, so
    every cell of the observation table costs at most one GRU step, and a batch of words
    costs one batched GRU step per depth. The bookkeeping is plain Python lists: tables
    hold tens to thousands of cells, where a numpy call costs more than the loop it saves.

    With a ``predictor`` (a spec), labels are *predicted* by running the spec instead of
    the GRU; :meth:`confirm` then computes every node on the GRU, one batched step per
    depth of the trie, and replaces the predictions by the GRU's labels.
    """

    def __init__(self, system: GRUSystem, predictor: DFA | None = None) -> None:
        self.system = system
        self.n_symbols = len(system.events)
        self.children: list[list[int]] = [[-1] * self.n_symbols]
        self.parent: list[int] = [-1]
        self.symbol: list[int] = [-1]
        self.depth: list[int] = [0]
        self.label: list[int] = [0]
        self.hidden: np.ndarray | None = None
        self.predicting = predictor is not None
        system.record_queries(1)  # the empty word's label (the root's)
        if predictor is None:
            self.label[0] = self._start_gru()
        else:
            self._spec_table, self._spec_class, initial = _aligned_predictor(system, predictor)
            self.spec_state: list[int] = [initial]
            self.label[0] = self._spec_class[initial]

    def walk(self, starts: list[int], words: list[tuple[int, ...]]) -> list[list[int]]:
        """The nodes along many words (``starts[b]`` then one node per symbol of
        ``words[b]``), computing the missing ones; new words are counted as queries."""
        size_before = len(self.label)
        paths = [[start] for start in starts]
        children = self.children
        if self.predicting:
            for path, word in zip(paths, words, strict=True):
                node = path[0]
                for symbol in word:
                    succ = children[node][symbol]
                    if succ < 0:
                        succ = self._predict(node, symbol)
                    path.append(succ)
                    node = succ
        else:
            longest = max(map(len, words), default=0)
            for t in range(longest):
                pending: dict[tuple[int, int], list[list[int]]] = {}
                for path, word in zip(paths, words, strict=True):
                    if t < len(word):
                        succ = children[path[-1]][word[t]]
                        if succ >= 0:
                            path.append(succ)
                        else:
                            pending.setdefault((path[-1], word[t]), []).append(path)
                if pending:
                    for waiting, succ in zip(
                        pending.values(), self._step(list(pending)), strict=True
                    ):
                        for path in waiting:
                            path.append(succ)
        if len(self.label) > size_before:
            # A query is a distinct word whose state was not known before.
            self.system.record_queries(len({p[-1] for p in paths if p[-1] >= size_before}))
        return paths

    def confirm(self) -> bool:
        """Compute every node on the GRU (one batched step per depth) and keep the GRU's
        labels; whether they all equal the predicted ones."""
        if not self.predicting:
            return True
        depth = np.array(self.depth, dtype=np.int64)
        order = np.argsort(depth, kind="stable")
        bounds = np.searchsorted(depth[order], np.arange(1, int(depth[order[-1]]) + 2)).tolist()
        parent = np.array(self.parent, dtype=np.int64)
        codes = self.system.alphabet_codes[np.array(self.symbol, dtype=np.int64)]
        labels = np.empty(depth.size, dtype=np.int64)
        labels[0] = self._start_gru()
        hidden = self.hidden
        for lo, hi in itertools.pairwise(bounds):
            ids = order[lo:hi]
            hidden[ids], labels[ids] = self.system.step_labels(hidden[parent[ids]], codes[ids])
        predicted, self.label = self.label, labels.tolist()
        self.predicting = False
        return self.label == predicted

    def _start_gru(self) -> int:
        """Allocate the hidden states (the root's set); returns the root's GRU label."""
        initial = self.system.initial_hidden()
        self.hidden = np.empty((max(256, 2 * len(self.parent)), initial.size), dtype=initial.dtype)
        self.hidden[0] = initial
        return int(self.system.labels(initial[None])[0])

    def _new(self, parent: int, symbol: int) -> int:
        node = len(self.parent)
        self.children[parent][symbol] = node
        self.children.append([-1] * self.n_symbols)
        self.parent.append(parent)
        self.symbol.append(symbol)
        self.depth.append(self.depth[parent] + 1)
        return node

    def _predict(self, parent: int, symbol: int) -> int:
        node = self._new(parent, symbol)
        state = self._spec_table[self.spec_state[parent]][symbol]
        self.spec_state.append(state)
        self.label.append(self._spec_class[state])
        return node

    def _step(self, pairs: list[tuple[int, int]]) -> list[int]:
        """New nodes for the (parent, symbol) pairs (all missing): one batched GRU step."""
        parents = np.array([p for p, _ in pairs], dtype=np.int64)
        symbols = np.array([a for _, a in pairs], dtype=np.int64)
        hidden, labels = self.system.step_labels(
            self.hidden[parents], self.system.alphabet_codes[symbols]
        )
        created = [self._new(p, a) for p, a in pairs]
        end = created[-1] + 1
        if end > self.hidden.shape[0]:
            grown = np.empty((2 * end, self.hidden.shape[1]), dtype=self.hidden.dtype)
            grown[: created[0]] = self.hidden[: created[0]]
            self.hidden = grown
        self.hidden[created[0] : end] = hidden
        self.label.extend(labels.tolist())
        return created


def _aligned_predictor(system: GRUSystem, spec: DFA) -> tuple[list[list[int]], list[int], int]:
    """The spec's table over the system's symbols (symbols the spec lacks self-loop, as in
    :class:`SpecOracle`), its states' label classes (``-2``: not a sub-task of the GRU)
    and its initial state."""
    own = spec._event_lookup()
    loops = np.arange(spec.n_states, dtype=np.int64)
    columns = [spec.table[:, own[e]] if e in own else loops for e in system.events]
    table = np.stack(columns, axis=1).tolist()
    class_of = {name: c for c, name in enumerate(system.subtasks)}
    classes = [class_of.get(str(x), -2) for x in spec.labels]
    return table, classes, spec.initial


class _Learner:
    """The observation table over a trie of answers.

    Rows are access words (trie nodes, pairwise distinct signatures), columns a
    prefix-closed suffix list; every row and one-symbol extension ("table node") keeps
    its signature, the labels after ``node + column`` for every column.
    """

    def __init__(self, system: GRUSystem, trie: _Trie) -> None:
        self.system = system
        self.n_symbols = len(system.events)
        self.symbol_index = {e: i for i, e in enumerate(system.events)}
        self.trie = trie
        self.rows: list[int] = [0]  # trie nodes of the access words
        self.columns: list[tuple[int, ...]] = [()]
        self._column_set = {()}
        self._maximal: list[tuple[int, ...]] = [()]  # columns that no column extends
        self._signature: dict[int, list[int]] = {0: [trie.label[0]]}  # table node -> labels
        self._expanded = 0  # self.rows[:_expanded] have their extensions in the table
        self._layout()
        self._stale = True
        self._hypothesis: DFA | None = None

    # ---------------------------------------------------------------- the table
    def hypothesis(self) -> DFA:
        """Close the table (adding rows) and return its hypothesis DFA."""
        if not self._stale:
            return self._hypothesis
        children, signature = self.trie.children, self._signature
        while True:
            if self._expanded < len(self.rows):
                self._expand(self.rows[self._expanded :])
                self._expanded = len(self.rows)
            row_of = {tuple(signature[r]): i for i, r in enumerate(self.rows)}
            targets = []
            added = False
            for r in list(self.rows):
                for succ in children[r]:
                    key = tuple(signature[succ])
                    row = row_of.get(key)
                    if row is None:
                        row = row_of[key] = len(self.rows)
                        self.rows.append(succ)
                        added = True
                    targets.append(row)
            if not added:
                break
        table = np.array(targets, dtype=np.int64).reshape(len(self.rows), self.n_symbols)
        subtasks, label = self.system.subtasks, self.trie.label
        self._hypothesis = DFA._unchecked(
            events=self.system.events,
            states=tuple(range(len(self.rows))),
            table=table,
            initial=0,
            accepting=frozenset(),
            labels=tuple(subtasks[label[r]] for r in self.rows),
        )
        self._stale = False
        return self._hypothesis

    def process_counterexample(self, word: Word, hypothesis: DFA) -> bool:
        """Rivest-Schapire: add the suffix where the outputs of ``u_i w[i:]`` change.

        All ``|w| + 1`` words ``u_i w[i:]`` (``u_i`` the access word of the hypothesis
        state after ``w[:i]``; ``u_0 w = w``) are asked in one batch. Returns False (and
        learns nothing) when the answers agree with ``hypothesis`` along ``word``.
        """
        symbols = self._symbols(word)
        table = hypothesis.table.tolist()
        states = [hypothesis.initial]
        for symbol in symbols:
            states.append(table[states[-1]][symbol])
        starts = [self.rows[q] for q in states]
        paths = self.trie.walk(starts, [symbols[i:] for i in range(len(symbols) + 1)])
        label = self.trie.label
        end = next((k for k, (node, start) in enumerate(zip(paths[0], starts, strict=True))
                    if label[node] != label[start]), None)  # fmt: skip
        if end is None:
            return False
        # o_i: the label after u_i w[i:end]; o_0 != o_end (the hypothesis's label).
        outputs = [label[paths[i][end - i]] for i in range(end + 1)]
        added = False
        for i in range(end):
            if outputs[i] != outputs[i + 1]:
                added = self._add_column(symbols[i + 1 : end])
                if added:
                    break
        if not added:
            # Cannot happen for a closed table (o_0 != o_end); kept as a safe fallback.
            for i in range(end + 1):
                added |= self._add_column(symbols[i:end])
        self._stale = True
        return True

    # ------------------------------------------------------------------ helpers
    def _layout(self) -> None:
        """The words ``(symbol,) + maximal column`` asked for a new row, and which word
        and depth give each column's cell."""
        where: dict[tuple[int, ...], int] = {}
        for m, column in enumerate(self._maximal):
            for k in range(len(column) + 1):
                where.setdefault(column[:k], m)
        self._cell_of = [(where[c], len(c) + 1) for c in self.columns]

    def _expand(self, rows: list[int]) -> None:
        """Put the extensions of ``rows`` in the table: one walk over ``row + symbol +
        maximal column`` for every row, symbol and maximal column."""
        maximal, n_maximal = self._maximal, len(self._maximal)
        words = [(a, *m) for a in range(self.n_symbols) for m in maximal]
        paths = self.trie.walk([r for r in rows for _ in words], words * len(rows))
        label, signature, cell_of = self.trie.label, self._signature, self._cell_of
        for k in range(0, len(paths), n_maximal):
            node = paths[k][1]
            if node not in signature:
                signature[node] = [label[paths[k + m][t]] for m, t in cell_of]

    def _add_column(self, suffix: tuple[int, ...]) -> bool:
        new = [suffix[:k] for k in range(1, len(suffix) + 1) if suffix[:k] not in self._column_set]
        if not new:
            return False
        for column in new:
            self._column_set.add(column)
            self.columns.append(column)
        # ``suffix`` now ends a chain of columns: it is maximal, its prefixes are not.
        self._maximal = [c for c in self._maximal if suffix[: len(c)] != c] + [suffix]
        self._layout()
        nodes = list(self._signature)
        paths = self.trie.walk(nodes, [suffix] * len(nodes))
        label, lengths = self.trie.label, [len(c) for c in new]
        for node, path in zip(nodes, paths, strict=True):
            self._signature[node].extend(label[path[k]] for k in lengths)
        return True

    def _symbols(self, word: Word) -> tuple[int, ...]:
        try:
            return tuple(self.symbol_index[e] for e in word)
        except KeyError as error:
            raise ExtractionError(
                f"counterexample event {error.args[0]!r} is not in the alphabet "
                f"{list(self.system.events)}"
            ) from None
