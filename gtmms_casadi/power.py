"""Net power draw of a tumbling (AG/SAG/ball) mill vs charge filling, speed and density.

Two published sub-models behind one small interface (:class:`PowerModel`):

* **Morrell's C (continuum) model** (the default): Morrell, S. (1996) "Power draw of wet
  tumbling mills and its relationship to charge dynamics. Part 1: a continuum approach to
  mathematical modelling of mill power draw" and "Part 2: an empirical approach to modelling
  of mill power draw", Trans. Instn Min. Metall. (Sect. C: Mineral Process. Extr. Metall.)
  105; the same equations are in Napier-Munn, T.J., Morrell, S., Morrison, R.D. and
  Kojovic, T. (1996) "Mineral Comminution Circuits: Their Operation and Optimisation",
  JKMRC, Brisbane, chapter on mill power, and on the Met Dynamics wiki page "Tumbling Mill
  (Power, Morrell Continuum)" (whose rendering of P_t drops the r_i of the middle term and
  the cube of the kinetic term; both are restored here, as dimensions and the derivation
  demand, and checked against a quadrature of the model's velocity profile in the tests).
  The charge is a crescent between the toe and the shoulder (angles fitted by Morrell to
  charge shapes observed in a laboratory mill, as functions of filling J and speed fraction
  phi); inside it the tangential velocity falls linearly from the shell to zero at the
  radius z r_i; the power is the rate at which potential and kinetic energy are given to
  the charge (closed-form integrals over the crescent), times the calibration k = 1.26.
* **Austin's SAG-mill equation**: Austin, L.G. (1990) "A mill power equation for SAG mills",
  Minerals & Metallurgical Processing 7(1), 57-63:
  P = K D^2.5 L (1 - A J) [(1 - eps_B) (rho_s / w_c) J + 0.6 J_B (rho_b - rho_s / w_c)]
  phi (1 - 0.1 / 2^(9 - 10 phi)), K = 10.6, A = 1.03, eps_B = 0.3, w_c = 0.8 (the form as
  reproduced by Doll, A.G. (2016) "An updated data set for SAG mill power model
  calibration", IMPC 2016, paper 123, and in the IMPC 2024 proceedings review of SAG mill
  power models).

Both give the characteristic maximum of power vs filling (for the LKAB KA2 mill at 75.1 %
of critical near J = 0.50 (Morrell) and at J = 1 / (2 A) = 0.485 (Austin, AG charge, any
speed)): the operating region that feed-rate control fights for. Past the peak more load
draws *less* power.

Units: lengths m, power kW, density t/m3 (so rho g r^3 N comes out in kW), speed as a
fraction of the critical speed N_c = sqrt(2 g / D) / (2 pi) rev/s (42.3 / sqrt(D) rpm, D
inside liners).

Empty mill. Several Morrell terms are 0/0 at J = 0 as printed (r_m - z r_i -> 0 when
z -> 1 and r_i -> r_m). They are rewritten here in exact algebraic forms that divide out
the vanishing factor (see :func:`_cylinder_power_kw`), so the net power is finite, smooth
and exactly 0 at J = 0 for numbers and CasADi symbols alike; no epsilon guard is involved.

Domain. Morrell's toe angle uses phi_c = max(phi, 0.35 (3.364 - J)), the speed fraction at
which centrifuging is complete. Only the branch phi < 0.35 (3.364 - J) is implemented (so
the expression is smooth); it covers every speed below 82.7 % of critical at any filling,
and up to critical at J < 0.51. Outside it, and where the fitted charge-shape relations
stop describing a real crescent (the charge no longer fits between toe and shoulder: J
above about 0.55 at half of critical speed, 0.69 at 65 %, 0.75 at 75 %), numbers raise
:class:`InputError`; CasADi symbols are not checked (their values are unknown when the graph
is built) and give NaN there.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import NamedTuple

import casadi as ca
import numpy as np

from . import validation as check
from .backend import (as_numpy, exp, expm1, is_casadi, is_symbolic, length, log1p, sin, sqrt,
                      tanh, total, where)
from .errors import InputError

GRAVITY_M_S2 = 9.81
"""Acceleration due to gravity used by Morrell (1996) (m/s2)."""

STEEL_BALL_DENSITY_T_M3 = 7.8
WATER_DENSITY_T_M3 = 1.0

MORRELL_K = 1.26
"""Morrell's (1996) calibration factor (gross minus no-load over charge-motion power) for
industrial mills."""

_Z_EXPONENT = 0.4532  # Morrell (1996) Part 1: z = (1 - J)^0.4532
_SMALL_FILLING = 1e-8  # below it (1 - z) / J comes from its Taylor series


# ----------------------------------------------------------------------------------------
# elementary ops missing from backend (kept private: same dispatch rule as backend)
# ----------------------------------------------------------------------------------------

def _is_number(*values) -> bool:
    """True if none of ``values`` is a CasADi SX/MX expression (DM and numpy count)."""
    return not is_symbolic(*values)


def _numbers(x):
    return as_numpy(x) if isinstance(x, ca.DM) else np.asarray(x, dtype=float)


def _is_zero(x) -> bool:
    """True only for a numeric value that is exactly 0 everywhere (symbols are never zero)."""
    return _is_number(x) and bool(np.all(_numbers(x) == 0.0))


# ----------------------------------------------------------------------------------------
# speed
# ----------------------------------------------------------------------------------------

def critical_speed_rev_s(diameter_m, *, checked: bool = True):
    """Critical speed N_c = sqrt(2 g / D) / (2 pi) (rev/s) of a mill of inside diameter D (m).

    Equal to 42.3 / sqrt(D) rpm; the speed at which a particle on the liner is held against
    it by centrifugal force at the top of its path (Napier-Munn et al. 1996, ch. 9).
    """
    if checked:
        check.positive(diameter_m, "diameter_m", "m")
    return sqrt(2.0 * GRAVITY_M_S2 / diameter_m) / (2.0 * math.pi)


def _check_filling_and_speed(filling, speed_fraction):
    check.in_range(filling, "filling", 0.0, 1.0, open_high=True)
    check.in_range(speed_fraction, "speed_fraction", 0.0, 1.0, open_low=True, open_high=True)


# ----------------------------------------------------------------------------------------
# Morrell's charge shape
# ----------------------------------------------------------------------------------------

def centrifuging_speed_fraction(filling):
    """phi_c = 0.35 (3.364 - J): speed fraction at which centrifuging is complete.

    Morrell (1996) Part 1 (Napier-Munn et al. 1996, ch. 9): phi_c = phi for
    phi > 0.35 (3.364 - J), else 0.35 (3.364 - J). This module implements the second branch
    only (the smooth one), which holds for every speed below phi_c itself.
    """
    check.in_range(filling, "filling", 0.0, 1.0, open_high=True)
    return 0.35 * (3.364 - filling)


def toe_angle_rad(filling, speed_fraction, *, checked: bool = True):
    """Charge toe angle theta_T (rad), Morrell (1996) Part 1:

        theta_T = 2.5307 (1.2796 - J) (1 - exp(-19.42 (phi_c - phi))) + pi / 2,

    with phi_c from :func:`centrifuging_speed_fraction`. Angles are measured from the
    horizontal through the mill axis; only sin(theta) enters the power.
    """
    if checked:
        _check_filling_and_speed(filling, speed_fraction)
    _check_below_centrifuging(filling, speed_fraction)
    phi_c = 0.35 * (3.364 - filling)
    return 2.5307 * (1.2796 - filling) * (1.0 - exp(-19.42 * (phi_c - speed_fraction))) \
        + 0.5 * math.pi


def shoulder_angle_rad(filling, speed_fraction, *, checked: bool = True):
    """Charge shoulder angle theta_S (rad), Morrell (1996) Part 1:

        theta_S = pi / 2 - (theta_T - pi / 2) [(0.3386 + 0.1041 phi) + (1.54 - 2.5673 phi) J].
    """
    theta_t = toe_angle_rad(filling, speed_fraction, checked=checked)
    slope = (0.3386 + 0.1041 * speed_fraction) + (1.54 - 2.5673 * speed_fraction) * filling
    return 0.5 * math.pi - (theta_t - 0.5 * math.pi) * slope


def _check_below_centrifuging(filling, speed_fraction):
    if not _is_number(filling, speed_fraction):
        return
    j, phi = np.broadcast_arrays(_numbers(filling), _numbers(speed_fraction))
    bad = (phi >= 0.35 * (3.364 - j)).ravel()
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise InputError(
            f"speed_fraction must be below 0.35 (3.364 - filling), the fraction of critical "
            f"speed at which Morrell's charge centrifuges completely; entry {i} has "
            f"speed_fraction {phi.ravel()[i]} at filling {j.ravel()[i]}"
        )


class ChargeGeometry(NamedTuple):
    """Morrell's (1996) continuum charge shape for one mill, filling and speed.

    Angles in rad, radii in m, times in s. ``inner_radius_m`` is r_i, the radius of the
    charge's inner surface; ``z`` places the zero-velocity radius at z r_i; ``beta`` is the
    fraction of a charge element's cycle spent in the charge (not in free fall).
    """

    toe_angle_rad: object
    shoulder_angle_rad: object
    mean_radius_m: object
    free_fall_time_s: object
    circulation_time_s: object
    beta: object
    inner_radius_m: object
    z: object


def morrell_charge_geometry(diameter_m, filling, speed_fraction,
                            *, checked: bool = True) -> ChargeGeometry:
    """Charge shape of Morrell's C model (Morrell 1996 Part 1; Napier-Munn et al. 1996, ch. 9).

    Parameters
    ----------
    diameter_m: mill diameter inside liners D (m), > 0.
    filling: J, fraction of the mill volume taken by the charge (rock, balls and the slurry
        in their voids; the voids counted as charge), in [0, 1).
    speed_fraction: phi, fraction of critical speed, in (0, 1) and below
        0.35 (3.364 - J).

    Equations (r_m = D / 2, N_m = phi N_c in rev/s, angular span of the charge
    s = 2 pi - theta_T + theta_S):

        r_bar = (r_m / 2) (1 + sqrt(1 - 2 pi J / s))         mean radial position
        t_f   = sqrt(2 r_bar (sin theta_S - sin theta_T) / g)  free-fall time
        t_c   = s / (2 pi N_bar), N_bar = N_m / 2              time in the charge
        beta  = t_c / (t_f + t_c)
        r_i   = r_m sqrt(1 - 2 pi beta J / s)                  inner surface radius
        z     = (1 - J)^0.4532
    """
    if checked:
        check.positive(diameter_m, "diameter_m", "m")
    theta_t = toe_angle_rad(filling, speed_fraction, checked=checked)
    theta_s = shoulder_angle_rad(filling, speed_fraction, checked=checked)
    r_m = 0.5 * diameter_m
    n_m = speed_fraction * critical_speed_rev_s(diameter_m, checked=checked)
    span = 2.0 * math.pi - theta_t + theta_s
    lift = sin(theta_s) - sin(theta_t)
    crescent = 1.0 - 2.0 * math.pi * filling / span
    _check_charge_shape(filling, speed_fraction, span, lift, crescent)
    r_bar = 0.5 * r_m * (1.0 + sqrt(crescent))
    t_f = sqrt(2.0 * r_bar * lift / GRAVITY_M_S2)
    t_c = span / (2.0 * math.pi * (0.5 * n_m))
    beta = t_c / (t_f + t_c)
    r_i = r_m * sqrt(1.0 - 2.0 * math.pi * beta * filling / span)
    z = (1.0 - filling) ** _Z_EXPONENT
    return ChargeGeometry(theta_t, theta_s, r_bar, t_f, t_c, beta, r_i, z)


def _check_charge_shape(filling, speed_fraction, span, lift, crescent):
    """Raise if Morrell's fitted angles no longer describe a crescent (numbers only)."""
    if not _is_number(filling, speed_fraction, span, lift, crescent):
        return
    j, phi, s, h, c = np.broadcast_arrays(_numbers(filling), _numbers(speed_fraction),
                                          _numbers(span), _numbers(lift), _numbers(crescent))
    bad = ((s <= 0) | (h <= 0) | (c < 0)).ravel()
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise InputError(
            f"filling {j.ravel()[i]} with speed_fraction {phi.ravel()[i]} (entry {i}) is "
            "outside the domain of Morrell's charge-shape relations (the shoulder must lie "
            "above the toe and the charge must fit inside the mill: "
            f"sin(theta_S) - sin(theta_T) = {h.ravel()[i]:.4g}, "
            f"1 - 2 pi J / (2 pi - theta_T + theta_S) = {c.ravel()[i]:.4g})"
        )


def morrell_filling_limit(speed_fraction, *, tol: float = 1e-6) -> float:
    """Largest filling J at which Morrell's charge-shape relations hold at speed ``phi``.

    The domain of :func:`morrell_charge_geometry` (numbers only): below complete
    centrifuging (phi < 0.35 (3.364 - J)), the shoulder above the toe and the charge fitting
    inside the mill (the crescent term 1 - 2 pi J / (2 pi - theta_T + theta_S) >= 0).  At each
    speed the fillings where these hold form one interval (0, J_lim(phi)); J_lim does not
    depend on the mill's size.  Found by bisection to ``tol``; about 0.44 at 35 % of critical,
    0.55 at 50 %, 0.80 at 75 %, 0.65 at 95 % (0 when no filling is inside, e.g. phi >= 1).
    Beyond J_lim the symbolic power of the mill model is NaN (square roots of negative
    numbers), which is what solvers report as "Invalid_Number_Detected".
    """
    phi = float(speed_fraction)
    if not (0.0 < phi < 1.0) or not math.isfinite(phi):
        return 0.0

    def holds(j):
        try:
            morrell_charge_geometry(1.0, j, phi)
        except InputError:
            return False
        return True

    lo, hi = 0.0, 1.0 - 1e-12
    if not holds(1e-9):
        return 0.0
    if holds(hi):
        return hi
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        if holds(mid):
            lo = mid
        else:
            hi = mid
    return lo


def _one_minus_z_over_filling(filling):
    """(1 - z) / J with z = (1 - J)^0.4532, finite and smooth down to J = 0.

    For J > 1e-8: -expm1(p log1p(-J)) / J (no cancellation); below, the Taylor series
    p + p (1 - p) J / 2 + p (1 - p) (2 - p) J^2 / 6, whose truncation error (~J^3) is far
    below rounding there, so value and derivatives agree across the switch.
    """
    p = _Z_EXPONENT
    large = filling > _SMALL_FILLING
    j_safe = where(large, filling, 0.5)
    direct = -expm1(p * log1p(-j_safe)) / j_safe
    series = p + 0.5 * p * (1.0 - p) * filling + p * (1.0 - p) * (2.0 - p) / 6.0 * filling**2
    return where(large, direct, series)


def _depth_over_filling(r_m, beta, span, filling):
    """(r_m - r_i) / J = r_m c / (1 + sqrt(1 - c J)), c = 2 pi beta / s: finite at J = 0."""
    c = 2.0 * math.pi * beta / span
    return r_m * c / (1.0 + sqrt(1.0 - c * filling))


# ----------------------------------------------------------------------------------------
# slurry pool of a grate-discharge mill
# ----------------------------------------------------------------------------------------

#: Smoothing (in the ratio water / voids) of the void-filling cap U = min(ratio, 1).
VOID_FILL_SMOOTHING = 1e-3
#: Volume guard (m3) of the ratio water / voids at an empty mill.
POOL_VOLUME_GUARD_M3 = 1e-6


def void_fill_and_pool_m3(water_m3, voids_m3, *, smoothing=VOID_FILL_SMOOTHING,
                          guard_m3=POOL_VOLUME_GUARD_M3, checked: bool = True):
    """Void filling U (-) and slurry pool volume (m3) from the slurry and void volumes.

    The voids of the rock (and ball) bed hold the slurry up to their volume; what is beyond
    forms a pool at the toe of the charge (Morrell 1996 Part 1: the pool between the toe of the
    charge and the toe of the slurry; Latchireddi and Morrell 2003 Part 1 observed it in
    grate-only mills once the charge is saturated).  With r = (V_w + g/2) / (voids + g):

        U    = smooth_min(r, 1)      = 0.5 (r + 1 - sqrt((r - 1)^2 + s^2))
        pool = (voids + g) smooth_max(r - 1, 0) = (voids + g) 0.5 (r - 1 + sqrt((r - 1)^2 + s^2))

    so U voids + pool is the slurry volume exactly (up to the guard g = 1e-6 m3), the pool is
    0 to within voids s^2 / (4 (1 - r)) below the onset (1e-6 of the voids at r = 0.75), and
    both are C-infinity in the volumes (s = ``smoothing``, 1e-3 of the ratio).  Numbers or
    CasADi; m3 in, (-, m3) out.
    """
    if checked:
        check.non_negative(voids_m3, "voids_m3", "m3")
        check.positive(smoothing, "smoothing")
        check.positive(guard_m3, "guard_m3", "m3")
    denominator = voids_m3 + guard_m3
    ratio = (water_m3 + 0.5 * guard_m3) / denominator
    excess = sqrt((ratio - 1.0) ** 2 + smoothing**2)
    fill = 0.5 * (ratio + 1.0 - excess)
    pool = denominator * 0.5 * (ratio - 1.0 + excess)
    return fill, pool


def slurry_toe_angle_rad(pool_volume_m3, geometry, diameter_m, length_m):
    """Toe angle of the slurry theta_TO (rad) of a pool of ``pool_volume_m3`` (m3).

    Morrell's (1996) pool term rho_p (sin theta_T - sin theta_TO) integrates the slurry over
    the same annulus as the charge (radii r_i to r_m), from the charge's toe theta_T back to
    the slurry's toe theta_TO (Morrell's overflow mills: theta_TO = 3.395 rad, the trunnion
    level; his grate mills: theta_TO = theta_T, no pool).  A pool of volume V in that annulus
    of belly length L spans the angle x = 2 V / (L (r_m^2 - r_i^2)); we cap it smoothly at the
    top of the mill, theta_TO >= pi / 2:

        theta_TO = theta_T - d tanh(x / d),   d = theta_T - pi / 2,

    our closure of the geometry (the pool's volume is what the mill model knows).  It is
    theta_T at V = 0, differs from theta_T - x by less than x^3 / (3 d^2) (1.9 % of x on the
    fitted LKAB case, x = 0.57 rad, d = 2.38 rad), is smooth, and stays finite at an empty
    mill (r_i -> r_m; the annulus area carries a guard of 1e-4 r_m^2, 1.8e-4 of its LKAB
    value).
    ``geometry``: :func:`morrell_charge_geometry` of the charge.
    """
    r_m = 0.5 * diameter_m
    r_i = geometry.inner_radius_m
    # the guard (1e-4 of r_m^2, a charge of J ~ 1e-4) keeps the span finite and its
    # derivatives moderate as the charge empties (r_i -> r_m)
    span = 2.0 * pool_volume_m3 / (length_m * ((r_m - r_i) * (r_m + r_i) + 1e-4 * r_m**2))
    room = geometry.toe_angle_rad - 0.5 * math.pi
    return geometry.toe_angle_rad - room * tanh(span / room)


# ----------------------------------------------------------------------------------------
# Morrell's power
# ----------------------------------------------------------------------------------------

def _lift_term(geometry, charge_density, slurry_pool_density, slurry_pool_toe_angle):
    """rho_c (sin theta_S - sin theta_T) + rho_p (sin theta_T - sin theta_TO)."""
    term = charge_density * (sin(geometry.shoulder_angle_rad) - sin(geometry.toe_angle_rad))
    if slurry_pool_density is not None:
        term = term + slurry_pool_density * (sin(geometry.toe_angle_rad)
                                             - sin(slurry_pool_toe_angle))
    return term


def _cylinder_power_kw(r_m, length_m, n_m, filling, geometry, charge_density, lift_term):
    """Charge-motion power of the cylindrical section (kW), Morrell (1996) Part 1:

        P_t = pi g L N_m r_m / (3 (r_m - z r_i)) [2 r_m^3 - 3 z r_m^2 r_i + r_i^3 (3 z - 2)]
              [rho_c (sin theta_S - sin theta_T) + rho_p (sin theta_T - sin theta_TO)]
            + L rho_c (pi N_m r_m / (r_m - z r_i))^3 [(r_m - z r_i)^4 - r_i^4 (z - 1)^4].

    Written exactly, without the 0/0 of an empty mill: with d = r_m - r_i = J d~ and
    1 - z = J h (both d~ and h finite at J = 0), a = r_m - z r_i = J (d~ + h r_i) and
    u = d / a = d~ / (d~ + h r_i) in (0, 1],

        2 r_m^3 - 3 z r_m^2 r_i + r_i^3 (3 z - 2) = 6 J [d~ (2 r_m + r_i) / 6
                                                        + h r_i (r_m + r_i) / 2] d
        (a^4 - (r_i (1 - z))^4) / a^3 = a (1 - (1 - u)^4),

    so the first term is 2 pi g L N_m r_m u J [...] (lift) and the second
    L rho_c (pi N_m r_m)^3 a (1 - (1 - u)^4).
    """
    r_i = geometry.inner_radius_m
    depth = _depth_over_filling(r_m, geometry.beta,
                                2.0 * math.pi - geometry.toe_angle_rad
                                + geometry.shoulder_angle_rad, filling)
    h = _one_minus_z_over_filling(filling)
    u = depth / (depth + h * r_i)
    a = filling * (depth + h * r_i)
    q = filling * (depth * (2.0 * r_m + r_i) / 6.0 + 0.5 * h * r_i * (r_m + r_i))
    potential = 2.0 * math.pi * GRAVITY_M_S2 * length_m * n_m * r_m * u * q * lift_term
    kinetic = length_m * charge_density * (math.pi * n_m * r_m) ** 3 * a * (1.0 - (1.0 - u) ** 4)
    return potential + kinetic


def _cone_power_kw(r_m, cone_length_m, trunnion_radius_m, n_m, filling, geometry,
                   charge_density, lift_term):
    """Charge-motion power of the two cone ends (kW), Morrell (1996) Part 1:

        P_c = pi g L_d N_m / (3 (r_m - r_t)) [r_m^4 - 4 r_m r_i^3 + 3 r_i^4] (lift term)
            + 2 pi^3 N_m^3 L_d rho_c / (5 (r_m - r_t)) [r_m^5 - 5 r_m r_i^4 + 4 r_i^5],

    L_d the length of one cone end, r_t the trunnion radius (the charge moves with the
    shell in the cones). Both brackets carry the factor (r_m - r_i)^2; they are written
    factored (r_m^4 - 4 r_m r_i^3 + 3 r_i^4 = (r_m - r_i)^2 (r_m^2 + 2 r_m r_i + 3 r_i^2),
    r_m^5 - 5 r_m r_i^4 + 4 r_i^5 = (r_m - r_i)^2 (r_m^3 + 2 r_m^2 r_i + 3 r_m r_i^2
    + 4 r_i^3)) to avoid cancellation near an empty mill.

    Provenance: the printed cone equation was not in the material searched for this work;
    the form above was re-derived from the model's assumptions (charge turning with the
    shell at 2 pi N_m r between r_i and the local cone radius, two cones, the same lift and
    kinetic terms as the cylinder) and is checked against that quadrature in the tests.
    """
    r_i = geometry.inner_radius_m
    span = 2.0 * math.pi - geometry.toe_angle_rad + geometry.shoulder_angle_rad
    d = filling * _depth_over_filling(r_m, geometry.beta, span, filling)
    shell = r_m - trunnion_radius_m
    potential = (math.pi * GRAVITY_M_S2 * cone_length_m * n_m / (3.0 * shell)
                 * d**2 * (r_m**2 + 2.0 * r_m * r_i + 3.0 * r_i**2) * lift_term)
    kinetic = (2.0 * math.pi**3 * n_m**3 * cone_length_m * charge_density / (5.0 * shell)
               * d**2 * (r_m**3 + 2.0 * r_m**2 * r_i + 3.0 * r_m * r_i**2 + 4.0 * r_i**3))
    return potential + kinetic


def morrell_c_net_power_kw(diameter_m, length_m, filling, speed_fraction, charge_density_t_m3,
                           *, k=MORRELL_K, cone_length_m=0.0, trunnion_diameter_m=0.0,
                           slurry_pool_density_t_m3=None, slurry_pool_toe_angle_rad=None,
                           slurry_pool_volume_m3=None, checked: bool = True):
    """Net power draw (kW) of a tumbling mill by Morrell's C model: k (P_t + P_c).

    Net power is gross (motor input) power less the no-load power (Morrell 1996 Part 2:
    gross = no-load + k x charge-motion power, k = 1.26 for industrial mills).

    Parameters
    ----------
    diameter_m: diameter inside liners D (m), > 0.
    length_m: belly (cylinder) length inside liners L (m), > 0.
    filling: J, fraction of the mill volume occupied by the charge (voids included), [0, 1).
    speed_fraction: phi, fraction of critical speed, in (0, 1) and < 0.35 (3.364 - J).
    charge_density_t_m3: rho_c, mass of charge (rock, balls and interstitial slurry) per unit
        charge volume (t/m3), > 0; see :func:`charge_density_t_m3`.
    k: calibration factor, > 0 (1.26 in Morrell 1996; a calibration parameter).
    cone_length_m, trunnion_diameter_m: length of one cone end L_d (m) and trunnion diameter
        inside liners (m) of a cone-ended mill; L_d = 0 (default) is a flat-ended mill. The
        cone term needs r_i > r_t (the charge surface outside the trunnion).
    slurry_pool_density_t_m3, slurry_pool_toe_angle_rad: rho_p and theta_TO of the slurry pool
        at the toe of an overflow mill (both or neither). Grate-discharge mills have no pool
        (theta_TO = theta_T): leave them None.
    slurry_pool_volume_m3: instead of theta_TO, the volume (m3) of a slurry pool in a
        grate-discharge mill (water and fines beyond the charge voids); theta_TO follows from
        :func:`slurry_toe_angle_rad` and the pool's density is ``slurry_pool_density_t_m3``
        (default water, 1 t/m3). The pool lowers the power (sin theta_TO > sin theta_T).

    Returns kW, of the kind of the inputs (numpy or CasADi). Finite and exactly 0 at J = 0.
    """
    if checked:
        check.positive(diameter_m, "diameter_m", "m")
        check.positive(length_m, "length_m", "m")
        _check_filling_and_speed(filling, speed_fraction)
        check.positive(charge_density_t_m3, "charge_density_t_m3", "t/m3")
        check.positive(k, "k")
        check.non_negative(cone_length_m, "cone_length_m", "m")
        check.non_negative(trunnion_diameter_m, "trunnion_diameter_m", "m")
    if slurry_pool_volume_m3 is not None:
        if slurry_pool_toe_angle_rad is not None:
            raise InputError("give slurry_pool_toe_angle_rad (overflow mill) or "
                             "slurry_pool_volume_m3 (grate mill with a pool), not both")
        if checked:
            check.non_negative(slurry_pool_volume_m3, "slurry_pool_volume_m3", "m3")
        if slurry_pool_density_t_m3 is None:
            slurry_pool_density_t_m3 = WATER_DENSITY_T_M3
    elif (slurry_pool_density_t_m3 is None) != (slurry_pool_toe_angle_rad is None):
        raise InputError("slurry_pool_density_t_m3 and slurry_pool_toe_angle_rad go together: "
                         "give both (overflow mill) or neither (grate discharge)")
    if slurry_pool_density_t_m3 is not None:
        if checked:
            check.positive(slurry_pool_density_t_m3, "slurry_pool_density_t_m3", "t/m3")
        if slurry_pool_toe_angle_rad is not None:
            if checked:
                check.finite(slurry_pool_toe_angle_rad, "slurry_pool_toe_angle_rad")

    geometry = morrell_charge_geometry(diameter_m, filling, speed_fraction, checked=checked)
    r_m = 0.5 * diameter_m
    n_m = speed_fraction * critical_speed_rev_s(diameter_m, checked=checked)
    if slurry_pool_volume_m3 is not None:
        slurry_pool_toe_angle_rad = slurry_toe_angle_rad(slurry_pool_volume_m3, geometry,
                                                         diameter_m, length_m)
    lift = _lift_term(geometry, charge_density_t_m3, slurry_pool_density_t_m3,
                      slurry_pool_toe_angle_rad)
    power = _cylinder_power_kw(r_m, length_m, n_m, filling, geometry, charge_density_t_m3, lift)
    if not _is_zero(cone_length_m):
        r_t = 0.5 * trunnion_diameter_m
        _check_trunnion(r_m, r_t, geometry.inner_radius_m)
        power = power + _cone_power_kw(r_m, cone_length_m, r_t, n_m, filling, geometry,
                                       charge_density_t_m3, lift)
    return k * power


def _check_trunnion(r_m, r_t, r_i):
    if not _is_number(r_m, r_t, r_i):
        return
    rm, rt, ri = np.broadcast_arrays(_numbers(r_m), _numbers(r_t), _numbers(r_i))
    if np.any(rt >= rm):
        i = int(np.flatnonzero((rt >= rm).ravel())[0])
        raise InputError(f"trunnion_diameter_m ({2 * rt.ravel()[i]:g} m) must be smaller than "
                         f"diameter_m ({2 * rm.ravel()[i]:g} m)")
    bad = (ri <= rt).ravel()
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise InputError(
            f"filling too high for the cone-end term: the charge's inner radius "
            f"{ri.ravel()[i]:.4g} m (entry {i}) is not outside the trunnion radius "
            f"{rt.ravel()[i]:.4g} m (trunnion_diameter_m / 2)"
        )


def no_load_power_kw(diameter_m, length_m, speed_fraction, *, cone_length_m=0.0):
    """No-load (empty mill) power (kW), Morrell (1996) Part 2 (Napier-Munn et al. 1996, ch. 9):

        P_no-load = 1.68 [D^2.5 phi (0.667 L_d + L)]^0.82,

    D inside liners (m), L belly length (m), L_d length of one cone end (m).
    """
    check.positive(diameter_m, "diameter_m", "m")
    check.positive(length_m, "length_m", "m")
    check.in_range(speed_fraction, "speed_fraction", 0.0, 1.0, open_low=True, open_high=True)
    check.non_negative(cone_length_m, "cone_length_m", "m")
    return 1.68 * (diameter_m**2.5 * speed_fraction * (0.667 * cone_length_m + length_m)) ** 0.82


def morrell_c_gross_power_kw(diameter_m, length_m, filling, speed_fraction, charge_density_t_m3,
                             **options):
    """Gross (motor input) power (kW) = no-load + net, Morrell (1996) Part 2.

    ``options`` are those of :func:`morrell_c_net_power_kw`.
    """
    cone = options.get("cone_length_m", 0.0)
    return (no_load_power_kw(diameter_m, length_m, speed_fraction, cone_length_m=cone)
            + morrell_c_net_power_kw(diameter_m, length_m, filling, speed_fraction,
                                     charge_density_t_m3, **options))


# ----------------------------------------------------------------------------------------
# Austin
# ----------------------------------------------------------------------------------------

AUSTIN_K = 10.6
AUSTIN_A = 1.03
AUSTIN_POROSITY = 0.3
AUSTIN_SOLIDS_MASS_FRACTION = 0.8


def austin_rock_charge_density_t_m3(ore_density_t_m3, *, porosity=AUSTIN_POROSITY,
                                    solids_mass_fraction=AUSTIN_SOLIDS_MASS_FRACTION,
                                    checked: bool = True):
    """Austin's (1990) rock-charge density (1 - eps_B) rho_s / w_c (t/m3).

    The rock mass per unit charge volume (1 - eps_B) rho_s divided by the mass fraction of
    solids in the charge w_c: the mass of rock and slurry per unit charge volume. Austin
    fitted K = 10.6 with eps_B = 0.3 and w_c = 0.8.
    """
    if checked:
        check.positive(ore_density_t_m3, "ore_density_t_m3", "t/m3")
        check.in_range(porosity, "porosity", 0.0, 1.0, open_low=True, open_high=True)
        check.in_range(solids_mass_fraction, "solids_mass_fraction", 0.0, 1.0, open_low=True)
    return (1.0 - porosity) * ore_density_t_m3 / solids_mass_fraction


def austin_net_power_kw(diameter_m, length_m, filling, speed_fraction, charge_density_t_m3, *,
                        ball_filling=0.0, ball_density_t_m3=STEEL_BALL_DENSITY_T_M3,
                        porosity=AUSTIN_POROSITY, K=AUSTIN_K, A=AUSTIN_A, checked: bool = True):
    """Mill power (kW) of a SAG/AG mill cylinder by Austin (1990):

        P = K D^2.5 L (1 - A J) [rho_c J + 0.6 J_B (rho_b - rho_c / (1 - eps_B))]
            phi (1 - 0.1 / 2^(9 - 10 phi)),

    which is Austin's (1 - eps_B)(rho_s / w_c) J + 0.6 J_B (rho_b - rho_s / w_c) with his
    rock-charge density rho_c = (1 - eps_B) rho_s / w_c (:func:`austin_rock_charge_density_t_m3`).

    Austin fitted K = 10.6 to measured mill power (there is no separate no-load term; Doll
    (2016) and the IMPC 2024 review read it as power at the pinion), so it compares with
    Morrell's gross power rather than his net. No cone-end factor is applied.

    Parameters
    ----------
    diameter_m, length_m: inside-liner diameter and belly length (m), > 0.
    filling: J, fraction of mill volume taken by the charge, in [0, 1 / A).
    speed_fraction: phi, fraction of critical speed, in (0, 1).
    charge_density_t_m3: rho_c as above (t/m3), > 0.
    ball_filling: J_B, fraction of mill volume taken by balls (0 for an AG mill), <= J.
    ball_density_t_m3, porosity: rho_b (7.8) and eps_B (0.3) of the ball term.
    K, A: Austin's constants (10.6, 1.03), > 0.
    """
    if checked:
        check.positive(diameter_m, "diameter_m", "m")
        check.positive(length_m, "length_m", "m")
        check.positive(K, "K")
        check.positive(A, "A")
        _check_filling_and_speed(filling, speed_fraction)
    if _is_number(filling, A) and np.any(_numbers(filling) * _numbers(A) >= 1.0):
        raise InputError(f"filling must be below 1 / A = {1.0 / float(np.max(_numbers(A))):.4g} "
                         "(Austin's (1 - A J) factor)")
    if checked:
        check.positive(charge_density_t_m3, "charge_density_t_m3", "t/m3")
        check.non_negative(ball_filling, "ball_filling")
        check.positive(ball_density_t_m3, "ball_density_t_m3", "t/m3")
        check.in_range(porosity, "porosity", 0.0, 1.0, open_low=True, open_high=True)
    _check_ball_filling(ball_filling, filling)

    speed_factor = speed_fraction * (1.0 - 0.1 * exp(-(9.0 - 10.0 * speed_fraction)
                                                     * math.log(2.0)))
    mass_term = charge_density_t_m3 * filling
    if not _is_zero(ball_filling):
        mass_term = mass_term + 0.6 * ball_filling * (ball_density_t_m3
                                                      - charge_density_t_m3 / (1.0 - porosity))
    return K * diameter_m**2.5 * length_m * (1.0 - A * filling) * mass_term * speed_factor


def _check_ball_filling(ball_filling, filling):
    if _is_number(ball_filling, filling):
        jb, j = np.broadcast_arrays(_numbers(ball_filling), _numbers(filling))
        if np.any(jb > j):
            raise InputError("ball_filling must not exceed filling (balls are part of the charge)")


# ----------------------------------------------------------------------------------------
# charge density
# ----------------------------------------------------------------------------------------

def blend_density_t_m3(densities_t_m3, *, volume_fractions=None, mass_fractions=None):
    """Density (t/m3) of a mix of ore components from their SGs.

    Volumetric mix sum_c phi_c rho_c, or from mass fractions 1 / sum_c (w_c / rho_c); give
    exactly one kind of fraction (each must sum to 1). Vectors over components, numpy or
    CasADi.
    """
    check.positive(densities_t_m3, "densities_t_m3", "t/m3")
    if (volume_fractions is None) == (mass_fractions is None):
        raise InputError("give exactly one of volume_fractions and mass_fractions")
    fractions = volume_fractions if volume_fractions is not None else mass_fractions
    name = "volume_fractions" if volume_fractions is not None else "mass_fractions"
    if not is_casadi(fractions):
        check.fractions_sum_to_one(fractions, name)
    if length(fractions) != length(densities_t_m3):
        raise InputError(f"{name} and densities_t_m3 need one entry per component; got "
                         f"{length(fractions)} and {length(densities_t_m3)}")
    if volume_fractions is not None:
        return total(volume_fractions * densities_t_m3)
    return 1.0 / total(mass_fractions / densities_t_m3)


def slurry_density_t_m3(solids_density_t_m3, solids_mass_fraction):
    """Density (t/m3) of a water slurry: 1 / (w / rho_s + (1 - w) / rho_water)."""
    check.positive(solids_density_t_m3, "solids_density_t_m3", "t/m3")
    check.fraction(solids_mass_fraction, "solids_mass_fraction")
    return 1.0 / (solids_mass_fraction / solids_density_t_m3
                  + (1.0 - solids_mass_fraction) / WATER_DENSITY_T_M3)


def charge_density_t_m3(ore_density_t_m3, *, porosity=0.4, void_slurry_fraction=1.0,
                        slurry_density_t_m3=None, slurry_solids_volume_fraction=None,
                        ball_filling=0.0, filling=None,
                        ball_density_t_m3=STEEL_BALL_DENSITY_T_M3, checked: bool = True):
    """Density of the mill charge (t/m3): rock, balls and the slurry in their voids.

    Morrell (1996) Part 1 (Napier-Munn et al. 1996, ch. 9):

        rho_c = [J_t rho_o (1 - E + E U S) + J_B (rho_b - rho_o) (1 - E)
                 + J_t E U (1 - S)] / J_t,

    E the porosity of the rock/ball bed, U the fraction of its voids filled with slurry, S
    the volume fraction of solids in that slurry (solids of the ore's density in water).
    Equivalently rho_c = (1 - E) [(1 - J_B / J_t) rho_o + (J_B / J_t) rho_b] + E U rho_p
    with rho_p = S rho_o + (1 - S) the slurry density; give either rho_p directly
    (``slurry_density_t_m3``) or S (``slurry_solids_volume_fraction``).

    Parameters
    ----------
    ore_density_t_m3: rho_o, SG of the rock (for several components, the volumetric mix of
        their SGs in the mill: :func:`blend_density_t_m3`), > 0.
    porosity: E, in (0, 1); 0.4 by default (Morrell).
    void_slurry_fraction: U, in [0, 1]; 1 = voids full of slurry.
    slurry_density_t_m3 / slurry_solids_volume_fraction: rho_p (> 0) or S (in [0, 1]).
    ball_filling, filling: J_B and J_t (fractions of mill volume), needed only for a SAG or
        ball mill (J_B > 0); 0 <= J_B <= J_t.
    ball_density_t_m3: rho_b, 7.8 for steel.
    """
    if checked:
        check.positive(ore_density_t_m3, "ore_density_t_m3", "t/m3")
        check.in_range(porosity, "porosity", 0.0, 1.0, open_low=True, open_high=True)
        check.fraction(void_slurry_fraction, "void_slurry_fraction")
    if (slurry_density_t_m3 is None) == (slurry_solids_volume_fraction is None):
        raise InputError("give exactly one of slurry_density_t_m3 and "
                         "slurry_solids_volume_fraction")
    if slurry_density_t_m3 is not None:
        if checked:
            check.positive(slurry_density_t_m3, "slurry_density_t_m3", "t/m3")
        rho_p = slurry_density_t_m3
    else:
        if checked:
            check.fraction(slurry_solids_volume_fraction, "slurry_solids_volume_fraction")
        rho_p = (slurry_solids_volume_fraction * ore_density_t_m3
                 + (1.0 - slurry_solids_volume_fraction) * WATER_DENSITY_T_M3)
    density = (1.0 - porosity) * ore_density_t_m3 + porosity * void_slurry_fraction * rho_p
    if checked:
        check.non_negative(ball_filling, "ball_filling")
    if not _is_zero(ball_filling):
        if filling is None:
            raise InputError("filling (J_t) is needed with a non-zero ball_filling")
        if checked:
            check.in_range(filling, "filling", 0.0, 1.0, open_low=True, open_high=True)
            check.positive(ball_density_t_m3, "ball_density_t_m3", "t/m3")
        _check_ball_filling(ball_filling, filling)
        density = density + (1.0 - porosity) * (ball_filling / filling) * (
            ball_density_t_m3 - ore_density_t_m3)
    return density


# ----------------------------------------------------------------------------------------
# interchangeable sub-model interface
# ----------------------------------------------------------------------------------------

@dataclass(frozen=True)
class MillDimensions:
    """Inside-liner dimensions of a mill (m). ``cone_length_m`` is one cone end's length."""

    diameter_m: float
    belly_length_m: float
    cone_length_m: float = 0.0
    trunnion_diameter_m: float = 0.0

    def __post_init__(self):
        check.positive(self.diameter_m, "diameter_m", "m")
        check.positive(self.belly_length_m, "belly_length_m", "m")
        check.non_negative(self.cone_length_m, "cone_length_m", "m")
        check.non_negative(self.trunnion_diameter_m, "trunnion_diameter_m", "m")
        if self.trunnion_diameter_m >= self.diameter_m:
            raise InputError(f"trunnion_diameter_m ({self.trunnion_diameter_m:g} m) must be "
                             f"smaller than diameter_m ({self.diameter_m:g} m)")

    @property
    def volume_m3(self) -> float:
        """Inside volume of the cylinder (m3); the cones are not included."""
        return math.pi * 0.25 * self.diameter_m**2 * self.belly_length_m


LKAB_KA2 = MillDimensions(diameter_m=6.3, belly_length_m=5.3)
"""LKAB Kiruna KA2 AG mill, GTMMS III Table 2: 6.3 m inside liners, 5.3 m belly, flat ends
(cone angle 0); runs at 75.1 % of critical (12.7 rpm) with 4300 kW installed."""


class PowerModel(ABC):
    """Net power draw sub-model of one mill: ``net_power_kw(J, phi, rho_c)``.

    Subclasses hold the mill dimensions and their model constants; the mill model calls
    :meth:`net_power_kw` with numbers or CasADi expressions of filling, speed and density.
    """

    name: str = ""

    def __init__(self, mill: MillDimensions):
        if not isinstance(mill, MillDimensions):
            raise InputError(f"mill must be a MillDimensions, got {type(mill).__name__}")
        self.mill = mill

    #: whether the model has a slurry-pool term (``slurry_pool_volume_m3`` of net_power_kw)
    takes_slurry_pool: bool = False

    @abstractmethod
    def net_power_kw(self, filling, speed_fraction, charge_density_t_m3, **pool):
        """Net power (kW) at filling J, speed fraction phi and charge density (t/m3).

        ``pool``: ``slurry_pool_volume_m3`` and ``slurry_pool_density_t_m3`` of a slurry pool
        (only models with :attr:`takes_slurry_pool`).
        """

    def gross_power_kw(self, filling, speed_fraction, charge_density_t_m3, **pool):
        """Motor input power (kW); models without a no-load term return the net power."""
        return self.net_power_kw(filling, speed_fraction, charge_density_t_m3, **pool)

    def _no_pool(self, pool):
        if any(v is not None for v in pool.values()):
            raise InputError(f"the {self.name} power model has no slurry-pool term")

    def filling_limit(self, speed_fraction) -> float:
        """Largest filling J at which the model is defined at ``speed_fraction`` (numbers).

        The base class has no charge-shape domain: J < 1.  Solvers keep the charge below
        it (see :mod:`gtmms_casadi.steady_state`) and name it when a mill overloads.
        """
        return 1.0

    def domain_description(self, speed_fraction) -> str:
        """The filling domain at ``speed_fraction`` in words (for error messages)."""
        return f"the power model holds to J < {self.filling_limit(speed_fraction):.3g}"

    def filling_at_peak_power(self, speed_fraction, charge_density_t_m3, *, low=0.05,
                              high=0.7) -> float:
        """Filling J in (low, high) where the net power peaks (numbers only).

        The first maximum along J: dP/dJ (exact, from CasADi) is scanned on a grid and its
        first + to - sign change refined by Brent's method. Points where the model is not
        defined (NaN, e.g. beyond Morrell's charge-shape domain) are skipped. Raises
        :class:`InputError` if there is no interior maximum in (low, high).
        """
        from scipy.optimize import brentq

        if not _is_number(speed_fraction, charge_density_t_m3):
            raise InputError("filling_at_peak_power needs numeric speed_fraction and density")
        check.in_range(low, "low", 0.0, 1.0, open_high=True)
        check.in_range(high, "high", low, 1.0, open_low=True, open_high=True)
        j = ca.SX.sym("J")
        slope = ca.Function("dPdJ", [j], [ca.jacobian(
            self.net_power_kw(j, float(speed_fraction), float(charge_density_t_m3)), j)])

        def dp(x):
            return float(slope(x))

        grid = np.linspace(low, high, 141)
        values = np.array([dp(x) for x in grid])
        for i in range(grid.size - 1):
            if values[i] > 0.0 > values[i + 1]:
                return brentq(dp, grid[i], grid[i + 1], xtol=1e-12, rtol=1e-12)
        raise InputError(f"net power has no maximum vs filling in ({low}, {high}) at "
                         f"speed_fraction {speed_fraction}")


class MorrellCPower(PowerModel):
    """Morrell's (1996) C model, :func:`morrell_c_net_power_kw`, for one mill."""

    name = "morrell"

    def __init__(self, mill: MillDimensions, *, k=MORRELL_K, slurry_pool_density_t_m3=None,
                 slurry_pool_toe_angle_rad=None):
        super().__init__(mill)
        check.positive(k, "k")
        self.k = k
        self.slurry_pool_density_t_m3 = slurry_pool_density_t_m3
        self.slurry_pool_toe_angle_rad = slurry_pool_toe_angle_rad

    takes_slurry_pool = True

    def net_power_kw(self, filling, speed_fraction, charge_density_t_m3, *,
                     slurry_pool_volume_m3=None, slurry_pool_density_t_m3=None,
                     checked: bool = True):
        """Net power (kW); with ``slurry_pool_volume_m3`` the pool of a grate mill (the
        slurry toe angle from :func:`slurry_toe_angle_rad`; density default water)."""
        m = self.mill
        if slurry_pool_volume_m3 is not None:
            if self.slurry_pool_toe_angle_rad is not None:
                raise InputError("this MorrellCPower has an overflow pool (toe angle given); "
                                 "a grate-mill pool volume cannot be added")
            pool = dict(slurry_pool_volume_m3=slurry_pool_volume_m3,
                        slurry_pool_density_t_m3=slurry_pool_density_t_m3)
        else:
            pool = dict(slurry_pool_density_t_m3=self.slurry_pool_density_t_m3,
                        slurry_pool_toe_angle_rad=self.slurry_pool_toe_angle_rad)
        return morrell_c_net_power_kw(
            m.diameter_m, m.belly_length_m, filling, speed_fraction, charge_density_t_m3,
            k=self.k, cone_length_m=m.cone_length_m, trunnion_diameter_m=m.trunnion_diameter_m,
            checked=checked, **pool)

    def no_load_power_kw(self, speed_fraction):
        m = self.mill
        return no_load_power_kw(m.diameter_m, m.belly_length_m, speed_fraction,
                                cone_length_m=m.cone_length_m)

    def gross_power_kw(self, filling, speed_fraction, charge_density_t_m3, **pool):
        return (self.no_load_power_kw(speed_fraction)
                + self.net_power_kw(filling, speed_fraction, charge_density_t_m3, **pool))

    def filling_limit(self, speed_fraction) -> float:
        """:func:`morrell_filling_limit` (cached per speed): the charge-shape domain."""
        key = round(float(speed_fraction), 12)
        cache = self.__dict__.setdefault("_filling_limits", {})
        if key not in cache:
            cache[key] = morrell_filling_limit(key)
        return cache[key]

    def domain_description(self, speed_fraction) -> str:
        limit = self.filling_limit(speed_fraction)
        return (f"Morrell's (1996) charge shape holds to J = {limit:.3f} at "
                f"{100 * float(speed_fraction):.1f} % of critical speed")


class AustinPower(PowerModel):
    """Austin's (1990) SAG/AG mill equation, :func:`austin_net_power_kw`, for one mill."""

    name = "austin"

    def __init__(self, mill: MillDimensions, *, K=AUSTIN_K, A=AUSTIN_A, ball_filling=0.0,
                 ball_density_t_m3=STEEL_BALL_DENSITY_T_M3, porosity=AUSTIN_POROSITY):
        super().__init__(mill)
        check.positive(K, "K")
        check.positive(A, "A")
        self.K, self.A = K, A
        self.ball_filling = ball_filling
        self.ball_density_t_m3 = ball_density_t_m3
        self.porosity = porosity

    def net_power_kw(self, filling, speed_fraction, charge_density_t_m3, *,
                     checked: bool = True, **pool):
        self._no_pool(pool)
        m = self.mill
        return austin_net_power_kw(
            m.diameter_m, m.belly_length_m, filling, speed_fraction, charge_density_t_m3,
            ball_filling=self.ball_filling, ball_density_t_m3=self.ball_density_t_m3,
            porosity=self.porosity, K=self.K, A=self.A, checked=checked)

    def filling_limit(self, speed_fraction) -> float:
        """J < 1 / A: Austin's (1 - A J) factor (power falls to zero there)."""
        return (1.0 - 1e-9) / self.A

    def domain_description(self, speed_fraction) -> str:
        return f"Austin's (1990) equation holds to J < 1 / A = {1.0 / self.A:.3f}"


POWER_MODELS = {MorrellCPower.name: MorrellCPower, AustinPower.name: AustinPower}


def make_power_model(name: str, mill: MillDimensions, **options) -> PowerModel:
    """The power sub-model called ``name`` ("morrell" or "austin") for ``mill``."""
    try:
        cls = POWER_MODELS[name]
    except KeyError:
        raise InputError(f"power model must be one of {sorted(POWER_MODELS)}, got {name!r}") \
            from None
    return cls(mill, **options)


def net_power_kw(model: str, mill: MillDimensions, filling, speed_fraction, charge_density_t_m3,
                 **options):
    """Net power (kW) of ``mill`` by the model called ``model``; see :func:`make_power_model`."""
    return make_power_model(model, mill, **options).net_power_kw(filling, speed_fraction,
                                                                 charge_density_t_m3)
