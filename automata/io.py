"""DFA files: a versioned JSON schema that round-trips exactly, and Graphviz DOT.

The JSON schema (``version`` 1)::

    {"teamdfa": "dfa", "version": 1,
     "events": ["Blue", "Switch"],
     "states": ["find", "carry", "goal"],
     "labels": ["find the blue flag", "carry it home", "done"],
     "initial": "find",
     "accepting": ["goal"],
     "transitions": [[1, 0], [1, 2], [2, 2]]}

``transitions[i][j]`` is the index (in ``states``) of the successor of state
``i`` on event ``j``. State names and labels are JSON strings, numbers, booleans
or null; a tuple (product states) is written ``{"tuple": [...]}`` and a
frozenset ``{"frozenset": [...]}``, so ``from_json(to_json(d)) == d`` exactly.
Input is never executed or unpickled; anything malformed raises
:class:`~teamdfa.automata.errors.SpecError` naming the offending field.

Examples:
    >>> from teamdfa.automata.dfa import DFA
    >>> d = DFA.from_table([[1], [1]], ["a"], accepting=[1], states=[("s", 0), ("s", 1)])
    >>> from_json(to_json(d)) == d
    True
    >>> print(to_dot(d).splitlines()[0])
    digraph dfa {
"""

from __future__ import annotations

import json
import math
from collections.abc import Hashable
from typing import Any

import numpy as np

from .dfa import DFA
from .errors import SpecError

__all__ = ["SCHEMA_VERSION", "from_json", "to_dot", "to_json"]

#: Version written by :func:`to_json`; :func:`from_json` reads this version.
SCHEMA_VERSION = 1


def to_json(d: DFA, *, indent: int | None = None) -> str:
    """The DFA as a JSON document of the versioned schema.

    Examples:
        >>> from teamdfa.automata.dfa import DFA
        >>> print(to_json(DFA.from_table([[0]], ["a"], accepting=[0])))
        {"teamdfa": "dfa", "version": 1, "events": ["a"], "states": [0], "labels": [0], "initial": 0, "accepting": [0], "transitions": [[0]]}
    """
    states = [_encode(q, "state") for q in d.states]
    labels = [_encode(x, "label") for x in d.labels]
    document = {
        "teamdfa": "dfa",
        "version": SCHEMA_VERSION,
        "events": list(d.events),
        "states": states,
        "labels": labels,
        "initial": states[d.initial],
        "accepting": [states[q] for q in sorted(d.accepting)],
        "transitions": d.table.tolist(),
    }
    return json.dumps(document, indent=indent, ensure_ascii=False, allow_nan=False)


def from_json(text: str | bytes, *, source: str | None = None) -> DFA:
    """A DFA from a JSON document written by :func:`to_json` (or by hand, same schema).

    Raises:
        SpecError: invalid JSON, wrong schema tag or version, a missing or
            ill-typed field, an unknown state, a bad transition index.

    Examples:
        >>> from_json('{"teamdfa": "dfa", "version": 1, "events": ["a"], "states": ["s"],'
        ...           ' "initial": "s", "accepting": [], "transitions": [[0]]}').states
        ('s',)
        >>> from_json('{"teamdfa": "dfa", "version": 2}')
        Traceback (most recent call last):
        ...
        teamdfa.automata.errors.SpecError: unsupported teamdfa DFA schema version 2 (this reads 1)
    """
    try:
        document = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        line = getattr(error, "lineno", None)
        raise SpecError(f"not valid JSON: {error}", source=source, line=line) from None
    try:
        return _from_document(document)
    except SpecError as error:
        raise error.located(source) from None


def to_dot(
    d: DFA,
    *,
    loop_limit: int = 3,
    show_labels: bool = True,
    name: str = "dfa",
) -> str:
    """Graphviz DOT source for ``d``.

    Accepting states are double circles, an arrow from an invisible point marks
    the initial state, parallel edges are merged into one edge listing its
    events, and a self-loop on more than ``loop_limit`` events (the irrelevant
    events of a sub-task) is summarized as ``"k events"``. Nodes show the
    state name, and the label under it when it differs.

    Examples:
        >>> from teamdfa.automata.dfa import DFA
        >>> d = DFA.from_dict({"go": {"a": "done"}, "done": {}}, events=["a", "b"],
        ...                   initial="go", accepting=["done"])
        >>> print(to_dot(d))
        digraph dfa {
          rankdir=LR;
          node [shape=circle];
          __start [shape=point, label=""];
          __start -> s0;
          s0 [label="go"];
          s1 [label="done", shape=doublecircle];
          s0 -> s1 [label="a"];
          s0 -> s0 [label="b"];
          s1 -> s1 [label="a, b"];
        }
    """
    lines = [
        f"digraph {_quote_id(name)} {{",
        "  rankdir=LR;",
        "  node [shape=circle];",
        '  __start [shape=point, label=""];',
        f"  __start -> s{d.initial};",
    ]
    for q, (state, label) in enumerate(zip(d.states, d.labels, strict=True)):
        text = _text(state)
        if show_labels and label != state:
            text += "\n" + _text(label)
        shape = ", shape=doublecircle" if q in d.accepting else ""
        lines.append(f"  s{q} [label={_quote(text)}{shape}];")
    for q in range(d.n_states):
        row = d.table[q].tolist()
        targets: dict[int, list[str]] = {}
        for e, target in enumerate(row):
            targets.setdefault(target, []).append(d.events[e])
        for target, events in targets.items():
            if target == q and len(events) > loop_limit:
                text = f"{len(events)} events"
            else:
                text = ", ".join(events)
            lines.append(f"  s{q} -> s{target} [label={_quote(text)}];")
    lines.append("}")
    return "\n".join(lines)


# ---------------------------------------------------------------------- helpers
def _encode(value: Hashable, what: str) -> Any:
    if value is None or isinstance(value, str | bool):
        return value
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        if not math.isfinite(value):
            raise SpecError(f"{what} {value!r} is not a finite number, cannot write it", item=value)
        return float(value)
    if isinstance(value, tuple):
        return {"tuple": [_encode(v, what) for v in value]}
    if isinstance(value, frozenset):
        items = [_encode(v, what) for v in value]
        return {"frozenset": sorted(items, key=lambda v: json.dumps(v, sort_keys=True))}
    raise SpecError(
        f"{what} {value!r} of type {type(value).__name__} cannot be written to JSON "
        "(use strings, numbers, booleans, None, tuples or frozensets)",
        item=value,
    )


def _decode(value: Any, where: str) -> Hashable:
    if value is None or isinstance(value, str | bool | int | float):
        return value
    if isinstance(value, dict) and len(value) == 1:
        ((kind, items),) = value.items()
        if kind in ("tuple", "frozenset") and isinstance(items, list):
            decoded = [_decode(v, where) for v in items]
            return tuple(decoded) if kind == "tuple" else frozenset(decoded)
    if isinstance(value, list):
        raise SpecError(
            f'{where}: a list {value!r} is not a name; write tuples as {{"tuple": [...]}}',
            item=value,
        )
    raise SpecError(f"{where}: {value!r} is not a valid name or label", item=value)


def _field(document: dict, key: str, kind: type, what: str) -> Any:
    if key not in document:
        raise SpecError(f"missing field {key!r}", item=key)
    value = document[key]
    if not isinstance(value, kind):
        raise SpecError(f"field {key!r} must be {what}, got {type(value).__name__}", item=key)
    return value


def _from_document(document: Any) -> DFA:
    if not isinstance(document, dict):
        raise SpecError(f"a teamdfa DFA document is a JSON object, got {type(document).__name__}")
    if document.get("teamdfa") != "dfa":
        raise SpecError(
            f"not a teamdfa DFA document (field 'teamdfa' is {document.get('teamdfa')!r}, "
            "expected 'dfa')",
            item="teamdfa",
        )
    version = document.get("version")
    if version != SCHEMA_VERSION or isinstance(version, bool):
        raise SpecError(
            f"unsupported teamdfa DFA schema version {version!r} (this reads {SCHEMA_VERSION})",
            item="version",
        )
    known = {
        "teamdfa",
        "version",
        "events",
        "states",
        "labels",
        "initial",
        "accepting",
        "transitions",
    }
    extra = sorted(set(document) - known)
    if extra:
        raise SpecError(f"unknown field {extra[0]!r} (known: {sorted(known)})", item=extra[0])
    events = _field(document, "events", list, "a list of event names")
    for i, event in enumerate(events):
        if not isinstance(event, str):
            raise SpecError(f"events[{i}] must be a string, got {event!r}", item=event)
    raw_states = _field(document, "states", list, "a list of state names")
    states = [_decode(q, f"states[{i}]") for i, q in enumerate(raw_states)]
    if "labels" in document:
        raw_labels = _field(document, "labels", list, "a list of labels")
        if len(raw_labels) != len(states):
            raise SpecError(f"{len(raw_labels)} labels for {len(states)} states", item="labels")
        labels = [_decode(x, f"labels[{i}]") for i, x in enumerate(raw_labels)]
    else:
        labels = None
    lookup: dict[Hashable, int] = {}
    for i, q in enumerate(states):
        if q in lookup:
            raise SpecError(f"duplicate state name {q!r} (states[{lookup[q]}] and [{i}])", item=q)
        lookup[q] = i
    if "initial" not in document:
        raise SpecError("missing field 'initial'", item="initial")
    initial = _decode(document["initial"], "initial")
    if initial not in lookup:
        raise SpecError(f"initial state {initial!r} is not in 'states'", item=initial)
    accepting = []
    for i, q in enumerate(_field(document, "accepting", list, "a list of state names")):
        name = _decode(q, f"accepting[{i}]")
        if name not in lookup:
            raise SpecError(f"accepting[{i}]: {name!r} is not in 'states'", item=name)
        accepting.append(lookup[name])
    rows = _field(document, "transitions", list, "a list of rows of successor indices")
    if len(rows) != len(states):
        raise SpecError(
            f"'transitions' has {len(rows)} rows for {len(states)} states", item="transitions"
        )
    n = len(states)
    for i, row in enumerate(rows):
        if not isinstance(row, list) or len(row) != len(events):
            raise SpecError(
                f"transitions[{i}] (state {states[i]!r}) must list {len(events)} successor "
                f"indices, one per event",
                item=states[i],
            )
        for j, target in enumerate(row):
            if not isinstance(target, int) or isinstance(target, bool) or not 0 <= target < n:
                raise SpecError(
                    f"transitions[{i}][{j}] (state {states[i]!r}, event {events[j]!r}) = "
                    f"{target!r} is not a state index in 0..{n - 1}",
                    item=(states[i], events[j]),
                )
    table = np.array(rows, dtype=np.int64).reshape(n, len(events))
    return DFA(
        events=tuple(events),
        states=tuple(states),
        table=table,
        initial=lookup[initial],
        accepting=frozenset(accepting),
        labels=None if labels is None else tuple(labels),
    )


def _text(value: Hashable) -> str:
    if isinstance(value, tuple):
        return "(" + ", ".join(_text(v) for v in value) + ")"
    return str(value)


def _quote(text: str) -> str:
    escaped = text.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n")
    return f'"{escaped}"'


def _quote_id(name: str) -> str:
    return name if name.isidentifier() else _quote(name)
