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

import casadi as ca
import numpy as np

from gtmms_casadi.acceptance import (
    ACCEPTABLE,
    SUCCEEDED,
    accept,
    constraint_violation,
)
from gtmms_casadi.errors import InputError, SolverError
from gtmms_casadi.mill import MillModel
from gtmms_casadi.quiet import IpoptProgress, quiet_casadi
from gtmms_casadi.steady_state import (
    DEFAULT_IPOPT_OPTIONS,
    MAX_FILLING,
    SteadyState,
    SteadyStateSolver,
)

from .circuit_decisions import (
    decided_parameters,
    free_variables,
    mill_power_and_filling,
    mill_rows,
    parameter_decisions,
)
from .marginal_values import ACTIVE_TOL, constraint_reports, mill_figures  # noqa: F401
from .optimisation_diagnosis import SLACK_TOL, InfeasibilityDiagnosis  # noqa: F401
from .optimisation_optimum import OptimumAnswer
from .optimisation_resolve import ENERGY_REF_KWH_T, SpecResolution, _Resolved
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
from .optimisation_start import StartPoint, _project_blend  # noqa: F401
from .optimisation_sweep import TradeOffSweeps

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
class ThroughputOptimiser(SpecResolution, StartPoint, InfeasibilityDiagnosis, OptimumAnswer,
                          TradeOffSweeps):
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

    def _power_and_filling(self, z):
        """The primary mill's net power (kW) and filling in the lifted aggregates z (the
        model's own closed form: in x the power is a nonlinear function of sums over every
        hold-up, with a dense Hessian; building the LKAB NLP took 21 s that way instead of
        ~1 s)."""
        return self.model.lifted_power_and_filling(z)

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
        spec = self._named_spec(OptimisationSpec() if spec is None else spec)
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
