"""The model's CasADi Functions built from its equations: ``outputs``, ``rate_terms``,
``domain_margins`` and the DAE's Jacobian assembled from the rate terms (``dae_jacobian``).

A mixin of :class:`gtmms_casadi.gtmms_mill_model.GtmmsMillModel` (reading its configuration, layout and
symbols).
"""

from __future__ import annotations

from types import SimpleNamespace

import casadi as ca


class MillFunctions:
    """The model's CasADi Functions built from its equations: ``outputs``, ``rate_terms``, (module docstring)."""

    def _output_functions(self, x, u, p, e_dem, agg, bal, sub) -> None:
        """The outputs, rate_terms and domain_margins Functions (in x: z substituted)."""
        L, C, K = self.layout, self.layout.C, self.layout.K
        hold, water = agg.hold, agg.water
        product = ca.horzcat(*[bal.t[(K - 1) * C + ci] * hold[ci][K - 1] for ci in range(C)]).T
        water_out = bal.tw[-1] * water[K - 1]
        if self.feed_lifted:
            # the unit's outlet in z (the flowsheet closes it with the unit's own aggregates)
            self.unit_discharge = ca.Function("unit_discharge", [x, agg.z_sym, u, p],
                                              [product, water_out], ["x", "z", "u", "p"],
                                              ["solids", "water"])
        holdup_ck = ca.vertcat(*[ca.horzcat(*[ca.sum1(hold[ci][k]) for k in range(K)])
                                 for ci in range(C)])
        passing_m, p80 = self.product_passing(product)
        seg_phi = [r[0] for r in self._segment_records]
        seg_split = [r[1] for r in self._segment_records]
        seg_adjust = [r[2] for r in self._segment_records]
        feed_rate = u[L.inputs.slice("feed_rate")]
        out_exprs = {
            "product_tph": product,
            "water_out_tph": water_out,
            "passing": passing_m,
            "p80_mm": p80,
            "holdup_t": holdup_ck,
            "water_t": ca.vertcat(*water),
            "filling": agg.filling,
            "charge_density_t_m3": agg.rho_charge,
            "power_kw": agg.net_power,
            "specific_energy_kwh_t": agg.net_power / (feed_rate + 1e-12),
            "volumetric_fraction": ca.horzcat(*seg_phi),     # (C[+1], K)
            "energy_split": ca.horzcat(*seg_split),
            "adjustment_factor": ca.horzcat(*seg_adjust),
            "discharge_rate_per_h": agg.d_max,
            "pool_volume_m3": agg.pool_volume,
        }
        self._domain_function(x, u, p, e_dem, seg_adjust, sub)
        self.output_names = list(out_exprs)
        self.output_kinds = output_kinds(self.output_names)
        self.outputs = ca.Function("outputs", [x, u, p], [sub(e) for e in out_exprs.values()],
                                   ["x", "u", "p"], self.output_names)
        self.rate_terms = ca.Function(
            "rate_terms", [x, u, p],
            [sub(ca.horzcat(*bal.s)), sub(ca.horzcat(*bal.t)),   # n x (K*C), column k*C + c
             sub(ca.horzcat(*bal.b)), sub(ca.vertcat(*bal.tw))],  # n x (K*C*n)
            ["x", "u", "p"], ["s", "t", "b", "tw"])

    def product_passing(self, product):
        """Cumulative passing (fraction, (C + 1) x n: each component, then the blend) and P80
        (mm, C + 1) of a product stream (C x n, t/h); a 1e-12 t/h of the feed's distribution
        keeps an empty stream's curve defined."""
        C = self.layout.C
        passing = [self.sizes.passing_from_retained(product[ci, :].T
                                                    + 1e-12 * self.feed_retained[ci])
                   for ci in range(C)]
        passing.append(self.sizes.passing_from_retained(
            ca.sum1(product).T + 1e-12 * self._nominal_feed()))
        passing_m = ca.horzcat(*passing).T  # (C+1, n)
        p80 = ca.vertcat(*[self.size_at_passing(passing_m[j, :].T, 0.8) for j in range(C + 1)])
        return passing_m, p80

    def _domain_function(self, x, u, p, e_dem, seg_adjust, sub) -> None:
        """Quantities that must stay > 0 for the appearance functions to be in their domain
        (the 4D function's m denominator and P80 exponent), checked at solvers' answers."""
        margins, self._margin_labels = [], []
        n = self.layout.n
        parents = self.sizes.representative[:-1]   # the sink never breaks
        for ci, c in enumerate(self.components):
            if not hasattr(self.appearance[c], "domain_margins"):
                continue
            for k in range(self.layout.K):
                den, u80 = self.appearance[c].domain_margins(parents,
                                                             seg_adjust[k][ci] * e_dem[:-1])
                for what, expr in (("denominator of m (1 + phi X^0.02 + psi E^0.1)", den),
                                   ("P80 exponent u", u80)):
                    margins.append(expr)
                    self._margin_labels += [(c, k, i, what) for i in range(n - 1)]
        self.domain_margins = ca.Function(
            "domain_margins", [x, u, p], [sub(ca.vertcat(*margins)) if margins else ca.SX(0, 1)],
            ["x", "u", "p"], ["margin"])

    @property
    def dae_jacobian(self) -> ca.Function:
        """Jacobian of the DAE in (x, z): (x, z, u, p) -> (xdot_x, xdot_z, alg_x, alg_z).

        Built on first use.  The balance is linear in the hold-ups once the lifted z are
        known (s, t and b depend on z, u, p only), so d xdot / dx is assembled from the rate
        terms, -diag(t + s) + b diag(s) on the diagonal blocks and diag(t) of the upstream
        segment below them, instead of by automatic differentiation: AD of the n x n breakage
        blocks needs n sweeps over the whole graph (23 s at 96 classes for LKAB), this needs
        none.  d xdot / dz is the chain rule through the rate scalars theta (adjustment factor
        and power of each component and segment, :meth:`MillBalance._rate_scalars`):
        d xdot/dz = (partial xdot/partial z) + (partial xdot/partial theta)(d theta/dz), where
        s and b see z through theta only, so their AD takes one sweep for all blocks at once
        instead of one per colour of z.
        """
        if self._dae_jacobian is None:
            sym, form = self._sym, self._theta_balance
            x, z, u, p = sym["x"], sym["z"], sym["u"], sym["p"]
            nz = z.numel()
            jac = ca.jacobian(form.xdot, ca.vertcat(z, form.sym))
            xdot_z = jac[:, :nz] + ca.mtimes(jac[:, nz:], ca.jacobian(form.expr, z))
            xdot_x = self._assembled_xdot_x(self._balance_terms.t, form.s, form.b)
            xdot_x, xdot_z = ca.substitute([xdot_x, xdot_z], [form.sym], [form.expr])
            self._dae_jacobian = ca.Function(
                "dae_jacobian", [x, z, u, p],
                [xdot_x, xdot_z, ca.jacobian(sym["alg"], x), ca.jacobian(sym["alg"], z)],
                ["x", "z", "u", "p"], ["xdot_x", "xdot_z", "alg_x", "alg_z"])
        return self._dae_jacobian

    @property
    def state_jacobian(self) -> ca.Function:
        """d xdot / dx alone, (x, z, u, p) -> xdot_x (built on first use): the block of this
        mill in a flowsheet's Jacobian (:class:`gtmms_casadi.flowsheet_model.FlowsheetModel`)."""
        if self._state_jacobian is None:
            sym = self._sym
            self._state_jacobian = ca.Function(
                "state_jacobian", [sym["x"], sym["z"], sym["u"], sym["p"]],
                [self._assembled_xdot_x()], ["x", "z", "u", "p"], ["xdot_x"])
        return self._state_jacobian

    def _assembled_xdot_x(self, t=None, s=None, b=None):
        """d xdot / dx from the rate terms (see :attr:`dae_jacobian`): the balance's, or the
        given lists t, s, b (per segment, then component)."""
        L, bal = self.layout, self._balance_terms
        bal = SimpleNamespace(t=bal.t if t is None else t, s=bal.s if s is None else s,
                              b=bal.b if b is None else b, tw=bal.tw)
        C, K = L.C, L.K
        nb = C * K
        blocks = [[None] * (nb + 1) for _ in range(nb + 1)]
        for ci in range(C):
            for k in range(K):
                j = k * C + ci                     # index in bal.s/t/b (k, then c)
                row = ci * K + k                   # index of the state block (c, then k)
                s, t, b = bal.s[j], bal.t[j], bal.b[j]
                blocks[row][row] = ca.mtimes(b, ca.diag(s)) - ca.diag(t + s)
                if k > 0:
                    blocks[row][row - 1] = ca.diag(bal.t[j - C])
        tw = bal.tw
        water = ca.diag(-ca.vertcat(*tw))
        for k in range(1, K):
            water[k, k - 1] = tw[k - 1]
        blocks[nb][nb] = water
        n = L.n
        sizes = [n] * nb + [K]
        for r in range(nb + 1):
            for c in range(nb + 1):
                if blocks[r][c] is None:
                    blocks[r][c] = ca.SX(sizes[r], sizes[c])
        return ca.blockcat(blocks)


#: Outputs that are matrices (rows x columns) and vectors (rows); the others are scalars.
MATRIX_OUTPUTS = ("product_tph", "passing", "holdup_t", "volumetric_fraction", "energy_split",
                  "adjustment_factor", "stream_solids_tph", "torn_computed")
VECTOR_OUTPUTS = ("p80_mm", "water_t", "stream_water_tph", "sump_volume_m3")


def output_kinds(names) -> dict:
    """Shape class of each output by name: "scalar", "vector" (rows; every ``mill_*``
    output, one row per mill) or "matrix" (rows x columns)."""
    return {name: ("matrix" if name in MATRIX_OUTPUTS
                   else "vector" if name in VECTOR_OUTPUTS or name.startswith("mill_")
                   else "scalar") for name in names}
