"""Seeded faults for testing the verifier: mutated specs, perturbed weights, fine-tuned models.

The ground truth of the seeded-fault benchmark (``bench/faults.py``):

* :func:`mutate_transition` retargets one transition of a DFA (seeded), and keeps only
  mutations that change the label trace of some word (checked by the DFA algebra, with the
  shortest witness), so compiling the mutant (:func:`teamdfa.extract.compile.compile_dfa`)
  gives a model that is *known* to be wrong for the original spec;
* :func:`perturb_weights` adds seeded Gaussian noise to a model's weights (scaled by each
  tensor's RMS), a fault whose effect is not known in advance;
* :func:`fine_tune_on_mutated` trains a distiller on a mutated spec (the distiller's
  :func:`teamdfa.extract.distill.train`, from a fresh initialisation: ``train`` has no warm
  start from given weights), so a trained model learns the wrong transition.

Examples:
    >>> from teamdfa.automata.dfa import DFA
    >>> spec = DFA.from_dict({"find": {"Blue": "carry"}, "carry": {"Switch": "goal"},
    ...                       "goal": {}}, events=["Blue", "Switch"], initial="find")
    >>> m = mutate_transition(spec, seed=0)
    >>> m.dfa != spec, m.witness is not None
    (True, True)
    >>> m.dfa.run_labels(m.witness) != spec.run_labels(m.witness)
    True
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import numpy as np
from teamdfa.automata.dfa import DFA, StateName, Word
from teamdfa.automata.search import find_counterexample

__all__ = ["FaultError", "Mutation", "fine_tune_on_mutated", "mutate_transition", "perturb_weights"]


class FaultError(ValueError):
    """A fault cannot be injected (e.g. no transition of the DFA changes its behaviour)."""


@dataclass(frozen=True)
class Mutation:
    """One retargeted transition.

    Attributes:
        dfa: the mutated DFA (same states, events, labels).
        state, event: the transition changed: ``delta(state, event)``.
        old_target, new_target: its successor before and after.
        witness: the shortest word on which the label traces of the mutant and the original
            differ (``None`` only for an unobservable mutation, which
            :func:`mutate_transition` does not return unless ``require_change=False``).
    """

    dfa: DFA
    state: StateName
    event: str
    old_target: StateName
    new_target: StateName
    witness: Word | None


def mutate_transition(
    dfa: DFA,
    seed: int,
    *,
    events: tuple[str, ...] | None = None,
    require_change: bool = True,
    attempts: int = 200,
) -> Mutation:
    """Retarget one transition of ``dfa``, chosen by ``seed``.

    Args:
        dfa: the original automaton (at least two states).
        seed: selects the transition and its new target (deterministic).
        events: only mutate transitions on these events (default: every event).
        require_change: redraw until the mutant's label traces differ from the original's
            on some word (the DFA algebra decides it), up to ``attempts`` draws.

    Raises:
        FaultError: a one-state DFA, or no observable mutation found.
    """
    if dfa.n_states < 2:
        raise FaultError("a DFA with one state has no transition to retarget")
    columns = [dfa.event_index(e) for e in (events or dfa.events)]
    if not columns:
        raise FaultError("no events to mutate")
    rng = np.random.default_rng(seed)
    original = _labels_only(dfa)
    for _ in range(attempts):
        q = int(rng.integers(dfa.n_states))
        e = columns[int(rng.integers(len(columns)))]
        old = int(dfa.table[q, e])
        new = int(rng.integers(dfa.n_states - 1))
        new += new >= old
        table = dfa.table.copy()
        table[q, e] = new
        mutant = dfa.replace(table=table)
        witness = find_counterexample(_labels_only(mutant), original, by="labels")
        if witness is None and require_change:
            continue
        return Mutation(
            dfa=mutant,
            state=dfa.states[q],
            event=dfa.events[e],
            old_target=dfa.states[old],
            new_target=dfa.states[new],
            witness=witness,
        )
    raise FaultError(f"no observable single-transition mutation found in {attempts} draws")


def perturb_weights(
    model,
    scale: float,
    seed: int,
    *,
    fraction: float = 1.0,
    parameters: tuple[str, ...] | None = None,
):
    """A copy of ``model`` with seeded Gaussian noise on its weights.

    Each selected tensor ``w`` gets ``scale * rms(w) * N(0, 1)`` added on a random
    ``fraction`` of its entries (tensors that are all zero are left alone).

    Args:
        model: a :class:`~teamdfa.extract.model.Distiller` (not modified).
        scale: noise size relative to each tensor's RMS.
        seed: seeds the noise and the entry selection.
        fraction: fraction of the entries perturbed.
        parameters: names (prefixes) of the parameters to perturb, e.g. ``("gru.",)``;
            default: every parameter.
    """
    import torch

    if scale < 0 or not 0 <= fraction <= 1:
        raise FaultError(f"need scale >= 0 and fraction in [0, 1], got {scale}, {fraction}")
    perturbed = copy.deepcopy(model)
    generator = torch.Generator().manual_seed(int(seed))
    with torch.no_grad():
        for name, tensor in perturbed.named_parameters():
            if parameters is not None and not name.startswith(parameters):
                continue
            rms = tensor.pow(2).mean().sqrt()
            if rms == 0:
                continue
            noise = torch.randn(tensor.shape, generator=generator, dtype=tensor.dtype)
            mask = torch.rand(tensor.shape, generator=generator, dtype=tensor.dtype) < fraction
            tensor.add_(scale * rms * noise * mask)
    return perturbed


def fine_tune_on_mutated(
    task,
    mutation: Mutation,
    embedder,
    *,
    train_config: Any = None,
    dataset_config: Any = None,
    model_config: Any = None,
):
    """Train a distiller on the mutated spec of ``task`` (a trained model with a known fault).

    The model is trained from a fresh initialisation (``train`` takes no initial weights);
    with enough steps it learns the mutant, with few it is merely under-trained: either way
    it is wrong for the original spec.

    Args:
        task: a library :class:`~teamdfa.automata.library.Task` (commands and descriptions
            are kept; only the automaton is replaced by ``mutation.dfa``).
        mutation: from :func:`mutate_transition` ``(task.dfa, seed)``.
        embedder: command embedder for the dataset.
        train_config, dataset_config, model_config: the distiller's
            :class:`~teamdfa.extract.distill.TrainConfig`,
            :class:`~teamdfa.extract.dataset.DatasetConfig` and model shape.

    Returns:
        The distiller's :class:`~teamdfa.extract.distill.TrainResult`.
    """
    import dataclasses

    from teamdfa.extract.dataset import DatasetConfig, build_dataset
    from teamdfa.extract.distill import TrainConfig, train

    mutated = dataclasses.replace(task, dfa=mutation.dfa)
    data = build_dataset([mutated], dataset_config or DatasetConfig(), embedder=embedder)
    return train(train_config or TrainConfig(progress=False), data, model_config=model_config)


def _labels_only(d: DFA) -> DFA:
    return d.replace(labels=tuple(str(x) for x in d.labels), accepting=frozenset())
