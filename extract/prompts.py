"""Prompt templates for the two LMM queries of the dataset phase (paper Sec. IV-A).

(a) :func:`decomposition_messages`: the formal decomposition of a command into a
task automaton, written in the spec format of :mod:`teamdfa.automata.spec`
(quoted in :data:`SPEC_FORMAT`), restricted to the scenario's events and
sub-task names.

(b) :func:`command_messages`: ``n`` natural-language commands that an operator
could give a robot team in a procedurally generated scenario, with the
scenario's features (robots, colours, positions, the sub-tasks it offers) in
the prompt and, for a multimodal model, its images.

The templates are plain strings: every change to them changes the cache keys of
:mod:`teamdfa.extract.lmm`, so edit them deliberately (and bump
:data:`PROMPT_VERSION` so the change is visible in recorded datasets).

Examples:
    >>> from teamdfa.extract.lmm import Scenario
    >>> s = Scenario("flags", events=["Blue", "Red"], subtasks=["Find blue", "Done"])
    >>> messages = decomposition_messages("Find the blue flag.", s)
    >>> [m["role"] for m in messages]
    ['system', 'user']
    >>> "- Blue" in messages[1]["content"] and "Find the blue flag." in messages[1]["content"]
    True
"""

from __future__ import annotations

import base64
import json
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .lmm import Scenario

__all__ = [
    "COMMANDS_REPAIR",
    "COMMANDS_SYSTEM",
    "DECOMPOSE_SYSTEM",
    "PROMPT_VERSION",
    "SPEC_EXAMPLE",
    "SPEC_FORMAT",
    "SPEC_REPAIR",
    "command_messages",
    "decomposition_messages",
]

#: Version of these templates (recorded with generated datasets).
PROMPT_VERSION = 1

#: The spec format of :mod:`teamdfa.automata.spec` (``teamdfa-spec/1``), condensed from its
#: documentation for the model. Its sugar form is the one we ask for.
SPEC_FORMAT = """\
A task automaton is written in the teamdfa spec format, YAML:
  format: teamdfa-spec/1
  events: [...]      the events the automaton reads (only names from the allowed list)
  sequence: [...]    the sub-tasks in order; each step is {task: <sub-task>, until: <event>}:
                     the team pursues the task until the event happens. `until` may be a
                     list of events. The last step has no `until`: it is the final state,
                     in which the task is complete.
Inside a sequence you may also use:
  - any_order: [part, part, ...]   parts done in any order, all at once; a part is a step
                                   or a list of steps; the block ends when every part is done.
Optional top-level keys:
  resets: [{on: <event>, from: [<sub-task>, ...], to: <sub-task>}]
                     a disruption: in the `from` sub-tasks, event `on` sends the team back
                     to the sub-task `to` (e.g. a flag is lost: go back and find it).
  mutex: [{forbid: <event>, until: <event>}]
                     the task fails if `forbid` happens before `until`.
Every `task` must be one of the allowed sub-task names, spelled exactly.
Events a sub-task does not mention leave the team in that sub-task.
A sub-task may not react twice to the same event (the automaton is deterministic).\
"""

#: A complete example spec (it must parse with :func:`teamdfa.automata.spec.loads_spec`).
SPEC_EXAMPLE = """\
format: teamdfa-spec/1
events: [Blue, Switch, Flag lost, Goal]
sequence:
  - {task: Find blue flag, until: Blue}
  - {task: Bring flag to switch, until: Switch}
  - {task: Go to goal, until: Goal}
  - {task: Task complete}
resets:
  - {on: Flag lost, from: [Bring flag to switch], to: Find blue flag}\
"""

DECOMPOSE_SYSTEM = f"""\
You translate natural-language commands for a team of robots into task automata.
The states of an automaton are the sub-tasks the team pursues; events are things
the robots observe, and an event moves the team from one sub-task to the next.

{SPEC_FORMAT}

Example, for the command "Get the blue flag to the switch, then everyone to the goal; \
if you lose the flag, go back and find it again":
```yaml
{SPEC_EXAMPLE}
```
Reply with exactly one ```yaml code block holding the spec, and nothing else.\
"""

#: The repair turn after an invalid spec; ``{error}`` is the validation error.
SPEC_REPAIR = "Your answer was invalid: {error}. Reply with a corrected spec only."

COMMANDS_SYSTEM = """\
You write the commands a human operator gives to a team of robots, in plain English.
You are shown a procedurally generated scenario: its features and the sub-tasks the
team can perform in it. Each command you write must be achievable in that scenario,
refer to its concrete features (colours, places, numbers) where natural, and be a
single instruction to the whole team, as an operator would say it.\
"""

#: The repair turn after an invalid command list; ``{error}`` is the validation error.
COMMANDS_REPAIR = (
    "Your answer was invalid: {error}. Reply with the corrected JSON list of strings only."
)


def decomposition_messages(command: str, scenario: Scenario) -> list[dict[str, Any]]:
    """Chat messages for prompt (a): the spec of ``command`` in ``scenario``."""
    lines = [f"Scenario: {scenario.name}"]
    if scenario.description:
        lines.append(scenario.description)
    if scenario.events:
        lines += ["", "Allowed events (use these exact names):"]
        lines += [_item(name, meaning) for name, meaning in scenario.events.items()]
    if scenario.subtasks:
        lines += ["", "Allowed sub-tasks (name every state with one of these exact names):"]
        lines += [_item(name, meaning) for name, meaning in scenario.subtasks.items()]
    lines += ["", f"Command: {json.dumps(command, ensure_ascii=False)}", ""]
    lines.append("Write the task automaton for this command.")
    return [
        {"role": "system", "content": DECOMPOSE_SYSTEM},
        {"role": "user", "content": "\n".join(lines)},
    ]


def command_messages(scenario: Scenario, n: int) -> list[dict[str, Any]]:
    """Chat messages for prompt (b): ``n`` commands for ``scenario``.

    The features are rendered as JSON; images, if any, are sent as
    ``image_url`` parts (base64 PNG data URLs), the OpenAI multimodal shape.

    Examples:
        >>> from teamdfa.extract.lmm import Scenario
        >>> s = Scenario("rooms", subtasks=["Press yellow switch"], features={"n_robots": 3})
        >>> text = command_messages(s, 5)[1]["content"]
        >>> '"n_robots": 3' in text and "5 different commands" in text
        True
    """
    lines = [f"Scenario: {scenario.name}"]
    if scenario.description:
        lines.append(scenario.description)
    if scenario.features:
        features = json.dumps(scenario.features, indent=1, sort_keys=True, default=str)
        lines += ["", "Features of this scenario:", features]
    if scenario.subtasks:
        lines += ["", "Sub-tasks the team can perform here:"]
        lines += [_item(name, meaning) for name, meaning in scenario.subtasks.items()]
    if scenario.events:
        lines += ["", "Events the robots can observe:"]
        lines += [_item(name, meaning) for name, meaning in scenario.events.items()]
    lines += [
        "",
        f"Write {n} different commands for the team in this scenario. Vary the wording,",
        "the length and the sub-tasks involved and their order; some may chain several",
        "sub-tasks, say what to do when something goes wrong, or leave the order open.",
        f"Reply with a JSON list of exactly {n} strings and nothing else.",
    ]
    text = "\n".join(lines)
    user: dict[str, Any]
    if scenario.images:
        parts: list[dict[str, Any]] = [{"type": "text", "text": text}]
        for image in scenario.images:
            url = "data:image/png;base64," + base64.b64encode(image).decode("ascii")
            parts.append({"type": "image_url", "image_url": {"url": url}})
        user = {"role": "user", "content": parts}
    else:
        user = {"role": "user", "content": text}
    return [{"role": "system", "content": COMMANDS_SYSTEM}, user]


def _item(name: str, meaning: str) -> str:
    return f"- {name}: {meaning}" if meaning else f"- {name}"
