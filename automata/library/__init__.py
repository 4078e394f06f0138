"""The built-in, versioned task library and the procedural task generator's value types.

Every task the paper evaluates (T0-T6, multi-room, retrieve-the-flag,
search-and-rescue with its four families) is a :class:`Task`: a spec DFA over the
global event vocabulary :data:`GLOBAL_EVENTS` (irrelevant events self-loop), one
description line per sub-task, at least 20 training commands and 6 held-out
paraphrases. See :mod:`teamdfa.automata.library.builtin` for the sub-task names of
each family and :mod:`teamdfa.automata.library.events` for the event vocabulary.
Commands and descriptions are JSON data files in this package.

Examples:
    >>> from teamdfa.automata.library import load_library
    >>> library = load_library()
    >>> task = library["retrieve-flag/blue"]
    >>> task.dfa.initial_name, task.scenario
    ('Find blue flag', 'retrieve_flag')
    >>> task.relevant_events
    ('Blue', 'Switch', 'Flag lost', 'Goal')
"""

from .builtin import (
    LIBRARY_VERSION,
    SAR_FAMILIES,
    load_library,
    search_rescue_components,
    search_rescue_reference,
    subtask_descriptions,
)
from .events import FLAG_COLOURS, GLOBAL_EVENTS, NO_EVENT, SCENARIO_EVENTS, SCENARIOS
from .task import HELD_OUT_PER_TASK, Task, TaskLibrary, relevant_events

__all__ = [
    "FLAG_COLOURS",
    "GLOBAL_EVENTS",
    "HELD_OUT_PER_TASK",
    "LIBRARY_VERSION",
    "NO_EVENT",
    "SAR_FAMILIES",
    "SCENARIOS",
    "SCENARIO_EVENTS",
    "Task",
    "TaskLibrary",
    "load_library",
    "relevant_events",
    "search_rescue_components",
    "search_rescue_reference",
    "subtask_descriptions",
]
