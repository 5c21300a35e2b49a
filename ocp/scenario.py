"""Closed-loop scenarios: what the plant does (disturbances), what the controller moves and
pursues, its limits, noise and seed.

Named scenarios (:data:`SCENARIOS`) or a TOML/JSON file with the same keys (see
``examples/scenarios``):

``silicate_ramp``  the silicate share of the feed ramps from 14 % to 30 % by mass between
    1 h and 3 h (unmeasured: the feeder keeps its planned 14 %); the feed rate is the only
    manipulated variable.
``soft_ore_shortage``  the feed blend is a control (the share of the hard component); the
    soft source runs short: the cap on its share falls from 86 % to 70 % between 1 h and 3 h,
    i.e. the hard share must be at least 14 % rising to 30 %.

Validation (docs/scenario.md): every key has a type, unit and range (:data:`SCHEMA`);
:func:`validate_scenario` checks them and the rules between keys, raising a
:class:`~gtmms_casadi.errors.ConfigError` (exit 2) that names ``scenario.KEY`` (or the
command-line option that set it), the allowed range and the value, before anything is
built.  :func:`resolve_scenario` is what a study of a plant calls: it takes the limits from
the plant's config (``[limits]``) where the scenario does not set them, refuses a study
without them, and checks what needs the plant (components, size grid, starting feed,
installed power).  :func:`load_scenario` reads one without a plant.
"""

from __future__ import annotations

import json
import math
import numbers
import tomllib
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np

from estimation.inputs import HARDNESS_RANGE
from gtmms_casadi.errors import ConfigError, InputError
from gtmms_casadi.steady_state import MAX_FILLING

from .controls import MV_NAMES, OBJECTIVE_ALIASES, SETPOINT_UNITS, canonical_objective
from .mpc import MPCSettings


@dataclass
class Scenario:
    """A closed-loop scenario (units in the names).  ``mode``: "disturbance" (the share is
    unmeasured and ramps; feed rate is the only control) or "availability" (the share is a
    control; its lower bound ramps as the soft source runs short).

    Every key is checked when the scenario is made (:func:`validate_scenario`: a
    :class:`~gtmms_casadi.errors.ConfigError` naming ``scenario.KEY``).  The defaults of
    ``max_filling`` and ``p80_max_mm`` belong to no plant: a file must give them, or the
    plant's ``[limits]`` (:func:`resolve_scenario`)."""

    name: str = "silicate_ramp"
    mode: str = "disturbance"
    hours: float = 6.0
    sample_min: float = 5.0
    horizon_min: float = 60.0
    component: str | None = None          # the hard component (default: the last)
    share_start: float = 0.14
    share_end: float = 0.30
    ramp_start_h: float = 1.0
    ramp_end_h: float = 3.0
    share_max: float = 0.5                # availability of the hard source (blend mode)
    feed0_tph: float | None = None        # initial steady feed (default: the config's)
    feed_min_tph: float = 100.0
    feed_max_tph: float = 650.0
    feed_step_tph: float = 25.0
    max_filling: float = 0.30
    max_power_kw: float | None = None
    p80_max_mm: float = 1.0
    pi_backoff_filling: float = 0.01      # PI weight set-point: at max_filling - backoff
    mpc_backoff_filling: float = 0.01     # MPC constraint tightening against noise (0.005 left
                                          # 0.004 of filling violation on LKAB, seed 6)
    mpc_backoff_p80_passing: float = 0.01 # (0.005 left 0.023 mm of P80 violation)
    sigmas: dict = field(default_factory=lambda: {"power_kw": 20.0, "weight_t": 1.5,
                                                   "p80_mm": 0.03})
    seed: int = 6
    controller_model: str = "full"        # "full" or "coarse:RATIO:SEGMENTS"
    controller: str = "condensed"         # MPC solver: "condensed" (SQP on the moves),
                                          # "condensed-rti" (one QP per sample), "ipopt"
    blocking: list | None = None          # MPC move blocks (samples), summing to the horizon
    disturbance_filter_min: float = 15.0  # time constant of the first-order filter on the
                                          # estimated share disturbance handed to the MPC
                                          # (0: unfiltered)
    # the controller (ocp.controls): what it moves, what it pursues
    manipulated: list | None = None       # default: feed_rate (+ share in availability mode)
    objective: str = "throughput"         # throughput, specific_energy, power, load, p80
    setpoint: float | None = None         # of a tracking objective (kW, t or mm)
    speed_min: float | None = None        # mill speed bounds (fraction of critical) ...
    speed_max: float | None = None
    speed_step: float = 0.01              # ... and largest move per sample
    water_min: float | None = None        # feed water bounds (t per t of ore) ...
    water_max: float | None = None
    water_step: float = 0.05
    move_weights: dict = field(default_factory=dict)   # by manipulated variable
    baselines: list = field(default_factory=lambda: ["pi", "pi_meeting_limits"])
    robust_share_offsets: list | None = None   # multi-stage MPC: share scenarios about
                                          # the estimate, e.g. [-0.04, 0.0, 0.04]
    ekf_disturbance_noise: float = 0.1    # EKF random-walk intensity of the share (1/sqrt(h))
    output_bias: str = "off"              # output-bias estimation: "on", "off", or "auto" (on
                                          # with a controller model other than the plant's;
                                          # measured not to help yet: docs/mpc.md)
    bias_filter_min: float = 15.0         # time constant of the output-bias filter
    # the ore's hardness (unmeasured): a factor on the 4D normaliser E_top (kWh/t) of
    # hardness_components, as the sweeps' magnetite_hardness (> 1: harder ore, more energy
    # for the same breakage); piecewise linear in time through [t_h, factor] points
    hardness_profile: list | None = None  # e.g. [[0, 1.0], [1.5, 1.0], [1.5, 1.08]]: a step
    hardness_components: list | None = None   # default: every component
    robust_hardness_offsets: list | None = None   # multi-stage MPC: relative offsets of the
                                          # hardness factor about the estimate, e.g.
                                          # [-0.06, 0.0, 0.06]
    robust_tree: str = "product"          # "product": every (share, hardness) pair;
                                          # "paired": the i-th share with the i-th hardness
    backoff_rule: str = "fixed"           # "fixed": the mpc_backoff_* keys; "covariance":
                                          # backoff_sigmas standard deviations of the
                                          # estimate's filling and passing (EKF covariance)
    backoff_sigmas: float = 2.0           # z of the covariance rule
    backoff_covariance: str = "filtered"  # the covariance rule's P: "filtered" (P_k|k) or
                                          # "predicted" (P_k+1|k, one sample ahead: where
                                          # the move chosen now first acts)
    robust_offsets_rule: str = "fixed"    # "fixed": the tree's offsets as given; "covariance":
                                          # +-backoff_sigmas standard deviations of the EKF's
                                          # one-sample-ahead share and hardness (the given
                                          # offsets' signs set which corners)
    ekf_hardness_noise: float = 0.0       # EKF random-walk intensity of the hardness factor
                                          # (1/sqrt(h)); 0: the EKF does not estimate it
    ekf_state_noise: float = 0.05         # EKF process noise of each hold-up (fraction of its
                                          # scale per sqrt(h))
    controller_calibration: str = "none"  # "weight": the controller model's hardness factor
                                          # calibrated to the plant's mill weight at the start
    ekf_hardness_p0: float = 0.03         # the EKF's initial standard deviation of the
                                          # hardness factor
    ekf_p80_bias_noise: float = 0.0       # EKF random-walk intensity of an output bias on the
                                          # measured P80 (mm per sqrt(h)); 0: none
    # a circuit with several mills: the limits of its other mills, by name, e.g.
    # { ball_mill = { max_power_kw = 5000.0 } } (max_filling, fraction of the mill volume;
    # max_power_kw, kW, default the installed power); the configuration's own mill takes
    # max_filling and max_power_kw
    mill_limits: dict = field(default_factory=dict)

    def __post_init__(self):
        validate_scenario(self)
        # the measurement sigmas not given take the defaults (documented in docs/scenario.md)
        self.sigmas = {**DEFAULT_SIGMAS, **self.sigmas}
        self._check_controller()

    @property
    def manipulated_variables(self) -> tuple:
        """The MPC's manipulated variables (ocp.controls.MV_NAMES order)."""
        mv = self.manipulated
        if mv is None:
            mv = ["feed_rate"] + (["share"] if self.mode == "availability" else [])
        if isinstance(mv, str):
            mv = [part.strip() for part in mv.split(",") if part.strip()]
        return tuple(m for m in MV_NAMES if m in mv)

    def _check_controller(self):
        """The controller's settings, checked before anything is built (errors name the
        scenario key)."""
        mv = self.manipulated
        if mv is not None:
            names = [mv] if isinstance(mv, str) else list(mv)
            names = [p.strip() for n in names for p in str(n).split(",") if p.strip()]
            unknown = [n for n in names if n not in MV_NAMES]
            if unknown or not names:
                raise ConfigError("scenario.manipulated", f"{names} - choose one or more of "
                                                          f"{list(MV_NAMES)}")
        mvs = self.manipulated_variables
        if self.mode == "availability" and "share" not in mvs:
            raise ConfigError("scenario.manipulated", "mode 'availability' moves the share "
                                                      "(add 'share')")
        if self.mode == "disturbance" and "share" in mvs:
            raise ConfigError("scenario.manipulated", "in mode 'disturbance' the share is an "
                                                      "unmeasured disturbance, not a "
                                                      "manipulated variable")
        objective = canonical_objective(self.objective)
        if objective == "throughput" and "feed_rate" not in mvs:
            raise ConfigError("scenario.manipulated", f"{list(mvs)} - objective "
                                                      f"{self.objective!r} needs feed_rate "
                                                      f"among them")
        unit = SETPOINT_UNITS.get(objective)
        if unit and self.setpoint is None:
            raise ConfigError("scenario.setpoint", f"missing value: objective "
                                                   f"{self.objective!r} tracks a set-point "
                                                   f"({unit})")
        if not unit and self.setpoint is not None:
            tracking = sorted({k for k, v in OBJECTIVE_ALIASES.items() if v in SETPOINT_UNITS})
            raise ConfigError("scenario.setpoint", f"{self.setpoint:g} - objective "
                                                   f"{self.objective!r} tracks no set-point "
                                                   f"(set objective to one of {tracking}, or "
                                                   f"remove setpoint)")
        for mv in ("speed", "water"):
            missing = [k for k in (f"{mv}_min", f"{mv}_max") if getattr(self, k) is None]
            if mv in mvs and missing:
                raise ConfigError(f"scenario.{missing[0]}", f"missing value: the manipulated "
                                                            f"variable {mv!r} needs {mv}_min "
                                                            f"and {mv}_max")
        try:       # what remains: MPCSettings' own checks (none known to be left)
            self.mpc_settings(max_power_kw=1.0, component=None)
        except InputError as exc:
            raise InputError(f"scenario: {exc}") from None

    def mpc_settings(self, *, max_power_kw: float, component: str | None,
                     **extra) -> MPCSettings:
        """The MPC's settings of this scenario (limits with their back-offs)."""
        w = self.move_weights
        return MPCSettings(
            sample_min=self.sample_min, horizon_min=self.horizon_min,
            objective=self.objective, setpoint=self.setpoint,
            manipulated=self.manipulated_variables,
            feed_min_tph=self.feed_min_tph, feed_max_tph=self.feed_max_tph,
            feed_step_tph=self.feed_step_tph, share_component=component,
            blend_control=self.mode == "availability", share_min=0.0,
            share_max=self.share_max, speed_min=self.speed_min, speed_max=self.speed_max,
            speed_step=self.speed_step, water_min=self.water_min, water_max=self.water_max,
            water_step=self.water_step,
            move_weight=w.get("feed_rate", 0.02), share_move_weight=w.get("share", 0.02),
            speed_move_weight=w.get("speed", 0.02), water_move_weight=w.get("water", 0.02),
            max_filling=self.max_filling - self.mpc_backoff_filling,
            max_power_kw=max_power_kw, product_size_mm=self.p80_max_mm,
            product_passing=0.8 + self.mpc_backoff_p80_passing, **extra)

    def share_at(self, t_h: float) -> float:
        """The true hard-component share (disturbance mode) or its lower bound (availability)."""
        if t_h <= self.ramp_start_h:
            return self.share_start
        if t_h >= self.ramp_end_h:
            return self.share_end
        a = (t_h - self.ramp_start_h) / max(self.ramp_end_h - self.ramp_start_h, 1e-12)
        return self.share_start + a * (self.share_end - self.share_start)

    def hardness_at(self, t_h: float) -> float:
        """The true hardness factor at t_h (h): piecewise linear through
        ``hardness_profile`` (a repeated time is a step: the later point holds after it),
        held before the first point and after the last; 1.0 without a profile."""
        pts = self.hardness_profile
        if not pts:
            return 1.0
        ts = [float(p[0]) for p in pts]
        hs = [float(p[1]) for p in pts]
        if t_h < ts[0]:
            return hs[0]
        # the last point at or before t_h (so a step takes effect at its time)
        i = max(j for j in range(len(ts)) if ts[j] <= t_h)
        if i == len(ts) - 1 or ts[i + 1] == ts[i]:
            return hs[i]
        a = (t_h - ts[i]) / (ts[i + 1] - ts[i])
        return hs[i] + a * (hs[i + 1] - hs[i])

    def with_(self, **changes) -> "Scenario":
        return Scenario(**{**asdict(self), **changes})


#: The MPC solvers (``Scenario.controller``): the condensed SQP on the moves
#: (:class:`ocp.condensed.CondensedMPC`, the default: the same moves as "ipopt" about 40 times
#: faster on LKAB, benchmarks/bench_mpc_condensed.py), its real-time iteration, and direct
#: collocation with IPOPT (:class:`ocp.mpc.FeedRateMPC`).
CONTROLLERS = ("condensed", "condensed-rti", "ipopt")

# ----------------------------------------------------------------------------- validation

#: The measurement noise of the closed loop (``Scenario.sigmas``): standard deviations of the
#: measured net power (kW), mill weight (t) and product P80 (mm).  A scenario's table may
#: give some of them; the others keep these values.
SIGMA_UNITS = {"power_kw": "kW", "weight_t": "t", "p80_mm": "mm"}
DEFAULT_SIGMAS = {"power_kw": 20.0, "weight_t": 1.5, "p80_mm": 0.03}
#: The baseline controllers a study may run beside the MPC.
BASELINES = ("pi", "pi_meeting_limits")
#: The study's limits, which belong to the plant: a config's ``[limits]`` section gives them
#: when the scenario does not (:func:`resolve_scenario`); the first two are required.
LIMIT_KEYS = ("max_filling", "p80_max_mm", "max_power_kw", "feed_min_tph", "feed_max_tph")
REQUIRED_LIMITS = ("max_filling", "p80_max_mm")


@dataclass(frozen=True)
class Key:
    """What one scenario key may hold: ``kind`` number, integer, string, bool, list or
    table; its unit; a range (``low``/``high``, open or closed ends); ``optional``: None
    allowed; ``choices``: the strings allowed."""

    kind: str
    unit: str = ""
    low: float | None = None
    high: float | None = None
    open_low: bool = False
    open_high: bool = False
    optional: bool = False
    choices: tuple | None = None


def _n(unit="", low=None, high=None, *, open_low=False, open_high=False, optional=False):
    return Key("number", unit, low, high, open_low, open_high, optional)


#: Every key of :class:`Scenario`: its type, unit and range (docs/scenario.md lists them).
SCHEMA = {
    "name": Key("string"),
    "mode": Key("string", choices=("disturbance", "availability")),
    "hours": _n("h", 0.0, open_low=True),
    "sample_min": _n("min", 0.0, open_low=True),
    "horizon_min": _n("min", 0.0, open_low=True),
    "component": Key("string", optional=True),
    "share_start": _n("mass fraction", 0.0, 1.0),
    "share_end": _n("mass fraction", 0.0, 1.0),
    "ramp_start_h": _n("h", 0.0),
    "ramp_end_h": _n("h", 0.0),
    "share_max": _n("mass fraction", 0.0, 1.0),
    "feed0_tph": _n("t/h", 0.0, open_low=True, optional=True),
    "feed_min_tph": _n("t/h", 0.0),
    "feed_max_tph": _n("t/h", 0.0, open_low=True),
    "feed_step_tph": _n("t/h", 0.0, open_low=True),
    # above the filling the solvers admit (steady_state.MAX_FILLING) a limit never binds
    "max_filling": _n("fraction of the mill volume", 0.0, MAX_FILLING, open_low=True),
    "max_power_kw": _n("kW", 0.0, open_low=True, optional=True),
    "p80_max_mm": _n("mm", 0.0, open_low=True),
    "pi_backoff_filling": _n("fraction of the mill volume", 0.0),
    "mpc_backoff_filling": _n("fraction of the mill volume", 0.0),
    # the P80 limit is met as "passing at p80_max_mm >= 0.8 + back-off": below 1
    "mpc_backoff_p80_passing": _n("fraction passing", 0.0, 0.2, open_high=True),
    "sigmas": Key("table"),
    "seed": Key("integer", low=0),
    "controller_model": Key("string"),
    "controller": Key("string", choices=CONTROLLERS),
    "blocking": Key("list", optional=True),
    "disturbance_filter_min": _n("min", 0.0),
    "manipulated": Key("list", optional=True),
    "objective": Key("string", choices=tuple(OBJECTIVE_ALIASES)),
    "setpoint": _n("kW, t or mm, as the objective", optional=True),
    "speed_min": _n("fraction of critical", 0.0, 1.0, open_low=True, open_high=True,
                    optional=True),
    "speed_max": _n("fraction of critical", 0.0, 1.0, open_low=True, open_high=True,
                    optional=True),
    "speed_step": _n("fraction of critical per sample", 0.0, open_low=True),
    "water_min": _n("t/t", 0.0, optional=True),
    "water_max": _n("t/t", 0.0, open_low=True, optional=True),
    "water_step": _n("t/t per sample", 0.0, open_low=True),
    "move_weights": Key("table"),
    "baselines": Key("list"),
    "robust_share_offsets": Key("list", optional=True),
    "ekf_disturbance_noise": _n("1/sqrt(h)", 0.0),
    "output_bias": Key("string", choices=("auto", "on", "off")),
    "bias_filter_min": _n("min", 0.0),
    "hardness_profile": Key("list", optional=True),
    "hardness_components": Key("list", optional=True),
    "robust_hardness_offsets": Key("list", optional=True),
    "robust_tree": Key("string", choices=("product", "paired")),
    "backoff_rule": Key("string", choices=("fixed", "covariance")),
    "backoff_sigmas": _n("standard deviations", 0.0),
    "backoff_covariance": Key("string", choices=("filtered", "predicted")),
    "robust_offsets_rule": Key("string", choices=("fixed", "covariance")),
    "ekf_hardness_noise": _n("1/sqrt(h)", 0.0),
    "ekf_state_noise": _n("fraction of the hold-up per sqrt(h)", 0.0),
    "controller_calibration": Key("string", choices=("none", "weight")),
    "ekf_hardness_p0": _n("", 0.0, open_low=True),
    "ekf_p80_bias_noise": _n("mm per sqrt(h)", 0.0),
    "mill_limits": Key("table"),
}

#: What ``mill_limits`` may give per mill: its unit and range.
MILL_LIMIT_KEYS = {
    "max_filling": _n("fraction of the mill volume", 0.0, MAX_FILLING, open_low=True),
    "max_power_kw": _n("kW", 0.0, open_low=True),
}



def _bad(name: str, message: str) -> ConfigError:
    return ConfigError(name, message)


def _describe(value) -> str:
    kind = {str: "a string", bool: "a boolean", list: "a list", tuple: "a list",
            dict: "a table"}.get(type(value))
    return f"{value!r}" + (f" ({kind})" if kind else "")


def _is_number(value) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def _range_text(k: Key) -> str:
    u = (f" ({k.unit})" if " " in k.unit else f" {k.unit}") if k.unit else ""
    if k.low is not None and k.high is not None:
        lo, hi = ("(" if k.open_low else "["), (")" if k.open_high else "]")
        return f"in {lo}{k.low:g}, {k.high:g}{hi}{u}"
    if k.low is not None:
        return f"{'>' if k.open_low else '>='} {k.low:g}{u}"
    return f"a number{u}"


def check_key(key: str, value, name: str):
    """Raise a :class:`ConfigError` at ``name`` unless ``value`` is what :data:`SCHEMA`
    allows for scenario key ``key`` (type first: "0.25" is not a number, true is not one
    either; then the range, with the unit)."""
    k = SCHEMA[key]
    if value is None:
        if k.optional:
            return
        raise _bad(name, f"missing value (give {_kind_text(k)})")
    if k.kind in ("number", "integer"):
        integer = k.kind == "integer"
        ok = _is_number(value) and (not integer or isinstance(value, numbers.Integral))
        if not ok:
            raise _bad(name, f"must be {'an integer' if integer else 'a number'}"
                             f"{f' ({k.unit})' if k.unit else ''}, got {_describe(value)}")
        v = float(value)
        if not math.isfinite(v):
            raise _bad(name, f"must be finite, got {v}")
        low_bad = k.low is not None and (v <= k.low if k.open_low else v < k.low)
        high_bad = k.high is not None and (v >= k.high if k.open_high else v > k.high)
        if low_bad or high_bad:
            raise _bad(name, f"must be {_range_text(k)}, got {value!r}")
    elif k.kind == "string":
        if not isinstance(value, str) or not value.strip():
            raise _bad(name, f"must be a non-empty string, got {_describe(value)}")
        if k.choices is not None and value not in k.choices:
            raise _bad(name, f"must be one of {list(k.choices)}, got {value!r}")
    elif k.kind == "list":
        if not isinstance(value, (list, tuple)) and not (key == "manipulated"
                                                         and isinstance(value, str)):
            raise _bad(name, f"must be a list, got {_describe(value)}")
    elif k.kind == "table" and not isinstance(value, dict):
        raise _bad(name, f"must be a table (e.g. {{ key = value }}), got {_describe(value)}")


def _kind_text(k: Key) -> str:
    return {"number": f"a number ({_range_text(k)})", "integer": "an integer",
            "string": "a string", "list": "a list", "table": "a table"}.get(k.kind, k.kind)


def validate_scenario(sc, names: dict | None = None) -> None:
    """Check every key of a scenario (a :class:`Scenario` or a dict of its keys) and the
    rules between keys; raise :class:`ConfigError` (exit 2) naming the key as
    ``scenario.KEY`` (``names``: other names of some keys, e.g. a command-line option that
    set it) with the allowed range and the value given.  Nothing is built."""
    values = sc if isinstance(sc, dict) else {f.name: getattr(sc, f.name) for f in fields(sc)}
    name = _namer(names)
    for key, value in values.items():
        if key in SCHEMA:     # a field without an entry is not checked (a test names it)
            check_key(key, value, name(key))
    _check_tables(values, name)
    _check_lists(values, name)
    _check_timing(values, name)
    _check_limits(values, name)


def _namer(names: dict | None):
    names = names or {}
    return lambda key: names.get(key, f"scenario.{key}")


def _check_tables(v: dict, name) -> None:
    """``sigmas``: known measurement names, each > 0 in its unit; ``move_weights``: known
    manipulated variables, each >= 0."""
    for k, s in v["sigmas"].items():
        if k not in SIGMA_UNITS:
            raise _bad(f"{name('sigmas')}.{k}", f"unknown measurement; the sigmas are "
                                                 f"{list(SIGMA_UNITS)}")
        key = Key("number", SIGMA_UNITS[k], 0.0, open_low=True)
        if not _is_number(s) or not math.isfinite(float(s)) or not float(s) > 0:
            raise _bad(f"{name('sigmas')}.{k}", f"must be {_range_text(key)} (the "
                                                 f"measurement's standard deviation), got "
                                                 f"{_describe(s)}")
    _check_mill_limits(v["mill_limits"], name)
    for k, w in v["move_weights"].items():
        if k not in MV_NAMES:
            raise _bad(f"{name('move_weights')}.{k}", f"unknown manipulated variable; they "
                                                       f"are {list(MV_NAMES)}")
        if not _is_number(w) or not math.isfinite(float(w)) or float(w) < 0:
            raise _bad(f"{name('move_weights')}.{k}", f"must be a number >= 0, got "
                                                       f"{_describe(w)}")


def _check_mill_limits(limits: dict, name) -> None:
    """``mill_limits``: a table of mills, each a table of :data:`MILL_LIMIT_KEYS` in their
    ranges (the mill names are checked against the plant, :func:`check_against_plant`)."""
    for mill, lim in limits.items():
        where = f"{name('mill_limits')}.{mill}"
        if not isinstance(lim, dict) or not lim:
            raise _bad(where, f"must be a table of limits of mill {mill!r} (e.g. "
                              f"{{ max_power_kw = 5000.0 }}; keys {list(MILL_LIMIT_KEYS)}), "
                              f"got {_describe(lim)}")
        for key, value in lim.items():
            k = MILL_LIMIT_KEYS.get(key)
            if k is None:
                raise _bad(f"{where}.{key}", f"unknown limit; a mill's limits are "
                                             f"{list(MILL_LIMIT_KEYS)}")
            ok = _is_number(value) and math.isfinite(float(value))
            v = float(value) if ok else math.nan
            if not ok or (v <= k.low if k.open_low else v < k.low) or (
                    k.high is not None and v > k.high):
                raise _bad(f"{where}.{key}", f"must be {_range_text(k)}, got "
                                             f"{_describe(value)}")


def _check_lists(v: dict, name) -> None:
    """``baselines``, ``manipulated`` (names), ``blocking`` (samples),
    ``robust_share_offsets`` (share) and ``controller_model``."""
    for i, b in enumerate(v["baselines"]):
        if b not in BASELINES:
            raise _bad(f"{name('baselines')}[{i}]", f"must be one of {list(BASELINES)}, got "
                                                     f"{_describe(b)}")
    mv = v["manipulated"]
    if mv is not None and not isinstance(mv, str):
        for i, m in enumerate(mv):
            if not isinstance(m, str):
                raise _bad(f"{name('manipulated')}[{i}]", f"must be a name of "
                                                           f"{list(MV_NAMES)}, got {_describe(m)}")
    for i, b in enumerate(v["blocking"] or ()):
        if not (_is_number(b) and isinstance(b, numbers.Integral)) or b < 1:
            raise _bad(f"{name('blocking')}[{i}]", f"must be an integer >= 1 (samples), got "
                                                    f"{_describe(b)}")
    for i, d in enumerate(v["robust_share_offsets"] or ()):
        if not _is_number(d) or not -1.0 <= float(d) <= 1.0:
            raise _bad(f"{name('robust_share_offsets')}[{i}]", f"must be a number in [-1, 1] "
                                                                f"(mass fraction), got "
                                                                f"{_describe(d)}")
    _check_controller_model(v["controller_model"], name("controller_model"))
    _check_hardness(v, name)


def _check_offsets_rule(v: dict, name, shares, offs) -> None:
    """``robust_offsets_rule = "covariance"`` sizes the tree from the EKF's standard
    deviations: it needs a tree, and hardness branches need the EKF's hardness state."""
    if v.get("robust_offsets_rule", "fixed") != "covariance":
        return
    if not (shares or offs):
        raise _bad(name("robust_offsets_rule"), "'covariance' sizes a scenario tree's "
                                                "offsets: give robust_share_offsets or "
                                                "robust_hardness_offsets")
    if any(float(d) != 0.0 for d in offs) and not v.get("ekf_hardness_noise", 0.0) > 0:
        raise _bad(name("robust_offsets_rule"), "'covariance' with hardness branches needs "
                                                "the EKF's hardness state "
                                                f"({name('ekf_hardness_noise')} > 0, "
                                                f"1/sqrt(h)), got "
                                                f"{v.get('ekf_hardness_noise', 0.0)!r}")


def _check_hardness(v: dict, name) -> None:
    """``hardness_profile``: [t_h, factor] points, t >= 0 h non-decreasing, factor in
    :data:`HARDNESS_RANGE`; ``hardness_components``: strings (the plant checks the names);
    ``robust_hardness_offsets``: relative offsets in [-0.5, 0.5]; a "paired" tree: as many
    hardness as share offsets."""
    lo, hi = HARDNESS_RANGE
    prev = 0.0
    for i, pt in enumerate(v.get("hardness_profile") or ()):
        key = f"{name('hardness_profile')}[{i}]"
        if (not isinstance(pt, (list, tuple)) or len(pt) != 2
                or not all(_is_number(x) and math.isfinite(float(x)) for x in pt)):
            raise _bad(key, f"must be a point [t_h, factor] of two numbers (time in h, "
                            f"factor on E_top), got {_describe(pt)}")
        t, h = float(pt[0]), float(pt[1])
        if t < prev:
            raise _bad(key, f"time {t:g} h must be >= 0 and not before the previous "
                            f"point's {prev:g} h")
        if not lo <= h <= hi:
            raise _bad(key, f"hardness factor must be in [{lo:g}, {hi:g}] (a factor on "
                            f"E_top), got {h:g}")
        prev = t
    for i, c in enumerate(v.get("hardness_components") or ()):
        if not isinstance(c, str) or not c.strip():
            raise _bad(f"{name('hardness_components')}[{i}]", f"must be a component name, "
                                                               f"got {_describe(c)}")
    offs = v.get("robust_hardness_offsets")
    for i, d in enumerate(offs or ()):
        if not _is_number(d) or not -0.5 <= float(d) <= 0.5:
            raise _bad(f"{name('robust_hardness_offsets')}[{i}]", f"must be a number in "
                                                                   f"[-0.5, 0.5] (relative "
                                                                   f"to the hardness "
                                                                   f"factor), got "
                                                                   f"{_describe(d)}")
    shares = v.get("robust_share_offsets") or ()
    _check_offsets_rule(v, name, shares, offs or ())
    if (offs or shares) and v.get("robust_tree", "product") == "paired":
        offs = offs or ()
        if len(shares) != len(offs):
            raise _bad(name("robust_tree"), f"'paired' pairs the i-th share offset with the "
                                            f"i-th hardness offset: "
                                            f"{name('robust_share_offsets')} has "
                                            f"{len(shares)}, {name('robust_hardness_offsets')} "
                                            f"{len(offs)}")


def _check_controller_model(spec: str, name: str) -> None:
    if spec == "full":
        return
    parts = spec.split(":")
    hint = "'full' or 'coarse:RATIO:SEGMENTS' (RATIO a sieve ratio in (1, 10], SEGMENTS an " \
           "integer >= 1)"
    if len(parts) != 3 or parts[0] != "coarse":
        raise _bad(name, f"must be {hint}, got {spec!r}")
    try:
        ratio, segments = float(parts[1]), int(parts[2])
    except ValueError:
        raise _bad(name, f"must be {hint}, got {spec!r}") from None
    if not (1.0 < ratio <= 10.0) or segments < 1:
        raise _bad(name, f"must be {hint}, got {spec!r}")


def _samples(hours: float, sample_min: float) -> float:
    return hours * 60.0 / sample_min


def _check_timing(v: dict, name) -> None:
    """The study, horizon and move blocks in whole samples; the ramp in order."""
    n = _samples(v["hours"], v["sample_min"])
    if round(n) < 1 or abs(n - round(n)) > 1e-6 * max(n, 1.0):
        raise _bad(name("hours"), f"{v['hours']:g} h must be a whole number (>= 1) of samples "
                                  f"of {name('sample_min')} = {v['sample_min']:g} min; it is "
                                  f"{n:.4g} samples")
    h = v["horizon_min"] / v["sample_min"]
    if round(h) < 1 or abs(h - round(h)) > 1e-9 * max(h, 1.0):
        raise _bad(name("horizon_min"), f"{v['horizon_min']:g} min must be a whole number "
                                        f"(>= 1) of samples of {name('sample_min')} = "
                                        f"{v['sample_min']:g} min; it is {h:.4g} samples")
    if v["blocking"] is not None and sum(v["blocking"]) != round(h):
        raise _bad(name("blocking"), f"{list(v['blocking'])} sums to {sum(v['blocking'])} "
                                     f"samples; the blocks must sum to the horizon, "
                                     f"{round(h)} samples ({name('horizon_min')} = "
                                     f"{v['horizon_min']:g} min)")
    if v["ramp_start_h"] > v["ramp_end_h"]:
        raise _bad(name("ramp_end_h"), f"must not be before {name('ramp_start_h')} = "
                                       f"{v['ramp_start_h']:g} h, got {v['ramp_end_h']:g} h")


def _check_limits(v: dict, name) -> None:
    """Back-offs below their limits, feed bounds in order with the start between them,
    the availability cap above the ramp, set bounds of speed and water in order."""
    for b in ("mpc_backoff_filling", "pi_backoff_filling"):
        if not v[b] < v["max_filling"]:
            raise _bad(name("max_filling"), f"{v['max_filling']:g} must be larger than "
                                            f"{name(b)} = {v[b]:g} (the controller holds the "
                                            f"filling at max_filling - back-off)")
    if not v["feed_min_tph"] < v["feed_max_tph"]:
        raise _bad(name("feed_max_tph"), f"must be above {name('feed_min_tph')} = "
                                         f"{v['feed_min_tph']:g} t/h, got "
                                         f"{v['feed_max_tph']:g} t/h")
    f0 = v["feed0_tph"]
    if f0 is not None and not v["feed_min_tph"] <= f0 <= v["feed_max_tph"]:
        raise _bad(name("feed0_tph"), f"the starting feed {f0:g} t/h is outside the feed "
                                      f"limits [{name('feed_min_tph')}, "
                                      f"{name('feed_max_tph')}] = [{v['feed_min_tph']:g}, "
                                      f"{v['feed_max_tph']:g}] t/h")
    if v["mode"] == "availability":
        top = max(v["share_start"], v["share_end"])
        if top > v["share_max"]:
            raise _bad(name("share_max"), f"{v['share_max']:g} is below the hard share's "
                                          f"lower bound the ramp reaches ({name('share_start')}"
                                          f", {name('share_end')} = {v['share_start']:g}, "
                                          f"{v['share_end']:g})")
    for mv in ("speed", "water"):
        lo, hi = v[f"{mv}_min"], v[f"{mv}_max"]
        if lo is not None and hi is not None and not lo < hi:
            raise _bad(name(f"{mv}_max"), f"must be above {name(f'{mv}_min')} = {lo:g}, got "
                                          f"{hi:g}")


#: The limits fit the LKAB model of examples/lkab_ka2.toml (4D function self-similar below
#: its fitted range, slurry pool): at 453 t/h and 14 % silicate it runs at J = 0.358 and
#: blend P80 0.45 mm; P80 reaches 0.6 mm near 465 t/h and J = 0.38 near 480 t/h; at 30 %
#: silicate J = 0.38 is reached near 383 t/h and P80 0.6 mm near 398 t/h.  So the P80 limit
#: binds first and the filling limit at the end of the ramp.
LKAB_LIMITS = dict(max_filling=0.38, p80_max_mm=0.6)

SCENARIOS = {
    "silicate_ramp": Scenario(**LKAB_LIMITS),
    "soft_ore_shortage": Scenario(name="soft_ore_shortage", mode="availability",
                                  **LKAB_LIMITS),
}


# ----------------------------------------------------------------------------- reading

def _read_file(path: Path) -> dict:
    """The keys a scenario file gives (TOML, or JSON for a ``.json`` name), checked to be
    scenario keys; every way of not being a scenario file is a :class:`ConfigError` at
    the file's name."""
    from gtmms_casadi.config_reader import read_text_file

    text = read_text_file(path, "scenario file")
    try:
        data = json.loads(text) if path.suffix.lower() == ".json" else tomllib.loads(text)
    except (ValueError, tomllib.TOMLDecodeError) as exc:
        kind = "JSON" if path.suffix.lower() == ".json" else "TOML"
        raise ConfigError(str(path), f"not valid {kind}: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(str(path), f"must hold a table of scenario keys (see "
                                     f"examples/scenarios), got a {type(data).__name__}")
    if set(data) == {"scenario"}:
        data = data["scenario"]
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: scenario", "must be a table of scenario keys")
    if not data:
        raise ConfigError(str(path), "the scenario file holds no settings (only comments "
                                     "and blank lines); see examples/scenarios and "
                                     "docs/scenario.md")
    known = sorted(f.name for f in fields(Scenario))
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ConfigError(f"scenario.{unknown[0]}", f"unknown key in scenario file {path} "
                                                    f"(the keys: {known})")
    return {"name": path.stem, **data}


def _given(name_or_path: str) -> tuple[dict, str]:
    """The keys a named scenario or a file gives, and what to call it in messages."""
    if name_or_path in SCENARIOS:
        return asdict(SCENARIOS[name_or_path]), f"scenario {name_or_path!r}"
    path = Path(name_or_path)
    if not path.is_file() and not path.suffix:
        raise InputError(f"scenario {name_or_path!r}: neither a named scenario "
                         f"{sorted(SCENARIOS)} nor a file")
    return _read_file(path), f"scenario file {path}"


#: The command-line options of ``gtmms mpc`` that override scenario keys (their names in
#: messages about the value they set).
OPTION_NAMES = {"hours": "--hours", "sample_min": "--sample-min",
                "horizon_min": "--horizon-min", "controller": "--controller",
                "controller_model": "--controller-model", "baselines": "--baselines"}


def _build(values: dict, overrides: dict) -> Scenario:
    """The Scenario of ``values`` updated by ``overrides``, validated first with the
    overridden keys named by their option (:data:`OPTION_NAMES`), e.g. "--hours"."""
    merged = {**values, **overrides}
    full = {f.name: merged.get(f.name, _default(f)) for f in fields(Scenario)}
    names = {k: f"{OPTION_NAMES.get(k, 'scenario.' + k)}" for k in overrides}
    validate_scenario(full, names)
    return Scenario(**full)


def _default(f):
    from dataclasses import MISSING

    return f.default_factory() if f.default_factory is not MISSING else f.default


def load_scenario(name_or_path: str, **overrides) -> Scenario:
    """A named scenario (:data:`SCENARIOS`) or one read from a TOML/JSON file, with
    ``overrides`` (keyword: scenario key; None: not given).

    A file must give the limits ``max_filling`` and ``p80_max_mm`` itself (this reads no
    plant; :func:`resolve_scenario` takes them from a config's ``[limits]``).  Errors:
    :class:`ConfigError` (exit 2) naming ``scenario.KEY`` (or the option that set it)."""
    values, what = _given(name_or_path)
    missing = [k for k in REQUIRED_LIMITS if k not in values and overrides.get(k) is None]
    if missing:
        raise ConfigError(what, f"gives no {', '.join(missing)}: the limits belong to the "
                                f"plant; give them in the file, or run it against a config "
                                f"with a [limits] section (gtmms mpc, resolve_scenario)")
    return _build(values, {k: v for k, v in overrides.items() if v is not None})


def resolve_scenario(name_or_path: str | None, plant_config, **overrides) -> Scenario:
    """The scenario of a study of the plant ``plant_config`` (``gtmms mpc CONFIG
    [--scenario NAME|FILE]``), its limits taken from the plant.

    ``name_or_path``: None (no ``--scenario``: the disturbance of ``silicate_ramp``), a
    named scenario (:data:`SCENARIOS`) or a TOML/JSON file; ``plant_config``: the plant's
    :class:`gtmms_casadi.config.MillConfig` (mill or circuit); ``overrides``: scenario keys
    set on the command line (None: not given; named by their option in messages,
    :data:`OPTION_NAMES`).

    The limits (:data:`LIMIT_KEYS`: filling, P80, power, feed range) come, in this order,
    from the overrides, from a scenario *file* that gives them, and from the config's
    ``[limits]`` section; a named scenario's built-in (LKAB) limits are never applied to a
    plant: without ``[limits]`` (and no file giving them) ``max_filling`` and ``p80_max_mm``
    are missing and the study is refused.  ``max_power_kw`` not given: the installed power.
    Checks against the plant (before anything is built): ``component`` one of the config's
    components, ``p80_max_mm`` inside the size grid, the starting feed (``feed0_tph`` or the
    config's feed rate) inside [``feed_min_tph``, ``feed_max_tph``], ``max_power_kw`` at most
    the installed power, speed bounds inside the power model's domain, a coarse controller
    model only on a ``top_mm`` size series.  Every refusal is a :class:`ConfigError` (exit 2)
    naming the key (``scenario.KEY``, ``limits.KEY`` or the option) and the values.
    """
    if name_or_path is None:
        values = asdict(SCENARIOS["silicate_ramp"])
    else:
        values, _ = _given(name_or_path)
    if name_or_path is None or name_or_path in SCENARIOS:
        values = {k: v for k, v in values.items() if k not in LIMIT_KEYS}
    overrides = {k: v for k, v in overrides.items() if v is not None}
    limits = dict(getattr(plant_config, "limits", None) or {})
    names = {}
    for k in LIMIT_KEYS:
        if k not in values and k in limits:
            values[k] = limits[k]
            names[k] = f"limits.{k}"       # of the config's [limits]
    missing = [k for k in REQUIRED_LIMITS if k not in values and k not in overrides]
    if missing:
        raise _missing_limits(plant_config, limits, missing, name_or_path)
    sc = _build(values, overrides)
    names.update({k: OPTION_NAMES.get(k, f"scenario.{k}") for k in overrides})
    check_against_plant(sc, plant_config, names)
    return sc


def _missing_limits(config, limits: dict, missing: list, name_or_path) -> ConfigError:
    keys = ", ".join(missing)
    if not limits:
        head = f"{config.source} has no [limits] section"
    else:
        head = f"{config.source}: [limits] gives no {keys}"
    how = "give a scenario file that sets them (--scenario FILE)" if name_or_path is None \
        or name_or_path in SCENARIOS else f"give them in {name_or_path}"
    return ConfigError("limits", f"{head}: {how} or add [limits] {keys} to the config (the "
                                 f"study's filling limit, fraction of the mill volume, and "
                                 f"product P80 limit, mm; docs/config.md)")


def check_against_plant(sc: Scenario, config, names: dict | None = None) -> None:
    """The checks of a scenario that need the plant (:func:`resolve_scenario`); raise a
    :class:`ConfigError` naming the key (``names``: where a key's value came from)."""
    name = _namer(names)
    comps = list(config.component_names)
    if sc.component is not None and sc.component not in comps:
        raise _bad(name("component"), f"{sc.component!r} is not a component of "
                                      f"{config.source}; they are {comps}")
    if len(comps) < 2:
        raise _bad(config.source, f"one component ({comps[0]}): a closed-loop scenario "
                                  f"varies the share of the hard component in the feed, "
                                  f"so the config needs two or more")
    sieves = np.asarray(config.sieves_mm, dtype=float)
    lo, hi = float(sieves[-1]), float(sieves[0])
    if not lo <= sc.p80_max_mm <= hi:
        raise _bad(name("p80_max_mm"), f"{sc.p80_max_mm:g} mm is outside the size grid of "
                                       f"{config.source}, [{lo:.4g}, {hi:.4g}] mm (the finest "
                                       f"sieve to the top size)")
    feed0 = config.feed["rate_tph"] if sc.feed0_tph is None else sc.feed0_tph
    where = name("feed0_tph") if sc.feed0_tph is not None else "feed.rate_tph"
    if not sc.feed_min_tph <= feed0 <= sc.feed_max_tph:
        raise _bad(where, f"the study starts at {feed0:g} t/h, outside the feed limits "
                          f"[{name('feed_min_tph')}, {name('feed_max_tph')}] = "
                          f"[{sc.feed_min_tph:g}, {sc.feed_max_tph:g}] t/h: widen them or "
                          f"start inside (scenario.feed0_tph)")
    installed = config.mill.installed_power_kw
    if sc.max_power_kw is not None and sc.max_power_kw > installed:
        raise _bad(name("max_power_kw"), f"{sc.max_power_kw:g} kW is above the installed "
                                         f"power, mill.installed_power_kw = {installed:g} kW")
    for i, c in enumerate(sc.hardness_components or ()):
        if c not in comps:
            raise _bad(f"{name('hardness_components')}[{i}]", f"{c!r} is not a component of "
                                                               f"{config.source}; they are "
                                                               f"{comps}")
    _check_plant_controls(sc, config, name)
    check_mill_limits_against_plant(sc.mill_limits, config, name)


#: The flowsheet unit kinds that are mills (their power and filling are limits of a study).
MILL_KINDS = ("gtmms_mill", "ball_mill_perfect_mixing")


def circuit_mills(config) -> list[str]:
    """The mills of a circuit config, its own first (the model's ``mill_names`` order), or
    [] for a mill alone / a circuit with one mill."""
    fs = getattr(config, "flowsheet", None)
    if fs is None:
        return []
    mills = [n for n, u in fs.units.items() if u.kind in MILL_KINDS]
    own = [n for n in mills if fs.units[n].kind == "gtmms_mill" and not fs.units[n].parameters]
    others = [n for n in mills if n not in own[:1]]
    return (own[:1] + others) if len(mills) > 1 else []


def check_mill_limits_against_plant(limits: dict, config, name) -> None:
    """``mill_limits`` names the circuit's other mills (not the configuration's own, whose
    limits are ``max_filling`` and ``max_power_kw``), each power limit at most that mill's
    installed power where the config gives it."""
    if not limits:
        return
    mills = circuit_mills(config)
    if not mills:
        raise _bad(name("mill_limits"), f"{config.source} is not a circuit with several "
                                        f"mills; its limits are {name('max_filling')} and "
                                        f"{name('max_power_kw')}")
    for mill, lim in limits.items():
        where = f"{name('mill_limits')}.{mill}"
        if mill == mills[0]:
            raise _bad(where, f"{mill!r} is the configuration's own mill: its limits are "
                              f"{name('max_filling')} and {name('max_power_kw')}")
        if mill not in mills:
            raise _bad(where, f"{mill!r} is not a mill of {config.source}; its other mills "
                              f"are {mills[1:]}")
        installed = config.flowsheet.units[mill].parameters.get("installed_power_kw")
        p = lim.get("max_power_kw")
        if p is not None and installed is not None and p > installed:
            raise _bad(f"{where}.max_power_kw", f"{p:g} kW is above the installed power of "
                                                f"mill {mill!r}, {installed:g} kW")


def _check_plant_controls(sc: Scenario, config, name) -> None:
    from gtmms_casadi.config import check_speed_fraction

    for k in ("speed_min", "speed_max"):
        v = getattr(sc, k)
        if v is not None:
            check_speed_fraction(v, config.power.model, key=name(k))
    if sc.controller_model != "full" and "sieves_mm" in config.raw.get("sizes", {}):
        raise _bad(name("controller_model"), f"{sc.controller_model!r} coarsens the sieve "
                                             f"series, but {config.source} gives sizes."
                                             f"sieves_mm (a coarse model needs top_mm)")
