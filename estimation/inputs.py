"""The model's input vector from the quantities a controller or an estimator moves: feed rate
(t/h), the share of one ore component in the feed, mill speed (fraction of critical) and feed
water (t per t of ore).

The one place the estimators (:mod:`estimation.kalman`, :mod:`estimation.mhe`) and the
controllers (:mod:`ocp.mpc`, :mod:`ocp.condensed`, which re-export these names) turn those
moves into :attr:`MillModel.layout.inputs`; it sits below both (``estimation`` must not
import ``ocp``).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from gtmms_casadi.errors import InputError
from gtmms_casadi.mill import MillModel

#: The range of an ore hardness factor (on E_top): a scenario's hardness_profile, the EKF's
#: estimate and the multi-stage tree's branches all stay in it (the sweeps' bounds are
#: 0.75-1.25).
HARDNESS_RANGE = (0.5, 2.0)


def share_blend(model: MillModel, component: str, share):
    """Blend vector (numbers or CasADi) with ``component`` at ``share`` (fraction); the other
    components keep their configured ratio.  Linear in the share."""
    c = model.layout.component_index(component)
    nominal = model._nominal_blend().astype(float)
    rest = nominal.copy()
    rest[c] = 0.0
    if rest.sum() <= 0:
        rest = np.ones_like(rest)
        rest[c] = 0.0
    rest = rest / max(rest.sum(), 1e-300)
    unit = np.zeros_like(rest)
    unit[c] = 1.0
    if isinstance(share, (ca.SX, ca.MX)):
        return ca.DM(rest) * (1 - share) + ca.DM(unit) * share
    return rest * (1.0 - share) + unit * share


def model_inputs(model: MillModel, feed_tph, share, component: str, *, water_ratio: float,
                 speed: float):
    """The model's input vector u (numbers or CasADi) from feed rate (t/h) and component
    share (fraction).

    Water follows the feed at ``water_ratio`` (t water per t ore: the feed's % solids is
    kept), the mill runs at ``speed`` (fraction of critical).
    """
    L = model.layout.inputs
    blend = share_blend(model, component, share)
    if isinstance(feed_tph, (ca.SX, ca.MX)) or isinstance(share, (ca.SX, ca.MX)):
        kind = ca.MX if isinstance(feed_tph, ca.MX) or isinstance(share, ca.MX) else ca.SX
        # the blocks not set here take the layout's defaults (a circuit's other mills'
        # speeds, as the numeric branch's pack does), not zero
        u = kind(ca.DM(L.pack()))
        u[L.slice("feed_rate")] = feed_tph
        u[L.slice("blend")] = blend
        u[L.slice("water")] = water_ratio * feed_tph
        u[L.slice("speed")] = speed
        return u
    return L.pack(feed_rate=feed_tph, blend=blend, water=water_ratio * feed_tph, speed=speed)


def hardness_parameter_index(model: MillModel, components=None,
                             key: str = "scenario.hardness_components") -> np.ndarray:
    """Indices in ``model``'s parameter vector of E_top (kWh/t, the 4D normaliser:
    ``appearance.<component>.e_top_kwh_t``) of ``components`` (default: every component
    that has one); an InputError naming ``key`` when a component named has none."""
    names = set(model.parameters.names)
    comps = list(components) if components else [
        c for c in model.components if f"appearance.{c}.e_top_kwh_t" in names]
    missing = [c for c in comps if f"appearance.{c}.e_top_kwh_t" not in names]
    if missing:
        raise InputError(f"{key}: {missing} have no hardness parameter "
                         f"appearance.<component>.e_top_kwh_t (a 4D appearance function)")
    return np.array([model.parameters.index(f"appearance.{c}.e_top_kwh_t") for c in comps],
                    dtype=int)


def with_hardness(p, index, factor):
    """The parameter vector p (numbers or CasADi) with its entries ``index`` (E_top, kWh/t:
    :func:`hardness_parameter_index`) multiplied by the hardness factor ``factor``."""
    if isinstance(factor, (ca.SX, ca.MX)):
        kind = type(factor)
        out = kind(ca.DM(np.asarray(p, dtype=float)))
        for i in index:
            out[int(i)] = float(p[int(i)]) * factor
        return out
    out = np.array(p, dtype=float)
    out[np.asarray(index, dtype=int)] *= factor
    return out


__all__ = ["hardness_parameter_index", "model_inputs", "share_blend", "with_hardness"]
