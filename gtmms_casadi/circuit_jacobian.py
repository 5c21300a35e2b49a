"""The Jacobian of a circuit's DAE in (x, z), assembled from its units' own blocks.

A mixin of :class:`gtmms_casadi.circuit_system.CircuitSystem` (reading its layout, mills,
parameter symbols and the DAE's symbols ``_sym``).  Each GTMMS mill's balance reads the
circuit's x and z through its own blocks only (its inlet stream is the last rows of its
lifted block), so its rows of d xdot / dx and d xdot / dz are its own model's Jacobian
(:attr:`gtmms_casadi.gtmms_mill_model.GtmmsMillModel.dae_jacobian`: the rate terms'
assembled d xdot / dx and the chain rule through the rate scalars for d xdot / dz), placed in
its own columns; the sumps' and perfect-mixing mills' rows and the algebraic rows by AD.

Units: those of the DAE (xdot t/h, x t, z t, t/h and m3).
"""

from __future__ import annotations

import casadi as ca

from .mill_units import GtmmsMillUnit


class CircuitJacobian:
    """The circuit's dae_jacobian (module docstring)."""

    @property
    def dae_jacobian(self) -> ca.Function:
        """Jacobian of the DAE in (x, z): (x, z, u, p) -> (xdot_x, xdot_z, alg_x, alg_z),
        built on first use.  d xdot / dx is block diagonal (every unit's balance sees the
        others through its lifted inlet only): each mill's own assembled block, the sumps'
        by AD.  Each GTMMS mill's rows of d xdot / dz are its own model's (the chain rule
        through its rate scalars) in the columns of its own lifted block, from the same call
        as its d xdot / dx block (:meth:`GtmmsMillUnit.state_jacobians`); the sumps' and
        perfect-mixing mills' rows, alg_x and alg_z by AD."""
        if self._dae_jacobian is None:
            sym = self._sym
            xdot_x, xdot_z = self._xdot_blocks()
            self._dae_jacobian = ca.Function(
                "dae_jacobian", [sym["x"], sym["z"], sym["u"], sym["p"]],
                [xdot_x, xdot_z, ca.jacobian(sym["alg"], sym["x"]),
                 ca.jacobian(sym["alg"], sym["z"])],
                ["x", "z", "u", "p"], ["xdot_x", "xdot_z", "alg_x", "alg_z"])
        return self._dae_jacobian

    def _unit_blocks(self):
        """(unit, state slice, lifted slice, speed symbol, parameter symbols) of every mill
        in the order of x: the first, then the others."""
        L, u = self.layout, self._sym["u"]
        first = self.first
        yield (first, slice(0, first.n_x), slice(0, first.n_z), u[L.inputs.slice("speed")],
               self._first_p)
        for j, m in enumerate(self.mill_units):
            key = f"unit:{m.name}"
            yield (m, L.state.slice(key), L.lifted.slice(key),
                   u[L.inputs.index("unit_speed", j)], self._unit_p[j])

    def _sump_rows(self):
        """The sumps' rows of x and xdot, after the first mill's (None without sumps)."""
        L = self.layout
        if "sump_solids" not in L.state:
            return None
        return slice(L.n_mill_states, L.state.blocks["sump_water"].slice.stop)

    def _xdot_blocks(self, chain: bool = True) -> tuple:
        """(d xdot / dx, d xdot / dz), row block by row block in the order of x.  d xdot/dx
        block diagonal: each mill's own block, the sumps' by AD.  d xdot/dz: with ``chain``
        a GTMMS mill's rows are its :meth:`GtmmsMillUnit.state_jacobians` block placed in
        its lifted block's columns (its xdot reads no other z), zeros elsewhere; the sumps'
        and perfect-mixing mills' rows (and, without ``chain``, all rows) by AD."""
        sym = self._sym
        x, z, xdot = sym["x"], sym["z"], sym["xdot"]
        nz = z.numel()
        diagonal, rows = [], []
        sump = self._sump_rows()
        for i, (m, xs, zs, speed, p) in enumerate(self._unit_blocks()):
            if isinstance(m, GtmmsMillUnit):
                block_x, own = m.state_jacobians(x[xs], z[zs], speed, p)
                block_z = ca.horzcat(ca.SX(m.n_x, zs.start), own, ca.SX(m.n_x, nz - zs.stop))
            else:
                block_x = m.xdot_x(x[xs], z[zs], speed, p)
                block_z = ca.jacobian(xdot[xs], z)
            diagonal.append(block_x)
            rows.append(block_z if chain else ca.jacobian(xdot[xs], z))
            if i == 0 and sump is not None:
                diagonal.append(ca.jacobian(xdot[sump], x[sump]))
                rows.append(ca.jacobian(xdot[sump], z))
        return ca.diagcat(*diagonal), ca.vertcat(*rows)

    def _ad_dae_jacobian(self) -> ca.Function:
        """The DAE's Jacobian with d xdot / dz by AD over the whole circuit, d xdot / dx from
        the same blocks (the form before the chain rule; the reference of
        tests/test_circuit_jacobian.py)."""
        sym = self._sym
        x, z = sym["x"], sym["z"]
        xdot_x, xdot_z = self._xdot_blocks(chain=False)
        return ca.Function(
            "dae_jacobian_ad", [x, z, sym["u"], sym["p"]],
            [xdot_x, xdot_z, ca.jacobian(sym["alg"], x), ca.jacobian(sym["alg"], z)],
            ["x", "z", "u", "p"], ["xdot_x", "xdot_z", "alg_x", "alg_z"])
