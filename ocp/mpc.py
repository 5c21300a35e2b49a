"""Feed-rate (and feed-blend) nonlinear model-predictive control of the mill.

The controller solves, every sample, one nonlinear program over the model's own dynamics
(:attr:`gtmms_casadi.mill.MillModel.dae`, the semi-explicit DAE with the lifted aggregates),
transcribed by **direct collocation with implicit (backward) Euler steps**: the states x_j and
the lifted aggregates z_j of every step are NLP variables, and each step is the residual

    (x_j - x_{j-1}) / h - xdot(x_j, z_j, u_k) = 0,      z_j - aggregates(x_j, u_k) = 0,

with h = sample / substeps.  An implicit step is L-stable, so it takes the grate's fast
discharge modes (eigenvalues down to about -1000 /h on the LKAB model) in 5-minute steps where
explicit RK4 would need sub-minute steps (the lifted DAE keeps the Jacobian
sparse).  Controls are piecewise constant over samples (one move per sample).

    minimise   objective(F, J, P) + w_move sum (dF/dF_ref)^2 + sum_s (rho1 s + rho2 s^2)
    subject to the step residuals above, x, z >= 0,
               F_lo <= F_k <= F_hi,  |F_k - F_{k-1}| <= dF_max              (feed rate)
               s_lo <= share_k <= s_hi,  |share_k - share_{k-1}| <= ds_max  (blend, optional)
               J_k - e_J,k <= J_max                                         (filling / load)
               P_k - e_P,k <= P_max                                         (installed power)
               passing_at(product, T) + e_T,k >= level                      (product size)
               F_N - product_N - e_N <= 0           (terminal: the load is not still rising)
               e >= 0 (slacks, reported)

Objectives (``MPCSettings.objective``): ``"economic"`` maximises throughput (sum of F dt,
normalised by the feed bound), ``"holdup"`` or ``"power"`` track a set-point (squared error,
normalised).  "P80 <= T" is written as "passing at T >= 80 %", a fixed linear combination of
two passing values and hence smooth in the state (as in :mod:`ocp.optimise`).

Soft constraints: every output constraint carries a non-negative slack with an exact L1
penalty (rho1, larger than any multiplier the hard problem would have, so the slacks stay
zero whenever the hard problem is feasible) plus a small quadratic term.  The slacks of the
first predicted sample and their horizon maxima are reported in :class:`MPCStep`; a step
whose solver does not converge raises :class:`~gtmms_casadi.errors.SolverError` unless the
caller asks for the status instead (``raise_on_failure=False``), never silently.  Ctrl-C
during a solve is a KeyboardInterrupt, not a failed step (IPOPT reports it only as the status
``NonIpopt_Exception_Thrown``; see :mod:`gtmms_casadi.interrupt`).

The controller's model is the plant's (``MillModel`` of the same config) or a coarser
discretisation of the same structure built by the same code (:func:`coarse_config`: fewer
size classes or segments), never a separately written model.

Disturbance.  The share of one ore component in the feed (the silicate share of LKAB) enters
as ``share = planned_share + d`` with d the estimator's unmeasured-disturbance state
(:mod:`estimation.kalman`); with the blend as a control, the planned share is the decision.
Offset-free behaviour comes from the estimator: the disturbance state absorbs the steady
difference between model and plant; with a coarse controller model an output bias on the
constrained outputs (measured minus predicted, filtered) is added as an NLP parameter.

Built once, re-solved every sample with the previous solution shifted by one sample as the
primal and dual start (``x0``, ``lam_x0``, ``lam_g0`` and IPOPT ``warm_start_init_point``).

References: Biegler, L.T. (2010), Nonlinear Programming: Concepts, Algorithms, and
Applications to Chemical Processes, SIAM, ch. 10 (direct transcription, collocation);
Rawlings, J.B., Mayne, D.Q. and Diehl, M. (2017), Model Predictive Control: Theory,
Computation, and Design, 2nd ed., Nob Hill, sections 1.5 (offset-free MPC with disturbance
models) and 2.4 (soft constraints); Kerrigan, E.C. and Maciejowski, J.M. (2000), Soft
constraints and exact penalty functions in model predictive control, UKACC Control.
Waechter, A. and Biegler, L.T. (2006), Math. Programming 106, 25-57 (IPOPT).
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from estimation.inputs import model_inputs, share_blend  # noqa: F401  (re-exported)
from estimation.outcome import StepOutcome, from_ipopt
from gtmms_casadi import validation as check
from gtmms_casadi.config import MillConfig, parse_config
from gtmms_casadi.errors import InputError, SolverError
from gtmms_casadi.interrupt import interruptible
from gtmms_casadi.mill import MillModel
from gtmms_casadi.steady_state import SteadyStateSolver

from .controls import MV_NAMES, OBJECTIVE_ALIASES, SETPOINT_UNITS, canonical_objective

#: IPOPT options measured best on the LKAB MPC problem (benchmarks/bench_mpc.py prints them).
DEFAULT_MPC_IPOPT_OPTIONS = {
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",
    "ipopt.tol": 1e-6,
    "ipopt.acceptable_tol": 1e-4,
    "ipopt.acceptable_iter": 5,
    "ipopt.constr_viol_tol": 1e-7,
    "ipopt.max_iter": 200,
    "ipopt.linear_solver": "mumps",
    "ipopt.mumps_pivot_order": 0,          # AMD: measured fastest (bench_mpc.py)
    "ipopt.hessian_approximation": "exact",
    "ipopt.mu_strategy": "adaptive",
    "print_time": False,
    "show_eval_warnings": False,
}

#: Extra IPOPT options of a warm-started solve (the point and multipliers are near optimal).
WARM_START_OPTIONS = {
    "ipopt.warm_start_init_point": "yes",
    "ipopt.warm_start_bound_push": 1e-6,
    "ipopt.warm_start_bound_frac": 1e-6,
    "ipopt.warm_start_slack_bound_push": 1e-6,
    "ipopt.warm_start_slack_bound_frac": 1e-6,
    "ipopt.warm_start_mult_bound_push": 1e-6,
    "ipopt.mu_init": 1e-4,
}

#: Objective names (:data:`ocp.controls.OBJECTIVE_ALIASES`: "economic" is "throughput",
#: "holdup" is "load").
OBJECTIVES = tuple(OBJECTIVE_ALIASES)
#: Output constraints, in the order of their slacks.
CONSTRAINTS = ("filling", "power", "product", "terminal")


def _ipopt(solver, **args):
    """One IPOPT call: (solution, stats).  A Ctrl-C during it raises KeyboardInterrupt
    (IPOPT itself only returns the status ``NonIpopt_Exception_Thrown``, see
    :mod:`gtmms_casadi.interrupt`), so an interrupt is never taken for a failed solve."""
    with interruptible(f"the IPOPT solve {solver.name()!r}"):
        sol = solver(**args)
    return sol, solver.stats()


def coarse_config(config: MillConfig, *, ratio: float | None = None,
                  segments: int | None = None) -> MillConfig:
    """The same configuration on a coarser grid: sieve ``ratio`` and/or ``segments``.

    Builds the controller's model with the same code as the plant's (issue 6: never a
    separately written model).  Only for configs with a ``top_mm`` sieve series.
    """
    raw = copy.deepcopy(config.raw)
    if ratio is not None:
        check.in_range(ratio, "coarse model sieve ratio", 1.0, 10.0, open_low=True)
        if "sieves_mm" in raw.get("sizes", {}):
            raise InputError("coarse model: sizes.ratio needs a top_mm series, the config "
                             "gives sieves_mm")
        raw["sizes"]["ratio"] = float(ratio)
    if segments is not None:
        if int(segments) != segments or segments < 1:
            raise InputError(f"coarse model segments must be an integer >= 1, got {segments}")
        raw.setdefault("model", {})["segments"] = int(segments)
        if raw.get("initial", {}).get("state", "empty") == "holdup":
            raw["initial"] = {"state": "empty"}
    return parse_config(raw, config.source)


@dataclass
class MPCSettings:
    """What the controller does and within which limits (units in the names).

    sample_min, horizon_min: sample time and prediction horizon (min); the horizon is a
        whole number of samples.
    substeps: implicit-Euler steps per sample.
    manipulated: the manipulated variables (:data:`ocp.controls.MANIPULATED`: "feed_rate",
        "share", "speed", "water"); default "feed_rate", with "share" if ``blend_control``.
        The others stay at the config's values (water at the config's ratio to the feed).
    objective: "throughput" (or "economic": maximise the feed), "specific_energy" (minimise
        kWh/t), or track ``setpoint``: "power" (kW), "load" (or "holdup", t), "p80" (mm).
    feed_min_tph, feed_max_tph, feed_step_tph: feed-rate bounds and largest move per sample.
    blend_control: the share of ``share_component`` is a manipulated variable (feed-blend
        control) within [share_min, share_max] (availability, may change each sample) and
        moves of at most ``share_step`` per sample (the same as "share" in ``manipulated``).
    speed_min, speed_max, speed_step, speed_move_weight: mill speed bounds (fraction of
        critical, within the power model's domain), largest move and move weight, when
        "speed" is manipulated.
    water_min, water_max, water_step, water_move_weight: the same for "water" (t of feed
        water per t of ore).
    max_filling: load limit (fraction of mill volume, voids included).
    max_power_kw: power limit (default: the config's installed power).
    product_size_mm, product_passing: product spec "passing at size >= level" (P80 <= size
        for level 0.8); ``product_size_mm=None`` drops it.
    mill_limits: a circuit with several mills: the limits of its other mills the condensed
        controllers hold, {mill: {"max_filling": fraction of that mill's volume or None,
        "max_power_kw": kW or None}} (rows per sample in slack units of 1 % filling and
        100 kW, :data:`ocp.condensed.MILL_ROWS`; the mill names are checked against the model
        by the predictor); the IPOPT controller refuses them.
    move_weight: weight of squared feed moves (normalised by feed_step_tph).
    slack_l1, slack_l2: penalties of the slacks (in units of 1 % filling, 100 kW, 1 %
        passing, 1 t/h).
    """

    sample_min: float = 5.0
    horizon_min: float = 60.0
    substeps: int = 1
    objective: str = "economic"
    setpoint: float | None = None
    feed_min_tph: float = 0.0
    feed_max_tph: float = 700.0
    feed_step_tph: float = 30.0
    share_component: str | None = None
    blend_control: bool = False
    manipulated: tuple | None = None
    speed_min: float | None = None
    speed_max: float | None = None
    speed_step: float = 0.01
    speed_move_weight: float = 0.02
    water_min: float | None = None
    water_max: float | None = None
    water_step: float = 0.05
    water_move_weight: float = 0.02
    share_min: float = 0.0
    share_max: float = 1.0
    share_step: float = 0.05
    max_filling: float = 0.30
    max_power_kw: float | None = None
    product_size_mm: float | None = 1.0
    product_passing: float = 0.8
    product_component: str | None = None
    terminal: bool = True
    move_weight: float = 0.02
    share_move_weight: float = 0.02
    slack_l1: float = 100.0
    slack_l2: float = 10.0
    ipopt_options: dict = field(default_factory=dict)
    mill_limits: dict = field(default_factory=dict)

    def __post_init__(self):
        check.positive(self.sample_min, "sample_min (min)")
        check.positive(self.horizon_min, "horizon_min (min)")
        n = self.horizon_min / self.sample_min
        if abs(n - round(n)) > 1e-9 or round(n) < 1:
            raise InputError(f"horizon_min ({self.horizon_min}) must be a whole number (>= 1) "
                             f"of samples of sample_min ({self.sample_min}) min")
        if int(self.substeps) != self.substeps or self.substeps < 1:
            raise InputError(f"substeps must be an integer >= 1, got {self.substeps}")
        if self.objective not in OBJECTIVES:
            raise InputError(f"objective must be one of {OBJECTIVES}, got {self.objective!r}")
        unit = SETPOINT_UNITS.get(self.objective_kind)
        if unit and self.setpoint is None:
            raise InputError(f"objective {self.objective!r} needs a setpoint ({unit})")
        if unit:
            if self.objective_kind == "p80":
                check.positive(self.setpoint, "setpoint (P80, mm)")
            else:
                check.non_negative(self.setpoint, f"setpoint ({unit})")
        self._check_manipulated()
        check.non_negative(self.feed_min_tph, "feed_min_tph", "t/h")
        check.positive(self.feed_max_tph, "feed_max_tph", "t/h")
        if self.feed_min_tph >= self.feed_max_tph:
            raise InputError(f"feed_min_tph ({self.feed_min_tph}) must be below feed_max_tph "
                             f"({self.feed_max_tph})")
        check.positive(self.feed_step_tph, "feed_step_tph", "t/h")
        check.fraction(self.share_min, "share_min")
        check.fraction(self.share_max, "share_max")
        if self.share_min > self.share_max:
            raise InputError(f"share_min ({self.share_min}) must not exceed share_max "
                             f"({self.share_max})")
        check.positive(self.share_step, "share_step")
        check.in_range(self.max_filling, "max_filling", 0.0, 1.0, open_low=True)
        if self.max_power_kw is not None:
            check.positive(self.max_power_kw, "max_power_kw", "kW")
        if self.product_size_mm is not None:
            check.positive(self.product_size_mm, "product_size_mm", "mm")
            check.in_range(self.product_passing, "product_passing", 0.0, 1.0, open_low=True,
                           open_high=True)
        for name in ("move_weight", "share_move_weight", "slack_l1", "slack_l2"):
            check.non_negative(getattr(self, name), name)
        self._check_mill_limits()

    def _check_mill_limits(self):
        """mill_limits: {mill: {"max_filling": (0, 1] or None, "max_power_kw": > 0 or None}}."""
        if not isinstance(self.mill_limits, dict):
            raise InputError(f"mill_limits: must be a table of mills, got {self.mill_limits!r}")
        for name, lim in self.mill_limits.items():
            if not isinstance(lim, dict) or set(lim) - {"max_filling", "max_power_kw"}:
                raise InputError(f"mill_limits.{name}: a table of 'max_filling' and "
                                 f"'max_power_kw', got {lim!r}")
            if lim.get("max_filling") is not None:
                check.in_range(lim["max_filling"], f"mill_limits.{name}.max_filling", 0.0, 1.0,
                               open_low=True)
            if lim.get("max_power_kw") is not None:
                check.positive(lim["max_power_kw"], f"mill_limits.{name}.max_power_kw", "kW")

    def _check_manipulated(self):
        mv = (("feed_rate",) + (("share",) if self.blend_control else ())
              if self.manipulated is None else self.manipulated)
        if isinstance(mv, str):
            mv = tuple(part.strip() for part in mv.split(",") if part.strip())
        mv = tuple(mv)
        unknown = [m for m in mv if m not in MV_NAMES]
        if unknown or not mv or len(set(mv)) != len(mv):
            raise InputError(f"manipulated: {list(mv)} - give one or more distinct names of "
                             f"{list(MV_NAMES)}")
        self.manipulated = tuple(m for m in MV_NAMES if m in mv)
        self.blend_control = "share" in self.manipulated
        if self.objective_kind == "throughput" and "feed_rate" not in self.manipulated:
            raise InputError("objective 'throughput' needs feed_rate among the manipulated "
                             "variables")
        for name, step_key in (("speed", "speed_step"), ("water", "water_step")):
            lo, hi = getattr(self, f"{name}_min"), getattr(self, f"{name}_max")
            if name not in self.manipulated:
                continue
            if lo is None or hi is None:
                raise InputError(f"manipulated variable {name!r} needs {name}_min and "
                                 f"{name}_max")
            if name == "speed":   # the power model's domain is checked with the model
                check.in_range(lo, "speed_min", 0.0, 1.0, open_low=True, open_high=True)
                check.in_range(hi, "speed_max", 0.0, 1.0, open_low=True, open_high=True)
            else:
                check.non_negative(lo, "water_min", "t/t")
                check.positive(hi, "water_max", "t/t")
            if lo >= hi:
                raise InputError(f"{name}_min ({lo}) must be below {name}_max ({hi})")
            check.positive(getattr(self, step_key), step_key)
            check.non_negative(getattr(self, f"{name}_move_weight"), f"{name}_move_weight")

    @property
    def objective_kind(self) -> str:
        """The canonical objective: throughput, specific_energy, power, load or p80."""
        return canonical_objective(self.objective)

    @property
    def intervals(self) -> int:
        return int(round(self.horizon_min / self.sample_min))

    @property
    def sample_h(self) -> float:
        return self.sample_min / 60.0


@dataclass
class MPCStep:
    """One controller solve: the move to apply and what the solver said.

    feed_tph, share: the first move (share = the controlled share, or the planned one).
    status, success, iterations, solve_s: IPOPT's return status, iterations, wall time (s).
    slack: the slack of each output constraint at the first predicted sample (units of the
        constraint: filling fraction, kW, passing fraction, t/h); slack_max over the horizon.
    soft_violation: True if any slack is above 1e-6 of its unit (the hard problem was
        infeasible from this state; the controller minimised the violation).
    predicted: predicted trends over the horizon (t_h, feed_tph, share, filling, power_kw,
        passing, holdup_t).
    moves: the first move of each input (feed_rate, share, speed, water), when known.
    """

    feed_tph: float
    share: float
    status: str
    success: bool
    iterations: int
    solve_s: float
    objective: float
    slack: dict
    slack_max: dict
    soft_violation: bool
    predicted: dict
    moves: dict | None = None       # the first move of every input (condensed controller)
    #: what became of the step (estimation.outcome): status, iterations, time, applied
    outcome: StepOutcome | None = None


class _Constraints:
    """Constraint rows and their bounds, collected in the order they are added."""

    def __init__(self):
        self.rows, self.lo, self.hi = [], [], []

    def add(self, expr, a, b):
        """Append the rows ``a <= expr <= b`` (scalar bounds are broadcast)."""
        self.rows.append(expr)
        self.lo.append(np.broadcast_to(np.asarray(a, float), (expr.shape[0],)))
        self.hi.append(np.broadcast_to(np.asarray(b, float), (expr.shape[0],)))


@dataclass
class _SampleBlock:
    """One sample block's sizes, constraint bounds and SX Functions (see ``_sample_block``)."""

    nwk: int                # variables per block
    ngk: int                # constraints per block
    lbg: np.ndarray
    ubg: np.ndarray
    block: ca.Function      # (w_k, xprev, vprev, glob) -> (g_k, f_k)
    jac: ca.Function        # -> dg/dw, dg/dxprev, dg/dvprev, df/dw, df/dvprev
    hess: ca.Function       # (..., sigma, lam) -> Hessian of the Lagrangian in (w_k, vprev)
    pred: ca.Function       # (w_k, vprev, glob) -> predicted move and outputs


@dataclass
class _Horizon:
    """The assembled MX NLP: variables, parameters, objective, constraints, derivatives."""

    w: ca.MX
    p: ca.MX
    f: ca.MX
    g: ca.MX
    grad_f: ca.MX
    jac_g: ca.MX
    hess: ca.MX             # Hessian of sigma f + lam_g' g (sigma, lam_g: symbols below)
    sig: ca.MX
    lam_g: ca.MX
    pred_parts: list
    n_w: int
    n_g: int


def _block_functions(wk, xprev, vprev, glob, gk, f, pred):
    """The block's SX Functions: (g_k, f_k), their first derivatives, the Lagrangian's
    Hessian in (w_k, vprev) and the predictions."""
    block = ca.Function("mpc_block", [wk, xprev, vprev, glob], [gk, f])
    ext = ca.vertcat(wk, vprev)
    jac_block = ca.Function("mpc_block_jac", [wk, xprev, vprev, glob],
                            [ca.jacobian(gk, wk), ca.jacobian(gk, xprev),
                             ca.jacobian(gk, vprev), ca.gradient(f, wk),
                             ca.gradient(f, vprev)])
    sigma = ca.SX.sym("sigma")
    lam = ca.SX.sym("lam", gk.shape[0])
    lag = sigma * f + ca.dot(lam, gk)
    hess_block = ca.Function("mpc_block_hess", [wk, xprev, vprev, glob, sigma, lam],
                             [ca.hessian(lag, ext)[0]])
    pred_block = ca.Function("mpc_block_pred", [wk, vprev, glob], [pred])
    return block, jac_block, hess_block, pred_block


def _own_map(k: int, nwk: int, n_w: int) -> ca.DM:
    """Selection of block k's own entries among the n_w entries of w."""
    T = ca.DM(nwk, n_w)
    for r in range(nwk):
        T[r, k * nwk + r] = 1.0
    return T


def _xprev_map(k: int, nwk: int, n_w: int, last_x: slice) -> ca.DM:
    """Selection of the previous block's last (scaled) state in w (zero for k = 0)."""
    T = ca.DM(last_x.stop - last_x.start, n_w)
    if k > 0:
        cols = (k - 1) * nwk + np.arange(nwk)[last_x]
        for r, c in enumerate(cols):
            T[r, int(c)] = 1.0
    return T


def _vprev_map(k: int, nwk: int, n_w: int, feed_ref: float, blend: bool) -> ca.DM:
    """The previous block's move (t/h, share) as a linear map of w (zero for k = 0)."""
    T = ca.DM(2, n_w)
    if k > 0:
        T[0, (k - 1) * nwk] = feed_ref
        if blend:
            T[1, (k - 1) * nwk + 1] = 1.0
    return T


class FeedRateMPC:
    """Nonlinear MPC on feed rate (and optionally feed blend), built once, solved per sample.

    Parameters
    ----------
    model: the controller's :class:`MillModel` (the plant's, or :func:`coarse_config`'s).
    settings: :class:`MPCSettings`.
    p: model parameter values (default: the config's).
    reference: a steady state of ``model`` (for variable scaling and the first guess);
        default: solved at the config's feed.
    """

    def __init__(self, model: MillModel, settings: MPCSettings | None = None, p=None,
                 reference=None):
        self.model = model
        self.settings = s = settings or MPCSettings()
        if set(s.manipulated) - {"feed_rate", "share"} or s.objective_kind not in (
                "throughput", "load", "power") or "feed_rate" not in s.manipulated:
            raise InputError(f"the collocation controller (controller 'ipopt') moves feed_rate "
                             f"(and share) for the objectives throughput, load and power; "
                             f"manipulated {list(s.manipulated)} with objective "
                             f"{s.objective!r} needs the condensed controller")
        if s.mill_limits:
            raise InputError(f"mill_limits {sorted(s.mill_limits)}: the collocation controller "
                             f"(controller 'ipopt') holds the configuration's own mill only; "
                             f"the other mills' limits need controller 'condensed'")
        L = model.layout
        self.component = s.share_component or model.components[-1]
        model.layout.component_index(self.component)
        self.p = model.parameter_values() if p is None else np.asarray(p, dtype=float)
        cfg = model.config
        self.water_ratio = (cfg.feed["water_tph"] / cfg.feed["rate_tph"]
                            if cfg.feed["rate_tph"] > 0 else 0.0)
        self.speed = cfg.mill.speed_fraction
        self.max_power_kw = (cfg.mill.installed_power_kw if s.max_power_kw is None
                             else s.max_power_kw)   # a limit given is the limit
        if s.product_size_mm is not None:
            model.passing_at(np.zeros(model.sizes.n), s.product_size_mm)  # range check
        if reference is None:
            with interruptible("the MPC's reference steady state"):
                reference = SteadyStateSolver(model).solve()
        self.reference = reference
        nx, nz = L.state.size, L.lifted.size
        self.nx, self.nz = nx, nz
        self.x_scale = np.maximum(np.abs(reference.x), 1e-4 * max(np.max(reference.x), 1.0))
        self.z_scale = np.maximum(np.abs(reference.z), 1e-4 * max(np.max(np.abs(reference.z)), 1.0))
        t0 = time.perf_counter()
        self._build()
        self.build_s = time.perf_counter() - t0
        self._warm = None

    # ------------------------------------------------------------------ building
    def _output_function(self):
        """y(x, u) -> [filling, power, product passing at spec, product rate, hold-up] (SX)."""
        m = self.model
        x = ca.SX.sym("x", self.nx)
        u = ca.SX.sym("u", m.layout.inputs.size)
        out = m.outputs(x=x, u=u, p=self.p)
        filling = out["filling"]
        power = out["power_kw"]
        product = ca.sum1(ca.sum2(out["product_tph"]))
        holdup = ca.sum1(ca.sum2(out["holdup_t"]))
        s = self.settings
        if s.product_size_mm is not None:
            row = (len(m.components) if s.product_component is None
                   else m.layout.component_index(s.product_component))
            passing = m.passing_at(out["passing"][row, :].T, s.product_size_mm)
        else:
            passing = ca.SX(1.0)
        return ca.Function("mpc_outputs", [x, u], [filling, power, passing, product, holdup],
                           ["x", "u"], ["filling", "power", "passing", "product", "holdup"])

    def _build(self):
        """The NLP: one SX Function per sample block, called N times from an MX graph.

        A sample block holds the move, the slacks and the states/aggregates of its steps;
        its constraints and objective depend only on its own variables and, linearly
        through the implicit step and the move penalty, on the previous block's last state
        and move.  The Jacobian and the Hessian of the Lagrangian are therefore assembled
        from per-block SX derivatives (built once, a few ms to evaluate) instead of being
        coloured over the whole horizon: letting CasADi derive the full NLP took minutes to
        build (SX) or about 1 s per Hessian (MX) on the LKAB model.
        """
        self.nv = 2 if self.settings.blend_control else 1
        # slack units: 1 % filling, 100 kW, 1 % passing, 1 t/h (so one penalty fits all)
        self.slack_unit = np.array([0.01, 100.0, 0.01, 1.0])
        self._yfun = self._output_function()
        blk = self._sample_block()
        hz = self._horizon(blk)
        self._create_solvers(hz)

    def _sample_block(self) -> _SampleBlock:
        """One sample block in SX: w_k = [feed / feed_max, (share), 4 slacks, M x (x, z)
        scaled], its constraints g_k, cost f_k, predictions and their derivatives."""
        s, m = self.settings, self.model
        nx, nz, nv = self.nx, self.nz, self.nv
        nwk = nv + 4 + s.substeps * (nx + nz)
        wk = ca.SX.sym("wk", nwk)
        xprev = ca.SX.sym("xprev", nx)        # scaled state at the start of the sample
        vprev = ca.SX.sym("vprev", 2)         # previous feed (t/h) and share
        glob = ca.SX.sym("glob", 8)           # d, share lo, share hi, 3 biases, setpoint, terminal
        d, s_lo, s_hi = glob[0], glob[1], glob[2]
        bias, sp, term_on = glob[3:6], glob[6], glob[7]
        Fk = wk[0] * s.feed_max_tph
        Sk = wk[1] if s.blend_control else s_lo
        e = wk[nv:nv + 4]
        eu = e * ca.DM(self.slack_unit)
        uk = model_inputs(m, Fk, Sk + d, self.component, water_ratio=self.water_ratio,
                          speed=self.speed)
        con = _Constraints()
        f = self._move_limits(con, Fk, Sk, vprev, s_lo, s_hi)
        x_last = self._step_residuals(con, wk, xprev, uk)
        fill, power, passing, product, holdup = self._yfun(x_last * ca.DM(self.x_scale), uk)
        self._output_limits(con, fill, power, passing, product, eu, bias, Fk, term_on)
        f = self._objective_terms(f, wk, e, power, holdup, sp)
        gk = ca.vertcat(*con.rows)
        self._last_x = slice(nwk - nx - nz, nwk - nz)
        pred = ca.vertcat(Fk, Sk, fill, power, passing, product, holdup)
        return _SampleBlock(nwk, gk.shape[0], np.concatenate(con.lo), np.concatenate(con.hi),
                            *_block_functions(wk, xprev, vprev, glob, gk, f, pred))

    def _move_limits(self, con: _Constraints, Fk, Sk, vprev, s_lo, s_hi):
        """Move limits |dF| <= feed_step_tph (and the share's bounds and step); returns the
        move penalty (moves normalised by their step limits)."""
        s = self.settings
        f = s.move_weight * ((Fk - vprev[0]) / s.feed_step_tph) ** 2
        con.add((Fk - vprev[0]) / s.feed_step_tph, -1.0, 1.0)
        if s.blend_control:
            con.add(ca.vertcat(Sk - s_lo, s_hi - Sk), 0.0, np.inf)
            con.add((Sk - vprev[1]) / s.share_step, -1.0, 1.0)
            f = f + s.share_move_weight * ((Sk - vprev[1]) / s.share_step) ** 2
        return f

    def _step_residuals(self, con: _Constraints, wk, xprev, uk):
        """The implicit-Euler step and aggregate residuals of the block's M substeps (scaled
        by x_scale, z_scale); returns the scaled state at the end of the sample."""
        s, m = self.settings, self.model
        nx, nz = self.nx, self.nz
        h = s.sample_h / s.substeps
        xsc, zsc = ca.DM(self.x_scale), ca.DM(self.z_scale)
        x_last = xprev
        offset = self.nv + 4
        self._x_offsets = []
        for _ in range(s.substeps):
            Xh = wk[offset:offset + nx]
            Zh = wk[offset + nx:offset + nx + nz]
            self._x_offsets.append((offset, offset + nx, offset + nx + nz))
            xdot, alg = m.dae(Xh * xsc, Zh * zsc, uk, self.p)
            con.add(((Xh - x_last) * xsc / h - xdot) / xsc, 0.0, 0.0)
            con.add(alg / zsc, 0.0, 0.0)
            x_last = Xh
            offset += nx + nz
        return x_last

    def _output_limits(self, con: _Constraints, fill, power, passing, product, eu, bias, Fk,
                       term_on):
        """Soft output limits at the end of the sample: filling, power (MW), product passing
        and the terminal load condition (t/h, normalised by feed_max_tph)."""
        s = self.settings
        con.add(fill + bias[0] - eu[0], -np.inf, s.max_filling)
        con.add((power + bias[1] - eu[1]) / 1000.0, -np.inf, self.max_power_kw / 1000.0)
        if s.product_size_mm is not None:
            con.add(passing + bias[2] + eu[2], s.product_passing, np.inf)
        else:
            con.add(eu[2], 0.0, 0.0)
        con.add((term_on * (Fk - product) - eu[3]) / s.feed_max_tph, -np.inf, 0.0)

    def _objective_terms(self, f, wk, e, power, holdup, sp):
        """Adds to the move penalty f the slack penalties and the block's share (1/N) of the
        objective: throughput, or the squared, normalised hold-up or power error."""
        s = self.settings
        N = s.intervals
        f = f + s.slack_l1 * ca.sum1(e) + s.slack_l2 * ca.sumsqr(e)
        if s.objective_kind == "throughput":
            f = f - wk[0] / N
        elif s.objective_kind == "load":
            f = f + ((holdup - sp) / max(abs(self.reference.holdup_t()), 1.0) * 10) ** 2 / N
        else:
            f = f + ((power - sp) / max(self.max_power_kw, 1.0) * 10) ** 2 / N
        return f

    def _set_bounds(self, blk: _SampleBlock):
        """Bounds of w (feed within its limits as a fraction of feed_max_tph, share in [0, 1],
        slacks, states and aggregates >= 0) and of g, tiled over the N blocks."""
        s, N = self.settings, self.settings.intervals
        F_ref = s.feed_max_tph
        lo_w = np.zeros(blk.nwk)
        hi_w = np.full(blk.nwk, np.inf)
        lo_w[0], hi_w[0] = s.feed_min_tph / F_ref, s.feed_max_tph / F_ref
        if s.blend_control:
            lo_w[1], hi_w[1] = 0.0, 1.0
        self.lbw, self.ubw = np.tile(lo_w, N), np.tile(hi_w, N)
        self.lbg, self.ubg = np.tile(blk.lbg, N), np.tile(blk.ubg, N)

    def _set_indices(self, blk: _SampleBlock):
        """Positions in w of every block's moves, slacks, states and aggregates, and of every
        block's entries in w and g (for the initial guess and the shifted warm start)."""
        N, nwk, nv = self.settings.intervals, blk.nwk, self.nv
        self._idx = {"v": [], "e": [], "x": [], "z": []}
        for k in range(N):
            b0 = k * nwk
            self._idx["v"].append(np.arange(b0, b0 + nv))
            self._idx["e"].append(np.arange(b0 + nv, b0 + nv + 4))
            for (a, bx, bz) in self._x_offsets:
                self._idx["x"].append(np.arange(b0 + a, b0 + bx))
                self._idx["z"].append(np.arange(b0 + bx, b0 + bz))
        self._blocks_w = [np.arange(k * nwk, (k + 1) * nwk) for k in range(N)]
        self._block_g = [(k * blk.ngk, (k + 1) * blk.ngk) for k in range(N)]

    def _block_inputs(self, k: int, W, P_x0, P_uprev, P_glob):
        """The k-th block's (scaled start state, previous move (t/h, share), globals): the
        parameters for the first block, the previous block's end and move otherwise."""
        s = self.settings
        if k == 0:
            xp, vp = P_x0 / ca.DM(self.x_scale), P_uprev
        else:
            v = W[k - 1]
            share_prev = v[1] if s.blend_control else P_uprev[1]
            xp, vp = v[self._last_x], ca.vertcat(v[0] * s.feed_max_tph, share_prev)
        return xp, vp, ca.vertcat(P_glob, 1.0 if (s.terminal and k == s.intervals - 1) else 0.0)

    def _horizon(self, blk: _SampleBlock) -> _Horizon:
        """The N blocks chained in MX, with the NLP's gradient, constraint Jacobian and
        Lagrangian Hessian assembled from the blocks' own derivatives."""
        s = self.settings
        N, nwk, ngk = s.intervals, blk.nwk, blk.ngk
        P_x0 = ca.MX.sym("x0", self.nx)
        P_uprev = ca.MX.sym("u_prev", 2)
        P_glob = ca.MX.sym("glob", 7)             # d, share lo/hi, biases, setpoint
        P = ca.vertcat(P_x0, P_uprev, P_glob)
        self._np = P.shape[0]
        W = [ca.MX.sym(f"w_{k}", nwk) for k in range(N)]
        w = ca.vertcat(*W)
        n_w = N * nwk
        self._set_bounds(blk)
        self._set_indices(blk)
        g_parts, f_total, pred_parts = [], 0, []
        jac_rows, grad_f = [], ca.MX(n_w, 1)
        sig = ca.MX.sym("sigma")
        lam_g = ca.MX.sym("lam_g", N * ngk)
        H = ca.MX(n_w, n_w)
        for k in range(N):
            xp_k, vp_k, gl_k = self._block_inputs(k, W, P_x0, P_uprev, P_glob)
            g_k, f_k = blk.block(W[k], xp_k, vp_k, gl_k)
            g_parts.append(g_k)
            f_total = f_total + f_k
            pred_parts.append(blk.pred(W[k], vp_k, gl_k))
            Jw, Jx, Jv, gw, gv = blk.jac(W[k], xp_k, vp_k, gl_k)
            Tw = _own_map(k, nwk, n_w)
            Tx = _xprev_map(k, nwk, n_w, self._last_x)
            Tv = _vprev_map(k, nwk, n_w, s.feed_max_tph, s.blend_control)
            jac_rows.append(ca.mtimes(Jw, Tw) + ca.mtimes(Jx, Tx) + ca.mtimes(Jv, Tv))
            grad_f = grad_f + ca.mtimes(Tw.T, gw) + ca.mtimes(Tv.T, gv)
            Hk = blk.hess(W[k], xp_k, vp_k, gl_k, sig, lam_g[k * ngk:(k + 1) * ngk])
            Te = ca.vertcat(Tw, Tv)
            H = H + ca.mtimes([Te.T, Hk, Te])
        g = ca.vertcat(*g_parts)
        self._w, self._g = w, g
        return _Horizon(w, P, f_total, g, grad_f, ca.vertcat(*jac_rows), H, sig, lam_g,
                        pred_parts, n_w, N * ngk)

    def _create_solvers(self, hz: _Horizon):
        """The cold and the warm-started IPOPT solvers on the assembled NLP (exact derivatives
        passed in, so CasADi never differentiates the horizon) and the prediction Function."""
        s = self.settings
        w, P, g = hz.w, hz.p, hz.g
        nlp = {"x": w, "p": P, "f": hz.f, "g": g}
        opts = dict(DEFAULT_MPC_IPOPT_OPTIONS)
        opts.update(s.ipopt_options or {})
        self.ipopt_options = {k: v for k, v in opts.items() if k.startswith("ipopt.")}
        derivs = {
            "grad_f": ca.Function("nlp_grad_f", [w, P], [hz.f, hz.grad_f],
                                  ["x", "p"], ["f", "grad_f_x"]),
            "jac_g": ca.Function("nlp_jac_g", [w, P], [g, hz.jac_g], ["x", "p"],
                                 ["g", "jac_g_x"]),
        }
        if opts.get("ipopt.hessian_approximation", "exact") == "exact":
            derivs["hess_lag"] = ca.Function("nlp_hess_l", [w, P, hz.sig, hz.lam_g],
                                             [ca.triu(hz.hess)], ["x", "p", "lam_f", "lam_g"],
                                             ["hess_gamma_x_x"])
        opts.update(derivs)
        warm = dict(opts)
        warm.update(WARM_START_OPTIONS)
        warm.update(s.ipopt_options or {})
        with interruptible("building the MPC's NLP"):
            self.solver = ca.nlpsol("feed_mpc", "ipopt", nlp, opts)
            self.warm_solver = ca.nlpsol("feed_mpc_warm", "ipopt", nlp, warm)
        self._pred = ca.Function("predicted", [w, P], [ca.horzcat(*hz.pred_parts)])
        self.n_variables = hz.n_w
        self.n_constraints = hz.n_g

    # ------------------------------------------------------------------ solving
    def initial_guess(self, x_hat, v_prev) -> np.ndarray:
        """Hold the estimated state and the previous move over the horizon."""
        s, m = self.settings, self.model
        w = np.zeros(self.n_variables)
        share = v_prev[1]
        u = model_inputs(m, v_prev[0], share, self.component, water_ratio=self.water_ratio,
                         speed=self.speed)
        z = np.array(m.aggregates(x_hat, u, self.p).full()).ravel()
        for ix in self._idx["x"]:
            w[ix] = x_hat / self.x_scale
        for iz in self._idx["z"]:
            w[iz] = np.maximum(z, 0.0) / self.z_scale
        for iv in self._idx["v"]:
            w[iv[0]] = np.clip(v_prev[0], s.feed_min_tph, s.feed_max_tph) / s.feed_max_tph
            if s.blend_control:
                w[iv[1]] = np.clip(share, s.share_min, s.share_max)
        return w

    def _shift(self, vec, blocks):
        """Shift a per-sample vector by one sample (drop the first, repeat the last)."""
        out = vec.copy()
        for k in range(len(blocks) - 1):
            out[blocks[k]] = vec[blocks[k + 1]]
        return out

    def step(self, x_hat, d_hat: float, u_prev, *, share_bounds=None, bias=None,
             setpoint=None, warm: bool = True, raise_on_failure: bool = True) -> MPCStep:
        """Solve the MPC problem from the estimated state and return the first move.

        x_hat: estimated state (controller model layout); d_hat: estimated share
        disturbance (added to the share); u_prev: (feed t/h, share) applied last sample.
        share_bounds: (lo, hi) availability of the share this sample (blend control); with
        the blend fixed, ``lo`` is the planned share (default: ``u_prev[1]``).
        bias: output biases (filling, power kW, passing fraction) added to the predictions.
        """
        s = self.settings
        x_hat = np.maximum(np.asarray(x_hat, dtype=float), 0.0)
        if x_hat.size != self.nx or not np.all(np.isfinite(x_hat)):
            raise InputError(f"x_hat must hold {self.nx} finite values")
        u_prev = np.asarray(u_prev, dtype=float)
        if share_bounds is None:
            share_bounds = ((s.share_min, s.share_max) if s.blend_control
                            else (u_prev[1], u_prev[1]))
        lo, hi = float(share_bounds[0]), float(share_bounds[1])
        if s.blend_control and lo > hi + 1e-12:
            raise InputError(f"share bounds: lower {lo} above upper {hi}")
        bias = np.zeros(3) if bias is None else np.asarray(bias, dtype=float)
        sp = (float(s.setpoint if setpoint is None else setpoint)
              if s.objective_kind != "throughput" else 0.0)
        pvec = np.concatenate([x_hat, u_prev[:2], [d_hat, lo, hi], bias, [sp]])
        use_warm = warm and self._warm is not None
        if use_warm:
            w0, lam_x0, lam_g0 = self._warm
            args = dict(x0=w0, lam_x0=lam_x0, lam_g0=lam_g0)
            solver = self.warm_solver
        else:
            args = dict(x0=self.initial_guess(x_hat, u_prev))
            solver = self.solver
        t0 = time.perf_counter()
        sol, stats = _ipopt(solver, p=pvec, lbx=self.lbw, ubx=self.ubw, lbg=self.lbg,
                            ubg=self.ubg, **args)
        solve_s = time.perf_counter() - t0
        status = stats.get("return_status", "unknown")
        success = self._accepted(status, sol)
        if not success and use_warm:
            # a failed warm start retries cold once before it is reported (an interrupted
            # one never gets here: _ipopt raised KeyboardInterrupt)
            sol, stats = _ipopt(self.solver, p=pvec, lbx=self.lbw, ubx=self.ubw, lbg=self.lbg,
                                ubg=self.ubg, x0=self.initial_guess(x_hat, u_prev))
            solve_s = time.perf_counter() - t0
            status = stats.get("return_status", "unknown")
            success = self._accepted(status, sol)
        wopt = np.array(sol["x"].full()).ravel()
        if not success:
            self._warm = None
            if raise_on_failure:
                raise SolverError(f"MPC solve failed after {stats.get('iter_count', -1)} "
                                  f"IPOPT iterations", status, stats)
        else:
            blocks_w = self._blocks_w
            blocks_g = [np.arange(a, b) for a, b in self._block_g]
            self._warm = (self._shift(wopt, blocks_w),
                          self._shift(np.array(sol["lam_x"].full()).ravel(), blocks_w),
                          self._shift(np.array(sol["lam_g"].full()).ravel(), blocks_g))
        pred = np.array(self._pred(wopt, pvec).full())
        e = np.array([wopt[ie] for ie in self._idx["e"]]) * self.slack_unit   # (N, 4)
        slack = {c: float(e[0, i]) for i, c in enumerate(CONSTRAINTS)}
        slack_max = {c: float(e[:, i].max()) for i, c in enumerate(CONSTRAINTS)}
        soft = bool(np.any(e / self.slack_unit > 1e-4))
        t_pred = s.sample_h * np.arange(1, s.intervals + 1)
        predicted = {"t_h": t_pred.tolist(), "feed_tph": pred[0].tolist(),
                     "share": pred[1].tolist(), "filling": pred[2].tolist(),
                     "power_kw": pred[3].tolist(), "passing": pred[4].tolist(),
                     "product_tph": pred[5].tolist(), "holdup_t": pred[6].tolist()}
        iters = int(stats.get("iter_count", -1))
        # IPOPT's status in the closed loop's vocabulary: applied only when accepted
        out = StepOutcome(from_ipopt(status, success), iters, float(solve_s), bool(success),
                          f"IPOPT: {status} after {iters} iteration(s)")
        return MPCStep(feed_tph=float(pred[0, 0]), share=float(pred[1, 0]), status=status,
                       success=success, iterations=iters,
                       solve_s=solve_s, objective=float(sol["f"]), slack=slack,
                       slack_max=slack_max, soft_violation=soft, predicted=predicted,
                       outcome=out)

    def _accepted(self, status: str, sol) -> bool:
        """The package's acceptance rule (:mod:`gtmms_casadi.acceptance`) at the MPC's own
        constraint tolerance (``ipopt.constr_viol_tol``, 1e-7 by default)."""
        from gtmms_casadi.acceptance import constraint_violation, is_accepted

        tol = float(self.ipopt_options.get("ipopt.constr_viol_tol", 1e-7))
        g = np.array(sol["g"].full()).ravel()
        return is_accepted(status, constraint_violation(g, self.lbg, self.ubg),
                           residual_tol=tol)

    def reset(self):
        """Forget the warm start (the next solve starts cold)."""
        self._warm = None

    def describe(self) -> dict:
        """Problem size and solver settings (for reports and benchmarks)."""
        s = self.settings
        return {"states": self.nx, "lifted": self.nz, "intervals": s.intervals,
                "substeps": s.substeps, "sample_min": s.sample_min, "horizon_min": s.horizon_min,
                "nlp_variables": self.n_variables, "nlp_constraints": self.n_constraints,
                "transcription": "direct collocation, implicit Euler",
                "objective": s.objective, "blend_control": s.blend_control,
                "build_s": self.build_s, "ipopt_options": dict(self.ipopt_options)}
