"""The GTMMS III mill's population balance, segment by segment (docs/model.md):

    dm[c,k,i]/dt = in[c,k,i] - t[c,k,i] m - s[c,k,i] m + sum_j b_c[i,j] s m,

with the energy split between components in each segment, the breakage rates s and matrices
b of each component (energy-based, Austin's or constant), the rates of passage t (internal
classification, grate discharge) and the water's.  A mixin of
:class:`gtmms_casadi.gtmms_mill_model.GtmmsMillModel`; the lifted aggregates it reads are
:mod:`gtmms_casadi.mill_equations`'.
"""

from __future__ import annotations

from types import SimpleNamespace

import casadi as ca
import numpy as np

from . import transport as transport_model
from .breakage_rate import austin_selection, energy_based_specific_rate, segment_balance
from .energy_split import split as energy_split
from .mill_equations import VOLUME_GUARD_M3


class MillBalance:
    """The population balance of the mill's segments (module docstring)."""

    def _balance(self, par, x, z, u, e_dem, weights, agg) -> SimpleNamespace:
        """The population balance xdot(x, z, u, p), segment by segment, with the rate terms
        (s, t, b per component and segment, tw per segment) kept for outputs and Jacobians."""
        cfg, L = self.config, self.layout
        C, K = L.C, L.K
        geom = cfg.mill
        stiffness = [cfg.components[c].stiffness_gpa or 1.0 for c in self.components]
        if self.has_balls:
            stiffness.append(geom.ball_stiffness_gpa)
        bal = SimpleNamespace(s=[], t=[], b=[], tw=[], phi=[], split=[], adjust=[],
                              xdot_hold=[[None] * K for _ in range(C)], xdot_water=[None] * K)
        # internal classification of each component (the same between every pair of segments)
        internal = [transport_model.internal_classification(
            self.sizes.representative, *par.classification[c],
            fine_mm=cfg.classification[c].fine_mm, width_ln=cfg.transport["width_ln"],
            checked=False)
            for c in self.components]
        # transport.rate_per_h and reference_holdup_t describe the mill body as a whole: its
        # K - 1 internal segments are tanks in series, each with 1/(K - 1) of the reference
        # hold-up and (K - 1) times the rate, so the mean residence time does not depend on K
        # and K sets only the axial mixing (docs/model.md, "Segments")
        k_segment = (K - 1) * par.k_t
        for k in range(K):
            S, A, segment_power = self._segment_energy_split(agg, k, np.array(stiffness))
            adjust, power = self._rate_scalars(k, S, A, segment_power)
            hold_factor = transport_model.hold_up_factor(
                agg.zs_mass[k], cfg.transport["reference_holdup_t"] / (K - 1),
                par.alpha, checked=False) if k < K - 1 else None
            for ci, c in enumerate(self.components):
                s, b = self._breakage_terms(par, agg, ci, k, adjust[ci], power[ci], e_dem,
                                            weights)
                t = self._passage_rate(agg, k, internal[ci] * (k_segment * hold_factor)
                                       if k < K - 1 else None)
                if k == 0 and self.feed_lifted:
                    # fresh feed plus recycles: the lifted inlet stream of the mill unit
                    start = L.lifted.index("mill_feed", ci, 0)
                    inflow = z[start:start + L.n]
                elif k == 0:
                    feed_rate = u[L.inputs.slice("feed_rate")]
                    blend = u[L.inputs.slice("blend")]
                    inflow = feed_rate * blend[ci] * ca.DM(self.feed_retained[ci])
                else:
                    # what the previous segment passes on (bal.t is ordered k, then c)
                    inflow = bal.t[(k - 1) * C + ci] * agg.hold[ci][k - 1]
                bal.xdot_hold[ci][k] = segment_balance(inflow, t, s, b, agg.hold[ci][k])
                bal.s.append(s)
                bal.t.append(t)
                bal.b.append(b)
            tw = self._water_rate(agg, k, k_segment * hold_factor if k < K - 1 else None)
            if k == 0:
                w_in = z[L.lifted.slice("mill_feed_water")] if self.feed_lifted else \
                    u[L.inputs.slice("water")]
            else:
                w_in = bal.tw[-1] * agg.water[k - 1]
            bal.xdot_water[k] = w_in - tw * agg.water[k]
            bal.tw.append(tw)
        bal.xdot = ca.vertcat(*[bal.xdot_hold[ci][k] for ci in range(C) for k in range(K)],
                              *bal.xdot_water)
        assert bal.xdot.numel() == L.state.size
        return bal

    def _segment_energy_split(self, agg, k, stiffness):
        """Energy split S and adjustment factors A of segment k, and its power (kW)."""
        C = self.layout.C
        vols = [agg.zs_vol[ci, k] for ci in range(C)]
        if self.has_balls:
            vols.append(ca.SX(agg.ball_solid_volume / self.layout.K))
        v_seg = sum(vols)
        phi0 = self._nominal_volume_fractions()
        phi = ca.vertcat(*[(vols[j] + VOLUME_GUARD_M3 * phi0[j]) / (v_seg + VOLUME_GUARD_M3)
                           for j in range(len(vols))])
        if C + int(self.has_balls) > 1:
            S, A = energy_split(self.config.energy["split"], phi, stiffness, checked=False)
        else:
            S, A = ca.SX(1.0), ca.SX(1.0)
        self._segment_records.append((phi, S, A))
        return S, A, agg.zs_pd * v_seg

    def _rate_scalars(self, k, S, A, segment_power):
        """Symbols for the adjustment factors A_c and powers S_c P_k (kW) of segment k's
        components, the only way the breakage terms s and b see the energy split, volumes and
        power density (lifted z).  The balance is built on them, so d xdot / dz is the chain
        rule (d xdot / d theta)(d theta / dz) (:attr:`MillFunctions.dae_jacobian`): the n x n
        breakage matrices are differentiated once (every A at once, one block each) instead
        of once per colour of z.  :meth:`GtmmsMillModel._build` substitutes them back."""
        C = self.layout.C
        adjust = ca.SX.sym(f"adjust_{k}", C)
        power = ca.SX.sym(f"power_{k}", C)
        self._theta.append((adjust, ca.vertcat(*[A[ci] for ci in range(C)])))
        self._theta.append((power, ca.vertcat(*[S[ci] * segment_power for ci in range(C)])))
        return adjust, power

    def _substitute_rate_scalars(self, bal) -> SimpleNamespace:
        """Put the rate scalars' expressions (:meth:`_rate_scalars`) into the
        balance ``bal`` (in place, in one substitution so shared sub-expressions stay shared)
        and return the balance on the symbols (sym, expr, xdot, s, b) for the Jacobian."""
        sym = ca.vertcat(*[s for s, _ in self._theta])
        expr = ca.vertcat(*[e for _, e in self._theta])
        form = SimpleNamespace(sym=sym, expr=expr, xdot=bal.xdot, s=list(bal.s), b=list(bal.b))
        nb = len(bal.s)
        out = ca.substitute([bal.xdot, *bal.s, *bal.b], [sym], [expr])
        bal.xdot, bal.s, bal.b = out[0], out[1:1 + nb], out[1 + nb:]
        return form

    def _breakage_terms(self, par, agg, ci, k, adjust, power, e_dem, weights):
        """Specific breakage rate s (1/h) and breakage matrix b of component ci in segment k,
        given its adjustment factor A_c (-) and power S_c P_k (kW)."""
        br, sizes = self.config.breakage, self.sizes
        energy = adjust * e_dem
        if br["rate"] == "energy":
            s = energy_based_specific_rate(
                power, agg.hold[ci][k], weights[ci], energy,
                efficiency=par.efficiency, breaks=sizes.breaking,
                absorption_denominator=agg.zs_abs[ci, k], checked=False)
        elif br["rate"] == "austin":
            s = austin_selection(sizes.representative, br["a_per_h"], br["alpha"], br["mu_mm"],
                                 br["big_lambda"], checked=False)
        else:
            s = ca.SX(ca.DM(br["rates_per_h"]))
        b = self._breakage_matrix(ci, energy)
        if isinstance(b, np.ndarray):
            b = ca.SX(ca.DM(b))
        return s, b

    def _breakage_matrix(self, ci, energy):
        """The breakage matrix of component ci at the specific energies ``energy`` (kWh/t per
        parent class): built once per component as a CasADi Function of the energies (and
        of the appearance's own parameter symbols) and called per segment, where building
        the n x n expression again in Python for each segment cost ~0.16 s (12 times on
        the SABC circuit's SAG mill); the call gives the same expression."""
        appearance = self.appearance[self.components[ci]]
        if not isinstance(energy, (ca.SX, ca.MX)):
            return appearance.matrix(self.sizes, energy, rule=self.config.matrix_rule)
        cache = self.__dict__.setdefault("_breakage_matrix_fns", {})
        if ci not in cache:
            e_sym = ca.SX.sym(f"energy_{ci}", energy.numel())
            b = appearance.matrix(self.sizes, e_sym, rule=self.config.matrix_rule)
            b = b if isinstance(b, ca.SX) else ca.SX(ca.DM(b))
            free = [v for v in ca.symvar(b) if not ca.depends_on(v, e_sym)]
            fn = ca.Function(f"breakage_matrix_{ci}", [e_sym, *free], [b])
            cache[ci] = (fn, free)
        fn, free = cache[ci]
        return fn(energy, *free)

    def _passage_rate(self, agg, k, internal_rate):
        """Rate (1/h) at which each class leaves segment k (to the next one, or discharged)."""
        dc, n = self.config.discharge, self.layout.n
        if internal_rate is not None:
            return internal_rate
        if dc["kind"] == "grate":
            return agg.grate_c * agg.zs_dmax
        if dc["kind"] == "constant":
            return ca.SX(ca.DM(dc["rates_per_h"]))
        return ca.SX.zeros(n)

    def _water_rate(self, agg, k, internal_rate):
        """Rate (1/h) at which water leaves segment k."""
        dc = self.config.discharge
        if internal_rate is not None:
            return internal_rate
        if dc["kind"] == "grate":
            return agg.zs_dmax
        if dc["kind"] == "constant":
            return ca.SX(dc["water_rate_per_h"])
        return ca.SX(0.0)
