"""CLI: ``teamdfa dataset build``, ``teamdfa distill``, ``teamdfa distill-eval``.

Heavy imports (torch, sentence-transformers) happen inside the handlers, so ``teamdfa
--help`` stays fast. Progress bars go to stderr; ``--json`` output to stdout.

Examples:
    >>> import argparse
    >>> parser = argparse.ArgumentParser(prog="teamdfa")
    >>> register(parser.add_subparsers(dest="command"))
    >>> args = parser.parse_args(["distill", "data/", "-o", "model/", "--hidden", "64"])
    >>> args.hidden, args.resume
    (64, False)
"""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``dataset``, ``distill`` and ``distill-eval`` to the ``teamdfa`` CLI."""
    dataset = subparsers.add_parser("dataset", help="build the distillation dataset D")
    dataset_sub = dataset.add_subparsers(dest="dataset_command", metavar="ACTION")
    dataset_sub.required = True
    build = dataset_sub.add_parser("build", help="random walks + embeddings for a task library")
    build.add_argument(
        "--library", default="builtin", help="'builtin' or 'procedural:N' (default: builtin)"
    )
    build.add_argument("-o", "--output", default="runs/dataset", help="output folder")
    build.add_argument("--embedder", default="minilm", choices=["minilm", "hashing"])
    build.add_argument(
        "--cache", default=".teamdfa-cache/embeddings", help="embedding cache folder ('' = none)"
    )
    build.add_argument("--sequences", type=int, default=None, help="L: walks per task")
    build.add_argument("--length", type=int, default=None, help="K: steps per walk")
    build.add_argument("--heldout", type=int, default=None, help="held-out walks per task")
    build.add_argument("--seed", type=int, default=None)
    build.add_argument("--tokens", action="store_true", help="store token embeddings too")
    build.add_argument(
        "--paraphrases", type=int, default=None, metavar="N",
        help="up to N synonym variants per training command (the library's synonym groups; "
        "never a held-out paraphrase; default 0)",
    )  # fmt: skip
    build.add_argument(
        "--val-paraphrases", type=int, default=None, metavar="K",
        help="set K of each task's commands apart as validation paraphrases: the val split "
        "(early stopping) is paired with them and training never sees them (default 0)",
    )  # fmt: skip
    build.add_argument(
        "--max-tokens", type=int, default=None,
        help="pad token embeddings to this many (default: the longest command; a longer "
        "command is an error, never cut)",
    )  # fmt: skip
    build.add_argument(
        "--token-dtype", choices=["float32", "float16"], default=None,
        help="storage of the token embeddings (float16: half the memory; default float32)",
    )  # fmt: skip
    build.add_argument("--no-progress", action="store_true")
    build.add_argument("--json", action="store_true", help="machine-readable output")
    build.set_defaults(handler=_dataset_build, json=False)
    # The shared --json is added by the main parser to top-level subcommands only.
    dataset.set_defaults(json=False)

    distill = subparsers.add_parser("distill", help="train the distiller GRU on a dataset")
    distill.add_argument("dataset", help="dataset folder (from 'teamdfa dataset build')")
    distill.add_argument("-o", "--output", required=True, help="model folder")
    distill.add_argument("--resume", action="store_true", help="continue from the checkpoint")
    distill.add_argument("--eval-only", action="store_true", help="evaluate MODEL, no training")
    distill.add_argument("--steps", type=int, default=None, help="maximum optimizer steps")
    distill.add_argument("--batch-size", type=int, default=None)
    distill.add_argument("--lr", type=float, default=None)
    distill.add_argument("--fresh-batch-size", type=int, default=None, help="curriculum walks")
    distill.add_argument("--max-length", type=int, default=None, help="longest curriculum walk")
    distill.add_argument("--stability-weight", type=float, default=None)
    distill.add_argument(
        "--saturation-weight", type=float, default=None, help="hidden-state saturation penalty"
    )
    distill.add_argument(
        "--contraction-weight", type=float, default=None, help="one-step Jacobian gain penalty"
    )
    distill.add_argument("--contraction-target", type=float, default=None)
    distill.add_argument(
        "--contraction-norm",
        choices=["random", "linf"],
        default=None,
        help="gain penalised: along a random direction, or the row sums of |J| (boxes)",
    )
    distill.add_argument(
        "--update-cap-weight", type=float, default=None, help="penalty on update gates z > cap"
    )
    distill.add_argument("--update-cap", type=float, default=None, help="its cap (default 0.8)")
    distill.add_argument(
        "--attractor-weight", type=float, default=None, help="per-state hidden spread penalty"
    )
    distill.add_argument(
        "--box-weight", type=float, default=None, help="certified-training (IBP) term weight"
    )
    distill.add_argument("--box-radius", type=float, default=None, help="its box half-width")
    distill.add_argument("--box-rate", type=float, default=None, help="image/box width allowed")
    distill.add_argument("--box-samples", type=int, default=None, help="its steps per batch")
    distill.add_argument("--mine-every", type=int, default=None, help="hard-example mining")
    distill.add_argument("--mine-walks", type=int, default=None, help="walks per mining round")
    distill.add_argument("--hard-batch-size", type=int, default=None, help="mined rows per batch")
    distill.add_argument(
        "--burn-in", type=int, default=None, help="longest no-gradient prefix of fresh walks"
    )
    distill.add_argument(
        "--anywhere-relevant",
        type=float,
        default=None,
        help="share of fresh/mined walks drawn like the verifier's words",
    )
    distill.add_argument(
        "--hard-words",
        default=None,
        metavar="FILE",
        help="JSON of known hard words (a 'teamdfa verify --json' report or a list)",
    )
    distill.add_argument(
        "--hard-words-batch-size", type=int, default=None, help="hard-word rows per batch"
    )
    distill.add_argument(
        "--token-drop", type=float, default=None, help="command token dropout probability"
    )
    distill.add_argument(
        "--init", default=None, metavar="MODEL", help="fine-tune: start from MODEL's weights"
    )
    distill.add_argument(
        "--freeze-command", action="store_true",
        help="train the GRU cell and decoder only (the command encoder stays as it is)",
    )  # fmt: skip
    distill.add_argument(
        "--command-pretrain", type=int, default=None, metavar="STEPS",
        help="first train the command encoder alone to tell the tasks apart (e.g. 300)",
    )  # fmt: skip
    distill.add_argument("--command-pretrain-lr", type=float, default=None)
    distill.add_argument(
        "--commands-per-task", type=int, default=None, metavar="K",
        help="each step's rows read K commands per task (faster token encoder; 0: all)",
    )  # fmt: skip
    distill.add_argument(
        "--command-contrast", type=float, default=None, metavar="WEIGHT",
        help="weight of the supervised contrastive term of the command pre-training "
        "(default 0: off)",
    )  # fmt: skip
    distill.add_argument("--saturation-warmup", type=float, default=None, help="ramp fraction")
    distill.add_argument("--curriculum", type=float, default=None, help="curriculum fraction")
    distill.add_argument("--warmup", type=float, default=None, help="lr warmup fraction")
    distill.add_argument("--eval-every", type=int, default=None, help="validation interval")
    distill.add_argument("--token-dim", type=int, default=None, help="token encoder size")
    distill.add_argument(
        "--token-heads", type=int, default=None, help="'attention' encoder heads (default 2)"
    )
    distill.add_argument("--command-noise", type=float, default=None)
    distill.add_argument("--command-mix", type=float, default=None, help="mixing probability")
    distill.add_argument("--seed", type=int, default=None)
    distill.add_argument("--threads", type=int, default=None)
    distill.add_argument(
        "--workers", type=int, default=None,
        help="data-parallel processes (2 on a 2-core machine: 1.2x faster than 2 threads)",
    )  # fmt: skip
    distill.add_argument("--time-limit", type=float, default=None, help="seconds")
    distill.add_argument("--hidden", type=int, default=None, help="GRU hidden size")
    distill.add_argument("--command-hidden", type=int, nargs="*", default=None)
    distill.add_argument("--command-dim", type=int, default=None)
    distill.add_argument(
        "--state-levels", type=int, default=None, metavar="L",
        help="round the hidden state to the grid k/L after every step (a power of two; "
        "a finite-state GRU that 'teamdfa verify --certify' can enumerate; with --init: "
        "quantize the fine-tuned model)",
    )  # fmt: skip
    distill.add_argument(
        "--encoder", choices=["mlp", "tokens", "attention"], default=None,  # model.COMMAND_ENCODERS
        help="command encoder (default: 'tokens' when the dataset has token embeddings; "
        "'attention' reads long commands faster)",
    )  # fmt: skip
    distill.add_argument("--plot", default=None, help="write the rollout figure (PNG)")
    distill.add_argument("--no-progress", action="store_true")
    distill.set_defaults(handler=_distill)

    evaluate = subparsers.add_parser("distill-eval", help="evaluate a distiller on a dataset")
    evaluate.add_argument("model", help="model folder")
    evaluate.add_argument("dataset", help="dataset folder")
    evaluate.add_argument("--plot", default=None, help="write the rollout figure (PNG)")
    evaluate.add_argument("--threads", type=int, default=2)
    evaluate.set_defaults(handler=_distill_eval)


# ---------------------------------------------------------------------- handlers
def _dataset_build(args: argparse.Namespace) -> int:
    from teamdfa.verify.cli import CommandError, emit, progress_bar

    from .dataset import DatasetConfig, build_dataset, save_dataset, task_specs_from_library

    tasks = _library(args.library, CommandError)
    overrides = {
        "sequences_per_task": args.sequences,
        "length": args.length,
        "heldout_per_task": args.heldout,
        "seed": args.seed,
        "max_tokens": args.max_tokens,
        "token_dtype": args.token_dtype,
        "paraphrases": args.paraphrases,
        "val_paraphrases": args.val_paraphrases,
    }
    config = DatasetConfig(
        **{k: v for k, v in overrides.items() if v is not None}, token_embeddings=args.tokens
    )
    embedder = _embedder(args.embedder, args.cache)
    bar = progress_bar("dataset", len(tasks), enabled=not args.no_progress)
    try:
        data = build_dataset(
            task_specs_from_library(tasks),
            config,
            embedder=embedder,
            progress=lambda done, total: bar.update(done),
        )
    finally:
        bar.close()
    folder = save_dataset(data, args.output)
    summary = {
        "output": str(folder),
        "tasks": data.n_tasks,
        "events": data.n_events,
        "subtasks": data.n_subtasks,
        "commands": len(data.command_texts),
        "paraphrases": sum(t["n_paraphrases"] for t in data.manifest["tasks"]),
        "val_paraphrases": sum(t["n_val_paraphrases"] for t in data.manifest["tasks"]),
        "counts": data.split_counts(),
        "embedder": data.manifest["embedder"],
    }
    emit(
        args,
        lambda: (
            f"wrote {folder}: {data.n_tasks} tasks, {data.n_events} events, "
            f"{data.n_subtasks} sub-tasks, splits {data.split_counts()}"
        ),
        summary,
    )
    return 0


def _distill(args: argparse.Namespace) -> int:
    _quiet_openmp()
    from teamdfa.verify.cli import CommandError, emit

    from .checkpoint import CheckpointError, load_model, read_checkpoint_json, write_metrics
    from .dataset import DatasetError, load_dataset
    from .distill import TrainConfig, TrainConfigError, model_config_for, train
    from .distill_eval import EvalConfig, evaluate, plot_rollouts
    from .peers import PeerError

    try:
        data = load_dataset(args.dataset)
        if args.eval_only:
            model = load_model(args.output)
            result = None
        else:
            overrides = {
                "steps": args.steps,
                "batch_size": args.batch_size,
                "lr": args.lr,
                "fresh_batch_size": args.fresh_batch_size,
                "max_length": args.max_length,
                "stability_weight": args.stability_weight,
                "saturation_weight": args.saturation_weight,
                "saturation_warmup_fraction": args.saturation_warmup,
                "contraction_weight": args.contraction_weight,
                "contraction_target": args.contraction_target,
                "contraction_norm": args.contraction_norm,
                "attractor_weight": args.attractor_weight,
                "update_cap_weight": args.update_cap_weight,
                "update_cap": args.update_cap,
                "box_weight": args.box_weight,
                "box_radius": args.box_radius,
                "box_rate": args.box_rate,
                "box_samples": args.box_samples,
                "mine_every": args.mine_every,
                "mine_walks": args.mine_walks,
                "hard_batch_size": args.hard_batch_size,
                "burn_in": args.burn_in,
                "anywhere_relevant_fraction": args.anywhere_relevant,
                "hard_words": args.hard_words,
                "hard_words_batch_size": args.hard_words_batch_size,
                "token_drop_prob": args.token_drop,
                "freeze_command": args.freeze_command or None,
                "command_pretrain_steps": args.command_pretrain,
                "command_pretrain_lr": args.command_pretrain_lr,
                "command_contrast_weight": args.command_contrast,
                "commands_per_task": args.commands_per_task,
                "curriculum_fraction": args.curriculum,
                "warmup_fraction": args.warmup,
                "eval_every": args.eval_every,
                "command_noise": args.command_noise,
                "command_mix_prob": args.command_mix,
                "seed": args.seed,
                "threads": args.threads,
                "workers": args.workers,
                "time_limit_s": args.time_limit,
            }
            base = TrainConfig()
            if args.resume:  # continue with the interrupted run's settings
                saved = read_checkpoint_json(args.output).get("train", {})
                known = {f.name for f in dataclasses.fields(TrainConfig)}
                base = TrainConfig(**{k: v for k, v in saved.items() if k in known})
            cfg = dataclasses.replace(
                base,
                **{k: v for k, v in overrides.items() if v is not None},
                progress=not args.no_progress,
            )
            shape = {
                "hidden": args.hidden,
                "command_hidden": None
                if args.command_hidden is None
                else tuple(args.command_hidden),
                "command_dim": args.command_dim,
                "command_encoder": args.encoder,
                "token_dim": args.token_dim,
                "token_heads": args.token_heads,
                "state_levels": args.state_levels,
            }
            shape = {k: v for k, v in shape.items() if v is not None}
            if args.encoder is None and data.command_tokens is not None:
                shape["command_encoder"] = "tokens"  # word order matters (1-first/2-first)
            try:
                model_config = model_config_for(data, **shape)
            except ValueError as error:  # a bad shape (e.g. --state-levels 3)
                raise CommandError(str(error)) from error
            result = train(
                cfg,
                data,
                model_config=model_config,
                output=args.output,
                resume=args.resume,
                init=args.init,
                state_levels=args.state_levels,
            )
            model = result.model
    except (CheckpointError, DatasetError, TrainConfigError, PeerError) as error:
        raise CommandError(str(error)) from error
    report = evaluate(model, data, EvalConfig(threads=args.threads or 2))
    metrics: dict[str, Any] = {"eval": report.to_json()}
    if result is not None:
        metrics["train"] = {
            "steps": result.steps,
            "wall_s": result.wall_s,
            "cpu_s": result.cpu_s,
            "stopped_early": result.stopped_early,
            "interrupted": result.interrupted,
            "val_seq": result.val_sequence_accuracy,
            "val_long_seq": result.val_long_sequence_accuracy,
            "history": result.history,
            "command_pretrain": result.command_pretrain,
        }
    write_metrics(args.output, metrics)
    if args.plot:
        plot_rollouts(model, data, args.plot)
    head = ""
    if result is not None:
        head = (
            f"trained {result.steps} steps in {result.wall_s:.1f} s "
            f"(CPU {result.cpu_s:.1f} s) "
            f"({_stop_reason(result)}); "
            f"{result.parameters:,} parameters -> {args.output}\n"
        )
    emit(args, lambda: head + report.summary(), metrics)
    return 0


def _distill_eval(args: argparse.Namespace) -> int:
    from teamdfa.verify.cli import CommandError, emit

    from .checkpoint import (
        METRICS_FILE,
        CheckpointError,
        load_model,
        read_checkpoint_json,
        write_metrics,
    )
    from .dataset import DatasetError, load_dataset
    from .distill_eval import EvalConfig, evaluate, plot_rollouts

    try:
        model = load_model(args.model)
        data = load_dataset(args.dataset)
    except (CheckpointError, DatasetError) as error:
        raise CommandError(str(error)) from error
    if model.config.events != data.event_names or model.config.subtasks != data.subtask_names:
        raise CommandError(f"{args.model}: the model's vocabulary differs from {args.dataset}'s")
    report = evaluate(model, data, EvalConfig(threads=args.threads))
    # Replace the "eval" section only: the training and verification sections stay.
    try:
        metrics = read_checkpoint_json(args.model, METRICS_FILE)
    except CheckpointError:
        metrics = {}
    write_metrics(args.model, {**metrics, "eval": report.to_json()})
    if args.plot:
        plot_rollouts(model, data, args.plot)
    emit(args, report.summary, report.to_json())
    return 0


# ----------------------------------------------------------------------- helpers
def _quiet_openmp() -> None:
    """Passive OpenMP waiting: idle torch threads sleep instead of spinning, which on a
    loaded machine made 2-thread GRU training 15x slower than 1 thread (measured). Only
    effective before torch is first imported; an explicit environment setting wins."""
    import os
    import sys

    if "torch" not in sys.modules:
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def _library(spec: str, error_type) -> list:
    if spec == "builtin":
        from teamdfa.automata.library import load_library

        return list(load_library())
    if spec.startswith("procedural:"):
        try:
            count = int(spec.split(":", 1)[1])
        except ValueError:
            raise error_type(f"--library {spec!r}: expected procedural:N") from None
        from teamdfa.automata.procedural import generate_tasks

        return list(generate_tasks(count, seed=0))
    raise error_type(f"--library {spec!r}: expected 'builtin' or 'procedural:N'")


def _embedder(kind: str, cache: str):
    from .embed import CachedEmbedder, HashingEmbedder, MiniLMEmbedder

    inner = HashingEmbedder(dim=64) if kind == "hashing" else _lazy(MiniLMEmbedder)
    return CachedEmbedder(inner, cache) if cache else inner


def _lazy(factory):
    """Build the MiniLM model only if the cache misses."""

    class Lazy:
        def __init__(self) -> None:
            self._inner = None
            self.name = "sentence-transformers/all-MiniLM-L6-v2"
            self.dim = 384

        def _get(self):
            if self._inner is None:
                self._inner = factory()
                self.name, self.dim = self._inner.name, self._inner.dim
            return self._inner

        def embed(self, texts, **kwargs):
            return self._get().embed(texts)

        def embed_tokens(self, texts):
            return self._get().embed_tokens(texts)

    return Lazy()


def _stop_reason(result) -> str:
    if result.stopped_early:
        return "early stop: validation at 100%"
    if result.interrupted:
        return "interrupted; continue with --resume"
    return "time limit" if result.steps < result.max_steps else "step limit"
