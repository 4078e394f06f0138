"""Batched runner: many copies of a scenario stepped together, numpy in and out.

:func:`make_batched` returns an object with the :class:`teamdfa.envs.base.Scenario`
batch interface: ``reset(seed, subtasks) -> obs``, ``step(actions) -> StepResult``
(arrays shaped ``(n_envs, n_agents, ...)``, auto-reset), ``set_subtasks``,
``subtask_rewards``, ``rewards_for``, plus ``event_names``, ``subtasks``,
``observation_layout``, ``obs_dim``. With ``n_workers=1`` (default) that object is
the in-process scenario itself: all copies live in one pymunk space. With
``n_workers > 1`` the copies are split over worker processes that each hold one
such space; actions and results travel through shared memory and each command is
one pipe message per worker.

Examples:
    >>> import numpy as np
    >>> env = make_batched("multi_room", n_envs=8, seed=0, n_robots=3)
    >>> obs = env.reset(seed=0, subtasks="random")
    >>> result = env.step(np.zeros((8, 3, 2)))
    >>> result.obs.shape, result.subtask_reward.shape, result.task_reward.shape
    ((8, 3, 21), (8, 3), (8,))
    >>> env.subtask_rewards().shape
    (8, 3, 4)
"""

from __future__ import annotations

import multiprocessing as mp
from multiprocessing import shared_memory
from typing import Any

import numpy as np

from .base import EnvConfigError, StepResult
from .registry import make_config, scenario_class

__all__ = ["SubprocBatchedEnv", "make_batched"]


def make_batched(
    name: str,
    n_envs: int,
    *,
    n_workers: int = 1,
    seed: int | None = None,
    start_method: str = "spawn",
    config: Any = None,
    **overrides: Any,
):
    """``n_envs`` copies of scenario ``name`` behind the batch interface.

    Args:
        name: a registered scenario.
        n_envs: total number of copies.
        n_workers: processes; 1 steps everything in this process.
        seed: generator seed (workers get independent streams spawned from it).
        start_method: multiprocessing start method for workers.
        config, overrides: the scenario config, as in :func:`teamdfa.envs.make`.
    """
    cfg = make_config(name, config, **overrides)
    if not isinstance(n_workers, int) or n_workers < 1:
        raise EnvConfigError(f"n_workers must be an int >= 1, got {n_workers!r}")
    if n_workers == 1:
        return scenario_class(name)(cfg, n_envs=n_envs, seed=seed)
    if n_envs < n_workers:
        raise EnvConfigError(f"n_envs {n_envs} is smaller than n_workers {n_workers}")
    return SubprocBatchedEnv(name, cfg, n_envs, n_workers, seed=seed, start_method=start_method)


class _Shared:
    """Named numpy arrays in one shared-memory block."""

    def __init__(self, specs: dict[str, tuple[tuple[int, ...], Any]], name: str | None = None):
        sizes, offset = {}, 0
        for key, (shape, dtype) in specs.items():
            nbytes = int(np.prod(shape)) * np.dtype(dtype).itemsize
            sizes[key] = (offset, shape, dtype)
            offset += (nbytes + 63) // 64 * 64
        self.block = shared_memory.SharedMemory(
            name=name, create=name is None, size=max(offset, 64)
        )
        self.arrays = {
            key: np.ndarray(shape, dtype=dtype, buffer=self.block.buf, offset=start)
            for key, (start, shape, dtype) in sizes.items()
        }

    def close(self, unlink: bool = False) -> None:
        self.arrays = {}
        self.block.close()
        if unlink:
            self.block.unlink()


def _specs(n_envs: int, n_agents: int, obs_dim: int, n_events: int, n_subtasks: int):
    E, N = n_envs, n_agents
    return {
        "actions": ((E, N, 2), np.float64),
        "subtask_index": ((E, N), np.int64),
        "obs": ((E, N, obs_dim), np.float32),
        "final_obs": ((E, N, obs_dim), np.float32),
        "events": ((E, N, n_events), np.bool_),
        "adjacency": ((E, N, N), np.bool_),
        "task_reward": ((E,), np.float32),
        "subtask_reward": ((E, N), np.float32),
        "subtask_rewards": ((E, N, n_subtasks), np.float32),
        "terminated": ((E,), np.bool_),
        "truncated": ((E,), np.bool_),
        "success": ((E,), np.bool_),
    }


def _worker(pipe, name, config, lo, hi, seed, block_name, dims) -> None:
    scenario = scenario_class(name)(config, n_envs=hi - lo, seed=seed)
    shared = _Shared(_specs(*dims), name=block_name)
    a = {key: array[lo:hi] for key, array in shared.arrays.items()}
    pipe.send("ready")
    try:
        while True:
            command, argument = pipe.recv()
            if command == "step":
                scenario.subtask_index[...] = a["subtask_index"]
                result = scenario.step(a["actions"])
                for key in ("obs", "events", "adjacency", "task_reward", "subtask_reward"):
                    a[key][...] = getattr(result, key)
                for key in ("terminated", "truncated", "success"):
                    a[key][...] = getattr(result, key)
                a["subtask_rewards"][...] = scenario._subtask_rewards
                ended = result.final_obs is not None
                if ended:
                    a["final_obs"][...] = result.final_obs
                pipe.send(ended)
            elif command == "reset":
                seed_value, subtasks = argument
                scenario.reset(seed=seed_value, subtasks=subtasks)
                a["obs"][...] = scenario.obs
                a["events"][...] = scenario.events
                a["adjacency"][...] = scenario.adjacency
                a["subtask_index"][...] = scenario.subtask_index
                pipe.send(True)
            elif command == "close":
                pipe.send(True)
                break
    finally:
        shared.close()


class SubprocBatchedEnv:
    """Copies split over worker processes; same interface as the in-process scenario.

    Results are bit-for-bit reproducible for a fixed ``(seed, n_envs, n_workers)``;
    a different split gives different (equally valid) random streams.
    """

    def __init__(self, name, config, n_envs, n_workers, *, seed=None, start_method="spawn"):
        probe = scenario_class(name)(config, n_envs=1, seed=0)
        self.name = name
        self.config = config
        self.n_envs, self.n_agents = int(n_envs), probe.n_agents
        self.agents = probe.agents
        self.event_names, self.subtasks = probe.event_names, probe.subtasks
        self.observation_layout, self.obs_dim = probe.observation_layout, probe.obs_dim
        dims = (self.n_envs, self.n_agents, self.obs_dim, len(self.event_names), len(self.subtasks))
        self._shared = _Shared(_specs(*dims))
        self._a = self._shared.arrays
        bounds = np.linspace(0, self.n_envs, n_workers + 1).astype(int)
        seeds = np.random.SeedSequence(seed).spawn(n_workers)
        context = mp.get_context(start_method)
        self._pipes, self._processes = [], []
        for w in range(n_workers):
            parent, child = context.Pipe()
            worker_seed = int(seeds[w].generate_state(1)[0])
            process = context.Process(
                target=_worker,
                args=(
                    child,
                    name,
                    config,
                    int(bounds[w]),
                    int(bounds[w + 1]),
                    worker_seed,
                    self._shared.block.name,
                    dims,
                ),
                daemon=True,
            )
            process.start()
            self._pipes.append(parent)
            self._processes.append(process)
        for pipe in self._pipes:
            pipe.recv()
        self._bounds = bounds
        self._closed = False

    @property
    def subtask_index(self) -> np.ndarray:
        """``(n_envs, n_agents)`` assigned sub-task indices (writable view)."""
        return self._a["subtask_index"]

    def reset(self, seed: int | None = None, subtasks: Any = None) -> np.ndarray:
        """Reset every copy; returns ``(n_envs, n_agents, obs_dim)`` observations."""
        seeds = (
            [None] * len(self._pipes)
            if seed is None
            else [
                int(s.generate_state(1)[0])
                for s in np.random.SeedSequence(seed).spawn(len(self._pipes))
            ]
        )
        for w, pipe in enumerate(self._pipes):
            part = subtasks
            if subtasks is not None and not isinstance(subtasks, str):
                full = np.broadcast_to(np.asarray(subtasks), (self.n_envs, self.n_agents))
                part = full[self._bounds[w] : self._bounds[w + 1]].copy()
            pipe.send(("reset", (seeds[w], part)))
        for pipe in self._pipes:
            pipe.recv()
        return self._a["obs"].copy()

    def step(self, actions: np.ndarray) -> StepResult:
        """Step all copies (auto-reset); see :class:`teamdfa.envs.base.StepResult`."""
        self._a["actions"][...] = np.asarray(actions, dtype=np.float64).reshape(
            self.n_envs, self.n_agents, 2
        )
        for pipe in self._pipes:
            pipe.send(("step", None))
        ended = [pipe.recv() for pipe in self._pipes]
        a = self._a
        result = StepResult(
            **{
                k: a[k].copy()
                for k in (
                    "obs",
                    "events",
                    "adjacency",
                    "task_reward",
                    "subtask_reward",
                    "terminated",
                    "truncated",
                    "success",
                )
            }
        )
        if any(ended):
            final = a["obs"].copy()
            done = result.terminated | result.truncated
            final[done] = a["final_obs"][done]
            result.final_obs = final
        return result

    def set_subtasks(self, subtasks: Any) -> None:
        """Assign sub-tasks by ``(n_envs, n_agents)`` (or broadcastable) indices."""
        index = np.asarray(subtasks)
        if index.dtype.kind not in "iu" or (
            index.size and (index.min() < 0 or index.max() >= len(self.subtasks))
        ):
            raise EnvConfigError(f"sub-task indices must be ints in 0..{len(self.subtasks) - 1}")
        self._a["subtask_index"][...] = index

    def subtask_rewards(self) -> np.ndarray:
        """``(n_envs, n_agents, n_subtasks)`` float32 rewards of every sub-task, last step."""
        return self._a["subtask_rewards"].copy()

    def rewards_for(self, subtask_index: np.ndarray) -> np.ndarray:
        """``(n_envs, n_agents)`` rewards of one sub-task per robot."""
        index = np.broadcast_to(np.asarray(subtask_index), (self.n_envs, self.n_agents))
        return np.take_along_axis(self._a["subtask_rewards"], index[..., None], axis=-1)[..., 0]

    def close(self) -> None:
        """Stop the workers and free the shared memory."""
        if self._closed:
            return
        self._closed = True
        for pipe in self._pipes:
            try:
                pipe.send(("close", None))
                pipe.recv()
            except (BrokenPipeError, EOFError):
                pass
        for process in self._processes:
            process.join(timeout=5)
        self._shared.close(unlink=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass
