"""teamdfa.verify: equivalence and inclusion with counterexamples, checks of a trained GRU
against specs, certificates for every sequence length, reports, and the ``teamdfa`` CLI.

Import the submodules (``teamdfa.verify.checks``, ``.report``, ``.certify``, ``.cli``);
this package does not import torch by itself.
"""
