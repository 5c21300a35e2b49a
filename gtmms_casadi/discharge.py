"""Discharge through the grate of the last segment (docs/model.md, "Discharge").

Two parts, combined by :func:`discharge_flows`:

* the **grate classification** c_i (Whiten/Leung form of the JK AG/SAG model): the fraction
  of each size class in the discharge-end hold-up that leaves with the slurry;
* the **slurry discharge relation** of Morrell and Stephenson (1996), which sets the volume
  flow of slurry through the grate from the slurry hold-up, and so the specific discharge rate
  d_max = Q / V_slurry (1/h) that every class sees, weighted by its c_i.

Everything is written with :mod:`gtmms_casadi.backend` (numpy arrays or CasADi expressions)
and is smooth and finite at an empty mill: Q / V_slurry is written in closed form, not as a
ratio of two things that both vanish.

Units: size mm, mass t, time h, flow t/h (solids, water) or m3/h (slurry), density t/m3 (SG),
lengths and areas of the mill in m and m2.
"""

from __future__ import annotations

import math
from typing import Sequence

from . import validation as check
from .backend import is_casadi, sqrt, total
from .errors import InputError
from .transport import DEFAULT_WIDTH_LN, log_polyline

#: Coefficient of the Morrell and Stephenson (1996) slurry discharge relation, for Q in m3/h
#: and D in m.  Kept as a parameter because plant calibration adjusts it (the Met Dynamics
#: implementation of the JK Variable Rates model lists a "slurry discharge coefficient" input).
MORRELL_STEPHENSON_COEFFICIENT = 6100.0

#: Exponents of the Morrell and Stephenson (1996) relation Q = k J^2 gamma^2.5 A phi^-1.38 D^0.5.
SLURRY_FILLING_EXPONENT = 2.0
RADIAL_POSITION_EXPONENT = 2.5
SPEED_EXPONENT = -1.38
DIAMETER_EXPONENT = 0.5

WATER_DENSITY = 1.0  # t/m3

#: Rounding admitted when checking that a computed classification lies in [0, 1]: the polyline
#: is a sum of ramps, so its end values carry rounding errors of a few 1e-17.
FRACTION_ROUNDING = 1e-12


# -------------------------------------------------------------------- grate classification

def grate_classification(x_mm, xm_mm, xg_mm, *, pebble_port_fraction=0.0, xp_mm=None,
                         width_ln=DEFAULT_WIDTH_LN, checked: bool = True):
    """Grate classification: fraction of each size in the discharge-end load that leaves.

    Whiten/Leung form used in the JK AG/SAG model (Leung 1987, PhD thesis, University of
    Queensland; Napier-Munn, Morrell, Morrison and Kojovic 1996, "Mineral Comminution Circuits",
    JKMRC, chapter on AG/SAG mills; JKSimMet): c = 1 below the fine size x_m (it moves with the
    water), falls linearly in ln(x) to 0 at the effective grate aperture x_g, and is 0 above.

    With pebble ports (JKSimMet's second classification) a fraction f_p of the open area passes
    coarser material up to the pebble-port size x_p: the polyline then runs through
    (x_m, 1), (x_g, f_p), (x_p, 0), linear in ln(x) between the knots.  This is our reading of
    the JKSimMet curve; its parameters (fine size, grate size, pebble-port size, pebble-port
    area fraction) are those the JK model takes.

    Corners are rounded over ``width_ln`` (natural-log units of size, see
    :func:`gtmms_casadi.transport.log_polyline`) so x_m (a calibration parameter), x_g and f_p
    can be CasADi symbols; ``width_ln=0`` gives the exact polyline.

    LKAB KA2 (Table 2): grate slots 30 x 90 mm.  A particle passes a slot when its intermediate
    dimension fits the slot width, which is what a square-mesh sieve measures, so the limiting
    dimension, x_g = 30 mm, is the nominal aperture; plant fits of the JK model often return an
    effective x_g below the nominal one (worn, pegged slots), so treat it as a starting value.
    The trommel (6 x 15 mm) screens the discharge outside the mill: it is not part of c.

    Parameters
    ----------
    x_mm: sizes (mm, > 0), e.g. ``SizeClasses.representative``.
    xm_mm: fine size x_m (mm, > 0, below x_g); number or CasADi scalar.
    xg_mm: grate aperture x_g (mm, > 0).
    pebble_port_fraction: f_p in [0, 1]; 0 (default) means no pebble ports.
    xp_mm: pebble-port size (mm, above x_g); needed when f_p is not 0.
    width_ln: corner width (>= 0).

    Returns
    -------
    c per size, in [0, 1] and non-increasing in size; numpy vector or CasADi column.
    """
    if checked:
        check.positive(xm_mm, "xm_mm", "mm")
        check.positive(xg_mm, "xg_mm", "mm")
    if not is_casadi(xm_mm, xg_mm) and float(xm_mm) >= float(xg_mm):
        raise InputError(
            f"xm_mm ({float(xm_mm)} mm) must be below the grate aperture xg_mm ({float(xg_mm)} mm)"
        )
    if checked:
        check.fraction(pebble_port_fraction, "pebble_port_fraction")
    no_ports = not is_casadi(pebble_port_fraction) and float(pebble_port_fraction) == 0.0
    if no_ports and xp_mm is None:
        return log_polyline(x_mm, [xm_mm, xg_mm], [1.0, 0.0], width_ln, checked=checked)
    if xp_mm is None:
        raise InputError("xp_mm (pebble-port size, mm) is needed when pebble_port_fraction != 0")
    if checked:
        check.positive(xp_mm, "xp_mm", "mm")
    if not is_casadi(xp_mm, xg_mm) and float(xp_mm) <= float(xg_mm):
        raise InputError(
            f"xp_mm ({float(xp_mm)} mm) must be above the grate aperture xg_mm ({float(xg_mm)} mm)"
        )
    return log_polyline(x_mm, [xm_mm, xg_mm, xp_mm], [1.0, pebble_port_fraction, 0.0], width_ln,
                        checked=checked)


# ------------------------------------------------------------ slurry discharge relation

def grate_open_area_m2(diameter_m, open_area_fraction, *, checked: bool = True):
    """Total open area of the grate (m2): open_area_fraction * pi D^2 / 4.

    Takes the grate to cover the whole discharge end (pi D^2 / 4 with D inside the liners); we
    found no better figure for LKAB KA2 (Table 2 gives only "Grate % open area 3.80 %").
    """
    if checked:
        check.positive(diameter_m, "diameter_m", "m")
        check.in_range(open_area_fraction, "open_area_fraction", 0.0, 1.0, open_low=True)
    return open_area_fraction * math.pi * diameter_m**2 / 4.0


def grate_flow_constant_m3ph(open_area_m2, radial_position, speed_fraction, diameter_m,
                             coefficient=MORRELL_STEPHENSON_COEFFICIENT, *, checked: bool = True):
    """K (m3/h) in Q = K * J_sp**2: the grate-design factor of Morrell and Stephenson (1996).

        K = 6100 * gamma**2.5 * A * phi**-1.38 * D**0.5

    gamma: mean relative radial position of the grate apertures (0..1); A: total open area of
    the grate (m2); phi: mill speed as a fraction of critical; D: mill inside diameter (m).
    Any argument may be a CasADi expression (mill speed is a control input).
    """
    if checked:
        check.positive(open_area_m2, "open_area_m2", "m2")
        check.in_range(radial_position, "radial_position", 0.0, 1.0, open_low=True)
        check.in_range(speed_fraction, "speed_fraction", 0.0, 1.0, open_low=True)
        check.positive(diameter_m, "diameter_m", "m")
        check.positive(coefficient, "coefficient")
    return (coefficient * radial_position**RADIAL_POSITION_EXPONENT * open_area_m2
            * speed_fraction**SPEED_EXPONENT * diameter_m**DIAMETER_EXPONENT)


def slurry_discharge_flow_m3ph(slurry_filling, flow_constant_m3ph):
    """Slurry flow through the grate (m3/h) from the slurry filling (forward relation).

    Morrell, S. and Stephenson, I. (1996). Slurry discharge capacity of autogenous and
    semi-autogenous mills and the effect of grate design. Int. J. Miner. Process. 46, 53-72:

        Q = 6100 * J_sp**2 * gamma**2.5 * A * phi**-1.38 * D**0.5 = K * J_sp**2

    J_sp: fraction of the mill volume held by slurry in the interstices of the grinding media
    (the relation does not cover a slurry pool, i.e. J_sp above the charge porosity times the
    charge filling, about 0.4 * J_t; see :func:`discharge_rate_with_pool_per_h`).  K from
    :func:`grate_flow_constant_m3ph`.

    The constants (6100, 2, 2.5, -1.38, 0.5) are those quoted for this relation in the JK
    literature (Napier-Munn et al. 1996); the reference texts we could reach held only the
    opening pages of the sources, so they were not checked against the paper's own equation.
    The later grate/pulp-lifter relations of Latchireddi and Morrell (2003, Miner. Eng. 16,
    625-633 and 635-642) are not implemented; a pool enters by
    :func:`discharge_rate_with_pool_per_h`.
    """
    check.non_negative(slurry_filling, "slurry_filling")
    check.positive(flow_constant_m3ph, "flow_constant_m3ph", "m3/h")
    return flow_constant_m3ph * slurry_filling**SLURRY_FILLING_EXPONENT


def slurry_filling_for_flow(flow_m3ph, flow_constant_m3ph):
    """Slurry filling J_sp that passes ``flow_m3ph`` through the grate (inverse relation).

    Closed form of Morrell and Stephenson (1996): J_sp = sqrt(Q / K).  Meant for numbers (initial
    guesses, operating points); for symbols it is sqrt and so not smooth at Q = 0.
    """
    check.non_negative(flow_m3ph, "flow_m3ph", "m3/h")
    check.positive(flow_constant_m3ph, "flow_constant_m3ph", "m3/h")
    return sqrt(flow_m3ph / flow_constant_m3ph)


def slurry_flow_m3ph(solids_tph, solids_mass_fraction, solid_density,
                     water_density=WATER_DENSITY):
    """Volume flow of slurry (m3/h) carrying ``solids_tph`` at a solids mass fraction.

    Q = solids / rho_s + water / rho_w, water = solids (1 - x_s) / x_s.
    """
    check.non_negative(solids_tph, "solids_tph", "t/h")
    check.in_range(solids_mass_fraction, "solids_mass_fraction", 0.0, 1.0, open_low=True)
    check.positive(solid_density, "solid_density", "t/m3")
    check.positive(water_density, "water_density", "t/m3")
    water_tph = solids_tph * (1.0 - solids_mass_fraction) / solids_mass_fraction
    return solids_tph / solid_density + water_tph / water_density


# ------------------------------------------------------------------- discharge of classes

def _per_component(classification, n_components: int) -> list:
    if isinstance(classification, (list, tuple)):
        if len(classification) != n_components:
            raise InputError(
                f"classification must be one vector for all components or one per component; "
                f"got {len(classification)} for {n_components} components"
            )
        return list(classification)
    return [classification] * n_components


def slurry_volume_m3(hold_ups_t: Sequence, classification, solid_densities: Sequence, water_t,
                     water_density=WATER_DENSITY, *, checked: bool = True):
    """Slurry volume in the discharge segment (m3): the water plus the solids the grate passes,
    each class weighted by its classification:

        V_slurry = W / rho_w + sum_c sum_i c_{c,i} m_{c,i} / rho_c

    hold_ups_t: one hold-up vector (t) per component; classification: one c vector for all
    components (the grate is the same for every component, as the paper assumes) or a list with
    one per component; solid_densities: SG per component (t/m3); water_t: water hold-up (t).
    """
    hold_ups = list(hold_ups_t)
    densities = list(solid_densities)
    if len(densities) != len(hold_ups):
        raise InputError(
            f"solid_densities needs one value per component ({len(hold_ups)}), got {len(densities)}"
        )
    classes = _per_component(classification, len(hold_ups))
    if checked:
        check.non_negative(water_t, "water_t", "t")
        check.positive(water_density, "water_density", "t/m3")
    volume = water_t / water_density
    for c, (m, c_i, rho) in enumerate(zip(hold_ups, classes, densities)):
        if checked:
            check.non_negative(m, f"hold_ups_t[{c}]", "t")
            check.fraction(c_i, f"classification[{c}]", tol=FRACTION_ROUNDING)
            check.positive(rho, f"solid_densities[{c}]", "t/m3")
        volume = volume + total(c_i * m) / rho
    return volume


def discharge_rate_per_h(slurry_volume, volume_m3, flow_constant_m3ph, *, checked: bool = True):
    """Specific discharge rate d_max = Q / V_slurry (1/h), in closed form.

    With J_sp = V_slurry / V (V the volume the slurry fills) the Morrell-Stephenson flow is
    Q = K V_slurry**2 / V**2, so d_max = K V_slurry / V**2: linear in the slurry hold-up, 0 (not
    0/0) at an empty mill, and smooth.
    """
    if checked:
        check.non_negative(slurry_volume, "slurry_volume", "m3")
        check.positive(volume_m3, "volume_m3", "m3")
        check.positive(flow_constant_m3ph, "flow_constant_m3ph", "m3/h")
    return flow_constant_m3ph * slurry_volume / volume_m3**2


#: Volume guard (m3) of the water share of the discharge segment at an empty mill.
WATER_SHARE_GUARD_M3 = 1e-6


def discharge_rate_with_pool_per_h(slurry_volume, pool_volume_m3, segment_water_m3,
                                   total_water_m3, volume_m3, flow_constant_m3ph,
                                   *, checked: bool = True):
    """Specific discharge rate d_max (1/h) when a slurry pool stands in front of the grate.

    Morrell and Stephenson (1996) fitted Q = K J_sp^2 to mills whose slurry sat in the
    interstices of the charge; Latchireddi and Morrell (2003, Part 1) saw the slurry pool form
    at the toe once the charge is saturated, and the hold-up then rise more slowly with the
    flow: the free slurry of the pool drains through the grate more readily than the
    interstitial slurry.  Our form (the published pool relations were not available to us in
    equation form, docs/model.md, "The slurry pool"): the pool is free slurry that finds its
    level along the mill and stands in front of the grate, so it counts in the grate's J_sp,

        J_sp = (V_slurry + V_pool (1 - W_K / W)) / V,    Q = K J_sp V_slurry / V,
        d_max = Q / V_slurry = K (V_slurry + V_pool (1 - W_K / W)) / V^2,

    V_slurry the discharge segment's slurry (:func:`slurry_volume_m3`, which already holds
    that segment's share W_K / W of the pool's water), V_pool the mill's pool (m3, from
    :func:`gtmms_casadi.power.void_fill_and_pool_m3`), W_K and W the water volumes (m3) of
    the discharge segment and the mill.  Every class still leaves at c_i d_max times its own
    hold-up, so the mass balance stays exact; without a pool (V_pool = 0) this is
    :func:`discharge_rate_per_h`; smooth, and finite at an empty mill.
    """
    if checked:
        check.non_negative(slurry_volume, "slurry_volume", "m3")
        check.non_negative(pool_volume_m3, "pool_volume_m3", "m3")
        check.positive(volume_m3, "volume_m3", "m3")
        check.positive(flow_constant_m3ph, "flow_constant_m3ph", "m3/h")
    elsewhere = (total_water_m3 - segment_water_m3 + 0.5 * WATER_SHARE_GUARD_M3) / (
        total_water_m3 + WATER_SHARE_GUARD_M3)
    return flow_constant_m3ph * (slurry_volume + pool_volume_m3 * elsewhere) / volume_m3**2


def discharge_flows(hold_ups_t: Sequence, classification, solid_densities: Sequence, water_t, *,
                    volume_m3, flow_constant_m3ph, water_density=WATER_DENSITY):
    """Flows (t/h) of each size class of each component, and of water, through the grate.

    The slurry (water plus the solids the grate passes, weighted by c_i) leaves at the volume
    flow Q that its hold-up sets by Morrell and Stephenson (1996); every class leaves at the same
    specific rate d_max = Q / V_slurry, weighted by its classification (the d_i = d_max c_i form
    of Leung's model, Napier-Munn et al. 1996):

        d_{c,i} = c_{c,i} * d_max * m_{c,i}       (t/h)
        w       = d_max * W                       (t/h)
        d_max   = K * V_slurry / V**2             (1/h)

    so that sum_{c,i} d_{c,i} / rho_c + w / rho_w = Q exactly (what leaves is the sum of the
    class flows), and everything is 0 with finite derivatives at an empty mill.

    Parameters
    ----------
    hold_ups_t: one hold-up vector per component in the discharge segment (t, >= 0).
    classification: grate c vector (one for all components) or a list, one per component.
    solid_densities: SG per component (t/m3).
    water_t: water hold-up in the discharge segment (t).
    volume_m3: volume the slurry filling refers to (m3, > 0): J_sp = V_slurry / volume_m3.  For
        a mill split into K equal segments with the grate relation applied to the last one,
        pass the segment volume pi D^2 L / (4 K) (the slurry filling of the discharge segment
        is then read as the mill's).
    flow_constant_m3ph: K of :func:`grate_flow_constant_m3ph` (m3/h).

    Returns
    -------
    (solids, water): solids a list with one vector (t/h) per component, water t/h.
    """
    v_slurry = slurry_volume_m3(hold_ups_t, classification, solid_densities, water_t,
                                water_density)
    d_max = discharge_rate_per_h(v_slurry, volume_m3, flow_constant_m3ph)
    hold_ups = list(hold_ups_t)
    classes = _per_component(classification, len(hold_ups))
    solids = [c_i * d_max * m for m, c_i in zip(hold_ups, classes)]
    return solids, d_max * water_t
