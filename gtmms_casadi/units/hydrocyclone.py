"""Hydrocyclone by Plitt's model (unit kind ``hydrocyclone_plitt``).

Plitt, L. R. (1976), "A mathematical model of the hydrocyclone classifier", CIM Bulletin
(Canadian Institute of Mining and Metallurgy), December 1976 [author, title, journal and
month confirmed from the DPSIM model reference "Plitt Original Hydrocyclone"; volume 69,
issue 776, pages 114-123 are the usual citation but not confirmed against a bibliographic
record], in the form revised by Flintoff, B. C., Plitt, L. R. and Turak, A. A. (1987),
"Cyclone modelling: a review of present technology", CIM Bulletin [not confirmed: no source
for this paper was found; authors, title, year, volume 80, issue 905 and pages 39-50 are as
written from memory]; in metric units (lengths in cm, slurry flow in L/min per cyclone,
pressure in kPa; F1-F4 are the calibration factors of the revised form, 1 for the published
fit):

    d50c = F1 39.7 Dc^0.46 Di^0.6 Do^1.21 mu^0.5 exp(0.063 C)
               / (Du^0.71 h^0.38 Q^0.45 ((rho_s - rho_l) / 1.6)^0.5)          (um)    (P1)
    P    = F2 1.88 Q^1.78 exp(0.0055 C) / (Dc^0.37 Di^0.94 h^0.28 (Du^2 + Do^2)^0.87)
                                                                               (kPa)   (P2)
    S    = F3 1.9 (Du/Do)^3.31 h^0.54 (Du^2 + Do^2)^0.36 exp(0.0054 C) / (H^0.24 Dc^1.11)
                                                                                       (P3)
    m    = F4 1.94 exp(-1.58 S / (1 + S)) (Dc^2 h / Q)^0.15                            (P4)

Dc cyclone, Di inlet, Do vortex finder, Du apex (spigot) diameters and h the free vortex
height (bottom of the vortex finder to the top of the apex), all cm; Q the feed slurry flow
per cyclone (L/min); C the feed solids concentration (% by volume); rho_s, rho_l the solid and
liquid densities (t/m3); mu the liquid viscosity (cP; 1 for water); H = P / (9.81 rho_p) the
feed head in m of pulp (rho_p the feed pulp density, t/m3); S the volumetric flow split
underflow / overflow.  The "/ 1.6" and the constant 39.7 are as in the statement we
followed (not confirmed against Plitt's paper; 39.7 sqrt(1.6) = 50.2 is the constant quoted
when the density term is written (rho_s - 1)^0.5 alone); the exponent 0.5 of the density
term is the Stokes-regime value.

Provenance: we had no copy of either paper.  (P1) (written as 50.21 (rho_s - 1)^-0.5, without
the viscosity factor; 39.7 sqrt(1.6) = 50.22), (P2), (P3) (with H = P / (9.81 rho_p)) and
(P4) (with S / (1 + S) in the exponential), with Q in L/min and lengths in cm, agree term by
term with their statement in a public collection of mineral-processing worksheet functions
(A. Ghasemi, "mineral-processing-functions" on GitHub: Docs/PlittD50.md, PlittP.md,
PlittS.md, PlittM.md), which is a secondary statement, not the published paper: no
published statement of the equations was reached, so the constants 39.7, 1.88, 1.9, 1.94
and their exponents are not confirmed against Plitt (1976) or Flintoff et al. (1987).  Other
secondary statements of (P1) are reported (by third-party notes, not seen by us) to use
50.5 (rho_s - 1)^-0.5 in the same units, 0.6 % above 50.2.  The viscosity factor mu^0.5
(1 for water) is not confirmed by any source found; one open reimplementation of MODSIM's
Plitt model uses (mu / 0.001 Pa s)^0.35 instead, credited to Kawatra et al. (1996), not to
Plitt.  Each constant appears literally in the function of its equation below, with a
calibration factor in front.

Partition (Plitt's Rosin-Rammler form), corrected, to the underflow:

    Yc(d) = 1 - exp(-ln 2 (d / d50c)^m)                                                (P5)

and actual, with the bypass equal to the water recovery to the underflow Rf (Kelsall's
assumption, which Plitt's model keeps):  Y(d) = Rf + (1 - Rf) Yc(d).                   (P6)

Rf follows from the volume balance of the flow split, our reading of how (P3) closes the
model (Plitt's S is a *slurry* volume split): the underflow slurry is Rv Q with
Rv = S / (1 + S), and it holds Rf of the water and sum_i Y_i V_i of the solids volume V_i by
class, so Rv Q = Rf Q + (1 - Rf) A with A = sum_i Yc_i V_i:

    Rf = (Rv Q - A) / (Q - A)                                                          (P7)

linear in the partition, closed form, smooth.  Rf < 0 means the apex cannot carry the solids
the classification sends to it (roping; outside the correlation's domain): numbers raise,
symbols are left to the solver's bounds.

Several components: (P1) is applied per component with its own density, which is how the
density term acts in multi-component simulators (a dense mineral cuts finer); C, Q and rho_p
are the whole feed's.  ``n_cyclones`` in parallel share the feed equally.

Trends the published correlation fixes (``tests/test_units_hydrocyclone.py``): d50c grows with
the solids concentration (exp(0.063 C)) and with the vortex finder, falls with flow
(Q^-0.45) and so with pressure (P ~ Q^1.78 at fixed geometry: d50c ~ P^-0.253) and with a
larger apex; a denser mineral cuts finer ((rho_s - 1)^-0.5).

Not implemented here: Nageswararao's model (Nageswararao 1978, PhD thesis, University of
Queensland [not confirmed]; Napier-Munn et al. 1996 [chapter not confirmed]): we could not
check its published exponents and constants against a source this session, and would
rather not type them from memory.

Units at this module's interface: sizes mm, flows t/h, densities t/m3, geometry mm (converted
to Plitt's cm inside), pressure kPa.
"""

from __future__ import annotations

import math
from types import SimpleNamespace
from typing import Sequence

import numpy as np

from .. import validation as check
from ..backend import exp, is_casadi
from ..config_reader import unit_bound
from ..errors import InputError
from .stream import Stream

KIND = "hydrocyclone_plitt"
INLETS = ("feed",)
OUTLETS = ("underflow", "overflow")

LN2 = math.log(2.0)
G = 9.81  # m/s2
#: m3/h -> L/min
M3PH_TO_LPM = 1000.0 / 60.0


# ------------------------------------------------------------------ the correlations

def plitt_d50c_um(dc_cm, di_cm, do_cm, du_cm, h_cm, q_lpm, c_vol_percent, rho_s, rho_l=1.0,
                  viscosity_cp=1.0, f1=1.0, *, checked: bool = True):
    """Corrected cut size d50c (um), eq (P1)."""
    for v, name in ((dc_cm, "dc_cm"), (di_cm, "di_cm"), (do_cm, "do_cm"), (du_cm, "du_cm"),
                    (h_cm, "h_cm"), (q_lpm, "q_lpm"), (viscosity_cp, "viscosity_cp"),
                    (f1, "f1")):
        if checked:
            check.positive(v, name)
    if checked:
        check.in_range(c_vol_percent, "c_vol_percent", 0.0, 100.0, open_high=True)
    if not is_casadi(rho_s, rho_l) and float(rho_s) <= float(rho_l):
        raise InputError(f"rho_s ({rho_s} t/m3) must exceed the liquid density rho_l "
                         f"({rho_l} t/m3) for a cyclone to classify it")
    return (f1 * 39.7 * dc_cm**0.46 * di_cm**0.6 * do_cm**1.21 * viscosity_cp**0.5
            * exp(0.063 * c_vol_percent)
            / (du_cm**0.71 * h_cm**0.38 * q_lpm**0.45 * ((rho_s - rho_l) / 1.6)**0.5))


def plitt_pressure_kpa(dc_cm, di_cm, do_cm, du_cm, h_cm, q_lpm, c_vol_percent, f2=1.0,
                       *, checked: bool = True):
    """Feed pressure drop P (kPa), eq (P2)."""
    for v, name in ((dc_cm, "dc_cm"), (di_cm, "di_cm"), (do_cm, "do_cm"), (du_cm, "du_cm"),
                    (h_cm, "h_cm"), (q_lpm, "q_lpm"), (f2, "f2")):
        if checked:
            check.positive(v, name)
    return (f2 * 1.88 * q_lpm**1.78 * exp(0.0055 * c_vol_percent)
            / (dc_cm**0.37 * di_cm**0.94 * h_cm**0.28 * (du_cm**2 + do_cm**2)**0.87))


def plitt_flow_split(dc_cm, do_cm, du_cm, h_cm, c_vol_percent, pressure_kpa, pulp_density,
                     f3=1.0, *, checked: bool = True):
    """Volumetric flow split S = underflow / overflow, eq (P3); H = P / (9.81 rho_p) (m)."""
    for v, name in ((dc_cm, "dc_cm"), (do_cm, "do_cm"), (du_cm, "du_cm"), (h_cm, "h_cm"),
                    (pressure_kpa, "pressure_kpa"), (pulp_density, "pulp_density"), (f3, "f3")):
        if checked:
            check.positive(v, name)
    head_m = pressure_kpa / (G * pulp_density)
    return (f3 * 1.9 * (du_cm / do_cm)**3.31 * h_cm**0.54 * (du_cm**2 + do_cm**2)**0.36
            * exp(0.0054 * c_vol_percent) / (head_m**0.24 * dc_cm**1.11))


def plitt_sharpness(dc_cm, h_cm, q_lpm, split, f4=1.0, *, checked: bool = True):
    """Sharpness m of the corrected partition, eq (P4)."""
    for v, name in ((dc_cm, "dc_cm"), (h_cm, "h_cm"), (q_lpm, "q_lpm"), (f4, "f4")):
        if checked:
            check.positive(v, name)
    if checked:
        check.non_negative(split, "split")
    return f4 * 1.94 * exp(-1.58 * split / (1.0 + split)) * (dc_cm**2 * h_cm / q_lpm)**0.15


def plitt_corrected_partition(d_mm, d50c_mm, m, *, checked: bool = True):
    """Corrected fraction to the underflow, eq (P5): 1 - exp(-ln2 (d / d50c)^m)."""
    if checked:
        check.positive(d_mm, "d_mm", "mm")
        check.positive(d50c_mm, "d50c_mm", "mm")
        check.positive(m, "m")
    return 1.0 - exp(-LN2 * (d_mm / d50c_mm)**m)


# ------------------------------------------------------------------ the unit

def plitt_operating_point(feed: Stream, densities_t_m3: Sequence, *, diameter_mm, inlet_mm,
                          vortex_finder_mm, apex_mm, free_vortex_height_mm, n_cyclones=1,
                          liquid_density_t_m3=1.0, viscosity_cp=1.0, d50_factor=1.0,
                          pressure_factor=1.0, split_factor=1.0, sharpness_factor=1.0,
                          flow_guard_m3ph=0.0, checked: bool = True):
    """Plitt's cut size (per component), pressure, split, sharpness and water recovery.

    Returns a namespace with ``d50c_mm`` (list, one per component), ``pressure_kpa``,
    ``split`` (S), ``rv`` (underflow share of the slurry volume), ``sharpness`` (m),
    ``corrected`` (list of Yc vectors), ``rf`` (water recovery to the underflow, eq P7),
    ``q_lpm`` (per cyclone), ``c_vol_percent``, ``pulp_density``.
    ``flow_guard_m3ph`` (m3/h, default 0) is added to the slurry flow in the correlations
    only, so that they stay finite for an empty feed in a symbolic circuit (the split is a
    fraction of the feed, so mass stays exact).
    """
    rho = list(densities_t_m3)
    if len(rho) != len(feed.components):
        raise InputError(f"densities_t_m3 needs one value per component "
                         f"({len(feed.components)}), got {len(rho)}")
    if checked:
        check.positive(rho, "densities_t_m3", "t/m3")
        check.positive(liquid_density_t_m3, "liquid_density_t_m3", "t/m3")
    if not is_casadi(n_cyclones) and (float(n_cyclones) < 1):
        raise InputError(f"n_cyclones must be >= 1, got {n_cyclones}")
    cm = 0.1
    dc, di, do, du, h = (diameter_mm * cm, inlet_mm * cm, vortex_finder_mm * cm,
                         apex_mm * cm, free_vortex_height_mm * cm)
    vs_by_comp = [s / r for s, r in zip(feed.solids, rho)]          # m3/h by class
    vs = feed.solids_volume_m3ph(rho, checked=checked)
    vw = feed.water / liquid_density_t_m3
    q_m3ph = vs + vw + flow_guard_m3ph
    if not is_casadi(q_m3ph) and float(q_m3ph) <= 0.0:
        raise InputError("hydrocyclone_plitt: the feed is empty (no slurry flow); Plitt's "
                         "correlations need Q > 0")
    q_lpm = q_m3ph * M3PH_TO_LPM / n_cyclones
    c_vol = 100.0 * vs / q_m3ph
    pulp_density = (feed.solids_tph() + feed.water) / q_m3ph
    pressure = plitt_pressure_kpa(dc, di, do, du, h, q_lpm, c_vol, pressure_factor,
                                  checked=checked)
    split = plitt_flow_split(dc, do, du, h, c_vol, pressure, pulp_density, split_factor,
                             checked=checked)
    sharp = plitt_sharpness(dc, h, q_lpm, split, sharpness_factor, checked=checked)
    d50c_mm = [plitt_d50c_um(dc, di, do, du, h, q_lpm, c_vol, r, liquid_density_t_m3,
                             viscosity_cp, d50_factor, checked=checked) / 1000.0 for r in rho]
    lo, hi = float(feed.sizes.sieves[-1]), float(feed.sizes.sieves[0])
    for c, d in zip(feed.components, d50c_mm):
        if not is_casadi(d) and not (lo <= float(d) <= hi):
            raise InputError(
                f"hydrocyclone_plitt: Plitt's cut size d50c = {float(d):.4g} mm of component "
                f"{c!r} is outside the size grid [{lo:.4g}, {hi:.4g}] mm, where the classes "
                f"cannot resolve it; extend the grid (sizes.bottom_mm) or check the geometry")
    x = feed.sizes.representative
    corrected = [plitt_corrected_partition(x, d, sharp, checked=checked) for d in d50c_mm]
    a = 0.0
    for yc, v in zip(corrected, vs_by_comp):
        a = a + _dot(yc, v)
    rv = split / (1.0 + split)
    rf = (rv * q_m3ph - a) / (q_m3ph - a)
    if not is_casadi(rf) and not (0.0 <= float(rf) <= 1.0):
        raise InputError(
            f"hydrocyclone_plitt: the flow split S = {float(split):.4g} sends "
            f"{100 * float(rv):.3g} % of the slurry volume to the underflow, less than the "
            f"classified solids need (water recovery Rf = {float(rf):.3g} < 0: roping); "
            f"enlarge the apex or lower the solids concentration")
    return SimpleNamespace(d50c_mm=d50c_mm, pressure_kpa=pressure, split=split, rv=rv,
                           sharpness=sharp, corrected=corrected, rf=rf, q_lpm=q_lpm,
                           c_vol_percent=c_vol, pulp_density=pulp_density)


def hydrocyclone_plitt(feed: Stream, densities_t_m3: Sequence, *, checked: bool = True,
                       **geometry) -> dict[str, Stream]:
    """Split a stream in a (cluster of) hydrocyclone(s) by Plitt's model.

    ``geometry`` are the keyword arguments of :func:`plitt_operating_point` (diameters in mm,
    n_cyclones, calibration factors).  Returns {"underflow": Stream, "overflow": Stream};
    underflow + overflow = feed per component and class to rounding.
    """
    op = plitt_operating_point(feed, densities_t_m3, checked=checked, **geometry)
    under, over = [], []
    for f, yc in zip(feed.solids, op.corrected):
        y = op.rf + (1.0 - op.rf) * yc
        u = y * f
        under.append(u)
        over.append(f - u)
    w_under = op.rf * feed.water
    return {"underflow": feed.with_flows(under, w_under),
            "overflow": feed.with_flows(over, feed.water - w_under)}


def _dot(a, b):
    """Sum of a_i b_i for numpy vectors or CasADi columns (mixed allowed)."""
    if is_casadi(a, b):
        import casadi as ca

        def col(z):
            return ca.DM(np.asarray(z, dtype=float)) if isinstance(z, np.ndarray) else z
        return ca.dot(col(a), col(b))
    return float(np.dot(np.asarray(a, dtype=float), np.asarray(b, dtype=float)))


# ------------------------------------------------------------------ flowsheet parameters

GEOMETRY_KEYS = ("diameter_mm", "inlet_mm", "vortex_finder_mm", "apex_mm",
                 "free_vortex_height_mm")


def parse_parameters(t, sizes) -> dict:
    """Validate ``[flowsheet.units.<name>]`` of a ``hydrocyclone_plitt`` unit.

    Keys: the geometry (mm) ``diameter_mm``, ``inlet_mm``, ``vortex_finder_mm``, ``apex_mm``,
    ``free_vortex_height_mm``; ``n_cyclones`` (integer >= 1, default 1);
    ``liquid_density_t_m3`` (1), ``viscosity_cp`` (1); calibration factors ``d50_factor``,
    ``pressure_factor``, ``split_factor``, ``sharpness_factor`` (1).  The inlet, vortex finder
    and apex must be narrower than the cyclone.  (The cut size is computed, so it is checked
    against the size grid when the unit is evaluated, not here.)
    """
    from ..errors import ConfigError

    out = {k: t.number(k, low=0.0, open_low=True, unit="mm", **unit_bound("cyclone_mm"))
           for k in GEOMETRY_KEYS}
    for k in ("inlet_mm", "vortex_finder_mm", "apex_mm"):
        if out[k] >= out["diameter_mm"]:
            raise ConfigError(t.key(k), f"must be below diameter_mm ({out['diameter_mm']:g} "
                                        f"mm), got {out[k]:g}")
    out["n_cyclones"] = t.integer("n_cyclones", 1, low=1)
    out["liquid_density_t_m3"] = t.number("liquid_density_t_m3", 1.0, low=0.0, open_low=True,
                                          unit="t/m3", **unit_bound("liquid_density_t_m3"))
    out["viscosity_cp"] = t.number("viscosity_cp", 1.0, low=0.0, open_low=True, unit="cP",
                                   **unit_bound("viscosity_cp"))
    for k in ("d50_factor", "pressure_factor", "split_factor", "sharpness_factor"):
        out[k] = t.number(k, 1.0, low=0.0, open_low=True, **unit_bound("factor"))
    return out
