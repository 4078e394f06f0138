"""Text-level augmentation: synonym variants of training commands, and the dataset's use."""

import dataclasses
import json
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from teamdfa.automata.dfa import DFA
from teamdfa.automata.library import load_library
from teamdfa.extract.dataset import (
    DatasetConfig,
    DatasetError,
    TaskSpec,
    build_dataset,
    task_specs_from_library,
)
from teamdfa.extract.embed import HashingEmbedder
from teamdfa.extract.paraphrase import (
    SynonymError,
    check_groups,
    normalize,
    synonym_sites,
    synonym_variants,
)
from teamdfa.verify.cli import main

GROUPS = (
    ("the switch", "the button", "the trigger"),
    ("carry", "bring"),
    ("goal", "objective", "finish line"),
)
#: Words that are in no group and contain no group phrase.
FILLER = ("go", "to", "red", "flag", "then", "and", "it", "reach", "team,")


@st.composite
def sentences(draw):
    """``(text, slots)``: a sentence of filler words and group phrases; ``slots`` is the
    sequence of ``str`` (filler) and ``int`` (a group) parts it was made of."""
    parts = draw(
        st.lists(
            st.one_of(
                st.sampled_from(FILLER),
                st.tuples(st.integers(0, len(GROUPS) - 1), st.integers(0, 2)),
            ),
            min_size=1,
            max_size=10,
        )
    )
    words, slots = [], []
    for part in parts:
        if isinstance(part, str):
            words.append(part)
            slots.append(part)
        else:
            g, i = part
            phrase = GROUPS[g][i % len(GROUPS[g])]
            words.append(phrase.capitalize() if draw(st.booleans()) else phrase)
            slots.append(g)
    return " ".join(words) + ".", slots


def _pattern(slots) -> re.Pattern:
    """Any sentence with the same filler words and any phrase of each slot's group."""
    pieces = [
        re.escape(s) if isinstance(s, str) else "(" + "|".join(map(re.escape, GROUPS[s])) + ")"
        for s in slots
    ]
    return re.compile(" ".join(pieces) + r"\.", flags=re.IGNORECASE)


@settings(max_examples=200, deadline=None)
@given(sentences(), st.integers(0, 6), st.integers(0, 2**16))
def test_variants_swap_only_group_phrases_within_their_group(sentence, n, seed):
    text, slots = sentence
    out = synonym_variants(text, GROUPS, n, np.random.default_rng(seed))
    again = synonym_variants(text, GROUPS, n, np.random.default_rng(seed))
    assert out == again  # seeded
    assert len(out) <= n
    keys = [normalize(v) for v in out]
    assert len(set(keys)) == len(keys) and normalize(text) not in keys
    pattern = _pattern(slots)
    for variant in out:
        assert pattern.fullmatch(variant), (text, variant)
        assert variant[0].isupper() == text[0].isupper()
    if not any(isinstance(s, int) for s in slots):
        assert out == ()


@settings(max_examples=100, deadline=None)
@given(sentences(), st.integers(0, 2**16))
def test_excluded_sentences_are_never_made(sentence, seed):
    text, _ = sentence
    every = synonym_variants(text, GROUPS, 50, np.random.default_rng(seed))
    banned = {normalize(v) for v in every[::2]}
    out = synonym_variants(text, GROUPS, 50, np.random.default_rng(seed), exclude=banned)
    assert not banned & {normalize(v) for v in out}
    if every:  # what is left of a small variant space is still found
        assert out or len(every) == len(banned)


def test_the_longest_phrase_wins_an_overlap_and_words_match_whole():
    groups = (("bay", "dock"), ("medical bay", "infirmary"), ("go", "move"))
    text = "Go to the medical bay, then the bay; ignore the bayou and the goal."
    assert [(text[a:b], g) for a, b, g in synonym_sites(text, groups)] == [
        ("Go", 2),
        ("medical bay", 1),
        ("bay", 0),
    ]


def test_a_bad_synonym_table_is_a_named_error():
    with pytest.raises(SynonymError, match="'trigger' is in synonym groups 0 and 1"):
        check_groups([["switch", "trigger"], ["press", "Trigger"]])
    with pytest.raises(SynonymError, match="group 0 needs two or more distinct"):
        check_groups([["goal", "Goal."]])
    with pytest.raises(SynonymError, match="group 1 is not a list"):
        check_groups([["a", "b"], "c"])
    with pytest.raises(SynonymError, match="empty or non-text phrase"):
        check_groups([["a", 3]])


def test_every_builtin_library_file_has_a_valid_synonym_table():
    library = load_library()
    for family in ("representation", "multi-room", "retrieve-flag", "search-rescue"):
        tasks = library.family(family)
        assert tasks and all(t.synonyms == tasks[0].synonyms for t in tasks)
        assert len(check_groups(tasks[0].synonyms)) >= 4


FLAG = DFA.from_dict(
    {"find": {"Blue": "carry"}, "carry": {"Switch": "goal"}, "goal": {}},
    events=["Blue", "Switch", "No event"],
    initial="find",
)
SPECS = [
    TaskSpec(
        "carry",
        FLAG,
        commands=("Carry the blue flag to the switch, then the goal.", "Get blue; switch; goal."),
        held_out=("Bring the blue flag to the button, then the goal.",),
        synonyms=(("carry", "bring"), ("the switch", "the button", "the trigger")),
    ),
    TaskSpec("plain", FLAG, commands=("blue, then switch",), held_out=("switch after blue",)),
]
CONFIG = DatasetConfig(sequences_per_task=40, length=8, heldout_per_task=6, seed=2)


def test_the_dataset_adds_variants_as_training_commands_and_keeps_its_walks():
    plain = build_dataset(SPECS, CONFIG, embedder=HashingEmbedder(dim=8))
    more = build_dataset(
        SPECS, dataclasses.replace(CONFIG, paraphrases=5), embedder=HashingEmbedder(dim=8)
    )
    # the walks, their ground truth and the splits draw the same numbers
    for name in ("events", "subtasks", "task", "split"):
        assert np.array_equal(getattr(plain, name), getattr(more, name)), name
    texts = more.command_texts
    carry = [texts[i] for i in np.flatnonzero(more.command_task == 0)]
    assert carry[:2] == list(SPECS[0].commands)  # the canonical command stays first
    assert carry[-1] == SPECS[0].held_out[0] and more.command_heldout[len(carry) - 1]
    variants = carry[2:-1]
    # 5 sentences differ from the first command in the groups; one is held out
    assert sorted(variants) == sorted(
        f"{verb} the blue flag to the {noun}, then the goal."
        for verb in ("Carry", "Bring")
        for noun in ("switch", "button", "trigger")
        if (verb, noun) not in {("Carry", "switch"), ("Bring", "button")}
    )
    assert not more.command_heldout[more.train_commands(0)].any()
    assert len(more.train_commands(0)) == 2 + 4
    assert len(more.train_commands(1)) == 1  # no synonym table, no variants
    assert [t["n_paraphrases"] for t in more.manifest["tasks"]] == [4, 0]
    assert more.manifest["config"]["paraphrases"] == 5
    # walks are paired with the new commands too
    assert set(more.command[more.indices("train")]) == set(more.train_commands())


def test_builtin_variants_never_repeat_a_held_out_or_another_tasks_command():
    tasks = load_library().tasks
    data = build_dataset(
        task_specs_from_library(tasks),
        DatasetConfig(sequences_per_task=4, length=4, heldout_per_task=1, paraphrases=2),
        embedder=HashingEmbedder(dim=8),
    )
    originals = {normalize(c) for t in tasks for c in (*t.commands, *t.held_out)}
    made = [
        normalize(data.command_texts[i])
        for t in range(data.n_tasks)
        for i in data.train_commands(t)[len(tasks[t].commands) :]
    ]
    assert len(made) > 1000  # about two per command
    assert len(set(made)) == len(made) and not set(made) & originals


def test_a_bad_table_or_count_is_a_dataset_error_and_a_cli_exit(tmp_path, capsys):
    bad = dataclasses.replace(SPECS[0], synonyms=(("carry",),))
    with pytest.raises(DatasetError, match="task 'carry': synonym group 0 needs two"):
        build_dataset([bad], dataclasses.replace(CONFIG, paraphrases=1), embedder=HashingEmbedder())
    out = tmp_path / "ds"
    args = ["dataset", "build", "-o", str(out), "--embedder", "hashing", "--no-progress"]
    assert main([*args, "--paraphrases", "-1"]) == 2
    assert "paraphrases must be >= 0, got -1" in capsys.readouterr().err
    assert not out.exists()


def test_the_cli_builds_and_reports_the_variants(tmp_path, capsys):
    args = ["dataset", "build", "-o", str(tmp_path / "ds"), "--embedder", "hashing"]
    small = ["--sequences", "2", "--length", "3", "--heldout", "1", "--no-progress", "--json"]
    assert main([*args, *small, "--paraphrases", "1"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert 500 < summary["paraphrases"] <= summary["commands"] / 2
