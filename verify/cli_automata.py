"""``teamdfa show | minimize | product | diff | dot``: the automata commands.

Every command reads automata from spec files (YAML or JSON, :mod:`teamdfa.automata.spec`)
or DFA JSON files (:func:`teamdfa.automata.io.to_json`), told apart by their content, and
takes ``--json`` for machine-readable output. ``diff`` exits like ``diff(1)``: 0 when the
automata are equivalent, 1 when they differ (printing the shortest distinguishing word and
its trace in both machines), 2 on bad input.

Examples:
    >>> import os, tempfile
    >>> from teamdfa.verify.cli import main
    >>> path = os.path.join(tempfile.mkdtemp(), "t.yaml")
    >>> _ = open(path, "w").write('''
    ... events: [Blue, No event]
    ... sequence:
    ...   - {task: find blue flag, until: Blue}
    ...   - {task: goal}
    ... ''')
    >>> main(["diff", path, path])  # doctest: +ELLIPSIS
    /...t.yaml and /...t.yaml are equivalent (language)
    0
    >>> main(["show", path])  # doctest: +ELLIPSIS
    t  (/...t.yaml)
    2 states, 2 events; initial: find blue flag; accepting: goal
    minimal: yes (language), yes (labels)
    <BLANKLINE>
        state           Blue  No event
    ->  find blue flag  goal  .
     *  goal            .     .
    <BLANKLINE>
    (-> initial, * accepting, . stay)
    0
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import textwrap
from collections.abc import Hashable, Sequence
from pathlib import Path
from typing import Any

from teamdfa.automata.dfa import DFA
from teamdfa.automata.errors import SpecError
from teamdfa.automata.spec import TaskSpec, dumps_spec, loads_task_spec, spec_to_dict

from .cli import EXIT_MISMATCH, EXIT_OK, CommandError, emit

__all__ = ["format_table", "read_automaton", "register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``show``, ``minimize``, ``product``, ``diff`` and ``dot`` subcommands."""
    show = subparsers.add_parser(
        "show",
        help="states, events, transition table of an automaton",
        description="Print an automaton: states, events, transition table, initial and "
        "accepting states, whether it is minimal.",
    )
    show.add_argument("spec", metavar="SPEC", help="spec (YAML/JSON) or DFA JSON file")
    _json_flag(show)
    show.set_defaults(handler=_show)

    minimize = subparsers.add_parser(
        "minimize",
        help="the minimal equivalent automaton",
        description="Minimize an automaton (Hopcroft). Prints it, or writes it with -o.",
    )
    minimize.add_argument("spec", metavar="SPEC", help="spec (YAML/JSON) or DFA JSON file")
    minimize.add_argument(
        "--by",
        choices=("language", "labels"),
        default="language",
        help="merge states with equal futures of acceptance (language, default) or of "
        "sub-task labels (labels: keeps every sub-task distinction)",
    )
    _output_flags(minimize)
    _json_flag(minimize)
    minimize.set_defaults(handler=_minimize)

    product = subparsers.add_parser(
        "product",
        help="the synchronous product of two automata",
        description="The reachable product of A and B (alphabets aligned by name; an event "
        "missing from one side leaves it where it is).",
    )
    product.add_argument("a", metavar="A", help="first automaton")
    product.add_argument("b", metavar="B", help="second automaton")
    product.add_argument(
        "--accept",
        choices=("and", "or", "xor", "diff"),
        default="and",
        help="accepting when both accept (and, default), either (or), exactly one (xor), "
        "A but not B (diff)",
    )
    _output_flags(product)
    _json_flag(product)
    product.set_defaults(handler=_product)

    diff = subparsers.add_parser(
        "diff",
        help="are two automata equivalent? the shortest word where they differ",
        description="Compare two automata. Exit 0 when equivalent, 1 when they differ "
        "(printing the shortest distinguishing word and the trace of states in both), "
        "2 on bad input.",
    )
    diff.add_argument("a", metavar="A", help="first automaton")
    diff.add_argument("b", metavar="B", help="second automaton")
    diff.add_argument(
        "--labels",
        action="store_true",
        help="compare the sequences of sub-task labels visited instead of acceptance",
    )
    _json_flag(diff)
    diff.set_defaults(handler=_diff)

    dot = subparsers.add_parser(
        "dot",
        help="Graphviz DOT of an automaton",
        description="Write the automaton as Graphviz DOT to stdout (or -o), or render a PNG "
        "with --png (needs Graphviz `dot` on PATH).",
    )
    dot.add_argument("spec", metavar="SPEC", help="spec (YAML/JSON) or DFA JSON file")
    dot.add_argument("-o", "--output", metavar="OUT", help="write the DOT text to OUT")
    dot.add_argument("--png", metavar="OUT", help="render a PNG to OUT with Graphviz")
    _json_flag(dot)
    dot.set_defaults(handler=_dot)


# ------------------------------------------------------------------------------ reading
def read_automaton(path: str | Path) -> TaskSpec:
    """Read a spec (YAML/JSON) or a DFA JSON file (told apart by content) as a TaskSpec.

    Raises :class:`SpecError` for bad content and :class:`CommandError` for an unreadable
    file.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CommandError(f"no such file: {path}") from None
    except IsADirectoryError:
        raise CommandError(f"{path} is a directory, not an automaton file") from None
    except UnicodeDecodeError as error:
        raise SpecError(f"not UTF-8 text: {error.reason}", source=str(path)) from None
    except OSError as error:
        raise CommandError(f"cannot read {path}: {error.strerror}") from None
    if _is_dfa_json(text):
        from teamdfa.automata.io import from_json

        try:
            dfa = from_json(text, source=str(path))
        except SpecError as error:
            raise error.located(str(path)) from None
        return TaskSpec(dfa=dfa, source=str(path))
    return loads_task_spec(text, source=str(path))


def _is_dfa_json(text: str) -> bool:
    """Whether ``text`` is io.py DFA JSON rather than a spec (which has states as a mapping)."""
    if not text.lstrip().startswith("{"):
        return False
    try:
        data = json.loads(text)
    except (json.JSONDecodeError, RecursionError):
        return False  # the spec reader reports the syntax error with its line
    if not isinstance(data, dict):
        return False
    if "teamdfa" in data:  # the io.py schema: {"teamdfa": "dfa", "version": 1, ...}
        return True
    fmt = data.get("format")
    if isinstance(fmt, str) and fmt.startswith("teamdfa-spec"):
        return False
    return not ("sequence" in data or isinstance(data.get("states"), dict))


def _write(args: argparse.Namespace, spec: TaskSpec) -> str | None:
    """Write ``spec`` to ``args.output`` (spec YAML/JSON by extension, or DFA JSON)."""
    out = args.output
    if out is None:
        return None
    if args.to == "dfa":
        from teamdfa.automata.io import to_json

        text = to_json(spec.dfa)
    else:
        fmt = "json" if out != "-" and Path(out).suffix.lower() == ".json" else "yaml"
        text = dumps_spec(spec, format=fmt)
    if out == "-":
        sys.stdout.write(text if text.endswith("\n") else text + "\n")
        return out
    try:
        Path(out).write_text(text if text.endswith("\n") else text + "\n", encoding="utf-8")
    except OSError as error:
        raise CommandError(f"cannot write {out}: {error.strerror}") from None
    return out


# ------------------------------------------------------------------------------ handlers
def _show(args: argparse.Namespace) -> int:
    from teamdfa.automata.minimize import is_minimal

    spec = read_automaton(args.spec)
    d = spec.dfa
    minimal = {
        "language": bool(is_minimal(d, by="language")),
        "labels": bool(is_minimal(d, by="labels")),
    }

    def text() -> str:
        lines = [_header(spec)]
        lines.append(_summary(d))
        lines.append(
            "minimal: " + ", ".join(f"{'yes' if v else 'no'} ({k})" for k, v in minimal.items())
        )
        lines += ["", format_table(d), "", _legend(d)]
        if spec.descriptions:
            lines += ["", "descriptions:"]
            lines += [f"  {_show_name(q)}: {t}" for q, t in spec.descriptions.items()]
        return "\n".join(lines)

    emit(args, text, {**_dfa_data(spec), "minimal": minimal})
    return EXIT_OK


def _minimize(args: argparse.Namespace) -> int:
    from teamdfa.automata.minimize import minimize

    spec = read_automaton(args.spec)
    small = minimize(spec.dfa, by=args.by)
    kept = {q: t for q, t in spec.descriptions.items() if q in set(small.states)}
    result = TaskSpec(
        dfa=small,
        name=spec.name,
        description=spec.description,
        descriptions=kept,
        source=spec.source,
    )
    if args.output == "-" and not args.json:
        _write(args, result)
        return EXIT_OK
    written = _write(args, result) if args.output != "-" else None

    def text() -> str:
        lines = [f"minimized ({args.by}): {spec.dfa.n_states} -> {small.n_states} states"]
        if written:
            lines.append(f"wrote {written}")
        lines += ["", format_table(small), "", _legend(small)]
        return "\n".join(lines)

    data = {
        "by": args.by,
        "n_states_before": spec.dfa.n_states,
        "n_states_after": small.n_states,
        "output": written,
        **_dfa_data(result),
    }
    emit(args, text, data)
    return EXIT_OK


def _product(args: argparse.Namespace) -> int:
    from teamdfa.automata.product import product

    a, b = read_automaton(args.a), read_automaton(args.b)
    joined = product(a.dfa, b.dfa, accept=args.accept)
    name = f"{a.name or Path(args.a).stem} {args.accept} {b.name or Path(args.b).stem}"
    result = TaskSpec(dfa=joined, name=name)
    if args.output == "-" and not args.json:
        _write(args, result)
        return EXIT_OK
    written = _write(args, result) if args.output != "-" else None

    def text() -> str:
        lines = [
            f"product ({args.accept}) of {args.a} ({a.dfa.n_states} states) and {args.b} "
            f"({b.dfa.n_states} states): {joined.n_states} reachable states"
        ]
        if written:
            lines.append(f"wrote {written}")
        lines += [_summary(joined), "", format_table(joined), "", _legend(joined)]
        return "\n".join(lines)

    emit(args, text, {"accept": args.accept, "output": written, **_dfa_data(result)})
    return EXIT_OK


def _diff(args: argparse.Namespace) -> int:
    from teamdfa.automata.search import explain, find_counterexample

    a, b = read_automaton(args.a), read_automaton(args.b)
    by = "labels" if args.labels else "language"
    word = find_counterexample(a.dfa, b.dfa, by=by)
    only_a = [e for e in a.dfa.events if e not in set(b.dfa.events)]
    only_b = [e for e in b.dfa.events if e not in set(a.dfa.events)]
    data: dict[str, Any] = {
        "equivalent": word is None,
        "by": by,
        "word": None if word is None else list(word),
        "events_only_in_a": only_a,
        "events_only_in_b": only_b,
    }
    trace = None if word is None else explain(a.dfa, b.dfa, word, by=by)
    if trace is not None:
        data["first_difference"] = trace.first_difference
        for key, path, states, labels, accepted in (
            ("a", args.a, trace.states_a, trace.labels_a, trace.accepted_a),
            ("b", args.b, trace.states_b, trace.labels_b, trace.accepted_b),
        ):
            data[key] = {
                "file": path,
                "accepts": accepted,
                "states": [_encode(q) for q in states],
                "labels": [_encode(lab) for lab in labels],
            }

    def text() -> str:
        lines = []
        if only_a or only_b:
            lines.append(
                f"note: events only in {args.a}: {only_a}; only in {args.b}: {only_b} "
                "(a missing event leaves that automaton where it is)"
            )
        if trace is None:
            lines.append(f"{args.a} and {args.b} are equivalent ({by})")
            return "\n".join(lines)
        shown = ", ".join(trace.word) if trace.word else "(the empty word)"
        lines.append(f"{args.a} and {args.b} differ ({by})")
        lines.append(f"shortest distinguishing word ({len(trace.word)} events): {shown}")
        sides = (
            (args.a, trace.states_a, trace.labels_a, trace.accepted_a),
            (args.b, trace.states_b, trace.labels_b, trace.accepted_b),
        )
        width = max(len(args.a), len(args.b))
        for path, states, _, accepted in sides:
            verdict = "accepts" if accepted else "rejects"
            lines.append(f"  {path:<{width}}  {verdict}: {_format_trace(trace.word, states)}")
        if args.labels:
            step = trace.first_difference
            lines.append(f"sub-task labels visited (first difference after {step} events):")
            for path, _, labels, _ in sides:
                lines.append(f"  {path:<{width}}  " + " > ".join(_show_name(x) for x in labels))
        return "\n".join(lines)

    emit(args, text, data)
    return EXIT_OK if word is None else EXIT_MISMATCH


def _dot(args: argparse.Namespace) -> int:
    from teamdfa.automata.io import to_dot

    spec = read_automaton(args.spec)
    text = to_dot(spec.dfa)
    written = []
    if args.output:
        try:
            Path(args.output).write_text(text, encoding="utf-8")
        except OSError as error:
            raise CommandError(f"cannot write {args.output}: {error.strerror}") from None
        written.append(args.output)
    if args.png:
        _render_png(text, args.png)
        written.append(args.png)
    if written and not args.json:
        sys.stdout.write("".join(f"wrote {path}\n" for path in written))
        return EXIT_OK
    emit(args, text, {"dot": text, "written": written})
    return EXIT_OK


def _render_png(text: str, out: str) -> None:
    exe = shutil.which("dot")
    if exe is None:
        raise CommandError(
            "--png needs Graphviz `dot` on PATH (e.g. apt-get install graphviz); "
            "without it, write DOT text with -o and render it elsewhere"
        )
    try:
        run = subprocess.run(
            [exe, "-Tpng", "-o", out],
            input=text,
            text=True,
            capture_output=True,
            timeout=60,
            check=False,
        )
    except (OSError, subprocess.TimeoutExpired) as error:
        raise CommandError(f"Graphviz `dot` failed: {error}") from None
    if run.returncode != 0:
        first = (run.stderr.strip().splitlines() or ["no message"])[0]
        raise CommandError(f"Graphviz `dot` failed: {first}")


# ---------------------------------------------------------------------------- formatting
def format_table(d: DFA) -> str:
    """The transition table as aligned text: one row per state, one column per event.

    ``->`` marks the initial state, ``*`` accepting states, ``.`` a self-loop; a ``label``
    column appears when some label differs from its state name.

    Examples:
        >>> d = DFA.from_dict({"s": {"a": "t"}, "t": {}}, events=["a", "b"], initial="s",
        ...                   accepting=["t"])
        >>> print(format_table(d))
            state  a  b
        ->  s      t  .
         *  t      .  .
    """
    names = [_show_name(q) for q in d.states]
    with_labels = any(lab != q for q, lab in zip(d.states, d.labels, strict=True))
    header = ["    ", "state", *(["label"] if with_labels else []), *d.events]
    rows = [header]
    for q, name in enumerate(names):
        mark = ("->" if q == d.initial else " ") + ("*" if q in d.accepting else " ")
        mark = f"{mark:<3} "
        cells = [mark, name, *([_show_name(d.labels[q])] if with_labels else [])]
        cells += ["." if int(t) == q else names[int(t)] for t in d.table[q]]
        rows.append(cells)
    widths = [max(len(c) for c in column) for column in zip(*rows, strict=True)]
    return "\n".join(
        (row[0] + "  ".join(f"{c:<{w}}" for c, w in zip(row[1:], widths[1:], strict=True))).rstrip()
        for row in rows
    )


def _legend(d: DFA) -> str:
    return "(-> initial, * accepting, . stay)"


def _header(spec: TaskSpec) -> str:
    title = spec.name or Path(spec.source or "automaton").stem
    head = f"{title}  ({spec.source})" if spec.source else title
    if spec.description:
        head += "\n" + textwrap.fill(
            spec.description, width=96, initial_indent="  ", subsequent_indent="  "
        )
    return head


def _summary(d: DFA) -> str:
    accepting = ", ".join(_show_name(d.states[q]) for q in sorted(d.accepting)) or "none"
    return (
        f"{d.n_states} states, {d.n_events} events; initial: {_show_name(d.initial_name)}; "
        f"accepting: {accepting}"
    )


def _show_name(name: Hashable) -> str:
    if isinstance(name, tuple):
        return "(" + ", ".join(_show_name(n) for n in name) + ")"
    return str(name)


def _encode(name: Hashable) -> Any:
    if isinstance(name, tuple):
        return [_encode(n) for n in name]
    if isinstance(name, str | int | float | bool) or name is None:
        return name
    return str(name)


def _dfa_data(spec: TaskSpec) -> dict[str, Any]:
    """JSON-ready description of an automaton: the plain spec plus the full table."""
    d = spec.dfa
    data = {
        "name": spec.name,
        "source": spec.source,
        "n_states": d.n_states,
        "events": list(d.events),
        "states": [_encode(q) for q in d.states],
        "labels": [_encode(lab) for lab in d.labels],
        "initial": _encode(d.initial_name),
        "accepting": [_encode(d.states[q]) for q in sorted(d.accepting)],
        "table": d.table.tolist(),
    }
    data["spec"] = spec_to_dict(spec)
    return data


def _format_trace(word: Sequence[str], states: Sequence[Hashable]) -> str:
    parts = [_show_name(states[0])]
    for event, state in zip(word, states[1:], strict=True):
        parts.append(f"--{event}--> {_show_name(state)}")
    return " ".join(parts)


def _json_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="machine-readable output")


def _output_flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "-o",
        "--output",
        metavar="OUT",
        help="write the result to OUT: a spec (YAML, or JSON for .json), or DFA JSON with "
        "--to dfa; '-' prints it to stdout",
    )
    parser.add_argument(
        "--to",
        choices=("spec", "dfa"),
        default="spec",
        help="file kind for -o: spec (default) or DFA JSON (teamdfa.automata.io)",
    )
