"""The GTMMS III mill as one symbolic CasADi model of one mill, built once from its
configuration: a unit of a flowsheet (:mod:`gtmms_casadi.flowsheet_model`).

:class:`GtmmsMillModel` assembles the sub-models (appearance, energy split, energy
distribution, breakage rate, transport, discharge, power) into the population balance
(docs/model.md, eq (1)),

    dm[c,k,i]/dt = in[c,k,i] - out[c,k,i] - r[c,k,i] + sum_{j<=i} b_c[i,j] r[c,k,j],

for C components x K segments x n size classes, plus the water hold-up of each segment, as
CasADi Functions over its own vectors (layout :class:`gtmms_casadi.layout.MillLayout` of one
mill):

``dae(x, z, u, p) -> (xdot, alg)``   semi-explicit DAE, ``alg = z - lifted_definitions = 0``;
``lifted_definitions(x, z, u, p)``   the lifted variables' definitions as the DAE states them;
``aggregates(x, u, p) -> z``         the lifted variables in closed form;
``ode(x, u, p) -> xdot``             z substituted;
``outputs(x, u, p)``                 product, P80, hold-ups, filling, power, ... of the mill;
``rate_terms(x, u, p)``              the balance's first-order rate constants s, t, b, tw;
``state_jacobian(x, z, u, p)``       d xdot / dx assembled from the rate terms (on first use);
``dae_jacobian(x, z, u, p)``         (xdot_x, xdot_z, alg_x, alg_z) (on first use);
``unit_discharge(x, z, u, p)``       (a unit fed by a lifted stream) its outlet stream.

Fed by its inputs (``feed_lifted=False``: the mill alone, ``u`` = fresh feed, blend, water,
speed) or, as a unit of a circuit (``feed_lifted=True``), by a lifted inlet stream
(``mill_feed``, ``mill_feed_water``, the last rows of z) that the flowsheet defines.

Every number it reads is validated by the configuration reader (:mod:`gtmms_casadi.config`);
the build calls the sub-models' unchecked kernels (no check runs on a symbol or on a config
value twice).

How power becomes breakage (our reading of GTMMS III sections 2.1 and 3.2-3.3): the net
power P (power sub-model, from filling, speed and charge density) is shared between segments
by their solids volume; within a segment between components (and grinding media) by the
energy split S_c; within a component between size classes in proportion to w_i m_i (surface
area by default, Cleary et al. 2008).  A class-i particle of component c is broken with
specific energy A_c E_i (DEM energy adjusted by the split, section 3.3), which sets its
progeny (appearance function) and the mass broken per hour, eta P_{c,i} / (A_c E_i).

Units: mass t, flow t/h, power kW, sizes mm, volumes m3.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from . import validation as check
from .config import MillConfig, check_speed_fraction
from .errors import InputError
from .layout import MillLayout
from .mill_balance import MillBalance
from .mill_checks import MillChecks
from .mill_equations import VOLUME_GUARD_M3, MillEquations
from .mill_functions import MillFunctions
from .mill_parameters import MillParameters
from .parameters import ParameterSet
from .sizes import passing_at, retained_from_table, size_at_passing


class GtmmsMillModel(MillEquations, MillBalance, MillParameters, MillFunctions, MillChecks):
    """The symbolic model of one GTMMS mill (module docstring).

    Attributes
    ----------
    config: the validated :class:`~gtmms_casadi.config.MillConfig`.
    feed_lifted: True for a unit of a circuit (its feed the lifted stream ``mill_feed``).
    sizes, components, density (t/m3 per component), feed_retained (C, n).
    layout: the mill's :class:`~gtmms_casadi.layout.MillLayout`.
    parameters: its :class:`~gtmms_casadi.parameters.ParameterSet` (symbols and defaults).
    power_model: the net power model (:mod:`gtmms_casadi.power`).
    """

    def __init__(self, config: MillConfig, feed_lifted: bool = False):
        self.config = config
        self.feed_lifted = bool(feed_lifted)
        self.sizes = config.size_classes
        self.components = config.component_names
        self.parameters = ParameterSet()
        self.density = np.array([config.components[c].density_t_m3 for c in self.components])
        self.layout = MillLayout(self.components, config.segments, self.sizes.n,
                                 circuit=self.feed_lifted)
        self.feed_retained = np.array([self._feed_retained(c) for c in self.components])
        geom = config.mill
        self.mill_volume_m3 = geom.volume_m3
        self.segment_volume_m3 = geom.volume_m3 / config.segments
        self.power_model = config.power.power_model
        self._segment_records = []
        self._theta = []          # (symbol, expression) of the balance's rate scalars
        self._build()

    # ------------------------------------------------------------------ configuration
    def _feed_retained(self, c: str) -> np.ndarray:
        comp = self.config.components[c]
        if comp.feed_sizes_mm is None:
            return np.zeros(self.sizes.n)
        return retained_from_table(self.sizes.sieves, comp.feed_sizes_mm,
                                   comp.feed_passing_percent, where=f"components.{c} feed")

    @property
    def has_balls(self) -> bool:
        return self.config.mill.ball_filling > 0.0

    # ------------------------------------------------------------------ building
    def _build(self):
        """Assemble the symbolic model in named steps (each a method of the mixins)."""
        L = self.layout
        x = ca.SX.sym("x", L.state.size)
        z = ca.SX.sym("z", L.lifted.size)
        u = ca.SX.sym("u", L.inputs.size)
        par = self._register_parameters()
        p = self.parameters.vector
        e_dem, weights = self._energy_curves(par)
        agg = self._lifted_aggregates(par, x, z, u, weights)
        bal = self._balance(par, x, z, u, e_dem, weights, agg)
        self._theta_balance = self._substitute_rate_scalars(bal)
        alg = z - agg.g_z

        def sub(expr):
            return ca.substitute(expr, z, agg.g)

        self.dae = ca.Function("dae", [x, z, u, p], [bal.xdot, alg], ["x", "z", "u", "p"],
                               ["xdot", "alg"])
        self.lifted_definitions = ca.Function("lifted_definitions", [x, z, u, p], [agg.g_z],
                                              ["x", "z", "u", "p"], ["g_z"])
        self.aggregates = ca.Function("aggregates", [x, u, p], [agg.g], ["x", "u", "p"], ["z"])
        self.ode = ca.Function("ode", [x, u, p], [sub(bal.xdot)], ["x", "u", "p"], ["xdot"])
        self._output_functions(x, u, p, e_dem, agg, bal, sub)
        # symbols kept for building solvers over the same expressions
        self._sym = {"x": x, "z": z, "u": u, "p": p, "xdot": bal.xdot, "alg": alg, "g": agg.g}
        self._balance_terms = bal
        self._dae_jacobian = None
        self._state_jacobian = None

    # ------------------------------------------------------------------ helpers
    def size_at_passing(self, passing, fraction: float):
        """Size (mm) at which a cumulative passing curve reaches ``fraction`` (e.g. P80):
        :func:`gtmms_casadi.sizes.size_at_passing` on this model's sieves."""
        return size_at_passing(self.sizes, passing, fraction)

    def passing_at(self, passing, size_mm: float):
        """Cumulative passing (fraction) at ``size_mm`` from passing at the sieves:
        :func:`gtmms_casadi.sizes.passing_at` on this model's sieves."""
        return passing_at(self.sizes, passing, size_mm)

    # ------------------------------------------------------------------ numbers
    def input_values(self, feed_rate: float | None = None, blend: dict | None = None,
                     water: float | None = None, speed: float | None = None) -> dict:
        """The inputs' blocks (feed_rate t/h, blend, water t/h, speed fraction of critical)
        from the config's feed with overrides, each override checked where it enters."""
        cfg = self.config
        F = cfg.feed["rate_tph"] if feed_rate is None else feed_rate
        bl = self._blend_with(blend)
        W = cfg.feed["water_tph"] * (F / cfg.feed["rate_tph"] if cfg.feed["rate_tph"] > 0 else 1.0) \
            if water is None else water
        phi = cfg.mill.speed_fraction if speed is None else speed
        check.non_negative(F, "feed rate (t/h)", "t/h")
        check.non_negative(W, "water addition (t/h)", "t/h")
        check.in_range(phi, "speed (fraction of critical)", 0.0, 1.0, open_low=True,
                       open_high=True)
        # the power model's speed domain, the rule the configuration follows
        check_speed_fraction(phi, cfg.power.model, key="speed (fraction of critical)")
        values = np.array([bl[c] for c in self.components])
        for c, v in zip(self.components, values):
            check.fraction(v, f"blend fraction of {c}")
        check.fractions_sum_to_one(values, "blend fractions", tol=1e-6)
        if F > 0:
            for c, v, f in zip(self.components, values, self.feed_retained):
                if v > 0 and f.sum() == 0:
                    raise InputError(f"components.{c}.feed_sizes_mm: component {c} is fed "
                                     f"but has no feed size distribution")
        return {"feed_rate": F, "blend": values, "water": W, "speed": phi}

    def _blend_with(self, blend: dict | None) -> dict:
        """The configured blend with the fractions given (checked); the fractions not given
        share what is left in their configured ratio."""
        cfg = self.config
        bl = dict(cfg.feed["blend"])
        if not blend:
            return bl
        unknown = set(blend) - set(self.components)
        if unknown:
            raise InputError(f"blend: unknown component(s) {sorted(unknown)}; "
                             f"the model has {self.components}")
        for c, v in blend.items():
            check.fraction(v, f"blend fraction of {c}")
        if sum(blend.values()) > 1.0 + 1e-9:
            raise InputError(f"blend fractions given sum to {sum(blend.values())} > 1")
        bl.update(blend)
        if len(blend) < len(self.components):
            rest = [c for c in self.components if c not in blend]
            left = 1.0 - sum(blend.values())
            base = sum(cfg.feed["blend"][c] for c in rest)
            for c in rest:
                bl[c] = left * (cfg.feed["blend"][c] / base if base > 0 else 1.0 / len(rest))
        return bl

    def inputs(self, feed_rate: float | None = None, blend: dict | None = None,
               water: float | None = None, speed: float | None = None) -> np.ndarray:
        """The numeric input vector u, from the config's feed with overrides (validated)."""
        return self.layout.inputs.pack(**self.input_values(feed_rate, blend, water, speed))

    def parameter_values(self, overrides: dict | None = None) -> np.ndarray:
        """Numeric parameter vector: config values with ``overrides`` by name, checked."""
        p = self.parameters.values(overrides)
        self.check_parameters(p)
        return p

    def initial_state(self) -> np.ndarray:
        """The configured state at t = 0 (empty mill, or the given hold-up)."""
        ini = self.config.initial
        x = self.layout.state.zeros()
        if ini["state"] == "holdup":
            hold = np.array([ini["holdup_t"][c] for c in self.components])
            x[self.layout.state.slice("holdup")] = hold.ravel()
            x[self.layout.state.slice("water")] = ini["water_t"]
        return x

    def lifted_power_and_filling(self, z):
        """Net power (kW) and charge filling J as expressions of the lifted variables z.

        power = power density x solids volume and J = solids volume / ((1 - porosity) V_mill),
        both in the lifted totals: near-linear in z, so constraints on them keep an NLP's
        Hessian sparse.  Equal to the outputs' "power_kw" and "filling" wherever alg = 0.  The
        mill's blocks are the first of a circuit's z, so ``z`` may be the circuit's.
        """
        geom = self.config.mill
        L = self.layout
        ball = geom.ball_filling * (1.0 - geom.porosity) * self.mill_volume_m3
        comp = z[L.lifted.slice("component_volume")]
        ore_volume = ca.sum1(comp) if isinstance(comp, (ca.SX, ca.MX, ca.DM)) else float(np.sum(comp))
        power = z[L.lifted.slice("power_density")] * (ore_volume + ball + VOLUME_GUARD_M3)
        filling = (ore_volume + ball) / ((1.0 - geom.porosity) * self.mill_volume_m3)
        return power, filling

    def mill_inlet_numeric(self, x, u, p) -> tuple[np.ndarray, float]:
        """The stream entering the mill alone at a numeric state: solids (C, n), water, t/h."""
        L = self.layout
        F = float(L.inputs.get(u, "feed_rate"))
        return (F * L.inputs.get(u, "blend")[:, None] * self.feed_retained,
                float(L.inputs.get(u, "water")))

    def filling_of(self, x) -> float:
        """Charge filling J (fraction of mill volume, voids included) of a numeric state (the
        mill's hold-ups first in x)."""
        L = self.layout
        z = np.zeros(L.lifted.size)
        hold = np.asarray(x, dtype=float)[L.state.slice("holdup")].reshape(
            L.state.blocks["holdup"].shape)
        z[L.lifted.slice("component_volume")] = (hold.sum(axis=2) / self.density[:, None]).ravel()
        return float(self.lifted_power_and_filling(z)[1])

    def evaluate_outputs(self, x, u, p) -> dict:
        """Numeric outputs at (x, u, p) as numpy arrays, by name."""
        return evaluate_outputs(self, x, u, p)

    def rate_terms_numeric(self, x, u, p) -> dict:
        """Rate constants at a state: s[c,k,:], t[c,k,:] (1/h), b[c,k] (n x n), tw[k]."""
        return rate_terms_numeric(self, x, u, p)


def evaluate_outputs(model, x, u, p) -> dict:
    """Numeric outputs of ``model`` at (x, u, p) as numpy arrays, by name (the shape class of
    each is ``model.output_kinds``)."""
    res = model.outputs(x=x, u=u, p=p)
    out = {}
    for k in model.output_names:
        v = np.array(res[k].full())
        kind = model.output_kinds[k]
        out[k] = v.item() if kind == "scalar" else v[:, 0] if kind == "vector" else v
    return out


def rate_terms_numeric(model, x, u, p) -> dict:
    """The mill's rate constants at a state (``model.rate_terms``): s[c,k,:], t[c,k,:] (1/h),
    b[c,k] (n x n), tw[k]."""
    C, K, n = model.layout.C, model.layout.K, model.layout.n
    r = model.rate_terms(x=x, u=u, p=p)
    s = np.array(r["s"].full()).T.reshape(K, C, n).transpose(1, 0, 2)
    t = np.array(r["t"].full()).T.reshape(K, C, n).transpose(1, 0, 2)
    b = np.array(r["b"].full()).reshape(n, K, C, n).transpose(2, 1, 0, 3)
    tw = np.array(r["tw"].full()).ravel()
    return {"s": s, "t": t, "b": b, "tw": tw}
