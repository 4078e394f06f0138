"""The global event vocabulary that every environment emits and every task reads.

One GRU sees one input layout, so every library task is a DFA over the *full*
alphabet :data:`GLOBAL_EVENTS`; the events a task does not use self-loop in
every state (the network must learn to reject them, paper Sec. V-A). Column
order is fixed here and never changes within a library version.

Per scenario (:data:`SCENARIO_EVENTS`):

* ``multi_room``: ``"Yellow switch"``, ``"Orange switch"``, ``"Violet switch"``
  (the switch in room 1, 2, 3 was hit), ``"Goal"`` (the goal in room 4 reached);
* ``retrieve_flag``: ``"Red"``, ``"Green"``, ``"Blue"``, ``"Purple"`` (the flag
  of that colour was found and picked up), ``"Switch"`` (the flag was delivered
  at the switch), ``"Flag lost"`` (the carried flag was dropped), ``"Goal"``;
* ``search_rescue``: ``"Target 1 found"`` / ``"Target 2 found"`` (a scout
  discovered it), ``"Target 1 lifted"`` / ``"Target 2 lifted"`` (two carriers
  lifted it together), ``"Target 1 rescued"`` / ``"Target 2 rescued"`` (it was
  set down in its assigned medical bay);
* the automata-representation tasks T0-T6 (scenario ``"none"``) add only
  ``"Spotted enemy"`` and ``"Found base"``; they also use the flag, switch and
  goal events.

``"No event"`` is emitted on every step where nothing happened; it self-loops
in every task.

Examples:
    >>> GLOBAL_EVENTS[0], len(GLOBAL_EVENTS)
    ('No event', 19)
    >>> set(SCENARIO_EVENTS["retrieve_flag"]) <= set(GLOBAL_EVENTS)
    True
"""

from __future__ import annotations

__all__ = [
    "FLAG_COLOURS",
    "GLOBAL_EVENTS",
    "NO_EVENT",
    "SCENARIOS",
    "SCENARIO_EVENTS",
]

#: The event of a step on which nothing happened.
NO_EVENT = "No event"

#: Colours of the flags in the retrieve-the-flag scenario (each is also an event name).
FLAG_COLOURS = ("Red", "Green", "Blue", "Purple")

_MULTI_ROOM = ("Yellow switch", "Orange switch", "Violet switch", "Goal")
_RETRIEVE_FLAG = (*FLAG_COLOURS, "Switch", "Flag lost", "Goal")
_SEARCH_RESCUE = (
    "Target 1 found",
    "Target 2 found",
    "Target 1 lifted",
    "Target 2 lifted",
    "Target 1 rescued",
    "Target 2 rescued",
)
_REPRESENTATION_EXTRAS = ("Spotted enemy", "Found base")

#: Every event of every scenario, in the fixed column order of all library DFAs.
GLOBAL_EVENTS: tuple[str, ...] = (
    NO_EVENT,
    "Yellow switch",
    "Orange switch",
    "Violet switch",
    *FLAG_COLOURS,
    "Switch",
    "Flag lost",
    "Goal",
    *_SEARCH_RESCUE,
    *_REPRESENTATION_EXTRAS,
)

#: Scenario names a task can run in; ``"none"`` is a pure automaton task without an environment.
SCENARIOS = ("multi_room", "retrieve_flag", "search_rescue", "none")

#: The events each scenario can emit (``"No event"`` included).
SCENARIO_EVENTS: dict[str, tuple[str, ...]] = {
    "multi_room": (NO_EVENT, *_MULTI_ROOM),
    "retrieve_flag": (NO_EVENT, *_RETRIEVE_FLAG),
    "search_rescue": (NO_EVENT, *_SEARCH_RESCUE),
    "none": GLOBAL_EVENTS,
}

assert len(set(GLOBAL_EVENTS)) == len(GLOBAL_EVENTS)
