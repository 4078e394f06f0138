"""A fixed-pattern OSQP problem ``min 1/2 u.W u + q.u  s.t.  l <= A u <= h``, set up once.

``W`` is diagonal and positive: the identity unless :meth:`FixedPatternQP.solve` is given
weights (then only its values are updated, the pattern stays).

The sparsity pattern of ``A`` is given once as (row, column) lists in a fixed *entry order*;
each step supplies the entry values in that order plus ``q``, ``l``, ``h``, and the problem is
re-solved warm-started. OSQP's Python wrapper spends about 40 microseconds per step building
namespaces and copying derivative caches, a fifth of the 12-robot budget, so the per-step calls
go to the compiled solver object it wraps when that is available, and through the public
``update``/``solve`` otherwise. A new pattern (:meth:`FixedPatternQP.set_pattern`) reuses the
wrapper and is set up lazily, with the data of the solve that needs it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

__all__ = ["OSQP_INFINITY", "FixedPatternQP", "SolveOutcome"]

OSQP_INFINITY = 1e30
"""OSQP treats bounds at or beyond this magnitude as infinite."""


@dataclass(frozen=True)
class SolveOutcome:
    """What one OSQP solve returned."""

    x: np.ndarray
    """Primal solution ``(n_variables,)`` (a copy)."""
    status: str
    """OSQP's status text, e.g. ``"solved"`` or ``"primal infeasible"``."""
    solved: bool
    """True only for status ``solved`` (``solved inaccurate`` counts as a failure)."""
    iterations: int
    """ADMM iterations of this solve."""
    solver_time_s: float
    """Wall time of the OSQP update and solve calls."""


class FixedPatternQP:
    """OSQP problem with a diagonal Hessian (the identity by default) and a fixed sparsity
    pattern of ``A``.

    Args:
        n_variables: number of variables.
        rows, cols: ``(n_entries,)`` row and column of each entry of ``A``, in the order the
            values will be given to :meth:`solve` (duplicates are not allowed).
        n_rows: number of constraint rows.
        settings: OSQP settings (``eps_abs``, ``max_iter``, ...).
    """

    def __init__(
        self, n_variables: int, rows: np.ndarray, cols: np.ndarray, n_rows: int, **settings: object
    ) -> None:
        import osqp

        self._settings = settings
        self._status_solved = int(osqp.SolverStatus.OSQP_SOLVED)
        self._solver = osqp.OSQP()
        self._compiled = None
        self._public_api = False
        self.set_pattern(n_variables, rows, cols, n_rows)

    def set_pattern(
        self, n_variables: int, rows: np.ndarray, cols: np.ndarray, n_rows: int
    ) -> None:
        """Replace the pattern; OSQP is set up (reusing its wrapper) at the next :meth:`solve`.

        Deferring the setup to the first solve lets it use that step's data, so the fresh
        problem is factorised once rather than set up with placeholders and refactorised at
        once. The CSC structure comes from one sort, not scipy's COO-to-CSC conversion,
        whose Python overhead was about as large as OSQP's own setup (a rebuild is on the
        per-step path).
        """
        import scipy.sparse as sparse

        rows = np.asarray(rows, dtype=np.intp)
        cols = np.asarray(cols, dtype=np.intp)
        order = np.lexsort((rows, cols))  # CSC data order: by column, then row
        sorted_rows, sorted_cols = rows[order], cols[order]
        if np.any((np.diff(sorted_rows) == 0) & (np.diff(sorted_cols) == 0)):
            raise ValueError("duplicate (row, column) entries in the constraint pattern")
        indptr = np.zeros(n_variables + 1, dtype=np.int32)
        np.cumsum(np.bincount(sorted_cols, minlength=n_variables), out=indptr[1:])
        self._pattern = sparse.csc_matrix(
            (np.ones(len(order)), sorted_rows.astype(np.int32), indptr),
            shape=(n_rows, n_variables),
        )
        diagonal = np.arange(n_variables, dtype=np.int32)
        self._identity = sparse.csc_matrix(
            (np.ones(n_variables), diagonal, np.arange(n_variables + 1, dtype=np.int32)),
            shape=(n_variables, n_variables),
        )
        self._hessian = np.ones(n_variables)
        self._weighted = False  # whether the last solve's Hessian was given (not the identity)
        self._order = order
        self.n_variables = n_variables
        self.n_rows = n_rows
        self._pending_setup = True
        self._pending_warm_start: tuple[np.ndarray, np.ndarray | None] | None = None
        self._solved_once = False

    @property
    def fast_path(self) -> bool:
        """Whether per-step calls bypass the Python wrapper."""
        return self._compiled is not None

    def warm_start(self, x: np.ndarray, y: np.ndarray | None = None) -> None:
        """Start the next solve from primal ``x`` and dual ``y`` (after a rebuild)."""
        x = np.ascontiguousarray(x, dtype=float)
        y = None if y is None else np.ascontiguousarray(y, dtype=float)
        if self._pending_setup:
            self._pending_warm_start = (x, y)
        elif y is None:
            self._solver.warm_start(x=x)
        else:
            self._solver.warm_start(x=x, y=y)

    def last_solution(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Primal ``(n_variables,)`` and dual ``(n_rows,)`` of the latest solve (or of the
        pending warm start), ``None`` when there is neither."""
        if self._pending_setup:
            pending = self._pending_warm_start
            if pending is None or pending[1] is None:
                return None
            return pending[0].copy(), pending[1].copy()
        if not self._solved_once:
            return None
        if self._compiled is not None:
            solution = self._compiled.solution
        else:
            solution = self._solver._derivative_cache.get("results")
            if solution is None:
                return None
        return np.array(solution.x), np.array(solution.y)

    def solve(
        self,
        values: np.ndarray,
        q: np.ndarray,
        lower: np.ndarray,
        upper: np.ndarray,
        hessian: np.ndarray | None = None,
    ) -> SolveOutcome:
        """Update ``A``'s entries (pattern order), ``q`` and the bounds, then solve warm-started.

        ``hessian``: the diagonal of ``W`` ``(n_variables,)``, positive; ``None`` = ones. It is
        sent to OSQP only when it differs from the previous solve's.
        """
        ax = values[self._order]
        self._solved_once = True
        hessian_x = None
        if hessian is not None or self._weighted:  # the unweighted path compares nothing
            if hessian is None:
                hessian = self._identity.data
            if not np.array_equal(hessian, self._hessian):
                self._hessian = np.array(hessian, dtype=float)
                hessian_x = self._hessian
            self._weighted = hessian is not self._identity.data
        start = time.perf_counter()
        if self._pending_setup:
            self._setup(ax, q, lower, upper)
            updated = True
        else:
            updated = False
        compiled = self._compiled
        if compiled is not None:
            if not updated:
                compiled.update_data_vec(q=q, l=lower, u=upper)
                compiled.update_data_mat(P_x=hessian_x, P_i=None, A_x=ax, A_i=None)
            compiled.solve()
            info = compiled.info
            x = np.array(compiled.solution.x)
            status, status_val, iterations = info.status, info.status_val, info.iter
        else:
            if not updated:
                extra = {} if hessian_x is None else {"Px": hessian_x}
                self._solver.update(q=q, l=lower, u=upper, Ax=ax, **extra)
            result = self._solver.solve(raise_error=False)
            x = np.array(result.x)
            info = result.info
            status, status_val, iterations = info.status, info.status_val, info.iter
        elapsed = time.perf_counter() - start
        return SolveOutcome(
            x=x,
            status=str(status),
            solved=int(status_val) == self._status_solved and bool(np.all(np.isfinite(x))),
            iterations=int(iterations),
            solver_time_s=elapsed,
        )

    def _setup(self, ax: np.ndarray, q: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> None:
        """Set OSQP up on the pending pattern with this step's data, then warm-start it."""
        constraints = self._pattern.copy()
        constraints.data = np.ascontiguousarray(ax, dtype=float)
        hessian = self._identity.copy()
        hessian.data = self._hessian.copy()
        self._solver.setup(hessian, q, constraints, lower, upper, **self._settings)
        self._pending_setup = False
        compiled = getattr(self._solver, "_solver", None)
        needed = ("update_data_vec", "update_data_mat", "solve", "info", "solution")
        usable = compiled is not None and all(hasattr(compiled, a) for a in needed)
        self._compiled = compiled if usable and not self._public_api else None
        if self._pending_warm_start is not None:
            x, y = self._pending_warm_start
            self._pending_warm_start = None
            self.warm_start(x, y)

    def infeasibility_certificate(self) -> np.ndarray:
        """OSQP's primal infeasibility certificate ``(n_rows,)`` of the latest solve."""
        solution = self._compiled.solution if self._compiled is not None else None
        if solution is None:
            solution = self._solver._derivative_cache["results"]
        return np.array(solution.prim_inf_cert)

    def use_public_api(self) -> None:
        """Route per-step calls through OSQP's public wrapper (for tests of that path)."""
        self._public_api = True
        self._compiled = None
