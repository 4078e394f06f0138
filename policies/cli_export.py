"""``teamdfa export MODEL [--policy POLICY] --onnx -o OUT_DIR``: graphs for onboard inference.

``MODEL`` is a distiller folder (:func:`teamdfa.extract.checkpoint.save_model`), or a
policy checkpoint folder (``teamdfa train``; its frozen GRU in ``gru/`` is used and its
policy exported, as if ``--policy`` named it). ``--policy`` names a policy checkpoint
trained with this GRU: its ``gru/`` weights must equal ``MODEL``'s (compared in float32),
else the command refuses, since a policy reads the hidden state of *its* GRU. Writes the
graphs, ``robot_weights.safetensors`` (for the numpy runtime
:class:`teamdfa.policies.onboard.OnboardRobot`) and ``manifest.json`` of
:mod:`teamdfa.policies.export` into ``OUT_DIR``, checks each graph in onnxruntime and the
numpy runtime against torch, and prints the files and the measured differences.

Exit codes: 0 written and checked; 2 bad input (unreadable checkpoint, mismatched policy,
onnx not installed, a graph that does not match torch).

Examples:
    >>> import argparse
    >>> parser = argparse.ArgumentParser(prog="teamdfa")
    >>> register(parser.add_subparsers(dest="command"))
    >>> args = parser.parse_args(["export", "runs/m", "--onnx", "-o", "out"])
    >>> args.policy, args.onnx, args.output, args.opset, args.handler is cmd_export
    (None, True, 'out', 17, True)
"""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["cmd_export", "register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``export`` subcommand."""
    parser = subparsers.add_parser(
        "export", help="export the GRU (and a policy) as ONNX for onboard inference"
    )
    parser.add_argument("model", help="distiller folder, or a policy checkpoint folder")
    parser.add_argument(
        "--policy", default=None, help="policy checkpoint folder trained with this GRU"
    )
    parser.add_argument("--onnx", action="store_true", help="write ONNX graphs (the one format)")
    parser.add_argument("-o", "--output", required=True, help="output folder")
    parser.add_argument("--opset", type=int, default=17, help="ONNX opset (>= 17)")
    parser.add_argument(
        "--tolerance", type=float, default=1e-5, help="max abs difference onnxruntime vs torch"
    )
    parser.add_argument(
        "--no-check", action="store_true", help="skip the onnxruntime-vs-torch check"
    )
    parser.set_defaults(handler=cmd_export)


def cmd_export(args: argparse.Namespace) -> int:
    """Handler of ``teamdfa export``."""
    from teamdfa.verify.cli import EXIT_OK, CommandError, emit

    if not args.onnx:
        raise CommandError("choose an export format: --onnx (the only one so far)")
    model_dir = Path(args.model)
    policy_dir = Path(args.policy) if args.policy else None
    if policy_dir is None and (model_dir / "policy.safetensors").is_file():
        policy_dir, model_dir = model_dir, model_dir / "gru"
    for folder in (model_dir, policy_dir):
        if folder is not None and not folder.is_dir():
            raise CommandError(f"no such checkpoint folder: {folder}")

    from teamdfa.extract.checkpoint import CheckpointError, load_model

    from .export import ExportConfig, ExportError, export_onnx, tensor_digest

    try:
        model = load_model(model_dir)
    except CheckpointError as error:
        raise CommandError(str(error)) from error
    policy = None
    source = {"model": str(model_dir)}
    if policy_dir is not None:
        from .mappo import TrainError, load_policy

        try:
            loaded = load_policy(policy_dir)
        except (TrainError, CheckpointError, KeyError, TypeError, ValueError) as error:
            raise CommandError(f"{policy_dir}: not a policy checkpoint ({error})") from error
        ours = tensor_digest(model.state_dict())
        theirs = tensor_digest(loaded.model.state_dict())
        if ours != theirs:
            raise CommandError(
                f"the policy {policy_dir} was trained with the GRU in {policy_dir / 'gru'}, "
                f"whose weights differ from {model_dir}'s; export that GRU instead"
            )
        policy = loaded.policy
        source["policy"] = str(policy_dir)
    try:
        config = ExportConfig(opset=args.opset, tolerance=args.tolerance, check=not args.no_check)
        result = export_onnx(model, policy, args.output, config, source=source)
    except ExportError as error:
        raise CommandError(str(error)) from error

    def text() -> str:
        lines = [f"wrote {result.directory}/ (opset {config.opset}, {config.exporter} exporter)"]
        for name, digest in result.files.items():
            graph = name.removesuffix(".onnx")
            diff = result.max_abs_diff.get(graph)
            note = f"  max |ort - torch| {diff:.2e}" if diff is not None else ""
            lines.append(f"  {name:20s} sha256 {digest[:16]}{note}")
        if "onboard" in result.max_abs_diff:
            lines.append(
                f"  numpy onboard runtime vs torch: max diff {result.max_abs_diff['onboard']:.2e}"
            )
        if result.decomposition_diff is not None:
            lines.append(
                f"  per-robot graphs vs TeamPolicy.actor: max diff {result.decomposition_diff:.2e}"
            )
        return "\n".join(lines)

    emit(
        args,
        text,
        {
            "directory": str(result.directory),
            "files": result.files,
            "max_abs_diff": result.max_abs_diff,
            "decomposition_diff": result.decomposition_diff,
        },
    )
    return EXIT_OK
