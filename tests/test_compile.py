"""compile_dfa(s): the compiled GRU's decoded trace equals the DFA's on every word."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from teamdfa.automata.dfa import DFA
from teamdfa.extract.checkpoint import load_model, save_model
from teamdfa.extract.compile import CompileError, compile_dfa, compile_dfas
from teamdfa.extract.dataset import NO_EVENT

torch.set_num_threads(1)
EVENTS = ("a", "b", "c", "d", NO_EVENT)


@st.composite
def dfas(draw, max_states=6):
    n_states = draw(st.integers(1, max_states))
    events = draw(st.lists(st.sampled_from(EVENTS[:4]), min_size=1, max_size=4, unique=True))
    table = draw(
        st.lists(
            st.lists(st.integers(0, n_states - 1), min_size=len(events), max_size=len(events)),
            min_size=n_states,
            max_size=n_states,
        )
    )
    labels = draw(st.lists(st.sampled_from("pqrs"), min_size=n_states, max_size=n_states))
    return DFA.from_table(table, events, initial=draw(st.integers(0, n_states - 1)), labels=labels)


def _reference(dfa: DFA, word, keep) -> list[str]:
    q, out = dfa.initial, []
    for event, kept in zip(word, keep, strict=True):
        if kept and event in dfa.events:
            q = int(dfa.table[q, dfa.event_index(event)])
        out.append(str(dfa.labels[q]))
    return out


def _decode(model, words, keep, command) -> list[list[str]]:
    dtype = model.decoder.weight.dtype
    index = torch.tensor([[model.config.events.index(e) for e in w] for w in words])
    inputs = model.one_hot(index) * torch.as_tensor(keep).unsqueeze(-1).to(dtype)
    command = torch.as_tensor(command, dtype=dtype).expand(len(words), -1)
    logits, _ = model(inputs, command)
    return [[model.config.subtasks[c] for c in row] for row in logits.argmax(-1).tolist()]


@settings(max_examples=30, deadline=None)
@given(
    st.lists(dfas(), min_size=1, max_size=3),
    st.integers(0, 2**32 - 1),
    st.sampled_from([torch.float64, torch.float32]),
)
def test_compiled_trace_equals_dfa_trace(machines, seed, dtype):
    rng = np.random.default_rng(seed)
    embeddings = rng.standard_normal((len(machines), 12))
    embeddings /= np.linalg.norm(embeddings, axis=1, keepdims=True)  # like sentence embeddings
    model = compile_dfas(machines, embeddings, events=EVENTS, embed_dim=12, dtype=dtype)
    words = [[EVENTS[k] for k in rng.integers(0, len(EVENTS), 200)] for _ in range(3)]
    keep = rng.random((3, 200)) >= 0.2  # dropped events: all-zero input, no transition
    keep[:, 0] = True
    for i, dfa in enumerate(machines):
        decoded = _decode(model, words, keep, embeddings[i])
        for word, kept, got in zip(words, keep, decoded, strict=True):
            assert got == _reference(dfa, word, kept)


def test_single_dfa_ignores_the_command_and_matches_run_labels():
    dfa = DFA.from_dict(
        {"find": {"Blue": "carry"}, "carry": {"Switch": "goal", "Lost": "find"}, "goal": {}},
        events=["Blue", "Switch", "Lost"],
        initial="find",
    )
    for dtype in (torch.float32, torch.float64):
        model = compile_dfa(dfa, embed_dim=5, dtype=dtype)
        rng = np.random.default_rng(0)
        word = [NO_EVENT] + [dfa.events[k] for k in rng.integers(0, 3, 2000)]
        got = _decode(model, [word], np.ones((1, len(word)), bool), rng.standard_normal(5))[0]
        assert tuple(got) == tuple(str(x) for x in dfa.run_labels(word[1:]))
        # saturated, one-hot-like hidden states: exactly +-1
        inputs = model.one_hot(torch.tensor([[model.config.events.index(e) for e in word]]))
        _, hidden = model(inputs, torch.zeros(1, 5, dtype=dtype))
        assert set(hidden.unique().tolist()) == {-1.0, 1.0}
        assert ((hidden == 1).sum(-1) == 1).all()


def test_compiled_model_survives_a_checkpoint(tmp_path):
    dfa = DFA.from_table([[1, 0], [1, 1]], ["a", "b"], labels=["x", "y"])
    model = compile_dfa(dfa, embed_dim=3)
    save_model(model, tmp_path)
    again = load_model(tmp_path)
    assert again.config == model.config
    assert torch.equal(again.gru.weight_hh_l0, model.gru.weight_hh_l0)
    assert again.decoder.weight.dtype == torch.float64


def test_compile_errors():
    dfa = DFA.from_table([[0]], ["a"])
    with pytest.raises(CompileError, match="at least one DFA"):
        compile_dfas([], None)
    with pytest.raises(CompileError, match="one command embedding each"):
        compile_dfas([dfa, dfa], None)
    with pytest.raises(CompileError, match="cannot be told apart"):
        compile_dfas([dfa, dfa], np.ones((2, 4)))
    with pytest.raises(CompileError, match="shape"):
        compile_dfas([dfa, dfa], np.eye(3))
    with pytest.raises(CompileError, match="not in the input alphabet"):
        compile_dfa(dfa, events=["b"])
