"""The GTMMS III mill's lifted aggregates (docs/model.md), in CasADi: segment masses,
component volumes, power-absorption normalisers, the charge, its power density and the grate
discharge rate, with their closed forms; the mill's discharge and fresh feed streams.  The
population balance that reads them is :mod:`gtmms_casadi.mill_balance`.

:class:`MillEquations` holds the steps that :class:`gtmms_casadi.gtmms_mill_model.GtmmsMillModel` builds its
DAE from (the lifted aggregates and their closed form); a mixin of the model, reading its configuration, layout, sizes, power model
and appearance functions.  The circuit around the mill (its streams, the other units) is
:mod:`gtmms_casadi.flowsheet_model`'s.
"""

from __future__ import annotations

from types import SimpleNamespace

import casadi as ca
import numpy as np

from . import discharge as discharge_model
from .energy_distribution import (DEMEnergyTable, absorption_weights, fine_tail_factor,
                                  specific_energy)
from .power import (VOID_FILL_SMOOTHING, austin_rock_charge_density_t_m3, charge_density_t_m3,
                    void_fill_and_pool_m3)

#: Volume guard (m3) in ratios of volumes that are 0/0 at an empty mill.
VOLUME_GUARD_M3 = 1e-6
WATER_DENSITY = 1.0


class MillEquations:
    """The mill's equations, as steps of the model's build (module docstring)."""

    def _energy_curves(self, par):
        """Specific energy per event by class (kWh/t, DEM blend curve) and the power
        absorption weights per unit mass of each component (1/t)."""
        en, rep = self.config.energy, self.sizes.representative
        e_dem = specific_energy(rep, self._dem_table(), turning_mm=par.turning,
                                exponent=par.tail_q, width=en["fine_tail_width"],
                                scale=par.e_scale, checked=False)
        weights = []
        for ci in range(len(self.components)):
            w = absorption_weights(rep, self.density[ci], en["absorption"], checked=False)
            if en["fine_capture"]:
                # fine particles ride in the slurry and are seldom caught in collisions
                # (GTMMS III section 3.2): the same tail lowers their share of the power
                w = w * fine_tail_factor(rep, par.turning, par.tail_q, en["fine_tail_width"],
                                         checked=False)
            weights.append(w)
        return e_dem, weights

    def _lifted_aggregates(self, par, x, z, u, weights) -> SimpleNamespace:
        """The lifted aggregates: their definitions g_z(x, z, u, p) as the DAE states them
        and g(x, u, p) in closed form, with the charge, power and discharge on the way."""
        cfg, L = self.config, self.layout
        C, K = L.C, L.K
        geom, dc = cfg.mill, cfg.discharge
        a = SimpleNamespace(z_sym=z)
        a.hold = [[L.holdup(x, ci, k) for k in range(K)] for ci in range(C)]
        a.water = [L.water(x, k) for k in range(K)]
        seg_mass = [sum(ca.sum1(a.hold[ci][k]) for ci in range(C)) for k in range(K)]
        comp_vol = [ca.sum1(a.hold[ci][k]) / self.density[ci] for ci in range(C) for k in range(K)]
        absorb = [ca.sum1(weights[ci] * a.hold[ci][k]) for ci in range(C) for k in range(K)]
        a.ball_solid_volume = geom.ball_filling * (1.0 - geom.porosity) * self.mill_volume_m3
        # the nonlinear power aggregates are written in the lifted totals z (not in x), so
        # their second derivatives touch a few dozen variables instead of every hold-up
        zl = L.lifted
        a.zs_mass = z[zl.slice("segment_mass")]
        a.zs_vol = ca.reshape(z[zl.slice("component_volume")], K, C).T  # [c, k]
        a.zs_abs = ca.reshape(z[zl.slice("absorption_denominator")], K, C).T
        a.zs_pd = z[zl.slice("power_density")]
        a.zs_dmax = z[zl.slice("discharge_rate")]
        speed = u[L.inputs.slice("speed")]
        self._charge_and_power(a, speed)
        a.grate_c = None
        a.d_max = ca.SX(0.0)
        if dc["kind"] == "grate":
            self._grate_discharge(a, par, speed)
        linear_part = [*seg_mass, *comp_vol, *absorb]
        a.g_z = ca.vertcat(*linear_part, a.power_density, a.d_max)
        # the power density is written in the lifted totals only (not in the circuit's streams)
        z_linear = ca.vertcat(*linear_part, 0.0, 0.0,
                              ca.SX.zeros(L.lifted.size - len(linear_part) - 2))
        a.g = ca.vertcat(*linear_part, ca.substitute(a.power_density, z, z_linear), a.d_max)
        if self.feed_lifted:
            # the feed rows are the flowsheet's to define: alg = z - z here (the flowsheet
            # model replaces them by its streams, gtmms_casadi.flowsheet_model)
            feed = z[L.lifted.slice("mill_feed")]
            water = z[L.lifted.slice("mill_feed_water")]
            a.g_z = ca.vertcat(a.g_z, feed, water)
            a.g = ca.vertcat(a.g, ca.SX.zeros(feed.numel() + 1))
        assert a.g.numel() == L.lifted.size
        return a

    def _charge_and_power(self, a, speed) -> None:
        """Filling, charge density, slurry pool and net power (kW) in the lifted totals; sets
        them on a."""
        cfg, geom = self.config, self.config.mill
        ore_volume = ca.sum1(ca.sum2(a.zs_vol))
        ore_mass = ca.sum1(a.zs_mass)
        a.filling = self._filling(ore_volume)
        feed_density = float(np.dot(self._nominal_blend(), self.density))
        ore_density = (ore_mass + VOLUME_GUARD_M3 * feed_density) / (ore_volume + VOLUME_GUARD_M3)
        void_fill, a.pool_volume = self._slurry_pool(ore_volume, sum(a.water))
        a.rho_charge = charge_density_t_m3(
            ore_density, porosity=geom.porosity, void_slurry_fraction=void_fill,
            slurry_density_t_m3=WATER_DENSITY, ball_filling=geom.ball_filling,
            filling=a.filling if self.has_balls else None,
            ball_density_t_m3=geom.ball_density_t_m3, checked=False)
        if cfg.power.model == "austin":
            # Austin's constant K goes with his own rock-charge density (and his ball term)
            a.net_power = self.power_model.net_power_kw(
                a.filling, speed, austin_rock_charge_density_t_m3(ore_density, checked=False),
                checked=False)
        elif cfg.power.slurry_pool == "morrell":
            # the pool holds water (the voids' slurry is water here: every solid is in the bed)
            a.net_power = self.power_model.net_power_kw(
                a.filling, speed, a.rho_charge, slurry_pool_volume_m3=a.pool_volume,
                slurry_pool_density_t_m3=WATER_DENSITY, checked=False)
        else:
            a.net_power = self.power_model.net_power_kw(a.filling, speed, a.rho_charge,
                                                        checked=False)
        a.power_density = a.net_power / (ore_volume + a.ball_solid_volume + VOLUME_GUARD_M3)

    def _filling(self, ore_volume):
        """Charge filling J = (ore + ball solids) / ((1 - porosity) V_mill) from the ore
        solids volume (m3)."""
        geom = self.config.mill
        ball = geom.ball_filling * (1.0 - geom.porosity) * self.mill_volume_m3
        return (ore_volume + ball) / ((1.0 - geom.porosity) * self.mill_volume_m3)

    def _slurry_pool(self, ore_volume, water_t):
        """Void filling U (-) and slurry pool (m3) of the mill from its ore solids volume (m3)
        and water hold-up (t): the voids porosity J V_mill hold the water up to their volume,
        the rest is the pool (:func:`gtmms_casadi.power.void_fill_and_pool_m3`)."""
        geom = self.config.mill
        voids = geom.porosity * self._filling(ore_volume) * self.mill_volume_m3
        return void_fill_and_pool_m3(water_t / WATER_DENSITY, voids,
                                     smoothing=VOID_FILL_SMOOTHING, guard_m3=VOLUME_GUARD_M3,
                                     checked=False)

    def _grate_discharge(self, a, par, speed) -> None:
        """Grate classification and the discharge rate d_max (1/h) of the last segment."""
        geom, dc, K = self.config.mill, self.config.discharge, self.layout.K
        a.grate_c = discharge_model.grate_classification(
            self.sizes.representative, par.xm, par.xg,
            pebble_port_fraction=dc["pebble_port_fraction"],
            xp_mm=dc["xp_mm"] if dc["pebble_port_fraction"] > 0 else None,
            width_ln=dc["width_ln"], checked=False)
        open_area = discharge_model.grate_open_area_m2(geom.diameter_m, dc["open_area_fraction"],
                                                       checked=False)
        flow_constant = par.flow_scale * discharge_model.grate_flow_constant_m3ph(
            open_area, dc["radial_position"], speed, geom.diameter_m, checked=False)
        v_slurry = discharge_model.slurry_volume_m3(
            [a.hold[ci][K - 1] for ci in range(self.layout.C)], a.grate_c, list(self.density),
            a.water[K - 1], checked=False)
        # the discharge segment holds the slurry pool in front of the grate; Morrell &
        # Stephenson's J_sp is that pool over the *mill* volume, so the pool (and the
        # residence time) does not shrink as the mill is cut into more segments
        if dc["pool"] == "jsp":
            # a free slurry pool beyond the charge voids stands in front of the grate too; in
            # the hold-ups (x), not the lifted totals, so d_max stays closed-form in x
            ore_volume = sum(ca.sum1(a.hold[ci][k]) / self.density[ci]
                             for ci in range(self.layout.C) for k in range(K))
            water = sum(a.water)
            _, pool = self._slurry_pool(ore_volume, water)
            a.d_max = discharge_model.discharge_rate_with_pool_per_h(
                v_slurry, pool, a.water[K - 1] / WATER_DENSITY, water / WATER_DENSITY,
                self.mill_volume_m3, flow_constant, checked=False)
        else:
            a.d_max = discharge_model.discharge_rate_per_h(v_slurry, self.mill_volume_m3,
                                                           flow_constant, checked=False)

    def _dem_table(self) -> DEMEnergyTable:
        """The DEM energy table, read and validated with the config
        (:func:`gtmms_casadi.config.read_dem_table`)."""
        return self.config.energy["table"]

    def _nominal_blend(self) -> np.ndarray:
        return np.array([self.config.feed["blend"][c] for c in self.components])

    def _nominal_volume_fractions(self) -> np.ndarray:
        v = self._nominal_blend() / self.density
        if self.has_balls:
            v = np.append(v, 0.0)
        if v.sum() <= 0:
            v = np.ones_like(v)
        return v / v.sum()

    def _nominal_feed(self) -> np.ndarray:
        return (self._nominal_blend()[:, None] * self.feed_retained).sum(axis=0)
