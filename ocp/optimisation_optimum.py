"""The optimum as an answer: the steady state at IPOPT's point re-solved directly, every
constraint with its marginal value (:mod:`ocp.marginal_values`), the specification checked
at that steady state (never an optimum that does not meet it).

A mixin of :class:`ocp.optimise.ThroughputOptimiser` (split from :mod:`ocp.optimise`);
units t/h, kW, mm, fraction of critical.
"""

from __future__ import annotations

import time

import numpy as np

from gtmms_casadi.errors import SolverError
from gtmms_casadi.steady_state import SteadyState

from .marginal_values import constraint_reports
from .optimisation_result import OptimisationResult, mill_figures
from .optimisation_spec import ProductTarget


class OptimumAnswer:
    """The optimiser's result assembly (module docstring)."""

    def _result(self, spec, r, xo, params, scale, lam_g, lam_x, status, iterations, t0):
        m, L = self.model, self.model.layout
        g_spec, obj_values, u, x, _z, _, p_opt = (np.array(v.full()).ravel()
                                                 for v in self._values(xo, params))
        # the steady state at the optimum, re-solved directly (Newton-polished, full report)
        ss = self.steady.solve(u, p_opt, guess=np.asarray(x))
        if spec.objective == "throughput":
            J = obj_values[0]
        elif spec.objective == "specific_energy":
            J = obj_values[-1]
        else:
            J = obj_values[1 + self._component(spec.objective.split(":", 1)[1], "objective")]
        rows = constraint_reports(self, spec, r, xo, lam_g, lam_x, ss, g_spec)
        self._check_spec_met(spec, r, ss)
        res = OptimisationResult(
            spec=spec, status=status, iterations=iterations,
            wall_s=time.perf_counter() - t0, objective=spec.objective,
            objective_value=float(J), objective_unit=r.objective_unit,
            feed_rate_tph=float(L.inputs.get(u, "feed_rate")),
            blend={c: float(v) for c, v in zip(m.components, L.inputs.get(u, "blend"))},
            speed_fraction=float(L.inputs.get(u, "speed")),
            water_tph=float(L.inputs.get(u, "water")), constraints=rows, steady_state=ss,
            _w=xo, _scale=scale,
            blend_bounds={c: (float(a), float(b))
                          for c, a, b in zip(m.components, r.blend_lo, r.blend_hi)})
        res.mill_speeds = {row.name: float(L.inputs.get(u, "unit_speed")[row.unit_index]
                                           if row.unit_index is not None
                                           else L.inputs.get(u, "speed"))
                           for row in self.mills}
        res.settings = {d.name: {"unit": d.unit, "kind": d.kind, "parameter": d.key,
                                 "value": float(v), "unit_of_value": d.unit_label}
                        for d, v in zip(self.decisions, self._settings_of(p_opt))}
        return res

    def _passing_slope(self, ss: SteadyState, t: ProductTarget) -> float:
        """d(passing fraction at size)/d(size) (1/mm) of the product at the optimum."""
        passing = ss.passing_percent(t.component) / 100.0
        lo_mm, hi_mm = self.model.sizes.sieves[-1], self.model.sizes.sieves[0]
        h = 1e-6
        a = max(t.size_mm * (1 - h), lo_mm)
        b = min(t.size_mm * (1 + h), hi_mm)
        return float((self.model.passing_at(passing, b) - self.model.passing_at(passing, a))
                     / (b - a))

    def _check_spec_met(self, spec, r, ss: SteadyState, tol: float = 1e-6):
        """The re-solved steady state must meet the spec: never report an optimum that does not."""
        bad = []
        for t in spec.product:
            got = self.model.passing_at(ss.passing_percent(t.component) / 100.0, t.size_mm)
            if got < t.percent / 100.0 - tol:
                bad.append(f"{t.label}: {100 * got:.4g} % passing")
        powers, fillings = mill_figures(ss)
        for row, power, limit in zip(self.mills, powers, r.mill_power_max):
            if power > limit * (1 + tol):
                bad.append(f"power of {row.name} {power:.5g} kW > {limit:g}")
        filled = [row for row in self.mills if row.has_filling]
        for row, limit in zip(filled, r.mill_filling_max):
            got = fillings[self.mills.index(row)]
            if got > limit + tol:
                bad.append(f"filling of {row.name} {got:.5g} > {limit:g}")
        if bad:
            raise SolverError("the optimiser's point does not meet the specification at the "
                              "re-solved steady state: " + "; ".join(bad), "spec_not_met")
