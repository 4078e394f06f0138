"""teamdfa.automata: the DFA value type, its algebra, the spec format and the task library.

Depends only on the standard library and numpy (PyYAML for YAML specs).

Examples:
    >>> from teamdfa.automata import DFA, find_counterexample, minimize
    >>> a = DFA.from_dict({"find": {"Blue": "goal"}, "goal": {}}, events=["Blue", "Red"],
    ...                   initial="find", accepting=["goal"])
    >>> b = DFA.from_dict({"find": {"Red": "goal"}, "goal": {}}, events=["Blue", "Red"],
    ...                   initial="find", accepting=["goal"])
    >>> find_counterexample(a, b)
    ('Blue',)
    >>> both = minimize(a & b)  # Blue and Red seen, in any order
    >>> both.n_states, both.accepts(["Red", "Blue"]), both.accepts(["Red", "Red"])
    (4, True, False)
"""

from .dfa import DFA, StateName, Word
from .errors import SpecError
from .io import from_json, to_dot, to_json
from .minimize import is_minimal, minimize
from .ops import (
    canonical,
    complement,
    coreachable,
    fatal_events,
    isomorphic,
    live_mask,
    reachable,
    relabel,
    rename_events,
    repeat_counterexample,
    restrict,
    trim,
)
from .product import compose, product
from .random import random_chain, random_counter, random_dfa, random_words
from .search import (
    equivalent,
    explain,
    find_counterexample,
    find_inclusion_counterexample,
    is_empty,
    is_subset,
    shortest_accepted,
)
from .spec import (
    TaskSpec,
    dump_spec,
    dumps_spec,
    load_spec,
    load_task_spec,
    loads_spec,
    loads_task_spec,
)

__all__ = [
    "DFA",
    "SpecError",
    "StateName",
    "TaskSpec",
    "Word",
    "canonical",
    "complement",
    "compose",
    "coreachable",
    "dump_spec",
    "dumps_spec",
    "equivalent",
    "explain",
    "fatal_events",
    "find_counterexample",
    "find_inclusion_counterexample",
    "from_json",
    "is_empty",
    "is_minimal",
    "is_subset",
    "isomorphic",
    "live_mask",
    "load_spec",
    "load_task_spec",
    "loads_spec",
    "loads_task_spec",
    "minimize",
    "product",
    "random_chain",
    "random_counter",
    "random_dfa",
    "random_words",
    "reachable",
    "relabel",
    "rename_events",
    "repeat_counterexample",
    "restrict",
    "shortest_accepted",
    "to_dot",
    "to_json",
    "trim",
]
