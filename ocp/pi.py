"""PI control of the mill weight (hold-up) by the feed rate: the baseline of the MPC study.

The controller every AG/SAG circuit has: the load cells' mill weight held at a set-point by
the fresh feed rate.  Written in velocity (incremental) form,

    dF_k = Kc [ (e_k - e_{k-1}) + (dt / tau_I) e_k ],   e = W_sp - W_measured,
    F_k  = clip(F_{k-1} + clip(dF_k, +-dF_max), F_min, F_max),

so that the integral never winds up against the feed bounds or the rate limit: the stored
state is the applied feed itself (the anti-windup of the velocity form; Astrom and Hagglund
2006, section 3.5).  Tuning from a step test by the SIMC rules (Skogestad 2003): a
first-order-plus-dead-time fit K, tau, theta of the weight response to a feed step gives

    Kc = tau / (K (tau_c + theta)),   tau_I = min(tau, 4 (tau_c + theta)),

with tau_c (the closed-loop time constant) the single tuning knob (tau_c = theta is SIMC's
"tight" choice; the default here, tau_c = max(theta, tau/3), trades speed against noise).

References: Skogestad, S. (2003), Simple analytic rules for model reduction and PID
controller tuning, J. Process Control 13, 291-309; Astrom, K.J. and Hagglund, T. (2006),
Advanced PID Control, ISA.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gtmms_casadi import validation as check
from gtmms_casadi.errors import InputError, SolverError


@dataclass
class FOPDT:
    """First-order-plus-dead-time model: gain K (t of weight per t/h of feed), tau, theta (h)."""

    gain: float
    tau_h: float
    theta_h: float


def simc_tuning(model: FOPDT, tau_c_h: float | None = None) -> tuple[float, float]:
    """SIMC PI settings (Kc in t/h per t, tau_I in h) of a FOPDT model (Skogestad 2003)."""
    check.positive(model.gain, "FOPDT gain")
    check.positive(model.tau_h, "FOPDT tau (h)")
    check.non_negative(model.theta_h, "FOPDT theta (h)")
    tau_c = max(model.theta_h, model.tau_h / 3.0) if tau_c_h is None else tau_c_h
    check.positive(tau_c, "tau_c (h)")
    kc = model.tau_h / (model.gain * (tau_c + model.theta_h))
    tau_i = min(model.tau_h, 4.0 * (tau_c + model.theta_h))
    return kc, tau_i


def fit_fopdt(t_h, response, step_size: float, theta_h: float = 0.0) -> FOPDT:
    """FOPDT fit of a step response (response - its initial value) to a step of ``step_size``.

    Least squares of y(t) = K du (1 - exp(-(t - theta) / tau)) for t > theta over the whole
    record (scipy ``least_squares``), started from the 63 % rule. The mill's weight answers a
    feed step on two time scales (fines within minutes, competent coarse rock over hours), so
    the 63 % point of a short test alone underestimates tau; run the test long enough to
    settle (the closed loop uses 8 h).
    """
    from scipy.optimize import least_squares

    t = np.asarray(t_h, dtype=float)
    y = np.asarray(response, dtype=float) - float(response[0])
    if step_size == 0 or not np.all(np.isfinite(y)):
        raise InputError("step test: step size must be non-zero and the response finite")
    final = y[-1]
    gain0 = final / step_size
    if gain0 <= 0:
        raise InputError(f"step test: weight gain must be positive, got {gain0:.3g} t per t/h")
    reached = np.nonzero(np.abs(y) >= 0.632 * abs(final))[0]
    tau0 = max(float(t[reached[0]] - t[0]) - theta_h, 1e-3)

    def residual(v):
        gain, tau = np.exp(v)
        rise = np.where(t > t[0] + theta_h, 1.0 - np.exp(-(t - t[0] - theta_h) / tau), 0.0)
        return (gain * step_size * rise - y) / abs(final)

    fit = least_squares(residual, np.log([gain0, tau0]))
    gain, tau = (float(v) for v in np.exp(fit.x))
    return FOPDT(gain=gain, tau_h=tau, theta_h=float(theta_h))


def feed_at_filling(solve, target: float, lo_tph: float, hi_tph: float, *,
                    tol: float = 1e-4, max_iter: int = 40, cache: dict | None = None):
    """The steady state whose filling (fraction of the mill volume) is within ``tol`` of
    ``target``: bisection on the feed rate (t/h) between lo_tph and hi_tph, the filling
    rising with the feed (a feed without a steady state, a SolverError of ``solve``, counts
    as too high).  Returns that steady state, or the last one found after ``max_iter``
    halvings, or None if no feed had one.

    solve(feed_tph, guess): the steady state (with ``.filling``) at a feed, from the
    steady state ``guess`` (None: cold).  cache: a dict kept by the caller across calls
    (same solve, same bracket): feed -> steady state or None (no steady state).  The
    bisections of nearby targets start from the same bracket and share their first
    midpoints exactly, so a cached point is the same comparison the solve would give;
    the PI set-point search of the closed loop (a target per back-off tried) solves ~half
    as many steady states with it.
    """
    lo, hi = float(lo_tph), float(hi_tph)
    guess = ss = None
    for _ in range(max_iter):
        mid = 0.5 * (lo + hi)
        if cache is not None and mid in cache:
            trial = cache[mid]
        else:
            try:
                trial = solve(mid, guess)
            except SolverError:
                trial = None
            if cache is not None:
                cache[mid] = trial
        if trial is None:
            hi = mid
            continue
        guess = ss = trial
        if ss.filling > target:
            hi = mid
        else:
            lo = mid
        if abs(ss.filling - target) < tol:
            break
    return ss


class PIController:
    """Velocity-form PI on mill weight with feed bounds and a rate limit (no windup).

    kc: proportional gain (t/h of feed per t of weight error); tau_i_h: integral time (h);
    setpoint_t: mill weight set-point (t); sample_h: sample time (h).
    """

    name = "PI"

    def __init__(self, kc: float, tau_i_h: float, setpoint_t: float, sample_h: float, *,
                 feed_min_tph: float = 0.0, feed_max_tph: float = 700.0,
                 feed_step_tph: float = 30.0, feed0_tph: float | None = None):
        check.positive(kc, "kc (t/h per t)")
        check.positive(tau_i_h, "tau_i_h (h)")
        check.positive(setpoint_t, "setpoint_t (t)")
        check.positive(sample_h, "sample_h (h)")
        check.non_negative(feed_min_tph, "feed_min_tph", "t/h")
        check.positive(feed_step_tph, "feed_step_tph", "t/h")
        if feed_max_tph <= feed_min_tph:
            raise InputError(f"feed_max_tph ({feed_max_tph}) must exceed feed_min_tph "
                             f"({feed_min_tph})")
        self.kc, self.tau_i_h, self.setpoint_t = float(kc), float(tau_i_h), float(setpoint_t)
        self.sample_h = float(sample_h)
        self.feed_min, self.feed_max, self.feed_step = feed_min_tph, feed_max_tph, feed_step_tph
        self.feed = feed_min_tph if feed0_tph is None else float(feed0_tph)
        self._e_prev: float | None = None

    def step(self, weight_t: float) -> float:
        """New feed rate (t/h) from the measured mill weight (t)."""
        if not np.isfinite(weight_t):
            raise InputError(f"measured weight must be finite, got {weight_t}")
        e = self.setpoint_t - float(weight_t)
        e_prev = e if self._e_prev is None else self._e_prev
        d_feed = self.kc * ((e - e_prev) + self.sample_h / self.tau_i_h * e)
        d_feed = float(np.clip(d_feed, -self.feed_step, self.feed_step))
        self.feed = float(np.clip(self.feed + d_feed, self.feed_min, self.feed_max))
        self._e_prev = e
        return self.feed
