"""Procedural ("imagined") task automata with templated natural-language commands.

The paper (Sec. V-A) suggests a procedural method that "imagines" tasks for robot
teams, to distill many automata into one RNN. :func:`generate_tasks` draws task
structures from a seeded generator and compiles each into a :class:`Task` over the
global event vocabulary:

* a task is a **sequence** of blocks, each block one of
  - a *step*: a sub-task that ends on one trigger event;
  - a *choice*: wait for either of two events, each starting its own chain of steps;
  - a *parallel* block: two chains that run at once, built as their product
    (:func:`teamdfa.automata.product.compose`), optionally with an **ordering
    constraint** (one chain must finish before the other's last event) or a
    **mutex** (the other chain may not start before the first finishes), each an
    intersection with a monitor automaton whose violation is an absorbing,
    rejecting ``Task failed`` state;
* then, optionally, **disruption back-edges**: an unused event (``"Flag lost"``,
  ``"Spotted enemy"``, ...) sends the team from a range of top-level states back to
  an earlier block.

Each candidate is minimized by labels (:func:`teamdfa.automata.minimize.minimize`),
rejected above ``max_states`` and deduplicated by the hash of the canonical form of
its *language*-minimal DFA, so the returned tasks are pairwise non-equivalent as
languages. Commands come from templates with synonyms ("switch", "button",
"trigger", "pad"; "goal", "target", "objective") and are unique across the batch.

Examples:
    >>> tasks = generate_tasks(3, seed=0)
    >>> len(tasks), len({t.id for t in tasks})
    (3, 3)
    >>> [len(t.commands) for t in tasks], [len(t.held_out) for t in tasks]
    ([20, 20, 20], [6, 6, 6])
    >>> generate_tasks(3, seed=0) == tasks
    True
"""

from __future__ import annotations

import hashlib
import random
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from .dfa import DFA
from .errors import SpecError
from .library.events import GLOBAL_EVENTS, NO_EVENT, SCENARIO_EVENTS
from .library.task import Task, relevant_events

__all__ = ["ProceduralConfig", "generate_tasks", "language_key"]

_COMPLETE = "Task complete"
_FAILED = "Task failed"


@dataclass(frozen=True)
class ProceduralConfig:
    """Settings of the procedural task generator."""

    max_states: int = 12
    """Largest number of states of a task (after minimization by labels)."""
    min_states: int = 3
    """Smallest number of states (the final state included)."""
    max_blocks: int = 4
    """Most top-level blocks in a task's sequence."""
    p_choice: float = 0.15
    """Probability that a block is a choice between two chains."""
    p_parallel: float = 0.3
    """Probability that a block is two chains in parallel (a product)."""
    p_constraint: float = 0.5
    """Probability that a parallel block carries an ordering constraint or a mutex."""
    p_disruption: float = 0.4
    """Probability that a task gets a disruption back-edge."""
    n_commands: int = 20
    """Training commands per task."""
    n_held_out: int = 6
    """Held-out commands per task."""
    max_attempts_factor: int = 50
    """Give up after ``n * max_attempts_factor`` candidates (vocabulary too small)."""


@dataclass(frozen=True)
class _Step:
    event: str


@dataclass(frozen=True)
class _Choice:
    options: tuple[tuple[str, ...], ...]


@dataclass(frozen=True)
class _Parallel:
    chains: tuple[tuple[str, ...], ...]
    constraint: str = "none"  # "none" | "order" | "mutex"


@dataclass
class _Fragment:
    """Local states of one block: moving transitions, labels, the done and failed states."""

    rows: list[dict[int, int]] = field(default_factory=list)
    labels: list[str] = field(default_factory=list)
    done: int = -1
    failed: int | None = None


def generate_tasks(
    n: int,
    *,
    seed: int,
    events: Sequence[str] | None = None,
    disruptions: Sequence[str] | None = None,
    max_states: int | None = None,
    config: ProceduralConfig | None = None,
    progress: bool = False,
) -> list[Task]:
    """``n`` distinct procedural tasks, deterministic in ``seed``.

    Args:
        n: number of tasks.
        seed: seed of the generator; the same arguments give the same tasks.
        events: trigger vocabulary (default: every global event but ``"No event"`` and
            ``"Flag lost"``). The DFAs are over :data:`GLOBAL_EVENTS` when the
            vocabulary is part of it, else over ``("No event", *events, *disruptions)``.
        disruptions: events used only for disruption back-edges (default:
            ``("Flag lost",)`` with the default vocabulary, else none); unused trigger
            events can be disruptions too.
        max_states: overrides ``config.max_states``.
        config: generator settings (:class:`ProceduralConfig`).
        progress: show a progress bar with ETA (needs ``rich``).

    Returns:
        Tasks of family ``"procedural"`` with ids ``procedural/<hash>``, pairwise
        non-equivalent as languages, minimal by labels, each with
        ``config.n_commands`` training and ``config.n_held_out`` held-out commands.

    Raises:
        SpecError: on a bad vocabulary, or when ``n`` distinct tasks cannot be found.

    Examples:
        >>> task = generate_tasks(1, seed=7, events=["a", "b", "c"])[0]
        >>> task.dfa.events[0], task.family
        ('No event', 'procedural')
    """
    from .minimize import minimize

    cfg = config or ProceduralConfig()
    if max_states is not None:
        cfg = ProceduralConfig(**{**cfg.__dict__, "max_states": max_states})
    vocabulary, disrupting, alphabet = _vocabulary(events, disruptions)
    rng = random.Random(seed)
    tasks: list[Task] = []
    seen: set[str] = set()
    seen_structures: set[tuple] = set()  # identical structures compile identically: skip early
    used_commands: set[str] = set()
    attempts = 0
    with _progress(progress, n) as advance:
        while len(tasks) < n:
            attempts += 1
            if attempts > max(100, n * cfg.max_attempts_factor):
                raise SpecError(
                    f"found only {len(tasks)} distinct tasks of {n} in {attempts - 1} tries "
                    f"(vocabulary of {len(vocabulary)} events, max_states={cfg.max_states})"
                )
            blocks, disruption = _draw_structure(rng, vocabulary, disrupting, cfg)
            structure = (tuple(blocks), disruption)
            if structure in seen_structures:
                continue
            seen_structures.add(structure)
            raw = _compile(blocks, disruption, alphabet)
            if raw is None or raw.n_states > 4 * cfg.max_states:
                continue
            dfa = minimize(raw, by="labels")
            if not cfg.min_states <= dfa.n_states <= cfg.max_states:
                continue
            key = language_key(dfa)
            if key in seen:
                continue
            texts = _commands(rng, blocks, disruption, cfg, used_commands)
            if texts is None:
                continue
            seen.add(key)
            used_commands.update(texts[0])
            used_commands.update(texts[1])
            tasks.append(_make_task(dfa, key, texts))
            advance()
    return tasks


def language_key(dfa: DFA) -> str:
    """Hash of the canonical language-minimal form: equal iff the languages are equal.

    Examples:
        >>> a = DFA.from_dict({0: {"x": 1}, 1: {}}, events=["x", "y"], initial=0, accepting=[1])
        >>> b = DFA.from_dict({"p": {"x": "q"}, "q": {"y": "r"}, "r": {"y": "q"}},
        ...                   events=["x", "y"], initial="p", accepting=["q", "r"])
        >>> language_key(a) == language_key(b)
        True
    """
    from .minimize import minimize
    from .ops import canonical

    minimal = canonical(minimize(dfa, by="language"))
    digest = hashlib.sha256()
    digest.update("\x1f".join(minimal.events).encode())
    digest.update(np.ascontiguousarray(minimal.table, dtype=np.int32).tobytes())
    digest.update(np.asarray(sorted(minimal.accepting), dtype=np.int32).tobytes())
    digest.update(str(minimal.initial).encode())
    return digest.hexdigest()


# ------------------------------------------------------------------ structure
def _vocabulary(
    events: Sequence[str] | None, disruptions: Sequence[str] | None
) -> tuple[tuple[str, ...], tuple[str, ...], tuple[str, ...]]:
    """(trigger events, disruption-only events, alphabet of the DFAs)."""
    if events is None:
        vocabulary = tuple(e for e in GLOBAL_EVENTS if e not in (NO_EVENT, "Flag lost"))
        disruptions = ("Flag lost",) if disruptions is None else disruptions
    else:
        vocabulary = tuple(dict.fromkeys(events))
    disrupting = tuple(e for e in dict.fromkeys(disruptions or ()) if e not in vocabulary)
    for e in (*vocabulary, *disrupting):
        if not isinstance(e, str) or not e:
            raise SpecError(f"event names must be non-empty strings, got {e!r}", item=e)
        if e == NO_EVENT:
            raise SpecError(f"{NO_EVENT!r} cannot be a trigger or disruption event", item=e)
    if len(vocabulary) < 2:
        raise SpecError(f"need at least 2 trigger events, got {list(vocabulary)}")
    if set(vocabulary) | set(disrupting) <= set(GLOBAL_EVENTS):
        alphabet = GLOBAL_EVENTS
    else:
        alphabet = (NO_EVENT, *vocabulary, *disrupting)
    return vocabulary, disrupting, alphabet


def _draw_structure(
    rng: random.Random,
    vocabulary: Sequence[str],
    disrupting: Sequence[str],
    cfg: ProceduralConfig,
) -> tuple[list, tuple[str, int, int] | None]:
    """Blocks (each trigger event used once) and an optional ``(event, back_to, until)``."""
    pool = list(vocabulary)
    rng.shuffle(pool)
    blocks: list = []
    budget = cfg.max_states  # a rough bound on top-level states, refined after minimization

    def take(k: int) -> tuple[str, ...] | None:
        if len(pool) < k:
            return None
        return tuple(pool.pop() for _ in range(k))

    for _ in range(rng.randint(1, cfg.max_blocks)):
        kind = rng.random()
        if kind < cfg.p_choice and budget >= 4:
            options = []
            for _ in range(2):
                chain = take(rng.randint(1, 2))
                if chain is None:
                    break
                options.append(chain)
            if len(options) == 2:
                blocks.append(_Choice(tuple(options)))
                budget -= 1 + sum(len(o) - 1 for o in options)
                continue
            pool.extend(e for o in options for e in o)
        elif kind < cfg.p_choice + cfg.p_parallel and budget >= 5:
            chains = [take(rng.randint(1, 2)), take(rng.randint(1, 2))]
            if all(chains):
                constraint = "none"
                if rng.random() < cfg.p_constraint:
                    constraint = rng.choice(("order", "mutex"))
                    if constraint == "order" and len(chains[1]) == 1:
                        constraint = "mutex"  # the same constraint for a one-step chain
                blocks.append(_Parallel(tuple(chains), constraint))
                budget -= len(chains[0]) * len(chains[1]) + len(chains[0]) + len(chains[1])
                continue
            pool.extend(e for c in chains if c for e in c)
        step = take(1)
        if step is None:
            break
        blocks.append(_Step(step[0]))
        budget -= 1
        if budget <= 1:
            break
    disruption = None
    if (pool or disrupting) and blocks and rng.random() < cfg.p_disruption:
        until = rng.randrange(len(blocks))
        back_to = rng.randrange(until + 1)
        if disrupting and (not pool or rng.random() < 0.5):
            event = rng.choice(disrupting)
        else:
            event = pool.pop()
        disruption = (event, back_to, until)
    return blocks, disruption


# ------------------------------------------------------------------ compilation
def _compile(blocks: list, disruption: tuple[str, int, int] | None, alphabet: tuple) -> DFA | None:
    """Glue block fragments into one complete DFA (final ``Task complete``, sink ``Task failed``)."""
    if not blocks:
        return None
    column = {e: i for i, e in enumerate(alphabet)}
    fragments = [_fragment(block, alphabet, column) for block in blocks]
    offsets, total = [], 0
    for frag in fragments:
        offsets.append(total)
        # The done state is the next block's initial state; failures share one sink.
        total += len(frag.rows) - 1 - (frag.failed is not None)
    final, failed = total, total + 1
    n = total + 2
    table = np.tile(np.arange(n, dtype=np.int32)[:, None], (1, len(alphabet)))
    labels: list[str] = [""] * n
    labels[final], labels[failed] = _COMPLETE, _FAILED
    block_states: list[list[int]] = []
    for k, frag in enumerate(fragments):
        next_initial = offsets[k + 1] if k + 1 < len(fragments) else final

        def glob(local: int, k: int = k, frag: _Fragment = frag, nxt: int = next_initial) -> int:
            if local == frag.done:
                return nxt
            if frag.failed is not None and local == frag.failed:
                return failed
            # Local states other than done/failed are numbered before them.
            return (
                offsets[k]
                + local
                - (local > frag.done)
                - (frag.failed is not None and local > frag.failed)
            )

        mine = []
        for local, row in enumerate(frag.rows):
            if local == frag.done or local == frag.failed:
                continue
            q = glob(local)
            mine.append(q)
            labels[q] = frag.labels[local]
            for e, target in row.items():
                table[q, e] = glob(target)
        block_states.append(mine)
    if disruption is not None:
        event, back_to, until = disruption
        target = offsets[back_to]
        e = column[event]
        for k in range(back_to, until + 1):
            for q in block_states[k]:
                if q != target and table[q, e] == q:
                    table[q, e] = target
    if not (table[:failed] == failed).any():  # no constraint: drop the unused failure state
        table = table[:failed]
        labels = labels[:failed]
    return DFA.from_table(
        table, alphabet, initial=0, accepting=[final], states=_unique(labels), labels=labels
    )


def _fragment(block, alphabet: tuple, column: dict[str, int]) -> _Fragment:
    if isinstance(block, _Step):
        return _Fragment(rows=[{column[block.event]: 1}, {}], labels=[_subtask(block.event), ""],
                         done=1)  # fmt: skip
    if isinstance(block, _Choice):
        frag = _Fragment(rows=[{}], labels=[" or ".join(_subtask(o[0]) for o in block.options)])
        tails, index = [], 1
        for option in block.options:
            tails.append(list(range(index, index + len(option) - 1)))
            index += len(option) - 1
        frag.done = index
        frag.rows += [{} for _ in range(index)]
        frag.labels += [""] * index
        for option, tail in zip(block.options, tails, strict=True):
            frag.rows[0][column[option[0]]] = tail[0] if tail else frag.done
            for j, q in enumerate(tail):
                frag.rows[q] = {
                    column[option[j + 1]]: tail[j + 1] if j + 1 < len(tail) else frag.done
                }
                frag.labels[q] = _subtask(option[j + 1])
        return frag
    return _parallel_fragment(block, alphabet, column)


def _parallel_fragment(block: _Parallel, alphabet: tuple, column: dict[str, int]) -> _Fragment:
    from .product import product

    chains = [_chain_dfa(chain, alphabet) for chain in block.chains]
    components = list(chains)
    if block.constraint != "none":
        release, other = block.chains
        forbidden = other[-1] if block.constraint == "order" else other[0]
        components.append(_monitor(release, forbidden, alphabet))
    joint = product(*components, accept="and")
    frag = _Fragment()
    done = failed = None
    for q, name in enumerate(joint.states):
        stages = name[: len(chains)]
        if len(name) > len(chains) and name[-1] == "violated":
            failed = q if failed is None else failed
            label = _FAILED
        elif all(stage == len(chain) for stage, chain in zip(stages, block.chains, strict=True)):
            done = q
            label = ""
        else:
            label = " + ".join(
                _subtask(chain[stage])
                for stage, chain in zip(stages, block.chains, strict=True)
                if stage < len(chain)
            )
        frag.labels.append(label)
        frag.rows.append({int(e): int(t) for e, t in enumerate(joint.table[q]) if int(t) != q})
    # Every violated state is the one failure state of the task.
    frag.done = done
    if failed is not None:
        violated = [q for q, name in enumerate(joint.states) if name[-1] == "violated"]
        for q in range(len(frag.rows)):
            frag.rows[q] = {e: (failed if t in violated else t) for e, t in frag.rows[q].items()}
        for q in violated:
            frag.rows[q] = {}
        # Drop duplicate violated states by renumbering them onto `failed`.
        frag = _drop_states(frag, [q for q in violated if q != failed])
        frag.failed = failed - sum(1 for q in violated if q < failed)
    return frag


def _drop_states(frag: _Fragment, dropped: list[int]) -> _Fragment:
    if not dropped:
        return frag
    gone = set(dropped)
    remap, k = {}, 0
    for q in range(len(frag.rows)):
        if q not in gone:
            remap[q] = k
            k += 1
    out = _Fragment(
        rows=[{e: remap[t] for e, t in row.items()} for q, row in enumerate(frag.rows)
              if q not in gone],
        labels=[label for q, label in enumerate(frag.labels) if q not in gone],
        done=remap[frag.done],
    )  # fmt: skip
    return out


def _chain_dfa(chain: Sequence[str], alphabet: tuple) -> DFA:
    """States ``0..len(chain)``: stage ``i`` waits for ``chain[i]``; the last is accepting."""
    transitions = {i: {event: i + 1} for i, event in enumerate(chain)}
    transitions[len(chain)] = {}
    return DFA.from_dict(transitions, events=alphabet, initial=0, accepting=[len(chain)])


def _monitor(release: Sequence[str], forbidden: str, alphabet: tuple) -> DFA:
    """Follows the ``release`` chain; ``forbidden`` before it ends leads to ``violated``."""
    transitions: dict = {
        i: {event: i + 1, forbidden: "violated"} for i, event in enumerate(release)
    }
    transitions[len(release)] = {}
    transitions["violated"] = {}
    accepting = [q for q in transitions if q != "violated"]
    return DFA.from_dict(transitions, events=alphabet, initial=0, accepting=accepting)


def _unique(labels: Sequence[str]) -> tuple[str, ...]:
    seen: dict[str, int] = {}
    names = []
    for label in labels:
        seen[label] = seen.get(label, 0) + 1
        names.append(label if seen[label] == 1 else f"{label} #{seen[label]}")
    return tuple(names)


def _make_task(dfa: DFA, key: str, texts: tuple[tuple[str, ...], tuple[str, ...]]) -> Task:
    dfa = dfa.replace(states=_unique(dfa.labels))
    moving = relevant_events(dfa)
    scenario = next(
        (s for s in ("multi_room", "retrieve_flag", "search_rescue")
         if set(moving) <= set(SCENARIO_EVENTS[s])),
        "none",
    )  # fmt: skip
    return Task(
        id=f"procedural/{key[:16]}",
        family="procedural",
        scenario=scenario,
        dfa=dfa,
        descriptions=tuple(_describe_state(dfa, q) for q in range(dfa.n_states)),
        commands=texts[0],
        held_out=texts[1],
        relevant_events=moving,
    )


def _describe_state(dfa: DFA, q: int) -> str:
    label = dfa.labels[q]
    moves = [
        f"'{e}' leads to {dfa.states[int(t)]!s}"
        for e, t in zip(dfa.events, dfa.table[q], strict=True)
        if int(t) != q
    ]
    if not moves:
        ending = "accepting, final." if q in dfa.accepting else "absorbing, the task has failed."
        return f"{label}: {ending}"
    return f"{label}: " + "; ".join(moves) + "."


# ------------------------------------------------------------------ language
_SUBTASKS = {
    "Yellow switch": "Press yellow switch",
    "Orange switch": "Press orange switch",
    "Violet switch": "Press violet switch",
    "Red": "Find red flag",
    "Green": "Find green flag",
    "Blue": "Find blue flag",
    "Purple": "Find purple flag",
    "Switch": "Navigate to switch",
    "Flag lost": "Drop flag",
    "Goal": "Go to goal",
    "Target 1 found": "Search for target 1",
    "Target 2 found": "Search for target 2",
    "Target 1 lifted": "Lift target 1",
    "Target 2 lifted": "Lift target 2",
    "Target 1 rescued": "Carry target 1 to bay 1",
    "Target 2 rescued": "Carry target 2 to bay 2",
    "Spotted enemy": "Watch for enemy",
    "Found base": "Search for base",
}

_ACTIONS = {
    "Yellow switch": ("press the yellow switch", "hit the yellow button", "activate the yellow trigger", "step on the yellow pad"),
    "Orange switch": ("press the orange switch", "hit the orange button", "activate the orange trigger", "step on the orange pad"),
    "Violet switch": ("press the violet switch", "hit the violet button", "activate the violet trigger", "step on the violet pad"),
    "Switch": ("reach the switch", "hit the switch", "press the button", "activate the actuator", "step on the pad"),
    "Flag lost": ("drop the flag", "let go of the flag", "release the flag"),
    "Goal": ("reach the goal", "head to the target", "go to the objective", "finish at the goal", "make for the finish"),
    "Spotted enemy": ("spot the enemy", "find an enemy", "sight a hostile"),
    "Found base": ("find the base", "locate the base", "discover home base"),
}  # fmt: skip
for _colour in ("red", "green", "blue", "purple"):
    _ACTIONS[_colour.capitalize()] = (
        f"find the {_colour} flag",
        f"locate the {_colour} flag",
        f"pick up the {_colour} flag",
        f"grab the {_colour} flag",
    )
for _i, _word in ((1, "first"), (2, "second")):
    _ACTIONS[f"Target {_i} found"] = (f"find target {_i}", f"locate the {_word} casualty", f"discover target {_i}")  # fmt: skip
    _ACTIONS[f"Target {_i} lifted"] = (f"lift target {_i}", f"pick up the {_word} casualty", f"raise target {_i} together")  # fmt: skip
    _ACTIONS[f"Target {_i} rescued"] = (f"bring target {_i} to bay {_i}", f"deliver the {_word} casualty to its bay", f"rescue target {_i}")  # fmt: skip

_HAPPENINGS = {
    "Flag lost": ("the flag is lost", "you drop the flag", "the flag gets lost"),
    "Spotted enemy": ("an enemy is spotted", "you see an enemy", "hostiles appear"),
}
_INTROS = (
    "",
    "",
    "Team, ",
    "Robots, ",
    "Everyone: ",
    "Please ",
    "First, ",
    "To begin, ",
    "Step one: ",
)
_THEN = (", then ", ", after that ", ", next ", "; afterwards ", " and then ", ", followed by: ")


def _subtask(event: str) -> str:
    return _SUBTASKS.get(event, f"Achieve {event}")


def _action(rng: random.Random, event: str) -> str:
    options = _ACTIONS.get(event)
    if options is None:
        options = (f"trigger '{event}'", f"achieve '{event}'", f"make '{event}' happen",
                   f"wait for '{event}'")  # fmt: skip
    return rng.choice(options)


def _happening(rng: random.Random, event: str) -> str:
    options = _HAPPENINGS.get(event)
    if options is None:
        if event in _ACTIONS:
            return f"you {_action(rng, event)}"
        options = (f"'{event}' happens", f"'{event}' occurs", f"you see '{event}'")
    return rng.choice(options)


def _chain_phrase(rng: random.Random, chain: Sequence[str]) -> str:
    parts = [_action(rng, e) for e in chain]
    if len(parts) == 1:
        return parts[0]
    return rng.choice((" and then ", ", then ", " before you ")).join(parts)


def _block_phrase(rng: random.Random, block) -> str:
    if isinstance(block, _Step):
        return _action(rng, block.event)
    if isinstance(block, _Choice):
        a, b = (_chain_phrase(rng, o) for o in block.options)
        return rng.choice(
            (f"either {a} or {b}", f"{a}, or alternatively {b}", f"one of two: {a}, or {b}")
        )
    a, b = (_chain_phrase(rng, c) for c in block.chains)
    if block.constraint == "none":
        return rng.choice(
            (f"{a} and {b} in any order", f"both {a} and {b}, whichever comes first",
             f"{a} and, independently, {b}", f"{b} as well as {a}, order does not matter")
        )  # fmt: skip
    other = block.chains[1]
    if block.constraint == "order":
        last = _action(rng, other[-1])
        return rng.choice(
            (f"{a} and {b}, but you must {a} before you {last}",
             f"both {a} and {b}, finishing the first before you {last}",
             f"{b} and {a}, never letting yourselves {last} until you {a}")
        )  # fmt: skip
    start = _action(rng, other[0])
    return rng.choice(
        (f"{a}; only after that may you {b}",
         f"{a} and {b}, but do not {start} until you {a}",
         f"first {a}, and never {start} before that; then {b}")
    )  # fmt: skip


def _command(rng: random.Random, blocks: list, disruption: tuple[str, int, int] | None) -> str:
    phrases = [_block_phrase(rng, b) for b in blocks]
    body = phrases[0]
    for phrase in phrases[1:]:
        body += rng.choice(_THEN) + phrase
    if disruption is not None:
        event, back_to, _ = disruption
        restart = _block_phrase(rng, blocks[back_to])
        body += rng.choice(
            (f"; if {_happening(rng, event)}, go back to {restart}",
             f". Whenever {_happening(rng, event)}, return to {restart}",
             f"; should {_happening(rng, event)}, restart from {restart}")
        )  # fmt: skip
    intro = rng.choice(_INTROS)
    return f"{intro}{body if intro else body[0].upper() + body[1:]}."


def _commands(
    rng: random.Random,
    blocks: list,
    disruption: tuple[str, int, int] | None,
    cfg: ProceduralConfig,
    used: set[str],
) -> tuple[tuple[str, ...], tuple[str, ...]] | None:
    wanted = cfg.n_commands + cfg.n_held_out
    out: dict[str, None] = {}
    for _ in range(wanted * 8):
        text = _command(rng, blocks, disruption)
        if text not in used:
            out[text] = None
            if len(out) == wanted:
                texts = tuple(out)
                return texts[: cfg.n_commands], texts[cfg.n_commands :]
    return None


class _progress:
    """A ``rich`` progress bar with ETA when enabled; a no-op otherwise."""

    def __init__(self, enabled: bool, total: int) -> None:
        self.enabled, self.total = enabled, total
        self._bar = None

    def __enter__(self):
        if not self.enabled:
            return lambda: None
        from rich.progress import Progress

        self._bar = Progress()
        self._bar.__enter__()
        task = self._bar.add_task("imagining tasks", total=self.total)
        return lambda: self._bar.advance(task)

    def __exit__(self, *exc) -> None:
        if self._bar is not None:
            self._bar.__exit__(*exc)
