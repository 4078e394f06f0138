"""The installed distribution maps every code folder into the ``teamdfa`` namespace."""

import importlib
import importlib.metadata
import importlib.util
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

SUBPACKAGES = ["automata", "extract", "verify", "policies", "envs"]
ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("name", SUBPACKAGES)
def test_subpackage_imports_from_installed_distribution(name):
    module = importlib.import_module(f"teamdfa.{name}")
    assert module.__name__ == f"teamdfa.{name}"
    assert importlib.metadata.version("teamdfa")


def test_generic_top_level_names_are_not_ours():
    """``automata`` may well be another library (automata-lib is one); it must not be us."""
    for name in SUBPACKAGES:
        spec = importlib.util.find_spec(name)
        if spec is not None and spec.origin:
            assert Path(spec.origin).resolve().parent != ROOT / name, spec.origin


def test_wheel_contains_the_namespace(tmp_path):
    """A built wheel (not only the editable install) ships teamdfa/automata."""
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
         "-q", "-w", str(tmp_path), str(ROOT)],
        check=True,
    )
    (wheel,) = tmp_path.glob("teamdfa-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "teamdfa/automata/dfa.py" in names
    # the shipped models travel with the package (the demo loads them offline)
    assert "teamdfa/extract/pretrained/distiller/weights.safetensors" in names
    assert "teamdfa/extract/pretrained/distiller-ternary/weights.safetensors" in names
    assert "teamdfa/extract/pretrained/distiller-ternary/ORIGIN.json" in names
    assert "teamdfa/policies/pretrained/retrieve-flag/policy.safetensors" in names
    assert "teamdfa/policies/pretrained/retrieve-flag/gru/weights.safetensors" in names
    assert "teamdfa/policies/pretrained/search-rescue/policy.safetensors" in names
    assert "teamdfa/policies/pretrained/multi-room/policy.safetensors" in names
    assert not any(n.startswith("automata/") for n in names)
