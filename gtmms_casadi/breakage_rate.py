"""Breakage rates: how much of each size class breaks per hour.

Three sub-models, all returning the *specific* rate s_i (1/h), so that the mass broken per
hour is r_i = s_i m_i (t/h) in the population balance (docs/model.md):

* **energy-based** (GTMMS II/III: the DEM energy replaces the selection function): the mass
  broken per hour is the power a class absorbs divided by the specific energy of one
  breakage event, times a breakage efficiency,

      r_i = eta * P_i / E_i    (t/h = kW / (kWh/t)),

  with P_i the power absorbed by class i (kW) and E_i its specific energy per event (kWh/t).
  :func:`energy_based_rate` takes P_i directly; :func:`energy_based_specific_rate` writes
  s_i = r_i / m_i in closed form when P_i is a share of the component's power proportional
  to w_i m_i (see :mod:`gtmms_casadi.energy_distribution`), so an empty mill gives a finite
  rate, not 0/0;
* **Austin's selection function** (Austin, Klimpel and Luckie 1984, "Process Engineering of
  Size Reduction: Ball Milling", eq for S_i with abnormal breakage):
  s_i = a (x_i / 1 mm)^alpha / (1 + (x_i / mu)^Lambda);
* **constant rates** s_i given per class (batch tests, exact reference cases).

The sink class never breaks: its rate is 0 in every sub-model.
"""

from __future__ import annotations

import numpy as np

from . import validation as check
from .backend import concat, exp, is_casadi, length, log, total
from .errors import InputError


def energy_based_rate(power_kw, specific_energy_kwh_t, efficiency=1.0):
    """Mass broken per hour r = eta * P / E (t/h), elementwise over classes.

    power_kw: power absorbed by each class (kW, >= 0).
    specific_energy_kwh_t: specific energy per breakage event (kWh/t, > 0).
    efficiency: breakage efficiency eta (dimensionless, > 0): the fraction of absorbed
        energy that goes into breakage events (a calibration parameter).
    """
    check.non_negative(power_kw, "power_kw", "kW")
    check.positive(specific_energy_kwh_t, "specific_energy_kwh_t", "kWh/t")
    check.positive(efficiency, "efficiency")
    return efficiency * power_kw / specific_energy_kwh_t


def energy_based_specific_rate(component_power_kw, holdup_t, weights, specific_energy_kwh_t,
                               efficiency=1.0, breaks=None, guard_t=1e-9,
                               absorption_denominator=None, *, checked: bool = True):
    """Specific breakage rate s_i = eta P_c w_i / (E_i sum_j w_j m_j) (1/h) of one component.

    The component absorbs ``component_power_kw`` (kW); class i takes the share
    w_i m_i / sum_j w_j m_j (:func:`gtmms_casadi.energy_distribution.power_shares`), so
    r_i = eta P_c w_i m_i / (E_i sum_j w_j m_j) and s_i = r_i / m_i is written without
    dividing by m_i.  ``guard_t`` (t) keeps s finite at an empty component.
    ``breaks`` (0/1 per class, default: all but the last, the sink) zeroes the sink's rate.
    ``absorption_denominator``: sum_j w_j m_j when the caller already has it (the mill model
    lifts it to an algebraic variable); ``holdup_t`` is then not used.
    """
    if checked:
        check.non_negative(component_power_kw, "component_power_kw", "kW")
        check.positive(specific_energy_kwh_t, "specific_energy_kwh_t", "kWh/t")
        check.positive(efficiency, "efficiency")
    w = weights if is_casadi(weights) else np.asarray(weights, dtype=float)
    n = length(w)
    if breaks is None:
        breaks = np.append(np.ones(n - 1), 0.0)
    if absorption_denominator is None:
        absorption_denominator = total(w * holdup_t)
    denom = absorption_denominator + guard_t * (total(w) / n)
    return efficiency * component_power_kw * (w * np.asarray(breaks, dtype=float)) / (
        specific_energy_kwh_t * denom)


def austin_selection(x_mm, a_per_h, alpha, mu_mm, big_lambda, breaks=None,
                     *, checked: bool = True):
    """Austin's specific rate of breakage s_i = a x^alpha / (1 + (x/mu)^Lambda) (1/h).

    Austin, Klimpel and Luckie (1984), Process Engineering of Size Reduction: Ball Milling,
    SME: the normal (first-order) rate a x^alpha with x in mm, and the fall at coarse sizes
    ("abnormal breakage") above mu through 1 / (1 + (x/mu)^Lambda).

    x_mm: class sizes (mm, numbers); a_per_h (1/h, > 0); alpha (dimensionless);
    mu_mm (mm, > 0); big_lambda (>= 0).  ``breaks`` (0/1 per class, default all but the
    sink) zeroes the sink.  Parameters may be CasADi symbols.
    """
    x = np.asarray(x_mm, dtype=float)
    if checked:
        check.positive(x, "x_mm", "mm")
        check.positive(a_per_h, "a_per_h", "1/h")
        check.finite(alpha, "alpha")
        check.positive(mu_mm, "mu_mm", "mm")
        check.non_negative(big_lambda, "big_lambda")
    if breaks is None:
        breaks = np.append(np.ones(x.size - 1), 0.0)
    # written through exp/log so that alpha, mu and Lambda may be symbols
    normal = exp(alpha * np.log(x))
    coarse = exp(big_lambda * (np.log(x) - log(mu_mm)))
    return a_per_h * normal * np.asarray(breaks, dtype=float) / (1.0 + coarse)


def constant_rates(rates_per_h, n_classes: int | None = None):
    """Given specific rates s_i (1/h, >= 0), one per class; the sink's must be 0.

    Accepts n values (the sink's last, 0) or n - 1 (the sink's 0 is appended).
    """
    check.non_negative(rates_per_h, "rates_per_h", "1/h")
    if is_casadi(rates_per_h):
        s = rates_per_h
        if n_classes is not None and length(s) == n_classes - 1:
            s = concat([s, 0.0 * s[0]])
        return s
    s = np.asarray(rates_per_h, dtype=float).ravel()
    if n_classes is not None:
        if s.size == n_classes - 1:
            s = np.append(s, 0.0)
        elif s.size != n_classes:
            raise InputError(
                f"rates_per_h needs {n_classes} values (or {n_classes - 1} without the sink), "
                f"got {s.size}")
    if s[-1] != 0.0:
        raise InputError(f"rates_per_h: the sink (last class) never breaks; its rate must be 0, got {s[-1]}")
    return s


def segment_balance(inflow, out_rate, specific_rate, matrix, holdup):
    """d m / dt (t/h) of one perfectly mixed segment (docs/model.md, eq of the population
    balance; Whiten's perfect mixing):

        dm_i/dt = in_i - t_i m_i - s_i m_i + sum_{j <= i} b_ij s_j m_j

    ``inflow`` in_i (t/h), ``out_rate`` t_i (1/h, a vector or one rate for every class),
    ``specific_rate`` s_i (1/h), ``matrix`` b (n x n, CasADi), ``holdup`` m_i (t); CasADi
    columns.  The GTMMS mill's segments and the perfect-mixing ball mill
    (:mod:`gtmms_casadi.units.ball_mill_perfect_mixing`) share it."""
    import casadi as ca

    broken = specific_rate * holdup
    return inflow - out_rate * holdup - broken + ca.mtimes(matrix, broken)
