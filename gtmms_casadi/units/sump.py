"""Pump sump with a hold-up (unit kind ``sump``): a perfectly mixed tank.

The sump of a ball-mill/cyclone circuit collects the mill discharge (and dilution water) and
is pumped to the cyclones.  Its content m[c, i] (t) of component c in class i and its water
W (t) obey

    dm[c, i]/dt = f_in[c, i] - m[c, i] / tau,      dW/dt = w_in + w_add - W / tau      (S1)

with tau (h) the residence time at the nominal level: the pump delivers in proportion to the
content, as a sump whose level loop is a proportional controller on the pump speed does (the
level is the pulp volume over the sump's floor area).  At steady state the outlet equals the
inlet (a mixer, :mod:`gtmms_casadi.units.mixer`); in a dynamic simulation the sump delays and
smooths the cyclone feed by tau.  Perfect mixing is our choice (the simplest tank with a
level), not taken from a paper; dynamic circuit models of the kind this one follows couple the
mill's population balance with an empirical hydrocyclone through the sump, e.g. Rajamani, R. K.
and Herbst, J. A. (1991), "Optimal control of a ball mill grinding circuit - I. Grinding
circuit modeling and dynamic simulation", Chemical Engineering Science [authors, title and
journal confirmed from a copy of the paper; volume 46(3), pages 861-870 as usually cited, not
confirmed].

Units: mass t, flow t/h, tau in minutes in the config (hours inside), level m.
"""

from __future__ import annotations

from .. import validation as check
from ..config_reader import unit_bound
from .stream import Stream

KIND = "sump"
INLETS = ("feed",)      # any number of streams, summed
OUTLETS = ("product",)


def sump_outflow(solids_t, water_t, residence_h) -> tuple[list, object]:
    """Outlet flows (t/h) of a sump holding ``solids_t`` (one vector per component, t) and
    ``water_t`` (t): content / tau, eq (S1)."""
    return [m / residence_h for m in solids_t], water_t / residence_h


def sump_derivatives(inlet: Stream, solids_t, water_t, residence_h, water_addition_tph=0.0):
    """d content / dt (t/h) of eq (S1): (list of vectors per component, water)."""
    out_s, out_w = sump_outflow(solids_t, water_t, residence_h)
    return ([f - o for f, o in zip(inlet.solids, out_s)],
            inlet.water + water_addition_tph - out_w)


def pulp_volume_m3(solids_t, water_t, densities_t_m3):
    """Pulp volume (m3) of a sump content: solids by their densities plus water (1 t/m3)."""
    from ..backend import total

    v = water_t
    for m, rho in zip(solids_t, densities_t_m3):
        v = v + total(m) / rho
    return v


def parse_parameters(t, sizes) -> dict:
    """``[flowsheet.units.<name>]`` of a ``sump``: ``residence_min`` (nominal residence time,
    min, > 0), ``area_m2`` (floor area for the level, m2, > 0, default 10),
    ``water_addition_tph`` (dilution water, t/h, default 0)."""
    out = {
        "residence_h": t.number("residence_min", low=0.0, open_low=True, unit="min",
                                **unit_bound("residence_min")) / 60.0,
        "area_m2": t.number("area_m2", 10.0, low=0.0, open_low=True, unit="m2",
                            **unit_bound("area_m2")),
        "water_addition_tph": t.number("water_addition_tph", 0.0, low=0.0, unit="t/h",
                                       **unit_bound("water_addition_tph")),
    }
    check.positive(out["residence_h"], "residence_min", "min")
    return out
