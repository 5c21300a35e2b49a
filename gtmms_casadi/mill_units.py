"""The mills of a circuit as units with states of their own.

A circuit (``[flowsheet]``) may hold any number of mills, each one object of this module:

* :class:`GtmmsMillUnit`: a mill of the GTMMS structure, its equations those of a
  :class:`~gtmms_casadi.gtmms_mill_model.GtmmsMillModel` fed by a lifted stream.  The first
  mill of a circuit is the configuration's own (its sections at the top level of the circuit
  file; its blocks are ``holdup``, ``water`` and the mill's lifted totals of
  :class:`gtmms_casadi.layout.MillLayout`, first in x and z, its parameters named by their
  key paths without a prefix, its speed the input ``speed``); every other one has its own
  definition (a mill TOML file or an inline table: its own components' parameters, grid,
  DEM energy table, power model and parameters);
* :class:`PerfectMixingMillUnit`: Whiten's perfect-mixing ball mill
  (:mod:`gtmms_casadi.units.ball_mill_perfect_mixing`).

Each gives the flowsheet model (:class:`~gtmms_casadi.flowsheet_model.FlowsheetModel`) the
same things: its state block and lifted block (its own lifted variables, then its inlet
stream, C n solids and the water, last; ``unit:<name>`` for the mills after the first), its
parameters (named ``flowsheet.units.<name>.<key path in its definition>``), and
:meth:`terms`: its balance xdot, the definitions of its lifted variables (in z as the DAE
states them, in closed form of x), its outlet stream and its outputs (power, filling,
hold-up).  The speed of a mill after the first is the input ``unit_speed`` (one entry per
unit, fraction of critical).

Units: mass t, flow t/h, power kW.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import casadi as ca
import numpy as np

from .config import check_speed_fraction
from .errors import ConfigError, InputError
from .grid_mapping import redistribution_matrix
from .gtmms_mill_model import GtmmsMillModel
from .units import ball_mill_perfect_mixing as pm
from .units.crusher import broadbent_callcott_matrix
from .units.stream import Stream


def unit_parameter_prefix(name: str) -> str:
    """The key path prefix of a mill unit's parameters: ``flowsheet.units.<name>.``."""
    return f"flowsheet.units.{name}."


class GtmmsMillUnit:
    """A GTMMS mill with its own definition, as a unit of a circuit.

    ``model`` is the :class:`~gtmms_casadi.gtmms_mill_model.GtmmsMillModel` of the unit's
    definition built with ``feed_lifted=True``: its lifted vector ends with its feed stream (``mill_feed``,
    ``mill_feed_water``), which the circuit defines; its Functions are evaluated on the
    circuit's symbols (inlined, so the circuit's Jacobian keeps their sparsity)."""

    kind = "gtmms_mill"

    def __init__(self, name: str, model, sizes=None):
        self.name, self.model = name, model
        #: the circuit's size classes; with a grid of its own the unit's streams are mapped
        #: (eq (G1) of :mod:`gtmms_casadi.grid_mapping`): R_in to its grid, R_out back
        self.sizes = model.sizes if sizes is None else sizes
        self.mapped = self.sizes.n != model.sizes.n or not np.array_equal(
            self.sizes.sieves, model.sizes.sieves)
        if self.mapped:
            self.r_in = redistribution_matrix(self.sizes.sieves, model.sizes.sieves)
            self.r_out = redistribution_matrix(model.sizes.sieves, self.sizes.sieves)
        L = model.layout
        self.n_x, self.n_z = L.state.size, L.lifted.size
        self.n_inlet = L.C * L.n + 1
        self.prefix = unit_parameter_prefix(name)
        self.speed_fraction = model.config.mill.speed_fraction
        self.installed_power_kw = model.config.mill.installed_power_kw
        #: the key path of the unit's speed (fraction of critical): its definition's own
        self.speed_key = f"{self.prefix}mill.speed_fraction"

    def check_speed(self, value: float) -> float:
        """``value`` (fraction of critical) if the unit's power model is defined there, else
        :class:`ConfigError` naming :attr:`speed_key` and the domain."""
        return check_speed_fraction(value, self.model.config.power.model, key=self.speed_key)

    def register(self, P) -> ca.SX:
        """The unit's parameters in the circuit's set, in its own model's order."""
        own = self.model.parameters
        return ca.vertcat(*[P.add(self.prefix + n, own[n].default, own[n].unit,
                                  f"{own[n].description} (unit {self.name!r})",
                                  lower=own[n].lower, upper=own[n].upper) for n in own.names])

    def local_inputs(self, speed):
        """The unit model's input vector: no fresh feed (the unit is fed by its streams),
        the configured blend (the charge density's guard only) and the speed."""
        L, cfg = self.model.layout, self.model.config
        blend = np.array([cfg.feed["blend"][c] for c in self.model.components])
        return ca.vertcat(0.0, ca.DM(blend), 0.0, speed) if isinstance(speed, (ca.SX, ca.MX)) \
            else L.inputs.pack(feed_rate=0.0, blend=blend, water=0.0, speed=float(speed))

    def terms(self, x, z, speed, p) -> SimpleNamespace:
        """xdot, lifted definitions (z-form and closed form, the inlet rows left to the
        circuit), outlet stream (z-form and closed form) and outputs, on circuit symbols."""
        m = self.model
        u = self.local_inputs(speed)
        xdot, alg = m.dae(x, z, u, p)
        g = m.aggregates(x, u, p)
        n_int = self.n_z - self.n_inlet
        g_z = m.lifted_definitions(x, z, u, p)[:n_int]
        solids, water = m.unit_discharge(x, z, u, p)
        solids_c, water_c = m.unit_discharge(x, g, u, p)
        out = m.outputs(x=x, u=u, p=p)
        return SimpleNamespace(
            xdot=xdot, g_z=g_z, g=g[:n_int], internal=z[:n_int],
            outlet=self._outlet(solids, water), outlet_closed=self._outlet(solids_c, water_c),
            power_kw=out["power_kw"], filling=out["filling"],
            holdup_t=ca.sum1(ca.sum2(out["holdup_t"])))

    def _outlet(self, solids, water) -> Stream:
        """The unit's discharge (C x n of its grid, t/h) as a stream of the circuit's grid."""
        C = self.model.layout.C
        rows = [solids[c, :].T for c in range(C)]
        if self.mapped:
            rows = [ca.mtimes(ca.DM(self.r_out), r) for r in rows]
        return Stream(tuple(self.model.components), self.sizes, tuple(rows), water)

    def inlet_vector(self, stream: Stream):
        """The unit's inlet rows of z (C n of its grid, then the water) from the stream that
        enters it (the circuit's grid)."""
        if not self.mapped:
            return stream.vector()
        r = ca.DM(self.r_in)
        return ca.vertcat(*[ca.mtimes(r, s) for s in stream.solids], stream.water)

    def xdot_x(self, x, z, speed, p):
        """d xdot / d x of the unit (its model's assembled Jacobian)."""
        return self.model.state_jacobian(x, z, self.local_inputs(speed), p)

    def xdot_z(self, x, z, speed, p):
        """d xdot / d z of the unit, (n_x, n_z): its model's chain rule through the rate
        scalars (:attr:`GtmmsMillModel.dae_jacobian`).  The unit's xdot reads z through its
        own lifted block only (its inlet stream is the block's last rows), so these are all
        its nonzero columns in the circuit's d xdot / dz."""
        return self.state_jacobians(x, z, speed, p)[1]

    def state_jacobians(self, x, z, speed, p) -> tuple:
        """(d xdot / dx, d xdot / dz) of the unit from one call of its model's dae_jacobian:
        inlined on the circuit's symbols, the two share the rate terms (s, t, b) instead of
        building them twice (as :meth:`xdot_x` and :meth:`xdot_z` called apart would)."""
        jac = self.model.dae_jacobian(x, z, self.local_inputs(speed), p)
        return jac[0], jac[1]

    def initial_state(self) -> np.ndarray:
        return self.model.initial_state()

    def numeric(self, x, p_unit, speed):
        """(x, u, p) of the unit model at numbers."""
        return np.asarray(x, dtype=float), self.local_inputs(speed), np.asarray(p_unit, float)

    def check_parameters(self, p_unit) -> None:
        try:
            self.model.check_parameters(p_unit)
        except InputError as exc:
            raise InputError(f"unit {self.name!r}: {self.prefix}{exc}") from None

    def check_domain(self, x, p_unit, speed) -> None:
        try:
            self.model.check_domain(*self.numeric(x, p_unit, speed))
        except InputError as exc:
            raise InputError(f"mill unit {self.name!r}: {exc}") from None

    def filling_limit(self, speed) -> float:
        return self.model.filling_limit(speed)

    def describe(self, row: int, variable: bool = False) -> str:
        return f"mill unit {self.name!r}: {self.model.describe_row(row, variable)}"


class PerfectMixingMillUnit:
    """Whiten's perfect-mixing ball mill (:mod:`gtmms_casadi.units.ball_mill_perfect_mixing`)
    as a unit of a circuit: state the contents s[c, i] (t) and the water (t); lifted the pulp
    volume v (m3), then the inlet stream."""

    kind = pm.KIND

    def __init__(self, name: str, parameters: dict, components, densities, sizes):
        self.name, self.par = name, parameters
        self.components, self.densities, self.sizes = list(components), list(densities), sizes
        C, n = len(components), sizes.n
        self.C, self.n = C, n
        self.n_x, self.n_inlet = C * n + 1, C * n + 1
        self.n_z = 1 + self.n_inlet
        self.prefix = unit_parameter_prefix(name)
        self.speed_fraction = parameters["speed_fraction"]
        self.installed_power_kw = parameters["installed_power_kw"]
        #: the key path of the unit's speed (fraction of critical)
        self.speed_key = f"{self.prefix}speed_fraction"
        self.weights = pm.interpolation_weights(parameters["rd_sizes_mm"], sizes.representative)
        self.matrix = broadbent_callcott_matrix(sizes)
        self.power_model = parameters["power_model"]

    def check_speed(self, value: float) -> float:
        """``value`` (fraction of critical) inside the unit's speed range
        (:data:`~gtmms_casadi.units.ball_mill_perfect_mixing.SPEED_RANGE`), else
        :class:`ConfigError` naming :attr:`speed_key`."""
        lo, hi = pm.SPEED_RANGE
        v = float(value)
        if not (math.isfinite(v) and lo < v < hi):
            raise ConfigError(self.speed_key, f"{v:g} is outside ({lo:g}, {hi:g}), the speeds "
                                              f"(fraction of critical) of the {self.kind} "
                                              f"unit's power model")
        return v

    def register(self, P) -> ca.SX:
        par = self.par
        rows = [P.add(f"{self.prefix}rd_per_h.{k}", v, "1/h",
                      f"r/d* at {par['rd_sizes_mm'][k]:g} mm (unit {self.name!r})",
                      lower=1e-9) for k, v in enumerate(par["rd_per_h"])]
        rows.append(P.add(f"{self.prefix}residence_min", par["residence_h"] * 60.0, "min",
                          f"mean residence time of the pulp (unit {self.name!r})", lower=1e-6))
        return ca.vertcat(*rows)

    def _split(self, x):
        n = self.n
        return [x[c * n:(c + 1) * n] for c in range(self.C)], x[self.C * n]

    def _rates(self, p):
        k = len(self.par["rd_per_h"])
        return pm.breakage_coefficients([p[j] for j in range(k)], self.weights,
                                        self.par["diameter_m"], self.par["length_m"]), p[k] / 60.0

    def terms(self, x, z, speed, p) -> SimpleNamespace:
        contents, water = self._split(x)
        coefficients, residence_h = self._rates(p)
        inlet = Stream.from_vector(tuple(self.components), self.sizes, z[1:])
        v_def = pm.pulp_volume_m3(contents, water, self.densities)
        ds, dw = pm.balance(inlet, contents, water, z[0], coefficients, ca.DM(self.matrix),
                            residence_h)
        outlet = pm.discharge(self.components, self.sizes, contents, water, residence_h)
        return SimpleNamespace(
            xdot=ca.vertcat(*ds, dw), g_z=v_def, g=v_def, internal=z[:1],
            outlet=outlet, outlet_closed=outlet, power_kw=self._power(contents, water, speed),
            filling=ca.SX(self.par["ball_filling"]),
            holdup_t=sum(ca.sum1(s) for s in contents))

    def _power(self, contents, water, speed):
        """Morrell's net power of the ball charge, its voids full of the mill's pulp."""
        v = pm.pulp_volume_m3(contents, water, self.densities)
        mass = water + sum(ca.sum1(s) for s in contents)
        rho_pulp = (mass + pm.PULP_GUARD_M3) / (v + pm.PULP_GUARD_M3)
        E = pm.BED_POROSITY
        rho = (1.0 - E) * self.par["ball_density_t_m3"] + E * rho_pulp
        return self.power_model.net_power_kw(self.par["ball_filling"], speed, rho,
                                             checked=False)

    def xdot_x(self, x, z, speed, p):
        return ca.jacobian(self.terms(x, z, speed, p).xdot, x)

    def inlet_vector(self, stream: Stream):
        """The unit's inlet rows of z (the circuit's grid: C n solids, then the water)."""
        return stream.vector()

    def initial_state(self) -> np.ndarray:
        return np.zeros(self.n_x)

    def check_parameters(self, p_unit) -> None:
        return None

    def check_domain(self, x, p_unit, speed) -> None:
        return None

    def filling_limit(self, speed) -> float:
        return float(self.power_model.filling_limit(float(speed)))

    def steady_guess(self, inlet_solids, inlet_water, p_unit) -> np.ndarray:
        """The unit's state at steady state for a given inlet (numbers)."""
        coefficients, residence_h = self._rates(np.asarray(p_unit, dtype=float))
        s, w = pm.steady_contents(inlet_solids, inlet_water, [float(c) for c in coefficients],
                                  self.matrix, float(residence_h), self.densities)
        return np.append(s.ravel(), w)

    def describe(self, row: int, variable: bool = False) -> str:
        if row >= self.C * self.n:
            return f"water {'content' if variable else 'balance'} of ball mill {self.name!r}"
        c, i = divmod(row, self.n)
        return (f"{'content' if variable else 'balance'} of ball mill {self.name!r}, "
                f"{self.components[c]}, size class {i + 1}")


def build_mill_units(assembly, sizes) -> list:
    """The circuit's mills other than the configuration's own, in declaration order."""
    out = []
    for name in assembly.mill_units:
        node = assembly.graph.units[name]
        if node.kind == pm.KIND:
            out.append(PerfectMixingMillUnit(name, node.parameters, assembly.components,
                                             assembly.densities, sizes))
        else:
            out.append(GtmmsMillUnit(name, GtmmsMillModel(node.parameters["config"],
                                                          feed_lifted=True), sizes))
    return out
