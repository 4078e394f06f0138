"""teamdfa.automata: the DFA value type, its algebra, the spec format and the task library.

Depends only on the standard library and numpy.
"""

from .dfa import DFA, StateName, Word
from .errors import SpecError

__all__ = ["DFA", "SpecError", "StateName", "Word"]
