"""A circuit's checks in the mill's terms: parameter combinations of every unit, the units'
domains at a state, and what a row of the circuit's residual is.

A mixin of :class:`gtmms_casadi.circuit_system.CircuitSystem` (reading its flowsheet, layout,
mills and parameters).
"""

from __future__ import annotations

import numpy as np

from .errors import InputError
from .units.flowsheet import check_units_numerically


class CircuitChecks:
    """The circuit's checks (module docstring)."""

    def check_parameters(self, p) -> None:
        """Checks that involve two parameters (each one's own range is the ParameterSet's),
        of every unit."""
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
        L, first = self.layout, self.first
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
