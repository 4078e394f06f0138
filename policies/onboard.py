"""One robot's onboard loop as a fused numpy step: its GRU copy plus the GATv2 policy.

The same maths as the exported graphs of :mod:`teamdfa.policies.export` (and so as
:meth:`teamdfa.policies.gnn.TeamPolicy.actor` for the team), at batch size 1, in float32
numpy only (no torch, no onnxruntime): the fastest per-robot step on one CPU core, since
at these sizes a step is a few dozen tiny kernels and the cost is per call, not per flop
(``bench/inference.py`` measures it against eager torch and onnxruntime).

What makes it fast, all decided once when the weights are loaded:

* the weights are re-laid out so a control loop makes few numpy calls: the GRU's three
  gates from the input and the recurrence are **one** matrix-vector product over the
  buffer ``[events ; x ; 1 ; ...]`` (the biases are a column against the constant 1, the
  projected command's share of the input projection is folded into that column at
  :meth:`OnboardRobot.reset`, the sigmoid is ``(1 + tanh(v / 2)) / 2`` with the halving
  folded into the rows); every later layer also reads ``[input ; 1]`` so no bias add is
  left; the node encoder's observation part and this robot's edge term ``W_e p_r`` are one
  product; attention target and message source are one product;
* every intermediate has a preallocated float32 buffer (``out=`` everywhere), including
  per-neighbour-count views, so a step allocates only the arrays it returns;
* the softmax skips the max-subtraction (a reduction, the dearest small call) whenever
  the scores are in a safe range, and recomputes with it exactly when they are not.

Every actor variant of :class:`teamdfa.policies.gnn.TeamGNN` is covered: FiLM or
concatenated conditioning (projected or raw), unconditioned baselines, any head depth, and
the pointer head over candidate targets (:func:`teamdfa.policies.gnn.point`). Multi-hot
events (a robot that hears several events in one loop) step the GRU once per event in
alphabet order, as the simulated team does (:class:`teamdfa.policies.rollout.TeamReasoner`);
:attr:`OnboardConfig.split_events`.

Measured by ``bench/inference.py`` on the shared 2-core development machine (under load):
about 63 us of CPU per robot step at 12 robots, 12x eager torch and 2x the onnxruntime
runtime in the same run.

Examples:
    >>> import torch
    >>> from teamdfa.extract.model import Distiller, DistillerConfig
    >>> from teamdfa.policies.gnn import GNNConfig, TeamPolicy
    >>> _ = torch.manual_seed(0)
    >>> model = Distiller(DistillerConfig(events=("a", "No event"), subtasks=("s0", "s1"),
    ...                   embed_dim=4, hidden=8, command_hidden=(6,), command_dim=3))
    >>> policy = TeamPolicy(5, 8, GNNConfig(hidden=16, head_hidden=(16,)))
    >>> robot = OnboardRobot.from_torch(model, policy)
    >>> robot.reset([0.1, -0.2, 0.3])
    >>> x = robot.step([1.0, 0.0], [0.0, 1.0, 0.5, 0.5, 0.5])  # event "a"
    >>> robot.act(np.zeros((2, 16)), np.ones((2, 2))).shape, x.shape
    ((2,), (8,))
"""

from __future__ import annotations

import itertools
import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "WEIGHTS_FILE",
    "OnboardConfig",
    "OnboardError",
    "OnboardRobot",
    "onboard_tensors",
]

WEIGHTS_FILE = "robot_weights.safetensors"
NO_EVENT = "No event"
# exp() of scores up to this value cannot overflow a float32 sum of a few hundred terms,
# and a softmax without the max-subtraction is then exact to rounding.
_SAFE_SCORE = np.array(60.0, np.float32)


class OnboardError(ValueError):
    """Weights or inputs the onboard runtime cannot use; the message names the problem."""


@dataclass(frozen=True)
class OnboardConfig:
    """Settings of :class:`OnboardRobot`."""

    max_neighbours: int = 16
    """Most neighbours :meth:`OnboardRobot.act` accepts (its buffers are this size)."""
    split_events: bool = True
    """Step the GRU once per event (alphabet order) when several bits are set, as
    :class:`teamdfa.policies.rollout.TeamReasoner` does; False feeds the multi-hot vector
    to one GRU step, as the raw ``gru_step`` graph does."""

    def __post_init__(self) -> None:
        if not isinstance(self.max_neighbours, int) or self.max_neighbours < 0:
            raise OnboardError(
                f"OnboardConfig.max_neighbours must be an int >= 0, got {self.max_neighbours!r}"
            )


def onboard_tensors(model, policy=None) -> dict[str, np.ndarray]:
    """The float32 tensors :class:`OnboardRobot` needs, by their torch state-dict names.

    ``gru.*``, ``decoder.*`` and ``initial_state`` of the distiller, and the policy's
    ``actor_net.*`` (the critic is not needed onboard). What :func:`export_onnx` writes to
    :data:`WEIGHTS_FILE`.
    """
    tensors = {
        name: _float32(value)
        for name, value in model.state_dict().items()
        if name.startswith(("gru.", "decoder.")) or name == "initial_state"
    }
    if policy is not None:
        for name, value in policy.state_dict().items():
            if name.startswith("actor_net."):
                tensors[name] = _float32(value)
    return tensors


class OnboardRobot:
    """One robot's control loop in fused float32 numpy: GRU copy step, message, GATv2 act.

    Args:
        tensors: :func:`onboard_tensors` (names as in the torch state dicts).
        events: the GRU's event alphabet (with ``"No event"``, the step-0 input).
        subtasks: the decoder's sub-task names.
        policy: ``None`` (GRU only) or the policy's description: ``{"cond_dim": int,
            "config": dataclasses.asdict(GNNConfig)}`` (the export manifest's ``policy``).
        config: the :class:`OnboardConfig`.

    Use (as :class:`teamdfa.policies.export.OnnxRobot`): :meth:`reset` with the projected
    command, then every control loop :meth:`step` (GRU, plus the node message when there is
    a policy), broadcast :attr:`message` and :attr:`position`, and :meth:`act` on what the
    neighbours sent (the policy mean; the scenario command is :attr:`action_gain` times
    it). Build one with :meth:`from_torch` or :meth:`from_export`. A robot is one control
    loop's state: not thread-safe, one instance per robot.
    """

    def __init__(
        self,
        tensors: Mapping[str, np.ndarray],
        events: Sequence[str],
        subtasks: Sequence[str],
        policy: Mapping[str, Any] | None = None,
        config: OnboardConfig | None = None,
    ) -> None:
        self.config = config or OnboardConfig()
        self.events: tuple[str, ...] = tuple(events)
        self.subtasks: tuple[str, ...] = tuple(subtasks)
        if NO_EVENT not in self.events:
            raise OnboardError(f"the GRU alphabet has no {NO_EVENT!r} (its step-0 input)")
        t = {name: np.asarray(value, np.float32) for name, value in tensors.items()}
        _require(t, "gru.weight_ih_l0", "gru.weight_hh_l0", "gru.bias_ih_l0", "gru.bias_hh_l0")
        _require(t, "decoder.weight", "decoder.bias", "initial_state")
        E = len(self.events)
        w_ih, w_hh = t["gru.weight_ih_l0"], t["gru.weight_hh_l0"]
        H = w_hh.shape[1]
        if w_hh.shape != (3 * H, H) or w_ih.shape[0] != 3 * H or w_ih.shape[1] < E:
            raise OnboardError(
                f"GRU weights of shapes {w_ih.shape}, {w_hh.shape} do not fit {E} events"
            )
        self.hidden_size, self.n_events = H, E
        self.command_dim = w_ih.shape[1] - E
        self.no_event = self.events.index(NO_EVENT)
        self.initial_state = t["initial_state"].reshape(H).copy()
        self._decoder = _transposed(t["decoder.weight"], t["decoder.bias"])
        self.policy = dict(policy) if policy is not None else None
        self.has_policy = policy is not None
        self.projected: np.ndarray | None = None
        self._stepped = False
        self._split = self.config.split_events
        self._max_neighbours = self.config.max_neighbours
        self._update = self._source = self._position = self._node_feature = None
        self.obs_dim = self.node_dim = self.action_dim = 0
        self._build_gru(t)
        if self.has_policy:
            self._build_policy(t)

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_torch(cls, model, policy=None, config: OnboardConfig | None = None):
        """From a :class:`teamdfa.extract.model.Distiller` and optionally the
        :class:`teamdfa.policies.gnn.TeamPolicy` trained with it."""
        import dataclasses

        description = None
        if policy is not None:
            description = {
                "cond_dim": int(policy.cond_dim),
                "config": dataclasses.asdict(policy.config),
            }
        cfg = model.config
        return cls(onboard_tensors(model, policy), cfg.events, cfg.subtasks, description, config)

    @classmethod
    def from_export(cls, directory: str | os.PathLike, config: OnboardConfig | None = None):
        """From a folder written by :func:`teamdfa.policies.export.export_onnx` (its
        manifest and :data:`WEIGHTS_FILE`, checked against the manifest's sha256)."""
        import hashlib

        from safetensors.numpy import load

        directory = Path(directory)
        path = directory / "manifest.json"
        if not path.is_file():
            raise OnboardError(f"{path}: missing export manifest")
        manifest = json.loads(path.read_text())
        entry = manifest.get("weights")
        if not entry:
            raise OnboardError(f"{path}: the export has no {WEIGHTS_FILE} (re-export it)")
        blob = (directory / entry["file"]).read_bytes()
        if hashlib.sha256(blob).hexdigest() != entry["sha256"]:
            raise OnboardError(f"{directory / entry['file']}: sha256 differs from the manifest")
        try:
            tensors = load(blob)
        except Exception as error:  # safetensors raises its own error types
            raise OnboardError(f"{directory / entry['file']}: unreadable ({error})") from error
        gru = manifest["gru"]
        return cls(tensors, gru["events"], gru["subtasks"], manifest.get("policy"), config)

    # ------------------------------------------------------------------------- loop
    def reset(self, projected) -> None:
        """Take the projected command ``(command_dim,)``, start at ``x_init`` and take
        step 0 on ``"No event"`` (the initial sub-task)."""
        projected = np.asarray(projected, np.float32).reshape(-1)
        if projected.shape != (self.command_dim,):
            raise OnboardError(
                f"projected command of size {projected.size}, expected {self.command_dim}"
            )
        self.projected = projected.copy()
        H, E = self.hidden_size, self.n_events
        bias = self._gru_base_bias + self._w_command @ projected
        bias[: 2 * H] *= 0.5
        bias[2 * H :] += 0.5 * self._gru_hidden_bias
        self._gru[E + H, : 3 * H] = bias
        self._x[:] = self.initial_state
        self._gru_step(self._no_event_bits)
        self._stepped = False

    def step(self, events, obs=None) -> np.ndarray:
        """Step the GRU on ``events (E,)`` (multi-hot over :attr:`events`), and with a
        policy and ``obs (O,)`` compute this loop's node and message; returns ``x_r (H,)``."""
        if self.projected is None:
            raise OnboardError("call reset(projected) before step")
        if len(events) != self.n_events:
            raise OnboardError(f"{len(events)} event bits, expected {self.n_events}")
        update = self._update if obs is not None else None
        if update is not None and len(obs) != self.obs_dim:
            raise OnboardError(f"observation of size {len(obs)}, expected {self.obs_dim}")
        try:
            if self._split and np.count_nonzero(events) > 1:
                for one_hot in _one_hot_steps(events, self.no_event):
                    self._gru_step(one_hot)
            else:
                self._gru_step(events)
            if update is not None:
                update(obs, self._x1)
                self._stepped = True
        except (TypeError, ValueError) as error:
            raise OnboardError(
                f"events or observation not a flat numeric vector: {error}"
            ) from error
        return self._x.copy()

    def act(self, messages, positions, mask=None) -> np.ndarray:
        """The policy mean ``(A,)`` from the neighbours' ``messages (k, F)`` and
        ``positions (k, 2)`` (``mask (k,)``: 1 for a real neighbour, 0 to ignore a row)."""
        if not self._stepped:
            if not self.has_policy:
                raise OnboardError("this robot has no policy")
            raise OnboardError("call step(events, obs) before act")
        if mask is not None:
            keep = np.asarray(mask) > 0
            messages, positions = np.asarray(messages)[keep], np.asarray(positions)[keep]
        k = len(messages)
        if k > self._max_neighbours:
            raise OnboardError(f"{k} neighbours, but max_neighbours is {self._max_neighbours}")
        if len(positions) != k:
            raise OnboardError(f"{k} neighbour messages but {len(positions)} positions")
        try:
            return self._act(k, messages, positions)
        except (TypeError, ValueError) as error:
            raise OnboardError(
                f"neighbour messages must be ({k}, {self.node_dim}) and positions ({k}, 2): {error}"
            ) from error

    @property
    def hidden(self) -> np.ndarray:
        """``(H,)`` the GRU copy's current state ``x_r``."""
        return self._x.copy()

    @property
    def subtask_logits(self) -> np.ndarray:
        """``(S,)`` the decoder's logits for the current state."""
        return self._x1 @ self._decoder

    @property
    def subtask(self) -> str:
        """The decoded sub-task of the current state."""
        return self.subtasks[int(self.subtask_logits.argmax())]

    @property
    def action_gain(self) -> float:
        """The scenario command is ``action_gain * act(...)`` (:class:`GNNConfig`)."""
        return float(self.policy["config"].get("action_gain", 1.0)) if self.policy else 1.0

    @property
    def node(self) -> np.ndarray:
        """``(F,)`` this loop's node feature ``h_r`` (after :meth:`step` with ``obs``)."""
        return self._policy_buffer(self._node_feature)

    @property
    def message(self) -> np.ndarray:
        """``(F,)`` this loop's message ``W_l h_r + b`` to broadcast (after :meth:`step`)."""
        return self._policy_buffer(self._source)

    @property
    def position(self) -> np.ndarray:
        """``(2,)`` this robot's position, broadcast with the message."""
        return self._policy_buffer(self._position)

    def _policy_buffer(self, buffer: np.ndarray | None) -> np.ndarray:
        if buffer is None:
            raise OnboardError("this robot has no policy")
        return buffer.copy()

    # ------------------------------------------------------------------ the kernels
    def _build_gru(self, t: Mapping[str, np.ndarray]) -> None:
        """``g = [events ; x ; 1] @ G``, columns ``[a_r / 2, a_z / 2 | i_n + h_n / 2 | h_n / 2]``
        (``a``: gate pre-activations, ``i_n = W_in e + b_in``, ``h_n = W_hn x + b_hn``):
        with ``t = tanh(a / 2)``, ``sigmoid(a) = (1 + t) / 2``, so the candidate's
        ``i_n + sigmoid(a_r) h_n`` is ``(i_n + h_n / 2) + t_r (h_n / 2)``: two calls."""
        H, E = self.hidden_size, self.n_events
        w_ih, w_hh = t["gru.weight_ih_l0"], t["gru.weight_hh_l0"]
        b_ih, b_hh = t["gru.bias_ih_l0"], t["gru.bias_hh_l0"]
        self._w_command = np.ascontiguousarray(w_ih[:, E:])  # folded into the bias at reset
        self._gru_base_bias = np.concatenate([b_ih[: 2 * H] + b_hh[: 2 * H], b_ih[2 * H :]])
        self._gru_hidden_bias = b_hh[2 * H :].copy()
        gru = np.zeros((E + H + 1, 4 * H), np.float32)  # transposed: a vector-matrix product
        gru[:E, : 3 * H] = w_ih[:, :E].T
        gru[E : E + H, : 2 * H] = w_hh[: 2 * H].T * 0.5
        gru[E : E + H, 2 * H :] = np.tile(w_hh[2 * H :].T, (1, 2)) * 0.5
        gru[E + H, 2 * H :] = np.tile(b_hh[2 * H :], 2) * 0.5  # + i_n's bias at reset
        gru[:E, : 2 * H] *= 0.5
        self._gru = gru
        u = np.zeros(E + H + 1, np.float32)  # [events ; x ; 1]
        u[E + H] = 1.0
        self._x, self._x1 = u[E : E + H], u[E:]  # the state, and [x ; 1]
        self._no_event_bits = np.zeros(E, np.float32)
        self._no_event_bits[self.no_event] = 1.0
        self._gru_step = _gru_kernel(gru, u, H, E)

    def _build_policy(self, t: Mapping[str, np.ndarray]) -> None:
        """Phase 1 (after the GRU step) and phase 2 (after receiving) as two kernels."""
        description = self.policy
        config = description["config"]
        cond_dim = int(description["cond_dim"])
        H = self.hidden_size
        if cond_dim not in (0, H):
            raise OnboardError(
                f"the policy is conditioned on vectors of size {cond_dim}, but the GRU's "
                f"hidden state has size {H}"
            )
        film = bool(config["film"] and cond_dim)
        projection = bool(cond_dim and config["cond_hidden"])
        F = int(config["hidden"])
        low, high = (int(i) for i in config["position_slice"])

        def weight(name: str) -> np.ndarray:
            _require(t, "actor_net." + name)
            return t["actor_net." + name]

        if film:
            w_obs, b_obs = weight("observation.weight"), weight("observation.bias")
        else:
            w_encoder, b_obs = weight("encoder.0.weight"), weight("encoder.0.bias")
            cond_width = (int(config["cond_hidden"]) or cond_dim) if cond_dim else 0
            n_obs = w_encoder.shape[1] - cond_width  # the encoder reads [obs ; cond]
            w_obs, w_encoder_cond = w_encoder[:, :n_obs], w_encoder[:, n_obs:]
        n_obs = w_obs.shape[1]
        w_edge = weight("attention.edge.weight")  # (F, 2)
        if w_edge.shape != (F, 2) or not 0 <= low < high <= n_obs:
            raise OnboardError(f"edge weights {w_edge.shape} or position slice do not fit")
        self.obs_dim, self.node_dim = n_obs, F
        # [obs ; 1] @ node -> [-W_e p_r | observation features], written right after W_e^T
        # so that [p_j ; 1] @ edge3 = W_e (p_j - p_r) is one product for all neighbours.
        node = np.zeros((n_obs + 1, 2 * F), np.float32)
        node[low:high, :F] = -w_edge.T
        node[:n_obs, F:], node[n_obs, F:] = w_obs.T, b_obs
        obs1 = np.zeros(n_obs + 1, np.float32)
        obs1[n_obs] = 1.0
        edge = np.zeros(4 * F, np.float32)  # [W_e^T (2, F) | -W_e p_r | features]
        edge[: 2 * F] = w_edge.T.reshape(-1)
        self._position = obs1[low:high]
        # conditioning: c1 = [tanh([x ; 1] @ cond) ; 1], or [x ; 1] itself
        cond = c1 = None
        if projection:
            cond = _transposed(weight("cond_projection.0.weight"), weight("cond_projection.0.bias"))
            c1 = np.zeros(cond.shape[1] + 1, np.float32)
            c1[-1] = 1.0
        elif cond_dim:
            c1 = self._x1
        modulation = None
        if film:  # c1 @ modulation -> [1 + scale | shift]
            modulation = _transposed(weight("modulation.weight"), weight("modulation.bias"))
            modulation[-1, :F] += 1.0
        elif cond_dim:  # c1 @ modulation -> the encoder's conditioning term (no bias)
            modulation = _transposed(w_encoder_cond, np.zeros(F, np.float32))
        z = np.zeros(2 * F + 1, np.float32)  # [elu(m) | h | 1]: the head's input
        z[2 * F] = 1.0
        # [h ; 1] @ target_source -> [target | source]: rows 0 and 1 of the attention
        # buffer, whose rows 2.. are the neighbours' messages plus edge terms.
        target_source = np.zeros((F + 1, 2 * F), np.float32)
        target_source[:F, :F] = weight("attention.target.weight").T
        target_source[:F, F:] = weight("attention.source.weight").T
        target_source[F, F:] = weight("attention.source.bias")
        K = self.config.max_neighbours
        attention = np.zeros((K + 2, F), np.float32)
        self._source, self._node_feature = attention[1], z[F : 2 * F]
        head = []
        layers = sorted(
            {int(n.split(".")[2]) for n in t if n.startswith("actor_net.head.") and n[-1] == "t"}
        )
        inputs = z
        for i, index in enumerate(layers):
            w, b = weight(f"head.{index}.weight"), weight(f"head.{index}.bias")
            if i == 0:  # the torch head reads [h ; elu(m)]
                w = np.concatenate([w[:, F:], w[:, :F]], axis=1)
            last = i == len(layers) - 1
            out = np.zeros(len(b) + (not last), np.float32)
            out[len(b) :] = 1.0  # [layer output ; 1] for the next layer's bias
            head.append((_transposed(w, b), inputs, out[: len(b)], not last))
            inputs = out
        columns = tuple(int(c) for c in config.get("target_columns") or ())
        prepare = finish = None
        if columns and int(config["action_dim"]) == 2:  # TeamGNN's pointer head
            if max(columns) + 2 > n_obs:
                raise OnboardError(f"target columns {columns} exceed the observation")
            slowdown = float(config["target_slowdown"])
            prepare, finish = _pointer_kernels(obs1, columns, slowdown, head[-1][2])
        self._update = _update_kernel(
            obs1, node, edge, cond, c1, modulation, film, z, target_source, attention, F, prepare
        )
        self.action_dim = len(head[-1][2]) - (len(columns) if finish else 0)
        score = weight("attention.score.weight")[0]
        slope = float(config["negative_slope"])
        self._act = _act_kernel(attention, edge, score, slope, z, tuple(head), K, F, finish)


def _gru_kernel(gru: np.ndarray, u: np.ndarray, H: int, E: int):
    """The GRU step on ``u = [events ; x ; 1]`` in place (``x`` becomes the new state)."""
    g = np.zeros(4 * H, np.float32)
    n = np.zeros(H, np.float32)
    rz, r, z, n_input, n_hidden = g[: 2 * H], g[:H], g[H : 2 * H], g[2 * H : 3 * H], g[3 * H :]
    slot, x = u[:E], u[E : E + H]
    half = np.array(0.5, np.float32)  # a 0-d array: numpy's fastest scalar operand
    dot, tanh, multiply, add, subtract = np.dot, np.tanh, np.multiply, np.add, np.subtract

    def step(bits) -> None:
        slot[:] = bits
        dot(u, gru, g)
        tanh(rz, rz)  # t_r, t_z
        multiply(r, n_hidden, n)
        add(n, n_input, n)  # i_n + sigmoid(a_r) h_n
        tanh(n, n)
        multiply(z, half, z)
        add(z, half, z)  # sigmoid(a_z)
        subtract(x, n, x)
        multiply(x, z, x)
        add(x, n, x)  # x = n + z * (x - n)

    return step


def _update_kernel(
    obs1, node, edge, cond, c1, modulation, film, z, target_source, attention, F, prepare
):
    """Phase 1: ``obs`` -> node feature ``h`` (in ``z``), target and message (rows 0, 1 of
    ``attention``) and this robot's edge term (in ``edge``); ``prepare()`` (a pointer
    head's target directions) after."""
    obs_slot = obs1[:-1]
    node_out, features = edge[2 * F :], edge[3 * F :]
    h, h1 = z[F : 2 * F], z[F:]
    target_source_out = attention[:2].reshape(-1)
    c = None if cond is None else c1[:-1]
    mod = np.zeros(modulation.shape[1], np.float32) if modulation is not None else None
    scale, shift = (mod[:F], mod[F:]) if film else (None, None)
    dot, tanh, multiply, add = np.dot, np.tanh, np.multiply, np.add

    def update(obs, x1) -> None:
        obs_slot[:] = obs
        dot(obs1, node, node_out)
        if cond is not None:
            dot(x1, cond, c)
            tanh(c, c)
        if film:
            dot(c1, modulation, mod)
            multiply(features, scale, h)
            add(h, shift, h)
        elif modulation is not None:
            dot(c1, modulation, h)
            add(h, features, h)
        else:
            h[:] = features
        tanh(h, h)
        dot(h1, target_source, target_source_out)
        if prepare is not None:
            prepare()

    return update


def _act_kernel(attention, edge, score, slope, z, head, K: int, F: int, finish):
    """Phase 2: GATv2 over this robot and ``k`` neighbours, ELU, head -> the action
    (``finish(head output)`` for a pointer head)."""
    edge3 = edge[: 3 * F].reshape(3, F)
    target = attention[0]
    positions = np.zeros((K, 3), np.float32)  # [p_j ; 1]
    positions[:, 2] = 1.0
    pre, leak = np.zeros((K + 1, F), np.float32), np.zeros((K + 1, F), np.float32)
    scores, clipped = np.zeros(K + 1, np.float32), np.zeros(K + 1, np.float32)
    ones = np.ones(K + 1, np.float32)
    views = [
        (positions[:k], attention[2 : k + 2], attention[1 : k + 2], pre[: k + 1],
         leak[: k + 1], scores[: k + 1], clipped[: k + 1], ones[: k + 1])
        for k in range(K + 1)
    ]  # fmt: skip
    m, negative, elu = np.zeros(F, np.float32), np.zeros(F, np.float32), z[:F]
    score = np.ascontiguousarray(score, np.float32)
    slope = np.array(slope, np.float32)
    safe, zero, inverse = _SAFE_SCORE, np.array(0.0, np.float32), np.array(1.0, np.float32)
    action = head[-1][2]
    dot, add, multiply, maximum, minimum = np.dot, np.add, np.multiply, np.maximum, np.minimum
    exp, expm1, tanh = np.exp, np.expm1, np.tanh

    def act(k: int, messages, positions) -> np.ndarray:
        positions_k, others, rows, pre, leak, scores, clipped, ones = views[k]
        if k:
            positions_k[:, :2] = positions
            dot(positions_k, edge3, others)  # W_e (p_j - p_r)
            add(others, messages, others)
        add(rows, target, pre)
        multiply(pre, slope, leak)
        maximum(pre, leak, out=pre)  # LeakyReLU
        dot(pre, score, scores)
        minimum(scores, safe, out=clipped)
        exp(clipped, scores)
        total = float(dot(scores, ones))
        if not 1e-30 < total < 1e25:  # a score was clipped, or all underflowed: shift
            dot(pre, score, scores)
            scores -= scores.max()
            exp(scores, scores)
            total = float(dot(scores, ones))
        inverse[()] = 1.0 / total
        dot(scores, rows, m)
        multiply(m, inverse, m)  # the softmax-weighted message
        minimum(m, zero, out=negative)
        expm1(negative, negative)
        maximum(m, negative, out=elu)  # ELU(v) = max(v, expm1(min(v, 0)))
        for matrix, inputs, out, squash in head:
            dot(inputs, matrix, out)
            if squash:
                tanh(out, out)
        if finish is not None:
            return finish()
        return action.copy()

    return act


def _pointer_kernels(obs1: np.ndarray, columns: tuple[int, ...], slowdown: float, out):
    """A pointer head (:func:`teamdfa.policies.gnn.point`): ``prepare()`` reads the targets'
    relative positions ``t_k`` from this loop's observation and their lengths ``l_k =
    max(|t_k|, slowdown)``; ``finish(out)`` with ``out = [u ; logits]`` returns ``u +
    sum_k softmax(logits)_k t_k / l_k``."""
    K = len(columns)
    index = np.array([[c, c + 1] for c in columns], np.intp).reshape(-1)
    adjacent = all(b - a == 2 for a, b in itertools.pairwise(columns))
    # Targets stored side by side (the scenarios' layout) are a view of the observation;
    # otherwise gathered (fancy indexing into a buffer: np.take(out=) is slower here).
    flat = obs1[columns[0] : columns[0] + 2 * K] if adjacent else np.zeros(2 * K, np.float32)
    targets, x, y = flat.reshape(K, 2), flat[0::2], flat[1::2]
    length, weights, clipped = (np.zeros(K, np.float32) for _ in range(3))
    ones, pull, action = np.ones(K, np.float32), np.zeros(2, np.float32), np.zeros(2, np.float32)
    floor, inverse = np.array(slowdown, np.float32), np.array(1.0, np.float32)
    safe = _SAFE_SCORE
    hypot, maximum, minimum, exp = np.hypot, np.maximum, np.minimum, np.exp
    dot, divide, multiply, add = np.dot, np.divide, np.multiply, np.add

    def prepare() -> None:
        if not adjacent:
            flat[:] = obs1[index]
        hypot(x, y, length)
        maximum(length, floor, out=length)

    residual, logits = out[:2], out[2:]

    def finish() -> np.ndarray:
        minimum(logits, safe, out=clipped)
        exp(clipped, weights)
        total = float(dot(weights, ones))
        if not 1e-30 < total < 1e25:  # see the attention softmax
            exp(logits - logits.max(), weights)
            total = float(dot(weights, ones))
        inverse[()] = 1.0 / total
        divide(weights, length, weights)
        dot(weights, targets, pull)
        multiply(pull, inverse, pull)
        add(residual, pull, action)
        return action.copy()

    return prepare, finish


def _transposed(weight: np.ndarray, bias: np.ndarray) -> np.ndarray:
    """``[W^T ; b]`` (in + 1, out) float32: ``[v ; 1] @ it = W v + b``."""
    return np.ascontiguousarray(np.concatenate([weight.T, bias[None, :]], axis=0), np.float32)


# ----------------------------------------------------------------------- helpers
def _one_hot_steps(bits: np.ndarray, no_event: int) -> list[np.ndarray]:
    """One robot's multi-hot ``bits (E,)`` as one-hot steps in alphabet order (the first
    keeps the ``"No event"`` bit if set), as :func:`teamdfa.policies.rollout` splits them."""
    bits = np.asarray(bits) > 0
    active = np.flatnonzero(bits)
    events = active[active != no_event]
    if len(events) <= 1:
        return [bits.astype(np.float32)]
    steps = []
    for i, event in enumerate(events):
        one = np.zeros(len(bits), np.float32)
        one[event] = 1.0
        if i == 0 and bits[no_event]:
            one[no_event] = 1.0
        steps.append(one)
    return steps


def _require(tensors: Mapping[str, np.ndarray], *names: str) -> None:
    for name in names:
        if name not in tensors:
            raise OnboardError(f"missing tensor {name!r}")


def _float32(value) -> np.ndarray:
    if hasattr(value, "detach"):
        value = value.detach().cpu().float().numpy()
    return np.ascontiguousarray(value, np.float32)
