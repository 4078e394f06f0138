"""The :class:`Task` value (a spec DFA with its language) and the :class:`TaskLibrary`.

A task is what the distiller trains on and the extractor checks against: a DFA
whose states are sub-tasks, one description line per sub-task, the natural
language commands that mean it (a training split and a held-out split of 6
paraphrases, the paper's robustness test, Sec. V-C), the scenario it runs in and,
for heterogeneous teams, the role views (each role's sub-task in each state).

Examples:
    >>> from teamdfa.automata.library import load_library
    >>> task = load_library()["T2"]
    >>> task.dfa.run_labels(["Spotted enemy", "Blue", "Switch", "Goal"])
    ('Find blue flag', 'Find blue flag', 'Navigate to switch', 'Go to goal', 'Task complete')
    >>> len(task.held_out)
    6
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Hashable, Iterable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from ..dfa import DFA, StateName
from ..errors import SpecError

__all__ = ["HELD_OUT_PER_TASK", "Task", "TaskLibrary", "relevant_events"]

#: Number of held-out paraphrases per task (kept out of every training split).
HELD_OUT_PER_TASK = 6


@dataclass(frozen=True)
class Task:
    """One task: a spec DFA over the global alphabet plus its natural language.

    Attributes:
        id: stable identifier, e.g. ``"T2"``, ``"retrieve-flag/blue"``,
            ``"multi-room/from-room-2"``, ``"sar/mutex"``, ``"procedural/3f9a..."``.
        family: ``"representation"`` (T0-T6), ``"multi-room"``, ``"retrieve-flag"``,
            ``"search-rescue"`` or ``"procedural"``.
        scenario: environment the task runs in: ``"multi_room"``, ``"retrieve_flag"``,
            ``"search_rescue"`` or ``"none"`` (automaton only).
        dfa: the task automaton; state names are the sub-task names (labels equal
            names for library tasks), the initial state is the first sub-task.
        descriptions: one line per state of ``dfa``, aligned with ``dfa.states``.
        commands: training paraphrases of the team command.
        held_out: the held-out paraphrases (never in a training split).
        relevant_events: the events that change the state somewhere, in alphabet
            order; every other event self-loops in every state.
        role_labels: for heterogeneous teams, ``((role, labels), ...)`` where
            ``labels`` is aligned with ``dfa.states`` and names that role's sub-task
            in each state; empty for homogeneous tasks.
        synonyms: groups of interchangeable phrases in this task's commands (its
            library file's ``"synonyms"``), for text-level augmentation
            (:mod:`teamdfa.extract.paraphrase`); empty: none.
    """

    id: str
    family: str
    scenario: str
    dfa: DFA
    descriptions: tuple[str, ...]
    commands: tuple[str, ...]
    held_out: tuple[str, ...]
    relevant_events: tuple[str, ...]
    role_labels: tuple[tuple[str, tuple[str, ...]], ...] = ()
    synonyms: tuple[tuple[str, ...], ...] = ()

    def __post_init__(self) -> None:
        if len(self.descriptions) != self.dfa.n_states:
            raise SpecError(
                f"task {self.id!r}: {len(self.descriptions)} descriptions for "
                f"{self.dfa.n_states} states",
                item=self.id,
            )
        for role, labels in self.role_labels:
            if len(labels) != self.dfa.n_states:
                raise SpecError(
                    f"task {self.id!r}: role {role!r} has {len(labels)} labels for "
                    f"{self.dfa.n_states} states",
                    item=role,
                )

    # ------------------------------------------------------------------ views
    @property
    def command(self) -> str:
        """The first training command (a canonical phrasing)."""
        return self.commands[0]

    @property
    def subtasks(self) -> tuple[Hashable, ...]:
        """The distinct sub-task labels, in state order."""
        return tuple(dict.fromkeys(self.dfa.labels))

    @property
    def roles(self) -> tuple[str, ...]:
        """Role names with a role view (``("scout", "carrier")`` for search-and-rescue)."""
        return tuple(role for role, _ in self.role_labels)

    def texts(self, split: str = "train") -> tuple[str, ...]:
        """The commands of one split: ``"train"``, ``"held_out"`` or ``"all"``."""
        if split == "train":
            return self.commands
        if split == "held_out":
            return self.held_out
        if split == "all":
            return (*self.commands, *self.held_out)
        raise SpecError(f"unknown split {split!r} (train, held_out, all)", item=split)

    def description(self, state: StateName) -> str:
        """The one-line description of the sub-task in ``state``."""
        return self.descriptions[self.dfa.state_index(state)]

    def role_dfa(self, role: str) -> DFA:
        """The same automaton, labelled with ``role``'s sub-task in each state.

        Examples:
            >>> from teamdfa.automata.library import load_library
            >>> scout = load_library()["sar/mutex"].role_dfa("scout")
            >>> scout.run_labels(["Target 1 found", "Target 1 lifted", "Target 1 rescued"])
            ('Search for target 1', 'Hold position', 'Hold position', 'Search for target 2')
        """
        return self.dfa.replace(labels=self._role(role))

    def role_view(self, state: StateName) -> dict[str, str]:
        """Every role's sub-task in ``state``: ``{"scout": ..., "carrier": ...}``."""
        index = self.dfa.state_index(state)
        return {role: labels[index] for role, labels in self.role_labels}

    def to_spec(self, format: str = "json") -> str:
        """The task as a teamdfa spec (plain form), with the command and sub-task descriptions.

        ``loads_spec(task.to_spec()) == task.dfa``.
        """
        from ..spec import dumps_spec

        return dumps_spec(
            self.dfa,
            format=format,
            name=self.id,
            description=self.command,
            descriptions=dict(zip(self.dfa.states, self.descriptions, strict=True)),
        )

    def _role(self, role: str) -> tuple[str, ...]:
        for name, labels in self.role_labels:
            if name == role:
                return labels
        raise SpecError(
            f"task {self.id!r} has no role {role!r} (roles: {list(self.roles)})", item=role
        )

    # --------------------------------------------------------------- identity
    def to_dict(self) -> dict:
        """A JSON-ready structural dump (spec, texts, roles): the input of the content hash."""
        d = self.dfa
        return {
            "id": self.id,
            "family": self.family,
            "scenario": self.scenario,
            "events": list(d.events),
            "states": [_jsonable(q) for q in d.states],
            "labels": [_jsonable(q) for q in d.labels],
            "table": d.table.tolist(),
            "initial": d.initial,
            "accepting": sorted(d.accepting),
            "descriptions": list(self.descriptions),
            "commands": list(self.commands),
            "held_out": list(self.held_out),
            "roles": {role: list(labels) for role, labels in self.role_labels},
        }

    def content_hash(self) -> str:
        """SHA-256 (hex) of :meth:`to_dict` as canonical JSON."""
        return _sha256(self.to_dict())


class TaskLibrary:
    """An ordered, versioned collection of tasks with lookup by id.

    Examples:
        >>> from teamdfa.automata.library import load_library
        >>> library = load_library()
        >>> library["sar/1-first"].family
        'search-rescue'
        >>> len(library.library_hash())
        64
    """

    def __init__(self, tasks: Iterable[Task], *, version: str) -> None:
        self.tasks: tuple[Task, ...] = tuple(tasks)
        self.version = version
        self._by_id: dict[str, Task] = {}
        for task in self.tasks:
            if task.id in self._by_id:
                raise SpecError(f"duplicate task id {task.id!r}", item=task.id)
            self._by_id[task.id] = task
        self._hash: str | None = None

    def __getitem__(self, task_id: str) -> Task:
        task = self._by_id.get(task_id)
        if task is None:
            raise SpecError(
                f"unknown task id {task_id!r} (known: {', '.join(self._by_id)})", item=task_id
            )
        return task

    def get(self, task_id: str, default: Task | None = None) -> Task | None:
        """The task ``task_id``, or ``default``."""
        return self._by_id.get(task_id, default)

    def __contains__(self, task_id: object) -> bool:
        return task_id in self._by_id

    def __iter__(self) -> Iterator[Task]:
        return iter(self.tasks)

    def __len__(self) -> int:
        return len(self.tasks)

    def __repr__(self) -> str:
        return f"TaskLibrary(version={self.version!r}, n_tasks={len(self.tasks)})"

    @property
    def ids(self) -> tuple[str, ...]:
        """Task ids, in library order."""
        return tuple(self._by_id)

    def family(self, family: str) -> tuple[Task, ...]:
        """The tasks of one family, in library order."""
        return tuple(task for task in self.tasks if task.family == family)

    def library_hash(self) -> str:
        """SHA-256 (hex) over the version and every task's spec, texts and roles."""
        if self._hash is None:
            self._hash = _sha256(
                {"version": self.version, "tasks": [task.to_dict() for task in self.tasks]}
            )
        return self._hash


def relevant_events(dfa: DFA) -> tuple[str, ...]:
    """Events that leave some state, in alphabet order (all others self-loop everywhere).

    Examples:
        >>> d = DFA.from_dict({"a": {"x": "b"}, "b": {}}, events=["x", "y"], initial="a")
        >>> relevant_events(d)
        ('x',)
    """
    moves = dfa.table != np.arange(dfa.n_states)[:, None]
    return tuple(e for e, moved in zip(dfa.events, moves.any(axis=0), strict=True) if moved)


def _jsonable(value: object) -> object:
    if isinstance(value, tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, Sequence) and not isinstance(value, str):
        return [_jsonable(v) for v in value]
    return value


def _sha256(payload: object) -> str:
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return hashlib.sha256(text.encode()).hexdigest()
