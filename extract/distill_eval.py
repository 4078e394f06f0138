"""Evaluating a distiller against the automata of its dataset (paper, Sec. V-A, Table II).

Measures, per task and overall: step accuracy and sequence accuracy (every step right) on
each split of dataset D; length generalization on fresh walks ``10x`` / ``100x`` longer
than training; event-drop robustness (each event bit dropped with ``p = 0.2``: the input
becomes all-zero and the ground truth is the DFA run on the perturbed word, i.e. a dropped
event is no event); and initial-state correctness from the command alone (step 0,
``"No event"``) for every training and held-out command; the held-out paraphrases with a
wrong walk, by name (``EvalReport.misread_commands``). :func:`plot_rollouts` draws the
paper's "rollouts of the same RNN" figure.

Examples:
    >>> from teamdfa.automata.dfa import DFA
    >>> from teamdfa.extract.compile import compile_dfas
    >>> from teamdfa.extract.dataset import DatasetConfig, TaskSpec, build_dataset, _ToyEmbedder
    >>> dfa = DFA.from_dict({"find": {"Blue": "goal"}, "goal": {}},
    ...                     events=["Blue", "No event"], initial="find")
    >>> data = build_dataset([TaskSpec("t0", dfa, commands=("find blue",))],
    ...                      DatasetConfig(sequences_per_task=20, length=5, heldout_per_task=0),
    ...                      embedder=_ToyEmbedder())
    >>> model = compile_dfas([dfa], None, events=data.event_names, embed_dim=16)
    >>> report = evaluate(model, data, EvalConfig(long_factors=(10,), long_per_task=3))
    >>> report.splits["test"]["seq_acc"], report.length["10"]["seq_acc"]
    (1.0, 1.0)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .dataset import SPLITS, Dataset, random_walks
from .model import Distiller
from .runtime import torch_threads

__all__ = ["EvalConfig", "EvalReport", "evaluate", "plot_rollouts", "predict", "rollout"]

#: Most logits (batch x steps x sub-tasks) one forward pass of :func:`predict` holds: a
#: 1,000-task library has ~3,000 sub-task classes, and its 100x-length walks would
#: otherwise ask for tens of GB at once.
_LOGIT_BUDGET = 1 << 26

#: Commands whose similarities to all the others :func:`_confusable` holds at once.
_SIMILARITY_ROWS = 1024


def rows_per_pass(model: Distiller, steps: int, batch_size: int = 1024) -> int:
    """Rows of ``steps`` steps one forward pass may take within the logit budget (at
    most ``batch_size``, at least 1)."""
    per_row = max(1, steps * len(model.config.subtasks))
    return max(1, min(batch_size, _LOGIT_BUDGET // per_row))


@dataclass(frozen=True)
class EvalConfig:
    """Settings of :func:`evaluate`."""

    long_factors: tuple[int, ...] = (10, 100)
    """Length generalization: fresh walks this many times longer than K."""
    long_per_task: int = 20
    """Fresh long walks per task and factor."""
    drop_prob: float = 0.2
    """Event-drop robustness: probability of dropping each event bit (test split)."""
    seed: int = 12345
    """Seed of the fresh walks and the drops (independent of training)."""
    batch_size: int = 1024
    """Sequences per forward pass."""
    threads: int = 2
    """``torch.set_num_threads`` while evaluating."""
    confusable_cosine: float = 0.98
    """Report task pairs with two commands at least this similar (pooled embeddings)."""


@dataclass
class EvalReport:
    """Results of :func:`evaluate` (all accuracies in [0, 1])."""

    parameters: int
    splits: dict[str, dict[str, Any]]
    length: dict[str, dict[str, Any]]
    event_drop: dict[str, Any]
    initial: dict[str, Any]
    worst_tasks: list[tuple[str, str, float]] = field(default_factory=list)
    misread_commands: list[dict[str, Any]] = field(default_factory=list)
    """The held-out paraphrases some of whose walks fail, worst first: ``task``,
    ``command`` (its text), ``seq_acc`` over its walks and ``n`` walks. A paraphrase
    the encoder reads as another task fails on most of its walks: add commands like it
    to the training set, or rephrase it."""
    confusable: list[dict[str, Any]] = field(default_factory=list)
    """Task pairs whose pooled command embeddings nearly coincide (cosine >=
    ``EvalConfig.confusable_cosine``, e.g. commands that differ only by word order), with
    each task's test sequence accuracy."""

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    def summary(self) -> str:
        """A human table of the headline numbers."""
        lines = [f"parameters: {self.parameters:,}", "split        step_acc   seq_acc   n"]
        for name, s in self.splits.items():
            lines.append(f"{name:<12} {s['step_acc']:.5f}  {s['seq_acc']:.5f}  {s['n']}")
        for factor, s in self.length.items():
            first = s.get("median_first_error")
            extra = f"  median first error at step {first}" if first is not None else ""
            lines.append(
                f"{'x' + factor + ' length':<12} {s['step_acc']:.5f}  {s['seq_acc']:.5f}  "
                f"{s['n']}{extra}"
            )
        d = self.event_drop
        lines.append(
            f"{'drop p=' + str(d['p']):<12} {d['step_acc']:.5f}  {d['seq_acc']:.5f}  {d['n']}"
        )
        i = self.initial
        val = f", validation {i['val_commands']:.4f}" if "val_commands" in i else ""
        lines.append(
            f"initial sub-task from the command alone: train {i['train_commands']:.4f}{val}, "
            f"held-out {i['heldout_commands']:.4f}"
        )
        for pair in self.confusable[:12]:
            lines.append(
                f"  near-identical commands (cos {pair['max_cosine']:.3f}): {pair['tasks'][0]} "
                f"{pair['test_seq_acc'][0]:.4f} / {pair['tasks'][1]} {pair['test_seq_acc'][1]:.4f}"
            )
        for split, task, acc in self.worst_tasks[:8]:
            lines.append(f"  weakest: {split} {task} seq_acc {acc:.4f}")
        for c in self.misread_commands[:8]:
            lines.append(
                f"  misread: heldout {c['task']} seq_acc {c['seq_acc']:.2f} over "
                f"{c['n']} walks: {c['command']!r}"
            )
        return "\n".join(lines)


@torch.no_grad()
def predict(
    model: Distiller,
    data: Dataset,
    events: np.ndarray,
    command: np.ndarray,
    *,
    keep: np.ndarray | None = None,
    batch_size: int = 1024,
) -> np.ndarray:
    """Decoded sub-task classes.

    Args:
        events: ``(N, T)`` global event indices.
        command: ``(N,)`` command indices into ``data.command_embeddings``.
        keep: optional ``(N, T)`` bool; False steps are fed as all-zero (dropped) inputs.

    Returns:
        ``(N, T)`` int64 predicted sub-task classes.
    """
    batch_size = rows_per_pass(model, events.shape[1], batch_size)
    model.eval()
    dtype = model.decoder.weight.dtype
    device = model.decoder.weight.device
    commands = torch.as_tensor(data.command_embeddings, dtype=dtype, device=device)
    tokens = mask = None
    if data.command_tokens is not None and model.config.reads_tokens:
        # kept in their storage dtype (float16: no float32 copy of the whole table); the
        # encoder converts the rows of each pass
        tokens = torch.as_tensor(data.command_tokens, device=device)
        mask = torch.as_tensor(data.command_token_mask, device=device)
    out = np.empty(events.shape, dtype=np.int64)
    for start in range(0, len(events), batch_size):
        rows = slice(start, start + batch_size)
        mb_command = torch.as_tensor(command[rows], dtype=torch.long, device=device)
        mb_inputs = model.one_hot(torch.as_tensor(events[rows], device=device))
        if keep is not None:
            mb_inputs = mb_inputs * torch.as_tensor(keep[rows], device=device).unsqueeze(-1)
        # rows=: the token encoder runs once per distinct command of the chunk
        projected = model.encode_command(commands[mb_command], tokens, mask, rows=mb_command)
        logits, _ = model(mb_inputs, None, projected=projected)
        out[rows] = logits.argmax(-1).cpu().numpy()
    return out


@torch.no_grad()
def rollout(
    model: Distiller, word: Sequence[str], command: np.ndarray | torch.Tensor
) -> tuple[str, ...]:
    """Sub-task names decoded on ``word`` (event names; ``"No event"`` first, by
    convention) for one command embedding ``(embed_dim,)``."""
    dtype = model.decoder.weight.dtype
    index = [model.config.events.index(e) for e in word]
    inputs = model.one_hot(torch.tensor([index]))
    command = torch.as_tensor(np.asarray(command), dtype=dtype).reshape(1, -1)
    logits, _ = model(inputs, command)
    return tuple(model.config.subtasks[c] for c in logits.argmax(-1)[0].tolist())


def evaluate(model: Distiller, data: Dataset, cfg: EvalConfig = EvalConfig()) -> EvalReport:
    """All the measurements of the module docstring."""
    with torch_threads(cfg.threads):
        return _evaluate(model, data, cfg)


def _evaluate(model: Distiller, data: Dataset, cfg: EvalConfig) -> EvalReport:
    rng = np.random.default_rng(cfg.seed)
    splits, misread = {}, []
    for name in SPLITS:
        rows = data.indices(name)
        if len(rows) == 0:
            continue
        pred = predict(
            model, data, data.events[rows], data.command[rows], batch_size=cfg.batch_size
        )
        correct = pred == data.subtasks[rows]
        splits[name] = _scores(correct, data.task[rows], data.task_ids)
        if name == "heldout":  # test walks reuse training commands, a few walks each
            misread = _misread(data, correct.all(1), data.command[rows])

    relevant = float(data.manifest["config"].get("relevant_fraction", 0.5))
    length = {}
    for factor in cfg.long_factors:
        steps = data.length * factor
        events, task, command = _fresh(data, rng, cfg.long_per_task, steps, relevant)
        _, truth = data.walk.run(task, events)
        correct = predict(model, data, events, command, batch_size=cfg.batch_size) == truth
        scores = _scores(correct, task, data.task_ids)
        wrong = ~correct.all(1)
        first = np.argmin(correct[wrong], axis=1) if wrong.any() else np.array([])
        scores["median_first_error"] = int(np.median(first)) if len(first) else None
        scores["length"] = steps
        length[str(factor)] = scores

    rows = data.indices("test")
    keep = rng.random(data.events[rows].shape) >= cfg.drop_prob
    keep[:, 0] = True  # step 0 is the command's "No event", not an observed event
    keep |= data.events[rows] == data.no_event
    _, truth = data.walk.run(data.task[rows], data.events[rows], keep)
    pred = predict(model, data, data.events[rows], data.command[rows], keep=keep)
    drop = _scores(pred == truth, data.task[rows], data.task_ids)
    drop["p"] = cfg.drop_prob

    initial = _initial(model, data, cfg)
    worst = sorted(
        (
            (split, task, s["seq_acc"])
            for split, block in list(splits.items()) + [(f"x{k}", v) for k, v in length.items()]
            for task, s in block["per_task"].items()
            if s["seq_acc"] < 1.0
        ),
        key=lambda item: item[2],
    )
    return EvalReport(
        misread_commands=sorted(misread, key=lambda c: c["seq_acc"]),
        confusable=_confusable(data, splits.get("test"), cfg.confusable_cosine),
        parameters=model.parameter_count(),
        splits=splits,
        length=length,
        event_drop=drop,
        initial=initial,
        worst_tasks=worst,
    )


def _fresh(data: Dataset, rng, per_task: int, steps: int, relevant: float):
    events, task, command = [], [], []
    for t in range(data.n_tasks):
        events.append(
            random_walks(
                data.walk,
                t,
                per_task,
                steps,
                no_event=data.no_event,
                rng=rng,
                relevant_fraction=relevant,
            )
        )
        task.append(np.full(per_task, t))
        command.append(rng.choice(data.train_commands(t), size=per_task))
    return np.concatenate(events), np.concatenate(task), np.concatenate(command)


def _misread(data: Dataset, right: np.ndarray, command: np.ndarray) -> list[dict[str, Any]]:
    """The commands with a wrong sequence among their walks (``right (N,)`` bool per walk,
    ``command (N,)`` its command index)."""
    walks = np.bincount(command, minlength=len(data.command_texts))
    good = np.bincount(command, weights=right, minlength=len(data.command_texts))
    return [
        {
            "task": data.task_ids[data.command_task[c]],
            "command": data.command_texts[c],
            "seq_acc": float(good[c] / walks[c]),
            "n": int(walks[c]),
        }
        for c in np.flatnonzero((walks > 0) & (good < walks))
    ]


def _initial(model: Distiller, data: Dataset, cfg: EvalConfig) -> dict[str, Any]:
    n = len(data.command_texts)
    events = np.full((n, 1), data.no_event)
    pred = predict(model, data, events, np.arange(n), batch_size=cfg.batch_size)[:, 0]
    truth = data.walk.run(data.command_task, events)[1][:, 0]
    correct = pred == truth
    held = data.command_heldout
    val = np.zeros_like(held) if data.command_val is None else data.command_val
    train = ~held & ~val
    misses = [
        {"task": data.task_ids[data.command_task[c]], "command": data.command_texts[c]}
        for c in np.flatnonzero(~correct)
    ]
    scores = {
        "train_commands": float(correct[train].mean()) if train.any() else 1.0,
        "heldout_commands": float(correct[held].mean()) if held.any() else 1.0,
        "misses": misses,
    }
    if val.any():
        scores["val_commands"] = float(correct[val].mean())
    return scores


def _confusable(data: Dataset, test: dict | None, threshold: float) -> list[dict[str, Any]]:
    vectors = data.command_embeddings / np.maximum(
        np.linalg.norm(data.command_embeddings, axis=1, keepdims=True), 1e-12
    )
    owner = data.command_task
    pairs: dict[tuple[int, int], float] = {}
    # _SIMILARITY_ROWS commands against all at a time: the whole matrix of a 1,000-task
    # library's 26,000 commands would be 2.7 GB
    for lo in range(0, len(vectors), _SIMILARITY_ROWS):
        similarity = vectors[lo : lo + _SIMILARITY_ROWS] @ vectors.T
        a, b = np.nonzero(similarity >= threshold)
        across = owner[a + lo] < owner[b]
        for i, j in zip(a[across], b[across], strict=True):
            key = (int(owner[i + lo]), int(owner[j]))
            pairs[key] = max(pairs.get(key, -1.0), float(similarity[i, j]))
    per_task = (test or {}).get("per_task", {})
    out = []
    for (a, b), cosine in sorted(pairs.items(), key=lambda item: -item[1]):
        ids = (data.task_ids[a], data.task_ids[b])
        accs = tuple(per_task.get(i, {}).get("seq_acc", float("nan")) for i in ids)
        out.append({"tasks": ids, "max_cosine": cosine, "test_seq_acc": accs})
    return out


def _scores(correct: np.ndarray, task: np.ndarray, task_ids: Sequence[str]) -> dict[str, Any]:
    per_task = {}
    for t in np.unique(task):
        rows = task == t
        per_task[task_ids[t]] = {
            "step_acc": float(correct[rows].mean()),
            "seq_acc": float(correct[rows].all(1).mean()),
            "n": int(rows.sum()),
        }
    return {
        "step_acc": float(correct.mean()),
        "seq_acc": float(correct.all(1).mean()),
        "n": len(correct),
        "per_task": per_task,
    }


def plot_rollouts(
    model: Distiller,
    data: Dataset,
    path: str | Path,
    *,
    tasks: Sequence[int] | None = None,
    length: int = 16,
    seed: int = 0,
) -> Path:
    """Write a PNG: per task, the decoded sub-task (line) and the truth (dots) over a
    sequence of relevant and irrelevant events (x-axis labels), mismatches in red."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as error:  # pragma: no cover - an optional extra
        raise RuntimeError("plots need matplotlib: pip install 'teamdfa[report]'") from error
    tasks = list(range(min(data.n_tasks, 8))) if tasks is None else list(tasks)
    rng = np.random.default_rng(seed)
    fig, axes = plt.subplots(len(tasks), 1, figsize=(11, 2.2 * len(tasks)), squeeze=False)
    for ax, t in zip(axes[:, 0], tasks, strict=True):
        events = random_walks(
            data.walk, t, 1, length, no_event=data.no_event, rng=rng, relevant_fraction=0.4
        )
        command = np.array([data.train_commands(t)[0]])
        pred = predict(model, data, events, command)[0]
        truth = data.walk.run(np.array([t]), events)[1][0]
        states = data.walk.state_class[t, : data.walk.n_states[t]]
        classes = list(dict.fromkeys([*states.tolist(), *pred.tolist()]))
        y = {c: k for k, c in enumerate(classes)}
        steps = np.arange(length)
        ax.step(steps, [y[c] for c in pred], where="mid", lw=2, label="RNN")
        ax.scatter(steps, [y[c] for c in truth], s=18, c="k", zorder=3, label="DFA")
        bad = pred != truth
        if bad.any():
            ax.scatter(steps[bad], [y[c] for c in pred[bad]], marker="x", c="red", s=60, zorder=4)
        ax.set_yticks(
            range(len(classes)), [data.subtask_names[c][:28] for c in classes], fontsize=7
        )
        ax.set_xticks(steps, [data.event_names[e][:14] for e in events[0]], rotation=40, fontsize=7)
        ax.set_title(f"{data.task_ids[t]}: {data.command_texts[command[0]][:90]}", fontsize=8)
    axes[0, 0].legend(loc="upper left", fontsize=7)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
