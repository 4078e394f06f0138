"""ONNX export of the distiller GRU and the GATv2 policy for onboard, per-robot inference.

The paper's robots run their own feedback loop onboard (an Nvidia Jetson Orin, Sec. V):
each robot projects its command once, then every control loop (1) steps its own copy of
the GRU on its aggregated event bits, (2) broadcasts its node message, and (3) attends
over its neighbours' messages to produce its velocity command. The graphs written here
are exactly those phases, at batch size ``B`` (1 onboard; the axis is dynamic):

* ``command.onnx``: ``embedding (B, D)`` [+ ``tokens (B, T, D)``, ``token_mask (B, T)``
  bool for the order-aware encoder] -> ``projected (B, C)`` (once per command);
* ``gru_step.onnx``: ``hidden (B, H)``, ``events (B, E)`` multi-hot float, ``projected
  (B, C)`` -> ``hidden_out (B, H)``, ``subtask_logits (B, S)``;
* with a policy, ``robot_update.onnx`` (phase 1, before communication): ``hidden``,
  ``events``, ``projected``, ``obs (B, O)`` -> ``hidden_out``, ``subtask_logits``,
  ``node (B, F)``, ``message (B, F)``, ``position (B, 2)``: the GRU step fused with the
  node encoder, so a robot makes one call before it broadcasts ``(message, position)``;
* ``robot_act.onnx`` (phase 2, after receiving): ``node``, ``message``, ``position``,
  ``neighbour_messages (B, K, F)``, ``neighbour_positions (B, K, 2)``, ``neighbour_mask
  (B, K)`` float (1 = a neighbour, 0 = padding; ``K`` is dynamic) -> ``action_mean (B, A)``.

Why the policy is split at the broadcast and not exported as "own observation plus the
neighbours' observations": a neighbour's node feature depends on *its* GRU state (FiLM
conditioning), which the robot does not have; the message is what it receives. Together
the robots compute exactly :meth:`teamdfa.policies.gnn.TeamPolicy.actor` (checked at every
export on a random team, and in the tests).

Beside the graphs, ``robot_weights.safetensors`` holds the same weights as float32 numpy
tensors for :class:`teamdfa.policies.onboard.OnboardRobot`, a fused numpy step with no
onnxruntime call overhead (the fastest onboard path on one CPU core,
``bench/inference.py``), checked against torch like the graphs.

A JSON manifest (``manifest.json``) beside the graphs gives an onboard runtime everything
it needs: every graph's input/output names, shapes and dtypes, the event alphabet, the
sub-task names, ``x_init`` and the step-0 convention, the policy's observation layout, the
sha256 of every file and of the exported weights, and the measured onnxruntime-vs-torch
error. :class:`OnnxRobot` is such a runtime, in numpy + onnxruntime only (no torch).

Exporter: PyTorch 2.13's default (``dynamo=True``) exporter needs ``onnxscript``, which is
not a dependency, so the TorchScript exporter (``torch.onnx.export(..., dynamo=False)``)
is used (:attr:`ExportConfig.exporter`); its deprecation warning is silenced here.

Examples:
    >>> import tempfile, torch
    >>> from teamdfa.extract.model import Distiller, DistillerConfig
    >>> cfg = DistillerConfig(events=("a", "No event"), subtasks=("s0", "s1"), embed_dim=4,
    ...                       hidden=8, command_hidden=(6,), command_dim=3)
    >>> _ = torch.manual_seed(0)
    >>> result = export_onnx(Distiller(cfg), None, tempfile.mkdtemp())
    >>> sorted(result.files), max(result.max_abs_diff.values()) <= 1e-5
    (['command.onnx', 'gru_step.onnx', 'manifest.json', 'robot_weights.safetensors'], True)
    >>> robot = OnnxRobot(result.directory)
    >>> robot.reset(robot.project([0.1, 0.2, 0.3, 0.4]))
    >>> x = robot.step([1.0, 0.0])  # event "a"
    >>> x.shape, robot.subtask in ("s0", "s1")
    ((8,), True)
    >>> from teamdfa.policies.onboard import OnboardRobot
    >>> fast = OnboardRobot.from_export(result.directory)  # numpy only
    >>> fast.reset(robot.projected)
    >>> bool(abs(fast.step([1.0, 0.0]) - x).max() <= 1e-5)
    True
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from teamdfa.extract.cache import atomic_write_bytes

__all__ = [
    "MANIFEST_FILE",
    "MANIFEST_SCHEMA",
    "ExportConfig",
    "ExportError",
    "ExportResult",
    "OnnxRobot",
    "export_onnx",
    "robot_modules",
    "tensor_digest",
]

MANIFEST_SCHEMA = "teamdfa.onnx/1"
MANIFEST_FILE = "manifest.json"
NO_EVENT = "No event"
ONNX_HINT = "ONNX export needs onnx and onnxruntime: pip install 'teamdfa[onnx]'"


class ExportError(ValueError):
    """An export that cannot be done or did not check out; the message names the problem."""


@dataclass(frozen=True)
class ExportConfig:
    """Settings of :func:`export_onnx`."""

    opset: int = 17
    """ONNX opset version (>= 17)."""
    exporter: str = "torchscript"
    """``"torchscript"`` (``torch.onnx.export(dynamo=False)``, works offline with the base
    dependencies) or ``"dynamo"`` (needs ``onnxscript``)."""
    check: bool = True
    """Run every graph in onnxruntime on random inputs and compare with torch."""
    tolerance: float = 1e-5
    """Largest allowed max-abs difference between onnxruntime and torch (float32)."""
    check_batch: int = 8
    """Batch size of the random check inputs (a different size than the export's 1, so the
    dynamic batch axis is exercised)."""
    check_neighbours: int = 5
    """Neighbour slots ``K`` of the random check inputs of ``robot_act``."""
    check_token_length: int = 7
    """Token count of the random check inputs of the ``"tokens"`` command encoder."""
    seed: int = 0
    """Seed of the random check inputs."""

    def __post_init__(self) -> None:
        if not isinstance(self.opset, int) or self.opset < 17:
            raise ExportError(f"ExportConfig.opset must be an int >= 17, got {self.opset!r}")
        if self.exporter not in ("torchscript", "dynamo"):
            raise ExportError(
                f"ExportConfig.exporter must be 'torchscript' or 'dynamo', got {self.exporter!r}"
            )
        if not self.tolerance > 0:
            raise ExportError(f"ExportConfig.tolerance must be > 0, got {self.tolerance!r}")
        for name in ("check_batch", "check_neighbours", "check_token_length"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ExportError(f"ExportConfig.{name} must be a positive int")


@dataclass
class ExportResult:
    """What :func:`export_onnx` wrote."""

    directory: Path
    """The output folder."""
    files: dict[str, str]
    """File name -> sha256 of every file written (graphs and the manifest)."""
    max_abs_diff: dict[str, float] = field(default_factory=dict)
    """Graph name -> max abs difference onnxruntime vs torch on the random check inputs,
    and ``"onboard"`` -> the numpy runtime vs torch on a random team (empty when the check
    was off)."""
    decomposition_diff: float | None = None
    """Max abs difference between the per-robot policy graphs (in torch) and
    ``TeamPolicy.actor`` on a random team (None without a policy)."""
    manifest: dict[str, Any] = field(default_factory=dict)
    """The manifest as written."""

    @property
    def manifest_path(self) -> Path:
        """Path of ``manifest.json``."""
        return self.directory / MANIFEST_FILE


def export_onnx(
    model,
    policy,
    directory: str | os.PathLike,
    config: ExportConfig | None = None,
    *,
    source: Mapping[str, str] | None = None,
) -> ExportResult:
    """Write the GRU (and the per-robot policy, if given) as ONNX graphs plus a manifest.

    Args:
        model: the :class:`teamdfa.extract.model.Distiller` (any dtype; exported in float32).
        policy: a :class:`teamdfa.policies.gnn.TeamPolicy` trained with this GRU, or None
            (GRU only). Its conditioning must be the GRU state (``cond_dim == hidden``) or
            absent (``cond_dim == 0``, the unconditioned baselines).
        directory: output folder (created; existing files of the same names replaced). Nothing
            is written unless every check passes; the manifest is written last.
        config: the :class:`ExportConfig`.
        source: where the weights came from (e.g. ``{"model": path}``), recorded as is.

    Returns:
        An :class:`ExportResult`.

    Raises:
        ExportError: a policy whose conditioning does not fit the GRU, an exporter that is
            not installed, a graph that fails ``onnx.checker`` or differs from torch by
            more than the tolerance, or per-robot graphs that do not reproduce the team
            policy.
    """
    import torch

    config = config or ExportConfig()
    onnx, ort = _import_onnx()
    directory = Path(directory)
    model = _frozen_float32(model)
    if policy is not None:
        policy = _frozen_float32(policy)
        cond_dim = int(policy.cond_dim)
        if cond_dim not in (0, model.config.hidden):
            raise ExportError(
                f"the policy is conditioned on vectors of size {cond_dim}, but the GRU's hidden "
                f"state has size {model.config.hidden}: not the GRU it was trained with"
            )
    modules = robot_modules(model, policy)
    specs = _graph_specs(model, policy, config)
    files: dict[str, str] = {}
    blobs: dict[str, bytes] = {}  # written only once every check has passed
    diffs: dict[str, float] = {}
    graphs: dict[str, Any] = {}
    rng = np.random.default_rng(config.seed)
    for name, spec in specs.items():
        path = directory / f"{name}.onnx"
        blob = _export_one(torch, modules[name], spec, config)
        try:
            onnx.checker.check_model(onnx.load_from_string(blob), full_check=True)
        except Exception as error:  # onnx raises its own ValidationError types
            raise ExportError(f"{name}.onnx fails onnx.checker: {error}") from error
        blobs[path.name] = blob
        files[path.name] = hashlib.sha256(blob).hexdigest()
        if config.check:
            diffs[name] = _compare(torch, ort, modules[name], blob, spec, config, rng)
            if not diffs[name] <= config.tolerance:
                raise ExportError(
                    f"{name}.onnx differs from torch by {diffs[name]:.3g} on random inputs "
                    f"(tolerance {config.tolerance:g})"
                )
        graphs[name] = {
            "file": path.name,
            "sha256": files[path.name],
            "inputs": [_io_entry(n, s) for n, s in spec["inputs"].items()],
            "outputs": [_io_entry(n, s) for n, s in spec["outputs"].items()],
        }
    decomposition = None
    if policy is not None:
        decomposition = _decomposition_diff(torch, model, policy, modules)
        if not decomposition <= config.tolerance:
            raise ExportError(
                f"the per-robot policy graphs differ from TeamPolicy.actor by {decomposition:.3g} "
                "on a random team: teamdfa.policies.gnn changed shape; update robot_modules"
            )
    # The same weights for the numpy runtime (teamdfa.policies.onboard), checked alike.
    from safetensors.numpy import save as save_numpy

    from .onboard import WEIGHTS_FILE, onboard_tensors

    tensors = onboard_tensors(model, policy)
    blobs[WEIGHTS_FILE] = save_numpy(tensors)
    files[WEIGHTS_FILE] = hashlib.sha256(blobs[WEIGHTS_FILE]).hexdigest()
    if config.check and NO_EVENT in model.config.events:
        diffs["onboard"] = _onboard_diff(torch, model, policy, modules, tensors, config.seed)
        if not diffs["onboard"] <= config.tolerance:
            raise ExportError(
                f"the numpy onboard runtime differs from torch by {diffs['onboard']:.3g} on a "
                f"random team (tolerance {config.tolerance:g})"
            )
    weights = {"file": WEIGHTS_FILE, "sha256": files[WEIGHTS_FILE], "tensors": sorted(tensors)}
    manifest = _manifest(model, policy, config, graphs, diffs, decomposition, source, weights)
    text = json.dumps(manifest, indent=2).encode()
    directory.mkdir(parents=True, exist_ok=True)
    for file_name, blob in blobs.items():
        atomic_write_bytes(directory / file_name, blob)
    atomic_write_bytes(directory / MANIFEST_FILE, text)  # last: it names the graphs above
    files[MANIFEST_FILE] = hashlib.sha256(text).hexdigest()
    return ExportResult(directory, files, diffs, decomposition, manifest)


def robot_modules(model, policy=None) -> dict:
    """The per-robot torch modules that are exported, by graph name.

    ``command``, ``gru_step`` always; ``robot_update`` and ``robot_act`` with a policy.
    Shapes are those of the module docstring. They share the given modules' parameters.
    """
    classes = _torch_modules()
    modules = {"command": classes["command"](model), "gru_step": classes["gru_step"](model)}
    if policy is not None:
        modules["robot_update"] = classes["robot_update"](model, policy)
        modules["robot_act"] = classes["robot_act"](policy)
    for module in modules.values():
        module.eval()
    return modules


def tensor_digest(tensors: Mapping[str, Any]) -> str:
    """sha256 over ``name, dtype, shape, bytes`` of float32 tensors, in name order.

    Independent of the file format and of the dtype the weights were saved in, so a float64
    checkpoint and its float32 export digest alike.
    """
    digest = hashlib.sha256()
    for name in sorted(tensors):
        array = np.ascontiguousarray(_numpy(tensors[name]), dtype=np.float32)
        digest.update(f"{name}|float32|{list(array.shape)}|".encode())
        digest.update(array.tobytes())
    return digest.hexdigest()


# -------------------------------------------------------------------- onboard runtime
class OnnxRobot:
    """One robot's onboard loop on exported graphs: numpy + onnxruntime only, no torch.

    Args:
        directory: a folder written by :func:`export_onnx`.
        threads: onnxruntime intra-op threads (1: one core per robot).
        max_neighbours: neighbour slots ``K`` of ``robot_act``; fewer neighbours are padded
            and masked out.
        split_events: several event bits set in one loop step the GRU once per event in
            alphabet order, as the simulated team does
            (:class:`teamdfa.policies.rollout.TeamReasoner`; the distiller is trained on
            one-hot inputs); False feeds the multi-hot vector to one ``gru_step``.

    Use: :meth:`project` the command once, :meth:`reset`, then every control loop
    :meth:`step` (GRU, plus the node message when there is a policy), broadcast
    :attr:`message` and :attr:`position`, and :meth:`act` on what the neighbours sent.

    Every buffer is allocated once and bound to the sessions (onnxruntime I/O binding):
    a step copies its inputs into place and the graphs read and write numpy memory
    directly, with ``robot_update``'s outputs feeding ``robot_act`` without a copy (half
    the per-step overhead of ``session.run`` with dicts, see ``bench/inference.py``).
    """

    def __init__(
        self,
        directory: str | os.PathLike,
        *,
        threads: int = 1,
        max_neighbours: int = 16,
        split_events: bool = True,
    ) -> None:
        _, ort = _import_onnx()
        directory = Path(directory)
        path = directory / MANIFEST_FILE
        if not path.is_file():
            raise ExportError(f"{path}: missing export manifest")
        manifest = json.loads(path.read_text())
        if manifest.get("schema") != MANIFEST_SCHEMA:
            raise ExportError(
                f"{path}: schema {manifest.get('schema')!r}, expected {MANIFEST_SCHEMA!r}"
            )
        if not isinstance(max_neighbours, int) or max_neighbours < 0:
            raise ExportError(f"max_neighbours must be an int >= 0, got {max_neighbours!r}")
        self.manifest = manifest
        gru = manifest["gru"]
        self.events: tuple[str, ...] = tuple(gru["events"])
        self.subtasks: tuple[str, ...] = tuple(gru["subtasks"])
        self.sessions = {}
        for name, graph in manifest["graphs"].items():
            blob = (directory / graph["file"]).read_bytes()
            if hashlib.sha256(blob).hexdigest() != graph["sha256"]:
                raise ExportError(f"{directory / graph['file']}: sha256 differs from the manifest")
            self.sessions[name] = ort.InferenceSession(
                blob, session_options(ort, threads), providers=["CPUExecutionProvider"]
            )
        self.has_policy = "robot_act" in self.sessions
        self.max_neighbours = max_neighbours
        self.split_events = bool(split_events)
        self._no_event_index = self.events.index(NO_EVENT) if NO_EVENT in self.events else -1
        self.initial_state = np.asarray(gru["initial_state"], np.float32)
        if NO_EVENT not in self.events:
            raise ExportError(f"{path}: the GRU alphabet has no {NO_EVENT!r} (its step 0 input)")
        self.no_event = np.zeros(len(self.events), np.float32)
        self.no_event[self.events.index(NO_EVENT)] = 1.0
        self.projected: np.ndarray | None = None
        self._buffers = {
            "hidden": np.zeros((1, gru["hidden"]), np.float32),
            "events": np.zeros((1, len(self.events)), np.float32),
            "projected": np.zeros((1, gru["command_dim"]), np.float32),
            "hidden_out": np.zeros((1, gru["hidden"]), np.float32),
            "subtask_logits": np.zeros((1, len(self.subtasks)), np.float32),
        }
        self._bindings = {"gru_step": self._bind("gru_step")}
        if self.has_policy:
            policy = manifest["policy"]
            F, K = policy["node_dim"], max_neighbours
            self._buffers.update(
                obs=np.zeros((1, policy["obs_dim"]), np.float32),
                node=np.zeros((1, F), np.float32),
                message=np.zeros((1, F), np.float32),
                position=np.zeros((1, 2), np.float32),
                neighbour_messages=np.zeros((1, K, F), np.float32),
                neighbour_positions=np.zeros((1, K, 2), np.float32),
                neighbour_mask=np.zeros((1, K), np.float32),
                action_mean=np.zeros((1, policy["action_dim"]), np.float32),
            )
            self._bindings["robot_update"] = self._bind("robot_update")
            self._bindings["robot_act"] = self._bind("robot_act")
        self._stepped = False
        # Views into the bound buffers, so a step does no dictionary lookups or indexing.
        buffers = self._buffers
        self._events, self._hidden = buffers["events"][0], buffers["hidden"][0]
        self._hidden_out = buffers["hidden_out"][0]
        self._session_of = {name: self.sessions[name] for name in self._bindings}
        if self.has_policy:
            self._obs, self._action = buffers["obs"][0], buffers["action_mean"][0]
            self._messages = buffers["neighbour_messages"][0]
            self._positions = buffers["neighbour_positions"][0]
            self._mask = buffers["neighbour_mask"][0]

    def project(self, embedding, tokens=None, token_mask=None) -> np.ndarray:
        """``embedding (D,)`` [+ ``tokens (T, D)``, ``token_mask (T,)``] -> ``(C,)``."""
        feeds = {"embedding": np.asarray(embedding, np.float32).reshape(1, -1)}
        if tokens is not None:
            feeds["tokens"] = np.asarray(tokens, np.float32)[None]
            feeds["token_mask"] = np.asarray(token_mask, bool)[None]
        return self.sessions["command"].run(None, feeds)[0][0]

    def reset(self, projected: np.ndarray) -> None:
        """Start at ``x_init`` and take step 0 on ``"No event"`` (the initial sub-task)."""
        buffers = self._buffers
        buffers["projected"][0] = np.asarray(projected, np.float32).reshape(-1)
        self.projected = buffers["projected"][0]
        buffers["hidden"][0] = self.initial_state
        buffers["events"][0] = self.no_event
        self._run("gru_step")
        self._stepped = False

    def step(self, events: np.ndarray, obs: np.ndarray | None = None) -> np.ndarray:
        """Step the GRU on ``events (E,)`` (multi-hot over :attr:`events`: once per event
        with ``split_events``), and with a policy and ``obs (O,)`` compute this loop's node
        and message; returns ``x_r (H,)``."""
        if self.projected is None:
            raise ExportError("call reset(projected) before step")
        if self.split_events and np.count_nonzero(events) > 1:
            from .onboard import _one_hot_steps

            *first, events = _one_hot_steps(events, self._no_event_index)
            for one_hot in first:
                self._events[:] = one_hot
                self._run("gru_step")
        self._events[:] = events
        if self.has_policy and obs is not None:
            self._obs[:] = obs
            self._run("robot_update")
            self._stepped = True
        else:
            self._run("gru_step")
        return self._hidden.copy()

    def act(self, messages: np.ndarray, positions: np.ndarray, mask=None) -> np.ndarray:
        """The velocity command (policy mean) from the neighbours' ``messages (k, F)`` and
        ``positions (k, 2)`` (``mask (k,)``: 1 for a real neighbour, 0 to ignore a row)."""
        if not self.has_policy:
            raise ExportError("this export has no policy (export with --policy)")
        if not self._stepped:
            raise ExportError("call step(events, obs) before act")
        k = len(messages)
        if k > self.max_neighbours:
            raise ExportError(f"{k} neighbours, but max_neighbours is {self.max_neighbours}")
        self._messages[:k] = messages
        self._positions[:k] = positions
        self._mask[:k] = 1.0 if mask is None else mask
        self._mask[k:] = 0.0
        self._session_of["robot_act"].run_with_iobinding(self._bindings["robot_act"])
        return self._action.copy()

    @property
    def message(self) -> np.ndarray:
        """``(F,)`` this loop's message to broadcast (after :meth:`step` with ``obs``)."""
        return self._buffers["message"][0].copy()

    @property
    def position(self) -> np.ndarray:
        """``(2,)`` this robot's position, broadcast with the message."""
        return self._buffers["position"][0].copy()

    @property
    def hidden(self) -> np.ndarray:
        """``(H,)`` the GRU copy's current state ``x_r``."""
        return self._buffers["hidden"][0].copy()

    @property
    def subtask(self) -> str:
        """The decoded sub-task of the current state."""
        return self.subtasks[int(self._buffers["subtask_logits"][0].argmax())]

    def _bind(self, name: str):
        session = self.sessions[name]
        binding = session.io_binding()
        for node in session.get_inputs():
            binding.bind_cpu_input(node.name, self._buffers[node.name])
        for node in session.get_outputs():
            buffer = self._buffers[node.name]
            binding.bind_output(
                node.name, "cpu", 0, np.float32, list(buffer.shape), buffer.ctypes.data
            )
        return binding

    def _run(self, name: str) -> None:
        self._session_of[name].run_with_iobinding(self._bindings[name])
        self._hidden[:] = self._hidden_out  # the recurrence


def session_options(ort, threads: int = 1):
    """onnxruntime options for one robot: ``threads`` intra-op threads, one inter-op
    thread, sequential execution, every graph optimization on."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return options


# ------------------------------------------------------------------ torch modules
def _torch_modules():
    """The per-robot module classes, defined on first use (torch is imported lazily)."""
    global _CLASSES
    if _CLASSES is not None:
        return _CLASSES
    import torch
    from teamdfa.extract.model import round_to_grid
    from torch import nn

    class CommandProjection(nn.Module):
        """``embedding (B, D)`` [+ ``tokens (B, T, D)``, ``token_mask (B, T)`` bool] ->
        ``projected (B, C)``."""

        def __init__(self, model) -> None:
            super().__init__()
            self.model = model

        def forward(self, embedding, tokens=None, token_mask=None):
            return self.model.encode_command(embedding, tokens, token_mask)

    class GRUStep(nn.Module):
        """``hidden (B, H)``, ``events (B, E)``, ``projected (B, C)`` -> ``(hidden_out,
        subtask_logits)`` (PyTorch's GRU cell on ``[events ; projected]``, then the decoder)."""

        def __init__(self, model) -> None:
            super().__init__()
            gru = model.gru
            self.cell = nn.GRUCell(gru.input_size, gru.hidden_size)
            self.cell.weight_ih, self.cell.weight_hh = gru.weight_ih_l0, gru.weight_hh_l0
            self.cell.bias_ih, self.cell.bias_hh = gru.bias_ih_l0, gru.bias_hh_l0
            self.decoder = model.decoder
            self.levels = model.config.state_levels

        def forward(self, hidden, events, projected):
            new = self.cell(torch.cat([events, projected], dim=-1), hidden)
            new = round_to_grid(new, self.levels)  # DistillerConfig.state_levels
            return new, self.decoder(new)

    class RobotUpdate(nn.Module):
        """Phase 1: GRU step + node encoder. ``hidden, events, projected, obs (B, O)`` ->
        ``(hidden_out, subtask_logits, node (B, F), message (B, F), position (B, 2))``."""

        def __init__(self, model, policy) -> None:
            super().__init__()
            self.gru_step = GRUStep(model)
            net = policy.actor_net
            self.net = net
            self.conditioned = bool(policy.cond_dim)
            self.low, self.high = net.config.position_slice

        def forward(self, hidden, events, projected, obs):
            new, logits = self.gru_step(hidden, events, projected)
            net = self.net
            if net.film:
                scale, shift = net.modulation(net.cond_projection(new)).chunk(2, dim=-1)
                node = torch.tanh(net.observation(obs) * (1.0 + scale) + shift)
            elif self.conditioned:
                node = net.encoder(torch.cat([obs, net.cond_projection(new)], dim=-1))
            else:
                node = net.encoder(obs)
            message = net.attention.source(node)
            return new, logits, node, message, obs[:, self.low : self.high]

    class RobotAct(nn.Module):
        """Phase 2: GATv2 over the robot and its neighbours, then the head.
        ``node, message (B, F)``, ``position (B, 2)``, ``neighbour_messages (B, K, F)``,
        ``neighbour_positions (B, K, 2)``, ``neighbour_mask (B, K)`` [+ ``obs (B, O)`` for
        a pointer head, ``GNNConfig.target_columns``] -> ``(B, A)``."""

        def __init__(self, policy) -> None:
            super().__init__()
            net = policy.actor_net
            self.attention = net.attention
            self.head = net.head
            self.pointer = _has_pointer(policy)
            if self.pointer:
                self.register_buffer("target_index", net.target_index.clone(), persistent=False)
                self.slowdown = float(net.config.target_slowdown)

        def forward(
            self,
            node,
            message,
            position,
            neighbour_messages,
            neighbour_positions,
            neighbour_mask,
            obs=None,
        ):
            attention = self.attention
            slope = attention.negative_slope
            relative = neighbour_positions - position.unsqueeze(1)  # p_j - p_r
            others = neighbour_messages + attention.edge(relative)  # (B, K, F)
            target = attention.target(node)
            own_score = attention.score(nn.functional.leaky_relu(message + target, slope))
            scores = attention.score(
                nn.functional.leaky_relu(others + target.unsqueeze(1), slope)
            ).squeeze(-1)  # (B, K)
            # Padding slots get -1e9: exp underflows to exactly 0, as -inf would in the team
            # layer's masked fill (which exports as five ops to this one).
            scores = scores + (neighbour_mask - 1.0) * 1e9
            alpha = torch.softmax(torch.cat([own_score, scores], dim=1), dim=-1)  # self first
            messages = torch.cat([message.unsqueeze(1), others], dim=1)
            aggregated = torch.matmul(alpha.unsqueeze(1), messages).squeeze(1)
            out = self.head(torch.cat([node, nn.functional.elu(aggregated)], dim=-1))
            if not self.pointer:
                return out
            from .gnn import point

            return point(out, obs, self.target_index, self.slowdown)

    _CLASSES = {
        "command": CommandProjection,
        "gru_step": GRUStep,
        "robot_update": RobotUpdate,
        "robot_act": RobotAct,
    }
    return _CLASSES


_CLASSES: dict | None = None


# ---------------------------------------------------------------- graph specs
def _graph_specs(model, policy, config: ExportConfig) -> dict[str, dict]:
    """Per graph: ordered inputs / outputs ``name -> (shape with axis names, dtype)``."""
    cfg = model.config
    H, E, C, D, S = cfg.hidden, cfg.n_events, cfg.command_dim, cfg.embed_dim, cfg.n_subtasks
    f32 = "float32"
    command_inputs = {"embedding": (["batch", D], f32)}
    if cfg.reads_tokens:
        command_inputs["tokens"] = (["batch", "tokens", D], f32)
        command_inputs["token_mask"] = (["batch", "tokens"], "bool")
    step_inputs = {
        "hidden": (["batch", H], f32),
        "events": (["batch", E], f32),
        "projected": (["batch", C], f32),
    }
    step_outputs = {"hidden_out": (["batch", H], f32), "subtask_logits": (["batch", S], f32)}
    specs = {
        "command": {"inputs": command_inputs, "outputs": {"projected": (["batch", C], f32)}},
        "gru_step": {"inputs": step_inputs, "outputs": step_outputs},
    }
    if policy is not None:
        F, A, obs_dim = policy.config.hidden, policy.config.action_dim, policy.obs_dim
        specs["robot_update"] = {
            "inputs": {**step_inputs, "obs": (["batch", obs_dim], f32)},
            "outputs": {
                **step_outputs,
                "node": (["batch", F], f32),
                "message": (["batch", F], f32),
                "position": (["batch", 2], f32),
            },
        }
        specs["robot_act"] = {
            "inputs": {
                "node": (["batch", F], f32),
                "message": (["batch", F], f32),
                "position": (["batch", 2], f32),
                "neighbour_messages": (["batch", "neighbours", F], f32),
                "neighbour_positions": (["batch", "neighbours", 2], f32),
                "neighbour_mask": (["batch", "neighbours"], f32),
            },
            "outputs": {"action_mean": (["batch", A], f32)},
        }
        if _has_pointer(policy):  # the pointer head reads the targets' relative positions
            specs["robot_act"]["inputs"]["obs"] = (["batch", obs_dim], f32)
    return specs


def _has_pointer(policy) -> bool:
    """Whether the actor ends in :func:`teamdfa.policies.gnn.point` (a pointer head)."""
    return bool(getattr(policy.actor_net, "pointer", False))


def _example_inputs(torch, spec: dict, batch: int, sizes: Mapping[str, int], rng) -> tuple:
    """Random inputs of a graph: hidden states in (-1, 1), multi-hot events, normal vectors,
    random masks (every row of a token mask keeps its first token)."""
    tensors = []
    for name, (shape, dtype) in spec["inputs"].items():
        dims = [batch if d == "batch" else sizes.get(d, d) for d in shape]
        if dtype == "bool":
            value = rng.random(dims) < 0.7
            value[..., 0] = True
            tensors.append(torch.as_tensor(value))
            continue
        if name in ("hidden",):
            value = rng.uniform(-1, 1, dims)
        elif name == "events":
            value = (rng.random(dims) < 0.2).astype(np.float64)
        elif name == "neighbour_mask":
            value = (rng.random(dims) < 0.7).astype(np.float64)
        else:
            value = rng.normal(size=dims)
            if name in ("embedding", "tokens"):  # sentence and token embeddings: unit norm
                value /= np.linalg.norm(value, axis=-1, keepdims=True)
        tensors.append(torch.as_tensor(value, dtype=torch.float32))
    return tuple(tensors)


def _export_one(torch, module, spec: dict, config: ExportConfig) -> bytes:
    import io

    sizes = {"neighbours": 3, "tokens": 4}
    args = _example_inputs(torch, spec, 1, sizes, np.random.default_rng(config.seed))
    dynamic = {
        name: {i: axis for i, axis in enumerate(shape) if isinstance(axis, str)}
        for name, (shape, _) in {**spec["inputs"], **spec["outputs"]}.items()
    }
    buffer = io.BytesIO()
    with warnings.catch_warnings():
        # The TorchScript exporter is deprecated in favour of dynamo (which needs onnxscript).
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.simplefilter("ignore", UserWarning)
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        try:
            torch.onnx.export(
                module,
                args,
                buffer,
                dynamo=config.exporter == "dynamo",
                opset_version=config.opset,
                input_names=list(spec["inputs"]),
                output_names=list(spec["outputs"]),
                dynamic_axes=dynamic,
                do_constant_folding=True,
            )
        except ModuleNotFoundError as error:
            raise ExportError(
                f"the {config.exporter} ONNX exporter needs {error.name}: pip install "
                f"{error.name}, or use exporter='torchscript'"
            ) from error
    return buffer.getvalue()


def _compare(torch, ort, module, blob: bytes, spec: dict, config: ExportConfig, rng) -> float:
    """Max abs difference of onnxruntime vs torch (float32) over two random batches."""
    session = ort.InferenceSession(blob, session_options(ort), providers=["CPUExecutionProvider"])
    worst = 0.0
    for batch, sizes in (
        (
            config.check_batch,
            {"neighbours": config.check_neighbours, "tokens": config.check_token_length},
        ),
        (1, {"neighbours": 1, "tokens": 1}),
    ):
        inputs = _example_inputs(torch, spec, batch, sizes, rng)
        with torch.no_grad():
            expected = module(*inputs)
        expected = expected if isinstance(expected, tuple) else (expected,)
        feeds = {name: t.numpy() for name, t in zip(spec["inputs"], inputs, strict=True)}
        got = session.run(list(spec["outputs"]), feeds)
        for want, have in zip(expected, got, strict=True):
            if tuple(want.shape) != have.shape:
                raise ExportError(
                    f"onnxruntime output shape {have.shape}, torch {tuple(want.shape)}"
                )
            worst = max(worst, float(np.max(np.abs(want.numpy() - have), initial=0.0)))
    return worst


def _decomposition_diff(torch, model, policy, modules, n_robots: int = 6, seed: int = 1) -> float:
    """Max abs difference: robots running ``robot_update`` + ``robot_act`` vs the team actor,
    on a random team with a random (asymmetric) communication graph."""
    generator = torch.Generator().manual_seed(seed)
    H, E, C = model.config.hidden, model.config.n_events, model.config.command_dim
    N, obs_dim = n_robots, policy.obs_dim
    hidden = torch.rand(N, H, generator=generator) * 2 - 1
    events = (torch.rand(N, E, generator=generator) < 0.2).float()
    projected = torch.randn(N, C, generator=generator)
    obs = torch.randn(N, obs_dim, generator=generator)
    adjacency = torch.rand(N, N, generator=generator) < 0.5
    adjacency[0] = False  # an isolated robot (attends to itself only)
    with torch.no_grad():
        new, _, node, message, position = modules["robot_update"](hidden, events, projected, obs)
        cond = new if policy.cond_dim else None
        expected = policy.actor(obs[None], None if cond is None else cond[None], adjacency[None])
        expected = expected[0][0]
        got = []
        for r in range(N):
            near = torch.nonzero(adjacency[r] & (torch.arange(N) != r)).flatten()
            pad = N - 1 - len(near)  # padded to the largest neighbourhood, masked out
            msgs = torch.cat(
                [message[near], torch.randn(pad, message.shape[1], generator=generator)]
            )
            pos = torch.cat([position[near], torch.randn(pad, 2, generator=generator)])
            mask = torch.cat([torch.ones(len(near)), torch.zeros(pad)])
            own = (obs[r : r + 1],) if _has_pointer(policy) else ()
            got.append(
                modules["robot_act"](
                    node[r : r + 1],
                    message[r : r + 1],
                    position[r : r + 1],
                    msgs[None],
                    pos[None],
                    mask[None],
                    *own,
                )[0]
            )
    return float((torch.stack(got) - expected).abs().max())


def _onboard_diff(torch, model, policy, modules, tensors, seed: int, n_robots: int = 6) -> float:
    """Max abs difference: robots running :class:`teamdfa.policies.onboard.OnboardRobot`
    vs the torch GRU step (hidden state and sub-task logits, from step 0 on) and
    ``TeamPolicy.actor`` (actions), over three loops of a random team with random
    (asymmetric) communication graphs and multi-hot events fed as one GRU step."""
    from .onboard import OnboardConfig, OnboardRobot

    cfg = model.config
    rng = np.random.default_rng(seed + 2)
    N, E = n_robots, cfg.n_events
    description = None
    if policy is not None:
        description = {
            "cond_dim": int(policy.cond_dim),
            "config": dataclasses.asdict(policy.config),
        }
    options = OnboardConfig(max_neighbours=N, split_events=False)
    robots = [
        OnboardRobot(tensors, cfg.events, cfg.subtasks, description, options) for _ in range(N)
    ]
    projected = rng.normal(size=(N, cfg.command_dim)).astype(np.float32)
    for robot, command in zip(robots, projected, strict=True):
        robot.reset(command)
    step = modules["gru_step"]
    no_event = np.zeros((N, E), np.float32)
    no_event[:, cfg.events.index(NO_EVENT)] = 1.0
    command = torch.as_tensor(projected)
    with torch.no_grad():
        start = model.initial_state.detach().float().expand(N, -1)
        state, _ = step(start, torch.as_tensor(no_event), command)
    worst = float(np.abs(np.stack([r.hidden for r in robots]) - state.numpy()).max())
    for _ in range(3):
        events = (rng.random((N, E)) < 0.3).astype(np.float32)
        obs = rng.normal(size=(N, policy.obs_dim)).astype(np.float32) if policy else None
        for r, robot in enumerate(robots):
            robot.step(events[r], None if obs is None else obs[r])
        with torch.no_grad():
            state, logits = step(state, torch.as_tensor(events), command)
        got = np.stack([r.hidden for r in robots]), np.stack([r.subtask_logits for r in robots])
        for have, want in zip(got, (state, logits), strict=True):
            worst = max(worst, float(np.abs(have - want.numpy()).max()))
        if policy is None:
            continue
        adjacency = rng.random((N, N)) < 0.5
        actions = []
        for r, robot in enumerate(robots):
            near = [j for j in range(N) if adjacency[r, j] and j != r]
            messages = np.array([robots[j].message for j in near], np.float32)
            positions = np.array([robots[j].position for j in near], np.float32)
            messages = messages.reshape(len(near), policy.config.hidden)
            actions.append(robot.act(messages, positions.reshape(len(near), 2)))
        cond = state[None] if policy.cond_dim else None
        with torch.no_grad():
            want = policy.actor(torch.as_tensor(obs)[None], cond, torch.as_tensor(adjacency)[None])
        worst = max(worst, float(np.abs(np.stack(actions) - want[0][0].numpy()).max()))
    return worst


def _manifest(model, policy, config, graphs, diffs, decomposition, source, weights) -> dict:
    import torch

    cfg = model.config
    gru_tensors = {k: v for k, v in model.state_dict().items()}
    manifest: dict[str, Any] = {
        "schema": MANIFEST_SCHEMA,
        "exporter": f"torch {torch.__version__} torch.onnx.export(dynamo="
        f"{config.exporter == 'dynamo'}) ({config.exporter})",
        "opset": config.opset,
        "dtype": "float32",
        "gru": {
            "events": list(cfg.events),
            "subtasks": list(cfg.subtasks),
            "hidden": cfg.hidden,
            "embed_dim": cfg.embed_dim,
            "command_dim": cfg.command_dim,
            "command_encoder": cfg.command_encoder,
            "state_levels": cfg.state_levels,
            "no_event_index": cfg.events.index(NO_EVENT) if NO_EVENT in cfg.events else None,
            "initial_state": [float(x) for x in model.initial_state.detach().numpy()],
            "step_zero": "hidden = initial_state, then one gru_step on the one-hot of 'No event'",
            "weights_sha256": tensor_digest(gru_tensors),
            "config": dataclasses.asdict(cfg),
        },
        "graphs": graphs,
        "weights": {
            **weights,
            "use": "float32 tensors (torch state-dict names) for the numpy runtime "
            "teamdfa.policies.onboard.OnboardRobot.from_export",
        },
        "loop": (
            "once per command: projected = command(embedding); reset: hidden = initial_state, "
            "gru_step on 'No event'. Every control loop: robot_update(hidden, events, projected, "
            "obs) -> broadcast (message, position); receive the neighbours' (message, position), "
            "padded to K with neighbour_mask 0; robot_act(...) -> action_mean (a pointer "
            "head's robot_act also reads this loop's obs)"
            if policy is not None
            else "once per command: projected = command(embedding); reset: hidden = "
            "initial_state, gru_step on 'No event'; every step: gru_step on the events"
        ),
        "check": {
            "tolerance": config.tolerance,
            "max_abs_diff": diffs,
            "team_decomposition_diff": decomposition,
        },
        "source": dict(source or {}),
    }
    if policy is not None:
        manifest["policy"] = {
            "obs_dim": policy.obs_dim,
            "cond_dim": policy.cond_dim,
            "conditioning": "gru hidden state" if policy.cond_dim else "none",
            "node_dim": policy.config.hidden,
            "action_dim": policy.config.action_dim,
            "position_slice": list(policy.config.position_slice),
            "pointer_target_columns": (
                list(policy.config.target_columns) if _has_pointer(policy) else []
            ),
            "log_std": [float(x) for x in policy.log_std.detach().numpy()],
            "weights_sha256": tensor_digest(
                {k: v for k, v in policy.state_dict().items() if k.startswith("actor_net.")}
            ),
            "config": dataclasses.asdict(policy.config),
        }
    return manifest


# ------------------------------------------------------------------------ helpers
def _io_entry(name: str, spec: tuple[Sequence, str]) -> dict:
    shape, dtype = spec
    return {"name": name, "shape": list(shape), "dtype": dtype}


def _import_onnx():
    try:
        import onnx
        import onnxruntime as ort
    except ModuleNotFoundError as error:
        raise ExportError(ONNX_HINT) from error
    return onnx, ort


def _frozen_float32(module):
    import copy

    module = copy.deepcopy(module).float().eval()
    for parameter in module.parameters():
        parameter.requires_grad_(False)
    return module


def _numpy(value) -> np.ndarray:
    if hasattr(value, "detach"):
        return value.detach().cpu().float().numpy()
    return np.asarray(value)
