"""Plausibility warnings on a solved steady state: numbers a mill engineer would question.

Not errors: a steady state can be a correct solution of the model and still describe a mill
nobody runs (the model extrapolates quietly).  :func:`plausibility_warnings` returns them as
sentences, and :meth:`SteadyState.report` lists them under ``"warnings"`` (the command line
prints them on stderr).  The checks and their ranges:

* **Speed above 90 % of critical.**  Tumbling mills run at 65-82 % of critical (AG/SAG
  typically 70-80 %, ball mills 65-80 %; Napier-Munn, Morrell, Morrison and Kojovic 1996,
  *Mineral Comminution Circuits*, JKMRC, ch. 9 and 12); above ~90 % the outer shell of the
  charge centrifuges and Morrell's (1996) charge-shape fits, made at 60-90 % of critical,
  are extrapolated.
* **Charge filling outside 0.15-0.45** (fraction of mill volume, voids included).  AG and
  SAG mills are run at 20-35 % total filling and ball mills at 30-45 % (Napier-Munn et al.
  1996; Morrell 1996 Part 2 fitted his power model to fillings of about 10-50 %); power
  peaks near 45-50 %, beyond which more load draws less power and the mill overloads; below
  15 % the charge gives little grinding and much liner wear.
* **Specific energy outside the typical range of the mill type** (net kWh per t of fresh
  feed; :data:`SPECIFIC_ENERGY_KWH_T`):
  AG/SAG mills (ball filling <= :data:`BALL_MILL_BALL_FILLING`): 3-20 kWh/t.  Primary AG/SAG
  mills in the JKTech SMC Test and Morrell's (2004, "Predicting the specific energy of
  autogenous and semi-autogenous mills from small diameter drill core samples", Minerals
  Engineering 17, 447-451) database draw mostly 4-12 kWh/t; the widened 3-20 covers soft
  ores and coarse transfer sizes (below) and very competent ores at fine transfer sizes
  (above).  Ball mills (ball filling above it): 3-25 kWh/t, the span of Bond's operating
  work indices (about 7-25 kWh/t for most ores, Bond 1961) at the usual size reductions,
  with regrind and fine-grinding duties reaching the top.  A value outside suggests a feed
  rate, power calibration or breakage energy far from any installed mill.
* **Water above the charge voids**: the water hold-up (m3) exceeds the voids of the rock and
  ball bed (porosity x filling x mill volume), so a slurry pool forms at the toe.  Grate
  discharge mills are designed to avoid it (Morrell and Stephenson 1996, whose discharge
  relation assumes no pool; Latchireddi and Morrell 2003); the model's charge density caps
  the void filling at 1, and the pool enters the power (Morrell's pool term,
  ``power.slurry_pool``) and the grate flow (``discharge.pool``) as docs/model.md describes.

Every number in a warning is printed with 3 significant figures (``.3g``) or a fixed number of
decimals for fractions, so that an extreme state (a water hold-up 1e87 times the voids of
an empty charge) reads as "6.11e+87", not as 88 digits.
"""

from __future__ import annotations

import numpy as np

#: Speed (fraction of critical) above which a warning is given.
SPEED_MAX = 0.90
#: Plausible charge filling (fraction of the mill volume, voids included).
FILLING_RANGE = (0.15, 0.45)
#: Ball filling above which the mill is read as a ball mill (SAG mills: 4-18 % balls).
BALL_MILL_BALL_FILLING = 0.20
#: Typical net specific energy (kWh/t of fresh feed) by mill type; see the module docstring.
SPECIFIC_ENERGY_KWH_T = {"AG/SAG": (3.0, 20.0), "ball": (3.0, 25.0)}
#: Water volume over charge voids above which a slurry pool is reported.
VOID_FILL_MAX = 1.0


def packed_charge_t(config) -> tuple[float, float]:
    """(t, t/m3) the most solids the mill can hold, and the density it is reckoned at: the
    mill's volume (``mill.volume_m3`` = pi D^2 L / 4) filled with a packed bed of its
    densest solid (the components' ``density_t_m3``, or the balls' when
    ``mill.ball_filling`` > 0) at the bed porosity ``mill.porosity``.  No charge weighs
    more, whatever its filling: the bound of a hold-up reading or set-point."""
    m = config.mill
    rho = max(c.density_t_m3 for c in config.components.values())
    if m.ball_filling > 0:
        rho = max(rho, m.ball_density_t_m3)
    return m.volume_m3 * (1.0 - m.porosity) * rho, rho


def mill_type_of(ball_filling: float) -> str:
    """"AG/SAG" or "ball" from a ball filling (fraction of the mill volume)."""
    return "ball" if ball_filling > BALL_MILL_BALL_FILLING else "AG/SAG"


def mill_type(model) -> str:
    """"AG/SAG" or "ball" from the configured ball filling."""
    return mill_type_of(model.config.mill.ball_filling)


def water_void_fill(ss) -> float:
    """Water hold-up volume over the voids of the charge bed (> 1: a slurry pool)."""
    m = ss.model
    geom = m.config.mill
    water_m3 = float(np.sum(ss.outputs["water_t"])) / 1.0
    voids = geom.porosity * ss.filling * m.mill_volume_m3
    return water_m3 / voids if voids > 0 else (float("inf") if water_m3 > 0 else 0.0)


def plausibility_warnings(ss) -> list[str]:
    """The plausibility warnings of a solved steady state (module docstring), as sentences."""
    m = ss.model
    out = []
    speed = float(m.layout.inputs.get(ss.u, "speed"))
    if speed > SPEED_MAX:
        out.append(f"speed {100 * speed:.1f} % of critical is above {100 * SPEED_MAX:.0f} %: "
                   f"the charge centrifuges and the charge-shape fits are extrapolated "
                   f"(mills run at 65-82 % of critical)")
    lo, hi = FILLING_RANGE
    J = ss.filling
    if J < lo:
        out.append(f"charge filling {J:.3f} is below {lo:g}: little grinding, much liner wear "
                   f"(AG/SAG mills run at 0.20-0.35, ball mills at 0.30-0.45)")
    elif J > hi:
        out.append(f"charge filling {J:.3f} is above {hi:g}: near or past the power peak, "
                   f"the mill is close to overloading (AG/SAG mills run at 0.20-0.35, ball "
                   f"mills at 0.30-0.45)")
    feed = ss.feed_rate_tph
    if feed > 0:
        kind = mill_type(m)
        e_lo, e_hi = SPECIFIC_ENERGY_KWH_T[kind]
        e = float(ss.outputs["specific_energy_kwh_t"])
        if not e_lo <= e <= e_hi:
            side = "below" if e < e_lo else "above"
            out.append(f"specific energy {e:.3g} kWh/t is {side} the typical {e_lo:g}-{e_hi:g} "
                       f"kWh/t of {kind} mills: check the feed rate, the power calibration and "
                       f"the breakage energies")
    fill = water_void_fill(ss)
    if fill > VOID_FILL_MAX:
        water = float(np.sum(ss.outputs["water_t"]))
        pool = float(ss.outputs.get("pool_volume_m3", 0.0))
        cfg = m.config
        modelled = [what for what, on in (
            ("Morrell's pool term in the power", cfg.power.slurry_pool == "morrell"),
            ("the grate's J_sp", cfg.discharge.get("pool") == "jsp")) if on]
        how = ("modelled by " + " and ".join(modelled)) if modelled else \
            "which neither the power nor the discharge model describes"
        grate = ("; grate mills are designed to avoid it: check the water addition and "
                 "the grate" if cfg.discharge.get("kind") == "grate" else "")
        out.append(f"water hold-up {water:.3g} t is {fill:.3g} times the voids of the charge "
                   f"bed: a slurry pool of {pool:.3g} m3 forms ({how}{grate})")
    return out


def mill_unit_warnings(mills: dict) -> list[str]:
    """Plausibility warnings of a circuit's other mills (their entries of the steady-state
    report's ``mills``, the configuration's own mill first and checked above): the net power
    above the installed, the charge filling outside :data:`FILLING_RANGE` and the specific
    energy per tonne of the circuit's fresh feed outside :data:`SPECIFIC_ENERGY_KWH_T`."""
    out = []
    lo, hi = FILLING_RANGE
    for name, r in list(mills.items())[1:]:
        if r["power_kW"] > r["installed_power_kW"]:
            out.append(f"mill {name!r}: net power {r['power_kW']:.0f} kW is above its installed "
                       f"{r['installed_power_kW']:.0f} kW")
        J = r["filling_fraction"]
        if not lo <= J <= hi:
            out.append(f"mill {name!r}: charge filling {J:.3f} is outside {lo:g}-{hi:g} "
                       f"(AG/SAG mills run at 0.20-0.35, ball mills at 0.30-0.45)")
        e = r["specific_energy_kWh_per_t_fresh_feed"]
        e_lo, e_hi = SPECIFIC_ENERGY_KWH_T[r["type"]]
        if not e_lo <= e <= e_hi:
            out.append(f"mill {name!r}: specific energy {e:.3g} kWh/t of fresh feed is outside "
                       f"the typical {e_lo:g}-{e_hi:g} kWh/t of {r['type']} mills")
    return out
