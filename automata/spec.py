"""The teamdfa spec format: task automata written by people or a language model.

A spec is a YAML or JSON document (``format: teamdfa-spec/1``) in one of two forms.

**Plain form**: every state and its transitions::

    format: teamdfa-spec/1
    name: retrieve the blue flag
    events: [Blue, Switch, Flag lost, No event]
    unlisted: self-loop          # or: sink (a rejecting state named by `sink:`, default "sink")
    initial: find blue flag
    accepting: [goal]
    states:
      find blue flag:
        description: Search the arena for the blue flag.
        on: {Blue: go to switch}
      go to switch:
        on: {Switch: goal, Flag lost: find blue flag}
      goal: {}

A state entry may hold ``description`` (free text), ``label`` (its sub-task output when it
differs from the state name), ``name`` (the state's value when it is not a string: see
*names* below) and ``on`` (``{event: successor}``). Events not listed under ``on`` keep the
state where it is (``unlisted: self-loop``) or go to the sink.

**Sugar form**: a ``sequence`` of sub-tasks, each ended by an event::

    format: teamdfa-spec/1
    name: red and blue flags, then the goal
    events: [Red, Blue, Door, Switch, Flag lost, No event]
    sequence:
      - {task: press switch, until: Switch}
      - any_order:                          # parts done in any order (a product)
          - {task: find red flag, until: Red}
          - [{task: find blue flag, until: Blue}, {task: open door, until: Door}]
      - {task: go to goal, description: Drive every robot into the goal room.}
    resets:                                 # return edges on a disruption event
      - {on: Flag lost, from: [open door], to: press switch}
    mutex:                                  # a forbidden event (or sub-task) before another
      - {forbid: Door, until: Red}

* A *step* is ``{task, until, description, state}``. ``until`` is the event (or list of
  events) that completes it; the last step of the top-level sequence has no ``until``: it is
  the final, accepting state (if it has one, an implicit final state ``done`` follows). The
  state is named after the task; give ``state:`` to name it yourself (a task used twice gets
  ``"task #2"``, ``"task #3"``, ...). Every state's label (its sub-task) is its task.
* ``any_order: [part, ...]``: each part is a step, a list of items (a sub-sequence) or an
  item itself; all parts run at once and the block is done when every part is. It is built as
  the product (:func:`teamdfa.automata.product.product`) of the parts, not enumerated by
  hand. A product state is named and labelled by its parts' unfinished sub-tasks joined with
  ``" + "`` ("find red flag + open door").
* ``resets: [{on, from, to}]``: from every state whose name is, or whose sub-tasks include,
  an entry of ``from``, event(s) ``on`` lead to the state ``to``. A reset on an event that the
  state already uses is an error (two transitions on one state and event).
* ``mutex: [{forbid, until}]``: an event of ``forbid`` before one of ``until`` makes the task
  fail: it leads to an absorbing, rejecting state ``violated``. A name that is a sub-task
  rather than an event stands for the event(s) that complete it. Built as the (reachable)
  product with a three-state monitor; where the monitor splits a state, the copy after
  ``until`` is named ``"state (after Red)"`` and keeps the label. Resets are applied before
  mutexes. ``resets`` and ``mutex`` work in the plain form too.
* ``accepting`` may override the final state; ``unlisted: sink`` is for the plain form only.

Both forms take ``name`` (the task's short name) and ``description`` (the natural-language
command). :func:`load_task_spec` returns them, with the per-state descriptions, in a
:class:`TaskSpec`; :func:`load_spec` returns only the :class:`~teamdfa.automata.dfa.DFA`.

*Names.* :func:`dumps_spec` always writes the plain form, with ``unlisted: self-loop`` and
only the transitions that move. String state names are written as they are. A state whose
name is not a string (an int, a tuple from a product, ...) is keyed by its JSON text
(``'["find", 0]'``) and carries ``name:`` with the value, a tuple written as a list and a
frozenset as ``{frozenset: [...]}``; labels that differ from the name are written under
``label:`` in the same way. Loading turns lists back into tuples, so
``loads_spec(dumps_spec(d)) == d``.

*Errors.* Every problem raises :class:`~teamdfa.automata.errors.SpecError` naming the
offending item with the file and line (YAML marks; for JSON a line map of the text).

Examples:
    >>> spec = '''
    ... format: teamdfa-spec/1
    ... name: blue flag
    ... events: [Blue, Switch, Flag lost, No event]
    ... sequence:
    ...   - {task: find blue flag, until: Blue}
    ...   - {task: go to switch, until: Switch}
    ...   - {task: goal}
    ... resets:
    ...   - {on: Flag lost, from: [go to switch], to: find blue flag}
    ... '''
    >>> d = loads_spec(spec)
    >>> d.states
    ('find blue flag', 'go to switch', 'goal')
    >>> d.run_names(["Blue", "Flag lost", "Blue", "Switch"])[-1]
    'goal'
    >>> loads_spec(dumps_spec(d)) == d
    True
    >>> loads_spec(spec.replace("until: Switch", "until: Swtich"), source="task.yaml")
    Traceback (most recent call last):
    ...
    teamdfa.automata.errors.SpecError: task.yaml:7: unknown event 'Swtich' (events: [...])
"""

from __future__ import annotations

import bisect
import json
import re
from collections.abc import Callable, Hashable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from .dfa import DFA, StateName
from .errors import SpecError

__all__ = [
    "FORMAT",
    "TaskSpec",
    "dump_spec",
    "dumps_spec",
    "load_spec",
    "load_task_spec",
    "loads_spec",
    "loads_task_spec",
    "spec_to_dict",
]

#: The format tag this module reads and writes.
FORMAT = "teamdfa-spec/1"
#: Name of the absorbing, rejecting state a violated ``mutex`` leads to.
VIOLATED = "violated"
#: Name of the implicit final state when a sequence ends with an ``until``.
DONE = "done"

_TOP_KEYS_PLAIN = {
    "format",
    "name",
    "description",
    "events",
    "unlisted",
    "sink",
    "initial",
    "accepting",
    "states",
    "resets",
    "mutex",
}
_TOP_KEYS_SUGAR = {
    "format",
    "name",
    "description",
    "events",
    "accepting",
    "sequence",
    "resets",
    "mutex",
    "unlisted",
}
_STATE_KEYS = {"description", "label", "name", "on"}
_STEP_KEYS = {"task", "until", "description", "state"}
_RESET_KEYS = {"on", "from", "to", "description"}
_MUTEX_KEYS = {"forbid", "until", "description"}
#: Cap on YAML/JSON nodes, against alias bombs ("billion laughs").
_MAX_NODES = 200_000

Path_ = tuple  # a path into the document: mapping keys and list indices


@dataclass(frozen=True)
class TaskSpec:
    """A loaded spec: the automaton with its name and descriptions.

    Attributes:
        dfa: the task automaton.
        name: the spec's ``name`` (short task name), if any.
        description: the spec's ``description`` (the natural-language command), if any.
        descriptions: sub-task description per state name (only states that have one).
        source: the file it came from, if known.
    """

    dfa: DFA
    name: str | None = None
    description: str | None = None
    descriptions: Mapping[StateName, str] = field(default_factory=dict, hash=False)
    source: str | None = None


# ---------------------------------------------------------------------------- public API
def loads_task_spec(
    text: str, *, source: str | None = None, format: Literal["auto", "yaml", "json"] = "auto"
) -> TaskSpec:
    """Parse spec text (YAML or JSON) into a :class:`TaskSpec`.

    ``format="auto"`` picks JSON for a ``.json`` source, YAML for ``.yaml``/``.yml``; other
    text starting with ``{`` is read as JSON, then as a YAML flow mapping; the rest as YAML.

    Examples:
        >>> t = loads_task_spec('{"events": ["a"], "sequence": [{"task": "x", "until": "a"}]}')
        >>> t.dfa.states, sorted(t.dfa.accepting)
        (('x', 'done'), [1])
    """
    doc = _parse(text, source=source, format=format)
    try:
        return _build(doc)
    except SpecError as error:
        raise error.located(source) from None


def loads_spec(
    text: str, *, source: str | None = None, format: Literal["auto", "yaml", "json"] = "auto"
) -> DFA:
    """Parse spec text (YAML or JSON) into a :class:`DFA` (see :func:`loads_task_spec`)."""
    return loads_task_spec(text, source=source, format=format).dfa


def load_task_spec(path: str | Path) -> TaskSpec:
    """Read a spec file into a :class:`TaskSpec`; the format follows the extension."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as error:
        raise SpecError(f"not UTF-8 text: {error.reason}", source=str(path)) from None
    except IsADirectoryError:
        raise SpecError("is a directory, not a spec file", source=str(path)) from None
    return loads_task_spec(text, source=str(path))


def load_spec(path: str | Path) -> DFA:
    """Read a spec file into a :class:`DFA`.

    Examples:
        >>> import tempfile, os
        >>> path = os.path.join(tempfile.mkdtemp(), "t.json")
        >>> _ = open(path, "w").write('{"events": ["a"], "initial": "s", "states": {"s": {}}}')
        >>> load_spec(path).states
        ('s',)
    """
    return load_task_spec(path).dfa


def spec_to_dict(
    spec: DFA | TaskSpec,
    *,
    name: str | None = None,
    description: str | None = None,
    descriptions: Mapping[StateName, str] | None = None,
) -> dict[str, Any]:
    """The plain-form spec of an automaton as a JSON-ready dict (see :func:`dumps_spec`)."""
    if isinstance(spec, TaskSpec):
        d = spec.dfa
        name = spec.name if name is None else name
        description = spec.description if description is None else description
        descriptions = spec.descriptions if descriptions is None else descriptions
    else:
        d = spec
    descriptions = descriptions or {}
    keys = _state_keys(d.states)
    out: dict[str, Any] = {"format": FORMAT}
    if name is not None:
        out["name"] = name
    if description is not None:
        out["description"] = description
    out["events"] = list(d.events)
    out["unlisted"] = "self-loop"
    out["initial"] = keys[d.initial]
    out["accepting"] = [keys[q] for q in sorted(d.accepting)]
    states: dict[str, Any] = {}
    for q, state in enumerate(d.states):
        entry: dict[str, Any] = {}
        if not isinstance(state, str):
            entry["name"] = _encode_value(state, "state name")
        if d.labels[q] != state:
            entry["label"] = _encode_value(d.labels[q], "label")
        if state in descriptions:
            entry["description"] = str(descriptions[state])
        moves = {e: keys[int(t)] for e, t in zip(d.events, d.table[q], strict=True) if t != q}
        if moves:
            entry["on"] = moves
        states[keys[q]] = entry
    out["states"] = states
    return out


def dumps_spec(
    spec: DFA | TaskSpec,
    *,
    format: Literal["yaml", "json"] = "yaml",
    name: str | None = None,
    description: str | None = None,
    descriptions: Mapping[StateName, str] | None = None,
) -> str:
    """Write an automaton as a plain-form spec (YAML or JSON text).

    Only moving transitions are written (``unlisted: self-loop``). Non-string state names
    and labels are encoded reversibly (module docstring), so ``loads_spec(dumps_spec(d)) == d``.

    Examples:
        >>> d = DFA.from_dict({"s": {"a": "t"}, "t": {}}, events=["a", "b"], initial="s",
        ...                   accepting=["t"])
        >>> print(dumps_spec(d, format="json"))  # doctest: +ELLIPSIS
        {
          "format": "teamdfa-spec/1",
          "events": [
            "a",
            "b"
          ],
        ...
    """
    data = spec_to_dict(spec, name=name, description=description, descriptions=descriptions)
    if format == "json":
        return json.dumps(data, indent=2, ensure_ascii=False) + "\n"
    if format != "yaml":
        raise SpecError(f"unknown spec format {format!r} (use 'yaml' or 'json')", item=format)
    yaml = _import_yaml()
    return _dump_yaml(yaml, data)


def dump_spec(spec: DFA | TaskSpec, path: str | Path, **options: Any) -> None:
    """Write :func:`dumps_spec` to ``path``; JSON for a ``.json`` path, else YAML."""
    path = Path(path)
    format = "json" if path.suffix.lower() == ".json" else "yaml"
    path.write_text(dumps_spec(spec, format=format, **options), encoding="utf-8")


# ------------------------------------------------------------------------------ parsing
@dataclass
class _Doc:
    """A parsed document: plain values plus the line of every key or list item.

    ``lines`` may be a function computing the map, called on the first error only (JSON is
    parsed by the stdlib at C speed and re-read for lines only when something is wrong).
    """

    value: Any
    lines: dict[Path_, int] | Callable[[], dict[Path_, int]]
    source: str | None

    def line(self, path: Path_) -> int | None:
        if callable(self.lines):
            self.lines = self.lines()
        while True:
            if path in self.lines:
                return self.lines[path]
            if not path:
                return None
            path = path[:-1]

    def error(self, message: str, path: Path_, item: object = None) -> SpecError:
        return SpecError(message, item=item, source=self.source, line=self.line(path))


def _parse(text: str, *, source: str | None, format: str) -> _Doc:
    if isinstance(text, bytes | bytearray):
        try:
            text = text.decode("utf-8")
        except UnicodeDecodeError as error:
            raise SpecError(f"not UTF-8 text: {error.reason}", source=source) from None
    if not isinstance(text, str):
        raise SpecError(f"spec text must be a string, got {type(text).__name__}", source=source)
    if format == "auto":
        suffix = Path(source).suffix.lower() if source else ""
        if suffix == ".json":
            format = "json"
        elif suffix in (".yaml", ".yml") or not text.lstrip().startswith("{"):
            format = "yaml"
        else:  # JSON, or a YAML flow mapping such as {events: [a], ...}
            try:
                return _parse_json(text, source)
            except SpecError as json_error:
                if not json_error.message.startswith("invalid JSON"):
                    raise
                try:
                    return _parse_yaml(text, source)
                except SpecError:
                    raise json_error from None
    if format == "json":
        return _parse_json(text, source)
    if format == "yaml":
        return _parse_yaml(text, source)
    raise SpecError(f"unknown spec format {format!r} (use 'auto', 'yaml' or 'json')", item=format)


def _parse_json(text: str, source: str | None) -> _Doc:
    def walk() -> dict[Path_, int]:
        lines: dict[Path_, int] = {}
        try:
            _JsonWalker(text, lines, source).value(0, ())
        except RecursionError:
            raise SpecError("invalid JSON: nested too deeply", source=source) from None
        return lines

    try:
        value = json.loads(text, object_pairs_hook=_no_duplicates)
    except json.JSONDecodeError as error:
        raise SpecError(f"invalid JSON: {error.msg}", source=source, line=error.lineno) from None
    except RecursionError:
        raise SpecError("invalid JSON: nested too deeply", source=source) from None
    except _DuplicateKey:
        walk()  # raises the duplicate, with its line and the first one's
        raise SpecError("invalid JSON: duplicate key", source=source) from None  # defensive
    return _Doc(value, walk, source)


class _DuplicateKey(Exception):
    pass


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out = dict(pairs)
    if len(out) != len(pairs):
        raise _DuplicateKey
    return out


class _JsonWalker:
    """Re-reads valid JSON text recording the line of every key and list item."""

    _space = re.compile(r"[ \t\n\r]*")

    def __init__(self, text: str, lines: dict[Path_, int], source: str | None) -> None:
        self.text = text
        self.newlines = [m.start() for m in re.finditer("\n", text)]
        self.lines = lines
        self.source = source
        self.decoder = json.JSONDecoder()

    def skip(self, i: int) -> int:
        return self._space.match(self.text, i).end()

    def lineno(self, i: int) -> int:
        return bisect.bisect_right(self.newlines, i - 1) + 1

    def value(self, i: int, path: Path_) -> tuple[Any, int]:
        i = self.skip(i)
        char = self.text[i]
        if char == "{":
            out: dict[Any, Any] = {}
            i = self.skip(i + 1)
            if self.text[i] == "}":
                return out, i + 1
            while True:
                i = self.skip(i)
                line = self.lineno(i)
                key, i = json.decoder.scanstring(self.text, i + 1)
                i = self.skip(i) + 1  # the colon
                if key in out:
                    raise SpecError(
                        _duplicate_message(path, key, self.lines.get((*path, key)), line),
                        item=key,
                        source=self.source,
                        line=line,
                    )
                self.lines[(*path, key)] = line
                out[key], i = self.value(i, (*path, key))
                i = self.skip(i)
                if self.text[i] == "}":
                    return out, i + 1
                i += 1  # the comma
        if char == "[":
            items: list[Any] = []
            i = self.skip(i + 1)
            if self.text[i] == "]":
                return items, i + 1
            while True:
                i = self.skip(i)
                self.lines[(*path, len(items))] = self.lineno(i)
                item, i = self.value(i, (*path, len(items)))
                items.append(item)
                i = self.skip(i)
                if self.text[i] == "]":
                    return items, i + 1
                i += 1
        return self.decoder.raw_decode(self.text, i)


def _duplicate_message(path: Path_, key: Any, first: int | None, line: int | None) -> str:
    where = f" (first on line {first})" if first else ""
    if len(path) == 3 and path[0] == "states" and path[2] == "on":
        return f"state {path[1]!r}: two transitions on event {key!r}{where}"
    if path == ("states",):
        return f"duplicate state name {key!r}{where}"
    return f"duplicate key {key!r} in {_show_path(path)}{where}"


def _show_path(path: Path_) -> str:
    if not path:
        return "the top level"
    return "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in path).lstrip(".")


def _import_yaml() -> Any:
    try:
        import yaml
    except ImportError:
        raise SpecError("YAML specs need PyYAML: pip install pyyaml") from None
    return yaml


_INT = re.compile(r"[-+]?[0-9]+\Z")
_FLOAT = re.compile(r"[-+]?(\.[0-9]+|[0-9]+(\.[0-9]*)?)([eE][-+]?[0-9]+)?\Z")
_BOOL = {"true": True, "True": True, "TRUE": True, "false": False, "False": False, "FALSE": False}
_NULL = {"", "~", "null", "Null", "NULL"}


def _parse_yaml(text: str, source: str | None) -> _Doc:
    yaml = _import_yaml()
    loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
    try:
        node = yaml.compose(text, Loader=loader)
    except yaml.MarkedYAMLError as error:
        mark = error.problem_mark or error.context_mark
        problem = error.problem or error.context or "syntax error"
        if error.context and error.context_mark and error.problem_mark:
            if error.context_mark.line != error.problem_mark.line:
                problem += f" ({error.context} on line {error.context_mark.line + 1})"
        raise SpecError(
            f"invalid YAML: {problem}", source=source, line=mark.line + 1 if mark else None
        ) from None
    except yaml.YAMLError as error:
        raise SpecError(f"invalid YAML: {str(error).splitlines()[0]}", source=source) from None
    except RecursionError:
        raise SpecError("invalid YAML: nested too deeply", source=source) from None
    if node is None:
        raise SpecError("empty spec", source=source)
    lines: dict[Path_, int] = {}
    budget = [_MAX_NODES + len(text)]  # a document without aliases has fewer nodes than chars
    try:
        value = _yaml_value(yaml, node, (), lines, source, set(), budget)
    except RecursionError:
        raise SpecError("invalid YAML: nested too deeply", source=source) from None
    return _Doc(value, lines, source)


def _yaml_value(
    yaml: Any,
    node: Any,
    path: Path_,
    lines: dict[Path_, int],
    source: str | None,
    active: set[int],
    budget: list[int],
) -> Any:
    budget[0] -= 1
    line = node.start_mark.line + 1
    if budget[0] < 0:
        raise SpecError("spec too large (aliases expand beyond the node limit)", source=source)
    if isinstance(node, yaml.ScalarNode):
        if node.style:  # quoted or block scalar ('' or None is plain: C and Python loaders)
            return node.value
        if node.tag == "tag:yaml.org,2002:str" and node.value and _INT.match(node.value):
            return node.value  # an explicit !!str
        value = node.value
        if _INT.match(value):
            return int(value)
        if value in _BOOL:
            return _BOOL[value]
        if value in _NULL:
            return None
        if _FLOAT.match(value):
            return float(value)
        return value
    if id(node) in active:
        raise SpecError("recursive YAML alias", source=source, line=line)
    active.add(id(node))
    try:
        if isinstance(node, yaml.SequenceNode):
            items = []
            for index, child in enumerate(node.value):
                lines[(*path, index)] = child.start_mark.line + 1
                items.append(
                    _yaml_value(yaml, child, (*path, index), lines, source, active, budget)
                )
            return items
        out: dict[Any, Any] = {}
        for key_node, value_node in node.value:
            key_line = key_node.start_mark.line + 1
            key = _yaml_value(yaml, key_node, path, {}, source, active, budget)
            if not isinstance(key, str | int) or isinstance(key, bool):
                raise SpecError(
                    f"keys must be names, got {key!r} in {_show_path(path)}",
                    item=key,
                    source=source,
                    line=key_line,
                )
            if key in out:
                raise SpecError(
                    _duplicate_message(path, key, lines.get((*path, key)), key_line),
                    item=key,
                    source=source,
                    line=key_line,
                )
            lines[(*path, key)] = key_line
            out[key] = _yaml_value(yaml, value_node, (*path, key), lines, source, active, budget)
        return out
    finally:
        active.discard(id(node))


def _dump_yaml(yaml: Any, data: dict[str, Any]) -> str:
    class Dumper(getattr(yaml, "CSafeDumper", yaml.SafeDumper)):
        pass

    def represent_str(dumper: Any, value: str) -> Any:
        # Quote what this module's loader would not read back as the same string.
        quote = value != value.strip() or _needs_quotes(value)
        return dumper.represent_scalar("tag:yaml.org,2002:str", value, style='"' if quote else None)

    def represent_list(dumper: Any, value: list) -> Any:
        flow = all(isinstance(v, str | int | float | bool) or v is None for v in value)
        return dumper.represent_sequence("tag:yaml.org,2002:seq", value, flow_style=flow)

    Dumper.add_representer(str, represent_str)
    Dumper.add_representer(list, represent_list)
    return yaml.dump(
        data,
        Dumper=Dumper,
        sort_keys=False,
        allow_unicode=True,
        default_flow_style=False,
        width=100,
    )


def _needs_quotes(value: str) -> bool:
    return bool(
        value in _BOOL
        or value in _NULL
        or _INT.match(value)
        or _FLOAT.match(value)
        or value.lower() in ("yes", "no", "on", "off", "y", "n")
    )


# ----------------------------------------------------------------------------- building
def _build(doc: _Doc) -> TaskSpec:
    top = doc.value
    if not isinstance(top, dict):
        raise doc.error(
            f"a spec must be a mapping with `events` and `states` or `sequence`, got {_kind(top)}",
            (),
        )
    fmt = top.get("format", FORMAT)
    if fmt != FORMAT:
        raise doc.error(
            f"unsupported format {fmt!r} (this version reads {FORMAT!r})", ("format",), item=fmt
        )
    if "states" in top and "sequence" in top:
        raise doc.error(
            "give either `states` (plain form) or `sequence` (sugar), not both", ("sequence",)
        )
    if "states" not in top and "sequence" not in top:
        raise doc.error("a spec needs `states` (plain form) or `sequence` (sugar)", ())
    allowed = _TOP_KEYS_PLAIN if "states" in top else _TOP_KEYS_SUGAR
    _check_keys(doc, top, (), allowed, "spec")
    name = _optional_text(doc, top, "name", ())
    description = _optional_text(doc, top, "description", ())
    events = _events(doc, top)
    graph = _Graph(doc, events)
    accepting = _plain(doc, top, graph) if "states" in top else _sugar(doc, top, graph)
    for index, reset in enumerate(_list(doc, top.get("resets") or [], ("resets",), "resets")):
        _apply_reset(doc, graph, reset, ("resets", index))
    dfa = graph.to_dfa(
        accepting, unlisted=top.get("unlisted", "self-loop"), sink=top.get("sink", "sink")
    )
    descriptions = {q: graph.descriptions[q] for q in dfa.states if q in graph.descriptions}
    mutexes = _list(doc, top.get("mutex") or [], ("mutex",), "mutex")
    if mutexes and VIOLATED in dfa.states:
        raise doc.error(
            f"a state is named {VIOLATED!r}, the name of the state a violated "
            f"mutex leads to; rename it",
            ("mutex",),
            item=VIOLATED,
        )
    for index, mutex in enumerate(mutexes):
        dfa, descriptions = _apply_mutex(doc, graph, dfa, descriptions, mutex, ("mutex", index))
    return TaskSpec(
        dfa=dfa, name=name, description=description, descriptions=descriptions, source=doc.source
    )


_SAME = object()  # "the label is the state name"


class _Graph:
    """States under construction: explicit transitions, labels, sub-task sets, descriptions."""

    def __init__(self, doc: _Doc, events: tuple[str, ...]) -> None:
        self.doc = doc
        self.events = events
        self.event_set = set(events)
        self.edges: dict[StateName, dict[str, StateName]] = {}
        self.edge_lines: dict[tuple[StateName, str], Path_] = {}
        self.labels: dict[StateName, Hashable] = {}
        self.tasks: dict[StateName, frozenset[str]] = {}
        self.descriptions: dict[StateName, str] = {}
        self.initial: StateName | None = None
        self.until: dict[str, list[str]] = {}  # sub-task -> events that complete it
        self.aliases: dict[Any, StateName] = {}  # plain form: key in `states` -> state name
        self.order: dict[StateName, tuple] = {}  # state -> document position, for ordering
        self.paths: dict[StateName, Path_] = {}  # state -> where it was defined

    def add_state(
        self,
        state: StateName,
        path: Path_,
        *,
        label: Hashable = _SAME,
        tasks: Iterable[str] = (),
        description: str | None = None,
        order: tuple | None = None,
    ) -> None:
        if state in self.edges:
            lines = sorted(x for x in (self.doc.line(path), self.doc.line(self.paths[state])) if x)
            where = f" (lines {lines[0]} and {lines[-1]})" if len(set(lines)) == 2 else ""
            raise SpecError(
                f"state name {state!r} is used twice{where}; give a step its own `state:` name",
                item=state,
                source=self.doc.source,
                line=lines[-1] if lines else None,
            )
        self.paths[state] = path
        self.edges[state] = {}
        self.order[state] = _order_key(path) if order is None else order
        self.labels[state] = state if label is _SAME else label
        self.tasks[state] = frozenset(tasks) or frozenset([state] if isinstance(state, str) else [])
        if description:
            self.descriptions[state] = description

    def add_edge(self, state: StateName, event: str, target: StateName, path: Path_) -> None:
        if event not in self.event_set:
            raise self.doc.error(
                f"unknown event {event!r} (events: {list(self.events)})", path, item=event
            )
        row = self.edges[state]
        if event in row:
            first = self.doc.line(self.edge_lines[state, event])
            where = f" (the other on line {first})" if first else ""
            raise self.doc.error(
                f"state {state!r}: two transitions on event {event!r}{where}", path, item=event
            )
        row[event] = target
        self.edge_lines[state, event] = path

    def resolve_state(self, name: Any, path: Path_) -> StateName:
        if name in self.aliases:
            return self.aliases[name]
        if name in self.edges:
            return name
        matches = [q for q, tasks in self.tasks.items() if tasks == {name}]
        if len(matches) == 1:
            return matches[0]
        if matches:
            raise self.doc.error(
                f"{name!r} names {len(matches)} states ({matches}); name one of them",
                path,
                item=name,
            )
        raise self.doc.error(
            f"unknown state {name!r} (states: {_short_list(self.names())})", path, item=name
        )

    def match_states(self, name: Any, path: Path_) -> list[StateName]:
        name = self.aliases.get(name, name)
        matches = [q for q in self.edges if q == name or name in self.tasks[q]]
        if not matches:
            raise self.doc.error(
                f"unknown state or sub-task {name!r} (states: {_short_list(self.names())})",
                path,
                item=name,
            )
        return matches

    def names(self) -> list[StateName]:
        """State names in document order."""
        return sorted(self.edges, key=self.order.__getitem__)

    def to_dfa(self, accepting: Iterable[StateName], *, unlisted: Any, sink: Any) -> DFA:
        labels = {q: lab for q, lab in self.labels.items() if lab != q}
        edges = {q: self.edges[q] for q in self.names()}
        try:
            return DFA.from_dict(
                edges,
                events=self.events,
                initial=self.initial,
                accepting=accepting,
                labels=labels or None,
                unlisted=unlisted,
                sink=sink,
            )
        except SpecError as error:
            raise error.located(self.doc.source) from None


def _plain(doc: _Doc, top: dict, graph: _Graph) -> list[StateName]:
    unlisted = top.get("unlisted", "self-loop")
    if unlisted not in ("self-loop", "sink"):
        raise doc.error(
            f"`unlisted` must be 'self-loop' or 'sink', got {unlisted!r}",
            ("unlisted",),
            item=unlisted,
        )
    if "sink" in top and not _is_name(top["sink"]):
        raise doc.error(f"`sink` must be a state name, got {_kind(top['sink'])}", ("sink",))
    states = top["states"]
    if not isinstance(states, dict) or not states:
        raise doc.error(
            f"`states` must be a non-empty mapping of state names, got {_kind(states)}", ("states",)
        )
    keys: dict[Any, StateName] = {}
    for key, entry in states.items():
        path = ("states", key)
        if entry is None:
            entry = states[key] = {}
        if not isinstance(entry, dict):
            raise doc.error(
                f"state {key!r} must be a mapping (description, on, ...), got {_kind(entry)}",
                path,
                item=key,
            )
        _check_keys(doc, entry, path, _STATE_KEYS, f"state {key!r}")
        state = _decode_value(doc, entry["name"], (*path, "name")) if "name" in entry else key
        label = _decode_value(doc, entry["label"], (*path, "label")) if "label" in entry else _SAME
        tasks = [x for x in (state, label) if isinstance(x, str)]  # resets match either
        graph.add_state(
            state,
            path,
            label=label,
            tasks=tasks,
            order=(len(keys),),
            description=_optional_text(doc, entry, "description", path),
        )
        keys[key] = state
        if key != state:
            graph.aliases[key] = state
    for key, entry in states.items():
        path = ("states", key)
        on = entry.get("on") or {}
        if not isinstance(on, dict):
            raise doc.error(
                f"state {key!r}: `on` must map events to states, got {_kind(on)}", (*path, "on")
            )
        for event, target in on.items():
            epath = (*path, "on", event)
            if str(event) not in graph.event_set:
                raise doc.error(
                    f"state {key!r}: unknown event {event!r} (events: {list(graph.events)})",
                    epath,
                    item=event,
                )
            if not _is_name(target) or target not in keys:
                raise doc.error(
                    f"state {key!r} on {event!r}: unknown state {target!r} "
                    f"(states: {_short_list(keys)})",
                    epath,
                    item=target,
                )
            graph.add_edge(keys[key], str(event), keys[target], epath)
    if "initial" not in top:
        raise doc.error("no initial state: add `initial: <state>`", ())
    initial = top["initial"]
    if not _is_name(initial) or initial not in keys:
        raise doc.error(
            f"initial state {initial!r} is not a state (states: {_short_list(keys)})",
            ("initial",),
            item=initial,
        )
    graph.initial = keys[initial]
    accepting = _names(doc, top.get("accepting", []), ("accepting",), "accepting")
    out = []
    for i, q in enumerate(accepting):
        path = ("accepting", i) if isinstance(top.get("accepting"), list) else ("accepting",)
        if q not in keys:
            raise doc.error(
                f"accepting state {q!r} is not a state (states: {_short_list(keys)})", path, item=q
            )
        out.append(keys[q])
    return out


# --------------------------------------------------------------------------------- sugar
class _Done:
    """Marker for the finished state of an ``any_order`` part."""

    def __repr__(self) -> str:
        return "<done>"


_PART_DONE = _Done()


def _sugar(doc: _Doc, top: dict, graph: _Graph) -> list[StateName]:
    if "unlisted" in top:
        raise doc.error(
            "`unlisted` is for the plain `states` form; sequences self-loop on "
            "unlisted events (use `mutex` to forbid events)",
            ("unlisted",),
        )
    sequence = _list(doc, top["sequence"], ("sequence",), "sequence")
    if not sequence:
        raise doc.error("`sequence` is empty", ("sequence",))
    namer = _Namer(doc)
    namer.assign(sequence, ("sequence",))
    last, path = sequence[-1], ("sequence", len(sequence) - 1)
    if isinstance(last, dict) and "task" in last and "until" not in last:
        _check_keys(doc, last, path, _STEP_KEYS, "step")
        final, task = namer.names[id(last)], _task(doc, last, path)
        graph.add_state(
            final,
            path,
            label=task,
            tasks=[task],
            description=_optional_text(doc, last, "description", path),
        )
        body = sequence[:-1]
    else:
        final = DONE
        graph.add_state(DONE, ("sequence", len(sequence)), description="the task is complete")
        body = sequence
    graph.initial = _compile_items(doc, graph, namer, body, ("sequence",), final)
    if "accepting" not in top:
        return [final]
    value = top["accepting"]
    return [
        graph.resolve_state(q, ("accepting", i) if isinstance(value, list) else ("accepting",))
        for i, q in enumerate(_names(doc, value, ("accepting",), "accepting"))
    ]


class _Namer:
    """Names each step's state in document order: its task, then ``"task #2"``, ..."""

    def __init__(self, doc: _Doc) -> None:
        self.doc = doc
        self.seen: dict[str, int] = {}
        self.names: dict[int, StateName] = {}  # id(step mapping) -> state name

    def assign(self, item: Any, path: Path_) -> None:
        if isinstance(item, list):
            for index, child in enumerate(item):
                self.assign(child, (*path, index))
        elif isinstance(item, dict):
            for kind in ("any_order", "sequence"):
                if kind in item:
                    self.assign(item[kind], (*path, kind))
                    return
            if "task" in item and id(item) not in self.names:
                self.names[id(item)] = self._name(item, path)

    def _name(self, step: dict, path: Path_) -> StateName:
        if "state" in step:
            if not _is_name(step["state"]):
                raise self.doc.error(
                    f"`state` must be a name, got {_kind(step['state'])}", (*path, "state")
                )
            return step["state"]
        task = _task(self.doc, step, path)
        count = self.seen.get(task, 0) + 1
        self.seen[task] = count
        return task if count == 1 else f"{task} #{count}"


def _order_key(path: Path_) -> tuple:
    return tuple((0, x) if isinstance(x, int) else (1, str(x)) for x in path)


def _task(doc: _Doc, step: dict, path: Path_) -> str:
    task = step.get("task")
    if not isinstance(task, str | int) or isinstance(task, bool) or task == "":
        raise doc.error(
            f"a step needs `task: <sub-task name>`, got {_kind(task)}",
            (*path, "task") if "task" in step else path,
        )
    return str(task)


def _compile_items(
    doc: _Doc, graph: _Graph, namer: _Namer, items: list, path: Path_, next_state: StateName
) -> StateName:
    """Add the states of ``items`` (a sequence) ending in ``next_state``; return the entry."""
    entry = next_state
    for index in reversed(range(len(items))):
        entry = _compile_item(doc, graph, namer, items[index], (*path, index), entry)
    return entry


def _compile_item(
    doc: _Doc, graph: _Graph, namer: _Namer, item: Any, path: Path_, next_state: StateName
) -> StateName:
    if isinstance(item, list):
        if not item:
            raise doc.error("empty sub-sequence", path)
        return _compile_items(doc, graph, namer, item, path, next_state)
    if not isinstance(item, dict):
        raise doc.error(
            f"a sequence item must be a step {{task, until}}, `any_order` or "
            f"`sequence`, got {_kind(item)}",
            path,
        )
    if "any_order" in item or "sequence" in item:
        if "any_order" in item and "sequence" in item:
            raise doc.error("an item has both `any_order` and `sequence`", path)
        kind = "any_order" if "any_order" in item else "sequence"
        _check_keys(doc, item, path, {kind}, kind)
        parts = _list(doc, item[kind], (*path, kind), kind)
        if not parts:
            raise doc.error(f"`{kind}` is empty", (*path, kind))
        if kind == "sequence":
            return _compile_items(doc, graph, namer, parts, (*path, kind), next_state)
        return _compile_any_order(doc, graph, namer, parts, (*path, kind), next_state)
    _check_keys(doc, item, path, _STEP_KEYS, "step")
    task = _task(doc, item, path)
    state = namer.names[id(item)]
    if "until" not in item:
        raise doc.error(
            f"step {task!r} has no `until` event, but only the last step of the "
            f"sequence may be final",
            path,
            item=task,
        )
    graph.add_state(
        state,
        path,
        label=task,
        tasks=[task],
        description=_optional_text(doc, item, "description", path),
    )
    events = _event_names(doc, item["until"], (*path, "until"), "until")
    if not events:
        raise doc.error(f"step {task!r}: `until` lists no event", (*path, "until"))
    graph.until.setdefault(task, []).extend(e for e in events if e not in graph.until.get(task, []))
    for index, event in enumerate(events):
        epath = (*path, "until", index) if isinstance(item["until"], list) else (*path, "until")
        graph.add_edge(state, event, next_state, epath)
    return state


def _compile_any_order(
    doc: _Doc, graph: _Graph, namer: _Namer, parts: list, path: Path_, next_state: StateName
) -> StateName:
    from .product import product

    components = []
    for index, part in enumerate(parts):
        sub = _Graph(doc, graph.events)
        sub.until = graph.until
        sub.add_state(_PART_DONE, (*path, index))
        sub.initial = _compile_item(doc, sub, namer, part, (*path, index), _PART_DONE)
        components.append((sub, sub.to_dfa([_PART_DONE], unlisted="self-loop", sink="sink")))
    merged = product(*(d for _, d in components), accept="and")
    names: list[StateName] = []
    for q, state in enumerate(merged.states):
        if q in merged.accepting:  # every part is done: the block hands over
            names.append(next_state)
            continue
        active = [
            (sub, s) for (sub, _), s in zip(components, state, strict=True) if s is not _PART_DONE
        ]
        name = " + ".join(str(s) for _, s in active)
        label = " + ".join(str(sub.labels[s]) for sub, s in active)
        tasks = frozenset().union(*(sub.tasks[s] for sub, s in active))
        texts = [sub.descriptions[s] for sub, s in active if s in sub.descriptions]
        graph.add_state(
            name,
            path,
            label=label,
            tasks=tasks,
            description="; ".join(texts) or None,
            order=(*_order_key(path), (0, q)),
        )
        names.append(name)
    for q, row in enumerate(merged.table):
        if names[q] == next_state:
            continue
        for event, target in zip(merged.events, row, strict=True):
            if target != q:
                graph.add_edge(names[q], event, names[int(target)], path)
    return names[merged.initial]


def _apply_reset(doc: _Doc, graph: _Graph, reset: Any, path: Path_) -> None:
    if not isinstance(reset, dict):
        raise doc.error(f"a reset must be a mapping {{on, from, to}}, got {_kind(reset)}", path)
    _check_keys(doc, reset, path, _RESET_KEYS, "reset")
    for key in ("on", "from", "to"):
        if key not in reset:
            raise doc.error(f"a reset needs `{key}` (keys: on, from, to)", path)
    events = _event_names(doc, reset["on"], (*path, "on"), "on")
    target = graph.resolve_state(reset["to"], (*path, "to"))
    sources: list[StateName] = []
    for index, name in enumerate(_names(doc, reset["from"], (*path, "from"), "from")):
        fpath = (*path, "from", index) if isinstance(reset["from"], list) else (*path, "from")
        sources.extend(q for q in graph.match_states(name, fpath) if q not in sources)
    for state in sources:
        for event in events:
            graph.add_edge(state, event, target, (*path, "on"))


def _apply_mutex(
    doc: _Doc,
    graph: _Graph,
    dfa: DFA,
    descriptions: dict[StateName, str],
    mutex: Any,
    path: Path_,
) -> tuple[DFA, dict[StateName, str]]:
    from .product import product

    if not isinstance(mutex, dict):
        raise doc.error(f"a mutex must be a mapping {{forbid, until}}, got {_kind(mutex)}", path)
    _check_keys(doc, mutex, path, _MUTEX_KEYS, "mutex")
    for key in ("forbid", "until"):
        if key not in mutex:
            raise doc.error(f"a mutex needs `{key}` (keys: forbid, until)", path)
    forbid = _mutex_events(doc, graph, mutex["forbid"], (*path, "forbid"))
    until = _mutex_events(doc, graph, mutex["until"], (*path, "until"))
    both = [e for e in forbid if e in until]
    if both:
        raise doc.error(f"event {both[0]!r} is both forbidden and `until`", path, item=both[0])
    monitor = DFA.from_dict(
        {
            "wait": {**dict.fromkeys(until, "ok"), **dict.fromkeys(forbid, VIOLATED)},
            "ok": {},
            VIOLATED: {},
        },
        events=dfa.events,
        initial="wait",
        accepting=["wait", "ok"],
    )
    merged = product(dfa, monitor, accept="and")
    waiting = {q for q, m in merged.states if m == "wait"}
    after = f"after {', '.join(until)}"
    names: list[StateName] = []
    owner: dict[StateName, StateName] = {}  # new name -> state of ``dfa`` it copies
    for q, m in merged.states:
        if m == VIOLATED or q == VIOLATED:
            names.append(VIOLATED)
            continue
        name = q if m == "wait" or q not in waiting else f"{q} ({after})"
        if owner.setdefault(name, q) != q:
            raise doc.error(
                f"state name {name!r} collides with a name this mutex makes; rename that state",
                path,
                item=name,
            )
        names.append(name)
    rows: dict[StateName, dict[str, StateName]] = {}
    for q, row in enumerate(merged.table):
        moves = rows.setdefault(names[q], {})
        if names[q] != VIOLATED:
            for event, target in zip(merged.events, row, strict=True):
                if names[int(target)] != names[q]:
                    moves[event] = names[int(target)]
    labels: dict[StateName, Hashable] = {}
    new_descriptions: dict[StateName, str] = {}
    text = str(
        mutex.get("description")
        or f"failed: {', '.join(forbid)} happened before {', '.join(until)}"
    )
    for name in rows:
        if name == VIOLATED:
            new_descriptions[name] = descriptions.get(VIOLATED, text)
            continue
        base = owner[name]
        label = dfa.labels[dfa.state_index(base)]
        if label != name:
            labels[name] = label
        if base in descriptions:
            new_descriptions[name] = descriptions[base]
    accepting_names = {names[q] for q in merged.accepting}
    accepting = [n for n in rows if n in accepting_names]
    new = DFA.from_dict(
        rows,
        events=dfa.events,
        initial=names[merged.initial],
        accepting=accepting,
        labels=labels or None,
    )
    return new, new_descriptions


def _mutex_events(doc: _Doc, graph: _Graph, value: Any, path: Path_) -> list[str]:
    out: list[str] = []
    for index, name in enumerate(_names(doc, value, path, path[-1])):
        ipath = (*path, index) if isinstance(value, list) else path
        text = str(name)
        is_event, is_task = text in graph.event_set, text in graph.until
        if is_event and is_task:
            raise doc.error(
                f"{text!r} is both an event and a sub-task; rename one", ipath, item=text
            )
        if is_task:
            out.extend(e for e in graph.until[text] if e not in out)
        elif is_event:
            if text not in out:
                out.append(text)
        else:
            raise doc.error(
                f"unknown event or sub-task {text!r} (events: {list(graph.events)})",
                ipath,
                item=text,
            )
    return out


# ------------------------------------------------------------------------------ helpers
def _events(doc: _Doc, top: dict) -> tuple[str, ...]:
    if "events" not in top:
        raise doc.error("a spec needs `events: [...]` (the alphabet, e.g. with 'No event')", ())
    raw = top["events"]
    if not isinstance(raw, list) or not raw:
        raise doc.error(
            f"`events` must be a non-empty list of event names, got {_kind(raw)}", ("events",)
        )
    seen: dict[str, int] = {}
    for index, event in enumerate(raw):
        if not _is_name(event) or str(event) == "":
            raise doc.error(
                f"event names must be non-empty strings, got {_kind(event)}",
                ("events", index),
                item=event,
            )
        text = str(event)
        if text in seen:
            raise doc.error(
                f"duplicate event name {text!r} (first on line {doc.line(('events', seen[text]))})",
                ("events", index),
                item=text,
            )
        seen[text] = index
    return tuple(str(e) for e in raw)


def _event_names(doc: _Doc, value: Any, path: Path_, what: str) -> list[str]:
    return [str(name) for name in _names(doc, value, path, what)]


def _names(doc: _Doc, value: Any, path: Path_, what: str) -> list[Any]:
    items = value if isinstance(value, list) else [value]
    for index, item in enumerate(items):
        if not _is_name(item):
            ipath = (*path, index) if isinstance(value, list) else path
            raise doc.error(
                f"`{what}` must be a name or a list of names, got {_kind(item)}", ipath, item=item
            )
    return list(items)


def _list(doc: _Doc, value: Any, path: Path_, what: str) -> list:
    if not isinstance(value, list):
        raise doc.error(f"`{what}` must be a list, got {_kind(value)}", path)
    return value


def _check_keys(doc: _Doc, mapping: dict, path: Path_, allowed: set[str], what: str) -> None:
    for key in mapping:
        if key not in allowed:
            raise doc.error(
                f"unknown key {key!r} in {what} (allowed: {sorted(allowed)})",
                (*path, key),
                item=key,
            )


def _optional_text(doc: _Doc, mapping: dict, key: str, path: Path_) -> str | None:
    value = mapping.get(key)
    if value is None:
        return None
    if isinstance(value, dict | list):
        raise doc.error(f"`{key}` must be text, got {_kind(value)}", (*path, key))
    return str(value)


def _is_name(value: Any) -> bool:
    return isinstance(value, str | int) and not isinstance(value, bool)


def _kind(value: Any) -> str:
    if isinstance(value, dict):
        return "a mapping"
    if isinstance(value, list):
        return "a list"
    if value is None:
        return "nothing"
    return f"{type(value).__name__} {value!r}"


def _short_list(names: Iterable[Any], limit: int = 12) -> str:
    names = list(names)
    shown = ", ".join(repr(n) for n in names[:limit])
    return f"[{shown}{', ...' if len(names) > limit else ''}]"


def _encode_value(value: Any, what: str) -> Any:
    if isinstance(value, tuple):
        return [_encode_value(v, what) for v in value]
    if isinstance(value, frozenset):
        items = [_encode_value(v, what) for v in value]
        return {"frozenset": sorted(items, key=lambda v: json.dumps(v, sort_keys=True))}
    if value is None or isinstance(value, str | int | float | bool):
        return value
    if hasattr(value, "item") and not isinstance(value, tuple):  # numpy scalars
        return _encode_value(value.item(), what)
    raise SpecError(
        f"cannot write {what} {value!r} of type {type(value).__name__} in a spec", item=value
    )


def _decode_value(doc: _Doc, value: Any, path: Path_) -> Any:
    if isinstance(value, list):
        return tuple(_decode_value(doc, v, (*path, i)) for i, v in enumerate(value))
    if isinstance(value, dict):
        if list(value) == ["frozenset"] and isinstance(value["frozenset"], list):
            items = [
                _decode_value(doc, v, (*path, "frozenset", i))
                for i, v in enumerate(value["frozenset"])
            ]
            try:
                return frozenset(items)
            except TypeError:
                raise doc.error("a frozenset name holds an unhashable item", path) from None
        raise doc.error("a name may not be a mapping (except {frozenset: [...]})", path)
    return value


def _state_keys(states: tuple[StateName, ...]) -> list[str]:
    """The key each state is written under: its name, or the JSON text of a non-str name."""
    taken = {s for s in states if isinstance(s, str)}
    keys = []
    for state in states:
        if isinstance(state, str):
            keys.append(state)
            continue
        key = json.dumps(_encode_value(state, "state name"), ensure_ascii=False)
        base, n = key, 1
        while key in taken:
            n += 1
            key = f"{base} #{n}"
        taken.add(key)
        keys.append(key)
    return keys
