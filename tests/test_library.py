"""The built-in task library: every task is a well-formed spec with its language.

Parametrized over the registry, so a new task is tested by itself.
"""

import dataclasses
import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from teamdfa.automata import SpecError, repeat_counterexample
from teamdfa.automata.library import (
    GLOBAL_EVENTS,
    HELD_OUT_PER_TASK,
    NO_EVENT,
    SAR_FAMILIES,
    SCENARIO_EVENTS,
    SCENARIOS,
    TaskLibrary,
    load_library,
    relevant_events,
    search_rescue_components,
    search_rescue_reference,
    subtask_descriptions,
)
from teamdfa.automata.library.builtin import load_library as build_library
from teamdfa.automata.minimize import is_minimal
from teamdfa.automata.product import product
from teamdfa.automata.search import equivalent, find_counterexample, shortest_accepted

LIBRARY = load_library()
IDS = LIBRARY.ids
SAR_EVENTS = SCENARIO_EVENTS["search_rescue"]


@pytest.fixture(params=IDS)
def task(request):
    return LIBRARY[request.param]


# ------------------------------------------------------------ every task, by itself
def test_dfa_is_complete_over_the_global_alphabet(task):
    d = task.dfa
    assert d.events == GLOBAL_EVENTS
    assert d.table.shape == (d.n_states, len(GLOBAL_EVENTS))
    assert d.table.min() >= 0 and d.table.max() < d.n_states
    # "No event" never moves, and neither does any event outside the relevant ones.
    irrelevant = [d.event_index(e) for e in GLOBAL_EVENTS if e not in task.relevant_events]
    assert (d.table[:, irrelevant] == np.arange(d.n_states)[:, None]).all()
    assert NO_EVENT not in task.relevant_events
    assert task.relevant_events == relevant_events(d)


def test_relevant_events_belong_to_the_scenario(task):
    assert task.scenario in SCENARIOS
    assert set(task.relevant_events) <= set(SCENARIO_EVENTS[task.scenario])


def test_states_are_named_by_their_sub_tasks(task):
    d = task.dfa
    assert d.states == d.labels
    assert d.initial == 0
    assert task.subtasks[0] == d.initial_name


def test_accepting_state_is_reachable(task):
    word = shortest_accepted(task.dfa)
    assert word is not None
    assert task.dfa.accepts(word)


def test_minimal_by_labels_and_by_language(task):
    assert is_minimal(task.dfa, by="labels")
    assert is_minimal(task.dfa, by="language")


def test_repeats_keep_the_state_until_a_disruption(task):
    # What makes level-triggered events (``event_trigger="level"``) read the task as the
    # edge-triggered ones do: an event that moved the task keeps its state until "Flag lost".
    assert repeat_counterexample(task.dfa, resets=["Flag lost"]) is None
    if task.scenario == "retrieve_flag":  # a lost flag must be found again
        word, event = repeat_counterexample(task.dfa)
        assert word[-1] == "Flag lost" and event == word[0]


def test_commands_and_held_out_split(task):
    assert len(task.commands) >= 20
    assert len(task.held_out) == HELD_OUT_PER_TASK
    assert len(set(task.commands)) == len(task.commands)
    assert len(set(task.held_out)) == len(task.held_out)
    assert not set(task.commands) & set(task.held_out)
    assert task.texts("all") == (*task.texts("train"), *task.texts("held_out"))
    for text in (*task.commands, *task.held_out):
        assert text.strip() == text and text and "{" not in text and "\n" not in text


def test_one_description_line_per_state(task):
    assert len(task.descriptions) == task.dfa.n_states
    for state, line in zip(task.dfa.states, task.descriptions, strict=True):
        assert line and "\n" not in line
        assert task.description(state) == line


def test_spec_round_trip(task):
    from teamdfa.automata.spec import loads_spec

    assert loads_spec(task.to_spec(), source=task.id) == task.dfa


# ----------------------------------------------------------------- across the registry
def test_no_command_is_shared_between_tasks():
    owner = {}
    for task in LIBRARY:
        for text in (*task.commands, *task.held_out):
            assert text not in owner, f"{text!r} in {owner.get(text)} and {task.id}"
            owner[text] = task.id


def test_every_pair_of_tasks_is_distinguishable():
    for a, b in itertools.combinations(LIBRARY, 2):
        word = find_counterexample(a.dfa, b.dfa, by="language")
        assert word is not None, (a.id, b.id)
        assert a.dfa.accepts(word) != b.dfa.accepts(word)


def test_registry_covers_the_papers_tasks():
    ids = set(IDS)
    assert {f"T{i}" for i in range(7)} <= ids
    assert {"multi-room", *(f"multi-room/from-room-{k}" for k in (2, 3, 4))} <= ids
    assert {f"sar/{family}" for family in SAR_FAMILIES} <= ids
    assert {"retrieve-flag/blue-green", "retrieve-flag/green-blue"} <= ids
    assert {task.family for task in LIBRARY} == {
        "representation",
        "multi-room",
        "retrieve-flag",
        "search-rescue",
    }


def test_library_hash_is_stable_and_content_sensitive():
    rebuilt = build_library.__wrapped__()
    assert rebuilt.library_hash() == LIBRARY.library_hash()
    assert load_library() is LIBRARY
    task = LIBRARY["T2"]
    changed = dataclasses.replace(task, commands=(*task.commands[:-1], "Something else."))
    tasks = [changed if t.id == "T2" else t for t in LIBRARY]
    assert TaskLibrary(tasks, version=LIBRARY.version).library_hash() != LIBRARY.library_hash()
    bumped = TaskLibrary(LIBRARY.tasks, version=LIBRARY.version + "+test")
    assert bumped.library_hash() != LIBRARY.library_hash()


def test_bad_lookups_name_the_offending_item():
    with pytest.raises(SpecError, match="'T9'"):
        LIBRARY["T9"]
    with pytest.raises(SpecError, match="'medic'"):
        LIBRARY["sar/either"].role_dfa("medic")
    with pytest.raises(SpecError, match="duplicate task id 'T0'"):
        TaskLibrary([LIBRARY["T0"], LIBRARY["T0"]], version="x")
    with pytest.raises(SpecError, match="'test'"):
        LIBRARY["T0"].texts("test")
    with pytest.raises(SpecError, match="descriptions"):
        dataclasses.replace(LIBRARY["T0"], descriptions=("only one",))


# --------------------------------------------------------------------- the paper's rollouts
def test_t2_rejects_irrelevant_events():
    d = LIBRARY["T2"].dfa
    word = ["No event", "Found base", "Spotted enemy", "Blue", "Red", "Switch", "Goal"]
    assert d.run_labels(word) == (
        "Find blue flag",
        "Find blue flag",
        "Find blue flag",
        "Find blue flag",
        "Navigate to switch",
        "Navigate to switch",
        "Go to goal",
        "Task complete",
    )


def test_spotted_enemy_switches_the_defence_only_in_t4():
    t4, t1 = LIBRARY["T4"].dfa, LIBRARY["T1"].dfa
    assert t4.run_labels(["Spotted enemy", "Purple", "Spotted enemy"])[1:] == (
        "Find mission flag",
        "Defend wide formation",
        "Defend tight formation",
    )
    assert t1.run_labels(["Green", "Spotted enemy"])[-1] == "Navigate to switch"


def test_flag_lost_returns_to_the_last_flag():
    d = LIBRARY["retrieve-flag/purple-red"].dfa
    labels = d.run_labels(["Purple", "Flag lost", "Purple", "Red", "Flag lost", "Red", "Switch"])
    assert labels == (
        "Find purple flag",
        "Find red flag",
        "Find purple flag",
        "Find red flag",
        "Bring flags to switch",
        "Find red flag",
        "Bring flags to switch",
        "Go to goal",
    )
    # A flag delivered at the switch can no longer be lost.
    assert d.run_labels(["Purple", "Red", "Switch", "Flag lost"])[-1] == "Go to goal"


def test_order_variants_differ_on_a_short_word():
    for a, b in [("blue-green", "green-blue"), ("red-green-blue", "blue-green-red")]:
        word = find_counterexample(
            LIBRARY[f"retrieve-flag/{a}"].dfa, LIBRARY[f"retrieve-flag/{b}"].dfa, by="labels"
        )
        assert word is not None and len(word) == 0  # they start at different flags


words = st.lists(st.sampled_from(GLOBAL_EVENTS), max_size=12)


@settings(max_examples=60, deadline=None)
@given(words)
def test_starting_room_tasks_are_suffixes_of_the_team_task(word):
    full = LIBRARY["multi-room"].dfa
    for room, start in ((2, "Press orange switch"), (3, "Press violet switch"), (4, "Go to goal")):
        robot = LIBRARY[f"multi-room/from-room-{room}"].dfa
        assert robot.initial_name == start
        suffix = [full.labels[q] for q in full.run(word, start=full.state_index(start))]
        assert list(robot.run_labels(word)) == suffix


# --------------------------------------------------------------------- search and rescue
@pytest.mark.parametrize("family", SAR_FAMILIES)
def test_search_rescue_is_the_product_of_per_target_automata(family):
    task = LIBRARY[f"sar/{family}"]
    components = search_rescue_components(family)
    assert len(components) == (2 if family == "either" else 3)
    assert equivalent(task.dfa, product(*components, accept="and"), by="language")
    assert task.roles == ("scout", "carrier")


@pytest.mark.parametrize("family", SAR_FAMILIES)
@settings(max_examples=80, deadline=None)
@given(word=st.lists(st.sampled_from((*SAR_EVENTS, "Goal")), max_size=14))
def test_search_rescue_matches_the_plain_reference(family, word):
    task = LIBRARY[f"sar/{family}"]
    reference = search_rescue_reference(family, word)
    assert list(task.dfa.run_labels(word)) == [team for team, _, _ in reference]
    assert list(task.role_dfa("scout").run_labels(word)) == [s for _, s, _ in reference]
    assert list(task.role_dfa("carrier").run_labels(word)) == [c for _, _, c in reference]
    assert task.dfa.accepts(word) == (reference[-1][0] == "Task complete")


def test_search_rescue_families_are_pairwise_distinguishable():
    for a, b in itertools.combinations(SAR_FAMILIES, 2):
        dfa_a, dfa_b = LIBRARY[f"sar/{a}"].dfa, LIBRARY[f"sar/{b}"].dfa
        word = find_counterexample(dfa_a, dfa_b, by="language")
        assert word is not None, (a, b)
        assert dfa_a.accepts(word) != dfa_b.accepts(word)


def test_role_views_are_consistent():
    lines = subtask_descriptions()
    for family in SAR_FAMILIES:
        task = LIBRARY[f"sar/{family}"]
        for role in task.roles:
            role_dfa = task.role_dfa(role)
            assert np.array_equal(role_dfa.table, task.dfa.table)
            assert role_dfa.states == task.dfa.states
            assert set(role_dfa.labels) <= set(lines)
        for state in task.dfa.states:
            view = task.role_view(state)
            if state in ("Task complete", "Constraint violated"):
                assert view == {"scout": state, "carrier": state}
        complete = task.dfa.state_index("Task complete")
        assert task.dfa.accepting == frozenset({complete})


def test_search_rescue_constraints():
    mutex, first = LIBRARY["sar/mutex"], LIBRARY["sar/1-first"]
    # Scouts hold while target 1 is handled under the mutex, then look for target 2.
    scout = mutex.role_dfa("scout")
    assert scout.run_labels(["Target 1 found", "Target 1 lifted", "Target 1 rescued"]) == (
        "Search for target 1",
        "Hold position",
        "Hold position",
        "Search for target 2",
    )
    assert mutex.dfa.run_labels(["Target 2 found"])[-1] == "Constraint violated"
    # 1-first: target 2 may be found early, but not lifted.
    carrier = first.role_dfa("carrier")
    assert carrier.run_labels(["Target 2 found"])[-1] == "Wait for a found target"
    assert first.dfa.run_labels(["Target 2 found", "Target 2 lifted"])[-1] == (
        "Constraint violated"
    )
    either = LIBRARY["sar/either"].role_dfa("carrier")
    assert either.run_labels(["Target 2 found"])[-1] == "Lift target 2"


@pytest.mark.parametrize("task", load_library(), ids=lambda t: t.id)
def test_training_commands_are_many_and_not_edits_of_the_held_out_ones(task):
    """The held-out paraphrases stay a robustness test: at least 38 training commands per
    task, none a near-copy (character similarity >= 0.9) of a held-out one."""
    import difflib

    assert len(task.commands) >= 38
    for held in task.held_out:
        for text in task.commands:
            ratio = difflib.SequenceMatcher(None, text.lower(), held.lower()).ratio()
            assert ratio < 0.9, (task.id, text, held)
