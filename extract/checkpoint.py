"""Distiller checkpoints: a folder of safetensors weights and JSON, validated on load.

Layout of a model folder::

    MODEL/weights.safetensors   model tensors (names and shapes fixed by the config)
    MODEL/config.json           {"schema": ..., "model": DistillerConfig, "train": ..., ...}
    MODEL/metrics.json          evaluation results (optional)
    MODEL/resume/state.safetensors + state.json   optimizer moments, RNG, step (training only)

Every file is written atomically (temporary file + rename), and ``resume/state.json``,
written last, records the sha256 of the files it belongs with, so an interrupt mid-save
leaves the previous consistent checkpoint. Loading checks the config schema, every tensor's
name, shape, dtype and finiteness, and raises :class:`CheckpointError` naming the file and
the tensor. Nothing is unpickled.

Examples:
    >>> import tempfile
    >>> from teamdfa.extract.model import Distiller, DistillerConfig
    >>> cfg = DistillerConfig(events=("a", "No event"), subtasks=("s",), embed_dim=4,
    ...                       hidden=3, command_hidden=(), command_dim=2)
    >>> folder = tempfile.mkdtemp()
    >>> _ = save_model(Distiller(cfg), folder)
    >>> load_model(folder).config == cfg
    True
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .cache import atomic_write_bytes
from .model import Distiller, DistillerConfig

__all__ = [
    "CheckpointError",
    "TrainingState",
    "config_from_json",
    "load_model",
    "load_training_state",
    "read_checkpoint_json",
    "save_model",
    "save_training_state",
]

SCHEMA = "teamdfa.distiller/1"
WEIGHTS_FILE = "weights.safetensors"
CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.json"
RESUME_DIR = "resume"
STATE_TENSORS = "state.safetensors"
STATE_JSON = "state.json"


class CheckpointError(ValueError):
    """A checkpoint that cannot be loaded: names the file and, where known, the tensor."""

    def __init__(self, path: str | os.PathLike, message: str, *, tensor: str | None = None):
        self.path = str(path)
        self.tensor = tensor
        where = f"{self.path}" + (f" [tensor {tensor!r}]" if tensor else "")
        super().__init__(f"{where}: {message}")


@dataclasses.dataclass
class TrainingState:
    """What resuming needs besides the weights (see :func:`save_training_state`)."""

    step: int
    optimizer: dict[str, Any]
    numpy_rng: dict[str, Any]
    torch_rng: torch.Tensor
    extra: dict[str, Any]
    aux: dict[str, torch.Tensor] = dataclasses.field(default_factory=dict)


# ------------------------------------------------------------------------- weights
def save_model(
    model: Distiller,
    directory: str | os.PathLike,
    *,
    train_config: Any = None,
    metrics: Mapping[str, Any] | None = None,
    extra: Mapping[str, Any] | None = None,
) -> Path:
    """Write weights + config (+ metrics) into ``directory``; returns it."""
    from safetensors.torch import save

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    atomic_write_bytes(directory / WEIGHTS_FILE, save(tensors))
    config = {
        "schema": SCHEMA,
        "model": dataclasses.asdict(model.config),
        "dtype": str(next(iter(tensors.values())).dtype).removeprefix("torch."),
        "parameters": model.parameter_count(),
    }
    if train_config is not None:
        config["train"] = dataclasses.asdict(train_config)
    if extra:
        config.update(extra)
    atomic_write_bytes(directory / CONFIG_FILE, json.dumps(config, indent=2).encode())
    if metrics is not None:
        write_metrics(directory, metrics)
    return directory


def write_metrics(directory: str | os.PathLike, metrics: Mapping[str, Any]) -> Path:
    """Write ``metrics.json`` atomically."""
    path = Path(directory) / METRICS_FILE
    atomic_write_bytes(path, json.dumps(metrics, indent=2, default=_json_default).encode())
    return path


def read_checkpoint_json(directory: str | os.PathLike, name: str = CONFIG_FILE) -> dict:
    """A JSON file of a checkpoint folder, or :class:`CheckpointError`."""
    path = Path(directory) / name
    if not path.is_file():
        raise CheckpointError(path, "missing checkpoint file")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise CheckpointError(path, f"not valid JSON ({error})") from error
    if not isinstance(data, dict):
        raise CheckpointError(path, "expected a JSON object")
    return data


def config_from_json(data: Mapping[str, Any], path: str | os.PathLike) -> DistillerConfig:
    """Validate the ``model`` section of ``config.json`` against :class:`DistillerConfig`."""
    if data.get("schema") != SCHEMA:
        raise CheckpointError(path, f"schema {data.get('schema')!r}, expected {SCHEMA!r}")
    model = data.get("model")
    if not isinstance(model, dict):
        raise CheckpointError(path, "no 'model' section")
    fields = {f.name: f for f in dataclasses.fields(DistillerConfig)}
    unknown = sorted(set(model) - set(fields))
    if unknown:
        raise CheckpointError(path, f"unknown model config fields {unknown}")
    required = [
        n
        for n, f in fields.items()
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    ]
    missing = [n for n in required if n not in model]
    if missing:
        raise CheckpointError(path, f"missing model config fields {missing}")
    for name in ("events", "subtasks"):
        if not isinstance(model[name], list) or not all(isinstance(s, str) for s in model[name]):
            raise CheckpointError(path, f"model config field {name!r} must be a list of strings")
    for name in ("embed_dim", "hidden", "command_dim", "token_dim"):
        if name in model and (not isinstance(model[name], int) or model[name] < 0):
            raise CheckpointError(path, f"model config field {name!r} must be an integer >= 0")
    try:
        return DistillerConfig(**model)
    except (TypeError, ValueError) as error:
        raise CheckpointError(path, f"bad model config: {error}") from error


def load_model(directory: str | os.PathLike, *, device: str | torch.device = "cpu") -> Distiller:
    """Load and validate a model folder written by :func:`save_model`.

    Raises :class:`CheckpointError` for a missing file, a bad config, a missing,
    unexpected, wrongly shaped or typed tensor, or non-finite values.
    """
    directory = Path(directory)
    config_path = directory / CONFIG_FILE
    data = read_checkpoint_json(directory)
    config = config_from_json(data, config_path)
    dtype = getattr(torch, str(data.get("dtype", "float32")), None)
    if dtype not in (torch.float32, torch.float64):
        raise CheckpointError(config_path, f"unsupported dtype {data.get('dtype')!r}")
    model = Distiller(config).to(dtype)
    tensors = _read_tensors(directory / WEIGHTS_FILE)
    _check_tensors(directory / WEIGHTS_FILE, tensors, model.state_dict())
    model.load_state_dict(tensors)
    return model.to(device)


# ------------------------------------------------------------------ training state
def save_training_state(
    directory: str | os.PathLike,
    *,
    step: int,
    optimizer: torch.optim.Optimizer,
    numpy_rng: np.random.Generator,
    extra: Mapping[str, Any] | None = None,
    aux: Mapping[str, torch.Tensor] | None = None,
) -> None:
    """Write the resume state into ``directory/resume`` (the weights must be saved first:
    their hash is recorded, so a later mismatch is detected). ``aux`` holds training-only
    tensors (e.g. an auxiliary probe) that are not part of the model."""
    from safetensors.torch import save

    resume = Path(directory) / RESUME_DIR
    resume.mkdir(parents=True, exist_ok=True)
    opt = optimizer.state_dict()
    tensors: dict[str, torch.Tensor] = {"torch_rng": torch.get_rng_state()}
    for name, value in (aux or {}).items():
        tensors[f"aux.{name}"] = value.detach().cpu().contiguous()
    scalars: dict[str, dict[str, Any]] = {}
    for index, slot in opt["state"].items():
        for key, value in slot.items():
            if isinstance(value, torch.Tensor):
                tensors[f"opt.{index}.{key}"] = value.detach().cpu().contiguous()
            else:
                scalars.setdefault(str(index), {})[key] = value
    blob = save(tensors)
    atomic_write_bytes(resume / STATE_TENSORS, blob)
    weights = (Path(directory) / WEIGHTS_FILE).read_bytes()
    state = {
        "schema": SCHEMA,
        "step": int(step),
        "param_groups": opt["param_groups"],
        "scalars": scalars,
        "numpy_rng": numpy_rng.bit_generator.state,
        "state_sha256": hashlib.sha256(blob).hexdigest(),
        "weights_sha256": hashlib.sha256(weights).hexdigest(),
        "extra": dict(extra or {}),
    }
    atomic_write_bytes(resume / STATE_JSON, json.dumps(state, default=_json_default).encode())


def load_training_state(directory: str | os.PathLike) -> TrainingState:
    """Read ``directory/resume``; checks it belongs with the saved weights."""
    directory = Path(directory)
    resume = directory / RESUME_DIR
    state = read_checkpoint_json(resume, STATE_JSON)
    tensor_path = resume / STATE_TENSORS
    if not tensor_path.is_file():
        raise CheckpointError(tensor_path, "missing checkpoint file")
    blob = tensor_path.read_bytes()
    if hashlib.sha256(blob).hexdigest() != state.get("state_sha256"):
        raise CheckpointError(tensor_path, "does not match state.json (interrupted save?)")
    weights_path = directory / WEIGHTS_FILE
    if not weights_path.is_file():
        raise CheckpointError(weights_path, "missing checkpoint file")
    if hashlib.sha256(weights_path.read_bytes()).hexdigest() != state.get("weights_sha256"):
        raise CheckpointError(weights_path, "weights do not match the resume state")
    tensors = _read_tensors(tensor_path, blob)
    slots: dict[int, dict[str, Any]] = {}
    for name, value in tensors.items():
        if name.startswith("opt."):
            _, index, key = name.split(".", 2)
            slots.setdefault(int(index), {})[key] = value
    for index, values in state.get("scalars", {}).items():
        slots.setdefault(int(index), {}).update(values)
    optimizer = {"state": slots, "param_groups": state["param_groups"]}
    if "torch_rng" not in tensors:
        raise CheckpointError(tensor_path, "missing tensor", tensor="torch_rng")
    return TrainingState(
        step=int(state["step"]),
        optimizer=optimizer,
        numpy_rng=state["numpy_rng"],
        torch_rng=tensors["torch_rng"],
        extra=state.get("extra", {}),
        aux={k[4:]: v for k, v in tensors.items() if k.startswith("aux.")},
    )


# ------------------------------------------------------------------------- helpers
def _read_tensors(path: Path, blob: bytes | None = None) -> dict[str, torch.Tensor]:
    from safetensors.torch import load

    if blob is None:
        if not path.is_file():
            raise CheckpointError(path, "missing checkpoint file")
        blob = path.read_bytes()
    try:
        return load(blob)
    except Exception as error:  # safetensors raises its own error types
        raise CheckpointError(path, f"unreadable safetensors ({error})") from error


def _check_tensors(
    path: Path, tensors: Mapping[str, torch.Tensor], expected: Mapping[str, torch.Tensor]
) -> None:
    missing = sorted(set(expected) - set(tensors))
    if missing:
        raise CheckpointError(path, "missing tensor", tensor=missing[0])
    unexpected = sorted(set(tensors) - set(expected))
    if unexpected:
        raise CheckpointError(path, "unexpected tensor", tensor=unexpected[0])
    for name, want in expected.items():
        got = tensors[name]
        if tuple(got.shape) != tuple(want.shape):
            raise CheckpointError(
                path,
                f"shape {tuple(got.shape)}, the config expects {tuple(want.shape)}",
                tensor=name,
            )
        if got.dtype != want.dtype:
            raise CheckpointError(path, f"dtype {got.dtype}, expected {want.dtype}", tensor=name)
        if not torch.isfinite(got).all():
            raise CheckpointError(path, "non-finite values (NaN or inf)", tensor=name)


def _json_default(value: Any) -> Any:
    if isinstance(value, (np.integer, np.floating)):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if dataclasses.is_dataclass(value):
        return dataclasses.asdict(value)
    if isinstance(value, (set, frozenset, tuple)):
        return list(value)
    return str(value)
