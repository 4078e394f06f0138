"""DFA extraction by clustering the GRU's reachable hidden states (quantization + refinement).

Algorithm (after Omlin & Giles 1996 and Wang et al. 2018, "An empirical evaluation of rule
extraction from recurrent neural networks", with the refinement of Weiss et al. 2018's
partitioning in mind):

1. **Explore** (:func:`explore`): one batched cell step per round for every new
   representative and every alphabet symbol. A successor within ``merge_distance``
   (Euclidean) of a known state *with the same decoded label* is that state (hidden
   states never repeat exactly, so rounding never closes; distance-based merging does);
   otherwise it waits to become one. Waiting states are promoted by uniform cost, the
   cost of a word being its *drift*, the steps that show no label new to the word: a
   trained GRU's state drifts a little on every symbol it ignores, and breadth-first
   layers over a large alphabet fill any budget with such copies long before the deep
   states (the third flag, the second rescue) are reached, while the GRU stays closest
   to its training on the short, purposeful words. When ``max_states`` is reached, the
   waiting successors go to their nearest known state of the same label.
2. **Cluster** within each decoder-label group: k-means from scikit-learn,
   over-clustering it (``clusters_per_label`` per group, 8 by default; the trap of
   k = number of spec states is that it merges states), or the group itself
   (``clusters_per_label=1``: the coarsest start, no seed dependence; refinement then
   splits exactly what the explored transitions tell apart). Clustering across labels is
   what merges states: states of one DFA state can lie further apart than states of two
   different ones. Over-clustered DFA states come back together in step 4.
3. **Refine** (Moore's partition refinement on the explored graph, i.e. grouping the
   states by their label trajectories, a Nerode-style signature): a cluster whose
   members disagree on a successor cluster is split by successor, until
   transition-consistent, unless at least ``1 - conflict_tolerance`` of its members
   agree (default 5%: a trained GRU's far-drifted states flip a label now and then;
   a cluster of fewer than 20 members is split on any disagreement). The remaining
   disagreements are majority votes, reported as :class:`Conflict` (never "the last
   observed transition wins").
4. **Quotient and minimize** with :func:`teamdfa.automata.minimize.minimize` (``by="labels"``).

Examples:
    >>> from teamdfa.automata.dfa import DFA
    >>> from teamdfa.extract.compile import compile_dfa
    >>> from teamdfa.extract.sul import GRUSystem
    >>> spec = DFA.from_table([[1, 0], [2, 0], [2, 2]], ["a", "b"], labels=["p", "p", "q"])
    >>> outcome = cluster_extract(GRUSystem(compile_dfa(spec), None, alphabet=["a", "b"]))
    >>> outcome.dfa.n_states, outcome.dfa.run_labels(["a", "a", "b"])
    (3, ('p', 'p', 'q', 'q'))
    >>> outcome.non_unanimous_fraction
    0.0
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from teamdfa.automata.dfa import DFA
from teamdfa.automata.minimize import minimize
from teamdfa.automata.ops import canonical

from .sul import GRUSystem

__all__ = ["ClusterOutcome", "Conflict", "Exploration", "cluster_extract", "explore"]


@dataclass(frozen=True)
class Conflict:
    """A transition decided by majority: members of one state went to several successors.

    Attributes:
        state: the extracted (minimized) state whose members disagreed.
        access_word: an explored word reaching that state (of its first-explored member).
        event: the symbol.
        votes: ``((successor state, number of explored members), ...)``, largest first;
            the first is the transition taken (``-1``: a successor that only minority
            votes reached, so not a state of the DFA).
    """

    state: int
    access_word: tuple[str, ...]
    event: str
    votes: tuple[tuple[int, int], ...]


@dataclass
class Exploration:
    """The explored, deduplicated hidden states (``N`` of them) and their transitions.

    Attributes:
        hidden: ``(N, H)`` representative hidden states; row 0 is the initial state.
        labels: ``(N,)`` decoded sub-task indices.
        successors: ``(N, A)`` index of the representative each symbol leads to.
        parent: ``(N,)`` parent representative (-1 for the root) and ``access_symbol``
            ``(N,)`` the symbol from the parent: the exploration tree (parents come
            before children), whose words are the cheapest in :func:`explore`'s order.
        closed: whether the BFS closed within ``max_states`` (no successor mapped by force).
        n_steps: GRU cell steps used.
    """

    hidden: np.ndarray
    labels: np.ndarray
    successors: np.ndarray
    parent: np.ndarray
    access_symbol: np.ndarray
    closed: bool
    n_steps: int

    def access_word(self, index: int) -> tuple[int, ...]:
        """Symbol indices of the exploration-tree word reaching representative ``index``."""
        word = []
        while self.parent[index] >= 0:
            word.append(int(self.access_symbol[index]))
            index = int(self.parent[index])
        return tuple(reversed(word))


@dataclass
class ClusterOutcome:
    """What :func:`cluster_extract` found (wrapped by :class:`~.extraction.ExtractionResult`)."""

    dfa: DFA
    exploration: Exploration
    state_of: np.ndarray
    """``(N,)`` extracted state of each explored representative."""
    n_clusters: int
    """Clusters after refinement, before minimization."""
    n_initial_clusters: int
    """Clusters from k-means (per label group), before refinement."""
    non_unanimous_fraction: float
    conflicts: list[Conflict] = field(default_factory=list)
    self_consistency: float = 1.0
    """Fraction of explored states whose access word leads, in the extracted DFA, to the
    state their cluster became (1.0 = every explored path agrees with the DFA)."""


def explore(
    system: GRUSystem,
    *,
    merge_distance: float = 1e-3,
    max_states: int = 2000,
    max_depth: int | None = None,
) -> Exploration:
    """Uniform-cost exploration of the GRU's hidden states with distance-based dedup.

    Every representative is stepped on every symbol (one batched cell step per round). A
    successor within ``merge_distance`` (Euclidean) of a representative with the same
    decoded label is that representative (hidden states never repeat exactly, so rounding
    never closes; distance-based merging does); the others wait, and become
    representatives in order of their *drift*: the number of steps of their word that
    reached no label new to the word, then its length. A step to a label the word has
    not shown yet costs nothing; one that keeps the label (a symbol the state ignores,
    after which a trained GRU's state only drifts) or returns to an earlier one costs
    one. So the budget goes first to every state reachable by words that show a new
    label at every step, however deep, then to those with one, two, ... other steps,
    instead of filling breadth-first layers with drifted copies of the first states.
    Each round promotes the waiting successors of the cheapest (drift, length), greedily
    deduplicated among themselves.

    Args:
        system: the GRU for one command; its ``events`` are the symbols explored.
        merge_distance: a successor this close to a known state with the same label is
            that state; the exploration closes when every successor is.
        max_states: at most this many representatives; then the waiting successors go
            to their nearest representative of the same label (of any label if none has
            it).
        max_depth: representatives have access words of at most this length (deeper
            successors go to their nearest representative); ``None`` = no limit.

    Returns:
        The :class:`Exploration`.
    """
    n_symbols = len(system.events)
    capacity = max(1, int(max_states))
    deepest = np.inf if max_depth is None else int(max_depth)
    threshold = float(merge_distance) ** 2
    hidden = np.empty((capacity, system.hidden_size))
    hidden[0] = system.initial_hidden()
    labels = np.empty(capacity, dtype=np.int64)
    labels[0] = system.labels(hidden[:1])[0]
    successors = np.full((capacity, n_symbols), -1, dtype=np.int64)
    parent = np.full(capacity, -1, dtype=np.int64)
    access_symbol = np.full(capacity, -1, dtype=np.int64)
    depth = np.zeros(capacity, dtype=np.int64)
    drift = np.zeros(capacity, dtype=np.int64)
    shown = np.zeros((capacity, len(system.subtasks)), dtype=bool)  # labels on the word
    shown[0, labels[0]] = True
    pool = _Pool(system.hidden_size)
    count, promoted, steps = 1, np.array([0]), 0
    while True:
        pool.approach(hidden[promoted], labels[promoted], promoted)
        sources = np.repeat(promoted, n_symbols)
        symbols = np.tile(np.arange(n_symbols), promoted.size)
        nxt = system.step_symbols(hidden[sources], symbols)
        steps += sources.size
        nxt_labels = system.labels(nxt)
        near, d2 = _nearest(nxt, nxt_labels, hidden[:count], labels[:count], np.inf)
        cost = drift[sources] + shown[sources, nxt_labels]
        pool.add(nxt, nxt_labels, sources, symbols, near, d2, cost)
        placed = pool.d2 <= threshold
        successors[pool.source[placed], pool.symbol[placed]] = pool.near[placed]
        pool.keep(~placed)
        promotable = depth[pool.source] + 1 <= deepest
        if not pool.size or count >= capacity or not promotable.any():
            break
        chosen = _cheapest(pool, promotable, depth, capacity - count, threshold)
        promoted = np.arange(count, count + chosen.size)
        hidden[promoted], labels[promoted] = pool.hidden[chosen], pool.label[chosen]
        parent[promoted], access_symbol[promoted] = pool.source[chosen], pool.symbol[chosen]
        depth[promoted] = depth[pool.source[chosen]] + 1
        drift[promoted] = pool.cost[chosen]
        shown[promoted] = shown[pool.source[chosen]]
        shown[promoted, labels[promoted]] = True
        successors[pool.source[chosen], pool.symbol[chosen]] = promoted
        count += chosen.size
        rest = np.ones(pool.size, dtype=bool)
        rest[chosen] = False
        pool.keep(rest)
    closed = not pool.size
    if pool.size:
        # Budget spent: the rest go to the nearest representative of the same label (of
        # any label if none has it).
        successors[pool.source, pool.symbol] = _nearest(
            pool.hidden, pool.label, hidden[:count], labels[:count], np.inf
        )[0]
    return Exploration(
        hidden=hidden[:count].copy(),
        labels=labels[:count].copy(),
        successors=successors[:count].copy(),
        parent=parent[:count].copy(),
        access_symbol=access_symbol[:count].copy(),
        closed=closed,
        n_steps=steps,
    )


def cluster_extract(
    system: GRUSystem,
    *,
    seed: int = 0,
    merge_distance: float = 1e-3,
    max_states: int = 2000,
    max_depth: int | None = None,
    clusters_per_label: int = 8,
    conflict_tolerance: float = 0.05,
    exploration: Exploration | None = None,
) -> ClusterOutcome:
    """Extract a DFA (labels = sub-task names, no accepting states) by clustering.

    Args:
        system: the GRU for one command; its alphabet is the extracted DFA's.
        seed: k-means seed (the result is the same DFA for every seed when the clusters
            are transition-consistent).
        merge_distance, max_states, max_depth: see :func:`explore`.
        clusters_per_label: k-means clusters per decoder-label group (over-clustering;
            refinement and minimization merge what should be one state); ``1``: start
            from the label groups.
        conflict_tolerance: a cluster is split on an event unless at least
            ``1 - conflict_tolerance`` of its members agree on the successor; ``0`` =
            split until unanimous.
        exploration: reuse an :func:`explore` result.
    """
    if exploration is None:
        exploration = explore(
            system, merge_distance=merge_distance, max_states=max_states, max_depth=max_depth
        )
    ex = exploration
    initial = _initial_clusters(ex.hidden, ex.labels, clusters_per_label, seed)
    n_initial = int(initial.max()) + 1
    clusters = _refine(initial, ex.successors, conflict_tolerance)
    n_clusters = int(clusters.max()) + 1
    table, votes = _majority(clusters, ex.successors, n_clusters)
    cluster_label = np.zeros(n_clusters, dtype=np.int64)
    cluster_label[clusters] = ex.labels
    quotient = DFA._unchecked(
        events=system.events,
        states=tuple(range(n_clusters)),
        table=table,
        initial=int(clusters[0]),
        accepting=frozenset(),
        labels=tuple(system.subtasks[c] for c in cluster_label),
    )
    dfa, block = _minimized(quotient)
    state_of = block[clusters]
    conflicts, non_unanimous = _conflicts(votes, clusters, block, ex, system)
    # Self-consistency: does the DFA, run on each explored access word, agree with the
    # state its representative was put in?
    reached = _run_tree(dfa, ex)
    return ClusterOutcome(
        dfa=dfa,
        exploration=ex,
        state_of=state_of,
        n_clusters=n_clusters,
        n_initial_clusters=n_initial,
        non_unanimous_fraction=non_unanimous / max(1, n_clusters * len(system.events)),
        conflicts=conflicts,
        self_consistency=float((reached == state_of).mean()),
    )


# ------------------------------------------------------------------------ helpers
class _Pool:
    """The successors :func:`explore` has not placed yet, as parallel arrays."""

    def __init__(self, hidden_size: int) -> None:
        self.hidden = np.empty((0, hidden_size))
        self.label = np.empty(0, dtype=np.int64)
        self.source = np.empty(0, dtype=np.int64)
        self.symbol = np.empty(0, dtype=np.int64)
        self.near = np.empty(0, dtype=np.int64)
        self.d2 = np.empty(0)
        self.cost = np.empty(0, dtype=np.int64)

    @property
    def size(self) -> int:
        return int(self.label.size)

    def add(self, hidden, label, source, symbol, near, d2, cost) -> None:
        self.hidden = np.concatenate([self.hidden, hidden])
        self.label = np.concatenate([self.label, label])
        self.source = np.concatenate([self.source, source])
        self.symbol = np.concatenate([self.symbol, symbol])
        self.near = np.concatenate([self.near, near])
        self.d2 = np.concatenate([self.d2, d2])
        self.cost = np.concatenate([self.cost, cost])

    def keep(self, mask: np.ndarray) -> None:
        for name in ("hidden", "label", "source", "symbol", "near", "d2", "cost"):
            setattr(self, name, getattr(self, name)[mask])

    def approach(self, hidden: np.ndarray, labels: np.ndarray, index: np.ndarray) -> None:
        """New representatives ``index`` (their ``hidden`` states and ``labels``): update
        each waiting successor's nearest representative of its label."""
        if not self.size:
            return
        near, d2 = _nearest(self.hidden, self.label, hidden, labels, np.inf)
        closer = d2 < self.d2
        self.near[closer] = index[near[closer]]
        self.d2[closer] = d2[closer]


def _cheapest(
    pool: _Pool, promotable: np.ndarray, depth: np.ndarray, room: int, threshold: float
) -> np.ndarray:
    """The waiting successors to promote: those of the smallest (drift, length), oldest
    first, at most ``room``; one within ``merge_distance`` of an earlier one of its label
    waits (the next round places it there)."""
    length = depth[pool.source] + 1
    key = np.where(promotable, pool.cost * (int(length.max()) + 1) + length, np.iinfo(np.int64).max)
    group = np.flatnonzero(key == key.min())
    # Greedy, in order: a candidate is promoted unless it is close to one promoted
    # before it, i.e. the leaders of the greedy leader clustering, the first ``room``.
    leader = _leaders(pool.hidden, pool.label, group, threshold)
    return group[leader == group][:room]


def _leaders(
    points: np.ndarray, labels: np.ndarray, candidates: np.ndarray, threshold: float
) -> np.ndarray:
    """Greedy leader clustering of ``points[candidates]`` (``candidates`` ascending): in
    order, a candidate not yet taken leads, and takes every later candidate with its label
    within squared distance ``threshold``. Returns each candidate's leader (an index into
    ``points``).

    The pairs within reach are found without comparing all pairs: a projection on a unit
    direction never lengthens a distance, so every such pair lies in a window of the
    candidates sorted by one projection and agrees within the radius on three more; the
    pairs left are checked exactly.
    """
    leader = candidates.copy()
    if candidates.size < 2:
        return leader
    directions = np.random.default_rng(0).standard_normal((points.shape[1], 4))
    directions /= np.linalg.norm(directions, axis=0)
    radius = float(np.sqrt(threshold)) if threshold > 0 else 0.0
    group_labels = labels[candidates]
    for value in np.unique(group_labels).tolist():
        members = np.flatnonzero(group_labels == value)
        if members.size < 2:
            continue
        cloud = points[candidates[members]]
        neighbours: list[list[int]] = [[] for _ in range(members.size)]
        for first, second in _close_pairs(cloud, directions, radius, threshold):
            neighbours[first].append(second)
        taken = [False] * members.size
        owner = members.tolist()
        for k in range(members.size):
            if taken[k] or not neighbours[k]:
                continue
            for j in neighbours[k]:
                if not taken[j]:
                    taken[j] = True
                    owner[j] = members[k]
        positions = np.asarray(owner, dtype=np.int64)
        leader[members] = candidates[positions]
    return leader


def _close_pairs(cloud: np.ndarray, directions: np.ndarray, radius: float, threshold: float):
    """The pairs ``(i, j)``, ``i < j``, of rows of ``cloud`` within squared distance
    ``threshold`` (``radius`` its square root), as ``(i, j)`` int tuples in ``i`` order."""
    projected = cloud @ directions  # (m, 4)
    # Margin for the rounding of the projections.
    margin = radius * (1 + 1e-9) + 1e-9 * (1.0 + float(np.abs(projected).max()))
    order = np.argsort(projected[:, 0], kind="stable")
    ordered = projected[order, 0]
    ends = np.searchsorted(ordered, ordered + margin, side="right")
    counts = ends - np.arange(order.size) - 1
    found_first, found_second = [], []
    budget = 1 << 20
    lo = 0
    while lo < order.size:
        # A chunk of window starts holding about ``budget`` pairs.
        hi = int(np.searchsorted(np.cumsum(counts[lo:]), budget, side="right")) + lo + 1
        hi = min(max(hi, lo + 1), order.size)
        sizes = counts[lo:hi]
        total = int(sizes.sum())
        if total:
            a = np.repeat(np.arange(lo, hi), sizes)
            offsets = np.arange(total) - np.repeat(np.cumsum(sizes) - sizes, sizes)
            i, j = order[a], order[a + 1 + offsets]
            keep = (np.abs(projected[i, 1:] - projected[j, 1:]) <= margin).all(1)
            i, j = i[keep], j[keep]
            i, j = np.minimum(i, j), np.maximum(i, j)
            # The leader clustering's own test, ``(later - leader) ** 2`` summed.
            close = ((cloud[j] - cloud[i]) ** 2).sum(1) <= threshold
            found_first.append(i[close])
            found_second.append(j[close])
        lo = hi
    if not found_first:
        return []
    first, second = np.concatenate(found_first), np.concatenate(found_second)
    by_first = np.lexsort((second, first))
    return list(zip(first[by_first].tolist(), second[by_first].tolist(), strict=True))


def _nearest(
    points: np.ndarray,
    point_labels: np.ndarray,
    known: np.ndarray,
    known_labels: np.ndarray,
    threshold: float,
    chunk: int = 4096,
) -> tuple[np.ndarray, np.ndarray]:
    """Index of the nearest known state with the same label within ``threshold`` (squared
    distance), else -1 (with ``threshold=inf``: of any label when none shares it).

    Returns:
        ``(index, d2)``: the index (or -1) and the squared distance to the nearest known
        state of the same label (``inf`` when there is none).
    """
    out = np.full(points.shape[0], -1, dtype=np.int64)
    best = np.full(points.shape[0], np.inf)
    if not points.shape[0] or not known.shape[0]:
        return out, best
    point_sq = np.einsum("ij,ij->i", points, points)
    known_sq = np.einsum("ij,ij->i", known, known)
    # One label at a time: only same-label pairs are measured.
    for label in np.unique(point_labels).tolist():
        rows = np.flatnonzero(point_labels == label)
        columns = np.flatnonzero(known_labels == label)
        if not columns.size:
            if np.isinf(threshold):  # the nearest of any label; its distance stays inf
                out[rows] = _closest(points[rows], point_sq[rows], known, known_sq, chunk)[0]
            continue
        index, dist = _closest(
            points[rows], point_sq[rows], known[columns], known_sq[columns], chunk
        )
        out[rows] = np.where(dist <= threshold, columns[index], -1)
        best[rows] = dist
    return out, best


def _closest(
    points: np.ndarray, point_sq: np.ndarray, known: np.ndarray, known_sq: np.ndarray, chunk: int
) -> tuple[np.ndarray, np.ndarray]:
    """Index of the nearest of ``known`` for every point, and the squared distance."""
    index = np.empty(points.shape[0], dtype=np.int64)
    dist = np.empty(points.shape[0])
    for lo in range(0, points.shape[0], chunk):
        block = points[lo : lo + chunk]
        # |p - k|^2 = |p|^2 - 2 p.k + |k|^2; |p|^2 does not change the argmin over k.
        d2 = block @ known.T
        d2 *= -2.0
        d2 += known_sq
        near = d2.argmin(1)
        index[lo : lo + chunk] = near
        dist[lo : lo + chunk] = d2[np.arange(block.shape[0]), near] + point_sq[lo : lo + chunk]
    np.maximum(dist, 0.0, out=dist)
    return index, dist


def _initial_clusters(
    hidden: np.ndarray, labels: np.ndarray, per_label: int, seed: int
) -> np.ndarray:
    """k-means within each decoder-label group; cluster ids numbered group by group."""
    clusters = np.empty(labels.size, dtype=np.int64)
    offset = 0
    for label in np.unique(labels):
        members = np.flatnonzero(labels == label)
        k = min(per_label, members.size)
        if k == members.size or k <= 1:
            assignment = np.arange(members.size) if k > 1 else np.zeros(members.size, np.int64)
        else:
            points = hidden[members]
            distinct = np.unique(points, axis=0).shape[0]
            if distinct <= k:
                assignment = np.unique(points, axis=0, return_inverse=True)[1].reshape(-1)
            else:
                assignment = _kmeans(points, k, seed)
        clusters[members] = offset + _dense(assignment)
        offset = int(clusters[members].max()) + 1
    return clusters


def _kmeans(points: np.ndarray, k: int, seed: int) -> np.ndarray:
    try:
        from sklearn.cluster import KMeans
    except ImportError as error:  # pragma: no cover - scikit-learn is a dependency
        raise ImportError(
            "clustering extraction needs scikit-learn: pip install scikit-learn"
        ) from error
    model = KMeans(n_clusters=k, n_init=1, random_state=seed, max_iter=50)
    return model.fit_predict(points).astype(np.int64)


def _dense(ids: np.ndarray) -> np.ndarray:
    """Renumber ids ``0..m-1`` in order of first appearance."""
    _, first, inverse = np.unique(ids, return_index=True, return_inverse=True)
    rank = np.empty(first.size, dtype=np.int64)
    rank[np.argsort(first)] = np.arange(first.size)
    return rank[inverse.reshape(-1)]


def _refine(clusters: np.ndarray, successors: np.ndarray, tolerance: float) -> np.ndarray:
    """Split clusters whose members disagree on a successor cluster (by more than
    ``tolerance``), until stable."""
    clusters = _dense(clusters)
    while True:
        n = int(clusters.max()) + 1
        size = np.bincount(clusters, minlength=n)
        key = clusters.copy()
        for symbol in range(successors.shape[1]):
            succ = clusters[successors[:, symbol]]
            pair = clusters * n + succ
            pairs, counts = np.unique(pair, return_counts=True)
            top = np.zeros(n, dtype=np.int64)
            np.maximum.at(top, pairs // n, counts)
            split = top < np.ceil((1.0 - tolerance) * size - 1e-9)
            if split.any():
                # Members of a cluster that must split are told apart by their successor.
                key = _dense(np.where(split[clusters], key * (n + 1) + succ + 1, key * (n + 1)))
        if int(key.max()) + 1 == n:
            return clusters
        clusters = key


def _majority(
    clusters: np.ndarray, successors: np.ndarray, n: int
) -> tuple[np.ndarray, list[list[tuple[np.ndarray, np.ndarray]]]]:
    """Successor table of the cluster quotient by majority vote (ties: smallest cluster),
    and the votes ``(successor clusters, counts)`` per (cluster, symbol)."""
    table = np.empty((n, successors.shape[1]), dtype=np.int64)
    votes: list[list[tuple[np.ndarray, np.ndarray]]] = [[] for _ in range(n)]
    for symbol in range(successors.shape[1]):
        pair = clusters * n + clusters[successors[:, symbol]]
        pairs, counts = np.unique(pair, return_counts=True)
        source, target = pairs // n, pairs % n
        # Per source cluster: most votes first, ties to the smaller target.
        order = np.lexsort((target, -counts, source))
        source, target, counts = source[order], target[order], counts[order]
        starts = np.searchsorted(source, np.arange(n + 1))
        table[:, symbol] = target[starts[:-1]]
        for c in range(n):
            votes[c].append((target[starts[c] : starts[c + 1]], counts[starts[c] : starts[c + 1]]))
    return table, votes


def _minimized(quotient: DFA) -> tuple[DFA, np.ndarray]:
    """Minimal DFA (by labels), states renamed 0..n-1 in canonical order, and the block of
    every quotient state (-1 if unreachable)."""
    dfa = minimize(quotient, by="labels")
    dfa = canonical(dfa.replace(states=tuple(range(dfa.n_states))))
    block = _map_states(quotient, dfa)
    return dfa, block


def _map_states(big: DFA, small: DFA) -> np.ndarray:
    """For each state of ``big``, the state of the equivalent ``small`` it corresponds to
    (found by a joint BFS from the initial states); -1 if unreachable."""
    block = np.full(big.n_states, -1, dtype=np.int64)
    block[big.initial] = small.initial
    queue = [big.initial]
    while queue:
        nxt = []
        for q in queue:
            for e in range(big.n_events):
                p = int(big.table[q, e])
                if block[p] < 0:
                    block[p] = small.table[block[q], e]
                    nxt.append(p)
        queue = nxt
    return block


def _run_tree(dfa: DFA, ex: Exploration) -> np.ndarray:
    """State of ``dfa`` reached by each representative's BFS-tree access word."""
    reached = np.empty(ex.parent.size, dtype=np.int64)
    reached[0] = dfa.initial
    for i in range(1, ex.parent.size):  # parents come before children
        reached[i] = dfa.table[reached[ex.parent[i]], ex.access_symbol[i]]
    return reached


def _conflicts(votes, clusters, block, ex: Exploration, system: GRUSystem):
    """Non-unanimous (cluster, symbol) votes, as conflicts between extracted states."""
    conflicts: list[Conflict] = []
    non_unanimous = 0
    first_member = np.full(int(clusters.max()) + 1, -1, dtype=np.int64)
    for i in range(clusters.size - 1, -1, -1):
        first_member[clusters[i]] = i
    for c, per_symbol in enumerate(votes):
        for symbol, (targets, counts) in enumerate(per_symbol):
            if targets.size <= 1:
                continue
            tally: dict[int, int] = {}
            for t, k in zip(targets.tolist(), counts.tolist(), strict=True):
                tally[int(block[t])] = tally.get(int(block[t]), 0) + k
            if len(tally) == 1:
                continue  # the successors were equivalent after minimization
            non_unanimous += 1
            word = tuple(system.events[s] for s in ex.access_word(int(first_member[c])))
            conflicts.append(
                Conflict(
                    state=int(block[c]),
                    access_word=word,
                    event=system.events[symbol],
                    votes=tuple(sorted(tally.items(), key=lambda kv: (-kv[1], kv[0]))),
                )
            )
    return conflicts, non_unanimous
