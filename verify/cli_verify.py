"""``teamdfa verify MODEL TASKS``: verify a distiller against task specs, usable as a CI gate.

``MODEL`` is a model folder (``teamdfa distill`` or :func:`teamdfa.extract.checkpoint.save_model`).
``TASKS`` is ``builtin`` (the built-in task library, optionally narrowed with ``--task ID``),
``procedural:N`` (the N generated tasks a ``--library procedural:N`` dataset holds), a
spec file (YAML/JSON; its ``description`` is the command, or give ``--command``), or a
folder of spec files. Each task goes through :func:`teamdfa.verify.checks.verify_task`;
the table per task is printed as Markdown (``--json``: the JSON report) and, with
``--report DIR``, written to ``DIR/report.md``, ``DIR/report.json`` and side-by-side PNGs of
spec and extracted automata where they differ.

Exit codes: 0 only when every task verifies, 1 when any does not (a counterexample or an
inconclusive check), 2 on bad input (unreadable model or spec, a task without a command).

Examples:
    >>> import argparse
    >>> parser = argparse.ArgumentParser(prog="teamdfa")
    >>> register(parser.add_subparsers(dest="command"))
    >>> args = parser.parse_args(["verify", "runs/m", "builtin", "--depth", "3",
    ...                           "--samples", "500"])
    >>> args.depth, args.samples, args.method, args.handler is cmd_verify
    (3, 500, 'lstar', True)
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from .cli import EXIT_MISMATCH, EXIT_OK, CommandError, emit

__all__ = ["cmd_verify", "load_tasks", "register"]

SPEC_SUFFIXES = (".yaml", ".yml", ".json")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``verify`` subcommand."""
    parser = subparsers.add_parser(
        "verify",
        help="verify a distiller GRU against task specs (exit 0 only if every task verifies)",
    )
    parser.add_argument("model", help="model folder")
    parser.add_argument(
        "tasks",
        help="'builtin', 'procedural:N' (the generated library of `teamdfa dataset build "
        "--library procedural:N`), a spec file (YAML/JSON) or a folder of spec files",
    )
    parser.add_argument(
        "--task",
        action="append",
        default=None,
        metavar="ID",
        help="with 'builtin': only these task ids (repeatable)",
    )
    parser.add_argument(
        "--command",
        default=None,
        help="verify under these words: the command of a single spec file, or of one "
        "--task (your own wording of a library task)",
    )
    parser.add_argument("--depth", type=int, default=4, help="bounded check depth d")
    parser.add_argument("--samples", type=int, default=2000, help="statistical check words m")
    parser.add_argument("--delta", type=float, default=0.01, help="PAC confidence parameter")
    parser.add_argument(
        "--method",
        choices=["cluster", "lstar", "none"],
        default="lstar",
        help="extraction method of the equivalence check",
    )
    parser.add_argument("--train-length", type=int, default=20, help="training length K")
    parser.add_argument(
        "--long-factors",
        type=int,
        nargs="*",
        default=[10, 100],
        help="long-sequence check lengths, as multiples of K",
    )
    parser.add_argument(
        "--simultaneous",
        choices=["none", "sequential"],
        default="none",
        help="also verify multi-hot letters (pairs of relevant events)",
    )
    parser.add_argument(
        "--require-robustness",
        action="store_true",
        help="event-drop and paraphrase failures fail the task",
    )
    parser.add_argument("--embedder", choices=["minilm", "hashing"], default="minilm")
    parser.add_argument(
        "--cache", default=".teamdfa-cache/embeddings", help="embedding cache folder ('' = none)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--report", default=None, metavar="DIR", help="write report.md, report.json and PNGs here"
    )
    parser.add_argument(
        "--threads", type=int, default=1,
        help="torch threads (default 1: two threads are ~10%% faster alone, and two "
        "verifications side by side with two threads each run 4x slower)",
    )  # fmt: skip
    parser.add_argument("--no-progress", action="store_true")
    from .cli_certify import add_certify_arguments

    add_certify_arguments(parser)
    parser.set_defaults(handler=cmd_verify)


def cmd_verify(args: argparse.Namespace) -> int:
    """Handler of ``teamdfa verify``; returns the exit code (torch's thread count is
    ``--threads`` while it runs, and restored after)."""
    from teamdfa.extract.runtime import torch_threads

    threads = getattr(args, "threads", 1)
    if threads < 1:
        raise CommandError(f"--threads must be >= 1, got {threads}")
    with torch_threads(threads):
        return _verify(args)


def _verify(args: argparse.Namespace) -> int:
    import torch
    from teamdfa.extract.checkpoint import CheckpointError, load_model

    from .checks import VerifyConfig, VerifyError, verify_library

    try:
        cfg = VerifyConfig(
            depth=args.depth,
            samples=args.samples,
            delta=args.delta,
            extraction=args.method,
            train_length=args.train_length,
            long_factors=tuple(args.long_factors),
            simultaneous=args.simultaneous,
            require_robustness=args.require_robustness,
            seed=args.seed,
            progress=not args.no_progress,
        )
    except VerifyError as error:
        raise CommandError(str(error)) from None
    tasks = load_tasks(args.tasks, ids=args.task)
    commands = {}
    if args.command is not None:
        if len(tasks) != 1:
            raise CommandError(f"--command needs a single task, got {len(tasks)}")
        commands[_task_id(tasks[0])] = args.command
    try:
        model = load_model(args.model)
    except CheckpointError as error:
        raise CommandError(str(error)) from None
    except FileNotFoundError:
        raise CommandError(f"no model folder at {args.model}") from None
    model = model.to(torch.float64).eval()
    embedder = _embedder(args.embedder, args.cache, model.config.embed_dim)
    try:
        report = verify_library(
            model, tasks, embedder, cfg, model_name=str(args.model), commands=commands
        )
    except VerifyError as error:
        raise CommandError(str(error)) from None
    if args.report:
        report = report.write(args.report)
    if not getattr(args, "certify", False):
        emit(args, report.to_markdown, report.to_dict())
        return EXIT_OK if report.all_verified else EXIT_MISMATCH
    # --certify: a task passes the gate only when it verifies and is certified for
    # every sequence length.
    from .cli_certify import certify_for_cli

    certificates = certify_for_cli(args, model, tasks, embedder=embedder)
    emit(
        args,
        lambda: report.to_markdown() + "\n\n" + certificates.to_markdown(),
        {**report.to_dict(), "certification": certificates.to_dict()},
    )
    certified = all(r.certified for r in certificates.results)
    return EXIT_OK if report.all_verified and certified else EXIT_MISMATCH


def load_tasks(source: str, *, ids: list[str] | None = None) -> list:
    """The tasks named by the ``TASKS`` argument (see the module docstring).

    Raises:
        CommandError: no such file or folder, an empty folder, unknown ids.
        SpecError: a malformed spec file (its message names the file and line).
    """
    if source == "builtin" or source.startswith("procedural:"):
        from teamdfa.extract.cli import _library

        tasks = _library(source, CommandError)  # the tasks `dataset build --library` uses
        if not ids:
            return tasks
        by_id = {t.id: t for t in tasks}
        unknown = [i for i in ids if i not in by_id]
        if unknown:
            where = f"(known: {', '.join(by_id)})" if source == "builtin" else f"in {source}"
            raise CommandError(f"unknown task ids {unknown} {where}")
        return [by_id[i] for i in ids]
    if ids:
        raise CommandError(
            "--task selects library tasks; use it with TASKS = 'builtin' or 'procedural:N'"
        )
    from .cli_automata import read_automaton

    path = Path(source)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in SPEC_SUFFIXES)
        if not files:
            raise CommandError(f"no spec files ({', '.join(SPEC_SUFFIXES)}) in {path}")
        specs = [read_automaton(p) for p in files]
    elif path.exists():
        specs = [read_automaton(path)]
    else:
        raise CommandError(f"no such spec file or folder: {source} (or give 'builtin')")
    return [dataclasses.replace(s, name=s.name or Path(s.source or "spec").stem) for s in specs]


def _task_id(task) -> str:
    return getattr(task, "id", None) or getattr(task, "name", None) or "spec"


def _embedder(kind: str, cache: str, dim: int):
    from teamdfa.extract.embed import embedder_for_model

    return embedder_for_model(kind, dim, cache)
