"""One robot's onboard loop as a fused numpy step: its GRU copy plus the GATv2 policy.

The same maths as the exported graphs of :mod:`teamdfa.policies.export` (and so as
:meth:`teamdfa.policies.gnn.TeamPolicy.actor` for the team), at batch size 1, in float32
numpy only (no torch, no onnxruntime): the fastest per-robot step on one CPU core, since
at these sizes a step is a few dozen tiny kernels and the cost is per call, not per flop
(``bench/inference.py`` measures it against eager torch and onnxruntime).

What makes it fast, all decided once when the weights are loaded (a step is about 40
numpy calls, each about 1 us at batch 1, and a few dozen thousand multiply-adds):

* the GRU's event input is a one-hot, so its input projection is a row of a table
  (``W_i e``, with the input biases and the projected command's share folded in at
  :meth:`OnboardRobot.reset`); the recurrence ``[x ; 1] @ R`` is **one** matrix-vector
  product, taken at the end of the previous step, whose extra columns are the policy's
  terms linear in ``x`` (its conditioning projection), so they cost no call of their own;
  the sigmoid is ``(1 + tanh(v / 2)) / 2`` with the halving folded into the rows, and the
  update ``n + z (x - n)`` is ``(x + n) / 2 + t_z (x - n) / 2``, the halves one product;
* every later layer reads ``[input ; 1]`` so no bias add is left, and one buffer
  ``[c ; obs ; 1 ; h ; elu(m)]`` serves the encoder, the attention and the head by its
  slices (no copies); this robot's attention terms (edge bias ``target - W_e p_r``,
  ``-target`` and its own pre-activation) are one product, the neighbours'
  pre-activations ``[p_j ; 1] @ [W_e^T ; b] + message_j`` one more and an add (no
  broadcast), and the softmax-weighted sum of those rows with weight 1 on ``-target`` is
  the attention output;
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

Measured by ``bench/inference.py`` on the shared 2-core development machine (load 4):
about 40 us of CPU per robot step at 12 robots (47 us before the table-row GRU input and
the attention rows from one product), 13x eager torch and 2x the onnxruntime runtime in
the same run.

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
        state_levels: the distiller's quantized state grid (``DistillerConfig.state_levels``;
            0: continuous): the new state is rounded to ``k / state_levels`` every step.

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
        state_levels: int = 0,
    ) -> None:
        self.config = config or OnboardConfig()
        self.state_levels = int(state_levels)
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
        self._update = self._target_self = self._position = self._node_feature = None
        self.obs_dim = self.node_dim = self.action_dim = 0
        conditioning = self._conditioning_columns(t) if self.has_policy else None
        self._build_gru(t, conditioning)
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
        return cls(onboard_tensors(model, policy), cfg.events, cfg.subtasks, description, config,
                   state_levels=cfg.state_levels)  # fmt: skip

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
        return cls(tensors, gru["events"], gru["subtasks"], manifest.get("policy"), config,
                   state_levels=int(gru.get("state_levels", 0)))  # fmt: skip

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
        H = self.hidden_size
        command = self._w_command @ projected  # (3H,): constant for the episode
        self._recurrent[H, : 2 * H] = self._gate_bias + 0.5 * command[: 2 * H]
        self._event_constant[2 * H :] = self._input_bias + command[2 * H :]
        np.add(self._event_base, self._event_constant, out=self._event_table)
        self._x[:] = self.initial_state
        self._gru_refresh()
        self._gru_event(self.no_event)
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
            if type(events) is not np.ndarray:
                events = np.asarray(events, np.float32)
            index = self._one_hot.get(events.tobytes())  # the common case, without a scan
            if index is None:
                (active,) = events.nonzero()
                if len(active) == 1 and events[active[0]] == 1:
                    index = active[0]
            if index is not None:  # one-hot: a row of the table
                self._gru_event(index)
            elif self._split and len(active) > 1:
                for one_hot in _one_hot_steps(events, self.no_event):
                    self._gru_bits(one_hot)
            else:
                self._gru_bits(events)
            if update is not None:
                update(obs)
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
        if self._target_self is None:
            raise OnboardError("this robot has no policy")
        minus_target, target_plus_message = self._target_self
        return minus_target + target_plus_message  # the attention buffer keeps these rows

    @property
    def position(self) -> np.ndarray:
        """``(2,)`` this robot's position, broadcast with the message."""
        return self._policy_buffer(self._position)

    def _policy_buffer(self, buffer: np.ndarray | None) -> np.ndarray:
        if buffer is None:
            raise OnboardError("this robot has no policy")
        return buffer.copy()

    # ------------------------------------------------------------------ the kernels
    def _build_gru(self, t: Mapping[str, np.ndarray], conditioning: np.ndarray | None) -> None:
        """The GRU as one table row and one product per step (:func:`_gru_kernels`).

        ``g = [x ; 1] @ R`` holds ``[a_r / 2, a_z / 2 | h_n / 2]`` of the recurrence (``h_n =
        W_hn x + b_hn``; the gate biases and the projected command's share, constant for an
        episode, are its last row, set at :meth:`reset`), then ``conditioning``'s columns
        (the policy's terms linear in ``x``). The event input is a one-hot, so ``W_i e`` is a
        row of the table ``[W_ir / 2, W_iz / 2 | W_in]`` (the input biases and the command
        folded into its last block). The product for the new state is taken at the end of
        each step: the next step's recurrence, and this step's conditioning, in one call."""
        H, E = self.hidden_size, self.n_events
        w_ih, w_hh = t["gru.weight_ih_l0"], t["gru.weight_hh_l0"]
        b_ih, b_hh = t["gru.bias_ih_l0"], t["gru.bias_hh_l0"]
        self._w_command = np.ascontiguousarray(w_ih[:, E:])  # folded in at reset
        self._gate_bias = 0.5 * (b_ih[: 2 * H] + b_hh[: 2 * H])
        self._input_bias = b_ih[2 * H :].copy()
        extra = 0 if conditioning is None else conditioning.shape[1]
        recurrent = np.zeros((H + 1, 3 * H + extra), np.float32)
        recurrent[:H, : 3 * H] = 0.5 * w_hh.T
        recurrent[H, 2 * H : 3 * H] = 0.5 * b_hh[2 * H :]
        if conditioning is not None:
            recurrent[:, 3 * H :] = conditioning
        self._recurrent = recurrent
        base = np.ascontiguousarray(w_ih[:, :E].T)  # (E, 3H)
        base[:, : 2 * H] *= 0.5
        self._event_base = base
        self._event_table = np.zeros_like(base)
        self._event_constant = np.zeros(3 * H, np.float32)  # [0 | b_in + W_nc c]
        u = np.zeros(2 * H + 1, np.float32)  # [n ; x ; 1]
        u[2 * H] = 1.0
        self._x, self._x1 = u[H : 2 * H], u[H:]  # the state, and [x ; 1]
        g = np.zeros(3 * H + extra, np.float32)
        self._conditioning_out = g[3 * H :]
        # The bytes of every one-hot float32 and float64 vector -> its event index.
        self._one_hot = {
            row.tobytes(): i
            for dtype in (np.float32, np.float64)
            for i, row in enumerate(np.eye(E, dtype=dtype))
        }
        self._gru_event, self._gru_bits, self._gru_refresh = _gru_kernels(
            recurrent, base, self._event_table, self._event_constant, u, g, H, self.state_levels
        )

    def _conditioning_columns(self, t: Mapping[str, np.ndarray]) -> np.ndarray | None:
        """The policy's terms linear in ``x``, as columns ``[x ; 1] @ it`` of the GRU's
        product: the conditioning projection's pre-activation, or with a raw ``x`` FiLM's
        ``[1 + scale | shift]`` or the concatenating encoder's share (None: unconditioned)."""
        config, cond_dim = self.policy["config"], int(self.policy["cond_dim"])
        if cond_dim not in (0, self.hidden_size):
            raise OnboardError(
                f"the policy is conditioned on vectors of size {cond_dim}, but the GRU's "
                f"hidden state has size {self.hidden_size}"
            )
        if not cond_dim:
            return None
        if config["cond_hidden"]:
            _require(t, "actor_net.cond_projection.0.weight", "actor_net.cond_projection.0.bias")
            return _transposed(
                t["actor_net.cond_projection.0.weight"], t["actor_net.cond_projection.0.bias"]
            )
        if config["film"]:
            _require(t, "actor_net.modulation.weight", "actor_net.modulation.bias")
            columns = _transposed(t["actor_net.modulation.weight"], t["actor_net.modulation.bias"])
            columns[-1, : int(config["hidden"])] += 1.0
            return columns
        _require(t, "actor_net.encoder.0.weight")
        w_cond = t["actor_net.encoder.0.weight"][:, -cond_dim:]  # the encoder reads [obs ; x]
        return _transposed(w_cond, np.zeros(len(w_cond), np.float32))

    def _build_policy(self, t: Mapping[str, np.ndarray]) -> None:
        """Phase 1 (after the GRU step) and phase 2 (after receiving) as two kernels.

        One buffer ``[c ; obs ; 1 ; h ; elu(m)]`` feeds three products by its slices: the
        encoder ``[c ; obs ; 1]`` (``c`` the projected conditioning, when there is one),
        the attention's own terms ``[obs ; 1 ; h]`` and the head ``[1 ; h ; elu(m)]``."""
        config = self.policy["config"]
        cond_dim = int(self.policy["cond_dim"])
        film = bool(config["film"] and cond_dim)
        projected = bool(cond_dim and config["cond_hidden"])
        C = int(config["cond_hidden"]) if projected else 0
        F = int(config["hidden"])
        low, high = (int(i) for i in config["position_slice"])

        def weight(name: str) -> np.ndarray:
            _require(t, "actor_net." + name)
            return t["actor_net." + name]

        if film:
            w_obs, b_obs = weight("observation.weight"), weight("observation.bias")
        else:
            w_encoder, b_obs = weight("encoder.0.weight"), weight("encoder.0.bias")
            n_obs = w_encoder.shape[1] - ((C or cond_dim) if cond_dim else 0)
            w_obs, w_cond = w_encoder[:, :n_obs], w_encoder[:, n_obs:]
        n_obs = w_obs.shape[1]
        w_edge = weight("attention.edge.weight")  # (F, 2)
        if w_edge.shape != (F, 2) or not 0 <= low < high <= n_obs:
            raise OnboardError(f"edge weights {w_edge.shape} or position slice do not fit")
        self.obs_dim, self.node_dim = n_obs, F
        buffer = np.zeros(C + n_obs + 1 + 2 * F, np.float32)  # [c ; obs ; 1 ; h ; elu(m)]
        buffer[C + n_obs] = 1.0
        obs1, h = buffer[C : C + n_obs + 1], buffer[C + n_obs + 1 : C + n_obs + 1 + F]
        self._position, self._node_feature = obs1[low:high], h
        # the encoder: [c ; obs ; 1] -> [features | 1 + scale | shift] (FiLM with a
        # projection), [features] (the rest; a raw x's terms come with the GRU product)
        width = 3 * F if film and projected else F
        encoder = np.zeros((C + n_obs + 1, width), np.float32)
        encoder[C : C + n_obs, :F], encoder[C + n_obs, :F] = w_obs.T, b_obs
        if film and projected:
            modulation = _transposed(weight("modulation.weight"), weight("modulation.bias"))
            encoder[:C, F:], encoder[C + n_obs, F:] = modulation[:C], modulation[C]
            encoder[C + n_obs, F : 2 * F] += 1.0
        elif projected:
            encoder[:C] = w_cond.T
        # [obs ; 1 ; h] @ own -> [b | -target | target + message], with the edge bias b =
        # target - W_e p_r: rows 2-4 of the attention buffer, whose rows 0-1 are W_e^T and
        # rows 5.. the neighbours' pre-activations message + W_e p_j + b = [p_j ; 1] @ rows
        # 0-2 + message; every row from 3 on is then a value whose softmax-weighted sum,
        # with weight 1 on row 3, is the attention's output (the weights sum to one).
        w_target = weight("attention.target.weight").T
        own = np.zeros((n_obs + 1 + F, 3 * F), np.float32)
        own[low:high, :F] = -w_edge.T
        own[n_obs + 1 :, :F], own[n_obs + 1 :, F : 2 * F] = w_target, -w_target
        own[n_obs + 1 :, 2 * F :] = w_target + weight("attention.source.weight").T
        own[n_obs, 2 * F :] = weight("attention.source.bias")
        K = self.config.max_neighbours
        attention = np.zeros((K + 5, F), np.float32)
        attention[:2] = w_edge.T
        self._target_self = (attention[3], attention[4])
        head = []
        layers = sorted(
            {int(n.split(".")[2]) for n in t if n.startswith("actor_net.head.") and n[-1] == "t"}
        )
        inputs = buffer[C + n_obs :]  # [1 ; h ; elu(m)]
        for i, index in enumerate(layers):
            w, b = weight(f"head.{index}.weight"), weight(f"head.{index}.bias")
            if i == 0:  # the torch head reads [h ; elu(m)]
                matrix = np.concatenate([b[None, :], w.T], axis=0)
            else:
                matrix = _transposed(w, b)
            last = i == len(layers) - 1
            out = np.zeros(len(b) + (not last), np.float32)
            out[len(b) :] = 1.0  # [layer output ; 1] for the next layer's bias
            head.append((np.ascontiguousarray(matrix), inputs, out[: len(b)], not last))
            inputs = out
        columns = tuple(int(c) for c in config.get("target_columns") or ())
        prepare = finish = None
        if columns and int(config["action_dim"]) == 2:  # TeamGNN's pointer head
            if max(columns) + 2 > n_obs:
                raise OnboardError(f"target columns {columns} exceed the observation")
            slowdown = float(config["target_slowdown"])
            prepare, finish = _pointer_kernels(obs1, columns, slowdown, head[-1][2])
        conditioned = self._conditioning_out if cond_dim else None
        self._update = _update_kernel(
            buffer, C, n_obs, F, encoder, own, attention[2:5].reshape(-1), film, projected,
            conditioned, prepare,
        )  # fmt: skip
        self.action_dim = len(head[-1][2]) - (len(columns) if finish else 0)
        score = weight("attention.score.weight")[0]
        slope = float(config["negative_slope"])
        elu = buffer[C + n_obs + 1 + F :]
        self._act = _act_kernel(attention, score, slope, elu, tuple(head), K, F, finish)


def _gru_kernels(recurrent, base, table, constant, u: np.ndarray, g: np.ndarray, H: int,
                 levels: int = 0):  # fmt: skip
    """The GRU step on ``u = [n ; x ; 1]`` in place (``x`` becomes the new state), from a
    row of ``table = base + constant`` (``step_event(index)``) or any input vector
    (``step_bits(bits)``: ``bits @ base + constant``), and
    ``refresh()`` (the product ``g`` for a new ``x``).

    With ``t = tanh(a / 2)``, ``sigmoid(a) = (1 + t) / 2``: the candidate's ``i_n +
    sigmoid(a_r) h_n`` is ``(i_n + h_n / 2) + t_r (h_n / 2)``, and the new state ``n + z (x -
    n)`` is ``(x + n) / 2 + t_z (x - n) / 2``, whose two halves are one product of ``[n ;
    x]``. With ``levels > 0`` the new state is rounded to ``k / levels`` (half to even, as
    ``torch.round``; exact, ``levels`` being a power of two) before the product."""
    s = np.zeros(3 * H, np.float32)  # [a_r / 2, a_z / 2 | i_n + h_n / 2]
    gates, t_r, t_z, candidate = s[: 2 * H], s[:H], s[H : 2 * H], s[2 * H :]
    recurrence, hidden_half = g[: 3 * H], g[2 * H : 3 * H]
    n, x, x1 = u[:H], u[H : 2 * H], u[H:]
    pair = u[: 2 * H].reshape(2, H)
    mix = np.array([[0.5, 0.5], [-0.5, 0.5]], np.float32)  # [n ; x] -> halves
    halves = np.zeros((2, H), np.float32)
    mean, spread = halves
    rows = list(table)  # views: a row of the table without numpy indexing
    slot = np.zeros(len(rows), np.float32)
    dot, tanh, multiply, add = np.dot, np.tanh, np.multiply, np.add

    def advance() -> None:  # the new state x, from the pre-activations in s
        tanh(gates, gates)  # t_r, t_z
        multiply(t_r, hidden_half, n)
        add(n, candidate, n)
        tanh(n, n)
        dot(mix, pair, halves)  # (x + n) / 2, (x - n) / 2
        multiply(spread, t_z, spread)
        add(mean, spread, x)

    def finish() -> None:
        advance()
        dot(x1, recurrent, g)

    def step_event(index) -> None:  # finish(), inlined: the common case
        add(recurrence, rows[index], s)
        tanh(gates, gates)
        multiply(t_r, hidden_half, n)
        add(n, candidate, n)
        tanh(n, n)
        dot(mix, pair, halves)
        multiply(spread, t_z, spread)
        add(mean, spread, x)
        dot(x1, recurrent, g)

    def step_bits(bits) -> None:  # the table without the constant, which is added once
        slot[:] = bits
        dot(slot, base, s)
        add(s, recurrence, s)
        add(s, constant, s)
        finish()

    def refresh() -> None:
        dot(x1, recurrent, g)

    if levels:  # the quantized state grid: round x, then the product for the next step
        rint, scale, unscale = np.rint, np.float32(levels), np.float32(1.0 / levels)

        def finish() -> None:  # step_bits calls this one (late binding)
            advance()
            multiply(x, scale, x)
            rint(x, x)
            multiply(x, unscale, x)
            dot(x1, recurrent, g)

        def step_event(index) -> None:
            add(recurrence, rows[index], s)
            finish()

    return step_event, step_bits, refresh


def _update_kernel(
    buffer, C, n_obs, F, encoder, own, own_out, film, projected, conditioned, prepare
):
    """Phase 1: ``obs`` -> node feature ``h`` (in ``buffer``), the attention's own rows
    (``own_out``); ``prepare()`` (a pointer head's target directions) after."""
    c, obs_slot = buffer[:C], buffer[C : C + n_obs]
    encoder_in, own_in = buffer[: C + n_obs + 1], buffer[C : C + n_obs + 1 + F]
    h = buffer[C + n_obs + 1 : C + n_obs + 1 + F]
    encoded = np.zeros(encoder.shape[1], np.float32)
    features = encoded[:F]
    if film and projected:
        scale, shift = encoded[F : 2 * F], encoded[2 * F :]
    elif film:
        scale, shift = conditioned[:F], conditioned[F:]
    dot, tanh, multiply, add = np.dot, np.tanh, np.multiply, np.add

    def update(obs) -> None:
        obs_slot[:] = obs
        if projected:
            tanh(conditioned, c)
        dot(encoder_in, encoder, encoded)
        if film:
            multiply(features, scale, h)
            add(h, shift, h)
            tanh(h, h)
        elif conditioned is not None and not projected:
            add(features, conditioned, features)
            tanh(features, h)
        else:
            tanh(features, h)
        dot(own_in, own, own_out)
        if prepare is not None:
            prepare()

    return update


def _act_kernel(attention, score, slope, elu, head, K: int, F: int, finish):
    """Phase 2: GATv2 over this robot and ``k`` neighbours, ELU, head -> the action
    (``finish(head output)`` for a pointer head)."""
    edge = attention[:3]  # [W_e^T ; b]: [p_j ; 1] @ edge = W_e (p_j - p_r) + target
    positions = np.zeros((K, 3), np.float32)  # [p_j ; 1]
    positions[:, 2] = 1.0
    leak = np.zeros((K + 1, F), np.float32)
    weights = np.zeros(K + 2, np.float32)  # [1 ; softmax]: row 3 (-target) has weight 1
    weights[0] = 1.0
    ones = np.ones(K + 1, np.float32)
    views = [
        (positions[:k], positions[:k, :2], attention[5 : k + 5], attention[4 : k + 5],
         attention[3 : k + 5], leak[: k + 1], weights[1 : k + 2], weights[: k + 2], ones[: k + 1])
        for k in range(K + 1)
    ]  # fmt: skip
    m, negative = np.zeros(F, np.float32), np.zeros(F, np.float32)
    score = np.ascontiguousarray(score, np.float32)
    slope = np.array(slope, np.float32)
    safe, zero, total = _SAFE_SCORE, np.array(0.0, np.float32), np.array(1.0, np.float32)
    action = head[-1][2]
    dot, add, multiply, maximum, minimum = np.dot, np.add, np.multiply, np.maximum, np.minimum
    exp, expm1, tanh, divide = np.exp, np.expm1, np.tanh, np.divide

    def act(k: int, messages, positions) -> np.ndarray:
        positions1, positions_k, others, pre, values, leak, scores, weighted, ones = views[k]
        if k:
            positions_k[:] = positions
            dot(positions1, edge, others)  # W_e (p_j - p_r) + target
            add(others, messages, others)
        multiply(pre, slope, leak)
        maximum(pre, leak, out=leak)  # LeakyReLU
        dot(leak, score, scores)
        minimum(scores, safe, out=scores)
        exp(scores, scores)
        dot(scores, ones, total)
        if not 1e-30 < float(total) < 1e25:  # a score was clipped, or all underflowed: shift
            dot(leak, score, scores)
            scores -= scores.max()
            exp(scores, scores)
            dot(scores, ones, total)
        divide(scores, total, scores)
        dot(weighted, values, m)  # sum_j alpha_j (target + value_j) - target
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
