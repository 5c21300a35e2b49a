"""Why a steady state failed, in the mill's terms (:mod:`gtmms_casadi.steady_state`, module
docstring: "Failures in the mill's terms"): the first non-finite equation, a balance beyond
the filling cap, the overload search in feed rate, the fallback simulation's evidence, the
mill of a circuit that overloads.  A mixin of
:class:`~gtmms_casadi.steady_state.SteadyStateSolver`.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp

from .acceptance import ACCEPTABLE_RESIDUAL_TOL, SUCCEEDED
from .errors import InputError, SolverError
from .steady_state_limits import (DOMAIN_MARGIN, MAX_FILLING, OVERLOAD_SEARCH_SOLVES,
                                  OVERLOAD_STATUSES, SIMULATION_START_H, STILL_RISING)


class SteadyStateDiagnosis:
    """The failure explanations of the steady-state solver (module docstring)."""

    def _mills_words(self, x, u, p, at: str = "at the last iterate") -> str:
        """A circuit with several mills: each mill's filling at a point against its cap,
        naming the one nearest its cap (the one that overloads); ``at`` says which point
        (the failed solve's last iterate, or the largest feed found with a steady state)."""
        m = self.model
        if not m.mill_units or not np.all(np.isfinite(x)):
            return ""
        try:
            fill = np.atleast_1d(m.evaluate_outputs(x, u, p)["mill_filling"])
        except Exception:   # noqa: BLE001 - a diagnosis must not hide the failure it explains
            return ""
        caps = [self.filling_cap(u)] + [None] * len(m.mill_units)
        for k, j in enumerate(self._capped_units):
            caps[j + 1] = self.unit_filling_caps(u)[k]
        parts, worst = [], None
        for name, J, cap in zip(m.mill_names, fill, caps):
            if cap is None:
                parts.append(f"{name} J = {J:.3f} (its ball charge)")
                continue
            parts.append(f"{name} J = {J:.3f} of {cap:.3f}")
            if worst is None or J / cap > worst[1]:
                worst = (name, J / cap)
        head = f"; the mill that overloads is {worst[0]!r}" if worst else ""
        return f"{head} (fillings {at}: {', '.join(parts)})"

    def explain_failure(self, w0, w, u, p, status: str, iterations: int, residual: float,
                        search: bool = True) -> str:
        """What a failed solve means for the mill, as one message (module docstring).

        In order: NaN or infinity at the start or at the last iterate (the first non-finite
        equation, by family, component, segment and size class, and the domain it left); a
        balance that closes (residual <= 1e-8) beyond the filling cap, or one that the same
        NLP finds from the last iterate when the cap is widened to the power model's own
        limit (``search``); an overloaded mill (``search``: the largest feed rate found with
        a steady state, and its filling); otherwise IPOPT's plain failure with the last
        iterate's residual and filling.  ``search`` costs at most
        :data:`OVERLOAD_SEARCH_SOLVES` extra solves.
        """
        m = self.model
        F = float(m.layout.inputs.get(u, "feed_rate"))
        head = f"no steady state at {F:.4g} t/h"
        tail = f"after {iterations} IPOPT iterations"
        cap = self.filling_cap(u)
        x_end = w[:self.nx]
        if not np.all(np.isfinite(w)) or not np.isfinite(residual) or iterations <= 0:
            for point, where in ((w0[:self.nx], "the start point"),
                                 (x_end, "the solver's last iterate")):
                cause = self._nonfinite_cause(point, u, p)
                if cause:
                    return f"{head}: at {where} {cause} ({tail})"
        filling = m.filling_of(x_end) if np.all(np.isfinite(x_end)) else float("nan")
        if residual <= ACCEPTABLE_RESIDUAL_TOL and filling > cap * (1 + 1e-6):
            return (f"{head} inside the model's domain: the balance closes (max scaled residual "
                    f"{residual:.3g}) only at charge filling J = {filling:.3f}, beyond "
                    f"{self._cap_words(u)} - the mill overloads; {self._remedy(u)} ({tail})")
        if residual <= ACCEPTABLE_RESIDUAL_TOL:
            try:
                m.check_domain(x_end, u, p)
            except InputError as exc:
                return (f"{head} inside the model's domain: the balance closes at filling "
                        f"J = {filling:.3f}, but {exc} ({tail})")
        speed = float(m.layout.inputs.get(u, "speed"))
        wide = DOMAIN_MARGIN * m.filling_limit(speed)
        if search and F > 0 and wide > cap * 1.01 and np.all(np.isfinite(w)):
            # the same NLP with the cap at the power model's own limit: is there a balance
            # just beyond the cap (a mill past its power peak)?
            ww, st, _, _ = self._ipopt(np.maximum(w, 0.0), u, p, wide, quick=True)
            if st == SUCCEEDED:
                ww = self._polish(ww, u, p)
                rw = float(np.max(np.abs(self._residual_scaled(ww, u, p))))
                jw = m.filling_of(ww[:self.nx])
                if rw <= ACCEPTABLE_RESIDUAL_TOL and jw > cap * (1 + 1e-6):
                    return (f"{head} inside the model's domain: the mill overloads - the balance "
                            f"closes only at charge filling J = {jw:.3f}, beyond "
                            f"{self._cap_words(u)}; {self._remedy(u)} ({tail})")
        if search and F > 0 and (filling >= 0.95 * cap or status in OVERLOAD_STATUSES):
            found = self._overload_limit(u, p)
            if found is not None and found[0] is None:
                self._no_rate_context = dict(head=head, lowest=found[1], filling=filling,
                                             u=u, tail=tail, residual=residual)
                return self._no_rate_message(self._no_rate_context)
            if found is not None:
                f_ok, j_ok, f_bad, state_ok = found
                # which mill overloads is read where the circuit still has a steady state:
                # a failed solve's last iterate may have every mill past its cap
                self._mills_at_limit = self._mills_words(
                    state_ok.x, state_ok.u, p,
                    at=f"at {f_ok:.3g} t/h, the largest feed rate found with a steady state")
                where = (f"against {self._cap_words(u)}" if j_ok >= 0.95 * cap else
                         f"where the steady state turns back, below {self._cap_words(u)} "
                         f"(past the power peak more load draws less power)")
                return (f"{head}: the mill overloads - at about {f_ok:.3g} t/h the filling "
                        f"reaches J = {j_ok:.3f} (the largest feed rate found with a steady "
                        f"state; none at {f_bad:.3g} t/h), {where}; {self._remedy(u)} ({tail}, "
                        f"last iterate at filling {filling:.3f}, max scaled residual "
                        f"{residual:.3g})")
        if filling >= 0.98 * cap:
            return (f"{head}: the mill overloads - the charge reached filling J = {filling:.3f}, "
                    f"at {self._cap_words(u)}, without a balance ({self._remedy(u)}); {tail}, "
                    f"max scaled residual {residual:.3g}")
        return (f"{head}: the steady state of {m.config.name} did not converge {tail} (max "
                f"scaled residual {residual:.3g}, charge filling of the last iterate "
                f"{filling:.3f})")

    def _no_rate_message(self, ctx: dict, evidence: dict | None = None) -> str:
        """The failure when no feed rate of the overload search solved (IPOPT failed from
        every cold start): an overload only if a simulation showed the load rising
        (``evidence`` from :meth:`_start_from_simulation`), otherwise said as not found."""
        u = ctx["u"]
        head = (f"{ctx['head']}, nor at any feed rate tried down to {ctx['lowest']:.3g} t/h "
                f"(IPOPT did not converge from the cold start; last iterate at filling "
                f"J = {ctx['filling']:.3f}, {ctx['tail']}, max scaled residual "
                f"{ctx['residual']:.3g})")
        if evidence is None:
            return (f"{head}: that alone does not show an overload - simulate the mill (gtmms "
                    f"simulate) to see whether its load settles; check the breakage energies, "
                    f"the grate and the transport parameters")
        if evidence.get("failed"):
            return f"{head}; and {evidence['failed']}"
        sim = (f"a simulation of {evidence['hours']:g} h from the configured start ends at "
               f"hold-up {evidence['holdup_t']:.4g} t, filling J = {evidence['filling']:.3f}, "
               f"changing by {evidence['rate_tph']:+.3g} t/h")
        if evidence["rate_tph"] > STILL_RISING * max(evidence["holdup_t"], 1.0):
            return (f"{head}: the mill overloads - {sim}: the charge builds up against "
                    f"{self._cap_words(u)}, ore that neither breaks nor leaves through the "
                    f"grate accumulates; {self._remedy(u)}")
        return (f"{head}; {sim}, but IPOPT does not converge from its end state either: no "
                f"steady state found (not shown to be an overload)")

    def _start_from_simulation(self, u, p, status: str):
        """The fallback after a cold start that failed at every feed rate of the overload
        search: simulate the mill from its configured start at the inputs ``u``
        (:data:`SIMULATION_START_H`, in stages) and solve from the end of each stage.
        Returns (the steady state, its ``method`` naming the simulation, None) or (None,
        evidence: the end of the simulation, or how it failed)."""
        from .simulation import Simulator

        m = self.model
        try:
            sim = Simulator(m)
        except (SolverError, InputError):
            return None, None
        x, t_done, res = m.initial_state(), 0.0, None
        for hours in SIMULATION_START_H:
            try:
                res = sim.run(hours=hours - t_done, points=9, inputs=u, x0=x, p=p)
            except SolverError as exc:
                after = f" (continued from its state at {t_done:g} h)" if t_done else ""
                return None, {"failed": f"{exc.message}{after}"}
            x, t_done = res.final_state, hours
            try:
                ss = self.solve(u, p, guess=x, diagnose=False)
            except SolverError:
                continue
            ss.method = (f"start from a {hours:g} h simulation (the cold start failed: "
                         f"{status})")
            return ss, None
        hold = res.holdup_t()
        rate = float((hold[-1] - hold[-2]) / (res.t_h[-1] - res.t_h[-2]))
        return None, {"hours": t_done, "holdup_t": float(hold[-1]),
                      "filling": float(res.filling[-1]), "rate_tph": rate}

    def _remedy(self, u) -> str:
        text = "lower the feed rate or the share of the competent ore"
        if self.filling_cap(u) < MAX_FILLING:
            m = self.model
            speed = float(m.layout.inputs.get(u, "speed"))
            way = "raise" if m.filling_limit(min(speed + 0.01, 0.999)) > m.filling_limit(speed) \
                else "lower"
            text += (f", or {way} the mill speed (at {100 * speed:.1f} % of critical the charge "
                     f"shape holds only to J = {m.filling_limit(speed):.3f})")
        return text

    def _nonfinite_message(self, x, u, p, where: str) -> str:
        m = self.model
        F = float(m.layout.inputs.get(u, "feed_rate"))
        cause = self._nonfinite_cause(x, u, p) or "the state holds NaN or infinity"
        return f"no steady state at {F:.4g} t/h: at {where} {cause}"

    def _nonfinite_cause(self, x, u, p) -> str | None:
        """The first NaN/infinite equation at state x (with its likely cause), or None."""
        m = self.model
        if not np.all(np.isfinite(x)):
            i = int(np.flatnonzero(~np.isfinite(x))[0])
            return f"the state is not finite: {m.describe_row(i)} = {x[i]}"
        z = np.array(m.aggregates(x, u, p).full()).ravel()
        w = np.concatenate([x, z])
        r = np.array(self._residual(w, u, p).full()).ravel()
        values = np.concatenate([z, r])
        bad = np.flatnonzero(~np.isfinite(values))
        if bad.size:
            j = int(bad[0])
            what = "the " + (m.describe_row(self.nx + j) if j < self.nz
                             else m.describe_row(j - self.nz))
            kind = "NaN" if np.isnan(values[j]) else "infinite"
        else:
            jac = sp.coo_matrix(self._residual_jacobian(w, u, p).sparse())
            bad = np.flatnonzero(~np.isfinite(jac.data))
            if bad.size == 0:
                return None
            row, col = int(jac.row[bad[0]]), int(jac.col[bad[0]])
            what = (f"the derivative of the {m.describe_row(row)} with respect to the "
                    f"{m.describe_row(col, variable=True)}")
            kind = "NaN" if np.isnan(jac.data[bad[0]]) else "infinite"
        speed = float(m.layout.inputs.get(u, "speed"))
        filling = m.filling_of(x)
        limit = m.filling_limit(speed)
        if filling > limit:
            why = (f"the charge filling J = {filling:.3f} is outside the power model's domain "
                   f"({m.filling_domain_description(speed)})")
        else:
            why = (f"charge filling J = {filling:.3f} and speed {100 * speed:.1f} % of critical "
                   f"are inside the power model's domain ({m.filling_domain_description(speed)});"
                   f" check the parameters")
        return f"{what} is {kind}: {why}"

    def _overload_limit(self, u, p, max_solves: int = OVERLOAD_SEARCH_SOLVES):
        """(feed with a steady state, its filling, feed without, the steady state there) by
        warm-started geometric bisection in feed rate at the water-to-solids ratio of ``u``,
        at most ``max_solves`` solves; (None, lowest feed tried) if no rate solves."""
        m = self.model
        L = m.layout
        solves = 0
        F = float(L.inputs.get(u, "feed_rate"))
        ratio = float(L.inputs.get(u, "water")) / F

        def at(rate, guess):
            v = np.array(u, dtype=float)
            v[L.inputs.slice("feed_rate")] = rate
            v[L.inputs.slice("water")] = ratio * rate
            return self.solve(v, p, guess=guess, diagnose=False, _quick=True)

        configured = float(m.config.feed["rate_tph"])
        starts = ([configured] if 0 < configured < 0.95 * F else []) + \
            [f * F for f in (0.5, 0.25, 0.1, 0.03)]
        lo = lo_state = lowest = None
        for rate in starts:
            lowest = rate if lowest is None else min(lowest, rate)
            solves += 1
            try:
                lo_state, lo = at(rate, None), rate
                break
            except (SolverError, InputError):
                continue
        if lo_state is None:
            return None if lowest is None else (None, lowest)
        hi = F
        while hi / lo > 1.01 and solves < max_solves:
            solves += 1
            mid = math.sqrt(lo * hi)
            try:
                lo_state, lo = at(mid, lo_state), mid
            except SolverError as exc:
                if exc.status == "outside_model_domain":
                    # a steady state exists there but leaves a model's domain (a circuit's
                    # cyclone roping, say): that, not an overload, is what stops the feed
                    raise SolverError(f"no steady state at {F:.4g} t/h, and at {mid:.4g} "
                                      f"t/h {exc}".replace(
                        " (solver status: outside_model_domain)", ""),
                        "outside_model_domain") from None
                hi = mid
            except InputError:
                hi = mid
        return lo, lo_state.filling, hi, lo_state

