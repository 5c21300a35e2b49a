"""One implicit (backward) Euler step of the mill's lifted DAE, solved by Newton's method with
the model's structured sparse Jacobian, and the pieces its forward and adjoint sensitivities
need: the one core of the condensed controller's horizon prediction
(:class:`ocp.prediction.HorizonPredictor`) and of the moving-horizon estimator
(:class:`estimation.mhe.MovingHorizonEstimator`).

In the scaled unknowns w = (x / x_scale, z / z_scale) of a step of length h (hours) from the
scaled state xp, at the step's move vector v (feed t/h, share, ... as the caller's ``inputs``
map them to the model's input vector u):

    G(w; xp, v) = [ (w_x - xp) - h xdot(x, z, u(v)) / x_scale ;  alg(x, z, u(v)) / z_scale ] = 0

(:meth:`MillModel.dae`; xdot in t/h, so h xdot / x_scale is dimensionless).  The Jacobian
A = dG/dw is assembled from :meth:`MillModel.dae_jacobian` (326 x 326 with 6.5k non-zeros on
LKAB), written straight into a scipy CSC matrix and factorised by SuperLU in natural order
(the matrix is nearly block lower triangular: segments in series, breakage to finer classes),
0.3 ms on LKAB.

Newton (:meth:`ImplicitEulerStep.solve`): simplified Newton with a backtracking line search on
max |G|; the Jacobian is refreshed when the residual contracts slower than
:data:`NEWTON_REFRESH_RATIO` per iteration or a step was shortened, and once more before a
line search is declared failed.

**Non-negative hold-ups: one rule.**  The guess and every Newton iterate are projected onto
w >= 0 (hold-ups and lifted aggregates are non-negative).  The 5-minute implicit Euler
equations also have roots with negative hold-ups, and an extrapolated guess led plain Newton
to one on LKAB (a prediction that looked better than any physical one); with the projection
Newton converges to a non-negative root or fails (a SolverError), never to an unphysical one.
The projection is counted (``stats["projections"]``: iterates of which a component was moved
by more than ``newton_tol``): from a good guess it does not act, and a test can say so.

Sensitivities.  By the implicit-function theorem, dw/d(xp, v) = -A^{-1} dG/d(xp, v), with the
LU of the last Jacobian evaluation (:class:`NewtonStep` says whether it is at the solution or
within a Newton step of it, ``at_solution`` and ``w_lu``); :meth:`ImplicitEulerStep.dG_dv` is
dG/dv (dG/dxp = [-I; 0]).

**Reusing a factorised Jacobian** (``solve(..., lu0=step)``).  The Jacobian costs five
residuals to evaluate (390k instructions on LKAB against 78k; 1.75 ms against 0.34 ms, and
its LU 0.3-0.5 ms), and A = dG/dw depends on w and on the inputs that enter it (on LKAB the
mill speed only: feed rate, share and water enter G but not A -
:attr:`ImplicitEulerStep.jac_inputs`), not on xp.  A caller that has an LU of a nearby point (the previous SQP
iterate's, or the previous sample's shifted by one sample) passes it: Newton starts with it
(simplified Newton, one residual instead of a Jacobian) and refreshes it by the same rule as
always (the residual contracting slower than :data:`NEWTON_REFRESH_RATIO`, a shortened step).
:meth:`ImplicitEulerStep.reusable` is the test a caller applies first: the guess within
``tol`` of the LU's point (max norm of the scaled unknowns) and the inputs that enter A
unchanged to ``tol`` (relative).  The sensitivities then come from that LU, at most ``tol``
plus a Newton correction from the solution (:attr:`NewtonStep.lu_distance` says how far).

**Compiled residual** (``jit=True``).  The residual is evaluated ~115 times per MPC step on
LKAB (the step's largest cost, ~40 %); compiled by gcc -O1 (:mod:`gtmms_casadi.jit`, cached
on disk by the hash of its C source, so one compile per model and machine: 14-18 s and
0.5 GB for its 1.7 MB of C on LKAB) it evaluates in 0.23 ms against 0.35-0.40 ms in
CasADi's virtual machine, to the same bits (the same operations in the same order).  The
Jacobian is not compiled: its 10.7 MB of C took gcc -O1 over 6 GB (4 min, 9 GB uncapped),
and at -O0 (6.5 min, 5.3 GB) it ran 1.44 against 1.71 ms.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np
import scipy.sparse as sps
import scipy.sparse.linalg as spla

from gtmms_casadi.errors import SolverError
from gtmms_casadi.jit import compiled_function
from gtmms_casadi.mill import MillModel

#: Refresh the Newton Jacobian when the residual contracts slower than this per iteration.
NEWTON_REFRESH_RATIO = 0.2
#: Halvings of Newton's step before its line search is declared failed.
LINE_SEARCH_HALVINGS = 12


def _maxabs(a: np.ndarray) -> float:
    """max |a| (the ndarray method: numpy's module-level wrapper costs as much again on
    these 326-vectors, evaluated ~10^4 times per closed loop)."""
    return float(np.abs(a).max())


class Evaluator:
    """A CasADi Function evaluated through its buffer interface into preallocated numpy
    arrays (no DM conversions: ~0.2 ms saved per call of the step Jacobian on LKAB)."""

    def __init__(self, fn: ca.Function, outputs=None):
        self.fn = fn
        self.buf, self._eval = fn.buffer()
        self.args = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
        self.res = ([np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())] if outputs is None
                    else outputs)
        for i, a in enumerate(self.args):
            self.buf.set_arg(i, memoryview(a))
        for i, r in enumerate(self.res):
            self.buf.set_res(i, memoryview(r))

    def __call__(self, *args):
        for a, v in zip(self.args, args):
            a[:] = v
        self._eval()
        return self.res


@dataclass
class NewtonStep:
    """A converged implicit-Euler step: the scaled solution w, the LU factors of dG/dw at
    ``w_lu`` (``at_solution``: w_lu is w), Newton's iterations and Jacobian evaluations, the
    final max |G| (scaled), and how many iterates the projection onto w >= 0 moved."""

    w: np.ndarray
    lu: object
    w_lu: np.ndarray
    at_solution: bool
    iterations: int
    jacobians: int
    residual: float
    projections: int
    #: the inputs v at which ``lu`` was evaluated; whether it was a caller's (``lu0``)
    v_lu: np.ndarray | None = None
    reused: bool = False
    #: the step's own data, set by a caller that may linearise about the step later
    #: (:meth:`ocp.prediction.HorizonPredictor.linearised`): the scaled previous state
    #: xp and the inputs v it was solved at, and dG/dv there (nw, nv)
    xp: np.ndarray | None = None
    v: np.ndarray | None = None
    gv: np.ndarray | None = None

    def tangent(self, xp, v) -> np.ndarray:
        """The first-order (Newton-predictor) solution of the step from another previous
        state xp at other inputs v: w + A^-1 ([xp - self.xp ; 0] - dG/dv (v - self.v)), with
        this step's LU as A (dG/dxp = [-I; 0]); one back-substitution, no residual."""
        rhs = -(self.gv @ (np.asarray(v, dtype=float) - self.v))
        rhs[:self.xp.size] += xp - self.xp
        return self.w + self.lu.solve(rhs)

    @property
    def lu_distance(self) -> float:
        """max |w - w_lu| (scaled unknowns): how far from the solution the LU was evaluated."""
        return 0.0 if self.at_solution else float(np.max(np.abs(self.w - self.w_lu)))


class ImplicitEulerStep:
    """G(w; xp, v) = 0 of one implicit Euler step of length ``h`` (hours) of ``model`` (see the
    module docstring), its Jacobian, dG/dv, the aggregates' first guess, and Newton.

    inputs: maps the move vector (a CasADi SX of ``nv`` entries) to the model's input vector
        (e.g. :func:`estimation.inputs.model_inputs` of feed, share, speed, water).
    x_scale, z_scale: scales of the states and the lifted aggregates (their units).
    who: how error messages name the caller ("condensed MPC", "MHE").
    jit: evaluate the step's residual as C compiled by gcc (cached on disk,
        :mod:`gtmms_casadi.jit`; a gcc failure is a GTMMSError naming the function), not by
        CasADi's virtual machine (module docstring, "Compiled residual").
    The symbols (``w``, ``xp``, ``v``, ``X``, ``Z``, ``u``) are kept for callers that build
    outputs of the same step (measurements, predicted outputs).
    """

    def __init__(self, model: MillModel, p, inputs, nv: int, x_scale, z_scale, h: float, *,
                 newton_tol: float, newton_max_iter: int, who: str, name: str = "ie",
                 jit: bool = False):
        L = model.layout
        self.nx, self.nz = nx, nz = L.state.size, L.lifted.size
        self.nw = nw = nx + nz
        self.nv = nv
        self.h = h
        self.newton_tol, self.newton_max_iter = newton_tol, newton_max_iter
        #: refresh the Jacobian when the residual contracts slower than this per iteration
        self.refresh_ratio = NEWTON_REFRESH_RATIO
        self.who = who
        xsc, zsc = ca.DM(np.asarray(x_scale, dtype=float)), ca.DM(np.asarray(z_scale, dtype=float))
        self.w, self.xp, self.v = w, xp, v = (ca.SX.sym("w", nw), ca.SX.sym("xp", nx),
                                              ca.SX.sym("v", nv))
        self.u = u = inputs(v)
        self.X, self.Z = X, Z = w[:nx] * xsc, w[nx:] * zsc
        xdot, alg = model.dae(X, Z, u, p)
        G = ca.vertcat((w[:nx] - xp) - h * xdot / xsc, alg / zsc)
        jx, jz, ax, az = model.dae_jacobian(X, Z, u, p)
        ix, iz = ca.diag(1.0 / xsc), ca.diag(1.0 / zsc)
        dx, dz = ca.diag(xsc), ca.diag(zsc)
        A = ca.blockcat([[ca.DM.eye(nx) - h * ca.mtimes([ix, jx, dx]),
                          -h * ca.mtimes([ix, jz, dz])],
                         [ca.mtimes([iz, ax, dx]), ca.mtimes([iz, az, dz])]])
        self.jac_sparsity = sp = A.sparsity()
        #: the entries of v that A = dG/dw depends on (the others enter G only)
        self.jac_inputs = np.array([bool(ca.depends_on(A, v[i])) for i in range(nv)])
        self._jac_input_index = [int(i) for i in np.flatnonzero(self.jac_inputs)]
        self.residual_function = ca.Function(f"{name}_step_residual", [w, xp, v], [G])
        self.jacobian_function = ca.Function(f"{name}_step_jac", [w, xp, v], [A, G])
        # the Jacobian's non-zeros are written straight into a scipy CSC matrix's data
        self._A = sps.csc_matrix((np.zeros(sp.nnz()), np.array(sp.row(), dtype=np.int32),
                                  np.array(sp.colind(), dtype=np.int32)), shape=sp.shape)
        self._G = np.zeros(nw)
        #: jit=True: per compiled function its library path, gcc time (s), whether cached
        self.jit_libraries: list[dict] = []
        self._jg = Evaluator(self.jacobian_function, [self._A.data, self._G])
        # the residual compiled (jit), the Jacobian not: module docstring, "Compiled"
        self._g = Evaluator(self._compiled(self.residual_function, jit))
        self._gv = Evaluator(ca.Function(f"{name}_step_dv", [w, xp, v],
                                         [ca.densify(ca.jacobian(G, v))]))
        self._z0 = Evaluator(ca.Function(f"{name}_z0", [xp, v],
                                         [model.aggregates(xp * xsc, u, p) / zsc]))
        self.stats = {"newton_iterations": 0, "jacobians": 0, "residuals": 0, "projections": 0}

    def _compiled(self, fn: ca.Function, jit: bool) -> ca.Function:
        """fn, or with ``jit`` its gcc-compiled library (:func:`gtmms_casadi.jit.
        compiled_function`, cached on disk by the hash of its C source: the same
        arithmetic, evaluated as C instead of by CasADi's virtual machine)."""
        if not jit:
            return fn
        compiled, record = compiled_function(fn)
        self.jit_libraries.append({"function": fn.name(), **record})
        return compiled

    # ------------------------------------------------------------------ pieces
    def initial_w(self, xp, v) -> np.ndarray:
        """The first guess of a step from xp: the state held, the aggregates at it (>= 0)."""
        return np.concatenate([xp, np.maximum(self._z0(xp, v)[0], 0.0)])

    def residual(self, w, xp, v) -> np.ndarray:
        self.stats["residuals"] += 1
        return self._g(w, xp, v)[0].copy()

    def jacobian(self, w, xp, v):
        """(LU of dG/dw at w, G at w)."""
        self._jg(w, xp, v)
        self.stats["jacobians"] += 1
        try:
            # natural order, threshold pivoting (see the module docstring)
            lu = spla.splu(self._A, permc_spec="NATURAL", diag_pivot_thresh=0.1)
        except RuntimeError as exc:      # SuperLU: "Factor is exactly singular"
            raise SolverError(
                f"{self.who}: the Newton matrix of an implicit Euler step of the mill's "
                f"hold-ups is singular ({exc}): the state or inputs it was given are outside "
                f"what the mill model can represent (e.g. a hold-up, filling or feed far beyond "
                f"the mill's, or an estimate driven there by an implausible measurement)",
                "newton_failed", {}) from None
        return lu, self._G.copy()

    def dG_dv(self, w, xp, v) -> np.ndarray:
        """dG/dv at (w, xp, v): (nw, nv)."""
        return self._gv(w, xp, v)[0].reshape(self.nw, self.nv, order="F").copy()

    def _project(self, w) -> np.ndarray:
        """w projected onto w >= 0 (the module's rule), counted when it moves a component by
        more than newton_tol."""
        if w.min() < -self.newton_tol:
            self.stats["projections"] += 1
        return np.maximum(w, 0.0)

    # ------------------------------------------------------------------ Newton
    def reusable(self, step: NewtonStep | None, w0, v, tol: float) -> bool:
        """Whether ``step``'s LU may start Newton from w0 at inputs v (module docstring): w0
        within ``tol`` of its point (max norm, scaled) and the inputs A depends on within
        ``tol`` relative (absolute below 1)."""
        if step is None or step.v_lu is None:
            return False
        for i in self._jac_input_index:
            if abs(float(v[i]) - step.v_lu[i]) > tol * max(abs(step.v_lu[i]), 1.0):
                return False
        d = np.maximum(w0, 0.0)
        d -= step.w_lu
        return float(np.abs(d, out=d).max()) <= tol

    def solve(self, w0, xp, v, lu0: NewtonStep | None = None) -> NewtonStep:
        """Newton on G(w; xp, v) = 0 from w0, iterates projected onto w >= 0; a SolverError
        (status "newton_failed") when it does not converge to max |G| <= newton_tol.
        ``lu0``: a step whose LU starts the iteration instead of a Jacobian at w0 (the
        caller checked :meth:`reusable`); refreshed by the usual rule."""
        tol = self.newton_tol
        p0 = self.stats["projections"]
        w = self._project(np.array(w0, dtype=float))
        if lu0 is not None:
            lu, G = lu0.lu, self.residual(w, xp, v)
            at_w, w_lu, v_lu, jacs = False, lu0.w_lu, lu0.v_lu, 0
        else:
            lu, G = self.jacobian(w, xp, v)
            at_w, w_lu, v_lu, jacs = True, w, v, 1
        r = _maxabs(G)
        if not np.isfinite(r):
            raise SolverError(f"{self.who}: the mill model gives NaN/Inf at the first guess of "
                              "an implicit Euler step of the hold-ups", "newton_failed", {})
        iters = 0
        while r > tol:
            iters += 1
            if iters > self.newton_max_iter:
                raise SolverError(f"{self.who}: an implicit Euler step of the mill's hold-ups "
                                  f"did not converge in {self.newton_max_iter} Newton "
                                  f"iterations (|G| = {r:.3g})", "newton_failed", {})
            step = self._line_search(w, lu.solve(-G), r, xp, v)
            if step is None:
                if at_w:
                    raise SolverError(f"{self.who}: Newton's line search failed in an implicit "
                                      f"Euler step of the mill's hold-ups (|G| = {r:.3g})",
                                      "newton_failed", {})
                lu, G = self.jacobian(w, xp, v)
                r, at_w, w_lu, v_lu, jacs = _maxabs(G), True, w, v, jacs + 1
                continue
            wt, Gt, rt, a = step
            ratio = rt / r
            w, G, r, at_w = wt, Gt, rt, False
            if r > tol and (ratio > self.refresh_ratio or a < 1.0):
                lu, G = self.jacobian(w, xp, v)
                r, at_w, w_lu, v_lu, jacs = _maxabs(G), True, w, v, jacs + 1
        self.stats["newton_iterations"] += iters
        return NewtonStep(w=w, lu=lu, w_lu=w_lu, at_solution=at_w, iterations=iters,
                          jacobians=jacs, residual=float(r),
                          projections=self.stats["projections"] - p0,
                          v_lu=np.array(v_lu, dtype=float), reused=lu0 is not None and jacs == 0)

    def _line_search(self, w, dw, r, xp, v):
        """(w_t, G_t, max|G_t|, step) of the first projected trial along dw, halving from the
        full step, whose residual is below r; None if none is."""
        a = 1.0
        for _ in range(LINE_SEARCH_HALVINGS):
            wt = self._project(w + a * dw)
            Gt = self.residual(wt, xp, v)
            rt = _maxabs(Gt)
            if np.isfinite(rt) and rt < r:
                return wt, Gt, rt, a
            a *= 0.5
        return None


__all__ = ["Evaluator", "ImplicitEulerStep", "LINE_SEARCH_HALVINGS", "NEWTON_REFRESH_RATIO",
           "NewtonStep"]
