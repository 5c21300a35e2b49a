"""Transport of solids and water from one mill segment to the next (docs/model.md).

The mill is K segments in series (feed end k = 0 to discharge end k = K-1; the GTMMS III paper
uses six "virtual segments along the flow direction").  Material leaves segment k < K-1 by
internal transport to segment k+1; the last segment discharges through the grate
(:mod:`gtmms_casadi.discharge`).  Two pieces make up the transport:

* an **internal classification** c_i per size class and component (fraction of the class that
  moves with the water, Figs 8 and 10 of the paper): full passage for fines, a log-linear fall
  to a constant *bypass* ratio above a *transition size*;
* a **rate of passage** that grows with the segment's hold-up, so that the load builds up
  after a feed step and settles where outflow balances inflow.

Everything here is written with :mod:`gtmms_casadi.backend`, so it takes numpy arrays or
CasADi expressions, and stays smooth and finite at an empty segment (all hold-ups 0).

Units: size mm, mass t, time h, flow t/h.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from . import validation as check
from .backend import fmax, is_casadi, is_symbolic, log, smooth_abs, smooth_positive
from .errors import InputError

#: Default smoothing width of the polylines, in natural-log units of size (0.05: the corners
#: are rounded over about +-5 % in size).  The largest deviation from the exact polyline is
#: width/2 times the change of slope at a corner (about 0.01 in c for the LKAB curves); far from
#: a corner it falls as width**2 / (4 |ln x - ln x_corner|).
DEFAULT_WIDTH_LN = 0.05

#: Default ratio fine_mm / transition_mm of the internal classification: the fall from full
#: passage to the bypass ratio spans one decade of size below the transition size.  The paper
#: shows the curves only as figures (Figs 8 and 10) and gives no number for the lower corner;
#: this decade is OUR assumption, to be back-fitted with the rest of the curve.
DEFAULT_FINE_RATIO = 0.1

#: Default smoothing of the segment total in the hold-up power law (t).  1 kg: negligible next
#: to the tens of tonnes a segment holds, yet it keeps (M/M_ref)**alpha and its derivatives
#: finite at an empty segment for any alpha >= 0 (sqrt(s**2 + eps**2)).
DEFAULT_HOLD_UP_EPS_T = 1e-3


# ----------------------------------------------------------------------------- polylines

def _is_zero_number(value) -> bool:
    return not is_symbolic(value) and float(value) == 0.0


def log_polyline(x_mm, knots_mm: Sequence, values: Sequence, width_ln=DEFAULT_WIDTH_LN,
                 *, checked: bool = True):
    """A polyline in semi-log coordinates, optionally with rounded corners.

    The exact function is linear in ln(x) between consecutive knots
    (knots_mm[k], values[k]) and constant (values[0], values[-1]) outside the first and last
    knot.  It is written as a sum of ramps,

        c(u) = v_0 + sum_k (s_k - s_{k-1}) * ramp(u - u_k),   u = ln x,  u_k = ln knot_k,

    with s_k the slope of piece k (s_{-1} = s_last = 0) and ramp(z) = max(z, 0).  With
    ``width_ln > 0`` each ramp is replaced by the hyperbolic smooth ramp
    0.5 (z + sqrt(z**2 + width_ln**2)); the result is smooth in x and in every knot and value,
    tends to the exact polyline as width_ln -> 0 (the error at a corner is width_ln/2 times
    the change of slope there, plus the tails width_ln**2 / (4 |u - u_k|) of the other
    corners), keeps the end values as limits, and stays monotone when the polyline is.

    Parameters
    ----------
    x_mm: sizes (mm, > 0): numpy vector or CasADi column.
    knots_mm: knot sizes (mm, > 0, strictly increasing), numbers or CasADi scalars.
    values: polyline values at the knots (numbers or CasADi scalars).
    width_ln: corner width in natural-log units (>= 0); 0 gives the exact polyline.
    """
    if len(knots_mm) != len(values) or len(knots_mm) < 2:
        raise InputError(
            f"knots_mm and values must have the same length >= 2; got {len(knots_mm)} and "
            f"{len(values)}"
        )
    if checked:
        check.positive(x_mm, "x_mm", "mm")
    for k, knot in enumerate(knots_mm):
        if checked:
            check.positive(knot, f"knots_mm[{k}]", "mm")
            check.finite(values[k], f"values[{k}]")
    numeric = [float(k) for k in knots_mm if not is_casadi(k)]
    if len(numeric) == len(knots_mm) and any(b <= a for a, b in zip(numeric, numeric[1:])):
        raise InputError(f"knots_mm must be strictly increasing, got {numeric}")
    if checked:
        check.non_negative(width_ln, "width_ln")

    exact = _is_zero_number(width_ln)
    if exact and not is_casadi(x_mm, *knots_mm, *values):
        # numbers: interpolate directly, so the end values are exact (the sum of ramps below
        # leaves rounding of a few 1e-17 there, which a large discharge rate would magnify)
        return np.interp(np.log(np.asarray(x_mm, dtype=float)),
                         np.log(np.asarray(knots_mm, dtype=float)),
                         np.asarray(values, dtype=float))

    u = log(x_mm)
    u_knots = [log(k) for k in knots_mm]
    slopes = [
        (values[k + 1] - values[k]) / (u_knots[k + 1] - u_knots[k]) for k in range(len(values) - 1)
    ]

    def ramp(z):
        return fmax(z, 0.0) if exact else smooth_positive(z, width_ln)

    result = values[0] + 0.0 * u  # a vector of the first value, of the same kind as u
    previous = 0.0
    for k, u_k in enumerate(u_knots):
        slope = slopes[k] if k < len(slopes) else 0.0
        result = result + (slope - previous) * ramp(u - u_k)
        previous = slope
    return result


# ------------------------------------------------------------------ internal classification

def internal_classification(x_mm, transition_mm, bypass, fine_mm=None, *,
                            fine_ratio=DEFAULT_FINE_RATIO, width_ln=DEFAULT_WIDTH_LN,
                            checked: bool = True):
    """Internal classification between mill segments: fraction of each size that moves along.

    GTMMS III (section 4, Figs 8 and 10) describes the internal classification as "a trilinear
    polyline in a semi-logarithmical coordinate system" with "a constant ratio above a certain
    size": full passage (c = 1) for fines, a fall linear in ln(x) to the bypass ratio at the
    transition size, and c = bypass for all coarser sizes.  The paper back-fits the transition
    at 1 mm for magnetite and the blend, and "over 10 mm" with a bypass of about 0.63 for
    silicate (the competent component is held back less at coarse sizes and accumulates at the
    discharge end).  The paper gives no value for the lower corner: by default fine_mm =
    fine_ratio * transition_mm with fine_ratio = 0.1 (our assumption, see
    :data:`DEFAULT_FINE_RATIO`).

    c(x) = 1                                          x <= fine_mm
         = 1 - (1 - bypass) ln(x/fine) / ln(transition/fine)   fine_mm < x < transition_mm
         = bypass                                     x >= transition_mm

    Corners are rounded over ``width_ln`` (natural-log units of size) so that transition_mm and
    bypass can be CasADi symbols for calibration; ``width_ln=0`` gives the exact polyline.

    Parameters
    ----------
    x_mm: sizes (mm, > 0), e.g. ``SizeClasses.representative`` (the sink's representative
        size is positive).
    transition_mm: transition size (mm, > 0); number or CasADi scalar.
    bypass: ratio of passage above the transition size, in [0, 1]; number or CasADi scalar.
    fine_mm: lower corner (mm), below which passage is full; default fine_ratio*transition_mm.
    fine_ratio: fine_mm / transition_mm when fine_mm is not given, in (0, 1).
    width_ln: corner width (natural-log units of size, >= 0).

    Returns
    -------
    c per size (dimensionless, in [bypass, 1]); numpy vector or CasADi column.
    """
    if checked:
        check.positive(transition_mm, "transition_mm", "mm")
        check.fraction(bypass, "bypass")
    if fine_mm is None:
        if checked:
            check.in_range(fine_ratio, "fine_ratio", 0.0, 1.0, open_low=True, open_high=True)
        fine_mm = fine_ratio * transition_mm
    else:
        if checked:
            check.positive(fine_mm, "fine_mm", "mm")
        if not is_casadi(fine_mm, transition_mm) and float(fine_mm) >= float(transition_mm):
            raise InputError(
                f"fine_mm ({float(fine_mm)} mm) must be below transition_mm "
                f"({float(transition_mm)} mm)"
            )
    return log_polyline(x_mm, [fine_mm, transition_mm], [1.0, bypass], width_ln, checked=checked)


# ------------------------------------------------------------------------ rate of passage

def rate_constant_from_capacity(capacity_tph, reference_hold_up_t):
    """Rate constant k_T (1/h) that makes a segment holding ``reference_hold_up_t`` of freely
    moving material (c = 1) pass ``capacity_tph`` of it: k_T = capacity / M_ref."""
    check.positive(capacity_tph, "capacity_tph", "t/h")
    check.positive(reference_hold_up_t, "reference_hold_up_t", "t")
    return capacity_tph / reference_hold_up_t


def rate_constant_from_residence_time(residence_time_h):
    """Rate constant k_T (1/h) for a mean residence time of freely moving material (c = 1) in a
    segment at its reference hold-up: tau = M / out = 1 / k_T when M = M_ref."""
    check.positive(residence_time_h, "residence_time_h", "h")
    return 1.0 / residence_time_h


def hold_up_factor(segment_total_t, reference_hold_up_t, exponent, eps_t=DEFAULT_HOLD_UP_EPS_T,
                   *, checked: bool = True):
    """(M / M_ref)**alpha with M smoothed as sqrt(M**2 + eps**2): finite with finite
    derivatives (in M and in alpha) at an empty segment, for any alpha >= 0."""
    if checked:
        check.positive(reference_hold_up_t, "reference_hold_up_t", "t")
        check.non_negative(exponent, "exponent")
        check.positive(eps_t, "eps_t", "t")
        check.finite(segment_total_t, "segment_total_t")
    return (smooth_abs(segment_total_t, eps_t) / reference_hold_up_t) ** exponent


def segment_outflow(hold_up_t, classification, segment_total_t, *, reference_hold_up_t,
                    rate_per_h=None, capacity_tph=None, exponent=1.0,
                    eps_t=DEFAULT_HOLD_UP_EPS_T):
    """Mass flow of each size class of one component from a segment to the next (t/h).

        out_i = c_i * m_i * k_T * (M / M_ref)**alpha

    m_i: hold-up of class i of this component in the segment (t); c_i: its internal
    classification; M: the segment's total hold-up (t, all components and water, or whatever
    total the model uses consistently with M_ref); k_T (1/h): the specific rate of passage of
    freely moving material when M = M_ref.

    Sources.  The linear part (alpha = 0, out_i = d_i m_i) is the perfect-mixing discharge of
    Whiten (1974) as used in GTMMS III, eq. (2) (p_i = d_i m_i), and in the JK AG/SAG model
    (Napier-Munn, Morrell, Morrison and Kojovic 1996, "Mineral Comminution Circuits: Their
    Operation and Optimisation", JKMRC).  The hold-up dependence (M/M_ref)**alpha is the
    "flow ~ hold-up**(1 + alpha)" law of the slurry hold-up relations: Morrell and Stephenson
    (1996, Int. J. Miner. Process. 46, 53-72) found grate discharge Q proportional to J_sp**2,
    i.e. alpha = 1, the default.  For transport between *virtual* segments no published
    measurement exists (the paper: the internal transport "form has not been validated"), so
    alpha and k_T are calibration parameters.  With alpha > 0 the outflow grows faster than
    the hold-up, so after a feed step the load rises until outflow equals inflow.

    Give either ``rate_per_h`` (k_T) or ``capacity_tph`` (t/h of c = 1 material passed at
    M = M_ref; k_T = capacity / M_ref); for a target residence time use
    :func:`rate_constant_from_residence_time`.  The flow is exactly 0 for an empty class and
    smooth everywhere (M is smoothed with ``eps_t``, see :func:`hold_up_factor`).  Water moves
    with the fines: call with ``classification=1.0`` (see :func:`water_outflow`).

    Parameters
    ----------
    hold_up_t: hold-up per class of this component (t, >= 0): numpy vector or CasADi column.
    classification: c per class (in [0, 1]) or a scalar for all classes.
    segment_total_t: total segment hold-up M (t), numpy scalar or CasADi scalar.
    reference_hold_up_t: M_ref (t, > 0).
    rate_per_h: k_T (1/h, > 0); number or CasADi scalar.
    capacity_tph: alternative to rate_per_h (t/h, > 0).
    exponent: alpha (>= 0).
    eps_t: smoothing of M at 0 (t, > 0).

    Returns
    -------
    out per class (t/h), same kind and shape as ``hold_up_t``.
    """
    if (rate_per_h is None) == (capacity_tph is None):
        raise InputError("give exactly one of rate_per_h (1/h) and capacity_tph (t/h)")
    if rate_per_h is None:
        rate_per_h = rate_constant_from_capacity(capacity_tph, reference_hold_up_t)
    check.positive(rate_per_h, "rate_per_h", "1/h")
    check.non_negative(hold_up_t, "hold_up_t", "t")
    # a computed polyline carries rounding of a few 1e-17 at its end values
    check.fraction(classification, "classification", tol=1e-12)
    factor = hold_up_factor(segment_total_t, reference_hold_up_t, exponent, eps_t)
    return classification * hold_up_t * (rate_per_h * factor)


def water_outflow(water_t, segment_total_t, *, reference_hold_up_t, rate_per_h=None,
                  capacity_tph=None, exponent=1.0, eps_t=DEFAULT_HOLD_UP_EPS_T):
    """Water (t/h) from a segment to the next: it moves with the fines (c = 1), at the same
    specific rate as freely moving solids of the segment (see :func:`segment_outflow`)."""
    return segment_outflow(water_t, 1.0, segment_total_t, reference_hold_up_t=reference_hold_up_t,
                           rate_per_h=rate_per_h, capacity_tph=capacity_tph, exponent=exponent,
                           eps_t=eps_t)
