"""The public extraction entry: ``extract_dfa(model, command_embedding, method=...)``.

For one command embedding, extract a DFA over the task's event alphabet from the distiller
GRU, by clustering its reachable hidden states (:mod:`.cluster`) or by query learning
(L*, :mod:`.lstar`). Both return the same value: a
:class:`~teamdfa.automata.dfa.DFA` whose events are the alphabet's symbol names, whose
states are ``0..n-1`` in canonical breadth-first order and whose labels are the decoded
sub-task names, minimal by labels (Moore equivalence), so ``teamdfa diff`` and
:func:`teamdfa.automata.search.find_counterexample` apply directly.

Accepting states: a GRU has no acceptance, only labels. With ``accepting_labels``, a state
accepts iff its label is one of them; else, with a spec, iff every spec state it meets on a
common word (in the reachable product) accepts; otherwise no state accepts. Compare extracted DFAs
with specs by labels (:class:`~.sul.SpecOracle` ignores acceptance).

Examples:
    >>> from teamdfa.automata.dfa import DFA
    >>> from teamdfa.extract.compile import compile_dfa
    >>> spec = DFA.from_dict({"find": {"Blue": "carry"}, "carry": {"Switch": "goal",
    ...                       "Lost": "find"}, "goal": {}},
    ...                      events=["Blue", "Switch", "Lost", "No event"], initial="find",
    ...                      accepting=["goal"])
    >>> result = extract_dfa(compile_dfa(spec), method="lstar", spec=spec)
    >>> result.exact, result.dfa.n_states, sorted(result.dfa.accepting)
    (True, 3, [2])
    >>> result.dfa.run_labels(["Blue", "Lost", "Blue", "Switch"])
    ('find', 'carry', 'find', 'carry', 'goal')
    >>> extract_dfa(compile_dfa(spec), spec=spec, seed=3).dfa == result.dfa
    True
"""

from __future__ import annotations

import time
from collections.abc import Hashable, Iterable, Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Literal

import numpy as np
import torch
from teamdfa.automata.dfa import DFA, Word
from teamdfa.automata.minimize import minimize

from .cluster import Conflict, cluster_extract
from .lstar import lstar_extract
from .sul import ExtractionError, GRUSystem, SpecOracle, Symbol, _with_self_loops

__all__ = [
    "Conflict",
    "ExtractionConfig",
    "ExtractionError",
    "ExtractionResult",
    "extract_dfa",
]

Method = Literal["cluster", "lstar"]


@dataclass(frozen=True)
class ExtractionConfig:
    """Settings of DFA extraction (both methods)."""

    method: Method = "cluster"
    """``"cluster"`` (explore + k-means per label + refine + minimize) or ``"lstar"``."""
    seed: int = 0
    """Seed of k-means (the extracted DFA should not depend on it)."""
    merge_distance: float = 1e-3
    """Hidden states this close (Euclidean) with the same decoded label are one state
    (exploration dedup and the abstraction oracle's part radius). A trained GRU's states
    drift, so its exploration does not close; the cluster method's budget then goes to
    the least-drifted words first (see :func:`~.cluster.explore`)."""
    max_states: int = 2000
    """Budget of distinct hidden states explored (then nearest-state closure)."""
    max_depth: int | None = None
    """Cluster exploration: access words of at most this length (``None``: no limit)."""
    clusters_per_label: int = 8
    """Cluster method: k-means clusters per decoder-label group (over-clustering); 1: the
    label groups themselves, refined by the explored transitions (no seed dependence)."""
    conflict_tolerance: float = 0.05
    """Cluster method: split a cluster on an event unless ``>= 1 - tolerance`` of its
    members agree on the successor (0 = until unanimous); the rest are reported conflicts
    (majority votes). The default absorbs a trained GRU's rare flips on far-drifted
    states; a cluster of fewer than 20 members still splits on any disagreement."""
    confirm: bool = True
    """L*: after the spec finds no counterexample, confirm with the abstraction oracle."""
    max_rounds: int = 50
    """L*: at most this many equivalence queries."""
    max_rows: int = 256
    """L*: stop (``closed=False``) once a hypothesis has more states than this."""
    dtype: str = "float64"
    """GRU arithmetic: ``"float64"`` (verdicts are replayed in float64) or ``"float32"``."""

    def __post_init__(self) -> None:
        if self.method not in ("cluster", "lstar"):
            raise ExtractionError(f"method must be 'cluster' or 'lstar', got {self.method!r}")
        if self.dtype not in ("float64", "float32"):
            raise ExtractionError(f"dtype must be 'float64' or 'float32', got {self.dtype!r}")
        if self.merge_distance < 0 or self.max_states < 1 or self.clusters_per_label < 1:
            raise ExtractionError(
                "need merge_distance >= 0, max_states >= 1 and clusters_per_label >= 1"
            )
        if not 0.0 <= self.conflict_tolerance < 0.5:
            raise ExtractionError(
                f"conflict_tolerance must be in [0, 0.5), got {self.conflict_tolerance}"
            )


@dataclass
class ExtractionResult:
    """An extracted DFA and how it was obtained.

    Attributes:
        dfa: the extracted DFA (labels = sub-task names; see the module doc for accepting).
        method: ``"cluster"`` or ``"lstar"``.
        n_hidden_states_explored: distinct hidden states (clustering: explored
            representatives; L*: parts of the abstraction oracle's last exploration).
        n_clusters: clustering: clusters after refinement, before minimization; L*: rows
            of the final observation table.
        purity: clustering only: fraction of explored states whose extracted state is the
            majority one of their reference state (the spec's state on their access word
            when a spec is given, else the extracted DFA's); ``None`` for L*.
        non_unanimous_fraction: clustering only: fraction of (cluster, event) transitions
            decided by a non-unanimous vote; ``None`` for L*.
        membership_queries: words asked from the GRU (batched words count one each).
        gru_steps: GRU cell steps computed.
        seconds: wall-clock time of the extraction.
        conflicts: clustering: transitions decided by majority (with their votes).
        closed: whether the exploration (clustering) / abstraction oracle (L*) closed
            within its budget; when False the DFA is a bounded approximation.
        exact: with a spec: whether the DFA equals the spec minimized by labels (same
            labels on every word, same number of states); else ``None``.
        spec_counterexample: with a spec: the shortest word where they differ, else None.
        spec_disagreements: L*: spec counterexamples on which the GRU agreed with the
            hypothesis (the GRU differs from its spec there).
        rounds: L*: equivalence queries.
        config: the settings used.
    """

    dfa: DFA
    method: str
    n_hidden_states_explored: int
    n_clusters: int
    purity: float | None
    non_unanimous_fraction: float | None
    membership_queries: int
    gru_steps: int
    seconds: float
    conflicts: list[Conflict] = field(default_factory=list)
    closed: bool | None = None
    exact: bool | None = None
    spec_counterexample: Word | None = None
    spec_disagreements: list[Word] = field(default_factory=list)
    rounds: int = 0
    config: ExtractionConfig = field(default_factory=ExtractionConfig)

    def summary(self) -> str:
        """A few human-readable lines."""
        lines = [
            f"method {self.method}: {self.dfa.n_states} states, {self.dfa.n_events} events, "
            f"{self.seconds:.2f} s, {self.membership_queries} queries, {self.gru_steps} GRU steps",
            f"explored {self.n_hidden_states_explored} hidden states, {self.n_clusters} "
            f"{'clusters' if self.method == 'cluster' else 'table rows'}, closed={self.closed}",
        ]
        if self.purity is not None:
            lines.append(
                f"purity {self.purity:.3f}, non-unanimous transitions "
                f"{self.non_unanimous_fraction:.3f}, conflicts {len(self.conflicts)}"
            )
        if self.exact is not None:
            lines.append(
                "exact: equals the spec" if self.exact
                else f"NOT the spec: first difference on {list(self.spec_counterexample or ())}"
            )  # fmt: skip
        for word in self.spec_disagreements[:3]:
            lines.append(f"GRU disagrees with the spec on {list(word)}")
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready fields (the DFA as :func:`teamdfa.automata.io.to_json` text)."""
        from teamdfa.automata.io import to_json

        data = {k: v for k, v in self.__dict__.items() if k not in ("dfa", "config", "conflicts")}
        data["dfa"] = to_json(self.dfa)
        data["config"] = asdict(self.config)
        data["conflicts"] = [asdict(c) for c in self.conflicts]
        return data


def extract_dfa(
    model_or_system: torch.nn.Module | GRUSystem,
    command_embedding: np.ndarray | torch.Tensor | None = None,
    *,
    method: Method | None = None,
    spec: DFA | None = None,
    alphabet: Sequence[Symbol] | None = None,
    seed: int | None = None,
    accepting_labels: Iterable[Hashable] | None = None,
    tokens: np.ndarray | torch.Tensor | None = None,
    token_mask: np.ndarray | torch.Tensor | None = None,
    config: ExtractionConfig | None = None,
    **settings: Any,
) -> ExtractionResult:
    """Extract the DFA a distiller GRU implements for one command.

    Args:
        model_or_system: a :class:`~teamdfa.extract.model.Distiller` or a ready
            :class:`~.sul.GRUSystem` (then the command arguments are ignored).
        command_embedding: ``(embed_dim,)`` embedding of the command (``None``: zeros,
            for models that ignore the command, e.g. one compiled DFA).
        method: ``"cluster"`` or ``"lstar"`` (overrides ``config.method``).
        spec: a reference DFA: L* asks it equivalence queries; both methods report
            ``exact`` / ``spec_counterexample`` against it; its accepting labels give the
            accepting states. Its labels must be sub-task names of the model.
        alphabet: symbols to extract over (event names, or sets of names fed together);
            default: every model event, ``"No event"`` included.
        seed: k-means seed (overrides ``config.seed``).
        accepting_labels: sub-task names whose states accept (default: from the spec).
        tokens, token_mask: token embeddings for a ``"tokens"`` command encoder.
        config: an :class:`ExtractionConfig`; ``**settings`` override its fields.

    Returns:
        An :class:`ExtractionResult`; deterministic for a given seed.

    Raises:
        ExtractionError: bad settings, unknown events, or spec labels that are not the
            model's sub-tasks.
    """
    config = config or ExtractionConfig()
    overrides = dict(settings)
    if method is not None:
        overrides["method"] = method
    if seed is not None:
        overrides["seed"] = seed
    try:
        config = replace(config, **overrides)
    except TypeError as error:
        raise ExtractionError(f"unknown extraction setting: {error}") from None
    started = time.perf_counter()
    if isinstance(model_or_system, GRUSystem):
        system = model_or_system
    else:
        system = GRUSystem(
            model_or_system,
            command_embedding,
            tokens=tokens,
            token_mask=token_mask,
            dtype=torch.float64 if config.dtype == "float64" else torch.float32,
            alphabet=alphabet,
        )
    if spec is not None:
        unknown = sorted({str(x) for x in spec.labels} - set(system.subtasks), key=str)
        if unknown:
            raise ExtractionError(
                f"spec labels {unknown} are not sub-tasks of the model (relabel the spec "
                f"with the model's sub-task names, e.g. the state descriptions)"
            )
    queries0, steps0 = system.query_count, system.step_count
    if config.method == "cluster":
        outcome = cluster_extract(
            system,
            seed=config.seed,
            merge_distance=config.merge_distance,
            max_states=config.max_states,
            max_depth=config.max_depth,
            clusters_per_label=config.clusters_per_label,
            conflict_tolerance=config.conflict_tolerance,
        )
        dfa = outcome.dfa
        ex = outcome.exploration
        result = ExtractionResult(
            dfa=dfa,
            method="cluster",
            n_hidden_states_explored=int(ex.labels.size),
            n_clusters=outcome.n_clusters,
            purity=None,
            non_unanimous_fraction=outcome.non_unanimous_fraction,
            membership_queries=0,
            gru_steps=0,
            seconds=0.0,
            conflicts=outcome.conflicts,
            closed=ex.closed,
            config=config,
        )
        reference = _reference_states(spec, system, ex) if spec is not None else None
        result.purity = _purity(outcome.state_of, reference, dfa, ex)
    else:
        outcome = lstar_extract(
            system,
            spec=spec,
            confirm=config.confirm,
            merge_distance=config.merge_distance,
            max_states=config.max_states,
            max_rounds=config.max_rounds,
            max_rows=config.max_rows,
        )
        dfa = outcome.dfa
        result = ExtractionResult(
            dfa=dfa,
            method="lstar",
            n_hidden_states_explored=outcome.abstraction_states,
            n_clusters=outcome.n_rows,
            purity=None,
            non_unanimous_fraction=None,
            membership_queries=0,
            gru_steps=0,
            seconds=0.0,
            closed=outcome.abstraction_closed if outcome.converged else False,
            spec_disagreements=outcome.spec_disagreements,
            rounds=outcome.rounds,
            config=config,
        )
    if accepting_labels is None and spec is not None:
        dfa = dfa.replace(accepting=_accepting_from_spec(dfa, spec))
        result.dfa = dfa
    elif accepting_labels is not None:
        wanted = {str(x) for x in accepting_labels}
        dfa = dfa.replace(
            accepting=frozenset(q for q, x in enumerate(dfa.labels) if str(x) in wanted)
        )
        result.dfa = dfa
    if spec is not None:
        result.spec_counterexample = SpecOracle(spec).find_counterexample(dfa)
        result.exact = result.spec_counterexample is None and (
            dfa.n_states == _minimal_spec(spec, dfa.events).n_states
        )
    result.membership_queries = system.query_count - queries0
    result.gru_steps = system.step_count - steps0
    result.seconds = time.perf_counter() - started
    return result


# ------------------------------------------------------------------------ helpers
def _aligned_spec(spec: DFA, events: Sequence[str]) -> DFA:
    """The spec over exactly ``events`` (unknown events self-loop), labels as strings,
    no accepting states."""
    from teamdfa.automata.ops import restrict

    unknown = [e for e in events if e not in spec.events]
    if unknown:
        spec = _with_self_loops(spec, unknown)
    spec = restrict(spec, events)
    order = [spec.event_index(e) for e in events]
    return spec.replace(
        table=spec.table[:, order],
        events=tuple(events),
        labels=tuple(str(x) for x in spec.labels),
        accepting=frozenset(),
    )


def _accepting_from_spec(dfa: DFA, spec: DFA) -> frozenset[int]:
    """States of ``dfa`` that meet only accepting spec states on common words."""
    from teamdfa.automata.product import product

    aligned = _aligned_spec(spec, dfa.events).replace(
        states=tuple(range(spec.n_states)), accepting=spec.accepting
    )
    pairs = product(dfa.replace(labels=None), aligned.replace(labels=None)).states
    accepting = set(range(dfa.n_states))
    for q, p in pairs:
        if p not in spec.accepting:
            accepting.discard(q)
    met = {q for q, _ in pairs}
    return frozenset(accepting & met)


def _minimal_spec(spec: DFA, events: Sequence[str]) -> DFA:
    return minimize(_aligned_spec(spec, events), by="labels")


def _reference_states(spec: DFA, system: GRUSystem, ex) -> np.ndarray:
    """The spec's (minimized) state on each explored representative's access word."""
    reference_dfa = _minimal_spec(spec, system.events)
    reached = np.empty(ex.parent.size, dtype=np.int64)
    reached[0] = reference_dfa.initial
    for i in range(1, ex.parent.size):
        reached[i] = reference_dfa.table[reached[ex.parent[i]], ex.access_symbol[i]]
    return reached


def _purity(state_of: np.ndarray, reference: np.ndarray | None, dfa: DFA, ex) -> float:
    """Cluster purity of the extracted-state assignment against the reference states."""
    if reference is None:
        reference = np.empty(ex.parent.size, dtype=np.int64)
        reference[0] = dfa.initial
        for i in range(1, ex.parent.size):
            reference[i] = dfa.table[reference[ex.parent[i]], ex.access_symbol[i]]
    total = 0
    for state in np.unique(state_of):
        members = reference[state_of == state]
        total += int(np.bincount(members - members.min()).max())
    return total / max(1, state_of.size)
