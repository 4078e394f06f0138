"""The ``teamdfa`` command line: ``main(argv) -> int``.

Subcommands live in small modules, each exposing ``register(subparsers)`` that
adds its parsers and sets ``handler=`` to a function ``(args) -> int``. Every
subcommand takes ``--json`` for machine-readable output on stdout.

Exit codes: 0 success (for ``diff``/``verify``: equivalent / verified),
1 a negative verdict (not equivalent, not verified), 2 bad input. Bad input
prints one line, ``teamdfa: error: ...``, on stderr, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
from collections.abc import Callable, Sequence
from typing import Any

from teamdfa.automata.errors import SpecError

__all__ = ["BAD_INPUT_ERRORS", "CommandError", "emit", "is_bad_input", "main"]

#: Modules that register subcommands, in help order. Each is imported only when
#: the CLI starts, and must not import heavy packages (torch, cvxpy) at module top.
COMMAND_MODULES = (
    "teamdfa.verify.cli_automata",
    "teamdfa.extract.cli",
    "teamdfa.extract.cli_extract",
    "teamdfa.verify.cli_verify",
    "teamdfa.verify.cli_certify",
    "teamdfa.policies.cli",
    "teamdfa.policies.cli_export",
    "teamdfa.verify.cli_demo",
)

EXIT_OK, EXIT_MISMATCH, EXIT_BAD_INPUT = 0, 1, 2


class CommandError(Exception):
    """Bad input found by a command: printed as one line, exit code 2."""


#: The components' bad-input errors (each names the offending file, item or value):
#: printed as one line with exit code 2 by whichever command raises them. Named, not
#: imported, so the CLI starts without loading torch; any other exception is a bug and
#: keeps its traceback.
BAD_INPUT_ERRORS = frozenset(
    {
        "teamdfa.extract.checkpoint.CheckpointError",
        "teamdfa.extract.dataset.DatasetError",
        "teamdfa.extract.sul.ExtractionError",
        "teamdfa.extract.compile.CompileError",
        "teamdfa.extract.lmm.LMMError",
        "teamdfa.extract.embed.EmbedError",
        "teamdfa.verify.checks.VerifyError",
        "teamdfa.verify.certify.CertificateError",
        "teamdfa.envs.base.EnvConfigError",
        "teamdfa.policies.safety.SafetyError",
        "teamdfa.policies.mappo.TrainError",
        "teamdfa.policies.rollout.RolloutError",
        "teamdfa.policies.export.ExportError",
    }
)


def is_bad_input(error: BaseException) -> bool:
    """Whether ``error`` is one of the components' bad-input errors (or a subclass)."""
    if isinstance(error, (SpecError, CommandError)):
        return True
    return any(f"{k.__module__}.{k.__qualname__}" in BAD_INPUT_ERRORS for k in type(error).__mro__)


def emit(args: argparse.Namespace, text: str | Callable[[], str], data: Any) -> None:
    """Print ``data`` as JSON when ``--json`` was given, else the human ``text``."""
    if getattr(args, "json", False):
        json.dump(data, sys.stdout, indent=2, default=_json_default)
        sys.stdout.write("\n")
    else:
        sys.stdout.write((text() if callable(text) else text).rstrip("\n") + "\n")


class _NoBar:
    def update(self, done: int) -> None:
        pass

    def close(self) -> None:
        pass


def progress_bar(label: str, total: int, *, enabled: bool = True):
    """A bar on stderr with done / total and the time left; ``update(done)``, ``close()``.

    ``enabled=False`` (``--no-progress``, ``--json``) gives one that does nothing.
    """
    if not enabled:
        return _NoBar()
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    progress = Progress(
        label,
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        console=Console(stderr=True),
    )
    progress.start()
    task = progress.add_task(label, total=total)

    class Bar:
        def update(self, done: int) -> None:
            progress.update(task, completed=done)

        def close(self) -> None:
            progress.stop()

    return Bar()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="teamdfa",
        description="Task automata for robot teams: specify, compose, distill, extract, verify.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    subparsers.required = True
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as error:
            if error.name == name:
                continue  # a subcommand module not written yet
            raise
        module.register(subparsers)
    for action in subparsers.choices.values():
        if not any(a.dest == "json" for a in action._actions):
            action.add_argument("--json", action="store_true", help="machine-readable output")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the exit code (see module docstring)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exit_:  # argparse already printed its one-line usage error
        return EXIT_BAD_INPUT if exit_.code not in (0, None) else EXIT_OK
    try:
        return int(args.handler(args))
    except Exception as error:
        if not is_bad_input(error):
            raise
        print(f"teamdfa: error: {' '.join(str(error).split())}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except FileNotFoundError as error:
        print(f"teamdfa: error: no such file: {error.filename}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("teamdfa: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader went away (`teamdfa ... | head`): not an error of ours. Point stdout
        # at devnull so the interpreter's final flush does not raise again.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return EXIT_OK


def _json_default(value: Any) -> Any:
    if hasattr(value, "tolist"):
        return value.tolist()
    if isinstance(value, (set, frozenset, tuple)):
        return list(value)
    if hasattr(value, "__dataclass_fields__"):
        import dataclasses

        return dataclasses.asdict(value)
    return str(value)


if __name__ == "__main__":
    sys.exit(main())
