"""Steady state of the mill, solved directly (not by time stepping): by Newton's method on
the lifted system (:mod:`gtmms_casadi.steady_newton`, the default), IPOPT its fallback.

The steady state is the square nonlinear system

    xdot(x, z, u, p) = 0,   z - aggregates(x, u, p) = 0,   x >= 0, z >= 0,

in the state x (hold-ups, water) and the lifted aggregates z of the model's semi-explicit
DAE, solved first by Newton's method with the exact sparse Jacobian, a sparse LU and a projected
line search (:mod:`gtmms_casadi.steady_newton`; ``SteadyStateSolver(method="newton")``, the
default).  If Newton gives up, or its point is not an answer (beyond the filling cap, outside
the model's domain or the mill's volume, mass balance open), the same start goes to the
IPOPT path, and the result's ``method`` says so ("ipopt from the cold start (newton failed:
why)").  The IPOPT path (alone with ``method="ipopt"``, or when IPOPT options are given):
a feasibility NLP with a zero objective, CasADi's exact sparse Jacobian; the NLP is built
once per model, on first need, with the inputs u, the parameters p and the variable scaling
as NLP parameters, so repeated solves (other feed rates, blends, calibration parameters)
reuse the same solver.

Cold start: a physically reasoned initial guess, without time stepping.  Every term of the
balance is first order in the hold-up once the rates are known, and at fixed rates the
steady state of segment k is the lower-triangular linear system

    (diag(t + s) - b diag(s)) m_k = in_k,    in_1 = feed, in_k = t_{k-1} m_{k-1},

solved segment by segment (Whiten's perfect-mixing solution per segment).  A few damped
fixed-point sweeps (rates from the current guess, linear solve, repeat) give IPOPT a point
near the physical branch; the damping cancels the sweeps' gain in the transport exponent
(:func:`guess_damping`).  Warm start: pass a previous :class:`SteadyState` as ``guess``.
Fallback, only after a cold start that fails at every feed rate of the overload search (see
below): a simulation from the configured start (:data:`SIMULATION_START_H`) gives the start
point; ``SteadyState.method`` ("cold start", "warm start", "start from a 2 h simulation
(...)") says which path produced the answer.  Water fed without solids is refused
(:class:`InputError` naming ``feed.rate_tph``, :meth:`SteadyStateSolver._check_solids_feed`).

After IPOPT converges, a few Newton steps on the square system (exact sparse Jacobian)
polish the point to machine precision, so that mass balances close to ~1e-12; they are
accepted only if they reduce the residual and keep the point non-negative.

A solve that does not converge raises :class:`~gtmms_casadi.errors.SolverError` with IPOPT's
return status; an unconverged point is never returned as an answer.  IPOPT's
``Solved_To_Acceptable_Level`` is accepted only under the package's rule
(:mod:`gtmms_casadi.acceptance`: max scaled residual and relative mass balance <= 1e-8 after
the polish), and no converged point whose charge and slurry pool exceed the mill's volume is
an answer (rule 4); the report carries ``solver.max_residual``, ``solver.accepted_by`` and
``solver.method``.

Domain.  The charge filling J is kept below ``min(MAX_FILLING, 0.99 J_lim(speed))`` by one
inequality row, J_lim the power model's own limit at the solve's speed (Morrell's fitted
charge shape: 0.44 at 35 % of critical, 0.80 at 75 %); beyond it the model is NaN.

Failures in the mill's terms (:meth:`SteadyStateSolver.explain_failure`, on the failure path
only): a non-finite start point names the first NaN equation (family, component, segment,
size class) and the domain it left; a balance that closes only beyond the filling cap names
the filling reached and the domain; a mill that overloads (no balance up to the cap) is shown
by a warm-started bisection in feed rate (same water-to-solids ratio, at most
:data:`OVERLOAD_SEARCH_SOLVES` solves of at most 150 iterations) from a rate that solves: "at about X t/h the filling
reaches J = ...".  If no rate solves, that alone is not called an overload: the fallback's
simulation is the evidence (its hold-up still rising, or its own failure in the mill's terms).

CasADi's own warnings during the solves (e.g. "Failed to calculate multipliers" after a
failure) are captured by :func:`gtmms_casadi.quiet.quiet_casadi` and logged at DEBUG on the
"gtmms_casadi" logger; Ctrl-C stays a KeyboardInterrupt.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .acceptance import (ACCEPTABLE, ACCEPTABLE_MASS_BALANCE_TOL, ACCEPTABLE_RESIDUAL_TOL,
                         SUCCEEDED, accept, check_fits_in_mill)
from .errors import InputError, SolverError
from .mill import MillModel
from .quiet import quiet_casadi

#: IPOPT settings used for the steady state (exposed so benchmarks can print them).
DEFAULT_IPOPT_OPTIONS = {
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",
    "ipopt.tol": 1e-10,
    "ipopt.constr_viol_tol": 1e-9,
    "ipopt.max_iter": 500,
    "ipopt.mu_strategy": "adaptive",
    "ipopt.bound_relax_factor": 0.0,
    "print_time": False,
    "show_eval_warnings": False,
}

#: What the steady-state solver adds to :data:`DEFAULT_IPOPT_OPTIONS` (the shared options of
#: the package's NLPs): the steady state is a square system, so IPOPT's primal step solves
#: J dw = -g whatever the Hessian of the (zero) objective; a quasi-Newton Hessian costs no
#: iterations here and spares building the exact one (second derivatives of every breakage
#: matrix).  Optimisation and calibration, which have objectives, keep the exact Hessian.
SQUARE_SYSTEM_OPTIONS = {"ipopt.hessian_approximation": "limited-memory"}

from .steady_state_limits import (CIRCUIT_GUESS_SWEEPS, DIAGNOSIS_IPOPT_OPTIONS,  # noqa: F401
                                  DOMAIN_MARGIN, GUESS_DOMAIN_FRACTION, MAX_FILLING,
                                  OVERLOAD_SEARCH_SOLVES, OVERLOAD_STATUSES,
                                  SIMULATION_START_H, STILL_RISING)
from .steady_state_guess import SteadyStateGuess, guess_damping  # noqa: F401
from .steady_state_diagnosis import SteadyStateDiagnosis
from .steady_newton import LiftedSystem, newton_solve

#: The paths of :meth:`SteadyStateSolver.solve` (the ``method`` option of the solver).
METHODS = ("newton", "ipopt")

@dataclass
class SteadyState:
    """A converged steady state with named accessors (units in the names)."""

    model: MillModel
    x: np.ndarray
    z: np.ndarray
    u: np.ndarray
    p: np.ndarray
    status: str
    iterations: int
    wall_s: float
    residual: float
    outputs: dict = field(default_factory=dict)
    #: which clause of the acceptance rule accepted it ("" for an unaccepted point returned
    #: with ``raise_on_failure=False``); see :mod:`gtmms_casadi.acceptance`
    accepted_by: str = ""
    #: which path produced the point, never silent: "newton from the cold start" (the
    #: physically reasoned guess) or "... from the warm start" (a given guess); "ipopt from
    #: the cold start (newton failed: why)" when IPOPT answered after Newton gave up; "cold
    #: start" / "warm start" for a solver built with method="ipopt"; "start from a 2 h
    #: simulation (...)" when the cold start failed and a short simulation gave the start
    method: str = ""
    #: the solver that produced the point: "newton" or "ipopt"
    solver_name: str = "ipopt"
    #: Newton iterations spent (on the answer, or before the fallback to IPOPT)
    newton_iterations: int = 0

    # --- named accessors
    @property
    def components(self) -> list[str]:
        return self.model.components

    def holdup_t(self, component: str | None = None, segment: int | None = None) -> float:
        """Hold-up (t) of a component (or all) in a segment (or the whole mill)."""
        h = self.outputs["holdup_t"]
        h = np.atleast_2d(h)
        rows = slice(None) if component is None else self.model.layout.component_index(component)
        cols = slice(None) if segment is None else segment
        return float(np.sum(h[rows, cols]))

    def holdup_by_class_t(self, component: str, segment: int) -> np.ndarray:
        c = self.model.layout.component_index(component)
        return self.model.layout.holdup(self.x, c, segment).copy()

    def product_tph(self, component: str | None = None) -> np.ndarray:
        """Product (discharge) rate by size class (t/h), of a component or the blend."""
        pr = np.atleast_2d(self.outputs["product_tph"])
        if component is None:
            return pr.sum(axis=0)
        return pr[self.model.layout.component_index(component)]

    def _has_product(self, component: str | None) -> bool:
        return float(np.sum(self.product_tph(component))) > 1e-9

    def passing_percent(self, component: str | None = None) -> np.ndarray:
        """Product cumulative % passing each sieve, of a component or the blend (NaN if
        there is no product)."""
        ps = np.atleast_2d(self.outputs["passing"])
        row = len(self.components) if component is None else \
            self.model.layout.component_index(component)
        if not self._has_product(component):
            return np.full(self.model.sizes.n, np.nan)
        return 100.0 * ps[row]

    def p80_mm(self, component: str | None = None) -> float:
        """Product P80 (mm) of a component or the blend (NaN if there is no product)."""
        p = np.atleast_1d(self.outputs["p80_mm"])
        row = len(self.components) if component is None else \
            self.model.layout.component_index(component)
        return float(p[row]) if self._has_product(component) else float("nan")

    def contents_passing_percent(self, segment: int, component: str | None = None) -> np.ndarray:
        """Mill contents of a segment, cumulative % passing (a component or all)."""
        L = self.model.layout
        if component is None:
            m = sum(L.holdup(self.x, c, segment) for c in range(L.C))
        else:
            m = L.holdup(self.x, L.component_index(component), segment)
        if np.sum(m) <= 0:
            return np.zeros(self.model.sizes.n)
        return 100.0 * self.model.sizes.passing_from_retained(m)

    @property
    def power_kw(self) -> float:
        return float(self.outputs["power_kw"])

    @property
    def filling(self) -> float:
        return float(self.outputs["filling"])

    @property
    def feed_rate_tph(self) -> float:
        return float(self.model.layout.inputs.get(self.u, "feed_rate"))

    def feed_tph(self, component: str) -> np.ndarray:
        """Fresh feed of a component by class (t/h)."""
        c = self.model.layout.component_index(component)
        blend = self.model.layout.inputs.get(self.u, "blend")
        return self.feed_rate_tph * blend[c] * self.model.feed_retained[c]

    def mass_balance_relative_error(self) -> float:
        """max over components of |product - feed| / feed (totals, t/h)."""
        errs = []
        for c in self.components:
            f = float(np.sum(self.feed_tph(c)))
            pr = float(np.sum(self.product_tph(c)))
            if f > 0:
                errs.append(abs(pr - f) / f)
            else:
                errs.append(abs(pr))
        return max(errs) if errs else 0.0

    def report(self) -> dict:
        """Everything ``gtmms steady --json`` writes (JSON-ready).

        ``solver``: ``max_residual`` (max scaled residual of the balances after the polish;
        ``residual_max`` is the same number under its older name) and ``accepted_by`` (the
        clause of :mod:`gtmms_casadi.acceptance` that accepted the point);
        ``warnings``: plausibility warnings
        (:func:`gtmms_casadi.plausibility.plausibility_warnings`), not errors: a list of
        sentences, empty when nothing looks unusual.
        """
        return steady_state_report(self)

    def sensitivities(self, outputs=None, wrt=None):
        """Exact d outputs / d wrt at this steady state (implicit function theorem), as a
        :class:`~gtmms_casadi.sensitivity.Sensitivities`; names and defaults in
        :mod:`gtmms_casadi.sensitivity` (e.g. ``wrt=["feed_rate", "blend.silicate",
        "speed", "appearance.silicate.e_top_kwh_t"]``, ``outputs=["p80_mm.blend"]``)."""
        from .sensitivity import steady_state_sensitivities

        return steady_state_sensitivities(self, outputs, wrt)


def steady_state_report(ss: SteadyState) -> dict:
    from .plausibility import plausibility_warnings

    m = ss.model
    comps = m.components
    o = ss.outputs
    phi = np.atleast_2d(o["volumetric_fraction"])
    split = np.atleast_2d(o["energy_split"])
    adj = np.atleast_2d(o["adjustment_factor"])
    # mill-average in-mill volumetric fractions, energy split and adjustment: volume weighted
    vol = m.layout.lifted.get(ss.z, "component_volume")   # (C, K) m3, the model's own
    seg_w = vol.sum(axis=0) / max(vol.sum(), 1e-300)
    names = comps + (["media"] if m.has_balls else [])
    report = {
        "status": ss.status,
        "solver": {"name": ss.solver_name, "iterations": ss.iterations,
                   "newton_iterations": ss.newton_iterations, "wall_s": ss.wall_s,
                   "max_residual": ss.residual, "residual_max": ss.residual,
                   "accepted_by": ss.accepted_by, "method": ss.method,
                   "residual_tolerance": ACCEPTABLE_RESIDUAL_TOL},
        "config": m.config.name,
        "feed_rate_tph": ss.feed_rate_tph,
        "blend": {c: float(v) for c, v in zip(comps, m.layout.inputs.get(ss.u, "blend"))},
        "water_tph": float(m.layout.inputs.get(ss.u, "water")),
        "speed_fraction": float(m.layout.inputs.get(ss.u, "speed")),
        "power_kW": ss.power_kw,
        "installed_power_kW": m.config.mill.installed_power_kw,
        "specific_energy_kWh_per_t": float(o["specific_energy_kwh_t"]),
        "filling_fraction": ss.filling,
        "charge_density_t_per_m3": float(o["charge_density_t_m3"]),
        "pool_volume_m3": float(o["pool_volume_m3"]),
        "holdup_t": {**{c: ss.holdup_t(c) for c in comps}, "total": ss.holdup_t(),
                     "water": float(np.sum(o["water_t"]))},
        "holdup_by_segment_t": {c: [ss.holdup_t(c, k) for k in range(m.layout.K)] for c in comps},
        "volumetric_fraction_in_mill": {n: float(phi[j] @ seg_w) for j, n in enumerate(names)},
        "energy_split": {n: float(split[j] @ seg_w) for j, n in enumerate(names)},
        "adjustment_factor": {n: float(adj[j] @ seg_w) for j, n in enumerate(names)},
        "by_segment": {
            "volumetric_fraction": {n: phi[j].tolist() for j, n in enumerate(names)},
            "energy_split": {n: split[j].tolist() for j, n in enumerate(names)},
            "adjustment_factor": {n: adj[j].tolist() for j, n in enumerate(names)},
        },
        "product": {
            "sizes_mm": m.sizes.sieves.tolist(),
            "passing_percent": {**{c: ss.passing_percent(c).tolist() for c in comps},
                                "blend": ss.passing_percent().tolist()},
            "p80_mm": {**{c: ss.p80_mm(c) for c in comps}, "blend": ss.p80_mm()},
            "rate_tph": {**{c: float(np.sum(ss.product_tph(c))) for c in comps},
                         "blend": float(np.sum(ss.product_tph()))},
            "rate_by_class_tph": {c: ss.product_tph(c).tolist() for c in comps},
        },
        "mass_balance_relative_error": ss.mass_balance_relative_error(),
        "parameters": m.parameters.as_dict(ss.p),
        "warnings": plausibility_warnings(ss),
    }
    if m.is_circuit:
        from .units.flowsheet import stream_report

        report.update(stream_report(m.flowsheet, m.sizes, o))
        if m.flowsheet.sumps:
            vol = np.atleast_1d(o["sump_volume_m3"])
            report["sump_volume_m3"] = dict(zip(m.flowsheet.sumps, vol.tolist()))
            report["sump_level_m"] = {
                n: float(v / m.flowsheet.unit_parameters(n)["area_m2"])
                for n, v in zip(m.flowsheet.sumps, vol)}
        if m.mill_units:
            report.update(mills_report(ss, report))
    return report


def mills_report(ss: SteadyState, report: dict) -> dict:
    """A circuit with several mills: per mill (the configuration's own first) its kind, net
    power (kW, of the installed), filling, solids fed (t/h, fresh feed and recycles),
    specific energy (kWh/t of the solids fed and of the circuit's fresh feed), share of the
    circuit's energy and hold-up (t); the circuit's power and specific energy; the transfer
    size (T80, mm: P80 of what the primary circuit sends to the rest, :func:`transfer_streams`)
    and the circulating load of each circulating stream (its solids / fresh feed)."""
    from .plausibility import mill_type, mill_type_of, mill_unit_warnings
    from .units.flowsheet import numeric_streams

    m, o = ss.model, ss.outputs
    fs = m.flowsheet
    fresh = ss.feed_rate_tph
    power = np.atleast_1d(o["mill_power_kw"])
    total = float(power.sum())
    mills = {}
    for j, name in enumerate(m.mill_names):
        unit = m.mill_units[j - 1] if j else None
        kind = fs.graph.units[name].kind
        if unit is None:
            installed, mtype = m.config.mill.installed_power_kw, mill_type(m)
        else:
            installed = unit.installed_power_kw
            balls = unit.par["ball_filling"] if hasattr(unit, "par") else \
                unit.model.config.mill.ball_filling
            mtype = mill_type_of(balls)
        mills[name] = {
            "kind": kind, "type": mtype, "power_kW": float(power[j]),
            "installed_power_kW": float(installed),
            "filling_fraction": float(np.atleast_1d(o["mill_filling"])[j]),
            "solids_fed_tph": float(np.atleast_1d(o["mill_feed_tph"])[j]),
            "specific_energy_kWh_per_t": float(np.atleast_1d(o["mill_specific_energy_kwh_t"])[j]),
            "specific_energy_kWh_per_t_fresh_feed": float(power[j] / fresh) if fresh > 0
            else float("nan"),
            "energy_share": float(power[j] / total) if total > 0 else float("nan"),
            "holdup_t": float(np.atleast_1d(o["mill_holdup_t"])[j]),
        }
    streams = numeric_streams(fs, m.sizes, o)
    names = transfer_streams(fs)
    transfer = None
    if names:
        from .units.flowsheet import _sum

        joined = _sum([streams[n] for n in names])
        transfer = {"streams": names, "t80_mm": float(joined.p80_mm())
                    if float(joined.solids_tph()) > 0 else float("nan"),
                    "rate_tph": float(joined.solids_tph())}
    loads = {n: float(streams[n].solids_tph()) / fresh if fresh > 0 else float("nan")
             for n in fs.circulating}
    warnings = report.get("warnings", []) + mill_unit_warnings(mills)
    return {"mills": mills, "circuit_power_kW": total,
            "circuit_specific_energy_kWh_per_t": total / fresh if fresh > 0 else float("nan"),
            "transfer": transfer, "circulating_loads": loads, "warnings": warnings}


def transfer_streams(fs) -> list[str]:
    """The streams from the primary circuit (the configuration's own mill and the units of
    its recycle) to the other units: the transfer to the secondary circuit."""
    primary = {fs.mill}
    for r in fs.graph.recycles:
        if fs.mill in r.units:
            primary |= set(r.units)
    return [s.name for s in fs.graph.streams.values()
            if s.source is not None and s.source.unit in primary
            and s.target is not None and s.target.unit not in primary]


class SteadyStateSolver(SteadyStateGuess, SteadyStateDiagnosis):
    """Steady-state solver of one model, built once and reused: Newton on the lifted system
    (:mod:`gtmms_casadi.steady_newton`) with IPOPT as its fallback, or IPOPT alone.

    Parameters
    ----------
    model: the :class:`~gtmms_casadi.mill.MillModel`.
    ipopt_options: overrides of :data:`DEFAULT_IPOPT_OPTIONS` (CasADi nlpsol options).
    method: "newton" (Newton first, IPOPT from the same start if Newton fails, the result's
        ``method`` saying so) or "ipopt" (today's IPOPT path alone).  Default: "newton",
        or "ipopt" when ``ipopt_options`` are given (a caller who tunes IPOPT means IPOPT).
    """

    def __init__(self, model: MillModel, ipopt_options: dict | None = None,
                 method: str | None = None):
        if method is None:
            method = "ipopt" if ipopt_options else "newton"
        if method not in METHODS:
            raise InputError(f"steady-state method: {method!r} is not one of "
                             f"{', '.join(METHODS)}")
        self.method = method
        self.model = model
        L = model.layout
        nx, nz = L.state.size, L.lifted.size
        self.nx, self.nz = nx, nz
        t0 = time.perf_counter()
        self.system = LiftedSystem(model)
        self._residual, self._residual_jacobian = self.system.residual, self.system.jacobian
        # the circuit's other GTMMS mills are kept in their power models' domains too
        self._capped_units = [j for j, unit in enumerate(model.mill_units)
                              if hasattr(unit, "model")]
        self._n_balance = nx + nz
        self.options = {**DEFAULT_IPOPT_OPTIONS, **SQUARE_SYSTEM_OPTIONS, **(ipopt_options or {})}
        self._nlp = None
        self._solver = None
        self._quick_solver = None
        #: set by explain_failure when no feed rate of the overload search solved
        self._no_rate_context = None
        #: time (s) to build IPOPT's NLP, None until it is first needed (the Newton path
        #: needs it only for a fallback or a failure's diagnosis)
        self.nlpsol_build_s = None
        if method == "ipopt":
            self.solver  # noqa: B018 - built now, as the IPOPT path always did
        self.build_s = time.perf_counter() - t0

    def _build_nlp(self) -> tuple[dict, ca.Function]:
        """The feasibility NLP of the IPOPT path (module docstring): the scaled residual,
        the filling row of this mill and of the circuit's other GTMMS mills; and its
        constraint Jacobian ``nlp_jac_g`` from the model's structured Jacobian
        (:class:`~gtmms_casadi.steady_newton.LiftedSystem`), handed to IPOPT through
        nlpsol's function cache.  CasADi's own Jacobian of the NLP differentiates the
        residual's call by forward sweeps (the residual's custom Jacobian is not used
        there): about 3x slower on LKAB (``benchmarks/bench_steady.py`` times both), the
        same matrix (tests/test_steady_ipopt_jacobian.py)."""
        model, L, nx, nz = self.model, self.model.layout, self.nx, self.nz
        w_hat = ca.MX.sym("w", nx + nz)
        scale = ca.MX.sym("scale", nx + nz)
        u = ca.MX.sym("u", L.inputs.size)
        p = ca.MX.sym("p", len(model.parameters))
        w = scale * w_hat
        # rows scaled by the variable scale of their own state (units: 1/h) or aggregate
        g = self._residual(w, u, p) / scale
        # keep the charge inside the power model's domain: solids volume <= its value at
        # MAX_FILLING (a steady state beyond it is an overloaded mill, reported as failure)
        _, filling = model.lifted_power_and_filling(w[nx:])
        caps = [filling / MAX_FILLING]
        for j in self._capped_units:
            unit = model.mill_units[j]
            block = w[nx:][L.lifted.slice(f"unit:{unit.name}")]
            caps.append(unit.model.lifted_power_and_filling(block)[1] / MAX_FILLING)
        caps = ca.vertcat(*caps)
        jac_g = ca.vertcat(ca.diag(1.0 / scale) @ self.system.jacobian(w, u, p) @ ca.diag(scale),
                           ca.jacobian(caps, w_hat))
        g = ca.vertcat(g, caps)
        par = ca.vertcat(u, p, scale)
        nlp_jac_g = ca.Function("nlp_jac_g", [w_hat, par], [g, jac_g], ["x", "p"],
                                ["g", "jac_g_x"])
        return {"x": w_hat, "p": par, "f": 0, "g": g}, nlp_jac_g

    def _nlpsol(self, name: str, options: dict):
        """IPOPT on the steady-state NLP with its structured constraint Jacobian."""
        self._nlp = self._nlp or self._build_nlp()
        nlp, jac_g = self._nlp
        return ca.nlpsol(name, "ipopt", nlp, {**options, "cache": {"nlp_jac_g": jac_g}})

    @property
    def solver(self):
        """IPOPT's solver of the steady-state NLP, built on first use."""
        if self._solver is None:
            t1 = time.perf_counter()
            self._solver = self._nlpsol("steady_state", self.options)
            self.nlpsol_build_s = time.perf_counter() - t1
        return self._solver

    # ----------------------------------------------------------------- domain
    def filling_cap(self, u) -> float:
        """The filling cap of a solve at inputs ``u``: MAX_FILLING, or less where the power
        model's domain at the solve's speed ends sooner (module docstring)."""
        speed = float(self.model.layout.inputs.get(u, "speed"))
        return min(MAX_FILLING, DOMAIN_MARGIN * self.model.filling_limit(speed))

    def unit_filling_caps(self, u) -> list[float]:
        """The filling caps of the circuit's other GTMMS mills at their speeds in ``u``."""
        m = self.model
        speeds = m.layout.inputs.get(u, "unit_speed") if m.mill_units else ()
        return [min(MAX_FILLING, DOMAIN_MARGIN * m.mill_units[j].filling_limit(float(speeds[j])))
                for j in self._capped_units]

    def _cap_words(self, u) -> str:
        """The filling cap of a solve, in words."""
        m = self.model
        speed = float(m.layout.inputs.get(u, "speed"))
        cap = self.filling_cap(u)
        domain = m.filling_domain_description(speed)
        if cap >= MAX_FILLING:
            return f"the model's filling limit J <= {MAX_FILLING} ({domain})"
        return f"the charge-shape limit of the power model ({domain})"

    # ----------------------------------------------------------------- initial guess
    # ----------------------------------------------------------------- solve
    def solve(self, u=None, p=None, guess: "SteadyState | np.ndarray | None" = None,
              raise_on_failure: bool = True, diagnose: bool = True,
              _quick: bool = False) -> SteadyState:
        """Steady state at inputs ``u`` and parameters ``p`` (defaults from the config).

        ``guess``: a previous :class:`SteadyState` (warm start) or a state vector.
        Newton first (``method="newton"``, the default: :meth:`_newton`), IPOPT from the same
        start if Newton gives up (``method`` of the result says so and why).
        Raises :class:`SolverError` carrying IPOPT's status if it does not converge, or if
        it stops at the acceptable level without meeting the acceptance rule
        (:mod:`gtmms_casadi.acceptance`); ``raise_on_failure=False`` returns the point
        instead (``accepted_by`` empty).  ``diagnose``: explain a failure in the mill's
        terms (:meth:`explain_failure`, up to a few seconds of extra solves); callers that
        expect failures and handle them (bisections, back-offs) pass False.
        """
        m = self.model
        u, p = self._checked_inputs(u, p)
        t0 = time.perf_counter()
        start = "cold start" if guess is None else "warm start"
        x0, w0 = self._start_point(u, p, guess)
        method, newton_its = start, 0
        if self.method == "newton":
            ss, why, newton_its = self._newton(w0, u, p, start)
            if ss is not None:
                ss.wall_s = time.perf_counter() - t0
                return ss
            method = f"ipopt from the {start} (newton failed: {why})"
        cap = self.filling_cap(u)
        w, status, iterations, stats = self._ipopt(w0, u, p, cap, quick=_quick)
        w = self._polish(w, u, p)
        residual = float(np.max(np.abs(self._residual_scaled(w, u, p))))
        wall = time.perf_counter() - t0
        ss = SteadyState(model=m, x=w[:self.nx], z=w[self.nx:], u=u, p=p, status=status,
                         iterations=iterations, wall_s=wall, residual=residual,
                         method=method, solver_name="ipopt", newton_iterations=newton_its)
        if status not in (SUCCEEDED, ACCEPTABLE):
            if raise_on_failure:
                self._no_rate_context = self._mills_at_limit = None
                message = self.explain_failure(w0, w, u, p, status, iterations, residual,
                                               search=diagnose)
                message += self._mills_at_limit or self._mills_words(w[:self.nx], u, p)
                context = self._no_rate_context
                if diagnose and guess is None and context is not None:
                    # no feed rate at all solved from the cold start: not evidence of an
                    # overload; a short simulation either gives a start point or shows the
                    # load rising (or the integrator failing)
                    rescued, evidence = self._start_from_simulation(u, p, status)
                    if rescued is not None:
                        rescued.wall_s = time.perf_counter() - t0
                        return rescued
                    message = self._no_rate_message(context, evidence)
                raise SolverError(message, status, stats)
            ss.outputs = m.evaluate_outputs(ss.x, u, p)
            return ss
        return self._accepted(ss, status, stats, raise_on_failure)

    def _start_point(self, u, p, guess):
        """(x0, w0 = [x0; z0]) of a solve: the cold-start guess, a given state or a previous
        :class:`SteadyState`; raises :class:`SolverError` if it is not finite."""
        m = self.model
        if isinstance(guess, SteadyState):
            x0, z0 = guess.x.copy(), guess.z.copy()
        else:
            x0 = self.initial_guess(u, p) if guess is None else np.asarray(guess, dtype=float)
            z0 = np.array(m.aggregates(x0, u, p).full()).ravel()
        w0 = np.concatenate([x0, z0])
        if not np.all(np.isfinite(w0)):
            raise SolverError(self._nonfinite_message(x0, u, p, "the start point"),
                              "invalid_number_in_guess")
        return x0, w0

    def _newton(self, w0, u, p, start: str):
        """The Newton path (:mod:`gtmms_casadi.steady_newton`) from w0: (the accepted
        :class:`SteadyState`, "", iterations) or (None, why it gave up, iterations).  A
        converged point is an answer only inside the filling caps, inside the model's
        domain and the mill's volume, with its mass balance closed to
        ACCEPTABLE_MASS_BALANCE_TOL (:mod:`gtmms_casadi.acceptance`); otherwise the IPOPT
        path takes over from w0, as it would have without Newton."""
        m = self.model
        run = newton_solve(self.system, w0, u, p, self.scale_floor(u))
        if not run.converged:
            return None, f"{run.reason} after {run.iterations} iterations", run.iterations
        beyond = self._beyond_caps(run.w, u)
        if beyond:
            return None, f"it converged {beyond}", run.iterations
        ss = SteadyState(model=m, x=run.w[:self.nx], z=run.w[self.nx:], u=u, p=p,
                         status=SUCCEEDED, iterations=run.iterations, wall_s=0.0,
                         residual=run.residual, method=f"newton from the {start}",
                         solver_name="newton", newton_iterations=run.iterations)
        try:
            ss = self._accepted(ss, SUCCEEDED, {}, raise_on_failure=True)
        except SolverError as exc:
            return None, f"its point was refused: {exc.message}", run.iterations
        mb = ss.mass_balance_relative_error()
        if not mb <= ACCEPTABLE_MASS_BALANCE_TOL:
            return None, (f"its mass balance closes only to {mb:.3g} (relative), more than "
                          f"{ACCEPTABLE_MASS_BALANCE_TOL:g}"), run.iterations
        return ss, "", run.iterations

    def _beyond_caps(self, w, u) -> str:
        """Where a converged Newton point leaves the filling caps the IPOPT path imposes
        ("" if it does not): this mill's and the circuit's other GTMMS mills'."""
        m, L = self.model, self.model.layout
        fill, cap = m.filling_of(w[:self.nx]), self.filling_cap(u)
        if fill > cap * (1.0 + 1e-9):
            return f"at charge filling J = {fill:.3f}, beyond the cap J <= {cap:.3f}"
        z = w[self.nx:]
        for j, cap_j in zip(self._capped_units, self.unit_filling_caps(u)):
            unit = m.mill_units[j]
            block = z[L.lifted.slice(f"unit:{unit.name}")]
            fill_j = float(unit.model.lifted_power_and_filling(block)[1])
            if fill_j > cap_j * (1.0 + 1e-9):
                return (f"with mill {unit.name!r} at charge filling J = {fill_j:.3f}, beyond "
                        f"its cap J <= {cap_j:.3f}")
        return ""

    def _checked_inputs(self, u, p):
        """(u, p) as arrays, the config's where None; raises :class:`InputError` for inputs
        without a steady state to look for: non-finite numbers, parameters out of range, a
        speed at which the power model holds at no filling, water fed without solids
        (:meth:`_check_solids_feed`)."""
        m = self.model
        u = m.inputs() if u is None else np.asarray(u, dtype=float)
        p = m.parameter_values() if p is None else np.asarray(p, dtype=float)
        _check_finite(u, "inputs")
        _check_finite(p, "parameters")
        m.check_parameters(p)
        if not self.filling_cap(u) > 0.0:
            speed = float(m.layout.inputs.get(u, "speed"))
            raise InputError(f"speed {speed:g} (fraction of critical): the power model is not "
                             f"defined at any filling at this speed "
                             f"({m.filling_domain_description(speed)})")
        self._check_solids_feed(u, p)
        return u, p

    def _check_solids_feed(self, u, p) -> None:
        """Water fed without solids has no steady state in this model: the rate of passage
        between segments is k_T (M/M_ref)**alpha of the segment's *solids* hold-up M
        (docs/model.md, "Transport"), so with no solids fed the charge grinds out, the rate
        falls to ~k_T (1e-3 t / M_ref)**alpha and the water piles up without bound (it once
        "converged" to 321,277 t in a 165 m3 mill).  Refused (InputError naming
        ``feed.rate_tph``) for alpha > 0 and more than one segment; with no water as well
        the steady state is the empty mill, and with alpha = 0 (or one segment) the water
        passes at k_T (or through the grate) and the state is solved."""
        m = self.model
        L = m.layout
        F = float(L.inputs.get(u, "feed_rate"))
        W = float(L.inputs.get(u, "water"))
        alpha = self._transport_exponent(p)
        if F > 0 or W <= 0 or L.K < 2 or not alpha > 0:
            return
        raise InputError(
            f"feed.rate_tph = {F:g} t/h with water {W:.4g} t/h (feed.water_tph): no steady "
            f"state exists - with no solids fed the charge grinds out, and the rate of passage "
            f"between the {L.K} segments, k_T (M/M_ref)^alpha of the solids hold-up M "
            f"(transport.exponent alpha = {alpha:g} > 0), falls with it to nothing, so the "
            f"water has no way through the mill and fills it without bound; give a solids "
            f"feed rate > 0 (or no water), or follow the mill grinding out with gtmms simulate")

    def _accepted(self, ss: "SteadyState", status: str, stats: dict,
                  raise_on_failure: bool) -> "SteadyState":
        """A converged point through the acceptance rule (:mod:`gtmms_casadi.acceptance`):
        inside the model's domain, inside the mill's volume, converged to the residual.
        Raises :class:`SolverError`, or with ``raise_on_failure=False`` returns the point
        without ``accepted_by``."""
        m = self.model
        u, p = ss.u, ss.p
        what = (f"the steady state of {m.config.name} at "
                f"{float(m.layout.inputs.get(u, 'feed_rate')):.4g} t/h")
        try:
            m.check_domain(ss.x, u, p)
        except InputError as exc:
            raise SolverError(f"the steady state of {m.config.name} lies outside the "
                              f"model's domain: {exc}", "outside_model_domain") from None
        ss.outputs = m.evaluate_outputs(ss.x, u, p)
        try:
            check_fits_in_mill(ss.filling * m.mill_volume_m3,
                               float(ss.outputs["pool_volume_m3"]), m.mill_volume_m3,
                               what=what.replace("the steady state ", "", 1))
            acceptance = accept(status, ss.residual,
                                mass_balance=ss.mass_balance_relative_error(), what=what,
                                stats=stats)
        except SolverError:
            if raise_on_failure:
                raise
            return ss
        ss.accepted_by = acceptance.accepted_by
        return ss

    @property
    def quick_solver(self):
        """The same NLP with few iterations and a wall-time limit (DIAGNOSIS_IPOPT_OPTIONS),
        for the extra solves that explain a failure; built on first use (a few ms)."""
        if self._quick_solver is None:
            self._quick_solver = self._nlpsol("steady_state_diagnosis",
                                              {**self.options, **DIAGNOSIS_IPOPT_OPTIONS})
        return self._quick_solver

    def _ipopt(self, w0, u, p, cap: float, quick: bool = False):
        """One IPOPT call from w0 with the filling capped at ``cap``: (w, status, iterations,
        stats), w unscaled and not yet polished; ``quick``: with :attr:`quick_solver`."""
        scale = np.maximum(np.abs(w0), self.scale_floor(u))
        rows = len(self._capped_units)
        lbg = np.zeros(self._n_balance + 1 + rows)
        ubg = np.zeros(self._n_balance + 1 + rows)
        lbg[self._n_balance], ubg[self._n_balance] = 0.0, cap / MAX_FILLING
        for k, cap_u in enumerate(self.unit_filling_caps(u)):
            ubg[self._n_balance + 1 + k] = cap_u / MAX_FILLING
        args = dict(x0=w0 / scale, p=np.concatenate([u, p, scale]), lbx=0.0, ubx=np.inf,
                    lbg=lbg, ubg=ubg)
        solver = self.quick_solver if quick else self.solver
        with quiet_casadi("steady state"):
            sol = solver(**args)
        stats = solver.stats()
        status = stats.get("return_status", "unknown")
        iterations = int(stats.get("iter_count", -1))
        w = np.array(sol["x"].full()).ravel() * scale
        return w, status, iterations, stats

    # ----------------------------------------------------------------- failures
    def scale_floor(self, u) -> np.ndarray:
        """Smallest variable scale (1e-6 of the feed rate, t or t/h): keeps empty classes
        from getting a zero scale."""
        L = self.model.layout
        F = max(float(L.inputs.get(u, "feed_rate")), 1.0)
        floor = np.full(self.nx + self.nz, 1e-6 * F)
        return floor

    def _residual_scaled(self, w, u, p) -> np.ndarray:
        r = np.array(self._residual(w, u, p).full()).ravel()
        return r / np.maximum(np.abs(w), self.scale_floor(u))

    def _polish(self, w, u, p, steps: int = 4) -> np.ndarray:
        """Newton steps on the square system; kept only while they reduce the residual."""
        if not np.all(np.isfinite(w)):
            return w
        best = w
        best_r = np.max(np.abs(self._residual_scaled(w, u, p)))
        if not np.isfinite(best_r):
            return w
        for _ in range(steps):
            res = np.array(self._residual(best, u, p).full()).ravel()
            jac = sp.csc_matrix(self._residual_jacobian(best, u, p).sparse())
            with warnings.catch_warnings():
                warnings.simplefilter("error", spla.MatrixRankWarning)
                try:
                    step = spla.spsolve(jac, -res)
                except (RuntimeError, spla.MatrixRankWarning, ValueError):
                    break   # singular or non-finite: keep IPOPT's point
            trial = best + step
            if not np.all(np.isfinite(trial)) or np.min(trial) < -1e-9 * max(1.0, np.max(np.abs(best))):
                break
            trial = np.maximum(trial, 0.0)
            r = np.max(np.abs(self._residual_scaled(trial, u, p)))
            if not np.isfinite(r) or r >= best_r:
                break
            best, best_r = trial, r
        return best




def _check_finite(v, name):
    if not np.all(np.isfinite(v)):
        raise InputError(f"{name} contain NaN or infinity: {v}")


def solve_steady_state(model: MillModel, u=None, p=None, guess=None, **options) -> SteadyState:
    """One-off steady state (builds a :class:`SteadyStateSolver`; reuse that for many)."""
    return SteadyStateSolver(model, options or None).solve(u, p, guess)
