"""JSON round trips exactly; malformed input gets one SpecError naming the problem; DOT."""

import json

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from teamdfa.automata.dfa import DFA
from teamdfa.automata.errors import SpecError
from teamdfa.automata.io import from_json, to_dot, to_json
from teamdfa.automata.product import compose

from tests.strategies import dfas

SETTINGS = settings(max_examples=100, deadline=None)

name_values = st.recursive(
    st.one_of(st.text(max_size=5), st.integers(-5, 10**12), st.booleans(), st.none()),
    lambda inner: st.tuples(inner, inner) | st.frozensets(inner, max_size=2),
    max_leaves=4,
)


@SETTINGS
@given(d=dfas(6, names="tuple", labels=True))
def test_json_round_trip_is_exact(d):
    text = to_json(d)
    back = from_json(text)
    assert back == d
    assert back.states == d.states and back.labels == d.labels
    assert all(type(x) is type(y) for x, y in zip(back.states, d.states, strict=True))
    assert to_json(back) == text


@SETTINGS
@given(d=dfas(4), data=st.data())
def test_json_round_trip_of_arbitrary_names_and_labels(d, data):
    names = data.draw(
        st.lists(
            name_values,
            min_size=d.n_states,
            max_size=d.n_states,
            unique_by=lambda x: (type(x).__name__, x),
        )
    )
    if len(set(names)) < len(names):  # e.g. 1 and True are the same key
        return
    labels = data.draw(st.lists(name_values, min_size=d.n_states, max_size=d.n_states))
    e = d.replace(states=tuple(names), labels=tuple(labels))
    back = from_json(to_json(e, indent=2))
    assert back == e
    assert [type(x) for x in back.labels] == [type(x) for x in e.labels]


def test_product_names_round_trip():
    a = DFA.from_dict({"go": {"A": "done"}, "done": {}}, initial="go", accepting=["done"])
    team = compose(a, a.replace(events=("B",)))
    assert from_json(to_json(team)) == team
    assert '{"tuple": ["go", "go"]}' in to_json(team)


GOOD = {
    "teamdfa": "dfa",
    "version": 1,
    "events": ["a"],
    "states": ["s", "t"],
    "labels": ["s", "t"],
    "initial": "s",
    "accepting": ["t"],
    "transitions": [[1], [1]],
}


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"teamdfa": "nfa"}, "not a teamdfa DFA document"),
        ({"version": 2}, "unsupported teamdfa DFA schema version 2"),
        ({"version": True}, "unsupported"),
        ({"events": "a"}, "field 'events' must be a list"),
        ({"events": [1]}, r"events\[0\] must be a string"),
        ({"states": ["s", "s"]}, "duplicate state name 's'"),
        ({"states": [["s"], "t"]}, r"states\[0\]: a list \['s'\] is not a name"),
        ({"initial": "u"}, "initial state 'u' is not in 'states'"),
        ({"accepting": ["u"]}, r"accepting\[0\]: 'u' is not in 'states'"),
        ({"transitions": [[1]]}, "1 rows for 2 states"),
        ({"transitions": [[1], [2]]}, r"transitions\[1\]\[0\] \(state 't', event 'a'\) = 2"),
        ({"transitions": [[1], [True]]}, r"transitions\[1\]\[0\]"),
        ({"transitions": [[1], [0, 0]]}, r"transitions\[1\] \(state 't'\) must list 1"),
        ({"labels": ["x"]}, "1 labels for 2 states"),
        ({"colour": "red"}, "unknown field 'colour'"),
        ({"states": [{"set": [1]}, "t"]}, r"states\[0\]: \{'set': \[1\]\} is not a valid name"),
    ],
)
def test_malformed_json_names_the_problem(change, message):
    document = {**GOOD, **change}
    with pytest.raises(SpecError, match=message):
        from_json(json.dumps(document), source="task.json")


def test_missing_fields_and_bad_json():
    assert from_json(json.dumps(GOOD)).accepts(["a"])
    for key in ("events", "states", "initial", "accepting", "transitions"):
        document = {k: v for k, v in GOOD.items() if k != key}
        with pytest.raises(SpecError, match=f"missing field '{key}'"):
            from_json(json.dumps(document))
    with pytest.raises(SpecError, match=r"task\.json:1: not valid JSON"):
        from_json("{", source="task.json")
    with pytest.raises(SpecError, match="JSON object"):
        from_json("[]")
    with pytest.raises(SpecError, match="cannot be written"):
        to_json(DFA.from_table([[0]], ["a"], states=[b"x"]))
    with pytest.raises(SpecError, match="finite"):
        to_json(DFA.from_table([[0]], ["a"], labels=[float("nan")]))


def test_dot_output():
    d = DFA.from_dict(
        {"find": {"Blue": "carry"}, "carry": {"Switch": "goal"}, "goal": {}},
        events=["Blue", "Switch", "e1", "e2", "e3"],
        initial="find",
        accepting=["goal"],
        labels={"carry": 'carry "flag"'},
    )
    dot = to_dot(d)
    assert dot.startswith("digraph dfa {") and dot.endswith("}")
    assert "__start -> s0;" in dot
    assert 's2 [label="goal", shape=doublecircle];' in dot
    assert 's1 [label="carry\\ncarry \\"flag\\""];' in dot
    assert 's0 -> s1 [label="Blue"];' in dot
    assert 's0 -> s0 [label="4 events"];' in dot  # irrelevant events summarized
    assert 's2 -> s2 [label="5 events"];' in dot
    assert 's0 -> s0 [label="Switch, e1, e2, e3"];' in to_dot(d, loop_limit=10)
    assert dot.count("->") == 1 + 2 + 2 + 1
