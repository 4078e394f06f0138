"""Checkpoints: round trip, and one clear CheckpointError per kind of damage."""

import json

import pytest
import torch
from safetensors.torch import load_file, save_file
from teamdfa.extract.checkpoint import CheckpointError, load_model, save_model
from teamdfa.extract.model import Distiller, DistillerConfig

torch.set_num_threads(1)
CONFIG = DistillerConfig(
    events=("a", "b", "No event"),
    subtasks=("s0", "s1"),
    embed_dim=6,
    hidden=5,
    command_hidden=(4,),
    command_dim=3,
)


@pytest.fixture
def folder(tmp_path):
    torch.manual_seed(0)
    save_model(Distiller(CONFIG), tmp_path, metrics={"ok": 1})
    return tmp_path


def test_round_trip(folder):
    torch.manual_seed(0)
    reference = Distiller(CONFIG)
    model = load_model(folder)
    assert model.config == CONFIG
    for (name, a), (_, b) in zip(
        model.state_dict().items(), reference.state_dict().items(), strict=True
    ):
        assert torch.equal(a, b), name
    assert json.loads((folder / "metrics.json").read_text()) == {"ok": 1}


def test_missing_file(folder):
    (folder / "weights.safetensors").unlink()
    with pytest.raises(CheckpointError, match=r"weights\.safetensors: missing"):
        load_model(folder)


def test_missing_config(folder):
    (folder / "config.json").unlink()
    with pytest.raises(CheckpointError, match=r"config\.json: missing"):
        load_model(folder)


def test_wrong_shape(folder):
    path = folder / "weights.safetensors"
    tensors = load_file(path)
    tensors["decoder.weight"] = torch.zeros(3, 5)
    save_file(tensors, path)
    with pytest.raises(CheckpointError, match=r"\[tensor 'decoder.weight'\]: shape \(3, 5\)"):
        load_model(folder)


def test_corrupted_tensor_values(folder):
    path = folder / "weights.safetensors"
    tensors = load_file(path)
    tensors["gru.weight_hh_l0"][0, 0] = float("nan")
    save_file(tensors, path)
    with pytest.raises(CheckpointError, match=r"'gru.weight_hh_l0'\]: non-finite"):
        load_model(folder)


def test_truncated_file(folder):
    path = folder / "weights.safetensors"
    path.write_bytes(path.read_bytes()[:-40])
    with pytest.raises(CheckpointError, match="unreadable safetensors"):
        load_model(folder)


def test_wrong_dtype_missing_and_unexpected_tensors(folder):
    path = folder / "weights.safetensors"
    tensors = load_file(path)
    save_file({**tensors, "decoder.bias": tensors["decoder.bias"].double()}, path)
    with pytest.raises(CheckpointError, match=r"dtype torch\.float64"):
        load_model(folder)
    save_file({k: v for k, v in tensors.items() if k != "decoder.bias"}, path)
    with pytest.raises(CheckpointError, match=r"'decoder.bias'\]: missing tensor"):
        load_model(folder)
    save_file({**tensors, "extra": torch.zeros(1)}, path)
    with pytest.raises(CheckpointError, match=r"'extra'\]: unexpected tensor"):
        load_model(folder)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda c: c.update(schema="other/9"), "schema"),
        (lambda c: c["model"].update(hidden="big"), "'hidden' must be an integer"),
        (lambda c: c["model"].update(colour=1), "unknown model config fields"),
        (lambda c: c["model"].pop("events"), "missing model config fields"),
        (lambda c: c["model"].update(command_encoder="lstm"), "bad model config"),
    ],
)
def test_bad_config(folder, edit, message):
    path = folder / "config.json"
    config = json.loads(path.read_text())
    edit(config)
    path.write_text(json.dumps(config))
    with pytest.raises(CheckpointError, match=message):
        load_model(folder)


def test_config_not_json(folder):
    (folder / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        load_model(folder)
