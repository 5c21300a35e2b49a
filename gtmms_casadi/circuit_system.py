"""The symbolic system of a circuit: the one DAE assembled from its units (docs/architecture.md).

:class:`CircuitSystem` is what :class:`gtmms_casadi.flowsheet_model.FlowsheetModel` builds
for a configuration with ``[flowsheet]``.  Its units are the mills
(:mod:`gtmms_casadi.mill_units`: the first the configuration's own GTMMS mill, a
:class:`~gtmms_casadi.gtmms_mill_model.GtmmsMillModel` fed by a lifted stream, then the
others), the sumps and the units without a hold-up, joined by the streams of
:class:`~gtmms_casadi.units.flowsheet.FlowsheetAssembly`.  Vectors (the layout of
:class:`~gtmms_casadi.layout.MillLayout`): x = [first mill | sumps | other mills], z = [first
mill's lifted variables, its inlet | the sumps' inlets | each other mill's lifted variables
and inlet], u = [fresh feed, blend, water, speed | torn streams | other mills' speeds],
p = [first mill's parameters | unit parameters | other mills' | first mill's appearance
parameters].  Each mill's terms are its own model's Functions evaluated on the circuit's
symbols (inlined: the circuit's Jacobian keeps their sparsity).

Units: mass t, flow t/h, power kW.
"""

from __future__ import annotations

from types import SimpleNamespace

import casadi as ca
import numpy as np

from .circuit_checks import CircuitChecks
from .circuit_jacobian import CircuitJacobian
from .errors import InputError
from .gtmms_mill_model import evaluate_outputs
from .layout import MillLayout
from .mill_functions import output_kinds
from .mill_units import GtmmsMillUnit, build_mill_units
from .parameters import ParameterSet
from .units.flowsheet import SymbolicCircuit, unit_parameter_defaults, with_parameter_values
from .units.gtmms_mill import fresh_feed_stream


class CircuitSystem(CircuitChecks, CircuitJacobian):
    """The circuit's layout, parameters, CasADi Functions and numbers (module docstring).

    Attributes
    ----------
    mill: the first mill's model; flowsheet: the assembly; mill_units: the other mills.
    layout, parameters; dae, aggregates, ode, outputs, rate_terms, dae_jacobian.
    """

    def __init__(self, mill, flowsheet, torn_streams: tuple[str, ...] = ()):
        self.mill, self.flowsheet, self.torn_streams = mill, flowsheet, tuple(torn_streams)
        self._dae_jacobian = None
        fs = flowsheet
        self.mill_units = build_mill_units(fs, mill.sizes)
        self.first = GtmmsMillUnit(fs.mill, mill)
        self.layout = MillLayout(mill.components, mill.config.segments, mill.sizes.n,
                                 circuit=True, sumps=len(fs.sumps), torn=len(self.torn_streams),
                                 units=tuple((m.name, m.n_x, m.n_z) for m in self.mill_units))
        if self.mill_units:
            # an input vector packed without them (e.g. by an optimiser) keeps their speeds
            self.layout.inputs.defaults["unit_speed"] = np.array(
                [m.speed_fraction for m in self.mill_units])
        self._circuit = SymbolicCircuit(fs, self.layout, mill.sizes, self.torn_streams)
        self._register_parameters()
        L = self.layout
        x = ca.SX.sym("x", L.state.size)
        z = ca.SX.sym("z", L.lifted.size)
        u = ca.SX.sym("u", L.inputs.size)
        p = self.parameters.vector
        a = self._unit_terms(x, z, u)
        self._streams(a, x, u)
        xdot = ca.vertcat(a.first.xdot, self._circuit.sump_balances(x, z),
                          *[t.xdot for t in a.others])
        g_z = ca.vertcat(a.first.g_z, a.unit_inlets_z, *a.others_g_z)
        g = ca.vertcat(a.first.g, a.unit_inlets, *a.others_g)
        alg = z - g_z
        self.dae = ca.Function("dae", [x, z, u, p], [xdot, alg], ["x", "z", "u", "p"],
                               ["xdot", "alg"])
        self.aggregates = ca.Function("aggregates", [x, u, p], [g], ["x", "u", "p"], ["z"])
        self.ode = ca.Function("ode", [x, u, p], [ca.substitute(xdot, z, g)], ["x", "u", "p"],
                               ["xdot"])
        circuit_output_functions(self, a, x, z, u, p, g)
        self._sym = {"x": x, "z": z, "u": u, "p": p, "xdot": xdot, "alg": alg, "g": g}

    def _register_parameters(self) -> None:
        """The parameter vector: the first mill's (by their own key paths), the circuit's
        unit parameters (:data:`gtmms_casadi.units.flowsheet.SYMBOLIC_UNIT_PARAMETERS`), the
        other mills' (``flowsheet.units.<unit>.``), then the first mill's appearance
        parameters (the order of a one-mill circuit)."""
        P = self.parameters = ParameterSet()
        own = self.mill.parameters
        names = own.names
        later = [n for n in names if n.startswith("appearance.")]

        def add(n):
            q = own[n]
            P.add(n, q.default, q.unit, q.description, lower=q.lower, upper=q.upper)

        for n in names:
            if n not in later:
                add(n)
        symbols = {name: P.add(name, value, unit, what, lower=lo, upper=hi)
                   for name, value, unit, what, lo, hi in unit_parameter_defaults(self.flowsheet)}
        self._circuit.parameters = with_parameter_values(self.flowsheet, symbols)
        #: symbols of each other mill's parameters (in its own model's order)
        self._unit_p = [m.register(P) for m in self.mill_units]
        for n in later:
            add(n)
        self._first_p = ca.vertcat(*[P.symbol(n) for n in names])
        self._first_p_index = np.array([P.index(n) for n in names], dtype=int)

    def _unit_terms(self, x, z, u) -> SimpleNamespace:
        """Every mill's terms (:meth:`GtmmsMillUnit.terms`) on its blocks of x and z."""
        L = self.layout
        first = self.first
        a = SimpleNamespace(x_first=x[:first.n_x], z_first=z[:first.n_z],
                            speed=u[L.inputs.slice("speed")])
        a.u_first = first.local_inputs(a.speed)
        a.first = first.terms(a.x_first, a.z_first, a.speed, self._first_p)
        a.others = []
        for j, m in enumerate(self.mill_units):
            key = f"unit:{m.name}"
            a.others.append(m.terms(x[L.state.slice(key)], z[L.lifted.slice(key)],
                                    u[L.inputs.index("unit_speed", j)], self._unit_p[j]))
        return a

    def _streams(self, a, x, u) -> None:
        """Every stream of the circuit (the flowsheet assembly, on the mills' outlets and the
        fresh feed), with the inlets of the units with a hold-up as lifted variables:
        ``unit_inlets_z`` in the mills' lifted variables (the DAE's definitions),
        ``unit_inlets`` in closed form; ``closed`` substitutes the mills' lifted variables by
        their closed forms."""
        L, circuit = self.layout, self._circuit
        fresh = fresh_feed_stream(self.mill.components, self.mill.sizes,
                                  u[L.inputs.slice("feed_rate")], u[L.inputs.slice("blend")],
                                  self.mill.feed_retained, u[L.inputs.slice("water")])
        others = {m.name: t.outlet for m, t in zip(self.mill_units, a.others)}
        a.streams, a.torn_computed = circuit.streams(a.first.outlet, fresh, x, u, others)
        a.unit_inlets_z = circuit.unit_inlets(a.streams)
        terms = [a.first, *a.others]
        zl = ca.vertcat(*[t.internal for t in terms])
        gl = ca.vertcat(*[t.g for t in terms])
        a.closed = lambda e: ca.substitute(e, zl, gl)
        a.unit_inlets = a.closed(a.unit_inlets_z)
        # each other mill's lifted block: its own definitions, then its inlet stream
        a.others_g_z, a.others_g = [], []
        for m, t in zip(self.mill_units, a.others):
            inlet = m.inlet_vector(circuit.assembly.inlet(m.name, a.streams))
            a.others_g_z.append(ca.vertcat(t.g_z, inlet))
            a.others_g.append(ca.vertcat(t.g, a.closed(inlet)))

    # ------------------------------------------------------------------ numbers
    def evaluate_outputs(self, x, u, p) -> dict:
        """Numeric outputs at (x, u, p) as numpy arrays, by name."""
        return evaluate_outputs(self, x, u, p)

    def inputs(self, feed_rate: float | None = None, blend: dict | None = None,
               water: float | None = None, speed: float | None = None,
               unit_speeds: dict | None = None) -> np.ndarray:
        """The numeric input vector u, from the config's feed with overrides (validated);
        the other mills' speeds (fraction of critical) their definitions', or
        ``unit_speeds`` {mill unit: speed}, each checked against its power model
        (ConfigError naming the unit's speed key)."""
        values = self.mill.input_values(feed_rate, blend, water, speed)
        unit_speeds = dict(unit_speeds or {})
        unknown = sorted(set(unit_speeds) - {m.name for m in self.mill_units})
        if unknown:
            raise InputError(f"unit speeds: {', '.join(map(repr, unknown))} is not a mill of "
                             f"the circuit after the first (its mills: "
                             f"{', '.join(m.name for m in self.mill_units) or 'none'})")
        if self.mill_units:
            values["unit_speed"] = [m.check_speed(unit_speeds[m.name]) if m.name in unit_speeds
                                    else m.speed_fraction for m in self.mill_units]
        return self.layout.inputs.pack(**values)

    def first_mill_numeric(self, x, u, p) -> tuple:
        """(x, u, p) of the first mill's own model at the circuit's numbers."""
        x = np.asarray(x, dtype=float).ravel()
        speed = float(self.layout.inputs.get(u, "speed"))
        return (x[:self.first.n_x], self.first.local_inputs(speed),
                np.asarray(p, dtype=float).ravel()[self._first_p_index])

    def initial_state(self) -> np.ndarray:
        """The configured state at t = 0 (empty mill, or the given hold-up; a circuit's sumps
        hold their dilution water at its steady level)."""
        x = self.layout.state.zeros()
        x[:self.first.n_x] = self.mill.initial_state()
        # start-up as on a plant: the sumps stand at their level with their dilution water
        # running (pumps and cyclones see a flow from the first second)
        for j, name in enumerate(self.flowsheet.sumps):
            par = self.flowsheet.unit_parameters(name)
            x[self.layout.state.index("sump_water", j)] = \
                par["water_addition_tph"] * par["residence_h"]
        for m in self.mill_units:
            x[self.layout.state.slice(f"unit:{m.name}")] = m.initial_state()
        return x

    def mill_inlet_numeric(self, x, u, p) -> tuple[np.ndarray, float]:
        """The stream entering the first mill at a numeric state: solids (C, n) and water,
        t/h (the fresh feed for the mill alone; fresh feed plus recycles in a circuit)."""
        L = self.layout
        z = np.array(self.aggregates(x, u, p).full()).ravel()
        return L.lifted.get(z, "mill_feed"), float(L.lifted.get(z, "mill_feed_water"))

    def unit_parameter_values(self, p) -> dict:
        """unit -> its parameters at the numeric parameter vector ``p`` (a circuit)."""
        return with_parameter_values(self.flowsheet, self.parameters.as_dict(p))

    def unit_parameter_vector(self, j: int, p) -> np.ndarray:
        """The numeric parameter vector of other mill j (its own model's order) from p."""
        names = self.parameters.names
        vec = np.asarray(p, dtype=float).ravel()
        return np.array([vec[names.index(str(s))] for s in ca.vertsplit(self._unit_p[j])])


def circuit_output_functions(self, a, x, z, u, p, g) -> None:
    """The ``outputs`` and ``rate_terms`` Functions of the circuit (in x: z closed): the
    circuit product's outputs, the first mill's own, the circuit's streams, and per mill
    (with more than one) power, filling, feed, specific energy and hold-up."""
    L, mill = self.layout, self.mill
    own = mill.outputs(x=a.x_first, u=a.u_first, p=self._first_p)
    product, water_out, circuit = self._circuit.outputs(a.streams, x, a.torn_computed,
                                                       a.closed)
    passing, p80 = mill.product_passing(product)
    out = {"product_tph": product, "water_out_tph": water_out, "passing": passing,
           "p80_mm": p80}
    for name in ("holdup_t", "water_t", "filling", "charge_density_t_m3", "power_kw"):
        out[name] = own[name]
    out["specific_energy_kwh_t"] = own["power_kw"] / (u[L.inputs.slice("feed_rate")] + 1e-12)
    for name in ("volumetric_fraction", "energy_split", "adjustment_factor",
                 "discharge_rate_per_h", "pool_volume_m3"):
        out[name] = own[name]
    out.update(circuit)
    if self.mill_units:
        out.update(mill_outputs(self, a, x, z, own))
    self.output_names = list(out)
    self.output_kinds = output_kinds(self.output_names)
    self.outputs = ca.Function("outputs", [x, u, p],
                               [ca.substitute(e, z, g) for e in out.values()],
                               ["x", "u", "p"], self.output_names)
    rates = mill.rate_terms(x=a.x_first, u=a.u_first, p=self._first_p)
    self.rate_terms = ca.Function("rate_terms", [x, u, p], [rates[k] for k in "stb"]
                                  + [rates["tw"]], ["x", "u", "p"], ["s", "t", "b", "tw"])

def mill_outputs(self, a, x, z, own) -> dict:
    """Per mill (the first, then :attr:`mill_units`): net power (kW), charge filling J,
    solids fed (t/h: fresh feed and recycles), specific energy (kWh/t of the solids fed)
    and hold-up (t); in z, closed by the outputs' substitution."""
    L = self.layout
    power = ca.vertcat(own["power_kw"], *[t.power_kw for t in a.others])
    fed = [ca.sum1(z[L.lifted.slice("mill_feed")])]
    for m in self.mill_units:
        block = z[L.lifted.slice(f"unit:{m.name}")]
        fed.append(ca.sum1(block[m.n_z - m.n_inlet:m.n_z - 1]))
    fed = ca.vertcat(*fed)
    held = ca.sum1(x[:L.n_mill_states - L.K])
    return {
        "mill_power_kw": power,
        "mill_filling": ca.vertcat(own["filling"], *[t.filling for t in a.others]),
        "mill_feed_tph": fed,
        "mill_specific_energy_kwh_t": power / (fed + 1e-12),
        "mill_holdup_t": ca.vertcat(held, *[t.holdup_t for t in a.others]),
    }
