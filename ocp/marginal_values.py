"""Marginal values of the optimum: IPOPT's multipliers in engineering units, and the
bottleneck of a circuit.

For a limit b of a row g <= b (or a bound of a decision) with IPOPT's multiplier lambda
(CasADi's sign convention: lambda > 0 at an upper limit, < 0 at a lower one), the optimal
objective J* changes by

    dJ*/db = -sense J_ref lambda / g_ref                                    (1)

per unit of b (Nocedal and Wright 2006, section 12.8; sense = -1 for a maximisation, whose
NLP minimises -J / J_ref; g_ref the row's scale: a mill's installed power for its power
row, 1 for a filling, the configured value for a unit setting).  A P80 target T moves the
constraint function, not its bound: dJ*/dT = sense J_ref lambda dg/dT, dg/dT the slope of the
passing curve at T (envelope theorem).  Units of the marginal value: the objective's unit per
kW of a mill's power limit, per percentage point of filling, per mm of P80 target, per % of
blend (one component's share up by a point, the others giving way in proportion to their
shares: :func:`_share_multiplier`), per % of critical speed, per mm of crusher setting or
screen cut, per t/h of water.

Which mill is the bottleneck (:func:`ocp.optimisation_result.bottleneck`): of the mills with
an active power or filling limit, the one whose limit is worth most per 1 % of the limit (|dJ*/db| b / 100: a kW and a point of
filling are not comparable, a per cent of each is); none when no mill limit binds (the
optimum is then set by the product size or a decision's bound, which the report names).

References: Nocedal, J. and Wright, S.J. (2006), Numerical Optimization, 2nd ed., Springer,
section 12.8; Waechter, A. and Biegler, L.T. (2006), Math. Program. 106, 25-57 (IPOPT).
"""

from __future__ import annotations

import numpy as np

from .optimisation_result import ConstraintReport, bottleneck, mill_figures  # noqa: F401
from .optimisation_spec import PRODUCT_ROWS

#: Relative distance to a limit under which a constraint counts as active.
ACTIVE_TOL = 1e-5


def _at(value: float, limit: float) -> bool:
    return bool(abs(value - limit) <= ACTIVE_TOL * max(1.0, abs(limit)))


def constraint_reports(opt, spec, r, xo, lam_g, lam_x, ss, g_spec) -> list:
    """Every specification and decision bound at the optimum with its marginal value (1)."""
    to_objective = -r.sense * r.objective_ref
    lam_spec = lam_g[opt._n_balance + 2:]
    rows = _product_reports(opt, spec, r, lam_spec, ss, g_spec)
    rows += _mill_reports(opt, r, lam_spec, g_spec, to_objective)
    rows += _bound_reports(opt, r, xo, lam_x, to_objective)
    return rows


def _product_reports(opt, spec, r, lam_spec, ss, g_spec) -> list:
    to_objective = -r.sense * r.objective_ref
    rows = []
    for i, t in enumerate(spec.product):
        value = g_spec[i]
        if t.kind == "p80":
            # envelope theorem: the target moves the constraint function (not its bound)
            marginal = r.sense * r.objective_ref * lam_spec[i] * opt._passing_slope(ss, t)
            rows.append(ConstraintReport(
                t.label, "product", "<=", ss.p80_mm(t.component), t.size_mm, "mm",
                _at(value, t.percent / 100.0), float(lam_spec[i]), float(marginal),
                f"{r.objective_unit} per mm of P80 target"))
        else:
            rows.append(ConstraintReport(
                t.label, "product", ">=", 100 * value, t.percent, "%",
                _at(value, t.percent / 100.0), float(lam_spec[i]),
                float(to_objective * lam_spec[i] / 100.0), f"{r.objective_unit} per % passing"))
    return rows


def _mill_reports(opt, r, lam_spec, g_spec, to_objective) -> list:
    """Each mill's power row, then each GTMMS mill's filling row (names carry the mill's
    name when the circuit has several)."""
    several = len(opt.mills) > 1
    rows = []
    for j, mill in enumerate(opt.mills):
        i = PRODUCT_ROWS + j
        power = g_spec[i] * mill.installed_kw
        rows.append(ConstraintReport(
            f"net power {mill.name}" if several else "net power", "power", "<=", power,
            float(r.mill_power_max[j]), "kW", _at(power, r.mill_power_max[j]),
            float(lam_spec[i]), float(to_objective * lam_spec[i] / mill.installed_kw),
            f"{r.objective_unit} per kW", mill=mill.name))
    filled = [mill for mill in opt.mills if mill.has_filling]
    for j, mill in enumerate(filled):
        i = PRODUCT_ROWS + len(opt.mills) + j
        rows.append(ConstraintReport(
            f"filling {mill.name}" if several else "filling", "filling", "<=", g_spec[i],
            float(r.mill_filling_max[j]), "-", _at(g_spec[i], r.mill_filling_max[j]),
            float(lam_spec[i]), float(to_objective * lam_spec[i] / 100.0),
            f"{r.objective_unit} per % filling", mill=mill.name))
    return rows


def _side(value, lo, hi, lam):
    """(name suffix, sense, limit) of a decision at a bound: fixed, upper or lower."""
    if lo == hi:
        return "fixed", "=", lo
    if lam > 0 or _at(value, hi):
        return "upper bound", "<=", hi
    return "lower bound", ">=", lo


def _share_multiplier(shares, lams, c: int, at_bound: bool) -> float:
    """The multiplier of share c's bound as a move of 1 (fraction) into share c taken from
    the other shares in proportion to their shares: lambda_c - sum_j lambda_j b_j / (1 - b_c).

    The shares sum to 1 (a row of its own), so the bound multipliers are determined only up
    to a common shift (absorbed by the sum row's multiplier: with the whole blend fixed,
    IPOPT's split is arbitrary and each lambda_c alone may even have the wrong sign); the
    difference is invariant.  With the other shares free (their lambda 0) it is lambda_c.
    A share not at a bound keeps its own (zero) multiplier."""
    lam = float(lams[c])
    rest = 1.0 - float(shares[c])
    if not at_bound or len(shares) < 2 or rest <= 1e-12:
        return lam
    others = [j for j in range(len(shares)) if j != c]
    return lam - sum(float(lams[j]) * float(shares[j]) for j in others) / rest


def _bound_reports(opt, r, xo, lam_x, to_objective) -> list:
    """Feed, blend, speeds and unit settings at their bounds (IPOPT's lam_x)."""
    m, C, nw = opt.model, opt.C, opt._n_balance
    unit = r.objective_unit
    rows = []
    F, lamF = xo[nw] * opt.feed_ref, lam_x[nw]
    if np.isfinite(r.feed_hi) or r.feed_lo > 0:
        hi_side = lamF > 0 or (np.isfinite(r.feed_hi) and _at(F, r.feed_hi))
        limit = r.feed_hi if hi_side else r.feed_lo
        rows.append(ConstraintReport(
            "feed rate " + ("upper" if hi_side else "lower") + " bound", "feed",
            "<=" if hi_side else ">=", F, limit, "t/h", _at(F, limit), float(lamF),
            float(to_objective * lamF / opt.feed_ref), f"{unit} per t/h"))
    shares = xo[nw + 1:nw + 1 + C]
    lams = lam_x[nw + 1:nw + 1 + C]
    for c, name in enumerate(m.components):
        b, lam = shares[c], lams[c]
        suffix, side, limit = _side(b, r.blend_lo[c], r.blend_hi[c], lam)
        at = _at(b, limit)
        rows.append(ConstraintReport(
            f"{name} share {suffix}", "blend", side, 100 * b, 100 * limit, "%", at,
            float(lam), float(to_objective * _share_multiplier(shares, lams, c, at) / 100.0),
            f"{unit} per % of blend"))
    several = len(opt.mills) > 1
    speeds = [(nw + 1 + C, r.speed_lo, r.speed_hi, opt.mills[0].name)]
    speeds += [(nw + 2 + C + j, r.unit_speed_lo[j], r.unit_speed_hi[j], mill.name)
               for j, mill in enumerate(opt.mills[1:])]
    for i, lo, hi, mill in speeds:
        s, lam = xo[i], lam_x[i]
        suffix, side, limit = _side(s, lo, hi, lam)
        rows.append(ConstraintReport(
            f"{mill} speed {suffix}" if several else f"speed {suffix}", "speed", side,
            100 * s, 100 * limit, "% critical", _at(s, limit), float(lam),
            float(to_objective * lam / 100.0), f"{unit} per % of critical speed", mill=mill))
    first = nw + 2 + C + opt.U
    for j, d in enumerate(opt.decisions):
        v, lam = xo[first + j] * d.ref, lam_x[first + j]
        suffix, side, limit = _side(v, r.theta_lo[j], r.theta_hi[j], lam)
        rows.append(ConstraintReport(
            f"{d.name} {suffix}", d.kind, side, v, float(limit), d.unit_label, _at(v, limit),
            float(lam), float(to_objective * lam / d.ref), f"{unit} per {d.unit_label}",
            mill=None, unit_name=d.unit))
    return rows
