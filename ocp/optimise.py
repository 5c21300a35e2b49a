"""Blend ratio, feed rate and mill speed for the most throughput: one IPOPT NLP.

The planner's question (issue 5): which blend of ore sources, fresh feed rate and mill speed
give the most tonnes per hour while the product stays in spec and the mill inside its limits?
It is posed as one nonlinear program over the steady-state model, with exact derivatives
from CasADi:

    maximise    F                            (or F * blend_c, or minimise P / F in kWh/t)
    over        F, blend_c, speed, x, z      (x: hold-ups and water; z: lifted aggregates)
    subject to  xdot(x, z, u, p) = 0,  z - aggregates(x, u, p) = 0      (the steady state)
                sum_c blend_c = 1,  lo_c <= blend_c <= hi_c               (availability)
                F_lo <= F <= F_hi,  speed_lo <= speed <= speed_hi
                passing_at(product passing, size) >= level               (product size)
                P_net <= P_max                                            (installed power)
                J <= J_max                                                (filling limit)
                J <= MAX_FILLING of steady_state.py                       (model domain)
                x >= 0, z >= 0,
    with u = (F, blend, water = r_w F, speed): the configured water-to-solids ratio r_w
    (``feed.water_tph / feed.rate_tph``) is kept, so the feed's % solids stays as configured.

A circuit (:mod:`ocp.circuit_decisions`) adds the other mills' speeds, the crusher setting,
the screen cut and the sump water as decisions, one power row per mill and one filling row
per GTMMS mill (P_net,m <= P_max,m, J_m <= J_max,m), the product rows on the circuit product;
the specific energy is the circuit's (sum of the mills' power over the fresh feed).  The
report's marginal values per mill and the bottleneck: :mod:`ocp.marginal_values`.

Product size.  "P80 <= T" is written as "passing at T >= 80 %": the model's P80 and its
``passing_at`` both interpolate the passing curve linearly in (log size, passing) between
sieves, so the two statements are the same, but the passing form is a fixed linear
combination of two passing values (smooth in the state), where P80 is only piecewise smooth.
The weights of that combination are NLP parameters (``passing_at`` applied to the identity
matrix), so one solver serves every target size, component and level.

Variables are scaled as in :class:`~gtmms_casadi.steady_state.SteadyStateSolver`: each state
and aggregate by its magnitude at the starting steady state, each balance row by the scale of
its own variable; the feed rate by the configured feed rate.

Marginal values (sensitivities of the optimum) come from IPOPT's multipliers: for a
constraint g <= b (or g >= b) with multiplier lambda, d(optimum)/db = -lambda (minimisation
form), converted to engineering units: t/h per kW of power limit, t/h per percentage point of
filling, t/h per mm of P80 target (envelope theorem: the target moves the constraint function,
d(optimum)/dT = lambda dg/dT), t/h per % passing, t/h per % of blend availability and per %
of critical speed.

Infeasible specifications.  When IPOPT reports the problem infeasible (or its restoration
phase fails), a relaxed problem with non-negative slacks on the specification rows (product
size, power, filling), minimising the sum of the slacks, finds the least violation; the rows
whose slack stays positive are the specifications that cannot be met, and
:class:`InfeasibleSpec` names them with the best value reachable.  An infeasible or
unconverged problem is never returned as an optimum.

Acceptance.  An optimum is accepted by the package's rule (:mod:`gtmms_casadi.acceptance`):
IPOPT's ``Solve_Succeeded``, or ``Solved_To_Acceptable_Level`` with every constraint row
(balances, blend sum, specifications; scaled as above) within 1e-8 of its bounds; anything
else is a :class:`SolverError`.  ``report()["solver"]`` gives ``max_residual`` and
``accepted_by``.  Speed bounds must lie in the power model's speed domain
(:func:`gtmms_casadi.config.check_speed_fraction`, the rule of ``mill.speed_fraction``).
``solve(..., progress=True)`` and ``sweep(..., progress=True)`` print one line per IPOPT
iteration (throttled) and "sweep point i/n" on stderr.

The steady state can be multi-valued near overload: net power passes its peak near a filling
of 0.5, beyond which more load gives less power and a run-away.  The default filling limit
(0.4) keeps the optimum well on the stable side of that peak.

References: Waechter, A. and Biegler, L.T. (2006), On the implementation of an interior-point
filter line-search algorithm for large-scale nonlinear programming, Math. Program. 106, 25-57
(IPOPT, its multipliers and restoration phase); Nocedal, J. and Wright, S.J. (2006), Numerical
Optimization, 2nd ed., Springer, section 12.8 (multipliers as sensitivities of the optimum).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from gtmms_casadi.acceptance import (
    ACCEPTABLE,
    SUCCEEDED,
    accept,
    constraint_violation,
    is_accepted,
)
from gtmms_casadi.config import check_speed_fraction
from gtmms_casadi.errors import InputError, SolverError
from gtmms_casadi.mill import MillModel
from gtmms_casadi.quiet import IpoptProgress, progress_line, quiet_casadi
from gtmms_casadi.steady_state import (
    DEFAULT_IPOPT_OPTIONS,
    MAX_FILLING,
    SteadyState,
    SteadyStateSolver,
)

from .circuit_decisions import (
    DECISION_OPTIONS,
    check_cut_range,
    decided_parameters,
    free_variables,
    mill_power_and_filling,
    mill_rows,
    named_unit,
    parameter_decisions,
    unit_filling_cap,
    with_decisions,
)
from .marginal_values import ACTIVE_TOL, constraint_reports, mill_figures  # noqa: F401
from .optimisation_result import (  # noqa: F401
    ConstraintReport,
    OptimisationResult,
    TradeOff,
    TradeOffPoint,
)
from .optimisation_spec import (  # noqa: F401
    DEFAULT_FILLING_MAX,
    OBJECTIVES,
    PRODUCT_ROWS,
    InfeasibleSpec,
    OptimisationSpec,
    ProductTarget,
)

#: Slack (scaled units) above which the relaxed problem shows a specification unmet.
SLACK_TOL = 1e-5
#: Energy scale of the specific-energy objective (kWh/t).
ENERGY_REF_KWH_T = 1.0

OPTIMISER_IPOPT_OPTIONS = {
    **DEFAULT_IPOPT_OPTIONS,
    "ipopt.tol": 1e-9,
    "ipopt.constr_viol_tol": 1e-9,
    "ipopt.max_iter": 1000,
    # adaptive mu (the steady-state default) stalled at mu = 1e3 for 500+ iterations on LKAB
    # when the start is far from the P80 target; the monotone (Fiacco-McCormick) rule took 27
    "ipopt.mu_strategy": "monotone",
}


# ============================================================================ optimiser
@dataclass
class _Resolved:
    """A specification turned into the numbers of one NLP call."""

    objective_weights: np.ndarray
    objective_unit: str
    objective_ref: float
    sense: float                 # -1 maximise, +1 minimise
    product_weights: np.ndarray  # (PRODUCT_ROWS, C+1, n)
    product_levels: np.ndarray   # (PRODUCT_ROWS,) fraction, -inf for unused rows
    power_max_kw: float          # the primary mill's
    filling_max: float           # the primary mill's
    blend_lo: np.ndarray
    blend_hi: np.ndarray
    feed_lo: float
    feed_hi: float
    speed_lo: float
    speed_hi: float
    #: a circuit's other mills' speeds, its unit settings (decision units), every mill's
    #: power limit (kW) and every GTMMS mill's filling limit (the primary first)
    unit_speed_lo: np.ndarray = None
    unit_speed_hi: np.ndarray = None
    theta_lo: np.ndarray = None
    theta_hi: np.ndarray = None
    mill_power_max: np.ndarray = None
    mill_filling_max: np.ndarray = None


class ThroughputOptimiser:
    """The throughput NLP of one model, built once (see the module docstring).

    Parameters
    ----------
    model: the :class:`~gtmms_casadi.mill.MillModel` (a mill, or a whole circuit).
    p: model parameter values (default: the configuration's).
    ipopt_options: overrides of :data:`OPTIMISER_IPOPT_OPTIONS`.
    spec: a specification to check against the model before the NLP is built (a bad
        option fails in seconds, not after the build: the CLI passes its own).
    """

    def __init__(self, model: MillModel, p=None, ipopt_options: dict | None = None,
                 spec: OptimisationSpec | None = None):
        self.model = model
        cfg = model.config
        if not cfg.feed["rate_tph"] > 0:
            raise InputError("feed.rate_tph: must be > 0 to define the water-to-solids ratio "
                             "(and the feed scale) of the optimisation")
        self.p = model.parameter_values() if p is None else np.asarray(p, dtype=float)
        self.water_ratio = cfg.feed["water_tph"] / cfg.feed["rate_tph"]
        self.feed_ref = float(cfg.feed["rate_tph"])
        self.power_ref = float(cfg.mill.installed_power_kw)
        L = model.layout
        self.nx, self.nz, self.C, self.n = L.state.size, L.lifted.size, L.C, L.n
        #: the mills (primary first) and the unit settings that can be decided (a circuit)
        self.mills = mill_rows(model)
        self.U = len(model.mill_units)
        self.decisions = parameter_decisions(model, self.p)
        self.steady = SteadyStateSolver(model)
        if spec is not None:
            self._resolve(spec)
        self._options = dict(OPTIMISER_IPOPT_OPTIONS)
        self._options.update(ipopt_options or {})
        self._options["expand"] = True
        t0 = time.perf_counter()
        self._build()
        self.build_s = time.perf_counter() - t0

    # ------------------------------------------------------------------ NLP
    def _symbols(self):
        """The NLP's decision and parameter symbols, and the model inputs / parameters."""
        m, L = self.model, self.model.layout
        C, n = self.C, self.n
        s = {"w_hat": ca.SX.sym("w", self.nx + self.nz), "feed_hat": ca.SX.sym("feed_hat"),
             "blend": ca.SX.sym("blend", C), "speed": ca.SX.sym("speed"),
             "unit_speed": ca.SX.sym("unit_speed", self.U),
             "theta": ca.SX.sym("theta", len(self.decisions)),
             "scale": ca.SX.sym("scale", self.nx + self.nz),
             "p": ca.SX.sym("p", len(m.parameters)),
             "obj_w": ca.SX.sym("objective_weights", 2 + C),
             "prod_w": ca.SX.sym("product_weights", PRODUCT_ROWS * (C + 1) * n),
             "ratio": ca.SX.sym("water_ratio")}
        feed = self.feed_ref * s["feed_hat"]
        u = ca.SX.zeros(L.inputs.size)
        u[L.inputs.slice("feed_rate")] = feed
        u[L.inputs.slice("blend")] = s["blend"]
        u[L.inputs.slice("water")] = s["ratio"] * feed
        u[L.inputs.slice("speed")] = s["speed"]
        if self.U:
            u[L.inputs.slice("unit_speed")] = s["unit_speed"]
        s["feed"], s["u"] = feed, u
        # the unit settings decided replace their model parameters (circuit_decisions.py)
        s["p_model"] = (decided_parameters(m, s["p"], s["theta"], self.decisions)
                        if self.decisions else s["p"])
        return s

    def _build(self):
        m = self.model
        nx, C, n = self.nx, self.C, self.n
        s = self._symbols()
        w = s["scale"] * s["w_hat"]
        x, z, u, p_model, feed, blend = w[:nx], w[nx:], s["u"], s["p_model"], s["feed"], s["blend"]
        xdot, alg = m.dae(x, z, u, p_model)
        out = m.outputs(x=x, u=u, p=p_model)
        powers, fillings = mill_power_and_filling(m, z, out)
        passing = out["passing"]                       # (C+1, n): components, then blend
        product_rows = []
        for r in range(PRODUCT_ROWS):
            block = s["prod_w"][r * (C + 1) * n:(r + 1) * (C + 1) * n]
            weights = ca.reshape(block, n, C + 1).T    # (C+1, n), row-major as packed
            product_rows.append(ca.sum1(ca.sum2(weights * passing)))
        g_balance = ca.vertcat(xdot / s["scale"][:nx], alg / s["scale"][nx:])
        # the model's domain cap (steady_state.py): the primary mill's filling <= MAX_FILLING
        g_fixed = ca.vertcat(ca.sum1(blend), fillings[0] / MAX_FILLING)
        # every mill's power (scaled by its installed power), every GTMMS mill's filling
        g_spec = ca.vertcat(*product_rows,
                            *[pw / row.installed_kw for pw, row in zip(powers, self.mills)],
                            *fillings)
        # specific energy of the whole circuit: every mill's net power over the fresh feed
        specific_energy = sum(powers[1:], powers[0]) / (feed + 1e-9)
        objective_value = ca.vertcat(feed, feed * blend, specific_energy)
        f = ca.dot(s["obj_w"], ca.vertcat(feed / self.feed_ref, feed * blend / self.feed_ref,
                                          specific_energy / ENERGY_REF_KWH_T))
        decisions = ca.vertcat(s["w_hat"], s["feed_hat"], blend, s["speed"], s["unit_speed"],
                               s["theta"])
        params = ca.vertcat(s["p"], s["scale"], s["obj_w"], s["prod_w"], s["ratio"])
        self._n_balance = nx + self.nz
        self._n_fillings = len(fillings)
        self._n_spec = PRODUCT_ROWS + len(powers) + len(fillings)
        g_all = ca.vertcat(g_balance, g_fixed, g_spec)
        nlp = {"x": decisions, "p": params, "f": f, "g": g_all}
        self._progress = IpoptProgress("throughput_progress", decisions.numel(), g_all.numel(),
                                       params.numel())
        self.solver = ca.nlpsol("throughput", "ipopt", nlp,
                                {**self._options, "iteration_callback": self._progress})
        self._values = ca.Function("values", [decisions, params],
                                   [g_spec, objective_value, u, x, z, out["p80_mm"], p_model])

        # relaxed problem (built on first need): slacks on the specification rows
        self._relaxed_parts = (decisions, params, g_balance, g_fixed, g_spec)
        self._relaxed_solver = None

    @property
    def _relaxed(self):
        """Least total violation of the specification rows (slacks s >= 0)."""
        if self._relaxed_solver is None:
            decisions, params, g_balance, g_fixed, g_spec = self._relaxed_parts
            s = ca.SX.sym("slack", self._n_spec)
            # product rows are ">=" rows, the mills' power and filling rows "<="
            sign = ca.DM([1.0] * PRODUCT_ROWS + [-1.0] * (self._n_spec - PRODUCT_ROWS))
            g_relaxed = ca.vertcat(g_balance, g_fixed, g_spec + sign * s)
            nlp = {"x": ca.vertcat(decisions, s), "p": params, "f": ca.sum1(s), "g": g_relaxed}
            self._relaxed_progress = IpoptProgress(
                "throughput_relaxed_progress", decisions.numel() + self._n_spec,
                g_relaxed.numel(), params.numel())
            self._relaxed_solver = ca.nlpsol(
                "throughput_relaxed", "ipopt", nlp,
                {**self._options, "iteration_callback": self._relaxed_progress})
        return self._relaxed_solver

    def _power_and_filling(self, z):
        """The primary mill's net power (kW) and filling in the lifted aggregates z (the
        model's own closed form: in x the power is a nonlinear function of sums over every
        hold-up, with a dense Hessian; building the LKAB NLP took 21 s that way instead of
        ~1 s)."""
        return self.model.lifted_power_and_filling(z)

    # ------------------------------------------------------------------ spec -> numbers
    def _resolve(self, spec: OptimisationSpec) -> _Resolved:
        m, C, n = self.model, self.C, self.n
        weights = np.zeros(2 + C)
        if spec.objective == "throughput":
            weights[0], unit, ref, sense = -1.0, "t/h", self.feed_ref, -1.0
        elif spec.objective == "specific_energy":
            weights[-1], unit, ref, sense = 1.0, "kWh/t", ENERGY_REF_KWH_T, 1.0
        else:
            c = self._component(spec.objective.split(":", 1)[1], "objective")
            weights[1 + c], unit, ref, sense = -1.0, "t/h", self.feed_ref, -1.0

        prod_w = np.zeros((PRODUCT_ROWS, C + 1, n))
        levels = np.full(PRODUCT_ROWS, -np.inf)
        for r, t in enumerate(spec.product):
            row = C if t.component is None else self._component(t.component, "product target")
            # passing_at of the identity: the interpolation weights of the passing values
            prod_w[r, row] = m.passing_at(np.eye(n), t.size_mm)
            levels[r] = t.percent / 100.0
        lo, hi = self._blend_bounds(spec)
        F0 = self.feed_ref
        f_lo, f_hi = spec.feed_bounds_tph or (0.1 * F0, np.inf)
        speed_bounds = spec.speed_bounds
        named = named_unit(spec.mill_speed_bounds, [r.name for r in self.mills], "mill",
                           "--speed-bounds")
        if self.mills[0].name in named:       # the primary mill by its unit name
            speed_bounds = named.pop(self.mills[0].name)
        sp = m.config.mill.speed_fraction
        s_lo, s_hi = speed_bounds or (sp, sp)
        if speed_bounds is not None:
            for v in (s_lo, s_hi):
                check_speed_fraction(v, m.config.power.model,
                                     key="speed_bounds (--speed-bounds)")
        power_max = m.config.mill.installed_power_kw if spec.power_max_kw is None \
            else spec.power_max_kw
        r = _Resolved(weights, unit, ref, sense, prod_w, levels, power_max,
                      spec.filling_max, lo, hi, f_lo, f_hi, s_lo, s_hi)
        self._resolve_circuit(spec, r, named)
        return r

    def _blend_bounds(self, spec):
        """No bounds given: the optimum for the ore the mill gets, the config's blend fixed
        (a planner frees a share by giving its availability; unnamed shares are then free)."""
        C = self.C
        lo = np.zeros(C) if spec.blend_bounds else self.model._nominal_blend().astype(float)
        hi = np.ones(C) if spec.blend_bounds else lo.copy()
        for name, (a, b) in spec.blend_bounds.items():
            c = self._component(name, "blend bounds")
            lo[c], hi[c] = a, b
        if lo.sum() > 1.0 + 1e-12 or hi.sum() < 1.0 - 1e-12:
            raise InputError(f"blend bounds: no blend sums to 1 within them (lower bounds sum "
                             f"to {lo.sum():.4g}, upper bounds to {hi.sum():.4g})")
        return lo, hi

    def _resolve_circuit(self, spec, r: _Resolved, unit_speeds: dict) -> None:
        """The circuit's part of the numbers: other mills' speeds, unit settings, each mill's
        power and filling limits (names and ranges checked against the model: exit 2)."""
        m = self.model
        sp = np.array([u.speed_fraction for u in m.mill_units], dtype=float)
        r.unit_speed_lo, r.unit_speed_hi = sp.copy(), sp.copy()
        for j, unit in enumerate(m.mill_units):
            if unit.name in unit_speeds:
                lo, hi = unit_speeds[unit.name]
                model_kind = unit.model.config.power.model if unit.kind == "gtmms_mill" \
                    else "morrell"
                for v in (lo, hi):
                    check_speed_fraction(v, model_kind,
                                         key=f"speed bounds of mill {unit.name} (--speed-bounds)")
                r.unit_speed_lo[j], r.unit_speed_hi[j] = lo, hi
        self._resolve_settings(spec, r)
        mills = [row.name for row in self.mills]
        power = named_unit(spec.mill_power_max_kw, mills, "mill", "--power-max")
        filling = named_unit(spec.mill_filling_max, mills, "mill", "--filling-max")
        r.power_max_kw = power.pop(mills[0], r.power_max_kw)
        r.filling_max = filling.pop(mills[0], r.filling_max)
        r.mill_power_max = np.array([r.power_max_kw] + [power.get(row.name, row.installed_kw)
                                                         for row in self.mills[1:]])
        caps = [r.filling_max]
        for row in self.mills[1:]:
            if not row.has_filling:
                if row.name in filling:
                    raise InputError(f"--filling-max {row.name}: the filling of the "
                                     f"{row.kind} mill {row.name!r} is its ball filling, a "
                                     f"constant of the unit, not a limit to set")
                continue
            unit = m.mill_units[row.unit_index]
            cap = unit_filling_cap(unit, r.unit_speed_lo[row.unit_index],
                                   r.unit_speed_hi[row.unit_index])
            caps.append(min(filling.get(row.name, spec.filling_max), cap))
        r.mill_filling_max = np.array(caps)

    def _resolve_settings(self, spec, r: _Resolved) -> None:
        """Bounds of the unit settings (decision units): configured value unless freed."""
        values = [float(self.p[self.model.parameters.names.index(d.key)])
                  for d in self.decisions]
        r.theta_lo, r.theta_hi = np.array(values), np.array(values)
        for kind, field_name, what in (("crusher", "crusher_setting_bounds", "crusher"),
                                       ("screen", "screen_cut_bounds", "screen"),
                                       ("water", "water_bounds", "sump or mixer")):
            of_kind = [d for d in self.decisions if d.kind == kind]
            option = DECISION_OPTIONS[kind]
            given = named_unit(getattr(spec, field_name), [d.unit for d in of_kind], what,
                               option)
            for d in of_kind:
                if d.unit in given:
                    lo, hi = given[d.unit]
                    check_cut_range(self.model, d, lo, hi, self.p)
                    j = self.decisions.index(d)
                    r.theta_lo[j], r.theta_hi[j] = lo, hi

    def _component(self, name: str, where: str) -> int:
        try:
            return self.model.components.index(name)
        except ValueError:
            raise InputError(f"{where}: unknown component {name!r}; the model has "
                             f"{self.model.components}") from None

    # ------------------------------------------------------------------ start point
    def _start(self, spec_r: _Resolved, start) -> SteadyState:
        """A converged steady state inside the decision bounds to start from."""
        m = self.model
        if isinstance(start, OptimisationResult):
            start = start.steady_state
        if isinstance(start, SteadyState):
            L = m.layout
            F = float(np.clip(start.feed_rate_tph, spec_r.feed_lo, spec_r.feed_hi))
            blend = _project_blend(L.inputs.get(start.u, "blend"), spec_r.blend_lo,
                                   spec_r.blend_hi)
            speed = float(np.clip(L.inputs.get(start.u, "speed"), spec_r.speed_lo,
                                  spec_r.speed_hi))
            units = (np.clip(L.inputs.get(start.u, "unit_speed"), spec_r.unit_speed_lo,
                             spec_r.unit_speed_hi) if self.U else ())
            theta = np.clip(self._settings_of(start.p), spec_r.theta_lo, spec_r.theta_hi)
            u = self._inputs(F, blend, speed, units)
            p = self._parameters(theta)
            if np.allclose(u, start.u, rtol=1e-12, atol=1e-12) and \
                    np.allclose(p, start.p, rtol=1e-12, atol=1e-12):
                return start
            try:
                return self.steady.solve(u, p, guess=start, diagnose=False)
            except SolverError:
                pass   # fall back to a cold start below
        return self._cold_start(spec_r)

    def _cold_start(self, spec_r: _Resolved) -> SteadyState:
        """From the configured operating point projected into the bounds, backing off the feed
        when the mill overloads there."""
        m = self.model
        blend = _project_blend(m._nominal_blend(), spec_r.blend_lo, spec_r.blend_hi)
        speed = float(np.clip(m.config.mill.speed_fraction, spec_r.speed_lo, spec_r.speed_hi))
        units = np.clip([u.speed_fraction for u in m.mill_units], spec_r.unit_speed_lo,
                        spec_r.unit_speed_hi)
        p = self._parameters(np.clip(self._settings_of(self.p), spec_r.theta_lo,
                                     spec_r.theta_hi))
        F = float(np.clip(self.feed_ref, spec_r.feed_lo, spec_r.feed_hi))
        last = None
        for attempt in range(8):
            try:
                return self.steady.solve(self._inputs(F, blend, speed, units), p,
                                         diagnose=False)
            except SolverError as exc:   # e.g. overloaded at the configured feed: back off
                last = exc
                if F <= spec_r.feed_lo:
                    break
                F = spec_r.feed_lo if attempt >= 6 else max(0.6 * F, spec_r.feed_lo)
        if F <= spec_r.feed_lo and last.status == "Infeasible_Problem_Detected":
            raise InfeasibleSpec(
                f"infeasible specification: cannot meet the feed-rate lower bound "
                f"{spec_r.feed_lo:g} t/h: no steady state inside the model's domain (filling "
                f"<= {MAX_FILLING}) at that feed (the mill overloads)", last.status,
                [f"feed rate >= {spec_r.feed_lo:g} t/h"])
        try:   # the last attempt again, its failure explained in the mill's terms
            return self.steady.solve(self._inputs(F, blend, speed, units), p)
        except SolverError as exc:
            last = exc
        raise SolverError(f"no steady state to start the optimisation from: {last.message}",
                          getattr(last, "status", ""))

    def _inputs(self, feed, blend, speed, unit_speeds=()) -> np.ndarray:
        extra = {"unit_speed": np.asarray(unit_speeds, dtype=float)} if self.U else {}
        return self.model.layout.inputs.pack(feed_rate=feed, blend=blend,
                                             water=self.water_ratio * feed, speed=speed,
                                             **extra)

    def _settings_of(self, p) -> np.ndarray:
        """The unit settings decided (decision units) in a numeric parameter vector."""
        names = self.model.parameters.names
        return np.array([float(p[names.index(d.key)]) for d in self.decisions])

    def _parameters(self, theta) -> np.ndarray:
        """The model parameters with the unit settings at ``theta`` (decision units)."""
        return with_decisions(self.model, self.p, self.decisions, theta)

    # ------------------------------------------------------------------ solve
    def solve(self, spec: OptimisationSpec | None = None,
              start: "OptimisationResult | SteadyState | None" = None,
              progress: bool = False) -> OptimisationResult:
        """The optimum of ``spec``; ``start``: a previous result or steady state (warm start).

        Raises :class:`InfeasibleSpec` when no steady state within the bounds meets the
        specification, :class:`SolverError` when IPOPT fails otherwise or stops at the
        acceptable level without meeting the acceptance rule (:mod:`gtmms_casadi.acceptance`),
        :class:`InputError` for a bad specification (e.g. speed bounds outside the power
        model's speed domain).  ``progress``: one line per IPOPT iteration on stderr
        (iteration, objective in its unit, largest scaled constraint violation).
        """
        spec = OptimisationSpec() if spec is None else spec
        r = self._resolve(spec)
        t0 = time.perf_counter()
        ss0 = self._start(r, start)
        w0 = np.concatenate([ss0.x, ss0.z])
        scale = np.maximum(np.abs(w0), 1e-6 * max(ss0.feed_rate_tph, 1.0))
        L = self.model.layout
        refs = np.array([d.ref for d in self.decisions])
        x0 = np.concatenate([w0 / scale, [ss0.feed_rate_tph / self.feed_ref],
                             L.inputs.get(ss0.u, "blend"), [L.inputs.get(ss0.u, "speed")],
                             L.inputs.get(ss0.u, "unit_speed") if self.U else [],
                             self._settings_of(ss0.p) / refs if self.decisions else []])
        params = np.concatenate([self.p, scale, r.objective_weights, r.product_weights.ravel(),
                                 [self.water_ratio]])
        lbx, ubx = self._variable_bounds(r)
        lbg, ubg = self._row_bounds(r)
        if progress:
            self._progress.start(f"optimise ({spec.objective})", lbg, ubg,
                                 transform=lambda f: r.sense * f * r.objective_ref,
                                 unit=r.objective_unit)
        try:
            with quiet_casadi("throughput optimisation"):
                sol = self.solver(x0=x0, p=params, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        finally:
            stats = self.solver.stats()
            self._progress.stop(stats.get("return_status") if progress else None)
        status = stats.get("return_status", "unknown")
        iterations = int(stats.get("iter_count", -1))
        if status not in (SUCCEEDED, ACCEPTABLE):
            if status in ("Infeasible_Problem_Detected", "Restoration_Failed",
                          "Error_In_Step_Computation", "Maximum_Iterations_Exceeded",
                          "Search_Direction_Becomes_Too_Small"):
                self._diagnose(spec, r, x0, params, lbx, ubx, status, progress)
            raise SolverError(f"throughput optimisation did not converge after {iterations} "
                              f"IPOPT iterations", status, stats)
        violation = constraint_violation(np.array(sol["g"].full()).ravel(), lbg, ubg)
        acceptance = accept(status, violation, what="the throughput optimisation", stats=stats)
        xo = np.array(sol["x"].full()).ravel()
        lam_g = np.array(sol["lam_g"].full()).ravel()
        lam_x = np.array(sol["lam_x"].full()).ravel()
        res = self._result(spec, r, xo, params, scale, lam_g, lam_x, status, iterations, t0)
        res.max_residual = acceptance.max_residual
        res.accepted_by = acceptance.accepted_by
        return res

    def _variable_bounds(self, r: _Resolved):
        """Bounds of the decisions.  x, z >= 0 except where the model needs no bound: the
        streams into the units with a hold-up and the contents of the linear units (sumps,
        perfect-mixing mills), linear in non-negative quantities.  Their near-empty classes
        (1e-12 t/h of 100 mm rock in a 12 mm screen's undersize, 1e-8 of their variable
        scale) would sit at the barrier's scale against a bound they never reach, and IPOPT
        stalled there at a residual of 1.4e-8 (examples/sabc_circuit.toml)."""
        nw = self._n_balance
        refs = np.array([d.ref for d in self.decisions])
        lo_w = np.zeros(nw)
        lo_w[free_variables(self.model)] = -np.inf
        lbx = np.concatenate([lo_w, [r.feed_lo / self.feed_ref], r.blend_lo, [r.speed_lo],
                              r.unit_speed_lo, r.theta_lo / refs if self.decisions else []])
        ubx = np.concatenate([np.full(nw, np.inf), [r.feed_hi / self.feed_ref], r.blend_hi,
                              [r.speed_hi], r.unit_speed_hi,
                              r.theta_hi / refs if self.decisions else []])
        return lbx, ubx

    def _row_bounds(self, r: _Resolved):
        nw, M, G = self._n_balance, len(self.mills), self._n_fillings
        lbg = np.concatenate([np.zeros(nw), [1.0, 0.0], r.product_levels,
                              np.full(M + G, -np.inf)])
        ubg = np.concatenate([np.zeros(nw), [1.0, self._filling_cap(r) / MAX_FILLING],
                              np.full(PRODUCT_ROWS, np.inf),
                              r.mill_power_max / np.array([row.installed_kw for row in self.mills]),
                              r.mill_filling_max])
        return lbg, ubg

    def _filling_cap(self, r: _Resolved) -> float:
        """The model's filling cap over the speed bounds (the steady state's, at the speed
        where the power model's own filling limit is lowest; MAX_FILLING inside the speed
        domain)."""
        speeds = np.linspace(r.speed_lo, r.speed_hi, 9 if r.speed_hi > r.speed_lo else 1)
        u = self.model.layout.inputs.zeros()
        caps = []
        for v in speeds:
            u[self.model.layout.inputs.slice("speed")] = v
            caps.append(self.steady.filling_cap(u))
        return float(min(caps))

    # ------------------------------------------------------------------ infeasibility
    def _diagnose(self, spec, r, x0, params, lbx, ubx, status, progress=False):
        """Least-violation problem; raise InfeasibleSpec naming the unmet specifications.

        Returns (so that the caller reports a plain solver failure) when the relaxed problem
        meets every specification: then the original problem is feasible and IPOPT failed
        for another reason.
        """
        ns = self._n_spec
        lbg, ubg = self._row_bounds(r)
        relaxed = self._relaxed
        if progress:
            self._relaxed_progress.start("optimise: infeasibility diagnosis", lbg, ubg,
                                         unit="(sum of slacks)")
        try:
            with quiet_casadi("throughput optimisation (relaxed)"):
                sol = relaxed(x0=np.concatenate([x0, np.zeros(ns)]), p=params,
                              lbx=np.concatenate([lbx, np.zeros(ns)]),
                              ubx=np.concatenate([ubx, np.full(ns, np.inf)]), lbg=lbg, ubg=ubg)
        finally:
            stats = relaxed.stats()
            self._relaxed_progress.stop(stats.get("return_status") if progress else None)
        violation = constraint_violation(np.array(sol["g"].full()).ravel(), lbg, ubg)
        if not is_accepted(stats.get("return_status", ""), violation):
            # the diagnosis itself failed: that is no proof of infeasibility
            raise SolverError(
                "the optimisation did not converge and the infeasibility diagnosis (the "
                f"relaxed problem) failed too: IPOPT {status}; relaxed problem "
                f"{stats.get('return_status')}; no steady state may exist inside the model's "
                f"domain (filling <= {MAX_FILLING}) within the decision bounds", status)
        xs = np.array(sol["x"].full()).ravel()
        slack = xs[-ns:]
        if np.all(slack <= SLACK_TOL):
            return
        dec = xs[:-ns]
        values = self._values(dec, params)
        g_spec = np.array(values[0].full()).ravel()
        p80 = np.array(values[5].full()).ravel()
        names, best = self._unmet(spec, r, slack, g_spec, p80)
        F = dec[self._n_balance] * self.feed_ref
        where = ", ".join(f"{k}: {v}" for k, v in best.items())
        raise InfeasibleSpec(
            f"infeasible specification: cannot meet {' and '.join(names)} within the bounds "
            f"(least violation reached: {where}, at feed {F:.4g} t/h)", status, names, best)

    def _unmet(self, spec, r, slack, g_spec, p80):
        """The specifications whose slack stays positive, with the best value reached."""
        names, best = [], {}
        for i, t in enumerate(spec.product):
            if slack[i] > SLACK_TOL:
                names.append(t.label)
                row = self.C if t.component is None else self._component(t.component, "")
                best[t.label] = (f"{100 * g_spec[i]:.3g} % passing {t.size_mm:g} mm, "
                                 f"P80 {p80[row]:.3g} mm")
        several = len(self.mills) > 1
        for j, row in enumerate(self.mills):
            i = PRODUCT_ROWS + j
            if slack[i] > SLACK_TOL:
                label = (f"net power of {row.name} " if several else "net power ") + \
                    f"<= {r.mill_power_max[j]:g} kW"
                names.append(label)
                best[label] = f"{g_spec[i] * row.installed_kw:.4g} kW"
        filled = [row for row in self.mills if row.has_filling]
        for j, row in enumerate(filled):
            i = PRODUCT_ROWS + len(self.mills) + j
            if slack[i] > SLACK_TOL:
                label = (f"filling of {row.name} " if several else "filling ") + \
                    f"<= {r.mill_filling_max[j]:g}"
                names.append(label)
                best[label] = f"filling {g_spec[i]:.4g}"
        return names, best

    # ------------------------------------------------------------------ result
    def _result(self, spec, r, xo, params, scale, lam_g, lam_x, status, iterations, t0):
        m, L = self.model, self.model.layout
        g_spec, obj_values, u, x, _z, _, p_opt = (np.array(v.full()).ravel()
                                                 for v in self._values(xo, params))
        # the steady state at the optimum, re-solved directly (Newton-polished, full report)
        ss = self.steady.solve(u, p_opt, guess=np.asarray(x))
        if spec.objective == "throughput":
            J = obj_values[0]
        elif spec.objective == "specific_energy":
            J = obj_values[-1]
        else:
            J = obj_values[1 + self._component(spec.objective.split(":", 1)[1], "objective")]
        rows = constraint_reports(self, spec, r, xo, lam_g, lam_x, ss, g_spec)
        self._check_spec_met(spec, r, ss)
        res = OptimisationResult(
            spec=spec, status=status, iterations=iterations,
            wall_s=time.perf_counter() - t0, objective=spec.objective,
            objective_value=float(J), objective_unit=r.objective_unit,
            feed_rate_tph=float(L.inputs.get(u, "feed_rate")),
            blend={c: float(v) for c, v in zip(m.components, L.inputs.get(u, "blend"))},
            speed_fraction=float(L.inputs.get(u, "speed")),
            water_tph=float(L.inputs.get(u, "water")), constraints=rows, steady_state=ss,
            _w=xo, _scale=scale,
            blend_bounds={c: (float(a), float(b))
                          for c, a, b in zip(m.components, r.blend_lo, r.blend_hi)})
        res.mill_speeds = {row.name: float(L.inputs.get(u, "unit_speed")[row.unit_index]
                                           if row.unit_index is not None
                                           else L.inputs.get(u, "speed"))
                           for row in self.mills}
        res.settings = {d.name: {"unit": d.unit, "kind": d.kind, "parameter": d.key,
                                 "value": float(v), "unit_of_value": d.unit_label}
                        for d, v in zip(self.decisions, self._settings_of(p_opt))}
        return res

    def _passing_slope(self, ss: SteadyState, t: ProductTarget) -> float:
        """d(passing fraction at size)/d(size) (1/mm) of the product at the optimum."""
        passing = ss.passing_percent(t.component) / 100.0
        lo_mm, hi_mm = self.model.sizes.sieves[-1], self.model.sizes.sieves[0]
        h = 1e-6
        a = max(t.size_mm * (1 - h), lo_mm)
        b = min(t.size_mm * (1 + h), hi_mm)
        return float((self.model.passing_at(passing, b) - self.model.passing_at(passing, a))
                     / (b - a))

    def _check_spec_met(self, spec, r, ss: SteadyState, tol: float = 1e-6):
        """The re-solved steady state must meet the spec: never report an optimum that does not."""
        bad = []
        for t in spec.product:
            got = self.model.passing_at(ss.passing_percent(t.component) / 100.0, t.size_mm)
            if got < t.percent / 100.0 - tol:
                bad.append(f"{t.label}: {100 * got:.4g} % passing")
        powers, fillings = mill_figures(ss)
        for row, power, limit in zip(self.mills, powers, r.mill_power_max):
            if power > limit * (1 + tol):
                bad.append(f"power of {row.name} {power:.5g} kW > {limit:g}")
        filled = [row for row in self.mills if row.has_filling]
        for row, limit in zip(filled, r.mill_filling_max):
            got = fillings[self.mills.index(row)]
            if got > limit + tol:
                bad.append(f"filling of {row.name} {got:.5g} > {limit:g}")
        if bad:
            raise SolverError("the optimiser's point does not meet the specification at the "
                              "re-solved steady state: " + "; ".join(bad), "spec_not_met")

    # ------------------------------------------------------------------ trade-off
    def sweep(self, spec: OptimisationSpec, *, p80_targets=None, share=None,
              product_index: int = 0, start=None, progress: bool = False) -> "TradeOff":
        """Warm-started sequence of optima: vs the P80 target, or vs one component's share.

        p80_targets: P80 limits (mm) replacing ``spec.product[product_index]`` (a P80 target of
            the blend is added if the spec has none).
        share: (component, fractions): that component's blend fraction fixed at each value.
        progress: print "sweep point i/n" and each solve's IPOPT iterations on stderr.
        Infeasible points are kept as such (with the reason), never as optima.
        """
        if (p80_targets is None) == (share is None):
            raise InputError("sweep: give either p80_targets or share")
        if p80_targets is not None:
            values = [float(v) for v in p80_targets]
            base = list(spec.product)
            comp = base[product_index].component if product_index < len(base) else None
            specs = []
            for v in values:
                prod = list(base)
                target = ProductTarget.p80(v, comp)
                if product_index < len(prod):
                    prod[product_index] = target
                else:
                    prod.append(target)
                specs.append(spec.with_(product=tuple(prod)))
            variable, unit = f"P80 target ({comp or 'blend'})", "mm"
        else:
            name, fractions = share
            self._component(name, "sweep share")
            values = [float(v) for v in fractions]
            specs = []
            for v in values:
                bb = dict(spec.blend_bounds)
                bb[name] = (v, v)
                specs.append(spec.with_(blend_bounds=bb))
            variable, unit = f"{name} share", "fraction"
        # continuation: from the value nearest the start outward, each solve warm-started
        # from its neighbour (a far jump in the target can cost IPOPT hundreds of iterations)
        order = np.argsort(values)
        centre = self._nearest(values, order, start, p80_targets is not None, share,
                               product_index)
        points = [None] * len(values)
        done = 0
        for branch in (order[centre:], order[:centre][::-1]):
            last = start
            for j in branch:
                done += 1
                if progress:
                    progress_line(f"sweep point {done}/{len(values)}: {variable} = "
                                  f"{values[j]:.4g} {unit}")
                try:
                    res = self.solve(specs[j], start=last, progress=progress)
                    points[j] = TradeOffPoint(values[j], res, "optimal", None)
                    last = res
                except InfeasibleSpec as exc:
                    points[j] = TradeOffPoint(values[j], None, "infeasible", str(exc))
                except InputError as exc:   # e.g. a share the other availability bounds exclude
                    points[j] = TradeOffPoint(values[j], None, "infeasible", str(exc))
                except SolverError as exc:   # kept as a failure, never as an optimum
                    points[j] = TradeOffPoint(values[j], None, "failed", str(exc))
        return TradeOff(variable, unit, spec, points)


    @staticmethod
    def _nearest(values, order, start, is_p80, share, product_index) -> int:
        """Position in ``order`` of the value closest to the start's own."""
        if not isinstance(start, OptimisationResult):
            return 0
        ref = None
        if is_p80:
            prod = [t for t in start.spec.product if t.kind == "p80"]
            ref = prod[min(product_index, len(prod) - 1)].size_mm if prod else None
        else:
            ref = start.blend.get(share[0])
        if ref is None:
            return 0
        sorted_values = np.asarray(values)[order]
        return int(np.argmin(np.abs(sorted_values - ref)))


def _project_blend(b0, lo, hi) -> np.ndarray:
    """Euclidean projection of a blend onto {lo <= b <= hi, sum b = 1} (bisection on shift)."""
    b0, lo, hi = (np.asarray(v, dtype=float) for v in (b0, lo, hi))
    a, b = -1.0 - np.max(np.abs(b0)), 1.0 + np.max(np.abs(b0))
    for _ in range(200):
        mid = 0.5 * (a + b)
        if np.clip(b0 + mid, lo, hi).sum() > 1.0:
            b = mid
        else:
            a = mid
    out = np.clip(b0 + 0.5 * (a + b), lo, hi)
    return out
