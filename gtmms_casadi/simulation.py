"""Dynamic simulation of the mill with CasADi's SUNDIALS integrators.

The model's lifted semi-explicit DAE (``MillModel.dae``: alg = z - aggregates(x, u, p)) is
integrated by IDAS (variable-order BDF, sparse LU) with piecewise-constant inputs.  The
iteration matrix's blocks are the model's structured Jacobian (``MillModel.dae_jacobian``,
assembled from the rate terms, exact), not CasADi's automatic differentiation of the residual:
equal to rounding, and built in ~1 s where AD took ~9 s on LKAB
(benchmarks/bench_simulate.py).  Each stretch of constant inputs is integrated across all of its
output times in one IDAS call (IDAS steps past the output times and interpolates), so IDAS is
restarted only where an input changes.

Every start is consistent: z0 = aggregates(x0, u, p) solves the algebraic equations for any
x0.  From a loaded mill IDACalcIC adds dx/dt(0), and the first step is the one implicit
Euler's local error allows at the tolerance (:func:`first_step`: about half of a restart's
Jacobians went to IDAS doubling its own, much shorter, first step); from a (nearly) empty
mill, where its Newton iteration does not converge (the lifted Jacobian has entries of
~1e8 /h there), IDAS starts from dx/dt = 0 with a very short first step, whose implicit-Euler
corrector brings dx/dt to the model's value.  No substituted-ODE Jacobian (98 % dense) is
built on this path; CVODES on the substituted ODE (``MillModel.ode``) remains available as
``method="cvodes"``.

One fallback, and only one: from a loaded mill whose IDACalcIC does not converge (a mill
with little hold-up, above :data:`NEARLY_EMPTY_T`), the stretch is integrated again with
IDAS from the short first step.  Each such fallback is recorded (stretch, times, IDAS's
message) in :attr:`SimulationResult.integrator` and :attr:`Simulator.fallbacks`; IDAS is
never exchanged for CVODES.  Every other integrator failure is a
:class:`~gtmms_casadi.errors.SolverError` naming the time the integrator reached and what
failed; in :meth:`Simulator.run` it is a :class:`~gtmms_casadi.errors.SimulationFailed`
whose message gives the mill's state at the last output time before the failure (charge
filling and its trend, hold-up, feed rate, the power model's filling limit, and an overload
when the filling rises towards it) and which carries the trajectory up to that time as
``partial`` (a truncated :class:`SimulationResult`) and the time reached as ``t_failed_h``.
Ctrl-C during an integrator call is a KeyboardInterrupt (:mod:`gtmms_casadi.interrupt`),
never a failed integration and never a reason to fall back.

The DAE is written over a normalised interval [0, 1] with the interval length as a
parameter, so one set of CasADi functions (residual, Jacobian, quadrature) is built per
model and shared by its simulators and the integrators of every output grid (through
CasADi's function cache): a new grid or tolerance costs no symbolic differentiation.

Cumulative product per component is integrated alongside (quadratures), so the balance
hold-up(t) - hold-up(0) = feed in - product out can be checked to integrator tolerance at
every output time (:meth:`SimulationResult.mass_balance_error`).

The paper's start-up case is an empty mill with the feed stepped from 0 to 453 t/h:
``Simulator(model).run(hours=..., x0=None)`` with the configured inputs.
"""

from __future__ import annotations

import io
import re
import sys
import threading
import time
import weakref
from contextlib import contextmanager
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
from tqdm import tqdm

from .errors import InputError, SimulationFailed, SolverError
from .interrupt import interruptible, raise_if_interrupted
from .jit import compiled_function
from .mill import MillModel
from .steady_state_limits import MAX_FILLING

DEFAULT_INTEGRATOR_OPTIONS = {"abstol": 1e-9, "reltol": 1e-9, "max_num_steps": 100000}

#: What each method relies on; every entry can be overridden by the user's options.
METHOD_DEFAULTS = {
    # sparse LU of the iteration matrix (the lifted DAE's has ~2 % non-zeros)
    "idas": {"linear_solver": "csparse", "disable_internal_warnings": True,
             # CasADi starts IDAS with dz/dt = 0, so the predictor of z is off by h dz/dt;
             # z is a function of x, and the error test on x is the one that matters
             "suppress_algebraic": True},
    "cvodes": {"linear_solver": "csparse"},
}

#: How IDAS starts, by the hold-up of the initial state.  z0 = aggregates(x0) is consistent
#: for any x0; dx/dt(0) is what differs.  From a loaded mill IDACalcIC computes it (one
#: Newton iteration) and the first step is implicit Euler's for the tolerance
#: (:func:`first_step`; IDAS's own is far shorter).  From a (nearly) empty mill IDACalcIC
#: does not converge (Jacobian entries ~1e8 /h), so IDAS starts from dx/dt = 0 with a first
#: step short enough that its implicit-Euler corrector makes dx/dt consistent.
IDAS_STARTS = {
    "calc_ic": {"calc_ic": True},
    "short_first_step": {"calc_ic": False},
}
#: From a loaded mill (calc_ic), the first step is the one whose implicit-Euler local error
#: h^2/2 |d2x/dt2| is this fraction of the error test's bound (:func:`first_step`), rounded
#: down to a half decade so that a few integrators serve every start (each is cached).
FIRST_STEP_SAFETY = 0.25
#: Half decades per decade of the first-step buckets (:func:`first_step`).
FIRST_STEP_BUCKETS_PER_DECADE = 2
#: Below this solids hold-up (t) a start is "short_first_step".
NEARLY_EMPTY_T = 1e-2
#: The short first step as a fraction of abstol x the integration interval: its error
#: estimate is h |dx/dt(0)|, below abstol for |dx/dt(0)| x interval up to 1e4 t.  A longer
#: step is shortened by IDAS's error test; a shorter one costs one step per doubling.
FIRST_STEP_PER_ABSTOL = 1e-4

#: Integrators kept per simulator, one per normalised output grid (uniform grids share one).
MAX_CACHED_GRIDS = 16

#: jit=True: functions compiled by gcc (the Jacobian is not: its C code is several times
#: larger and gcc ran out of 6 GB on the 294-state model's); see :mod:`gtmms_casadi.jit`.
JIT_FUNCTIONS = ("daeF", "quadF")

#: IDAS/CVODES return flags, in engineering terms.
FAILURE_MEANING = {
    "TOO_MUCH_WORK": "took more than max_num_steps steps",
    "ERR_FAIL": "its error test failed repeatedly (the state changes faster than the "
                "tolerances can follow: a stiff start, a discontinuity or a blow-up)",
    "CONV_FAIL": "its Newton iteration did not converge",
    "LSETUP_FAIL": "could not factorise the iteration matrix",
    "LSOLVE_FAIL": "could not solve with the iteration matrix",
    "RES_FAIL": "the model gave NaN or Inf (outside its domain)",
    "RHSFUNC_FAIL": "the model gave NaN or Inf (outside its domain)",
    "TOO_CLOSE": "the interval is too short",
    "NONE": "the model's product quadrature gave NaN or Inf",
}

#: A progress bar redraws at most this often (s): cheap even on a pipe.
PROGRESS_MININTERVAL_S = 0.5


class InputProfile:
    """Piecewise-constant inputs: a base input vector and steps at given times (h).

    ``InputProfile(model.inputs(), steps=[(2.0, {"feed_rate": 500.0})])`` holds the inputs
    and changes the feed rate to 500 t/h at t = 2 h.  Step values are given by input name
    (``feed_rate``, ``water``, ``speed``, ``blend`` as a dict by component) and validated
    through :meth:`MillModel.inputs`.
    """

    def __init__(self, model: MillModel, base: np.ndarray | None = None,
                 steps: list[tuple[float, dict]] | None = None):
        self.model = model
        self.base = model.inputs() if base is None else np.asarray(base, dtype=float)
        if self.base.size != model.layout.inputs.size or not np.all(np.isfinite(self.base)):
            raise InputError(f"input vector must hold {model.layout.inputs.size} finite values")
        self.changes: list[tuple[float, np.ndarray]] = []
        current = self._as_kwargs(self.base)
        for t, values in sorted(steps or [], key=lambda s: s[0]):
            if not np.isfinite(t) or t < 0:
                raise InputError(f"input step time must be >= 0 h, got {t}")
            unknown = set(values) - {"feed_rate", "water", "speed", "blend"}
            if unknown:
                raise InputError(f"input step at {t} h: unknown input(s) {sorted(unknown)}")
            current = {**current, **values}
            self.changes.append((float(t), model.inputs(**current)))

    def _as_kwargs(self, u) -> dict:
        L = self.model.layout
        return {"feed_rate": float(L.inputs.get(u, "feed_rate")),
                "water": float(L.inputs.get(u, "water")),
                "speed": float(L.inputs.get(u, "speed")),
                "blend": dict(zip(self.model.components, L.inputs.get(u, "blend").tolist()))}

    def at(self, t: float) -> np.ndarray:
        """The input vector in force at time t (h): a step at t is in force from t on."""
        u = self.base
        for tc, uc in self.changes:
            if t >= tc - 1e-12:
                u = uc
        return u

    def change_times(self) -> list[float]:
        return [t for t, _ in self.changes]


@dataclass
class SimulationResult:
    """Trajectories on the output grid, with named accessors (units in the names)."""

    model: MillModel
    t_h: np.ndarray
    x: np.ndarray            # (N, nx)
    u: np.ndarray            # (N, nu): input in force from t[i] on
    p: np.ndarray
    cumulative_product_t: np.ndarray   # (N, C)
    cumulative_feed_t: np.ndarray      # (N, C)
    outputs: dict = field(default_factory=dict)
    wall_s: float = 0.0
    #: the integrator of the run: {"name": the method, "stretches": [per stretch of constant
    #: inputs: t_start_h, t_end_h, name (the plugin used), start (how IDAS started)],
    #: "fallbacks": [per stretch IDAS had to restart: t_start_h, t_end_h, from, to, status,
    #: reason, message]} (see :meth:`Simulator.run`)
    integrator: dict = field(default_factory=dict)

    @property
    def final_state(self) -> np.ndarray:
        return self.x[-1].copy()

    def holdup_t(self, component: str | None = None) -> np.ndarray:
        """Mill hold-up (t) over time, of one component or all solids."""
        h = self.outputs["holdup_t"]  # (N, C, K)
        if component is None:
            return h.sum(axis=(1, 2))
        return h[:, self.model.layout.component_index(component)].sum(axis=1)

    @property
    def power_kw(self) -> np.ndarray:
        return self.outputs["power_kw"]

    @property
    def filling(self) -> np.ndarray:
        return self.outputs["filling"]

    @property
    def feed_rate_tph(self) -> np.ndarray:
        return self.u[:, self.model.layout.inputs.slice("feed_rate")].ravel()

    def p80_mm(self, component: str | None = None) -> np.ndarray:
        """Product P80 (mm) over time, of a component or the blend (NaN while no product)."""
        row = len(self.model.components) if component is None else \
            self.model.layout.component_index(component)
        p80 = self.outputs["p80_mm"][:, row].copy()
        prod = self.outputs["product_tph"].sum(axis=2)
        flowing = prod.sum(axis=1) if component is None else prod[:, row]
        p80[flowing <= 1e-9] = np.nan
        return p80

    def product_tph(self, component: str | None = None) -> np.ndarray:
        prod = self.outputs["product_tph"].sum(axis=2)   # (N, C)
        if component is None:
            return prod.sum(axis=1)
        return prod[:, self.model.layout.component_index(component)]

    def solids_held_t(self) -> np.ndarray:
        """Solids held (t) by component over time, (N, C): the mill, a circuit's sumps and
        its other mills."""
        h = self.outputs["holdup_t"].sum(axis=2)          # (N, C)
        L = self.model.layout
        if "sump_solids" in L.state:
            # a circuit's sumps hold solids too
            h = h + self.x[:, L.state.slice("sump_solids")].reshape(
                len(self.t_h), L.S, L.C, L.n).sum(axis=(1, 3))
        for name in L.units:
            # the circuit's other mills hold solids too (by component: their states)
            h = h + _unit_holdup_by_component(self.model, self.x, name)
        return h

    def mass_balance_error(self) -> float:
        """max over time and components of |dHold - (in - out)| / max(total fed, 1 t)."""
        h = self.solids_held_t()
        change = h - h[0]
        net = self.cumulative_feed_t - self.cumulative_product_t
        scale = max(float(np.max(self.cumulative_feed_t)), 1.0)
        return float(np.max(np.abs(change - net)) / scale)

    def report(self) -> dict:
        comps = self.model.components
        return {
            "config": self.model.config.name,
            "t_h": self.t_h.tolist(),
            "feed_rate_tph": self.feed_rate_tph.tolist(),
            "holdup_t": {**{c: self.holdup_t(c).tolist() for c in comps},
                         "total": self.holdup_t().tolist()},
            "power_kW": self.power_kw.tolist(),
            "filling_fraction": self.filling.tolist(),
            "product_tph": {c: self.product_tph(c).tolist() for c in comps},
            "p80_mm": {**{c: _nan_to_none(self.p80_mm(c)) for c in comps},
                       "blend": _nan_to_none(self.p80_mm())},
            "mass_balance_relative_error": self.mass_balance_error(),
            "final_state": {
                "holdup_t": {c: self.model.layout.holdup_array(self.final_state)[i].tolist()
                             for i, c in enumerate(comps)},
                "water_t": self.model.layout.water_array(self.final_state).tolist(),
            },
            **self.circuit_trends(),
            "wall_s": self.wall_s,
            "integrator": {"name": self.integrator.get("name"),
                           "stretches": [dict(r) for r in self.integrator.get("stretches", [])],
                           "fallbacks": [dict(r) for r in self.integrator.get("fallbacks", [])]},
        }


    def circuit_trends(self) -> dict:
        """A circuit's trends: circulating load, stream solids (t/h) and sump volumes (m3)."""
        m = self.model
        if not m.is_circuit:
            return {}
        fs, C = m.flowsheet, m.layout.C
        solids = self.outputs["stream_solids_tph"].sum(axis=2)       # (N, streams * C)
        out = {"circulating_load": _nan_to_none(self.outputs["circulating_load"]),
               "stream_solids_tph": {name: solids[:, k * C:(k + 1) * C].sum(axis=1).tolist()
                                     for k, name in enumerate(fs.stream_names)}}
        if fs.sumps:
            vol = np.atleast_2d(self.outputs["sump_volume_m3"].T).T
            out["sump_volume_m3"] = {n: vol[:, j].tolist() for j, n in enumerate(fs.sumps)}
        if m.mill_units:
            # trends per mill: power (kW), filling, hold-up (t), solids fed (t/h)
            out["mills"] = {
                name: {key: np.atleast_2d(self.outputs[f"mill_{key}"].T).T[:, j].tolist()
                       for key in ("power_kw", "filling", "holdup_t", "feed_tph")}
                for j, name in enumerate(m.mill_names)}
        return out


def _unit_holdup_by_component(model, x, name) -> np.ndarray:
    """Solids held (t) by component of the other mill ``name`` over time (N, C)."""
    L = model.layout
    unit = next(u for u in model.mill_units if u.name == name)
    block = np.atleast_2d(x)[:, L.state.slice(f"unit:{name}")]
    if hasattr(unit, "model"):
        inner = unit.model.layout
        return block[:, inner.state.slice("holdup")].reshape(
            block.shape[0], inner.C, inner.K, inner.n).sum(axis=(2, 3))
    return block[:, :L.C * L.n].reshape(block.shape[0], L.C, L.n).sum(axis=2)


def _nan_to_none(a):
    return [None if not np.isfinite(v) else float(v) for v in a]


#: Symbolic DAE and CasADi functions per model and method, shared by its simulators.
_SHARED: "weakref.WeakKeyDictionary[MillModel, dict]" = weakref.WeakKeyDictionary()
#: Integrator options that change how CasADi builds the functions (not shared then).
_FUNCTION_OPTION_PREFIXES = ("jit", "compiler", "common_options", "specific_options", "expand",
                             "postpone_expand", "cache")


def _symbolic_dae(model: MillModel, method: str) -> dict:
    """The model over the normalised interval [0, 1] for casadi.integrator: p = [u; p; dt],
    dt the interval length (h); quadrature: product by component (t)."""
    L = model.layout
    x = ca.SX.sym("x", L.state.size)
    u = ca.SX.sym("u", L.inputs.size)
    p = ca.SX.sym("p", len(model.parameters))
    dt = ca.SX.sym("dt")
    out = model.outputs(x, u, p)
    quad = dt * ca.sum2(out[model.output_names.index("product_tph")])
    par = ca.vertcat(u, p, dt)
    if method == "cvodes":
        return {"x": x, "p": par, "ode": ca.cse(dt * model.ode(x, u, p)), "quad": quad}
    z = ca.SX.sym("z", L.lifted.size)
    xdot, alg = model.dae(x, z, u, p)
    # common sub-expressions of the model's graph evaluated once: the residual is what IDAS
    # evaluates at every Newton iteration
    res = ca.cse(ca.vertcat(dt * xdot, alg))
    return {"x": x, "z": z, "p": par, "ode": res[:x.numel()], "alg": res[x.numel():],
            "quad": quad}


def _structured_jacobian(model: MillModel, dae: dict) -> ca.Function:
    """IDAS's Jacobian function ``jacF`` of the normalised DAE of :func:`_symbolic_dae`:
    (t, x, z, p = [u; p; dt], u) -> (d ode/dx, d alg/dx, d ode/dz, d alg/dz), with
    ode = dt xdot, from the model's structured Jacobian (:attr:`MillModel.dae_jacobian`,
    exact: the balance is linear in the hold-ups once z is known).

    Handed to ``casadi.integrator`` through its function cache, so CasADi does not
    differentiate the residual itself: that AD took ~9 s of the simulator's ~11 s build on
    the 294-state LKAB model and ~13 s on the SABC circuit, this ~1 s (shared with the
    steady state, which builds the same function).  Names, inputs and output order are
    those of the ``jacF`` CasADi would build; the sparsity is the structured one's."""
    L = model.layout
    nu, npar = L.inputs.size, len(model.parameters)
    par = dae["p"]
    u, p, dt = par[:nu], par[nu:nu + npar], par[nu + npar]
    xdot_x, xdot_z, alg_x, alg_z = model.dae_jacobian(dae["x"], dae["z"], u, p)
    return ca.Function("jacF", [ca.SX.sym("t", 0, 1), dae["x"], dae["z"], par,
                                ca.SX.sym("u", 0, 1)],
                       [dt * xdot_x, alg_x, dt * xdot_z, alg_z],
                       ["t", "x", "z", "p", "u"],
                       ["jac_ode_x", "jac_alg_x", "jac_ode_z", "jac_alg_z"])


class _Engine:
    """One SUNDIALS integrator plugin over the normalised interval [0, 1], for any grid.

    ``starts`` maps a way of starting (see :data:`IDAS_STARTS`) to its integrator options.
    The first integrator built (first start, over [0, 1]) creates the residual and
    quadrature functions (the Jacobian, :func:`_structured_jacobian`, is handed in through
    ``functions``); the integrators of other starts and output grids reuse them through
    CasADi's ``cache`` option, so a new grid costs no symbolic differentiation.
    """

    def __init__(self, plugin: str, dae: dict, starts: dict[str, dict], user_options: dict,
                 functions: dict | None = None):
        self.plugin = plugin
        self.dae = dae
        self.starts = starts
        self.grids: dict = {}
        start = next(iter(starts))
        opts = starts[start] if functions is None else {**starts[start], "cache": functions}
        try:
            with interruptible(f"building the {plugin.upper()} integrator"):
                first = ca.integrator(f"mill_{plugin}_step", plugin, dae, 0.0, [1.0], opts)
        except RuntimeError as exc:
            raise _option_error(exc, plugin, user_options) from exc
        self.functions = {name: first.get_function(name) for name in first.get_function()
                          if name != "dae"}   # "dae" is the oracle itself, not a cached function
        self.grids[(start, None, "uniform", 1)] = first

    def integrator(self, start: str, tau: np.ndarray, step0: float | None = None):
        """The integrator with outputs at normalised times tau (increasing, tau[-1] = 1);
        ``step0``: its first step (normalised), default the start's."""
        n = tau.size
        uniform = np.allclose(tau, np.arange(1, n + 1) / n, rtol=0.0, atol=1e-12)
        key = (start, step0, "uniform", n) if uniform else (start, step0, *tau.tolist())
        f = self.grids.get(key)
        if f is None:
            grid = np.arange(1, n + 1) / n if uniform else tau.copy()
            grid[-1] = 1.0
            opts = {**self.starts[start], "cache": self.functions}
            if step0 is not None:
                opts["step0"] = step0
            with interruptible(f"building the {self.plugin.upper()} integrator"):
                f = ca.integrator(f"mill_{self.plugin}_{start}_{n}", self.plugin, self.dae,
                                  0.0, grid.tolist(), opts)
            if len(self.grids) >= MAX_CACHED_GRIDS:   # forget the grid used longest ago
                del self.grids[next(iter(self.grids))]
            self.grids[key] = f
        else:   # most recently used last
            self.grids[key] = self.grids.pop(key)
        return f


def first_step(dae_f: ca.Function, model: MillModel, x0, z0, u, p, span_h: float,
               tau_max: float, options: dict) -> float | None:
    """IDAS's first step from a loaded mill (normalised time), or None to leave it to IDAS.

    IDAS starts at order 1 with h0 = 0.5 / |dx/dt|_w (the WRMS norm of its error test,
    weights 1 / (reltol |x| + abstol)): a step over which the state moves half the
    tolerance, far shorter than the implicit-Euler step the error test would accept, so
    IDAS spends its first dozen steps and Jacobians doubling h (on LKAB at 1e-7 over a
    5-min control sample, 15 Jacobians of 30 steps).  The first step is set instead from the
    local error of implicit Euler, h^2/2 |d2x/dt2|_w = :data:`FIRST_STEP_SAFETY` (the
    second-derivative starting step of Hairer, Norsett and Wanner, Solving Ordinary
    Differential Equations I, 2nd ed., Springer 1993, sec. II.4), with d2x/dt2 = J dx/dt by
    one directional difference of the residual ``dae_f`` (CasADi's ``daeF`` of the
    normalised DAE over ``span_h`` hours: its ode output is dx/dtau).  The step is rounded
    down to a half decade (a few integrators, each built once, serve every start), kept
    within the first output time ``tau_max``, and never shorter than IDAS's own (None:
    IDAS's own is longer, or the residual is not finite there; IDAS then starts as it
    would and reports what fails).  Its error test still decides every step, this one
    included."""
    par = np.concatenate([u, p, [span_h]])
    rtol, atol = float(options.get("reltol", 1e-9)), float(options.get("abstol", 1e-9))
    weights = 1.0 / (rtol * np.abs(x0) + atol)

    def rate(x, z):
        return np.asarray(dae_f(x=x, z=z, p=par)["ode"], dtype=float).ravel()

    def wrms(v):
        return float(np.sqrt(np.mean((v * weights) ** 2)))

    xdot = rate(x0, z0)
    speed = float(np.max(np.abs(xdot))) if xdot.size else 0.0
    if not (np.all(np.isfinite(xdot)) and speed > 0.0):
        return None
    d = 1e-7 * max(float(np.max(np.abs(x0))), 1.0) / speed
    x1 = x0 + d * xdot
    xddot = (rate(x1, np.asarray(model.aggregates(x1, u, p), dtype=float).ravel()) - xdot) / d
    curvature = wrms(xddot)
    if not np.isfinite(curvature):
        return None
    h = np.sqrt(2.0 * FIRST_STEP_SAFETY / curvature) if curvature > 0.0 else np.inf
    h = min(h, float(tau_max))
    k = np.floor(FIRST_STEP_BUCKETS_PER_DECADE * np.log10(h))
    h = 10.0 ** (k / FIRST_STEP_BUCKETS_PER_DECADE)
    return float(h) if h > 0.5 / wrms(xdot) else None


def _option_error(exc: RuntimeError, plugin: str, user_options: dict) -> Exception:
    """The CasADi error of building an integrator as an InputError naming the option."""
    msg = str(exc)
    unknown = re.search(r"Unknown option: (\w+)", msg)
    if unknown:
        return InputError(f"integrator option {unknown.group(1)!r} is not an option of CasADi's "
                          f"{plugin} integrator (see casadi.doc_integrator({plugin!r}))")
    lib = re.search(r"Cannot load shared library 'libcasadi_(\w+?)_(\w+)\.so'", msg)
    if lib:
        kind = {"linsol": "linear solver", "integrator": "integrator"}.get(lib.group(1), "plugin")
        named = [k for k, v in user_options.items() if v == lib.group(2)]
        return InputError(f"integrator option {named[0] if named else 'linear_solver'!r}: "
                          f"CasADi has no {kind} {lib.group(2)!r} on this machine")
    if user_options:
        reason = [ln for ln in msg.splitlines() if ln.strip()][-1]
        return InputError(f"integrator options {sorted(user_options)} rejected by CasADi's "
                          f"{plugin}: {reason}")
    return exc


class Simulator:
    """SUNDIALS simulator of one model, built once and reused for any grid and inputs.

    method ``"idas"`` (default) integrates the model's lifted semi-explicit DAE with IDAS and
    a sparse direct solver: its Jacobian has ~13x fewer non-zeros than the substituted ODE's
    (85,211 against 6,511 on LKAB), and it starts from an empty mill (see the module docstring).
    ``method="cvodes"`` uses CVODES on the substituted ODE throughout (dense Jacobian: slow
    to build).

    integrator_options: passed to ``casadi.integrator`` and overriding every default
    (:data:`DEFAULT_INTEGRATOR_OPTIONS`, :data:`METHOD_DEFAULTS`, :data:`IDAS_STARTS`, the
    first step ``step0`` of :data:`FIRST_STEP_PER_ABSTOL`); times in them are fractions of
    the integrated interval.

    jit: evaluate the residual and quadrature as C compiled by gcc (:data:`JIT_FUNCTIONS`),
    kept in :data:`gtmms_casadi.jit.JIT_CACHE_DIR` for later runs.  Off by default: on the
    294-state LKAB model it makes a start-up ~1.4x faster (0.55 -> 0.41 s CPU) for ~10-30 s
    of compiling, paid back after ~30 start-ups (``benchmarks/bench_simulate.py``).
    """

    def __init__(self, model: MillModel, integrator_options: dict | None = None,
                 method: str = "idas", jit: bool = False):
        if method not in ("idas", "cvodes"):
            raise InputError(f"integrator method must be 'idas' or 'cvodes', got {method!r}")
        if integrator_options is not None and not isinstance(integrator_options, dict):
            raise InputError("integrator_options must be a dict of casadi.integrator options")
        self.model = model
        self.method = method
        self.jit = bool(jit)
        #: jit=True: per compiled function its library path, gcc time (s) and whether it came
        #: from the cache (compile_s then as recorded when it was compiled)
        self.jit_libraries: list[dict] = []
        self._user_options = dict(integrator_options or {})
        self._cvodes: _Engine | None = None
        self._idas: _Engine | None = None
        #: starts from a loaded mill where IDACalcIC failed and the short first step was used
        self.short_starts = 0
        #: every such fallback of this simulator (:meth:`run` and :meth:`step`), as recorded
        #: in :attr:`SimulationResult.integrator`; times are those of the call (a step's
        #: from 0)
        self.fallbacks: list[dict] = []
        #: IDAS's Jacobian: "structured" (:func:`_structured_jacobian`, the default) or
        #: "casadi_ad" (CasADi differentiates the residual: options that change how CasADi
        #: builds functions, e.g. ``common_options``); "casadi_ad" for CVODES
        self.jacobian = "casadi_ad"
        #: SUNDIALS statistics of the last integrator call (steps, evaluations, wall times)
        self.last_stats: dict = {}
        #: the last integration (a stretch of :meth:`run`, or a :meth:`step`): t_start_h,
        #: t_end_h, name (plugin), start (how IDAS started), fallback (None or its record)
        self.last_integration: dict = {}
        t0 = time.perf_counter()
        if method == "idas":
            self._idas = self._build("idas")
        else:
            self._build_cvodes()
        self.options = next(iter(self._engine().starts.values()))
        self.build_s = time.perf_counter() - t0

    def _starts(self, method: str) -> dict[str, dict]:
        """Integrator options by way of starting (first: the one that starts from anything)."""
        base = {**DEFAULT_INTEGRATOR_OPTIONS, **METHOD_DEFAULTS[method]}
        if method == "cvodes":
            return {"ode": {**base, **self._user_options}}
        try:
            atol = float(self._user_options.get("abstol", base["abstol"]))
        except (TypeError, ValueError):
            raise InputError(f"integrator option 'abstol' must be a number (t), got "
                             f"{self._user_options['abstol']!r}") from None
        short = {**base, **IDAS_STARTS["short_first_step"],
                 "step0": FIRST_STEP_PER_ABSTOL * atol}
        return {"short_first_step": {**short, **self._user_options},
                "calc_ic": {**base, **IDAS_STARTS["calc_ic"], **self._user_options}}

    def _build(self, method: str) -> _Engine:
        """The engine of a method; the symbolic DAE and its derivative functions are built
        once per model and shared by its simulators, unless options change how CasADi
        builds functions (code generation)."""
        shared = _SHARED.setdefault(self.model, {})
        shareable = not any(k.startswith(_FUNCTION_OPTION_PREFIXES) for k in self._user_options)
        dae, functions = shared.get(method, (None, None)) if shareable else (None, None)
        if dae is None:
            dae = _symbolic_dae(self.model, method)
        if functions is None and method == "idas" and shareable:
            # options that change how CasADi builds functions get CasADi's own Jacobian
            functions = {"jacF": _structured_jacobian(self.model, dae)}
        if method == "idas":
            self.jacobian = "structured" if shareable else "casadi_ad"
        eng = _Engine(method, dae, self._starts(method), self._user_options, functions)
        if shareable and method not in shared:
            shared[method] = (dae, eng.functions)
        if self.jit:
            libs = {}
            for name in JIT_FUNCTIONS:
                libs[name], record = compiled_function(eng.functions[name])
                self.jit_libraries.append({"function": name, **record})
            eng = _Engine(method, dae, self._starts(method), self._user_options,
                          {**eng.functions, **libs})
        return eng

    def _build_cvodes(self) -> _Engine:
        if self._cvodes is None:
            self._cvodes = self._build("cvodes")
        return self._cvodes

    @property
    def integrator(self):
        """The CVODES integrator over the substituted ODE (x0, p = [u; p; dt]) -> xf, qf."""
        return self._build_cvodes().integrator("ode", np.ones(1))

    def _engine(self) -> _Engine:
        return self._idas if self._idas is not None else self._cvodes

    def _integrate(self, x0, u, p, times: np.ndarray):
        """States (N, nx) at times[1:] (h) and cumulative product (N, C) (t) from times[0],
        in one integrator call with constant inputs u.  What was used is left in
        :attr:`last_integration` (and a fallback also in :attr:`fallbacks`)."""
        eng = self._engine()
        span = float(times[-1] - times[0])
        tau = (times[1:] - times[0]) / span
        args = {"x0": x0, "p": np.concatenate([u, p, [span]])}
        record = {"t_start_h": float(times[0]), "t_end_h": float(times[-1]),
                  "name": eng.plugin, "start": None, "fallback": None}
        self.last_integration = record
        if eng.plugin == "cvodes":
            return self._call(eng.integrator("ode", tau), args, times)
        args["z0"] = self.model.aggregates(x0, u, p)
        if float(np.sum(self.model.layout.holdup_array(x0))) >= NEARLY_EMPTY_T:
            record["start"] = "calc_ic"
            step0 = None if "step0" in self._user_options else \
                first_step(eng.functions["daeF"], self.model, x0, args["z0"], u, p, span,
                           tau[0], self.options)
            record["first_step_h"] = None if step0 is None else step0 * span
            try:
                return self._call(eng.integrator("calc_ic", tau, step0), args, times)
            except SolverError as exc:
                # the one fallback: IDACalcIC (the consistent start from a loaded mill) did
                # not converge; an interrupt never gets here (it is a KeyboardInterrupt)
                if exc.stats.get("phase") != "IDACalcIC":
                    raise
                fallback = {"t_start_h": record["t_start_h"], "t_end_h": record["t_end_h"],
                            "from": "idas calc_ic", "to": "idas short_first_step",
                            "status": exc.status, "reason": exc.message,
                            "message": exc.stats.get("said", "")}
                record["fallback"] = fallback
                self.fallbacks.append(fallback)
                self.short_starts += 1
        record["start"] = "short_first_step"
        return self._call(eng.integrator("short_first_step", tau), args, times)

    def _call(self, f, args: dict, times: np.ndarray):
        plugin = self._engine().plugin
        with interruptible(f"{plugin.upper()} integration from t = {times[0]:.4g} h"):
            with _captured_stderr() as said:
                try:
                    r = f(**args)
                except RuntimeError as exc:
                    raise_if_interrupted(f"{plugin.upper()} integration from t = "
                                         f"{times[0]:.4g} h")
                    raise _integration_error(exc, plugin, times, said.getvalue(),
                                             self.options) from exc
        self.last_stats = f.stats()
        return np.array(r["xf"].full()).T, np.array(r["qf"].full()).T

    def step(self, x0, u, p, dt_h: float, *, t_h: float = 0.0):
        """Integrate from x0 over dt_h hours with constant inputs: (x_end, product_t by comp).

        t_h: the time of x0 (h), used only to name times in errors and records.
        x_end is checked as :meth:`run` checks its trajectory (:func:`_checked_nonnegative`):
        hold-ups within integration error of zero are set to zero, a clearly negative one is
        a :class:`SolverError`.  What was used (and any fallback) is in
        :attr:`last_integration`."""
        if not (np.isfinite(dt_h) and dt_h > 0):
            raise InputError(f"step length must be > 0 h, got {dt_h}")
        t_h = float(t_h)
        times = np.array([0.0, float(dt_h)]) if t_h == 0.0 else \
            np.array([t_h, t_h + float(dt_h)])
        x, q = self._integrate(np.asarray(x0, dtype=float), np.asarray(u, dtype=float),
                               np.asarray(p, dtype=float), times)
        x = _checked_nonnegative(x, times[1:], float(self.options.get("abstol", 1e-9)))
        return x[-1], q[-1]

    def run(self, t_grid_h=None, *, hours: float | None = None, points: int = 121,
            inputs: InputProfile | np.ndarray | None = None, x0=None, p=None,
            progress: bool = False) -> SimulationResult:
        """Simulate over ``t_grid_h`` (or ``hours`` with ``points`` grid points), in h.

        inputs: an :class:`InputProfile`, a constant input vector, or None (the config's).
        x0: initial state (default: the config's, an empty mill unless [initial] says so).
        progress: a tqdm bar on stderr over the simulated hours, advanced after each
            integrator call (one per stretch of constant inputs: with constant inputs it
            goes from 0 to the end in one move), redrawn at most every
            :data:`PROGRESS_MININTERVAL_S`; closed (the line ended) also on an error or an
            interrupt.  The numbers do not depend on it.

        The integrator actually used per stretch, and every fallback (see the module
        docstring), are in the result's :attr:`SimulationResult.integrator`.
        """
        m = self.model
        t = _time_grid(t_grid_h, hours, points)
        profile = inputs if isinstance(inputs, InputProfile) else \
            InputProfile(m, None if inputs is None else inputs)
        p = m.parameter_values() if p is None else np.asarray(p, dtype=float)
        x = m.initial_state() if x0 is None else np.asarray(x0, dtype=float).copy()
        if x.size != m.layout.state.size or not np.all(np.isfinite(x)) or np.any(x < 0):
            raise InputError(f"initial state must hold {m.layout.state.size} finite values >= 0")
        traj = _Trajectory(m, x, profile.at(t[0]), p)
        start = time.perf_counter()
        with _progress_bar(float(t[-1] - t[0]), progress) as bar:
            for times, is_output in _stretches(t, profile.change_times()):
                try:
                    self._run_stretch(traj, profile, times, is_output)
                except SolverError as exc:
                    raise self._failed(exc, traj, profile, times, is_output, t,
                                       start) from None
                bar.update(float(times[-1] - times[0]))
            res = traj.result(t, self.method, time.perf_counter() - start)
        return res

    def _run_stretch(self, traj: "_Trajectory", profile: InputProfile, times, is_output):
        """Integrate one stretch of constant inputs from the trajectory's last state and add
        its output points (and the integrator's record) to ``traj``."""
        u = profile.at(times[0])
        X, Q = self._integrate(traj.x, u, traj.p, times)
        used = dict(self.last_integration)
        fallback = used.pop("fallback")
        traj.stretches.append(used)
        if fallback is not None:
            traj.fallbacks.append(fallback)
        X = _checked_nonnegative(X, times[1:], float(self.options.get("abstol", 1e-9)))
        traj.add(times, is_output, X, Q, u, profile)

    def _failed(self, exc: SolverError, traj: "_Trajectory", profile: InputProfile, times,
                is_output, t, start: float) -> SimulationFailed:
        """The :class:`SimulationFailed` of an integrator failure in the stretch ``times``:
        the stretch integrated again up to its last output time before the failure (the
        same IDAS path, so it succeeds where it succeeded before), the trajectory so far as
        ``partial`` and the mill's state in the message (:func:`_failure_in_mill_terms`)."""
        t_failed = exc.stats.get("t_reached_h")
        done = times[1:][is_output]
        if t_failed is not None:
            done = done[done < float(t_failed) - 1e-9 * max(1.0, abs(float(t_failed)))]
        if done.size:
            try:
                self._run_stretch(traj, profile, np.concatenate([[times[0]], done]),
                                  np.ones(done.size, dtype=bool))
            except SolverError:
                pass       # keep the output points before this stretch
        n = len(traj.xs)
        partial = traj.result(t[:n], self.method, time.perf_counter() - start) if n >= 1 \
            else None
        message = _failure_in_mill_terms(self.model, exc, partial, profile.at(times[0]),
                                         t_failed)
        return SimulationFailed(message, exc.status, exc.stats, partial=partial,
                                t_failed_h=None if t_failed is None else float(t_failed))


class _Trajectory:
    """The output points of a run as they are integrated (states, inputs in force,
    cumulative feed and product by component, t), and the integrator's records."""

    def __init__(self, model: MillModel, x0, u0, p):
        C = model.layout.C
        self.model, self.p = model, p
        self.x = np.asarray(x0, dtype=float)
        self.xs, self.us = [self.x.copy()], [u0]
        self.cum_p, self.cum_f = [np.zeros(C)], [np.zeros(C)]
        self.prod_total, self.feed_total = np.zeros(C), np.zeros(C)
        self.stretches, self.fallbacks = [], []

    def add(self, times, is_output, X, Q, u, profile: InputProfile) -> None:
        """The stretch ``times`` integrated with inputs u: states X and product Q at
        times[1:]; the output points among them are kept, the end state carried on."""
        L = self.model.layout
        feed = self.feed_total + np.outer(times[1:] - times[0],
                                          float(L.inputs.get(u, "feed_rate"))
                                          * L.inputs.get(u, "blend"))
        prod = self.prod_total + Q
        for j in np.flatnonzero(is_output):
            self.xs.append(X[j])
            self.us.append(profile.at(times[j + 1]))
            self.cum_p.append(prod[j])
            self.cum_f.append(feed[j])
        self.x, self.prod_total, self.feed_total = X[-1], prod[-1], feed[-1]

    def result(self, t, method: str, wall_s: float) -> SimulationResult:
        """The :class:`SimulationResult` of the output points kept (t: their times, h)."""
        X = np.array(self.xs)
        res = SimulationResult(model=self.model, t_h=np.asarray(t, dtype=float), x=X,
                               u=np.array(self.us), p=self.p,
                               cumulative_product_t=np.array(self.cum_p),
                               cumulative_feed_t=np.array(self.cum_f),
                               integrator={"name": method, "stretches": list(self.stretches),
                                           "fallbacks": list(self.fallbacks)})
        res.outputs = _outputs_over_time(self.model, X, np.array(self.us), self.p)
        res.wall_s = wall_s
        return res


#: A charge filling this close to the power model's limit (fraction of it), or above the
#: steady state's cap (:data:`gtmms_casadi.steady_state.MAX_FILLING`), and rising, is read
#: as an overloading mill in a failed simulation's message.
OVERLOAD_LIMIT_FRACTION = 0.85
OVERLOAD_FILLING = MAX_FILLING


def _failure_in_mill_terms(model: MillModel, exc: SolverError, partial, u,
                           t_failed) -> str:
    """A failed simulation's message: the integrator's failure, then the mill's state at the
    last output time kept (filling J and its trend in 1/h over the last two output times,
    hold-up t, feed rate t/h), the power model's filling limit at the speed, and, when the
    filling rises towards that limit, that the mill overloads."""
    L = model.layout
    feed = float(L.inputs.get(u, "feed_rate"))
    speed = float(L.inputs.get(u, "speed"))
    limit = model.filling_limit(speed)
    head = f"the simulation of {model.config.name} stopped: {exc.message}"
    if partial is None or len(partial.t_h) == 0:
        return f"{head} (feed {feed:.4g} t/h)"
    t_last = float(partial.t_h[-1])
    J = float(partial.filling[-1])
    hold = float(partial.holdup_t()[-1])
    if len(partial.t_h) >= 2 and partial.t_h[-1] > partial.t_h[-2]:
        rate = float((partial.filling[-1] - partial.filling[-2])
                     / (partial.t_h[-1] - partial.t_h[-2]))
        trend = ("rising" if rate > 1e-4 else "falling" if rate < -1e-4 else "steady") + \
            f" ({rate:+.3g} per h)"
    else:
        rate, trend = 0.0, "its trend unknown (one output point)"
    state = (f"at t = {t_last:.4g} h, the last output time before the failure, the charge "
             f"filling was J = {J:.3f} and {trend}, the hold-up {hold:.4g} t, at a feed of "
             f"{feed:.4g} t/h; the power model's domain: "
             f"{model.filling_domain_description(speed)}")
    overloading = rate > 1e-4 and (J >= OVERLOAD_LIMIT_FRACTION * limit or J >= OVERLOAD_FILLING)
    if overloading:
        state += (" - the mill overloads: the charge builds up towards that limit, beyond "
                  "which the model is not defined; lower the feed rate or the share of the "
                  "competent ore")
    return f"{head}; {state}"


def _progress_bar(total_h: float, enabled: bool):
    """The simulation's progress bar on stderr (a no-op object when not ``enabled``)."""
    return tqdm(total=total_h, desc="simulate", unit="h", file=sys.stderr,
                disable=not enabled, mininterval=PROGRESS_MININTERVAL_S, leave=True,
                dynamic_ncols=True,
                bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.2f}/{total:.2f} h "
                           "[{elapsed}<{remaining}]")


def _time_grid(t_grid_h, hours, points) -> np.ndarray:
    if t_grid_h is None:
        if hours is None or not np.isfinite(hours) or hours <= 0:
            raise InputError(f"hours must be > 0, got {hours}")
        if int(points) < 2:
            raise InputError(f"points must be >= 2, got {points}")
        t_grid_h = np.linspace(0.0, hours, int(points))
    t = np.asarray(t_grid_h, dtype=float).ravel()
    if t.size < 2 or not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise InputError("time grid must hold at least 2 finite times, strictly increasing (h)")
    return t


def _stretches(t: np.ndarray, change_times: list[float]):
    """Split the output grid t (h) at input changes: yields (times, is_output) per stretch
    of constant inputs, times[0] its start, is_output[j] whether times[j + 1] is in t.

    A change within 1e-12 of the horizon of an output time is taken at that output time."""
    eps = 1e-12 * max(1.0, abs(t[-1]))
    cuts = []
    for c in change_times:
        if t[0] + eps < c < t[-1] - eps:
            near = t[np.argmin(np.abs(t - c))]
            cuts.append(near if abs(near - c) <= eps else c)
    bounds = np.unique([t[0], *cuts, t[-1]])
    for a, b in zip(bounds[:-1], bounds[1:]):
        inner = t[(t > a + eps) & (t < b - eps)]
        times = np.concatenate([[a], inner, [b]])
        is_output = np.ones(times.size - 1, dtype=bool)
        is_output[-1] = bool(np.any(np.abs(t - b) <= eps))
        yield times, is_output


def _checked_nonnegative(X: np.ndarray, times: np.ndarray, abstol: float) -> np.ndarray:
    """States X (N, nx) at ``times`` (h) with integration error set to zero: a state between
    -tolerance and 0 becomes 0, tolerance = max(1e-7 x the largest |state| of X (t), 100 x
    abstol); one below -tolerance means the integration failed (SolverError
    ``negative_state``) and is not passed on.  Used by :meth:`Simulator.run` on every
    stretch and by :meth:`Simulator.step` on its end state."""
    floor = -max(1e-7 * max(1.0, float(np.max(np.abs(X)))), 100.0 * abstol)
    bad = np.flatnonzero(np.min(X, axis=1) < floor)
    if bad.size:
        j = bad[0]
        raise SolverError(f"integration gave a negative hold-up ({np.min(X[j]):.3g} t) at "
                          f"t = {times[j]:.4g} h; tighten the integrator tolerances",
                          "negative_state")
    return np.maximum(X, 0.0)


def _integration_error(exc: RuntimeError, plugin: str, times: np.ndarray, said: str,
                       options: dict) -> SolverError:
    """An integrator's failure in engineering terms: the time it reached (h, from the
    SUNDIALS message it wrote, in the normalised time of the call), what failed, what to try.
    ``stats`` of the error: phase (IDASolve, IDACalcIC, CVode), said (SUNDIALS's own text)."""
    a, b = float(times[0]), float(times[-1])
    msg = str(exc)
    flag = re.search(r'(\w+) returned "(\w+)"', msg)
    phase, status = (flag.group(1), flag.group(2)) if flag else ("", "integrator_failure")
    lines = [ln.strip() for ln in said.splitlines() if ln.strip()]
    reached = re.search(r"At t = ([-+0-9.eE]+)", said)
    meaning = next((v for k, v in FAILURE_MEANING.items() if status.endswith(k)), None)
    if meaning is None:
        meaning = (re.sub(r"^At t = [^,]*,[ ,]*", "", lines[-1]) if lines else
                   [ln for ln in msg.splitlines() if ln.strip()][-1])
    hint = {"TOO_MUCH_WORK": f"; raise the integrator option max_num_steps (now "
                             f"{options.get('max_num_steps')})",
            "ERR_FAIL": "; check the inputs and the state there (tighter abstol/reltol may "
                        "help)",
            "CONV_FAIL": "; check the inputs and the state there"}
    hint = "" if phase == "IDACalcIC" else \
        next((v for k, v in hint.items() if status.endswith(k)), "")
    what = plugin.upper()
    if phase == "IDACalcIC":
        what += "'s consistent start (IDACalcIC)"
    if reached and b > a:
        t = a + float(reached.group(1)) * (b - a)
        where = (f"failed at t = {t:.4g} h, integrating between t = {a:.4g} h and "
                 f"t = {b:.4g} h of the simulation")
    else:
        t = None
        where = f"failed between t = {a:.4g} h and t = {b:.4g} h of the simulation"
    return SolverError(f"{what} {where}: {meaning}{hint}", status,
                       {"phase": phase, "said": "\n".join(lines), "t_reached_h": t,
                        "t_start_h": a, "t_end_h": b})


@contextmanager
def _captured_stderr():
    """What CasADi and SUNDIALS write to ``sys.stderr`` during an integrator call (their
    messages go through Python's sys.stderr): written out after a successful call, carried
    by the SolverError of a failed one (in engineering terms), dropped on an interrupt."""
    if threading.current_thread() is not threading.main_thread():
        yield io.StringIO()
        return
    real, buf = sys.stderr, io.StringIO()
    sys.stderr = buf
    ok = False
    try:
        yield buf
        ok = True
    finally:
        sys.stderr = real
        if ok and buf.getvalue():
            real.write(buf.getvalue())
            real.flush()


def _outputs_over_time(model: MillModel, X, U, p) -> dict:
    """Outputs at every grid point: scalars (N,), vectors (N, rows), matrices (N, rows, cols)."""
    N = X.shape[0]
    f = model.outputs.map(N)
    res = f(X.T, U.T, np.tile(p[:, None], (1, N)))
    out = {}
    for name, val in zip(model.output_names, res):
        a = np.array(val.full())
        a = a.reshape(a.shape[0], N, -1).transpose(1, 0, 2)  # map puts samples side by side
        kind = model.output_kinds[name]
        out[name] = a[:, 0, 0] if kind == "scalar" else a[:, :, 0] if kind == "vector" else a
    return out


def simulate(model: MillModel, hours: float, **kwargs) -> SimulationResult:
    """One-off simulation (builds a :class:`Simulator`; reuse that for many runs)."""
    return Simulator(model).run(hours=hours, **kwargs)
