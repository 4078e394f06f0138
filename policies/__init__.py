"""teamdfa.policies: the QP safety filter, GNN policies, MAPPO training, evaluation, export.

The safety filter is imported eagerly (numpy + OSQP); the torch-based pieces load on first
use, so ``import teamdfa.policies`` (and the CLI) stays fast.
"""

from importlib import import_module
from typing import Any

from .safety import SafetyConfig, SafetyError, SafetyFilter, SafetyResult, cvxpy_reference

_LAZY = {
    "GNNConfig": "gnn",
    "TeamPolicy": "gnn",
    "DenseGATv2": "gnn",
    "MAPPOConfig": "mappo",
    "TrainResult": "mappo",
    "train": "mappo",
    "load_policy": "mappo",
    "LoadedPolicy": "mappo",
    "TeamReasoner": "rollout",
    "SubtaskMap": "rollout",
    "RobotController": "rollout",
    "run_team": "rollout",
    "rollout_command": "rollout",
    "EpisodeStats": "rollout",
    "or_aggregate": "rollout",
    "RelayAggregator": "rollout",
    "EventRelay": "rollout",
    "evaluate_tasks": "evaluate",
    "EvalRow": "evaluate",
    "write_report": "evaluate",
    "plot_learning_curves": "evaluate",
    "write_comparison": "evaluate",
    "plot_comparison": "evaluate",
    "BASELINES": "baselines",
    "baseline_config": "baselines",
    "export_onnx": "export",
    "ExportConfig": "export",
    "OnnxRobot": "export",
}

__all__ = [
    "SafetyConfig",
    "SafetyError",
    "SafetyFilter",
    "SafetyResult",
    "cvxpy_reference",
    *sorted(_LAZY),
]


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'teamdfa.policies' has no attribute {name!r}")
    return getattr(import_module(f".{module}", __name__), name)
