"""Screen or trommel: a size partition by Whiten's efficiency curve (unit kind ``screen_whiten``).

The efficiency curve is Whiten's form (W. J. Whiten's classification function of the early
1970s at the JKMRC [no primary citation given or confirmed]; we worked from its statement in
Napier-Munn, T. J., Morrell, S., Morrison, R. D. and Kojovic, T. (1996), "Mineral Comminution
Circuits: Their Operation and Optimisation", JKMRC, Brisbane [authors, title, year confirmed
only from secondary citations; "JKMRC Monograph Series in Mining and Mineral Processing 2" and
the chapters on screens and hydrocyclones not confirmed], and in the Met Dynamics wiki
reference "Partition (Size, Whiten-Beta)" [the page itself was not located this session];
we did not see Whiten's original text): the fraction of feed particles of size d reporting
to the *fine* product is

    E_oa(d) = C (exp(alpha) - 1) / (exp(alpha d / d50c) + exp(alpha) - 2)        (1)

with d50c (mm) the corrected cut size (E_oa = C / 2 there), alpha the sharpness (larger is
sharper; alpha -> infinity is a perfect screen) and C the fraction of the finest material
that reports to the fine product (1 - C of it is carried to the coarse product: the fines
bypass, e.g. fines in the moisture of the oversize).  The same expression with a fish-hook
term beta, eq (2), is Met Dynamics' "Partition (Size, Whiten-Beta)"
(:func:`whiten_beta_efficiency`, for hydrocyclone fits); with beta = 0 it reduces to (1).

What we add:

* eq (1) is evaluated in the equivalent form
  E_oa = C expm1(alpha) z / (1 + (expm1(alpha) - 1) z),  z = exp(-alpha d / d50c),
  which cannot overflow at coarse sizes (exp(alpha d / d50c) overflows a double beyond
  alpha d / d50c = 709, e.g. alpha = 10 for a 130 mm rock on a 1.5 mm cut) and keeps finite
  derivatives there; its denominator is (1 - z) + z expm1(alpha)
  > 0 for every alpha > 0, so it is smooth in d, d50c, alpha and C everywhere, which is what
  IPOPT needs when d50c or alpha are calibration symbols;
* the curve is evaluated at each class's representative size (geometric mean of its bounds,
  :class:`~gtmms_casadi.sizes.SizeClasses`), the JKSimMet convention;
* the water split (fraction of the feed water to the oversize) is a parameter of its own: a
  screen, unlike a hydrocyclone, does not tie its fines bypass to its water split.

Trommel of LKAB KA2 (GTMMS III Table 2: 2000 mm diameter, 2860 mm long, 6 x 15 mm apertures):
a slotted aperture passes a particle whose intermediate dimension fits the slot width, so
d50c is of the order of the 6 mm width (often a little below it: blinding, short screen);
alpha and the water split are plant fits (screens are usually sharper than hydrocyclones, i.e.
a larger alpha; the values in docs/circuits.md are marked ASSUMPTION until a survey is
fitted).

Units: size mm, flow t/h.  All functions take numpy or CasADi values.
"""

from __future__ import annotations

from .. import validation as check
from ..backend import exp, expm1, is_casadi
from ..config_reader import check_cut_size, unit_bound
from ..errors import InputError
from .stream import Stream, split_by_partition

KIND = "screen_whiten"
INLETS = ("feed",)
OUTLETS = ("oversize", "undersize")


def whiten_efficiency(d_mm, d50c_mm, alpha, c_fines=1.0, *, checked: bool = True):
    """Fraction of size d reporting to the fine product, Whiten's curve, eq (1).

    Parameters
    ----------
    d_mm: particle sizes (mm, > 0), numpy vector or CasADi column.
    d50c_mm: corrected cut size (mm, > 0): E = c_fines / 2 there.
    alpha: sharpness (> 0).
    c_fines: C, the fraction of the finest sizes that reports to the fine product, in [0, 1].

    Returns
    -------
    E_oa per size, in [0, C], decreasing in d; E_oa -> C as d -> 0 and -> 0 as d -> infinity.
    """
    if checked:
        check.positive(d_mm, "d_mm", "mm")
        check.positive(d50c_mm, "d50c_mm", "mm")
        check.positive(alpha, "alpha")
        check.fraction(c_fines, "c_fines")
    z = exp(-alpha * d_mm / d50c_mm)
    g = expm1(alpha)
    return c_fines * g * z / (1.0 + (g - 1.0) * z)


def whiten_beta_star(alpha: float, beta: float) -> float:
    """beta* of the Whiten-Beta curve: the root of E(d50c) = C / 2 (numbers only).

    (1 + beta b)(e^alpha - 1) / (e^(alpha b) + e^alpha - 2) = 1/2 in b > 0; b = 1 at beta = 0.
    Met Dynamics, "Partition (Size, Whiten-Beta)": beta* is not a parameter but computed
    (there by iteration; here by bracketing and Brent's method).
    """
    import math

    from scipy.optimize import brentq

    check.positive(alpha, "alpha")
    check.non_negative(beta, "beta")
    if is_casadi(alpha, beta):
        raise InputError("whiten_beta_star: alpha and beta must be numbers (beta* is the root "
                         "of a nonlinear equation; a symbolic beta needs a rootfinder)")
    alpha, beta = float(alpha), float(beta)
    if beta == 0.0:
        return 1.0
    g = math.expm1(alpha)

    def residual(b):
        # log form of (1 + beta b) g / (e^(alpha b) + g - 1) - 1/2, safe for large alpha b
        return math.log1p(beta * b) + math.log(g) - _log_sum(alpha * b, g - 1.0) - math.log(0.5)
    hi = 1.0
    while residual(hi) > 0.0:
        hi *= 2.0
        if hi > 1e6:
            raise InputError(f"whiten_beta_star: no root for alpha = {alpha}, beta = {beta}")
    return brentq(residual, 1e-12, hi, xtol=1e-15, rtol=1e-15, maxiter=200)


def _log_sum(a: float, b: float) -> float:
    """log(e^a + b) for b > -e^a, without overflow at large a."""
    import math

    return a + math.log1p(b * math.exp(-a))


def whiten_beta_efficiency(d_mm, d50c_mm, alpha, beta, c_fines=1.0, *, checked: bool = True):
    """Whiten-Beta curve (fish hook), fraction of size d to the fine product (Met Dynamics,
    "Partition (Size, Whiten-Beta)"):

        E_oa = C (1 + beta beta* x)(e^alpha - 1) / (e^(alpha beta* x) + e^alpha - 2),
        x = d / d50c,                                                               (2)

    beta* from :func:`whiten_beta_star` so that E_oa(d50c) = C / 2; beta = 0 is eq (1).
    alpha and beta must be numbers (beta* is computed); d and d50c may be symbols.  Written
    in the overflow-free form of eq (1).
    """
    if checked:
        check.positive(d_mm, "d_mm", "mm")
        check.positive(d50c_mm, "d50c_mm", "mm")
        check.fraction(c_fines, "c_fines")
    b = whiten_beta_star(alpha, beta)
    x = d_mm / d50c_mm
    z = exp(-alpha * b * x)
    g = expm1(alpha)
    return c_fines * (1.0 + beta * b * x) * g * z / (1.0 + (g - 1.0) * z)


def corrected_size_at_efficiency(efficiency, d50c_mm, alpha):
    """Inverse of the corrected curve (C = 1): the size (mm) at which E_oa = ``efficiency``.

    d = d50c ln((e^alpha - 1) / E - e^alpha + 2) / alpha, for E in (0, 1) (numbers).
    E = 0.25 and 0.75 give d75 and d25 of the coarse partition (1 - E), whose ratio is the
    usual imperfection measure of a classifier; used by the tests to check the sharpness.
    """
    import math

    check.in_range(efficiency, "efficiency", 0.0, 1.0, open_low=True, open_high=True)
    check.positive(d50c_mm, "d50c_mm", "mm")
    check.positive(alpha, "alpha")
    g = math.expm1(alpha)
    return d50c_mm * math.log(g / efficiency - g + 1.0) / alpha


def partition_to_oversize(d_mm, d50c_mm, alpha, fines_bypass=0.0, beta=0.0,
                          *, checked: bool = True):
    """Fraction of each size to the oversize: 1 - E_oa with C = 1 - fines_bypass (eq (1), or
    eq (2) when the fish-hook parameter ``beta`` is not 0; beta must then be a number)."""
    if checked:
        check.fraction(fines_bypass, "fines_bypass")
    if not is_casadi(beta) and float(beta) == 0.0:
        return 1.0 - whiten_efficiency(d_mm, d50c_mm, alpha, 1.0 - fines_bypass,
                                       checked=checked)
    p = 1.0 - whiten_beta_efficiency(d_mm, d50c_mm, alpha, beta, 1.0 - fines_bypass,
                                     checked=checked)
    if not is_casadi(p):
        import numpy as np

        if np.any(np.asarray(p) < -1e-12):
            raise InputError(
                f"Whiten-Beta curve: with beta = {float(beta):g}, alpha = {float(alpha):g} and "
                f"C = 1 - fines_bypass = {1.0 - float(fines_bypass):g} more than all of some "
                f"sizes would report to the fines (the fish hook's hump exceeds 1, at "
                f"{float(np.max(1.0 - np.asarray(p))):.4g}); lower beta or raise fines_bypass")
    return p


def screen_whiten(feed: Stream, *, d50c_mm, alpha, water_to_oversize, fines_bypass=0.0,
                  beta=0.0, partition_size: str = "representative",
                  checked: bool = True) -> dict[str, Stream]:
    """Split a stream on a screen or trommel by Whiten's curve.

    Parameters
    ----------
    feed: the feed stream.
    d50c_mm: corrected cut size (mm).
    alpha: sharpness (> 0).
    water_to_oversize: fraction of the feed water leaving with the oversize, [0, 1].
    fines_bypass: fraction of the finest solids carried to the oversize (1 - C), [0, 1].
    beta: Whiten-Beta fish-hook parameter (>= 0, a number; 0, the default, is eq (1)).
    partition_size: "representative" (class geometric mean, default) or "upper" (the class's
        upper sieve; the sink is then taken at its representative size).

    Returns
    -------
    {"oversize": Stream, "undersize": Stream}; oversize + undersize = feed per component and
    class to rounding.
    """
    if checked:
        check.fraction(water_to_oversize, "water_to_oversize")
    x = _partition_sizes(feed, partition_size)
    p = partition_to_oversize(x, d50c_mm, alpha, fines_bypass, beta, checked=checked)
    over, under = split_by_partition(feed, p, water_to_oversize)
    return {"oversize": over, "undersize": under}


def _partition_sizes(feed: Stream, rule: str):
    import numpy as np

    if rule == "representative":
        return feed.sizes.representative
    if rule == "upper":
        x = np.array(feed.sizes.upper, dtype=float)
        x[-1] = feed.sizes.representative[-1]
        return x
    raise InputError(f"partition_size must be 'representative' or 'upper', got {rule!r}")


# ------------------------------------------------------------------ flowsheet parameters

def parse_parameters(t, sizes) -> dict:
    """Validate ``[flowsheet.units.<name>]`` of a ``screen_whiten`` unit (a config ``_Table``).

    Keys: ``d50c_mm`` (mm, inside the size grid), ``alpha`` (> 0), ``water_to_oversize``
    (default 0), ``fines_bypass`` (default 0), ``beta`` (fish hook, default 0).  Unknown keys are left for the caller's
    ``finish()``.
    """
    out = {
        "d50c_mm": t.number("d50c_mm", low=0.0, open_low=True, unit="mm",
                             **unit_bound("d50c_mm")),
        "alpha": t.number("alpha", low=0.0, open_low=True, **unit_bound("alpha")),
        "water_to_oversize": t.number("water_to_oversize", 0.0, low=0.0, high=1.0),
        "fines_bypass": t.number("fines_bypass", 0.0, low=0.0, high=1.0),
        "beta": t.number("beta", 0.0, low=0.0, **unit_bound("beta")),
    }
    check_cut_size(out["d50c_mm"], sizes, t.key("d50c_mm"), t.path)
    return out
