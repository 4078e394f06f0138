"""Optional compiled kernel for :mod:`.product`: the breadth-first product search, in numba.

The automata layer depends on numpy alone; with the ``fast`` extra
(``pip install teamdfa[fast]``, numba) a large exploration of one or two
components over a dense visited array hands its queue to :func:`_breadth_first`
compiled by numba, which expands the remaining states one by one, exactly as
the numpy batches would: FIFO order, events in alphabet order, a new state
numbered on its first appearance. The result (numbering, table, parents) is the
numpy path's, which stays the reference and the fallback.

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

__all__ = ["HAVE_NUMBA", "disabled", "load", "load_seconds", "loaded"]


def _findable(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):  # ValueError: sys.modules[name] is None (import blocked)
        return False


#: Whether numba can be found (not imported: that waits for the first large search).
HAVE_NUMBA = _findable("numba")

#: The compiled kernel once :func:`load` succeeded, ``False`` once it failed, else ``None``.
_kernel: Callable | bool | None = None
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
    global _kernel, _load_seconds
    if disabled():
        return None
    if _kernel is None:
        with _lock:
            if _kernel is None:
                start = time.perf_counter()
                try:
                    kernel = _compile()
                except Exception as error:  # any failure means the numpy path, never a crash
                    _kernel = False
                    warnings.warn(
                        f"teamdfa: numba kernel unavailable, using numpy "
                        f"({type(error).__name__}: {error})",
                        RuntimeWarning,
                        stacklevel=2,
                    )
                else:
                    if kernel:
                        _load_seconds = time.perf_counter() - start
                    _kernel = kernel
    return _kernel or None


def _compile() -> Callable | bool:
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
    options = {"nogil": True, "cache": True}
    try:
        return numba.njit(signature, **options)(_breadth_first)
    except RuntimeError:  # "cannot cache function ...: no locator available": no writable dir
        options["cache"] = False
        return numba.njit(signature, **options)(_breadth_first)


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
