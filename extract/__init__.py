"""teamdfa.extract: the language side (LMM client, prompts, sentence embeddings), dataset
building, the GRU distiller, and automaton extraction from its hidden states.

Import the submodules (``teamdfa.extract.lmm``, ``.embed``, ``.dataset``, ``.model``, ...);
this package does not import torch by itself.
"""
