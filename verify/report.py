"""Verification results: per-task verdicts and the library report, as JSON, Markdown and PNGs.

A :class:`TaskVerdict` records what every check of :mod:`teamdfa.verify.checks` found for
one task (extraction + equivalence, the bounded exhaustive check, the statistical check
with its PAC bound, long sequences, robustness figures), the counterexample that failed
the task with both label traces (the spec's and the GRU's, replayed in float64), and
the time taken. A :class:`VerificationReport` gathers the verdicts of a library into one
table, written as Markdown and JSON, with side-by-side pictures of the spec and the
extracted automaton where they differ (:func:`draw_side_by_side`, matplotlib only:
a layered layout, no Graphviz needed).

Examples:
    >>> cx = Counterexample(word=("Blue",), found_by="bounded", spec_labels=("find", "carry"),
    ...                     gru_labels=("find", "find"), first_difference=1,
    ...                     replay_confirmed=True)
    >>> v = TaskVerdict(task_id="T0", status="mismatch", spec_states=2, counterexample=cx)
    >>> v.equivalent
    False
    >>> report = VerificationReport(model="m", verdicts=(v,))
    >>> report.all_verified, report.counts()
    (False, {'verified': 0, 'mismatch': 1, 'inconclusive': 0})
    >>> "| T0 | no |" in report.to_markdown()
    True
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Hashable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from teamdfa.automata.dfa import DFA

__all__ = [
    "BoundedResult",
    "Counterexample",
    "EquivalenceResult",
    "LongResult",
    "ParaphraseResult",
    "RobustnessResult",
    "StatisticalResult",
    "TaskVerdict",
    "VerificationReport",
    "draw_side_by_side",
]

Status = Literal["verified", "mismatch", "inconclusive"]

#: How a dropped event (an all-zero input vector) is written in a word.
DROPPED = "(dropped)"


@dataclass(frozen=True)
class Counterexample:
    """A word on which the GRU's sub-task trace and the spec's differ.

    Attributes:
        word: the letters fed after the leading ``"No event"`` step; a simultaneous
            letter is written ``"A & B"``, a dropped event ``"(dropped)"``.
        found_by: the check that found it: ``"equivalence"``, ``"bounded"``,
            ``"statistical"``, ``"long"``, ``"drop"`` or ``"paraphrase"``.
        spec_labels: the spec's ``len(word) + 1`` labels (initial first).
        gru_labels: the GRU's ``len(word) + 1`` decoded labels on the same word, from the
            float64 replay on the raw model (``model.forward``), unbatched.
        first_difference: the first step where they differ (0 = the initial step), or
            ``None`` when the replay agrees with the spec along the whole word.
        replay_confirmed: whether the float64 replay reproduces the difference. A
            counterexample from extraction that does not replay is an extraction bug.
        command: the command text the GRU ran with, where known.
    """

    word: tuple[str, ...]
    found_by: str
    spec_labels: tuple[str, ...]
    gru_labels: tuple[str, ...]
    first_difference: int | None
    replay_confirmed: bool
    command: str | None = None

    def format(self) -> str:
        """A step table: event, spec label, GRU label, ``*`` at the first difference."""
        lines = [
            f"word ({len(self.word)} events, found by {self.found_by}): "
            + (" . ".join(self.word) if self.word else "(empty)")
        ]
        width = max((len(s) for s in self.spec_labels), default=4)
        for i, (s, g) in enumerate(zip(self.spec_labels, self.gru_labels, strict=True)):
            event = "No event" if i == 0 else self.word[i - 1]
            mark = "*" if i == self.first_difference else " "
            lines.append(f"{mark} {i:>3}  {event:<18} spec: {s:<{width}}  gru: {g}")
        lines.append(
            "replay on the raw GRU (float64): "
            + ("reproduces the difference" if self.replay_confirmed else "does NOT reproduce it")
        )
        return "\n".join(lines)


@dataclass(frozen=True)
class EquivalenceResult:
    """Extraction of a DFA from the GRU, then the DFA algebra's equivalence with the spec.

    Attributes:
        method: extraction method (``"cluster"``, ``"lstar"``).
        extracted_states: states of the extracted DFA (minimized by labels).
        equivalent: whether the extracted DFA is label-equivalent to the spec.
        counterexample: the shortest distinguishing word, replayed on the GRU (``None``
            when equivalent).
        spurious: whether that word does NOT replay on the GRU (an extraction bug).
        queries: membership/step queries the extraction made, where reported.
        seconds: wall time.
        error: why extraction failed, if it did (then ``equivalent`` is False).
    """

    method: str
    extracted_states: int | None
    equivalent: bool
    counterexample: Counterexample | None = None
    spurious: bool = False
    queries: int | None = None
    seconds: float = 0.0
    error: str | None = None


@dataclass(frozen=True)
class BoundedResult:
    """Every word up to ``depth`` run on the GRU (prefix-shared batches) against the spec.

    Attributes:
        depth: the maximal word length checked (all shorter lengths included).
        letters: size of the input alphabet the words are drawn from.
        words_covered: number of words of length 1..depth covered (``sum letters^k``):
            each was either run or reached a (spec state, GRU state) pair already run
            with at least as many steps to go (identical float64 hidden state: same
            future, exactly).
        gru_steps: GRU steps actually computed.
        passed: whether no covered word differs (up to ``depth``, or to where the search
            stopped at a failure).
        first_failing_word: the shortest (then least in alphabet order) failing word.
        seconds: wall time.
    """

    depth: int
    letters: int
    words_covered: int
    gru_steps: int
    passed: bool
    first_failing_word: tuple[str, ...] | None = None
    seconds: float = 0.0


@dataclass(frozen=True)
class StatisticalResult:
    """``m`` random words and the PAC bound they give.

    If all ``m`` i.i.d. words from the distribution agree, then with confidence
    ``1 - delta`` the probability that a word drawn from the *same distribution*
    exposes a difference is at most ``epsilon = ln(1 / delta) / m`` (since
    ``(1 - epsilon)^m <= exp(-epsilon m) = delta``). Nothing is claimed for other
    distributions, longer words, or letters the distribution never draws.

    Attributes:
        samples: ``m``.
        epsilon, delta: the PAC bound.
        distribution: a description of the word distribution.
        passed: whether every word agreed.
        failures: how many of the ``m`` words disagreed somewhere.
        seconds: wall time.
    """

    samples: int
    epsilon: float
    delta: float
    distribution: str
    passed: bool
    failures: int = 0
    seconds: float = 0.0


@dataclass(frozen=True)
class LongResult:
    """Random words ``factor`` times the training length (state drift).

    Attributes:
        factor, length: the multiple and the word length.
        samples: number of words.
        agreement: fraction of words whose whole trace agrees.
        step_agreement: fraction of steps whose label agrees.
        first_failure_step: earliest step at which some word first differed.
        seconds: wall time.
    """

    factor: int
    length: int
    samples: int
    agreement: float
    step_agreement: float
    first_failure_step: int | None = None
    seconds: float = 0.0


@dataclass(frozen=True)
class ParaphraseResult:
    """One held-out paraphrase run on the statistical words: does it map to the spec?"""

    command: str
    agreement: float
    """Fraction of the words whose whole trace agrees with the spec."""
    maps_to_spec: bool
    """Whether every word agreed (and the bounded check at the robustness depth passed)."""


@dataclass(frozen=True)
class RobustnessResult:
    """Figures that are reported but gate the verdict only with ``require_robustness``.

    Attributes:
        drop_probability: probability that each event of a word is dropped (all-zero
            input; the spec's semantics: no transition).
        drop_samples, drop_agreement: words tried and fraction whose trace agrees.
        paraphrases: one entry per held-out paraphrase.
    """

    drop_probability: float = 0.0
    drop_samples: int = 0
    drop_agreement: float | None = None
    paraphrases: tuple[ParaphraseResult, ...] = ()

    @property
    def paraphrase_accuracy(self) -> float | None:
        """Fraction of held-out paraphrases that map to the spec."""
        if not self.paraphrases:
            return None
        return sum(p.maps_to_spec for p in self.paraphrases) / len(self.paraphrases)


@dataclass(frozen=True)
class TaskVerdict:
    """Everything verification found for one task; see the module docstring.

    Attributes:
        task_id: the task's id (or spec name/file).
        status: ``"verified"`` (every gating check passed), ``"mismatch"`` (a
            counterexample confirmed by the float64 replay on the GRU) or
            ``"inconclusive"`` (no confirmed counterexample, but a check could not
            pass: a spurious extraction counterexample, an extraction error).
        spec_states: states of the spec, minimized by labels.
        extracted_states: states of the extracted DFA (``None`` if not extracted).
        methods: the checks run, in order.
        counterexample: the counterexample that failed the task (the first check that
            found one, in the order of ``methods``), or ``None``.
        equivalence, bounded, statistical: results of those checks (``None`` if off).
        long: one result per long-sequence factor.
        robustness: paraphrase and event-drop figures.
        sampling_only: True when the pass rests on sampling alone (no extraction and
            no bounded check): the verdict is then only the PAC statement.
        notes: anything the reader must know (an extraction bug, a sampling-only pass).
        seconds: wall time for the task.
        spec: the spec DFA (for pictures; not serialized).
        extracted: the extracted DFA (for pictures; not serialized).
    """

    task_id: str
    status: Status
    spec_states: int
    extracted_states: int | None = None
    methods: tuple[str, ...] = ()
    counterexample: Counterexample | None = None
    equivalence: EquivalenceResult | None = None
    bounded: BoundedResult | None = None
    statistical: StatisticalResult | None = None
    long: tuple[LongResult, ...] = ()
    robustness: RobustnessResult | None = None
    sampling_only: bool = False
    notes: tuple[str, ...] = ()
    seconds: float = 0.0
    spec: DFA | None = field(default=None, compare=False, repr=False)
    extracted: DFA | None = field(default=None, compare=False, repr=False)

    @property
    def equivalent(self) -> bool:
        """Whether the task verified."""
        return self.status == "verified"

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (the DFAs are left out; labels are strings)."""
        out = {
            f.name: _plain(getattr(self, f.name))
            for f in dataclasses.fields(self)
            if f.name not in ("spec", "extracted")
        }
        out["equivalent"] = self.equivalent
        if self.robustness is not None:
            out["robustness"]["paraphrase_accuracy"] = self.robustness.paraphrase_accuracy
        return out

    def summary_row(self) -> list[str]:
        """The cells of this task's row in the Markdown table."""
        cx = self.counterexample
        cx_text = "-"
        if cx is not None:
            word = " . ".join(cx.word) if cx.word else "(empty)"
            cx_text = f"`{word}` ({cx.found_by}{'' if cx.replay_confirmed else ', NOT replayed'})"
        depth = "-" if self.bounded is None else str(self.bounded.depth)
        stat = "-"
        if self.statistical is not None:
            s = self.statistical
            stat = f"{s.samples} (eps={s.epsilon:.2g}, delta={s.delta:g})"
        size = "-" if self.extracted_states is None else str(self.extracted_states)
        answer = {"verified": "yes", "mismatch": "no", "inconclusive": "no (inconclusive)"}
        if self.sampling_only and self.equivalent:
            answer_text = "yes (sampling only)"
        else:
            answer_text = answer[self.status]
        return [
            self.task_id,
            answer_text,
            f"{size} / {self.spec_states}",
            cx_text,
            depth,
            stat,
            f"{self.seconds:.2f}",
        ]


@dataclass(frozen=True)
class VerificationReport:
    """The verdict of a whole library for one model.

    Attributes:
        model: the model (its folder or a description).
        verdicts: one per task, in order.
        config: the :class:`~teamdfa.verify.checks.VerifyConfig` used, as a dict.
        seconds: total wall time.
        pictures: PNG files written by :meth:`write` (spec vs extracted where they differ).
    """

    model: str
    verdicts: tuple[TaskVerdict, ...]
    config: dict[str, Any] = field(default_factory=dict)
    seconds: float = 0.0
    pictures: tuple[str, ...] = ()

    @property
    def all_verified(self) -> bool:
        """Whether every task verified (the CI gate: exit 0 only then)."""
        return all(v.equivalent for v in self.verdicts)

    def counts(self) -> dict[str, int]:
        """Number of tasks per status."""
        out = {"verified": 0, "mismatch": 0, "inconclusive": 0}
        for v in self.verdicts:
            out[v.status] += 1
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict."""
        return {
            "schema": "teamdfa.verification/1",
            "model": self.model,
            "all_verified": self.all_verified,
            "counts": self.counts(),
            "seconds": self.seconds,
            "config": _plain(self.config),
            "pictures": list(self.pictures),
            "tasks": [v.to_dict() for v in self.verdicts],
        }

    def to_json(self, indent: int | None = 2) -> str:
        """The report as JSON (strict: non-finite numbers become null)."""
        return json.dumps(self.to_dict(), indent=indent, allow_nan=False)

    def to_markdown(self) -> str:
        """The report as Markdown: the table per task, then each counterexample's trace."""
        counts = self.counts()
        lines = [
            f"# Verification of `{self.model}`",
            "",
            f"**{'VERIFIED' if self.all_verified else 'NOT VERIFIED'}**: "
            f"{counts['verified']} of {len(self.verdicts)} tasks verified, "
            f"{counts['mismatch']} mismatched, {counts['inconclusive']} inconclusive "
            f"({self.seconds:.1f} s).",
            "",
            "| task | equivalent | extracted / spec states | counterexample | depth "
            "| samples (PAC) | seconds |",
            "|---|---|---|---|---|---|---|",
        ]
        for v in self.verdicts:
            lines.append("| " + " | ".join(_cell(c) for c in v.summary_row()) + " |")
        details = [
            v for v in self.verdicts if v.counterexample or v.notes or v.long or v.statistical
        ]
        if any(v.statistical for v in self.verdicts):
            lines += [
                "",
                "Statistical check: a pass bounds (PAC, eps = ln(1/delta) / m) the probability "
                "of a difference on words from the stated distribution only.",
            ]
        for v in details:
            lines += ["", f"## {v.task_id}: {v.status}", ""]
            for note in v.notes:
                lines.append(f"- {note}")
            if v.statistical is not None:
                s = v.statistical
                lines.append(
                    f"- statistical: {s.samples} words, {s.failures} failing; eps={s.epsilon:.3g} "
                    f"at delta={s.delta:g}; words: {s.distribution}"
                )
            if v.bounded is not None:
                b = v.bounded
                if b.passed:
                    reach = f"all {b.words_covered} words up to length {b.depth} agree"
                else:
                    n = len(b.first_failing_word)
                    reach = (
                        f"all {b.words_covered} words up to length {n - 1} agree, a word of "
                        f"length {n} fails (depth {b.depth})"
                    )
                lines.append(f"- bounded: {reach}; {b.letters} letters, {b.gru_steps} GRU steps")
            for r in v.long:
                lines.append(
                    f"- {r.factor}x training length ({r.length} steps, {r.samples} words): "
                    f"{r.agreement:.1%} of words, {r.step_agreement:.2%} of steps agree"
                )
            if v.robustness is not None:
                rb = v.robustness
                if rb.drop_agreement is not None:
                    lines.append(
                        f"- event drop p={rb.drop_probability:g}: {rb.drop_agreement:.1%} of "
                        f"{rb.drop_samples} words agree"
                    )
                if rb.paraphrases:
                    lines.append(
                        f"- held-out paraphrases mapping to the spec: {rb.paraphrase_accuracy:.0%}"
                        f" of {len(rb.paraphrases)}"
                    )
            if v.counterexample is not None:
                lines += ["", "```", v.counterexample.format(), "```"]
        if self.pictures:
            lines += ["", "## Spec vs extracted automata", ""]
            lines += [f"![{Path(p).stem}]({Path(p).name})" for p in self.pictures]
        return "\n".join(lines) + "\n"

    def write(self, folder: str | Path, *, pictures: bool = True) -> VerificationReport:
        """Write ``report.md``, ``report.json`` and (``pictures``) one PNG per task whose
        extracted automaton differs from its spec; returns the report with ``pictures``."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        written: list[str] = []
        if pictures:
            for v in self.verdicts:
                if v.spec is None or v.extracted is None or v.equivalent:
                    continue
                path = folder / (_file_stem(v.task_id) + ".png")
                word = v.counterexample.word if v.counterexample else None
                draw_side_by_side(v.spec, v.extracted, path, title=v.task_id, word=word)
                written.append(str(path))
        report = dataclasses.replace(self, pictures=tuple(written))
        (folder / "report.json").write_text(report.to_json() + "\n", encoding="utf-8")
        (folder / "report.md").write_text(report.to_markdown(), encoding="utf-8")
        return report


# ------------------------------------------------------------------------- drawing
def draw_side_by_side(
    spec: DFA,
    extracted: DFA,
    path: str | Path,
    *,
    title: str = "",
    word: Sequence[str] | None = None,
    max_states: int = 40,
) -> Path:
    """Draw ``spec`` (left) and ``extracted`` (right) into one PNG.

    An automaton with more than ``max_states`` states (a GRU whose extraction did not
    collapse) is not drawn: its panel says how many states it has.

    A layered layout: states by breadth-first depth from the initial state (columns),
    parallel edges merged with their events listed, self-loops summarized under the
    state; the path of ``word`` (a counterexample) is drawn in red in both.

    Examples:
        >>> import tempfile, os
        >>> a = DFA.from_dict({"go": {"a": "done"}, "done": {}}, events=["a", "b"], initial="go")
        >>> b = DFA.from_dict({"go": {"b": "done"}, "done": {}}, events=["a", "b"], initial="go")
        >>> path = draw_side_by_side(a, b, os.path.join(tempfile.mkdtemp(), "d.png"), word=["a"])
        >>> path.stat().st_size > 1000
        True
    """
    try:
        from matplotlib.figure import Figure
    except ImportError as error:  # pragma: no cover - matplotlib is a dependency
        raise ImportError("drawing automata needs matplotlib: pip install matplotlib") from error
    path = Path(path)
    # Extents in data units (see _draw), then 0.75 inch per unit: text stays legible.
    machines = (spec, extracted)
    drawn = [d.n_states <= max_states for d in machines]
    widths = [
        _DX * (len(_layers(d)) + 0.2) if ok else 2 * _DX
        for d, ok in zip(machines, drawn, strict=True)
    ]
    heights = [
        _DY * max(len(layer) for layer in _layers(d)) + 1.4 if ok else 2.0
        for d, ok in zip(machines, drawn, strict=True)
    ]
    inch = 0.75
    if sum(widths) <= 40:  # side by side
        figure = Figure(figsize=(inch * sum(widths) + 0.5, inch * max(heights) + 1.2))
        axes = figure.subplots(1, 2, gridspec_kw={"width_ratios": widths})
    else:  # wide automata: spec above, extracted below
        figure = Figure(figsize=(inch * max(widths) + 0.5, inch * sum(heights) + 1.6))
        axes = figure.subplots(2, 1, gridspec_kw={"height_ratios": heights})
    for ax, d, name, ok in zip(axes, machines, ("spec", "extracted"), drawn, strict=True):
        if ok:
            _draw(ax, d, word)
        else:
            ax.text(
                0.5,
                0.5,
                f"{d.n_states} states: too many to draw",
                ha="center",
                va="center",
                transform=ax.transAxes,
            )
            ax.set_axis_off()
        ax.set_title(f"{name} ({d.n_states} states)")
    if title:
        figure.suptitle(title)
    figure.savefig(path, dpi=72, bbox_inches="tight")
    return path


#: Layout: column and row spacing (data units), edge curvature, and the data-units ratio
#: of a column gap to a row gap on the page (to place labels at the curves' midpoints).
_DX, _DY, _RAD, _ASPECT = 3.0, 2.0, 0.2, 1.0


def _layers(d: DFA) -> list[list[int]]:
    depth = {d.initial: 0}
    order = [d.initial]
    for q in order:
        for target in d.table[q].tolist():
            if target not in depth:
                depth[target] = depth[q] + 1
                order.append(target)
    layers: list[list[int]] = [[] for _ in range(max(depth.values()) + 1)]
    for q in order:
        layers[depth[q]].append(q)
    return layers


def _draw(ax, d: DFA, word: Sequence[str] | None) -> None:
    layers = _layers(d)
    position: dict[int, tuple[float, float]] = {}
    for x, layer in enumerate(layers):
        for y, q in enumerate(layer):
            position[q] = (_DX * x, _DY * ((len(layer) - 1) / 2 - y))
    highlighted: set[tuple[int, int]] = set()
    if word is not None:
        q = d.initial
        lookup = {e: i for i, e in enumerate(d.events)}
        for event in word:
            if event not in lookup:
                break
            target = int(d.table[q, lookup[event]])
            highlighted.add((q, target))
            q = target
    for q, (x, y) in position.items():
        groups: dict[int, list[str]] = {}
        for e, target in enumerate(d.table[q].tolist()):
            groups.setdefault(target, []).append(d.events[e])
        for target, events in groups.items():
            red = (q, target) in highlighted
            colour = "tab:red" if red else "0.3"
            if target == q:
                text = f"loop: {len(events)} events" if len(events) > 3 else ", ".join(events)
                ax.text(x, y - 0.35, text, ha="center", va="top", fontsize=7, color=colour)
                continue
            if target not in position:
                continue
            tx, ty = position[target]
            ax.annotate(
                "",
                xy=(tx, ty),
                xytext=(x, y),
                arrowprops={
                    "arrowstyle": "->",
                    "color": colour,
                    "lw": 2.0 if red else 1.0,
                    "shrinkA": 22,
                    "shrinkB": 22,
                    "connectionstyle": f"arc3,rad={_RAD}",
                },
            )
            label = ", ".join(events) if len(events) <= 3 else f"{len(events)} events"
            # The midpoint of matplotlib's arc3 curve: chord middle + rad/2 * (dy, -dx).
            lx = (x + tx) / 2 + 0.5 * _RAD * (ty - y) * _ASPECT
            ly = (y + ty) / 2 - 0.5 * _RAD * (tx - x) / _ASPECT
            ax.text(
                lx,
                ly,
                label,
                ha="center",
                va="center",
                fontsize=7,
                color=colour,
                bbox={"boxstyle": "square,pad=0.1", "fc": "white", "ec": "none"},
            )
    for q, (x, y) in position.items():
        name = _short(d.states[q])
        label = _short(d.labels[q])
        text = name if label == name else f"{name}\n[{label}]"
        style = {"boxstyle": "round", "fc": "white", "ec": "black"}
        if q in d.accepting:
            style["lw"] = 2.5
        if q == d.initial:
            style["fc"] = "#dde8ff"
        ax.text(x, y, text, ha="center", va="center", fontsize=8, bbox=style)
    xs = [p[0] for p in position.values()]
    ys = [p[1] for p in position.values()]
    ax.set_xlim(min(xs) - 0.6 * _DX, max(xs) + 0.6 * _DX)
    ax.set_ylim(min(ys) - 0.8, max(ys) + 0.6)
    ax.set_aspect("equal")
    ax.set_axis_off()


def _short(value: Hashable, limit: int = 22) -> str:
    text = str(value)
    return text if len(text) <= limit else text[: limit - 1] + "…"


# ------------------------------------------------------------------------- helpers
def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {
            f.name: _plain(getattr(value, f.name))
            for f in dataclasses.fields(value)
            if f.name not in ("spec", "extracted")
        }
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple | set | frozenset):
        return [_plain(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if value is None or isinstance(value, str | int | float | bool):
        return value
    if hasattr(value, "item"):
        return value.item()
    return str(value)


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _file_stem(task_id: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in task_id) or "task"
