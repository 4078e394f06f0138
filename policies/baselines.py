"""The paper's baselines, trained and evaluated in the same MAPPO harness as ours.

Every method is one :class:`teamdfa.policies.mappo.MAPPOConfig` with a different
``method``; nothing else changes (same GATv2 policy, same environments, same budget):

* ``"ours"``: GATv2 policy conditioned on the frozen GRU's ``x_r`` (with language),
  automaton sub-task reward;
* ``"vanilla-rl"`` (paper Sec. V-B): no automaton, no language, only the final reward;
* ``"tuned-rewards"`` (Sec. V-B): no language, a hand-staged reward following the task's
  stages, no conditioning (the stage must be inferred from observations);
* ``"no-language"`` (Sec. V-C, the GRU variant of LATMOS): a GRU stepped on events but
  without the command, so task variants that differ only in language look the same.

Examples:
    >>> cfg = baseline_config("vanilla-rl", scenario="multi_room", total_frames=1000)
    >>> cfg.method, cfg.conditioning_input, cfg.total_frames
    ('vanilla-rl', 'none', 1000)
    >>> sorted(BASELINES)
    ['no-language', 'ours', 'tuned-rewards', 'vanilla-rl']
"""

from __future__ import annotations

import dataclasses
from typing import Any

from .mappo import METHODS, MAPPOConfig, TrainError, TrainResult, train

__all__ = ["BASELINES", "baseline_config", "train_baselines"]

#: One line per method (for ``teamdfa train --method`` help and the reports).
BASELINES: dict[str, str] = {
    "ours": "GRU state x_r with language; automaton sub-task reward",
    "vanilla-rl": "no automaton, no language: final reward only",
    "tuned-rewards": "hand-staged reward, no language, no conditioning",
    "no-language": "GRU on events without the command (LATMOS-like)",
}
assert tuple(sorted(BASELINES)) == tuple(sorted(METHODS))


def baseline_config(method: str, base: MAPPOConfig | None = None, **overrides: Any) -> MAPPOConfig:
    """The config of ``method``: ``base`` (or defaults) with ``method`` and ``overrides``."""
    if method not in BASELINES:
        raise TrainError(f"unknown method {method!r}; known: {sorted(BASELINES)}")
    base = base or MAPPOConfig()
    return dataclasses.replace(base, method=method, **overrides)


def train_baselines(
    base: MAPPOConfig, methods: tuple[str, ...] = tuple(BASELINES), log_root: str | None = None
) -> dict[str, TrainResult]:
    """Train every method of ``methods`` on ``base``'s settings (``log_root/<method>`` logs)."""
    results = {}
    for method in methods:
        log_dir = None if log_root is None else f"{log_root}/{method}"
        results[method] = train(baseline_config(method, base, log_dir=log_dir))
    return results
