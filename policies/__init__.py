"""teamdfa.policies: GNN policies, MAPPO training, the QP safety filter, evaluation."""

from .safety import SafetyConfig, SafetyError, SafetyFilter, SafetyResult, cvxpy_reference

__all__ = ["SafetyConfig", "SafetyError", "SafetyFilter", "SafetyResult", "cvxpy_reference"]
