"""The flowsheet model: a configuration's units joined by streams (docs/architecture.md).

:class:`FlowsheetModel` is the model every job builds (as :class:`gtmms_casadi.mill.
MillModel`).  A flowsheet joins unit models by streams, as one of IDAES or JKSimMet does; its
first mill is the GTMMS III mill of the configuration's top-level sections
(:class:`~gtmms_casadi.gtmms_mill_model.GtmmsMillModel`).  Its *system* (the vectors and the
CasADi Functions of the one DAE) is

* for a configuration without ``[flowsheet]``, a flowsheet of one unit: that mill's own model,
  fed by the inputs (its Functions and layout are the model's);
* for a circuit, :class:`~gtmms_casadi.circuit_system.CircuitSystem`: the mills (the first
  fed by a lifted stream), the sumps and the units without a hold-up, assembled into one DAE.

Both systems offer the same things (layout, parameters, ``dae``, ``aggregates``, ``ode``,
``outputs``, ``rate_terms``, ``dae_jacobian``, inputs, initial state, checks, the rows'
descriptions); this class hands them out, and the first mill's configuration, grid and power
model as they are.

Units: mass t, flow t/h, power kW.
"""

from __future__ import annotations

import numpy as np

from .circuit_system import CircuitSystem
from .errors import InputError
from .gtmms_mill_model import GtmmsMillModel, evaluate_outputs, rate_terms_numeric
from .units.flowsheet import FlowsheetAssembly

#: What the flowsheet model takes from its first mill unit as it is (the mill's configuration,
#: grid, geometry, power model and helpers): :meth:`FlowsheetModel.__getattr__`.
FROM_FIRST_MILL = (
    "sizes", "components", "density", "feed_retained", "power_model", "mill_volume_m3",
    "segment_volume_m3", "has_balls", "appearance", "filling_limit",
    "filling_domain_description", "lifted_power_and_filling", "filling_of", "_nominal_blend",
    "_nominal_feed", "_nominal_volume_fractions", "_dem_table", "_class_label",
    "size_at_passing", "passing_at")
#: What it takes from its system: the vectors and the Functions.
FROM_SYSTEM = ("layout", "parameters", "dae", "aggregates", "ode", "outputs", "rate_terms",
               "output_names", "output_kinds", "_sym")


class FlowsheetModel:
    """The symbolic model of a configuration: its units joined by streams (module docstring).

    Attributes
    ----------
    config: the validated :class:`~gtmms_casadi.config.MillConfig`.
    mill: the first mill unit's model (:class:`~gtmms_casadi.gtmms_mill_model.GtmmsMillModel`).
    flowsheet: the :class:`~gtmms_casadi.units.flowsheet.FlowsheetAssembly` (None: one mill).
    system: the first mill's model (one unit) or the :class:`CircuitSystem`.
    mill_units: the mills after the first (:mod:`gtmms_casadi.mill_units`), in order.
    layout, parameters, dae, aggregates, ode, outputs, rate_terms, dae_jacobian: the system's.
    """

    def __init__(self, config, torn_streams: tuple[str, ...] = ()):
        self.config = config
        self.torn_streams = tuple(torn_streams)
        self.flowsheet = _assemble_flowsheet(config, torn_streams)
        self.mill = GtmmsMillModel(config, feed_lifted=self.flowsheet is not None)
        self.system = self.mill if self.flowsheet is None else \
            CircuitSystem(self.mill, self.flowsheet, self.torn_streams)
        for name in FROM_SYSTEM:
            setattr(self, name, getattr(self.system, name))
        self.mill_units = getattr(self.system, "mill_units", [])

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
        """Every mill unit of a circuit, the first (the configuration's own) first."""
        return [self.system.first, *self.mill_units] if self.is_circuit else []

    @property
    def dae_jacobian(self):
        """The system's DAE Jacobian (x, z, u, p) -> (xdot_x, xdot_z, alg_x, alg_z), built on
        first use (:attr:`GtmmsMillModel.dae_jacobian`, :attr:`CircuitSystem.dae_jacobian`)."""
        return self.system.dae_jacobian

    # ------------------------------------------------------------------ numbers
    def inputs(self, feed_rate: float | None = None, blend: dict | None = None,
               water: float | None = None, speed: float | None = None,
               unit_speeds: dict | None = None) -> np.ndarray:
        """The numeric input vector u, from the config's feed with overrides (validated);
        ``unit_speeds`` {mill unit: fraction of critical}: the speeds of a circuit's mills
        after the first (the input ``unit_speed``)."""
        if not self.is_circuit:
            if unit_speeds:
                raise InputError(f"unit speeds {sorted(unit_speeds)}: the model is one mill "
                                 f"(its speed is mill.speed_fraction)")
            return self.system.inputs(feed_rate, blend, water, speed)
        return self.system.inputs(feed_rate, blend, water, speed, unit_speeds)

    def parameter_values(self, overrides: dict | None = None) -> np.ndarray:
        """Numeric parameter vector: config values with ``overrides`` by name, checked."""
        p = self.parameters.values(overrides)
        self.check_parameters(p)
        return p

    def initial_state(self) -> np.ndarray:
        """The configured state at t = 0 (empty mill, or the given hold-up; a circuit's sumps
        hold their dilution water at its steady level)."""
        return self.system.initial_state()

    def mill_inlet_numeric(self, x, u, p) -> tuple[np.ndarray, float]:
        """The stream entering the first mill at a numeric state: solids (C, n) and water,
        t/h (the fresh feed for the mill alone; fresh feed plus recycles in a circuit)."""
        return self.system.mill_inlet_numeric(x, u, p)

    def first_mill_numeric(self, x, u, p) -> tuple:
        """(x, u, p) of the first mill's own model at the model's numbers."""
        if not self.is_circuit:
            return x, u, p
        return self.system.first_mill_numeric(x, u, p)

    def evaluate_outputs(self, x, u, p) -> dict:
        """Numeric outputs at (x, u, p) as numpy arrays, by name."""
        return evaluate_outputs(self, x, u, p)

    def rate_terms_numeric(self, x, u, p) -> dict:
        """The first mill's rate constants at a state: s[c,k,:], t[c,k,:] (1/h), b[c,k]
        (n x n), tw[k]."""
        return rate_terms_numeric(self, x, u, p)

    def unit_parameter_values(self, p) -> dict:
        """unit -> its parameters at the numeric parameter vector ``p`` (a circuit)."""
        return self.system.unit_parameter_values(p)

    def unit_parameter_vector(self, j: int, p) -> np.ndarray:
        """The numeric parameter vector of other mill j (its own model's order) from p."""
        return self.system.unit_parameter_vector(j, p)

    # ------------------------------------------------------------------ checks
    def check_parameters(self, p) -> None:
        """Checks that involve two parameters (each one's own range is the ParameterSet's),
        of every unit."""
        self.system.check_parameters(p)

    def check_domain(self, x, u, p) -> None:
        """Raise if a state puts a unit outside its domain (numbers)."""
        self.system.check_domain(x, u, p)

    def describe_row(self, row: int, variable: bool = False) -> str:
        """What row ``row`` of the square residual [xdot; alg] is, in words; ``variable``:
        the entry ``row`` of w = [x; z] instead."""
        return self.system.describe_row(row, variable)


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
