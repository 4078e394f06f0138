"""teamdfa.extract: the language side (LMM client, prompts, sentence embeddings), dataset
building, the GRU distiller, and automaton extraction from its hidden states.

Import the submodules (``teamdfa.extract.lmm``, ``.embed``, ``.dataset``, ``.model``, ...);
this package does not import torch by itself.
"""

from importlib import import_module
from typing import Any

#: Names loaded from their (torch-importing) modules on first use.
_LAZY = {"pretrained_path": "distill", "load_pretrained": "distill"}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'teamdfa.extract' has no attribute {name!r}")
    return getattr(import_module(f".{module}", __name__), name)
