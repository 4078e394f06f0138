"""Bad input from any command is one line on stderr and exit code 2, never a traceback."""

import importlib

import pytest
from teamdfa.verify.cli import BAD_INPUT_ERRORS, main


@pytest.mark.parametrize("name", sorted(BAD_INPUT_ERRORS))
def test_every_listed_error_class_exists(name):
    """A renamed or moved error class would silently turn its one-liner into a traceback."""
    module, cls = name.rsplit(".", 1)
    error = getattr(importlib.import_module(module), cls)
    assert issubclass(error, Exception)
    assert f"{error.__module__}.{error.__qualname__}" == name


def _corrupt_model(folder):
    folder.mkdir()
    (folder / "config.json").write_text("{}")
    (folder / "weights.safetensors").write_bytes(b"not a tensor file")
    return folder


@pytest.mark.parametrize(
    "argv",
    [
        ["extract", "{model}", "--command", "find the blue flag", "--embedder", "hashing"],
        ["verify", "{model}", "builtin", "--task", "T2", "--embedder", "hashing"],
        ["distill-eval", "{model}", "{missing}"],
        ["export", "{model}", "--onnx", "-o", "{out}"],
    ],
)
def test_corrupted_checkpoint_is_one_line_and_exit_2(argv, tmp_path, capsys):
    pytest.importorskip("torch")
    model = _corrupt_model(tmp_path / "model")
    values = {"model": model, "missing": tmp_path / "nothing", "out": tmp_path / "out"}
    code = main([part.format(**values) for part in argv])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert err.startswith("teamdfa: error: ") and "\n" not in err
    assert "Traceback" not in err


@pytest.mark.parametrize("command", ["extract", "verify"])
def test_embedder_of_the_wrong_dimension_is_one_line_and_exit_2(command, tmp_path, capsys):
    """A model whose commands are not MiniLM-sized, run with MiniLM, is named as such."""
    pytest.importorskip("torch")
    from teamdfa.automata.library import load_library
    from teamdfa.extract.checkpoint import save_model
    from teamdfa.extract.compile import compile_dfa

    model = save_model(compile_dfa(load_library()["T2"].dfa, embed_dim=16), tmp_path / "m")
    argv = {
        "extract": ["extract", str(model), "--command", "find the blue flag"],
        "verify": ["verify", str(model), "builtin", "--task", "T2", "--cache", ""],
    }[command]
    assert main([*argv, "--embedder", "minilm"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("teamdfa: error: ") and "\n" not in err
    assert "16-dimensional" in err
