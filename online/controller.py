"""One online sample, without the network: screen the readings, estimate, control, decide
what may be written (issue 23 items 2-4).  Used by the OPC UA client (:mod:`online.client`)
and by replay (:mod:`online.replay`), so that both handle bad data the same way.

The estimator, the MPC and the per-sample move are the closed-loop study's own
(:class:`ocp.closed_loop.ClosedLoop`: ``build_mpc``, its estimator and its MPC move with the
disturbance filter, output bias and covariance back-off), started as ``ClosedLoop.run``
starts them; so on clean data at the same samples the online controller's moves are those of
``gtmms mpc`` (tests/test_online_loop.py).

Screening (item 3): a measurement is not used when its status is not Good, its value is NaN
or missing, its source timestamp is older than ``max_age_s`` (stale), or it has not changed
by more than its ``frozen_tolerance`` over ``frozen_samples`` samples (frozen), or its value
is outside what the mill can physically show (implausible, :func:`physical_bounds`: a wrong
unit or a spike).  The EKF then
updates on the measurements left (those not used get an infinite variance: their rows drop
out of the gain); with none left it only predicts, and the controller holds.  A held step
(the MPC's step not applied, or no usable data) keeps the set-points in force; after
``max_held`` held samples in a row control is handed back (``handback``, with the reason).
A move outside the scenario's bounds or rate limits is never written (refused and held; it
is not clamped).  A :class:`SolverError` of the MPC's move (its step, or the output bias,
back-off or scenario tree before it) is a held sample with status ``solver_failed``.

Units (:meth:`OnlineController.check_units`): at the controller's first sample a
measurement more than :data:`UNIT_RATIO` times off what the model predicts at its starting
state, which another unit of the tag's dimension would bring within that ratio and within
the physical bounds, is an :class:`InputError` naming the tag's unit and suggesting the
other (a power node in W read as kW, a P80 in um read as mm).

Drift (item 4): a two-sided CUSUM of each measurement's innovation in units of its noise
(:class:`Cusum`, allowance ``k = 0.5``, alarm at ``h = 10``), and, when the EKF carries the
ore's hardness (``scenario.ekf_hardness_noise > 0``), the hardness estimate leaving its
calibrated band ``[1 - band, 1 + band]`` (``--hardness-band``, default 0.08); ``drift`` is
the larger of CUSUM / h and |hardness - 1| / band, ``drift_alarm`` (advice: recalibrate) when it exceeds 1.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from gtmms_casadi.errors import InputError, SolverError
from gtmms_casadi.plausibility import packed_charge_t

MEASURED = ("power_kw", "weight_t", "p80_mm")      # the EKF's measurement order
UNIT_OF = {"power_kw": "kW", "weight_t": "t", "p80_mm": "mm"}

#: the motor's short-term limit over its rating: a mill motor's pull-out (breakdown) torque
#: is about 1.6-2.5 times its rated torque (IEC 60034-1 asks at least 1.6 of an induction
#: motor), so a sample's mean power above twice the installed power is no power reading
MOTOR_OVERLOAD = 2.0
#: the P80 an analyser can show below the finest sieve: a decade (the model's own P80 lies
#: on its size grid, a reading a decade under its finest sieve is a unit, not a product)
P80_BELOW_GRID = 10.0
#: a first sample this many times off the model's prediction (either way) is a unit
#: question: sqrt(1000), half-way in decades between two units a factor 1000 apart
UNIT_RATIO = math.sqrt(1000.0)


def physical_bounds(config, max_power_kw: float | None = None) -> dict:
    """{measurement: (low, high, where from)} of what the mill can physically show, in the
    model's units, from the config (not tuned numbers):

    * power_kw in [0, :data:`MOTOR_OVERLOAD` x installed power] (``mill.installed_power_kw``,
      or the scenario's ``max_power_kw`` if larger), kW;
    * weight_t (the solids hold-up, t) in [0, V (1 - porosity) rho_max]: the mill's volume
      (``mill.volume_m3`` = pi D^2 L / 4) filled with a packed bed of its densest solid
      (the components' ``density_t_m3``, or the balls' when ``mill.ball_filling`` > 0) at
      the bed porosity ``mill.porosity``: more cannot fit in the mill;
    * p80_mm in [finest sieve / :data:`P80_BELOW_GRID`, top sieve] of ``sizes``: the
      product cannot be coarser than the grid's top size.
    """
    m = config.mill
    power_hi = MOTOR_OVERLOAD * max(m.installed_power_kw, max_power_kw or 0.0)
    weight_hi, rho = packed_charge_t(config)
    sieves = np.asarray(config.sieves_mm, float)
    return {
        "power_kw": (0.0, power_hi, f"{MOTOR_OVERLOAD:g} x the installed power"),
        "weight_t": (0.0, weight_hi, f"the mill volume {m.volume_m3:.4g} m3 packed with "
                                     f"solids of {rho:g} t/m3 at porosity {m.porosity:g}"),
        "p80_mm": (float(sieves.min()) / P80_BELOW_GRID, float(sieves.max()),
                   "the size grid"),
    }


@dataclass
class Reading:
    """One tag as read: value in the model's unit (None: missing), Good or not, its OPC UA
    status name, and its source timestamp (s since the epoch; None: not given)."""

    value: float | None
    good: bool = True
    status: str = "Good"
    source_ts: float | None = None


@dataclass
class Sample:
    """What the client read at one plant sample."""

    k: int
    t_h: float
    measured: dict                     # name -> Reading
    inputs: dict                       # set-points in force (model units)
    enabled: bool
    wall_ts: float = field(default_factory=time.time)
    bad_inputs: list = field(default_factory=list)    # set-points in force that read Bad


class Cusum:
    """Two-sided CUSUM of standardised values z: S+ = max(0, S+ + z - k), S- likewise; the
    statistic is max(S+, S-); alarm when it exceeds h (Page 1954; k = 0.5 detects a mean
    shift of one standard deviation)."""

    def __init__(self, n: int, k: float = 0.5, h: float = 10.0):
        self.k, self.h = k, h
        self.pos = np.zeros(n)
        self.neg = np.zeros(n)

    def update(self, z, used) -> float:
        z = np.where(used, np.nan_to_num(z), 0.0)
        self.pos = np.where(used, np.maximum(0.0, self.pos + z - self.k), self.pos)
        self.neg = np.where(used, np.maximum(0.0, self.neg - z - self.k), self.neg)
        return float(max(self.pos.max(), self.neg.max()))


def _unit_message(tag, raw, value, predicted, unit, other) -> str:
    """The unit check's refusal (:meth:`OnlineController.check_units`)."""
    r = value / predicted
    times = f"{r:.3g} times" if r >= 1 else f"1/{1 / r:.3g} of"
    mu = tag.model_unit
    seen = f"{raw:.6g} {tag.unit}" + ("" if tag.unit == mu and tag.scale == 1 and
                                      not tag.offset else f" ({value:.4g} {mu})")
    return (f"{tag.key}.unit {tag.unit!r}: the first sample {seen} is {times} what the model "
            f"gives at its start ({predicted:.4g} {mu}); is the node in {unit!r}? "
            f"({raw:.6g} {unit} is {other:.4g} {mu})")


class Screen:
    """The quality screen of the measurements (module docstring)."""

    def __init__(self, quality: dict, tolerances: dict, bounds: dict | None = None):
        self.bounds = bounds or {}
        self.max_age_s = float(quality["max_age_s"])
        self.frozen_n = int(quality["frozen_samples"])
        self.tol = tolerances
        self.history = {m: [] for m in MEASURED}

    def __call__(self, s: Sample) -> tuple[np.ndarray, np.ndarray, dict]:
        """(y, used mask, flag by name: '' used, else why not)."""
        y = np.full(3, np.nan)
        used = np.zeros(3, bool)
        flags = {}
        for i, m in enumerate(MEASURED):
            r = s.measured.get(m)
            flag = self._flag(m, r, s.wall_ts)
            flags[m] = flag
            if r is not None and r.value is not None:
                y[i] = r.value
            used[i] = flag == ""
        return y, used, flags

    def _flag(self, m, r: Reading | None, now: float) -> str:
        if r is None:
            return "missing"
        if not r.good:
            return f"status {r.status}"
        if r.value is None:
            return "missing"
        if not math.isfinite(r.value):
            return "NaN"
        if r.source_ts is not None and now - r.source_ts > self.max_age_s:
            return f"stale ({now - r.source_ts:.1f} s old)"
        if m in self.bounds:      # before the frozen test: a spike is not a value held
            lo, hi, why = self.bounds[m]
            if not lo <= r.value <= hi:
                u = UNIT_OF[m]
                return (f"implausible ({r.value:.4g} {u} outside [{lo:.4g}, {hi:.4g}] {u}, "
                        f"{why})")
        hist = self.history[m]
        hist.append(r.value)
        del hist[:-self.frozen_n - 1]
        if len(hist) > self.frozen_n and max(hist) - min(hist) <= self.tol.get(m, 0.0):
            return f"frozen ({self.frozen_n} samples unchanged)"
        return ""


@dataclass
class Decision:
    """What one sample decided: the move (model units) and whether it is written, the
    estimates, the step's outcome, the status line and everything for the historian."""

    k: int
    t_h: float
    move: dict
    write: bool
    status: str
    reason: str = ""
    handback: bool = False
    estimates: dict = field(default_factory=dict)
    step: dict = field(default_factory=dict)
    flags: dict = field(default_factory=dict)
    y: list = field(default_factory=list)
    used: list = field(default_factory=list)
    drift: float = 0.0
    drift_alarm: bool = False
    timings: dict = field(default_factory=dict)


class OnlineController:
    """The estimator and the MPC of a :class:`ocp.closed_loop.ClosedLoop`, stepped by sample.

    mode: "advisory" (never writes set-points) or "closed-loop" (writes them while the
    plant's enable is set).  quality: :data:`online.tags.QUALITY_DEFAULTS`-shaped.
    hardness_band: the calibrated band of the hardness factor, 1 +- band (default 0.08:
    on the small test mill the estimate on the calibrated ore wanders within +-0.05).
    tags: the :class:`online.tags.TagFile` the readings came through (for the unit check at
    the first sample, :meth:`check_units`; None: not checked)."""

    def __init__(self, loop, *, mode: str, quality: dict, estimator: str = "ekf",
                 mhe_horizon: int = 6, tolerances: dict | None = None,
                 hardness_band: float = 0.08, tags=None):
        if mode not in ("advisory", "closed-loop"):
            raise InputError(f"--mode: 'advisory' or 'closed-loop', got {mode!r}")
        self.loop, self.sc, self.mode = loop, loop.sc, mode
        self.max_held = int(quality["max_held"])
        self.tags = tags
        self._units_checked = False
        self.bounds = physical_bounds(loop.plant.config, loop.max_power)
        self.screen = Screen(quality, tolerances or {}, self.bounds)
        self.mpc = loop.build_mpc()
        if estimator == "mhe" and {"speed", "water"} & set(self.mpc.settings.manipulated):
            raise InputError("--estimator mhe assumes the configured speed and water; with "
                             "speed or water manipulated use the EKF")
        self.kind = estimator
        # as ClosedLoop.run starts an MPC run (the run's state reset with it)
        self.est = loop.start_mpc_run(self.mpc, estimator, mhe_horizon)
        from ocp.closed_loop import _RunLog

        self.log = _RunLog()
        self._last_mpc_step = None
        real_step = self.mpc.step

        def recording_step(*a, **kw):     # keeps the MPCStep (predictions, slacks)
            self._last_mpc_step = None
            r = real_step(*a, **kw)
            self._last_mpc_step = r
            return r

        self.mpc.step = recording_step
        self.last_k = None
        self.held = 0
        self.handback_reason = ""
        self.cusum = Cusum(3)
        self.band = hardness_band
        self.sig = np.array([self.sc.sigmas[m] for m in MEASURED])

    # ------------------------------------------------------------------ estimation
    def _masked_update(self, y, used, feed, planned):
        """The EKF's update on the measurements used (the others' variance infinite, their
        value the prediction's: their rows carry no weight in the gain)."""
        est = self.est
        if used.all():
            return est.update(y, feed, planned)
        R = est.R.copy()
        y_pred = est.measure(est.x, feed, float(np.clip(planned + est.d, 0.0, 1.0)))
        yy = np.where(used, y, y_pred)
        est.R = R.copy()
        est.R[~used, ~used] = 1e30 * np.maximum(np.diag(R)[~used], 1.0)
        try:
            return est.update(yy, feed, planned)
        finally:
            est.R = R

    def _estimate(self, s: Sample, y, used) -> tuple[np.ndarray | None, str]:
        """The estimator over the samples since the last one; (innovation or None, note)."""
        est, inp = self.est, s.inputs
        feed, planned = inp["feed_rate"], inp["share"]
        if hasattr(est, "set_inputs"):
            est.set_inputs(speed=inp["speed"], water=inp["water"])
        first = self.last_k is None
        gap = 0 if first else s.k - self.last_k - 1
        self.log.estimator = None
        if self.kind == "mhe":
            if not used.all():
                return None, "MHE needs every measurement: estimate not updated"
            if first:
                est.update(y, feed, planned)
                return None, ""
            es = est.step(y, feed, planned)
            self.log.estimator = es.outcome
            return es.innovation, ""
        prepared = self._take_prepared(s)
        if not prepared:
            for _ in range(max(gap, 0)):      # missed samples: predicted at the inputs in force
                est.predict(feed, planned)
        if not used.any():
            if not first and not prepared:
                est.predict(feed, planned)
            return None, "no usable measurement: estimator predicted only"
        if first:
            self._masked_update(y, used, feed, planned)
            return None, ""
        t0 = time.perf_counter()
        if not prepared:     # predict + update: what ExtendedKalmanFilter.step does
            est.predict(feed, planned)
        innov, _ = self._masked_update(y, used, feed, planned)
        from estimation.outcome import StepOutcome

        dt = time.perf_counter() - t0
        self.log.est_t.append(dt)
        self.log.estimator = StepOutcome("converged", 1, dt, True, "EKF update" + (
            "" if used.all() else " on the measurements used"))
        return innov, ""

    def prepare(self, inputs: dict) -> float:
        """The EKF's prediction over the coming sample at the inputs that will be in force
        (``inputs``), done while waiting for it, off the cycle's critical path; undone
        (:meth:`_take_prepared`) if the next sample's inputs differ or a sample is missed.
        Returns its wall time (s)."""
        if self.kind != "ekf" or self.last_k is None:
            return 0.0
        est = self.est
        self._snapshot = (est.x.copy(), est.P.copy(), est.d, getattr(est, "hardness", None),
                          est.speed, est.water_ratio)
        t0 = time.perf_counter()
        est.set_inputs(speed=inputs["speed"], water=inputs["water"])
        est.predict(inputs["feed_rate"], inputs["share"])
        self._prepared = (self.last_k + 1, dict(inputs))
        return time.perf_counter() - t0

    def _take_prepared(self, s: Sample) -> bool:
        """Whether the prediction to this sample is done (by :meth:`prepare`, at the inputs
        now read back); if it was done at other inputs or for another sample, undone."""
        prep, self._prepared = getattr(self, "_prepared", None), None
        if prep is None:
            return False
        k, inputs = prep
        if k == s.k and all(inputs[n] == s.inputs[n] for n in inputs):
            return True
        est = self.est
        est.x, est.P, est.d, h, speed, water = self._snapshot
        if h is not None:
            est.hardness = h
        est.set_inputs(speed=s.inputs["speed"], water=s.inputs["water"])
        return False

    def _soft_sensor(self, s: Sample) -> dict:
        """The estimates at this sample: the controller model's outputs at the estimate."""
        est, cm, inp = self.est, self.mpc.model, s.inputs
        share = float(np.clip(inp["share"] + est.d, 0.0, 1.0))
        u = self.loop.inputs(inp["feed_rate"], share, cm, inp["speed"], inp["water"])
        p = est.p_now if hasattr(est, "p_now") else self.mpc.p
        o = cm.evaluate_outputs(est.x, u, p)
        return {"filling": float(o["filling"]), "holdup_t": float(np.sum(o["holdup_t"])),
                "share": share, "hardness": float(getattr(est, "hardness", 1.0)),
                "p80_mm": float(np.atleast_1d(o["p80_mm"])[-1]),
                "power_kw": float(o["power_kw"])}

    def _drift(self, innovation, used, hardness) -> tuple[float, bool]:
        if innovation is not None:
            stat = self.cusum.update(np.asarray(innovation) / self.sig, used) / self.cusum.h
        else:
            stat = max(self.cusum.pos.max(), self.cusum.neg.max()) / self.cusum.h
        if getattr(self.est, "estimates_hardness", False):
            stat = max(stat, abs(hardness - 1.0) / self.band)
        return float(stat), bool(stat > 1.0)

    # ------------------------------------------------------------------ control
    def _binding(self, r) -> str:
        """The limit the MPC's plan rides (within 0.5 % of it over the horizon), or 'none'."""
        if r is None:
            return "unknown"
        st, pr = self.mpc.settings, r.predicted
        near = []
        if max(pr["filling"]) >= st.max_filling * (1 - 5e-3):
            near.append("filling")
        if max(pr["power_kw"]) >= st.max_power_kw * (1 - 5e-3):
            near.append("power")
        if min(pr["passing"]) <= st.product_passing * (1 + 5e-3):
            near.append("p80")
        if r.feed_tph >= st.feed_max_tph - 1e-6:
            near.append("feed_max")
        return ",".join(near) or "none"

    def check_move(self, move: dict, inputs: dict) -> str:
        """'' if the move is within the scenario's bounds and rate limits from the inputs
        in force, else what it breaks (never clamped: a move that breaks one is refused)."""
        sc = self.sc
        lim = {"feed_rate": (sc.feed_min_tph, sc.feed_max_tph, sc.feed_step_tph),
               "speed": (sc.speed_min, sc.speed_max, sc.speed_step),
               "water": (sc.water_min, sc.water_max, sc.water_step),
               "share": (0.0, sc.share_max, None)}
        for name in self.sc.manipulated_variables:
            lo, hi, step = lim[name]
            v = move[name]
            if not math.isfinite(v):
                return f"{name} move {v} is not a number"
            tol = 1e-9 * max(abs(hi or 1.0), 1.0)
            if (lo is not None and v < lo - tol) or (hi is not None and v > hi + tol):
                return f"{name} move {v:.6g} outside [{lo}, {hi}]"
            if step is not None and abs(v - inputs[name]) > step + tol:
                return (f"{name} move {v - inputs[name]:+.6g} from {inputs[name]:.6g} exceeds "
                        f"the rate limit {step}")
        return ""

    def _move(self, s: Sample, y, used) -> tuple[dict, str, bool]:
        """(move, note, held) of the MPC from the set-points in force."""
        inp = s.inputs
        applied = (inp["feed_rate"], inp["share"], inp["speed"], inp["water"])
        lower = self.sc.share_at(s.t_h) if self.sc.mode == "availability" else None
        try:
            (feed, planned, speed, water), soft, note = self.loop.mpc_move(
                self.mpc, self.est, s.t_h, applied, lower, self.log,
                y if used.all() else None)
        except SolverError as exc:   # before the step (bias, back-off, tree): held, said
            from estimation.outcome import StepOutcome

            msg = getattr(exc, "message", None) or str(exc)
            self.log.record(s.t_h, StepOutcome("solver_failed", 0, 0.0, False, msg))
            return dict(zip(("feed_rate", "share", "speed", "water"), map(float, applied))), \
                f"MPC solver_failed: {msg}", True
        held = bool(self.log.steps and self.log.steps[-1]["held"])
        return ({"feed_rate": float(feed), "share": float(planned), "speed": float(speed),
                 "water": float(water)}, note, held)

    def check_units(self, s: Sample, y, flags) -> None:
        """At the first sample: InputError naming ``tags.measured.NAME.unit`` when a
        measurement is more than :data:`UNIT_RATIO` times off the model's prediction at its
        starting state and another unit of the tag's dimension brings it within that ratio
        and the physical bounds (module docstring); the other unit suggested."""
        if self.tags is None:
            return
        from .tags import UNITS

        pred = self._soft_sensor(s)
        pred = {"power_kw": pred["power_kw"], "weight_t": pred["holdup_t"],
                "p80_mm": pred["p80_mm"]}
        for i, m in enumerate(MEASURED):
            tag = self.tags.measured.get(m)
            bad = flags[m] and not flags[m].startswith("implausible")
            if tag is None or bad or not (y[i] > 0 and pred[m] > 0):
                continue
            if abs(math.log(y[i] / pred[m])) <= math.log(UNIT_RATIO):
                continue
            raw = tag.to_node(y[i])
            dim, f0 = UNITS[tag.unit]
            lo, hi, _ = self.bounds[m]
            for unit, (d2, f1) in UNITS.items():
                v = tag.offset + tag.scale * tag.factor * raw * f1 / f0
                if unit == tag.unit or d2 != dim or not (lo <= v <= hi and v > 0):
                    continue
                if abs(math.log(v / pred[m])) <= math.log(UNIT_RATIO):
                    raise InputError(_unit_message(tag, raw, y[i], pred[m], unit, v))

    def step(self, s: Sample) -> Decision:
        """One sample (module docstring).  SolverError of the estimator's prediction or of
        the MPC's move is held and said; a tag's unit that the first sample contradicts is
        an InputError (:meth:`check_units`); Ctrl-C is KeyboardInterrupt."""
        t0 = time.perf_counter()
        y, used, flags = self.screen(s)
        if not self._units_checked:      # once: a plant restarted later is no unit question
            self._units_checked = True
            self.check_units(s, y, flags)
        d = Decision(k=s.k, t_h=s.t_h, move=dict(s.inputs), write=False, status="ok",
                     flags=flags, y=[float(v) for v in y], used=[bool(u) for u in used])
        try:
            innov, note = self._estimate(s, y, used)
        except SolverError as exc:
            innov, note = None, f"estimator failed: {getattr(exc, 'message', exc)}"
            used = np.zeros(3, bool)
        self.last_k = s.k
        t1 = time.perf_counter()
        d.estimates = self._soft_sensor(s)
        d.drift, d.drift_alarm = self._drift(innov, used, d.estimates["hardness"])
        held, why = False, note
        if used[:2].any():
            d.move, mnote, held = self._move(s, y, used)
            step = self.log.steps[-1]
            d.step = {k: step[k] for k in ("status", "iterations", "solve_time_s", "applied")}
            if held:
                why = f"MPC {step['status']}: set-points held" + (
                    f" ({mnote})" if mnote.startswith("MPC solver_failed:") else "")
        else:
            held, why = True, note or "no usable measurement of power or weight"
            d.step = {"status": "not_run", "iterations": 0, "solve_time_s": 0.0,
                      "applied": False}
        if s.bad_inputs and not held:
            held, why = True, "set-point in force unreadable: " + "; ".join(s.bad_inputs)
        t2 = time.perf_counter()
        d.estimates["binding"] = self._binding(self._last_mpc_step if not held else None)
        d.estimates.update(max_filling=float(self.sc.max_filling),
                           p80_max_mm=float(self.sc.p80_max_mm),
                           max_power_kw=float(self.loop.max_power))
        if not held:
            bad = self.check_move(d.move, s.inputs)
            if bad:
                held, why = True, f"move refused: {bad}"
        self._decide(d, s, held, why)
        d.timings = {"estimate_s": t1 - t0, "mpc_s": t2 - t1}
        return d

    def _decide(self, d: Decision, s: Sample, held: bool, why: str):
        """Status, reason, write and hand-back of the sample."""
        self.held = self.held + 1 if held else 0
        if held:
            d.move = dict(s.inputs)
        d.reason = why
        if self.mode == "advisory":
            d.status = "advisory, held" if held else "advisory"
            return
        if not s.enabled:
            d.status = "standby (enable off)"
            self.held = 0 if not held else self.held
            if self.handback_reason:       # the operator sees why until it is re-enabled
                d.reason = f"handed back: {self.handback_reason}" + (
                    f"; now: {why}" if why else "")
            return
        self.handback_reason = ""
        if held and self.held >= self.max_held:
            d.status, d.handback = "handed back", True
            d.reason = self.handback_reason = f"{self.held} held samples in a row: {why}"
            self.held = 0
            return
        d.status = "held" if held else "closed loop"
        d.write = not held
