"""The flowsheet model: the one DAE of a circuit, assembled from its units (docs/architecture.md).

:class:`FlowsheetModel` joins unit models by streams, as a flowsheet of IDAES or JKSimMet
does.  Its units are

* the mills (:mod:`gtmms_casadi.mill_units`): the first is the configuration's own GTMMS mill
  (:class:`~gtmms_casadi.gtmms_mill_model.GtmmsMillModel` of the top-level sections), the
  others each a GTMMS mill with its own definition or Whiten's perfect-mixing ball mill;
  each gives its states, its lifted variables, its balance and its outlet stream;
* the sumps (states of their own, :mod:`gtmms_casadi.units.sump`);
* the units without a hold-up (screens, cyclones, crushers, mixers, splitters): functions of
  their inlet streams, evaluated in the flowsheet's order
  (:class:`~gtmms_casadi.units.flowsheet.FlowsheetAssembly`).

It assembles x = [first mill | sumps | other mills], z = [first mill's lifted variables, its
inlet | the sumps' inlets | each other mill's lifted variables and inlet], u = [fresh feed,
blend, water, speed | torn streams | other mills' speeds] and p = [first mill's parameters |
unit parameters | other mills' | first mill's appearance parameters] (the layout of
:class:`~gtmms_casadi.layout.MillLayout`), and the same CasADi Functions as one mill
(``dae``, ``aggregates``, ``ode``, ``outputs``, ``rate_terms``, ``dae_jacobian``).

A configuration without ``[flowsheet]`` is a flowsheet of one unit, its mill fed by the
inputs: the model's Functions and layout are that mill's own.

Units: mass t, flow t/h, power kW.
"""

from __future__ import annotations

from types import SimpleNamespace

import casadi as ca
import numpy as np

from .errors import InputError
from .gtmms_mill_model import GtmmsMillModel, evaluate_outputs, rate_terms_numeric
from .layout import MillLayout
from .mill_functions import output_kinds
from .mill_units import GtmmsMillUnit, build_mill_units
from .parameters import ParameterSet
from .units.flowsheet import (FlowsheetAssembly, SymbolicCircuit, check_units_numerically,
                              unit_parameter_defaults, with_parameter_values)
from .units.gtmms_mill import fresh_feed_stream

#: What the flowsheet model takes from its first mill unit as it is (the mill's configuration,
#: grid, geometry, power model and helpers): :meth:`FlowsheetModel.__getattr__`.
FROM_FIRST_MILL = (
    "sizes", "components", "density", "feed_retained", "power_model", "mill_volume_m3",
    "segment_volume_m3", "has_balls", "appearance", "size_at_passing", "passing_at",
    "filling_limit", "filling_domain_description", "lifted_power_and_filling", "filling_of",
    "_nominal_blend", "_nominal_feed", "_nominal_volume_fractions", "_dem_table")
#: What a one-unit flowsheet takes from its mill: its vectors and Functions.
ONE_UNIT = ("layout", "parameters", "dae", "lifted_definitions", "aggregates", "ode",
            "outputs", "rate_terms", "domain_margins", "output_names", "output_kinds", "_sym")


class FlowsheetModel:
    """The symbolic model of a configuration: its units joined by streams (module docstring).

    Attributes
    ----------
    config: the validated :class:`~gtmms_casadi.config.MillConfig`.
    mill: the first mill unit's model (:class:`~gtmms_casadi.gtmms_mill_model.GtmmsMillModel`).
    flowsheet: the :class:`~gtmms_casadi.units.flowsheet.FlowsheetAssembly` (None: one mill).
    mill_units: the mills after the first (:mod:`gtmms_casadi.mill_units`), in order.
    layout, parameters: the vectors' layout and the named parameters.
    dae, aggregates, ode, outputs, rate_terms, dae_jacobian: CasADi Functions.
    """

    def __init__(self, config, torn_streams: tuple[str, ...] = ()):
        self.config = config
        self.torn_streams = tuple(torn_streams)
        self.flowsheet = _assemble_flowsheet(config, torn_streams)
        self.mill = GtmmsMillModel(config, feed_lifted=self.flowsheet is not None)
        self.mill_units = []
        self._dae_jacobian = None
        if self.flowsheet is None:
            for name in ONE_UNIT:
                setattr(self, name, getattr(self.mill, name))
        else:
            self._build_circuit()

    def __getattr__(self, name):
        # only the first mill's own attributes (FROM_FIRST_MILL): a flowsheet is not a mill
        mill = self.__dict__.get("mill")
        if mill is None or name not in FROM_FIRST_MILL:
            raise AttributeError(f"{type(self).__name__!s} has no attribute {name!r}")
        return getattr(mill, name)

    # ------------------------------------------------------------------ the units
    @property
    def is_circuit(self) -> bool:
        """True when the model is a circuit (``[flowsheet]``) around the mill."""
        return self.flowsheet is not None

    @property
    def mill_names(self) -> list[str]:
        """Every mill of the model, the configuration's own first (the outputs ``mill_*``)."""
        own = self.flowsheet.mill if self.flowsheet is not None else "mill"
        return [own, *(m.name for m in self.mill_units)]

    @property
    def mills(self) -> list:
        """Every mill unit, the first (the configuration's own) first."""
        return [self._first, *self.mill_units] if self.is_circuit else []

    # ------------------------------------------------------------------ building
    def _build_circuit(self) -> None:
        """The circuit's layout, parameters, symbols and Functions, in named steps."""
        fs, mill = self.flowsheet, self.mill
        self.mill_units = build_mill_units(fs, mill.sizes)
        self._first = GtmmsMillUnit(fs.mill, mill)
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
        self._output_functions(a, x, z, u, p, g)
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
        first = self._first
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
            inlet = circuit.assembly.inlet(m.name, a.streams).vector()
            a.others_g_z.append(ca.vertcat(t.g_z, inlet))
            a.others_g.append(ca.vertcat(t.g, a.closed(inlet)))

    def _output_functions(self, a, x, z, u, p, g) -> None:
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
            out.update(self._mill_outputs(a, x, z, own))
        self.output_names = list(out)
        self.output_kinds = output_kinds(self.output_names)
        self.outputs = ca.Function("outputs", [x, u, p],
                                   [ca.substitute(e, z, g) for e in out.values()],
                                   ["x", "u", "p"], self.output_names)
        rates = mill.rate_terms(x=a.x_first, u=a.u_first, p=self._first_p)
        self.rate_terms = ca.Function("rate_terms", [x, u, p], [rates[k] for k in "stb"]
                                      + [rates["tw"]], ["x", "u", "p"], ["s", "t", "b", "tw"])

    def _mill_outputs(self, a, x, z, own) -> dict:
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

    @property
    def dae_jacobian(self) -> ca.Function:
        """Jacobian of the DAE in (x, z): (x, z, u, p) -> (xdot_x, xdot_z, alg_x, alg_z),
        built on first use.  d xdot / dx is block diagonal (every unit's balance sees the
        others through its lifted inlet only): each mill's own assembled block
        (:attr:`GtmmsMillModel.state_jacobian`), the sumps' by AD; the rest by AD."""
        if not self.is_circuit:
            return self.mill.dae_jacobian
        if self._dae_jacobian is None:
            L, sym = self.layout, self._sym
            x, z, u, p = sym["x"], sym["z"], sym["u"], sym["p"]
            first = self._first
            speed = u[L.inputs.slice("speed")]
            blocks = [first.xdot_x(x[:first.n_x], z[:first.n_z], speed, self._first_p)]
            if "sump_solids" in L.state:
                rows = slice(L.n_mill_states, L.state.blocks["sump_water"].slice.stop)
                blocks.append(ca.jacobian(sym["xdot"][rows], x[rows]))
            for j, m in enumerate(self.mill_units):
                key = f"unit:{m.name}"
                blocks.append(m.xdot_x(x[L.state.slice(key)], z[L.lifted.slice(key)],
                                       u[L.inputs.index("unit_speed", j)], self._unit_p[j]))
            self._dae_jacobian = ca.Function(
                "dae_jacobian", [x, z, u, p],
                [ca.diagcat(*blocks), ca.jacobian(sym["xdot"], z), ca.jacobian(sym["alg"], x),
                 ca.jacobian(sym["alg"], z)],
                ["x", "z", "u", "p"], ["xdot_x", "xdot_z", "alg_x", "alg_z"])
        return self._dae_jacobian

    # ------------------------------------------------------------------ numbers
    def inputs(self, feed_rate: float | None = None, blend: dict | None = None,
               water: float | None = None, speed: float | None = None) -> np.ndarray:
        """The numeric input vector u, from the config's feed with overrides (validated);
        the other mills' speeds their definitions'."""
        values = self.mill.input_values(feed_rate, blend, water, speed)
        if self.mill_units:
            values["unit_speed"] = [m.speed_fraction for m in self.mill_units]
        return self.layout.inputs.pack(**values)

    def parameter_values(self, overrides: dict | None = None) -> np.ndarray:
        """Numeric parameter vector: config values with ``overrides`` by name, checked."""
        p = self.parameters.values(overrides)
        self.check_parameters(p)
        return p

    def first_mill_numeric(self, x, u, p) -> tuple:
        """(x, u, p) of the first mill's own model at the circuit's numbers."""
        x = np.asarray(x, dtype=float).ravel()
        speed = float(self.layout.inputs.get(u, "speed"))
        return (x[:self._first.n_x], self._first.local_inputs(speed),
                np.asarray(p, dtype=float).ravel()[self._first_p_index])

    def initial_state(self) -> np.ndarray:
        """The configured state at t = 0 (empty mill, or the given hold-up; a circuit's sumps
        hold their dilution water at its steady level)."""
        if not self.is_circuit:
            return self.mill.initial_state()
        x = self.layout.state.zeros()
        x[:self._first.n_x] = self.mill.initial_state()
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
        if not self.is_circuit:
            return self.mill.mill_inlet_numeric(x, u, p)
        L = self.layout
        z = np.array(self.aggregates(x, u, p).full()).ravel()
        return L.lifted.get(z, "mill_feed"), float(L.lifted.get(z, "mill_feed_water"))

    def evaluate_outputs(self, x, u, p) -> dict:
        """Numeric outputs at (x, u, p) as numpy arrays, by name."""
        return evaluate_outputs(self, x, u, p)

    def rate_terms_numeric(self, x, u, p) -> dict:
        """The first mill's rate constants at a state: s[c,k,:], t[c,k,:] (1/h), b[c,k]
        (n x n), tw[k]."""
        return rate_terms_numeric(self, x, u, p)

    def unit_parameter_values(self, p) -> dict:
        """unit -> its parameters at the numeric parameter vector ``p`` (a circuit)."""
        return with_parameter_values(self.flowsheet, self.parameters.as_dict(p))

    def unit_parameter_vector(self, j: int, p) -> np.ndarray:
        """The numeric parameter vector of other mill j (its own model's order) from p."""
        names = self.parameters.names
        vec = np.asarray(p, dtype=float).ravel()
        return np.array([vec[names.index(str(s))] for s in ca.vertsplit(self._unit_p[j])])

    # ------------------------------------------------------------------ checks
    def check_parameters(self, p) -> None:
        """Checks that involve two parameters (each one's own range is the ParameterSet's),
        of every unit."""
        if not self.is_circuit:
            return self.mill.check_parameters(p)
        v = self.parameters.as_dict(p)
        self._check_unit_parameters(v)
        for j, m in enumerate(self.mill_units):
            m.check_parameters(self.unit_parameter_vector(j, p))
        self.mill.check_parameters(np.asarray(p, dtype=float).ravel()[self._first_p_index])

    def _check_unit_parameters(self, v: dict) -> None:
        """The circuit's checks that the config reader makes, on parameter values (a fit or
        a sweep may set them): cuts inside the size grid, a crusher's K1 below its K2."""
        sieves = self.mill.sizes.sieves
        lo, hi = float(sieves[-1]), float(sieves[0])
        for name, node in self.flowsheet.graph.units.items():
            path = f"flowsheet.units.{name}"
            cuts = {"screen_whiten": ("d50c_mm",),
                    "crusher_whiten": ("k1_mm", "k2_mm")}.get(node.kind, ())
            for key in cuts:
                x = v.get(f"{path}.{key}")
                if x is not None and not lo <= x <= hi:
                    raise InputError(f"{path}.{key}: cut size {x:g} mm of unit {name!r} is "
                                     f"outside the size grid [{lo:.4g}, {hi:.4g}] mm")
            if node.kind == "crusher_whiten" and v[f"{path}.k2_mm"] <= v[f"{path}.k1_mm"]:
                raise InputError(f"{path}.k2_mm ({v[f'{path}.k2_mm']:g} mm) must be above "
                                 f"{path}.k1_mm ({v[f'{path}.k1_mm']:g} mm)")

    def check_domain(self, x, u, p) -> None:
        """Raise if a state puts a unit outside its domain (numbers): the units without a
        hold-up re-evaluated on the solved streams, every mill's appearance functions."""
        if not self.is_circuit:
            return self.mill.check_domain(x, u, p)
        check_units_numerically(self.flowsheet, self.mill.sizes, self.evaluate_outputs(x, u, p),
                                self.unit_parameter_values(p))
        L = self.layout
        for j, m in enumerate(self.mill_units):
            m.check_domain(np.asarray(x, dtype=float)[L.state.slice(f"unit:{m.name}")],
                           self.unit_parameter_vector(j, p),
                           float(L.inputs.get(u, "unit_speed")[j]))
        self.mill.check_domain(*self.first_mill_numeric(x, u, p))

    def describe_row(self, row: int, variable: bool = False) -> str:
        """What row ``row`` of the square residual [xdot; alg] is, in words (the unit, its
        equation family, component, segment and size class); ``variable``: the entry ``row``
        of w = [x; z] instead."""
        mill = self.mill
        if not self.is_circuit:
            return mill.describe_row(row, variable)
        L, first = self.layout, self._first
        nx = L.state.size
        if row < first.n_x:
            return mill.describe_row(row, variable)
        if nx <= row < nx + first.n_z:
            return mill.describe_row(row - nx + first.n_x, variable)
        if row < nx:
            return self._describe_state(row, variable)
        return self._describe_lifted(row - nx)

    def _describe_state(self, row: int, variable: bool) -> str:
        L, sumps = self.layout, self.flowsheet.sumps
        what = "content" if variable else "balance"
        if "sump_solids" in L.state:
            b = L.state.blocks["sump_solids"]
            if b.start <= row < b.start + b.size:
                j, c, i = np.unravel_index(row - b.start, b.shape)
                return (f"{what} of sump {sumps[j]!r}, {self.mill.components[c]}, size class "
                        f"{i + 1} ({self.mill._class_label(i)})")
            b = L.state.blocks["sump_water"]
            if b.start <= row < b.start + b.size:
                return f"water {what} of sump {sumps[row - b.start]!r}"
        for m in self.mill_units:
            b = L.state.blocks[f"unit:{m.name}"]
            if b.start <= row < b.start + b.size:
                return m.describe(row - b.start, variable)
        return f"row {row}"

    def _describe_lifted(self, j: int) -> str:
        sumps = self.flowsheet.sumps
        for name, b in self.layout.lifted.blocks.items():
            if b.start <= j < b.start + b.size:
                idx = np.unravel_index(j - b.start, b.shape) if b.shape else ()
                if name == "sump_feed":
                    return (f"lifted feed stream of sump {sumps[idx[0]]!r}, "
                            f"{self.mill.components[idx[1]]}, size class {idx[2] + 1}")
                if name == "sump_feed_water":
                    return f"lifted feed stream of sump {sumps[idx[0]]!r}, water"
                if name.startswith("unit:"):
                    return f"lifted variable {idx[0] + 1} of mill unit {name[5:]!r}"
        return f"row {self.layout.state.size + j}"


def _assemble_flowsheet(config, torn_streams):
    """The circuit around the mill (``[flowsheet]``), or None for the mill alone;
    ``torn_streams`` (a sequential-substitution solve only) are cut open into inputs."""
    if config.flowsheet is None:
        if torn_streams:
            raise InputError("torn streams need a circuit ([flowsheet])")
        return None
    components = config.component_names
    density = [config.components[c].density_t_m3 for c in components]
    fs = FlowsheetAssembly.from_graph(config.flowsheet, components, np.array(density))
    for name in torn_streams:
        if name not in fs.graph.streams or fs.graph.streams[name].is_feed:
            raise InputError(f"torn stream {name!r}: not an internal stream of the "
                             f"flowsheet; its streams are {fs.stream_names}")
    return fs
