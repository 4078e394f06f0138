"""Optional compiled kernels for :mod:`.product`: the product searches, in numba.

The automata layer depends on numpy alone; with the ``fast`` extra
(``pip install teamdfa[fast]``, numba) a large exploration of one or two
components over a dense visited array hands its queue to :func:`_breadth_first`
compiled by numba, which expands the remaining states one by one, exactly as
the numpy batches would: FIFO order, events in alphabet order, a new state
numbered on its first appearance. The result (numbering, table, parents) is the
numpy path's, which stays the reference and the fallback.

A plain product of two DFAs (no stop predicate, no parents) has a second
kernel pair, :func:`_reach_pairs` then :func:`_number_pairs`, which numbers the
reachable pairs in lexicographic order of ``(q_first, q_second)`` instead of
breadth-first order, so that both passes can work one first-component row at
a time: the states ``(p, q)`` of one row ``p`` have their successors on event
``e`` in the one row ``first[p, e]``, and the visited and id entries of those
few rows stay in cache, where a breadth-first loop reads the whole
``n_first * n_second`` id map at random (a memory-bound loop once that map
outgrows the second-level cache). :mod:`.product` reproduces that numbering with
numpy when numba is off.

numba is imported by :func:`load`, which :mod:`.product` calls only once the
process has done about a second of such searches with numpy (importing numba
takes about half a second, loading the cached kernel as much again);
``TEAMDFA_NO_NUMBA=1`` keeps it off. A failure to import or compile is
remembered and the numpy path is used, never raised. The compiled code is cached on disk (``cache=True``: next to this file,
else in numba's user-wide cache or ``NUMBA_CACHE_DIR``); where no cache directory
is writable it is compiled in memory, once per process.
"""

from __future__ import annotations

import importlib.util
import os
import threading
import time
import warnings
from collections.abc import Callable

import numpy as np

__all__ = ["HAVE_NUMBA", "disabled", "load", "load_pairs", "load_seconds", "loaded"]


def _findable(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):  # ValueError: sys.modules[name] is None (import blocked)
        return False


#: Whether numba can be found (not imported: that waits for the first large search).
HAVE_NUMBA = _findable("numba")

#: The compiled kernel once :func:`load` succeeded, ``False`` once it failed, else ``None``.
_kernel: Callable | bool | None = None
#: The compiled :func:`_reach_pairs` and :func:`_number_pairs`, compiled with ``_kernel``.
_pair_kernels: tuple[Callable, Callable] | None = None
_load_seconds: float | None = None
_lock = threading.Lock()  # one thread imports and compiles; the others wait for it


def disabled() -> bool:
    """Whether the compiled kernel is off: numba missing, or ``TEAMDFA_NO_NUMBA`` set (not "0")."""
    return not HAVE_NUMBA or os.environ.get("TEAMDFA_NO_NUMBA", "") not in ("", "0")


def loaded() -> bool:
    """Whether the kernel is compiled and ready in this process (no import, no compile)."""
    return callable(_kernel) and not disabled()


def load_seconds() -> float | None:
    """Wall time the successful :func:`load` took (import, compile or cache load), or None."""
    return _load_seconds


def load() -> Callable | None:
    """The compiled :func:`_breadth_first`, or None (numba missing, disabled, or failing).

    The first call imports numba and compiles the kernel (or loads it from the
    on-disk cache); any exception there, or numba's ``NUMBA_DISABLE_JIT``, turns
    the kernel off for the rest of the process.
    """
    global _kernel, _pair_kernels, _load_seconds
    if disabled():
        return None
    if _kernel is None:
        with _lock:
            if _kernel is None:
                start = time.perf_counter()
                try:
                    kernels = _compile()
                except Exception as error:  # any failure means the numpy path, never a crash
                    _kernel = False
                    warnings.warn(
                        f"teamdfa: numba kernel unavailable, using numpy "
                        f"({type(error).__name__}: {error})",
                        RuntimeWarning,
                        stacklevel=2,
                    )
                else:
                    if kernels:
                        _load_seconds = time.perf_counter() - start
                        _pair_kernels = kernels[1:]
                        _kernel = kernels[0]
                    else:
                        _kernel = False
    return _kernel or None


def load_pairs() -> tuple[Callable, Callable] | None:
    """The compiled ``(_reach_pairs, _number_pairs)``, or None; loads them as :func:`load` does."""
    return _pair_kernels if load() is not None else None


def _compile() -> tuple[Callable, Callable, Callable] | bool:
    import numba
    from numba import types

    if numba.config.DISABLE_JIT:
        return False  # the "kernel" would be this file's Python loop
    i32, i64 = types.int32[::1], types.int64[::1]
    tables = types.Array(types.int32, 1, "C", readonly=True)
    signature = types.UniTuple(types.int64, 2)(
        tables, tables, types.int64, types.int64, i32, i64, i32, i32, i64, i64, i32,
        types.int64, types.int64, types.int64, types.boolean, types.boolean, types.boolean,
    )  # fmt: skip
    _overload_trailing_zeros()
    u8, u64 = types.uint8[::1], types.uint64[::1]
    n = types.int64
    reach_signature = types.int64(tables, tables, n, n, n, n, n, u8, u64, u8, i32)
    masks = types.Array(types.uint8, 1, "C", readonly=True)
    number_signature = types.int64(
        tables, tables, n, n, n, u8, i32, masks, masks, masks, i32, i32, i32, u8
    )
    functions = (
        (signature, _breadth_first),
        (reach_signature, _reach_pairs),
        (number_signature, _number_pairs),
    )
    options = {"nogil": True, "cache": True}
    try:
        return tuple(numba.njit(sig, **options)(fn) for sig, fn in functions)
    except RuntimeError:  # "cannot cache function ...: no locator available": no writable dir
        options["cache"] = False
        return tuple(numba.njit(sig, **options)(fn) for sig, fn in functions)


def _overload_trailing_zeros() -> None:
    """Give :func:`_trailing_zeros` numba's count-trailing-zeros intrinsic, once."""
    global _overloaded
    if _overloaded:
        return
    from numba.cpython.unsafe.numbers import trailing_zeros
    from numba.extending import overload

    @overload(_trailing_zeros)
    def _compiled_trailing_zeros(word):
        return lambda word: trailing_zeros(word)

    _overloaded = True


_overloaded = False


def _breadth_first(
    first: np.ndarray,
    second: np.ndarray,
    n_events: int,
    stride: int,
    visited: np.ndarray,
    codes: np.ndarray,
    first_states: np.ndarray,
    second_states: np.ndarray,
    parent: np.ndarray,
    parent_event: np.ndarray,
    table: np.ndarray,
    head: int,
    count: int,
    until: int,
    single: bool,
    build_table: bool,
    parents: bool,
) -> tuple[int, int]:
    """Expand queued states ``[head, count)`` in FIFO order; returns the new ``(head, count)``.

    Args:
        first, second: the components' successor tables, flattened ``(n_i * n_events,)``
            read-only ``int32`` (``second`` unused when ``single``).
        n_events: the number of events (columns).
        stride: the radix of the first component (the second's is 1): a state's
            code is ``q_first * stride + q_second``; unused when ``single``.
        visited: ``(universe,)`` ``int32`` id of every code found, else -1.
        codes: ``(capacity,)`` ``int64`` codes of the found states, in BFS order;
            for a single component, also its states.
        first_states, second_states: ``(capacity,)`` ``int32`` component states of
            the found states (unused when ``single``).
        parent, parent_event: ``(capacity,)`` ``int64`` BFS parent and event (when ``parents``).
        table: flattened ``(capacity * n_events,)`` ``int32`` product table (when
            ``build_table``): the row of every state expanded here is written.
        head, count: states ``[0, head)`` are expanded, ``[0, count)`` found.
        until: return once ``count >= until`` (a stop predicate is tested between calls).
        single: one component (``codes`` are its states) or two.

    Returns once the queue is empty, ``count >= until``, or the next state might
    find more states than ``codes`` has room for (then grow and call again).
    """
    capacity = codes.shape[0]
    universe = visited.shape[0]
    # Unsigned indices: numba then skips the negative-index wraparound on every
    # access, which makes this loop about a third slower.
    width = np.uint64(n_events)
    radix = np.uint64(stride)
    while head < count and count < until:
        if count + n_events > capacity and capacity < universe:
            break  # the caller grows the arrays
        if single:
            a = np.uint64(codes[head]) * width
            b = a
        else:
            a = np.uint64(first_states[head]) * width
            b = np.uint64(second_states[head]) * width
        row = np.uint64(head) * width
        for e in range(n_events):
            event = np.uint64(e)
            x = first[a + event]
            if single:
                y = x
                code = np.uint64(x)
            else:
                y = second[b + event]
                code = np.uint64(x) * radix + np.uint64(y)
            found = visited[code]
            if found < 0:
                found = np.int32(count)
                visited[code] = found
                codes[count] = np.int64(code)
                if not single:
                    first_states[count] = x
                    second_states[count] = y
                if parents:
                    parent[count] = head
                    parent_event[count] = e
                count += 1
            if build_table:
                table[row + event] = found
        head += 1
    return head, count


def _reach_pairs(
    first: np.ndarray,
    second: np.ndarray,
    n_events: int,
    n_first: int,
    n_second: int,
    initial_first: int,
    initial_second: int,
    visited: np.ndarray,
    pending: np.ndarray,
    queued: np.ndarray,
    queue: np.ndarray,
) -> int:
    """Mark the pairs reachable from ``(initial_first, initial_second)``; returns their number.

    A worklist of first-component rows: a row ``p`` is queued while it has pending
    (found, not yet expanded) states, and expanding it takes all of them at once,
    so that on each event its successors fall in the single row ``first[p, e]``.

    Args:
        first, second: the components' successor tables, flattened
            ``(n_i * n_events,)`` read-only ``int32``.
        n_events, n_first, n_second: the number of events and of component states.
        initial_first, initial_second: the initial pair.
        visited: ``(n_first * n_second,)`` ``uint8`` zeros; on return, 1 at the
            code ``p * n_second + q`` of every reachable pair.
        pending: ``(n_first * words,)`` ``uint64`` zeros, ``words = ceil(n_second / 64)``:
            one bit row per first-component state (all zero again on return).
        queued: ``(n_first,)`` ``uint8`` zeros (all zero again on return).
        queue: ``(n_first,)`` ``int32`` scratch: a ring of the queued rows.
    """
    # Unsigned indices: numba then skips the negative-index wraparound on every access.
    width = np.uint64(n_events)
    radix = np.uint64(n_second)
    words = (n_second + 63) // 64
    per_row = np.uint64(words)
    one, six, low_bits = np.uint64(1), np.uint64(6), np.uint64(63)
    rows = np.empty(n_second, np.uint64)  # offsets in ``second`` of the row's pending states
    p0, q0 = np.uint64(initial_first), np.uint64(initial_second)
    visited[p0 * radix + q0] = 1
    pending[p0 * per_row + (q0 >> six)] |= one << (q0 & low_bits)
    queue[0] = initial_first
    queued[p0] = 1
    head, size, count = 0, 1, 1
    while size > 0:
        p = np.uint64(queue[head])
        head = head + 1 if head + 1 < n_first else 0
        size -= 1
        queued[p] = 0
        taken = 0
        base = p * per_row
        for w in range(words):
            word = pending[base + np.uint64(w)]
            if word:
                pending[base + np.uint64(w)] = 0
                offset = np.uint64(w) << six
                while word:
                    rows[taken] = (offset + np.uint64(_trailing_zeros(word))) * width
                    taken += 1
                    word &= word - one
        # One event at a time, all the taken states: the successors fall in the
        # single row x = first[p, e], whose visited and pending entries stay in
        # the first-level cache. The update is branch-free: about one successor
        # in eight is new, at random, so a branch on it is mispredicted often
        # (this loop took about 40% longer with one).
        start = p * width
        for e in range(n_events):
            event = np.uint64(e)
            x = np.uint64(first[start + event])
            code = x * radix
            bits = x * per_row
            found = np.uint64(0)
            for i in range(taken):
                y = np.uint64(second[rows[i] + event])
                new = one - np.uint64(visited[code + y])
                visited[code + y] = 1
                pending[bits + (y >> six)] |= new << (y & low_bits)
                found += new
            if found:
                count += np.int64(found)
                if not queued[x]:
                    queued[x] = 1
                    tail = head + size
                    queue[tail if tail < n_first else tail - n_first] = np.int32(x)
                    size += 1
    return count


def _number_pairs(
    first: np.ndarray,
    second: np.ndarray,
    n_events: int,
    n_first: int,
    n_second: int,
    visited: np.ndarray,
    ids: np.ndarray,
    accepting_first: np.ndarray,
    accepting_second: np.ndarray,
    truth: np.ndarray,
    first_states: np.ndarray,
    second_states: np.ndarray,
    table: np.ndarray,
    accepting: np.ndarray,
) -> int:
    """Number the ``visited`` pairs in code order, fill their table and acceptance.

    Args:
        first, second, n_events, n_first, n_second: as for :func:`_reach_pairs`.
        visited: its result.
        ids: ``(n_first * n_second,)`` ``int32`` scratch; on return, the number of
            every visited code (other entries undefined).
        accepting_first, accepting_second: ``(n_i,)`` ``uint8`` 0/1 acceptance of
            the components' states.
        truth: ``(4,)`` ``uint8``: whether a pair accepts, at ``2 * a_first + a_second``.
        first_states, second_states: ``(count,)`` ``int32``: the pairs, in code order.
        table: flattened ``(count * n_events,)`` ``int32`` product table.
        accepting: ``(count,)`` ``uint8``: whether each pair accepts.

    Returns:
        The number of pairs.
    """
    width = np.uint64(n_events)
    radix = np.uint64(n_second)
    count = 0
    code = 0
    for p in range(n_first):
        row_truth = 2 * accepting_first[p]
        for q in range(n_second):
            if visited[code]:
                ids[code] = count
                first_states[count] = p
                second_states[count] = q
                accepting[count] = truth[row_truth + accepting_second[q]]
                count += 1
            code += 1
    # The states of one row p are consecutive: their successors on event e all
    # lie in the row first[p, e] of ``ids``.
    target_code = np.empty(n_events, np.uint64)
    current = np.uint64(n_first)  # the row of target_code (none yet)
    row = np.uint64(0)
    for i in range(count):
        x = np.uint64(first_states[i])
        if x != current:
            current = x
            start = x * width
            for e in range(n_events):
                target_code[e] = np.uint64(first[start + np.uint64(e)]) * radix
        b = np.uint64(second_states[i]) * width
        for e in range(n_events):
            event = np.uint64(e)
            table[row + event] = ids[target_code[e] + np.uint64(second[b + event])]
        row += width
    return count


def _trailing_zeros(word) -> int:
    """The index of the lowest set bit of a nonzero ``uint64`` (compiled: one instruction)."""
    word = int(word)
    return (word & -word).bit_length() - 1
