"""Infeasible specifications: the least-violation problem (non-negative slacks on the
specification rows, their sum minimised) and the specifications it cannot meet, named
with the best value reached (:class:`~ocp.optimisation_spec.InfeasibleSpec`).

A mixin of :class:`ocp.optimise.ThroughputOptimiser` (split from :mod:`ocp.optimise`, whose
docstring states the problem); units t/h, kW, mm, fraction of critical.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from gtmms_casadi.acceptance import constraint_violation, is_accepted
from gtmms_casadi.errors import SolverError
from gtmms_casadi.quiet import IpoptProgress, quiet_casadi
from gtmms_casadi.steady_state import MAX_FILLING

from .optimisation_spec import PRODUCT_ROWS, InfeasibleSpec

#: Slack (scaled units) above which the relaxed problem shows a specification unmet.
SLACK_TOL = 1e-5


class InfeasibilityDiagnosis:
    """The optimiser's infeasibility diagnosis (module docstring)."""

    @property
    def _relaxed(self):
        """Least total violation of the specification rows (slacks s >= 0)."""
        if self._relaxed_solver is None:
            decisions, params, g_balance, g_fixed, g_spec = self._relaxed_parts
            s = ca.SX.sym("slack", self._n_spec)
            # product rows are ">=" rows, the mills' power and filling rows "<="
            sign = ca.DM([1.0] * PRODUCT_ROWS + [-1.0] * (self._n_spec - PRODUCT_ROWS))
            g_relaxed = ca.vertcat(g_balance, g_fixed, g_spec + sign * s)
            nlp = {"x": ca.vertcat(decisions, s), "p": params, "f": ca.sum1(s), "g": g_relaxed}
            self._relaxed_progress = IpoptProgress(
                "throughput_relaxed_progress", decisions.numel() + self._n_spec,
                g_relaxed.numel(), params.numel())
            self._relaxed_solver = ca.nlpsol(
                "throughput_relaxed", "ipopt", nlp,
                {**self._options, "iteration_callback": self._relaxed_progress})
        return self._relaxed_solver

    def _diagnose(self, spec, r, x0, params, lbx, ubx, status, progress=False):
        """Least-violation problem; raise InfeasibleSpec naming the unmet specifications.

        Returns (so that the caller reports a plain solver failure) when the relaxed problem
        meets every specification: then the original problem is feasible and IPOPT failed
        for another reason.
        """
        ns = self._n_spec
        lbg, ubg = self._row_bounds(r)
        relaxed = self._relaxed
        if progress:
            self._relaxed_progress.start("optimise: infeasibility diagnosis", lbg, ubg,
                                         unit="(sum of slacks)")
        try:
            with quiet_casadi("throughput optimisation (relaxed)"):
                sol = relaxed(x0=np.concatenate([x0, np.zeros(ns)]), p=params,
                              lbx=np.concatenate([lbx, np.zeros(ns)]),
                              ubx=np.concatenate([ubx, np.full(ns, np.inf)]), lbg=lbg, ubg=ubg)
        finally:
            stats = relaxed.stats()
            self._relaxed_progress.stop(stats.get("return_status") if progress else None)
        violation = constraint_violation(np.array(sol["g"].full()).ravel(), lbg, ubg)
        if not is_accepted(stats.get("return_status", ""), violation):
            # the diagnosis itself failed: that is no proof of infeasibility
            raise SolverError(
                "the optimisation did not converge and the infeasibility diagnosis (the "
                f"relaxed problem) failed too: IPOPT {status}; relaxed problem "
                f"{stats.get('return_status')}; no steady state may exist inside the model's "
                f"domain (filling <= {MAX_FILLING}) within the decision bounds", status)
        xs = np.array(sol["x"].full()).ravel()
        slack = xs[-ns:]
        if np.all(slack <= SLACK_TOL):
            return
        dec = xs[:-ns]
        values = self._values(dec, params)
        g_spec = np.array(values[0].full()).ravel()
        p80 = np.array(values[5].full()).ravel()
        names, best = self._unmet(spec, r, slack, g_spec, p80)
        F = dec[self._n_balance] * self.feed_ref
        where = ", ".join(f"{k}: {v}" for k, v in best.items())
        hints = "".join(f"; {h}" for h in self._fixed_speed_hints(r, slack))
        raise InfeasibleSpec(
            f"infeasible specification: cannot meet {' and '.join(names)} within the bounds "
            f"(least violation reached: {where}, at feed {F:.4g} t/h){hints}", status, names,
            best)

    def _fixed_speed_hints(self, r, slack) -> list[str]:
        """For each mill whose power limit is unmet while its speed is fixed: the option that
        frees it (a mill's draw falls with its speed; a perfect-mixing ball mill's draw is
        that of its ball charge and hardly moves with the feed, so only its speed lowers
        it)."""
        out = []
        for j, row in enumerate(self.mills):
            if slack[PRODUCT_ROWS + j] <= SLACK_TOL:
                continue
            if j == 0:
                lo, hi, option = r.speed_lo, r.speed_hi, "--speed-bounds LO:HI"
            else:
                k = row.unit_index
                lo, hi = r.unit_speed_lo[k], r.unit_speed_hi[k]
                option = f"--speed-bounds {row.name}=LO:HI"
            if lo == hi:
                out.append(f"the speed of {row.name} is fixed at {100 * lo:.1f} % of critical "
                           f"({option} lets the optimiser lower its draw)")
        return out

    def _unmet(self, spec, r, slack, g_spec, p80):
        """The specifications whose slack stays positive, with the best value reached."""
        names, best = [], {}
        for i, t in enumerate(spec.product):
            if slack[i] > SLACK_TOL:
                names.append(t.label)
                row = self.C if t.component is None else self._component(t.component, "")
                best[t.label] = (f"{100 * g_spec[i]:.3g} % passing {t.size_mm:g} mm, "
                                 f"P80 {p80[row]:.3g} mm")
        several = len(self.mills) > 1
        for j, row in enumerate(self.mills):
            i = PRODUCT_ROWS + j
            if slack[i] > SLACK_TOL:
                label = (f"net power of {row.name} " if several else "net power ") + \
                    f"<= {r.mill_power_max[j]:g} kW"
                names.append(label)
                best[label] = f"{g_spec[i] * row.installed_kw:.4g} kW"
        filled = [row for row in self.mills if row.has_filling]
        for j, row in enumerate(filled):
            i = PRODUCT_ROWS + len(self.mills) + j
            if slack[i] > SLACK_TOL:
                label = (f"filling of {row.name} " if several else "filling ") + \
                    f"<= {r.mill_filling_max[j]:g}"
                names.append(label)
                best[label] = f"filling {g_spec[i]:.4g}"
        return names, best
