"""MAPPO for the GRU-conditioned GATv2 team policy (paper, Sec. IV-C).

Multi-Agent PPO (Yu et al., "The surprising effectiveness of PPO in cooperative
multi-agent games", NeurIPS 2022): decentralized GATv2 actors over the communication
graph, a centralized GATv2 critic over the whole team, GAE, the clipped surrogate,
value normalization (running mean/std of the returns), advantage normalization per
minibatch. The loop follows cleanrl's ``ppo.py`` top to bottom in :func:`train`.

As in the paper, training runs on *short segments of individual sub-tasks with
randomized sub-task and reward*: every segment samples a task of the scenario, a
command, and a start state of the task automaton per robot (uniform over the
non-accepting states; the GRU copy is fed a shortest word reaching it), and the scenario
is staged to match (``Scenario.stage_events``: retrieve-the-flag's flag carried, or
delivered and the gate open; search-and-rescue's targets found, lifted or rescued;
multi-room's gates open), so segments of every sub-task, the last one included, are
trained on; each robot's reward is the shaped environment reward of the sub-task its own GRU copy decodes
(:class:`teamdfa.policies.rollout.SubtaskMap`) plus ``advance_bonus`` when its automaton
moves deeper, minus ``violation_penalty`` when it enters a dead state; the GRU copies keep
stepping on the aggregated events, so a segment also crosses sub-task boundaries.
One policy thus covers every sub-task of the scenario, and selects its target from
``x_r`` alone (observations list every candidate target).

Methods (``MAPPOConfig.method``, the paper's baselines in the same harness):

* ``"ours"``: policy reads ``x_r`` of the GRU fed with the command; automaton reward;
* ``"no-language"`` (LATMOS-like): the GRU copies get no command (the mean command
  embedding of the scenario's tasks, identical for every task); automaton reward;
* ``"tuned-rewards"``: no conditioning; the hand-staged reward of the task's stages
  (computed from the true automaton, which the policy never sees);
* ``"vanilla-rl"``: no conditioning, no automaton: only the final reward (the
  shaped ``go to goal`` reward and a success bonus; the team milestones for
  search-and-rescue).

Checkpoints: ``policy.safetensors`` + ``config.json`` (every config, JSON), the frozen
GRU in ``gru/`` (:func:`teamdfa.extract.checkpoint.save_model`), and ``resume/``
(optimizer, value normalizer, counters; safetensors + JSON). Scalars go to
``scalars.csv`` and ``scalars.jsonl``. Resuming continues bit for bit: environments and
generators are reseeded from ``(seed, update)`` at every checkpoint boundary.

Examples:
    >>> import torch
    >>> cfg = MAPPOConfig(scenario="retrieve_flag", tasks=("retrieve-flag/purple",),
    ...     n_envs=4, rollout_steps=8, total_frames=64, n_minibatches=2, update_epochs=1,
    ...     embedder="hashing", progress=False, threads=1)
    >>> result = train(cfg)
    >>> result.frames, len(result.history)
    (64, 2)
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from teamdfa.automata.library import Task, load_library
from teamdfa.automata.ops import live_mask
from teamdfa.extract.runtime import torch_threads

from .gnn import GNNConfig, TeamPolicy
from .rollout import (
    AGGREGATORS,
    RELAYS,
    RolloutError,
    SubtaskMap,
    TeamReasoner,
    env_subtask_weights,
    scenario_roles,
    shortest_words,
    task_env_overrides,
)

__all__ = [
    "METHODS",
    "LoadedPolicy",
    "MAPPOConfig",
    "TrainError",
    "TrainResult",
    "load_policy",
    "target_columns",
    "train",
]

METHODS = ("ours", "no-language", "tuned-rewards", "vanilla-rl")
#: Smallest step of the running per-start-state success rates (``_Setup.start_success``):
#: the plain mean of the first 1 / START_RATE segments, an exponential average after.
START_RATE = 0.05

EnvFn = Callable[..., Any]


class TrainError(ValueError):
    """A training configuration or checkpoint is invalid; the message names it."""


@dataclass(frozen=True)
class MAPPOConfig:
    """MAPPO training settings (written as JSON beside every checkpoint)."""

    scenario: str = "retrieve_flag"
    """Scenario to train in (``teamdfa.envs.SCENARIOS``)."""
    tasks: tuple[str, ...] = ()
    """Library task ids to train on; () = the scenario's default set (:func:`default_tasks`)."""
    env_overrides: tuple[tuple[str, Any], ...] = ()
    """Scenario config overrides as ``(key, value)`` pairs (e.g. ``(("n_robots", 3),)``)."""
    method: str = "ours"
    """``"ours"``, ``"no-language"``, ``"tuned-rewards"`` or ``"vanilla-rl"`` (module doc)."""
    distiller: str | None = None
    """Folder of a distilled GRU (``teamdfa.extract`` checkpoint); None compiles the tasks'
    DFAs exactly into a GRU (:func:`teamdfa.extract.compile.compile_dfas`)."""
    embedder: str = "minilm"
    """Command embedder: ``"minilm"`` (the bundled all-MiniLM-L6-v2) or ``"hashing"`` (tests)."""
    aggregate: str = "or"
    """Event aggregation over neighbours for the GRU copies: a name of
    ``rollout.AGGREGATORS`` (``"or"``, ``"own"``) or of ``rollout.RELAYS`` (``"relay"``,
    ``"relay-flood"``: store-and-forward, ``rollout.RelayAggregator``; events also reach
    robots that were out of range when they fired)."""
    event_drop: float = 0.0
    """Probability of dropping each event bit the GRU copies see during training."""
    n_envs: int = 64
    """Scenario copies stepped together (split evenly over the task groups)."""
    rollout_steps: int = 64
    """Steps per copy between updates (the PPO batch is ``n_envs * rollout_steps``)."""
    total_frames: int = 1_000_000
    """Team frames (copy-steps) to train for."""
    segment_steps: int = 200
    """Length of a training segment (the scenario's ``max_steps`` while training)."""
    max_prefix: int = 8
    """Segments start each robot in a non-accepting task-automaton state drawn uniformly
    from those a word of at most ``max_prefix`` events reaches; its GRU copy is fed that
    (shortest) word and the scenario is staged to match (``_Setup._stage``). 0: every
    segment starts at the initial state."""
    independent_subtask_prob: float = 0.5
    """Probability that a segment draws each robot's start state independently (else one
    state for the whole team)."""
    start_priority: float = 0.0
    """Weight of prioritized start states, in [0, 1]: a robot's start state is drawn from
    ``(1 - p) * uniform + p * failing``, where ``failing`` weighs each start state of the
    task by ``1 - s + 0.05``, ``s`` the running rate (:data:`START_RATE`) at which
    segments starting there advanced that robot's automaton (or ended in team success).
    A start state the policy keeps failing is trained more (a curriculum, in the spirit of
    prioritized level replay); 0: uniform, as the paper."""
    pointer_head: bool = False
    """Give the actor a pointer head over the scenario's candidate targets (every landmark
    field and the own goal; ``GNNConfig.target_columns``, filled in from the scenario's
    observation layout when empty). False: a plain MLP head."""
    advance_bonus: float = 1.0
    """Reward to a robot when its GRU copy moves to a deeper automaton state (nearer the
    task's end). It replaces the scenario's per-sub-task ``reach_bonus`` (set to 0 while
    training), which a robot could farm by leaving and re-entering its target region."""
    normalize_cond: bool = True
    """Center and scale the policy's conditioning input by per-dimension statistics of
    the GRU states at segment starts (``TeamPolicy.set_cond_normalization``), computed
    once before training. Without it the near-saturated hidden state of the search-and-
    rescue policy's compiled GRU drove the conditioning layer's tanh into saturation: the
    shipped policy's actions did not change at all between the four task families."""
    violation_penalty: float = 2.0
    """Penalty to a robot when its GRU copy enters a dead automaton state (a violated
    constraint, e.g. rescuing the targets in the wrong order). Without it breaking the
    order cost only the rewards that would have followed, heavily discounted in a short
    segment, and the policy learned to ignore the order."""
    train_commands: bool = True
    """Sample the tasks' training paraphrases (False: the canonical command only; forced
    for compiled GRUs, which are exact on the canonical embeddings only)."""
    gamma: float = 0.99
    """Discount factor."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    clip_coef: float = 0.2
    """PPO ratio clip."""
    learning_rate: float = 1e-3
    """Adam learning rate."""
    anneal_lr: bool = True
    """Linearly anneal the learning rate to 0."""
    update_epochs: int = 4
    """PPO epochs per update."""
    n_minibatches: int = 4
    """Minibatches per epoch."""
    ent_coef: float = 0.0
    """Entropy bonus coefficient."""
    pointer_entropy_coef: float = 0.0
    """Bonus on the entropy of the pointer head's softmax over the candidate targets
    (``pointer_head``): keeps a robot from settling on one candidate before the reward
    has told them apart. 0: none. Tried against the Gaussian training distribution
    (``gnn.pointer_sampling=false``), where it rescued some stuck seeds and broke others;
    sampling the target (the default) is what made training reliable."""
    vf_coef: float = 0.5
    """Value loss coefficient."""
    max_grad_norm: float = 0.5
    """Gradient norm clip."""
    value_norm: bool = True
    """Normalize value targets with running statistics (MAPPO's ValueNorm)."""
    collision_penalty: float = 0.05
    """Reward subtracted per robot-robot contact of a robot in a step."""
    success_bonus: float = 5.0
    """Reward to every robot when the whole task is done (all methods)."""
    seed: int = 0
    """Seed of torch, numpy and the environments."""
    device: str = "cpu"
    """Torch device of the policy."""
    threads: int = 1
    """``torch.set_num_threads`` while training (1: on a loaded 2-core machine a second
    intra-op thread made small matmuls 15x slower)."""
    checkpoint_every: int = 25
    """Updates between checkpoints (and deterministic reseeds; 0: only at the end)."""
    log_dir: str | None = None
    """Folder for checkpoints and scalar logs (None: nothing written)."""
    resume: bool = True
    """Continue from ``log_dir``'s checkpoint when one exists."""
    init: str | None = None
    """Folder of a policy checkpoint to start from (fine-tuning, e.g. with other start
    states or scenario settings): its weights and value normalization, a fresh optimizer
    and frame count. Its policy shape and conditioning must match; ignored on resume."""
    time_limit_s: float | None = None
    """Stop (and checkpoint) after this much wall time."""
    progress: bool = True
    """Show a progress bar."""
    gnn: GNNConfig = field(default_factory=GNNConfig)
    """Policy and critic shape."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "tasks", tuple(self.tasks))
        object.__setattr__(
            self, "env_overrides", tuple((str(k), _tuplify(v)) for k, v in self.env_overrides)
        )
        if isinstance(self.gnn, dict):
            object.__setattr__(self, "gnn", GNNConfig(**self.gnn))
        if self.method not in METHODS:
            raise TrainError(f"MAPPOConfig.method must be one of {METHODS}, got {self.method!r}")
        if self.aggregate not in (*AGGREGATORS, *RELAYS):
            raise TrainError(
                f"MAPPOConfig.aggregate must be one of {[*AGGREGATORS, *RELAYS]}, "
                f"got {self.aggregate!r}"
            )
        if self.embedder not in ("minilm", "hashing"):
            raise TrainError(f"MAPPOConfig.embedder must be minilm or hashing: {self.embedder!r}")
        for name in ("n_envs", "rollout_steps", "total_frames", "segment_steps"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise TrainError(f"MAPPOConfig.{name} must be a positive int, got {value!r}")
        for name in ("update_epochs", "n_minibatches"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise TrainError(f"MAPPOConfig.{name} must be a positive int")
        if self.n_envs % self.n_minibatches:
            raise TrainError(
                f"MAPPOConfig.n_envs {self.n_envs} must be divisible by n_minibatches "
                f"{self.n_minibatches} (minibatches split whole copies)"
            )
        for name in (
            "gamma",
            "gae_lambda",
            "event_drop",
            "independent_subtask_prob",
            "start_priority",
        ):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise TrainError(f"MAPPOConfig.{name} must be in [0, 1]")
        if not 0.0 <= self.pointer_entropy_coef < math.inf:
            raise TrainError(
                f"MAPPOConfig.pointer_entropy_coef must be a finite number >= 0, "
                f"got {self.pointer_entropy_coef!r}"
            )
        if self.pointer_entropy_coef and not self.pointer_head:
            raise TrainError("MAPPOConfig.pointer_entropy_coef needs pointer_head=true")

    @property
    def conditioning_input(self) -> str:
        """``"gru"`` when the policy reads ``x_r``, ``"none"`` for the unconditioned baselines."""
        return "gru" if self.method in ("ours", "no-language") else "none"

    def to_json(self) -> dict:
        """A JSON-ready dict (``MAPPOConfig(**d)`` rebuilds it)."""
        return json.loads(json.dumps(dataclasses.asdict(self), default=list))


@dataclass
class TrainResult:
    """What :func:`train` returns."""

    policy: TeamPolicy
    """The trained policy (actor and critic)."""
    config: MAPPOConfig
    """The settings used."""
    frames: int
    """Team frames trained (resumed runs count the earlier ones too)."""
    wall_s: float
    """Wall time of this call (seconds)."""
    history: list[dict[str, float]]
    """One row of scalars per update of this call."""
    checkpoint: str | None = None
    """Folder of the last checkpoint (None without ``log_dir``)."""

    @property
    def frames_per_s(self) -> float:
        """Team frames per second over this call."""
        trained = sum(row["frames_this_update"] for row in self.history)
        return trained / self.wall_s if self.wall_s > 0 else 0.0


def target_columns(env) -> tuple[int, ...]:
    """First column of every 2-d target position in ``env``'s observation layout: its
    landmark fields (``points_fields``) and the own goal, when it has one."""
    layout = env.observation_layout
    fields = [*getattr(env, "points_fields", ()), *(["goal"] if "goal" in layout else [])]
    return tuple(c for name in fields for c in range(layout[name].start, layout[name].stop, 2))


def default_tasks(scenario: str) -> tuple[str, ...]:
    """The task ids trained on by default: every library task of the scenario."""
    library = load_library()
    return tuple(task.id for task in library if task.scenario == scenario)


def train(cfg: MAPPOConfig, env_fn: EnvFn | None = None) -> TrainResult:
    """Train the team policy with MAPPO; see the module docstring.

    Args:
        cfg: the settings.
        env_fn: ``env_fn(scenario, n_envs=..., seed=..., **overrides)`` returning a batched
            scenario (default :func:`teamdfa.envs.make_batched`).

    Returns:
        A :class:`TrainResult`.
    """
    with torch_threads(cfg.threads):
        return _train(cfg, env_fn)


def _train(cfg: MAPPOConfig, env_fn: EnvFn | None) -> TrainResult:
    start_time = time.perf_counter()
    # ---- seeding
    device = torch.device(cfg.device)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)

    # ---- tasks, environments, GRU copies
    setup = _Setup(cfg, env_fn)
    if cfg.pointer_head and not cfg.gnn.target_columns:
        columns = target_columns(setup.envs.parts[0])
        cfg = dataclasses.replace(cfg, gnn=dataclasses.replace(cfg.gnn, target_columns=columns))
        setup.cfg = cfg
    envs, B, N = setup.envs, setup.n_envs, setup.n_agents
    policy = TeamPolicy(envs.obs_dim, setup.cond_dim, cfg.gnn).to(device)
    optimizer = torch.optim.Adam(policy.parameters(), lr=cfg.learning_rate, eps=1e-5)
    value_norm = _RunningMeanStd()
    n_updates = math.ceil(cfg.total_frames / (B * cfg.rollout_steps))
    first_update, frames = 0, 0
    log_dir = Path(cfg.log_dir) if cfg.log_dir else None
    # Conditioning statistics: a resumed run has them, an init checkpoint may.
    needs_statistics = bool(cfg.normalize_cond and setup.cond_dim)
    if log_dir is not None and cfg.resume and (log_dir / "resume" / "state.json").is_file():
        first_update, frames = _load_resume(log_dir, policy, optimizer, value_norm, cfg, setup)
        needs_statistics = False
    elif cfg.init is not None:
        if _load_init(Path(cfg.init), policy, value_norm):
            needs_statistics = False
    if needs_statistics:
        policy.set_cond_normalization(*setup.cond_statistics(cfg.seed))

    # ---- storage (batch-first per step: (T, B, N, ...))
    T = cfg.rollout_steps
    b_obs = torch.zeros(T, B, N, envs.obs_dim)
    b_cond = torch.zeros(T, B, N, max(setup.cond_dim, 1))
    b_adjacency = torch.zeros(T, B, N, N, dtype=torch.bool)
    b_actions = torch.zeros(T, B, N, 2)
    b_logprobs = torch.zeros(T, B, N)
    b_rewards = torch.zeros(T, B, N)
    b_dones = torch.zeros(T, B)
    b_values = torch.zeros(T, B, N)

    history: list[dict[str, float]] = []
    logger = _ScalarLog(log_dir) if log_dir is not None else None
    progress = _Progress(cfg.progress, n_updates, first_update)
    checkpoint_path: str | None = None
    if first_update > 0:  # a resumed run reseeds exactly as the boundary did
        torch.manual_seed(cfg.seed + first_update)
        rng = np.random.default_rng(cfg.seed + first_update)
    obs, adjacency = setup.reset_all(cfg.seed + first_update, rng)
    episode_return = np.zeros(B)
    finished_returns: list[float] = []
    finished_success: list[float] = []
    update = first_update
    try:
        for update in range(first_update, n_updates):
            boundary = cfg.checkpoint_every and update % cfg.checkpoint_every == 0
            if boundary and update != first_update:  # reseed like a resumed run would
                torch.manual_seed(cfg.seed + update)
                rng = np.random.default_rng(cfg.seed + update)
                obs, adjacency = setup.reset_all(cfg.seed + update, rng)
                episode_return[:] = 0
            update_start = time.perf_counter()
            if cfg.anneal_lr:
                optimizer.param_groups[0]["lr"] = cfg.learning_rate * (1.0 - update / n_updates)

            # ---- rollout
            policy.eval()
            for step in range(T):
                cond = setup.cond()
                obs_t = torch.as_tensor(obs)
                adjacency_t = torch.as_tensor(adjacency)
                with torch.no_grad():
                    dist = policy.distribution(obs_t, cond, adjacency_t)
                    action = dist.sample()
                    b_logprobs[step] = dist.log_prob(action)
                    b_values[step] = policy.critic(obs_t, cond)
                b_obs[step], b_adjacency[step], b_actions[step] = obs_t, adjacency_t, action
                if cond is not None:
                    b_cond[step] = cond
                result = envs.step(policy.to_command(action).numpy())
                reward = setup.rewards(result)
                done = result.terminated | result.truncated
                truncated = result.truncated & ~result.terminated
                reward += setup.step_gru(result)
                if truncated.any():  # bootstrap the cut-off segment from its last state
                    ids = np.flatnonzero(truncated)
                    final_cond = setup.cond()
                    with torch.no_grad():
                        final = policy.critic(
                            torch.as_tensor(result.final_obs[ids]),
                            None if final_cond is None else final_cond[ids],
                        )
                    reward[ids] += cfg.gamma * value_norm.denormalize(final).numpy()
                episode_return += reward.mean(axis=1)
                b_rewards[step] = torch.as_tensor(reward)
                b_dones[step] = torch.as_tensor(done, dtype=torch.float32)
                if done.any():
                    ids = np.flatnonzero(done)
                    finished_returns.extend(episode_return[ids].tolist())
                    finished_success.extend(result.success[ids].astype(float).tolist())
                    episode_return[ids] = 0
                    setup.finish_segments(ids, result.success[ids])
                    setup.reset_copies(ids, rng)
                obs, adjacency = setup.observations(result.obs), result.adjacency

            # ---- advantages (GAE on denormalized values)
            with torch.no_grad():
                next_value = value_norm.denormalize(
                    policy.critic(torch.as_tensor(obs), setup.cond())
                )
                values = value_norm.denormalize(b_values)
                b_advantages = torch.zeros_like(b_rewards)
                last = torch.zeros(B, N)
                for t in reversed(range(T)):
                    following = next_value if t == T - 1 else values[t + 1]
                    alive = (1.0 - b_dones[t]).unsqueeze(-1)
                    delta = b_rewards[t] + cfg.gamma * following * alive - values[t]
                    last = delta + cfg.gamma * cfg.gae_lambda * alive * last
                    b_advantages[t] = last
                b_returns = b_advantages + values
            if cfg.value_norm:
                value_norm.update(b_returns)
            b_targets = value_norm.normalize(b_returns)

            # ---- minibatch epochs (samples are whole teams at one step)
            policy.train()
            flat = T * B
            f_obs, f_cond = b_obs.reshape(flat, N, -1), b_cond.reshape(flat, N, -1)
            f_adjacency, f_actions = b_adjacency.reshape(flat, N, N), b_actions.reshape(flat, N, 2)
            f_logprobs, f_advantages = b_logprobs.reshape(flat, N), b_advantages.reshape(flat, N)
            f_targets, f_values = b_targets.reshape(flat, N), b_values.reshape(flat, N)
            minibatch = flat // cfg.n_minibatches
            clip_fractions, approx_kls = [], []
            for _epoch in range(cfg.update_epochs):
                order = torch.randperm(flat)
                for begin in range(0, flat, minibatch):
                    mb = order[begin : begin + minibatch]
                    mb_cond = f_cond[mb] if setup.cond_dim else None
                    dist = policy.distribution(f_obs[mb], mb_cond, f_adjacency[mb])
                    mb_logprobs = dist.log_prob(f_actions[mb])
                    log_ratio = mb_logprobs - f_logprobs[mb]
                    ratio = log_ratio.exp()
                    with torch.no_grad():
                        approx_kls.append(float(((ratio - 1) - log_ratio).mean()))
                        clip_fractions.append(
                            float(((ratio - 1).abs() > cfg.clip_coef).float().mean())
                        )
                    mb_advantages = f_advantages[mb]
                    mb_advantages = (mb_advantages - mb_advantages.mean()) / (
                        mb_advantages.std() + 1e-8
                    )
                    pg_loss = torch.max(
                        -mb_advantages * ratio,
                        -mb_advantages * ratio.clamp(1 - cfg.clip_coef, 1 + cfg.clip_coef),
                    ).mean()
                    mb_values = policy.critic(f_obs[mb], mb_cond)
                    clipped = f_values[mb] + (mb_values - f_values[mb]).clamp(
                        -cfg.clip_coef, cfg.clip_coef
                    )
                    v_loss = (
                        0.5
                        * torch.max(
                            (mb_values - f_targets[mb]) ** 2, (clipped - f_targets[mb]) ** 2
                        ).mean()
                    )
                    entropy = dist.entropy().mean()
                    loss = pg_loss - cfg.ent_coef * entropy + cfg.vf_coef * v_loss
                    if cfg.pointer_entropy_coef:
                        logits = policy.actor_net.pointer_logits
                        weights = torch.log_softmax(logits, dim=-1)
                        spread = -(weights.exp() * weights).sum(-1).mean()
                        loss = loss - cfg.pointer_entropy_coef * spread
                    optimizer.zero_grad()
                    loss.backward()
                    torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.max_grad_norm)
                    optimizer.step()

            # ---- logging
            frames += B * T
            recent = finished_returns[-200:]
            row = {
                "update": update + 1,
                "frames": frames,
                "frames_this_update": B * T,
                "fps": B * T / (time.perf_counter() - update_start),
                "episode_return": float(np.mean(recent)) if recent else float("nan"),
                "success_rate": float(np.mean(finished_success[-200:]))
                if finished_success
                else float("nan"),
                "policy_loss": float(pg_loss.detach()),
                "value_loss": float(v_loss.detach()),
                "entropy": float(entropy.detach()),
                "approx_kl": float(np.mean(approx_kls)),
                "clip_fraction": float(np.mean(clip_fractions)),
                "learning_rate": float(optimizer.param_groups[0]["lr"]),
                "worst_start_success": setup.worst_start(),
                "wall_s": time.perf_counter() - start_time,
            }
            history.append(row)
            if logger is not None:
                logger.write(row)
            progress.advance(row)
            next_update = update + 1
            at_boundary = cfg.checkpoint_every and next_update % cfg.checkpoint_every == 0
            out_of_time = (
                cfg.time_limit_s is not None and time.perf_counter() - start_time > cfg.time_limit_s
            )
            if log_dir is not None and (at_boundary or next_update == n_updates or out_of_time):
                checkpoint_path = _save(
                    log_dir, policy, optimizer, value_norm, cfg, setup, next_update, frames
                )
            if out_of_time:
                break
    finally:
        progress.close()
    return TrainResult(
        policy=policy.eval(),
        config=cfg,
        frames=frames,
        wall_s=time.perf_counter() - start_time,
        history=history,
        checkpoint=checkpoint_path,
    )


# ---------------------------------------------------------------------- the setup
class _Setup:
    """Environments per task group, GRU copies, command tables, reward maps."""

    def __init__(self, cfg: MAPPOConfig, env_fn: EnvFn | None) -> None:
        from teamdfa.envs import make_batched

        self.cfg = cfg
        env_fn = env_fn or make_batched
        library = load_library()
        ids = cfg.tasks or default_tasks(cfg.scenario)
        tasks = [library[i] for i in ids]
        for task in tasks:
            if task.scenario != cfg.scenario:
                raise TrainError(f"task {task.id!r} runs in {task.scenario}, not {cfg.scenario}")
        self.tasks = tasks
        overrides = dict(cfg.env_overrides)
        overrides["max_steps"] = cfg.segment_steps
        if cfg.scenario == "multi_room" and "random_rooms" not in overrides:
            # Random starts in every room, the goal room too: the goal room's own task
            # ("multi-room/from-room-4") trains only on robots that start there.
            from teamdfa.envs.multi_room import MultiRoomConfig

            n_rooms = int(overrides.get("n_rooms", MultiRoomConfig.n_rooms))
            overrides["random_rooms"] = tuple(range(1, n_rooms + 1))
        # The automaton's advance bonus replaces the per-sub-task reach bonus (farmable).
        overrides.setdefault("reach_bonus", 0.0)
        # Tasks that need different scenario settings (retrieve-the-flag's task_flags)
        # get their own batch of copies; the copies are split evenly over the groups.
        groups: dict[str, list[int]] = {}
        group_overrides: dict[str, dict] = {}
        for t, task in enumerate(tasks):
            extra = task_env_overrides(task)
            if cfg.scenario == "multi_room":
                extra = {}
            key = json.dumps(extra, sort_keys=True)
            groups.setdefault(key, []).append(t)
            group_overrides[key] = extra
        keys = list(groups)
        if cfg.n_envs < len(keys):
            raise TrainError(f"n_envs {cfg.n_envs} is below the {len(keys)} task groups")
        sizes = [cfg.n_envs // len(keys) + (g < cfg.n_envs % len(keys)) for g in range(len(keys))]
        parts = [
            env_fn(cfg.scenario, n_envs=size, seed=cfg.seed + g, **overrides, **group_overrides[k])
            for g, (k, size) in enumerate(zip(keys, sizes, strict=True))
        ]
        self.envs = _Concat(parts)
        self.group_tasks = [groups[k] for k in keys]
        self.copy_group = np.repeat(np.arange(len(keys)), sizes)
        self.n_envs, self.n_agents = self.envs.n_envs, self.envs.n_agents
        # ---- the frozen GRU and the command tables
        self.embedder = _make_embedder(cfg.embedder)
        self.model = _load_or_compile(cfg, tasks, self.embedder)
        compiled = cfg.distiller is None
        self.commands = [
            (task.command,) if (compiled or not cfg.train_commands) else task.commands
            for task in tasks
        ]
        texts = sorted({c for commands in self.commands for c in commands})
        vectors = np.asarray(self.embedder.embed(texts), dtype=np.float32)
        row = {text: i for i, text in enumerate(texts)}
        self.reasoner = TeamReasoner(
            self.model, self.envs.event_names, cfg.aggregate, cfg.event_drop, seed=cfg.seed
        )
        projected = self.reasoner.project(vectors)
        self.projected = [projected[[row[c] for c in commands]] for commands in self.commands]
        self.language_free: TeamReasoner | None = None
        if cfg.method == "no-language":
            self.language_free = TeamReasoner(
                self.model, self.envs.event_names, cfg.aggregate, cfg.event_drop, seed=cfg.seed + 1
            )
            self.mean_projected = self.reasoner.project(vectors.mean(axis=0, keepdims=True))[0]
        self.cond_dim = self.model.config.hidden if cfg.conditioning_input == "gru" else 0
        roles = scenario_roles(self.envs.parts[0])
        self.map = SubtaskMap.build(
            tasks,
            self.model.config.subtasks,
            self.envs.subtasks,
            self.n_agents,
            roles,
            self.envs.parts[0].config,
        )
        self.final_weights = np.stack([_final_weights(cfg.scenario, self.envs) for _ in tasks])
        model_events = self.model.config.events
        #: per task: (state, word of GRU event indices reaching it) for every start state
        self.start_words = [
            [
                (q, np.array([model_events.index(e) for e in word], dtype=np.int64))
                for q, word in shortest_words(task.dfa, model_events, cfg.max_prefix).items()
                if q == task.dfa.initial or useful[q]
            ]
            for t, task in enumerate(tasks)
            for useful in [self._useful_starts(t, task)]
        ]
        self.task_index = np.zeros((self.n_envs, self.n_agents), dtype=np.int64)
        self._restage: np.ndarray | None = None
        #: per task: running success rate and segment count of each start state
        self.start_success = [np.zeros(len(words)) for words in self.start_words]
        self.start_count = [np.zeros(len(words), dtype=np.int64) for words in self.start_words]
        #: per robot of each copy: the start state of its segment, whether it advanced
        self.start_choice = np.zeros((self.n_envs, self.n_agents), dtype=np.int64)
        self.advanced = np.zeros((self.n_envs, self.n_agents), dtype=bool)

    def _useful_starts(self, t: int, task: Task) -> np.ndarray:
        """``(n_states,)`` bool: states worth starting a segment in. Not a dead state (a
        violated constraint: nothing left to do), and not an accepting state unless some
        robot still has a shaped reward there (the navigation scenarios' ``"Task
        complete"`` still means reaching the own goal: a robot that heard a teammate's
        ``Goal`` early must learn to carry on)."""
        useful = live_mask(task.dfa)
        names = {str(name): c for c, name in enumerate(self.model.config.subtasks)}
        for q in task.dfa.accepting:
            classes = [names.get(str(task.dfa.labels[q])), names.get(task.descriptions[q])]
            useful[q] = any(c is not None and self.map.weights[t, :, c].any() for c in classes)
        return useful

    # ---- resets
    def reset_all(self, seed: int, rng: np.random.Generator):
        self.reasoner.rng = np.random.default_rng(seed)
        obs = self.envs.reset(seed)
        self.reasoner.state = None
        if self.language_free is not None:
            self.language_free.state = None
        self.reset_copies(np.arange(self.n_envs), rng, first=True)
        return self.observations(obs), self.envs.adjacency()

    def finish_segments(self, ids: np.ndarray, success: np.ndarray) -> None:
        """Count the segments of copies ``ids`` that just ended (``success``: the team's)
        into each robot's start-state rate: it succeeded when its automaton advanced."""
        won = self.advanced[ids] | np.asarray(success, dtype=bool)[:, None]
        for task, choice, ok in zip(
            self.task_index[ids].ravel(), self.start_choice[ids].ravel(), won.ravel(), strict=True
        ):
            count = self.start_count[task][choice] = self.start_count[task][choice] + 1
            rate = max(START_RATE, 1.0 / count)
            self.start_success[task][choice] += rate * (
                float(ok) - self.start_success[task][choice]
            )

    def worst_start(self) -> float:
        """Lowest running success rate over the start states seen so far (nan: none yet)."""
        seen = [s[c > 0] for s, c in zip(self.start_success, self.start_count, strict=True)]
        rates = np.concatenate(seen) if seen else np.zeros(0)
        return float(rates.min()) if len(rates) else math.nan

    def _start_probabilities(self, task: int) -> np.ndarray:
        """The mixture of uniform and prioritized (failing) start states of ``task``."""
        p = self.cfg.start_priority
        n = len(self.start_words[task])
        failing = 1.0 - self.start_success[task] + 0.05
        return (1.0 - p) / n + p * failing / failing.sum()

    def reset_copies(self, ids: np.ndarray, rng: np.random.Generator, first: bool = False):
        """New segment in copies ``ids`` (their environments were reset already)."""
        N = self.n_agents
        k = len(ids)
        tasks = np.zeros((k, N), dtype=np.int64)
        for i, e in enumerate(ids):
            candidates = self.group_tasks[self.copy_group[e]]
            tasks[i] = self._robot_tasks(e, candidates, rng)
        self.task_index[ids] = tasks
        C = self.projected[0].shape[-1]
        projected = torch.zeros(k, N, C, dtype=self.reasoner.dtype)
        for i in range(k):
            for r in range(N):
                table = self.projected[tasks[i, r]]
                projected[i, r] = table[rng.integers(len(table))]
        self.reasoner.reset(projected, None if first else ids)
        words, self.start_choice[ids] = self._prefixes(tasks, rng)
        self.advanced[ids] = False
        self.reasoner.advance(words, None if first else ids)
        if self.language_free is not None:
            blank = self.mean_projected.expand(k, N, -1)
            self.language_free.reset(blank, None if first else ids)
            self.language_free.advance(words, None if first else ids)
        self._stage(ids, words)

    def observations(self, obs: np.ndarray) -> np.ndarray:
        """``obs (B, N, obs_dim)`` with the copies staged since the last call refreshed."""
        if self._restage is not None and len(self._restage):
            obs = obs.copy()
            obs[self._restage] = self.envs.current_obs()[self._restage]
        self._restage = None
        return obs

    def _stage(self, ids: np.ndarray, words: np.ndarray) -> None:
        """Make the scenarios match the start states: each copy replays its robots' start
        words (``Scenario.stage_events``: retrieve-the-flag's flags carried or delivered,
        search-and-rescue's targets found, lifted or rescued, multi-room's gates open)."""
        events = self.model.config.events
        staged = []
        for g, part in enumerate(self.envs.parts):
            mine = np.flatnonzero(self.copy_group[ids] == g)
            if not len(mine):
                continue
            names = [
                [[events[code] for code in word if code >= 0] for word in words[i]] for i in mine
            ]
            if not any(any(team) for team in names):
                continue
            changed = part.stage_events(ids[mine] - self.envs.offsets[g], names)
            if len(changed):
                staged.append(np.asarray(changed, dtype=np.int64) + self.envs.offsets[g])
        if staged:
            new = np.concatenate(staged)
            old = self._restage if self._restage is not None else np.zeros(0, np.int64)
            self._restage = np.union1d(old, new)

    def _robot_tasks(self, e: int, candidates: list[int], rng) -> np.ndarray:
        if self.cfg.scenario == "multi_room":
            # Each robot gets the command of the room it starts in (paper, Sec. V-B).
            x = self.envs.position(e)[:, 0]
            width = self.envs.parts[0].config.room_width
            rooms = np.clip((x // width).astype(int) + 1, 1, 4)
            by_room = {}
            for t in candidates:
                task = self.tasks[t]
                room = 1 if task.id == "multi-room" else int(task.id.rsplit("-", 1)[-1])
                by_room[room] = t
            return np.array([by_room.get(int(room), candidates[0]) for room in rooms])
        return np.full(self.n_agents, candidates[rng.integers(len(candidates))])

    def _prefixes(self, tasks: np.ndarray, rng) -> tuple[np.ndarray, np.ndarray]:
        """Start-state words ``(k, N, L)`` of GRU event indices (``-1`` padded) and the
        ``(k, N)`` indices of the start states in ``start_words``.

        Each robot's start state is drawn over its task's states within ``max_prefix``
        events (uniformly; ``start_priority`` favours failing ones); shared (one draw for
        the team) unless the segment is independent."""
        cfg = self.cfg
        k, N = tasks.shape
        L = max(cfg.max_prefix, 1)
        words = np.full((k, N, L), -1, dtype=np.int64)
        choices = np.zeros((k, N), dtype=np.int64)
        if cfg.max_prefix == 0:
            return words, choices
        for i in range(k):
            independent = rng.random() < cfg.independent_subtask_prob
            shared: int | None = None
            for r in range(N):
                options = self.start_words[tasks[i, r]]
                same_task = r > 0 and tasks[i, r] == tasks[i, 0]
                if shared is not None and same_task and not independent:
                    choice = shared
                elif cfg.start_priority:
                    p = self._start_probabilities(int(tasks[i, r]))
                    choice = int(rng.choice(len(options), p=p))
                else:
                    choice = int(rng.integers(len(options)))
                if r == 0:
                    shared = choice
                choices[i, r] = choice
                word = options[choice][1]
                words[i, r, : len(word)] = word
        return words, choices

    def cond_statistics(
        self, seed: int, resets: int = 8, floor: float = 0.5
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(shift, scale)`` of the conditioning input over ``resets`` rounds of segment
        starts (every robot of every copy; random start states of every task): the mean,
        and ``1 / max(std, floor)`` (a dimension that never moved is only centered)."""
        rng = np.random.default_rng(seed + 7_919)
        samples = []
        for k in range(resets):
            self.reset_all(seed + 7_919 + k, rng)
            samples.append(self.cond().reshape(-1, self.cond_dim).double().numpy())
        states = np.concatenate(samples)
        scale = 1.0 / np.maximum(states.std(axis=0), floor)
        return states.mean(axis=0), scale

    # ---- per step
    def cond(self) -> torch.Tensor | None:
        if self.cfg.conditioning_input != "gru":
            return None
        source = self.language_free if self.language_free is not None else self.reasoner
        return source.state.float()

    def step_gru(self, result) -> np.ndarray:
        """Step the GRU copies on the step's events; returns the ``(B, N)`` advance bonus."""
        before = self.reasoner.classes().numpy()
        self.reasoner.step(result.events, result.adjacency)
        if self.language_free is not None:
            self.language_free.step(result.events, result.adjacency)
        cfg = self.cfg
        after = self.reasoner.classes().numpy()[..., None]
        before = before[..., None]
        depth = self.map.depth[self.task_index]  # (B, N, n_classes)
        gain = np.take_along_axis(depth, after, -1) > np.take_along_axis(depth, before, -1)
        self.advanced |= gain[..., 0]
        if cfg.method == "vanilla-rl" or not (cfg.advance_bonus or cfg.violation_penalty):
            return np.zeros((self.n_envs, self.n_agents), dtype=np.float32)
        dead = self.map.dead[self.task_index]
        broke = np.take_along_axis(dead, after, -1) & ~np.take_along_axis(dead, before, -1)
        reward = cfg.advance_bonus * gain[..., 0] - cfg.violation_penalty * broke[..., 0]
        return reward.astype(np.float32)

    def rewards(self, result) -> np.ndarray:
        """``(B, N)`` rewards of the step just taken (before the GRU copies step)."""
        cfg = self.cfg
        subtask_rewards = self.envs.subtask_rewards()
        if cfg.method == "vanilla-rl":
            if cfg.scenario == "search_rescue":
                reward = np.repeat(result.task_reward[:, None], self.n_agents, axis=1)
            else:
                weights = self.final_weights[self.task_index, np.arange(self.n_agents)]
                reward = np.einsum("bns,bns->bn", weights, subtask_rewards)
        else:
            classes = self.reasoner.classes().numpy()
            reward = self.map.rewards(subtask_rewards, self.task_index, classes)
        reward = reward + cfg.success_bonus * result.success[:, None]
        if cfg.collision_penalty:
            reward = reward - cfg.collision_penalty * self.envs.contacts()
        return reward.astype(np.float32)


def _final_weights(scenario: str, envs) -> np.ndarray:
    """``(N, S)`` weights of the final sub-task (vanilla RL's only reward)."""
    if scenario == "search_rescue":
        return np.zeros((envs.n_agents, len(envs.subtasks)))
    row = env_subtask_weights("Go to goal", scenario, envs.subtasks, envs.parts[0].config)
    return np.broadcast_to(row, (envs.n_agents, len(envs.subtasks))).copy()


class _Concat:
    """Several batched scenarios (same scenario, different settings) as one batch."""

    def __init__(self, parts: list) -> None:
        self.parts = parts
        first = parts[0]
        self.n_agents, self.obs_dim = first.n_agents, first.obs_dim
        self.event_names, self.subtasks = first.event_names, first.subtasks
        self.sizes = [p.n_envs for p in parts]
        self.offsets = np.cumsum([0, *self.sizes])
        self.n_envs = int(self.offsets[-1])
        self.radius = first.config.robot_radius

    def reset(self, seed: int) -> np.ndarray:
        return np.concatenate([p.reset(seed=seed + g) for g, p in enumerate(self.parts)])

    def adjacency(self) -> np.ndarray:
        return np.concatenate([p.adjacency for p in self.parts])

    def position(self, e: int) -> np.ndarray:
        g = int(np.searchsorted(self.offsets, e, side="right") - 1)
        return self.parts[g].pos[e - self.offsets[g]]

    def step(self, actions: np.ndarray):
        results = [
            p.step(actions[self.offsets[g] : self.offsets[g + 1]]) for g, p in enumerate(self.parts)
        ]
        if len(results) == 1:
            result = results[0]
        else:
            result = type(results[0])(
                **{
                    f.name: np.concatenate([getattr(r, f.name) for r in results])
                    for f in dataclasses.fields(results[0])
                    if f.name != "final_obs"
                }
            )
            if any(r.final_obs is not None for r in results):
                result.final_obs = np.concatenate(
                    [r.obs if r.final_obs is None else r.final_obs for r in results]
                )
        if result.final_obs is None:
            result.final_obs = result.obs
        return result

    def subtask_rewards(self) -> np.ndarray:
        return np.concatenate([p.subtask_rewards() for p in self.parts])

    def current_obs(self) -> np.ndarray:
        """``(B, N, obs_dim)`` the copies' observations now (after any staging)."""
        return np.concatenate([p.obs for p in self.parts])

    def contacts(self) -> np.ndarray:
        """``(B, N)`` robot-robot contacts of each robot now."""
        pos = np.concatenate([p.pos for p in self.parts])
        gap = np.linalg.norm(pos[:, :, None] - pos[:, None], axis=-1)
        touching = gap < 2 * self.radius + 1e-3
        return touching.sum(-1) - 1


def _make_embedder(name: str):
    from teamdfa.extract.embed import HashingEmbedder, MiniLMEmbedder

    return HashingEmbedder(dim=384) if name == "hashing" else MiniLMEmbedder()


def _load_or_compile(cfg: MAPPOConfig, tasks: list[Task], embedder):
    if cfg.distiller is not None:
        from teamdfa.extract.checkpoint import load_model

        return load_model(cfg.distiller).float().eval()
    from teamdfa.extract.compile import compile_dfa, compile_dfas

    if len(tasks) == 1:
        return compile_dfa(tasks[0].dfa, embed_dim=embedder.dim, dtype=torch.float32)
    vectors = np.asarray(embedder.embed([t.command for t in tasks]), dtype=np.float64)
    return compile_dfas([t.dfa for t in tasks], vectors, dtype=torch.float32)


# ------------------------------------------------------------- value normalization
class _RunningMeanStd:
    """Running mean and variance of the returns (scalar), Welford-merged per update."""

    def __init__(self) -> None:
        self.mean, self.var, self.count = 0.0, 1.0, 1e-4

    def update(self, x: torch.Tensor) -> None:
        batch_mean, batch_var, n = float(x.mean()), float(x.var()), x.numel()
        delta, total = batch_mean - self.mean, self.count + n
        self.mean += delta * n / total
        m2 = self.var * self.count + batch_var * n + delta**2 * self.count * n / total
        self.var, self.count = m2 / total, total

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / math.sqrt(self.var + 1e-8)

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        return x * math.sqrt(self.var + 1e-8) + self.mean


# --------------------------------------------------------------------- checkpoints
def _save(log_dir: Path, policy, optimizer, value_norm, cfg, setup, update: int, frames: int):
    from safetensors.torch import save_file
    from teamdfa.extract.checkpoint import save_model

    log_dir.mkdir(parents=True, exist_ok=True)
    resume = log_dir / "resume"
    resume.mkdir(exist_ok=True)
    save_file(
        {k: v.contiguous() for k, v in policy.state_dict().items()},
        str(log_dir / "policy.safetensors.tmp"),
    )
    (log_dir / "policy.safetensors.tmp").replace(log_dir / "policy.safetensors")
    if not (log_dir / "gru" / "weights.safetensors").is_file():
        save_model(setup.model, log_dir / "gru")
    config = {
        "schema": "teamdfa.policy/1",
        "mappo": cfg.to_json(),
        "obs_dim": setup.envs.obs_dim,
        "cond_dim": setup.cond_dim,
        "n_agents": setup.n_agents,
        "event_names": list(setup.envs.event_names),
        "task_ids": [t.id for t in setup.tasks],
    }
    _write_json(log_dir / "config.json", config)
    tensors, meta = {}, {"param_groups": [], "state_keys": []}
    state = optimizer.state_dict()
    for group in state["param_groups"]:
        meta["param_groups"].append({k: v for k, v in group.items()})
    for index, values in state["state"].items():
        for key, value in values.items():
            tensors[f"opt.{index}.{key}"] = (
                torch.as_tensor(value).reshape(-1).clone() if key == "step" else value.contiguous()
            )
            meta["state_keys"].append([int(index), key])
    save_file(tensors or {"empty": torch.zeros(1)}, str(resume / "state.safetensors.tmp"))
    (resume / "state.safetensors.tmp").replace(resume / "state.safetensors")
    meta.update(
        update=update,
        frames=frames,
        value_norm=[value_norm.mean, value_norm.var, value_norm.count],
        start_success=[rates.tolist() for rates in setup.start_success],
        start_count=[counts.tolist() for counts in setup.start_count],
    )
    _write_json(resume / "state.json", meta)
    return str(log_dir)


#: Settings a checkpoint written before they existed ran with, where that is not today's
#: default (a missing key otherwise means the default).
_BEFORE_SAVED = {"gnn.pointer_sampling": False}


def _flat_config(config: dict) -> dict:
    """A MAPPO config's JSON with the GNN fields as ``gnn.KEY``."""
    flat = {k: v for k, v in config.items() if k != "gnn"}
    flat.update({f"gnn.{k}": v for k, v in config.get("gnn", {}).items()})
    return flat


def _load_resume(log_dir: Path, policy, optimizer, value_norm, cfg, setup) -> tuple[int, int]:
    from safetensors.torch import load_file

    saved = _flat_config(json.loads((log_dir / "config.json").read_text())["mappo"])
    current = _flat_config(cfg.to_json())
    defaults = _flat_config(MAPPOConfig(scenario=cfg.scenario).to_json())
    differs = sorted(
        k
        for k in current
        if k not in ("total_frames", "progress", "time_limit_s", "resume", "log_dir", "threads")
        and current[k] != saved.get(k, _BEFORE_SAVED.get(k, defaults.get(k)))
    )
    if differs:
        raise TrainError(f"{log_dir}: cannot resume, config differs in {differs}")
    policy.load_state_dict(load_file(str(log_dir / "policy.safetensors")))
    meta = json.loads((log_dir / "resume" / "state.json").read_text())
    tensors = load_file(str(log_dir / "resume" / "state.safetensors"))
    state: dict[int, dict] = {}
    for index, key in meta["state_keys"]:
        value = tensors[f"opt.{index}.{key}"]
        state.setdefault(int(index), {})[key] = value.reshape(()) if key == "step" else value
    optimizer.load_state_dict({"state": state, "param_groups": meta["param_groups"]})
    value_norm.mean, value_norm.var, value_norm.count = meta["value_norm"]
    # Checkpoints from before the start-state rates: they start afresh.
    for task, rates in enumerate(meta.get("start_success", ())):
        setup.start_success[task][:] = rates
        setup.start_count[task][:] = meta["start_count"][task]
    return int(meta["update"]), int(meta["frames"])


def _load_init(source: Path, policy, value_norm) -> bool:
    """Weights (and value normalization, when saved) of checkpoint ``source``; whether it
    carried a conditioning normalization."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    weights = source / "policy.safetensors"
    if not weights.is_file():
        raise TrainError(f"init {source}: no policy.safetensors there")
    try:
        state = load_file(str(weights))
    except (SafetensorError, OSError) as error:
        raise TrainError(f"init {source}: unreadable policy.safetensors ({error})") from None
    try:
        policy.load_state_dict(state)
    except RuntimeError as error:
        first = str(error).strip().splitlines()[-1].strip()
        raise TrainError(f"init {source}: the policy's shape differs ({first})") from None
    meta = source / "resume" / "state.json"
    if meta.is_file():
        value_norm.mean, value_norm.var, value_norm.count = json.loads(meta.read_text())[
            "value_norm"
        ]
    return any(key.endswith(".cond_shift") for key in state)


def _write_json(path: Path, data: dict) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=2))
    tmp.replace(path)


@dataclass
class LoadedPolicy:
    """A trained policy checkpoint with its frozen GRU (see :func:`load_policy`)."""

    policy: TeamPolicy
    """The actor-critic, in eval mode."""
    config: MAPPOConfig
    """The training settings."""
    model: Any
    """The frozen distiller GRU."""
    task_ids: tuple[str, ...]
    """The tasks it was trained on."""
    _embedder: Any = field(default=None, repr=False)

    def reasoner(
        self,
        env_event_names,
        aggregate: str | None = None,
        event_drop: float = 0.0,
        seed: int | None = None,
    ) -> TeamReasoner:
        """Fresh per-robot GRU copies for an environment's event columns."""
        return TeamReasoner(
            self.model, env_event_names, aggregate or self.config.aggregate, event_drop, seed
        )

    def embedder(self):
        """The command embedder used in training (built once, then reused)."""
        if self._embedder is None:
            self._embedder = _make_embedder(self.config.embedder)
        return self._embedder

    def task_for_command(self, command: str) -> Task | None:
        """The trained task whose commands (training or held-out) contain ``command``."""
        library = load_library()
        for task_id in self.task_ids:
            task = library[task_id]
            if command in task.texts("all"):
                return task
        return None


def load_policy(directory: str | Path) -> LoadedPolicy:
    """Load a checkpoint folder written by :func:`train` (safetensors + JSON only)."""
    from safetensors.torch import load_file
    from teamdfa.extract.checkpoint import load_model

    directory = Path(directory)
    path = directory / "config.json"
    if not path.is_file():
        raise TrainError(f"{path}: missing policy checkpoint config")
    data = json.loads(path.read_text())
    if data.get("schema") != "teamdfa.policy/1":
        raise TrainError(f"{path}: schema {data.get('schema')!r}, expected 'teamdfa.policy/1'")
    mappo = dict(data["mappo"])
    mappo["gnn"] = GNNConfig(**{"actor_ignores": (), **mappo["gnn"]})  # older checkpoints
    cfg = MAPPOConfig(**mappo)
    policy = TeamPolicy(data["obs_dim"], data["cond_dim"], cfg.gnn)
    try:
        policy.load_state_dict(load_file(str(directory / "policy.safetensors")))
    except (RuntimeError, FileNotFoundError) as error:
        raise TrainError(f"{directory / 'policy.safetensors'}: {error}") from error
    model = load_model(directory / "gru").float().eval()
    # Inference reads the first conditioning layer's weights directly (numpy controller,
    # onboard step, ONNX export): fold the normalization into them.
    policy.fold_cond_normalization()
    return LoadedPolicy(policy.eval(), cfg, model, tuple(data["task_ids"]))


# ------------------------------------------------------------------ logs, progress
class _ScalarLog:
    """TensorBoard-style scalars, one row per update, to ``scalars.csv`` and ``.jsonl``."""

    def __init__(self, directory: Path) -> None:
        directory.mkdir(parents=True, exist_ok=True)
        self.csv_path = directory / "scalars.csv"
        self.json_path = directory / "scalars.jsonl"
        self.columns: list[str] | None = None
        if self.csv_path.is_file():  # a resumed run keeps the columns it started with
            with self.csv_path.open(newline="") as handle:
                self.columns = next(csv.reader(handle), None)

    def write(self, row: dict[str, float]) -> None:
        new = not self.columns
        if new:
            self.columns = list(row)
        with self.csv_path.open("w" if new else "a", newline="") as handle:
            # Columns added since the run started go to the JSON lines only.
            writer = csv.DictWriter(handle, fieldnames=self.columns, extrasaction="ignore")
            if new:
                writer.writeheader()
            writer.writerow(row)
        with self.json_path.open("a") as handle:
            handle.write(json.dumps(row) + "\n")


class _Progress:
    """A rich progress bar with ETA (disabled in tests)."""

    def __init__(self, enabled: bool, total: int, completed: int) -> None:
        self.bar = None
        if enabled:
            from rich.console import Console
            from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

            self.bar = Progress(
                TextColumn("MAPPO"),
                BarColumn(),
                TextColumn("{task.fields[info]}"),
                TimeRemainingColumn(),
                console=Console(stderr=True),
            )
            self.bar.start()
            self.task = self.bar.add_task("train", total=total, completed=completed, info="")

    def advance(self, row: dict[str, float]) -> None:
        if self.bar is not None:
            info = (
                f"{row['frames']:,} fr  {row['fps']:,.0f} fr/s  "
                f"ret {row['episode_return']:.2f}  succ {row['success_rate']:.2f}"
            )
            self.bar.update(self.task, advance=1, info=info)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


def _tuplify(value: Any) -> Any:
    return tuple(_tuplify(v) for v in value) if isinstance(value, list | tuple) else value


del RolloutError  # re-exported from rollout only
