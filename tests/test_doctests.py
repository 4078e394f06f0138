"""Run the ``Examples:`` blocks of every installed teamdfa module."""

import doctest
import importlib
import pkgutil
import tempfile

import pytest

SUBPACKAGES = ["automata", "extract", "verify", "policies", "envs"]


def _modules():
    for sub in SUBPACKAGES:
        package = importlib.import_module(f"teamdfa.{sub}")
        yield package.__name__
        for info in pkgutil.walk_packages(package.__path__, prefix=f"{package.__name__}."):
            yield info.name


@pytest.mark.parametrize("name", sorted(_modules()))
def test_doctests(name, tmp_path, monkeypatch):
    # The examples write to tempfile.mkdtemp(); point it at pytest's folder so a run
    # leaves nothing behind in the system temp folder.
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    try:
        module = importlib.import_module(name)
    except ImportError as error:  # an optional extra that is not installed
        pytest.skip(f"{name}: {error}")
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.failed == 0
