"""Training the distiller on dataset D (paper, Sec. IV-B): supervised sub-task prediction.

:func:`train` reads top to bottom: seeding, model and optimizer (or resume), fixed
validation batches, then the loop (learning-rate schedule, minibatch from D's train split
plus fresh longer random walks, cross-entropy over every step, AdamW step, periodic
validation with early stopping, atomic checkpoints), then the final save.

Beyond the paper, three things make the last fraction of a percent reliable
(measured in a prototype, see the report):

* a warmup + cosine learning-rate schedule (constant rates left an unstable 0.5%);
* a length curriculum: part of every batch is freshly generated walks whose length grows
  from ``K`` to ``max_length`` (trained on ``K`` only, GRUs drift after ~100 steps);
* command augmentation: mixing two training paraphrases of the same task, plus a little
  noise, so unseen paraphrases land inside the task's region of embedding space.

Early stopping is judged on the ``val`` split *and* on fixed long validation walks; the
``test`` split is never looked at during training.

For exactness under the verifier (``teamdfa verify``), two options bring its words into
training: ``TrainConfig.anywhere_relevant_fraction`` draws part of the fresh and mined walks
as its statistical check does (events that move the task from *any* state, so they recur
where they self-loop), and ``TrainConfig.hard_words`` seeds every minibatch with the
counterexamples a verify run found (:func:`load_hard_words` reads its JSON report): a
verify -> fine-tune -> verify loop.

For certification (:mod:`teamdfa.verify.certify` needs hidden states that sit near
contracting attractors), ``TrainConfig.saturation_weight`` adds a penalty
``mean(1 - x_k^2) + mean(1 - n_k^2)`` on the visited hidden states and the GRU candidates,
ramped in after the automata are learned (cf. the saturation / quantization constraints
used to extract automata from trained RNNs). ``TrainResult`` reports wall and CPU seconds.

The shipped models (``extract/pretrained/distiller`` and the quantized
``extract/pretrained/distiller-ternary``, made by ``teamdfa distill``) are read by
:func:`load_pretrained`, its folder by :func:`pretrained_path`, and the stored
embeddings of each task's canonical command by :func:`pretrained_commands`.

Examples:
    >>> import tempfile
    >>> from teamdfa.automata.dfa import DFA
    >>> from teamdfa.extract.dataset import DatasetConfig, TaskSpec, build_dataset, _ToyEmbedder
    >>> dfa = DFA.from_dict({"find": {"Blue": "goal"}, "goal": {}},
    ...                     events=["Blue", "No event"], initial="find")
    >>> data = build_dataset([TaskSpec("t0", dfa, commands=("find blue",))],
    ...                      DatasetConfig(sequences_per_task=40, length=6,
    ...                                    heldout_per_task=0), embedder=_ToyEmbedder())
    >>> cfg = TrainConfig(steps=200, batch_size=16, fresh_batch_size=4, max_length=12, lr=1e-2,
    ...                   eval_every=20, val_long_factor=2, progress=False, threads=1)
    >>> result = train(cfg, data, model_config=model_config_for(data, hidden=8,
    ...                command_hidden=(8,), command_dim=4))
    >>> result.val_sequence_accuracy
    1.0
"""

from __future__ import annotations

import dataclasses
import math
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np
import torch
from torch import nn

from .checkpoint import (
    CheckpointError,
    load_model,
    load_training_state,
    read_checkpoint_json,
    save_model,
    save_training_state,
)
from .dataset import Dataset, DatasetError, random_walks
from .distill_eval import predict, rows_per_pass
from .model import Distiller, DistillerConfig
from .peers import Peers, run_peers
from .runtime import torch_threads

__all__ = [
    "HardWords",
    "PretrainedCommand",
    "TrainConfig",
    "TrainConfigError",
    "TrainResult",
    "load_hard_words",
    "load_pretrained",
    "model_config_for",
    "package_pretrained",
    "pretrained_commands",
    "pretrained_path",
    "supervised_contrast",
    "train",
]

#: File of a pretrained folder holding each task's canonical command (embedding + tokens).
COMMANDS_FILE = "commands.safetensors"
#: File of a pretrained folder recording how it was made.
ORIGIN_FILE = "ORIGIN.json"


class TrainConfigError(ValueError):
    """An invalid :class:`TrainConfig` value (the message names the field)."""


@dataclass(frozen=True)
class TrainConfig:
    """Settings of :func:`train` (saved in ``config.json`` beside the weights).

    The defaults are the from-scratch recipe measured on the built-in library (27 tasks,
    hidden 96, ``"tokens"`` encoder, one thread, two runs side by side, 2026-12-24): 300
    command pre-training steps, then up to 3,000 steps (early stop at 2,800 / 2,000), 351 /
    258 CPU-s, train 1.000, test 0.9996 / 0.9989, held-out paraphrases 0.990 / 1.000, 10x
    length 1.000 / 1.000, 100x 0.994 / 0.981 sequence accuracy (seeds 0 / 1); without the
    pre-training (2026-12-23) all 3,000 steps, 367 / 368 CPU-s, test 0.9996 / 1.000,
    held-out 0.986 / 0.993, 10x 1.000 / 0.996, 100x 0.996 / 0.996. The defaults before
    those (4,000 steps of 128 + 64 walks up to length 100 at lr 3e-3, no mining) reached
    test 0.961 and held-out 0.867 in the same CPU time.
    """

    seed: int = 0
    """Seeds the model initialisation, the batches and the augmentation."""
    steps: int = 3000
    """Maximum number of optimizer steps (the schedule spans them)."""
    batch_size: int = 64
    """Sequences per minibatch drawn from D's train split."""
    fresh_batch_size: int = 32
    """Extra freshly generated walks per minibatch (curriculum lengths); 0 disables."""
    max_length: int = 60
    """Longest fresh walk at the end of the curriculum."""
    curriculum_fraction: float = 0.01
    """Fraction of ``steps`` over which the fresh-walk length grows from K to max_length."""
    lr: float = 8e-3
    """Peak learning rate (AdamW)."""
    final_lr_fraction: float = 0.02
    """The cosine schedule ends at ``lr * final_lr_fraction``."""
    warmup_fraction: float = 0.02
    """Linear warmup, as a fraction of ``steps``."""
    weight_decay: float = 1e-4
    """AdamW decoupled weight decay."""
    grad_clip: float = 1.0
    """Gradient-norm clipping (0 disables)."""
    event_drop_prob: float = 0.05
    """Augmentation on fresh walks: each event bit is dropped (input all-zero, no
    transition) with this probability."""
    command_mix_prob: float = 0.5
    """Probability that a sequence's command embedding is mixed with another training
    paraphrase of the same task (uniform weight in [0, 1])."""
    command_noise: float = 0.002
    """Std of Gaussian noise added to each coordinate of the command embeddings in training
    (its norm is about ``command_noise * sqrt(embed_dim)``: keep it below the distance
    between commands that differ only by word order, ~0.1 for MiniLM)."""
    task_loss_weight: float = 0.1
    """Weight of an auxiliary loss: a linear probe (training only, not part of the model)
    must tell the task from the projected command ``c``, which pushes the commands of
    different tasks apart (pooled embeddings of commands that differ by word order or by
    one word are ~0.999 similar); 0 disables."""
    stability_weight: float = 0.0
    """Weight of a penalty ``|x_k - x_{k-1}|^2`` on steps that keep the spec state (pulls
    hidden states towards fixed points; for a quantized state measured before the rounding,
    which makes the self-loops exact fixed points with a margin; 0 disables)."""
    saturation_weight: float = 0.0
    """Weight of a saturation penalty ``mean(1 - x_k^2) + mean(1 - n_k^2)`` over every
    visited hidden state ``x_k`` and GRU candidate ``n_k`` (pushes the hidden states to
    the corners of the cube, where the step's Jacobian is small: easier certificates, see
    :mod:`teamdfa.verify.certify`; 0 disables)."""
    contraction_weight: float = 0.0
    """Weight of a contraction penalty: the squared gain ``|J_k v|^2`` of the one-step
    Jacobian ``J_k = d x_k / d x_{k-1}`` along a random unit direction ``v`` (a finite
    difference), above ``contraction_target^2``, at every visited step (``E|J v|^2`` is
    ``|J|_F^2 / hidden``: small gains make the hidden boxes of a certificate close; 0
    disables)."""
    contraction_target: float = 0.3
    """Gains below this are not penalised."""
    contraction_norm: Literal["random", "linf"] = "random"
    """What ``contraction_weight`` penalises: ``"random"`` the gain along a random
    direction (above); ``"linf"`` the excess of every row sum of ``|J_k|`` (the exact
    Jacobian, at ``contraction_samples`` random visited steps) above
    ``contraction_target``, summed over the rows: a row sum is the factor by which
    interval bounds widen a box per step, so a target below 1 makes certificate boxes
    shrink under the step (:mod:`teamdfa.verify.certify`)."""
    update_cap_weight: float = 0.0
    """Weight of a penalty ``mean(relu(z_k - update_cap)^2)`` on the GRU's update gate at
    every visited step. Units whose update gate holds them (``z`` near 1) keep history
    the automaton does not need and make the step neutral or expanding along them (the
    spectral radius of the step's Jacobian is >= 1 at 99.6% of the visited states of the
    model shipped 2026-12-23, its leading eigenvector 90% on units with ``z > 0.95``),
    which no certificate region can close around; capped, the state must be held by
    saturated candidates ``n`` instead, as in a compiled GRU. From scratch, weight 100 at
    cap 0.5 with saturation 0.2 makes two thirds of the visited states contract, at 2%
    test accuracy, and still certifies nothing (README, Status) (0 disables)."""
    update_cap: float = 0.8
    """Update-gate values up to this are not penalised."""
    contraction_samples: int = 256
    """Visited steps per minibatch part at which ``"linf"`` evaluates the Jacobian."""
    saturation_warmup_fraction: float = 0.3
    """The saturation, contraction, update-cap, box and attractor penalties ramp up
    linearly over this fraction of ``steps`` (first learn the automata, then saturate
    them)."""
    attractor_weight: float = 0.0
    """Weight of an attractor penalty: the mean squared distance of each visited hidden
    state to the minibatch mean of the hidden states in the same (task, spec state), over
    every command and history that led there. It collapses each automaton state to a
    point, so extraction closes at a fine merge distance and the boxes of a certificate
    stay small (0 disables)."""
    box_weight: float = 0.0
    """Weight of a certified-training term (interval bound propagation, as in IBP training
    of robust networks): at ``box_samples`` random visited steps, the box of L_inf radius
    ``box_radius`` around the state ``x_{k-1}`` is pushed through one GRU step with interval
    arithmetic (the enclosure :mod:`teamdfa.verify.certify` uses), and the loss is the
    cross-entropy of the decoder's worst-case logits over the image box plus the excess of
    the image's half-widths over ``box_rate * box_radius``, summed over the units, relative
    to ``box_radius`` (one widening unit is enough to break a certificate). It
    trains exactly what a certificate needs: small boxes map into smaller boxes with the
    right sub-task on all of them (0 disables)."""
    box_radius: float = 0.05
    """Half-width of the boxes of the certified-training term."""
    box_rate: float = 0.5
    """Image half-widths up to this multiple of ``box_radius`` are not penalised (< 1:
    the step contracts the box)."""
    box_samples: int = 256
    """Visited steps per minibatch part at which the certified-training term is evaluated."""
    mine_every: int = 25
    """Hard-example mining: every this many steps, run the model (no gradient) on
    ``mine_walks`` fresh random walks of the current curriculum length, with a random
    share of relevant events, and keep the sequences it gets wrong in a buffer that every
    later minibatch draws ``hard_batch_size`` rows from (0 disables). Early stopping then
    also needs the last round to find no wrong walk."""
    mine_walks: int = 2048
    """Walks run per mining round."""
    hard_batch_size: int = 32
    """Rows per minibatch drawn from the hard-example buffer (once it is not empty)."""
    hard_buffer_size: int = 4096
    """The buffer keeps at most this many sequences (oldest dropped first)."""
    burn_in: int = 0
    """Fresh and mined walks start after a random prefix of up to this many steps, run
    without gradient, so training sees the hidden states the model reaches after long
    histories (drift shows after hundreds of steps, far beyond what backpropagation
    through time can afford on a CPU); 0 disables."""
    anywhere_relevant_fraction: float = 0.5
    """Share of the fresh and mined walks drawn as the verifier's statistical check draws
    its words: a guided step picks among the events that move the task from *some* state,
    not only from the current one, so events that matter elsewhere recur where they
    self-loop (dataset D's walks almost never repeat them; the verifier's counterexamples
    are such words); 0 keeps D's distribution."""
    hard_words: str = ""
    """JSON file of words the model is known to get wrong: a ``teamdfa verify --json``
    report (each task's confirmed counterexample) or a list of ``{"task": id, "word":
    [event, ...]}``. Every minibatch then draws ``hard_words_batch_size`` rows from them,
    each word after ``"No event"``, followed by a fresh walk from the state it reaches, under
    a random training command of its task (half of the rows: the task's first command, the
    one the verifier uses); a long word's early part runs without gradient, as with
    ``burn_in``; "" disables."""
    hard_words_batch_size: int = 16
    """Rows per minibatch drawn from ``hard_words``."""
    token_drop_prob: float = 0.0
    """Command augmentation for the ``"tokens"`` encoder: each token of a training command
    is dropped with this probability (at least one kept), so paraphrases with other or
    fewer words land on the same automaton; 0 disables."""
    command_pretrain_steps: int = 300
    """Before the first step of a run from scratch, train the command encoder (token
    encoder and MLP) alone for this many steps: the task probe of ``task_loss_weight``
    must tell each training command's task from its projected command (cross-entropy over
    batches of ``command_pretrain_batch_size`` training commands, mixed with paraphrases
    and noised as in the main loop; lr ``command_pretrain_lr``, cosine to
    ``final_lr_fraction``). The GRU then starts from commands that already tell the tasks
    apart, the pairs that differ only by word order included, which the main loop
    otherwise learns last. On the built-in library (two workers, 1,100 steps of the
    doubled batch, seeds 0-2, sequence accuracy) test 1.000 / 0.999 / 0.999 and held-out
    0.980 / 0.988 / 0.999 against 0.997 / 0.978 / 0.993 and 0.977 / 0.977 / 0.981 without
    it, for about 20 s of the run; at 100x the training length 0.930 / 0.943 / 0.991
    against 0.987 / 0.883 / 0.969 (the drift it does not address). Counted in the run's
    wall and CPU time; skipped with ``init`` (a trained encoder: a fine-tune keeps it) and
    when resuming (the checkpoint holds its result); 0 disables."""
    command_pretrain_batch_size: int = 256
    """Commands per pre-training step (split among ``workers``)."""
    command_pretrain_lr: float = 1e-2
    """Peak learning rate of the command pre-training (AdamW)."""
    command_contrast_weight: float = 0.0
    """Weight of a supervised contrastive term (Khosla et al., NeurIPS 2020) in the
    command pre-training, beside the task probe's cross-entropy: over each batch, every
    projected command is pulled towards the other commands of its task and pushed away
    from the rest, on the unit sphere (:func:`supervised_contrast`), so each task's
    commands form a tight cluster instead of merely a linearly separable one. Measured on
    the built-in library: the pre-training alone at weight 3 (seeds 0-5, its probe reading
    the 162 held-out paraphrases) misreads 8 of 972 against 21 without it; but after the
    whole 2-minute recipe (README, seeds 0-5, sequence accuracy) test 1.000 in 5 of 6
    seeds (without: 2 of 6) and held-out 0.999 / 0.996 / 0.976 / 0.972 / 0.972 / 0.994
    (without: 0.996 / 0.985 / 0.991 / 0.980 / 0.987 / 0.995): exact on the test split more
    often, no better on unseen paraphrases, so off by default; 0 disables."""
    command_contrast_temperature: float = 0.1
    """Temperature of :attr:`command_contrast_weight`'s similarities."""
    commands_per_task: int = 0
    """Each step draws this many training commands of every task (without replacement)
    and every row of the step's minibatch (D's rows, fresh walks, mined walks) reads one
    of them, so the token encoder runs over ``n_tasks * k`` commands a step instead of
    nearly one per row, and each command drawn gets several rows of gradient; the mining
    rounds still draw from all commands; 0: every row draws from all of its task's. On
    the built-in library with the 2-minute flags (README; seeds 0-5, sequence accuracy)
    k = 2 reached test 1.000 in 4 seeds of 6 (without: 2) and held-out 1.000 / 1.000 /
    0.990 / 0.975 / 0.993 / 0.998 against 0.996 / 0.985 / 0.991 / 0.980 / 0.987 / 0.995
    without, but 100x the training length 0.757 in seed 5 (without: 0.981); with two
    workers, alone on the machine, seed 0 trained in 156 s against 190 s (1.2x; CPU 282
    against 339 s); one process and one thread: 119 against 157 ms a step (1.3x, two runs
    side by side). Over seeds 0-7 held-out >= 0.99 in 6 of 8 with k = 2 or 3 (without: 3),
    every accuracy target at once in 3 / 2 (without: 2). Off by default (the shipped
    models predate it, and the default recipe never ran with it)."""
    freeze_command: bool = False
    """Train the GRU cell, decoder and ``x_init`` only, with the command encoder (token
    encoder and MLP) fixed: a fine-tune (``--init``) keeps what the encoder learned about
    paraphrases, e.g. while the cell learns a quantized state."""
    eval_every: int = 100
    """Validate every this many steps."""
    val_long_factor: int = 10
    """Validation also runs walks this many times longer than K (0 disables)."""
    val_long_per_task: int = 4
    """Long validation walks per task."""
    patience: int = 2
    """Stop after this many consecutive validations at 100% sequence accuracy."""
    checkpoint_every: int = 500
    """Write an atomic resume checkpoint every this many steps (needs an output folder)."""
    threads: int = 2
    """``torch.set_num_threads`` during training (with ``workers > 1``: split among them,
    at least one each)."""
    workers: int = 1
    """Data-parallel processes (:mod:`teamdfa.extract.peers`): each draws ``1/workers``
    of every minibatch and of each mining round with its own random stream, and the
    gradients are averaged before every step, so the models stay identical. On the 2-core
    development machine a step of the default recipe takes 85-88 ms with 2 workers against
    105 ms in one process with 2 threads (1.2x): half a batch still costs 73% of a step,
    the GRU's time loop being bound by per-step overhead. A run is seeded but not
    the same run as with another ``workers`` (the batches differ); a resumed run with
    ``workers > 1`` continues the leader's random stream and reseeds the others."""
    device: str = "cpu"
    """Torch device."""
    time_limit_s: float = 0.0
    """Stop (and save) after this many seconds of training (0: no limit)."""
    progress: bool = True
    """Show a progress bar with loss and sequence accuracy."""

    def __post_init__(self) -> None:
        # A negative loss weight rewards what its term penalises: name it instead.
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name.endswith("_weight") and not (math.isfinite(value) and value >= 0):
                raise TrainConfigError(f"{f.name} must be a finite number >= 0, got {value!r}")
        if not 0.0 <= self.update_cap <= 1.0:
            raise TrainConfigError(f"update_cap must be in [0, 1], got {self.update_cap!r}")
        if self.commands_per_task < 0:
            raise TrainConfigError(
                f"commands_per_task must be >= 0, got {self.commands_per_task!r}"
            )
        if self.workers < 1:
            raise TrainConfigError(f"workers must be >= 1, got {self.workers!r}")
        if self.command_pretrain_steps < 0:
            raise TrainConfigError(
                f"command_pretrain_steps must be >= 0, got {self.command_pretrain_steps!r}"
            )
        for name in ("lr", "command_pretrain_lr", "command_contrast_temperature"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise TrainConfigError(f"{name} must be a finite number > 0, got {value!r}")


@dataclass
class TrainResult:
    """What :func:`train` returns."""

    model: Distiller
    steps: int
    wall_s: float
    """Wall-clock seconds of this call's training loop (shared machines inflate it)."""
    cpu_s: float
    """CPU seconds spent in the loop (all threads; summed over the processes of a
    ``workers`` run): less load-dependent than ``wall_s``."""
    stopped_early: bool
    interrupted: bool
    val_sequence_accuracy: float
    val_long_sequence_accuracy: float
    parameters: int
    history: list[dict[str, float]] = field(default_factory=list)
    output: Path | None = None
    max_steps: int = 0
    command_pretrain: dict[str, float] | None = None
    """``TrainConfig.command_pretrain_steps``'s outcome: ``steps``, ``task_accuracy`` (of
    the task probe over every training command, unaugmented, at its end) and its
    ``wall_s``; ``None`` when it did not run."""


#: Parameter-name prefixes of the command encoder (see ``TrainConfig.freeze_command``).
_COMMAND_ENCODER = ("token_projection.", "token_gru.", "token_attention.", "command_mlp.")


def model_config_for(data: Dataset, **shape: Any) -> DistillerConfig:
    """A :class:`DistillerConfig` with the dataset's vocabulary and the given shape."""
    return DistillerConfig(
        events=data.event_names,
        subtasks=data.subtask_names,
        embed_dim=data.embed_dim,
        **shape,
    )


def train(
    cfg: TrainConfig,
    data: Dataset,
    *,
    model_config: DistillerConfig | None = None,
    output: str | Path | None = None,
    resume: bool = False,
    init: str | Path | None = None,
    state_levels: int | None = None,
    should_stop: Callable[[int], bool] | None = None,
) -> TrainResult:
    """Train a distiller on ``data``; see the module docstring.

    Args:
        cfg: training settings.
        data: dataset D.
        model_config: model shape; default :func:`model_config_for` ``(data)``. With
            ``resume`` it is read from the checkpoint instead.
        output: folder for checkpoints and the final model (weights + config.json).
        resume: continue from ``output``'s resume checkpoint (same step, optimizer,
            RNG state: the run continues as if uninterrupted).
        init: fine-tune: start from this model folder's weights (and shape) with a fresh
            optimizer and schedule (ignored with ``resume``).
        state_levels: with ``init``, quantize the fine-tuned model's state on this grid
            (:attr:`DistillerConfig.state_levels`; ``None`` keeps the init model's).
        should_stop: called after every step with the step count; True saves a checkpoint
            and returns (an interrupt). SIGINT does the same.
    """
    options = dict(
        model_config=model_config, output=output, resume=resume, init=init,
        state_levels=state_levels,
    )  # fmt: skip
    threads = max(1, cfg.threads // cfg.workers)
    if cfg.workers == 1:
        return _peer_train(Peers(), threads, cfg, data, options, should_stop)
    return run_peers(
        cfg.workers,
        lambda peers: _peer_train(peers, threads, cfg, data, options, should_stop),
        _peer_train,  # the workers (run_peers: no should_stop, their results unused)
        (threads, cfg, data, options),
    )


def _peer_train(peers, threads, cfg, data, options, should_stop=None) -> TrainResult:
    """One process's part of a run (the only one, the leader or a worker)."""
    with torch_threads(threads):
        return _train(cfg, data, **options, should_stop=should_stop, peers=peers)


def _share(cfg: TrainConfig, rank: int, world: int) -> TrainConfig:
    """This process's part of the per-step sizes (the parts add up to ``cfg``'s)."""
    if world == 1:
        return cfg
    fields = (
        "batch_size", "fresh_batch_size", "mine_walks", "hard_batch_size", "hard_buffer_size",
        "hard_words_batch_size", "contraction_samples", "box_samples",
        "command_pretrain_batch_size",
    )  # fmt: skip

    def part(n: int) -> int:
        return 0 if n <= 0 else max(1, (n + world - 1 - rank) // world)

    return dataclasses.replace(cfg, **{f: part(getattr(cfg, f)) for f in fields})


def _train(cfg, data, *, model_config, output, resume, init, state_levels, should_stop, peers):
    # ``cfg`` is the run's (saved); ``work`` this process's share of the batch sizes.
    rank, world = peers.rank, peers.world
    work = _share(cfg, rank, world)
    # --- seeding (the leader's streams are a single process's; the others' below)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    device = torch.device(cfg.device)
    output = Path(output) if output is not None else None

    # --- model, optimizer, or the state to resume
    start_step, history, good_streak = 0, [], 0
    if resume:
        if output is None:
            raise CheckpointError("<none>", "resume needs an output folder")
        model = load_model(output, device=device)
        saved_train = read_checkpoint_json(output).get("train", {})
        if saved_train.get("seed", cfg.seed) != cfg.seed:
            raise CheckpointError(output, "resume with a different seed than the checkpoint")
    elif init is not None:
        model = load_model(init, device=device)
        if state_levels is not None:
            try:
                model.config = dataclasses.replace(model.config, state_levels=state_levels)
            except ValueError as error:
                raise TrainConfigError(str(error)) from error
    else:
        model = Distiller(model_config or model_config_for(data)).to(device)
    _check_vocabulary(model.config, data)
    task_probe = nn.Linear(model.config.command_dim, data.n_tasks).to(device)
    parameters = list(model.parameters())
    if cfg.freeze_command:
        frozen = {id(p) for p in _encoder_parameters(model)}
        for parameter in parameters:
            if id(parameter) in frozen:
                parameter.requires_grad_(False)
        parameters = [p for p in parameters if id(p) not in frozen]
    if cfg.task_loss_weight > 0:
        parameters += list(task_probe.parameters())
    optimizer = torch.optim.AdamW(parameters, lr=cfg.lr, weight_decay=cfg.weight_decay)
    if resume:
        state = load_training_state(output)
        if cfg.task_loss_weight > 0:
            if not state.aux:
                raise CheckpointError(
                    output,
                    "no task probe in the resume state: resume it "
                    "with task_loss_weight=0, as it was trained",
                )
            task_probe.load_state_dict(
                {
                    k.removeprefix("probe."): v
                    for k, v in state.aux.items()
                    if k.startswith("probe.")
                }
            )
        optimizer.load_state_dict(state.optimizer)
        rng.bit_generator.state = state.numpy_rng
        torch.set_rng_state(state.torch_rng)
        start_step = state.step
        history = list(state.extra.get("history", []))
        good_streak = int(state.extra.get("good_streak", 0))

    # --- fixed tensors: commands, train rows, validation batches
    commands = torch.as_tensor(data.command_embeddings, device=device)
    tokens = _optional(data.command_tokens, device)
    token_mask = _optional(data.command_token_mask, device)
    train_rows = data.indices("train")
    train_commands = _command_table(data)
    val_batches = {  # each process validates every world-th row
        name: tuple(a[rank::world] for a in arrays)
        for name, arrays in _validation_batches(cfg, data).items()
    }
    tensors = (commands, tokens, token_mask)
    hard = _HardBuffer(work.hard_buffer_size)
    seeded = load_hard_words(cfg.hard_words, data) if cfg.hard_words else None
    if resume and rank == 0:
        hard = _HardBuffer.from_aux(work.hard_buffer_size, state.aux)
    # Only the leader's streams are saved (a single process's are the leader's): the
    # others start from (seed, rank), anew from the resumed step; walk lengths come from
    # one stream shared by the group.
    resumed_at = [start_step] if resume else []
    lengths = np.random.default_rng([cfg.seed, 104729, *resumed_at])
    if rank > 0:
        rng = np.random.default_rng([cfg.seed, rank, *resumed_at])
        torch.manual_seed(cfg.seed + 7919 * rank + start_step)
    if world > 1:
        peers.broadcast([*model.parameters(), *task_probe.parameters()])

    stop_requested = threading.Event()
    restore_sigint = _install_sigint(stop_requested)
    bar = _Progress(cfg.steps, enabled=cfg.progress and peers.leader, start=start_step)
    started = time.perf_counter()
    started_cpu = time.process_time()
    step, stopped_early, interrupted = start_step, False, False
    pretrained = None
    if cfg.command_pretrain_steps > 0 and not resume and init is None:
        bar.note(f"pre-training the command encoder ({cfg.command_pretrain_steps} steps)")
        pretrained = _pretrain_commands(
            cfg, work, data, rng, model, task_probe, tensors, train_commands, peers
        )
        bar.note(
            f"command pre-training: {pretrained['steps']} steps, task accuracy "
            f"{pretrained['task_accuracy']:.4f} on the training commands"
        )
    last_mined = 0  # wrong walks in the last mining round (early stop needs 0)
    val_acc = val_long_acc = float(history[-1]["val_seq"]) if history else 0.0
    if history:
        val_long_acc = float(history[-1].get("val_long_seq", val_acc))
    try:
        model.train()
        while step < cfg.steps:
            # --- learning-rate schedule (a pure function of the step: resumable)
            for group in optimizer.param_groups:
                group["lr"] = _learning_rate(cfg, step)

            # --- minibatch: D's train split + fresh curriculum walks + mined hard walks
            mb_rows = rng.choice(train_rows, size=min(work.batch_size, len(train_rows)))
            mb_events = data.events[mb_rows].astype(np.int64)
            parts = [
                _Batch(
                    mb_events,
                    data.subtasks[mb_rows].astype(np.int64),
                    np.ones(mb_events.shape, dtype=bool),
                    data.command[mb_rows].astype(np.int64),
                    data.task[mb_rows].astype(np.int64),
                    data.walk.run(data.task[mb_rows], mb_events)[0],
                    np.zeros((len(mb_rows), 0), dtype=np.int64),
                    np.zeros((len(mb_rows), 0), dtype=bool),
                )
            ]
            # Processes of a group draw the same walk lengths (a step waits for the
            # slowest process); a single process keeps its one stream (seeded runs).
            fresh_length, mine_length = (
                (None, None) if world == 1
                else (_curriculum_length(cfg, data, lengths, step) for _ in range(2))
            )  # fmt: skip
            if work.fresh_batch_size > 0:
                parts.append(
                    _fresh_walks(work, data, rng, step, train_commands, length=fresh_length)
                )
            if work.mine_every > 0 and step % work.mine_every == 0:
                mined = _mine(work, model, data, rng, step, train_commands, tensors, mine_length)
                last_mined = round(peers.total(len(mined.task))[0])
                hard.add(mined)
                model.train()
            if work.hard_batch_size > 0 and len(hard):
                parts.append(hard.sample(rng, work.hard_batch_size))
            if cfg.commands_per_task > 0:  # the step's few commands (one token pass each)
                pool = _command_pool(rng, train_commands, cfg.commands_per_task)
                parts = [p._replace(command=_pick_commands(rng, pool, p.task)) for p in parts]
            if seeded is not None and work.hard_words_batch_size > 0:
                parts.append(_hard_word_walks(work, data, rng, seeded, train_commands))

            # --- loss: cross-entropy over every step (+ optional penalties)
            loss = torch.zeros((), device=device)
            ramp = min(1.0, step / max(1.0, cfg.saturation_warmup_fraction * cfg.steps))
            saturation, contraction = cfg.saturation_weight * ramp, cfg.contraction_weight * ramp
            attractor = cfg.attractor_weight * ramp
            boxed = cfg.box_weight * ramp
            held = cfg.update_cap_weight * ramp
            n_correct_seq = n_seq = 0
            projected = _encode_parts(work, data, rng, model, parts, tensors, train_commands)
            outputs = _forward_parts(model, parts, projected)
            # Every step of the group's minibatch weighs the same, wherever it ran (the
            # gradients are averaged over the processes, hence the factor world).
            (steps_total,) = peers.total(_total_steps(parts))
            for part, (mb_projected, inputs, start, logits, hidden) in zip(
                parts, outputs, strict=True
            ):
                targets = torch.as_tensor(part.targets, device=device)
                weight = targets.numel() * world / steps_total
                loss = loss + weight * nn.functional.cross_entropy(
                    logits.reshape(-1, logits.shape[-1]), targets.reshape(-1)
                )
                if cfg.task_loss_weight > 0:
                    mb_task_t = torch.as_tensor(part.task, device=device)
                    loss = loss + cfg.task_loss_weight * nn.functional.cross_entropy(
                        task_probe(mb_projected), mb_task_t
                    ) / len(parts)
                if cfg.stability_weight > 0:
                    loss = loss + cfg.stability_weight * weight * _self_loop_drift(
                        model, inputs, mb_projected, hidden, start, part.states
                    )
                if saturation > 0 or contraction > 0:
                    unsaturated, gain = _attractor_terms(
                        model, inputs, mb_projected, hidden, cfg.contraction_target,
                        cfg.contraction_norm, work.contraction_samples, rng, start,
                    )  # fmt: skip
                    loss = loss + weight * (saturation * unsaturated + contraction * gain)
                if held > 0:
                    excess = _update_excess(model, inputs, mb_projected, hidden, start,
                                            cfg.update_cap)  # fmt: skip
                    loss = loss + weight * held * excess
                if boxed > 0:
                    loss = loss + weight * boxed * _box_terms(
                        model, inputs, mb_projected, hidden, start, targets, work, rng
                    )
                if attractor > 0:
                    groups = part.task[:, None] * data.walk.table.shape[1] + part.states
                    loss = loss + weight * attractor * _spread(hidden, groups)
                with torch.no_grad():
                    n_correct_seq += int((logits.argmax(-1) == targets).all(1).sum())
                    n_seq += targets.shape[0]

            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            peers.average_gradients(parameters)
            if cfg.grad_clip > 0:
                nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            optimizer.step()
            step += 1
            bar.update(step, loss=float(loss.detach()), seq=n_correct_seq / max(n_seq, 1))

            # --- validation and early stopping
            if step % cfg.eval_every == 0 or step == cfg.steps:
                counts = _validate(model, data, val_batches)
                model.train()
                *counts, cpu_s = peers.total(*counts, time.process_time() - started_cpu)
                val_acc, val_long_acc = (
                    right / seen if seen else 1.0 for right, seen in (counts[:2], counts[2:])
                )
                clean = min(val_acc, val_long_acc) == 1.0 and last_mined == 0
                good_streak = good_streak + 1 if clean else 0
                history.append(
                    {
                        "step": step,
                        "loss": float(loss.detach()),
                        "lr": _learning_rate(cfg, step - 1),
                        "val_seq": val_acc,
                        "val_long_seq": val_long_acc,
                        "mined_wrong": last_mined,
                        "hard_buffer": len(hard),
                        "elapsed_s": time.perf_counter() - started,
                        "cpu_s": cpu_s,
                    }
                )
                bar.note(f"val {val_acc:.4f} long {val_long_acc:.4f} mined {last_mined}")
                if good_streak >= cfg.patience:
                    stopped_early = True
                    break

            # --- checkpoints and interrupts
            over_time = cfg.time_limit_s > 0 and time.perf_counter() - started > cfg.time_limit_s
            stop = stop_requested.is_set() or (should_stop is not None and should_stop(step))
            if world > 1:  # every process stops at the same step
                stop, over_time = (flag > 0 for flag in peers.total(stop, over_time))
            if (
                output is not None
                and peers.leader
                and (step % cfg.checkpoint_every == 0 or stop or over_time)
            ):
                _save(
                    output, model, optimizer, rng, cfg, step, history, good_streak, task_probe, hard
                )
            if stop or over_time:
                interrupted = stop
                break
    finally:
        bar.close()
        restore_sigint()
    model.eval()
    (cpu_s,) = peers.total(time.process_time() - started_cpu)
    if output is not None and peers.leader:
        _save(output, model, optimizer, rng, cfg, step, history, good_streak, task_probe, hard)
    return TrainResult(
        model=model,
        steps=step,
        wall_s=time.perf_counter() - started,
        cpu_s=cpu_s,
        stopped_early=stopped_early,
        interrupted=interrupted,
        val_sequence_accuracy=val_acc,
        val_long_sequence_accuracy=val_long_acc,
        parameters=model.parameter_count(),
        history=history,
        output=output,
        max_steps=cfg.steps,
        command_pretrain=pretrained,
    )


# -------------------------------------------------------------------- pretrained
@dataclass(frozen=True)
class PretrainedCommand:
    """A task's canonical command as the shipped distiller was trained on it.

    Attributes:
        task_id: the library task.
        text: the command (the task's first training command).
        embedding: ``(embed_dim,)`` float32 pooled MiniLM embedding.
        tokens: ``(n_tokens, embed_dim)`` float32 token embeddings (``"tokens"`` encoder;
            None when the model was packaged from a dataset without them).
        token_mask: ``(n_tokens,)`` bool, all True (None with ``tokens``).
    """

    task_id: str
    text: str
    embedding: np.ndarray
    tokens: np.ndarray | None
    token_mask: np.ndarray | None


def pretrained_path(name: str = "distiller") -> Path:
    """The folder of a model shipped with the package (``extract/pretrained/<name>``).

    Examples:
        >>> (pretrained_path() / "config.json").is_file()
        True
    """
    from importlib import resources

    path = Path(str(resources.files("teamdfa.extract").joinpath("pretrained", name)))
    if not (path / "config.json").is_file():
        raise CheckpointError(path, f"no pretrained model {name!r} shipped with teamdfa")
    return path


def load_pretrained(name: str = "distiller", *, device: str | torch.device = "cpu") -> Distiller:
    """A shipped distiller (built-in library vocabulary), in eval mode: ``"distiller"`` (the
    default, continuous state, the most accurate) or ``"distiller-ternary"`` (state rounded
    to {-1, 0, 1} after every step; certified on every task it verifies on, README Status).

    Examples:
        >>> model = load_pretrained()
        >>> model.parameter_count() <= 160_000
        True
    """
    return load_model(pretrained_path(name), device=device).eval()


def pretrained_commands(
    name: str = "distiller", *, path: str | Path | None = None
) -> dict[str, PretrainedCommand]:
    """``{task id: PretrainedCommand}``: the embeddings of each task's canonical command
    stored beside the shipped weights (so using the model needs no MiniLM); ``path``
    reads a folder written by :func:`package_pretrained` instead of a shipped one."""
    from safetensors.numpy import load

    path = pretrained_path(name) if path is None else Path(path)
    origin = read_checkpoint_json(path, ORIGIN_FILE)
    arrays = load((path / COMMANDS_FILE).read_bytes())
    out = {}
    for i, (task_id, text) in enumerate(zip(origin["task_ids"], origin["commands"], strict=True)):
        tokens = mask = None
        if "token_mask" in arrays:
            mask = arrays["token_mask"][i].astype(bool)
            tokens, mask = arrays["tokens"][i][mask], mask[mask]
        out[task_id] = PretrainedCommand(
            task_id=task_id,
            text=text,
            embedding=arrays["embedding"][i],
            tokens=tokens,
            token_mask=mask,
        )
    return out


def package_pretrained(
    model_dir: str | Path,
    dataset_dir: str | Path,
    destination: str | Path,
    *,
    origin: dict[str, Any],
) -> Path:
    """Copy a trained model folder (weights, config, metrics) to ``destination`` and add
    ``commands.safetensors`` (each task's first training command, from the dataset) and
    ``ORIGIN.json`` (``origin`` plus the task ids, commands and the dataset's hash)."""
    import json
    import shutil

    from safetensors.numpy import save

    from .dataset import load_dataset

    data = load_dataset(dataset_dir)
    model_dir, destination = Path(model_dir), Path(destination)
    destination.mkdir(parents=True, exist_ok=True)
    for name in ("weights.safetensors", "config.json", "metrics.json"):
        shutil.copyfile(model_dir / name, destination / name)
    first = [int(data.train_commands(t)[0]) for t in range(data.n_tasks)]
    arrays = {"embedding": np.ascontiguousarray(data.command_embeddings[first])}
    if data.command_tokens is not None:
        arrays["tokens"] = np.ascontiguousarray(data.command_tokens[first], dtype=np.float32)
        arrays["token_mask"] = data.command_token_mask[first].astype(np.uint8)
    (destination / COMMANDS_FILE).write_bytes(save(arrays))
    record = dict(origin)
    record.update(
        task_ids=list(data.task_ids),
        commands=[data.command_texts[c] for c in first],
        dataset=str(dataset_dir),
        dataset_tensor_sha256=data.source[1],  # the file hash load_dataset checked
        dataset_config=data.manifest.get("config"),
        embedder=data.manifest.get("embedder"),
    )
    (destination / ORIGIN_FILE).write_text(json.dumps(record, indent=2) + "\n")
    return destination


# ----------------------------------------------------------------------- helpers
def _encoder_parameters(model: Distiller) -> list[nn.Parameter]:
    """The command encoder's parameters (token encoder and MLP: ``_COMMAND_ENCODER``)."""
    return [p for name, p in model.named_parameters() if name.startswith(_COMMAND_ENCODER)]


def _pretrain_commands(
    cfg, work, data, rng, model, task_probe, tensors, train_commands, peers
) -> dict:
    """:attr:`TrainConfig.command_pretrain_steps`: the command encoder and the task probe
    alone, on the task of each training command (every process its share of a batch,
    gradients averaged: the models stay identical)."""
    started = time.perf_counter()
    commands, tokens, token_mask = tensors
    device = commands.device
    parameters = _encoder_parameters(model) + list(task_probe.parameters())
    optimizer = torch.optim.AdamW(
        parameters, lr=cfg.command_pretrain_lr, weight_decay=cfg.weight_decay
    )
    pool = data.train_commands()
    command_task = torch.as_tensor(data.command_task, dtype=torch.long, device=device)
    steps = cfg.command_pretrain_steps
    for step in range(steps):
        progress = 0.5 * (1 + math.cos(math.pi * step / steps))
        for group in optimizer.param_groups:
            group["lr"] = cfg.command_pretrain_lr * (
                cfg.final_lr_fraction + (1 - cfg.final_lr_fraction) * progress
            )
        rows = rng.choice(pool, size=work.command_pretrain_batch_size)
        vectors = _augment_commands(
            cfg, data, rng, commands, rows, data.command_task[rows], train_commands
        )
        projected = model.encode_command(
            vectors, tokens, token_mask, rows=torch.as_tensor(rows, device=device)
        )
        labels = command_task[rows]
        loss = nn.functional.cross_entropy(task_probe(projected), labels)
        if cfg.command_contrast_weight > 0:
            loss = loss + cfg.command_contrast_weight * supervised_contrast(
                projected, labels, cfg.command_contrast_temperature
            )
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        peers.average_gradients(parameters)
        if cfg.grad_clip > 0:
            nn.utils.clip_grad_norm_(parameters, cfg.grad_clip)
        optimizer.step()
    with torch.no_grad():
        rows_t = torch.as_tensor(pool, device=device)
        guess = task_probe(model.encode_command(commands[rows_t], tokens, token_mask, rows=rows_t))
        accuracy = float((guess.argmax(-1) == command_task[rows_t]).float().mean())
    return {"steps": steps, "task_accuracy": accuracy, "wall_s": time.perf_counter() - started}


def supervised_contrast(
    features: torch.Tensor, labels: torch.Tensor, temperature: float = 0.1
) -> torch.Tensor:
    """The supervised contrastive loss (Khosla et al. 2020, the "out" form) of ``features
    (B, d)`` with class ``labels (B,)``: for each row with another row of its class, the
    mean over those positives of ``-log softmax_j(cos(f_i, f_j) / temperature)`` over the
    other rows ``j``; averaged over such rows (0 when there is none).

    Examples:
        >>> labels = torch.tensor([0, 0, 1, 1])
        >>> tight = torch.tensor([[1.0, 0.0], [1.0, 0.01], [0.0, 1.0], [0.01, 1.0]])
        >>> mixed = tight[[0, 2, 1, 3]]
        >>> bool(supervised_contrast(tight, labels) < supervised_contrast(mixed, labels))
        True
    """
    unit = nn.functional.normalize(features, dim=-1)
    similarity = unit @ unit.T / temperature
    itself = torch.eye(len(labels), dtype=torch.bool, device=features.device)
    similarity = similarity.masked_fill(itself, -1e9)  # finite: no NaN in the backward
    log_prob = similarity - torch.logsumexp(similarity, dim=1, keepdim=True)
    positive = (labels[:, None] == labels[None, :]) & ~itself
    count = positive.sum(1)
    anchors = count > 0
    if not bool(anchors.any()):
        return features.sum() * 0.0
    per_row = log_prob.masked_fill(~positive, 0.0).sum(1)[anchors] / count[anchors]
    return -per_row.mean()


def _learning_rate(cfg: TrainConfig, step: int) -> float:
    warmup = max(1, round(cfg.warmup_fraction * cfg.steps))
    if step < warmup:
        return cfg.lr * (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, cfg.steps - warmup))
    floor = cfg.lr * cfg.final_lr_fraction
    return floor + (cfg.lr - floor) * 0.5 * (1 + math.cos(math.pi * progress))


def _step_pairs(model: Distiller, inputs, projected, hidden, start=None):
    """``(step_inputs, previous)``, ``(B, T, n_events + command_dim)`` and ``(B, T,
    hidden)``: the GRU's input ``[p_k ; c]`` and state ``x_{k-1}`` at every step of a run
    with ``inputs (B, T, n_events)``, ``projected (B, command_dim)``, states ``hidden (B, T,
    hidden)`` from ``start (B, hidden)`` (``None``: ``x_init``)."""
    batch, steps, _ = inputs.shape
    step_inputs = torch.cat([inputs, projected.unsqueeze(1).expand(batch, steps, -1)], dim=-1)
    if start is None:
        start = model.initial_state.expand(batch, -1)
    return step_inputs, torch.cat([start.unsqueeze(1), hidden[:, :-1]], dim=1)


def _self_loop_drift(model: Distiller, inputs, projected, hidden, start, states) -> torch.Tensor:
    """Mean over the steps that keep the spec state (``states (B, T)``, after each step) of
    ``|x_k - x_{k-1}|^2``. For a quantized state the distance is taken before the rounding
    (the cell's value against ``x_{k-1}``): it trains the self-loops to land on their own
    grid point with room to spare, so that they are exact fixed points."""
    same = torch.as_tensor(states[:, 1:] == states[:, :-1], device=hidden.device)
    value = hidden[:, 1:]
    if model.config.state_levels:
        step_inputs, previous = _step_pairs(model, inputs, projected, hidden, start)
        _, update, candidate = model.gates(step_inputs[:, 1:], previous[:, 1:])
        value = (1 - update) * candidate + update * previous[:, 1:]
    drift = (value - hidden[:, :-1]).pow(2).sum(-1)
    return (same.to(hidden.dtype) * drift).mean()


def _attractor_terms(
    model: Distiller,
    inputs,
    projected,
    hidden,
    target: float,
    norm: str = "random",
    samples: int = 256,
    rng: np.random.Generator | None = None,
    start=None,
):
    """``(unsaturated, gain)`` over a batch: ``inputs (B, T, n_events)``, ``projected (B,
    command_dim)``, ``hidden (B, T, hidden)`` from ``start (B, hidden)`` (``None``:
    ``x_init``; a part after a no-gradient prefix starts where the prefix left it).
    ``unsaturated`` is ``mean(1 - x_k^2) + mean(1 - n_k^2)``; ``gain`` (see
    ``TrainConfig.contraction_norm``) is, for ``"random"``,
    ``mean(relu(|J_k v|^2 - target^2))`` with ``J_k v`` a finite difference along a random
    unit ``v`` per step, and for ``"linf"`` the row excess
    ``sum_i relu(sum_j |J_ij| - target)`` of the exact Jacobian, averaged over ``samples``
    visited steps drawn with ``rng``: every row that widens a box costs, not only the
    widest."""
    batch, steps, _ = inputs.shape
    step_inputs, previous = _step_pairs(model, inputs, projected, hidden, start)
    _, update, candidate = model.gates(step_inputs, previous)
    unsaturated = (1 - hidden.pow(2)).mean() + (1 - candidate.pow(2)).mean()
    if norm == "linf":
        flat = previous.reshape(batch * steps, -1)
        pick = torch.as_tensor(rng.integers(0, flat.shape[0], size=min(samples, flat.shape[0])))
        jac = _jacobian(model, step_inputs.reshape(batch * steps, -1)[pick], flat[pick])
        return unsaturated, torch.relu(jac.abs().sum(-1) - target).sum(-1).mean()
    direction = torch.randn_like(previous)
    direction = direction / direction.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    eps = 1e-2
    _, update_moved, candidate_moved = model.gates(step_inputs, previous + eps * direction)
    moved = (1 - update_moved) * candidate_moved + update_moved * (previous + eps * direction)
    here = (1 - update) * candidate + update * previous
    gain = ((moved - here) / eps).pow(2).sum(-1)
    return unsaturated, torch.relu(gain - target**2).mean()


def _update_excess(model: Distiller, inputs, projected, hidden, start, cap: float):
    """``mean(relu(z_k - cap)^2)`` over every visited step of a batch (see
    ``TrainConfig.update_cap_weight``); arguments as :func:`_attractor_terms`."""
    step_inputs, previous = _step_pairs(model, inputs, projected, hidden, start)
    update = model.gates(step_inputs, previous)[1]
    return torch.relu(update - cap).pow(2).mean()


def _box_terms(model: Distiller, inputs, projected, hidden, start, targets, cfg, rng):
    """The certified-training term (see ``TrainConfig.box_weight``) at ``cfg.box_samples``
    random steps of a batch: ``inputs (B, T, n_events)``, ``projected (B, command_dim)``,
    ``hidden (B, T, hidden)``, ``start (B, hidden)`` or None (``x_init``), ``targets (B, T)``.

    Interval arithmetic through the cell as :func:`teamdfa.verify._bounds.interval_step`
    does it (without the rounding margins: this is a training signal, not a proof)."""
    batch, steps, _ = inputs.shape
    step_inputs, previous = _step_pairs(model, inputs, projected, hidden, start)
    pick = rng.integers(0, batch * steps, size=min(cfg.box_samples, batch * steps))
    pick = torch.as_tensor(pick, device=previous.device)
    x, target = previous.reshape(batch * steps, -1)[pick], targets.reshape(-1)[pick]
    u = step_inputs.reshape(batch * steps, -1)[pick]
    lo, hi = _box_image(model, x, u, cfg.box_radius)
    center, radius = (hi + lo) / 2, (hi - lo) / 2
    # Worst-case logit of every class against the target's over the image box.
    w, b = model.decoder.weight, model.decoder.bias
    diff = w.unsqueeze(0) - w[target].unsqueeze(1)  # (S, C, H): w_c - w_t
    worst = (diff * center.unsqueeze(1)).sum(-1) + (diff.abs() * radius.unsqueeze(1)).sum(-1)
    worst = worst + (b.unsqueeze(0) - b[target].unsqueeze(1))
    margin_loss = nn.functional.cross_entropy(worst, target)
    eps = cfg.box_radius
    growth = torch.relu(radius - cfg.box_rate * eps).sum(-1).mean() / eps
    return margin_loss + growth


def _box_image(model: Distiller, x, u, eps: float):
    """Interval image ``(lo, hi)``, each ``(S, hidden)``, of one GRU step over the boxes
    ``[x - eps, x + eps]`` (``x (S, hidden)``) at exact step inputs ``u (S, n_events +
    command_dim)``: :func:`teamdfa.verify._bounds.interval_step`'s enclosure, differentiable
    and without rounding margins."""
    gru, size = model.gru, model.config.hidden
    gi = nn.functional.linear(u, gru.weight_ih_l0, gru.bias_ih_l0)
    gh = nn.functional.linear(x, gru.weight_hh_l0, gru.bias_hh_l0)
    spread = eps * gru.weight_hh_l0.abs().sum(-1)  # (3H,) half-width of W_hh over the box
    gh_lo, gh_hi = gh - spread, gh + spread
    gates_lo = torch.sigmoid(gi[:, : 2 * size] + gh_lo[:, : 2 * size])
    gates_hi = torch.sigmoid(gi[:, : 2 * size] + gh_hi[:, : 2 * size])
    r_lo, z_lo = gates_lo.chunk(2, dim=-1)
    r_hi, z_hi = gates_hi.chunk(2, dim=-1)
    corners = torch.stack([r_lo * gh_lo[:, 2 * size :], r_lo * gh_hi[:, 2 * size :],
                           r_hi * gh_lo[:, 2 * size :], r_hi * gh_hi[:, 2 * size :]])  # fmt: skip
    n_lo = torch.tanh(corners.amin(0) + gi[:, 2 * size :])
    n_hi = torch.tanh(corners.amax(0) + gi[:, 2 * size :])
    x_lo, x_hi = x - eps, x + eps
    lo = torch.minimum((1 - z_lo) * n_lo + z_lo * x_lo, (1 - z_hi) * n_lo + z_hi * x_lo)
    hi = torch.maximum((1 - z_lo) * n_hi + z_lo * x_hi, (1 - z_hi) * n_hi + z_hi * x_hi)
    return lo, hi


def _jacobian(model: Distiller, inputs, previous):
    """The exact one-step Jacobians ``d x_k / d x_{k-1}``, ``(S, hidden, hidden)``, at
    step inputs ``(S, n_events + command_dim)`` and states ``previous (S, hidden)``."""
    reset, update, candidate = model.gates(inputs, previous)
    w_r, w_z, w_n = model.gru.weight_hh_l0.chunk(3, dim=0)
    h_n = nn.functional.linear(previous, w_n, model.gru.bias_hh_l0.chunk(3)[2])
    # x_k = (1 - z) n + z x:  J = diag(z) + diag((x - n) z') W_z + diag((1 - z) n') dn
    d_update = ((previous - candidate) * update * (1 - update)).unsqueeze(-1) * w_z
    d_pre = reset.unsqueeze(-1) * w_n + (h_n * reset * (1 - reset)).unsqueeze(-1) * w_r
    d_candidate = ((1 - update) * (1 - candidate.pow(2))).unsqueeze(-1) * d_pre
    return torch.diag_embed(update) + d_update + d_candidate


class _Batch(NamedTuple):
    """One minibatch part, numpy arrays: ``events``, ``targets``, ``keep``, ``states``
    ``(B, T)``; ``command``, ``task`` ``(B,)``."""

    events: np.ndarray
    targets: np.ndarray
    keep: np.ndarray
    command: np.ndarray
    task: np.ndarray
    states: np.ndarray
    prefix: np.ndarray
    """``(B, P)`` events run before ``events`` without gradient (``P`` may be 0)."""
    prefix_keep: np.ndarray


def _curriculum_length(cfg, data: Dataset, rng, step) -> int:
    """A fresh walk length, uniform up to a longest length that grows with ``step``."""
    ramp = min(1.0, step / max(1.0, cfg.curriculum_fraction * cfg.steps))
    longest = max(data.length, round(data.length + ramp * (cfg.max_length - data.length)))
    return int(rng.integers(data.length, longest + 1))


def _fresh_walks(
    cfg, data: Dataset, rng, step, train_commands, *, n=None, relevant=None, length=None
):
    """A curriculum batch of ``n`` walks (default ``fresh_batch_size``) whose length grows
    with ``step`` (or is ``length``); ``relevant``: share of relevant events (default: the
    dataset's)."""
    if length is None:
        length = _curriculum_length(cfg, data, rng, step)
    n = cfg.fresh_batch_size if n is None else n
    if relevant is None:
        relevant = float(data.manifest["config"].get("relevant_fraction", 0.5))
    task = rng.integers(0, data.n_tasks, size=n)
    prefix = int(rng.integers(0, cfg.burn_in + 1)) if cfg.burn_in > 0 else 0
    if cfg.anywhere_relevant_fraction > 0:
        anywhere = rng.random(n) < cfg.anywhere_relevant_fraction
        events = np.empty((n, prefix + length), dtype=np.int64)
        events[:, 0] = data.no_event
        start = data.walk.table[task, data.walk.initial[task], data.no_event]
        events[:, 1:] = _walk_events(
            data.walk, task, start, prefix + length - 1, rng, relevant, anywhere
        )
    else:  # D's distribution, with the random stream of earlier runs (resume-exact)
        events = random_walks(
            data.walk,
            task,
            n,
            prefix + length,
            no_event=data.no_event,
            rng=rng,
            relevant_fraction=relevant,
        )
    keep = rng.random(events.shape) >= cfg.event_drop_prob
    keep[:, 0] = True
    states, targets = data.walk.run(task, events, keep)
    command = _pick_commands(rng, train_commands, task)
    tail = slice(prefix, None)
    return _Batch(
        events[:, tail],
        targets[:, tail],
        keep[:, tail],
        command,
        task,
        states[:, tail],
        events[:, :prefix],
        keep[:, :prefix],
    )


def _walk_events(walk, task, start, length, rng, relevant, anywhere) -> np.ndarray:
    """``(n, length)`` events of walks from spec states ``start (n,)`` of tasks ``task
    (n,)``: each step is, with probability ``relevant``, a guided event (one that moves the
    current state; for rows where ``anywhere (n,)`` is True, one that moves the task from
    any state), else uniform over the alphabet (as :func:`random_walks`)."""
    n, n_events = len(task), walk.table.shape[2]
    states = np.arange(walk.table.shape[1])
    real = states[None, :] < walk.n_states[:, None]  # (n_tasks, max_states)
    moves = (walk.table != states[None, :, None]) & real[:, :, None]
    moves_anywhere = moves.any(1)[task]  # (n, n_events)
    events = np.empty((n, length), dtype=np.int64)
    q = np.asarray(start, dtype=np.int64).copy()
    rows = np.arange(n)
    for k in range(length):
        successors = walk.table[task, q]
        allowed = np.where(anywhere[:, None], moves_anywhere, successors != q[:, None])
        guided = np.where(allowed, rng.random((n, n_events)), -1.0).argmax(axis=1)
        uniform = rng.integers(0, n_events, size=n)
        use_guided = (rng.random(n) < relevant) & allowed.any(axis=1)
        events[:, k] = np.where(use_guided, guided, uniform)
        q = successors[rows, events[:, k]]
    return events


class HardWords(NamedTuple):
    """Known hard words (see :func:`load_hard_words`): ``events (n, L)`` int64 global event
    indices, ``"No event"`` first and right-padded; ``lengths (n,)`` (with that first step);
    ``task (n,)`` int64."""

    events: np.ndarray
    lengths: np.ndarray
    task: np.ndarray


def load_hard_words(path: str | Path, data: Dataset) -> HardWords:
    """Read hard words for ``TrainConfig.hard_words``.

    Args:
        path: a ``teamdfa verify --json`` report (its tasks' counterexamples that replayed on
            the GRU, and with ``--certify`` the words on which a certificate search met a
            wrong sub-task) or a JSON list of ``{"task": task id, "word": [event name, ...]}``.
        data: the dataset whose task ids and events the words name.

    Returns:
        The words as :class:`HardWords`.

    Raises:
        DatasetError: an unreadable file, an unknown task or event, a multi-hot letter, or
            no word at all.
    """
    import json

    try:
        raw = json.loads(Path(path).read_text())
    except (OSError, ValueError) as error:
        raise DatasetError(f"hard words {path}: cannot read JSON ({error})") from None
    if isinstance(raw, dict) and "tasks" in raw:  # a verification report
        report = raw
        try:
            raw = [
                {"task": t["task_id"], "word": list(t["counterexample"]["word"])}
                for t in report["tasks"]
                if t.get("counterexample") and t["counterexample"].get("replay_confirmed", True)
            ]
            # With --certify: the words on which a certificate search met a wrong sub-task.
            for r in (report.get("certification") or {}).get("results", []):
                raw += [{"task": r["task_id"], "word": list(w)}
                        for w in r.get("counterexamples", [])]  # fmt: skip
        except (KeyError, TypeError, AttributeError) as error:
            raise DatasetError(f"hard words {path}: malformed verify report ({error!r})") from None
    if not isinstance(raw, list):
        raise DatasetError(f"hard words {path}: expected a verify report or a list of words")
    task_index = {t: i for i, t in enumerate(data.task_ids)}
    event_index = {e: i for i, e in enumerate(data.event_names)}
    words, tasks = [], []
    for entry in raw:
        task, word = entry.get("task"), entry.get("word")
        if task not in task_index:
            raise DatasetError(f"hard words {path}: unknown task {task!r}")
        bad = [e for e in word if e not in event_index]
        if bad:
            raise DatasetError(
                f"hard words {path}: {bad[0]!r} (task {task}) is not one model event "
                f"(multi-hot letters are not supported)"
            )
        words.append([data.no_event] + [event_index[e] for e in word])
        tasks.append(task_index[task])
    if not words:
        raise DatasetError(f"hard words {path}: no word in the file")
    lengths = np.array([len(w) for w in words], dtype=np.int64)
    events = np.full((len(words), lengths.max()), data.no_event, dtype=np.int64)
    for i, w in enumerate(words):
        events[i, : len(w)] = w
    return HardWords(events, lengths, np.array(tasks, dtype=np.int64))


def _hard_word_walks(cfg, data: Dataset, rng, words: HardWords, train_commands):
    """``hard_words_batch_size`` rows from the known hard words, under random training
    commands (half the rows: the task's first one, the verifier's).

    A batch holds either short words (at most ``4 K`` steps), each continued by a fresh
    walk from the spec state it reaches to a common length (the longest picked word plus 0
    to ``K`` steps), or copies of one long word (a long-sequence counterexample), whose
    last ``K`` steps (and the walk after them) carry the gradient and the rest is a
    no-gradient prefix, as with ``burn_in``.
    """
    n = cfg.hard_words_batch_size
    long = words.lengths > 4 * data.length
    first = int(rng.integers(0, len(words.task)))
    if long[first]:
        pick = np.full(n, first)
    else:
        pick = rng.choice(np.flatnonzero(~long), size=n)
    task, lengths = words.task[pick], words.lengths[pick]
    total = int(lengths.max()) + int(rng.integers(0, data.length + 1))
    word_states, _ = data.walk.run(task, words.events[pick])
    reached = word_states[np.arange(n), lengths - 1]
    anywhere = rng.random(n) < cfg.anywhere_relevant_fraction
    relevant = float(data.manifest["config"].get("relevant_fraction", 0.5))
    continuation = _walk_events(
        data.walk, task, reached, max(1, total - int(lengths.min())), rng, relevant, anywhere
    )
    steps = np.arange(total)[None, :]
    inside = steps < lengths[:, None]
    from_word = np.take_along_axis(
        words.events[pick], np.minimum(steps, words.events.shape[1] - 1), axis=1
    )
    from_walk = np.take_along_axis(
        continuation, np.clip(steps - lengths[:, None], 0, continuation.shape[1] - 1), axis=1
    )
    events = np.where(inside, from_word, from_walk)
    states, targets = data.walk.run(task, events)
    command = _pick_commands(rng, train_commands, task)
    canonical = rng.random(n) < 0.5
    command = np.where(canonical, train_commands[0][task, 0], command)
    keep = np.ones(events.shape, dtype=bool)
    cut = int(lengths[0]) - data.length if long[first] else 0
    return _Batch(
        events[:, cut:],
        targets[:, cut:],
        keep[:, cut:],
        command,
        task,
        states[:, cut:],
        events[:, :cut],
        keep[:, :cut],
    )


def _drop_tokens(rng, tokens: torch.Tensor, mask: torch.Tensor, prob: float):
    """Token dropout: ``tokens (B, T, dim)``, ``mask (B, T)`` bool (real tokens first) ->
    the kept tokens moved to the front and their mask (at least one token kept a row)."""
    keep = mask & torch.as_tensor(rng.random(tuple(mask.shape)) >= prob, device=mask.device)
    first = mask.float().argmax(1)  # the first real token (index 0)
    none_left = ~keep.any(1)
    keep[none_left, first[none_left]] = True
    order = torch.sort((~keep).to(torch.int8), dim=1, stable=True).indices
    moved = tokens.gather(1, order.unsqueeze(-1).expand_as(tokens))
    return moved, keep.gather(1, order)


def _encode_parts(cfg, data, rng, model, parts, tensors, train_commands) -> torch.Tensor:
    """The projected commands of every row of ``parts``, concatenated (one encoder call;
    the token encoder runs once per distinct command unless tokens are dropped)."""
    commands, tokens, token_mask = tensors
    device = commands.device
    vectors = torch.cat(
        [
            _augment_commands(cfg, data, rng, commands, p.command, p.task, train_commands)
            for p in parts
        ]
    )
    rows = torch.as_tensor(np.concatenate([p.command for p in parts]), device=device)
    if tokens is None or cfg.token_drop_prob <= 0:
        return model.encode_command(vectors, tokens, token_mask, rows=rows)
    kept, kept_mask = _drop_tokens(rng, tokens[rows], token_mask[rows], cfg.token_drop_prob)
    return model.encode_command(vectors, kept, kept_mask)


def _forward_parts(model: Distiller, parts, projected: torch.Tensor, *, waste: float = 0.25):
    """Run the parts in as few GRU calls as padding allows, and split the results again.

    The GRU's time loop is sequential, so one call of ``B`` rows costs much less than one
    call per part; parts whose lengths are within ``waste`` of each other share a call,
    the shorter ones padded with all-zero inputs at the end (which cannot change their
    earlier steps). The dataset's K-step rows and the longer curriculum walks go apart.

    Returns, per part, ``(projected, inputs, start, logits, hidden)``: its rows of the
    projected commands, its ``(B, T, n_events)`` inputs, its start state (``None``: the
    model's ``x_init``; else the state after its prefix) and its outputs over its own
    ``T`` steps.
    """
    device = projected.device
    bounds = np.cumsum([0] + [len(p.task) for p in parts])
    inputs, starts = [], []
    for part, lo, hi in zip(parts, bounds[:-1], bounds[1:], strict=True):
        x = model.one_hot(torch.as_tensor(part.events, device=device))
        inputs.append(x * torch.as_tensor(part.keep, device=device).unsqueeze(-1))
        starts.append(_after_prefix(model, part, projected[lo:hi].detach()))
    groups: list[list[int]] = []
    for i in sorted(range(len(parts)), key=lambda i: -inputs[i].shape[1]):
        if groups and inputs[i].shape[1] >= (1 - waste) * inputs[groups[-1][0]].shape[1]:
            groups[-1].append(i)
        else:
            groups.append([i])
    results: list[tuple] = [()] * len(parts)
    for group in groups:
        longest = inputs[group[0]].shape[1]
        rows = torch.cat([torch.arange(bounds[i], bounds[i + 1]) for i in group]).to(device)
        initial = [
            model.initial_state.expand(len(parts[i].task), -1) if starts[i] is None else starts[i]
            for i in group
        ]
        padded = [
            nn.functional.pad(inputs[i], (0, 0, 0, longest - inputs[i].shape[1])) for i in group
        ]
        logits, hidden = model(
            torch.cat(padded), None, torch.cat(initial), projected=projected[rows]
        )
        offset = 0
        for i in group:
            n, length = len(parts[i].task), inputs[i].shape[1]
            rows_i = slice(offset, offset + n)
            offset += n
            results[i] = (
                projected[bounds[i] : bounds[i + 1]],
                inputs[i],
                starts[i],
                logits[rows_i, :length],
                hidden[rows_i, :length],
            )
    return results


@torch.no_grad()
def _after_prefix(model: Distiller, part: _Batch, projected: torch.Tensor):
    """The hidden state after ``part.prefix`` (``None``: no prefix, start at ``x_init``)."""
    if part.prefix.shape[1] == 0:
        return None
    device = projected.device
    inputs = model.one_hot(torch.as_tensor(part.prefix, device=device))
    inputs = inputs * torch.as_tensor(part.prefix_keep, device=device).unsqueeze(-1)
    return model(inputs, None, projected=projected)[1][:, -1]


@torch.no_grad()
def _mine(
    cfg, model: Distiller, data: Dataset, rng, step, train_commands, tensors, length=None
) -> _Batch:
    """The walks of one mining round that ``model`` gets wrong (any step)."""
    commands, tokens, token_mask = tensors
    walks = _fresh_walks(
        cfg,
        data,
        rng,
        step,
        train_commands,
        n=cfg.mine_walks,
        relevant=float(rng.uniform(0.1, 0.9)),
        length=length,
    )
    model.eval()
    device = commands.device
    command = torch.as_tensor(walks.command, device=device)
    projected = model.encode_command(commands[command], tokens, token_mask, rows=command)
    wrong = np.zeros(len(walks.task), dtype=bool)
    chunk = rows_per_pass(model, walks.events.shape[1], len(wrong))  # bounded logits
    for lo in range(0, len(wrong), chunk):
        part = _Batch(*(field[lo : lo + chunk] for field in walks))
        inputs = model.one_hot(torch.as_tensor(part.events, device=device))
        inputs = inputs * torch.as_tensor(part.keep, device=device).unsqueeze(-1)
        mb_projected = projected[lo : lo + chunk]
        start = _after_prefix(model, part, mb_projected)
        logits, _ = model(inputs, None, start, projected=mb_projected)
        wrong[lo : lo + chunk] = (logits.argmax(-1).cpu().numpy() != part.targets).any(1)
    return _Batch(*(field[wrong] for field in walks))


class _HardBuffer:
    """Mined sequences, in chunks of one length each; oldest chunks dropped first."""

    FIELDS = _Batch._fields

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.chunks: list[_Batch] = []

    def __len__(self) -> int:
        return sum(len(c.task) for c in self.chunks)

    def add(self, batch: _Batch) -> None:
        if len(batch.task) == 0 or self.capacity <= 0:
            return
        self.chunks.append(_Batch(*(f[: self.capacity] for f in batch)))
        while len(self) > self.capacity:
            self.chunks.pop(0)

    def sample(self, rng, n: int) -> _Batch:
        sizes = np.array([len(c.task) for c in self.chunks], dtype=np.float64)
        chunk = self.chunks[int(rng.choice(len(sizes), p=sizes / sizes.sum()))]
        rows = rng.integers(0, len(chunk.task), size=n)
        return _Batch(*(f[rows] for f in chunk))

    def to_aux(self) -> dict[str, torch.Tensor]:
        return {
            f"hard.{i}.{name}": torch.from_numpy(np.ascontiguousarray(value))
            for i, chunk in enumerate(self.chunks)
            for name, value in zip(self.FIELDS, chunk, strict=True)
        }

    @classmethod
    def from_aux(cls, capacity: int, aux: dict[str, torch.Tensor]) -> _HardBuffer:
        buffer = cls(capacity)
        n_chunks = len({k.split(".")[1] for k in aux if k.startswith("hard.")})
        for i in range(n_chunks):
            fields = [aux[f"hard.{i}.{f}"].numpy() for f in cls.FIELDS]
            buffer.chunks.append(_Batch(*fields))
        return buffer


def _spread(hidden: torch.Tensor, groups: np.ndarray) -> torch.Tensor:
    """Mean squared distance of ``hidden (B, T, H)`` rows to their group's mean; ``groups
    (B, T)`` int ids."""
    flat = hidden.reshape(-1, hidden.shape[-1])
    _, inverse = np.unique(groups.reshape(-1), return_inverse=True)
    index = torch.as_tensor(inverse, device=hidden.device)
    n_groups = int(inverse.max()) + 1
    sums = torch.zeros(n_groups, flat.shape[1], dtype=flat.dtype, device=flat.device)
    sums = sums.index_add(0, index, flat)
    counts = torch.bincount(index, minlength=n_groups).to(flat.dtype).unsqueeze(1)
    means = sums / counts
    return (flat - means[index]).pow(2).sum(-1).mean()


def _pick_commands(rng, train_commands, task: np.ndarray) -> np.ndarray:
    """One random training command per row of ``task``; ``train_commands`` is the padded
    ``(table (n_tasks, max_commands), counts (n_tasks,))`` pair."""
    table, counts = train_commands
    return table[task, (rng.random(len(task)) * counts[task]).astype(np.int64)]


def _command_pool(rng, train_commands, k: int) -> tuple[np.ndarray, np.ndarray]:
    """``k`` training commands of each task drawn without replacement (all of a task with
    fewer), as a padded ``(table, counts)`` pair like ``train_commands``."""
    table, counts = train_commands
    order = np.argsort(
        rng.random(table.shape) + (np.arange(table.shape[1]) >= counts[:, None]), axis=1
    )
    chosen = np.minimum(counts, k)
    return np.take_along_axis(table, order[:, :k], axis=1), chosen


def _augment_commands(cfg, data, rng, commands, mb_command, mb_task, train_commands):
    vectors = commands[mb_command]
    if cfg.command_mix_prob > 0:
        partner = _pick_commands(rng, train_commands, mb_task)
        weight = rng.random(len(mb_command)) * (rng.random(len(mb_command)) < cfg.command_mix_prob)
        weight_t = torch.as_tensor(weight, dtype=vectors.dtype, device=vectors.device)[:, None]
        vectors = (1 - weight_t) * vectors + weight_t * commands[partner]
    if cfg.command_noise > 0:
        noise = rng.standard_normal(vectors.shape).astype(np.float32) * cfg.command_noise
        vectors = vectors + torch.as_tensor(noise, dtype=vectors.dtype, device=vectors.device)
    return vectors


def _command_table(data: Dataset) -> tuple[np.ndarray, np.ndarray]:
    per_task = [data.train_commands(t) for t in range(data.n_tasks)]
    counts = np.array([len(c) for c in per_task], dtype=np.int64)
    table = np.zeros((data.n_tasks, max(counts.max(), 1)), dtype=np.int64)
    for t, commands in enumerate(per_task):
        table[t, : len(commands)] = commands
    return table, counts


def _total_steps(parts) -> int:
    return sum(p.targets.size for p in parts)


def _validation_batches(cfg: TrainConfig, data: Dataset):
    """Fixed validation sets: D's val split and long walks (own seed, train commands)."""
    rows = data.indices("val")
    batches = {"val": (data.events[rows], data.subtasks[rows], data.command[rows])}
    if cfg.val_long_factor > 0 and cfg.val_long_per_task > 0:
        rng = np.random.default_rng([cfg.seed, 7919])
        length = data.length * cfg.val_long_factor
        events, targets, command = [], [], []
        for t in range(data.n_tasks):
            walks = random_walks(
                data.walk,
                t,
                cfg.val_long_per_task,
                length,
                no_event=data.no_event,
                rng=rng,
                relevant_fraction=float(data.manifest["config"].get("relevant_fraction", 0.5)),
            )
            events.append(walks)
            targets.append(data.walk.run(np.full(len(walks), t), walks)[1])
            command.append(rng.choice(data.train_commands(t), size=len(walks)))
        batches["val_long"] = tuple(np.concatenate(x) for x in (events, targets, command))
    return batches


@torch.no_grad()
def _validate(model, data: Dataset, batches) -> tuple[int, int, int, int]:
    """Right and validated sequences of the ``val`` and ``val_long`` batches."""
    scores = {}
    for name, (events, targets, command) in batches.items():
        if len(events) == 0:
            continue
        correct = predict(model, data, events, command) == targets
        scores[name] = (int(correct.all(1).sum()), len(events))
    return (*scores.get("val", (0, 0)), *scores.get("val_long", (0, 0)))


def _save(output, model, optimizer, rng, cfg, step, history, good_streak, probe, hard) -> None:
    save_model(model, output, train_config=cfg)
    save_training_state(
        output,
        step=step,
        optimizer=optimizer,
        numpy_rng=rng,
        extra={"history": history, "good_streak": good_streak},
        aux={f"probe.{k}": v for k, v in probe.state_dict().items()} | hard.to_aux(),
    )


def _check_vocabulary(config: DistillerConfig, data: Dataset) -> None:
    if config.events != data.event_names or config.subtasks != data.subtask_names:
        raise CheckpointError(
            "<model>", "the model's events/sub-tasks differ from the dataset's vocabulary"
        )
    if config.embed_dim != data.embed_dim:
        raise CheckpointError(
            "<model>", f"model embed_dim {config.embed_dim} != dataset {data.embed_dim}"
        )
    if config.reads_tokens and data.command_tokens is None:
        raise CheckpointError(
            "<model>", f"the {config.command_encoder!r} encoder needs a dataset with tokens"
        )


def _optional(array, device):
    return None if array is None else torch.as_tensor(array, device=device)


def _install_sigint(flag: threading.Event) -> Callable[[], None]:
    """SIGINT sets ``flag`` (the loop saves and stops at the step boundary)."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    previous = signal.getsignal(signal.SIGINT)

    def handler(signum, frame):
        if flag.is_set():  # a second Ctrl-C: stop at once
            signal.signal(signal.SIGINT, previous)
            raise KeyboardInterrupt
        flag.set()

    signal.signal(signal.SIGINT, handler)
    return lambda: signal.signal(signal.SIGINT, previous)


class _Progress:
    """A rich progress bar with ETA, loss and sequence accuracy; a no-op when disabled."""

    def __init__(self, total: int, *, enabled: bool, start: int = 0) -> None:
        self._bar = None
        if not enabled:
            return
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeRemainingColumn,
        )

        self._bar = Progress(
            TextColumn("distill"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeRemainingColumn(),
            TextColumn("{task.fields[info]}"),
            console=Console(stderr=True),
        )
        self._bar.start()
        self._task = self._bar.add_task("distill", total=total, completed=start, info="")
        self._note = self._stats = ""

    def update(self, step: int, *, loss: float, seq: float) -> None:
        if self._bar is not None and (step % 10 == 0):
            self._stats = f"loss {loss:.4f} seq {seq:.3f}"
            self._bar.update(self._task, completed=step, info=f"{self._stats} {self._note}")

    def note(self, text: str) -> None:
        """Show ``text`` after the loss, now and until the next note."""
        self._note = text
        if self._bar is not None:
            self._bar.update(self._task, info=f"{self._stats} {text}".strip())

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()


def _asdict(cfg: TrainConfig) -> dict[str, Any]:
    return dataclasses.asdict(cfg)
