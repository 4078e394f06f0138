"""Black boxes behind two small interfaces: systems under learning and equivalence oracles.

A *system under learning* (:class:`SystemUnderLearning`) answers one word at a time
(``reset`` then ``step(event) -> label``) and counts what it was asked. An *equivalence
oracle* (:class:`EquivalenceOracle`) answers ``find_counterexample(hypothesis)`` with a word
on which the hypothesis is wrong, or ``None``. (After AALpy's ``base/SUL.py`` and
``base/Oracle.py``.)

:class:`GRUSystem` is the trained (or compiled) distiller GRU for one command, with a
batched white-box API on top of the classic one: hidden states, one batched cell step for
many states, decoded labels, and :meth:`GRUSystem.run_words` for many words at once
(prefixes shared through a trie, so a prefix is stepped once). Computation is in float64 by
default: verdicts are replayed in float64, since batched and unbatched float32 runs can
differ near decision boundaries.

Step convention (shared with :mod:`teamdfa.extract.model`): the GRU starts from
``x_init`` and first reads ``"No event"``; the state after that step is
:meth:`GRUSystem.initial_hidden`, whose label is the initial sub-task. A word
``(w1, ..., wn)`` then gives ``n + 1`` labels, exactly as ``dfa.run_labels(word)``.

Oracles: :class:`SpecOracle` compares a hypothesis with a spec DFA (the shortlex-least
witness of :func:`teamdfa.automata.search.find_counterexample`, found by a plain
breadth-first search of the product for small machines); :class:`SamplingOracle` runs
random words on a system and returns the shortest failing prefix found.

Examples:
    >>> from teamdfa.automata.dfa import DFA
    >>> from teamdfa.extract.compile import compile_dfa
    >>> spec = DFA.from_dict({"find": {"Blue": "carry"}, "carry": {"Switch": "goal"},
    ...                       "goal": {}}, events=["Blue", "Switch", "No event"],
    ...                      initial="find")
    >>> system = GRUSystem(compile_dfa(spec), None)
    >>> system.events
    ('Blue', 'Switch', 'No event')
    >>> labels = system.run_words([("Blue", "Switch"), ("Switch",)])
    >>> [system.label_names(row) for row in labels]
    [('find', 'carry', 'goal'), ('find', 'find', None)]
    >>> system.reset(), system.step("Blue"), system.step("Switch")
    ('find', 'carry', 'goal')
    >>> SpecOracle(spec).find_counterexample(spec) is None
    True
"""

from __future__ import annotations

import copy
import weakref
from collections.abc import Callable, Hashable, Iterable, Sequence
from typing import Literal, Protocol, runtime_checkable

import numpy as np
import torch
from teamdfa.automata.dfa import DFA, Word
from teamdfa.automata.ops import restrict
from teamdfa.automata.search import find_counterexample

from .model import round_to_grid

__all__ = [
    "NO_EVENT",
    "EquivalenceOracle",
    "ExtractionError",
    "GRUSystem",
    "SamplingOracle",
    "SpecOracle",
    "Symbol",
    "SystemUnderLearning",
    "symbol_name",
]

#: The event that means "nothing happened"; the GRU's first input.
NO_EVENT = "No event"

#: An input symbol: one event name, or a set of event names fed at once (multi-hot; the
#: empty set is an all-zero input, a dropped event).
Symbol = str | frozenset


class ExtractionError(ValueError):
    """Bad input to extraction or to a system under learning; the message names the item."""


@runtime_checkable
class SystemUnderLearning(Protocol):
    """A black box answering one word at a time, with counted queries.

    ``reset()`` starts a new word (one query) and returns the initial output;
    ``step(event)`` feeds one event and returns the output after it.
    """

    events: tuple[str, ...]

    def reset(self) -> Hashable: ...

    def step(self, event: str) -> Hashable: ...

    @property
    def query_count(self) -> int: ...

    @property
    def step_count(self) -> int: ...


@runtime_checkable
class EquivalenceOracle(Protocol):
    """Answers an equivalence query: a word where ``hypothesis`` is wrong, or ``None``."""

    def find_counterexample(self, hypothesis: DFA) -> Word | None: ...


def symbol_name(symbol: Symbol) -> str:
    """The DFA event name of an input symbol: the event itself, or ``"A+B"`` for a set of
    events fed together, ``"(none)"`` for the empty set (a dropped event).

    Examples:
        >>> symbol_name("Blue"), symbol_name(frozenset({"Switch", "Blue"})), symbol_name(frozenset())
        ('Blue', 'Blue+Switch', '(none)')
    """
    if isinstance(symbol, str):
        return symbol
    names = sorted(symbol)
    return "+".join(names) if names else "(none)"


class GRUSystem:
    """A distiller GRU with one command, as a system under learning with a batched API.

    Args:
        model: a :class:`~teamdfa.extract.model.Distiller` (not modified: a copy is made
            when ``dtype`` differs from the model's).
        command_embedding: ``(embed_dim,)`` numpy array or tensor; may be ``None`` for a
            model that ignores its command (e.g. a single compiled DFA: zeros are used).
        tokens: ``(n_tokens, embed_dim)`` token embeddings, for the ``"tokens"`` encoder.
        token_mask: ``(n_tokens,)`` bool, for the ``"tokens"`` encoder.
        dtype: computation dtype (``torch.float64`` by default).
        alphabet: the input symbols to explore, each an event name of the model or a set of
            event names fed together (multi-hot); default: every model event, ``"No event"``
            included (robots feed it on every step where nothing happened).

    Attributes:
        events: the alphabet's symbol names (see :func:`symbol_name`), the ``events`` of an
            extracted DFA.
        model_events: the model's input events (columns of an input vector).
        subtasks: the decoder's classes (label names).
        hidden_size: H.
    """

    def __init__(
        self,
        model: torch.nn.Module,
        command_embedding: np.ndarray | torch.Tensor | None,
        *,
        tokens: np.ndarray | torch.Tensor | None = None,
        token_mask: np.ndarray | torch.Tensor | None = None,
        dtype: torch.dtype = torch.float64,
        alphabet: Sequence[Symbol] | None = None,
    ) -> None:
        config = model.config
        self.model_events: tuple[str, ...] = tuple(config.events)
        self.subtasks: tuple[str, ...] = tuple(config.subtasks)
        self.hidden_size: int = int(config.hidden)
        self.dtype = dtype
        if NO_EVENT not in self.model_events:
            raise ExtractionError(
                f"the model's events {list(self.model_events)} lack {NO_EVENT!r} (step 0)"
            )
        self._event_position = {e: i for i, e in enumerate(self.model_events)}
        if next(model.parameters()).dtype != dtype:
            model = copy.deepcopy(model).to(dtype)
        self.device = next(model.parameters()).device
        projected = self._project(model, command_embedding, tokens, token_mask)
        gru = model.gru
        self._levels = model.config.state_levels
        n_events = len(self.model_events)
        with torch.no_grad():
            w_ih = gru.weight_ih_l0.detach()
            # The command part of the input is the same at every step: fold it into a bias.
            self._w_event = w_ih[:, :n_events].T.contiguous()  # (E, 3H)
            self._input_bias = projected @ w_ih[:, n_events:].T + gru.bias_ih_l0  # (3H,)
            self._w_hh = gru.weight_hh_l0.detach().T.contiguous()  # (H, 3H)
            self._b_hh = gru.bias_hh_l0.detach().clone()
            self._w_dec = model.decoder.weight.detach().T.contiguous()  # (H, S)
            self._b_dec = model.decoder.bias.detach().clone()
            x_init = model.initial_state.detach().reshape(1, -1)
        # Pre-activations of every model event (one-hot), codes 0..E-1; multi-hot symbols
        # of the alphabet get codes E, E+1, ...
        self._codes: dict[str, int] = dict(self._event_position)
        self._code_vectors: list[np.ndarray] = list(np.eye(n_events))
        alphabet = self.model_events if alphabet is None else tuple(alphabet)
        if not alphabet:
            raise ExtractionError("the alphabet is empty")
        self.symbols: tuple[Symbol, ...] = tuple(
            s if isinstance(s, str) else frozenset(s) for s in alphabet
        )
        self.events: tuple[str, ...] = tuple(symbol_name(s) for s in self.symbols)
        if len(set(self.events)) != len(self.events):
            raise ExtractionError(f"duplicate symbols in the alphabet {list(self.events)}")
        self.alphabet_codes = np.array([self._code(s) for s in self.symbols], dtype=np.int64)
        self._rebuild_input_table()
        self._initial = self._cell(x_init, self._gates_of_codes(np.array([self._codes[NO_EVENT]])))
        self._initial_np = self._initial[0].cpu().numpy()
        self._current: torch.Tensor | None = None
        self._query_count = 0
        self._step_count = 0

    # ---------------------------------------------------------------- counters
    @property
    def query_count(self) -> int:
        """Words asked so far (``reset`` calls plus words of batched runs; white-box
        ``step_*`` calls ask no word)."""
        return self._query_count

    @property
    def step_count(self) -> int:
        """GRU cell steps computed so far (one per state and input; step 0 excluded), by
        every method: batched runs, white-box steps and the one-word interface."""
        return self._step_count

    def reset_counters(self) -> None:
        """Set :attr:`query_count` and :attr:`step_count` to zero."""
        self._query_count = 0
        self._step_count = 0

    # --------------------------------------------------------- white-box batch API
    def initial_hidden(self) -> np.ndarray:
        """``(H,)`` the hidden state after step 0 (``"No event"`` from ``x_init``)."""
        return self._initial_np.copy()

    def event_vector(self, event_or_set: Symbol | Iterable[str]) -> np.ndarray:
        """``(E,)`` float input vector: the one-hot of an event or multi-hot of a set.

        Examples:
            >>> from teamdfa.automata.dfa import DFA
            >>> from teamdfa.extract.compile import compile_dfa
            >>> system = GRUSystem(compile_dfa(DFA.from_table([[0, 0]], ["a", "b"])), None)
            >>> system.event_vector({"a", "b"}).tolist(), system.model_events
            ([1.0, 1.0, 0.0], ('a', 'b', 'No event'))
        """
        vector = np.zeros(len(self.model_events))
        names = [event_or_set] if isinstance(event_or_set, str) else list(event_or_set)
        for name in names:
            vector[self._event(name)] = 1.0
        return vector

    def step_hidden(self, hidden: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        """One GRU step for many states: ``hidden (B, H)``, ``inputs (B, E)`` -> ``(B, H)``."""
        h = self._tensor(hidden).reshape(-1, self.hidden_size)
        x = self._tensor(inputs).reshape(h.shape[0], len(self.model_events))
        self._step_count += h.shape[0]
        return self._cell(h, x @ self._w_event + self._input_bias).cpu().numpy()

    def step_events(self, hidden: np.ndarray, event_indices: np.ndarray) -> np.ndarray:
        """One step on one-hot events: ``hidden (B, H)``, ``event_indices (B,)`` (into
        :attr:`model_events`) -> ``(B, H)``."""
        codes = np.asarray(event_indices, dtype=np.int64).reshape(-1)
        if codes.size and (codes.min() < 0 or codes.max() >= len(self.model_events)):
            raise ExtractionError(f"event index out of range 0..{len(self.model_events) - 1}")
        return self.step_codes(hidden, codes)

    def step_symbols(self, hidden: np.ndarray, symbol_indices: np.ndarray) -> np.ndarray:
        """One step on alphabet symbols: ``hidden (B, H)``, ``symbol_indices (B,)`` (into
        :attr:`events`) -> ``(B, H)``."""
        return self.step_codes(hidden, self.alphabet_codes[np.asarray(symbol_indices)])

    def step_codes(self, hidden: np.ndarray, codes: np.ndarray) -> np.ndarray:
        """One step on input codes (model events ``0..E-1``, then multi-hot symbols)."""
        codes = np.asarray(codes, dtype=np.int64).reshape(-1)
        h = self._tensor(hidden).reshape(codes.size, self.hidden_size)
        self._step_count += codes.size
        return self._cell(h, self._gates_of_codes(codes)).cpu().numpy()

    def step_labels(self, hidden: np.ndarray, codes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One step on input codes and the decoded labels after it, in one call:
        ``hidden (B, H)``, ``codes (B,)`` -> ``(B, H)`` states and ``(B,)`` label indices
        (as :meth:`step_codes` then :meth:`labels`)."""
        codes = np.asarray(codes, dtype=np.int64).reshape(-1)
        h = self._tensor(hidden).reshape(codes.size, self.hidden_size)
        self._step_count += codes.size
        h = self._cell(h, self._code_gates[torch.from_numpy(codes)])
        labels = (h @ self._w_dec + self._b_dec).argmax(-1)
        if self.device.type != "cpu":
            h, labels = h.cpu(), labels.cpu()
        return h.numpy(), labels.numpy()

    def record_queries(self, count: int) -> None:
        """Count ``count`` words asked through the white-box step API (a learner that
        steps its words itself reports them here, so :attr:`query_count` stays comparable)."""
        self._query_count += int(count)

    def logits(self, hidden: np.ndarray) -> np.ndarray:
        """``(B, H)`` -> ``(B, S)`` decoder logits."""
        h = self._tensor(hidden).reshape(-1, self.hidden_size)
        return (h @ self._w_dec + self._b_dec).cpu().numpy()

    def labels(self, hidden: np.ndarray) -> np.ndarray:
        """``(B, H)`` -> ``(B,)`` int decoded sub-task indices (argmax of the logits)."""
        return self.logits(hidden).argmax(-1).astype(np.int64)

    def label_names(self, indices: Iterable[int]) -> tuple[str | None, ...]:
        """Sub-task names of label indices (``None`` for the ``-1`` padding of :meth:`run_words`)."""
        return tuple(self.subtasks[int(i)] if int(i) >= 0 else None for i in indices)

    def run_words(
        self,
        words: Sequence[Sequence[Symbol]] | np.ndarray,
        *,
        return_hidden: bool = False,
        start: np.ndarray | None = None,
        start_index: np.ndarray | None = None,
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """Labels along many words, in one batched pass per depth (shared prefixes stepped once).

        Args:
            words: a list of words (each a sequence of event names, alphabet symbol names,
                or sets of event names), or a ``(B, T)`` int array of model event indices
                (codes, see :meth:`step_codes`; ``-1`` pads a shorter word).
            return_hidden: also return the hidden states.
            start: ``(K, H)`` hidden states to start from instead of the initial state
                (continuing cached prefixes); ``start_index (B,)`` picks word ``b``'s start
                (words with the same start share their prefixes).

        Returns:
            ``(B, T + 1)`` int label indices, column 0 the initial label; ``-1`` after the
            end of a word shorter than ``T``. With ``return_hidden``, also the
            ``(B, T + 1, H)`` hidden states (zeros after a word's end).
        """
        codes = self._encode_words(words)
        batch, length = codes.shape
        self._query_count += batch
        hidden_out = np.zeros((batch, length + 1, self.hidden_size)) if return_hidden else None
        labels = np.full((batch, length + 1), -1, dtype=np.int64)
        if start is None:
            states = self._initial.reshape(1, -1)
            node = np.zeros(batch, dtype=np.int64)
        else:
            states = self._tensor(start).reshape(-1, self.hidden_size)
            node = np.asarray(start_index, dtype=np.int64).reshape(batch).copy()
        start_labels = (states @ self._w_dec + self._b_dec).argmax(-1).cpu().numpy()
        labels[:, 0] = start_labels[node]
        if hidden_out is not None:
            hidden_out[:, 0] = states.cpu().numpy()[node]
        # Trie by depth: node ids of the prefixes of length t (initially: the starts).
        radix = len(self._code_vectors)
        for t in range(length):
            active = np.flatnonzero(codes[:, t] >= 0)
            if active.size == 0:
                break
            keys = node[active] * radix + codes[active, t]
            unique_keys, inverse = np.unique(keys, return_inverse=True)
            parents = unique_keys // radix
            step_codes = unique_keys % radix
            states = self._cell(states[torch.from_numpy(parents)], self._gates_of_codes(step_codes))
            self._step_count += unique_keys.size
            node_labels = (states @ self._w_dec + self._b_dec).argmax(-1).cpu().numpy()
            labels[active, t + 1] = node_labels[inverse]
            if hidden_out is not None:
                hidden_out[active, t + 1] = states.cpu().numpy()[inverse]
            node = np.zeros(batch, dtype=np.int64)
            node[active] = inverse
            if active.size < batch:
                # Finished words no longer extend; keep them out of later layers.
                codes[np.setdiff1d(np.arange(batch), active), t:] = -1
        return (labels, hidden_out) if hidden_out is not None else labels

    def run_labels(self, word: Sequence[Symbol]) -> tuple[str, ...]:
        """The ``len(word) + 1`` sub-task names along one word (like ``DFA.run_labels``)."""
        return tuple(self.label_names(self.run_words([tuple(word)])[0]))

    # ------------------------------------------------------- classic SUL interface
    def reset(self) -> str:
        """Start a new word (counts one query); returns the initial sub-task."""
        self._query_count += 1
        self._current = self._initial.reshape(1, -1)
        return self._label_of(self._current)

    def step(self, event: Symbol) -> str:
        """Feed one event (or set of events); returns the sub-task after it."""
        if self._current is None:
            self.reset()
        code = self._code(event if isinstance(event, str) else frozenset(event))
        self._current = self._cell(self._current, self._gates_of_codes(np.array([code])))
        self._step_count += 1
        return self._label_of(self._current)

    @property
    def current_label(self) -> str:
        """The sub-task of the current state of the one-word interface."""
        if self._current is None:
            self.reset()
        return self._label_of(self._current)

    # -------------------------------------------------------------------- helpers
    def _project(self, model, command, tokens, token_mask) -> torch.Tensor:
        config = model.config
        with torch.no_grad():
            if command is None:
                command = torch.zeros(config.embed_dim)
            command = torch.as_tensor(np.asarray(command), dtype=self.dtype, device=self.device)
            if command.shape != (config.embed_dim,):
                raise ExtractionError(
                    f"command embedding has shape {tuple(command.shape)}, expected "
                    f"({config.embed_dim},)"
                )
            if tokens is not None:
                tokens = torch.as_tensor(np.asarray(tokens), dtype=self.dtype)[None]
                token_mask = torch.as_tensor(np.asarray(token_mask), dtype=torch.bool)[None]
            try:
                projected = model.encode_command(command[None], tokens, token_mask)
            except ValueError as error:
                raise ExtractionError(str(error)) from error
        return projected[0]

    def _event(self, name: str) -> int:
        index = self._event_position.get(name)
        if index is None:
            raise ExtractionError(
                f"unknown event {name!r} (model events: {list(self.model_events)})"
            )
        return index

    def _code(self, symbol: Symbol) -> int:
        """Input code of a symbol, registering a new multi-hot symbol on first use."""
        if isinstance(symbol, str):
            code = self._codes.get(symbol)
            if code is None:
                raise ExtractionError(
                    f"unknown event {symbol!r} (alphabet: {list(getattr(self, 'events', ()))}, "
                    f"model events: {list(self.model_events)})"
                )
            return code
        name = symbol_name(symbol)
        code = self._codes.get(name)
        if code is None:
            vector = self.event_vector(symbol)
            code = len(self._code_vectors)
            self._codes[name] = code
            self._code_vectors.append(vector)
            if hasattr(self, "_code_gates"):
                self._rebuild_input_table()
        return code

    def _rebuild_input_table(self) -> None:
        vectors = torch.as_tensor(np.stack(self._code_vectors), dtype=self.dtype)
        self._code_gates = vectors.to(self.device) @ self._w_event + self._input_bias

    def _gates_of_codes(self, codes: np.ndarray) -> torch.Tensor:
        return self._code_gates[torch.from_numpy(np.asarray(codes, dtype=np.int64))]

    def _tensor(self, array: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.asarray(array), dtype=self.dtype, device=self.device)

    def _cell(self, h: torch.Tensor, gates_in: torch.Tensor) -> torch.Tensor:
        """PyTorch's GRU cell: ``h (B, H)``, input pre-activations ``(B, 3H)`` -> ``(B, H)``."""
        size = self.hidden_size
        gates_h = h @ self._w_hh + self._b_hh
        reset = torch.sigmoid(gates_in[:, :size] + gates_h[:, :size])
        update = torch.sigmoid(gates_in[:, size : 2 * size] + gates_h[:, size : 2 * size])
        candidate = torch.tanh(gates_in[:, 2 * size :] + reset * gates_h[:, 2 * size :])
        return round_to_grid((1 - update) * candidate + update * h, self._levels)

    def _label_of(self, h: torch.Tensor) -> str:
        return self.subtasks[int((h @ self._w_dec + self._b_dec).argmax(-1)[0])]

    def _encode_words(self, words) -> np.ndarray:
        if isinstance(words, np.ndarray | torch.Tensor):
            codes = np.array(words, dtype=np.int64)
            if codes.ndim != 2:
                raise ExtractionError(f"words array must be (B, T), got shape {codes.shape}")
            if codes.size and (codes.min() < -1 or codes.max() >= len(self._code_vectors)):
                raise ExtractionError(f"input code out of range 0..{len(self._code_vectors) - 1}")
            return codes
        words = [tuple(w) for w in words]
        length = max((len(w) for w in words), default=0)
        codes = np.full((len(words), length), -1, dtype=np.int64)
        for row, word in enumerate(words):
            for col, symbol in enumerate(word):
                codes[row, col] = self._code(
                    symbol if isinstance(symbol, str) else frozenset(symbol)
                )
        return codes


class SpecOracle:
    """Equivalence queries answered against a spec DFA (shortest witness).

    Args:
        spec: the reference DFA. Its labels are compared as strings (the GRU's sub-task
            names are ``str(label)``).
        by: ``"labels"`` compares the label (sub-task) traces only, accepting sets are not
            compared (a GRU has no acceptance); ``"language"`` compares acceptance.

    Only the hypothesis's events are compared (the spec is restricted to them), so a
    counterexample is always a word the learner can ask.

    Examples:
        >>> from teamdfa.automata.dfa import DFA
        >>> spec = DFA.from_table([[1, 0], [1, 1]], ["a", "b"], labels=["x", "y"])
        >>> wrong = DFA.from_table([[0, 0]], ["a", "b"], labels=["x"])
        >>> SpecOracle(spec).find_counterexample(wrong)
        ('a',)
    """

    def __init__(self, spec: DFA, by: Literal["labels", "language"] = "labels") -> None:
        if by not in ("labels", "language"):
            raise ExtractionError(f"by must be 'labels' or 'language', got {by!r}")
        self.spec = spec
        self.by = by
        self.query_count = 0

    def find_counterexample(self, hypothesis: DFA) -> Word | None:
        """The shortest word on which ``hypothesis`` and the spec differ, or ``None``."""
        self.query_count += 1
        if self.by == "labels" and hypothesis.n_states * self.spec.n_states <= _SMALL_PRODUCT:
            return _label_counterexample(hypothesis, self.spec)
        spec = self.spec
        unknown = [e for e in hypothesis.events if e not in spec.events]
        kept = [e for e in hypothesis.events if e in spec.events]
        if unknown:
            # Events the spec does not know self-loop there (the library convention).
            spec = _with_self_loops(spec, unknown)
        spec = restrict(spec, [*kept, *unknown])
        if self.by == "labels":
            a = hypothesis.replace(
                labels=tuple(str(x) for x in hypothesis.labels), accepting=frozenset()
            )
            b = spec.replace(labels=tuple(str(x) for x in spec.labels), accepting=frozenset())
            return find_counterexample(a, b, by="labels")
        return find_counterexample(hypothesis, spec, by="language")


#: Product sizes (hypothesis states x spec states) searched by the plain breadth-first
#: search of :func:`_label_counterexample`; larger ones go to the vectorized product search.
_SMALL_PRODUCT = 40_000

#: Aligned spec tables: id(spec) -> (weak reference, events, table, label ids, label map).
_ALIGNED: dict[int, tuple] = {}


def _label_counterexample(hypothesis: DFA, spec: DFA) -> Word | None:
    """``find_counterexample`` by labels (as strings, acceptance ignored) of ``hypothesis``
    and ``spec`` over the hypothesis's events (events the spec lacks self-loop there), by a
    plain breadth-first search of the product: the same shortlex-least witness, without
    building product DFAs (an L* round asks one of these per hypothesis)."""
    events = hypothesis.events
    table, spec_labels, label_id = _aligned(spec, events)
    hyp_labels = [label_id.get(str(x), -1) for x in hypothesis.labels]
    hyp_table = hypothesis.table.tolist()
    start = (hypothesis.initial, spec.initial)
    if hyp_labels[start[0]] != spec_labels[start[1]]:
        return ()
    parent: dict[tuple[int, int], tuple[tuple[int, int], int] | None] = {start: None}
    queue = [start]
    n_events = len(events)
    for pair in queue:
        hyp_row, spec_row = hyp_table[pair[0]], table[pair[1]]
        for e in range(n_events):
            succ = (hyp_row[e], spec_row[e])
            if succ in parent:
                continue
            parent[succ] = (pair, e)
            if hyp_labels[succ[0]] != spec_labels[succ[1]]:
                word = []
                link = parent[succ]
                while link is not None:
                    word.append(events[link[1]])
                    link = parent[link[0]]
                return tuple(reversed(word))
            queue.append(succ)
    return None


def _aligned(spec: DFA, events: tuple[str, ...]) -> tuple[list[list[int]], list[int], dict]:
    """The spec's table over ``events`` (unknown events self-loop) as lists, its label ids
    and the label-to-id map (cached per spec object and alphabet)."""
    cached = _ALIGNED.get(id(spec))
    if cached is not None and cached[0]() is spec and cached[1] == events:
        return cached[2], cached[3], cached[4]
    own = spec._event_lookup()
    loops = np.arange(spec.n_states, dtype=np.int64)
    columns = [spec.table[:, own[e]] if e in own else loops for e in events]
    table = np.stack(columns, axis=1).tolist() if columns else [[] for _ in loops]
    label_id: dict[str, int] = {}
    spec_labels = [label_id.setdefault(str(x), len(label_id)) for x in spec.labels]
    if len(_ALIGNED) >= 64:
        _ALIGNED.clear()
    _ALIGNED[id(spec)] = (weakref.ref(spec), events, table, spec_labels, label_id)
    return table, spec_labels, label_id


class SamplingOracle:
    """Equivalence queries answered by random words run on a system (batched).

    Args:
        system: a :class:`GRUSystem` (anything with ``run_words`` and ``events``, the
            alphabet sampled from, and ``subtasks``).
        n_words: words drawn per query.
        lengths: ``(low, high)`` inclusive range of word lengths, drawn uniformly, or a
            function ``(rng, n) -> (n,) int lengths``.
        seed: seed of the first query; query ``k`` uses ``seed + k`` (deterministic).

    Returns the shortest failing prefix among the failing words (ties: first drawn).
    """

    def __init__(
        self,
        system: GRUSystem,
        n_words: int = 1000,
        lengths: tuple[int, int] | Callable[[np.random.Generator, int], np.ndarray] = (1, 20),
        seed: int = 0,
    ) -> None:
        if n_words < 1:
            raise ExtractionError(f"n_words must be >= 1, got {n_words}")
        if not callable(lengths) and (lengths[0] < 0 or lengths[1] < lengths[0]):
            raise ExtractionError(f"lengths must be (low, high) with 0 <= low <= high: {lengths}")
        self.system = system
        self.n_words = int(n_words)
        self.lengths = lengths
        self.seed = int(seed)
        self.query_count = 0

    def find_counterexample(self, hypothesis: DFA) -> Word | None:
        """A random word (shortest failing prefix) where ``hypothesis`` is wrong, or ``None``."""
        rng = np.random.default_rng(self.seed + self.query_count)
        self.query_count += 1
        system = self.system
        if callable(self.lengths):
            lengths = np.asarray(self.lengths(rng, self.n_words), dtype=np.int64)
        else:
            lengths = rng.integers(self.lengths[0], self.lengths[1] + 1, size=self.n_words)
        longest = int(lengths.max(initial=0))
        symbols = rng.integers(0, len(system.events), size=(self.n_words, longest))
        codes = np.where(
            np.arange(longest)[None, :] < lengths[:, None], system.alphabet_codes[symbols], -1
        )
        got = system.run_words(codes)
        column = np.array([hypothesis.event_index(e) for e in system.events], dtype=np.int64)
        hyp_symbols = column[symbols]
        states = hypothesis.run_batch(np.where(codes >= 0, hyp_symbols, 0))
        class_of = {name: c for c, name in enumerate(system.subtasks)}
        hyp_class = np.array([class_of.get(str(x), -2) for x in hypothesis.labels])
        expected = np.where(
            np.arange(longest + 1)[None, :] <= lengths[:, None], hyp_class[states], -1
        )
        wrong = got != expected
        if not wrong.any():
            return None
        first = np.where(wrong.any(1), wrong.argmax(1), np.iinfo(np.int64).max)
        row = int(np.argmin(first))
        return tuple(system.events[s] for s in symbols[row, : first[row]])


def _with_self_loops(d: DFA, events: Sequence[str]) -> DFA:
    """``d`` with extra events that self-loop in every state."""
    loops = np.repeat(np.arange(d.n_states, dtype=d.table.dtype)[:, None], len(events), axis=1)
    return d.replace(events=(*d.events, *events), table=np.concatenate([d.table, loops], axis=1))
