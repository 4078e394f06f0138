"""A fixed-pattern OSQP problem ``min 1/2 ||u||^2 + q.u  s.t.  l <= A u <= h``, set up once.

The sparsity pattern of ``A`` is given once as (row, column) lists in a fixed *entry order*;
each step supplies the entry values in that order plus ``q``, ``l``, ``h``, and the problem is
re-solved warm-started. OSQP's Python wrapper spends about 40 microseconds per step building
namespaces and copying derivative caches, a fifth of the 12-robot budget, so the per-step calls
go to the compiled solver object it wraps when that is available, and through the public
``update``/``solve`` otherwise.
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
    """OSQP problem with identity Hessian and a fixed sparsity pattern of ``A``.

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
        import scipy.sparse as sparse

        n_entries = len(rows)
        # Tag entries with their position to learn the permutation into CSC data order.
        tagged = sparse.coo_matrix(
            (np.arange(1, n_entries + 1, dtype=float), (rows, cols)), shape=(n_rows, n_variables)
        ).tocsc()
        if tagged.nnz != n_entries:
            raise ValueError("duplicate (row, column) entries in the constraint pattern")
        self._order = (tagged.data - 1).astype(np.intp)
        pattern = tagged.copy()
        pattern.data[:] = 1.0
        self.n_variables = n_variables
        self.n_rows = n_rows
        self._solver = osqp.OSQP()
        self._solver.setup(
            sparse.identity(n_variables, format="csc"),
            np.zeros(n_variables),
            pattern,
            np.full(n_rows, -OSQP_INFINITY),
            np.full(n_rows, OSQP_INFINITY),
            **settings,
        )
        self._status_solved = int(osqp.SolverStatus.OSQP_SOLVED)
        compiled = getattr(self._solver, "_solver", None)
        needed = ("update_data_vec", "update_data_mat", "solve", "info", "solution")
        self._compiled = (
            compiled if compiled is not None and all(hasattr(compiled, a) for a in needed) else None
        )

    @property
    def fast_path(self) -> bool:
        """Whether per-step calls bypass the Python wrapper."""
        return self._compiled is not None

    def warm_start(self, x: np.ndarray) -> None:
        """Start the next solve from primal ``x`` (after a rebuild)."""
        self._solver.warm_start(x=np.ascontiguousarray(x, dtype=float))

    def solve(
        self, values: np.ndarray, q: np.ndarray, lower: np.ndarray, upper: np.ndarray
    ) -> SolveOutcome:
        """Update ``A``'s entries (pattern order), ``q`` and the bounds, then solve warm-started."""
        ax = values[self._order]
        start = time.perf_counter()
        compiled = self._compiled
        if compiled is not None:
            compiled.update_data_vec(q=q, l=lower, u=upper)
            compiled.update_data_mat(P_x=None, P_i=None, A_x=ax, A_i=None)
            compiled.solve()
            info = compiled.info
            x = np.array(compiled.solution.x)
            status, status_val, iterations = info.status, info.status_val, info.iter
        else:
            self._solver.update(q=q, l=lower, u=upper, Ax=ax)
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

    def infeasibility_certificate(self) -> np.ndarray:
        """OSQP's primal infeasibility certificate ``(n_rows,)`` of the latest solve."""
        solution = self._compiled.solution if self._compiled is not None else None
        if solution is None:
            solution = self._solver._derivative_cache["results"]
        return np.array(solution.prim_inf_cert)

    def use_public_api(self) -> None:
        """Route per-step calls through OSQP's public wrapper (for tests of that path)."""
        self._compiled = None
