"""Procedural tasks: seeded, distinct, minimal, and compiled to the language they describe."""

import itertools
import random

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from teamdfa.automata import SpecError
from teamdfa.automata import procedural as proc
from teamdfa.automata.library import GLOBAL_EVENTS, NO_EVENT, SCENARIO_EVENTS, relevant_events
from teamdfa.automata.minimize import is_minimal
from teamdfa.automata.procedural import ProceduralConfig, generate_tasks, language_key
from teamdfa.automata.search import find_counterexample, shortest_accepted

TASKS = generate_tasks(200, seed=2024)


MAX_STATES = ProceduralConfig().max_states


def check_task(task, max_states=MAX_STATES):
    d = task.dfa
    assert d.events[0] == NO_EVENT
    assert d.initial == 0
    assert d.states == tuple(dict.fromkeys(d.states))
    assert d.n_states <= max_states
    assert is_minimal(d, by="labels")
    assert shortest_accepted(d) is not None
    assert task.relevant_events == relevant_events(d)
    assert NO_EVENT not in task.relevant_events
    if d.events == GLOBAL_EVENTS:
        assert set(task.relevant_events) <= set(SCENARIO_EVENTS[task.scenario])
    assert len(task.commands) == 20 and len(task.held_out) == 6
    assert len(set(task.commands) | set(task.held_out)) == 26
    assert len(task.descriptions) == d.n_states and all(task.descriptions)
    assert task.family == "procedural" and task.id.startswith("procedural/")


def test_every_task_is_well_formed():
    for task in TASKS:
        assert task.dfa.events == GLOBAL_EVENTS
        check_task(task)


def test_tasks_are_distinct_languages_with_unique_commands():
    assert len({task.id for task in TASKS}) == len(TASKS)
    assert len({language_key(task.dfa) for task in TASKS}) == len(TASKS)
    for a, b in itertools.combinations(TASKS[:40], 2):
        word = find_counterexample(a.dfa, b.dfa, by="language")
        assert word is not None and a.dfa.accepts(word) != b.dfa.accepts(word)
    texts = [text for task in TASKS for text in (*task.commands, *task.held_out)]
    assert len(set(texts)) == len(texts)


def test_generator_uses_every_combinator():
    labels = [label for task in TASKS for label in task.dfa.labels]
    assert any(" + " in label for label in labels)  # parallel branches (products)
    assert any(" or " in label for label in labels)  # choices
    assert "Task failed" in labels  # ordering constraints and mutexes
    assert any("Flag lost" in task.relevant_events for task in TASKS)  # disruptions
    assert len({task.dfa.n_states for task in TASKS}) >= 5


def test_seeded_determinism():
    assert generate_tasks(30, seed=5) == generate_tasks(30, seed=5)
    assert generate_tasks(30, seed=5)[:10] == generate_tasks(10, seed=5)
    assert {t.id for t in generate_tasks(30, seed=6)} != {t.id for t in generate_tasks(30, seed=5)}


def test_max_states_and_custom_vocabulary():
    small = generate_tasks(50, seed=1, max_states=5)
    for task in small:
        check_task(task, max_states=5)
    custom = generate_tasks(20, seed=3, events=["a", "b", "c", "d", "e"], disruptions=["oops"])
    for task in custom:
        assert task.dfa.events == (NO_EVENT, "a", "b", "c", "d", "e", "oops")
        assert task.scenario == "none"
        check_task(task)


def test_bad_input_is_named():
    with pytest.raises(SpecError, match="at least 2"):
        generate_tasks(1, seed=0, events=["a"])
    with pytest.raises(SpecError, match="'No event'"):
        generate_tasks(1, seed=0, events=["a", NO_EVENT])
    with pytest.raises(SpecError, match="distinct tasks"):
        generate_tasks(12, seed=0, events=["a", "b"])


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_property_over_seeds(seed):
    tasks = generate_tasks(4, seed=seed)
    assert len({language_key(t.dfa) for t in tasks}) == 4
    for task in tasks:
        check_task(task)


# ------------------------------------------------- compiled DFA vs. a plain interpreter
def interpret(blocks, disruption, word):
    """Accepts ``word``? Walks the block structure directly, with no automata."""
    k, local, failed = 0, None, False
    for event in word:
        if failed or k == len(blocks):
            continue
        if (
            disruption is not None
            and event == disruption[0]
            and disruption[1] <= k <= disruption[2]
        ):
            k, local = disruption[1], None
            continue
        block = blocks[k]
        done = False
        if isinstance(block, proc._Step):
            done = event == block.event
        elif isinstance(block, proc._Choice):
            if local is None:
                for i, option in enumerate(block.options):
                    if event == option[0]:
                        local = (i, 1)
            elif event == block.options[local[0]][local[1]]:
                local = (local[0], local[1] + 1)
            done = local is not None and local[1] == len(block.options[local[0]])
        else:
            positions = list(local or (0, 0))
            first, second = block.chains
            forbidden = {"none": None, "order": second[-1], "mutex": second[0]}[block.constraint]
            if event == forbidden and positions[0] < len(first):
                failed = True
                continue
            for i, chain in enumerate(block.chains):
                if positions[i] < len(chain) and event == chain[positions[i]]:
                    positions[i] += 1
            local = tuple(positions)
            done = positions == [len(first), len(second)]
        if done:
            k, local = k + 1, None
    return k == len(blocks) and not failed


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), data=st.data())
def test_compiled_structure_matches_the_interpreter(seed, data):
    vocabulary, disrupting, alphabet = proc._vocabulary(None, None)
    blocks, disruption = proc._draw_structure(
        random.Random(seed), vocabulary, disrupting, ProceduralConfig()
    )
    dfa = proc._compile(blocks, disruption, alphabet)
    used = {e for b in blocks for e in _events(b)} | ({disruption[0]} if disruption else set())
    events = [*sorted(used), NO_EVENT]
    for _ in range(20):
        word = data.draw(st.lists(st.sampled_from(events), max_size=14))
        assert dfa.accepts(word) == interpret(blocks, disruption, word), (blocks, disruption)
    assert (dfa.table[:, dfa.event_index(NO_EVENT)] == np.arange(dfa.n_states)).all()


def _events(block):
    if isinstance(block, proc._Step):
        return [block.event]
    chains = block.options if isinstance(block, proc._Choice) else block.chains
    return [e for chain in chains for e in chain]
