"""Team rollout: per-robot copies of the frozen GRU, event aggregation, policy, safety filter.

Each robot ``r`` carries its own copy of the distiller GRU (paper, Sec. IV-C): its state
``x_r`` is stepped on the *aggregated* events ``p_bar_r = (+)({p_r'}_{r' in N_r u {r}})``,
OR over the neighbours' event bits by default (:data:`AGGREGATORS`; any function
``(events (B, N, E) bool, adjacency (B, N, N) bool) -> (B, N, E) bool`` plugs in), or
``"relay"`` (:class:`RelayAggregator`: store-and-forward, so an event also reaches robots
that were out of range when it fired), and the policy acts on ``(o_r, neighbours, x_r)``. The GRU never sees the environment's sub-task
and the policy never sees a sub-task id: it reads ``x_r``.

Pieces:

* :class:`TeamReasoner`: the batched per-robot GRU copies (``(B, N, hidden)`` states),
  reset with one projected command per robot, stepped on environment events mapped
  onto the GRU's alphabet (with optional event-bit dropout, paper Table II);
* :class:`SubtaskMap`: which environment sub-task reward a GRU sub-task class stands for,
  per task and robot role (e.g. ``"Bring flag to switch"`` -> ``"go to switch"``);
* :func:`task_env_overrides`: the scenario settings a library task needs
  (``task_flags`` for retrieve-the-flag);
* :class:`TaskShield`: each robot's copy of the task automaton, whose fatal events become
  keep-out discs the safety filter enforces (``run_team(..., shield=True)``);
* :func:`run_team` / :func:`rollout_command`: closed-loop episodes with the policy, the
  GRU copies and the QP safety filter, from a natural-language command.

Examples:
    >>> import numpy as np, torch
    >>> from teamdfa.automata.library import load_library
    >>> from teamdfa.extract.compile import compile_dfa
    >>> task = load_library()["retrieve-flag/purple"]
    >>> model = compile_dfa(task.dfa, dtype=torch.float32)
    >>> env_events = ("Purple", "Switch", "Flag lost", "Goal", "No event")
    >>> reasoner = TeamReasoner(model, env_events)
    >>> reasoner.reset(reasoner.project(np.zeros((1, 3, model.config.embed_dim))))
    >>> [model.config.subtasks[c] for c in reasoner.classes()[0].tolist()]
    ['Find purple flag', 'Find purple flag', 'Find purple flag']
    >>> events = np.zeros((1, 3, 5), dtype=bool); events[..., 4] = True
    >>> events[0, 0] = [True, False, False, False, False]  # robot 0 finds the flag
    >>> adjacency = np.zeros((1, 3, 3), dtype=bool); adjacency[0, 0, 1] = adjacency[0, 1, 0] = True
    >>> _ = reasoner.step(events, adjacency)  # robot 1 hears it, robot 2 is out of range
    >>> [model.config.subtasks[c] for c in reasoner.classes()[0].tolist()]
    ['Bring flag to switch', 'Bring flag to switch', 'Find purple flag']
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from teamdfa.automata import fatal_events, live_mask
from teamdfa.automata.library import Task
from teamdfa.extract.model import round_to_grid

__all__ = [
    "AGGREGATORS",
    "EpisodeStats",
    "EventRelay",
    "RelayAggregator",
    "RolloutError",
    "SubtaskMap",
    "TaskShield",
    "TeamReasoner",
    "deployment_overrides",
    "env_subtask_weights",
    "or_aggregate",
    "own_events",
    "rollout_command",
    "run_team",
    "shortest_words",
    "task_env_overrides",
    "team_spec",
]

NO_EVENT = "No event"

Aggregator = Callable[[np.ndarray, np.ndarray], np.ndarray]


class RolloutError(ValueError):
    """A rollout input (task, model, command, shapes) is invalid; the message names it."""


def or_aggregate(events: np.ndarray, adjacency: np.ndarray) -> np.ndarray:
    """OR of a robot's own event bits and its neighbours': ``(B, N, E)`` bool.

    Args:
        events: ``(B, N, E)`` bool event bits per robot.
        adjacency: ``(B, N, N)`` bool, ``[b, r, j]``: ``j`` is a neighbour of ``r``.
    """
    heard = np.einsum("brj,bje->bre", adjacency.astype(np.uint8), events.astype(np.uint8)) > 0
    return events | heard


def own_events(events: np.ndarray, adjacency: np.ndarray) -> np.ndarray:
    """No sharing: every robot steps its GRU on its own events only."""
    return events.copy()


#: Named event aggregation functions ``(events (B,N,E), adjacency (B,N,N)) -> (B,N,E)``.
AGGREGATORS: dict[str, Aggregator] = {"or": or_aggregate, "own": own_events}


#: Named store-and-forward aggregators (:class:`RelayAggregator`): hops per step.
RELAYS: dict[str, int] = {"relay": 1, "relay-flood": 1 << 30}


class RelayAggregator:
    """Store-and-forward event sharing: each robot keeps, per event, the latest step at
    which it knows the event fired, and takes the newest of its neighbours' records every
    step (one hop per step, as robots that meet exchange what they know). A robot's GRU
    steps on an event when its record of that event gets newer: at once for its own and its
    neighbours' events (what ``"or"`` delivers), later for events that fired out of range.

    With ``"or"`` a carrier that was out of range when a scout found a target never learns
    it (events fire once) and waits for good; the search-and-rescue policy spent most of its
    failed episodes so. Several events learned in one step reach the GRU in the order they
    fired (:attr:`times`), not in alphabet order, so a late report cannot fake an order
    violation. An occurrence repeated while a robot was away reaches it once. A delivery
    that never reached the GRU (an event bit dropped, :attr:`TeamReasoner.event_drop`) is
    taken back with :meth:`withdraw`: the robot's record stays older, so the event is
    offered again every step a neighbour that holds it stays in range, as robots that
    rebroadcast their records every loop would.

    ``hops > 1`` also forwards a record over up to ``hops`` links within a step (a
    multi-hop radio network; ``n_agents - 1`` floods each connected component).

    Stateful: one instance per :class:`TeamReasoner` (``aggregate="relay"`` makes one with
    one hop, ``"relay-flood"`` one that floods), cleared per copy by :meth:`reset`.

    Examples:
        >>> relay = RelayAggregator()
        >>> events = np.zeros((1, 3, 1), dtype=bool); events[0, 0, 0] = True
        >>> chain = np.zeros((1, 3, 3), dtype=bool); chain[0, 1, 0] = chain[0, 0, 1] = True
        >>> relay(events, chain)[0, :, 0].tolist()  # robot 2 is out of range
        [True, True, False]
        >>> chain[0, 1, 2] = chain[0, 2, 1] = True  # robot 2 meets robot 1 a step later
        >>> relay(np.zeros_like(events), chain)[0, :, 0].tolist()
        [False, False, True]
    """

    def __init__(self, hops: int = 1) -> None:
        if not isinstance(hops, int) or hops < 1:
            raise RolloutError(f"RelayAggregator hops must be an int >= 1, got {hops!r}")
        self.hops = hops
        """Hops a record travels per step (1: robots that meet; more: multi-hop radio)."""
        self.known: np.ndarray | None = None
        """``(B, N, E)`` int64: the latest step each robot knows each event fired (-1: never)."""
        self.times: np.ndarray | None = None
        """``(B, N, E)`` int64: for the events delivered by the last call, when they fired."""
        self._clock = 0
        self._before: np.ndarray | None = None

    def reset(self, env_ids: np.ndarray | None = None) -> None:
        """Forget everything (``env_ids`` None) or what the copies ``env_ids`` knew."""
        if env_ids is None or self.known is None:
            self.known = None
        else:
            self.known[np.asarray(env_ids)] = -1

    def __call__(self, events: np.ndarray, adjacency: np.ndarray) -> np.ndarray:
        events = np.asarray(events, dtype=bool)
        adjacency = np.asarray(adjacency, dtype=bool)
        if self.known is None or self.known.shape != events.shape:
            self.known = np.full(events.shape, -1, dtype=np.int64)
        self._clock += 1
        merged = np.where(events, self._clock, self.known)
        for _ in range(min(self.hops, events.shape[1] - 1)):
            # Newest record over the robot and its neighbours: (B, N, N, E) -> (B, N, E).
            offered = np.where(adjacency[..., None], merged[:, None, :, :], -1).max(axis=2)
            update = np.maximum(merged, offered)
            if np.array_equal(update, merged):
                break
            merged = update
        heard = merged > self.known
        self.times = np.where(heard, merged, -1)
        self._before, self.known = self.known, merged
        return heard

    def withdraw(self, undelivered: np.ndarray) -> None:
        """Take back the deliveries ``undelivered`` (``(B, N, E)`` bool, a subset of what
        the last call returned): those records go back to what each robot knew before it.

        Examples:
            >>> relay = RelayAggregator()
            >>> fired = np.ones((1, 2, 1), dtype=bool)
            >>> pair = np.ones((1, 2, 2), dtype=bool)
            >>> relay(fired, pair)[0, :, 0].tolist()
            [True, True]
            >>> relay.withdraw(np.array([[[False], [True]]]))  # robot 1 never got it
            >>> relay(np.zeros_like(fired), pair)[0, :, 0].tolist()  # robot 0 offers it again
            [False, True]
        """
        undelivered = np.asarray(undelivered, dtype=bool)
        if self._before is None or undelivered.shape != self.known.shape:
            raise RolloutError("withdraw takes the bits of the relay's last delivery")
        self.known = np.where(undelivered, self._before, self.known)


class EventRelay:
    """One robot's side of the ``"relay"`` protocol, for a robot's own loop (e.g. with
    :class:`teamdfa.policies.onboard.OnboardRobot`); :class:`RelayAggregator` is the same
    protocol for a simulated team at once.

    Each loop: :meth:`fire` with the robot's own event bits and the loop's step number
    (a clock the team shares) gives the record to broadcast; :meth:`merge` with the
    records received from the neighbours this loop gives the events to step the GRU on,
    in firing order (one GRU step each; no event: step on ``"No event"``).

    Examples:
        >>> a, b = EventRelay(2), EventRelay(2)
        >>> sent_a, sent_b = a.fire(1, [True, False]), b.fire(1, [False, False])
        >>> a.merge([]), b.merge([])  # out of range of each other
        ([0], [])
        >>> sent_a, sent_b = a.fire(2, [False, True]), b.fire(2, [False, False])
        >>> b.merge([sent_a])  # they meet: b learns both, the older first
        [0, 1]
    """

    def __init__(self, n_events: int) -> None:
        self.known = np.full(int(n_events), -1, dtype=np.int64)
        """The latest step this robot knows each event fired (-1: never)."""
        self._pending = self.known.copy()

    def reset(self) -> None:
        """Forget everything (a new episode)."""
        self.known[:] = -1
        self._pending[:] = -1

    def fire(self, step: int, own_events) -> np.ndarray:
        """Record this robot's own events of loop ``step``; returns the record to send."""
        own = np.asarray(own_events, dtype=bool)
        if own.shape != self.known.shape:
            raise RolloutError(f"{own.size} event bits, expected {self.known.size}")
        self._pending = np.where(own, int(step), self.known)
        return self._pending.copy()

    def merge(self, records: Sequence[np.ndarray]) -> list[int]:
        """Take the newest of the neighbours' ``records`` (what their :meth:`fire`
        returned this loop); returns the event indices newly known, in firing order
        (ties in index order)."""
        merged = self._pending.copy()
        for record in records:
            record = np.asarray(record, dtype=np.int64)
            if record.shape != merged.shape:
                raise RolloutError(f"record of {record.size} events, expected {merged.size}")
            np.maximum(merged, record, out=merged)
        new = np.flatnonzero(merged > self.known)
        order = new[np.argsort(merged[new], kind="stable")]
        self.known = merged
        self._pending = merged.copy()
        return [int(e) for e in order]


class TeamReasoner:
    """Per-robot copies of a frozen distiller GRU, stepped on aggregated events.

    Args:
        model: the frozen :class:`teamdfa.extract.model.Distiller` (compiled or distilled).
        env_event_names: the environment's event columns; each is mapped onto the GRU's
            alphabet by name (columns the GRU does not know are ignored).
        aggregate: ``"or"``, ``"own"``, ``"relay"`` (a new :class:`RelayAggregator`), or a
            function (see the module docstring); an object with a ``reset(env_ids)``
            method is reset with the copies, one with a ``times`` array orders the events
            it delivers in one step by it, and one with a ``withdraw(bits)`` method is told
            which of them the event drop took (:meth:`RelayAggregator.withdraw`).
        event_drop: probability of dropping each set event bit before the GRU sees it.
        seed: seed of the event-drop generator.
    """

    def __init__(
        self,
        model,
        env_event_names: Sequence[str],
        aggregate: str | Aggregator = "or",
        event_drop: float = 0.0,
        seed: int | None = None,
    ) -> None:
        if isinstance(aggregate, str):
            if aggregate in RELAYS:
                aggregate = RelayAggregator(hops=RELAYS[aggregate])
            elif aggregate in AGGREGATORS:
                aggregate = AGGREGATORS[aggregate]
            else:
                known = sorted([*AGGREGATORS, *RELAYS])
                raise RolloutError(f"unknown aggregate {aggregate!r}; known: {known}")
        if not 0.0 <= event_drop <= 1.0:
            raise RolloutError(f"event_drop must be in [0, 1], got {event_drop!r}")
        self.model = model.eval()
        for parameter in self.model.parameters():
            parameter.requires_grad_(False)
        cfg = model.config
        if NO_EVENT not in cfg.events:
            raise RolloutError(f"the GRU alphabet has no {NO_EVENT!r} column")
        self.aggregate = aggregate
        self.event_drop = float(event_drop)
        self.rng = np.random.default_rng(seed)
        self.dtype = model.decoder.weight.dtype
        self.device = model.decoder.weight.device
        self.hidden_size = cfg.hidden
        self.n_model_events = cfg.n_events
        self.no_event = cfg.events.index(NO_EVENT)
        names = tuple(env_event_names)
        known = [i for i, name in enumerate(names) if name in cfg.events and name != NO_EVENT]
        self._env_columns = np.array(known, dtype=np.int64)
        self._model_columns = np.array([cfg.events.index(names[i]) for i in known], dtype=np.int64)
        self.cell = torch.nn.GRUCell(cfg.n_events + cfg.command_dim, cfg.hidden)
        self.cell.load_state_dict(
            {
                "weight_ih": model.gru.weight_ih_l0,
                "weight_hh": model.gru.weight_hh_l0,
                "bias_ih": model.gru.bias_ih_l0,
                "bias_hh": model.gru.bias_hh_l0,
            }
        )
        self.cell.to(device=self.device, dtype=self.dtype).requires_grad_(False)
        self.levels = cfg.state_levels
        self.state: torch.Tensor | None = None
        self.projected: torch.Tensor | None = None
        self.heard: np.ndarray | None = None
        """``(B, N, n_env_events)`` the aggregated events of the last :meth:`step`."""

    @torch.no_grad()
    def project(self, embeddings: np.ndarray | torch.Tensor) -> torch.Tensor:
        """Command embeddings ``(..., embed_dim)`` -> projected commands ``(..., command_dim)``."""
        tensor = torch.as_tensor(np.array(embeddings), dtype=self.dtype, device=self.device)
        shape = tensor.shape[:-1]
        return self.model.encode_command(tensor.reshape(-1, tensor.shape[-1])).reshape(*shape, -1)

    @torch.no_grad()
    def reset(self, projected: torch.Tensor, env_ids: np.ndarray | None = None) -> None:
        """Start the GRU copies at ``x_init`` and take step 0 on ``"No event"``.

        Args:
            projected: ``(B, N, command_dim)`` projected command per robot (all copies), or
                ``(len(env_ids), N, command_dim)`` for the copies ``env_ids``.
            env_ids: copies to reset (all when None; the first call must reset all).
        """
        projected = projected.to(device=self.device, dtype=self.dtype)
        if env_ids is None or self.state is None:
            B, N = projected.shape[:2]
            self.projected = projected.clone()
            self.state = torch.zeros(B, N, self.hidden_size, dtype=self.dtype, device=self.device)
            env_ids = np.arange(B)
        else:
            self.projected[torch.as_tensor(env_ids)] = projected
        ids = torch.as_tensor(np.asarray(env_ids), dtype=torch.long)
        reset_aggregate = getattr(self.aggregate, "reset", None)
        if reset_aggregate is not None:
            reset_aggregate(None if len(ids) == self.state.shape[0] else np.asarray(env_ids))
        init = self.model.initial_state.to(self.dtype)
        self.state[ids] = init.expand(len(ids), self.state.shape[1], -1)
        no_event = torch.zeros(len(ids), self.state.shape[1], self.n_model_events, dtype=self.dtype)
        no_event[..., self.no_event] = 1.0
        self.state[ids] = self._cell(no_event, self.state[ids], self.projected[ids])

    @torch.no_grad()
    def advance(self, word: np.ndarray, env_ids: np.ndarray | None = None) -> None:
        """Feed GRU-alphabet event indices ``word (k, N, L)`` to copies ``env_ids`` (one-hot,
        step by step); ``-1`` entries are padding (``"No event"``)."""
        assert self.state is not None and self.projected is not None
        ids = np.arange(self.state.shape[0]) if env_ids is None else np.asarray(env_ids)
        index = torch.as_tensor(ids, dtype=torch.long)
        state, projected = self.state[index], self.projected[index]
        word = np.where(word < 0, self.no_event, word)
        for k in range(word.shape[-1]):
            inputs = torch.nn.functional.one_hot(
                torch.as_tensor(word[..., k]), self.n_model_events
            ).to(self.dtype)
            state = self._cell(inputs, state, projected)
        self.state[index] = state

    @torch.no_grad()
    def step(self, events: np.ndarray, adjacency: np.ndarray) -> torch.Tensor:
        """Aggregate, map onto the GRU alphabet, drop bits, step every copy.

        Args:
            events: ``(B, N, n_env_events)`` bool event bits of the last environment step.
            adjacency: ``(B, N, N)`` bool communication graph of that step.

        Returns:
            ``(B, N, hidden)`` the new states ``x_r``.
        """
        assert self.state is not None and self.projected is not None, "call reset first"
        heard = self.aggregate(np.asarray(events, dtype=bool), np.asarray(adjacency, dtype=bool))
        self.heard = heard
        B, N = heard.shape[:2]
        bits = np.zeros((B, N, self.n_model_events), dtype=bool)
        bits[..., self._model_columns] = heard[..., self._env_columns]
        bits[..., self.no_event] = ~bits.any(axis=-1)
        if self.event_drop > 0:
            kept = self.rng.random(bits.shape) >= self.event_drop
            withdraw = getattr(self.aggregate, "withdraw", None)
            if withdraw is not None:  # a relay offers a dropped event again
                lost = np.zeros_like(heard)
                columns = self._model_columns
                lost[..., self._env_columns] = bits[..., columns] & ~kept[..., columns]
                withdraw(lost)
            bits &= kept
        times = getattr(self.aggregate, "times", None)
        order = None
        if times is not None:
            order = np.full(bits.shape, np.iinfo(np.int64).max, dtype=np.int64)
            order[..., self._model_columns] = times[..., self._env_columns]
        for inputs, active in _one_hot_steps(bits, self.no_event, order):
            inputs_t = torch.as_tensor(inputs, dtype=self.dtype, device=self.device)
            new = self._cell(inputs_t, self.state, self.projected)
            if active is None:
                self.state = new
            else:
                keep = torch.as_tensor(active, device=self.device).unsqueeze(-1)
                self.state = torch.where(keep, new, self.state)
        return self.state

    @torch.no_grad()
    def classes(self) -> torch.Tensor:
        """``(B, N)`` decoded sub-task class of every robot's GRU copy."""
        assert self.state is not None, "call reset first"
        return self.model.decoder(self.state).argmax(-1)

    def _cell(self, inputs: torch.Tensor, state: torch.Tensor, projected: torch.Tensor):
        B, N = inputs.shape[:2]
        x = torch.cat([inputs, projected], dim=-1).reshape(B * N, -1)
        new = round_to_grid(self.cell(x, state.reshape(B * N, -1)), self.levels)
        return new.reshape(B, N, -1)


def _one_hot_steps(bits: np.ndarray, no_event: int, key: np.ndarray | None = None):
    """Split multi-hot GRU inputs into one-hot steps: ``[(inputs (..., E), active (...) | None)]``.

    A robot that hears several events in one environment step (its own and its
    neighbours', OR-aggregated) steps its GRU once per event, in the GRU alphabet's order
    (or by ascending ``key``, same shape as ``bits``, ties in alphabet order: a relay's
    firing times); the others keep their state during the extra steps (``active`` False).
    The distiller is trained, and a compiled GRU is exact, on one-hot (or all-zero,
    dropped) inputs only: a multi-hot vector drove compiled GRUs into states of no automaton.
    """
    events = bits.copy()
    events[..., no_event] = False
    counts = events.sum(axis=-1)
    if counts.max(initial=0) <= 1:
        return [(bits, None)]
    steps = []
    if key is None:
        order = np.cumsum(events, axis=-1)  # rank of each set bit among the robot's events
    else:  # rank by key among the set bits (unset bits sort last)
        masked = np.where(events, key, np.iinfo(np.int64).max)
        rank = np.argsort(np.argsort(masked, axis=-1, kind="stable"), axis=-1, kind="stable")
        order = np.where(events, rank + 1, 0)
    first = bits.copy()
    first[events] = False
    first |= events & (order == 1)
    steps.append((first, None))
    for k in range(2, int(counts.max()) + 1):
        steps.append((events & (order == k), counts >= k))
    return steps


# ------------------------------------------------------------------- sub-task mapping
def env_subtask_weights(
    label: str, scenario: str, env_subtasks: Sequence[str], env_config=None, team_label=None
) -> np.ndarray:
    """``(n_env_subtasks,)`` weights: the environment reward(s) a library sub-task means.

    Zero weights (no shaped reward) for waiting sub-tasks (``"Hold position"``,
    ``"Constraint violated"``, search-and-rescue's ``"Task complete"``). A search-and-rescue
    carrier's ``"Wait for a found target"`` is rewarded, given the ``team_label`` of the
    state, for nearing the reports of the targets the team is searching for: that is where
    the next target turns up, so the carriers hear its ``found`` event and are near it
    (with no reward they idled anywhere, often out of range of every scout). A scout's
    sub-task that leaves out a target the ``team_label`` still searches for (the mutex:
    finding it now breaks the task) adds ``"avoid target i"`` at :data:`AVOID_WEIGHT`. A
    scout's ``"Hold position"`` while the ``team_label`` lifts or carries target i is
    rewarded for watching bay i (``"watch bay i"``), where it sees the rescue itself: in
    the mutex the scouts may search again only once they know target 1 is rescued, and
    idle scouts far from the bay never heard so (10 of 100 ``mutex`` episodes, 2026-12-24).
    ``"Task complete"`` in the navigation scenarios keeps the ``"go to goal"`` reward: a
    robot that heard a teammate's ``Goal`` event must still reach its own goal.
    """
    weights = np.zeros(len(env_subtasks))
    index = {name: i for i, name in enumerate(env_subtasks)}

    def add(*names: str) -> np.ndarray:
        for name in names:
            if name not in index:
                raise RolloutError(f"{scenario} has no sub-task {name!r} (for {label!r})")
            weights[index[name]] += 1.0 / len(names)
        return weights

    text = str(label)
    if scenario == "retrieve_flag":
        found = re.fullmatch(r"Find (\w+) flag", text)
        if found:
            return add(f"find {found.group(1).capitalize()}")
        if text.startswith("Bring flag"):
            return add("go to switch")
        if text in ("Go to goal", "Task complete"):
            return add("go to goal")
    elif scenario == "multi_room":
        pressed = re.fullmatch(r"Press (\w+) switch", text)
        if pressed:
            colours = [c.lower() for c in getattr(env_config, "switch_colours", ())]
            colour = pressed.group(1).lower()
            if colour not in colours:
                raise RolloutError(f"multi_room has no {colour} switch (for {label!r})")
            return add(f"go to room {colours.index(colour) + 1} switch")
        if text in ("Go to goal", "Task complete"):
            return add("go to goal")
    elif scenario == "search_rescue":
        # A scout view that leaves out a target the team still searches for (the mutex's
        # "Search for target 1" while the team label also says "Search for target 2",
        # or "Hold position") means finding that target now breaks the task: the scout
        # is also rewarded for staying clear of it.
        searched = set(re.findall(r"Search for target (\d+)", str(team_label or "")))
        if text == "Search for targets 1 and 2":
            return add("find target 1", "find target 2")
        search = re.fullmatch(r"Search for target (\d+)", text)
        if search:
            add(f"find target {search.group(1)}")
            return _avoid(weights, index, sorted(searched - {search.group(1)}))
        lift = re.fullmatch(r"Lift target (\d+)", text)
        if lift:
            return add(f"lift target {lift.group(1)}")
        carry = re.fullmatch(r"Carry target (\d+) to bay \d+", text)
        if carry:
            return add(f"carry target {carry.group(1)} to bay")
        if text == "Wait for a found target":
            return add(*(f"find target {i}" for i in sorted(searched))) if searched else weights
        if text == "Hold position":
            moved = re.findall(r"(?:Lift|Carry) target (\d+)", str(team_label or ""))
            watched = [f"watch bay {i}" for i in sorted(set(moved)) if f"watch bay {i}" in index]
            if watched:
                add(*watched)
            return _avoid(weights, index, sorted(searched))
        if text == "Constraint violated":
            return weights
        if text == "Task complete":
            return weights
    else:
        raise RolloutError(f"no sub-task mapping for scenario {scenario!r}")
    raise RolloutError(f"{scenario}: no environment sub-task for library sub-task {label!r}")


def _avoid(weights: np.ndarray, index: dict[str, int], targets: Sequence[str]) -> np.ndarray:
    """Add the ``"avoid target i"`` rewards of ``targets`` (where the scenario has them)."""
    for i in targets:
        column = index.get(f"avoid target {i}")
        if column is not None:
            weights[column] += AVOID_WEIGHT
    return weights


#: Weight of a search-and-rescue scout's ``"avoid target i"`` reward next to its search.
AVOID_WEIGHT = 1.0


@dataclass
class SubtaskMap:
    """Reward weights of every GRU class for every task and robot (role views included).

    ``weights[t, r, c, s]``: weight of environment sub-task ``s`` in robot ``r``'s reward
    when its GRU decodes class ``c`` under task ``t``. Classes that name no state of
    task ``t`` get zero weight (the GRU should never visit them).
    """

    weights: np.ndarray
    """``(n_tasks, n_agents, n_classes, n_env_subtasks)`` float32."""
    task_ids: tuple[str, ...] = field(default_factory=tuple)
    """Task ids, in the first axis's order."""
    depth: np.ndarray | None = None
    """``(n_tasks, n_classes)`` int: events on a shortest path from the task's initial state
    to the state class ``c`` names (-1 where it names none, and for a dead state: a
    violated constraint is a few events from the start too, but it is no progress);
    rising depth = progress."""
    dead: np.ndarray | None = None
    """``(n_tasks, n_classes)`` bool: class ``c`` names a dead state of task ``t`` (no word
    reaches acceptance from it, e.g. ``Constraint violated``)."""

    @classmethod
    def build(
        cls,
        tasks: Sequence[Task],
        classes: Sequence[str],
        env_subtasks: Sequence[str],
        n_agents: int,
        roles: Sequence[str] | None = None,
        env_config=None,
    ) -> SubtaskMap:
        """Map every ``(task, robot, class)``; ``roles[r]`` picks robot ``r``'s role view."""
        weights = np.zeros((len(tasks), n_agents, len(classes), len(env_subtasks)), np.float32)
        depth = np.full((len(tasks), len(classes)), -1, dtype=np.int64)
        dead = np.zeros((len(tasks), len(classes)), dtype=bool)
        for t, task in enumerate(tasks):
            names = {str(label): q for q, label in enumerate(task.dfa.labels)}
            names.update({text: q for q, text in enumerate(task.descriptions)})
            distance = {q: len(w) for q, w in shortest_words(task.dfa).items()}
            live = live_mask(task.dfa)
            for c, name in enumerate(classes):
                q = names.get(str(name))
                if q is None:
                    continue
                dead[t, c] = not live[q]
                depth[t, c] = distance.get(q, -1) if live[q] else -1
                for r in range(n_agents):
                    label = task.dfa.labels[q]
                    if task.role_labels:
                        if roles is None:
                            raise RolloutError(f"task {task.id!r} has roles; pass roles")
                        label = dict(task.role_labels)[roles[r]][q]
                    weights[t, r, c] = env_subtask_weights(
                        label, task.scenario, env_subtasks, env_config, task.dfa.labels[q]
                    )
        return cls(weights, tuple(task.id for task in tasks), depth, dead)

    def rewards(
        self, subtask_rewards: np.ndarray, task_index: np.ndarray, classes: np.ndarray
    ) -> np.ndarray:
        """``(B, N)`` rewards from ``subtask_rewards (B, N, S)``, ``task_index (B, N)`` and
        decoded ``classes (B, N)``."""
        agents = np.arange(subtask_rewards.shape[1])[None, :]
        w = self.weights[task_index, agents, classes]  # (B, N, S)
        return np.einsum("bns,bns->bn", w, subtask_rewards).astype(np.float32)


def shortest_words(
    dfa, events: Sequence[str] | None = None, max_length: int | None = None
) -> dict[int, tuple[str, ...]]:
    """A shortest event word from ``dfa``'s initial state to every state it reaches.

    Breadth-first over the DFA's events (those in ``events`` when given, never
    ``"No event"``), in alphabet order, so the words are deterministic; states further
    than ``max_length`` events are left out.

    Examples:
        >>> from teamdfa.automata.dfa import DFA
        >>> d = DFA.from_dict({"a": {"x": "b"}, "b": {"y": "c"}, "c": {}},
        ...                   events=("x", "y", "No event"), initial="a", accepting={"c"})
        >>> shortest_words(d)
        {0: (), 1: ('x',), 2: ('x', 'y')}
        >>> shortest_words(d, max_length=1)
        {0: (), 1: ('x',)}
    """
    allowed = [
        (i, name)
        for i, name in enumerate(dfa.events)
        if name != NO_EVENT and (events is None or name in events)
    ]
    words: dict[int, tuple[str, ...]] = {int(dfa.initial): ()}
    frontier = [int(dfa.initial)]
    while frontier:
        following = []
        for q in frontier:
            if max_length is not None and len(words[q]) >= max_length:
                continue
            for i, name in allowed:
                successor = int(dfa.table[q, i])
                if successor not in words:
                    words[successor] = (*words[q], name)
                    following.append(successor)
        frontier = following
    return dict(sorted(words.items()))


def deployment_overrides(cfg) -> dict:
    """A policy config's scenario settings without its training-only augmentations (the
    ``training_only`` fields of the scenario's config, e.g. multi-room's ``open_gates``):
    what evaluation and deployment run the policy in."""
    from teamdfa.envs.registry import scenario_class

    skip = scenario_class(cfg.scenario).config_class.training_only
    return {key: value for key, value in cfg.env_overrides if key not in skip}


def task_env_overrides(task: Task) -> dict:
    """Scenario settings a library task needs (``task_flags`` of retrieve-the-flag)."""
    if task.scenario == "retrieve_flag":
        # Ids name the flags in task order: "retrieve-flag/blue-green".
        colours = [c.capitalize() for c in task.id.split("/", 1)[-1].split("-")]
        return {"task_flags": tuple(colours)}
    return {}


def safety_config_for(env, clearance: float = 0.01, mode: str = "centralized"):
    """The safety filter's settings for a scenario: robots stay ``clearance`` beyond contact
    with each other and with the (thick) walls, at the scenario's control period, with the
    commands the robots carry out (a faster command is scaled down to ``max_speed``: the
    16-gon inscribed in that disc, never the box, whose corners a robot cannot follow).
    ``mode``: ``"centralized"`` (one QP for the team) or ``"decentralized"`` (each robot
    its own, with its neighbours)."""
    from .safety import SafetyConfig

    cfg = env.config
    return SafetyConfig(
        safe_distance=2 * cfg.robot_radius + clearance,
        wall_distance=cfg.robot_radius + cfg.wall_radius + clearance,
        dt=cfg.dt,
        gamma=1.0 / cfg.dt,
        v_max=cfg.max_speed,
        speed_set="polygon",
        mode=mode,
    )


def scenario_roles(env) -> tuple[str, ...] | None:
    """Per-robot role names for heterogeneous scenarios (search-and-rescue), else None."""
    if getattr(env, "name", "") == "search_rescue":
        return tuple("scout" if s else "carrier" for s in env.is_scout)
    return None


# ------------------------------------------------------------------ closed-loop episodes
@dataclass
class EpisodeStats:
    """Outcome of :func:`run_team` over a batch of episodes."""

    success: np.ndarray
    """``(n_episodes,)`` bool: the whole task was done within the step budget (and, with
    a ``spec``, the team's events were a word the task automaton accepts)."""
    steps: np.ndarray
    """``(n_episodes,)`` steps taken (the budget when unsuccessful)."""
    collisions: np.ndarray
    """``(n_episodes,)`` robot-robot contacts (pairs closer than two radii), summed over steps."""
    robot_steps: int
    """Robot-steps simulated (for contacts per 1,000 robot-steps)."""
    inference_s: float
    """Wall time of GRU + policy inference, all steps."""
    filter_s: float
    """Wall time of the safety filter, all steps."""
    subtask_trace: list[list[str]] = field(default_factory=list)
    """Decoded sub-task of robot 0 per step, first episode (for plots and demos)."""
    event_counts: np.ndarray | None = None
    """``(n_episodes, n_env_events)`` steps in which each event fired for some robot."""
    violated: np.ndarray | None = None
    """``(n_episodes,)`` bool: with a ``spec``, the team's events left every accepting state
    out of reach (a broken ordering constraint); None without one."""
    trajectory: np.ndarray | None = None
    """``(T + 1, n_agents, 2)`` robot positions of copy 0 (``record=True``)."""
    frames: list[np.ndarray] = field(default_factory=list)
    """Rendered RGB frames of copy 0, one per step (``record=True``)."""
    event_log: list[tuple[int, str]] = field(default_factory=list)
    """``(step, event)`` for every event that fired for some robot in copy 0 (``record``)."""
    arena: tuple[float, float] | None = None
    """Width and height of the arena (metres), for plots of ``trajectory``."""

    @property
    def success_rate(self) -> float:
        """Fraction of successful episodes."""
        return float(np.mean(self.success)) if len(self.success) else 0.0

    def subtask_changes(self) -> list[tuple[int, str]]:
        """``(step, sub-task)`` where robot 0's decoded sub-task changes (step 0 first),
        from :attr:`subtask_trace`; empty without a trace."""
        trace = self.subtask_trace[0] if self.subtask_trace else []
        return [(k, s) for k, s in enumerate(trace) if k == 0 or s != trace[k - 1]]

    @property
    def contacts_per_1000(self) -> float:
        """Robot-robot contacts per 1,000 robot-steps."""
        return 1000.0 * float(self.collisions.sum()) / max(self.robot_steps, 1)


@torch.no_grad()
def run_team(
    policy,
    reasoner: TeamReasoner | None,
    env,
    embeddings: np.ndarray,
    *,
    max_steps: int,
    seed: int = 0,
    conditioning: str = "gru",
    safety=None,
    deterministic: bool = True,
    trace: bool = False,
    record: bool = False,
    spec=None,
    shield: bool = False,
) -> EpisodeStats:
    """Run one episode in every copy of ``env`` with the policy, GRU copies and safety filter.

    Args:
        policy: a :class:`teamdfa.policies.gnn.TeamPolicy`.
        reasoner: the GRU copies (None for unconditioned baselines).
        env: a batched scenario; its ``max_steps`` should be at least ``max_steps``.
        embeddings: ``(B, N, embed_dim)`` command embedding per copy and robot.
        max_steps: step budget per episode.
        seed: environment seed.
        conditioning: ``"gru"`` (policy reads ``x_r``) or ``"none"``.
        safety: a :class:`teamdfa.policies.safety.SafetyConfig` to filter every command
            through a QP safety filter per team (None: unfiltered), with the scenario's
            :meth:`~teamdfa.envs.base.Scenario.right_of_way` weights.
        deterministic: act with the policy mean.
        trace: record robot 0's decoded sub-tasks in copy 0.
        record: keep copy 0's positions, its events and a rendered frame per step (the
            robots coloured by their decoded sub-task).
        spec: the task's DFA (a :class:`teamdfa.automata.DFA`), shared by the team: it
            steps on the events any robot fired each step (simultaneous ones in its
            alphabet's order, as the GRU copies do), and an episode succeeds only when the
            scenario's task is done *and* the automaton accepts (search-and-rescue's
            scenario cannot tell a rescue in the wrong order from the right one).
        shield: also keep each robot out of the regions where it could fire an event its
            copy of ``spec`` says is fatal (a :class:`TaskShield`, enforced by the safety
            filter: needs ``safety`` and ``spec``). Without GRU copies (``reasoner``
            None) the copies hear the OR over neighbours.
    """
    B, N = env.n_envs, env.n_agents
    if shield and (safety is None or spec is None):
        raise RolloutError("the task shield needs the safety filter and the task's automaton")
    task_shield = TaskShield(spec, env.event_names, B, N) if shield else None
    obs = env.reset(seed=seed)
    if record:
        from teamdfa.envs.render import render_scenario
    positions = [env.pos[0].copy()] if record else []
    frames: list[np.ndarray] = []
    event_log: list[tuple[int, str]] = []
    radius = env.config.robot_radius
    if reasoner is not None:
        reasoner.reset(reasoner.project(embeddings))
    filters = None
    walls = None
    if safety is not None:
        from .safety import SafetyFilter

        filters = [SafetyFilter(N, safety) for _ in range(B)]
        segments = np.concatenate([env.walls, env.gates]).reshape(-1, 2, 2)
        walls = segments
    done = np.zeros(B, dtype=bool)
    success = np.zeros(B, dtype=bool)
    steps = np.full(B, max_steps)
    collisions = np.zeros(B, dtype=np.int64)
    event_counts = np.zeros((B, len(env.event_names)), dtype=np.int64)
    adjacency = env.adjacency.copy()
    inference_s = filter_s = 0.0
    robot_steps = 0
    subtask_trace: list[list[str]] = [[]]
    classes = reasoner.model.config.subtasks if reasoner is not None else ()
    tracker = _SpecTracker(spec, env.event_names, B) if spec is not None else None
    for k in range(max_steps):
        start = time.perf_counter()
        cond = reasoner.state.float() if (reasoner is not None and conditioning == "gru") else None
        action = policy.act(torch.as_tensor(obs), cond, torch.as_tensor(adjacency), deterministic)
        to_command = getattr(policy, "to_command", None)
        action = (to_command(action) if to_command is not None else action).numpy()
        inference_s += time.perf_counter() - start
        if record:
            colours = None if reasoner is None else np.asarray(reasoner.classes()[0])
            frames.append(render_scenario(env, 0, colours))
        if trace and reasoner is not None:
            subtask_trace[0].append(classes[int(reasoner.classes()[0, 0])])
        norm = np.maximum(np.linalg.norm(action, axis=-1, keepdims=True), 1.0)
        velocity = action / norm * env.config.max_speed
        if filters is not None:
            start = time.perf_counter()
            discs = None if task_shield is None else env.keep_out(task_shield.fatal())
            right_of_way = env.right_of_way()
            for b in np.flatnonzero(~done):
                open_gates = env.gate_open[b] if len(env.gates) else np.zeros(0, bool)
                segs = walls if walls is not None else None
                if len(env.gates):
                    keep = np.concatenate([np.ones(len(env.walls), bool), ~open_gates])
                    segs = walls[keep]
                # Chipmunk integrates positions before velocities: the robots first
                # move with their current velocity, and a command acts one step later.
                # The filter therefore certifies the command at the predicted positions.
                predicted = env.pos[b] + env.vel[b] * env.config.dt
                keep_out = None if discs is None else discs[b]
                weights = None if right_of_way is None else right_of_way[b]
                velocity[b] = filters[b].filter(
                    predicted, velocity[b], segs, keep_out=keep_out, weights=weights
                )
            filter_s += time.perf_counter() - start
        result = env.step(velocity / env.config.max_speed, autoreset=False)
        alive = ~done
        accepted = np.ones(B, dtype=bool)
        if tracker is not None:
            accepted = tracker.step(result.events.any(axis=1), alive)
        robot_steps += int(alive.sum()) * N
        gap = np.linalg.norm(env.pos[:, :, None] - env.pos[:, None], axis=-1)
        touching = (gap < 2 * radius - 1e-3) & ~np.eye(N, dtype=bool)
        collisions += np.where(alive, touching.sum(axis=(1, 2)) // 2, 0)
        event_counts += np.where(alive[:, None], result.events.any(axis=1), 0)
        newly = alive & result.success & accepted
        success |= newly
        steps[newly] = k + 1
        done |= result.success | result.terminated | result.truncated
        start = time.perf_counter()
        if reasoner is not None:
            reasoner.step(result.events, result.adjacency)
        inference_s += time.perf_counter() - start
        if task_shield is not None:
            heard = reasoner.heard if reasoner is not None else None
            if heard is None:
                heard = or_aggregate(result.events, result.adjacency)
            task_shield.step(heard, alive)
        obs, adjacency = result.obs, result.adjacency
        if record and alive[0]:
            positions.append(env.pos[0].copy())
            fired = result.events[0].any(axis=0)
            event_log += [
                (k + 1, env.event_names[e])
                for e in np.flatnonzero(fired)
                if env.event_names[e] != "No event"
            ]
        if done.all():
            break
    return EpisodeStats(
        success=success,
        steps=steps,
        collisions=collisions,
        robot_steps=robot_steps,
        inference_s=inference_s,
        filter_s=filter_s,
        subtask_trace=subtask_trace if trace else [],
        trajectory=np.stack(positions) if record else None,
        frames=frames,
        event_log=event_log,
        arena=tuple(float(x) for x in env.arena) if record else None,
        event_counts=event_counts,
        violated=tracker.violated() if tracker is not None else None,
    )


class _SpecTracker:
    """The task automaton, one state per copy (``shape (B,)``) or per copy and robot
    (``(B, N)``), stepped on the events fired (or heard)."""

    def __init__(self, spec, env_event_names, shape: int | tuple[int, ...]) -> None:
        self.table = np.asarray(spec.table)
        self.accepting = spec.accepting_mask()
        self.live = live_mask(spec)
        mapped = [
            (spec.event_index(name), column)
            for column, name in enumerate(env_event_names)
            if name in spec.events and name != "No event"
        ]
        self.columns = [(e, c) for e, c in sorted(mapped)]  # the alphabet's order
        self.state = np.full(shape, spec.initial, dtype=np.int64)

    def step(self, fired: np.ndarray, alive: np.ndarray) -> np.ndarray:
        """``fired (*shape, n_env_events)`` bool, ``alive`` broadcastable to ``shape`` ->
        ``shape`` bool: accepting after the step."""
        for event, column in self.columns:
            hit = fired[..., column] & alive
            if hit.any():
                self.state[hit] = self.table[self.state[hit], event]
        return self.accepting[self.state]

    def violated(self) -> np.ndarray:
        return ~self.live[self.state]


class TaskShield:
    """Each robot's copy of the task automaton, to keep it from firing a fatal event.

    The automaton (the spec the GRU was verified against) steps on the same aggregated
    events as the robot's GRU copy; :meth:`fatal` gives, per robot, the environment events
    that would take its copy from a live state to a dead one
    (:func:`teamdfa.automata.fatal_events`), and the scenario turns those into discs the
    robot must stay out of (:meth:`teamdfa.envs.base.Scenario.keep_out`), which the QP
    safety filter enforces as barriers (its ``keep_out``). Decentralized like the GRU: a
    robot that has not yet heard an event keeps the older, often stricter, discs.
    """

    def __init__(self, spec, env_event_names: Sequence[str], n_envs: int, n_robots: int) -> None:
        self.tracker = _SpecTracker(spec, env_event_names, (n_envs, n_robots))
        fatal = fatal_events(spec)
        self._fatal = np.zeros((spec.n_states, len(env_event_names)), dtype=bool)
        for event, column in self.tracker.columns:
            self._fatal[:, column] = fatal[:, event]

    def fatal(self) -> np.ndarray:
        """``(B, N, n_env_events)`` bool: the events each robot must keep from happening."""
        return self._fatal[self.tracker.state]

    def step(self, heard: np.ndarray, alive: np.ndarray) -> None:
        """Step every robot's copy on ``heard (B, N, n_env_events)`` (copies ``alive (B,)``)."""
        self.tracker.step(np.asarray(heard, dtype=bool), alive[:, None])


def rollout_command(
    command: str,
    checkpoint: str,
    *,
    n_robots: int | None = None,
    n_episodes: int = 1,
    max_steps: int = 400,
    seed: int = 0,
    safety: bool = True,
    embedder=None,
    env_overrides: dict | None = None,
    record: bool = False,
    shield: bool = False,
    safety_mode: str = "centralized",
) -> EpisodeStats:
    """Run a trained policy checkpoint on a natural-language command.

    The command is embedded (MiniLM by default, :mod:`teamdfa.extract.embed`), projected
    by the checkpoint's frozen GRU, and every robot steps its own copy of the GRU while
    the GNN policy acts behind the QP safety filter. The scenario and its settings are
    the checkpoint's; the task (which flags matter) is read from the GRU's decoded
    initial sub-task only through the scenario's task library entry that lists this
    command, else the scenario defaults. ``env_overrides`` adds scenario settings (e.g.
    ``{"flag_lost_prob": 0.005}`` for random disruptions); ``record`` keeps copy 0's
    trajectory, events and frames (see :func:`run_team`); ``shield`` adds the
    :class:`TaskShield` of the command's library task (an error where it has none);
    ``safety_mode`` solves the filter for the team or per robot (``SafetyConfig.mode``).
    """
    extra_overrides = dict(env_overrides or {})
    from .mappo import load_policy

    loaded = load_policy(checkpoint)
    cfg = loaded.config
    env_overrides = deployment_overrides(cfg)
    task = loaded.task_for_command(command)
    if task is not None:
        env_overrides.update(task_env_overrides(task))
    if n_robots is not None:
        env_overrides["n_robots"] = n_robots
    env_overrides.update(extra_overrides)
    env_overrides["max_steps"] = max(max_steps, 1)
    from teamdfa.envs import make_batched

    env = make_batched(cfg.scenario, n_envs=n_episodes, seed=seed, **env_overrides)
    if embedder is None:
        embedder = loaded.embedder()
    vector = np.asarray(embedder.embed([command]), dtype=np.float32)[0]
    embeddings = np.broadcast_to(vector, (n_episodes, env.n_agents, vector.shape[-1]))
    reasoner = loaded.reasoner(env.event_names)
    safety_config = safety_config_for(env, mode=safety_mode) if safety else None
    spec = team_spec(task, cfg.scenario)
    if shield and spec is None:
        raise RolloutError(f"no task automaton for the shield: {command!r} is not a library task")
    return run_team(
        loaded.policy,
        reasoner,
        env,
        embeddings,
        max_steps=max_steps,
        seed=seed,
        conditioning=cfg.conditioning_input,
        safety=safety_config,
        trace=True,
        record=record,
        spec=spec,
        shield=shield,
    )


def team_spec(task, scenario: str):
    """The DFA a whole team's events must satisfy for ``task`` (None: no library task, or
    multi-room, whose robots each follow the task of the room they start in)."""
    if task is None or scenario == "multi_room":
        return None
    return task.dfa


# ----------------------------------------------------------- one robot's control loop
class RobotController:
    """One robot's decentralized loop in numpy: its GRU copy step plus the GATv2 policy.

    Each robot, every control loop, (1) steps its own GRU copy on the aggregated event
    bits, (2) computes and broadcasts its node message ``(h_r, W_l h_r + b, p_r)``, and
    (3) attends over the messages received from its neighbours and itself to produce its
    velocity command (the policy mean). Together the robots compute exactly what
    :meth:`TeamPolicy.actor` computes for the team (tested), at batch size 1 per robot.

    Args:
        policy: a trained :class:`teamdfa.policies.gnn.TeamPolicy` (with conditioning).
        model: the frozen distiller GRU the policy was trained with.
        projected: ``(command_dim,)`` this robot's projected command.
    """

    def __init__(self, policy, model, projected: np.ndarray) -> None:
        net = policy.actor_net

        def array(tensor):
            return tensor.detach().cpu().numpy().astype(np.float32)

        gru = model.gru
        self.w_ih, self.w_hh = array(gru.weight_ih_l0), array(gru.weight_hh_l0)
        self.b_ih, self.b_hh = array(gru.bias_ih_l0), array(gru.bias_hh_l0)
        self.hidden_size = model.config.hidden
        self.n_events = model.config.n_events
        self.levels = model.config.state_levels
        self.projected = np.asarray(projected, dtype=np.float32)
        # The command's share of the input projection never changes: fold it into the bias.
        self.b_input = self.b_ih + self.w_ih[:, self.n_events :] @ self.projected
        self.w_events = np.ascontiguousarray(self.w_ih[:, : self.n_events])
        cond = net.cond_projection
        self.w_cond, self.b_cond = array(cond[0].weight), array(cond[0].bias)
        self.film = net.film
        if self.film:
            self.w_obs, self.b_obs = array(net.observation.weight), array(net.observation.bias)
            self.w_mod, self.b_mod = array(net.modulation.weight), array(net.modulation.bias)
        else:
            self.w_enc, self.b_enc = array(net.encoder[0].weight), array(net.encoder[0].bias)
        attention = net.attention
        self.w_src, self.b_src = array(attention.source.weight), array(attention.source.bias)
        self.w_tgt = array(attention.target.weight)
        self.w_edge = array(attention.edge.weight)
        self.a = array(attention.score.weight)[0]
        self.slope = attention.negative_slope
        self.head = [(array(m.weight), array(m.bias)) for m in net.head if hasattr(m, "weight")]
        self.low, self.high = net.config.position_slice
        self.gain = float(net.config.action_gain)
        self.targets = np.array(
            [[c, c + 1] for c in net.config.target_columns] if net.pointer else [], np.int64
        ).reshape(-1, 2)
        self.slowdown = float(net.config.target_slowdown)
        initial = array(model.initial_state) if model.initial_state.numel() else None
        self.x = np.zeros(self.hidden_size, np.float32) if initial is None else initial.copy()
        self.no_event = model.config.events.index(NO_EVENT)
        no_event = np.zeros(self.n_events, np.float32)
        no_event[self.no_event] = 1.0
        self.step_gru(no_event)

    def step_gru(self, bits: np.ndarray) -> np.ndarray:
        """Step the GRU copy on ``bits (n_model_events,)``; returns ``x_r (hidden,)``.

        Several events at once step the GRU once per event, in alphabet order (as
        :meth:`TeamReasoner.step` does).
        """
        if np.count_nonzero(bits) > 1:
            for one_hot, _active in _one_hot_steps(np.asarray(bits) > 0, self.no_event):
                self._step_one(one_hot.astype(np.float32))
            return self.x
        return self._step_one(bits)

    def _step_one(self, bits: np.ndarray) -> np.ndarray:
        H = self.hidden_size
        gi = self.w_events @ bits
        gi += self.b_input
        gh = self.w_hh @ self.x
        gh += self.b_hh
        gates = gi[: 2 * H] + gh[: 2 * H]
        np.negative(gates, out=gates)
        np.exp(gates, out=gates)
        gates += 1.0
        np.reciprocal(gates, out=gates)  # sigmoid of the reset and update gates at once
        n = np.tanh(gi[2 * H :] + gates[:H] * gh[2 * H :])
        z = gates[H:]
        self.x = n + z * (self.x - n)
        if self.levels:  # the quantized state grid (exact: levels is a power of two)
            self.x = np.round(self.x * self.levels) / self.levels
        return self.x

    def broadcast(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """This robot's message ``(h_r, W_l h_r + b, p_r)`` from ``obs (obs_dim,)``."""
        cond = np.tanh(self.w_cond @ self.x + self.b_cond)
        if self.film:
            modulation = self.w_mod @ cond + self.b_mod
            dim = len(self.b_obs)
            h = np.tanh(
                (self.w_obs @ obs + self.b_obs) * (1.0 + modulation[:dim]) + modulation[dim:]
            )
        else:
            h = np.tanh(self.w_enc @ np.concatenate([obs, cond]) + self.b_enc)
        return h, self.w_src @ h + self.b_src, obs[self.low : self.high]

    def act(
        self,
        own: tuple,
        sources: np.ndarray,
        positions: np.ndarray,
        obs: np.ndarray | None = None,
    ) -> np.ndarray:
        """The scenario command (``action_gain`` x policy mean) from the messages.

        Args:
            own: this robot's :meth:`broadcast` message.
            sources: ``(k, dim)`` the neighbours' ``W_l h_j + b``.
            positions: ``(k, 2)`` the neighbours' positions.
            obs: ``(obs_dim,)`` this robot's observation (needed by a pointer head,
                ``GNNConfig.target_columns``).
        """
        h, source, p = own
        messages = np.empty((len(sources) + 1, len(source)), np.float32)
        messages[0] = source
        messages[1:] = sources
        messages[1:] += (positions - p) @ self.w_edge.T
        pre = messages + self.w_tgt @ h
        pre = np.maximum(pre, self.slope * pre)  # LeakyReLU (slope < 1)
        scores = pre @ self.a
        weights = np.exp(scores - scores.max())
        m = (weights / weights.sum()) @ messages
        out = np.concatenate([h, np.where(m > 0, m, np.expm1(np.minimum(m, 0.0)))])
        last = len(self.head) - 1
        for k, (w, b) in enumerate(self.head):
            out = w @ out + b
            if k < last:
                out = np.tanh(out)
        if len(self.targets):
            if obs is None:
                raise RolloutError("this policy points at targets: pass act(..., obs=...)")
            targets = np.asarray(obs, np.float32)[self.targets]  # (K, 2)
            length = np.maximum(np.sqrt((targets**2).sum(-1, keepdims=True)), self.slowdown)
            logits = out[2:]
            weights = np.exp(logits - logits.max())
            out = out[:2] + (weights / weights.sum()) @ (targets / length)
        return out * self.gain
