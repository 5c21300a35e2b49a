"""The circuit as one system: every stream of a flowsheet as an expression of the unit states.

:class:`FlowsheetAssembly` is the one place where units are joined.  The units with a hold-up
(the GTMMS mill, sumps) have outlets that are functions of their own states; every other unit
(screen, trommel, hydrocyclone, crusher, mixer, splitter) maps its inlets to its outlets
without a hold-up.  Cutting the outlets of the units with a hold-up leaves an acyclic graph
(every recycle of a grinding circuit runs through the mill or a sump; a loop of classifiers
and crushers alone is refused, naming its streams), so one pass over the units without a
hold-up, in the order of that graph, gives every stream in closed form:

    streams = F(fresh feed, outlets of the units with hold-up)

The same pass serves numbers (the units' own checks then run: a Plitt cyclone roping, a cut
size outside the grid) and CasADi symbols (the mill model's lifted stream variables, so the
steady state, simulation, optimisation, calibration and MPC solve the whole circuit as one
system with exact derivatives).  The equation-oriented solve needs no tear streams; the
graph's tears (:mod:`gtmms_casadi.units.flowsheet_config`) serve the sequential-substitution
solve the anchors use (``benchmarks/bench_circuit.py``) and name the circulating load.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError
from . import KINDS
from .flowsheet_config import (FlowsheetGraph, _is_acyclic, _topological_order,
                               strongly_connected_components)
from .stream import Stream

#: Unit kinds with states of their own (their outlets are functions of the states).
WITH_HOLDUP = ("gtmms_mill", "sump", "ball_mill_perfect_mixing")
MILL = "gtmms_mill"
SUMP = "sump"
#: Unit kinds that are mills (reported per unit: power, filling, specific energy).
MILL_KINDS = ("gtmms_mill", "ball_mill_perfect_mixing")
#: Slurry flow (m3/h) added to a cyclone's feed in the symbolic circuit only, so that Plitt's
#: correlations stay finite at an empty sump (a start-up from empty); 1e-6 m3/h is below any
#: figure the model reports, and the split stays exact (the underflow is a fraction of the feed).
CYCLONE_FLOW_GUARD_M3PH = 1e-6


#: Unit parameters that are model parameters (CasADi symbols named by their config key path,
#: ``flowsheet.units.<unit>.<key>``): fitted by ``gtmms fit --params``, differentiated by the
#: sensitivities, swept without a rebuild.  kind -> {key: (unit, description, lower, upper)};
#: the other keys (geometry, counts, the fish hook) stay numbers of the model.
SYMBOLIC_UNIT_PARAMETERS = {
    "screen_whiten": {
        "d50c_mm": ("mm", "corrected cut size", 1e-3, np.inf),
        "alpha": ("-", "sharpness of the efficiency curve", 1e-3, 100.0),
        "water_to_oversize": ("-", "fraction of the feed water to the oversize", 0.0, 1.0),
        "fines_bypass": ("-", "fraction of the finest solids to the oversize", 0.0, 1.0)},
    "hydrocyclone_plitt": {
        "d50_factor": ("-", "calibration factor F1 of Plitt's cut size", 1e-3, np.inf),
        "pressure_factor": ("-", "calibration factor F2 of Plitt's pressure", 1e-3, np.inf),
        "split_factor": ("-", "calibration factor F3 of Plitt's flow split", 1e-3, np.inf),
        "sharpness_factor": ("-", "calibration factor F4 of Plitt's sharpness", 1e-3, np.inf)},
    "crusher_whiten": {
        "k1_mm": ("mm", "size below which nothing is broken (K1)", 1e-3, np.inf),
        "k2_mm": ("mm", "size above which everything is broken (K2)", 1e-3, np.inf),
        "k3": ("-", "shape of the classification function (K3)", 1e-3, 100.0)},
    "sump": {
        "residence_min": ("min", "nominal residence time", 1e-6, np.inf),
        "water_addition_tph": ("t/h", "dilution water", 0.0, np.inf)},
    "mixer": {"water_addition_tph": ("t/h", "water added", 0.0, np.inf)},
}


def unit_parameter_key(unit: str, key: str) -> str:
    """The config key path of a unit parameter, its name as a model parameter."""
    return f"flowsheet.units.{unit}.{key}"


def with_parameter_values(assembly: "FlowsheetAssembly", values) -> dict:
    """unit -> its parameters with those that are model parameters taken from ``values``
    (a mapping by key path, to numbers or symbols); the sump's residence in hours."""
    out = {}
    for name, node in assembly.graph.units.items():
        par = dict(node.parameters)
        for key in SYMBOLIC_UNIT_PARAMETERS.get(node.kind, {}):
            path = unit_parameter_key(name, key)
            if path not in values:
                continue
            if node.kind == "sump" and key == "residence_min":
                par["residence_h"] = values[path] / 60.0
            else:
                par[key] = values[path]
        out[name] = par
    return out


def unit_parameter_defaults(assembly: "FlowsheetAssembly"):
    """(key path, value from the config, unit, description, lower, upper) of every unit
    parameter that is a model parameter."""
    rows = []
    for name, node in assembly.graph.units.items():
        for key, (unit, what, lo, hi) in SYMBOLIC_UNIT_PARAMETERS.get(node.kind, {}).items():
            value = (node.parameters["residence_h"] * 60.0
                     if node.kind == "sump" and key == "residence_min" else node.parameters[key])
            rows.append((unit_parameter_key(name, key), float(value), unit,
                         f"{what} of unit {name!r}", lo, hi))
    return rows


@dataclass(frozen=True)
class FlowsheetAssembly:
    """A validated flowsheet joined for evaluation.

    Attributes
    ----------
    graph: the :class:`~gtmms_casadi.units.flowsheet_config.FlowsheetGraph`.
    components: ore component names (the streams' order).
    densities: solids density per component (t/m3).
    mill: the name of the configuration's own GTMMS mill unit (no ``config`` of its own).
    sumps: names of the sump units, in declaration order.
    mill_units: the names of the other mills (a ``gtmms_mill`` with its own definition, a
        ``ball_mill_perfect_mixing``), in declaration order (:mod:`gtmms_casadi.mill_units`).
    order: the units without a hold-up, in evaluation order.
    feed: the name of the circuit feed stream (the config's ``[feed]``).
    circulating: the streams whose solids make the circulating load (``flowsheet.circulating``;
        by default the streams into the mill from other units).
    """

    graph: FlowsheetGraph
    components: tuple
    densities: tuple
    mill: str
    sumps: tuple
    order: tuple
    feed: str
    circulating: tuple
    mill_units: tuple = ()

    @property
    def mills(self) -> tuple:
        """Every mill of the circuit, the configuration's own first."""
        return (self.mill, *self.mill_units)

    @classmethod
    def from_graph(cls, graph: FlowsheetGraph, components, densities) -> "FlowsheetAssembly":
        units = graph.units
        mills = [u for u in units.values() if u.kind == MILL and "config" not in u.parameters]
        if len(mills) != 1:
            raise ConfigError("flowsheet.units", f"a circuit needs exactly one unit of kind "
                                                 f"{MILL!r} without a 'config' of its own (the "
                                                 f"mill of this configuration's sections), got "
                                                 f"{len(mills)}: {[u.name for u in mills]}; "
                                                 f"other mills name their definition "
                                                 f"(config = 'mill.toml')")
        others = tuple(n for n, u in units.items() if u.kind in MILL_KINDS
                       and n != mills[0].name)
        feeds = graph.feeds
        if len(feeds) != 1:
            raise ConfigError("flowsheet.streams", f"a circuit takes one feed stream (from = "
                                                   f"'feed': the configuration's [feed]), got "
                                                   f"{feeds}; add water on a mixer or sump unit "
                                                   f"(water_addition_tph)")
        stateless = [n for n, u in units.items() if u.kind not in WITH_HOLDUP]
        edges = [(s.source.unit, s.target.unit, s.name) for s in graph.streams.values()
                 if s.source is not None and s.target is not None
                 and units[s.source.unit].kind not in WITH_HOLDUP
                 and units[s.target.unit].kind not in WITH_HOLDUP]
        if not _is_acyclic(stateless, edges):
            loops = [set(c) for c in strongly_connected_components(stateless, edges)
                     if len(c) > 1 or any(a == b == c[0] for a, b, _ in edges)]
            loop = [s for a, b, s in edges if any(a in c and b in c for c in loops)]
            raise ConfigError(graph.streams[loop[0]].key if loop else "flowsheet",
                              f"a recycle of units without a hold-up (streams {loop}): every "
                              f"loop must pass through the mill or a sump unit (a closed "
                              f"crushing loop needs a bin: add a 'sump' unit in it)")
        # default: what the circuit returns to the mill (the streams into it from other
        # units: trommel oversize, cyclone underflow, crushed pebbles), the field's definition
        mill = mills[0].name
        every_mill = (mill, *others)
        circulating = tuple(graph.raw.get("circulating", ())) or tuple(
            s.name for s in graph.streams.values()
            if s.target is not None and s.target.unit in every_mill and s.source is not None
            and s.source.unit != s.target.unit and not _mill_to_mill(s, units))
        for name in circulating:
            if name not in graph.streams:
                raise ConfigError("flowsheet.circulating", f"stream {name!r} is not in the "
                                                           f"flowsheet; its streams are "
                                                           f"{list(graph.streams)}")
        return cls(graph=graph, components=tuple(components), densities=tuple(densities),
                   mill=mills[0].name,
                   sumps=tuple(n for n, u in units.items() if u.kind == SUMP),
                   order=_topological_order(stateless, edges), feed=feeds[0],
                   circulating=circulating, mill_units=others)

    # ------------------------------------------------------------------ evaluation
    def unit_parameters(self, name: str) -> dict:
        return self.graph.units[name].parameters

    def streams(self, fresh: Stream, outlets: dict, symbolic: bool = False,
                torn: dict | None = None, computed: dict | None = None,
                parameters: dict | None = None) -> dict:
        """Every stream (name -> Stream) from the fresh feed and the outlets of the units
        with a hold-up (``outlets``: unit -> {outlet port: Stream}).

        ``torn`` (name -> Stream) cuts streams open, as a sequential-modular solve does: the
        units downstream see the given value; what the upstream unit makes of the stream goes
        into ``computed`` (name -> Stream) instead.  ``parameters`` (unit -> parameters,
        :func:`with_parameter_values`) replaces the config's.
        """
        g = self.graph
        torn = torn or {}
        values = {self.feed: fresh, **torn}
        for unit, ports in outlets.items():
            names = g.outlet_streams(unit)
            for port, stream in ports.items():
                if names[port] not in torn:
                    values[names[port]] = stream
        for unit in self.order:
            node = g.units[unit]
            inlets = {port: [values[n] for n in names]
                      for port, names in g.inlet_streams(unit).items()}
            params = node.parameters if parameters is None else parameters[unit]
            if symbolic and node.kind == "hydrocyclone_plitt":
                params = {**params, "flow_guard_m3ph": CYCLONE_FLOW_GUARD_M3PH}
            # a symbolic circuit is the model's build: its parameters were checked when
            # the configuration was read
            result = KINDS[node.kind](params, inlets, list(self.densities), checked=not symbolic)
            for port, name in g.outlet_streams(unit).items():
                if name in torn:
                    if computed is not None:
                        computed[name] = result[port]
                else:
                    values[name] = result[port]
        for unit, ports in outlets.items():
            for port, name in g.outlet_streams(unit).items():
                if name in torn and computed is not None:
                    computed[name] = ports[port]
        return values

    def inlet(self, unit: str, values: dict) -> Stream:
        """The sum of the streams entering ``unit`` (its one inlet port)."""
        (names,) = self.graph.inlet_streams(unit).values()
        return _sum([values[n] for n in names])

    def product(self, values: dict) -> Stream:
        """The circuit product: the sum of the streams to 'product'."""
        return _sum([values[n] for n in self.graph.products])

    def circulating_solids(self, values: dict):
        """Solids (t/h) of the circulating streams."""
        out = 0.0
        for n in self.circulating:
            out = out + values[n].solids_tph()
        return out

    @property
    def stream_names(self) -> list[str]:
        return list(self.graph.streams)


class SymbolicCircuit:
    """The flowsheet's equations in the model's vectors (layout
    :class:`~gtmms_casadi.layout.MillLayout` of a circuit): the sumps' contents in x, the
    inlets of the units with a hold-up in z, the torn streams in u.  The mill unit's own
    terms (its balance, its discharge) are :class:`~gtmms_casadi.mill.MillModel`'s."""

    def __init__(self, assembly: FlowsheetAssembly, layout, sizes, torn_streams=(),
                 parameters: dict | None = None):
        self.assembly, self.layout, self.sizes = assembly, layout, sizes
        self.torn_streams = tuple(torn_streams)
        #: unit -> parameters, the model parameters among them as symbols
        self.parameters = parameters or {n: u.parameters
                                         for n, u in assembly.graph.units.items()}

    def _stream(self, solids, water) -> Stream:
        return Stream(self.assembly.components, self.sizes, tuple(solids), water)

    def sump_contents(self, x, j):
        """Solids (one vector per component, t) and water (t) of sump j."""
        L = self.layout
        solids = [x[L.state.index("sump_solids", j, c, 0):
                    L.state.index("sump_solids", j, c, 0) + L.n] for c in range(L.C)]
        return solids, x[L.state.index("sump_water", j)]

    def outlets(self, discharge: Stream, x, others: dict | None = None) -> dict:
        """Outlet streams of the units with a hold-up: the mill's discharge, the sumps'
        pumped flow (eq S1 of :mod:`gtmms_casadi.units.sump`) and ``others`` (unit ->
        outlet stream: the other mills, :mod:`gtmms_casadi.mill_units`)."""
        from .sump import sump_outflow

        fs = self.assembly
        out = {fs.mill: {"product": discharge}}
        for name, stream in (others or {}).items():
            out[name] = {"product": stream}
        for j, name in enumerate(fs.sumps):
            solids, water = self.sump_contents(x, j)
            out_s, out_w = sump_outflow(solids, water, self.parameters[name]["residence_h"])
            out[name] = {"product": self._stream(out_s, out_w)}
        return out

    def torn_values(self, u) -> dict:
        """The torn streams' values from the inputs (a sequential-substitution solve)."""
        L = self.layout
        out = {}
        for k, name in enumerate(self.torn_streams):
            start = L.inputs.index("torn", k, 0)
            out[name] = Stream.from_vector(self.assembly.components, self.sizes,
                                           u[start:start + L.C * L.n + 1])
        return out

    def streams(self, discharge: Stream, fresh: Stream, x, u,
                others: dict | None = None) -> tuple[dict, dict]:
        """Every stream (symbolic) and what the units make of the torn ones; ``others``:
        the outlets of the other mills (unit -> Stream)."""
        computed: dict = {}
        values = self.assembly.streams(fresh, self.outlets(discharge, x, others), symbolic=True,
                                       torn=self.torn_values(u), computed=computed,
                                       parameters=self.parameters)
        return values, computed

    def unit_inlets(self, values: dict):
        """The lifted inlets, in the layout's order: the mill feed's solids and water, then
        every sump's solids, then every sump's water."""
        import casadi as ca

        fs = self.assembly
        inlets = [fs.inlet(fs.mill, values)] + [fs.inlet(s, values) for s in fs.sumps]
        solids = [ca.vertcat(*st.solids) for st in inlets]
        return ca.vertcat(solids[0], inlets[0].water, *solids[1:],
                          *[st.water for st in inlets[1:]])

    def sump_balances(self, x, z):
        """d content / dt of every sump (eq S1): solids in the layout's order, then the water
        of each sump; the inlets are the lifted ``sump_feed`` variables of z."""
        import casadi as ca

        from .sump import sump_derivatives

        fs, L = self.assembly, self.layout
        if not fs.sumps:
            return ca.SX(0, 1)
        solids, water = [], []
        for j, name in enumerate(fs.sumps):
            start = L.lifted.index("sump_feed", j, 0, 0)
            inlet = Stream.from_vector(fs.components, self.sizes, ca.vertcat(
                z[start:start + L.C * L.n], z[L.lifted.index("sump_feed_water", j)]))
            held, held_water = self.sump_contents(x, j)
            par = self.parameters[name]
            ds, dw = sump_derivatives(inlet, held, held_water, par["residence_h"],
                                      par["water_addition_tph"])
            solids += ds
            water.append(dw)
        return ca.vertcat(*solids, *water)

    def outputs(self, values: dict, x, computed: dict, closed) -> tuple:
        """The circuit product (C x n and water, t/h) and the circuit's outputs: every
        stream's solids (rows stream-major, then component; t/h) and water, the circulating
        load (circulating solids / fresh feed solids), the sumps' pulp volume (m3) and, for
        a sequential-substitution solve, the torn streams as the units compute them.
        ``closed`` turns an expression into closed form of the states."""
        import casadi as ca

        from .sump import pulp_volume_m3

        fs = self.assembly
        prod = fs.product(values)
        names = fs.stream_names
        solids = ca.vertcat(*[ca.horzcat(*values[nm].solids).T for nm in names])
        fresh = values[fs.feed].solids_tph()
        out = {
            "stream_solids_tph": closed(solids),
            "stream_water_tph": closed(ca.vertcat(*[values[nm].water for nm in names])),
            "circulating_load": closed(fs.circulating_solids(values) / (fresh + 1e-12)),
        }
        if fs.sumps:
            out["sump_volume_m3"] = ca.vertcat(*[
                pulp_volume_m3(*self.sump_contents(x, j), list(fs.densities))
                for j in range(len(fs.sumps))])
        if self.torn_streams:
            out["torn_computed"] = closed(ca.vertcat(*[
                computed[nm].vector().T for nm in self.torn_streams]))
        return closed(ca.horzcat(*prod.solids).T), closed(prod.water), out


def _mill_to_mill(stream, units) -> bool:
    """A stream from one mill straight into another (the SAG discharge fed to a ball mill) is
    transfer, not recycle: not a circulating stream by default."""
    return units[stream.source.unit].kind in MILL_KINDS and \
        units[stream.target.unit].kind in MILL_KINDS


def _sum(streams: list[Stream]) -> Stream:
    first = streams[0]
    solids, water = list(first.solids), first.water
    for s in streams[1:]:
        solids = [a + b for a, b in zip(solids, s.solids)]
        water = water + s.water
    return first.with_flows(solids, water)


# ------------------------------------------------------------------ reporting

def numeric_streams(assembly: FlowsheetAssembly, sizes, outputs: dict) -> dict:
    """name -> numeric :class:`Stream` from a model's evaluated outputs
    (``stream_solids_tph``, ``stream_water_tph``)."""
    import numpy as np

    C = len(assembly.components)
    solids = np.atleast_2d(outputs["stream_solids_tph"])
    water = np.atleast_1d(outputs["stream_water_tph"])
    out = {}
    for k, name in enumerate(assembly.stream_names):
        block = np.maximum(solids[k * C:(k + 1) * C], 0.0)   # rounding below 0 t/h
        out[name] = Stream.from_matrix(assembly.components, sizes, block, max(water[k], 0.0))
    return out


def stream_report(assembly: FlowsheetAssembly, sizes, outputs: dict) -> dict:
    """The ``streams``, ``circulating_load`` and ``flowsheet`` entries of a circuit's JSON:
    per stream its ends, solids by component (t/h), water (t/h), % solids, % passing and P80
    (mm) per component and of the blend."""
    import math

    g = assembly.graph
    values = numeric_streams(assembly, sizes, outputs)
    streams = {}
    for name, st in values.items():
        edge = g.streams[name]
        total = float(st.solids_tph())
        passing, p80 = {}, {}
        for c in (*assembly.components, None):
            key = "blend" if c is None else c
            has = float(st.solids_tph(c)) > 0.0
            passing[key] = st.passing_percent(c).tolist() if has else [math.nan] * sizes.n
            p80[key] = float(st.p80_mm(c)) if has else math.nan
        streams[name] = {
            "from": "feed" if edge.source is None else str(edge.source),
            "to": "product" if edge.target is None else str(edge.target),
            "rate_tph": {**{c: float(st.solids_tph(c)) for c in assembly.components},
                         "total": total},
            "water_tph": float(st.water),
            "solids_percent": 100.0 * total / (total + float(st.water)) if total > 0 else 0.0,
            "passing_percent": passing,
            "p80_mm": p80,
        }
    units = {n: {"kind": u.kind, "title": KINDS[u.kind].title} for n, u in g.units.items()}
    return {
        "flowsheet": {"name": g.name, "units": units,
                      "calculation_order": list(g.calculation_order),
                      "tear_streams": list(g.tear_streams),
                      "circulating_streams": list(assembly.circulating)},
        "streams": streams,
        "circulating_load": float(outputs["circulating_load"]),
    }


def check_units_numerically(assembly: FlowsheetAssembly, sizes, outputs: dict,
                            parameters: dict | None = None) -> None:
    """Re-evaluate every unit without a hold-up on the solved streams with numbers, so that
    the units' own domain checks run (a Plitt cyclone roping, a cut outside the grid); raises
    their :class:`~gtmms_casadi.errors.InputError` naming the unit."""
    from ..errors import InputError

    values = numeric_streams(assembly, sizes, outputs)
    g = assembly.graph
    for unit in assembly.order:
        node = g.units[unit]
        inlets = {port: [values[n] for n in names]
                  for port, names in g.inlet_streams(unit).items()}
        try:
            KINDS[node.kind](node.parameters if parameters is None else parameters[unit],
                             inlets, list(assembly.densities))
        except InputError as exc:
            raise InputError(f"unit {unit!r} ({node.kind}): {exc}") from None
