"""Whiten's perfect-mixing ball mill (unit kind ``ball_mill_perfect_mixing``), the JKSimMet form.

The mill is one perfectly mixed tank.  Its contents s[c, i] (t) of ore component c in size
class i and its water W (t) obey the dynamic perfect-mixing balance

    ds[c, i]/dt = f[c, i] - d_i s[c, i] - r_i s[c, i] + sum_{j <= i} a_ij r_j s[c, j]    (PM1)
    dW/dt       = w_in - d_w W                                                          (PM2)

with p[c, i] = d_i s[c, i] the product, r_i the breakage rate (1/h) and a_ij the appearance
function (the fraction of broken class j that reports to class i).  This is the balance of
one GTMMS segment with given rates (:func:`gtmms_casadi.breakage_rate.segment_balance`, the
same expression, and ``examples/reference/whiten_perfect_mixing.toml`` its one-segment
reference): the equations are shared, not written twice.

At steady state only the ratio r_i / d_i matters.  JKSimMet's parameter is that ratio
normalised by the mill's size and the pulp flow, r/d* (1/h):

    r_i / d_i = (r/d*)_i  D^2 L / (4 Q)                                                 (PM3)

D, L the mill's inside diameter and length (m), Q the volumetric pulp flow through the mill
(m3/h).  The dynamic form needs r and d separately.  We take the discharge unclassified, as
for an overflow ball mill: every class and the water leave at the same rate d = 1 / tau, tau
the mean residence time of the pulp (``residence_min``), and

    r_i = (r/d*)_i  D^2 L / (4 v)                                                       (PM4)

with v the pulp volume held (solids by their densities plus water, m3; a lifted variable).
At steady state v = Q tau, so (PM4) gives r_i / d_i = (r/d*)_i D^2 L / (4 Q), exactly (PM3),
whatever tau is: tau sets the dynamics only (the hold-up and its time constant), the steady
state is JKSimMet's.  The breakage term r_i s_i = (r/d*)_i (D^2 L / 4) s_i / v is a
concentration times a constant, bounded at an empty mill.  (PM4) and the unclassified
discharge are our choices for the dynamic form.

r/d* is given at knot sizes (``rd_sizes_mm``, ``rd_per_h``); ln(r/d*) is interpolated
linearly in ln(size) between the knots at each class's representative size and held
constant beyond the end knots (JKSimMet fits a cubic spline through the knots: ours is the
simplest monotone-safe interpolation, our choice).  The knot values are model parameters
(``flowsheet.units.<unit>.rd_per_h.<k>``, k from 0), so ``gtmms fit`` can calibrate them.
One set of rates serves every ore component.  The appearance function is Broadbent and
Callcott's (:func:`gtmms_casadi.units.crusher.broadbent_callcott_matrix`); the sink never
breaks.

Power: the net power of the ball charge by Morrell's model (:mod:`gtmms_casadi.power`) at the
ball filling J_B, the balls' voids full of the mill's pulp (charge density (1 - E) rho_b +
E rho_pulp, E = 0.4); the charge filling reported is J_B.

Sources.  The dynamic balance (PM1), with the water discharged at the rate of the finest
class (PM2), is confirmed as stated by Met Dynamics, "Ball Mill (Perfect Mixing, Dynamic)",
after Napier-Munn, T. J., Morrell, S., Morrison, R. D. and Kojovic, T. (1996), "Mineral
Comminution Circuits: Their Operation and Optimisation", JKMRC, Brisbane (authors, title,
year only from secondary citations).  The model is Whiten's perfect mixing: Whiten, W. J.
(1974), "A matrix theory of comminution machines", Chemical Engineering Science 29, 589-599
[confirmed: author, title, journal, volume, year and pages from a scan of the paper's first
page (JKMRC, received 27 January 1973); its abstract: matrix differential equations for
comminution machines with classification, predicting machine contents]; Whiten (1976),
"Ball mill simulation using small calculators", Proc. AusIMM 258, 47-53 [not confirmed: no
source for it was found].  The normalisation (PM3), d* = d D^2 L / (4 Q), is written from
the JKSimMet convention as usually stated [not confirmed against Napier-Munn et al. (1996):
the pages found cut the formula off].

Units: mass t, flow t/h, rates 1/h, sizes mm, dimensions m, power kW.
"""

from __future__ import annotations

import numpy as np

from ..backend import exp, log
from ..breakage_rate import segment_balance
from ..config_reader import unit_bound
from ..errors import ConfigError
from .stream import Stream

KIND = "ball_mill_perfect_mixing"
INLETS = ("feed",)      # any number of streams, summed
OUTLETS = ("product",)
#: Pulp volume guard (m3) of eq (PM4) at an empty mill (1e-6 m3: below any figure reported).
PULP_GUARD_M3 = 1e-6
#: Porosity of the ball bed (Morrell's default, :func:`gtmms_casadi.power.charge_density_t_m3`).
BED_POROSITY = 0.4


def interpolation_weights(knots_mm, sizes_mm) -> np.ndarray:
    """w[i, k] with ln(r/d*)(size_i) = sum_k w[i, k] ln(r/d*)_k: linear in ln(size) between
    the knots, constant beyond the end knots (rows sum to 1)."""
    kn = np.log(np.asarray(knots_mm, dtype=float))
    order = np.argsort(kn)
    w = np.zeros((len(sizes_mm), kn.size))
    for i, d in enumerate(np.log(np.asarray(sizes_mm, dtype=float))):
        e = np.eye(kn.size)[order]
        w[i] = [np.interp(d, kn[order], e[:, k]) for k in range(kn.size)]
    return w


def breakage_coefficients(rd_per_h, weights, diameter_m, length_m):
    """K_i = (r/d*)_i D^2 L / 4 (m3/h): eq (PM4) times v; the sink's is 0 (never breaks)."""
    n = weights.shape[0]
    scale = diameter_m ** 2 * length_m / 4.0
    out = []
    for i in range(n - 1):
        ln_rd = 0.0
        for k, rd in enumerate(rd_per_h):
            if weights[i, k] != 0.0:
                ln_rd = ln_rd + weights[i, k] * log(rd)
        out.append(scale * exp(ln_rd))
    return out + [0.0]


def pulp_volume_m3(solids_t, water_t, densities_t_m3):
    """Pulp volume v (m3): solids by their densities plus water (1 t/m3)."""
    from .sump import pulp_volume_m3 as volume

    return volume(solids_t, water_t, densities_t_m3)


def balance(feed: Stream, contents_t, water_t, pulp_m3, coefficients, matrix, residence_h):
    """d contents / dt (t/h) of eqs (PM1)-(PM2): (list of vectors per component, water).

    ``contents_t`` one vector per component (t), ``pulp_m3`` the pulp volume v (the lifted
    variable), ``coefficients`` K_i (m3/h), ``matrix`` the appearance matrix (n x n)."""
    import casadi as ca

    d = 1.0 / residence_h
    rate = ca.vertcat(*coefficients) / (pulp_m3 + PULP_GUARD_M3)
    out = [segment_balance(f, d, rate, matrix, s) for f, s in zip(feed.solids, contents_t)]
    return out, feed.water - d * water_t


def discharge(components, sizes, contents_t, water_t, residence_h) -> Stream:
    """The ``product`` outlet: d s and d W with d = 1 / tau (t/h)."""
    d = 1.0 / residence_h
    return Stream(tuple(components), sizes, tuple(d * s for s in contents_t), d * water_t)


def steady_contents(feed_by_class, water_tph, coefficients, matrix, residence_h, densities):
    """Numeric steady state of one component set (the guess of a steady-state solve): the
    contents s[c, i] (t) and water (t) at the inlet ``feed_by_class`` (C, n) t/h.  At fixed v
    each component's balance is lower triangular; v is iterated (a few fixed-point steps:
    v = tau Q converges at once as the pulp volume does not depend on the breakage)."""
    d = 1.0 / residence_h
    feed = np.asarray(feed_by_class, dtype=float)
    k = np.asarray(coefficients, dtype=float)
    water = water_tph / d
    v = residence_h * (float(np.sum(feed.sum(axis=1) / np.asarray(densities))) + water_tph)
    s = np.zeros_like(feed)
    for _ in range(3):
        r = k / (v + PULP_GUARD_M3)
        a = np.diag(d + r) - matrix * r[None, :]
        for c in range(feed.shape[0]):
            s[c] = np.linalg.solve(a, feed[c])
        v = float(np.sum(s.sum(axis=1) / np.asarray(densities))) + water
    return s, water


#: The speeds (fraction of critical, open interval) the unit accepts: where Morrell's net
#: power of the ball charge (:func:`_power_model`) is used in practice; an optimiser's
#: bounds on the speed are held to it (ocp/circuit_decisions.py).
SPEED_RANGE = (0.4, 0.9)


def parse_parameters(t, sizes) -> dict:
    """``[flowsheet.units.<name>]`` of a ``ball_mill_perfect_mixing`` unit.

    Keys: ``diameter_m``, ``length_m`` (inside liners, m, > 0), ``residence_min`` (mean
    residence time of the pulp, min, > 0; the dynamics only), ``rd_sizes_mm`` (knot sizes,
    mm, > 0, distinct, at least 1) and ``rd_per_h`` (r/d* at the knots, 1/h, > 0, as many),
    ``ball_filling`` (J_B, in (0, 0.5], default 0.35), ``speed_fraction`` (of critical, in
    (0.4, 0.9), default 0.75), ``ball_density_t_m3`` (default 7.8), ``installed_power_kw``
    (kW, > 0).  ``power_model`` holds Morrell's net power model of the dimensions."""
    out = {
        "diameter_m": t.number("diameter_m", low=0.0, open_low=True, unit="m",
                                **unit_bound("diameter_m")),
        "length_m": t.number("length_m", low=0.0, open_low=True, unit="m",
                              **unit_bound("length_m")),
        "residence_h": t.number("residence_min", low=0.0, open_low=True, unit="min",
                                **unit_bound("residence_min")) / 60.0,
        "rd_sizes_mm": t.numbers("rd_sizes_mm", low=0.0, open_low=True, unit="mm",
                                 **unit_bound("rd_sizes_mm")),
        "ball_filling": t.number("ball_filling", 0.35, low=0.0, high=0.5, open_low=True),
        "speed_fraction": t.number("speed_fraction", 0.75, low=SPEED_RANGE[0],
                                   high=SPEED_RANGE[1], open_low=True, open_high=True),
        "ball_density_t_m3": t.number("ball_density_t_m3", 7.8, low=1.0, unit="t/m3",
                                      **unit_bound("ball_density_t_m3")),
        "installed_power_kw": t.number("installed_power_kw", low=0.0, open_low=True,
                                       unit="kW", **unit_bound("installed_power_kw")),
    }
    knots = out["rd_sizes_mm"]
    if knots.size < 1 or np.unique(knots).size != knots.size:
        raise ConfigError(t.key("rd_sizes_mm"), f"needs at least one knot size, all distinct "
                                                f"(mm), got {knots.tolist()}")
    out["rd_per_h"] = t.numbers("rd_per_h", low=0.0, open_low=True, unit="1/h",
                                length=knots.size, **unit_bound("rd_per_h"))
    out["power_model"] = _power_model(out)
    return out


def _power_model(par: dict):
    """Morrell's power model of the mill's dimensions, made (and checked) when the unit is
    read: the model's build checks nothing."""
    from ..power import MillDimensions, make_power_model

    return make_power_model("morrell", MillDimensions(par["diameter_m"], par["length_m"]))
