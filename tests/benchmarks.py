"""Load a ``bench/<name>.py`` script as a module, for the benchmarks' ``--quick`` smoke tests.

The benchmarks are scripts, not part of the installed package, so the tests load them from
their file (under a ``bench_<name>`` module name, registered in ``sys.modules`` because
dataclasses look their module up while being built).
"""

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

BENCH = Path(__file__).resolve().parents[1] / "bench"


def load_bench(name: str) -> ModuleType:
    """The module of ``bench/<name>.py``."""
    spec = importlib.util.spec_from_file_location(f"bench_{name}", BENCH / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module
