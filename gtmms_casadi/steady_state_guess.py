"""The steady state's cold-start guess (:mod:`gtmms_casadi.steady_state`, module docstring):
damped sweeps of each segment's linear steady state at the current rates, the sumps and the
circuit's other mills guessed at their inlets, the filling kept inside the power model's
domain.  A mixin of :class:`~gtmms_casadi.steady_state.SteadyStateSolver`.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import lapack

from .errors import SolverError
from .steady_newton import BufferedFunction
from .steady_state_limits import (CIRCUIT_GUESS_SWEEPS, DOMAIN_MARGIN, GUESS_DOMAIN_FRACTION,
                                  MAX_FILLING)


class SteadyStateGuess:
    """The cold-start guess of the steady-state solver (module docstring)."""

    def initial_guess(self, u, p, sweeps: int = 10, damping: float | None = None,
                      max_filling: float = 0.45) -> np.ndarray:
        """Physically reasoned state: damped sweeps of the per-segment linear steady state.

        Starts from a mill whose segments each hold the feed's distribution at a residence
        of 0.05 h, then repeats: rates at the current state, exact linear steady state at
        those rates (segment by segment, lower-triangular in size), geometric damping.  The
        filling stays below ``max_filling`` and below GUESS_DOMAIN_FRACTION of the power
        model's filling limit at the speed of ``u``.  Raises :class:`SolverError` naming the
        cause if a rate comes out NaN or infinite.

        ``damping`` (default :func:`guess_damping` of the transport exponent alpha in ``p``):
        the weight of the update in the geometric mean.  The rate of passage grows as
        (M/M_ref)**alpha (docs/model.md, "Transport"), so one sweep maps ln M to
        ln(in / k) - alpha ln M: undamped it oscillates with gain -alpha, and the damped map
        has the gain (1 - d) - d alpha, zero at d = 1/(1 + alpha).
        """
        m = self.model
        if damping is None:
            damping = guess_damping(self._transport_exponent(p))
        L = m.layout
        C, K = L.C, L.K
        F = float(L.inputs.get(u, "feed_rate"))
        blend = L.inputs.get(u, "blend")
        water_in = float(L.inputs.get(u, "water"))
        max_filling = min(max_filling, GUESS_DOMAIN_FRACTION * self.filling_cap(u))
        feed = F * blend[:, None] * m.feed_retained          # (C, n) t/h
        x = L.state.zeros()
        for c in range(C):
            for k in range(K):
                x[L.holdup_slice(c, k)] = feed[c] * 0.05 + 1e-6
        x[L.state.slice("water")] = max(water_in, 1.0) * 0.05
        x = self._cap_filling(x, max_filling)
        if m.is_circuit:
            # the recycles are iterated with the sweeps (sequential substitution, only for
            # the guess); a circuit with a large circulating load needs more of them
            sweeps = max(sweeps, CIRCUIT_GUESS_SWEEPS)
            x = self._sump_guess(x, u, p)
            x = self._mill_units_guess(x, u, p, x)
        for _ in range(sweeps):
            r = self._rate_terms(x, u, p)
            if not all(np.all(np.isfinite(v)) for v in r.values()):
                raise SolverError(self._nonfinite_message(x, u, p, "the initial guess"),
                                  "invalid_number_in_guess")
            if m.is_circuit:
                feed, water_in = m.mill_inlet_numeric(x, u, p)
            new = np.zeros_like(x)
            _segment_sweep(L, r, feed, water_in, new)
            if m.is_circuit:
                new = self._sump_guess(new, u, p, x)
                new = self._mill_units_guess(new, u, p, x)
            # geometric damping: the discharge rate grows with the hold-up it drains, and a
            # geometric mean of guess and update lands on such inverse relations at once
            x = np.exp((1 - damping) * np.log(x + 1e-12) + damping * np.log(new + 1e-12)) - 1e-12
            x = np.maximum(x, 0.0)
            if not np.all(np.isfinite(x)):
                raise SolverError(self._nonfinite_message(x, u, p, "the initial guess"),
                                  "invalid_number_in_guess")
            x = self._cap_filling(x, max_filling)
        return x

    def _mill_units_guess(self, new, u, p, at):
        """The other mills' states (:mod:`gtmms_casadi.mill_units`) at their inlets at the
        state ``at``: a perfect-mixing mill's exact steady state at that inlet, a GTMMS
        mill's segment sweep (as this mill's) at its own rates."""
        m = self.model
        if not m.mill_units:
            return new
        L = m.layout
        z = np.array(m.aggregates(at, u, p).full()).ravel()
        for j, unit in enumerate(m.mill_units):
            key = f"unit:{unit.name}"
            block = z[L.lifted.slice(key)]
            inlet = block[unit.n_z - unit.n_inlet:]
            solids = inlet[:-1].reshape(L.C, -1)   # a grid-mapped mill: its own classes
            p_u = m.unit_parameter_vector(j, p)
            speed = float(L.inputs.get(u, "unit_speed")[j])
            if hasattr(unit, "steady_guess"):
                new[L.state.slice(key)] = unit.steady_guess(solids, float(inlet[-1]), p_u)
                continue
            inner = unit.model
            x_u, u_u, _ = unit.numeric(at[L.state.slice(key)], p_u, speed)
            if not np.any(x_u > 0):
                # a first sweep: the unit's feed at 0.05 h in every segment
                for c in range(L.C):
                    for k in range(inner.layout.K):
                        x_u[inner.layout.holdup_slice(c, k)] = solids[c] * 0.05 + 1e-6
                x_u[inner.layout.state.slice("water")] = max(float(inlet[-1]), 1.0) * 0.05
            r = inner.rate_terms_numeric(x_u, u_u, p_u)
            out = np.zeros_like(x_u)
            _segment_sweep(inner.layout, r, solids, float(inlet[-1]), out)
            # inside its power model's domain, as this mill's guess (_cap_filling)
            cap = min(0.45, GUESS_DOMAIN_FRACTION * min(
                MAX_FILLING, DOMAIN_MARGIN * inner.filling_limit(speed)))
            fill = inner.filling_of(out)
            if fill > cap:
                out[inner.layout.state.slice("holdup")] *= cap / fill
            new[L.state.slice(key)] = out
        return new

    def _rate_terms(self, x, u, p) -> dict:
        """:meth:`MillModel.rate_terms_numeric` through a buffered evaluation
        (:class:`~gtmms_casadi.steady_newton.BufferedFunction`: the same numbers without
        the DM-to-numpy conversion, which cost more than the evaluation)."""
        fn = getattr(self, "_rate_terms_fn", None)
        if fn is None:
            fn = self._rate_terms_fn = BufferedFunction(self.model.rate_terms)
        C, K, n = self.model.layout.C, self.model.layout.K, self.model.layout.n
        out = fn(x, u, p)
        s, t, b, tw = (fn.dense(v, i) for i, v in enumerate(out))
        return {"s": s.T.reshape(K, C, n).transpose(1, 0, 2),
                "t": t.T.reshape(K, C, n).transpose(1, 0, 2),
                "b": b.reshape(n, K, C, n).transpose(2, 1, 0, 3), "tw": tw.ravel()}

    def _transport_exponent(self, p) -> float:
        """The hold-up exponent alpha of the rate of passage (``transport.exponent``) in p."""
        names = self.model.parameters.names
        if "transport.exponent" not in names:
            return 1.0
        return float(np.asarray(p, dtype=float)[names.index("transport.exponent")])

    def _sump_guess(self, new, u, p, at=None):
        """Sump contents at steady state with their inflows at the state ``at`` (default
        ``new``): content = inflow x residence time."""
        m = self.model
        fs, L = m.flowsheet, m.layout
        if not fs.sumps:
            return new
        new = new.copy()
        z = np.array(m.aggregates(new if at is None else at, u, p).full()).ravel()
        feed = L.lifted.get(z, "sump_feed")
        water = L.lifted.get(z, "sump_feed_water")
        hold = L.state.get(new, "sump_solids").copy()
        held_water = L.state.get(new, "sump_water").copy()
        for j, name in enumerate(fs.sumps):
            par = fs.unit_parameters(name)
            hold[j] = feed[j] * par["residence_h"]
            held_water[j] = (water[j] + par["water_addition_tph"]) * par["residence_h"]
        new[L.state.slice("sump_solids")] = hold.ravel()
        new[L.state.slice("sump_water")] = held_water
        return new

    def _cap_filling(self, x, max_filling):
        """Scale hold-ups down into the power model's domain (the charge shape holds to
        J ~ 0.6); only used for the initial guess."""
        fill = self.model.filling_of(x)
        if fill > max_filling:
            x = x.copy()
            x[self.model.layout.state.slice("holdup")] *= max_filling / fill
        return x


def guess_damping(alpha: float) -> float:
    """Weight of the update in the initial guess's geometric damping (1): 0.5 up to a
    transport exponent alpha = 1 (the sweeps' gain (1 - d) - d alpha is then in (-0, 0.5]
    and vanishes at alpha = 1, Morrell and Stephenson's J^2 law), 1 / (1 + alpha) above it
    (gain 0), where 0.5 would give the gain (1 - alpha) / 2 <= -0.5: an oscillation that
    grows for alpha > 3 and ends at the guess's filling cap (issue 25, item 3)."""
    return 0.5 if not alpha > 1.0 else 1.0 / (1.0 + alpha)


def _segment_sweep(L, r, feed, water_in, new) -> None:
    """One sweep of the cold-start guess into ``new`` (the mill's hold-up and water blocks):
    each segment's linear steady state at the rates ``r`` (module docstring), from the feed
    ``feed`` (C, n) t/h and ``water_in`` (t/h), segment by segment, every component at once
    (the hold-up block of the state is ordered [c, k, i])."""
    s, t, b = r["s"], r["t"], r["b"]                 # (C, K, n), (C, K, n), (C, K, n, n)
    a = -b * s[:, :, None, :]
    diag = np.arange(L.n)
    a[:, :, diag, diag] += t + s
    _positive_diagonals(a, diag)
    hold = np.zeros((L.C, L.K, L.n))
    inflow = np.asarray(feed, dtype=float)
    for k in range(L.K):
        for c in range(L.C):
            # LAPACK's triangular solve directly: scipy's solve_triangular wrapper costs
            # ~20 us a call, five times the solve, and the guess makes C K of them a sweep
            sol, info = lapack.dtrtrs(a[c, k], inflow[c], lower=1)
            if info != 0:
                raise SolverError("the cold-start guess met a singular segment balance (a "
                                  "size class with neither breakage nor transport)",
                                  "singular_guess")
            hold[c, k] = sol
        hold[:, k] = np.maximum(hold[:, k], 0.0)
        inflow = t[:, k] * hold[:, k]
    block = L.state.slice("holdup")
    new[block] = hold.ravel()
    w_flow = water_in
    for k in range(L.K):
        tw = max(r["tw"][k], 1e-6)
        wk = w_flow / tw
        new[L.state.index("water", k)] = wk
        w_flow = tw * wk


def _positive_diagonals(a: np.ndarray, diag: np.ndarray) -> None:
    """In place: a segment balance (C, K, n, n) with a diagonal entry <= 0 (a class that
    neither breaks nor leaves) gets its diagonal raised to at least 1e-9 1/h, so that the
    guess's triangular solve stays defined (the caller checks that a is finite)."""
    d = a[:, :, diag, diag]
    bad = np.any(d <= 0, axis=-1)
    for c, k in np.argwhere(bad):
        a[c, k, diag, diag] = np.maximum(d[c, k], 1e-9)
