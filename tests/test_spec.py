"""The spec format: round trips, sugar against hand-built automata, errors with lines, fuzz."""

from __future__ import annotations

import itertools
import json
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from teamdfa.automata.dfa import DFA
from teamdfa.automata.errors import SpecError
from teamdfa.automata.product import product
from teamdfa.automata.spec import (
    FORMAT,
    TaskSpec,
    dump_spec,
    dumps_spec,
    load_spec,
    load_task_spec,
    loads_spec,
    loads_task_spec,
)

from tests.strategies import dfa_pairs
from tests.strategies import dfas as shared_dfas

FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# ------------------------------------------------------------------------------ strategies
# Names that trip naive YAML/JSON writers: YAML 1.1 booleans, numbers, nulls, indicators,
# padding, quotes, unicode, the DFA sink's name.
TRICKY = [
    "yes",
    "No",
    "on",
    "off",
    "null",
    "~",
    "1",
    "-3",
    "0.5",
    "1e3",
    "true",
    "- x",
    "a: b",
    "#c",
    "[x]",
    "{y}",
    " pad",
    "pad ",
    "'q'",
    '"dq"',
    "é flag",
    "No event",
    "sink",
    "&a",
    "*b",
    "!t",
    "%p",
    "@",
    "x\ty",
    "multi\nline",
    "\\",
]
names = st.one_of(st.sampled_from(TRICKY), st.text(min_size=1, max_size=8))


@st.composite
def dfas(draw, name_strategy=names, max_states=6, max_events=4):
    """A random complete DFA with string state names and labels (sizes drawn first)."""
    n = draw(st.integers(1, max_states))
    k = draw(st.integers(1, max_events))
    events = draw(st.lists(names, min_size=k, max_size=k, unique=True))
    states = draw(st.lists(name_strategy, min_size=n, max_size=n, unique=True))
    table = draw(
        st.lists(st.lists(st.integers(0, n - 1), min_size=k, max_size=k), min_size=n, max_size=n)
    )
    initial = draw(st.integers(0, n - 1))
    accepting = draw(st.sets(st.integers(0, n - 1)))
    labels = None
    if draw(st.booleans()):
        labels = draw(st.lists(st.one_of(names, st.sampled_from(states)), min_size=n, max_size=n))
    return DFA.from_table(
        table, events, initial=initial, accepting=accepting, states=states, labels=labels
    )


def words(events, max_size=7):
    return st.lists(st.sampled_from(list(events)), max_size=max_size)


# ------------------------------------------------------------------------------ round trip
@FAST
@given(dfas(), st.sampled_from(["yaml", "json"]))
def test_round_trip_string_names(d, fmt):
    text = dumps_spec(d, format=fmt)
    assert loads_spec(text, format=fmt) == d
    assert loads_spec(text) == d  # format detection


@FAST
@given(dfa_pairs(labels=True, same_alphabet=False), st.sampled_from(["yaml", "json"]))
def test_round_trip_product_tuple_names(pair, fmt):
    p = product(*pair, accept="xor")
    assert isinstance(p.states[0], tuple)
    assert loads_spec(dumps_spec(p, format=fmt)) == p


@FAST
@given(st.data(), st.sampled_from(["int", "str", "tuple"]), st.sampled_from(["yaml", "json"]))
def test_round_trip_int_str_tuple_names(data, names, fmt):
    d = data.draw(shared_dfas(names=names, labels=data.draw(st.booleans())))
    assert loads_spec(dumps_spec(d, format=fmt)) == d


@FAST
@given(dfas(name_strategy=st.integers(-5, 50)), st.sampled_from(["yaml", "json"]))
def test_round_trip_int_names(d, fmt):
    assert loads_spec(dumps_spec(d, format=fmt)) == d


def test_round_trip_keeps_name_and_descriptions(tmp_path):
    d = DFA.from_dict(
        {"find": {"Blue": "goal"}, "goal": {}},
        events=["Blue", "No event"],
        initial="find",
        accepting=["goal"],
    )
    spec = TaskSpec(
        d, name="blue", description="Find the blue flag.", descriptions={"find": "search wide"}
    )
    for suffix in (".yaml", ".json"):
        path = tmp_path / f"t{suffix}"
        dump_spec(spec, path)
        back = load_task_spec(path)
        assert back.dfa == d and back.name == "blue" and back.source == str(path)
        assert back.description == "Find the blue flag."
        assert back.descriptions == {"find": "search wide"}
        assert load_spec(path) == d
    assert json.loads(dumps_spec(spec, format="json"))["format"] == FORMAT


def test_mixed_names_that_collide_as_text():
    # int 1 is keyed by its JSON text "1", which a string state already uses.
    d = DFA.from_table([[1], [2], [0]], ["a"], states=["1", 1, (1, "1")], accepting=[1])
    for fmt in ("yaml", "json"):
        assert loads_spec(dumps_spec(d, format=fmt)) == d


# ------------------------------------------------------------------------------ plain form
PLAIN = """\
format: teamdfa-spec/1
name: retrieve the blue flag
description: Find the blue flag, bring it to the switch, then go to the goal.
events: [Blue, Switch, Flag lost, No event]
initial: find blue flag
accepting: [goal]
states:
  find blue flag:
    description: Search the arena for the blue flag.
    on: {Blue: go to switch}
  go to switch:
    on: {Switch: goal, Flag lost: find blue flag}
  goal:
"""

HAND = DFA.from_dict(
    {
        "find blue flag": {"Blue": "go to switch"},
        "go to switch": {"Switch": "goal", "Flag lost": "find blue flag"},
        "goal": {},
    },
    events=["Blue", "Switch", "Flag lost", "No event"],
    initial="find blue flag",
    accepting=["goal"],
)


def test_plain_form():
    spec = loads_task_spec(PLAIN, source="blue.yaml")
    assert spec.dfa == HAND
    assert spec.name == "retrieve the blue flag"
    assert spec.description.startswith("Find the blue flag")
    assert spec.descriptions == {"find blue flag": "Search the arena for the blue flag."}


def test_plain_form_as_json_and_yaml_booleans_stay_names():
    data = {
        "events": ["yes", "on", "No"],
        "initial": "s",
        "states": {"s": {"on": {"yes": "t"}}, "t": {"on": {"No": "s"}}},
    }
    d = loads_spec(json.dumps(data))
    yaml_text = (
        "events: [yes, on, No]\ninitial: s\nstates:\n  s: {on: {yes: t}}\n  t: {on: {No: s}}\n"
    )
    assert loads_spec(yaml_text) == d
    assert d.events == ("yes", "on", "No") and d.accepts([]) is False


def test_format_detection():
    flow = "{events: [a], sequence: [{task: x, until: a}]}"  # YAML, not JSON
    assert loads_spec(flow).states == ("x", "done")
    with pytest.raises(SpecError, match="invalid JSON"):
        loads_spec(flow, source="t.json")
    with pytest.raises(SpecError, match="invalid JSON"):
        loads_spec("{events: [a], sequence: [", source=None)  # neither: the JSON error
    with pytest.raises(SpecError, match="unknown spec format 'toml'"):
        loads_spec(flow, format="toml")


def test_plain_sink_and_labels():
    text = """
events: [a, b]
unlisted: sink
sink: dead
initial: s
accepting: [s]
states:
  s: {label: start, on: {a: s}}
"""
    d = loads_spec(text)
    assert d.states == ("s", "dead") and d.labels == ("start", "dead")
    assert d.accepts(["a", "a"]) and not d.accepts(["b", "a"])


# ------------------------------------------------------------------------------------ sugar
EVENTS = ["Blue", "Switch", "Flag lost", "No event"]


def test_sequence_equals_hand_built():
    text = """
events: [Blue, Switch, Flag lost, No event]
sequence:
  - {task: find blue flag, until: Blue, description: Search the arena for the blue flag.}
  - {task: go to switch, until: Switch}
  - {task: goal}
resets:
  - {on: Flag lost, from: [go to switch], to: find blue flag}
"""
    spec = loads_task_spec(text)
    assert spec.dfa == HAND
    assert spec.descriptions == {"find blue flag": "Search the arena for the blue flag."}


def test_sequence_without_final_step_gets_done_and_until_lists():
    d = loads_spec("events: [a, b, c]\nsequence:\n  - {task: x, until: [a, b]}\n")
    hand = DFA.from_dict(
        {"x": {"a": "done", "b": "done"}, "done": {}},
        events=["a", "b", "c"],
        initial="x",
        accepting=["done"],
    )
    assert d == hand


def test_repeated_task_names_and_reset_by_task():
    text = """
events: [Red, Base, Blue, Lost]
sequence:
  - {task: find red, until: Red}
  - {task: go to base, until: Base}
  - {task: find blue, until: Blue}
  - {task: go to base, until: Base}
  - {task: goal}
resets:
  - {on: Lost, from: go to base, to: find red}
"""
    d = loads_spec(text)
    hand = DFA.from_dict(
        {
            "find red": {"Red": "go to base"},
            "go to base": {"Base": "find blue", "Lost": "find red"},
            "find blue": {"Blue": "go to base #2"},
            "go to base #2": {"Base": "goal", "Lost": "find red"},
            "goal": {},
        },
        events=["Red", "Base", "Blue", "Lost"],
        initial="find red",
        accepting=["goal"],
        labels={"go to base #2": "go to base"},
    )
    assert d == hand
    # `to` names a state; a sub-task stands for its state only when it has exactly one
    assert (
        loads_spec(text.replace("to: find red", "to: go to base")).run_names(
            ["Red", "Base", "Blue", "Lost"]
        )[-1]
        == "go to base"
    )
    explicit = text.replace("base, until: Base}", "base, until: Base, state: b}", 1)
    assert (
        loads_spec(explicit.replace("to: find red", "to: go to base")).run_names(
            ["Red", "Base", "Blue", "Lost"]
        )[-1]
        == "go to base"
    )
    with pytest.raises(SpecError, match=r"'go to base' names 2 states"):
        loads_spec(
            explicit.replace("base, until: Base}", "base, until: Base, state: c}").replace(
                "to: find red", "to: go to base"
            )
        )


def test_explicit_state_names():
    text = "events: [a]\nsequence:\n  - {task: t, state: first, until: a}\n"
    text += "  - {task: t, state: last}\n"
    d = loads_spec(text)
    assert d.states == ("first", "last") and d.labels == ("t", "t")


ANY_ORDER = """
events: [Red, Blue, Base, No event]
sequence:
  - any_order:
      - {task: find red flag, until: Red}
      - [{task: find blue flag, until: Blue}, {task: bring blue home, until: Base}]
  - {task: goal}
"""


def _any_order_reference(word):
    """Labels visited, written as the unfinished sub-tasks (the spec's naming rule)."""
    red, blue = 0, 0  # red: 0 looking, 1 done; blue: 0 looking, 1 bringing, 2 done
    out = []

    def label():
        active = [["find red flag"], []][red] + [["find blue flag"], ["bring blue home"], []][blue]
        return " + ".join(active) if active else "goal"

    out.append(label())
    for event in word:
        if red + blue < 3:
            if event == "Red":
                red = 1
            elif event == "Blue" and blue == 0:
                blue = 1
            elif event == "Base" and blue == 1:
                blue = 2
        out.append(label())
    return tuple(out)


@FAST
@given(words(["Red", "Blue", "Base", "No event"], max_size=8))
def test_any_order_against_reference(word):
    d = loads_spec(ANY_ORDER)
    assert d.run_labels(word) == _any_order_reference(word)
    assert d.accepts(word) == (_any_order_reference(word)[-1] == "goal")


def test_any_order_is_the_product_of_its_parts():
    d = loads_spec(ANY_ORDER)
    red = DFA.from_dict(
        {"r": {"Red": "R"}, "R": {}},
        events=["Red", "Blue", "Base", "No event"],
        initial="r",
        accepting=["R"],
    )
    blue = DFA.from_dict(
        {"b": {"Blue": "c"}, "c": {"Base": "B"}, "B": {}},
        events=red.events,
        initial="b",
        accepting=["B"],
    )
    reference = product(red, blue, accept="and")
    for word in itertools.product(red.events, repeat=4):
        assert d.accepts(word) == reference.accepts(word)
    # 2 x 3 product states, the all-done one being the goal
    assert d.n_states == 6 and "find red flag + find blue flag" in d.states


MUTEX = """
events: [Blue, Door, Switch, No event]
sequence:
  - {task: find blue flag, until: Blue}
  - {task: go through door, until: Door}
  - {task: goal}
mutex:
  - {forbid: Door, until: press switch}
  - {forbid: go through door, until: Switch}
"""


@FAST
@given(words(["Blue", "Door", "Switch", "No event"], max_size=8))
def test_mutex_against_reference(word):
    # `press switch` is no sub-task here: the first mutex must be rejected...
    with pytest.raises(SpecError, match="unknown event or sub-task 'press switch'"):
        loads_spec(MUTEX)
    # ... and the second alone forbids Door (what completes `go through door`) before Switch.
    d = loads_spec(MUTEX.replace("  - {forbid: Door, until: press switch}\n", ""))
    state, switched, violated = 0, False, False
    for event in word:
        if not violated and event == "Door" and not switched:
            violated = True
        switched = switched or event == "Switch"
        if not violated and (state, event) in ((0, "Blue"), (1, "Door")):
            state += 1
    assert d.accepts(word) == (state == 2 and not violated)
    if violated:
        assert d.run_names(word)[-1] == "violated"


def test_mutex_states_and_descriptions():
    text = MUTEX.replace("  - {forbid: Door, until: press switch}\n", "")
    spec = loads_task_spec(text)
    assert "find blue flag (after Switch)" in spec.dfa.states
    index = spec.dfa.state_index("find blue flag (after Switch)")
    assert spec.dfa.labels[index] == "find blue flag"
    assert spec.descriptions["violated"] == "failed: Door happened before Switch"
    assert loads_spec(dumps_spec(spec)) == spec.dfa


def test_full_example_from_the_docs():
    import teamdfa.automata.spec as module

    text = module.__doc__.split(
        "**Sugar form**: a ``sequence`` of sub-tasks, each ended by an event::\n"
    )[1].split("\n\n")[0]
    spec = loads_task_spec(text.replace("\n    ", "\n"))
    d = spec.dfa
    assert d.accepts(["Switch", "Red", "Blue", "Door"])
    assert not d.accepts(["Switch", "Blue", "Door", "Red"])  # Door before Red: violated
    assert d.run_names(["Switch", "Blue", "Door"])[-1] == "violated"


# ---------------------------------------------------------------------------------- errors
BAD_YAML = [
    (
        "events: [a]\ninitial: s\nstates:\n  s: {}\n  t: {}\n  s: {}\n",
        "duplicate state name 's'",
        6,
    ),
    (
        "events: [a]\ninitial: s\nstates:\n  s:\n    on:\n      a: s\n      a: s\n",
        "state 's': two transitions on event 'a'",
        7,
    ),
    ("events: [a]\ninitial: s\nstates:\n  s:\n    on: {b: s}\n", "unknown event 'b'", 5),
    ("events: [a]\ninitial: s\nstates:\n  s:\n    on: {a: u}\n", "unknown state 'u'", 5),
    ("events: [a]\nstates:\n  s: {}\n", "no initial state", None),
    ("events: [a]\ninitial: x\nstates:\n  s: {}\n", "initial state 'x' is not a state", 2),
    ("events: [a]\ninitial: s\naccepting: [s, x]\nstates:\n  s: {}\n", "accepting state 'x'", 3),
    ("events: [a, b, a]\ninitial: s\nstates: {s: {}}\n", "duplicate event name 'a'", 1),
    ("events: a\ninitial: s\nstates: {s: {}}\n", "`events` must be a non-empty list", 1),
    ("events: [a]\ninitial: s\nstates: [s]\n", "`states` must be a non-empty mapping", 3),
    ("events: [a]\ninitial: s\nstates:\n  s: {onn: {a: s}}\n", "unknown key 'onn'", 4),
    ("events: [a]\ninitial: s\nstate: {s: {}}\n", "needs `states`", None),
    ("format: teamdfa-spec/2\nevents: [a]\ninitial: s\nstates: {s: {}}\n", "unsupported format", 1),
    ("events: [a, b\ninitial: s\n", "invalid YAML", 2),
    ("events: [a]\n\tinitial: s\n", "invalid YAML", 2),
    ("- a\n- b\n", "a spec must be a mapping", None),
    ("", "empty spec", None),
    ("events: [a]\nsequence: []\n", "`sequence` is empty", 2),
    ("events: [a]\nsequence:\n  - {task: x}\n  - {task: y}\n", "step 'x' has no `until`", 3),
    ("events: [a]\nsequence:\n  - {task: x, until: b}\n", "unknown event 'b'", 3),
    (
        "events: [a]\nsequence:\n  - {task: x, until: a}\n  - {task: x, state: x}\n",
        "state name 'x' is used twice",
        4,
    ),
    ("events: [a]\nsequence:\n  - {until: a}\n", "a step needs `task", 3),
    (
        "events: [a]\nsequence:\n  - {task: x, until: a}\nresets:\n  - {on: a, from: x, to: x}\n",
        "state 'x': two transitions on event 'a'",
        5,
    ),
    (
        "events: [a, b]\nsequence:\n  - {task: x, until: a}\nresets:\n  - {on: b, from: x}\n",
        "a reset needs `to`",
        5,
    ),
    (
        "events: [a, b]\nsequence:\n  - {task: x, until: a}\nmutex:\n  - {forbid: a, until: a}\n",
        "both forbidden and `until`",
        5,
    ),
    ("events: [a]\nunlisted: sink\nsequence:\n  - {task: x, until: a}\n", "`unlisted` is for", 2),
    ("a: &x [*x]\n", "recursive YAML alias", 1),  # a recursive alias: any SpecError
    ("events: [a]\ninitial: s\nstates: {s: {on: {a: [s]}}}\n", "unknown state ['s']", 3),
    ("events: [a]\ninitial: s\nstates: {s: {description: {x: 1}}}\n", "must be text", 3),
]


@pytest.mark.parametrize(("text", "message", "line"), BAD_YAML)
def test_bad_yaml(text, message, line):
    with pytest.raises(SpecError) as info:
        loads_spec(text, source="task.yaml")
    error = info.value
    assert message in error.message
    assert error.source == "task.yaml" and str(error).startswith("task.yaml")
    assert error.line == line


BAD_JSON = [
    ('{"events": ["a"],\n "initial": "s",\n "states": {"s": {}, "s": {}}}', "duplicate state", 3),
    (
        '{"events": ["a"],\n "initial": "s",\n "states": {"s": {"on":\n {"b": "s"}}}}',
        "unknown event 'b'",
        4,
    ),
    (
        '{"events": ["a"],\n "initial": "s",\n "states": {"s": {"on":\n {"a": "s", "a": "s"}}}}',
        "two transitions on event 'a'",
        4,
    ),
    ('{"events": ["a"],\n "initial": "s",\n "states": {"s": {}}', "invalid JSON", 3),
    ('{"events": ["a"], "initial": "s", "states": {"s": {}}} x', "invalid JSON", 1),
    ('{"events": [1.5], "initial": "s", "states": {"s": {}}}', "event names must be", 1),
    (
        '{"events": ["a"],\n"sequence": [{"task": "x", "until": "a"},\n {"task": 7.5}]}',
        "a step needs `task",
        3,
    ),
    ("[" * 100_000, "", None),
]


@pytest.mark.parametrize(("text", "message", "line"), BAD_JSON)
def test_bad_json(text, message, line):
    with pytest.raises(SpecError) as info:
        loads_spec(text, source="task.json")
    assert message in info.value.message
    assert info.value.line == line


def test_load_spec_file_errors(tmp_path):
    (tmp_path / "bad.bin").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(SpecError, match="not UTF-8"):
        load_spec(tmp_path / "bad.bin")
    with pytest.raises(SpecError, match="is a directory"):
        load_spec(tmp_path)


def test_missing_pyyaml_gives_install_hint(monkeypatch):
    monkeypatch.setitem(sys.modules, "yaml", None)  # makes `import yaml` raise ImportError
    with pytest.raises(SpecError, match="pip install pyyaml"):
        loads_spec("events: [a]\n")
    with pytest.raises(SpecError, match="pip install pyyaml"):
        dumps_spec(HAND)
    assert loads_spec(dumps_spec(HAND, format="json")) == HAND  # JSON needs only the stdlib


@FAST
@given(st.integers(0, 12), st.integers(0, 3), st.sampled_from(["yaml", "json"]))
def test_line_numbers(n_before, column, fmt):
    """An unknown event in state number ``n_before`` is reported on that state's line."""
    events = ["a", "b", "c", "d"]
    states = {f"s{i}": {"on": {events[(i + column) % 4]: "bad"}} for i in range(n_before)}
    states["bad"] = {"on": {"zzz": "bad"}}
    data = {"events": events, "initial": "bad", "states": states}
    if fmt == "json":
        text = json.dumps(data, indent=1)
    else:
        text = dumps_spec(
            loads_spec(json.dumps({**data, "states": {**states, "bad": {}}})), format="yaml"
        ).replace("  bad: {}", '  bad:\n    "on": {zzz: bad}')
    expected = next(i for i, line in enumerate(text.splitlines(), 1) if "zzz" in line)
    with pytest.raises(SpecError) as info:
        loads_spec(text, format=fmt)
    assert "unknown event 'zzz'" in info.value.message
    assert info.value.line == expected


# ------------------------------------------------------------------------------------ fuzz
SEEDS = [PLAIN, ANY_ORDER, MUTEX, json.dumps({"events": ["a"], "sequence": [{"task": "x"}]})]


@st.composite
def mutated(draw):
    text = draw(st.sampled_from(SEEDS))
    for _ in range(draw(st.integers(1, 6))):
        i = draw(st.integers(0, len(text)))
        op = draw(st.sampled_from(["delete", "insert", "replace", "duplicate"]))
        chunk = draw(
            st.sampled_from(
                [
                    ":",
                    "-",
                    "[",
                    "]",
                    "{",
                    "}",
                    "\n",
                    "  ",
                    "&a ",
                    "*a",
                    "Blue",
                    "goal",
                    '"',
                    "'",
                    ",",
                    "#",
                    "!!str ",
                    "1",
                    "\t",
                ]
            )
        )
        j = min(len(text), i + draw(st.integers(1, 12)))
        if op == "delete":
            text = text[:i] + text[j:]
        elif op == "insert":
            text = text[:i] + chunk + text[i:]
        elif op == "replace":
            text = text[:i] + chunk + text[j:]
        else:
            text = text[:i] + text[i:j] + text[i:]
    return text


def _parses_or_spec_error(text, **kwargs):
    try:
        d = loads_spec(text, **kwargs)
    except SpecError as error:
        assert str(error)  # a message, never empty
        return
    assert isinstance(d, DFA)
    assert d.table.shape == (d.n_states, d.n_events)
    assert np.all(d.table < d.n_states)


@settings(max_examples=300, deadline=None)
@given(mutated(), st.sampled_from(["auto", "yaml", "json"]))
def test_mutated_specs_parse_or_raise_spec_error(text, fmt):
    _parses_or_spec_error(text, format=fmt)


@settings(max_examples=150, deadline=None)
@given(st.text(max_size=60), st.sampled_from(["auto", "yaml", "json"]))
def test_garbage_parses_or_raises_spec_error(text, fmt):
    _parses_or_spec_error(text, format=fmt)


@settings(max_examples=100, deadline=None)
@given(
    st.recursive(
        st.none() | st.booleans() | st.integers() | st.floats() | names,
        lambda inner: (
            st.lists(inner, max_size=3)
            | st.dictionaries(
                st.sampled_from(
                    [
                        "events",
                        "states",
                        "initial",
                        "on",
                        "sequence",
                        "task",
                        "until",
                        "any_order",
                        "resets",
                        "mutex",
                        "from",
                        "to",
                        "forbid",
                        "accepting",
                        "name",
                        "a",
                        "s",
                    ]
                ),
                inner,
                max_size=4,
            )
        ),
        max_leaves=12,
    )
)
def test_wrong_types_raise_spec_error(value):
    _parses_or_spec_error(json.dumps(value), format="json")


def _paths(value, path=()):
    yield path
    if isinstance(value, dict):
        for key, child in value.items():
            yield from _paths(child, (*path, key))
    elif isinstance(value, list):
        for index, child in enumerate(value):
            yield from _paths(child, (*path, index))


JUNK = st.recursive(
    st.none() | st.booleans() | st.integers(-2, 3)
    | st.sampled_from(["Blue", "goal", "find blue flag", "Red", "x", "", "violated", "done"]),
    lambda inner: st.lists(inner, max_size=3)
    | st.dictionaries(
        st.sampled_from(["task", "until", "on", "from", "to", "any_order", "sequence",
                         "forbid", "state", "name", "label", "states", "events"]),
        inner,
        max_size=3,
    ),
    max_leaves=6,
)  # fmt: skip


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(SEEDS[:3]), st.data())
def test_structurally_mutated_specs_parse_or_raise_spec_error(seed, data):
    """Valid specs with a subtree swapped for junk: still SpecError or a DFA, in both formats."""
    value = json.loads(json.dumps(_yaml_value_of(seed)))
    for _ in range(data.draw(st.integers(1, 3))):
        path = data.draw(st.sampled_from(list(_paths(value))))
        junk = data.draw(JUNK)
        if not path:
            value = junk
            continue
        parent = value
        for key in path[:-1]:
            parent = parent[key]
        parent[path[-1]] = junk
    text = json.dumps(value)
    _parses_or_spec_error(text, format="json")
    _parses_or_spec_error(text, format="yaml")


def _yaml_value_of(text):
    from teamdfa.automata.spec import _parse  # the parsed document, before any checks

    return _parse(text, source=None, format="auto").value
