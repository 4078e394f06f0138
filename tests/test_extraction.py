"""extract_dfa: clustering and L* recover DFAs compiled into GRUs, deterministically."""

import argparse
import json

import numpy as np
import pytest
import torch
from hypothesis import example, given, settings
from hypothesis import strategies as st
from teamdfa.automata.dfa import DFA
from teamdfa.automata.io import from_json
from teamdfa.automata.minimize import minimize
from teamdfa.automata.ops import isomorphic
from teamdfa.automata.random import random_dfa
from teamdfa.automata.search import find_counterexample
from teamdfa.extract.checkpoint import save_model
from teamdfa.extract.cli_extract import add_extract_parser, cmd_extract
from teamdfa.extract.cluster import Exploration, cluster_extract, explore
from teamdfa.extract.compile import compile_dfa
from teamdfa.extract.extraction import (
    ExtractionConfig,
    ExtractionError,
    extract_dfa,
)
from teamdfa.extract.lstar import AbstractionOracle, _leaders, lstar_extract
from teamdfa.extract.sul import NO_EVENT, GRUSystem, SamplingOracle, SpecOracle

from tests.strategies import dfas

torch.set_num_threads(1)
METHODS = ("cluster", "lstar")


def _labelled_random_dfa(seed: int) -> DFA:
    """A random DFA whose states share few labels (so labels alone do not give states)."""
    rng = np.random.default_rng(seed)
    n, k = int(rng.integers(2, 10)), int(rng.integers(2, 4))
    d = random_dfa(n, [f"e{i}" for i in range(k)], seed=seed)
    return d.replace(labels=tuple(f"L{x}" for x in rng.integers(0, 3, size=n)))


def _minimal(spec: DFA) -> DFA:
    return minimize(spec.replace(labels=tuple(str(x) for x in spec.labels),
                                 accepting=frozenset()), by="labels")  # fmt: skip


def _label_difference(a: DFA, b: DFA):
    """Shortest word where the label traces differ (acceptance ignored)."""
    return find_counterexample(a.replace(accepting=frozenset()), b.replace(accepting=frozenset()),
                               by="labels")  # fmt: skip


@pytest.mark.parametrize("method", METHODS)
def test_random_compiled_dfas_are_recovered_exactly(method):
    for seed in range(40):
        spec = _labelled_random_dfa(seed)
        result = extract_dfa(compile_dfa(spec), method=method, alphabet=spec.events, spec=spec)
        assert result.exact, (seed, result.spec_counterexample)
        assert isomorphic(result.dfa.replace(accepting=frozenset()), _minimal(spec), labels=True)
        assert result.gru_steps > 0 and result.seconds > 0


@settings(max_examples=20, deadline=None)
@given(dfas(max_states=5, events=("a", "b", "c"), labels=True))
def test_extraction_without_spec_equals_the_minimal_dfa(spec):
    model = compile_dfa(spec)
    for method in METHODS:
        got = extract_dfa(model, method=method, alphabet=spec.events).dfa
        assert got.accepting == frozenset()
        assert _label_difference(got, _minimal(spec)) is None
        assert got.n_states == _minimal(spec).n_states


def test_same_dfa_for_every_seed_and_both_methods():
    spec = _labelled_random_dfa(7)
    model = compile_dfa(spec)
    results = [extract_dfa(model, seed=s, alphabet=spec.events).dfa for s in range(10)]
    results.append(extract_dfa(model, method="lstar", alphabet=spec.events).dfa)
    assert all(r == results[0] for r in results)
    assert results[0].states == tuple(range(results[0].n_states))


def test_default_alphabet_includes_no_event_and_accepting_comes_from_the_spec():
    spec = DFA.from_dict(
        {"find": {"Blue": "carry"}, "carry": {"Switch": "goal", "Lost": "find"}, "goal": {}},
        events=["Blue", "Switch", "Lost", NO_EVENT], initial="find", accepting=["goal"],
    )  # fmt: skip
    for method in METHODS:
        result = extract_dfa(compile_dfa(spec), method=method, spec=spec)
        assert NO_EVENT in result.dfa.events and result.exact
        assert [result.dfa.labels[q] for q in result.dfa.accepting] == ["goal"]
        assert result.purity in (1.0, None)
    explicit = extract_dfa(compile_dfa(spec), accepting_labels=["carry"])
    assert [explicit.dfa.labels[q] for q in explicit.dfa.accepting] == ["carry"]


def test_cluster_reports_purity_and_unanimity_on_a_consistent_gru():
    spec = _labelled_random_dfa(3)
    result = extract_dfa(compile_dfa(spec), alphabet=spec.events, spec=spec)
    assert result.purity == 1.0 and result.non_unanimous_fraction == 0.0
    assert result.conflicts == [] and result.closed
    assert result.n_clusters >= result.dfa.n_states


def _drifting_system():
    """A GRU whose hidden state is not a finite-state machine: a counter that the decoder
    thresholds, so over-merged clusters must disagree on successors."""
    spec = DFA.from_table([[1], [2], [3], [4], [4]], ["a"], labels=["x", "x", "x", "y", "y"])
    return GRUSystem(compile_dfa(spec), None, alphabet=["a"]), spec


def test_conflicts_are_majority_votes_never_last_wins():
    system, spec = _drifting_system()
    ex = explore(system)
    # Force one cluster per label and tolerate disagreements: "x" members go to x and y.
    outcome = cluster_extract(system, exploration=ex, clusters_per_label=1, conflict_tolerance=0.4)
    assert outcome.conflicts, "a cluster with two successors on one event must be reported"
    conflict = outcome.conflicts[0]
    assert conflict.event == "a" and len(conflict.votes) == 2
    assert conflict.votes[0][1] >= conflict.votes[1][1]  # majority first, taken
    assert outcome.non_unanimous_fraction > 0
    # Refining to unanimity instead recovers the spec.
    exact = cluster_extract(system, exploration=ex, clusters_per_label=1)
    assert _label_difference(exact.dfa, _minimal(spec)) is None


def _explored(system, labels, successors, parent, access_symbol):
    """A hand-made :class:`Exploration` over ``system`` (labels by sub-task name)."""
    n = len(labels)
    return Exploration(
        hidden=np.zeros((n, system.hidden_size)),
        labels=np.array([system.subtasks.index(x) for x in labels]),
        successors=np.array(successors),
        parent=np.array(parent),
        access_symbol=np.array(access_symbol),
        closed=True,
        n_steps=0,
    )


def test_rare_drift_is_a_reported_majority_but_a_real_disagreement_splits():
    # 40 states labelled X in a chain on "b" (the last loops); on "a" they go to Y,
    # except the deviant ones, which go to Z.
    system = GRUSystem(
        compile_dfa(DFA.from_table([[1, 0], [1, 1], [2, 2]], ["a", "b"], labels="XYZ")),
        None, alphabet=["a", "b"],
    )  # fmt: skip
    n = 40

    def chain(deviant):
        successors = [[n + deviant(i), min(i + 1, n - 1)] for i in range(n)]
        return _explored(system, ["X"] * n + ["Y", "Z"], [*successors, [n, n], [n + 1, n + 1]],
                         [-1, *range(n - 1), 0, n - 1], [-1] + [1] * (n - 1) + [0, 0])  # fmt: skip

    # One in 40 is drift (default tolerance 5%): one state X, the vote reported.
    rare = chain(lambda i: i == n - 1)
    outcome = cluster_extract(system, exploration=rare)
    assert outcome.dfa.n_states == 2 and outcome.dfa.run_labels(["b"] * 50 + ["a"])[-1] == "Y"
    (conflict,) = outcome.conflicts
    assert conflict.event == "a" and [k for _, k in conflict.votes] == [n - 1, 1]
    assert cluster_extract(system, exploration=rare, conflict_tolerance=0.0).dfa.n_states == n + 2
    # Every other one is a real difference: X splits into two states alternating on "b";
    # only the chain's loop at its end (1 of 20 members) is left to a vote.
    halves = cluster_extract(system, exploration=chain(lambda i: i % 2))
    assert halves.dfa.n_states == 4
    assert [halves.dfa.run_labels(["b"] * k + ["a"])[-1] for k in range(4)] == list("YZYZ")
    (conflict,) = halves.conflicts
    assert conflict.event == "b" and [k for _, k in conflict.votes] == [n // 2 - 1, 1]


def test_exploration_reaches_a_deep_state_past_drifting_copies():
    # A chain p0 -a-> p1 -a-> ... -a-> p4 where eight symbols self-loop. The compiled GRU
    # remembers the last event, so each state has nine hidden copies: breadth-first, a
    # budget of 20 ends at depth 3 among copies; words that show a new label at every
    # step reach p4 first, and the copies that are left go to their label's state.
    drift = [f"d{i}" for i in range(8)]
    spec = DFA.from_table([[min(q + 1, 4)] + [q] * len(drift) for q in range(5)],
                          ["a", *drift], labels=[f"p{q}" for q in range(5)])  # fmt: skip
    result = extract_dfa(compile_dfa(spec), alphabet=spec.events, spec=spec, max_states=20)
    assert result.closed is False and result.n_hidden_states_explored == 20
    assert result.exact, result.spec_counterexample
    word = ["d3", "a", "d0", "a", "a", "d7", "d7", "a", "d1"]
    assert result.dfa.run_labels(word) == spec.run_labels(word)


def test_multi_hot_symbols_are_extracted_as_events():
    spec = DFA.from_table([[1, 0], [1, 0]], ["a", "b"], labels=["p", "q"])
    both = frozenset({"a", "b"})
    for method in METHODS:
        result = extract_dfa(compile_dfa(spec), method=method, alphabet=["a", "b", both])
        assert result.dfa.events == ("a", "b", "a+b")
        system = GRUSystem(compile_dfa(spec), None, alphabet=["a", "b", both])
        for word in (["a+b"], ["a", "a+b", "b"], ["b", "a+b", "a+b"]):
            assert result.dfa.run_labels(word) == system.run_labels(word)


def test_lstar_learns_the_gru_not_the_spec_where_they_differ():
    spec = _labelled_random_dfa(11)
    table = spec.table.copy()
    table[0, 0] = (table[0, 0] + 1) % spec.n_states
    gru_dfa = spec.replace(table=table, labels=tuple(f"L{i % 3}" for i in range(spec.n_states)))
    spec = spec.replace(labels=gru_dfa.labels)
    if _label_difference(gru_dfa, spec) is None:
        pytest.skip("the mutation happened to be invisible")
    result = extract_dfa(compile_dfa(gru_dfa), method="lstar", alphabet=spec.events, spec=spec)
    assert result.exact is False and result.spec_counterexample is not None
    assert _label_difference(result.dfa, _minimal(gru_dfa)) is None
    assert result.spec_disagreements


def test_lstar_with_sampling_oracle_and_abstraction_oracle():
    spec = _labelled_random_dfa(5)
    system = GRUSystem(compile_dfa(spec), None, alphabet=spec.events)
    learned = lstar_extract(system, oracle=SamplingOracle(system, 200, (0, 12)), confirm=False)
    assert _label_difference(learned.dfa, _minimal(spec)) is None
    oracle = AbstractionOracle(system)
    assert oracle.find_counterexample(learned.dfa) is None and oracle.last_closed
    wrong = learned.dfa.replace(labels=(learned.dfa.labels[0],) * learned.dfa.n_states)
    if wrong.labels != learned.dfa.labels:
        word = oracle.find_counterexample(wrong)
        assert system.run_labels(word) != tuple(wrong.run_labels(word))


def test_exploration_budget_gives_a_bounded_result():
    spec = random_dfa(30, ["a", "b"], seed=2).replace(labels=tuple(f"s{i % 2}" for i in range(30)))
    result = extract_dfa(compile_dfa(spec), alphabet=spec.events, max_states=10)
    assert result.closed is False and result.n_hidden_states_explored == 10


def test_bad_settings_raise_extraction_errors():
    model = compile_dfa(DFA.from_table([[0]], ["a"], labels=["p"]))
    with pytest.raises(ExtractionError, match="method"):
        extract_dfa(model, method="kmeans")
    with pytest.raises(ExtractionError, match="unknown extraction setting"):
        extract_dfa(model, max_sates=3)
    with pytest.raises(ExtractionError, match="conflict_tolerance"):
        ExtractionConfig(conflict_tolerance=0.7)
    with pytest.raises(ExtractionError, match="'other'"):
        extract_dfa(model, spec=DFA.from_table([[0]], ["a"], labels=["other"]))


def test_cli_handler_writes_the_dfa(tmp_path, capsys):
    spec = DFA.from_table([[1, 0], [1, 0]], ["a", "b"], labels=["p", "q"])
    folder = tmp_path / "model"
    save_model(compile_dfa(spec, embed_dim=16), folder)
    parser = argparse.ArgumentParser(prog="teamdfa")
    add_extract_parser(parser.add_subparsers(dest="command"))
    out = tmp_path / "extracted.json"
    args = parser.parse_args(["extract", str(folder), "--command", "go", "--embedder", "hashing",
                              "--method", "lstar", "-o", str(out)])  # fmt: skip
    args.json = True
    assert cmd_extract(args) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["method"] == "lstar"
    dfa = from_json(out.read_text())
    assert dfa.run_labels(["a", "b", "a"]) == ("p", "q", "p", "q")


def _outcome_key(outcome):
    return (outcome.dfa, outcome.rounds, outcome.n_rows, outcome.n_columns,
            outcome.spec_disagreements, outcome.converged, outcome.abstraction_closed)  # fmt: skip


@pytest.mark.parametrize("confirm", [False, True])
def test_predicted_answers_give_exactly_the_run_on_the_grus_answers(confirm):
    # With the spec as oracle, L* predicts membership answers by the spec and confirms them
    # on the GRU; a custom oracle (the same spec) disables prediction: same run, same counts.
    calls = {"spec": 0, "oracle": 0}
    for seed in range(12):
        spec = _labelled_random_dfa(100 + seed)
        runs = []
        for name, kwargs in (("spec", {"spec": spec}), ("oracle", {"oracle": SpecOracle(spec)})):
            system = GRUSystem(compile_dfa(spec), None, alphabet=(*spec.events, NO_EVENT))
            step_labels = system.step_labels

            def counted(*args, name=name, step_labels=step_labels):
                calls[name] += 1
                return step_labels(*args)

            system.step_labels = counted
            outcome = lstar_extract(system, confirm=confirm, **kwargs)
            runs.append((_outcome_key(outcome), system.query_count, system.step_count))
        assert runs[0] == runs[1], seed
    # The predicted run steps the GRU once per depth of its trie, not a few times per round.
    assert calls["spec"] < calls["oracle"]


def test_a_wrong_prediction_restarts_on_the_grus_answers():
    spec = _labelled_random_dfa(11)
    table = spec.table.copy()
    table[0, 0] = (table[0, 0] + 1) % spec.n_states
    gru_dfa = spec.replace(table=table, labels=tuple(f"L{i % 3}" for i in range(spec.n_states)))
    spec = spec.replace(labels=gru_dfa.labels)
    assert _label_difference(gru_dfa, spec) is not None
    model = compile_dfa(gru_dfa)
    predicted = lstar_extract(GRUSystem(model, None, alphabet=spec.events), spec=spec)
    plain = lstar_extract(GRUSystem(model, None, alphabet=spec.events), oracle=SpecOracle(spec))
    assert _outcome_key(predicted) == _outcome_key(plain)
    assert predicted.spec_disagreements and _label_difference(predicted.dfa, gru_dfa) is None


def _reference_leaders(points, labels, candidates, threshold):
    """The abstraction oracle's greedy leader clustering, one candidate at a time."""
    part = np.full(points.shape[0], -1)
    for i in candidates.tolist():
        if part[i] < 0:
            part[i] = i
            pending = [j for j in candidates.tolist() if j > i and part[j] < 0]
            pending = np.array([j for j in pending if labels[j] == labels[i]], dtype=np.int64)
            if pending.size:
                close = ((points[pending] - points[i]) ** 2).sum(1) <= threshold
                part[pending[close]] = i
    return part[candidates]


@settings(max_examples=60, deadline=None)
@given(
    st.integers(2, 60), st.integers(1, 8), st.integers(1, 4), st.integers(0, 2**31),
    st.sampled_from([0.0, 1e-4, 0.01, 0.25, 4.0]), st.booleans(),
)  # fmt: skip
def test_leader_clustering_equals_the_one_by_one_loop(n, dim, n_centers, seed, spread, on_grid):
    rng = np.random.default_rng(seed)
    centers = rng.normal(size=(n_centers, dim))
    points = centers[rng.integers(0, n_centers, n)] + spread * rng.normal(size=(n, dim))
    if on_grid:  # duplicates and pairs exactly at the threshold
        points = np.round(points, 1)
    labels = rng.integers(0, 2, n)
    candidates = np.sort(rng.choice(n, size=int(rng.integers(1, n + 1)), replace=False))
    threshold = float(rng.choice([0.0, 0.01, 0.04, 1.0]))
    if on_grid and candidates.size > 1:
        threshold = float(((points[candidates[0]] - points[candidates[1]]) ** 2).sum())
    np.testing.assert_array_equal(
        _leaders(points, labels, candidates, threshold),
        _reference_leaders(points, labels, candidates, threshold),
    )


# ----------------------------------------------------------- the exploration's helpers
def _naive_nearest(points, point_labels, known, known_labels, threshold):
    """Brute force: the nearest same-label known state (any label when none shares it)."""
    index, best = [], []
    for p, label in zip(points, point_labels, strict=True):
        d2 = ((known - p) ** 2).sum(1)
        same = np.flatnonzero(known_labels == label)
        if not same.size:  # nothing known at all: -1 whatever the threshold
            index.append(int(d2.argmin()) if np.isinf(threshold) and d2.size else -1)
            best.append(np.inf)
            continue
        j = same[d2[same].argmin()]
        index.append(int(j) if d2[j] <= threshold else -1)
        best.append(d2[j])
    return np.array(index), np.array(best)


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n_points=st.integers(0, 30),
    n_known=st.integers(0, 12),
    n_labels=st.integers(1, 4),
    threshold=st.sampled_from([0.0, 0.05, 0.5, np.inf]),
    chunk=st.sampled_from([1, 7, 4096]),
)
@example(seed=0, n_points=1, n_known=0, n_labels=1, threshold=np.inf, chunk=1)  # none known
@example(seed=1, n_points=6, n_known=3, n_labels=3, threshold=0.05, chunk=1)
def test_nearest_is_the_brute_force_nearest(seed, n_points, n_known, n_labels, threshold, chunk):
    from teamdfa.extract.cluster import _nearest

    rng = np.random.default_rng(seed)
    known = rng.normal(size=(n_known, 5))
    # Points near known states too, so that finite thresholds both hit and miss.
    points = rng.normal(size=(n_points, 5))
    if n_known:
        points[::2] = known[rng.integers(0, n_known, size=points[::2].shape[0])] + 0.1 * points[::2]
    point_labels = rng.integers(0, n_labels, size=n_points)
    known_labels = rng.integers(0, n_labels, size=n_known)
    index, best = _nearest(points, point_labels, known, known_labels, threshold, chunk=chunk)
    expected_index, expected_best = _naive_nearest(
        points, point_labels, known, known_labels, threshold
    )
    np.testing.assert_allclose(best, expected_best, atol=1e-9)
    # Equal distances may pick either index: compare the distances the indices give.
    for i, (got, want) in enumerate(zip(index, expected_index, strict=True)):
        assert (got < 0) == (want < 0)
        if got >= 0:
            d = ((known[[got, want]] - points[i]) ** 2).sum(1)
            assert d[0] == pytest.approx(d[1], abs=1e-9)


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    size=st.integers(1, 40),
    room=st.integers(1, 40),
    threshold=st.sampled_from([0.0, 0.3, 2.0]),
)
def test_cheapest_promotes_greedily_in_order(seed, size, room, threshold):
    """The oldest of the cheapest successors, skipping one close to an earlier promoted
    one of its label, at most ``room``."""
    from teamdfa.extract.cluster import _cheapest, _Pool

    rng = np.random.default_rng(seed)
    pool = _Pool(3)
    cost = rng.integers(0, 2, size=size)
    pool.add(
        rng.integers(0, 3, size=(size, 3)).astype(float),  # duplicates are likely
        rng.integers(0, 2, size=size),
        np.zeros(size, dtype=np.int64),
        np.arange(size),
        np.zeros(size, dtype=np.int64),
        np.full(size, np.inf),
        cost,
    )
    depth = np.zeros(1, dtype=np.int64)
    chosen = _cheapest(pool, np.ones(size, dtype=bool), depth, room, threshold).tolist()
    expected: list[int] = []
    for i in np.flatnonzero(cost == cost.min()).tolist():
        if len(expected) == room:
            break
        close = [
            j
            for j in expected
            if pool.label[j] == pool.label[i]
            and ((pool.hidden[j] - pool.hidden[i]) ** 2).sum() <= threshold
        ]
        if not close:
            expected.append(i)
    assert chosen == expected
