"""Dataset D: ground truth, splits, determinism, the safetensors + manifest round trip."""

import dataclasses
import json
import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from teamdfa.automata.dfa import DFA
from teamdfa.extract.dataset import (
    NO_EVENT,
    DatasetConfig,
    DatasetError,
    TaskSpec,
    _token_embeddings,
    build_dataset,
    build_walk_tables,
    load_dataset,
    random_walks,
    save_dataset,
)
from teamdfa.extract.embed import HashingEmbedder

FLAG = DFA.from_dict(
    {"find": {"Blue": "carry"}, "carry": {"Switch": "goal", "Lost": "find"}, "goal": {}},
    events=["Blue", "Switch", "Lost", "No event"],
    initial="find",
    accepting=["goal"],
)
DEFEND = DFA.from_dict(
    {"wide": {"Enemy": "tight"}, "tight": {"Clear": "wide"}},
    events=["Enemy", "Clear"],
    initial="wide",
)
TASKS = [
    TaskSpec(
        "flag",
        FLAG,
        {"find": "Find the blue flag", "carry": "Carry it to the switch", "goal": "Done"},
        commands=("find the blue flag then the switch", "get blue, then press the switch"),
        held_out=("blue flag first, switch after",),
    ),
    TaskSpec(
        "defend",
        DEFEND,
        {"wide": "Wide formation", "tight": "Tight formation"},
        commands=("defend, tighten when enemies come", "hold position and adapt"),
        held_out=("guard the spot",),
    ),
]
CONFIG = DatasetConfig(sequences_per_task=50, length=12, heldout_per_task=10, seed=3)


@pytest.fixture(scope="module")
def data():
    return build_dataset(TASKS, CONFIG, embedder=HashingEmbedder(dim=16))


def _reference_labels(spec: TaskSpec, events: list[str]) -> list[str]:
    """The sub-task sentences along the DFA's own run (unknown events self-loop)."""
    dfa, q, out = spec.dfa, spec.dfa.initial, []
    texts = spec.subtask_texts()
    for event in events:
        if event in dfa.events:
            q = int(dfa.table[q, dfa.event_index(event)])
        out.append(texts[q])
    return out


def test_ground_truth_matches_the_dfas(data):
    assert data.event_names.count(NO_EVENT) == 1
    assert (data.events[:, 0] == data.no_event).all()
    for row in range(len(data.events)):
        spec = TASKS[data.task[row]]
        words = [data.event_names[e] for e in data.events[row]]
        expected = _reference_labels(spec, words)
        assert [data.subtask_names[c] for c in data.subtasks[row]] == expected
        assert data.command_task[data.command[row]] == data.task[row]


def test_splits_and_commands(data):
    counts = data.split_counts()
    assert counts == {"train": 70, "val": 10, "test": 20, "heldout": 20}
    held = data.indices("heldout")
    assert data.command_heldout[data.command[held]].all()
    assert not data.command_heldout[data.command[data.indices("train")]].any()
    # every training command is used
    assert set(data.command[data.indices("train")]) == set(np.flatnonzero(~data.command_heldout))
    # irrelevant events appear in the walks of each task
    flag_rows = data.task == 0
    assert np.isin(data.events[flag_rows], [data.event_names.index("Enemy")]).any()
    assert data.subtask_embedding_sequence(0).shape == (12, 16)


def test_deterministic_and_seeded():
    a = build_dataset(TASKS, CONFIG, embedder=HashingEmbedder(dim=16))
    b = build_dataset(TASKS, CONFIG, embedder=HashingEmbedder(dim=16))
    c = build_dataset(
        TASKS, DatasetConfig(**{**CONFIG.__dict__, "seed": 4}), embedder=HashingEmbedder(dim=16)
    )
    for name in ("events", "subtasks", "command", "split", "command_embeddings"):
        assert np.array_equal(getattr(a, name), getattr(b, name))
    assert not np.array_equal(a.events, c.events)


def test_round_trip(tmp_path, data):
    save_dataset(data, tmp_path)
    again = load_dataset(tmp_path)
    for name in (
        "events",
        "subtasks",
        "task",
        "command",
        "split",
        "command_embeddings",
        "command_task",
        "command_heldout",
        "subtask_embeddings",
    ):
        assert np.array_equal(getattr(again, name), getattr(data, name)), name
    assert np.array_equal(again.walk.table, data.walk.table)
    assert again.event_names == data.event_names and again.task_ids == data.task_ids
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert [t["id"] for t in manifest["tasks"]] == ["flag", "defend"]
    assert all(len(t["spec_hash"]) == 64 for t in manifest["tasks"])
    assert manifest["config"]["seed"] == 3
    assert manifest["tasks"][0]["events"] == list(FLAG.events)


def test_token_embeddings_round_trip(tmp_path):
    cfg = DatasetConfig(sequences_per_task=5, length=4, heldout_per_task=2, token_embeddings=True)
    data = build_dataset(TASKS, cfg, embedder=HashingEmbedder(dim=8))
    longest = max(len(c.split()) for spec in TASKS for c in spec.commands)
    assert data.command_tokens.shape == (6, longest, 8)  # padded to the longest, none cut
    assert data.command_token_mask[0].sum() == len("find the blue flag then the switch".split())
    save_dataset(data, tmp_path)
    assert np.array_equal(load_dataset(tmp_path).command_tokens, data.command_tokens)
    wide = build_dataset(
        TASKS, dataclasses.replace(cfg, max_tokens=longest + 3), embedder=HashingEmbedder(dim=8)
    )
    assert wide.command_tokens.shape == (6, longest + 3, 8)
    assert np.array_equal(wide.command_tokens[:, :longest], data.command_tokens)
    with pytest.raises(DatasetError, match=f"more than max_tokens = {longest - 1} tokens"):
        build_dataset(
            TASKS, dataclasses.replace(cfg, max_tokens=longest - 1), embedder=HashingEmbedder(8)
        )


def test_token_embeddings_from_arrays_or_padded_batches_agree():
    """An embedder may return one array per command or a padded TokenEmbeddings batch
    (used as is, no copy): the stored tokens are the same."""

    class ListTokens(HashingEmbedder):
        def embed_tokens(self, texts):
            return super().embed_tokens(texts).unpadded()

    cfg = DatasetConfig(sequences_per_task=5, length=4, heldout_per_task=2, token_embeddings=True)
    padded = build_dataset(TASKS, cfg, embedder=HashingEmbedder(dim=8))
    listed = build_dataset(TASKS, cfg, embedder=ListTokens(dim=8))
    assert np.array_equal(padded.command_tokens, listed.command_tokens)
    assert np.array_equal(padded.command_token_mask, listed.command_token_mask)
    # asked a few texts at a time (1,024 by default), the table is the same
    texts = list(padded.command_texts)
    for embedder in (HashingEmbedder(dim=8), ListTokens(dim=8)):
        tokens, mask = _token_embeddings(embedder, texts, None, chunk=2)
        assert np.array_equal(tokens, padded.command_tokens)
        assert np.array_equal(mask, padded.command_token_mask)

    class Scattered(HashingEmbedder):
        def embed_tokens(self, texts):
            result = super().embed_tokens(texts)
            return dataclasses.replace(result, mask=result.mask[:, ::-1].copy())

    with pytest.raises(DatasetError, match="real tokens first"):
        build_dataset(TASKS, cfg, embedder=Scattered(dim=8))


def test_a_loaded_dataset_pickles_as_a_reference_to_its_folder(tmp_path, data):
    save_dataset(data, tmp_path)
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]  # atomic writes
    loaded = load_dataset(tmp_path)
    blob = pickle.dumps(loaded)
    assert len(blob) < 1000  # the folder and hash, not the arrays
    again = pickle.loads(blob)
    assert np.array_equal(again.events, loaded.events) and again.source == loaded.source
    # a dataset derived in memory carries its arrays
    derived = dataclasses.replace(loaded, events=loaded.events[:3])
    assert derived.source is None
    assert np.array_equal(pickle.loads(pickle.dumps(derived)).events, loaded.events[:3])
    # a folder rewritten with other data since it was read is not silently swapped in
    save_dataset(build_dataset(TASKS, dataclasses.replace(CONFIG, seed=4),
                               embedder=HashingEmbedder(dim=16)), tmp_path)  # fmt: skip
    with pytest.raises(DatasetError, match="changed on disk"):
        pickle.loads(blob)


def test_corruption_and_bad_input(tmp_path, data):
    save_dataset(data, tmp_path)
    blob = bytearray((tmp_path / "dataset.safetensors").read_bytes())
    blob[-3] ^= 0xFF
    (tmp_path / "dataset.safetensors").write_bytes(bytes(blob))
    with pytest.raises(DatasetError, match=r"dataset\.safetensors.*sha256"):
        load_dataset(tmp_path)
    (tmp_path / "manifest.json").unlink()
    with pytest.raises(DatasetError, match=r"manifest\.json: missing"):
        load_dataset(tmp_path)
    with pytest.raises(DatasetError, match="no training commands"):
        build_dataset([TaskSpec("x", FLAG)], CONFIG, embedder=HashingEmbedder(dim=4))
    with pytest.raises(DatasetError, match="duplicate task id"):
        build_dataset([TASKS[0], TASKS[0]], CONFIG, embedder=HashingEmbedder(dim=4))


@st.composite
def dfas(draw):
    n_states = draw(st.integers(1, 5))
    n_events = draw(st.integers(1, 4))
    table = draw(
        st.lists(
            st.lists(st.integers(0, n_states - 1), min_size=n_events, max_size=n_events),
            min_size=n_states,
            max_size=n_states,
        )
    )
    return DFA.from_table(
        table, [f"e{k}" for k in range(n_events)], initial=draw(st.integers(0, n_states - 1))
    )


@settings(max_examples=40, deadline=None)
@given(st.lists(dfas(), min_size=1, max_size=3), st.integers(0, 2**16))
def test_walk_tables_follow_each_dfa(machines, seed):
    events = ("e0", "e1", "e2", "e3", "x", NO_EVENT)
    walk = build_walk_tables(machines, events, [list(range(d.n_states)) for d in machines])
    rng = np.random.default_rng(seed)
    for t, dfa in enumerate(machines):
        words = random_walks(walk, t, 4, 15, no_event=events.index(NO_EVENT), rng=rng)
        states, _ = walk.run(np.full(4, t), words)
        for word, trace in zip(words, states, strict=True):
            names = [events[e] for e in word]
            kept = [e for e in names if e in dfa.events]
            # the DFA's run over its own events, padded with self-loops for the others
            full, q = [], dfa.initial
            for e in names:
                if e in dfa.events:
                    q = int(dfa.table[q, dfa.event_index(e)])
                full.append(q)
            assert list(trace) == full
            assert dfa.run(kept)[-1] == trace[-1]


def _many_commands(n: int) -> list[TaskSpec]:
    """The two test tasks with ``n`` training commands each."""
    return [
        dataclasses.replace(spec, commands=tuple(f"{spec.commands[0]} ({i})" for i in range(n)))
        for spec in TASKS
    ]


@settings(max_examples=25, deadline=None)
@given(
    k=st.integers(1, 3),
    extra=st.integers(0, 3),
    seed=st.integers(0, 2**16),
)
def test_validation_paraphrases_are_apart_from_training(k, extra, seed):
    """The val split is paired with each task's validation paraphrases only, training rows
    and every training-command table never with them; the walks, their ground truth and
    the splits are the ones the dataset has without them."""
    specs = _many_commands(k + 2 + extra)
    config = dataclasses.replace(CONFIG, seed=seed)
    plain = build_dataset(specs, config, embedder=HashingEmbedder(dim=8))
    apart = build_dataset(
        specs, dataclasses.replace(config, val_paraphrases=k), embedder=HashingEmbedder(dim=8)
    )
    for name in ("events", "subtasks", "task", "split"):
        assert np.array_equal(getattr(plain, name), getattr(apart, name)), name
    assert plain.command_val is None and apart.command_val.sum() == k * len(specs)
    for t, spec in enumerate(specs):
        train, val = apart.train_commands(t), apart.val_commands(t)
        assert len(val) == k and not set(train) & set(val)
        assert apart.command_texts[train[0]] == spec.commands[0]  # the canonical one stays
        texts = {apart.command_texts[i] for i in (*train, *val)}
        assert texts == set(spec.commands)
        rows = apart.task == t
        val_rows = rows & (apart.split == 1)
        assert set(apart.command[val_rows]) <= set(val)
        assert set(apart.command[rows & np.isin(apart.split, (0, 2))]) == set(train)
    assert not apart.command_heldout[apart.val_commands()].any()


def test_validation_paraphrases_round_trip_and_are_checked(tmp_path):
    specs = _many_commands(4)
    data = build_dataset(
        specs, dataclasses.replace(CONFIG, val_paraphrases=2), embedder=HashingEmbedder(dim=8)
    )
    save_dataset(data, tmp_path / "apart")
    again = load_dataset(tmp_path / "apart")
    assert np.array_equal(again.command_val, data.command_val)
    assert [t["n_val_paraphrases"] for t in again.manifest["tasks"]] == [2, 2]
    assert [t["n_commands"] for t in again.manifest["tasks"]] == [2, 2]
    plain = build_dataset(specs, CONFIG, embedder=HashingEmbedder(dim=8))
    save_dataset(plain, tmp_path / "plain")
    assert load_dataset(tmp_path / "plain").command_val is None
    with pytest.raises(DatasetError, match="task 'flag' has 4 commands: val_paraphrases=3"):
        build_dataset(
            specs, dataclasses.replace(CONFIG, val_paraphrases=3), embedder=HashingEmbedder(dim=8)
        )
    with pytest.raises(DatasetError, match="val_paraphrases must be an int >= 0"):
        build_dataset(
            specs, dataclasses.replace(CONFIG, val_paraphrases=-1), embedder=HashingEmbedder(dim=8)
        )
