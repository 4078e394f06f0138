"""Unbounded certificates: the GRU equals its spec on every word of every length.

For one task (command fixed) and its spec DFA over the input letters, a certificate is a
finite set of boxes ("regions") of hidden space, each tagged with a spec state, such that

1. the initial hidden state (``x_init`` after the command with ``"No event"``) lies in a
   region of the initial spec state;
2. for every region ``R`` of state ``q`` and every letter ``a`` (each model event one-hot,
   and the multi-hot vectors of events fired together where the task allows them, and the
   all-zero input of a dropped event if asked), a sound enclosure of the GRU step's image of
   ``R`` lies inside one region of state ``delta(q, a)``;
3. the decoder's argmax is ``q``'s sub-task on all of every region of ``q``, with a positive
   margin.

By induction the hidden state after any word lies in a region of the spec state the word
reaches, so the GRU's sub-task trace equals the spec's on every word, of any length. The
enclosures come from :mod:`teamdfa.verify._bounds` (interval arithmetic and zonotopes with
DeepZ relaxations, intersected; float64 with rounding margins for the evaluation precision).

The search (:func:`certify_task`) grows the regions from the hidden states the GRU visits
(random words, grouped by the *spec* state reached, clustered into tight boxes): every
image not inside a region of its target state enlarges the nearest one (with overshoot) or
starts a new one, until nothing changes (a fixed point: the certificate) or a region loses
its decoder margin, or a limit is hit; the failing spec state and letter are reported.
A mismatch already visible on the sampled words fails at once with the word.

A quantized state (:attr:`~teamdfa.extract.model.DistillerConfig.state_levels` ``> 0``)
makes the GRU a finite-state machine, and the search exact: regions are single grid points
(zero width), found by breadth-first search from the initial point, each step's enclosure
rounded like the model (a point unless a pre-rounding value lies within the enclosure's
rounding error of a threshold: then "rounding threshold"). The search either closes (the
reachable points, every one decoding right: the certificate) or reaches a point that
decodes wrong, and then the word that reached it is a counterexample of the model (not of
the bounds); ``max_counterexamples`` collects several for the next fine-tune.

The language side: a ball of radius ``r`` (L2 or L_inf) around the command embedding,
pushed through the command MLP (exact dual-norm bound on the first layer, intervals after),
makes the projected command a box; the same search with that box certifies that *every*
command within ``r`` maps to the same automaton. :func:`certify_task` reports the largest
``r`` found (bisection) with its own regions.

:func:`check_certificate` re-checks a certificate from its JSON and the weights alone, in a
separate short code path: hash, shapes, table, every containment, every decoder margin, the
initial state, and (given a spec) the table against the spec.

Examples:
    >>> from teamdfa.automata.dfa import DFA
    >>> from teamdfa.extract.compile import compile_dfa
    >>> spec = DFA.from_dict({"find": {"Blue": "carry"}, "carry": {"Switch": "goal"},
    ...                       "goal": {}}, events=["Blue", "Switch", "No event"],
    ...                      initial="find")
    >>> cfg = CertifyConfig(sample_words=50, sample_length=10, max_radius=0.5, radius_steps=2)
    >>> result = certify_task(compile_dfa(spec), spec, None, cfg)
    >>> result.certified, result.regions >= 3, result.radius
    (True, True, 0.5)
    >>> check_certificate(result.certificate, compile_dfa(spec), spec=spec).valid
    True
    >>> wrong = spec.replace(table=[[1, 0, 0], [1, 0, 1], [2, 2, 2]])
    >>> failed = certify_task(compile_dfa(wrong), spec, None, cfg)
    >>> failed.certified, failed.failure.reason
    (False, 'mismatch')
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from teamdfa.automata.dfa import DFA

from ._bounds import (
    UNIT_ROUNDOFF,
    CellWeights,
    decoder_margins,
    interval_step,
    mlp_bounds,
    zonotope_step,
)

__all__ = [
    "CERTIFICATE_FORMAT",
    "Certificate",
    "CertificateError",
    "CertifyConfig",
    "CertifyResult",
    "CheckResult",
    "Failure",
    "RegionSet",
    "certify_task",
    "check_certificate",
    "load_certificate",
    "weights_sha256",
]

CERTIFICATE_FORMAT = "teamdfa.certificate/1"
NO_EVENT = "No event"


class CertificateError(ValueError):
    """A malformed certificate file or bad input to certification (names the problem)."""


@dataclass(frozen=True)
class CertifyConfig:
    """Settings of :func:`certify_task`."""

    method: Literal["interval", "zonotope", "both"] = "both"
    """Enclosure of one GRU step: intervals, zonotopes, or both intersected (tightest)."""
    precision: Literal["float64", "float32"] = "float64"
    """Evaluation precision the certificate covers (rounding margins use its roundoff)."""
    simultaneous: Literal["none", "sequential"] = "none"
    """Letters: ``"none"`` one event per step; ``"sequential"`` also sets of events fired
    together (a set's spec semantics: its events in the spec's alphabet order)."""
    simultaneous_events: tuple[tuple[str, ...], ...] = ()
    """The sets for ``"sequential"``; empty: every pair of the spec's relevant events."""
    include_drop: bool = False
    """Also certify the all-zero input (a dropped event; the spec does not move)."""
    sample_words: int = 200
    """Random words run to collect visited hidden states (the seeds of the regions)."""
    sample_length: int = 30
    """Length of each random word."""
    relevant_weight: float = 0.5
    """Probability that a sampled letter is one that moves the spec (else uniform)."""
    cluster_radius: float = 0.05
    """Visited states of one spec state closer than this (L_inf) share a seed region."""
    seed_margin: float = 1e-3
    """Absolute margin around each seed box and each new region."""
    merge_distance: float = 0.2
    """An image this close (L_inf growth needed) to a region of its target state enlarges
    it; a farther one starts a new region."""
    growth: float = 0.5
    """Overshoot when a region is enlarged: each bound moves ``(1 + growth)`` times the
    distance needed (speeds up the fixed point, like a widening)."""
    max_regions: int = 400
    """Most regions in total (then: not certified, 'too many regions')."""
    max_regions_per_state: int = 48
    """Most regions per spec state (beyond, images always enlarge the nearest)."""
    max_sweeps: int = 300
    """Most passes over the changed regions."""
    max_counterexamples: int = 1
    """A quantized state: the search goes on past a grid point that decodes wrong (not
    stepping from it) until it has this many counterexample words, all of them in
    :attr:`CertifyResult.counterexamples` (training data for the next fine-tune)."""
    max_grid_points: int = 5000
    """A quantized state (``state_levels > 0``): its regions are single grid points (no
    margin, no merging: a box around two grid points would straddle a rounding threshold);
    the most points in total, in place of ``max_regions`` and ``max_regions_per_state``."""
    time_limit_s: float = 10.0
    """Wall-clock budget of the whole task (nominal certificate, then the radius search)."""
    radius: bool = True
    """Search the largest certified radius around the command embedding."""
    radius_norm: Literal["l2", "linf"] = "l2"
    """Norm of the embedding ball."""
    max_radius: float = 1.0
    """Largest radius tried (the radius reported is at most this)."""
    radius_steps: int = 8
    """Certification attempts of the radius search (halving, then bisection)."""
    seed: int = 0
    """Seed of the sampled words."""

    def __post_init__(self) -> None:
        if self.method not in ("interval", "zonotope", "both"):
            raise CertificateError(f"unknown method {self.method!r}")
        if self.precision not in UNIT_ROUNDOFF:
            raise CertificateError(f"precision must be one of {sorted(UNIT_ROUNDOFF)}")
        if self.radius_norm not in ("l2", "linf"):
            raise CertificateError(f"radius_norm must be 'l2' or 'linf', got {self.radius_norm!r}")
        for name in ("sample_words", "sample_length", "max_regions", "max_sweeps",
                     "max_grid_points", "max_counterexamples"):  # fmt: skip
            if getattr(self, name) < 1:
                raise CertificateError(f"CertifyConfig.{name} must be >= 1")
        if self.max_radius < 0 or self.time_limit_s <= 0:
            raise CertificateError("need max_radius >= 0 and time_limit_s > 0")
        object.__setattr__(
            self, "simultaneous_events", tuple(tuple(s) for s in self.simultaneous_events)
        )


# -------------------------------------------------------------------- results
@dataclass(frozen=True)
class Failure:
    """Why a certificate was not found.

    Attributes:
        reason: ``"mismatch"`` (a sampled word already disagrees with the spec, or, for a
            quantized state, a word reaches a grid point that decodes wrong),
            ``"decoder margin"`` (an image region cannot keep its sub-task),
            ``"rounding threshold"`` (quantized state: an image may round either way),
            ``"too many regions"``, ``"no fixed point"`` (sweep limit), ``"time limit"``,
            ``"no sub-task"`` (the model lacks a state's sub-task).
        state, event: the spec state and letter whose step could not be closed.
        target: the successor spec state.
        word: for ``"mismatch"``: the shortest failing sampled word (quantized state: the
            word of the search, which reaches the wrong grid point).
        message: one line for people.
    """

    reason: str
    state: str | None = None
    event: str | None = None
    target: str | None = None
    word: tuple[str, ...] | None = None
    message: str = ""


@dataclass
class RegionSet:
    """Regions with their transitions and margins (one block of a certificate).

    Attributes:
        lo, hi: ``(K, H)`` box bounds; ``state``: ``(K,)`` spec state of each box.
        initial_region: the box holding the initial hidden state.
        transitions: ``(K, L)`` box that contains the image of box ``k`` under letter ``l``.
        containment: ``(K, L)`` the smallest slack of that containment (>= 0).
        decoder: ``(K,)`` decoder margin of each box (> 0).
        initial_margin: slack of the initial state's enclosure in its box.
    """

    lo: np.ndarray
    hi: np.ndarray
    state: np.ndarray
    initial_region: int
    transitions: np.ndarray
    containment: np.ndarray
    decoder: np.ndarray
    initial_margin: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "state": self.state.tolist(),
            "lo": self.lo.tolist(),
            "hi": self.hi.tolist(),
            "initial_region": int(self.initial_region),
            "initial_margin": float(self.initial_margin),
            "transitions": self.transitions.tolist(),
            "containment_margins": self.containment.tolist(),
            "decoder_margins": self.decoder.tolist(),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> RegionSet:
        try:
            return cls(
                lo=np.asarray(data["lo"], dtype=np.float64),
                hi=np.asarray(data["hi"], dtype=np.float64),
                state=np.asarray(data["state"], dtype=np.int64),
                initial_region=int(data["initial_region"]),
                transitions=np.asarray(data["transitions"], dtype=np.int64),
                containment=np.asarray(data["containment_margins"], dtype=np.float64),
                decoder=np.asarray(data["decoder_margins"], dtype=np.float64),
                initial_margin=float(data["initial_margin"]),
            )
        except (KeyError, TypeError, ValueError) as error:
            raise CertificateError(f"malformed regions block: {error}") from error

    def sizes(self, n_states: int) -> dict[str, Any]:
        """Region counts and widths: per state count, max and mean L_inf width."""
        widths = (self.hi - self.lo).max(1) if len(self.lo) else np.zeros(0)
        return {
            "regions": len(self.lo),
            "per_state": np.bincount(self.state, minlength=n_states).tolist(),
            "max_width": float(widths.max(initial=0.0)),
            "mean_width": float(widths.mean()) if widths.size else 0.0,
        }


@dataclass
class Certificate:
    """A certificate (see the module docstring); JSON with :meth:`to_json`.

    Attributes:
        task_id: the task.
        weights_sha256: :func:`weights_sha256` of the model it is for.
        precision, method: evaluation precision covered; step enclosure used.
        model_events: the model's input events (columns of the letter vectors).
        letters: letter names; ``letter_vectors`` ``(L, E)`` their 0/1 input vectors.
        states: spec state names (``str``); ``initial``: initial state index.
        table: ``(n_states, L)`` spec successors on each letter.
        classes: the model sub-task (class name) each spec state must decode to.
        command_embedding: ``(embed_dim,)`` the command (``None``: zeros).
        tokens, token_mask: token embeddings of a ``"tokens"`` command encoder, if any.
        command: the command text, if known.
        command_sha256: as read from JSON (checked against the embedding).
        state_levels: the model's state grid (:attr:`DistillerConfig.state_levels`; 0:
            continuous): the step the enclosures were computed for.
        regions: the nominal regions (the command itself).
        radius: the certified embedding radius (0: only the command itself).
        radius_norm: ``"l2"`` or ``"linf"``.
        radius_regions: the regions for every command within ``radius`` (or ``None``).
    """

    task_id: str
    weights_sha256: str
    precision: str
    method: str
    model_events: tuple[str, ...]
    letters: tuple[str, ...]
    letter_vectors: np.ndarray
    states: tuple[str, ...]
    initial: int
    table: np.ndarray
    classes: tuple[str, ...]
    command_embedding: np.ndarray | None
    regions: RegionSet
    radius: float = 0.0
    radius_norm: str = "l2"
    radius_regions: RegionSet | None = None
    tokens: np.ndarray | None = None
    token_mask: np.ndarray | None = None
    command: str | None = None
    command_sha256: str | None = None
    state_levels: int = 0

    def to_dict(self) -> dict[str, Any]:
        embedding = self.command_embedding
        return {
            "format": CERTIFICATE_FORMAT,
            "task_id": self.task_id,
            "weights_sha256": self.weights_sha256,
            "state_levels": int(self.state_levels),
            "precision": self.precision,
            "method": self.method,
            "model_events": list(self.model_events),
            "letters": list(self.letters),
            "letter_vectors": self.letter_vectors.tolist(),
            "spec": {
                "states": list(self.states),
                "initial": int(self.initial),
                "table": self.table.tolist(),
                "classes": list(self.classes),
            },
            "command": {
                "text": self.command,
                "embedding": None if embedding is None else embedding.tolist(),
                "sha256": None if embedding is None else _array_sha256(embedding),
                "tokens": None if self.tokens is None else self.tokens.tolist(),
                "token_mask": None if self.token_mask is None else self.token_mask.tolist(),
            },
            "regions": self.regions.to_dict(),
            "radius": {
                "radius": float(self.radius),
                "norm": self.radius_norm,
                "regions": None if self.radius_regions is None else self.radius_regions.to_dict(),
            },
        }

    def to_json(self) -> str:
        """The certificate as JSON text (floats round-trip exactly)."""
        return json.dumps(self.to_dict())

    def save(self, path: str | Path) -> Path:
        """Write the JSON to ``path``; returns it."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(self.to_json())
        return path

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Certificate:
        """Parse a certificate dict (raises :class:`CertificateError` naming the problem)."""
        if not isinstance(data, Mapping) or data.get("format") != CERTIFICATE_FORMAT:
            found = data.get("format") if isinstance(data, Mapping) else type(data).__name__
            raise CertificateError(f"not a certificate: format {found!r}, expected "
                                   f"{CERTIFICATE_FORMAT!r}")  # fmt: skip
        try:
            spec, command, radius = data["spec"], data["command"], data["radius"]
            embedding = command.get("embedding")
            tokens = command.get("tokens")
            mask = command.get("token_mask")
            return cls(
                task_id=str(data["task_id"]),
                weights_sha256=str(data["weights_sha256"]),
                precision=str(data["precision"]),
                method=str(data["method"]),
                model_events=tuple(data["model_events"]),
                letters=tuple(data["letters"]),
                letter_vectors=np.asarray(data["letter_vectors"], dtype=np.float64),
                states=tuple(str(s) for s in spec["states"]),
                initial=int(spec["initial"]),
                table=np.asarray(spec["table"], dtype=np.int64),
                classes=tuple(spec["classes"]),
                command_embedding=None if embedding is None else np.asarray(embedding, float),
                regions=RegionSet.from_dict(data["regions"]),
                radius=float(radius["radius"]),
                radius_norm=str(radius["norm"]),
                radius_regions=None
                if radius.get("regions") is None
                else RegionSet.from_dict(radius["regions"]),
                tokens=None if tokens is None else np.asarray(tokens, dtype=np.float64),
                token_mask=None if mask is None else np.asarray(mask, dtype=bool),
                command=command.get("text"),
                command_sha256=command.get("sha256"),
                state_levels=int(data.get("state_levels", 0)),
            )
        except (KeyError, TypeError, ValueError, AttributeError) as error:
            raise CertificateError(f"malformed certificate: {error!r}") from error


def load_certificate(path: str | Path) -> Certificate:
    """Read a certificate JSON file (never unpickles)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise CertificateError(f"no certificate file at {path}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise CertificateError(f"{path}: not valid JSON ({error})") from error
    return Certificate.from_dict(data)


@dataclass
class CertifyResult:
    """The outcome of :func:`certify_task` for one task.

    Attributes:
        task_id: the task.
        certified: a certificate was found (and re-checked by :func:`check_certificate`).
        certificate: the certificate, or ``None``.
        failure: why not, or ``None``.
        regions: number of nominal regions; ``sizes``: their counts and widths.
        min_decoder_margin, min_containment_margin: the certificate's tightest margins.
        radius: largest certified embedding radius (``None``: not searched / not certified).
        radius_norm: its norm.
        radius_failure: why the next larger radius failed (or ``None``).
        sweeps: passes of the nominal search; seconds, radius_seconds: wall time.
        method: the enclosure used.
        counterexamples: words on which the GRU decodes another sub-task than the spec
            (the failing sampled word; for a quantized state, also every word of the search
            that reached a wrong grid point, up to ``max_counterexamples``).
        expansion: local expansion at sampled visited states (``None`` when the sampled
            words already failed, and for a quantized state, whose step is piecewise
            constant): ``pairs`` (visited state, letter that keeps the spec
            state) examined, ``median_rho`` the median spectral radius of the GRU step's
            Jacobian there, ``at_least_one`` the share with spectral radius >= 1 (where
            the step expands, no region of any shape (box, zonotope, polytope) closes
            around that point by contraction: such a model certifies only with regions
            large enough for the nonlinearities to bound the growth);
            ``median_box_growth`` the median largest row sum of ``|J|`` (the factor by
            which one step widens a small box, to first order: above 1, boxes must grow
            or change shape), and the letter with the largest median of it
            (``worst_letter``, ``worst_letter_box_growth``).
    """

    task_id: str
    certified: bool
    certificate: Certificate | None
    failure: Failure | None
    regions: int = 0
    sizes: dict[str, Any] = field(default_factory=dict)
    min_decoder_margin: float | None = None
    min_containment_margin: float | None = None
    radius: float | None = None
    radius_norm: str = "l2"
    radius_failure: Failure | None = None
    sweeps: int = 0
    seconds: float = 0.0
    radius_seconds: float = 0.0
    method: str = "both"
    expansion: dict[str, Any] | None = None
    counterexamples: list[tuple[str, ...]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (the certificate itself is saved separately)."""
        out = {
            k: v
            for k, v in dataclasses.asdict(self).items()
            if k not in ("certificate", "failure", "radius_failure")
        }
        out["failure"] = None if self.failure is None else dataclasses.asdict(self.failure)
        out["radius_failure"] = (
            None if self.radius_failure is None else dataclasses.asdict(self.radius_failure)
        )
        return out

    def summary(self) -> str:
        """One line: certified (regions, radius) or not (the failing state and event)."""
        if self.certified:
            radius = (
                "" if self.radius is None else f", radius {self.radius:.3g} ({self.radius_norm})"
            )
            return (f"certified: {self.regions} regions, max width "
                    f"{self.sizes.get('max_width', 0):.3g}{radius}")  # fmt: skip
        f = self.failure
        line = f"not certified: {f.reason} at state {f.state!r} on {f.event!r} ({f.message})"
        e = self.expansion
        if e is not None and e["at_least_one"] > 0:
            line += (f"; the step expands (spectral radius of its Jacobian >= 1) at "
                     f"{e['at_least_one']:.0%} of the sampled visited states and letters")  # fmt: skip
        if e is not None and e["worst_letter"] is not None and e["worst_letter_box_growth"] > 1:
            line += (f"; one step widens a small box {e['worst_letter_box_growth']:.1f}x "
                     f"under {e['worst_letter']!r} (median)")  # fmt: skip
        return line


@dataclass(frozen=True)
class CheckResult:
    """The outcome of :func:`check_certificate`.

    Attributes:
        valid: every check passed.
        problems: one line per failed check (empty when valid).
        regions: regions checked (nominal + radius block).
        min_decoder_margin, min_containment_margin: recomputed tightest margins.
        radius: the radius whose block was checked (0 if none).
    """

    valid: bool
    problems: tuple[str, ...]
    regions: int
    min_decoder_margin: float
    min_containment_margin: float
    radius: float = 0.0


# ------------------------------------------------------------------------ search
def certify_task(
    model,
    task,
    command_embedding=None,
    cfg: CertifyConfig | None = None,
    *,
    task_id: str | None = None,
    command: str | None = None,
    tokens=None,
    token_mask=None,
    state_texts: Sequence[str] | None = None,
) -> CertifyResult:
    """Search a certificate that ``model`` under one command implements a task's spec.

    Args:
        model: a :class:`~teamdfa.extract.model.Distiller` (any dtype; float64 inside).
        task: a library :class:`~teamdfa.automata.library.Task`, a spec ``TaskSpec`` or a
            :class:`DFA`.
        command_embedding: ``(embed_dim,)`` the command's embedding (``None``: zeros).
        cfg: settings.
        task_id, command: names for the result and the certificate.
        tokens, token_mask: token embeddings for a ``"tokens"`` command encoder.
        state_texts: the sub-task sentence of each spec state (default: the task's
            descriptions), to match the classes of a model trained on dataset D.

    Returns:
        The :class:`CertifyResult`; a returned certificate has passed
        :func:`check_certificate`.
    """
    cfg = cfg or CertifyConfig()
    start = time.perf_counter()
    deadline = start + cfg.time_limit_s
    spec, task_id = _spec_of(task, task_id)
    texts = _state_texts(task, spec) if state_texts is None else tuple(state_texts)
    letters = _letters(spec, model, cfg, texts)
    cell = CellWeights.from_model(model)
    u = UNIT_ROUNDOFF[cfg.precision]
    embedding = (
        np.zeros(model.config.embed_dim)
        if command_embedding is None
        else np.asarray(command_embedding, dtype=np.float64).reshape(-1)
    )
    if embedding.shape != (model.config.embed_dim,):
        raise CertificateError(f"command embedding has shape {embedding.shape}, the model "
                               f"expects ({model.config.embed_dim},)")  # fmt: skip
    features, slack = _mlp_features(model, embedding, tokens, token_mask)
    result = CertifyResult(task_id=task_id, certified=False, certificate=None, failure=None,
                           method=cfg.method, radius_norm=cfg.radius_norm)  # fmt: skip
    missing = np.flatnonzero(letters.classes < 0)
    if missing.size:
        q = spec.states[int(missing[0])]
        result.failure = Failure("no sub-task", state=str(q),
                                 message=f"the model has no sub-task for state {q!r}")  # fmt: skip
        result.seconds = time.perf_counter() - start
        return result
    problem = _Problem(cell, letters, features, slack, embedding.size, cfg, u)
    # Sampled words: a mismatch fails at once; the visited states seed the regions.
    sampled = problem.sample()
    if isinstance(sampled, Failure):
        result.failure = sampled
        result.counterexamples.append(sampled.word)
        if problem.points and cfg.max_counterexamples > 1:
            # Grid points: the search collects more counterexamples (and shorter ones).
            problem.grow(([], []), 0.0, deadline)
            words = [f.word for f in problem.counterexamples if f.word is not None]
            result.counterexamples += [w for w in words if w != sampled.word]
            result.sweeps = problem.sweeps
        result.seconds = time.perf_counter() - start
        return result
    outcome = problem.grow(sampled, 0.0, deadline)
    result.counterexamples += [f.word for f in problem.counterexamples if f.word is not None]
    # The diagnostic runs after the search (outside its time budget).
    if isinstance(outcome, Failure):
        result.failure = outcome
        result.expansion = None if problem.points else problem.expansion(*sampled)
        result.sweeps = problem.sweeps
        result.seconds = time.perf_counter() - start
        return result
    nominal = outcome
    result.sweeps = problem.sweeps
    certificate = Certificate(
        task_id=task_id,
        weights_sha256=weights_sha256(model),
        precision=cfg.precision,
        method=cfg.method,
        model_events=tuple(model.config.events),
        letters=letters.names,
        letter_vectors=letters.vectors,
        states=tuple(str(s) for s in spec.states),
        initial=int(spec.initial),
        table=letters.table,
        classes=tuple(model.config.subtasks[c] for c in letters.classes),
        command_embedding=None if command_embedding is None else embedding,
        regions=nominal,
        radius_norm=cfg.radius_norm,
        tokens=None if tokens is None else np.asarray(tokens, dtype=np.float64),
        token_mask=None if token_mask is None else np.asarray(token_mask, dtype=bool),
        command=command,
        state_levels=cell.levels,
    )
    result.seconds = time.perf_counter() - start
    if cfg.radius and cfg.max_radius > 0:
        radius_start = time.perf_counter()
        radius, block, radius_failure = _radius_search(problem, nominal, cfg, deadline)
        result.radius_seconds = time.perf_counter() - radius_start
        result.radius, result.radius_failure = radius, radius_failure
        if block is not None:
            certificate.radius, certificate.radius_regions = radius, block
    check = check_certificate(certificate, model)
    if not check.valid:  # the search's own bookkeeping disagrees with the checker
        result.failure = Failure("check failed", message="; ".join(check.problems[:3]))
        result.seconds = time.perf_counter() - start
        return result
    result.certified = True
    result.certificate = certificate
    result.expansion = None if problem.points else problem.expansion(*sampled)
    result.regions = len(nominal.lo)
    result.sizes = nominal.sizes(spec.n_states)
    result.min_decoder_margin = float(nominal.decoder.min())
    result.min_containment_margin = float(nominal.containment.min(initial=np.inf))
    result.seconds = time.perf_counter() - start
    return result


@dataclass(frozen=True)
class _Letters:
    names: tuple[str, ...]
    vectors: np.ndarray  # (L, E)
    table: np.ndarray  # (n_states, L)
    classes: np.ndarray  # (n_states,)
    relevant: np.ndarray
    initial: int
    state_names: tuple[str, ...]


def _letters(spec: DFA, model, cfg: CertifyConfig, texts) -> _Letters:
    """The spec over the letters (the verifier's :class:`LetterSpec`), plus the drop."""
    from .checks import LetterSpec, VerifyConfig, VerifyError

    try:
        letter_spec = LetterSpec.build(
            spec, model.config.events, model.config.subtasks,
            VerifyConfig(simultaneous=cfg.simultaneous,
                         simultaneous_events=cfg.simultaneous_events, progress=False),
            texts,
        )  # fmt: skip
    except VerifyError as error:
        raise CertificateError(str(error)) from error
    position = {e: i for i, e in enumerate(model.config.events)}
    vectors, names = [], list(letter_spec.names)
    for symbol in letter_spec.symbols:
        v = np.zeros(len(position))
        for e in [symbol] if isinstance(symbol, str) else symbol:
            v[position[e]] = 1.0
        vectors.append(v)
    table = np.asarray(letter_spec.dfa.table, dtype=np.int64)
    if cfg.include_drop:
        vectors.append(np.zeros(len(position)))
        names.append("(none)")
        table = np.concatenate([table, np.arange(spec.n_states)[:, None]], 1)
    return _Letters(
        names=tuple(names),
        vectors=np.stack(vectors),
        table=table,
        classes=np.asarray(letter_spec.classes, dtype=np.int64),
        relevant=np.asarray(letter_spec.relevant, dtype=np.int64),
        initial=int(spec.initial),
        state_names=tuple(str(s) for s in spec.states),
    )


class _Problem:
    """One task's certification problem: weights, letters, command; the region search."""

    def __init__(self, cell, letters: _Letters, features, slack, embed_dim, cfg, u) -> None:
        self.cell, self.letters, self.cfg, self.u = cell, letters, cfg, u
        self.features, self.slack, self.embed_dim = features, slack, embed_dim
        self.no_event = np.zeros(cell.n_events)
        self.sweeps = 0
        # A quantized state: a step maps a grid point to a grid point unless its pre-rounding
        # value straddles a threshold, so regions are exact points (see max_grid_points).
        self.points = bool(cell.levels)
        self.margin = 0.0 if self.points else cfg.seed_margin
        self.merge = -1.0 if self.points else cfg.merge_distance
        self.max_regions = cfg.max_grid_points if self.points else cfg.max_regions
        self.per_state = cfg.max_grid_points if self.points else cfg.max_regions_per_state
        self.counterexamples: list[Failure] = []  # of the last search (grid points)

    # --------------------------------------------------------------- command box
    def gates(self, radius: float):
        """Input pre-activations (letters, and "No event" for step 0) over the ball."""
        center, rad = mlp_bounds(self.cell.mlp, self.features, radius, self.cfg.radius_norm,
                                 self.u, ball_dims=self.embed_dim, feature_slack=self.slack)  # fmt: skip
        return command_box_gates(self.cell, self.letters.vectors, center, rad, self.u)

    # ----------------------------------------------------------------- sampling
    def sample(self):
        """Run random words (point steps, float64): a mismatch, or visited (state, h)."""
        cfg, letters, cell = self.cfg, self.letters, self.cell
        gates_c, _, init_c, _, _ = self.gates(0.0)
        rng = np.random.default_rng(cfg.seed)
        n, length = cfg.sample_words, cfg.sample_length
        n_letters = len(letters.names)
        uniform = rng.integers(0, n_letters, size=(n, length))
        if letters.relevant.size:
            pick = letters.relevant[rng.integers(0, letters.relevant.size, size=(n, length))]
            uniform = np.where(rng.random((n, length)) < cfg.relevant_weight, pick, uniform)
        h = np.repeat(cell.step(cell.x_init[None], init_c[None]), n, axis=0)
        q = np.full(n, letters.initial)
        hidden, states = [h], [q]
        wrong_at = None
        for t in range(length + 1):
            if t > 0:
                h = cell.step(h, gates_c[uniform[:, t - 1]])
                q = letters.table[q, uniform[:, t - 1]]
                hidden.append(h)
                states.append(q)
            decoded = (h @ cell.dec_w.T + cell.dec_b).argmax(1)
            bad = np.flatnonzero(decoded != letters.classes[q])
            if bad.size:
                wrong_at = (int(bad[0]), t)
                break
        if wrong_at is not None:
            row, t = wrong_at
            word = tuple(letters.names[k] for k in uniform[row, :t])
            trace = [letters.initial]
            for k in uniform[row, :t]:
                trace.append(int(letters.table[trace[-1], k]))
            return Failure(
                "mismatch",
                state=letters.state_names[trace[-2]] if t else None,
                event=word[-1] if word else None,
                target=letters.state_names[trace[-1]],
                word=word,
                message=f"the GRU decodes another sub-task than the spec after {len(word)} "
                f"letters of a sampled word",
            )
        return np.concatenate(hidden), np.concatenate(states)

    def expansion(self, points: np.ndarray, states: np.ndarray, count: int = 16,
                  max_pairs: int = 160):  # fmt: skip
        """The step's Jacobian at up to ``count`` visited states (spread over the spec
        states), under every letter that keeps each one's spec state; no state is added
        once ``max_pairs`` pairs are reached (see :attr:`CertifyResult.expansion`)."""
        letters, cell = self.letters, self.cell
        gates_c = self.gates(0.0)[0]
        rng = np.random.default_rng(self.cfg.seed + 1)
        rows, used = [], []
        for i in rng.permutation(len(points))[:count]:
            if len(rows) >= max_pairs:
                break
            keep = np.flatnonzero(letters.table[int(states[i])] == int(states[i]))
            rows += [points[i]] * len(keep)
            used += keep.tolist()
        if not rows:
            return {"pairs": 0, "median_rho": float("nan"), "at_least_one": 0.0,
                    "median_box_growth": float("nan"), "worst_letter": None,
                    "worst_letter_box_growth": float("nan")}  # fmt: skip
        used = np.array(used)
        jac = cell.jacobian(np.array(rows), gates_c[used])
        rho = np.abs(np.linalg.eigvals(jac)).max(-1)
        growth = np.abs(jac).sum(-1).max(-1)  # first-order widening of an interval box
        by_letter = {int(a): float(np.median(growth[used == a])) for a in np.unique(used)}
        worst = max(by_letter, key=by_letter.get)
        return {"pairs": len(rows), "median_rho": float(np.median(rho)),
                "at_least_one": float((rho >= 1.0).mean()),
                "median_box_growth": float(np.median(growth)),
                "worst_letter": letters.names[worst],
                "worst_letter_box_growth": by_letter[worst]}  # fmt: skip

    def seeds(self, points: np.ndarray, states: np.ndarray):
        """Tight boxes around the visited states, clustered per spec state (L_inf leader)."""
        cfg = self.cfg
        out = []
        for q in np.unique(states):
            pts = points[states == q]
            radius = cfg.cluster_radius
            while True:
                cap = max(1, cfg.max_regions_per_state // 2)
                clusters = _leader_clusters(pts, radius, limit=cap)
                if len(clusters) <= cap:
                    break
                radius *= 2
            for members in clusters:
                box = pts[members]
                out.append((int(q), box.min(0) - cfg.seed_margin, box.max(0) + cfg.seed_margin))
        return out

    # ------------------------------------------------------------------- growth
    def images(self, lo, hi, gates_c, gates_r, command_gens, tight: bool = False):
        """Enclosures ``(B, L, H)``; with method ``"both"``, intervals unless ``tight``
        (then intervals intersected with zonotopes)."""
        method = self.cfg.method
        if method == "zonotope":
            return zonotope_step(self.cell, lo, hi, gates_c, gates_r, self.u, command_gens)
        ilo, ihi = interval_step(self.cell, lo, hi, gates_c, gates_r, self.u)
        if method == "interval" or not tight:
            return ilo, ihi
        zlo, zhi = zonotope_step(self.cell, lo, hi, gates_c, gates_r, self.u, command_gens)
        return np.maximum(ilo, zlo), np.minimum(ihi, zhi)

    def _fits(self, img_lo, img_hi, targets, lo, hi, by_state) -> bool:
        """Whether every letter's image lies in some region of its target state."""
        for a, target in enumerate(targets):
            ids = by_state.get(int(target), [])
            if not ids:
                return False
            c_lo = np.array([lo[k] for k in ids])
            c_hi = np.array([hi[k] for k in ids])
            inside = ((img_lo[a] >= c_lo) & (img_hi[a] <= c_hi)).all(1)
            if not inside.any():
                return False
        return True

    def grow(self, seeds, radius: float, deadline: float):
        """The fixed-point search; a :class:`RegionSet` or a :class:`Failure`."""
        cfg, letters, cell = self.cfg, self.letters, self.cell
        gates_c, gates_r, init_c, init_r, command_gens = self.gates(radius)
        self.counterexamples = []
        if isinstance(seeds, tuple):
            # Grid points: a breadth-first search from the initial point finds exactly the
            # reachable ones, each with the word that reaches it.
            seeds = [] if self.points else self.seeds(*seeds)
        lo = [s[1].copy() for s in seeds]
        hi = [s[2].copy() for s in seeds]
        state = [s[0] for s in seeds]
        by_state: dict[int, list[int]] = {}
        for k, q in enumerate(state):
            by_state.setdefault(q, []).append(k)
        classes = letters.classes
        decoder = list(decoder_margins(cell, np.array(lo), np.array(hi), classes[state], self.u))
        dirty: set[int] = set(range(len(lo)))
        transitions: dict[int, np.ndarray] = {}
        slack: dict[int, np.ndarray] = {}
        names = letters.state_names

        def fail(reason, q, letter, target, message):
            return Failure(reason, state=None if q is None else names[q],
                           event=None if letter is None else letters.names[letter],
                           target=names[target], message=message)  # fmt: skip

        def place(img_lo, img_hi, target, source, letter):
            """Index of a region of ``target`` holding the image (enlarged or new)."""
            candidates = by_state.setdefault(target, [])
            if self.points:
                return place_point(img_lo, img_hi, target, source, letter, candidates)
            if candidates:
                c_lo = np.array([lo[k] for k in candidates])
                c_hi = np.array([hi[k] for k in candidates])
                margin = np.minimum((img_lo - c_lo).min(1), (c_hi - img_hi).min(1))
                best = int(np.argmax(margin))
                if margin[best] >= 0:
                    return candidates[best], float(margin[best])
                need = np.maximum(c_lo - img_lo, img_hi - c_hi).max(1)
                j = int(np.argmin(need))
                if need[j] <= self.merge or len(candidates) >= self.per_state:
                    k = candidates[j]
                    need_lo = np.maximum(lo[k] - img_lo, 0.0)
                    need_hi = np.maximum(img_hi - hi[k], 0.0)
                    new_lo = lo[k] - need_lo * (1 + cfg.growth) - (need_lo > 0) * 1e-9
                    new_hi = hi[k] + need_hi * (1 + cfg.growth) + (need_hi > 0) * 1e-9
                    m = decoder_margins(cell, new_lo[None], new_hi[None],
                                        classes[[target]], self.u)[0]  # fmt: skip
                    if m > 0:
                        lo[k], hi[k], decoder[k] = new_lo, new_hi, m
                        dirty.add(k)
                        return k, 0.0
                    if len(candidates) >= self.per_state:
                        return fail("decoder margin", source, letter, target,
                                    "enlarging a region to hold the image loses the sub-task")  # fmt: skip
            if len(lo) >= self.max_regions:
                return fail("too many regions", source, letter, target,
                            f"more than {self.max_regions} regions needed")  # fmt: skip
            for pad in (self.margin, 0.0):
                new_lo = img_lo - pad - 1e-12
                new_hi = img_hi + pad + 1e-12
                m = decoder_margins(cell, new_lo[None], new_hi[None], classes[[target]], self.u)[0]
                if m > 0:
                    break
            else:
                return fail("decoder margin", source, letter, target,
                            "the enclosure of the image already mixes sub-tasks")  # fmt: skip
            lo.append(new_lo)
            hi.append(new_hi)
            state.append(target)
            decoder.append(m)
            candidates.append(len(lo) - 1)
            dirty.add(len(lo) - 1)
            return len(lo) - 1, 0.0

        parent: dict[int, tuple[int | None, int | None]] = {}
        def point_key(q: int, point: np.ndarray) -> tuple[int, bytes]:
            return q, (point + 0.0).tobytes()  # + 0.0: -0.0 and 0.0 are one grid value

        point_index = {point_key(q, lo[k]): k for k, q in enumerate(state)}
        origin: list[int | None] = [None]  # the region whose images are being placed

        def word_to(k: int, letter: int) -> tuple[str, ...] | None:
            """The letters from the initial point to region ``k``, then ``letter``."""
            word = [letter]
            while k in parent and parent[k][0] is not None:
                k, a = parent[k]
                word.append(a)
            if k not in parent:  # a seed of the radius search: no known word
                return None
            return tuple(letters.names[a] for a in reversed(word))

        def place_point(img_lo, img_hi, target, source, letter, candidates):
            """A quantized state: the image must be one grid point, found or added."""
            if (img_hi > img_lo).any():
                unit = int(np.argmax(img_hi - img_lo))
                return fail("rounding threshold", source, letter, target,
                            f"unit {unit} of the image may round either way (its enclosure "
                            f"spans {img_lo[unit]:.6g} to {img_hi[unit]:.6g})")  # fmt: skip
            key = point_key(target, img_lo)
            if key in point_index:
                return point_index[key], 0.0
            if len(lo) >= self.max_regions:
                return fail("too many regions", source, letter, target,
                            f"more than {self.max_regions} reachable grid points")  # fmt: skip
            m = decoder_margins(cell, img_lo[None], img_hi[None], classes[[target]], self.u)[0]
            if m <= 0:
                word = () if origin[0] is None else word_to(origin[0], letter)
                if word is None:
                    return fail("decoder margin", source, letter, target,
                                "a reachable grid point decodes another sub-task")  # fmt: skip
                found = Failure("mismatch", state=None if source is None else names[source],
                                event=None if letter is None else letters.names[letter],
                                target=names[target], word=word,
                                message=f"the GRU decodes another sub-task than the spec "
                                f"after {len(word)} letters (a reachable grid point, exact)")  # fmt: skip
                self.counterexamples.append(found)
                if len(self.counterexamples) >= cfg.max_counterexamples or origin[0] is None:
                    return self.counterexamples[0]
                return -1, 0.0  # not stepped from: the search goes on for more
            parent[len(lo)] = (origin[0], letter)
            point_index[key] = len(lo)
            lo.append(img_lo.copy())
            hi.append(img_hi.copy())
            state.append(target)
            decoder.append(m)
            candidates.append(len(lo) - 1)
            dirty.add(len(lo) - 1)
            return len(lo) - 1, 0.0

        # Step 0: x_init with "No event" (and the command box).
        x0 = cell.x_init[None]
        i_lo, i_hi = self.images(x0, x0, init_c[None], init_r[None], command_gens, tight=True)
        placed = place(i_lo[0, 0], i_hi[0, 0], letters.initial, None, None)
        if isinstance(placed, Failure):
            return placed
        self.sweeps = 0
        last = (None, None, letters.initial)
        final_images: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        while dirty:
            self.sweeps += 1
            if self.sweeps > cfg.max_sweeps:
                return fail("no fixed point", last[0], last[1], last[2],
                            f"regions still growing after {cfg.max_sweeps} sweeps")  # fmt: skip
            if time.perf_counter() > deadline:
                return fail("time limit", last[0], last[1], last[2],
                            f"regions still growing at the time limit ({cfg.time_limit_s} s)")  # fmt: skip
            batch = sorted(dirty)
            dirty.clear()
            img_lo, img_hi = self.images(np.array([lo[k] for k in batch]),
                                         np.array([hi[k] for k in batch]),
                                         gates_c, gates_r, command_gens)  # fmt: skip
            for i, k in enumerate(batch):
                q = state[k]
                origin[0] = k
                if time.perf_counter() > deadline:
                    return fail("time limit", last[0], last[1], last[2],
                                f"regions still growing at the time limit ({cfg.time_limit_s} s)")  # fmt: skip
                if self.cfg.method == "both" and not self.points and not self._fits(
                    img_lo[i], img_hi[i], letters.table[q], lo, hi, by_state
                ):
                    # Intervals are not enough here: tighten this region's images.
                    t_lo, t_hi = self.images(lo[k][None], hi[k][None], gates_c, gates_r,
                                             command_gens, tight=True)  # fmt: skip
                    img_lo[i], img_hi[i] = t_lo[0], t_hi[0]
                final_images[k] = (img_lo[i].copy(), img_hi[i].copy())
                row = np.empty(len(letters.names), dtype=np.int64)
                margins = np.empty(len(letters.names))
                for a in range(len(letters.names)):
                    target = int(letters.table[q, a])
                    before = len(dirty)
                    placed = place(img_lo[i, a], img_hi[i, a], target, q, a)
                    if isinstance(placed, Failure):
                        return placed
                    row[a], margins[a] = placed
                    if len(dirty) != before or margins[a] == 0.0:
                        last = (q, a, target)
                transitions[k], slack[k] = row, margins
        if self.counterexamples:
            return self.counterexamples[0]
        # Step 0 again on the final regions (its region may have been enlarged: still in).
        origin[0] = None
        placed = place(i_lo[0, 0], i_hi[0, 0], letters.initial, None, None)
        if isinstance(placed, Failure) or dirty:
            return fail("no fixed point", None, None, letters.initial,
                        "the initial state's region changed after the fixed point")  # fmt: skip
        order = np.arange(len(lo))
        block = RegionSet(
            lo=np.array(lo), hi=np.array(hi), state=np.array(state, dtype=np.int64),
            initial_region=int(placed[0]),
            transitions=np.array([transitions[k] for k in order]),
            containment=np.array([slack[k] for k in order]),
            decoder=np.array(decoder), initial_margin=float(placed[1]),
        )  # fmt: skip
        # Recompute the slacks on the final regions (placements may predate enlargements).
        return _with_margins(self, block, final_images, (i_lo[0, 0], i_hi[0, 0]))


def command_box_gates(cell: CellWeights, letter_vectors, command_center, command_radius, u):
    """Input pre-activations over a command box ``center +- radius``.

    Returns:
        ``(gates_c, gates_r)`` ``(L, 3H)`` per letter, ``(init_c, init_r)`` ``(3H,)`` of the
        step-0 ``"No event"`` input, and the shared command generators (``None`` for a
        point command), see :meth:`CellWeights.command_generators`.
    """
    gates_c, gates_r = cell.input_gate_bounds(letter_vectors, command_center, command_radius, u)
    no_event = np.zeros((1, cell.n_events))
    no_event[0, cell.no_event] = 1.0
    init_c, init_r = cell.input_gate_bounds(no_event, command_center, command_radius, u)
    gens = cell.command_generators(command_radius)
    return gates_c, gates_r, init_c[0], init_r[0], gens


def _with_margins(problem: _Problem, block: RegionSet, images, initial_image):
    """Final transitions and slacks on the final regions (the best containing region),
    from each region's last enclosures (computed on its final extent)."""
    img_lo = np.array([images[k][0] for k in range(len(block.lo))])
    img_hi = np.array([images[k][1] for k in range(len(block.lo))])
    table = problem.letters.table
    transitions = np.empty_like(block.transitions)
    containment = np.empty_like(block.containment)
    for k in range(len(block.lo)):
        for a in range(table.shape[1]):
            target = table[block.state[k], a]
            ids = np.flatnonzero(block.state == target)
            margin = np.minimum((img_lo[k, a] - block.lo[ids]).min(1),
                                (block.hi[ids] - img_hi[k, a]).min(1))  # fmt: skip
            best = int(np.argmax(margin))
            if margin[best] < 0:
                return Failure("no fixed point", state=problem.letters.state_names[block.state[k]],
                               event=problem.letters.names[a],
                               target=problem.letters.state_names[target],
                               message="an image left its region after the fixed point")  # fmt: skip
            transitions[k, a], containment[k, a] = ids[best], margin[best]
    k = block.initial_region
    i_lo, i_hi = initial_image
    initial_margin = min((i_lo - block.lo[k]).min(), (block.hi[k] - i_hi).min())
    return dataclasses.replace(block, transitions=transitions, containment=containment,
                               initial_margin=float(initial_margin))  # fmt: skip


def _radius_search(problem: _Problem, nominal: RegionSet, cfg: CertifyConfig, deadline: float):
    """Largest radius (halving from ``max_radius``, then bisection) whose search closes."""
    seeds = [(int(q), lo, hi) for q, lo, hi in zip(nominal.state, nominal.lo, nominal.hi,
                                                   strict=True)]  # fmt: skip
    best, best_block, failed_at, failure = 0.0, None, None, None
    radius = cfg.max_radius
    for _ in range(cfg.radius_steps):
        if time.perf_counter() > deadline:
            break
        outcome = problem.grow(seeds, radius, deadline)
        if isinstance(outcome, RegionSet):
            best, best_block = radius, outcome
            if failed_at is None:
                break
        else:
            failed_at, failure = radius, outcome
        radius = radius / 4 if best_block is None else (best + failed_at) / 2
    return best, best_block, failure if failed_at is not None else None


# ----------------------------------------------------------------------- checker
def check_certificate(
    certificate: Certificate | Mapping[str, Any] | str | Path,
    model,
    *,
    spec: DFA | None = None,
    state_texts: Sequence[str] | None = None,
) -> CheckResult:
    """Re-check a certificate from its content and the model's weights alone.

    Independent of the search: it recomputes every enclosure of every region under every
    letter (with the method and precision the certificate names) and checks containment in
    the named successor region, the spec table's consistency with the region tags, every
    decoder margin, the initial state, the weights' hash and, given ``spec`` (and the
    states' sub-task sentences ``state_texts`` for models trained on dataset D), that the
    certificate's table and sub-tasks are that spec's over the letters.

    Args:
        certificate: a :class:`Certificate`, its dict, or a path to its JSON.
        model: the :class:`~teamdfa.extract.model.Distiller`.

    Returns:
        The :class:`CheckResult` (``valid`` iff no problem was found).
    """
    if isinstance(certificate, str | Path):
        certificate = load_certificate(certificate)
    elif isinstance(certificate, Mapping):
        certificate = Certificate.from_dict(certificate)
    cert = certificate
    problems: list[str] = []
    margins = {"decoder": math.inf, "containment": math.inf}

    def result() -> CheckResult:
        n = len(cert.regions.lo) + (
            0 if cert.radius_regions is None else len(cert.radius_regions.lo)
        )
        return CheckResult(not problems, tuple(problems), n, margins["decoder"],
                           margins["containment"], cert.radius if cert.radius_regions else 0.0)  # fmt: skip

    if cert.weights_sha256 != weights_sha256(model):
        problems.append("the certificate is for other weights (sha256 differs)")
    if cert.state_levels != model.config.state_levels:
        problems.append(f"the certificate is for state_levels {cert.state_levels}, the model "
                        f"has {model.config.state_levels}")  # fmt: skip
    events, subtasks = tuple(model.config.events), tuple(model.config.subtasks)
    n_states, n_letters = len(cert.states), len(cert.letters)
    if cert.model_events != events:
        problems.append(f"model events differ: {list(cert.model_events)} vs {list(events)}")
        return result()
    if cert.precision not in UNIT_ROUNDOFF or cert.method not in ("interval", "zonotope", "both"):
        problems.append(f"unknown precision {cert.precision!r} or method {cert.method!r}")
        return result()
    vectors = cert.letter_vectors
    if vectors.shape != (n_letters, len(events)) or not np.isin(vectors, (0.0, 1.0)).all():
        problems.append(f"letter vectors must be 0/1 of shape ({n_letters}, {len(events)})")
        return result()
    table = cert.table
    if (
        table.shape != (n_states, n_letters)
        or table.min(initial=0) < 0
        or table.max(initial=0) >= n_states
        or not 0 <= cert.initial < n_states
    ):
        problems.append("the spec table or initial state is malformed")
        return result()
    unknown = [c for c in cert.classes if c not in subtasks]
    if len(cert.classes) != n_states or unknown:
        problems.append(f"sub-tasks not in the model: {unknown[:3]}")
        return result()
    classes = np.array([subtasks.index(c) for c in cert.classes])
    if spec is not None:
        problems += _spec_problems(cert, spec, state_texts)
    cell = CellWeights.from_model(model)
    u = UNIT_ROUNDOFF[cert.precision]
    embedding = cert.command_embedding
    if embedding is None:
        embedding = np.zeros(model.config.embed_dim)
    elif cert.command_sha256 is not None and cert.command_sha256 != _array_sha256(embedding):
        problems.append("the command embedding's hash does not match")
    try:
        features, slack = _mlp_features(model, embedding, cert.tokens, cert.token_mask)
    except CertificateError as error:
        problems.append(str(error))
        return result()
    blocks = [("regions", cert.regions, 0.0)]
    if cert.radius_regions is not None:
        blocks.append(("radius regions", cert.radius_regions, cert.radius))
    for name, block, radius in blocks:
        problems += _check_block(name, block, radius, cert, cell, u, features, slack,
                                 classes, model.config.embed_dim, margins)  # fmt: skip
    return result()


def _check_block(name, block: RegionSet, radius, cert, cell, u, features, slack, classes,
                 embed_dim, margins) -> list[str]:  # fmt: skip
    """The checks of one block of regions (nominal, or for the embedding ball)."""
    lo, hi, state = block.lo, block.hi, block.state
    k_regions = len(lo)
    n_letters = len(cert.letters)
    if (lo.ndim != 2 or lo.shape != hi.shape or lo.shape[1] != cell.hidden
            or state.shape != (k_regions,) or k_regions == 0):  # fmt: skip
        return [f"{name}: boxes must be (K, {cell.hidden}) with one state each"]
    if not (np.isfinite(lo).all() and np.isfinite(hi).all() and (lo <= hi).all()):
        return [f"{name}: a box is not finite or has lo > hi"]
    if state.min() < 0 or state.max() >= len(cert.states):
        return [f"{name}: a box names no spec state"]
    trans = block.transitions
    if trans.shape != (k_regions, n_letters) or trans.min() < 0 or trans.max() >= k_regions:
        return [f"{name}: transitions must be ({k_regions}, {n_letters}) region indices"]
    if not 0 <= block.initial_region < k_regions:
        return [f"{name}: the initial region is not a region"]
    problems = []
    expected = cert.table[state]  # (K, L) successor spec states
    wrong = np.argwhere(state[trans] != expected)
    if wrong.size:
        k, a = wrong[0]
        problems.append(f"{name}: region {k} on {cert.letters[a]!r} points to a region of "
                        f"state {cert.states[state[trans[k, a]]]!r}, the spec goes to "
                        f"{cert.states[expected[k, a]]!r}")  # fmt: skip
    if radius < 0 or (radius > 0 and cert.radius_norm not in ("l2", "linf")):
        return [*problems, f"{name}: bad radius {radius} / norm {cert.radius_norm!r}"]
    center, rad = mlp_bounds(cell.mlp, features, radius, cert.radius_norm if radius else "linf",
                             u, ball_dims=embed_dim, feature_slack=slack)  # fmt: skip
    gates_c, gates_r, init_c, init_r, gens = command_box_gates(cell, cert.letter_vectors,
                                                               center, rad, u)  # fmt: skip

    def step(box_lo, box_hi, gc, gr, tight):
        # "both": intervals, intersected with zonotopes where asked (each is sound alone).
        if cert.method == "zonotope":
            return zonotope_step(cell, box_lo, box_hi, gc, gr, u, gens)
        out_lo, out_hi = interval_step(cell, box_lo, box_hi, gc, gr, u)
        if cert.method == "both" and tight:
            z_lo, z_hi = zonotope_step(cell, box_lo, box_hi, gc, gr, u, gens)
            out_lo, out_hi = np.maximum(out_lo, z_lo), np.minimum(out_hi, z_hi)
        return out_lo, out_hi

    def slack_of(img_lo, img_hi, rows):
        target = trans[rows]
        return np.minimum((img_lo - lo[target]).min(-1), (hi[target] - img_hi).min(-1))

    worst = math.inf
    for start in range(0, k_regions, 64):
        rows = np.arange(start, min(start + 64, k_regions))
        img_lo, img_hi = step(lo[rows], hi[rows], gates_c, gates_r, tight=False)
        slack_all = slack_of(img_lo, img_hi, rows)
        loose = np.flatnonzero((slack_all < 0).any(1))
        if loose.size and cert.method == "both":
            t_lo, t_hi = step(lo[rows[loose]], hi[rows[loose]], gates_c, gates_r, tight=True)
            slack_all[loose] = slack_of(t_lo, t_hi, rows[loose])
        worst = min(worst, float(slack_all.min()))
        if (slack_all < 0).any():
            k, a = np.argwhere(slack_all < 0)[0]
            problems.append(f"{name}: the image of region {start + k} (state "
                            f"{cert.states[state[start + k]]!r}) on {cert.letters[a]!r} is not "
                            f"inside region {trans[start + k, a]} (by {-slack_all[k, a]:.3g})")  # fmt: skip
            break
    margins["containment"] = min(margins["containment"], worst)
    decoder = decoder_margins(cell, lo, hi, classes[state], u)
    margins["decoder"] = min(margins["decoder"], float(decoder.min()))
    if (decoder <= 0).any():
        k = int(np.argmin(decoder))
        problems.append(f"{name}: the decoder's argmax is not {cert.classes[state[k]]!r} on all "
                        f"of region {k} (margin {decoder[k]:.3g})")  # fmt: skip
    x0 = cell.x_init[None]
    i_lo, i_hi = step(x0, x0, init_c[None], init_r[None], tight=True)
    k = block.initial_region
    if state[k] != cert.initial:
        problems.append(f"{name}: the initial region is not of the initial spec state")
    elif (i_lo[0, 0] < lo[k]).any() or (i_hi[0, 0] > hi[k]).any():
        problems.append(f"{name}: the initial hidden state is not inside region {k}")
    return problems


def _spec_problems(cert: Certificate, spec: DFA, state_texts) -> list[str]:
    """The certificate's table, states and sub-tasks against ``spec`` (own small code)."""
    problems = []
    if tuple(str(s) for s in spec.states) != cert.states or spec.initial != cert.initial:
        return ["the certificate's spec states or initial state differ from the spec's"]
    order = {e: i for i, e in enumerate(spec.events)}
    for a, vector in enumerate(cert.letter_vectors):
        fired = [cert.model_events[j] for j in np.flatnonzero(vector)]
        for q in range(spec.n_states):
            state = q
            for event in sorted((e for e in fired if e in order), key=order.__getitem__):
                state = int(spec.table[state, order[event]])
            if state != cert.table[q, a]:
                problems.append(f"the certificate's table differs from the spec at state "
                                f"{cert.states[q]!r} on {cert.letters[a]!r}")  # fmt: skip
                return problems
    for q, label in enumerate(spec.labels):
        allowed = {str(label)}
        if state_texts is not None:
            allowed |= {str(state_texts[q]), f"{state_texts[q]} [{label}]"}
        if cert.classes[q] not in allowed:
            problems.append(f"state {cert.states[q]!r} is certified to decode to "
                            f"{cert.classes[q]!r}, not its sub-task {str(label)!r}")  # fmt: skip
    return problems


# ----------------------------------------------------------------------- helpers
def weights_sha256(model) -> str:
    """sha256 of every tensor of the model (sorted names, shapes, float64 bytes): the same
    for a float32 model and its float64 copy."""
    import torch

    digest = hashlib.sha256()
    for name, tensor in sorted(model.state_dict().items()):
        digest.update(name.encode())
        digest.update(str(tuple(tensor.shape)).encode())
        digest.update(tensor.detach().cpu().to(torch.float64).contiguous().numpy().tobytes())
    return digest.hexdigest()


def _array_sha256(array: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(array, dtype=np.float64).tobytes()).hexdigest()


def _mlp_features(model, embedding, tokens, token_mask):
    """The command MLP's input and a box slack on it (the token encoder's rounding)."""
    import torch

    embedding = np.asarray(embedding, dtype=np.float64)
    if getattr(model.config, "command_encoder", "mlp") == "mlp":
        return embedding, np.zeros_like(embedding)
    if tokens is None or token_mask is None:
        raise CertificateError("a token command encoder needs the command's token embeddings")
    model64 = model if next(model.parameters()).dtype == torch.float64 else None
    if model64 is None:
        import copy

        model64 = copy.deepcopy(model).to(torch.float64)
    with torch.no_grad():
        t = torch.as_tensor(np.asarray(tokens), dtype=torch.float64)[None]
        mask = torch.as_tensor(np.asarray(token_mask), dtype=torch.bool)[None]
        # The model's own encoder, so the certificate is about the function it computes.
        pooled = model64.pool_tokens(t, mask)[0].numpy()
    features = np.concatenate([embedding, pooled])
    # The pooled token features are computed by torch in float64, outside the sound
    # propagation: a generous box (1e-9 relative) covers their rounding.
    slack = np.concatenate([np.zeros_like(embedding), 1e-9 * (1 + np.abs(pooled))])
    return features, slack


def _leader_clusters(points: np.ndarray, radius: float, limit: int = 10_000) -> list[np.ndarray]:
    """Greedy L_inf leader clustering (stops early past ``limit`` clusters)."""
    remaining = np.arange(len(points))
    clusters = []
    while remaining.size and len(clusters) <= limit:
        leader = points[remaining[0]]
        near = np.abs(points[remaining] - leader).max(1) <= radius
        clusters.append(remaining[near])
        remaining = remaining[~near]
    return clusters


def _spec_of(task, task_id: str | None) -> tuple[DFA, str]:
    """The spec DFA and name of a Task / TaskSpec / DFA, as :mod:`.checks` reads them."""
    from .checks import VerifyError
    from .checks import _spec_of as spec_of

    try:
        return spec_of(task, task_id)
    except VerifyError as error:
        raise CertificateError(str(error).replace("verify", "certify")) from None


def _state_texts(task, spec: DFA) -> tuple[str, ...] | None:
    """The sub-task sentence of each state, matched to the model's classes as
    verification matches them (one rule for both, so they never disagree)."""
    from .checks import _state_texts as state_texts

    return state_texts(task, spec)
