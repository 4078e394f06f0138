"""Compile DFAs exactly into distiller (GRU) weights, so the true automaton is known.

A threshold-network construction with saturated gates (in the spirit of Omlin & Giles 1996,
"Constructing deterministic finite-state automata in recurrent neural networks", adapted
to PyTorch's GRU cell):

* one hidden unit per triple ``(i, j, e)`` such that event ``e`` leads into state ``j`` of
  DFA ``i`` from some state; the unit is ``+1`` iff the last event was ``e`` and the DFA is
  now in ``j``, else ``-1``; the state before step 0, ``x_init``, is all ``-1``
  (a virtual state that moves like the initial one);
* the candidate of unit ``(i, j, e)`` is an AND of three linear facts, thresholded by a
  saturated ``tanh``: the input is ``e``, the previous state lies in the pre-image
  ``{q : delta_i(q, e) = j}`` (a sum of the units of those states), and the command
  selects DFA ``i``;
* the reset gate is always open; the update gate closes (replace the state) when an event
  is present and opens (keep it) on an all-zero input, so a dropped event changes nothing;
* the command MLP maps each DFA's command embedding to the one-hot of that DFA (a ReLU of
  a shifted projection on the embedding, exact on the given embeddings);
* the decoder sums the units of each sub-task class.

All weights are integers times a scale, and hidden values are exactly ``+-1``, so the
decoded trace equals the DFA's on every word of one-hot (or dropped, all-zero) inputs, in
float64 and in float32. Multi-hot inputs (two events at once) are outside the construction.

Examples:
    >>> import torch
    >>> from teamdfa.automata.dfa import DFA
    >>> dfa = DFA.from_dict({"find": {"Blue": "carry"}, "carry": {"Switch": "goal",
    ...                      "Lost": "find"}, "goal": {}},
    ...                     events=["Blue", "Switch", "Lost", "No event"], initial="find")
    >>> model = compile_dfa(dfa)
    >>> word = ["No event", "Blue", "Lost", "Blue", "Switch", "Blue"]
    >>> events = model.one_hot(torch.tensor([[model.config.events.index(e) for e in word]]))
    >>> logits, _ = model(events, torch.zeros(1, model.config.embed_dim, dtype=torch.float64))
    >>> [model.config.subtasks[c] for c in logits.argmax(-1)[0].tolist()]
    ['find', 'carry', 'find', 'carry', 'goal', 'goal']
    >>> dfa.run_labels(word[1:])
    ('find', 'carry', 'find', 'carry', 'goal', 'goal')
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from teamdfa.automata.dfa import DFA

from .dataset import NO_EVENT, global_alphabet
from .model import Distiller, DistillerConfig

__all__ = ["CompileError", "compile_dfa", "compile_dfas"]


class CompileError(ValueError):
    """The DFAs / command embeddings cannot be compiled (message names the problem)."""


def compile_dfa(
    dfa: DFA,
    *,
    events: Sequence[str] | None = None,
    embed_dim: int = 384,
    scale: float = 20.0,
    gate_scale: float = 50.0,
    dtype: torch.dtype = torch.float64,
) -> Distiller:
    """One DFA as a distiller whose decoded sub-task trace equals ``dfa.run_labels``.

    The command embedding is ignored (every command selects the one DFA). ``events`` is
    the input alphabet (default: the DFA's, plus ``"No event"``); events the DFA does
    not know self-loop. Sub-task classes are ``str(label)``.
    """
    return compile_dfas(
        [dfa],
        None,
        events=events,
        embed_dim=embed_dim,
        scale=scale,
        gate_scale=gate_scale,
        dtype=dtype,
    )


def compile_dfas(
    dfas: Sequence[DFA],
    command_embeddings: np.ndarray | None,
    *,
    events: Sequence[str] | None = None,
    subtasks: Sequence[str] | None = None,
    embed_dim: int = 384,
    scale: float = 20.0,
    gate_scale: float = 50.0,
    dtype: torch.dtype = torch.float64,
) -> Distiller:
    """Several DFAs in one model, DFA ``i`` selected by ``command_embeddings[i]``.

    Args:
        dfas: the automata.
        command_embeddings: ``(len(dfas), embed_dim)``; row ``i`` selects DFA ``i``
            (exactly, for these vectors). May be None for a single DFA.
        events: input alphabet (default: union of the DFAs' alphabets + ``"No event"``).
        subtasks: class names (default: ``str`` of every label, in order of appearance).
        scale: magnitude of the candidate pre-activations (tanh saturation), an integer.
        gate_scale: magnitude of the gate pre-activations (sigmoid saturation).
        dtype: parameter dtype of the returned model.

    Raises:
        CompileError: no DFA, an embedding matrix of the wrong shape, two embeddings
            that cannot be told apart, or an event/sub-task missing from the vocabulary.
    """
    if not dfas:
        raise CompileError("compile_dfas needs at least one DFA")
    n_dfas = len(dfas)
    events = tuple(events) if events is not None else global_alphabet(dfas)
    if NO_EVENT not in events:
        events = (*events, NO_EVENT)
    position = {e: k for k, e in enumerate(events)}
    for dfa in dfas:
        unknown = [e for e in dfa.events if e not in position]
        if unknown:
            raise CompileError(f"events {unknown} of a DFA are not in the input alphabet")
    names: dict[str, None] = dict.fromkeys(subtasks) if subtasks is not None else {}
    if subtasks is None:
        for dfa in dfas:
            names.update(dict.fromkeys(str(label) for label in dfa.labels))
    class_of = {name: c for c, name in enumerate(names)}
    for dfa in dfas:
        missing = [str(lab) for lab in dfa.labels if str(lab) not in class_of]
        if missing:
            raise CompileError(f"sub-tasks {missing} are not in the given class names")

    # Units (i, j, e): event e leads into state j of DFA i from some state.
    units: list[tuple[int, int, int]] = []
    pre_images: list[np.ndarray] = []  # for each unit, bool mask of source states
    for i, dfa in enumerate(dfas):
        table = _aligned_table(dfa, events, position)
        for e in range(len(events)):
            for j in np.unique(table[:, e]):
                units.append((i, int(j), e))
                pre_images.append(table[:, e] == j)
    hidden = len(units)
    unit_ids = np.arange(hidden)
    dfa_of_unit = np.array([u[0] for u in units])
    state_of_unit = np.array([u[1] for u in units])

    embed_dim, command_layer = _command_layer(command_embeddings, n_dfas, embed_dim)
    config = DistillerConfig(
        events=events,
        subtasks=tuple(names),
        embed_dim=embed_dim,
        hidden=hidden,
        command_hidden=(n_dfas,),
        command_dim=n_dfas,
        command_encoder="mlp",
        learn_initial_state=False,
    )
    n_in = len(events) + n_dfas
    w_ih = np.zeros((3 * hidden, n_in))
    w_hh = np.zeros((3 * hidden, hidden))
    b_ih = np.zeros(3 * hidden)
    # Reset gate (rows 0:H) always open; update gate (rows H:2H) closed when an event is
    # present, open (keep the state) on an all-zero input.
    b_ih[:hidden] = gate_scale
    w_ih[hidden : 2 * hidden, : len(events)] = -2 * gate_scale
    b_ih[hidden : 2 * hidden] = gate_scale
    # Candidate (rows 2H:3H): L * (2 x_e + 2 [prev in pre-image] + 2 d_i - 5), where
    # [prev in pre-image] = sum_S a + c (1 - sum_U a), a = (h + 1) / 2, S the units of the
    # pre-image states, U all units of DFA i, c = [initial state in the pre-image].
    for u, (i, _j, e) in enumerate(units):
        row = 2 * hidden + u
        dfa = dfas[i]
        own = dfa_of_unit == i
        in_pre = own & pre_images[u][state_of_unit.clip(max=dfa.n_states - 1)]
        c = 1.0 if pre_images[u][dfa.initial] else 0.0
        w_ih[row, e] = 2 * scale
        w_ih[row, len(events) + i] = 2 * scale
        w_hh[row] = scale * (in_pre.astype(float) - c * own.astype(float))
        b_ih[row] = scale * (in_pre.sum() + c * (2 - own.sum()) - 5)
    decoder_w = np.zeros((len(names), hidden))
    unit_class = np.array([class_of[str(dfas[i].labels[j])] for i, j, _ in units])
    decoder_w[unit_class, unit_ids] = scale
    decoder_b = scale * np.bincount(unit_class, minlength=len(names)).astype(float)

    model = Distiller(config).to(dtype)
    with torch.no_grad():
        first, second = model.command_mlp[0], model.command_mlp[2]
        first.weight.copy_(torch.as_tensor(command_layer[0]))
        first.bias.copy_(torch.as_tensor(command_layer[1]))
        second.weight.copy_(torch.eye(n_dfas))
        second.bias.zero_()
        model.gru.weight_ih_l0.copy_(torch.as_tensor(w_ih))
        model.gru.weight_hh_l0.copy_(torch.as_tensor(w_hh))
        model.gru.bias_ih_l0.copy_(torch.as_tensor(b_ih))
        model.gru.bias_hh_l0.zero_()
        model.decoder.weight.copy_(torch.as_tensor(decoder_w))
        model.decoder.bias.copy_(torch.as_tensor(decoder_b))
        model.initial_state.fill_(-1.0)
    return model.eval()


def _aligned_table(dfa: DFA, events: Sequence[str], position: dict[str, int]) -> np.ndarray:
    """``(n_states, len(events))`` successors; events the DFA lacks self-loop."""
    table = np.repeat(np.arange(dfa.n_states)[:, None], len(events), axis=1)
    for k, event in enumerate(dfa.events):
        table[:, position[event]] = dfa.table[:, k]
    return table


def _command_layer(embeddings, n_dfas: int, embed_dim: int):
    """Weights of the first command layer: ReLU(k_i (E . E_i / |E_i|^2 - tau_i)) is 1 at
    ``E = E_i`` and 0 at every other given embedding."""
    if embeddings is None:
        if n_dfas != 1:
            raise CompileError("several DFAs need one command embedding each")
        return embed_dim, (np.zeros((1, embed_dim)), np.ones(1))
    embeddings = np.asarray(embeddings, dtype=np.float64)
    if embeddings.ndim != 2 or embeddings.shape[0] != n_dfas:
        raise CompileError(
            f"command_embeddings has shape {embeddings.shape}, expected ({n_dfas}, embed_dim)"
        )
    norms = (embeddings**2).sum(1)
    if (norms == 0).any():
        raise CompileError(f"command embedding {int(np.argmin(norms))} is zero")
    directions = embeddings / norms[:, None]
    ratios = directions @ embeddings.T  # ratios[i, i'] = E_i . E_i' / |E_i|^2, diagonal 1
    np.fill_diagonal(ratios, -np.inf)
    worst = ratios.max(1) if n_dfas > 1 else np.array([0.0])
    if (worst >= 1 - 1e-6).any():
        i = int(np.argmax(worst))
        j = int(np.argmax(ratios[i]))
        raise CompileError(f"command embeddings {i} and {j} cannot be told apart")
    threshold = (np.maximum(worst, 0.0) + 1) / 2
    gain = 1 / (1 - threshold)
    return embeddings.shape[1], (gain[:, None] * directions, -gain * threshold)
