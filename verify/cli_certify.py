"""``teamdfa check-certificate CERT MODEL`` and the ``--certify`` options of ``teamdfa verify``.

``check-certificate`` re-checks a saved certificate (:mod:`teamdfa.verify.certify`) from its
JSON and the model's weights alone; with ``--task ID`` (a built-in task) or ``--spec FILE``
it also checks that the certified automaton is that spec. Exit 0: valid; 1: invalid;
2: bad input.

:func:`add_certify_arguments` adds ``--certify`` (and its settings) to a parser;
:func:`certify_for_cli` runs the certificate search for every task and returns a
:class:`CertifyReport` (per task: certified or not with the failing state and event, region
sizes, the certified embedding radius), writing ``CERT_DIR/<task>.json`` certificates.

Examples:
    >>> import argparse
    >>> parser = argparse.ArgumentParser(prog="teamdfa")
    >>> register(parser.add_subparsers(dest="command"))
    >>> args = parser.parse_args(["check-certificate", "c.json", "runs/m", "--task", "T2"])
    >>> args.certificate, args.model, args.task, args.handler is cmd_check_certificate
    ('c.json', 'runs/m', 'T2', True)
    >>> verify = argparse.ArgumentParser()
    >>> add_certify_arguments(verify)
    >>> verify.parse_args(["--certify", "--certify-radius-norm", "linf"]).certify_radius_norm
    'linf'
"""

from __future__ import annotations

import argparse
import dataclasses
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .cli import EXIT_MISMATCH, EXIT_OK, CommandError, emit

__all__ = [
    "CertifyReport",
    "add_certify_arguments",
    "certify_config_from_args",
    "certify_for_cli",
    "cmd_check_certificate",
    "register",
]


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``check-certificate`` subcommand."""
    parser = subparsers.add_parser(
        "check-certificate",
        help="re-check an unbounded GRU certificate against the model's weights",
    )
    parser.add_argument("certificate", help="certificate JSON file")
    parser.add_argument("model", help="model folder")
    parser.add_argument("--task", default=None, metavar="ID",
                        help="also check the certified automaton is this built-in task")  # fmt: skip
    parser.add_argument("--spec", default=None, metavar="FILE",
                        help="also check the certified automaton is this spec file")  # fmt: skip
    parser.set_defaults(handler=cmd_check_certificate)


def cmd_check_certificate(args: argparse.Namespace) -> int:
    """Handler of ``teamdfa check-certificate``; returns the exit code."""
    from teamdfa.extract.checkpoint import CheckpointError, load_model

    from .certify import CertificateError, check_certificate, load_certificate

    try:
        certificate = load_certificate(args.certificate)
    except CertificateError as error:
        raise CommandError(str(error)) from None
    try:
        model = load_model(args.model)
    except CheckpointError as error:
        raise CommandError(str(error)) from None
    except FileNotFoundError:
        raise CommandError(f"no model folder at {args.model}") from None
    spec, texts = _spec_for(args)
    result = check_certificate(certificate, model, spec=spec, state_texts=texts)
    lines = [
        f"certificate {args.certificate} for task {certificate.task_id!r}: "
        + ("VALID" if result.valid else "INVALID"),
        f"  regions checked: {result.regions}, letters: {len(certificate.letters)}, "
        f"method: {certificate.method}, precision: {certificate.precision}",
        f"  min decoder margin: {result.min_decoder_margin:.4g}, min containment slack: "
        f"{result.min_containment_margin:.4g}",
        f"  embedding radius: {result.radius:.4g} ({certificate.radius_norm})",
        *(f"  problem: {p}" for p in result.problems),
    ]
    emit(args, "\n".join(lines), dataclasses.asdict(result))
    return EXIT_OK if result.valid else EXIT_MISMATCH


def _spec_for(args):
    if args.task and args.spec:
        raise CommandError("give --task or --spec, not both")
    if args.task:
        from teamdfa.automata.library import load_library

        library = load_library()
        if args.task not in library:
            raise CommandError(f"unknown task id {args.task!r}")
        task = library[args.task]
        from .certify import _state_texts

        return task.dfa, _state_texts(task, task.dfa)
    if args.spec:
        from .cli_automata import read_automaton

        task = read_automaton(Path(args.spec))
        from .certify import _state_texts

        return task.dfa, _state_texts(task, task.dfa)
    return None, None


# --------------------------------------------------------- teamdfa verify --certify
def add_certify_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--certify`` and its settings to a (``verify``) parser."""
    group = parser.add_argument_group("unbounded certificates")
    group.add_argument("--certify", action="store_true",
                       help="also search an unbounded certificate per task")  # fmt: skip
    group.add_argument("--certify-method", choices=["interval", "zonotope", "both"],
                       default="both", help="enclosure of one GRU step")  # fmt: skip
    group.add_argument("--certify-precision", choices=["float64", "float32"], default="float64",
                       help="evaluation precision the certificate covers")  # fmt: skip
    group.add_argument("--certify-radius-norm", choices=["l2", "linf"], default="l2",
                       help="norm of the command-embedding ball")  # fmt: skip
    group.add_argument("--certify-max-radius", type=float, default=1.0,
                       help="largest embedding radius tried (0: no radius search)")  # fmt: skip
    group.add_argument("--certify-time-limit", type=float, default=10.0,
                       help="seconds per task")  # fmt: skip
    group.add_argument("--certify-counterexamples", type=int, default=1, metavar="N",
                       help="quantized state: collect up to N counterexample words per task "
                       "(in the JSON; 'teamdfa distill --hard-words' reads them)")  # fmt: skip
    group.add_argument("--certify-drop", action="store_true",
                       help="also certify the all-zero input (a dropped event)")  # fmt: skip
    group.add_argument("--certificates", default=None, metavar="DIR",
                       help="write one certificate JSON per certified task here")  # fmt: skip


def certify_config_from_args(args: argparse.Namespace):
    """The :class:`~teamdfa.verify.certify.CertifyConfig` of parsed ``--certify`` options."""
    from .certify import CertificateError, CertifyConfig

    try:
        return CertifyConfig(
            method=args.certify_method,
            precision=args.certify_precision,
            simultaneous=getattr(args, "simultaneous", "none"),
            include_drop=args.certify_drop,
            time_limit_s=args.certify_time_limit,
            radius=args.certify_max_radius > 0,
            radius_norm=args.certify_radius_norm,
            max_radius=max(args.certify_max_radius, 0.0),
            max_counterexamples=getattr(args, "certify_counterexamples", 1),
            seed=getattr(args, "seed", 0),
        )
    except CertificateError as error:
        raise CommandError(str(error)) from None


@dataclass
class CertifyReport:
    """Certification results of several tasks (see :func:`certify_for_cli`)."""

    results: list = field(default_factory=list)
    written: dict[str, str] = field(default_factory=dict)

    @property
    def certified_fraction(self) -> float:
        return sum(r.certified for r in self.results) / max(len(self.results), 1)

    def to_dict(self) -> dict[str, Any]:
        return {
            "certified": sum(r.certified for r in self.results),
            "tasks": len(self.results),
            "results": [r.to_dict() for r in self.results],
            "certificates": self.written,
        }

    def to_markdown(self) -> str:
        """A Markdown table: task, verdict, regions, widths, radius, time, failure."""
        rows = [
            "| task | certificate | regions | max width | radius | seconds | step expands "
            "(rho(J) >= 1) | box growth, worst letter | where it fails |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for r in self.results:
            where = ""
            if r.failure is not None:
                f = r.failure
                where = f"{f.reason}: state `{f.state}`, letter `{f.event}`"
                if f.word:
                    where += f", word ({' . '.join(f.word)})"
            radius = "" if r.radius is None else f"{r.radius:.3g} ({r.radius_norm})"
            e = r.expansion
            expands = "" if e is None else f"{e['at_least_one']:.0%}"
            growth = "" if e is None or e["worst_letter"] is None else (
                f"{e['median_box_growth']:.2g}, {e['worst_letter_box_growth']:.2g} "
                f"({e['worst_letter']})")  # fmt: skip
            rows.append(
                f"| {r.task_id} | {'certified' if r.certified else 'not certified'} | "
                f"{r.regions or ''} | {r.sizes.get('max_width', 0):.3g} | {radius} | "
                f"{r.seconds + r.radius_seconds:.2f} | {expands} | {growth} | {where} |"
            )
        rows.append(f"\n{sum(r.certified for r in self.results)}/{len(self.results)} certified")
        return "\n".join(rows)


def certify_for_cli(args: argparse.Namespace, model, tasks, *, embedder=None) -> CertifyReport:
    """Certify every task (its first command) for ``teamdfa verify --certify``.

    Args:
        args: parsed options (see :func:`add_certify_arguments`; ``embedder``/``cache``
            of ``teamdfa verify`` pick the embedder when ``embedder`` is not given).
        model: the distiller.
        tasks: library tasks or spec ``TaskSpec`` values (a spec's ``description`` is its
            command); a model whose command MLP ignores the command may get tasks
            without one (zeros are used).
        embedder: anything with ``embed(texts)`` (and ``embed_tokens`` for a token model).
    """
    import numpy as np

    from .certify import certify_task

    cfg = certify_config_from_args(args)
    if embedder is None and hasattr(args, "embedder"):
        from .cli_verify import _embedder

        embedder = _embedder(args.embedder, getattr(args, "cache", ""), model.config.embed_dim)
    report = CertifyReport()
    out_dir = Path(args.certificates) if getattr(args, "certificates", None) else None
    for task in tasks:
        task_id = getattr(task, "id", None) or getattr(task, "name", None) or "spec"
        commands = getattr(task, "commands", None) or [getattr(task, "description", None)]
        command = commands[0]
        embedding = tokens = mask = None
        if embedder is not None and command is not None:
            embedding = np.asarray(embedder.embed([command])[0], dtype=np.float64)
            if model.config.reads_tokens:
                batch = embedder.embed_tokens([command])
                tokens, mask = batch.vectors[0], batch.mask[0]
        result = certify_task(model, task, embedding, cfg, task_id=task_id, command=command,
                              tokens=tokens, token_mask=mask)  # fmt: skip
        report.results.append(result)
        if out_dir is not None and result.certificate is not None:
            path = out_dir / f"{re.sub(r'[^A-Za-z0-9_.-]+', '_', task_id)}.json"
            report.written[task_id] = str(result.certificate.save(path))
    return report
