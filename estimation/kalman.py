"""Extended Kalman filter of the mill hold-up and an unmeasured feed-composition disturbance.

What a plant measures: net power (kW), mill weight (load cells: the solids hold-up, t) and the
product P80 (particle-size analyser, mm); the feed rate is measured by the belt scale and used
as the known input.  What it does not measure: the hold-up by component, segment and size,
and the share of one ore component in the feed (the silicate share of LKAB), which the filter
estimates as a random-walk disturbance appended to the state (Rawlings, Mayne and Diehl 2017,
section 1.5: offset-free estimation with an integrating disturbance model):

    x_{k+1} = Phi(x_k, F_k, s_k + d_k),   d_{k+1} = d_k + w_d,     w_d ~ N(0, q_d^2 dt)
    y_k     = h(x_k, F_k, s_k + d_k) + v,  v ~ N(0, R)

with s_k the planned (or commanded) share.  Optionally (``hardness_noise`` > 0) the ore's
hardness factor h - a factor on the 4D normaliser E_top (kWh/t) of every component, > 1
harder - is a second random walk, h_{k+1} = h_k + w_h, entering Phi and h through the model's
parameters (E_top x h): the filter then estimates the hardness the plant does not measure.
Optionally (``p80_bias_noise`` > 0) an output disturbance b on the P80 (mm), a random walk
b_{k+1} = b_k + w_b that does not enter the dynamics, is added to the model's P80 in the
measurement, y_P80 = P80(x, u) + b (an integrating output disturbance; Pannocchia and
Rawlings 2003): with a controller model that is not the plant, the P80 the model gives at the
plant's hold-up differs from the measured one, and without b the filter moves the hold-up
and the share to explain it, away from what the weight and the power say (docs/mpc.md,
"Offset-free control with a coarser controller model").  Prediction integrates the model's ODE over one
sample with CVODES (:class:`gtmms_casadi.simulation.Simulator`); the covariance is propagated
with the discretised Jacobian of the augmented system,

    [Phi  Gamma]            ( [A  B_d]      )
    [ 0     1  ]  =  expm(  [0   0 ] * dt   ),   A = df/dx,  B_d = df/dd,

at the start of the sample (a first-order hold of the linearisation: exact for the
linearised model, and cheap: one dense exponential of the (nx+1) matrix), A and B_d from the
model's structured DAE Jacobian (``MillModel.dae_jacobian``) by the implicit-function theorem
on the lifted aggregates, A = Jx - Jz Az^-1 Ax (the ODE's df/dx, without AD of the
substituted ODE); the measurement Jacobian H = dh/d(x, d) comes from CasADi AD of
``MillModel.outputs``.  After each update the hold-ups are kept non-negative and the share
inside [0, 1] (a projection; the MHE of :mod:`estimation.mhe` treats them as bounds).

Reference: Simon, D. (2006), Optimal State Estimation: Kalman, H-infinity, and Nonlinear
Approaches, Wiley, section 13.2 (the hybrid extended Kalman filter: continuous dynamics,
discrete measurements); Rawlings, J.B., Mayne, D.Q. and Diehl, M. (2017), Model Predictive
Control: Theory, Computation, and Design, 2nd ed., section 1.5.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
from scipy.linalg import expm

from gtmms_casadi import validation as check
from gtmms_casadi.errors import InputError
from gtmms_casadi.mill import MillModel
from gtmms_casadi.simulation import Simulator

from .inputs import (
    HARDNESS_RANGE,
    hardness_parameter_index,
    model_inputs,
    with_hardness,
)
from .outcome import StepOutcome

#: Measured outputs, in the order of the measurement vector (units in the names).
MEASUREMENTS = ("power_kw", "weight_t", "p80_mm")

#: Default measurement noise standard deviations (units of MEASUREMENTS): power meter
#: +-20 kW, load cells +-1.5 t, particle-size analyser +-0.03 mm on the P80.
DEFAULT_SIGMAS = {"power_kw": 20.0, "weight_t": 1.5, "p80_mm": 0.03}


def share_inputs(model: MillModel, component: str):
    """CasADi map (F t/h, share) -> u: the share of ``component`` in the feed, the other
    components in their configured ratio, water at the configured ratio to the feed, the
    configured speed.  The one place the estimator and the controller turn (F, share) into
    the model's input vector (see :func:`estimation.inputs.model_inputs`)."""
    cfg = model.config
    water_ratio = cfg.feed["water_tph"] / cfg.feed["rate_tph"] if cfg.feed["rate_tph"] > 0 else 0.0
    F = ca.SX.sym("F")
    s = ca.SX.sym("share")
    u = model_inputs(model, F, s, component, water_ratio=water_ratio,
                     speed=cfg.mill.speed_fraction)
    return ca.Function("share_inputs", [F, s], [u], ["F", "share"], ["u"])


def mill_inputs(model: MillModel, component: str) -> ca.Function:
    """CasADi map (F t/h, share, speed fraction of critical, water t/t) -> u: as
    :func:`share_inputs` with the mill speed and the feed water ratio as arguments (for
    controllers that move them)."""
    F, s, n, w = (ca.SX.sym(k) for k in ("F", "share", "speed", "water"))
    u = model_inputs(model, F, s, component, water_ratio=w, speed=n)
    return ca.Function("mill_inputs", [F, s, n, w], [u], ["F", "share", "speed", "water"],
                       ["u"])


def measurement_function(model: MillModel, p, extra=()) -> ca.Function:
    """y(x, u) = [net power kW, mill weight t (solids hold-up), blend product P80 mm];
    ``extra``: SX symbols p depends on, appended as arguments (y(x, u, *extra))."""
    x = ca.SX.sym("x", model.layout.state.size)
    u = ca.SX.sym("u", model.layout.inputs.size)
    out = model.outputs(x=x, u=u, p=p)
    weight = ca.sum1(ca.sum2(out["holdup_t"]))
    p80 = out["p80_mm"][len(model.components)]
    return ca.Function("measurements", [x, u, *extra],
                       [ca.vertcat(out["power_kw"], weight, p80)],
                       ["x", "u", *[e.name() for e in extra]], ["y"])


@dataclass
class EstimatorStep:
    """One estimator update: estimate, its standard deviations, innovation, wall time, and
    its outcome (:class:`estimation.outcome.StepOutcome`: an EKF update is ``converged``; an
    MHE window says how its Gauss-Newton ended)."""

    x: np.ndarray
    d: float
    sigma_d: float
    innovation: np.ndarray
    y_predicted: np.ndarray
    update_s: float
    extra: dict = field(default_factory=dict)
    outcome: StepOutcome | None = None


def _augmented_transition(A, Bd, n_aug: int, n_dyn: int, sample_h: float) -> np.ndarray:
    """Phi = expm([A B_d; 0 0] T): the transition over one sample T (h) of the augmented state
    (n hold-ups, then the n_aug - n disturbances, of which the first ``n_dyn`` enter the
    dynamics through B_d; the P80 bias, if any, does not: its column stays zero)."""
    n = A.shape[0]
    aug = np.zeros((n_aug, n_aug))
    aug[:n, :n] = A
    aug[:n, n:n + n_dyn] = Bd.reshape(n, n_dyn)
    return expm(aug * sample_h)


def _predicted_covariance(self, feed_tph: float, planned_share: float,
                          samples: int = 1) -> np.ndarray:
    """P_{k+j|k} = Phi P_{k+j-1|k} Phi^T + Q for j = 1..``samples`` from the filtered
    P_{k|k} (the covariance of the augmented state one or more samples ahead, before the
    next measurement), Phi = expm([A B_d; 0 0] T) linearised at the current estimate
    and the inputs in force (feed t/h, planned share): the spread of the state at the
    sample where the move about to be chosen first acts, the filter's own prediction
    step (:meth:`ExtendedKalmanFilter.predict`) without moving the estimate (the filter's
    method ``predicted_covariance``; ``self`` the filter).  The share's and the hardness'
    random walks grow it by q^2 T per sample (Q)."""
    if not isinstance(samples, (int, np.integer)) or samples < 1:
        raise InputError(f"samples: an integer >= 1, got {samples!r}")
    Phi = self._transition(feed_tph, self._share(planned_share))
    P = self.P
    for _ in range(int(samples)):
        P = Phi @ P @ Phi.T + self.Q
    return P


class ExtendedKalmanFilter:
    """EKF of the hold-up state and the feed-share disturbance (see the module docstring).

    Parameters
    ----------
    model: the estimator's :class:`MillModel` (the controller's model).
    x0, d0: initial estimate (state in ``model``'s layout; share disturbance).
    sample_h: sample time (h).
    component: the ore component whose feed share is uncertain (default: the last one).
    sigmas: measurement noise standard deviations by name (:data:`DEFAULT_SIGMAS`).
    state_noise_rel: process noise of each hold-up, as a fraction of ``x_scale`` per sqrt(h).
    disturbance_noise: random-walk intensity of the share (fraction per sqrt(h)).
    x_scale: typical magnitude of each state (default: x0, floored).
    p0_rel, p0_d: initial standard deviations (fraction of x_scale; share).
    simulator: a :class:`Simulator` of ``model`` to predict with (e.g. the closed loop's
        plant simulator when the filter's model is the plant's: one integrator build, ~2 s
        on LKAB, instead of two); default one of its own with ``integrator_options`` over
        abstol = reltol = 1e-7.
    hardness_noise: random-walk intensity of the ore's hardness factor (1/sqrt(h)); > 0
        appends the factor h on E_top (kWh/t) of the ``hardness_index`` parameters
        (default every component's, :func:`estimation.inputs.hardness_parameter_index`) to
        the state, a second integrating disturbance (h_{k+1} = h_k + w_h), started at 1
        (the model's own) with standard deviation ``p0_h``; 0 (default): not estimated,
        the filter as before.  The estimate is ``hardness``, kept in
        :data:`HARDNESS_RANGE`.
    p0_h: initial standard deviation of the hardness factor.
    p80_bias_noise: random-walk intensity of an output bias on the measured P80 (mm per
        sqrt(h)); > 0 appends the bias b (mm; started at 0 with standard deviation
        ``p0_b``) to the state, last: y_P80 = P80(x, u) + b; 0 (default): none.  The
        estimate is ``p80_bias``.
    """

    def __init__(self, model: MillModel, x0, d0: float, sample_h: float, *, p=None,
                 component: str | None = None, sigmas: dict | None = None,
                 state_noise_rel: float = 0.05, disturbance_noise: float = 0.1,
                 x_scale=None, p0_rel: float = 0.1, p0_d: float = 0.1,
                 integrator_options: dict | None = None, hardness_noise: float = 0.0,
                 hardness_index=None, p0_h: float = 0.03, simulator: Simulator | None = None,
                 p80_bias_noise: float = 0.0, p0_b: float = 0.1):
        self.model = model
        L = model.layout
        self.nx = L.state.size
        self.component = component or model.components[-1]
        L.component_index(self.component)
        check.positive(sample_h, "sample_h (h)")
        check.non_negative(state_noise_rel, "state_noise_rel")
        check.non_negative(disturbance_noise, "disturbance_noise")
        self.sample_h = float(sample_h)
        self.p = model.parameter_values() if p is None else np.asarray(p, dtype=float)
        sig = dict(DEFAULT_SIGMAS)
        for k, v in (sigmas or {}).items():
            if k not in sig:
                raise InputError(f"sigmas: unknown measurement {k!r}; known: {MEASUREMENTS}")
            check.positive(v, f"sigma of {k}")
            sig[k] = float(v)
        self.sigmas = sig
        self.R = np.diag([sig[k] ** 2 for k in MEASUREMENTS])
        x0 = np.asarray(x0, dtype=float)
        if x0.size != self.nx or not np.all(np.isfinite(x0)):
            raise InputError(f"x0 must hold {self.nx} finite values")
        self.x = np.maximum(x0.copy(), 0.0)
        self.d = float(d0)
        scale = np.abs(x0) if x_scale is None else np.asarray(x_scale, dtype=float)
        scale = np.maximum(scale, 1e-3 * max(float(np.max(scale)), 1.0))
        self.x_scale = scale
        check.non_negative(hardness_noise, "hardness_noise")
        self.estimates_hardness = hardness_noise > 0
        self.hardness = 1.0
        self.hardness_index = (hardness_parameter_index(model, None, "hardness_index")
                               if hardness_index is None
                               else np.asarray(hardness_index, dtype=int))
        self._augment(state_noise_rel, p0_rel, (disturbance_noise, p0_d),
                      (hardness_noise, p0_h), (p80_bias_noise, p0_b))
        if simulator is not None:
            if simulator.model is not model or integrator_options is not None:
                raise InputError("simulator: must be a Simulator of the filter's own model, "
                                 "and integrator_options are then its own (give one or the "
                                 "other)")
            self.simulator = simulator
        else:
            opts = {"abstol": 1e-7, "reltol": 1e-7}
            opts.update(integrator_options or {})
            self.simulator = Simulator(model, opts)
        cfg = model.config
        #: speed and feed water ratio in force (set by a controller that moves them)
        self.speed = cfg.mill.speed_fraction
        self.water_ratio = (cfg.feed["water_tph"] / cfg.feed["rate_tph"]
                            if cfg.feed["rate_tph"] > 0 else 0.0)
        self._u4 = mill_inputs(model, self.component)
        self._build_jacobians(model)

    def _augment(self, state_noise_rel, p0_rel, share, hardness, p80_bias):
        """Q and the initial P of the augmented state: hold-ups, share[, hardness][, P80
        bias] (each of the last three given as (random-walk intensity, initial standard
        deviation); the hardness and the bias appear when their intensity is > 0).  The
        disturbances that enter the dynamics are the first ``n_dyn`` after the hold-ups;
        the P80 bias, if any, is last (``i_bias``)."""
        check.non_negative(p80_bias[0], "p80_bias_noise (mm per sqrt(h))")
        check.positive(hardness[1], "p0_h")
        check.positive(p80_bias[1], "p0_b (mm)")
        self.estimates_p80_bias = p80_bias[0] > 0
        self.p80_bias = 0.0
        self.n_dyn = 1 + int(self.estimates_hardness)
        self.i_bias = self.nx + self.n_dyn if self.estimates_p80_bias else None
        extra = [share] + ([hardness] if self.estimates_hardness else []) + (
            [p80_bias] if self.estimates_p80_bias else [])
        self.Q = np.diag(np.concatenate([(state_noise_rel * self.x_scale) ** 2,
                                         [q ** 2 for q, _ in extra]])) * self.sample_h
        self.P = np.diag(np.concatenate([(p0_rel * self.x_scale) ** 2,
                                         [p0 ** 2 for _, p0 in extra]]))

    def _build_jacobians(self, model: MillModel):
        """The two CasADi functions of (x, F, share, speed, water, hardness) the filter
        evaluates: ``_dyn`` -> (Jx, Jz, Ax, Az, dxdot/dd, dalg/dd), the lifted DAE's
        Jacobian (:meth:`MillModel.dae_jacobian`, structured, not AD of the n x n breakage
        blocks) and its columns in the disturbances d = (share[, hardness]) at the
        aggregates z(x, u, p); ``_meas`` -> (dy/dx, dy/dd, y), the measurements'.

        The ODE's Jacobian follows from the implicit-function theorem on alg(x, z) = 0
        (z - g_z(x, z, u, p), :meth:`_state_jacobians`): AD of the substituted ODE took
        ~10-16 s to build and ~80 ms per evaluation on LKAB, this 2 s (the model's
        dae_jacobian, which the MPC's predictor builds anyway) and ~5 ms."""
        xs = ca.SX.sym("x", self.nx)
        zs = ca.SX.sym("z", model.layout.lifted.size)
        F, sh, n, w, hs = (ca.SX.sym(k) for k in ("F", "share", "speed", "water", "hardness"))
        args = [xs, F, sh, n, w, hs]
        # the parameters at the hardness factor hs (E_top x hs): the model's own at hs = 1
        ph = with_hardness(self.p, self.hardness_index, hs)
        hfun = measurement_function(model, ph, extra=[hs])
        self._h = lambda x, u: hfun(x, u, self.hardness)
        u = self._u4(F, sh, n, w)
        dist = ca.vertcat(sh, hs) if self.estimates_hardness else sh
        xdot, alg = model.dae(xs, zs, u, ph)
        jx, jz, ax, az = model.dae_jacobian(xs, zs, u, ph)
        # partial derivatives at fixed z, then evaluated at z = g(x, u, p)
        at_z = ca.Function("ekf_dae_jac", [zs, *args],
                           [jx, jz, ax, az, ca.jacobian(xdot, dist), ca.jacobian(alg, dist)])
        self._dyn = ca.Function("ekf_dyn", args,
                                at_z(model.aggregates(xs, u, ph), *args))
        y = hfun(xs, u, hs)
        self._meas = ca.Function("ekf_meas", args,
                                 [ca.jacobian(y, xs), ca.jacobian(y, dist), y])

    # ------------------------------------------------------------------
    def _u(self, feed_tph, share):
        return self._u4(feed_tph, share, self.speed, self.water_ratio)

    def _args(self, x, feed_tph, share):
        return (x, feed_tph, share, self.speed, self.water_ratio, self.hardness)

    def _state_jacobians(self, x, feed_tph, share):
        """(A, B_d) = (df/dx, df/dd) of the ODE xdot = f(x, u(d), p(d)) (1/h; t/h per unit
        of d), from the lifted DAE xdot(x, z), alg(x, z) = 0 by the implicit-function
        theorem: dz/d(x, d) = -Az^-1 (Ax, alg_d), so A = Jx - Jz Az^-1 Ax and
        B_d = xdot_d - Jz Az^-1 alg_d (Az is nz x nz, 32 x 32 on LKAB)."""
        jx, jz, ax, az, xd, ad = (np.array(v.full())
                                  for v in self._dyn(*self._args(x, feed_tph, share)))
        dz = np.linalg.solve(az, np.hstack([ax, ad]))
        corr = jz @ dz
        return jx - corr[:, :self.nx], xd - corr[:, self.nx:]

    def _jac(self, x, feed_tph, share):
        """(A, B_d, H_x, H_d, y) as CasADi DMs (:meth:`_state_jacobians`, ``_meas``)."""
        A, Bd = self._state_jacobians(x, feed_tph, share)
        return (ca.DM(A), ca.DM(Bd), *self._meas(*self._args(x, feed_tph, share)))

    @property
    def p_now(self) -> np.ndarray:
        """The parameters at the estimated hardness (the model's own without it)."""
        return with_hardness(self.p, self.hardness_index, self.hardness)

    def set_inputs(self, *, speed: float | None = None, water: float | None = None):
        """The mill speed (fraction of critical) and feed water ratio (t/t) applied from now
        on (a controller that moves them tells the estimator)."""
        if speed is not None:
            self.speed = float(speed)
        if water is not None:
            self.water_ratio = float(water)

    def _share(self, planned_share: float) -> float:
        return float(np.clip(planned_share + self.d, 0.0, 1.0))

    def _transition(self, feed_tph: float, share: float) -> np.ndarray:
        """Phi over one sample at the current estimate (:func:`_augmented_transition`)."""
        A, Bd = self._state_jacobians(self.x, feed_tph, share)
        return _augmented_transition(A, Bd, self.P.shape[0], self.n_dyn, self.sample_h)

    def predict(self, feed_tph: float, planned_share: float):
        """Propagate estimate and covariance over one sample at the applied inputs."""
        share = self._share(planned_share)
        Phi = self._transition(feed_tph, share)
        u = np.array(self._u(feed_tph, share).full()).ravel()
        # Simulator.step checks the hold-ups (integration error set to zero, a clearly
        # negative one a SolverError) and turns Ctrl-C into KeyboardInterrupt
        self.x, _ = self.simulator.step(self.x, u, self.p_now, self.sample_h)
        self.P = Phi @ self.P @ Phi.T + self.Q

    predicted_covariance = _predicted_covariance

    def update(self, y, feed_tph: float, planned_share: float):
        """Correct estimate and covariance with a measurement y (order of MEASUREMENTS)."""
        y = np.asarray(y, dtype=float)
        if y.size != len(MEASUREMENTS) or not np.all(np.isfinite(y)):
            raise InputError(f"measurement must hold {len(MEASUREMENTS)} finite values "
                             f"{MEASUREMENTS}, got {y}")
        share = self._share(planned_share)
        # the measurement's Jacobian only (the state's is the prediction's)
        Hx, Hd, y_pred = (np.array(v.full())
                          for v in self._meas(*self._args(self.x, feed_tph, share)))
        H = np.hstack([Hx, Hd.reshape(Hx.shape[0], -1)])
        y_pred = y_pred.ravel()
        if self.estimates_p80_bias:
            col = np.zeros((H.shape[0], 1))
            col[MEASUREMENTS.index("p80_mm")] = 1.0
            H = np.hstack([H, col])
            y_pred[MEASUREMENTS.index("p80_mm")] += self.p80_bias
        innovation = y - y_pred
        S = H @ self.P @ H.T + self.R
        K = np.linalg.solve(S, H @ self.P).T
        delta = K @ innovation
        self.x = np.maximum(self.x + delta[:self.nx], 0.0)
        self.d = float(np.clip(self.d + delta[self.nx], -planned_share, 1.0 - planned_share))
        if self.estimates_hardness:
            # kept inside the factors the model is defined for (a projection, as the share's)
            self.hardness = float(np.clip(self.hardness + delta[self.nx + 1],
                                          *HARDNESS_RANGE))
        if self.estimates_p80_bias:
            self.p80_bias = float(self.p80_bias + delta[self.i_bias])
        # Joseph form: keeps P symmetric positive definite under round-off
        IKH = np.eye(self.P.shape[0]) - K @ H
        self.P = IKH @ self.P @ IKH.T + K @ self.R @ K.T
        return innovation, y_pred

    def step(self, y, feed_tph: float, planned_share: float, *,
             predict_first: bool = True) -> EstimatorStep:
        """Predict over the last sample at the inputs applied during it, then update."""
        t0 = time.perf_counter()
        if predict_first:
            self.predict(feed_tph, planned_share)
        innovation, y_pred = self.update(y, feed_tph, planned_share)
        dt = time.perf_counter() - t0
        # an EKF update has no iteration to converge: a failure raises (SolverError from the
        # prediction's integrator, InputError on bad data)
        extra = ({"hardness": self.hardness,
                  "sigma_hardness": float(np.sqrt(self.P[self.nx + 1, self.nx + 1]))}
                 if self.estimates_hardness else {})
        if self.estimates_p80_bias:
            extra.update(p80_bias_mm=self.p80_bias,
                         sigma_p80_bias_mm=float(np.sqrt(self.P[self.i_bias, self.i_bias])))
        return EstimatorStep(x=self.x.copy(), d=self.d,
                             sigma_d=float(np.sqrt(self.P[self.nx, self.nx])), extra=extra,
                             innovation=innovation, y_predicted=y_pred, update_s=dt,
                             outcome=StepOutcome("converged", 1, dt, True, "EKF update"))

    def measure(self, x, feed_tph: float, share: float) -> np.ndarray:
        """The noise-free measurement vector of a state (this filter's model)."""
        return np.array(self._h(x, self._u(feed_tph, share)).full()).ravel()
