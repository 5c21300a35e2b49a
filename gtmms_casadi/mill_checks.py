"""The model's checks in the mill's terms: parameter combinations, the appearance functions'
domain at a state, the power model's filling domain, and what a row of the residual is.

A mixin of :class:`gtmms_casadi.gtmms_mill_model.GtmmsMillModel` (reading its configuration, layout and
symbols).
"""

from __future__ import annotations

import numpy as np

from .errors import InputError


class MillChecks:
    """The model's checks in the mill's terms: parameter combinations, the appearance functions' (module docstring)."""

    def check_parameters(self, p) -> None:
        """Checks that involve two parameters (each one's own range is the ParameterSet's).

        The sub-models check these for numbers, but in the model the values are symbols, so
        a bad combination would otherwise pass silently (e.g. x_m above x_g inverts the
        grate classification).
        """
        v = self.parameters.as_dict(p)
        if "discharge.xm_mm" in v and v["discharge.xm_mm"] >= v["discharge.xg_mm"]:
            raise InputError(f"discharge.xm_mm ({v['discharge.xm_mm']} mm) must be below "
                             f"discharge.xg_mm ({v['discharge.xg_mm']} mm)")
        dc = self.config.discharge
        if dc["kind"] == "grate" and dc["pebble_port_fraction"] > 0 and \
                dc["xp_mm"] <= v["discharge.xg_mm"]:
            raise InputError(f"discharge.xp_mm ({dc['xp_mm']} mm) must be above discharge.xg_mm "
                             f"({v['discharge.xg_mm']} mm)")
        for c in self.components:
            fine = self.config.classification[c].fine_mm
            t = v[f"transport.{c}.transition_mm"]
            if fine is not None and fine >= t:
                raise InputError(f"transport.{c}.transition_mm ({t} mm) must be above "
                                 f"transport.{c}.fine_mm ({fine} mm)")
            if f"appearance.{c}.A" in v:
                ab = v[f"appearance.{c}.A"] * v[f"appearance.{c}.b"]
                if not 5.0 <= ab <= 1000.0:
                    raise InputError(f"appearance.{c}: A*b = {ab:.4g} outside [5, 1000]")

    def check_domain(self, x, u, p) -> None:
        """Raise if a state puts an appearance function outside its domain (numbers).

        The 4D function's m has a denominator that must stay positive; with symbolic
        energies the model cannot check it while building, so solvers check their answer.
        """
        margin = np.array(self.domain_margins(x, u, p).full()).ravel()
        bad = np.flatnonzero(~(margin > 0.0))
        if bad.size:
            c, k, i, what = self._margin_labels[int(bad[0])]
            raise InputError(
                f"{c} in segment {k + 1}, parent class {i + 1} ({self.sizes.representative[i]:.4g} "
                f"mm): the 4D appearance function is outside its domain, {what} = "
                f"{margin[bad[0]]:.4g} (must be > 0)")

    def describe_row(self, row: int, variable: bool = False) -> str:
        """What row ``row`` of the square residual [xdot; alg] is, in words: the equation
        family and its component, segment (1-based) and size class; ``variable``: the entry
        ``row`` of w = [x; z] instead (the hold-up rather than its balance)."""
        L = self.layout
        nx = L.state.size
        if row < nx:
            hold = L.state.blocks["holdup"]
            what = "hold-up" if variable else "hold-up balance"
            if row < hold.start + hold.size:
                c, k, i = np.unravel_index(row - hold.start, hold.shape)
                return (f"{what} of {self.components[c]} in segment {k + 1}, size class "
                        f"{i + 1} ({self._class_label(i)})")
            k = row - L.state.blocks["water"].start
            return f"water {'hold-up' if variable else 'balance'} of segment {k + 1}"
        j = row - nx
        for name, b in L.lifted.blocks.items():
            if b.start <= j < b.start + b.size:
                idx = np.unravel_index(j - b.start, b.shape) if b.shape else ()
                if name == "segment_mass":
                    return f"lifted segment mass of segment {idx[0] + 1}"
                if name == "component_volume":
                    return (f"lifted solids volume of {self.components[idx[0]]} in segment "
                            f"{idx[1] + 1}")
                if name == "absorption_denominator":
                    return (f"lifted power-absorption normaliser of {self.components[idx[0]]} in "
                            f"segment {idx[1] + 1}")
                if name == "power_density":
                    return ("lifted power density (net power of the "
                            f"{self.config.power.model} model per m3 of charge solids)")
                if name == "discharge_rate":
                    return "lifted grate discharge rate d_max (Morrell-Stephenson slurry flow)"
                if name == "mill_feed":
                    return (f"lifted mill feed stream (fresh feed + recycles), "
                            f"{self.components[idx[0]]}, size class {idx[1] + 1} "
                            f"({self._class_label(idx[1])})")
                if name == "mill_feed_water":
                    return "lifted mill feed stream, water"
        return f"row {row}"

    def _class_label(self, i: int) -> str:
        s = self.sizes.sieves
        if i >= len(s) - 1:
            return f"-{s[-1]:.4g} mm, the sink"
        return f"-{s[i]:.4g} +{s[i + 1]:.4g} mm"

    def filling_limit(self, speed_fraction) -> float:
        """Largest charge filling J at which the power model is defined at this speed.

        Morrell's charge-shape relations hold only up to a filling that depends on the speed
        (:func:`gtmms_casadi.power.morrell_filling_limit`: about 0.44 at 35 % of critical,
        0.80 at 75 %); beyond it the model's power, and everything that breaks with it, is
        NaN.  Austin's equation holds to J < 1 / A.
        """
        return float(self.power_model.filling_limit(float(speed_fraction)))

    def filling_domain_description(self, speed_fraction) -> str:
        """The power model's filling domain at ``speed_fraction`` in words."""
        return self.power_model.domain_description(float(speed_fraction))
