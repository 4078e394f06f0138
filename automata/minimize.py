"""DFA minimization by partition refinement: vectorized Moore rounds, then Hopcroft's worklist.

Algorithm. Unreachable states are dropped first (the canonical breadth-first
numbering of :func:`.ops.canonical`). The initial partition groups states by
acceptance (``by="language"``) or by (label, acceptance) (``by="labels"``, the
Moore-machine view where a state's output is its sub-task). It is refined by:

1. Moore's rounds (Moore 1956): each state's signature is its block and the
   blocks of its successors on every event; states with equal signatures stay
   together. A round is a handful of numpy passes (signatures are hashed to
   ``uint64``, sorted, and the grouping is verified exactly against the
   signatures, with an exact fallback on a hash collision), so rounds are cheap,
   but a chain of ``n`` states needs ``n`` of them.
2. When the rounds stop making progress (few new blocks per round, not
   shrinking), refinement continues with Hopcroft's algorithm (Hopcroft 1971),
   "process the smaller half", on a refinable partition in the style of
   Valmari and Lehtinen (2008) / Valmari (2012): states kept in an array where
   every block is a contiguous range, inverse transitions in CSR form. It starts
   from the current partition P with the worklist holding every piece of each
   previous-round block except its largest piece: P is stable with respect to
   the previous partition, so this is a valid Hopcroft state and the result is
   the coarsest stable refinement, i.e. the minimal DFA.

The minimal DFA's states are named (and labelled) by their representative, the
member of least breadth-first index (for the initial block: the initial state);
it is returned in canonical breadth-first order.

Examples:
    >>> from teamdfa.automata.dfa import DFA
    >>> d = DFA.from_table([[1, 2], [3, 3], [3, 3], [3, 3]], ["a", "b"], accepting=[3])
    >>> m = minimize(d)
    >>> m.n_states, m.states
    (3, (0, 1, 3))
    >>> is_minimal(m), is_minimal(d)
    (True, False)
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from .dfa import DFA, pick
from .errors import SpecError
from .ops import canonical

__all__ = ["is_minimal", "minimize", "partition"]

By = Literal["language", "labels"]

#: Random odd multipliers for the signature hash (fixed, so results are deterministic).
_MULTIPLIERS = np.random.default_rng(0x7EA3DFA).integers(1, 2**63, size=4096, dtype=np.uint64) | 1


def minimize(d: DFA, by: By = "language") -> DFA:
    """The minimal DFA equivalent to ``d``.

    Args:
        d: any DFA.
        by: ``"language"`` merges states accepting the same words;
            ``"labels"`` merges states only if they also produce the same label
            (sub-task) sequence on every word (Moore equivalence).

    Returns:
        The minimal DFA in canonical order; states named and labelled by their
        representative.

    Examples:
        >>> from teamdfa.automata.dfa import DFA
        >>> d = DFA.from_table([[1], [0]], ["tick"], accepting=[0, 1], states=["a", "b"])
        >>> minimize(d).states
        ('a',)
        >>> minimize(d, by="labels").states
        ('a', 'b')
    """
    c = canonical(d)
    blocks = partition(c, by=by, canonical_input=True)
    count = int(blocks.max()) + 1
    if count == c.n_states:
        return c
    # Least member of each block: scatter indices in reverse, the last write wins.
    first = np.empty(count, dtype=np.int64)
    first[blocks[::-1]] = np.arange(c.n_states - 1, -1, -1)
    if not np.array_equal(blocks[first], np.arange(count)):  # pragma: no cover - numpy contract
        _, first = np.unique(blocks, return_index=True)
    representatives = np.sort(first)
    rank = np.empty(count, dtype=np.int64)
    rank[blocks[representatives]] = np.arange(count)
    new_block = rank[blocks]
    table = new_block[c.table[representatives]]
    accepting = np.flatnonzero(c.accepting_mask()[representatives])
    index = representatives.tolist()
    states = pick(c.states, index)
    labels = states if c.labels is c.states else pick(c.labels, index)
    return DFA._unchecked(
        events=c.events,
        states=states,
        table=table,
        initial=0,
        accepting=frozenset(accepting.tolist()),
        labels=labels,
    )


def is_minimal(d: DFA, by: By = "language") -> bool:
    """Whether every state of ``d`` is reachable and no two states are equivalent.

    Examples:
        >>> from teamdfa.automata.dfa import DFA
        >>> is_minimal(DFA.from_table([[1], [0]], ["a"], accepting=[0]))
        True
    """
    return minimize(d, by=by).n_states == d.n_states


def partition(d: DFA, by: By = "language", *, canonical_input: bool = False) -> np.ndarray:
    """Block index of every state of the reachable DFA ``d`` in the coarsest stable partition.

    Args:
        d: a DFA whose states are all reachable (e.g. ``canonical(x)``).
        by: see :func:`minimize`.
        canonical_input: skip the reachability check (the caller guarantees it).

    Returns:
        ``(n_states,)`` int64 block ids in ``[0, n_blocks)``; two states share a
        block iff they are equivalent.
    """
    if by not in ("language", "labels"):
        raise SpecError(f"by must be 'language' or 'labels', got {by!r}", item=by)
    if not canonical_input and canonical(d).n_states != d.n_states:
        raise SpecError("partition() needs a DFA without unreachable states")
    accepting = d.accepting_mask()
    if by == "language":
        # One block if acceptance does not separate anything, else {rejecting, accepting}.
        blocks = (
            accepting.astype(np.int64) if not accepting.all() else np.zeros(d.n_states, np.int64)
        )
    else:
        ids: dict[tuple, int] = {}
        keys = zip(d.labels, accepting.tolist(), strict=True)
        blocks = np.fromiter(
            (ids.setdefault(key, len(ids)) for key in keys), dtype=np.int64, count=d.n_states
        )
    return _refine(d.table, blocks)


# ---------------------------------------------------------------------- helpers
def _refine(
    table: np.ndarray, blocks: np.ndarray, *, hopcroft_after: int | None = None
) -> np.ndarray:
    """Coarsest stable refinement of ``blocks`` under ``table``: Moore rounds, then Hopcroft.

    ``hopcroft_after`` (for tests): ``None`` switches when rounds stall, ``k >= 0``
    switches after exactly ``k`` Moore rounds, ``-1`` never switches.
    """
    n, n_events = table.shape
    successors = [np.ascontiguousarray(table[:, e], dtype=np.intp) for e in range(n_events)]
    count = int(blocks.max()) + 1 if n else 0
    if hopcroft_after == 0 and count < n and n_events:
        return _hopcroft(table, blocks, count, np.zeros(n, dtype=np.int64))
    previous_growth = None
    rounds = 0
    while True:
        if count == n or n_events == 0:
            return blocks
        refined, refined_count = _moore_round(blocks, successors, count)
        growth = refined_count - count
        if growth == 0:
            return blocks
        rounds += 1
        if hopcroft_after is None:
            # Chain-like progress: few new blocks per round and not shrinking.
            switch = growth * 8 < refined_count and (
                previous_growth is not None and growth * 2 > previous_growth
            )
        else:
            switch = rounds == hopcroft_after
        if switch and refined_count < n:
            return _hopcroft(table, refined, refined_count, blocks)
        previous_growth = growth
        blocks, count = refined, refined_count


def _moore_round(
    blocks: np.ndarray, successors: list[np.ndarray], count: int | None = None
) -> tuple[np.ndarray, int]:
    """One Moore round: group states by (block, block of each successor).

    While the signature fits 63 bits it is packed exactly; beyond, it is hashed
    to 64 bits and the grouping is checked against the true signatures (only
    states sharing a group can be victims of a collision), with an exact
    fallback if the check fails.
    """
    n = blocks.shape[0]
    if count is None:
        count = int(blocks.max()) + 1
    successor_blocks = [blocks[s] for s in successors]
    bits = max(1, (count - 1).bit_length())
    packed = bits * (len(successors) + 1) <= 63
    if packed:
        signature = blocks.astype(np.int64)
        for column in successor_blocks:
            signature <<= bits
            signature |= column
        if bits * (len(successors) + 1) <= 22:
            # Few possible signatures: group by counting instead of sorting.
            present = np.bincount(signature, minlength=1 << (bits * (len(successors) + 1))) > 0
            ids = np.cumsum(present) - 1
            refined = ids[signature].astype(np.int32)
            return refined, int(ids[-1]) + 1
    else:
        multipliers = _MULTIPLIERS[: len(successors) + 1]
        with np.errstate(over="ignore"):
            signature = blocks.astype(np.uint64) * multipliers[0]
            for column, multiplier in zip(successor_blocks, multipliers[1:], strict=True):
                signature += column.astype(np.uint64) * multiplier
    order = np.argsort(signature)
    ordered = signature[order]
    boundary = np.empty(n, dtype=bool)
    boundary[0] = True
    np.not_equal(ordered[1:], ordered[:-1], out=boundary[1:])
    ids_sorted = np.cumsum(boundary) - 1
    refined = np.empty(n, dtype=np.int32 if n < 1 << 31 else np.int64)
    refined[order] = ids_sorted
    new_count = int(ids_sorted[-1]) + 1
    if packed:
        return refined, new_count
    starts = np.flatnonzero(boundary)
    sizes = np.diff(np.append(starts, n))
    shared = order[np.repeat(sizes, sizes) > 1]  # states not alone in their group
    representative = order[starts][refined[shared]]
    exact = np.array_equal(blocks[representative], blocks[shared]) and all(
        np.array_equal(column[representative], column[shared]) for column in successor_blocks
    )
    if exact:
        return refined, new_count
    return _moore_round_exact(blocks, successor_blocks)


def _moore_round_exact(
    blocks: np.ndarray, successor_blocks: list[np.ndarray]
) -> tuple[np.ndarray, int]:
    """Collision-free Moore round: fold the signature pairwise, compressing as we go."""
    n = blocks.shape[0]
    key = blocks.astype(np.int64)
    for column in successor_blocks:
        _, key = np.unique(key * n + column, return_inverse=True)
        key = key.reshape(-1)
    return key.astype(np.int64), int(key.max()) + 1


def _hopcroft(
    table: np.ndarray, blocks: np.ndarray, count: int, previous: np.ndarray
) -> np.ndarray:
    """Hopcroft's refinement of ``blocks`` (stable w.r.t. the coarser ``previous``)."""
    n, n_events = table.shape
    # Refinable partition: elements[first[b]:end[b]] are the states of block b,
    # the marked ones of the current split in elements[first[b]:middle[b]].
    elements = np.argsort(blocks, kind="stable").astype(np.int64)
    location = np.empty(n, dtype=np.int64)
    location[elements] = np.arange(n)
    sizes = np.bincount(blocks, minlength=count)
    first = np.zeros(n, dtype=np.int64)
    end = np.zeros(n, dtype=np.int64)
    end[:count] = np.cumsum(sizes)
    first[:count] = end[:count] - sizes
    middle = first.copy()
    block_of = blocks.astype(np.int64)
    # Worklist: every piece of a previous block but its largest.
    parent = np.empty(count, dtype=np.int64)
    parent[blocks] = previous
    by_parent = np.lexsort((-sizes, parent))
    largest = np.ones(count, dtype=bool)
    largest[1:] = parent[by_parent[1:]] != parent[by_parent[:-1]]
    worklist = by_parent[~largest].tolist()
    # Inverse transitions in CSR form: predecessors of q on e are
    # sources[offsets[e * (n + 1) + q] : offsets[e * (n + 1) + q + 1]].
    sources = np.empty(n * n_events, dtype=np.int64)
    offsets = np.empty(n_events * (n + 1), dtype=np.int64)
    for e in range(n_events):
        targets = table[:, e]
        sources[e * n : (e + 1) * n] = np.argsort(targets, kind="stable")
        row = offsets[e * (n + 1) : (e + 1) * (n + 1)]
        row[0] = e * n
        np.cumsum(np.bincount(targets, minlength=n), out=row[1:])
        row[1:] += e * n
    elements_v, location_v, block_v = (
        memoryview(elements),
        memoryview(location),
        memoryview(block_of),
    )
    first_v, end_v, middle_v = memoryview(first), memoryview(end), memoryview(middle)
    sources_v, offsets_v = memoryview(sources), memoryview(offsets)
    stride = n + 1
    while worklist:
        splitter = worklist.pop()
        members = elements_v[first_v[splitter] : end_v[splitter]].tolist()
        for e in range(n_events):
            base = e * stride
            touched = []
            for q in members:
                for j in range(offsets_v[base + q], offsets_v[base + q + 1]):
                    p = sources_v[j]
                    b = block_v[p]
                    m = middle_v[b]
                    if end_v[b] - first_v[b] == 1:
                        continue  # a singleton never splits
                    i = location_v[p]
                    if i >= m:
                        if m == first_v[b]:
                            touched.append(b)
                        other = elements_v[m]
                        elements_v[m] = p
                        location_v[p] = m
                        elements_v[i] = other
                        location_v[other] = i
                        middle_v[b] = m + 1
            for b in touched:
                f = first_v[b]
                m = middle_v[b]
                stop = end_v[b]
                if m == stop:
                    middle_v[b] = f
                    continue
                new = count
                count += 1
                if m - f <= stop - m:  # the marked part is the smaller: it moves out
                    first_v[new] = f
                    end_v[new] = m
                    middle_v[new] = f
                    first_v[b] = m
                    middle_v[b] = m
                    moved = elements_v[f:m].tolist()
                else:
                    first_v[new] = m
                    end_v[new] = stop
                    middle_v[new] = m
                    end_v[b] = m
                    middle_v[b] = f
                    moved = elements_v[m:stop].tolist()
                for p in moved:
                    block_v[p] = new
                # Hopcroft's rule: the smaller half always joins the worklist
                # (if b was waiting, both halves now are).
                worklist.append(new)
    return block_of
