"""Verification of a distiller GRU against task specs: equivalence, bounded, statistical, robustness.

For one task (a spec DFA and the command that selects it) :func:`verify_task` runs, on the
GRU as a :class:`~teamdfa.extract.sul.GRUSystem` (float64):

1. **extraction + equivalence**: a DFA is extracted from the GRU
   (:func:`teamdfa.extract.extraction.extract_dfa`) and compared with the spec by the DFA
   algebra (:func:`teamdfa.automata.search.find_counterexample`, labels only): the shortest
   distinguishing word. It is replayed on the raw GRU; a word the GRU does not reproduce is
   an extraction bug, reported as such (the task is then ``"inconclusive"``, never
   verified on the extraction's word);
2. **bounded exhaustive check**: every word up to length ``depth`` over the input letters,
   stepped in batches depth-first with prefix sharing (each prefix is stepped once) and
   compared step by step with the spec; a (spec state, GRU hidden state) pair already
   expanded with as many steps to go is not expanded again (identical float64 state: the
   same future, exactly), which makes compiled models cheap to check deep. It reports the
   shortest failing word;
3. **statistical check**: ``m`` random words from a stated distribution, with the PAC bound
   ``epsilon = ln(1/delta) / m`` that ``m`` gives *for that distribution*;
4. **long sequences**: words 10x and 100x the training length (state drift);
5. **robustness figures**: held-out paraphrases (does each map to the spec?), and event drop
   (an all-zero input, which the spec reads as no transition).

A task verifies iff 1, 2, 3 and 4 pass (5 too with ``require_robustness``). Every
counterexample, from any check, is replayed unbatched in float64 on the raw model
(``Distiller.forward``, i.e. ``torch.nn.GRU``, not the extraction's stepping and not the
extracted DFA) and reported with both label traces and the check that found it.

Input letters (:attr:`VerifyConfig.simultaneous`): by default every model event, one at a
time (``"No event"`` included: robots feed it whenever nothing happened). Events aggregated
from neighbours can fire together; with ``simultaneous="sequential"`` the letters also
include sets of events (:attr:`VerifyConfig.simultaneous_events`, default every pair of the
spec's relevant events), fed to the GRU as one multi-hot vector, and the spec's semantics
for a set is documented as: *the events are applied one after another in the spec's
alphabet order* (a fixed priority order). Events the model knows and the spec does not
self-loop in the spec.

Examples:
    >>> from teamdfa.automata.dfa import DFA
    >>> from teamdfa.extract.compile import compile_dfa
    >>> spec = DFA.from_dict({"find": {"Blue": "carry"}, "carry": {"Switch": "goal"},
    ...                       "goal": {}}, events=["Blue", "Switch", "No event"],
    ...                      initial="find")
    >>> cfg = VerifyConfig(depth=3, samples=200, extraction="none", long_samples=2,
    ...                    progress=False)
    >>> verify_task(compile_dfa(spec), spec, None, cfg).status
    'verified'
    >>> wrong = spec.replace(table=[[1, 0, 0], [1, 0, 1], [2, 2, 2]])
    >>> verdict = verify_task(compile_dfa(wrong), spec, None, cfg)
    >>> verdict.status, verdict.counterexample.word, verdict.counterexample.found_by
    ('mismatch', ('Blue', 'Switch'), 'bounded')
    >>> verdict.counterexample.gru_labels, verdict.counterexample.replay_confirmed
    (('find', 'carry', 'find'), True)
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import math
import time
from collections.abc import Callable, Hashable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from teamdfa.automata.dfa import DFA
from teamdfa.automata.minimize import minimize
from teamdfa.automata.search import find_counterexample

from .report import (
    BoundedResult,
    Counterexample,
    EquivalenceResult,
    LongResult,
    ParaphraseResult,
    RobustnessResult,
    StatisticalResult,
    TaskVerdict,
    VerificationReport,
)

__all__ = [
    "LetterSpec",
    "VerifyConfig",
    "VerifyError",
    "bounded_check",
    "pac_epsilon",
    "replay",
    "samples_for",
    "shrink_counterexample",
    "statistical_check",
    "verify_library",
    "verify_task",
]

NO_EVENT = "No event"
#: The all-zero input (a dropped event); the spec reads it as "no transition".
DROP = frozenset()


class VerifyError(ValueError):
    """Bad input to verification (a spec event the model lacks, a missing command, ...)."""


@dataclass(frozen=True)
class VerifyConfig:
    """Settings of :func:`verify_task` / :func:`verify_library`."""

    depth: int = 4
    """Bounded exhaustive check: every word up to this length (0 disables the check)."""
    samples: int = 2000
    """Statistical check: number ``m`` of random words (0 disables the check)."""
    delta: float = 0.01
    """Confidence parameter of the PAC statement (``epsilon = ln(1/delta) / m``)."""
    length_distribution: Literal["geometric", "uniform", "fixed"] = "geometric"
    """Word lengths of the statistical check: geometric with mean ``mean_length``, uniform
    on ``[min_length, max_length]``, or always ``max_length``; clipped to the range."""
    mean_length: float = 12.0
    """Mean of the geometric length distribution."""
    min_length: int = 1
    """Shortest random word."""
    max_length: int = 60
    """Longest random word."""
    relevant_weight: float = 0.5
    """Probability that a random letter is drawn among the letters that move the spec
    somewhere (else uniformly among all letters); 0 gives uniform letters."""
    extraction: Literal["cluster", "lstar", "none"] = "lstar"
    """Extraction method for the equivalence check, or ``"none"`` to skip it. ``"lstar"``
    (the default) needs only the GRU's decoded labels, so it stays exact on trained GRUs
    whose hidden states drift within a state (clustering's exploration then does not
    close at a fine merge distance and misses deep states); ``"cluster"`` reads the
    hidden geometry (purity, conflicts) and suits near-discrete GRUs."""
    extraction_options: tuple[tuple[str, Any], ...] = ()
    """Extra keyword arguments for ``extract_dfa`` as ``(name, value)`` pairs."""
    train_length: int = 20
    """Training sequence length K: the long-sequence check uses multiples of it."""
    long_factors: tuple[int, ...] = (10, 100)
    """Long-sequence check: word lengths ``factor * train_length`` (empty disables)."""
    long_samples: int = 8
    """Words per long-sequence factor."""
    drop_probability: float = 0.1
    """Event-drop robustness: probability that each letter is replaced by an all-zero input."""
    drop_samples: int = 200
    """Event-drop robustness: number of words (0 disables)."""
    paraphrase_samples: int = 200
    """Held-out paraphrases: random words run per paraphrase (0 disables)."""
    paraphrase_depth: int = 2
    """Held-out paraphrases: bounded check depth per paraphrase."""
    require_robustness: bool = False
    """Whether event-drop and paraphrase failures fail the task (else reported only)."""
    simultaneous: Literal["none", "sequential"] = "none"
    """Simultaneous-events policy: ``"none"`` (one event per step) or ``"sequential"``
    (also multi-hot letters; a set's spec semantics: its events applied in the spec's
    alphabet order)."""
    simultaneous_events: tuple[tuple[str, ...], ...] = ()
    """Sets of events that can fire together (``"sequential"``); empty: every pair of the
    spec's relevant events."""
    dedupe_states: bool = True
    """Bounded check: skip a (spec state, GRU state) pair already expanded with as many
    steps to go (exact float64 equality of hidden states, compared by a 128-bit hash)."""
    dedupe_limit: int = 2_000_000
    """Bounded check: most hidden states remembered for deduplication."""
    batch_size: int = 16384
    """GRU states stepped per batch."""
    seed: int = 0
    """Seed of every random draw (statistical, long, drop, paraphrase words)."""
    progress: bool = True
    """Show a progress bar (off in tests)."""

    def __post_init__(self) -> None:
        for name in (
            "depth",
            "samples",
            "long_samples",
            "drop_samples",
            "paraphrase_samples",
            "paraphrase_depth",
            "min_length",
            "train_length",
        ):
            if getattr(self, name) < 0:
                raise VerifyError(f"VerifyConfig.{name} must be >= 0, got {getattr(self, name)}")
        if not 0 < self.delta < 1:
            raise VerifyError(f"VerifyConfig.delta must be in (0, 1), got {self.delta}")
        if self.max_length < max(self.min_length, 1):
            raise VerifyError(
                f"VerifyConfig.max_length ({self.max_length}) must be >= min_length "
                f"({self.min_length}) and >= 1"
            )
        if self.length_distribution not in ("geometric", "uniform", "fixed"):
            raise VerifyError(f"unknown length_distribution {self.length_distribution!r}")
        if self.extraction not in ("cluster", "lstar", "none"):
            raise VerifyError(f"unknown extraction method {self.extraction!r}")
        if self.simultaneous not in ("none", "sequential"):
            raise VerifyError(f"unknown simultaneous-events policy {self.simultaneous!r}")
        if not 0 <= self.relevant_weight <= 1:
            raise VerifyError(f"relevant_weight must be in [0, 1], got {self.relevant_weight}")
        if not 0 <= self.drop_probability <= 1:
            raise VerifyError(f"drop_probability must be in [0, 1], got {self.drop_probability}")
        if self.batch_size < 1:
            raise VerifyError(f"batch_size must be >= 1, got {self.batch_size}")
        object.__setattr__(self, "long_factors", tuple(int(f) for f in self.long_factors))
        object.__setattr__(
            self, "simultaneous_events", tuple(tuple(s) for s in self.simultaneous_events)
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict of the settings."""
        out = dataclasses.asdict(self)
        out["extraction_options"] = {k: repr(v) for k, v in self.extraction_options}
        return out


def pac_epsilon(samples: int, delta: float) -> float:
    """The PAC error bound ``ln(1/delta) / m`` of ``m`` agreeing i.i.d. samples.

    Examples:
        >>> round(pac_epsilon(2000, 0.01), 5)
        0.0023
        >>> pac_epsilon(0, 0.01)
        1.0
    """
    if samples <= 0:
        return 1.0
    return min(1.0, math.log(1 / delta) / samples)


def samples_for(epsilon: float, delta: float) -> int:
    """The number of samples ``m`` that gives the bound ``epsilon`` at confidence ``1 - delta``.

    Examples:
        >>> samples_for(0.01, 0.01)
        461
    """
    return math.ceil(math.log(1 / delta) / epsilon)


# ----------------------------------------------------------------------- the letters
@dataclass(frozen=True)
class LetterSpec:
    """The spec over the verification letters, and the model's class of each spec state.

    Attributes:
        dfa: the spec as a DFA over the letters (names from
            :func:`teamdfa.extract.sul.symbol_name`), labelled by the model's sub-task
            names (a state whose sub-task the model lacks: ``"<label> (not a model
            sub-task)"``), no accepting states.
        symbols: the letters: an event name, or a frozenset of events fed together.
        classes: ``(n_states,)`` the model's sub-task index of each spec state's label
            (``-1`` if the model has no such sub-task: every step there is a mismatch).
        relevant: indices of the letters that move the spec somewhere.
    """

    dfa: DFA
    symbols: tuple[Hashable, ...]
    classes: np.ndarray
    relevant: np.ndarray

    @classmethod
    def build(
        cls,
        spec: DFA,
        model_events: Sequence[str],
        subtasks: Sequence[str],
        cfg: VerifyConfig,
        state_texts: Sequence[str] | None = None,
    ) -> LetterSpec:
        """Align ``spec`` with the model's events and add the simultaneous letters.

        A spec state's model class is the sub-task named ``str(label)``, else the one named
        by its description (``state_texts``, aligned with the states: trained models name
        their classes by the sub-task sentences of dataset D), else the description with
        `` [label]`` (D's name for two labels sharing a sentence), else none (``-1``).
        """
        unknown = [e for e in spec.events if e not in model_events]
        if unknown:
            raise VerifyError(
                f"spec events {unknown} are not inputs of the model "
                f"(model events: {list(model_events)})"
            )
        identity = np.arange(spec.n_states)
        columns: dict[str, np.ndarray] = {}
        for event in model_events:
            columns[event] = (
                spec.table[:, spec.event_index(event)] if event in spec.events else identity
            )
        symbols: list[Hashable] = list(model_events)
        if cfg.simultaneous == "sequential":
            sets = cfg.simultaneous_events
            if not sets:
                moving = [e for e in spec.events if (columns[e] != identity).any()]
                sets = tuple((a, b) for i, a in enumerate(moving) for b in moving[i + 1 :])
            for group in sets:
                missing = [e for e in group if e not in columns]
                if missing:
                    raise VerifyError(f"simultaneous events {missing} are not model events")
                if len(set(group)) >= 2:
                    symbols.append(frozenset(group))
        order = {e: k for k, e in enumerate(spec.events)}
        table = np.empty((spec.n_states, len(symbols)), dtype=np.int64)
        for k, symbol in enumerate(symbols):
            if isinstance(symbol, str):
                table[:, k] = columns[symbol]
                continue
            state = identity
            # The documented policy: a set fires as its events in the spec's alphabet order.
            for event in sorted(symbol, key=lambda e: (order.get(e, len(order)), e)):
                state = columns[event][state]
            table[:, k] = state
        names = tuple(_symbol_name(s) for s in symbols)
        if len(set(names)) != len(names):
            raise VerifyError(f"two letters share the name {_first_duplicate(names)!r}")
        classes, class_names = _state_classes(spec, subtasks, state_texts)
        dfa = DFA.from_table(
            table, names, initial=spec.initial, states=spec.states, labels=class_names
        )
        relevant = np.flatnonzero((table != identity[:, None]).any(0))
        return cls(dfa=dfa, symbols=tuple(symbols), classes=classes, relevant=relevant)

    @property
    def names(self) -> tuple[str, ...]:
        return self.dfa.events

    def expected(self, symbol_indices: np.ndarray, lengths: np.ndarray) -> np.ndarray:
        """``(B, T + 1)`` expected class indices for ``(B, T)`` letter indices (``-1``
        past each word's length); a negative letter index is a drop (no transition)."""
        symbol_indices = np.asarray(symbol_indices, dtype=np.int64)
        batch, length = symbol_indices.shape
        out = np.full((batch, length + 1), -1, dtype=np.int64)
        state = np.full(batch, self.dfa.initial, dtype=np.int64)
        out[:, 0] = self.classes[state]
        table = self.dfa.table
        for t in range(length):
            letters = symbol_indices[:, t]
            moved = table[state, np.maximum(letters, 0)]
            state = np.where(letters >= 0, moved, state)
            out[:, t + 1] = self.classes[state]
        out[np.arange(length + 1)[None, :] > lengths[:, None]] = -1
        return out

    def labels_along(self, word: Sequence[str]) -> tuple[str, ...]:
        """Spec labels along a word of letter names (``"(none)"`` = dropped: no move)."""
        q = self.dfa.initial
        out = [self.dfa.labels[q]]
        for name in word:
            if name != _symbol_name(DROP):
                q = int(self.dfa.table[q, self.dfa.event_index(name)])
            out.append(self.dfa.labels[q])
        return tuple(out)


# ------------------------------------------------------------------------- replay
def replay(
    model,
    command_embedding,
    letters: LetterSpec,
    word: Sequence[str],
    *,
    found_by: str,
    tokens=None,
    token_mask=None,
    command: str | None = None,
) -> Counterexample:
    """Replay a word on the raw GRU (``model.forward``), unbatched, in float64.

    Args:
        model: the distiller (a float64 copy is made if needed).
        command_embedding: ``(embed_dim,)`` or ``None`` (zeros).
        letters: the spec over the letters.
        word: letter names (see :func:`teamdfa.extract.sul.symbol_name`).
        found_by: which check found it.

    Returns:
        The :class:`Counterexample`, with ``replay_confirmed`` true iff the GRU's labels
        differ from the spec's somewhere along the word.
    """
    import torch

    word = tuple(word)
    model64 = _float64(model)
    events = model64.config.events
    position = {e: i for i, e in enumerate(events)}
    by_name = {n: s for n, s in zip(letters.names, letters.symbols, strict=True)}
    by_name[_symbol_name(DROP)] = DROP
    inputs = torch.zeros(1, len(word) + 1, len(events), dtype=torch.float64)
    inputs[0, 0, position[NO_EVENT]] = 1.0
    for t, name in enumerate(word, start=1):
        symbol = by_name[name]
        for event in [symbol] if isinstance(symbol, str) else symbol:
            inputs[0, t, position[event]] = 1.0
    if command_embedding is None:
        command_embedding = np.zeros(model64.config.embed_dim)
    command_t = torch.as_tensor(np.asarray(command_embedding), dtype=torch.float64)[None]
    extra = {}
    if tokens is not None:
        extra["tokens"] = torch.as_tensor(np.asarray(tokens), dtype=torch.float64)[None]
        extra["token_mask"] = torch.as_tensor(np.asarray(token_mask), dtype=torch.bool)[None]
    with torch.no_grad():
        logits, _ = model64(inputs, command_t, **extra)
    subtasks = model64.config.subtasks
    gru = tuple(subtasks[c] for c in logits[0].argmax(-1).tolist())
    spec = letters.labels_along(word)
    first = next((i for i, (s, g) in enumerate(zip(spec, gru, strict=True)) if s != g), None)
    return Counterexample(
        word=word,
        found_by=found_by,
        spec_labels=spec,
        gru_labels=gru,
        first_difference=first,
        replay_confirmed=first is not None,
        command=command,
    )


# ---------------------------------------------------------------- bounded check
def bounded_check(
    system, letters: LetterSpec, depth: int, cfg: VerifyConfig, *, advance: Callable | None = None
) -> BoundedResult:
    """Every word up to ``depth`` letters, run on ``system`` and compared with the spec.

    Depth-first over batches of prefixes (each prefix stepped once, its children all at
    once); on a failure at length ``k`` the search goes on only for words of length ``<= k``,
    so the word returned is a shortest failing one (the least in letter order among those
    the search saw).

    Args:
        system: a :class:`~teamdfa.extract.sul.GRUSystem` whose alphabet is the letters.
        letters: the spec over the letters.
        depth: longest word length.
        cfg: batch size and deduplication settings.
        advance: called with the number of prefixes expanded (progress).
    """
    start = time.perf_counter()
    n_letters = len(letters.symbols)
    table, classes = letters.dfa.table, letters.classes
    h0 = system.initial_hidden()[None]
    q0 = np.array([letters.dfa.initial])
    if int(system.labels(h0)[0]) != classes[q0[0]]:
        return BoundedResult(depth, n_letters, 0, 0, False, (), time.perf_counter() - start)
    best: tuple[int, ...] | None = None
    limit = depth
    steps = 0
    seen: dict[bytes, int] = {}
    chunk = max(1, cfg.batch_size // n_letters)
    stack = [(h0, q0, np.zeros((1, 0), dtype=np.int64))]
    letter_ids = np.arange(n_letters)
    while stack:
        hidden, states, words = stack.pop()
        k = words.shape[1]
        if k + 1 > limit:
            continue
        n = hidden.shape[0]
        child_letters = np.tile(letter_ids, n)
        child_hidden = system.step_symbols(np.repeat(hidden, n_letters, axis=0), child_letters)
        child_states = table[np.repeat(states, n_letters), child_letters]
        steps += child_hidden.shape[0]
        if advance is not None:
            advance(n)
        bad = system.labels(child_hidden) != classes[child_states]
        child_words = np.concatenate(
            [np.repeat(words, n_letters, axis=0), child_letters[:, None]], axis=1
        )
        if bad.any():
            failing = min(tuple(w) for w in child_words[bad].tolist())
            if best is None or (len(failing), failing) < (len(best), best):
                best = failing
            limit = k + 1
        if k + 2 > limit:
            continue
        keep = ~bad
        if cfg.dedupe_states:
            keep &= _novel(child_hidden, child_states, depth - (k + 1), seen, cfg.dedupe_limit)
        child_hidden, child_states, child_words = (
            child_hidden[keep],
            child_states[keep],
            child_words[keep],
        )
        # Push in reverse so that the least prefixes are expanded first.
        for lo in reversed(range(0, child_hidden.shape[0], chunk)):
            hi = lo + chunk
            stack.append((child_hidden[lo:hi], child_states[lo:hi], child_words[lo:hi]))
    complete = depth if best is None else len(best) - 1
    covered = sum(n_letters**j for j in range(1, complete + 1))
    word = None if best is None else tuple(letters.names[i] for i in best)
    return BoundedResult(
        depth=depth,
        letters=n_letters,
        words_covered=covered,
        gru_steps=steps,
        passed=best is None,
        first_failing_word=word,
        seconds=time.perf_counter() - start,
    )


def _novel(hidden: np.ndarray, states: np.ndarray, remaining: int, seen: dict, limit: int):
    """Mask of the (state, hidden) pairs not yet expanded with ``remaining`` steps to go."""
    keep = np.ones(hidden.shape[0], dtype=bool)
    rows = np.ascontiguousarray(hidden, dtype=np.float64)
    for i in range(rows.shape[0]):
        key = hashlib.blake2b(
            rows[i].tobytes(), digest_size=16, key=int(states[i]).to_bytes(8, "little")
        ).digest()
        previous = seen.get(key)
        if previous is not None and previous >= remaining:
            keep[i] = False
        elif previous is not None or len(seen) < limit:
            seen[key] = remaining
    return keep


# ----------------------------------------------------------- statistical check
def statistical_check(
    system, letters: LetterSpec, cfg: VerifyConfig, *, samples: int | None = None, seed: int = 0
) -> tuple[StatisticalResult, tuple[str, ...] | None]:
    """``m`` random words compared with the spec; returns the result and the shortest
    failing prefix (``None`` if every word agreed)."""
    start = time.perf_counter()
    m = cfg.samples if samples is None else samples
    rng = np.random.default_rng(seed)
    lengths = _lengths(rng, m, cfg)
    failures, word = 0, None
    for lo in range(0, m, max(1, cfg.batch_size // 8)):
        hi = min(m, lo + max(1, cfg.batch_size // 8))
        symbols = _draw_letters(rng, letters, (hi - lo, int(lengths[lo:hi].max(initial=0))), cfg)
        wrong = _mismatches(system, letters, symbols, lengths[lo:hi])
        failures += int(wrong.any(1).sum())
        word = _shortest_failure(letters, symbols, wrong, word)
    result = StatisticalResult(
        samples=m,
        epsilon=pac_epsilon(m, cfg.delta),
        delta=cfg.delta,
        distribution=describe_distribution(letters, cfg),
        passed=failures == 0,
        failures=failures,
        seconds=time.perf_counter() - start,
    )
    return result, word


def describe_distribution(letters: LetterSpec, cfg: VerifyConfig) -> str:
    """The statistical check's word distribution, in words (for the report)."""
    if cfg.length_distribution == "geometric":
        lengths = f"geometric lengths (mean {cfg.mean_length:g})"
    elif cfg.length_distribution == "uniform":
        lengths = "uniform lengths"
    else:
        lengths = "fixed length"
    lengths += f" in [{cfg.min_length}, {cfg.max_length}]"
    n_all, n_rel = len(letters.symbols), len(letters.relevant)
    if cfg.relevant_weight > 0 and n_rel:
        letters_text = (
            f"each letter w.p. {cfg.relevant_weight:g} uniform over the {n_rel} letters that "
            f"move the spec, else uniform over all {n_all}"
        )
    else:
        letters_text = f"letters uniform over all {n_all}"
    policy = (
        "one event per step"
        if cfg.simultaneous == "none"
        else ("multi-hot letters included (sequential semantics)")
    )
    return f"{lengths}; {letters_text}; {policy}"


def _lengths(rng: np.random.Generator, n: int, cfg: VerifyConfig) -> np.ndarray:
    if cfg.length_distribution == "fixed":
        lengths = np.full(n, cfg.max_length)
    elif cfg.length_distribution == "uniform":
        lengths = rng.integers(cfg.min_length, cfg.max_length + 1, size=n)
    else:
        lengths = rng.geometric(1 / max(cfg.mean_length, 1.0), size=n)
    return np.clip(lengths, cfg.min_length, cfg.max_length).astype(np.int64)


def _draw_letters(rng, letters: LetterSpec, shape: tuple[int, int], cfg: VerifyConfig):
    uniform = rng.integers(0, len(letters.symbols), size=shape)
    if cfg.relevant_weight <= 0 or letters.relevant.size == 0:
        return uniform
    relevant = letters.relevant[rng.integers(0, letters.relevant.size, size=shape)]
    return np.where(rng.random(shape) < cfg.relevant_weight, relevant, uniform)


def _mismatches(
    system,
    letters: LetterSpec,
    symbols: np.ndarray,
    lengths: np.ndarray,
    drop: np.ndarray | None = None,
) -> np.ndarray:
    """``(B, T + 1)`` bool: where the GRU's label differs from the spec's (within length)."""
    length = symbols.shape[1]
    valid = np.arange(length)[None, :] < lengths[:, None]
    codes = system.alphabet_codes[: len(letters.symbols)][symbols]
    spec_symbols = symbols
    if drop is not None:
        # The drop system's alphabet ends with the empty set (see drop_check).
        codes = np.where(drop, system.alphabet_codes[-1], codes)
        spec_symbols = np.where(drop, -1, symbols)
    got = system.run_words(np.where(valid, codes, -1))
    expected = letters.expected(spec_symbols, lengths)
    return (got != expected) & (np.arange(length + 1)[None, :] <= lengths[:, None])


def _shortest_failure(letters: LetterSpec, symbols, wrong, best, drop=None):
    if not wrong.any():
        return best
    first = np.where(wrong.any(1), wrong.argmax(1), np.iinfo(np.int64).max)
    row = int(np.argmin(first))
    names = [
        _symbol_name(DROP) if drop is not None and drop[row, t] else letters.names[s]
        for t, s in enumerate(symbols[row, : first[row]].tolist())
    ]
    if best is None or len(names) < len(best):
        return tuple(names)
    return best


def shrink_counterexample(
    system, letters: LetterSpec, word: Sequence[str], *, max_length: int = 200
) -> tuple[str, ...]:
    """A shorter failing word: greedily delete single letters while the GRU still differs
    from the spec (each round runs every one-letter deletion in one batch, keeps the first
    that fails, cut at its first difference). Words longer than ``max_length`` are kept.

    Random words fail late and carry irrelevant letters; the shrunk word is easier to read
    and is replayed like any other counterexample.
    """
    index = {name: k for k, name in enumerate(letters.names)}
    current = [index[name] for name in word]
    if len(current) > max_length:
        return tuple(word)
    while len(current) > 1:
        n = len(current)
        candidates = np.array([current[:i] + current[i + 1 :] for i in range(n)], dtype=np.int64)
        wrong = _mismatches(system, letters, candidates, np.full(n, n - 1))
        failing = np.flatnonzero(wrong.any(1))
        if failing.size == 0:
            break
        row = int(failing[0])
        current = candidates[row, : int(wrong[row].argmax())].tolist()
    return tuple(letters.names[k] for k in current)


# --------------------------------------------------------------- long / robustness
def long_check(system, letters: LetterSpec, cfg: VerifyConfig, factor: int, *, seed: int = 0):
    """Words ``factor * train_length`` long: the result and the shortest failing prefix."""
    start = time.perf_counter()
    length = factor * cfg.train_length
    rng = np.random.default_rng(seed)
    symbols = _draw_letters(rng, letters, (cfg.long_samples, length), cfg)
    lengths = np.full(cfg.long_samples, length)
    wrong = _mismatches(system, letters, symbols, lengths)
    first = [int(row.argmax()) for row in wrong if row.any()]
    result = LongResult(
        factor=factor,
        length=length,
        samples=cfg.long_samples,
        agreement=float(1 - wrong.any(1).mean()) if cfg.long_samples else 1.0,
        step_agreement=float(1 - wrong.mean()) if wrong.size else 1.0,
        first_failure_step=min(first) if first else None,
        seconds=time.perf_counter() - start,
    )
    return result, _shortest_failure(letters, symbols, wrong, None)


def drop_check(system, letters: LetterSpec, cfg: VerifyConfig, *, seed: int = 0):
    """Event-drop robustness: agreement and the shortest failing word (drops as ``(none)``).

    ``system``'s alphabet is the letters followed by the empty set (the all-zero input).
    """
    rng = np.random.default_rng(seed)
    n = cfg.drop_samples
    lengths = _lengths(rng, n, cfg)
    symbols = _draw_letters(rng, letters, (n, int(lengths.max(initial=0))), cfg)
    drop = rng.random(symbols.shape) < cfg.drop_probability
    wrong = _mismatches(system, letters, symbols, lengths, drop=drop)
    agreement = float(1 - wrong.any(1).mean()) if n else 1.0
    return agreement, _shortest_failure(letters, symbols, wrong, None, drop=drop)


# ------------------------------------------------------------------ the verdicts
def verify_task(
    model,
    task,
    command_embedding=None,
    cfg: VerifyConfig | None = None,
    *,
    held_out_embeddings: np.ndarray | None = None,
    held_out: Sequence[str] = (),
    held_out_tokens: Sequence[tuple[np.ndarray, np.ndarray]] | None = None,
    task_id: str | None = None,
    command: str | None = None,
    tokens=None,
    token_mask=None,
    state_texts: Sequence[str] | None = None,
    advance: Callable[[float], None] | None = None,
) -> TaskVerdict:
    """Verify that ``model`` under one command implements one task's spec.

    Args:
        model: a :class:`~teamdfa.extract.model.Distiller`.
        task: a library :class:`~teamdfa.automata.library.Task`, a
            :class:`~teamdfa.automata.spec.TaskSpec` or a :class:`DFA`.
        command_embedding: ``(embed_dim,)`` embedding of the task's command (``None``: zeros,
            for a model that ignores its command).
        cfg: settings.
        held_out_embeddings: ``(k, embed_dim)`` embeddings of held-out paraphrases, with
            their texts in ``held_out``, for the paraphrase robustness figure;
            ``held_out_tokens``: their ``(tokens, token_mask)`` for a ``"tokens"`` encoder.
        task_id, command: names for the report.
        tokens, token_mask: token embeddings for a ``"tokens"`` command encoder.
        state_texts: the sub-task sentence of each spec state (default: the task's
            ``descriptions``), to match the classes of a model trained on dataset D.
        advance: progress callback, called with fractions of this task done.

    Returns:
        The :class:`TaskVerdict` (see the module docstring for its semantics).
    """
    from teamdfa.extract.sul import GRUSystem

    cfg = cfg or VerifyConfig()
    start = time.perf_counter()
    spec, task_id = _spec_of(task, task_id)
    texts = _state_texts(task, spec) if state_texts is None else tuple(state_texts)
    letters = LetterSpec.build(spec, model.config.events, model.config.subtasks, cfg, texts)
    system = GRUSystem(
        model, command_embedding, tokens=tokens, token_mask=token_mask, alphabet=letters.symbols
    )
    spec_size = minimize(letters.dfa, by="labels").n_states
    found: list[Counterexample] = []
    notes: list[str] = []
    methods: list[str] = []
    extras = {"tokens": tokens, "token_mask": token_mask, "command": command}

    def check(word, found_by):
        cx = replay(model, command_embedding, letters, word, found_by=found_by, **extras)
        found.append(cx)
        if not cx.replay_confirmed:
            notes.append(
                f"{found_by} found {_show(word)} on the batched float64 GRU, but the unbatched "
                f"float64 replay on model.forward agrees with the spec there (numerical "
                f"disagreement between the two runs)"
                if found_by != "equivalence"
                else f"extraction bug: the extracted DFA differs from the spec on {_show(word)}, "
                f"but the GRU agrees with the spec there"
            )
        return cx

    tick = advance or (lambda fraction: None)
    equivalence = extracted = None
    if cfg.extraction != "none":
        methods.append("equivalence")
        equivalence, extracted = _equivalence(system, letters, cfg, check)
        if equivalence.error:
            notes.append(f"extraction failed: {equivalence.error}")
    tick(0.3)
    bounded = None
    if cfg.depth > 0:
        methods.append("bounded")
        bounded = bounded_check(system, letters, cfg.depth, cfg)
        if not bounded.passed:
            check(bounded.first_failing_word, "bounded")
    tick(0.3)
    statistical = None
    if cfg.samples > 0:
        methods.append("statistical")
        statistical, word = statistical_check(system, letters, cfg, seed=cfg.seed)
        if word is not None:
            check(shrink_counterexample(system, letters, word), "statistical")
    tick(0.2)
    long_results = []
    for k, factor in enumerate(cfg.long_factors):
        if cfg.long_samples == 0:
            break
        methods.append(f"long x{factor}")
        result, word = long_check(system, letters, cfg, factor, seed=cfg.seed + 101 + k)
        long_results.append(result)
        if word is not None:
            check(shrink_counterexample(system, letters, word), "long")
    robustness, robust_cx = _robustness(
        model,
        letters,
        cfg,
        command_embedding,
        held_out_embeddings,
        held_out,
        held_out_tokens,
        tokens,
        token_mask,
    )
    tick(0.2)
    gating = list(found)
    if cfg.require_robustness:
        methods.append("robustness")
        gating += robust_cx
    confirmed = [cx for cx in gating if cx.replay_confirmed]
    if confirmed:
        status = "mismatch"
    elif gating or (equivalence is not None and not equivalence.equivalent):
        status = "inconclusive"
    elif cfg.require_robustness and robustness.paraphrase_accuracy not in (None, 1.0):
        status = "mismatch"
    else:
        status = "verified"
    sampling_only = cfg.extraction == "none" and cfg.depth == 0
    if status == "verified" and sampling_only and statistical is not None:
        notes.append(
            f"verified by sampling alone: {statistical.samples} words, epsilon="
            f"{statistical.epsilon:.3g} at delta={statistical.delta:g}, for words drawn from "
            f"{statistical.distribution} (no guarantee for other words)"
        )
    return TaskVerdict(
        task_id=task_id,
        status=status,
        spec_states=spec_size,
        extracted_states=None if equivalence is None else equivalence.extracted_states,
        methods=tuple(methods),
        counterexample=(confirmed or gating or [None])[0],
        equivalence=equivalence,
        bounded=bounded,
        statistical=statistical,
        long=tuple(long_results),
        robustness=robustness,
        sampling_only=sampling_only,
        notes=tuple(notes),
        seconds=time.perf_counter() - start,
        spec=letters.dfa,
        extracted=extracted,
    )


def verify_library(
    model,
    tasks: Iterable,
    embedder=None,
    cfg: VerifyConfig | None = None,
    *,
    model_name: str = "model",
    commands: dict[str, str] | None = None,
) -> VerificationReport:
    """Verify ``model`` on every task; a progress bar (``cfg.progress``) tracks the tasks.

    Args:
        model: the distiller.
        tasks: library :class:`~teamdfa.automata.library.Task` values, or
            :class:`~teamdfa.automata.spec.TaskSpec` (its ``description`` is the command).
        embedder: anything with ``embed(texts) -> (n, dim)`` (and ``embed_tokens`` for a
            ``"tokens"`` model); ``None`` runs every task with a zero command.
        cfg: settings.
        model_name: how the report names the model.
        commands: ``{task id: command}`` overriding a task's own command.
    """
    cfg = cfg or VerifyConfig()
    tasks = list(tasks)
    start = time.perf_counter()
    verdicts: list[TaskVerdict] = []
    with _Progress(cfg.progress, len(tasks)) as bar:
        for task in tasks:
            _, task_id = _spec_of(task, None)
            command = (commands or {}).get(task_id) or _command_of(task)
            held_out = tuple(getattr(task, "held_out", ()) or ())
            embedding = tokens = mask = held = held_tokens = None
            if embedder is not None:
                if command is None:
                    raise VerifyError(
                        f"task {task_id!r} has no command: give one (--command) or a "
                        f"'description' in its spec"
                    )
                embedding = np.asarray(embedder.embed([command])[0], dtype=np.float64)
                uses_tokens = getattr(model.config, "command_encoder", "mlp") != "mlp"
                if uses_tokens:
                    token_batch = embedder.embed_tokens([command])
                    tokens, mask = token_batch.vectors[0], token_batch.mask[0]
                if held_out and cfg.paraphrase_samples:
                    held = np.asarray(embedder.embed(list(held_out)), dtype=np.float64)
                    if uses_tokens:
                        batch = embedder.embed_tokens(list(held_out))
                        held_tokens = list(zip(batch.vectors, batch.mask, strict=True))
                _check_dim(embedding, model, task_id)
            bar.describe(task_id)
            verdict = verify_task(
                model,
                task,
                embedding,
                cfg,
                held_out_embeddings=held,
                held_out=held_out,
                held_out_tokens=held_tokens,
                task_id=task_id,
                command=command,
                tokens=tokens,
                token_mask=mask,
                advance=bar.advance,
            )
            verdicts.append(verdict)
    return VerificationReport(
        model=model_name,
        verdicts=tuple(verdicts),
        config=cfg.to_dict(),
        seconds=time.perf_counter() - start,
    )


# ---------------------------------------------------------------------- helpers
def _equivalence(system, letters: LetterSpec, cfg: VerifyConfig, check):
    from teamdfa.extract.extraction import extract_dfa

    start = time.perf_counter()
    system.reset_counters()
    try:
        options = dict(cfg.extraction_options)
        if cfg.extraction == "lstar" and (letters.classes >= 0).all():
            # L* asks the spec its equivalence queries (then confirms on the GRU's own
            # abstraction); the verdict never rests on it: the algebra, the bounded and
            # the statistical checks below compare the result independently.
            options.setdefault("spec", letters.dfa)
        result = extract_dfa(system, method=cfg.extraction, **options)
    except Exception as error:  # an extraction failure must not hide the other checks
        return (
            EquivalenceResult(
                cfg.extraction,
                None,
                False,
                seconds=time.perf_counter() - start,
                error=f"{type(error).__name__}: {error}",
            ),
            None,
        )
    extracted = result.dfa
    extracted = extracted.replace(
        labels=tuple(str(x) for x in extracted.labels), accepting=frozenset()
    )
    extracted = minimize(extracted, by="labels")
    spec = letters.dfa
    unknown = [e for e in spec.events if e not in extracted.events]
    if unknown:
        return (
            EquivalenceResult(
                cfg.extraction,
                extracted.n_states,
                False,
                seconds=time.perf_counter() - start,
                error=f"the extracted DFA lacks the letters {unknown}",
            ),
            extracted,
        )
    word = find_counterexample(extracted, spec, by="labels")
    cx = None if word is None else check(word, "equivalence")
    return (
        EquivalenceResult(
            method=cfg.extraction,
            extracted_states=extracted.n_states,
            equivalent=word is None,
            counterexample=cx,
            spurious=cx is not None and not cx.replay_confirmed,
            queries=int(system.query_count),
            seconds=time.perf_counter() - start,
        ),
        extracted,
    )


def _robustness(
    model,
    letters,
    cfg,
    system_embedding,
    held_out_embeddings,
    held_out,
    held_out_tokens,
    tokens,
    token_mask,
):
    from teamdfa.extract.sul import GRUSystem

    found: list[Counterexample] = []
    drop_agreement = None
    if cfg.drop_samples and cfg.drop_probability > 0:
        drop_system = GRUSystem(
            model,
            system_embedding,
            tokens=tokens,
            token_mask=token_mask,
            alphabet=(*letters.symbols, DROP),
        )
        drop_agreement, word = drop_check(drop_system, letters, cfg, seed=cfg.seed + 7)
        if word is not None and cfg.require_robustness:
            found.append(
                replay(
                    model,
                    system_embedding,
                    letters,
                    word,
                    found_by="drop",
                    tokens=tokens,
                    token_mask=token_mask,
                )
            )
    paraphrases = []
    if held_out_embeddings is not None and cfg.paraphrase_samples:
        for k, (text, embedding) in enumerate(zip(held_out, held_out_embeddings, strict=True)):
            extra = {}
            if held_out_tokens is not None:
                extra = dict(zip(("tokens", "token_mask"), held_out_tokens[k], strict=True))
            other = GRUSystem(model, embedding, alphabet=letters.symbols, **extra)
            stat, word = statistical_check(
                other, letters, cfg, samples=cfg.paraphrase_samples, seed=cfg.seed + 1000 + k
            )
            ok = stat.passed
            if cfg.paraphrase_depth and ok:
                bounded = bounded_check(other, letters, cfg.paraphrase_depth, cfg)
                ok = bounded.passed
                word = word or bounded.first_failing_word
            agreement = 1 - stat.failures / max(stat.samples, 1)
            paraphrases.append(ParaphraseResult(text, float(agreement), bool(ok)))
            if word is not None and cfg.require_robustness:
                cx = replay(
                    model, embedding, letters, word, found_by="paraphrase", command=text, **extra
                )
                found.append(cx)
    result = RobustnessResult(
        drop_probability=cfg.drop_probability if drop_agreement is not None else 0.0,
        drop_samples=cfg.drop_samples if drop_agreement is not None else 0,
        drop_agreement=drop_agreement,
        paraphrases=tuple(paraphrases),
    )
    return result, found


def _state_classes(spec: DFA, subtasks: Sequence[str], texts: Sequence[str] | None):
    class_of = {name: c for c, name in enumerate(subtasks)}
    classes, names = [], []
    for q, label in enumerate(spec.labels):
        candidates = [str(label)]
        if texts is not None:
            candidates += [str(texts[q]), f"{texts[q]} [{label}]"]
        c = next((class_of[x] for x in candidates if x in class_of), -1)
        classes.append(c)
        names.append(subtasks[c] if c >= 0 else f"{label} (not a model sub-task)")
    return np.array(classes, dtype=np.int64), tuple(names)


def _state_texts(task, spec: DFA) -> tuple[str, ...] | None:
    """The sub-task sentence of each state, as dataset D names them (or ``None``)."""
    from teamdfa.extract.dataset import TaskSpec as DataTask

    descriptions = getattr(task, "descriptions", None)
    if not descriptions:
        return None
    if not isinstance(descriptions, Mapping):
        descriptions = dict(zip(spec.states, descriptions, strict=False))
    return DataTask(id="task", dfa=spec, descriptions=dict(descriptions)).subtask_texts()


def _spec_of(task, task_id: str | None) -> tuple[DFA, str]:
    if isinstance(task, DFA):
        return task, task_id or "spec"
    dfa = getattr(task, "dfa", None)
    if not isinstance(dfa, DFA):
        raise VerifyError(f"cannot verify a {type(task).__name__}: need a Task, TaskSpec or DFA")
    name = task_id or getattr(task, "id", None) or getattr(task, "name", None)
    return dfa, name or str(getattr(task, "source", None) or "spec")


def _command_of(task) -> str | None:
    commands = getattr(task, "commands", None)
    if commands:
        return commands[0]
    return getattr(task, "description", None)


def _check_dim(embedding: np.ndarray, model, task_id: str) -> None:
    if embedding.shape != (model.config.embed_dim,):
        raise VerifyError(
            f"task {task_id!r}: the embedder gives {embedding.shape[-1]}-dimensional vectors, "
            f"the model expects {model.config.embed_dim}"
        )


def _float64(model):
    import torch

    if next(model.parameters()).dtype == torch.float64:
        return model
    return copy.deepcopy(model).to(torch.float64)


def _symbol_name(symbol) -> str:
    from teamdfa.extract.sul import symbol_name

    return symbol_name(symbol)


def _first_duplicate(names: Sequence[str]) -> str:
    seen: set[str] = set()
    for name in names:
        if name in seen:
            return name
        seen.add(name)
    return ""


def _show(word: Sequence[str]) -> str:
    return "(" + (" . ".join(word) if word else "empty word") + ")"


class _Progress:
    """A ``rich`` progress bar over tasks (with ETA) when enabled; a no-op otherwise."""

    def __init__(self, enabled: bool, total: int) -> None:
        self.enabled, self.total = enabled, total
        self._bar = self._task = None

    def __enter__(self) -> _Progress:
        if self.enabled:
            from rich.console import Console
            from rich.progress import Progress

            # stderr: stdout carries the report (``--json`` output must stay parseable)
            self._bar = Progress(transient=False, console=Console(stderr=True))
            self._bar.__enter__()
            self._task = self._bar.add_task("verifying", total=self.total)
        return self

    def describe(self, text: str) -> None:
        if self._bar is not None:
            self._bar.update(self._task, description=f"verifying {text}")

    def advance(self, fraction: float) -> None:
        if self._bar is not None:
            self._bar.advance(self._task, fraction)

    def __exit__(self, *exc) -> None:
        if self._bar is not None:
            self._bar.__exit__(*exc)
