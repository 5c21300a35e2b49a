"""Moving-horizon estimator of the mill hold-up and the feed-share disturbance.

The estimation problem of the EKF of :mod:`estimation.kalman` (same measurements, same
disturbance model, same measurement function), solved as a least-squares problem over the
last N samples instead of recursively (Rao, Rawlings and Mayne 2003; Rawlings, Mayne and
Diehl 2017, chapter 4, eq. 4.22 moving-horizon problem):

    min   |(x_0, d_0) - (xbar_0, dbar_0)|^2_{P_0^-1}                          (arrival cost)
        + sum_{j=1..N} (d_j - d_{j-1})^2 / (q_d^2 h)                           (random walk)
        + sum_{j=0..N} |y_j - h_y(x_j, u_j)|^2_{R^-1}                         (measurements)
    s.t.  x_j = Phi(x_{j-1}, u_j)   (implicit Euler on the lifted DAE, ``substeps`` per sample)
          x_0 >= 0,   0 <= s_j + d_j <= 1

with u_j = u(F_j, s_j + d_j) the input of the sample ending at point j (feed F_j and planned
share s_j as applied, :func:`estimation.kalman.share_inputs`), R = diag(sigma^2) from the
scenario's measurement sigmas and h_y :func:`estimation.kalman.measurement_function`.  The
estimate is x_N (the end of the window) and d_N.

Formulation: condensed (single shooting).  The decision variables are the state at the
window's start and the share disturbance of every point, nx + N + 1 numbers (301 on the
LKAB model with N = 6); the states inside the window are the model's response to them.
Process noise on the hold-ups enters through the arrival cost only (the previous, full
transcription also penalised |x_j - x_{j-1} - h f|^2_{Q^-1} at every sample; here the
dynamics hold exactly inside the window): P_0 is the EKF's covariance (``state_noise_rel``,
``p0_rel``, ``p0_d`` as the EKF), propagated from window to window by the EKF's recursion
along the MHE's own trajectory (the "filtering" arrival cost of Rao et al. 2003): when the
oldest point leaves the window, its measurement updates P_0 and one sample's linearised
dynamics predict it,

    P+ = P - P H' (H P H' + R)^-1 H P,    P_1 = T P+ T' + Q,    T = [Phi_x Phi_d; 0 1],

Q = the EKF's diag(q_x^2 h, 0) + q_d^2 h [Phi_d; 1][Phi_d; 1]' (the share's random-walk step
enters the sample it ends).  The arrival cost's centre is the last window's estimate of its
second point (the smoothed prior).  The share disturbance keeps a random walk inside the
window (one variable per point).

Why condensed.  The full transcription (states and lifted aggregates of every point as NLP
variables, IPOPT with an exact Hessian, the previous version of this module) did not build
within 5 min on LKAB: CasADi differentiates the whole window's Lagrangian twice.  Here
nothing is differentiated twice: the build is one implicit-Euler step function with its
structured Jacobian (:attr:`MillModel.dae_jacobian`), about 0.3 s on LKAB.

Each update solves the window by Gauss-Newton on the weighted residuals:

* prediction: the implicit-Euler steps, each by Newton's method with the step's sparse exact
  Jacobian factorised by SuperLU: :class:`estimation.implicit_euler.ImplicitEulerStep`, the
  core the controller's predictor (:class:`ocp.prediction.HorizonPredictor`) shares, with
  its one rule for non-negative hold-ups (Newton's iterates projected onto w >= 0, counted
  in ``extra["projections"]``);
* Jacobian of the measurement residuals in (x_0, d): one adjoint sweep back through the
  window with the steps' LU factors (transposed solves with 3 right-hand sides per measured
  point), so it costs a fraction of a prediction;
* step: the box-constrained linear least-squares problem (x_0 >= 0, the share's bounds) on
  the normal equations (dense Cholesky, a primal-dual active set on the bounds; DAQP through
  ``ca.conic`` if that does not settle); an Armijo line search on the cost (backtracking by
  quadratic interpolation; needed mostly where the P80's interpolation between sieves has a
  kink), the trial predictions started from the first-order guess (directional
  sensitivities);
* warm start: the previous window shifted by one sample (its steps are reused exactly, only
  the new sample is simulated), the new share equal to the last one; ``max_iter``
  Gauss-Newton iterations (2 by default) per update, fewer when the predicted decrease falls
  below ``tol``.  An iterate that stops at ``max_iter`` is used (``accept_unconverged``): it
  lies within the bounds and its cost is at most the warm start's, and the next update
  continues from it (the real-time iteration argument of Diehl et al. 2005); its outcome
  (``EstimatorStep.outcome``, :mod:`estimation.outcome`) says ``iteration_limit``, and the
  closed loop counts such updates (``estimator_unconverged_applied``).

``extra["sigma_d"]`` and ``EstimatorStep.sigma_d``: the Gauss-Newton posterior standard
deviation of d_N, sqrt of the diagonal entry of (J'J)^-1.

A failed update (a prediction whose Newton iteration fails, a failed QP, or with
``accept_unconverged=False`` no convergence in ``max_iter``) retries cold once (from the
prior, every share at the prior's); then it raises :class:`SolverError` (``on_failure=
"raise"``) or returns a step flagged ``extra["success"] = False`` whose estimate is the
open-loop prediction (IDAS, :class:`gtmms_casadi.simulation.Simulator`), never an
unconverged iterate (``on_failure="flag"``); the window then restarts at that sample with
the prediction as its prior and the initial covariance.  Ctrl-C during an update is a
KeyboardInterrupt, neither a failed solve nor a flagged step (:mod:`gtmms_casadi.interrupt`).

Measured on examples/lkab_ka2.toml (294 states, 32 lifted; N = 6, 5-min samples, the
defaults; ``OPENBLAS_NUM_THREADS=1 python benchmarks/bench_mhe.py``, 30 samples of the
silicate ramp with the feed square-waved +-5 %, against the EKF on the same noisy data):
build 0.24 s (0.54 s on a fresh model, with its first ``dae_jacobian``; the EKF 4.5-5.5 s);
update median 0.08-0.10 s, max 0.13-0.21 s (EKF 0.11 s); 1-2 Gauss-Newton iterations
(before the Jacobian reuse of ``MHEOptions.jacobian_reuse``: with it, at load ~10, CPU
0.079 / 0.119 s median / max per update against 0.152 / 0.261 s, 13 instead of 34
Jacobians per update).
Errors against the plant (RMS): total hold-up 0.55 t (EKF 0.53 t), silicate hold-up 1.46 t
(1.44 t), share 0.021 (0.021).  With the feed moves of the MPC (``--feed-from`` a
closed-loop run: feed cut from 453 to 313 t/h in the first half hour) 0.81 t, 2.9 t and
0.033 against the EKF's 0.66 t, 2.5 t and 0.031: the dynamics held exact inside the window
(implicit Euler: 1.06 t, 0.037 with one step per sample, 0.77 t, 0.031 with 8) cost
accuracy in fast transients that the EKF's per-sample process noise absorbs.  More
Gauss-Newton iterations, a longer window (N = 3 ... 10) or a filtered arrival-cost centre
changed these errors by less than 0.003 in the share.

Reference: Rao, C.V., Rawlings, J.B. and Mayne, D.Q. (2003), Constrained state estimation for
nonlinear discrete-time systems: stability and moving horizon approximations, IEEE
Transactions on Automatic Control 48(2), 246-258; Rawlings, J.B., Mayne, D.Q. and Diehl, M.
(2017), Model Predictive Control: Theory, Computation, and Design, 2nd ed., chapter 4;
Diehl, M., Bock, H.G. and Schloeder, J.P. (2005), A real-time iteration scheme for nonlinear
optimization in optimal feedback control, SIAM J. Control Optim. 43, 1714-1736; Kunisch, K.
and Rendl, F. (2003), An infeasible active set method for quadratic problems with simple
bounds, SIAM J. Optim. 14, 35-52.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, fields

import casadi as ca
import numpy as np
import scipy.linalg as sla

from gtmms_casadi import validation as check
from gtmms_casadi.errors import InputError, SolverError
from gtmms_casadi.interrupt import interruptible, raise_if_interrupted
from gtmms_casadi.mill import MillModel
from gtmms_casadi.simulation import Simulator

from .implicit_euler import Evaluator, ImplicitEulerStep, NewtonStep
from .outcome import StepOutcome
from .kalman import DEFAULT_SIGMAS, MEASUREMENTS, EstimatorStep, measurement_function, \
    share_inputs

#: The Gauss-Newton's statuses in the closed loop's vocabulary (estimation.outcome); a
#: failure of an implicit-Euler step ("newton_failed") or anything else is "solver_failed".
_STATUS = {"Solve_Succeeded": "converged", "Maximum_Iterations_Exceeded": "iteration_limit",
           "Search_Direction_Becomes_Too_Small": "line_search_failed", "QP_failed": "qp_failed"}


def _outcome_status(status: str) -> str:
    return _STATUS.get(status.split(" (")[0], "solver_failed")


@dataclass
class MHEOptions:
    """How the estimator iterates (see the module docstring).

    substeps: implicit-Euler steps per sample (h = sample / substeps): the estimator's
        model error is the steps' (on LKAB, noise-free, 5-min samples: total hold-up error
        RMS 0.41 t with 1, 0.22 t with 2, 0.16 t with 3; benchmarks/bench_mhe.py).
    max_iter: Gauss-Newton iterations per update (more changed the LKAB estimates by
        less than their noise: each update continues from the last).
    tol: converged when the step's predicted decrease of the cost (sum of squared weighted
        residuals) is below ``tol``.
    accept_unconverged: use an iterate that stopped at ``max_iter`` (or whose line search
        found no decrease); with False that is a failed update.
    armijo, min_step: the line search's sufficient-decrease fraction and smallest step.
    newton_tol, newton_max_iter: max |G| (scaled residual) of a converged implicit-Euler
        step (1e-8; 1e-9 before issue 21's step-time work); Newton iterations per step.
    sensitivity_tol: the sensitivities (adjoint sweep, arrival-cost update) use the step
        Jacobian of Newton's last evaluation; when Newton moved the scaled unknowns by more
        than this since then, it is re-evaluated at the solution (0: always exact).
        Default 0.05 (before issue 21's step-time work 1e-4, with ``jacobian_reuse`` None
        and ``newton_tol`` 1e-9: on LKAB, benchmarks/bench_mhe.py, 30 samples, 404 instead
        of 1022 Jacobians, CPU per update 0.079 / 0.119 s median / max against 0.152 /
        0.261 s, the estimates' errors the same to the printed digits).
    jacobian_reuse: Newton of a trial window's step starts from the factorised Jacobian of
        the same step of the window the trial is linearised about when its first-order
        guess lies within this distance of that Jacobian's point (max norm of the scaled
        unknowns; :meth:`estimation.implicit_euler.ImplicitEulerStep.reusable`, the
        condensed MPC's ``jacobian_reuse``), instead of a new Jacobian at the guess; the
        LU then counts as stale for the sensitivities by ``sensitivity_tol`` as any
        other.  None: a new Jacobian at every trial step's guess.  Default 0.05.
    """

    substeps: int = 3
    max_iter: int = 2
    tol: float = 1e-3
    accept_unconverged: bool = True
    armijo: float = 1e-2
    min_step: float = 1.0 / 16
    newton_tol: float = 1e-8
    newton_max_iter: int = 40
    sensitivity_tol: float = 0.05
    jacobian_reuse: float | None = 0.05

    def __post_init__(self):
        for name in ("substeps", "max_iter", "newton_max_iter"):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or v < 1:
                raise InputError(f"MHE option {name} must be an integer >= 1, got {v}")
            setattr(self, name, int(v))
        check.non_negative(self.tol, "MHE option tol")
        check.positive(self.newton_tol, "MHE option newton_tol")
        check.non_negative(self.sensitivity_tol, "MHE option sensitivity_tol")
        if self.jacobian_reuse is not None:
            check.positive(self.jacobian_reuse, "MHE option jacobian_reuse")
        check.in_range(self.armijo, "MHE option armijo", 0.0, 0.5, open_low=True,
                       open_high=True)
        check.in_range(self.min_step, "MHE option min_step", 0.0, 1.0, open_low=True)


class _StepModel:
    """One implicit-Euler step of the lifted DAE in scaled unknowns w = (x/x_scale,
    z/z_scale), v = (feed t/h, model share): the core shared with the condensed controller's
    predictor (:class:`estimation.implicit_euler.ImplicitEulerStep`: Newton with the
    structured sparse Jacobian and SuperLU, iterates projected onto w >= 0), and the
    measurement function and its derivatives at a point."""

    def __init__(self, model: MillModel, p, u_fn, x_scale, z_scale, h: float, *,
                 newton_tol: float, newton_max_iter: int, sensitivity_tol: float):
        self.core = core = ImplicitEulerStep(model, p, lambda v: u_fn(v[0], v[1]), 2,
                                             x_scale, z_scale, h, newton_tol=newton_tol,
                                             newton_max_iter=newton_max_iter, who="MHE",
                                             name="mhe")
        self.nx, self.nw = core.nx, core.nw
        self.sensitivity_tol = sensitivity_tol
        self.stats = core.stats
        hy = measurement_function(model, p)
        xs = ca.SX.sym("xs", core.nx)
        v = core.v
        y = hy(xs * ca.DM(np.asarray(x_scale, dtype=float)), core.u)
        self._meas = Evaluator(ca.Function("mhe_measurements", [xs, v],
                                           [y, ca.densify(ca.jacobian(y, xs)),
                                            ca.densify(ca.jacobian(y, v[1]))]))

    def initial_w(self, xp, v):
        return self.core.initial_w(xp, v)

    def residual(self, w, xp, v):
        return self.core.residual(w, xp, v)

    def jacobian(self, w, xp, v):
        return self.core.jacobian(w, xp, v)

    def dshare(self, w, xp, v):
        """dG/d(model share) at (w, xp, v): (nw,)."""
        return self.core.dG_dv(w, xp, v)[:, 1].copy()

    def measure(self, xs, v):
        """(y, dy/dxs (3, nx), dy/dshare (3)) at a scaled state."""
        y, hx, hs = self._meas(xs, v)
        return y.copy(), hx.reshape(len(y), self.nx, order="F").copy(), hs.copy()

    def solve(self, w0, xp, v, lu0=None):
        """Newton on G(w; xp, v) = 0 from w0 (:meth:`ImplicitEulerStep.solve`): (w, lu,
        stale) with lu the factorised dG/dw of the last Jacobian evaluation, and stale True
        when Newton moved w by more than ``sensitivity_tol`` since (the caller re-evaluates
        it at w before using it for sensitivities, :meth:`MovingHorizonEstimator._lu`: not
        for rejected trials), and the (point, inputs) of that LU; ``lu0``: a
        :class:`~estimation.implicit_euler.NewtonStep` whose LU starts Newton."""
        st = self.core.solve(w0, xp, v, lu0)
        stale = (not st.at_solution
                 and np.max(np.abs(st.w - st.w_lu)) > self.sensitivity_tol)
        return st.w, st.lu, stale, (st.w_lu, st.v_lu)


@dataclass
class _Window:
    """A window's trajectory at theta = (x_0 scaled, d_0..d_{n-1}): step solutions W and
    their LU factors (samples 1..n-1, ``substeps`` each; ``stale`` marks those to be
    re-evaluated at W before use), dG/dshare per step (filled by the adjoint sweep), the
    measurement model at each point (Y, HX, HS) and the cost."""

    theta: np.ndarray
    W: list
    LU: list
    stale: list
    GS: list
    Y: np.ndarray
    HX: np.ndarray
    HS: np.ndarray
    f: float = float("nan")
    #: per step the (scaled point, inputs) its LU was evaluated at (None: not known)
    at: list | None = None


class MovingHorizonEstimator:
    """MHE of the hold-up state and the feed-share disturbance (see the module docstring).

    Parameters
    ----------
    model: the estimator's :class:`MillModel`.
    x0, d0: prior estimate at the time of the first point (state in ``model``'s layout;
        share disturbance, a fraction added to the planned share).
    sample_h: sample time (h).
    horizon_samples: N, samples in the window (N + 1 points).
    component: the ore component whose feed share is uncertain (default: the last one).
    sigmas: measurement noise standard deviations by name (:data:`DEFAULT_SIGMAS`).
    state_noise_rel: process noise of each hold-up, fraction of ``x_scale`` per sqrt(h) (the
        arrival cost's covariance update, as the EKF's Q).
    disturbance_noise: random-walk intensity of the share (fraction per sqrt(h)); a small
        value makes the share nearly constant over the window.
    x_scale: typical magnitude of each state (default: x0, floored as in the EKF).
    p0_rel, p0_d: initial arrival-cost standard deviations (fraction of x_scale; share).
    options: :class:`MHEOptions` (or a dict of its fields).
    on_failure: "raise" (:class:`SolverError`) or "flag" (see the module docstring).
    integrator_options: of the IDAS simulator of the open-loop prediction (flagged steps).
    """

    def __init__(self, model: MillModel, x0, d0: float, sample_h: float, *,
                 horizon_samples: int = 10, p=None, component: str | None = None,
                 sigmas: dict | None = None, state_noise_rel: float = 0.05,
                 disturbance_noise: float = 0.1, x_scale=None, p0_rel: float = 0.1,
                 p0_d: float = 0.1, options: MHEOptions | dict | None = None,
                 on_failure: str = "raise", integrator_options: dict | None = None):
        t0 = time.perf_counter()
        self.model = model
        L = model.layout
        self.nx, self.nz = L.state.size, L.lifted.size
        self.component = component or model.components[-1]
        L.component_index(self.component)
        if (isinstance(horizon_samples, bool) or int(horizon_samples) != horizon_samples
                or horizon_samples < 1):
            raise InputError(f"horizon_samples must be an integer >= 1, got {horizon_samples}")
        self.N = int(horizon_samples)
        check.positive(sample_h, "sample_h (h)")
        check.positive(state_noise_rel, "state_noise_rel")
        check.positive(disturbance_noise, "disturbance_noise")
        check.positive(p0_rel, "p0_rel")
        check.positive(p0_d, "p0_d")
        if on_failure not in ("raise", "flag"):
            raise InputError(f"on_failure must be 'raise' or 'flag', got {on_failure!r}")
        if isinstance(options, dict):
            known = {f.name for f in fields(MHEOptions)}
            unknown = sorted(set(options) - known)
            if unknown:
                raise InputError(f"unknown MHE option(s) {unknown}; known: {sorted(known)}")
            options = MHEOptions(**options)
        self.options = options or MHEOptions()
        self.on_failure = on_failure
        self.sample_h = float(sample_h)
        self.p = model.parameter_values() if p is None else np.asarray(p, dtype=float)
        sig = dict(DEFAULT_SIGMAS)
        for k, v in (sigmas or {}).items():
            if k not in sig:
                raise InputError(f"sigmas: unknown measurement {k!r}; known: {MEASUREMENTS}")
            check.positive(v, f"sigma of {k}")
            sig[k] = float(v)
        self.sigmas = sig
        self._sig = np.array([sig[k] for k in MEASUREMENTS])
        x0 = np.asarray(x0, dtype=float)
        if x0.size != self.nx or not np.all(np.isfinite(x0)):
            raise InputError(f"x0 must hold {self.nx} finite values")
        check.finite(d0, "d0")
        scale = np.abs(x0) if x_scale is None else np.asarray(x_scale, dtype=float)
        if scale.size != self.nx or not np.all(np.isfinite(scale)):
            raise InputError(f"x_scale must hold {self.nx} finite values")
        scale = np.maximum(scale, 1e-3 * max(float(np.max(scale)), 1.0))
        self.x_scale = scale
        self.tuning = {"state_noise_rel": state_noise_rel, "disturbance_noise": disturbance_noise,
                       "p0_rel": p0_rel, "p0_d": p0_d}
        self._u = share_inputs(model, self.component)
        self._h = measurement_function(model, self.p)
        self._integrator_options = {"abstol": 1e-7, "reltol": 1e-7, **(integrator_options or {})}
        self._simulator = None
        z0 = np.array(model.aggregates(x0, model.inputs(), self.p).full()).ravel()
        self.z_scale = np.maximum(np.abs(z0), 1e-4 * max(float(np.max(np.abs(z0))), 1.0))
        # covariances in scaled units (x / x_scale, d): the EKF's P0 and Q
        n1 = self.nx + 1
        self._P0 = np.diag(np.concatenate([np.full(self.nx, p0_rel ** 2), [p0_d ** 2]]))
        self._qx = state_noise_rel ** 2 * self.sample_h
        self._qd = disturbance_noise ** 2 * self.sample_h
        self._w_d = 1.0 / np.sqrt(self._qd)
        self._eye1 = np.eye(n1)
        o = self.options
        with interruptible("building the MHE"):
            self.stepper = _StepModel(model, self.p, self._u, self.x_scale, self.z_scale,
                                      self.sample_h / o.substeps, newton_tol=o.newton_tol,
                                      newton_max_iter=o.newton_max_iter,
                                      sensitivity_tol=o.sensitivity_tol)
        self._conic = {}
        self.build_s = time.perf_counter() - t0
        self.reset(x0, d0)

    @property
    def simulator(self) -> Simulator:
        """IDAS for the open-loop prediction of a flagged step (built on first use)."""
        if self._simulator is None:
            self._simulator = Simulator(self.model, self._integrator_options)
        return self._simulator

    def reset(self, x0, d0: float):
        """Forget the window and the warm start; restart from the prior (x0, d0) with the
        initial covariance."""
        x0 = np.asarray(x0, dtype=float)
        if x0.size != self.nx or not np.all(np.isfinite(x0)):
            raise InputError(f"x0 must hold {self.nx} finite values")
        check.finite(d0, "d0")
        self._points: list[dict] = []
        self._set_prior(np.maximum(x0, 0.0) / self.x_scale, float(d0), self._P0.copy())
        self._win: _Window | None = None
        self.x = np.maximum(x0.copy(), 0.0)
        self.d = float(d0)

    def _set_prior(self, xs, d, P):
        self._theta_bar = np.concatenate([xs, [d]])
        P = 0.5 * (P + P.T)
        self._P = P
        self._Pinv = sla.cho_solve(sla.cho_factor(P, lower=True), self._eye1)
        self._Pinv = 0.5 * (self._Pinv + self._Pinv.T)

    # ------------------------------------------------------------------ data
    def _check_step_input(self, y, feed_tph, planned_share):
        y = np.asarray(y, dtype=float).ravel()
        if y.size != len(MEASUREMENTS) or not np.all(np.isfinite(y)):
            raise InputError(f"measurement must hold {len(MEASUREMENTS)} finite values "
                             f"{MEASUREMENTS}, got {y}")
        check.non_negative(feed_tph, "feed rate (t/h)", "t/h")
        check.fraction(planned_share, "planned_share")
        return y

    def _v(self, j, d_j):
        rec = self._points[j]
        return np.array([rec["F"], rec["s"] + d_j])

    def _bounds(self):
        """Bounds on theta: x_0 >= 0, 0 <= s_j + d_j <= 1."""
        s = np.array([rec["s"] for rec in self._points])
        lo = np.concatenate([np.zeros(self.nx), -s])
        hi = np.concatenate([np.full(self.nx, np.inf), 1.0 - s])
        return lo, hi

    # ------------------------------------------------------------------ prediction
    def _simulate(self, theta, base: _Window | None = None, reuse: int = 0,
                  direction=None) -> _Window:
        """The window's trajectory at theta.  Samples 1..reuse are copied from ``base``
        (their inputs and start agree); later samples are solved by Newton from base's step
        solutions plus the first-order change along ``direction`` (theta - base.theta), with
        base's LU factors, or from the previous step's solution."""
        nx, M, n = self.nx, self.options.substeps, len(self._points)
        st = self.stepper
        d = theta[nx:]
        W, LU, GS, stale, at = [], [], [], [], []
        Y = np.empty((n, len(MEASUREMENTS)))
        HX = np.empty((n, len(MEASUREMENTS), nx))
        HS = np.empty((n, len(MEASUREMENTS)))
        if reuse:
            k = reuse * M
            W, LU, GS = list(base.W[:k]), list(base.LU[:k]), list(base.GS[:k])
            stale = list(base.stale[:k])
            at = list(base.at[:k]) if base.at is not None else [None] * k
            Y[:reuse + 1], HX[:reuse + 1], HS[:reuse + 1] = (base.Y[:reuse + 1],
                                                             base.HX[:reuse + 1],
                                                             base.HS[:reuse + 1])
            xp = W[-1][:nx] if W else theta[:nx]
        else:
            xp = theta[:nx]
            Y[0], HX[0], HS[0] = st.measure(xp, self._v(0, d[0]))
        dx = direction[:nx] if direction is not None else None
        for j in range(max(reuse, 0) + 1, n):
            v = self._v(j, d[j])
            for m in range(M):
                i = (j - 1) * M + m
                if base is not None and i < len(base.W):
                    w0 = base.W[i]
                    if direction is not None and base.GS[i] is not None:
                        rhs = np.zeros(st.nw)
                        rhs[:nx] = dx
                        rhs -= base.GS[i] * direction[nx + j]
                        dw = self._lu(base, i).solve(rhs)
                        w0 = w0 + dw
                        dx = dw[:nx]
                elif W:
                    w0 = W[-1]
                else:
                    w0 = st.initial_w(xp, v)
                lu0 = self._reusable(base, i, w0, v)
                w, lu, old, point = (st.solve(w0, xp, v) if lu0 is None
                                     else st.solve(w0, xp, v, lu0))
                W.append(w)
                LU.append(lu)
                stale.append(old)
                at.append(point)
                GS.append(None)
                xp = w[:nx]
            Y[j], HX[j], HS[j] = st.measure(xp, v)
        win = _Window(theta=theta.copy(), W=W, LU=LU, stale=stale, GS=GS, Y=Y, HX=HX, HS=HS,
                      at=at)
        win.f = self._cost(win)
        return win

    def _reusable(self, base: _Window | None, i: int, w0, v):
        """Base's LU of step i as a Newton start for a step from w0 at v
        (``jacobian_reuse``, :meth:`ImplicitEulerStep.reusable`), or None."""
        tol = self.options.jacobian_reuse
        if (tol is None or base is None or base.at is None or i >= len(base.W)
                or base.at[i] is None):
            return None
        w_lu, v_lu = base.at[i]
        cand = NewtonStep(w=base.W[i], lu=base.LU[i], w_lu=w_lu, at_solution=False,
                          iterations=0, jacobians=0, residual=0.0, projections=0,
                          v_lu=v_lu)
        return cand if self.stepper.core.reusable(cand, w0, v, tol) else None

    def _lu(self, win: _Window, i: int):
        """The LU factors of step i's Jacobian, at its solution (within sensitivity_tol)."""
        if win.stale[i]:
            nx, M = self.nx, self.options.substeps
            j = i // M + 1
            xp = win.W[i - 1][:nx] if i > 0 else win.theta[:nx]
            v = self._v(j, win.theta[nx + j])
            win.LU[i] = self.stepper.jacobian(win.W[i], xp, v)[0]
            win.stale[i] = False
            if win.at is not None:
                win.at[i] = (win.W[i], np.array(v, dtype=float))
        return win.LU[i]

    def _measured(self):
        return [j for j, rec in enumerate(self._points) if rec["y"] is not None]

    def _cost(self, win: _Window) -> float:
        nx = self.nx
        da = win.theta[:nx + 1] - self._theta_bar
        f = float(da @ self._Pinv @ da)
        d = win.theta[nx:]
        f += float(np.sum((np.diff(d) * self._w_d) ** 2))
        for j in self._measured():
            e = (win.Y[j] - self._points[j]["y"]) / self._sig
            f += float(e @ e)
        return f if np.isfinite(f) else float("inf")

    def _gauss_newton_system(self, win: _Window):
        """H = J'J and g = J'r of the window's residuals at win.theta (adjoint sweep)."""
        nx, M, n = self.nx, self.options.substeps, len(self._points)
        st = self.stepper
        meas = self._measured()
        rows = {j: np.arange(3 * q, 3 * q + 3) for q, j in enumerate(meas)}
        nm = 3 * len(meas)
        r_m = np.concatenate([(win.Y[j] - self._points[j]["y"]) / self._sig for j in meas]) \
            if meas else np.zeros(0)
        Jd = np.zeros((nm, n))           # d(measurement rows)/d(d_j)
        d = win.theta[nx:]
        lam = np.zeros((nm, nx))         # d(measurement rows)/d(x at the current point)
        for j in range(n - 1, 0, -1):
            if j in rows:
                lam[rows[j]] += win.HX[j] / self._sig[:, None]
                Jd[rows[j], j] += win.HS[j] / self._sig
            # rows of the points >= j (the later rows): the only ones sample j moves
            live = slice(3 * sum(1 for k in meas if k < j), nm)
            v = self._v(j, d[j])
            for m in range(M - 1, -1, -1):
                i = (j - 1) * M + m
                xp = win.W[i - 1][:nx] if i > 0 else win.theta[:nx]
                if win.GS[i] is None:
                    win.GS[i] = st.dshare(win.W[i], xp, v)
                if live.start >= nm:
                    continue
                rhs = np.zeros((st.nw, nm - live.start))
                rhs[:nx] = lam[live].T
                mu = self._lu(win, i).solve(rhs, trans="T")          # (nw, rows)
                Jd[live, j] -= mu.T @ win.GS[i]
                lam[live] = mu[:nx].T
        if 0 in rows:
            lam[rows[0]] += win.HX[0] / self._sig[:, None]
            Jd[rows[0], 0] += win.HS[0] / self._sig
        Jm = np.hstack([lam, Jd])       # lam: now d(rows)/d(x_0)
        H = Jm.T @ Jm
        g = Jm.T @ r_m
        da = win.theta[:nx + 1] - self._theta_bar
        H[:nx + 1, :nx + 1] += self._Pinv
        g[:nx + 1] += self._Pinv @ da
        w2 = self._w_d ** 2
        for j in range(1, n):
            a, b = nx + j - 1, nx + j
            dd = d[j] - d[j - 1]
            H[a, a] += w2
            H[b, b] += w2
            H[a, b] -= w2
            H[b, a] -= w2
            g[a] -= w2 * dd
            g[b] += w2 * dd
        return H, g

    # ------------------------------------------------------------------ the step QP
    def _box_qp(self, H, g, lo, hi, method: str = "auto"):
        """min d'Hd/2 + g'd, lo <= d <= hi (H positive definite): the unconstrained Newton
        step when it is feasible, else a primal-dual active set on the bounds (Kunisch and
        Rendl 2003), else (or with ``method="daqp"``) DAQP.  Returns (step, Cholesky factor
        of H, how it was solved)."""
        n = g.size
        try:
            cf = sla.cho_factor(H, lower=True, check_finite=False)
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise SolverError(f"MHE: Gauss-Newton matrix not positive definite ({exc})",
                              "QP_failed", {}) from None
        step = -sla.cho_solve(cf, g, check_finite=False)
        tol = 1e-12
        if np.all(step >= lo - tol) and np.all(step <= hi + tol):
            return np.clip(step, lo, hi), cf, "newton"
        at_lo = step < lo
        at_hi = step > hi
        for _ in range(30 if method == "auto" else 0):
            free = ~(at_lo | at_hi)
            s = np.where(at_lo, lo, np.where(at_hi, hi, 0.0))
            fixed = ~free
            if np.any(free):
                rhs = -(g[free] + H[np.ix_(free, fixed)] @ s[fixed])
                try:
                    s[free] = sla.cho_solve(sla.cho_factor(H[np.ix_(free, free)], lower=True,
                                                           check_finite=False), rhs,
                                            check_finite=False)
                except (np.linalg.LinAlgError, ValueError):
                    break
            grad = H @ s + g
            new_lo = (free & (s < lo - tol)) | (at_lo & (grad >= 0.0))
            new_hi = (free & (s > hi + tol)) | (at_hi & (grad <= 0.0))
            if np.array_equal(new_lo, at_lo) and np.array_equal(new_hi, at_hi):
                return np.clip(s, lo, hi), cf, "active_set"
            at_lo, at_hi = new_lo, new_hi
        # not settled: DAQP (dense dual active set)
        if n not in self._conic:
            self._conic[n] = ca.conic("mhe_qp", "daqp", {"h": ca.Sparsity.dense(n, n),
                                                          "a": ca.Sparsity(0, n)},
                                      {"error_on_fail": False})
        qp = self._conic[n]
        sol = qp(h=H, g=g, lbx=lo, ubx=hi)
        s = np.array(sol["x"].full()).ravel()
        if not qp.stats().get("success", False) or not np.all(np.isfinite(s)):
            raise SolverError("MHE: the Gauss-Newton QP failed (DAQP: "
                              f"{qp.stats().get('return_status', '?')})", "QP_failed", {})
        return np.clip(s, lo, hi), cf, "daqp"

    # ------------------------------------------------------------------ Gauss-Newton
    def _gauss_newton(self, win: _Window):
        """Gauss-Newton iterations from ``win``: (window, status, converged, iterations,
        info)."""
        o = self.options
        lo_b, hi_b = self._bounds()
        it, status, converged = 0, "Maximum_Iterations_Exceeded", False
        info = {"qp": [], "steps": [], "predictions": 0}
        cf = None
        while True:
            H, g = self._gauss_newton_system(win)
            theta = win.theta
            step, cf, how = self._box_qp(H, g, lo_b - theta, hi_b - theta)
            decrease = -(2.0 * g @ step + step @ H @ step)
            if decrease <= o.tol:
                status, converged = "Solve_Succeeded", True
                break
            if it >= o.max_iter:
                break
            it += 1
            info["qp"].append(how)
            slope = 2.0 * g @ step           # d cost / d a at a = 0 (< 0)
            a, accepted = 1.0, False
            while a >= o.min_step:
                trial = np.clip(theta + a * step, lo_b, hi_b)
                try:
                    wt = self._simulate(trial, base=win, direction=trial - theta)
                    info["predictions"] += 1
                except SolverError:
                    raise_if_interrupted("the MHE update")
                    wt = None
                if wt is not None and wt.f <= win.f - o.armijo * a * max(decrease, 0.0):
                    accepted = True
                    break
                # backtrack to the minimum of the parabola through f(0), f'(0) and f(a),
                # within [0.1 a, 0.5 a] (Nocedal and Wright 2006, section 3.5)
                curv = (wt.f - win.f - slope * a) if wt is not None else np.inf
                a_q = -slope * a * a / (2.0 * curv) if np.isfinite(curv) and curv > 0 else 0.5 * a
                a = float(np.clip(a_q, 0.1 * a, 0.5 * a))
            info["steps"].append(a if accepted else 0.0)
            if not accepted:
                status = "Search_Direction_Becomes_Too_Small"
                break
            win = wt
        info["cho"] = cf
        return win, status, converged, it, info

    # ------------------------------------------------------------------ arrival cost
    def _shift(self):
        """Drop the oldest point: the arrival cost moves to the next one (EKF update with the
        dropped point's measurement, prediction over one sample along the window's
        trajectory), and the window's trajectory is shifted (samples reused)."""
        nx, M = self.nx, self.options.substeps
        win, st = self._win, self.stepper
        P = self._P
        rec0 = self._points[0]
        if rec0["y"] is not None:
            Hm = np.hstack([win.HX[0], win.HS[0][:, None]])
            PH = P @ Hm.T
            S = Hm @ PH + np.diag(self._sig ** 2)
            P = P - PH @ np.linalg.solve(S, PH.T)
        # one sample's sensitivities at the trajectory: T = d(x_1, d_1)/d(x_0, d_0)
        d = win.theta[nx:]
        v = self._v(1, d[1])
        Sx = np.hstack([np.eye(nx), np.zeros((nx, 1))])
        for m in range(M):
            xp = win.W[m - 1][:nx] if m > 0 else win.theta[:nx]
            if win.GS[m] is None:
                win.GS[m] = st.dshare(win.W[m], xp, v)
            rhs = np.zeros((st.nw, nx + 1))
            rhs[:nx] = Sx
            rhs[:, nx] -= win.GS[m]
            S_ = self._lu(win, m).solve(rhs)
            Sx = S_[:nx]
        T = np.zeros((nx + 1, nx + 1))
        T[:nx] = Sx
        T[nx, nx] = 1.0
        gam = np.concatenate([Sx[:, nx], [1.0]])
        P1 = T @ P @ T.T + self._qd * np.outer(gam, gam)
        P1[np.arange(nx), np.arange(nx)] += self._qx
        x1 = np.maximum(win.W[M - 1][:nx], 0.0)
        # the smoothed prior (the last window's estimate of its second point); a filtered
        # centre (the EKF's update of the old centre, predicted) made no difference on LKAB
        self._set_prior(x1, float(d[1]), P1)
        self._points.pop(0)
        theta = np.concatenate([x1, d[1:]])
        self._win = _Window(theta=theta, W=win.W[M:], LU=win.LU[M:], stale=win.stale[M:],
                            GS=win.GS[M:],
                            Y=win.Y[1:], HX=win.HX[1:], HS=win.HS[1:],
                            at=win.at[M:] if win.at is not None else None)

    # ------------------------------------------------------------------ updating
    def _predict(self, x, d, feed, share_planned):
        """Open-loop prediction over one sample with IDAS (a flagged step's estimate)."""
        share = float(np.clip(share_planned + d, 0.0, 1.0))
        u = np.array(self._u(feed, share).full()).ravel()
        # checked by Simulator.step (integration error set to zero, a negative hold-up a
        # SolverError)
        x_next, _ = self.simulator.step(x, u, self.p, self.sample_h)
        return x_next, u

    def step(self, y, feed_tph: float, planned_share: float, *,
             predict_first: bool = True) -> EstimatorStep:
        """Add the measurement y taken at the end of the last sample (during which
        ``feed_tph`` and ``planned_share`` were applied) and re-solve the window.

        ``predict_first=False``: y belongs to the time of the prior (the first call only,
        as the closed loop's first ``update``).
        """
        t0 = time.perf_counter()
        y = self._check_step_input(y, feed_tph, planned_share)
        rec = {"y": y, "F": float(feed_tph), "s": float(planned_share)}
        if not predict_first and self._points:
            raise InputError("predict_first=False only for the first measurement (at the "
                             "time of the prior x0); later calls advance one sample")
        with interruptible("the MHE update"):
            return self._step(y, rec, predict_first, t0)

    def _step(self, y, rec, predict_first, t0) -> EstimatorStep:
        nx = self.nx
        st = self.stepper
        stats0 = dict(st.stats)
        base, reuse = None, 0
        if not predict_first:
            self._points.append(rec)
        else:
            if not self._points:     # no measurement at the prior's time: an empty point
                self._points.append({"y": None, "F": rec["F"], "s": rec["s"]})
            if self._win is not None and len(self._points) == self.N + 1:
                self._shift()
            self._points.append(rec)
            if self._win is not None:
                base, reuse = self._win, len(self._points) - 2
        if base is not None:
            theta = np.concatenate([base.theta, base.theta[-1:]])
        else:
            theta = np.concatenate([self._theta_bar[:nx],
                                    np.full(len(self._points), self._theta_bar[nx])])
        lo_b, hi_b = self._bounds()
        theta = np.clip(theta, lo_b, hi_b)
        attempts = [("warm", base, reuse)] if base is not None else []
        attempts.append(("cold", None, 0))
        y_pred = None
        ok, status, it, info, win = False, "not_started", 0, {}, None
        for kind, b, r in attempts:
            if kind == "cold":
                theta = np.clip(np.concatenate(
                    [self._theta_bar[:nx], np.full(len(self._points), self._theta_bar[nx])]),
                    lo_b, hi_b)
            try:
                win0 = self._simulate(theta, base=b, reuse=r)
                if y_pred is None:
                    y_pred = win0.Y[-1].copy()
                win, status, converged, it, info = self._gauss_newton(win0)
                ok = converged or self.options.accept_unconverged
                if not ok:
                    status = f"{status} (accept_unconverged=False)"
            except SolverError as exc:
                raise_if_interrupted("the MHE update")    # Ctrl-C: not a failure to retry
                ok, status = False, str(exc.status or "failed")
                info = {"error": str(exc)}
            if ok:
                break
        extra = {"success": ok, "status": status, "iterations": int(it),
                 "window_points": len(self._points), "cold_start": kind == "cold",
                 "qp": info.get("qp", []), "steps": info.get("steps", []),
                 "predictions": info.get("predictions", 0),
                 "newton_iterations": st.stats["newton_iterations"]
                 - stats0["newton_iterations"],
                 "jacobians": st.stats["jacobians"] - stats0["jacobians"],
                 # Newton iterates moved by the projection onto hold-ups >= 0
                 # (estimation.implicit_euler): 0 when the dynamics kept them physical
                 "projections": st.stats["projections"] - stats0["projections"]}
        sigma_d = float("nan")
        if not ok:
            self._win = None
            if self.on_failure == "raise":
                raise SolverError(f"MHE solve failed after {it} Gauss-Newton iterations "
                                  f"({status})", status, {"iterations": it, **info})
            # flagged: carry on from the open-loop prediction, never from the failed iterate
            y_pred = self._restart_from_prediction(rec, predict_first, y_pred)
            extra["objective"] = float("nan")
        else:
            self._win = win
            self.x = np.maximum((win.W[-1][:nx] if win.W else win.theta[:nx]) * self.x_scale,
                                0.0)
            self.d = float(win.theta[-1])
            extra["objective"] = float(win.f)
            cf = info.get("cho")
            if cf is not None:
                e = np.zeros(win.theta.size)
                e[-1] = 1.0
                var = float(sla.cho_solve(cf, e, check_finite=False)[-1])
                sigma_d = float(np.sqrt(var)) if var > 0 else float("nan")
        extra["sigma_d"] = sigma_d
        dt = time.perf_counter() - t0
        out = StepOutcome(_outcome_status(status), int(it), dt, bool(ok),
                          f"MHE: {status} after {it} Gauss-Newton iteration(s)"
                          + ("" if ok else "; the open-loop prediction is used"))
        return EstimatorStep(x=self.x.copy(), d=self.d, sigma_d=sigma_d,
                             innovation=y - y_pred, y_predicted=y_pred,
                             update_s=dt, extra=extra, outcome=out)

    def _restart_from_prediction(self, rec, predict_first: bool, y_pred):
        """A flagged failure: the estimate is the open-loop prediction over the sample (the
        prior's state at the first point), and the window restarts there with the initial
        covariance; returns the predicted measurement (y_pred if already known)."""
        if predict_first:
            x_pred, u_pred = self._predict(self.x, self.d, rec["F"], rec["s"])
        else:
            x_pred = self.x.copy()
            u_pred = np.array(self._u(rec["F"], np.clip(rec["s"] + self.d, 0, 1))
                              .full()).ravel()
        self.x = x_pred
        if y_pred is None:
            y_pred = np.array(self._h(x_pred, u_pred).full()).ravel()
        self._points = [rec]
        self._set_prior(np.maximum(x_pred, 0.0) / self.x_scale, self.d, self._P0.copy())
        return y_pred

    def update(self, y, feed_tph: float, planned_share: float):
        """The first measurement, at the time of the prior (as :meth:`ExtendedKalmanFilter.update`
        in the closed loop's first sample): returns (innovation, y_predicted)."""
        es = self.step(y, feed_tph, planned_share, predict_first=False)
        return es.innovation, es.y_predicted

    def measure(self, x, feed_tph: float, share: float) -> np.ndarray:
        """The noise-free measurement vector of a state (this estimator's model)."""
        return np.array(self._h(x, self._u(feed_tph, share)).full()).ravel()

    def describe(self) -> dict:
        return {"horizon_samples": self.N, "states": self.nx, "lifted": self.nz,
                "decision_variables": self.nx + self.N + 1,
                "formulation": "condensed single shooting (x at the window start and the "
                               "share per point), implicit Euler (Newton, sparse LU), "
                               "Gauss-Newton with adjoint sensitivities, box-constrained "
                               "least squares; EKF-covariance arrival cost",
                "build_s": self.build_s, "options": asdict(self.options), **self.tuning}
