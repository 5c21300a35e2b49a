"""Closed-loop study: plant = the full mill model, noisy measurements, estimator, controller.

Every sample (``sample_min``):
1. the plant (CVODES on the full model, :class:`gtmms_casadi.simulation.Simulator`) runs
   one sample at the inputs in force; its true outputs are recorded;
2. measurements = true power, mill weight, product P80 + Gaussian noise (fixed seed);
3. the controller acts: the MPC (:class:`ocp.mpc.FeedRateMPC`) from the EKF's estimate
   (:class:`estimation.kalman.ExtendedKalmanFilter`: hold-up and feed-share disturbance), or
   the PI baseline (:class:`ocp.pi.PIController`) from the measured weight.

Scenarios: :mod:`ocp.scenario` (named, or a TOML/JSON file with the same keys).  The ore's
hardness (``hardness_profile``: a factor on E_top, kWh/t) is applied to the plant through its
parameters each sample (:meth:`ClosedLoop.p_at`); the controller and its estimator keep the
config's values (the EKF may estimate the factor: ``ekf_hardness_noise``).  The limits the
MPC holds are tightened by the scenario's fixed back-offs and, with ``backoff_rule =
"covariance"``, by z standard deviations of the EKF's estimate of the filling and of the
product passing (:meth:`ClosedLoop._covariance_backoff`).

Metrics (per controller, from the true plant at the samples):
``mean_throughput_tph``   time-mean fresh feed;
``violation_time_h``      time with any constraint violated (filling > max_filling, power >
    installed, product P80 > spec), by more than 1e-4 of its limit;
``max_violation``         the largest violation of each constraint, in its units;
``p80_rms_deviation_mm``  RMS of (P80 - P80 spec): the product size held at the spec is the
    target (finer than spec is throughput given away, coarser is off-spec);
``feed_movement_tph``     total variation sum |F_k - F_{k-1}| of the feed rate;
``mean_power_kw``, ``mean_specific_energy_kwh_t``  time-mean net power and energy per t fed;
``tracking``              with a tracking objective: RMS and mean error of the tracked output
    (power, mill weight or P80) from its set-point.

The controller is the scenario's (:meth:`Scenario.mpc_settings`): its manipulated variables
(feed rate, hard-ore share, mill speed, feed water: :mod:`ocp.controls`), objective
(throughput, specific energy, or tracking of power, load or P80), limits, move weights,
horizon and move blocking; the disturbance estimate it acts on can be filtered
(``disturbance_filter_min``).

Every controller step's outcome (:mod:`estimation.outcome`: converged, rti_step, deadline,
iteration_limit, line_search_failed, qp_failed, solver_failed; iterations, solve time, applied)
is recorded per sample (``ClosedLoopResult.steps``, the study's ``steps``), with the estimator's
step beside it; ``metrics`` count ``unconverged_applied`` (applied steps that were not
converged: real-time iterations, and with ``accept_unconverged`` cut or stalled SQPs),
``held_moves`` (steps not applied: the previous move is held, and the step is listed in
``failures``), ``deadline_overruns`` (steps cut by the deadline, applied or held) and the
iteration counts.  The controller's options (:meth:`ClosedLoop.build_mpc`: ``time_limit_s``,
``accept_unconverged``) decide what is applied.  Ctrl-C is not a failure: it ends the run with KeyboardInterrupt within the solver call it interrupts
(:mod:`gtmms_casadi.interrupt`).  The plant's hold-ups after each sample are checked as
:meth:`gtmms_casadi.simulation.Simulator.step` checks them (integration error within its
tolerance set to zero, a clearly negative hold-up a SolverError), never clamped.

Progress (``progress=True``): a tqdm bar on stderr per controller run, one tick per sample,
with the last MPC solve time and the feed move as its postfix.
"""

from __future__ import annotations

import sys
import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np
from tqdm import tqdm

from gtmms_casadi.errors import ConfigError, InputError, SolverError
from gtmms_casadi.interrupt import interruptible
from gtmms_casadi.mill import MillModel
from gtmms_casadi.plausibility import packed_charge_t
from gtmms_casadi.simulation import Simulator
from gtmms_casadi.steady_state import SteadyStateSolver

from .controls import canonical_objective
from estimation.outcome import StepOutcome

from .scenario import CONTROLLERS, LKAB_LIMITS, SCENARIOS, Scenario, load_scenario  # noqa: F401  (re-exported)
from estimation.inputs import HARDNESS_RANGE, hardness_parameter_index, with_hardness

from .mpc import FeedRateMPC, coarse_config, model_inputs
from .pi import PIController, feed_at_filling, fit_fopdt, simc_tuning


@dataclass
class ClosedLoopResult:
    """Trends (at the samples) and metrics of one closed-loop run."""

    controller: str
    scenario: Scenario
    trends: dict
    metrics: dict
    solve_times_s: list
    estimator_times_s: list
    failures: list
    tuning: dict | None = None          # the PI's gains and set-point (PI runs)
    steps: list | None = None           # per sample: the controller's (and estimator's) outcome

    def report(self) -> dict:
        return {"controller": self.controller, "metrics": self.metrics,
                "solve_time_s": _time_stats(self.solve_times_s),
                "estimator_time_s": _time_stats(self.estimator_times_s),
                "failures": self.failures, "steps": self.steps or [], "trends": self.trends}


def _time_stats(ts):
    if not ts:
        return {"median": None, "max": None, "n": 0}
    a = np.asarray(ts)
    return {"median": float(np.median(a)), "max": float(np.max(a)), "n": int(a.size)}


def controller_model_of(plant: MillModel, spec: str) -> MillModel:
    """The controller's model: the plant's own, or ``coarse:RATIO:SEGMENTS`` of its config."""
    if spec == "full":
        return plant
    try:
        _, ratio, seg = spec.split(":")
        ratio, seg = float(ratio), int(seg)
    except ValueError as exc:
        raise InputError(f"controller_model {spec!r}: expected coarse:RATIO:SEGMENTS") from exc
    if seg > plant.layout.K:
        raise InputError(f"controller_model {spec!r}: {seg} segments is finer than the "
                         f"plant's {plant.layout.K}; a coarse model has at most as many")
    model = MillModel(coarse_config(plant.config, ratio=ratio, segments=seg))
    if model.layout.n > plant.layout.n:
        raise InputError(f"controller_model {spec!r}: sieve ratio {ratio:g} gives "
                         f"{model.layout.n} size classes, more than the plant's "
                         f"{plant.layout.n}; a coarse model has at most as many (a larger "
                         f"ratio)")
    return model


def _check_estimator_keys(sc: Scenario, estimator: str) -> None:
    """The hardness state and the covariance rule are the EKF's: refused with the MHE
    (before anything is built, naming the keys)."""
    if estimator != "ekf" and (sc.ekf_hardness_noise > 0 or sc.backoff_rule == "covariance"
                               or sc.ekf_p80_bias_noise > 0
                               or sc.robust_offsets_rule == "covariance"
                               or sc.controller_calibration != "none"):
        raise InputError("scenario.ekf_hardness_noise / scenario.ekf_p80_bias_noise / "
                         "scenario.backoff_rule 'covariance' / scenario.robust_offsets_rule "
                         "'covariance' / scenario.controller_calibration:"
                         " the hardness state, the P80 bias state, the covariance back-off "
                         "and the calibrated controller model need the EKF "
                         f"(--estimator ekf), got estimator {estimator!r}")


def mpc_p(model: MillModel) -> np.ndarray:
    """The controller model's parameters: its config's (it does not know the hardness)."""
    return model.parameter_values()


class ClosedLoop:
    """The study's machinery for one plant config and one scenario (built once, run per
    controller).  ``run("mpc")`` or ``run("pi")``."""

    def __init__(self, plant: MillModel, scenario: Scenario, *, progress=None,
                 mpc_options: dict | None = None):
        """progress: True for a tqdm bar on stderr per run (one tick per sample; postfix:
        the last MPC solve time and the feed move), or a callable taking a message line
        (every 6th sample), or None.  mpc_options: the controller's options for
        :meth:`build_mpc` (``time_limit_s``, ``accept_unconverged``, ...)."""
        self.plant = plant
        self.mpc_options = dict(mpc_options or {})
        self.sc = sc = scenario
        self.component = sc.component or plant.components[-1]
        plant.layout.component_index(self.component)
        self.progress = progress
        cfg = plant.config
        self.water_ratio = cfg.feed["water_tph"] / cfg.feed["rate_tph"]
        self.speed = cfg.mill.speed_fraction
        self.p_nominal = plant.parameter_values()
        # the ore's hardness: a factor on E_top of these parameters, applied to the plant
        # only (the controller and its estimator keep the config's values)
        self.hardness_index = hardness_parameter_index(plant, sc.hardness_components)
        self.p = self.p_at(0.0)
        self.dt_h = sc.sample_min / 60.0
        self.feed0 = cfg.feed["rate_tph"] if sc.feed0_tph is None else sc.feed0_tph
        # a limit given is the limit (0 is refused by the scenario's validation, never
        # replaced by the installed power)
        self.max_power = (cfg.mill.installed_power_kw if sc.max_power_kw is None
                          else sc.max_power_kw)
        _check_setpoint(sc, cfg, self.max_power)
        #: a circuit with several mills: each mill's limits (its own first)
        self.mill_limits = mill_limits_of(plant, sc, self.max_power,
                                          held=sc.controller != "ipopt")
        self.sim = Simulator(plant, {"abstol": 1e-7, "reltol": 1e-7})
        self.ss_solver = SteadyStateSolver(plant)
        with interruptible("the initial steady state"):
            self.x0 = self.ss_solver.solve(self.inputs(self.feed0, sc.share_start), self.p).x
        from estimation.kalman import measurement_function

        self._h = measurement_function(plant, self.p)

    def inputs(self, feed, share, model=None, speed=None, water=None) -> np.ndarray:
        """The input vector of ``model`` (default the plant) at a feed (t/h) and share, the
        speed and water ratio the scenario's unless given."""
        return model_inputs(model or self.plant, feed, share, self.component,
                            water_ratio=self.water_ratio if water is None else water,
                            speed=self.speed if speed is None else speed)

    def start_mpc_run(self, mpc, estimator: str = "ekf", mhe_horizon: int = 6):
        """The estimator of an MPC run from the loop's start (the plant's state, feed and
        share), with the MPC and the run's own state reset: the disturbance filter, the
        output bias, the covariance rule's gradients and last tightening, the tree's spread.
        What :meth:`run` does first, and the online controller (:mod:`online.controller`)."""
        est = self._estimator(mpc.model, estimator, mhe_horizon, self.x0, self.feed0,
                              self.sc.share_start)
        mpc.reset()
        self._d_filtered = self._bias = None
        self._sigma_fn, self._last_backoff, self._last_spread = {}, None, None
        return est

    def p_at(self, t_h: float) -> np.ndarray:
        """The plant's parameters at t_h (h): the config's, with E_top (kWh/t) of the
        scenario's hardness components multiplied by its hardness factor
        (:meth:`Scenario.hardness_at`)."""
        p = self.p_nominal.copy()
        p[self.hardness_index] *= self.sc.hardness_at(t_h)
        return p

    def truth(self, x, feed, share, speed=None, water=None, p=None) -> dict:
        o = self.plant.evaluate_outputs(x, self.inputs(feed, share, speed=speed, water=water),
                                        self.p if p is None else p)
        out = {"filling": float(o["filling"]), "power_kw": float(o["power_kw"]),
               "weight_t": float(np.sum(o["holdup_t"])),
               "p80_mm": float(np.atleast_1d(o["p80_mm"])[-1]),
               "product_tph": float(np.sum(o["product_tph"]))}
        for j, mill in enumerate(self.mill_limits):      # each mill of a circuit
            out[f"filling_{mill}"] = float(np.atleast_1d(o["mill_filling"])[j])
            out[f"power_{mill}_kw"] = float(np.atleast_1d(o["mill_power_kw"])[j])
        return out

    # ------------------------------------------------------------ PI tuning
    def pi_gains(self) -> tuple[float, float]:
        """SIMC gains (Kc t/h per t, tau_I h) from an 8 h, +5 % feed step test on the plant
        (least-squares FOPDT); computed once per loop."""
        if getattr(self, "_pi_gains", None) is None:
            sc = self.sc
            step = 0.05 * self.feed0
            t = np.linspace(0.0, 8.0, 97)   # long enough for the slow (coarse rock) mode
            res = self.sim.run(t, inputs=self.inputs(self.feed0 + step, sc.share_start),
                               x0=self.x0, p=self.p)
            self.fopdt = fit_fopdt(t, res.holdup_t(), step, theta_h=self.dt_h)
            self._pi_gains = simc_tuning(self.fopdt)
        return self._pi_gains

    def weight_at_filling(self, target: float) -> float:
        """Mill weight (t) of the steady state whose filling is ``target`` at the initial
        blend: bisection on the feed rate (filling rises with feed),
        :func:`ocp.pi.feed_at_filling`, its steady states cached across the targets of this
        loop (the PI back-off search asks for a target per trial; their bisections share
        their first midpoints)."""
        sc = self.sc

        def solve(feed, guess):
            # Ctrl-C is a KeyboardInterrupt, not "no steady state at this feed"
            with interruptible("the PI set-point's steady state"):
                return self.ss_solver.solve(self.inputs(feed, sc.share_start), self.p,
                                            guess=guess, diagnose=False)

        caches = self.__dict__.setdefault("_ss_caches", {})
        cache = caches.setdefault((sc.share_start, self.feed0, self.p.tobytes()), {})
        ss = feed_at_filling(solve, target, 0.05 * self.feed0, 2.0 * self.feed0, cache=cache)
        if ss is None:
            raise SolverError(f"PI set-point: no steady state between {0.05 * self.feed0:.0f} "
                              f"and {2 * self.feed0:.0f} t/h")
        return ss.holdup_t()

    def tune_pi(self, backoff_filling: float | None = None) -> PIController:
        """The PI baseline: SIMC gains (:meth:`pi_gains`) and the weight set-point of the
        filling ``max_filling - backoff_filling`` at the initial blend (what an operator
        sets; default back-off: the scenario's ``pi_backoff_filling``)."""
        sc = self.sc
        backoff = sc.pi_backoff_filling if backoff_filling is None else backoff_filling
        kc, ti = self.pi_gains()
        self.pi_setpoint_t = self.weight_at_filling(sc.max_filling - backoff)
        self.pi_tuning = {"kc_tph_per_t": kc, "tau_i_h": ti, "setpoint_t": self.pi_setpoint_t,
                          "backoff_filling": backoff, "fopdt": asdict(self.fopdt)}
        return PIController(kc, ti, self.pi_setpoint_t, self.dt_h, feed_min_tph=sc.feed_min_tph,
                            feed_max_tph=sc.feed_max_tph, feed_step_tph=sc.feed_step_tph,
                            feed0_tph=self.feed0)

    def pi_meeting_limits(self, *, tol_filling: float = 0.0025,
                          max_backoff: float | None = None, known: dict | None = None):
        """The best PI an operator could run: the smallest filling back-off of its weight
        set-point (bisection to ``tol_filling``) at which the PI run meets every limit over
        the scenario (no violation of filling, power or P80 on the same noise draw).

        Returns (result, backoff, search) with ``search`` the list of (backoff, meets
        limits, mean throughput) tried; ``result`` is None if even ``max_backoff`` (default:
        down to a filling of 0.10) violates a limit.  known: {back-off: PI run} already run
        on this loop (the PI baseline at the scenario's back-off), used instead of a rerun
        (the same run: same set-point, gains and noise draw).
        """
        sc = self.sc
        top = (sc.max_filling - 0.10) if max_backoff is None else max_backoff
        search = []

        def trial(backoff):
            res = (known or {}).get(backoff)
            res = self.run("pi", pi_backoff=backoff) if res is None else replace(res)
            ok = res.metrics["meets_limits"]
            search.append((backoff, ok, res.metrics["mean_throughput_tph"]))
            return res, ok

        # bracket: from the scenario's back-off, doubled until the limits are met
        lo, hi = 0.0, min(max(sc.pi_backoff_filling, tol_filling), top)
        while True:
            res, ok = trial(hi)
            if ok:
                best = (res, hi)
                break
            if hi >= top:
                return None, None, search
            lo, hi = hi, min(2.0 * hi, top)
        while hi - lo > tol_filling:
            mid = 0.5 * (lo + hi)
            res, ok = trial(mid)
            if ok:
                hi, best = mid, (res, mid)
            else:
                lo = mid
        return best[0], best[1], search

    # ------------------------------------------------------------ the loop
    def build_mpc(self, model: MillModel | None = None, controller: str | None = None,
                  options: dict | None = None, **settings):
        """The scenario's MPC (:data:`CONTROLLERS`: ``controller``, default the scenario's)
        on ``model`` (default: the scenario's controller model); ``options``: the condensed
        controller's :class:`ocp.condensed.CondensedOptions` fields (over the loop's
        ``mpc_options``).  For the IPOPT controller ``time_limit_s`` is IPOPT's
        ``max_wall_time``; it applies accepted solves only (``accept_unconverged`` is
        refused)."""
        sc = self.sc
        options = {**self.mpc_options, **(options or {})}
        kind = controller or sc.controller
        if kind not in CONTROLLERS:
            raise InputError(f"controller must be one of {CONTROLLERS}, got {kind!r}")
        if kind == "ipopt":
            settings = _ipopt_settings(options, settings)
        model = model or controller_model_of(self.plant, sc.controller_model)
        if kind != "ipopt" and "mill_limits" not in settings:
            # a circuit's other mills: held by the condensed controllers (and multi-stage)
            settings = {**settings, "mill_limits": held_mill_limits(self.mill_limits)}
        s = sc.mpc_settings(max_power_kw=self.max_power, component=self.component, **settings)
        with interruptible("the MPC's reference steady state"):
            ref = SteadyStateSolver(model).solve(self.inputs(self.feed0, sc.share_start, model))
        if kind == "ipopt":
            for key in ("robust_share_offsets", "robust_hardness_offsets"):
                if getattr(sc, key):
                    raise InputError(f"scenario.{key} needs controller 'condensed'")
            if (sc.ekf_hardness_noise > 0 or sc.backoff_rule != "fixed"
                    or sc.controller_calibration != "none"):
                raise InputError("scenario.ekf_hardness_noise / backoff_rule 'covariance' / "
                                 "controller_calibration "
                                 "need controller 'condensed'")
            return FeedRateMPC(model, s, reference=ref)
        from .condensed import CondensedMPC

        opts = {"rti": kind == "condensed-rti", "blocking": sc.blocking, **options}
        tree = sc.robust_share_offsets or sc.robust_hardness_offsets
        if tree or sc.ekf_hardness_noise > 0 or sc.controller_calibration != "none":
            from .multistage import MultiStageMPC

            if opts["rti"]:
                key = ("robust_share_offsets" if sc.robust_share_offsets else
                       "robust_hardness_offsets" if tree else "ekf_hardness_noise")
                raise InputError(f"scenario.{key}: the multi-stage controller (also the "
                                 f"nominal one acting on a hardness estimate) has no "
                                 f"real-time-iteration mode (controller 'condensed')")
            # a single scenario (0, 0): the nominal controller acting on the EKF's
            # hardness estimate
            return MultiStageMPC(model, s, reference=ref, options=opts,
                                 share_offsets=sc.robust_share_offsets or [0.0],
                                 hardness_offsets=sc.robust_hardness_offsets or [0.0],
                                 tree=sc.robust_tree,
                                 hardness_index=hardness_parameter_index(
                                     model, sc.hardness_components))
        return CondensedMPC(model, s, reference=ref, options=opts)

    def run(self, controller: str = "mpc", mpc=None,
            estimator: str = "ekf", mhe_horizon: int = 6,
            pi_backoff: float | None = None) -> ClosedLoopResult:
        """One closed-loop run: ``controller`` "mpc" (with the ``estimator`` "ekf" or "mhe")
        or "pi" (its set-point at ``max_filling - pi_backoff``, default the scenario's)."""
        sc = self.sc
        if controller not in ("mpc", "pi"):
            raise InputError(f"controller must be 'mpc' or 'pi', got {controller!r}")
        if estimator not in ("ekf", "mhe"):
            raise InputError(f"estimator must be 'ekf' or 'mhe', got {estimator!r}")
        est = pi = None
        if controller == "mpc":
            mpc = mpc or self.build_mpc()
            if estimator == "mhe" and {"speed", "water"} & set(mpc.settings.manipulated):
                raise InputError("estimator 'mhe' assumes the configured speed and water; "
                                 "with speed or water manipulated use the EKF")
            est = self.start_mpc_run(mpc, estimator, mhe_horizon)
        else:
            pi = self.tune_pi(pi_backoff)
        name = f"MPC+{estimator.upper()}" if controller == "mpc" else "PI"
        if controller == "pi" and pi_backoff is not None:
            name = f"PI (back-off {pi_backoff:.4f})"
        tr, log = self._loop(name, mpc if controller == "mpc" else None, est, pi)
        tracked = {"power": "power_kw", "load": "weight_t", "p80": "p80_mm"}.get(
            canonical_objective(sc.objective))
        metrics = compute_metrics(tr, self.dt_h, sc.max_filling, self.max_power, sc.p80_max_mm,
                                  (tracked, sc.setpoint) if tracked and controller == "mpc"
                                  else None, mill_limit_rows(self.mill_limits))
        metrics["solver_failures"] = len(log.failures)
        metrics["soft_constraint_samples"] = int(np.sum(tr["soft_violation"]))
        metrics.update(step_counts(log.steps))
        return ClosedLoopResult(controller=name, scenario=sc, trends=tr, metrics=metrics,
                                solve_times_s=log.solve_t, estimator_times_s=log.est_t,
                                failures=log.failures, steps=log.steps,
                                tuning=dict(self.pi_tuning) if controller == "pi" else None)

    def _loop(self, name: str, mpc, est, pi):
        """The samples of one run: (trends, log of solve times, failures and step outcomes)."""
        sc = self.sc
        rng = np.random.default_rng(sc.seed)
        sig = np.array([sc.sigmas[k] for k in ("power_kw", "weight_t", "p80_mm")])
        n = int(round(sc.hours * 60.0 / sc.sample_min))
        x = self.x0.copy()
        feed = self.feed0
        planned = sc.share_start                    # the share the feeder is set to
        speed, water = self.speed, self.water_ratio     # moved by the MPC if it manipulates them
        tr = {k: [] for k in (*TREND_KEYS, *mill_trend_keys(self.mill_limits))}
        log = _RunLog()
        t = 0.0
        with _progress_bar(n, name, self.progress is True) as bar:
            for k in range(n + 1):
                true_share = sc.share_at(t) if sc.mode == "disturbance" else planned
                p_true = self.p_at(t)
                truth = self.truth(x, feed, true_share, speed, water, p_true)
                y = np.array([truth["power_kw"], truth["weight_t"], truth["p80_mm"]])
                y_meas = y + sig * rng.standard_normal(3)
                lower = sc.share_at(t) if sc.mode == "availability" else None
                if est is not None:
                    if hasattr(est, "set_inputs"):
                        est.set_inputs(speed=speed, water=water)
                    self._estimate(est, k, t, y_meas, feed, planned, log)
                _record(tr, t, feed, true_share, lower, truth, y_meas, est, planned)
                for key in mill_trend_keys(self.mill_limits):
                    tr[key].append(truth[key])
                tr["hardness"].append(self.sc.hardness_at(t))
                tr["hardness_hat"].append(float(getattr(est, "hardness", np.nan))
                                          if est is not None else np.nan)
                # the covariance rule's tightening in force over the last sample
                bo = getattr(self, "_last_backoff", None) if mpc is not None else None
                tr["backoff_filling"].append(bo[0] if bo else np.nan)
                tr["backoff_passing"].append(bo[1] if bo else np.nan)
                # robust_offsets_rule "covariance": the tree's spread in force
                sp = getattr(self, "_last_spread", None) if mpc is not None else None
                tr["tree_share_spread"].append(sp[0] if sp else np.nan)
                tr["tree_hardness_spread"].append(sp[1] if sp else np.nan)
                tr["filling_hat"].append(self._filling_estimate(mpc, est, feed, planned, speed,
                                                                water))
                tr["speed"].append(float(speed))
                tr["water"].append(float(water))
                if k == n:
                    tr["soft_violation"].append(False)
                    tr["share_used"].append(tr["share_used"][-1] if tr["share_used"]
                                            else np.nan)
                    break
                feed_before = feed
                if mpc is not None:
                    (feed, planned, speed, water), soft, solved = self.mpc_move(
                        mpc, est, t, (feed, planned, speed, water), lower, log, y_meas)
                    tr["share_used"].append(planned + self._d_used)
                else:
                    tr["share_used"].append(np.nan)
                    feed, soft, solved = pi.step(y_meas[1]), False, "PI"
                    if sc.mode == "availability":
                        planned = lower        # the operator draws all the soft ore there is
                tr["soft_violation"].append(bool(soft))
                fed_share = sc.share_at(t) if sc.mode == "disturbance" else planned
                x = self.plant_step(x, self.inputs(feed, fed_share, speed=speed, water=water),
                                    t, name, p_true)
                t = (k + 1) * self.dt_h
                bar.set_postfix_str(f"{solved}, feed {feed:.0f} t/h ({feed - feed_before:+.1f})",
                                    refresh=False)
                bar.update(1)
                if callable(self.progress) and k % 6 == 0:
                    self.progress(f"  {name}: {t:.2f} / {sc.hours:.2f} h, feed "
                                  f"{feed:.0f} t/h, filling {truth['filling']:.3f}, "
                                  f"P80 {truth['p80_mm']:.3f} mm")
        return tr, log

    def calibrated_hardness(self, cm: MillModel) -> float:
        """The controller model calibrated to the plant's mill weight
        (``controller_calibration = "weight"``): the factor h on E_top (kWh/t) of the
        ``hardness_components`` at which the controller model's steady state at the study's
        start (``feed0_tph``, ``share_start``) holds the plant's mill weight there (t; what a
        survey of the plant at steady state gives, the load cells averaged).  The secant
        method on h (on LKAB the weight rises with h: harder ore is ground more slowly), to
        1e-5 of the weight; computed once per model (a SolverError if no factor in
        :data:`HARDNESS_RANGE` gives the weight to 1e-3).  A coarser model grinds differently, and holds less of the
        competent component at the same feed (docs/mpc.md, "Offset-free control with a
        coarser controller model")."""
        cache = self.__dict__.setdefault("_calibrated", {})
        if id(cm) in cache:
            return cache[id(cm)]
        sc = self.sc
        target = float(np.sum(self.plant.evaluate_outputs(
            self.x0, self.inputs(self.feed0, sc.share_start), self.p)["holdup_t"]))
        idx = hardness_parameter_index(cm, sc.hardness_components)
        solver = SteadyStateSolver(cm)
        u = self.inputs(self.feed0, sc.share_start, cm)
        lo, hi = HARDNESS_RANGE

        def excess(h):
            with interruptible("the controller model's calibration"):
                ss = solver.solve(u, with_hardness(mpc_p(cm), idx, h), diagnose=False)
            return ss.holdup_t() - target

        h_a, h_b = 1.0, 1.05
        f_a, f_b = excess(h_a), excess(h_b)
        for _ in range(20):
            if abs(f_b) < 1e-5 * target or f_b == f_a:
                break
            h_a, f_a, h_b = h_b, f_b, float(np.clip(h_b - f_b * (h_b - h_a) / (f_b - f_a),
                                                    lo, hi))
            f_b = excess(h_b)
        if not abs(f_b) <= 1e-3 * target:
            raise SolverError(f"controller_calibration 'weight': no hardness factor in "
                              f"[{lo:g}, {hi:g}] gives the controller model the plant's mill "
                              f"weight {target:.1f} t at {self.feed0:.0f} t/h (last {h_b:.3f}: "
                              f"{f_b:+.1f} t)")
        cache[id(cm)] = h_b
        return h_b

    def _estimator(self, cm: MillModel, kind: str, mhe_horizon: int, x, feed, planned):
        """The MPC's state estimator on its model ``cm``, started at the initial steady state
        (the plant's own state when the models are the same)."""
        from estimation.kalman import ExtendedKalmanFilter
        from estimation.mhe import MovingHorizonEstimator

        sc = self.sc
        h0 = self.calibrated_hardness(cm) if sc.controller_calibration == "weight" else 1.0
        p0 = with_hardness(mpc_p(cm), hardness_parameter_index(cm, sc.hardness_components), h0)
        with interruptible("the estimator's initial steady state"):
            x_hat0 = (x if cm is self.plant and h0 == 1.0 else
                      SteadyStateSolver(cm).solve(self.inputs(feed, planned, cm), p0).x)
        if kind == "ekf":
            extra = ({"p80_bias_noise": sc.ekf_p80_bias_noise}
                     if sc.ekf_p80_bias_noise > 0 else {})
            ekf = ExtendedKalmanFilter(
                cm, x_hat0, 0.0, self.dt_h, component=self.component, sigmas=sc.sigmas,
                disturbance_noise=sc.ekf_disturbance_noise,
                state_noise_rel=sc.ekf_state_noise, hardness_noise=sc.ekf_hardness_noise,
                p0_h=sc.ekf_hardness_p0,
                hardness_index=hardness_parameter_index(cm, sc.hardness_components),
                # the plant's integrator when the filter's model is the plant's: one build
                simulator=self.sim if cm is self.plant else None, **extra)
            ekf.hardness = h0        # the calibrated model's (1: the config's)
            return ekf
        _check_estimator_keys(sc, kind)
        # same interface; a failed window is flagged and logged, not used blindly
        return MovingHorizonEstimator(cm, x_hat0, 0.0, self.dt_h, component=self.component,
                                      sigmas=sc.sigmas, horizon_samples=mhe_horizon,
                                      on_failure="flag")

    @staticmethod
    def _estimate(est, k, t, y_meas, feed, planned, log: "_RunLog"):
        """The estimator's update on this sample's measurement (the first one only corrects
        the prior, as there is no move yet to predict with); its outcome is kept for the
        sample's step record."""
        log.estimator = None
        if k == 0:
            est.update(y_meas, feed, planned)
            return
        es = est.step(y_meas, feed, planned)
        log.est_t.append(es.update_s)
        log.estimator = es.outcome
        if not es.extra.get("success", True):
            log.failures.append({"t_h": t, "status": es.extra.get("status", ""),
                                 "message": "estimator window failed (open-loop prediction "
                                            "used)"})

    def _output_bias(self, mpc, est, applied, y_meas):
        """Offset-free control with a controller model unlike the plant: the constrained
        outputs' biases (filling, power kW, passing at the spec size), filtered over
        ``bias_filter_min``, from the measured power, weight and P80 against the
        controller model's at the estimate (an output-disturbance model; Rawlings, Mayne
        and Diehl 2017, section 1.5).  Power is measured; the product is taken to be the
        model's distribution shifted in size to the measured P80 (its passing at the spec
        size read at spec x P80_model / P80_measured); the filling, which is not measured,
        scales with the measured weight (filling x W_measured / W_model)."""
        sc, cm = self.sc, mpc.model
        feed, planned, speed, water = applied
        u = self.inputs(feed, float(np.clip(planned + est.d, 0.0, 1.0)), cm, speed, water)
        # the model's outputs at the estimate (its hardness too, when the filter has one)
        p = with_hardness(mpc_p(cm), getattr(est, "hardness_index", self.hardness_index),
                          getattr(est, "hardness", 1.0))
        o = cm.evaluate_outputs(est.x, u, p)
        w_model = float(np.sum(o["holdup_t"]))
        p80_model = float(np.atleast_1d(o["p80_mm"])[-1])
        product = np.asarray(o["passing"])[len(cm.components), :]
        xs = cm.sizes.sieves
        spec = sc.p80_max_mm
        shifted = float(np.clip(spec * p80_model / max(y_meas[2], 1e-9), xs[-1], xs[0]))
        # with the EKF's P80 bias the passing is corrected by it (_mpc_move), not here
        passing = (0.0 if getattr(est, "estimates_p80_bias", False) else
                   cm.passing_at(product, shifted) - cm.passing_at(product, spec))
        raw = np.array([float(o["filling"]) * (y_meas[1] / max(w_model, 1e-9) - 1.0),
                        y_meas[0] - float(o["power_kw"]), passing])
        a = self.dt_h / (self.dt_h + sc.bias_filter_min / 60.0)
        self._bias = raw if self._bias is None else self._bias + a * (raw - self._bias)
        return self._bias

    def _filling_estimate(self, mpc, est, feed, planned, speed, water) -> float:
        """The filling the MPC's model gives at the estimate (nan without an MPC)."""
        if mpc is None or est is None:
            return np.nan
        cm = mpc.model
        p = with_hardness(mpc_p(cm), getattr(est, "hardness_index", self.hardness_index),
                          getattr(est, "hardness", 1.0))
        u = self.inputs(feed, float(np.clip(planned + est.d, 0.0, 1.0)), cm, speed, water)
        return float(cm.evaluate_outputs(est.x, u, p)["filling"])

    def _rule_covariance(self, est, applied) -> np.ndarray:
        """The covariance the rules read: the EKF's filtered P_k|k, or with
        ``backoff_covariance = "predicted"`` the one-sample-ahead P_k+1|k = Phi P Phi^T + Q
        (:meth:`ExtendedKalmanFilter.predicted_covariance` at the inputs in force): the
        move chosen now first acts on the plant's state at the next sample, whose spread
        about the prediction is that one (the share and hardness random walks and the
        hold-ups' process noise over a sample added to the estimate's)."""
        if self.sc.backoff_covariance == "predicted":
            feed, planned, _, _ = applied
            return est.predicted_covariance(feed, planned)
        return est.P

    def _covariance_backoff(self, mpc, est, applied, P=None) -> np.ndarray:
        """The covariance rule's tightening of the limits (``backoff_rule = "covariance"``),
        as output biases (filling, power kW, passing): z = ``backoff_sigmas`` standard
        deviations of the filling and of the product passing at the P80 limit's size,
        sigma^2 = g P g^T with P the EKF's covariance of (hold-ups, share[, hardness])
        (:meth:`_rule_covariance`, unless given) and g the outputs' gradient there (CasADi
        AD of the controller model's outputs at the estimate).  The rule of a chance
        constraint P(y <= limit) >= Phi(z) under the linearised, Gaussian estimate (e.g.
        z = 2: 97.7 %, one-sided); nothing in it is tuned per run.  The tightening is
        recorded (``log.backoffs``)."""
        _, G = self._outputs_at_estimate(mpc, est, applied)
        P = self._rule_covariance(est, applied) if P is None else P
        sd = np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", G, P, G), 0.0))
        z = self.sc.backoff_sigmas
        self._last_backoff = (float(z * sd[0]), float(z * sd[1]))
        return np.array([z * sd[0], 0.0, -z * sd[1]])

    def _outputs_at_estimate(self, mpc, est, applied):
        """(y, G) at the EKF's estimate: y = [filling, product passing at the P80 limit]
        of the controller model (the passing with the product shifted in size by the EKF's
        P80 bias b, if it has one: :meth:`_p80_bias_passing`), G = dy/d(the filter's
        state: hold-ups, share[, hardness][, b]) (CasADi AD, one function per model)."""
        fn = self._sigma_fn.get(id(mpc.model))
        if fn is None:
            fn = self._sigma_fn[id(mpc.model)] = self._output_gradients(mpc.model, est)
        feed, planned, speed, water = applied
        share = float(np.clip(planned + est.d, 0.0, 1.0))
        y, G = (np.array(v.full()) for v in fn(est.x, feed, share, speed, water,
                                                getattr(est, "hardness", 1.0),
                                                getattr(est, "p80_bias", 0.0)))
        nx = est.x.size
        cols = list(range(nx + 1))            # the hold-ups and the share
        if getattr(est, "estimates_hardness", False):
            cols.append(nx + 1)
        if getattr(est, "estimates_p80_bias", False):
            cols.append(nx + 2)
        return y.ravel(), G[:, cols]

    def _output_gradients(self, cm: MillModel, est):
        """CasADi function (x, feed, share, speed, water, hardness, P80 bias b mm) ->
        ([filling, passing at the P80 limit], their Jacobian in (x, share, hardness, b)) on
        the controller model ``cm``; the passing that of the model's product shifted in
        size so that its P80 is P80 + b: passing at spec x P80 / (P80 + b)."""
        import casadi as ca

        x = ca.SX.sym("x", cm.layout.state.size)
        F, sh, n, w, h, b = (ca.SX.sym(k) for k in ("F", "share", "speed", "water", "h", "b"))
        u = model_inputs(cm, F, sh, self.component, water_ratio=w, speed=n)
        idx = getattr(est, "hardness_index", hardness_parameter_index(cm))
        out = cm.outputs(x=x, u=u, p=with_hardness(mpc_p(cm), idx, h))
        C = len(cm.components)
        product = out["passing"][C, :].T
        p80 = out["p80_mm"][C]
        y = ca.vertcat(out["filling"], _passing_near(cm.sizes, product, self.sc.p80_max_mm,
                                                     p80 / (p80 + b)))
        return ca.Function("backoff_gradients", [x, F, sh, n, w, h, b],
                           [y, ca.jacobian(y, ca.vertcat(x, sh, h, b))])

    def _p80_bias_passing(self, mpc, est, applied) -> float:
        """The EKF's P80 bias b (mm) as a bias of the product passing at the P80 limit: the
        passing of the model's product shifted in size to P80 + b, less its own (< 0 when
        the plant's product is coarser than the model's: the limit is tightened)."""
        y_b, _ = self._outputs_at_estimate(mpc, est, applied)
        b, est.p80_bias = est.p80_bias, 0.0
        try:
            y_0, _ = self._outputs_at_estimate(mpc, est, applied)
        finally:
            est.p80_bias = b
        return float(y_b[1] - y_0[1])

    def mpc_move(self, mpc, est, t, applied, lower, log: "_RunLog", y_meas=None):
        """((feed, planned share, speed, water), soft violation, note) of the MPC's move for
        the next sample from the inputs ``applied`` in the last one.  The step's outcome is
        recorded (``log.steps``); a step not applied (failed, or unconverged without
        ``accept_unconverged``) holds the move and is listed in ``log.failures`` (Ctrl-C is
        a KeyboardInterrupt)."""
        sc = self.sc
        feed, planned, speed, water = applied
        bounds = (lower, sc.share_max) if sc.mode == "availability" else (planned, planned)
        d = est.d
        if sc.disturbance_filter_min > 0:
            # the share estimate moves with the measurement noise (+-4 points on LKAB);
            # the controller acts on its trend
            a = self.dt_h / (self.dt_h + sc.disturbance_filter_min / 60.0)
            self._d_filtered = d if self._d_filtered is None else (
                self._d_filtered + a * (d - self._d_filtered))
            d = self._d_filtered
        self._d_used = d
        u_prev = (feed, planned) if isinstance(mpc, FeedRateMPC) else applied
        use_bias = (sc.output_bias == "on" or
                    (sc.output_bias == "auto" and mpc.model is not self.plant))
        bias = self._output_bias(mpc, est, applied, y_meas) if (
            use_bias and y_meas is not None) else None
        if getattr(est, "estimates_p80_bias", False):
            # the EKF's P80 output disturbance: the product passing the MPC predicts is
            # corrected by it (offset-free in the measured P80)
            pb = np.array([0.0, 0.0, self._p80_bias_passing(mpc, est, applied)])
            bias = pb if bias is None else bias + pb
        P = (self._rule_covariance(est, applied) if sc.backoff_rule == "covariance"
             or sc.robust_offsets_rule == "covariance" else None)
        if sc.backoff_rule == "covariance":
            tight = self._covariance_backoff(mpc, est, applied, P)
            bias = tight if bias is None else bias + tight
        if sc.robust_offsets_rule == "covariance":
            self._spread_tree(mpc, est, P)
        extra = ({"hardness": est.hardness}
                 if getattr(est, "estimates_hardness", False)
                 or sc.controller_calibration != "none" else {})
        try:
            r = mpc.step(est.x, d, u_prev, share_bounds=bounds, bias=bias,
                         raise_on_failure=False, **extra)
            out = r.outcome
        except SolverError as exc:
            r, out = None, StepOutcome("solver_failed", 0, 0.0, False, str(exc))
        log.record(t, out)
        if r is not None:
            log.solve_t.append(r.solve_s)
        if not out.applied:
            if sc.mode == "availability":
                planned = max(planned, lower)
            return (feed, planned, speed, water), False, f"MPC {out.status}, move held"
        if sc.mode == "availability":
            planned = float(np.clip(r.share, lower, sc.share_max))
        moves = r.moves or {}
        return ((r.feed_tph, planned, moves.get("speed", speed), moves.get("water", water)),
                r.soft_violation, f"MPC {r.solve_s:.2f} s")

    def _spread_tree(self, mpc, est, P):
        """``robust_offsets_rule = "covariance"``: the tree's share offsets +-z sigma_d and
        its relative hardness offsets +-z sigma_h / h (z = ``backoff_sigmas``; sigma from P,
        :meth:`_rule_covariance`: with "predicted", at least what the random walks add in
        one sample, q sqrt(T)), so the branches span the estimate's own spread of the two
        unmeasured disturbances instead of fixed numbers.  Recorded as trends."""
        z, n = self.sc.backoff_sigmas, est.x.size
        sd_share = float(np.sqrt(max(P[n, n], 0.0)))
        sd_h = (float(np.sqrt(max(P[n + 1, n + 1], 0.0))) / est.hardness
                if getattr(est, "estimates_hardness", False) else 0.0)
        spread = (min(z * sd_share, 1.0), min(z * sd_h, 0.5))
        mpc.spread_offsets(*spread)
        self._last_spread = spread

    def plant_step(self, x, u, t, name, p=None):
        """The plant over one sample at inputs u and parameters p (the true hardness at the
        sample's start; default the initial); its hold-ups checked by Simulator.step (as
        Simulator.run checks them), never clamped."""
        try:
            x, _ = self.sim.step(x, u, self.p if p is None else p, self.dt_h, t_h=t)
        except SolverError as exc:
            raise SolverError(f"plant simulation ({name} run): {exc.message}",
                              exc.status, exc.stats) from exc
        return x


def _passing_near(sizes, passing, size_mm: float, ratio):
    """Cumulative passing at ``size_mm`` x ``ratio`` (a CasADi expression in the ratio):
    linear in log size between the two sieves bracketing ``size_mm`` (as
    :func:`gtmms_casadi.sizes.passing_at`, whose bracket is fixed by a numeric size), so
    extrapolated along that segment when the shifted size leaves it; at ratio 1 exactly
    ``passing_at(size_mm)``."""
    import casadi as ca

    xs = sizes.sieves
    i = int(np.searchsorted(-xs, -size_mm, side="right")) - 1
    i = min(max(i, 0), sizes.n - 2)
    w = (np.log(size_mm) + ca.log(ratio) - np.log(xs[i + 1])) / (np.log(xs[i])
                                                                 - np.log(xs[i + 1]))
    return w * passing[i] + (1.0 - w) * passing[i + 1]


@dataclass
class _RunLog:
    """What one run records beside its trends: MPC solve times, estimator update times,
    failures (held moves, flagged estimator windows) and the per-sample step records."""

    solve_t: list = field(default_factory=list)
    est_t: list = field(default_factory=list)
    failures: list = field(default_factory=list)
    steps: list = field(default_factory=list)
    estimator: StepOutcome | None = None     # this sample's estimator outcome

    def record(self, t: float, out: StepOutcome):
        """The sample's controller step (and the estimator's step before it); a step not
        applied is a held move, also listed in ``failures``."""
        rec = {"t_h": float(t), **out.as_dict(), "held": not out.applied}
        rec["estimator"] = self.estimator.as_dict() if self.estimator is not None else None
        self.steps.append(rec)
        if not out.applied:
            self.failures.append({"t_h": t, "status": out.status,
                                  "message": f"{out.message} (move held)"})


def step_counts(steps: list) -> dict:
    """The metrics of a run's step records: ``unconverged_applied`` (applied, not
    converged), ``held_moves`` (not applied), ``deadline_overruns`` (cut by the deadline),
    the count of each status, the SQP/IPOPT iterations (median, max, total), and the
    estimator's unconverged and failed steps."""
    from estimation.outcome import STATUSES

    it = np.array([r["iterations"] for r in steps], dtype=float)
    est = [r["estimator"] for r in steps if r.get("estimator")]
    return {
        "steps": len(steps),
        "unconverged_applied": sum(1 for r in steps
                                   if r["applied"] and r["status"] != "converged"),
        "held_moves": sum(1 for r in steps if not r["applied"]),
        "deadline_overruns": sum(1 for r in steps if r["status"] == "deadline"),
        "step_status_counts": {st: n for st in STATUSES
                               if (n := sum(1 for r in steps if r["status"] == st))},
        "iterations": {"median": float(np.median(it)) if it.size else None,
                       "max": int(it.max()) if it.size else None,
                       "total": int(it.sum())},
        "estimator_unconverged_applied": sum(1 for e in est
                                             if e["applied"] and e["status"] != "converged"),
        "estimator_failed": sum(1 for e in est if not e["applied"]),
    }


TREND_KEYS = ("t_h", "feed_tph", "share", "share_lower", "filling", "power_kw", "weight_t",
              "p80_mm", "weight_meas_t", "power_meas_kw", "p80_meas_mm", "d_hat", "share_hat",
              "soft_violation", "speed", "water", "share_used", "hardness", "hardness_hat",
              "backoff_filling", "backoff_passing", "filling_hat", "tree_share_spread",
              "tree_hardness_spread")


def _record(tr, t, feed, share, lower, truth, y_meas, est, planned):
    """Append one sample's true and measured values (and the estimate) to the trends."""
    for key, val in (("t_h", t), ("feed_tph", feed), ("share", share),
                     ("share_lower", lower if lower is not None else np.nan),
                     ("filling", truth["filling"]), ("power_kw", truth["power_kw"]),
                     ("weight_t", truth["weight_t"]), ("p80_mm", truth["p80_mm"]),
                     ("weight_meas_t", y_meas[1]), ("power_meas_kw", y_meas[0]),
                     ("p80_meas_mm", y_meas[2]),
                     ("d_hat", est.d if est else np.nan),
                     ("share_hat", planned + est.d if est else np.nan)):
        tr[key].append(float(val))


def _progress_bar(samples: int, name: str, enabled: bool):
    """The closed loop's progress bar on stderr: one tick per sample (a no-op object when
    not ``enabled``), redrawn at most every 0.5 s, closed also on an error or interrupt."""
    return tqdm(total=samples, desc=f"closed loop {name}", unit="sample", file=sys.stderr,
                disable=not enabled, mininterval=0.5, leave=True, dynamic_ncols=True)


def _check_setpoint(sc: Scenario, cfg, max_power_kw: float) -> None:
    """A tracking objective's set-point within what the mill can show and the scenario
    allows (a ``ConfigError`` naming ``scenario.setpoint``, exit 2): power in (0, the power
    limit] (kW; the scenario's max_power_kw, else the installed power), P80 in (0,
    p80_max_mm] (mm), load in (0, the packed charge of
    :func:`gtmms_casadi.plausibility.packed_charge_t`] (t: no charge weighs more, whatever
    its filling).  A set-point ~1000x its bound is said to look like
    W, um or kg given for kW, mm or t."""
    objective = canonical_objective(sc.objective)
    if sc.setpoint is None or objective not in ("power", "p80", "load"):
        return
    charge_t, densest = packed_charge_t(cfg)
    bound, unit, what = {
        "power": (max_power_kw, "kW", "the power limit (the scenario's max_power_kw, else "
                                      "the installed power)"),
        "p80": (sc.p80_max_mm, "mm", "the P80 limit p80_max_mm"),
        "load": (charge_t, "t", f"the weight of the mill's {cfg.mill.volume_m3:.4g} m3 full "
                                f"of its densest ore or media packed at porosity "
                                f"{cfg.mill.porosity:g} ({densest:g} t/m3)"),
    }[objective]
    value = float(sc.setpoint)
    if 0.0 < value <= bound:
        return
    hint = ""
    if value > 100.0 * bound:
        hint = {"kW": " (W given for kW?)", "mm": " (um given for mm?)",
                "t": " (kg given for t?)"}[unit]
    raise ConfigError("scenario.setpoint",
                      f"{value:g} {unit} - the {objective} set-point must be > 0 and at most "
                      f"{what}, {bound:.4g} {unit}{hint}")


def mill_limits_of(plant: MillModel, sc: Scenario, own_max_power_kw: float, *,
                   held: bool = True) -> dict:
    """mill -> {"max_filling", "max_power_kw", "held_by_mpc"} of a circuit with several
    mills (the configuration's own first: the scenario's ``max_filling`` and power limit;
    each other mill: its ``mill_limits`` entry, the power limit defaulting to its installed
    power, no filling limit unless given); {} for one mill.  A power limit above a mill's
    installed power is refused (InputError naming the key).  The MPC holds the own mill's
    limits and the product's P80; the other mills' too when ``held`` (the condensed
    controllers: rows of their prediction's extra outputs, :func:`held_mill_limits`), else
    (the IPOPT controller) they are monitored (trends, metrics) (docs/mpc.md)."""
    if not plant.mill_units:
        return {}
    names = plant.mill_names
    out = {names[0]: {"max_filling": sc.max_filling, "max_power_kw": own_max_power_kw,
                      "held_by_mpc": True}}
    for m in plant.mill_units:
        lim = dict(sc.mill_limits.get(m.name, {}))
        p_max = lim.get("max_power_kw", m.installed_power_kw)
        if p_max > m.installed_power_kw:
            raise InputError(f"scenario.mill_limits.{m.name}.max_power_kw: {p_max:g} kW is "
                             f"above the installed power of mill {m.name!r}, "
                             f"{m.installed_power_kw:g} kW")
        out[m.name] = {"max_filling": lim.get("max_filling"), "max_power_kw": float(p_max),
                       "held_by_mpc": held}
    return out


def held_mill_limits(mill_limits: dict) -> dict:
    """The ``MPCSettings.mill_limits`` of a circuit: the other mills' limits of
    :func:`mill_limits_of` (not the own mill's first entry, held as max_filling and
    max_power_kw) that the MPC holds."""
    return {m: {"max_filling": lim["max_filling"], "max_power_kw": lim["max_power_kw"]}
            for m, lim in list(mill_limits.items())[1:] if lim["held_by_mpc"]}


def mill_trend_keys(mill_limits: dict) -> tuple:
    """The trend keys of each mill's filling and net power (``filling_<mill>``,
    ``power_<mill>_kw``, as the sweep's columns)."""
    return tuple(k for m in mill_limits for k in (f"filling_{m}", f"power_{m}_kw"))


def mill_limit_rows(mill_limits: dict) -> list:
    """(trend key, limit) of every mill's filling and power limit given."""
    rows = []
    for m, lim in mill_limits.items():
        if lim["max_filling"] is not None:
            rows.append((f"filling_{m}", float(lim["max_filling"])))
        rows.append((f"power_{m}_kw", float(lim["max_power_kw"])))
    return rows


def compute_metrics(tr: dict, dt_h: float, max_filling: float, max_power_kw: float,
                    p80_max_mm: float, tracking: tuple | None = None,
                    mill_rows: list | None = None) -> dict:
    """The study's metrics from trends at the samples (see the module docstring);
    ``tracking``: (trend key, set-point) of a tracking objective, whose RMS and mean error
    after the first sample are reported; ``mill_rows``: (trend key, limit) of each mill of a
    circuit (:func:`mill_limit_rows`), counted in the violation time and reported in
    ``max_violation`` under the trend key."""
    F = np.asarray(tr["feed_tph"])
    fill = np.asarray(tr["filling"])
    power = np.asarray(tr["power_kw"])
    p80 = np.asarray(tr["p80_mm"])
    v_fill = np.maximum(fill - max_filling, 0.0)
    v_power = np.maximum(power - max_power_kw, 0.0)
    v_p80 = np.maximum(p80 - p80_max_mm, 0.0)
    violated = ((v_fill > 1e-4 * max_filling) | (v_power > 1e-4 * max_power_kw)
                | (v_p80 > 1e-4 * p80_max_mm))
    v_mills = {}
    for key, limit in mill_rows or ():
        v = np.maximum(np.asarray(tr[key]) - limit, 0.0)
        v_mills[key] = float(v.max())
        violated = violated | (v > 1e-4 * limit)
    violation_h = float(np.sum(violated[1:]) * dt_h)
    out = {
        "mean_throughput_tph": float(np.mean(F[:-1])) if F.size > 1 else float(F.mean()),
        "violation_time_h": violation_h,
        "meets_limits": violation_h == 0.0,
        "max_violation": {"filling": float(v_fill.max()), "power_kw": float(v_power.max()),
                          "p80_mm": float(v_p80.max()), **v_mills},
        "p80_rms_deviation_mm": float(np.sqrt(np.mean((p80 - p80_max_mm) ** 2))),
        "feed_movement_tph": float(np.sum(np.abs(np.diff(F)))),
        "mean_power_kw": float(np.mean(power[1:])) if power.size > 1 else float(power.mean()),
        "mean_specific_energy_kwh_t": float(np.sum(power[1:]) / max(np.sum(F[:-1]), 1e-9))
        if F.size > 1 else float(power[0] / max(F[0], 1e-9)),
    }
    if tracking is not None:
        key, setpoint = tracking
        y = np.asarray(tr[key])[1:]
        out["tracking"] = {"output": key, "setpoint": float(setpoint),
                           "rms_error": float(np.sqrt(np.mean((y - setpoint) ** 2))),
                           "mean_error": float(np.mean(y - setpoint))}
    return out


def _ipopt_settings(options: dict, settings: dict) -> dict:
    """The IPOPT controller's settings for the condensed controllers' options: the
    deadline as IPOPT's max_wall_time; anything else refused."""
    options = dict(options)
    limit = options.pop("time_limit_s", None)
    if options.pop("accept_unconverged", False):
        raise InputError("accept_unconverged (--apply-unconverged): the IPOPT controller "
                         "applies only solves its acceptance rule accepts; use controller "
                         "'condensed'")
    if options:
        raise InputError(f"controller 'ipopt': the condensed controller's options "
                         f"{sorted(options)} do not apply")
    if limit is None:
        return settings
    ipopt = dict(settings.get("ipopt_options") or {})
    ipopt["ipopt.max_wall_time"] = float(limit)
    return {**settings, "ipopt_options": ipopt}


def run_study(plant: MillModel, scenario: Scenario, *,
              controllers=None, progress=None,
              estimator: str = "ekf", mhe_horizon: int = 6,
              mpc_options: dict | None = None) -> dict:
    """The controllers on one scenario: {"metrics", "solve_time_s", ..., "runs"}.

    controllers: "mpc" (with ``estimator``), "pi" (the PI at the scenario's set-point
    back-off) and "pi_meeting_limits" (the PI with the smallest back-off that meets every
    limit, :meth:`ClosedLoop.pi_meeting_limits`; its search is in ``pi_search``).
    progress: True for a tqdm bar on stderr per controller run (see :class:`ClosedLoop`),
    a callable taking a message line, or None.  Default controllers: the MPC and the
    scenario's ``baselines``.  mpc_options: the MPC's options (:meth:`ClosedLoop.build_mpc`:
    ``time_limit_s``, ``accept_unconverged``, ...).  The result's ``steps`` holds each run's
    per-sample step records, its ``metrics`` their counts (:func:`step_counts`)."""
    controllers = ("mpc", *scenario.baselines) if controllers is None else controllers
    unknown = set(controllers) - {"mpc", "pi", "pi_meeting_limits"}
    if unknown:
        raise InputError(f"controllers: unknown {sorted(unknown)}; choose from 'mpc', 'pi', "
                         "'pi_meeting_limits'")
    if "mpc" in controllers:
        _check_estimator_keys(scenario, estimator)
    loop = ClosedLoop(plant, scenario, progress=progress, mpc_options=mpc_options)
    runs = {}
    mpc_desc = None
    pi_search = None
    for c in controllers:
        t0 = time.perf_counter()
        if c == "mpc":
            mpc = loop.build_mpc()
            mpc_desc = mpc.describe()
            res = loop.run("mpc", mpc, estimator=estimator, mhe_horizon=mhe_horizon)
        elif c == "pi":
            res = loop.run("pi")
        else:
            baseline = runs.get("PI")
            res, backoff, search = loop.pi_meeting_limits(
                known={scenario.pi_backoff_filling: baseline} if baseline else None)
            pi_search = {"backoff_filling": backoff,
                         "tried": [{"backoff_filling": b, "meets_limits": ok,
                                    "mean_throughput_tph": f} for b, ok, f in search]}
            if res is None:
                continue
            res.controller = "PI meeting limits"
        res.wall_s = time.perf_counter() - t0
        runs[res.controller] = res
    mpc_name = next((name for name in runs if name.startswith("MPC")), None)
    out = {
        "scenario": asdict(scenario),
        "config": plant.config.name,
        "plant_states": plant.layout.state.size,
        "metrics": {name: r.metrics for name, r in runs.items()},
        "solve_time_s": _time_stats(runs[mpc_name].solve_times_s) if mpc_name
        else {"median": None, "max": None, "n": 0},
        "estimator": estimator,
        "estimator_time_s": _time_stats(runs[mpc_name].estimator_times_s)
        if mpc_name else {"median": None, "max": None, "n": 0},
        "mpc": mpc_desc,
        "mill_limits": loop.mill_limits,
        "pi": next((r.tuning for r in runs.values() if r.controller == "PI"), None),
        "pi_meeting_limits": next((r.tuning for r in runs.values()
                                   if r.controller == "PI meeting limits"), None),
        "pi_search": pi_search,
        "failures": {name: r.failures for name, r in runs.items()},
        "steps": {name: r.steps or [] for name, r in runs.items()},
        "trends": {name: r.trends for name, r in runs.items()},
        "wall_s": {name: r.wall_s for name, r in runs.items()},
    }
    out["_runs"] = runs
    return out
