"""``teamdfa extract MODEL --command TEXT``: the DFA a distiller GRU implements.

Kept apart from :mod:`teamdfa.extract.extraction` so the CLI starts without importing
torch; the handler imports it.
"""

from __future__ import annotations

import argparse

import numpy as np

__all__ = ["add_extract_parser", "cmd_extract", "register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``extract`` subcommand to the ``teamdfa`` CLI."""
    add_extract_parser(subparsers)


def add_extract_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``teamdfa extract MODEL --command TEXT [-o extracted.json]`` to the CLI.

    Examples:
        >>> parser = argparse.ArgumentParser(prog="teamdfa")
        >>> _ = add_extract_parser(parser.add_subparsers(dest="command"))
        >>> args = parser.parse_args(["extract", "runs/m1", "--command", "find red",
        ...                           "--method", "lstar"])
        >>> args.method, args.output, args.handler is cmd_extract
        ('lstar', None, True)
    """
    parser = subparsers.add_parser(
        "extract", help="extract the DFA a distiller GRU implements for a command"
    )
    parser.add_argument("model", help="model folder (from 'teamdfa distill')")
    parser.add_argument("--command", required=True, help="the natural-language command")
    parser.add_argument("--method", choices=["cluster", "lstar"], default="cluster")
    parser.add_argument(
        "--alphabet", nargs="+", default=None,
        help="events to extract over (default: all model events); 'A+B' feeds A and B at once",
    )  # fmt: skip
    parser.add_argument("--spec", default=None, help="compare with this spec (YAML/JSON)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--merge-distance", type=float, default=None)
    parser.add_argument("--max-states", type=int, default=None)
    parser.add_argument("--embedder", choices=["minilm", "hashing"], default="minilm")
    parser.add_argument("-o", "--output", default=None, help="write the DFA as JSON here")
    parser.set_defaults(handler=cmd_extract)
    return parser


def cmd_extract(args: argparse.Namespace) -> int:
    """Handler of ``teamdfa extract``: prints the summary (or ``--json``); exit 0, or 1
    when a spec was given and the extraction differs from it."""
    import json
    import sys
    from pathlib import Path

    import torch
    from teamdfa.automata.io import to_json

    from .checkpoint import load_model
    from .extraction import extract_dfa

    model = load_model(args.model).to(torch.float64)
    embedder = _embedder(args.embedder, model.config.embed_dim)
    command = np.asarray(embedder.embed([args.command])[0], dtype=np.float64)
    tokens = mask = None
    if model.config.reads_tokens:
        token_embeddings = embedder.embed_tokens([args.command])
        tokens, mask = token_embeddings.vectors[0], token_embeddings.mask[0]
    alphabet = None
    if args.alphabet:
        alphabet = [a if "+" not in a else frozenset(a.split("+")) for a in args.alphabet]
    spec = None
    if args.spec:
        from teamdfa.automata.spec import load_spec

        spec = load_spec(args.spec)
    settings = {}
    if args.merge_distance is not None:
        settings["merge_distance"] = args.merge_distance
    if args.max_states is not None:
        settings["max_states"] = args.max_states
    result = extract_dfa(
        model, command, method=args.method, spec=spec, alphabet=alphabet, seed=args.seed,
        tokens=tokens, token_mask=mask, **settings,
    )  # fmt: skip
    if args.output:
        Path(args.output).write_text(to_json(result.dfa, indent=2))
    if getattr(args, "json", False):
        json.dump(result.to_dict(), sys.stdout, indent=2, default=str)
        sys.stdout.write("\n")
    else:
        print(result.summary())
        if args.output:
            print(f"wrote {args.output}")
    return 1 if result.exact is False else 0


def _embedder(kind: str, dim: int):
    from .embed import embedder_for_model

    return embedder_for_model(kind, dim)
