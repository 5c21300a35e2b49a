"""Newton's method on the lifted steady-state system: the default path of
:meth:`gtmms_casadi.steady_state.SteadyStateSolver.solve` (issue 24, item 1).

The steady state is the square system (docs/model.md)

    F(w) = [xdot(x, z, u, p); z - aggregates(x, u, p)] = 0,   w = (x, z) >= 0,      (1)

in the hold-ups and water x (t) and the lifted aggregates z.  Its Jacobian dF/dw is sparse
and exact: the model assembles d xdot / dx from its rate terms (``MillModel.dae_jacobian``:
-diag(t + s) + b diag(s) on the diagonal blocks, diag(t) of the upstream segment below them)
and differentiates the few z, u, p dependencies by AD.  One CasADi Function evaluates F and
the non-zeros of dF/dw together (the breakage matrices are computed once for both), and the
non-zeros are put into a ``scipy.sparse.csc_matrix`` of the fixed pattern (CasADi stores
column-compressed, as CSC does, so no conversion).  The Functions are evaluated through
CasADi's buffer interface (:class:`BufferedFunction`), which writes into numpy arrays in
place: converting a CasADi DM result to numpy costs ~0.1 us per element (0.65 ms for the
6,756 Jacobian non-zeros at 24 classes, as much as evaluating them), the buffer nothing.

Newton step: dF/dw dw = -F, factorised by SuperLU (``scipy.sparse.linalg.splu``) in the
*natural* order of w.  The state is ordered component by component, segment by segment,
class by class from coarse to fine, and breakage only sends mass to finer classes and
transport only to the next segment, so d xdot / dx is block lower triangular in that order
and factorises without fill; only the aggregate rows and columns (z, a few per segment) fill
in.  The natural order beats COLAMD's and the minimum-degree orderings at every grid tried
(24 classes: 10,060 non-zeros in L + U against 11,709 for COLAMD; see
``benchmarks/bench_grid.py``), and it costs no ordering step at all, so nothing is gained by
reusing a symbolic analysis across iterations (SuperLU offers none to reuse).

Jacobian reuse: a Jacobian costs about four residuals (24 classes: 1.6 ms against 0.45 ms;
its z columns go through AD of the breakage matrices), so the factors of one are kept for the
next step after a full step that cut the scaled residual norm to :data:`REUSE_RATIO` of itself
or less (the chord method while it converges fast), and the Jacobian is evaluated afresh at
the current iterate otherwise, or when a step taken with old factors finds no decrease.  On
LKAB (24 classes) a cold solve takes 9 steps with 2 Jacobians instead of 4 with 4.

Line search: backtracking by halving with Deuflhard's natural monotonicity test (Deuflhard,
"Newton Methods for Nonlinear Problems", Springer 2004, sec. 3.3): a trial w + lam dw is
taken if the simplified correction J^-1 F(trial) with the same factors is shorter than
(1 - lam/4) times dw, both in the variables scaled by max(|w_i|, floor) (t of each hold-up;
the scale of the IPOPT path), frozen at the current iterate.  The test is invariant to how
the rows are scaled; the scaled residual norm is not, and with it a full step from a
circuit's previous steady state was cut to 1/8 for a dozen iterations (a near-empty class's
balance per t of its hold-up weighs a million times a full class's).  Every trial point is
projected onto w >= 0 (the hold-ups and aggregates are non-negative, as the IPOPT path's
bounds keep them).  Convergence: max scaled residual <= :data:`NEWTON_TOL`; failure
(returned, never raised: the caller falls back to IPOPT and says so) when the residual is not
finite, a line search ends below :data:`MIN_STEP`, the factorisation is singular, or
:data:`MAX_NEWTON_ITERATIONS` pass.
"""

from __future__ import annotations

import threading
import warnings
from dataclasses import dataclass

import casadi as ca
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

#: Max scaled residual (1/h for the hold-up balances) at which a Newton iterate is converged:
#: ten times tighter than the IPOPT path's ``constr_viol_tol`` (1e-9), so that an answer of
#: either path meets rule 1 of :mod:`gtmms_casadi.acceptance` with the same margin.
NEWTON_TOL = 1e-10
#: Newton iterations before the path gives up (a cold start on the bundled examples takes
#: 4-8, a warm start 2-4; an overloaded mill never converges, and the fallback should start
#: soon).
MAX_NEWTON_ITERATIONS = 30
#: Smallest step length of the line search before the path gives up (5 halvings).
MIN_STEP = 1.0 / 32.0
#: A factorised Jacobian is kept for the next step after a full step that cut the scaled
#: residual norm to this fraction or less (module docstring: "Jacobian reuse").
REUSE_RATIO = 0.25



class BufferedFunction:
    """A CasADi Function evaluated into numpy arrays in place (``Function.buffer()``).

    ``fn(*args)`` copies the arguments (numpy arrays or floats, the sizes of the Function's
    dense inputs) into its input buffers, evaluates, and returns copies of the outputs'
    non-zeros (column-major, CasADi's order), or with :meth:`dense` an output as a dense
    array.  One buffer per Function, so a lock serialises the calls (a sweep worker with
    several threads shares its cached solvers between them).
    """

    def __init__(self, fn: ca.Function):
        self.fn = fn
        self._buf, self._eval = fn.buffer()
        self._args = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
        self._res = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
        for i, a in enumerate(self._args):
            self._buf.set_arg(i, memoryview(a))
        for i, r in enumerate(self._res):
            self._buf.set_res(i, memoryview(r))
        self._shapes = [(fn.sparsity_out(i).size1(), fn.sparsity_out(i).size2(),
                         fn.sparsity_out(i).is_dense()) for i in range(fn.n_out())]
        self._scatter = {}
        self._lock = threading.Lock()

    def __call__(self, *args) -> list[np.ndarray]:
        with self._lock:
            for buf, value in zip(self._args, args):
                buf[:] = np.ravel(np.asarray(value, dtype=float))
            self._eval()
            return [r.copy() for r in self._res]

    def dense(self, values: np.ndarray, i: int) -> np.ndarray:
        """Output ``i``'s non-zeros ``values`` as a dense (rows, columns) array."""
        n_rows, n_cols, dense = self._shapes[i]
        if dense:
            return values.reshape(n_cols, n_rows).T
        if i not in self._scatter:
            rows, cols = self.fn.sparsity_out(i).get_triplet()
            self._scatter[i] = (np.asarray(rows), np.asarray(cols))
        out = np.zeros((n_rows, n_cols))
        rows, cols = self._scatter[i]
        out[rows, cols] = values
        return out


@dataclass
class NewtonResult:
    """The end of a Newton run: the last iterate w (t, t/h, ...), whether it converged,
    the iterations taken, its max scaled residual, and why it stopped ("" when converged)."""

    w: np.ndarray
    converged: bool
    iterations: int
    residual: float
    reason: str = ""
    #: Jacobian evaluations (and factorisations) of the run
    jacobians: int = 0


class LiftedSystem:
    """F(w, u, p) = [xdot; alg] of (1) and its sparse Jacobian in w (module docstring).

    Attributes ``residual`` (a Function carrying the structured Jacobian as its custom
    Jacobian, for the IPOPT NLP; u and p non-differentiable) and ``jacobian`` (dF/dw as a
    Function) are those the solver has always used; :meth:`values` and :meth:`matrix` give
    F and dF/dw as numpy arrays for Newton's method.
    """

    def __init__(self, model):
        L = model.layout
        nx, nz = L.state.size, L.lifted.size
        self.n = nx + nz
        w = ca.SX.sym("w", self.n)
        u = ca.SX.sym("u", L.inputs.size)
        p = ca.SX.sym("p", len(model.parameters))
        x, z = w[:nx], w[nx:]
        xdot, alg = model.dae(x, z, u, p)
        jx, jz, ax, az = model.dae_jacobian(x, z, u, p)
        jac_w = ca.blockcat([[jx, jz], [ax, az]])
        f = ca.vertcat(xdot, alg)
        out = ca.SX.sym("out", self.n)
        custom = ca.Function("jac_mill_residual", [w, u, p, out],
                             [jac_w, ca.SX(self.n, u.numel()), ca.SX(self.n, p.numel())],
                             ["w", "u", "p", "out_F"], ["jac_F_w", "jac_F_u", "jac_F_p"])
        self.residual = ca.Function("mill_residual", [w, u, p], [f], ["w", "u", "p"], ["F"],
                                    {"custom_jacobian": custom, "jac_penalty": 0,
                                     "is_diff_in": [True, False, False]})
        self.jacobian = ca.Function("mill_residual_jacobian", [w, u, p], [jac_w],
                                    ["w", "u", "p"], ["J"])
        # a Jacobian costs ~4 residuals (its z columns go through AD of the breakage
        # matrices), so Newton evaluates F alone for line-search trials and dF/dw only
        # where it takes a step from (and keeps it while it serves: newton_solve)
        self._f = BufferedFunction(self.residual)
        self._jac = BufferedFunction(self.jacobian)
        sparsity = jac_w.sparsity()
        self._indptr = np.array(sparsity.colind(), dtype=np.int32)
        self._indices = np.array(sparsity.row(), dtype=np.int32)
        self.nnz = int(sparsity.nnz())

    def values(self, w, u, p) -> np.ndarray:
        """F at w (t/h for the balances, the aggregates' units for the lifted rows)."""
        return self._f(w, u, p)[0]

    def matrix(self, w, u, p) -> sp.csc_matrix:
        """dF/dw at w as a CSC matrix of the fixed pattern."""
        nz = self._jac(w, u, p)[0]
        return sp.csc_matrix((nz, self._indices, self._indptr), shape=(self.n, self.n))


def _factorise(jac: sp.csc_matrix):
    """SuperLU factors of dF/dw in the natural order (module docstring), or None if the
    matrix is singular or not finite."""
    if not np.all(np.isfinite(jac.data)):
        return None
    with warnings.catch_warnings():
        warnings.simplefilter("error", spla.MatrixRankWarning)
        try:
            return spla.splu(jac, permc_spec="NATURAL")
        except (RuntimeError, spla.MatrixRankWarning, ValueError):
            return None


def _line_search(system, jac, w, dw, scale, u, p, floor, tol):
    """Backtracking by halving on the projected step with the natural monotonicity test
    (module docstring): (w, F, step length) of the accepted trial, or None below
    :data:`MIN_STEP`.  ``jac``: the factors that gave dw.  A trial already converged (max
    scaled residual <= ``tol``) is taken whatever the test says: at rounding level the
    corrections are noise."""
    lam = 1.0
    step_norm = float(np.linalg.norm(dw / scale))
    while lam >= MIN_STEP:
        trial = np.maximum(w + lam * dw, 0.0)
        f_t = system.values(trial, u, p)
        if np.all(np.isfinite(f_t)):
            if float(np.max(np.abs(f_t / np.maximum(np.abs(trial), floor)))) <= tol:
                return trial, f_t, lam
            bar = float(np.linalg.norm(jac.step(f_t) / scale))
            if np.isfinite(bar) and bar <= (1.0 - 0.25 * lam) * step_norm:
                return trial, f_t, lam
        lam *= 0.5
    return None


class _Jacobian:
    """The factorised Jacobian of a Newton run, refreshed at the current iterate when the
    last step fell short (module docstring: "Jacobian reuse")."""

    def __init__(self, system, u, p):
        self.system, self.u, self.p = system, u, p
        self.lu, self.fresh, self.stale, self.evaluations = None, False, True, 0

    def refresh(self, w) -> bool:
        self.lu = _factorise(self.system.matrix(w, self.u, self.p))
        self.fresh, self.evaluations = True, self.evaluations + 1
        return self.lu is not None

    def step(self, f) -> np.ndarray:
        """The (simplified) Newton step -J^-1 F with the kept factors."""
        return self.lu.solve(-f)


def newton_solve(system: LiftedSystem, w0, u, p, floor,
                 max_iterations: int = MAX_NEWTON_ITERATIONS,
                 tol: float = NEWTON_TOL) -> NewtonResult:
    """Newton's method with a projected backtracking line search on (1) from w0.

    ``floor``: the smallest variable scale (vector, the units of w), as the IPOPT path's
    (:meth:`SteadyStateSolver.scale_floor`).  Returns a :class:`NewtonResult`; never raises
    for a failure of the iteration (the caller decides what follows).
    """
    w = np.maximum(np.asarray(w0, dtype=float), 0.0)
    f = system.values(w, u, p)
    jac = _Jacobian(system, u, p)
    for it in range(max_iterations + 1):
        scale = np.maximum(np.abs(w), floor)
        scaled = f / scale
        res = float(np.max(np.abs(scaled))) if scaled.size else 0.0
        if not np.isfinite(res):
            return NewtonResult(w, False, it, res, "the residual is not finite")
        if res <= tol:
            return NewtonResult(w, True, it, res, jacobians=jac.evaluations)
        if it == max_iterations:
            break
        norm = float(np.linalg.norm(scaled))
        step = None
        while step is None:
            if jac.lu is None or (jac.stale and not jac.fresh):
                if not jac.refresh(w):
                    return NewtonResult(w, False, it, res, "the Jacobian is singular")
            dw = jac.step(f)
            step = _line_search(system, jac, w, dw, scale, u, p, floor, tol) \
                if np.all(np.isfinite(dw)) else None
            if step is None and jac.fresh:
                return NewtonResult(w, False, it, res, "the line search stalled at max "
                                    f"scaled residual {res:.3g}")
            jac.stale = step is None
        w, f, lam = step
        new_norm = float(np.linalg.norm(f / scale))
        # keep the factors for the next step only after a full step that cut the residual
        # by REUSE_RATIO or more (the Jacobian still describes the system there)
        jac.stale = lam < 1.0 or new_norm > REUSE_RATIO * norm
        jac.fresh = False
    return NewtonResult(w, False, max_iterations, res,
                        f"{max_iterations} iterations, max scaled residual {res:.3g}",
                        jacobians=jac.evaluations)
