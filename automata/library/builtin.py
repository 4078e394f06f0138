"""The built-in task library: every task the paper evaluates, as a spec DFA plus its language.

Families (:attr:`Task.family`) and their sub-task names (state names of the DFAs):

* ``representation`` (**T0-T6**, paper Sec. V-A; scenario ``"none"``):

  - T0/T1/T2: ``Find red|green|blue flag -> Navigate to switch -> Go to goal ->
    Task complete`` on the flag colour, ``Switch``, ``Goal``. The flag is a waypoint
    (found, not carried): ``Flag lost`` is irrelevant here.
  - T3: ``Search wide -> Navigate to base -> Task complete`` on ``Found base``, ``Goal``.
  - T4: ``Find mission flag -> Defend wide formation -> Defend tight formation`` on any
    flag colour, then ``Spotted enemy`` (the paper's defend task).
  - T5: ``Navigate to switch -> Go to goal -> Task complete``.
  - T6: ``Search wide -> Defend wide formation -> Defend tight formation`` on
    ``Found base``, ``Spotted enemy``.

* ``multi-room`` (Sec. V-B; scenario ``"multi_room"``): ``Press yellow switch -> Press
  orange switch -> Press violet switch -> Go to goal -> Task complete``; task
  ``multi-room`` starts in room 1, ``multi-room/from-room-k`` (k = 2, 3, 4) at the
  sub-task of room k (the per-robot command for a robot starting there).
* ``retrieve-flag`` (Sec. V-D; scenario ``"retrieve_flag"``): ``Find <c> flag -> Bring flag
  to switch -> Go to goal -> Task complete``; ``Flag lost`` while carrying returns to
  ``Find <c> flag``. Variants with several flags ``retrieve-flag/c1-c2[-c3]`` collect them
  in order (``Find c1 flag -> Find c2 flag -> ... -> Bring flags to switch``); ``Flag
  lost`` returns to finding the flag picked up last.
* ``search-rescue`` (Sec. V-C; scenario ``"search_rescue"``), ids ``sar/either``,
  ``sar/1-first``, ``sar/2-first``, ``sar/mutex``: the product (:func:`compose`) of one
  automaton per target, ``Search for target i -> Lift target i -> Carry target i to bay
  i -> Target i rescued``, intersected with an ordering automaton for the family
  (``1-first``: lifting target 2 before target 1 is rescued fails; ``2-first``: the
  mirror; ``mutex``: finding target 2 before target 1 is rescued fails; ``either``: no
  constraint), then minimized by labels. A team sub-task is ``"<target 1 stage>; <target
  2 stage>"`` (e.g. ``"Search for target 1; Lift target 2"``), ``"Task complete"`` once
  both are rescued and ``"Constraint violated"`` in the absorbing failure state. Role
  views (:meth:`Task.role_dfa`): the ``scout`` sub-task is ``Search for targets 1 and
  2``, ``Search for target i`` or ``Hold position``; the ``carrier`` sub-task is ``Lift
  target i``, ``Carry target i to bay i`` or ``Wait for a found target`` (with the
  family's priority when both targets qualify: target 2 first for ``2-first``, target 1
  otherwise); both are ``Task complete`` / ``Constraint violated`` at the end.

Every DFA is over :data:`~teamdfa.automata.library.events.GLOBAL_EVENTS`.

Examples:
    >>> library = load_library()
    >>> library["retrieve-flag/purple"].dfa.run_labels(["Purple", "Flag lost", "Purple"])
    ('Find purple flag', 'Bring flag to switch', 'Find purple flag', 'Bring flag to switch')
    >>> library["multi-room/from-room-3"].dfa.initial_name
    'Press violet switch'
"""

from __future__ import annotations

import functools
import json
from collections.abc import Mapping, Sequence
from importlib import resources

from ..dfa import DFA
from ..errors import SpecError
from .events import FLAG_COLOURS, GLOBAL_EVENTS
from .task import HELD_OUT_PER_TASK, Task, TaskLibrary, relevant_events

__all__ = [
    "LIBRARY_VERSION",
    "SAR_FAMILIES",
    "load_library",
    "search_rescue_components",
    "search_rescue_reference",
    "subtask_descriptions",
]

#: Version of the built-in library; bump it whenever a spec or a command changes.
LIBRARY_VERSION = "1.1.0"

#: The four search-and-rescue DFA families of the paper (Table "search-and-rescue").
SAR_FAMILIES = ("either", "1-first", "2-first", "mutex")

#: One task's texts in its library file: (commands, held-out commands, synonym groups).
_Texts = tuple[tuple[str, ...], tuple[str, ...], tuple[tuple[str, ...], ...]]
_DATA_FILES = ("representation.json", "multi_room.json", "retrieve_flag.json", "search_rescue.json")
_STAGES = ("search", "lift", "carry", "rescued")
_STAGE_EVENTS = ("found", "lifted", "rescued")
_COMPLETE = "Task complete"
#: Family -> (release target, forbidden event): the event fails the task before the
#: release target is rescued.
_CONSTRAINTS = {
    "1-first": (1, "Target 2 lifted"),
    "2-first": (2, "Target 1 lifted"),
    "mutex": (1, "Target 2 found"),
}
_VIOLATED = "Constraint violated"


@functools.cache
def load_library() -> TaskLibrary:
    """The built-in :class:`TaskLibrary` (built once per process, then cached).

    Examples:
        >>> library = load_library()
        >>> library.version, len(library) > 20
        ('1.1.0', True)
        >>> library["T4"].dfa.run_labels(["Green", "Spotted enemy"])
        ('Find mission flag', 'Defend wide formation', 'Defend tight formation')
    """
    texts = _load_texts()
    tasks: list[Task] = []
    for task_id, dfa in _representation_dfas().items():
        tasks.append(_task(task_id, "representation", "none", dfa, texts))
    for task_id, dfa in _multi_room_dfas().items():
        tasks.append(_task(task_id, "multi-room", "multi_room", dfa, texts))
    for task_id, dfa in _retrieve_flag_dfas().items():
        tasks.append(_task(task_id, "retrieve-flag", "retrieve_flag", dfa, texts))
    for family in SAR_FAMILIES:
        dfa, roles = _search_rescue(family)
        tasks.append(
            _task(f"sar/{family}", "search-rescue", "search_rescue", dfa, texts, roles=roles)
        )
    missing = set(texts) - {task.id for task in tasks}
    if missing:
        raise SpecError(f"commands given for unknown task ids {sorted(missing)}")
    return TaskLibrary(tasks, version=LIBRARY_VERSION)


@functools.cache
def subtask_descriptions() -> dict[str, str]:
    """``{sub-task name: one-line description}`` for every built-in sub-task (a copy is cheap).

    Examples:
        >>> subtask_descriptions()["Bring flag to switch"]
        'Carry the collected flag to the switch and set it down there.'
    """
    return dict(_read_json("subtasks.json")["subtasks"])


def search_rescue_components(family: str) -> tuple[DFA, ...]:
    """The per-target automata (and, except for ``either``, the ordering automaton) of a family.

    Their product (:func:`teamdfa.automata.product.product`, ``accept="and"``) is the
    language of ``sar/<family>``; the library task is that product relabelled and
    minimized by labels.

    Examples:
        >>> [d.n_states for d in search_rescue_components("mutex")]
        [4, 4, 5]
    """
    if family not in SAR_FAMILIES:
        raise SpecError(f"unknown search-and-rescue family {family!r} (known: {SAR_FAMILIES})")
    components = [_target_automaton(1), _target_automaton(2)]
    constraint = _ordering_automaton(family)
    if constraint is not None:
        components.append(constraint)
    return tuple(components)


def search_rescue_reference(family: str, word: Sequence[str]) -> list[tuple[str, str, str]]:
    """A plain simulation of search-and-rescue: ``(team, scout, carrier)`` sub-task per step.

    Written without automata (per-target stage counters and the family's
    constraint), as the reference the product construction is tested against.

    Examples:
        >>> search_rescue_reference("1-first", ["Target 2 found"])[-1]
        ('Search for target 1; Lift target 2', 'Search for target 1', 'Wait for a found target')
        >>> search_rescue_reference("mutex", ["Target 2 found"])[-1]
        ('Constraint violated', 'Constraint violated', 'Constraint violated')
    """
    if family not in SAR_FAMILIES:
        raise SpecError(f"unknown search-and-rescue family {family!r} (known: {SAR_FAMILIES})")
    stages = [0, 0]
    violated = False
    trace = [_sar_labels(family, stages, violated)]
    for event in word:
        if violated:
            pass
        elif _forbidden(family, event, stages):
            violated = True
        else:
            for i in (0, 1):
                if stages[i] < 3 and event == f"Target {i + 1} {_STAGE_EVENTS[stages[i]]}":
                    stages[i] += 1
        trace.append(_sar_labels(family, stages, violated))
    return trace


# ------------------------------------------------------------------ task assembly
def _task(
    task_id: str,
    family: str,
    scenario: str,
    dfa: DFA,
    texts: Mapping[str, _Texts],
    *,
    roles: tuple[tuple[str, tuple[str, ...]], ...] = (),
) -> Task:
    if task_id not in texts:
        raise SpecError(f"no commands for task {task_id!r}", item=task_id)
    commands, held_out, synonyms = texts[task_id]
    if len(held_out) != HELD_OUT_PER_TASK:
        raise SpecError(
            f"task {task_id!r} has {len(held_out)} held-out commands, expected {HELD_OUT_PER_TASK}",
            item=task_id,
        )
    return Task(
        id=task_id,
        family=family,
        scenario=scenario,
        dfa=dfa,
        descriptions=tuple(_describe(label) for label in dfa.labels),
        commands=commands,
        held_out=held_out,
        relevant_events=relevant_events(dfa),
        role_labels=roles,
        synonyms=synonyms,
    )


def _describe(label: object) -> str:
    lines = subtask_descriptions()
    if label in lines:
        return lines[label]
    parts = str(label).split("; ")
    if len(parts) == 2 and all(part in lines for part in parts):
        return f"{lines[parts[0]]} Meanwhile, for the other target: {lines[parts[1]]}"
    raise SpecError(f"no description for sub-task {label!r}", item=label)


def _load_texts() -> dict[str, _Texts]:
    """``{task id: (commands, held-out commands, the file's synonym groups)}``.

    The groups are checked where they are used (``teamdfa.extract.paraphrase``).
    """
    out: dict[str, _Texts] = {}
    for name in _DATA_FILES:
        data = _read_json(name)
        templates = data.get("templates", {})
        synonyms = tuple(tuple(group) for group in data.get("synonyms", ()))
        for task_id, entry in data["tasks"].items():
            if "template" in entry:
                template = templates[entry["template"]]
                fill = entry["fill"]
                commands = tuple(c.format(**fill) for c in template["commands"])
                held_out = tuple(c.format(**fill) for c in template["held_out"])
            else:
                commands, held_out = tuple(entry["commands"]), tuple(entry["held_out"])
            if task_id in out:
                raise SpecError(f"{name}: duplicate task id {task_id!r}", item=task_id)
            out[task_id] = (commands, held_out, synonyms)
    return out


def _read_json(name: str) -> dict:
    text = resources.files(__package__).joinpath(name).read_text(encoding="utf-8")
    return json.loads(text)


# ---------------------------------------------------------------- hand-written DFAs
def _chain(steps: Sequence[tuple[str, str | Sequence[str]]], final: str = _COMPLETE) -> dict:
    """``{sub-task: {event: next sub-task}}`` for a sequence of ``(sub-task, until-events)``."""
    transitions: dict[str, dict[str, str]] = {}
    names = [name for name, _ in steps] + [final]
    for (name, until), successor in zip(steps, names[1:], strict=True):
        events = [until] if isinstance(until, str) else list(until)
        transitions[name] = dict.fromkeys(events, successor)
    transitions[final] = {}
    return transitions


def _from_chain(transitions: dict, final: str = _COMPLETE) -> DFA:
    first = next(iter(transitions))
    return DFA.from_dict(transitions, events=GLOBAL_EVENTS, initial=first, accepting=[final])


def _representation_dfas() -> dict[str, DFA]:
    out = {}
    for task_id, colour in (("T0", "Red"), ("T1", "Green"), ("T2", "Blue")):
        steps = [
            (f"Find {colour.lower()} flag", colour),
            ("Navigate to switch", "Switch"),
            ("Go to goal", "Goal"),
        ]
        out[task_id] = _from_chain(_chain(steps))
    out["T3"] = _from_chain(_chain([("Search wide", "Found base"), ("Navigate to base", "Goal")]))
    defend = ("Defend wide formation", "Spotted enemy")
    final = "Defend tight formation"
    out["T4"] = _from_chain(_chain([("Find mission flag", FLAG_COLOURS), defend], final), final)
    out["T5"] = _from_chain(_chain([("Navigate to switch", "Switch"), ("Go to goal", "Goal")]))
    out["T6"] = _from_chain(_chain([("Search wide", "Found base"), defend], final), final)
    return out


def _multi_room_dfas() -> dict[str, DFA]:
    steps = [
        ("Press yellow switch", "Yellow switch"),
        ("Press orange switch", "Orange switch"),
        ("Press violet switch", "Violet switch"),
        ("Go to goal", "Goal"),
    ]
    out = {"multi-room": _from_chain(_chain(steps))}
    for room in (2, 3, 4):
        out[f"multi-room/from-room-{room}"] = _from_chain(_chain(steps[room - 1 :]))
    return out


def _retrieve_flag_dfas() -> dict[str, DFA]:
    orders = [(c,) for c in FLAG_COLOURS] + [
        ("Blue", "Green"),
        ("Green", "Blue"),
        ("Purple", "Red"),
        ("Red", "Purple"),
        ("Green", "Purple"),
        ("Purple", "Green"),
        ("Red", "Green", "Blue"),
        ("Blue", "Green", "Red"),
    ]
    out = {}
    for order in orders:
        finds = [(f"Find {c.lower()} flag", c) for c in order]
        bring = "Bring flag to switch" if len(order) == 1 else "Bring flags to switch"
        transitions = _chain([*finds, (bring, "Switch"), ("Go to goal", "Goal")])
        # "Flag lost" while carrying: back to finding the flag picked up last.
        holding = [name for name, _ in finds[1:]] + [bring]
        for state, previous in zip(holding, finds, strict=True):
            transitions[state]["Flag lost"] = previous[0]
        out["retrieve-flag/" + "-".join(c.lower() for c in order)] = _from_chain(transitions)
    return out


# -------------------------------------------------------------- search-and-rescue
def _stage_name(i: int, stage: int) -> str:
    return ("Search for target {i}", "Lift target {i}", "Carry target {i} to bay {i}",
            "Target {i} rescued")[stage].format(i=i)  # fmt: skip


def _target_automaton(i: int) -> DFA:
    """``Search for target i -> Lift target i -> Carry target i to bay i -> Target i rescued``."""
    steps = [(_stage_name(i, s), f"Target {i} {_STAGE_EVENTS[s]}") for s in range(3)]
    final = _stage_name(i, 3)
    return _from_chain(_chain(steps, final), final)


def _ordering_automaton(family: str) -> DFA | None:
    """The family's constraint: the forbidden event before the release target is rescued fails.

    The monitor follows the release target's own stages (so "rescued" means the whole
    search-lift-carry sequence is done) and moves to an absorbing, rejecting
    ``violated`` state on the forbidden event before that.
    """
    if family not in _CONSTRAINTS:
        return None
    release, forbidden = _CONSTRAINTS[family]
    transitions: dict[str, dict[str, str]] = {}
    for stage in range(3):
        name = f"monitor: {_stage_name(release, stage)}"
        successor = f"monitor: {_stage_name(release, stage + 1)}"
        transitions[name] = {
            f"Target {release} {_STAGE_EVENTS[stage]}": successor,
            forbidden: "violated",
        }
    released = f"monitor: {_stage_name(release, 3)}"
    transitions[released] = {}
    transitions["violated"] = {}
    return DFA.from_dict(
        transitions,
        events=GLOBAL_EVENTS,
        initial=f"monitor: {_stage_name(release, 0)}",
        accepting=[q for q in transitions if q != "violated"],
    )


def _search_rescue(family: str) -> tuple[DFA, tuple[tuple[str, tuple[str, ...]], ...]]:
    from ..minimize import minimize
    from ..product import product

    components = search_rescue_components(family)
    joint = product(*components, accept="and")
    team, scout, carrier = [], [], []
    for state in joint.states:
        stages = [_stage_of(state[0]), _stage_of(state[1])]
        violated = len(state) == 3 and state[2] == "violated"
        labels = _sar_labels(family, stages, violated)
        team.append(labels[0])
        scout.append(labels[1])
        carrier.append(labels[2])
    roles = {}
    for name, labels in (("scout", scout), ("carrier", carrier)):
        view: dict[str, str] = {}
        for team_label, role_label in zip(team, labels, strict=True):
            if view.setdefault(team_label, role_label) != role_label:
                raise AssertionError(f"sar/{family}: role {name} is not a function of the state")
        roles[name] = view
    minimal = minimize(joint.replace(labels=tuple(team)), by="labels")
    if len(set(minimal.labels)) != minimal.n_states:
        raise AssertionError(f"sar/{family}: two minimal states share a sub-task")
    dfa = minimal.replace(states=minimal.labels)
    role_labels = tuple(
        (name, tuple(view[label] for label in dfa.labels)) for name, view in roles.items()
    )
    return dfa, role_labels


def _stage_of(name: object) -> int:
    text = str(name)
    for stage, prefix in enumerate(("Search", "Lift", "Carry")):
        if text.startswith(prefix):
            return stage
    return 3


def _forbidden(family: str, event: str, stages: Sequence[int]) -> bool:
    """Whether ``event`` now breaks the family's ordering constraint."""
    if family not in _CONSTRAINTS:
        return False
    release, forbidden = _CONSTRAINTS[family]
    return event == forbidden and stages[release - 1] < 3


def _sar_labels(family: str, stages: Sequence[int], violated: bool) -> tuple[str, str, str]:
    """``(team, scout, carrier)`` sub-tasks for the per-target ``stages`` (0..3) of a family."""
    if violated:
        return (_VIOLATED, _VIOLATED, _VIOLATED)
    if stages[0] == 3 and stages[1] == 3:
        return (_COMPLETE, _COMPLETE, _COMPLETE)
    team = f"{_stage_name(1, stages[0])}; {_stage_name(2, stages[1])}"
    # Scouts search every target not found yet, except what the mutex forbids.
    searchable = [
        i
        for i in (1, 2)
        if stages[i - 1] == 0 and not _forbidden(family, f"Target {i} found", stages)
    ]
    if len(searchable) == 2:
        scout = "Search for targets 1 and 2"
    elif searchable:
        scout = f"Search for target {searchable[0]}"
    else:
        scout = "Hold position"
    # Carriers move together: finish a carry first, then lift what the order allows.
    priority = (2, 1) if family == "2-first" else (1, 2)
    carrier = "Wait for a found target"
    carrying = [i for i in priority if stages[i - 1] == 2]
    liftable = [
        i
        for i in priority
        if stages[i - 1] == 1 and not _forbidden(family, f"Target {i} lifted", stages)
    ]
    if carrying:
        carrier = _stage_name(carrying[0], 2)
    elif liftable:
        carrier = _stage_name(liftable[0], 1)
    return (team, scout, carrier)
