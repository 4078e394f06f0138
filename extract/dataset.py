"""Dataset D for distilling task automata into an RNN (paper, Sec. IV-A).

For each task ``i`` of a library: ``L`` random-walk sequences of ``K`` steps over the
*global* event alphabet (the union of the library's alphabets; an event a task does not
mention self-loops there, so walks include events irrelevant to the task), the ground-truth
sub-task of every step, the sub-task's sentence embedding and the embedding of one of the
task's natural-language commands.

Conventions (shared with :mod:`teamdfa.extract.model`):

* step 0 of every sequence is the ``"No event"`` event, so the sub-task predicted at step 0
  is the initial sub-task, obtained from the command alone;
* ``subtasks[n, k]`` is the sub-task *after* consuming ``events[n, k]`` (for step 0: the
  initial sub-task, as ``"No event"`` self-loops);
* sub-tasks are global classes keyed by their description (the sentence whose embedding is
  ``e_k``), so "find the blue flag" is one class shared by every task that has it;
* ``e_k`` is not stored per step: ``subtask_embeddings[subtasks[n, k]]`` is it (the
  same numbers, 20x smaller on disk).

Splits: train / val (early stopping) / test (judged once, fresh) partition the sequences
paired with *training* commands; ``heldout`` sequences are paired with held-out paraphrases.
With :attr:`DatasetConfig.val_paraphrases` ``> 0`` the val sequences are paired instead with
validation paraphrases: commands of each task set apart from its training ones (no training
row, pre-training or augmentation sees them), so that early stopping and the choice between
runs judge unseen wording without spending the held-out paraphrases, which are then judged
once.

On disk: ``DIR/dataset.safetensors`` (arrays) + ``DIR/manifest.json`` (task ids, alphabets,
spec hashes, seeds, commands, config, a sha256 of the tensor file).

Examples:
    >>> from teamdfa.automata.dfa import DFA
    >>> dfa = DFA.from_dict({"find": {"Blue": "goal"}, "goal": {}},
    ...                     events=["Blue", "No event"], initial="find")
    >>> spec = TaskSpec("t0", dfa, commands=("find blue", "get the blue flag"),
    ...                 held_out=("locate blue",))
    >>> data = build_dataset([spec], DatasetConfig(sequences_per_task=10, length=6,
    ...                      heldout_per_task=2), embedder=_ToyEmbedder())
    >>> data.events.shape, data.split_counts()["heldout"]
    ((12, 6), 2)
    >>> data.subtask_names
    ('find', 'goal')
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from collections.abc import Callable, Hashable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from teamdfa.automata.dfa import DFA
from teamdfa.extract.cache import atomic_path, atomic_write_bytes, file_sha256

__all__ = [
    "NO_EVENT",
    "SPLITS",
    "Dataset",
    "DatasetConfig",
    "DatasetError",
    "TaskSpec",
    "WalkTables",
    "build_dataset",
    "load_dataset",
    "random_walks",
    "save_dataset",
    "spec_hash",
    "task_specs_from_library",
]

#: The event that means "nothing happened"; the first input of every sequence.
NO_EVENT = "No event"
#: Split codes stored in ``Dataset.split``.
SPLITS = ("train", "val", "test", "heldout")
MANIFEST_VERSION = 1
TENSOR_FILE = "dataset.safetensors"
MANIFEST_FILE = "manifest.json"


class DatasetError(ValueError):
    """A dataset that cannot be built or read: the message names the file or task."""


class Embedder(Protocol):
    """What the dataset needs from :mod:`teamdfa.extract.embed`."""

    def embed(self, texts: Sequence[str]) -> np.ndarray:  # (n, dim) float32
        ...


@dataclass(frozen=True)
class DatasetConfig:
    """How to build dataset D."""

    sequences_per_task: int = 500
    """L: random walks per task paired with training commands (split train/val/test)."""
    length: int = 20
    """K: steps per sequence, step 0 being ``"No event"``."""
    val_fraction: float = 0.1
    """Fraction of each task's sequences held for early stopping."""
    test_fraction: float = 0.2
    """Fraction of each task's sequences held for the final test (never used in training)."""
    heldout_per_task: int = 60
    """Sequences per task paired with held-out paraphrases (the ``heldout`` split)."""
    relevant_fraction: float = 0.5
    """Probability that a step draws among the events that change the current state (when
    any does); otherwise the event is uniform over the global alphabet."""
    seed: int = 0
    """Seed of the walks, the command pairing and the splits."""
    token_embeddings: bool = False
    """Also store token-level command embeddings (needs ``embed_tokens``; for order-aware
    command encoders)."""
    max_tokens: int | None = None
    """Token embeddings are zero-padded to this many tokens; ``None``: to the longest
    command's count. A longer command is an error, never cut: the verifier embeds a
    command whole, so a model trained on a cut one would be checked on words it never
    saw (until 2026-12-24 commands were cut at 32 tokens: 3 of the built-in library's
    1,392 and 77% of the procedural ones)."""
    token_dtype: str = "float32"
    """Storage of the token embeddings: ``"float32"`` or ``"float16"`` (half the memory
    and disk: 2.7 instead of 5.4 GB for the 1,000-task procedural library; the model
    reads them in float32, and the rounding, ~5e-4 relative, is below the training
    noise on commands)."""
    paraphrases: int = 0
    """Text-level augmentation: up to this many new training commands per training
    command, made by swapping phrases of the task's synonym groups
    (:attr:`TaskSpec.synonyms`, :func:`teamdfa.extract.paraphrase.synonym_variants`).
    They join the task's training commands after its own (the first command stays the
    canonical one); no variant equals a held-out paraphrase or any task's own command.
    0: none (the datasets built before 2026-12-24 are reproduced bit for bit)."""
    val_paraphrases: int = 0
    """Validation paraphrases per task: this many of the task's own commands (never its
    first, the canonical one) are set apart from training, and the val split's sequences
    are paired with them. No synonym variant is made from them or equals one. 0: the val
    split reuses training commands (the datasets built before are reproduced bit for
    bit)."""


@dataclass(frozen=True)
class TaskSpec:
    """The part of a library task the dataset needs.

    ``descriptions`` maps a state name or a label to its sub-task sentence; unnamed
    sub-tasks use ``str(label)``.
    """

    id: str
    dfa: DFA
    descriptions: Mapping[Hashable, str] = field(default_factory=dict)
    commands: tuple[str, ...] = ()
    held_out: tuple[str, ...] = ()
    synonyms: tuple[tuple[str, ...], ...] = ()
    """Groups of interchangeable phrases of the commands (:attr:`DatasetConfig.paraphrases`)."""

    def subtask_texts(self) -> tuple[str, ...]:
        """The sentence of each state, in state order."""
        out = []
        for name, label in zip(self.dfa.states, self.dfa.labels, strict=True):
            text = self.descriptions.get(name)
            if text is None:
                text = self.descriptions.get(label)
            out.append(str(label) if text is None else str(text))
        return tuple(out)


@dataclass(frozen=True)
class WalkTables:
    """Every task's DFA over the global alphabet, padded to a common state count.

    Attributes:
        table: ``(n_tasks, max_states, n_events)`` successors; padding rows self-loop.
        state_class: ``(n_tasks, max_states)`` global sub-task class of each state.
        initial: ``(n_tasks,)`` initial state index.
        n_states: ``(n_tasks,)`` real state count.
    """

    table: np.ndarray
    state_class: np.ndarray
    initial: np.ndarray
    n_states: np.ndarray

    def run(self, task: np.ndarray, events: np.ndarray, mask: np.ndarray | None = None):
        """Ground-truth states and sub-tasks of event sequences.

        Args:
            task: ``(B,)`` task indices.
            events: ``(B, T)`` global event indices.
            mask: optional ``(B, T)`` bool; False steps are dropped (no transition).

        Returns:
            ``(states, classes)``, both ``(B, T)`` int64: state/sub-task after each step.
        """
        task = np.asarray(task, dtype=np.int64)
        events = np.asarray(events, dtype=np.int64)
        q = self.initial[task].astype(np.int64)
        states = np.empty(events.shape, dtype=np.int64)
        for k in range(events.shape[1]):
            nxt = self.table[task, q, events[:, k]]
            q = nxt if mask is None else np.where(mask[:, k], nxt, q)
            states[:, k] = q
        return states, self.state_class[task[:, None], states].astype(np.int64)


@dataclass(frozen=True)
class Dataset:
    """Dataset D in memory (see the module docstring for conventions).

    Attributes:
        events: ``(N, K)`` int32 global event indices (column 0 is ``NO_EVENT``).
        subtasks: ``(N, K)`` int32 global sub-task class after each step.
        task: ``(N,)`` int32 task index; ``command``: ``(N,)`` int32 command index.
        split: ``(N,)`` int8 index into :data:`SPLITS`.
        command_embeddings: ``(n_commands, dim)`` float32 (E).
        command_task: ``(n_commands,)`` int32; ``command_heldout``: ``(n_commands,)`` bool.
        command_val: optional ``(n_commands,)`` bool, the validation paraphrases
            (:attr:`DatasetConfig.val_paraphrases`); None: there are none.
        subtask_embeddings: ``(n_subtasks, dim)`` float32 (e_k by class).
        walk: every task's automaton over the global alphabet, for fresh walks.
        command_tokens / command_token_mask: optional ``(n_commands, T, dim)`` float32 (or
            float16, :attr:`DatasetConfig.token_dtype`) and ``(n_commands, T)`` bool token
            embeddings.
    """

    events: np.ndarray
    subtasks: np.ndarray
    task: np.ndarray
    command: np.ndarray
    split: np.ndarray
    command_embeddings: np.ndarray
    command_task: np.ndarray
    command_heldout: np.ndarray
    subtask_embeddings: np.ndarray
    walk: WalkTables
    event_names: tuple[str, ...]
    subtask_names: tuple[str, ...]
    task_ids: tuple[str, ...]
    command_texts: tuple[str, ...]
    manifest: dict[str, Any]
    command_tokens: np.ndarray | None = None
    command_token_mask: np.ndarray | None = None
    command_val: np.ndarray | None = None
    source: tuple[str, str] | None = field(default=None, init=False, compare=False, repr=False)
    """``(folder, sha256 of its tensor file)`` of a dataset read by :func:`load_dataset`.
    Such a dataset pickles as that reference, and unpickling reads the folder again
    (checking that the file is still the one read): a process started for
    ``TrainConfig.workers`` gets a dataset of gigabytes without a copy through a pipe.
    Not an init field, so a dataset derived with :func:`dataclasses.replace` has none
    and pickles its arrays."""

    def __reduce_ex__(self, protocol):
        if self.source is not None:
            return (_reload, self.source)
        return super().__reduce_ex__(protocol)

    @property
    def n_events(self) -> int:
        return len(self.event_names)

    @property
    def n_subtasks(self) -> int:
        return len(self.subtask_names)

    @property
    def n_tasks(self) -> int:
        return len(self.task_ids)

    @property
    def embed_dim(self) -> int:
        return int(self.command_embeddings.shape[1])

    @property
    def length(self) -> int:
        return int(self.events.shape[1])

    @property
    def no_event(self) -> int:
        return self.event_names.index(NO_EVENT)

    def indices(self, split: str) -> np.ndarray:
        """Row indices of one split (``"train"``, ``"val"``, ``"test"``, ``"heldout"``)."""
        if split not in SPLITS:
            raise DatasetError(f"unknown split {split!r} (splits: {list(SPLITS)})")
        return np.flatnonzero(self.split == SPLITS.index(split))

    def split_counts(self) -> dict[str, int]:
        return {name: int((self.split == i).sum()) for i, name in enumerate(SPLITS)}

    def subtask_embedding_sequence(self, row: int) -> np.ndarray:
        """``e_k`` of one sequence: ``(K, dim)``."""
        return self.subtask_embeddings[self.subtasks[row]]

    def train_commands(self, task: int | None = None) -> np.ndarray:
        """Indices of training commands (neither held out nor validation paraphrases),
        optionally of one task."""
        keep = ~self.command_heldout
        if self.command_val is not None:
            keep &= ~self.command_val
        if task is not None:
            keep &= self.command_task == task
        return np.flatnonzero(keep)

    def val_commands(self, task: int | None = None) -> np.ndarray:
        """Indices of the validation paraphrases, optionally of one task (empty: none)."""
        if self.command_val is None:
            return np.zeros(0, dtype=np.int64)
        keep = self.command_val.copy()
        if task is not None:
            keep &= self.command_task == task
        return np.flatnonzero(keep)


# --------------------------------------------------------------------------- building
def task_specs_from_library(tasks: Iterable[Any]) -> list[TaskSpec]:
    """Adapt library ``Task`` objects (id, dfa, descriptions, commands, held_out)."""
    specs = []
    for task in tasks:
        descriptions = getattr(task, "descriptions", None) or {}
        if not isinstance(descriptions, Mapping):  # a sequence aligned with the states
            descriptions = dict(zip(task.dfa.states, descriptions, strict=False))
        specs.append(
            TaskSpec(
                id=str(task.id),
                dfa=task.dfa,
                descriptions=dict(descriptions),
                commands=tuple(getattr(task, "commands", ()) or ()),
                held_out=tuple(getattr(task, "held_out", ()) or ()),
                synonyms=tuple(tuple(g) for g in getattr(task, "synonyms", ()) or ()),
            )
        )
    return specs


def spec_hash(dfa: DFA) -> str:
    """A sha256 of the automaton's structure (events, states, labels, table, initial,
    accepting), stable across processes."""
    payload = json.dumps(
        {
            "events": list(dfa.events),
            "states": [repr(s) for s in dfa.states],
            "labels": [repr(lab) for lab in dfa.labels],
            "initial": dfa.initial,
            "accepting": sorted(dfa.accepting),
        },
        sort_keys=True,
    ).encode()
    digest = hashlib.sha256(payload)
    digest.update(np.ascontiguousarray(dfa.table, dtype=np.int32).tobytes())
    return digest.hexdigest()


def global_alphabet(dfas: Sequence[DFA]) -> tuple[str, ...]:
    """Union of the alphabets in order of first appearance, ``NO_EVENT`` ensured."""
    seen: dict[str, None] = {}
    for dfa in dfas:
        seen.update(dict.fromkeys(dfa.events))
    seen.setdefault(NO_EVENT, None)
    return tuple(seen)


def build_walk_tables(
    dfas: Sequence[DFA], events: Sequence[str], state_class: Sequence[Sequence[int]]
) -> WalkTables:
    """Align every DFA to the global alphabet (unknown events self-loop) and pad."""
    max_states = max(d.n_states for d in dfas)
    n_events = len(events)
    table = np.empty((len(dfas), max_states, n_events), dtype=np.int32)
    classes = np.zeros((len(dfas), max_states), dtype=np.int32)
    table[:] = np.arange(max_states, dtype=np.int32)[None, :, None]
    position = {e: i for i, e in enumerate(events)}
    for t, dfa in enumerate(dfas):
        columns = [position[e] for e in dfa.events]
        table[t, : dfa.n_states][:, columns] = dfa.table
        classes[t, : dfa.n_states] = state_class[t]
        classes[t, dfa.n_states :] = state_class[t][dfa.initial]
    return WalkTables(
        table=table,
        state_class=classes,
        initial=np.array([d.initial for d in dfas], dtype=np.int32),
        n_states=np.array([d.n_states for d in dfas], dtype=np.int32),
    )


def random_walks(
    walk: WalkTables,
    task: int | np.ndarray,
    n: int,
    length: int,
    *,
    no_event: int,
    rng: np.random.Generator,
    relevant_fraction: float = 0.5,
) -> np.ndarray:
    """Random event sequences, ``(n, length)`` int64, column 0 ``no_event``.

    Each later step draws, with probability ``relevant_fraction``, among the events that
    move the task's current state (if any does), else uniformly over the whole alphabet.
    ``task`` is one index or an ``(n,)`` array of them.
    """
    tasks = np.broadcast_to(np.asarray(task, dtype=np.int64), (n,))
    n_events = walk.table.shape[2]
    events = np.empty((n, length), dtype=np.int64)
    events[:, 0] = no_event
    q = walk.table[tasks, walk.initial[tasks], no_event].astype(np.int64)
    for k in range(1, length):
        successors = walk.table[tasks, q]  # (n, n_events)
        moving = successors != q[:, None]
        scores = rng.random((n, n_events))
        guided = np.where(moving, scores, -1.0).argmax(axis=1)
        uniform = rng.integers(0, n_events, size=n)
        use_guided = (rng.random(n) < relevant_fraction) & moving.any(axis=1)
        events[:, k] = np.where(use_guided, guided, uniform)
        q = successors[np.arange(n), events[:, k]]
    return events


def build_dataset(
    tasks: Sequence[TaskSpec] | Sequence[Any],
    config: DatasetConfig = DatasetConfig(),
    *,
    embedder: Embedder,
    progress: Callable[[int, int], None] | None = None,
) -> Dataset:
    """Build dataset D for ``tasks`` (``TaskSpec`` or library ``Task`` objects).

    ``progress(done, total)`` is called after each task (the CLI drives a bar with it).
    Raises :class:`DatasetError` for a task without commands or with duplicate ids.
    """
    specs = [t if isinstance(t, TaskSpec) else task_specs_from_library([t])[0] for t in tasks]
    if not specs:
        raise DatasetError("no tasks to build a dataset from")
    _validate(specs, config)
    rng = np.random.default_rng(config.seed)
    event_names = global_alphabet([s.dfa for s in specs])
    no_event = event_names.index(NO_EVENT)

    # Global sub-task classes keyed by description; within one task, different labels
    # with the same sentence stay apart.
    subtask_index: dict[str, int] = {}
    state_class: list[list[int]] = []
    for spec in specs:
        texts = spec.subtask_texts()
        label_of_text: dict[str, Hashable] = {}
        row = []
        for text, label in zip(texts, spec.dfa.labels, strict=True):
            key = text
            if label_of_text.setdefault(text, label) != label:
                key = f"{text} [{label}]"
            row.append(subtask_index.setdefault(key, len(subtask_index)))
        state_class.append(row)
    subtask_names = tuple(subtask_index)
    walk = build_walk_tables([s.dfa for s in specs], event_names, state_class)

    command_texts: list[str] = []
    command_task: list[int] = []
    command_role: list[int] = []  # 0 training, 1 validation paraphrase, 2 held out
    training, validation = _set_validation_apart(specs, config)
    variants = _paraphrases(specs, config, training)
    for t, spec in enumerate(specs):
        rows = [(c, 0) for c in (*training[t], *variants[t])]
        rows += [(c, 1) for c in validation[t]] + [(c, 2) for c in spec.held_out]
        for text, role in rows:
            command_texts.append(text)
            command_task.append(t)
            command_role.append(role)
    command_task_arr = np.array(command_task, dtype=np.int32)
    command_role_arr = np.array(command_role, dtype=np.int8)
    command_heldout_arr = command_role_arr == 2
    command_val_arr = command_role_arr == 1
    # The validation rows' commands draw from their own stream, as the choice of them does.
    val_rng = np.random.default_rng([config.seed, 0x7A1, 1])

    n_main, n_held = config.sequences_per_task, config.heldout_per_task
    rows_events, rows_task, rows_command, rows_split = [], [], [], []
    for t, spec in enumerate(specs):
        n_rows = n_main + (n_held if spec.held_out else 0)
        walks = random_walks(
            walk,
            t,
            n_rows,
            config.length,
            no_event=no_event,
            rng=rng,
            relevant_fraction=config.relevant_fraction,
        )
        train_cmd = np.flatnonzero((command_task_arr == t) & (command_role_arr == 0))
        held_cmd = np.flatnonzero((command_task_arr == t) & command_heldout_arr)
        val_cmd = np.flatnonzero((command_task_arr == t) & command_val_arr)
        # Cycle through the commands so each appears about equally often.
        commands = np.concatenate(
            [
                train_cmd[rng.permutation(n_main) % len(train_cmd)],
                held_cmd[rng.permutation(n_rows - n_main) % max(len(held_cmd), 1)],
            ]
        )
        n_val = round(config.val_fraction * n_main)
        n_test = round(config.test_fraction * n_main)
        split = np.zeros(n_rows, dtype=np.int8)
        order = rng.permutation(n_main)
        split[order[:n_val]] = 1
        split[order[n_val : n_val + n_test]] = 2
        split[n_main:] = 3
        if len(val_cmd) and n_val:
            commands[order[:n_val]] = val_cmd[val_rng.permutation(n_val) % len(val_cmd)]
        rows_events.append(walks)
        rows_task.append(np.full(n_rows, t, dtype=np.int32))
        rows_command.append(commands)
        rows_split.append(split)
        if progress is not None:
            progress(t + 1, len(specs))
    events = np.concatenate(rows_events).astype(np.int32)
    task_arr = np.concatenate(rows_task)
    _, subtasks = walk.run(task_arr, events)

    texts = list(dict.fromkeys(command_texts + list(subtask_names)))
    vectors = np.asarray(embedder.embed(texts), dtype=np.float32)
    if vectors.ndim != 2 or vectors.shape[0] != len(texts):
        raise DatasetError(
            f"embedder returned shape {vectors.shape} for {len(texts)} texts, expected (n, dim)"
        )
    vector_of = {text: vectors[i] for i, text in enumerate(texts)}
    tokens = mask = None
    if config.token_embeddings:
        tokens, mask = _token_embeddings(
            embedder, command_texts, config.max_tokens, config.token_dtype
        )

    manifest = {
        "version": MANIFEST_VERSION,
        "config": dataclasses.asdict(config),
        "embedder": getattr(embedder, "name", type(embedder).__name__),
        "embed_dim": int(vectors.shape[1]),
        "events": list(event_names),
        "subtasks": list(subtask_names),
        "commands": command_texts,
        "tasks": [
            {
                "id": spec.id,
                "events": list(spec.dfa.events),
                "n_states": spec.dfa.n_states,
                "spec_hash": spec_hash(spec.dfa),
                "n_commands": len(training[t]),
                "n_paraphrases": len(variants[t]),
                "n_val_paraphrases": len(validation[t]),
                "n_held_out": len(spec.held_out),
            }
            for t, spec in enumerate(specs)
        ],
    }
    return Dataset(
        events=events,
        subtasks=subtasks.astype(np.int32),
        task=task_arr,
        command=np.concatenate(rows_command).astype(np.int32),
        split=np.concatenate(rows_split),
        command_embeddings=np.stack([vector_of[c] for c in command_texts]),
        command_task=command_task_arr,
        command_heldout=command_heldout_arr,
        command_val=command_val_arr if command_val_arr.any() else None,
        subtask_embeddings=np.stack([vector_of[s] for s in subtask_names]),
        walk=walk,
        event_names=event_names,
        subtask_names=subtask_names,
        task_ids=tuple(s.id for s in specs),
        command_texts=tuple(command_texts),
        manifest=manifest,
        command_tokens=tokens,
        command_token_mask=mask,
    )


def _set_validation_apart(
    specs: Sequence[TaskSpec], config: DatasetConfig
) -> tuple[list[tuple[str, ...]], list[tuple[str, ...]]]:
    """Each task's ``(training commands, validation paraphrases)``: the latter are
    :attr:`DatasetConfig.val_paraphrases` of its commands after the first, drawn with their
    own seed (so the walks, the pairing and the splits draw the same numbers as without
    them); the training ones keep their order."""
    k = config.val_paraphrases
    if k <= 0:
        return [tuple(spec.commands) for spec in specs], [() for _ in specs]
    rng = np.random.default_rng([config.seed, 0x7A1])
    training, validation = [], []
    for spec in specs:
        chosen = set((1 + rng.permutation(len(spec.commands) - 1)[:k]).tolist())
        training.append(tuple(c for i, c in enumerate(spec.commands) if i not in chosen))
        validation.append(tuple(spec.commands[i] for i in sorted(chosen)))
    return training, validation


def _paraphrases(
    specs: Sequence[TaskSpec], config: DatasetConfig, training: Sequence[Sequence[str]]
) -> list[tuple[str, ...]]:
    """Each task's synonym variants of its ``training`` commands (own seed: the walks, the
    pairing and the splits draw the same numbers with and without them); no variant equals
    any task's command, validation paraphrase or held-out paraphrase."""
    if config.paraphrases <= 0:
        return [() for _ in specs]
    from .paraphrase import SynonymError, check_groups, normalize, synonym_variants

    rng = np.random.default_rng([config.seed, 0x5A4E])
    taken = {normalize(c) for spec in specs for c in (*spec.commands, *spec.held_out)}
    out = []
    for spec, commands in zip(specs, training, strict=True):
        try:
            groups = check_groups(spec.synonyms)
        except SynonymError as err:
            raise DatasetError(f"task {spec.id!r}: {err}") from None
        made: list[str] = []
        for command in commands:
            new = synonym_variants(command, groups, config.paraphrases, rng, exclude=taken)
            taken.update(normalize(c) for c in new)
            made.extend(new)
        out.append(tuple(made))
    return out


def _validate(specs: Sequence[TaskSpec], config: DatasetConfig) -> None:
    if config.length < 1 or config.sequences_per_task < 1:
        raise DatasetError("length and sequences_per_task must be positive")
    if config.paraphrases < 0:
        raise DatasetError(f"paraphrases must be >= 0, got {config.paraphrases}")
    k = config.val_paraphrases
    if isinstance(k, bool) or not isinstance(k, int) or k < 0:
        raise DatasetError(f"val_paraphrases must be an int >= 0, got {k!r}")
    if config.token_dtype not in ("float32", "float16"):
        raise DatasetError(
            f"token_dtype must be 'float32' or 'float16', got {config.token_dtype!r}"
        )
    if not 0 <= config.val_fraction + config.test_fraction < 1:
        raise DatasetError("val_fraction + test_fraction must lie in [0, 1)")
    seen: set[str] = set()
    for spec in specs:
        if spec.id in seen:
            raise DatasetError(f"duplicate task id {spec.id!r}")
        seen.add(spec.id)
        if not spec.commands:
            raise DatasetError(f"task {spec.id!r} has no training commands")
        if k and len(spec.commands) < k + 2:
            raise DatasetError(
                f"task {spec.id!r} has {len(spec.commands)} commands: val_paraphrases={k} "
                f"needs at least {k + 2} (the canonical one and one more stay for training)"
            )


def _token_embeddings(
    embedder: Any, texts: Sequence[str], max_tokens: int | None, dtype: str = "float32",
    chunk: int = 1024,
):  # fmt: skip
    """``(tokens (n, max_tokens, dim) dtype, mask (n, max_tokens) bool)`` of ``texts``.

    The embedder is asked ``chunk`` texts at a time; each chunk's padded batch is kept
    (in ``dtype``) until the table's width is known, then copied into the table and
    released, chunk by chunk, into pages the table touches only as it is written: about
    the memory of the table itself, never a padded float32 copy of the whole library
    beside it.
    """
    embed_tokens = getattr(embedder, "embed_tokens", None)
    if embed_tokens is None:
        try:
            from .embed import embed_tokens as module_embed_tokens
        except ImportError as error:
            raise DatasetError(
                "token_embeddings=True needs teamdfa.extract.embed.embed_tokens"
            ) from error

        def embed_tokens(batch):
            return module_embed_tokens(embedder, batch)

    chunks: list[tuple[np.ndarray, np.ndarray]] = []  # (vectors in dtype, token counts)
    for lo in range(0, len(texts), chunk):
        raw = embed_tokens(list(texts[lo : lo + chunk]))
        if hasattr(raw, "vectors"):  # teamdfa.extract.embed.TokenEmbeddings: padded
            present = np.asarray(raw.mask, dtype=bool)
            counts = present.sum(axis=1)
            if not np.array_equal(present, np.arange(present.shape[1]) < counts[:, None]):
                raise DatasetError("token embeddings must put each command's real tokens first")
            chunks.append((np.asarray(raw.vectors).astype(dtype, copy=False), counts))
        else:  # a list of (n_tokens_i, dim) arrays
            items = [np.asarray(item, dtype=dtype) for item in raw]
            counts = np.array([len(item) for item in items], dtype=np.int64)
            vectors = np.zeros((len(items), counts.max(), items[0].shape[-1]), dtype=dtype)
            for i, item in enumerate(items):
                vectors[i, : len(item)] = item
            chunks.append((vectors, counts))
        del raw
    counts = np.concatenate([c for _, c in chunks])
    if max_tokens is None:
        max_tokens = int(counts.max())
    elif counts.max() > max_tokens:
        longest = int(np.argmax(counts))
        raise DatasetError(
            f"{int((counts > max_tokens).sum())} commands have more than max_tokens = "
            f"{max_tokens} tokens, the longest {counts[longest]}: {texts[longest]!r} "
            "(raise the limit, or leave it unset to pad to the longest)"
        )
    tokens = np.zeros((len(counts), max_tokens, chunks[0][0].shape[-1]), dtype=dtype)
    row = 0
    while chunks:
        vectors, _ = chunks.pop(0)  # the table owns the rows now
        width = min(vectors.shape[1], max_tokens)
        tokens[row : row + len(vectors), :width] = vectors[:, :width]
        row += len(vectors)
        del vectors
    return tokens, np.arange(max_tokens) < counts[:, None]


# ------------------------------------------------------------------------------ disk
_ARRAYS = (
    "events",
    "subtasks",
    "task",
    "command",
    "split",
    "command_embeddings",
    "command_task",
    "command_heldout",
    "subtask_embeddings",
)


def save_dataset(data: Dataset, directory: str | os.PathLike) -> Path:
    """Write ``dataset.safetensors`` + ``manifest.json`` into ``directory`` (atomically
    per file); returns the directory. The tensors are streamed to the file (a library of
    1,000 procedural tasks holds 5 GB of token embeddings: no second copy in memory)."""
    from safetensors.numpy import save_file

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    tensors = {name: np.ascontiguousarray(getattr(data, name)) for name in _ARRAYS}
    tensors["command_heldout"] = tensors["command_heldout"].astype(np.uint8)
    if data.command_val is not None:
        tensors["command_val"] = data.command_val.astype(np.uint8)
    tensors["walk_table"] = data.walk.table
    tensors["walk_state_class"] = data.walk.state_class
    tensors["walk_initial"] = data.walk.initial
    tensors["walk_n_states"] = data.walk.n_states
    if data.command_tokens is not None:
        tensors["command_tokens"] = data.command_tokens
        tensors["command_token_mask"] = data.command_token_mask.astype(np.uint8)
    manifest = dict(data.manifest)
    with atomic_path(directory / TENSOR_FILE) as temporary:
        save_file(tensors, temporary)
        manifest["tensor_sha256"] = file_sha256(temporary)
    manifest["counts"] = data.split_counts()
    atomic_write_bytes(directory / MANIFEST_FILE, json.dumps(manifest, indent=2).encode())
    return directory


def load_dataset(directory: str | os.PathLike) -> Dataset:
    """Read a dataset written by :func:`save_dataset`; checks the hash and the shapes.

    Raises :class:`DatasetError` naming the file for a missing, corrupted or
    inconsistent dataset.
    """
    from safetensors import safe_open

    directory = Path(directory)
    manifest_path, tensor_path = directory / MANIFEST_FILE, directory / TENSOR_FILE
    for path in (manifest_path, tensor_path):
        if not path.is_file():
            raise DatasetError(f"{path}: missing dataset file")
    try:
        manifest = json.loads(manifest_path.read_text())
    except json.JSONDecodeError as error:
        raise DatasetError(f"{manifest_path}: not valid JSON ({error})") from error
    if manifest.get("version") != MANIFEST_VERSION:
        raise DatasetError(f"{manifest_path}: unsupported version {manifest.get('version')!r}")
    # Hashed in chunks, then read tensor by tensor with pread (safetensors >= 0.8; older
    # ones map the file): memory for the arrays only, not the file's bytes as well.
    if file_sha256(tensor_path) != manifest.get("tensor_sha256"):
        raise DatasetError(f"{tensor_path}: content does not match the manifest's sha256")
    try:
        try:
            opened = safe_open(str(tensor_path), framework="np", backend="pread")
        except TypeError:  # no backend argument before safetensors 0.8
            opened = safe_open(str(tensor_path), framework="np")
        with opened as file:
            arrays = {name: file.get_tensor(name) for name in file.keys()}
    except Exception as error:  # safetensors raises its own error type
        raise DatasetError(f"{tensor_path}: unreadable safetensors ({error})") from error
    missing = [n for n in (*_ARRAYS, "walk_table") if n not in arrays]
    if missing:
        raise DatasetError(f"{tensor_path}: missing tensors {missing}")
    names = manifest["events"], manifest["subtasks"], manifest["commands"]
    if arrays["walk_table"].shape[2] != len(names[0]):
        raise DatasetError(f"{tensor_path}: walk_table does not match the manifest's events")
    config = manifest.get("config", {})
    data = Dataset(
        **{name: arrays[name] for name in _ARRAYS if name != "command_heldout"},
        command_heldout=arrays["command_heldout"].astype(bool),
        walk=WalkTables(
            table=arrays["walk_table"],
            state_class=arrays["walk_state_class"],
            initial=arrays["walk_initial"],
            n_states=arrays["walk_n_states"],
        ),
        event_names=tuple(names[0]),
        subtask_names=tuple(names[1]),
        task_ids=tuple(t["id"] for t in manifest["tasks"]),
        command_texts=tuple(names[2]),
        manifest={k: v for k, v in manifest.items() if k not in ("tensor_sha256", "counts")},
        command_tokens=arrays.get("command_tokens"),
        command_token_mask=(
            arrays["command_token_mask"].astype(bool) if "command_token_mask" in arrays else None
        ),
        command_val=arrays["command_val"].astype(bool) if "command_val" in arrays else None,
    )
    object.__setattr__(data, "source", (str(directory.resolve()), manifest["tensor_sha256"]))
    if data.command_val is not None and data.command_val.shape != data.command_task.shape:
        raise DatasetError(f"{tensor_path}: command_val does not match the commands")
    if data.events.shape[1] != config.get("length", data.events.shape[1]):
        raise DatasetError(f"{tensor_path}: sequence length differs from the manifest's config")
    return data


def _reload(directory: str, sha256: str) -> Dataset:
    """Unpickle a :attr:`Dataset.source` reference: the same dataset, read again."""
    data = load_dataset(directory)
    if data.source is None or data.source[1] != sha256:
        raise DatasetError(f"{directory}: the dataset changed on disk since it was read")
    return data


def dataset_config_from_manifest(manifest: Mapping[str, Any]) -> DatasetConfig:
    """The :class:`DatasetConfig` a manifest was built with."""
    known = {f.name for f in dataclasses.fields(DatasetConfig)}
    return DatasetConfig(**{k: v for k, v in manifest.get("config", {}).items() if k in known})


class _ToyEmbedder:
    """A deterministic bag-of-characters embedder for doctests (dim 16)."""

    name = "toy"

    def embed(self, texts: Sequence[str]) -> np.ndarray:
        out = np.zeros((len(texts), 16), dtype=np.float32)
        for i, text in enumerate(texts):
            for j, ch in enumerate(text):
                out[i, (ord(ch) + j) % 16] += 1.0
            out[i] /= max(np.linalg.norm(out[i]), 1e-6)
        return out
