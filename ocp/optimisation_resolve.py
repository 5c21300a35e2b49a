"""The throughput optimiser's specification turned into the numbers of one NLP call:
objective weights, product-size weights, the bounds of every decision and each mill's
limits, checked against the model (an InputError naming the option and the range).

A mixin of :class:`ocp.optimise.ThroughputOptimiser` (split from :mod:`ocp.optimise`, whose
docstring states the problem); units t/h, kW, mm, fraction of critical.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from gtmms_casadi.config import check_speed_fraction
from gtmms_casadi.errors import InputError

from .circuit_decisions import (
    DECISION_OPTIONS,
    check_cut_range,
    check_unit_speed_bounds,
    named_unit,
    unit_filling_cap,
)
from .optimisation_spec import PRODUCT_ROWS, OptimisationSpec

#: Energy scale of the specific-energy objective (kWh/t).
ENERGY_REF_KWH_T = 1.0


@dataclass
class _Resolved:
    """A specification turned into the numbers of one NLP call."""

    objective_weights: np.ndarray
    objective_unit: str
    objective_ref: float
    sense: float                 # -1 maximise, +1 minimise
    product_weights: np.ndarray  # (PRODUCT_ROWS, C+1, n)
    product_levels: np.ndarray   # (PRODUCT_ROWS,) fraction, -inf for unused rows
    power_max_kw: float          # the primary mill's
    filling_max: float           # the primary mill's
    blend_lo: np.ndarray
    blend_hi: np.ndarray
    feed_lo: float
    feed_hi: float
    speed_lo: float
    speed_hi: float
    #: a circuit's other mills' speeds, its unit settings (decision units), every mill's
    #: power limit (kW) and every GTMMS mill's filling limit (the primary first)
    unit_speed_lo: np.ndarray = None
    unit_speed_hi: np.ndarray = None
    theta_lo: np.ndarray = None
    theta_hi: np.ndarray = None
    mill_power_max: np.ndarray = None
    mill_filling_max: np.ndarray = None


class SpecResolution:
    """The optimiser's steps from a specification to its numbers (module docstring)."""

    def _resolve(self, spec: OptimisationSpec) -> _Resolved:
        m, C, n = self.model, self.C, self.n
        weights = np.zeros(2 + C)
        if spec.objective == "throughput":
            weights[0], unit, ref, sense = -1.0, "t/h", self.feed_ref, -1.0
        elif spec.objective == "specific_energy":
            weights[-1], unit, ref, sense = 1.0, "kWh/t", ENERGY_REF_KWH_T, 1.0
        else:
            c = self._component(spec.objective.split(":", 1)[1], "objective")
            weights[1 + c], unit, ref, sense = -1.0, "t/h", self.feed_ref, -1.0

        prod_w = np.zeros((PRODUCT_ROWS, C + 1, n))
        levels = np.full(PRODUCT_ROWS, -np.inf)
        for r, t in enumerate(spec.product):
            row = C if t.component is None else self._component(t.component, "product target")
            # passing_at of the identity: the interpolation weights of the passing values
            prod_w[r, row] = self._product_weights(t)
            levels[r] = t.percent / 100.0
        lo, hi = self._blend_bounds(spec)
        F0 = self.feed_ref
        f_lo, f_hi = spec.feed_bounds_tph or (0.1 * F0, np.inf)
        speed_bounds = spec.speed_bounds
        named = named_unit(spec.mill_speed_bounds, [r.name for r in self.mills], "mill",
                           "--speed-bounds")
        if self.mills[0].name in named:       # the primary mill by its unit name
            speed_bounds = named.pop(self.mills[0].name)
        sp = m.config.mill.speed_fraction
        s_lo, s_hi = speed_bounds or (sp, sp)
        if speed_bounds is not None:
            # on a circuit with several mills, say which mill's speed it is
            key = (f"speed bounds of mill {self.mills[0].name} (--speed-bounds)"
                   if len(self.mills) > 1 else "speed_bounds (--speed-bounds)")
            for v in (s_lo, s_hi):
                check_speed_fraction(v, m.config.power.model, key=key)
        power_max = m.config.mill.installed_power_kw if spec.power_max_kw is None \
            else spec.power_max_kw
        r = _Resolved(weights, unit, ref, sense, prod_w, levels, power_max,
                      spec.filling_max, lo, hi, f_lo, f_hi, s_lo, s_hi)
        self._resolve_circuit(spec, r, named)
        return r

    def _product_weights(self, t) -> np.ndarray:
        """The interpolation weights of the passing values at a product target's size
        (``passing_at`` of the identity); a size outside the sieves is an InputError naming
        the option (--p80-max or --passing), the allowed range and the value."""
        sieves = self.model.sizes.sieves
        lo, hi = float(sieves[-1]), float(sieves[0])
        if not (lo <= t.size_mm <= hi):
            option = "--p80-max" if t.kind == "p80" else "--passing"
            raise InputError(f"product target {t.label!r} ({option}): size {t.size_mm:g} mm "
                             f"outside the sieve range [{lo:.4g}, {hi:.4g}] mm of the size "
                             f"grid")
        return self.model.passing_at(np.eye(self.n), t.size_mm)

    def _named_spec(self, spec: OptimisationSpec) -> OptimisationSpec:
        """``spec`` with every unit left unnamed (the key None: the circuit's only unit of
        its kind) replaced by that unit's name, so that the result's ``spec`` names it."""
        mills = [row.name for row in self.mills]
        changes = {}
        for field_name, choices, what, option in (
                ("mill_speed_bounds", mills, "mill", "--speed-bounds"),
                ("mill_power_max_kw", mills, "mill", "--power-max"),
                ("mill_filling_max", mills, "mill", "--filling-max")):
            changes[field_name] = named_unit(getattr(spec, field_name), choices, what, option)
        for kind, field_name, what in (("crusher", "crusher_setting_bounds", "crusher"),
                                       ("screen", "screen_cut_bounds", "screen"),
                                       ("water", "water_bounds", "sump or mixer")):
            units = [d.unit for d in self.decisions if d.kind == kind]
            changes[field_name] = named_unit(getattr(spec, field_name), units, what,
                                             DECISION_OPTIONS[kind])
        return replace(spec, **changes)

    def _blend_bounds(self, spec):
        """No bounds given: the optimum for the ore the mill gets, the config's blend fixed
        (a planner frees a share by giving its availability; unnamed shares are then free)."""
        C = self.C
        lo = np.zeros(C) if spec.blend_bounds else self.model._nominal_blend().astype(float)
        hi = np.ones(C) if spec.blend_bounds else lo.copy()
        for name, (a, b) in spec.blend_bounds.items():
            c = self._component(name, "blend bounds")
            lo[c], hi[c] = a, b
        if lo.sum() > 1.0 + 1e-12 or hi.sum() < 1.0 - 1e-12:
            raise InputError(f"blend bounds: no blend sums to 1 within them (lower bounds sum "
                             f"to {lo.sum():.4g}, upper bounds to {hi.sum():.4g})")
        return lo, hi

    def _resolve_circuit(self, spec, r: _Resolved, unit_speeds: dict) -> None:
        """The circuit's part of the numbers: other mills' speeds, unit settings, each mill's
        power and filling limits (names and ranges checked against the model: exit 2)."""
        m = self.model
        sp = np.array([u.speed_fraction for u in m.mill_units], dtype=float)
        r.unit_speed_lo, r.unit_speed_hi = sp.copy(), sp.copy()
        for j, unit in enumerate(m.mill_units):
            if unit.name in unit_speeds:
                lo, hi = unit_speeds[unit.name]
                check_unit_speed_bounds(unit, lo, hi)
                r.unit_speed_lo[j], r.unit_speed_hi[j] = lo, hi
        self._resolve_settings(spec, r)
        mills = [row.name for row in self.mills]
        power = named_unit(spec.mill_power_max_kw, mills, "mill", "--power-max")
        filling = named_unit(spec.mill_filling_max, mills, "mill", "--filling-max")
        r.power_max_kw = power.pop(mills[0], r.power_max_kw)
        r.filling_max = filling.pop(mills[0], r.filling_max)
        r.mill_power_max = np.array([r.power_max_kw] + [power.get(row.name, row.installed_kw)
                                                         for row in self.mills[1:]])
        caps = [r.filling_max]
        for row in self.mills[1:]:
            if not row.has_filling:
                if row.name in filling:
                    raise InputError(f"--filling-max {row.name}: the filling of the "
                                     f"{row.kind} mill {row.name!r} is its ball filling, a "
                                     f"constant of the unit, not a limit to set")
                continue
            unit = m.mill_units[row.unit_index]
            cap = unit_filling_cap(unit, r.unit_speed_lo[row.unit_index],
                                   r.unit_speed_hi[row.unit_index])
            caps.append(min(filling.get(row.name, spec.filling_max), cap))
        r.mill_filling_max = np.array(caps)

    def _resolve_settings(self, spec, r: _Resolved) -> None:
        """Bounds of the unit settings (decision units): configured value unless freed."""
        values = [float(self.p[self.model.parameters.names.index(d.key)])
                  for d in self.decisions]
        r.theta_lo, r.theta_hi = np.array(values), np.array(values)
        for kind, field_name, what in (("crusher", "crusher_setting_bounds", "crusher"),
                                       ("screen", "screen_cut_bounds", "screen"),
                                       ("water", "water_bounds", "sump or mixer")):
            of_kind = [d for d in self.decisions if d.kind == kind]
            option = DECISION_OPTIONS[kind]
            given = named_unit(getattr(spec, field_name), [d.unit for d in of_kind], what,
                               option)
            for d in of_kind:
                if d.unit in given:
                    lo, hi = given[d.unit]
                    check_cut_range(self.model, d, lo, hi, self.p)
                    j = self.decisions.index(d)
                    r.theta_lo[j], r.theta_hi[j] = lo, hi

    def _component(self, name: str, where: str) -> int:
        try:
            return self.model.components.index(name)
        except ValueError:
            raise InputError(f"{where}: unknown component {name!r}; the model has "
                             f"{self.model.components}") from None
