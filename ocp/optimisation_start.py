"""Where the throughput optimiser starts: a converged steady state inside the decision
bounds (a previous optimum or steady state projected into them, else the configured
operating point with the feed backed off while the mill overloads).

A mixin of :class:`ocp.optimise.ThroughputOptimiser` (split from :mod:`ocp.optimise`, whose
docstring states the problem); units t/h, kW, mm, fraction of critical.
"""

from __future__ import annotations

import numpy as np

from gtmms_casadi.errors import SolverError
from gtmms_casadi.steady_state import MAX_FILLING, SteadyState

from .circuit_decisions import with_decisions
from .optimisation_result import OptimisationResult
from .optimisation_spec import InfeasibleSpec


class StartPoint:
    """The optimiser's start (module docstring)."""

    def _start(self, spec_r, start) -> SteadyState:
        """A converged steady state inside the decision bounds to start from."""
        m = self.model
        if isinstance(start, OptimisationResult):
            start = start.steady_state
        if isinstance(start, SteadyState):
            L = m.layout
            F = float(np.clip(start.feed_rate_tph, spec_r.feed_lo, spec_r.feed_hi))
            blend = _project_blend(L.inputs.get(start.u, "blend"), spec_r.blend_lo,
                                   spec_r.blend_hi)
            speed = float(np.clip(L.inputs.get(start.u, "speed"), spec_r.speed_lo,
                                  spec_r.speed_hi))
            units = (np.clip(L.inputs.get(start.u, "unit_speed"), spec_r.unit_speed_lo,
                             spec_r.unit_speed_hi) if self.U else ())
            theta = np.clip(self._settings_of(start.p), spec_r.theta_lo, spec_r.theta_hi)
            u = self._inputs(F, blend, speed, units)
            p = self._parameters(theta)
            if np.allclose(u, start.u, rtol=1e-12, atol=1e-12) and \
                    np.allclose(p, start.p, rtol=1e-12, atol=1e-12):
                return start
            try:
                return self.steady.solve(u, p, guess=start, diagnose=False)
            except SolverError:
                pass   # fall back to a cold start below
        return self._cold_start(spec_r)

    def _cold_start(self, spec_r) -> SteadyState:
        """From the configured operating point projected into the bounds, backing off the feed
        when the mill overloads there."""
        m = self.model
        blend = _project_blend(m._nominal_blend(), spec_r.blend_lo, spec_r.blend_hi)
        speed = float(np.clip(m.config.mill.speed_fraction, spec_r.speed_lo, spec_r.speed_hi))
        units = np.clip([u.speed_fraction for u in m.mill_units], spec_r.unit_speed_lo,
                        spec_r.unit_speed_hi)
        p = self._parameters(np.clip(self._settings_of(self.p), spec_r.theta_lo,
                                     spec_r.theta_hi))
        F = float(np.clip(self.feed_ref, spec_r.feed_lo, spec_r.feed_hi))
        last = None
        for attempt in range(8):
            try:
                return self.steady.solve(self._inputs(F, blend, speed, units), p,
                                         diagnose=False)
            except SolverError as exc:   # e.g. overloaded at the configured feed: back off
                last = exc
                if F <= spec_r.feed_lo:
                    break
                F = spec_r.feed_lo if attempt >= 6 else max(0.6 * F, spec_r.feed_lo)
        if F <= spec_r.feed_lo and last.status == "Infeasible_Problem_Detected":
            raise InfeasibleSpec(
                f"infeasible specification: cannot meet the feed-rate lower bound "
                f"{spec_r.feed_lo:g} t/h: no steady state inside the model's domain (filling "
                f"<= {MAX_FILLING}) at that feed (the mill overloads)", last.status,
                [f"feed rate >= {spec_r.feed_lo:g} t/h"])
        try:   # the last attempt again, its failure explained in the mill's terms
            return self.steady.solve(self._inputs(F, blend, speed, units), p)
        except SolverError as exc:
            last = exc
        raise SolverError(f"no steady state to start the optimisation from: {last.message}",
                          getattr(last, "status", ""))

    def _inputs(self, feed, blend, speed, unit_speeds=()) -> np.ndarray:
        extra = {"unit_speed": np.asarray(unit_speeds, dtype=float)} if self.U else {}
        return self.model.layout.inputs.pack(feed_rate=feed, blend=blend,
                                             water=self.water_ratio * feed, speed=speed,
                                             **extra)

    def _settings_of(self, p) -> np.ndarray:
        """The unit settings decided (decision units) in a numeric parameter vector."""
        names = self.model.parameters.names
        return np.array([float(p[names.index(d.key)]) for d in self.decisions])

    def _parameters(self, theta) -> np.ndarray:
        """The model parameters with the unit settings at ``theta`` (decision units)."""
        return with_decisions(self.model, self.p, self.decisions, theta)


def _project_blend(b0, lo, hi) -> np.ndarray:
    """Euclidean projection of a blend onto {lo <= b <= hi, sum b = 1} (bisection on shift)."""
    b0, lo, hi = (np.asarray(v, dtype=float) for v in (b0, lo, hi))
    a, b = -1.0 - np.max(np.abs(b0)), 1.0 + np.max(np.abs(b0))
    for _ in range(200):
        mid = 0.5 * (a + b)
        if np.clip(b0 + mid, lo, hi).sum() > 1.0:
            b = mid
        else:
            a = mid
    out = np.clip(b0 + 0.5 * (a + b), lo, hi)
    return out
