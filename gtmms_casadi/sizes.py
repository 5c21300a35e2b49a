"""Size classes: the sieve series, class bounds, representative sizes and the sink class.

Convention: sieves x_1 > x_2 > ... > x_n in mm, coarsest first.
Class i (0-based here) holds particles in (x_{i+1}, x_i]; the last class is the sink (pan)
(0, x_n], which receives everything that falls below the finest sieve and does not break.
There are therefore as many classes as sieves, and ``upper[i]`` is sieve i.

The representative size of class i is the geometric mean of its bounds,
sqrt(x_i x_{i+1}); the sink, whose lower bound is 0, takes x_n / sqrt(r), with r the ratio of
the last two sieves, i.e. the geometric mean of (x_n / r, x_n] as if the series went on
(the usual convention for a pan in a geometric series).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from . import validation as check
from .backend import cumsum, total
from .errors import InputError

#: Bottom size of the default series (mm): 38 um, a physical sieve below which the pan sits.
#: A sqrt(2) series run much finer gives classes holding 1e-10 t and makes IPOPT's
#: iteration counts explode.
DEFAULT_BOTTOM_MM = 0.038


def sqrt2_series(top_mm: float, bottom_mm: float = DEFAULT_BOTTOM_MM, ratio: float = 2**0.5):
    """Geometric sieve series from ``top_mm`` down to the first sieve >= ``bottom_mm``.

    Parameters
    ----------
    top_mm: top size (mm), the first sieve; all feed passes it.
    bottom_mm: the finest sieve is the last term of the series not below this (mm).
    ratio: ratio of consecutive sieves (> 1), default sqrt(2).

    Returns
    -------
    numpy array of sieve sizes (mm), strictly decreasing.
    """
    check.positive(top_mm, "top_mm", "mm")
    check.positive(bottom_mm, "bottom_mm", "mm")
    check.finite(ratio, "ratio")
    if ratio <= 1.0:
        raise InputError(f"ratio must be > 1, got {ratio}")
    if bottom_mm >= top_mm:
        raise InputError(f"bottom_mm ({bottom_mm}) must be below top_mm ({top_mm})")
    # the small tolerance keeps a bottom that lies exactly on the series (up to rounding)
    n = int(np.floor(np.log(top_mm / bottom_mm) / np.log(ratio) + 1e-9)) + 1
    return top_mm / ratio ** np.arange(n)


@dataclass(frozen=True)
class SizeClasses:
    """A sieve series and its classes (sizes in mm, coarsest first; last class = sink).

    Build with ``SizeClasses(sieves)`` from a user list, or ``SizeClasses.sqrt2(top_mm)``.
    """

    sieves: np.ndarray
    upper: np.ndarray = field(init=False, repr=False)
    lower: np.ndarray = field(init=False, repr=False)
    representative: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        s = np.asarray(self.sieves, dtype=float).ravel()
        if s.size < 2:
            raise InputError(f"sieves must hold at least 2 sizes, got {s.size}")
        check.positive(s, "sieves", "mm")
        check.strictly_decreasing(s, "sieves")
        s = s.copy()
        s.setflags(write=False)
        lower = np.append(s[1:], 0.0)
        rep = np.empty_like(s)
        rep[:-1] = np.sqrt(s[:-1] * s[1:])
        r = s[-2] / s[-1]
        rep[-1] = s[-1] / np.sqrt(r)
        for a in (lower, rep):
            a.setflags(write=False)
        object.__setattr__(self, "sieves", s)
        object.__setattr__(self, "upper", s)
        object.__setattr__(self, "lower", lower)
        object.__setattr__(self, "representative", rep)

    @classmethod
    def sqrt2(cls, top_mm: float, bottom_mm: float = DEFAULT_BOTTOM_MM) -> "SizeClasses":
        """The default sqrt(2) series from ``top_mm`` to ``bottom_mm`` (mm)."""
        return cls(sqrt2_series(top_mm, bottom_mm))

    @property
    def n(self) -> int:
        """Number of classes, sink included (= number of sieves)."""
        return int(self.sieves.size)

    @property
    def sink(self) -> int:
        """Index of the sink (pan) class, the last one."""
        return self.n - 1

    @property
    def breaking(self) -> np.ndarray:
        """1.0 for classes that break, 0.0 for the sink."""
        b = np.ones(self.n)
        b[-1] = 0.0
        return b

    def passing_from_retained(self, retained):
        """Cumulative fraction passing each sieve from the mass (or fraction) per class.

        Class i lies in (x_{i+1}, x_i], so it passes sieve i:
        passing[i] = sum_{j >= i} retained[j] / total, and passing[0] = 1.
        Works on numpy arrays and CasADi vectors (total must be > 0).
        """
        tot = total(retained)
        return (tot - cumsum(retained) + retained) / tot

    def retained_from_passing(self, passing_fraction) -> np.ndarray:
        """Mass fraction per class from cumulative fraction passing each sieve (numbers only).

        ``passing_fraction[0]`` is passing the top sieve and must be 1 (all material is at or
        below the top size); values must be non-increasing along the series and in [0, 1].
        """
        p = np.asarray(passing_fraction, dtype=float).ravel()
        if p.size != self.n:
            raise InputError(f"passing fractions need {self.n} values (one per sieve), got {p.size}")
        check.fraction(p, "passing fraction", tol=1e-12)
        if np.any(np.diff(p) > 1e-12):
            i = int(np.flatnonzero(np.diff(p) > 1e-12)[0])
            raise InputError(
                f"passing fraction must not increase towards finer sieves; sieve {i + 1} "
                f"({self.sieves[i + 1]} mm) passes {p[i + 1]} > {p[i]} at {self.sieves[i]} mm"
            )
        if abs(p[0] - 1.0) > 1e-9:
            raise InputError(
                f"passing fraction at the top sieve ({self.sieves[0]} mm) must be 1, got {p[0]}"
            )
        retained = np.append(p[:-1] - p[1:], p[-1])
        return np.clip(retained, 0.0, None) if np.all(retained > -1e-12) else retained



def retained_from_table(sieves_mm, table_sizes_mm, table_passing_percent, where: str = "feed"):
    """Mass fraction per class of a size distribution given as % passing at some sizes.

    The table (sizes coarsest first, cumulative % passing) is interpolated linearly in
    (log size, passing) onto the model's sieves; above the table's top size passing is 100 %,
    below its finest size it is extrapolated as a power law (Gaudin-Schuhmann) through the two
    finest points.  Raises if the table says material is coarser than the top sieve.
    """
    xs = np.asarray(table_sizes_mm, dtype=float)
    ps = np.asarray(table_passing_percent, dtype=float) / 100.0
    sieves = np.asarray(sieves_mm, dtype=float)
    lx = np.log(xs[::-1])
    p_at = np.interp(np.log(sieves), lx, ps[::-1], left=np.nan, right=1.0)
    below = np.isnan(p_at)
    if np.any(below):
        if ps[-1] <= 0.0 or ps[-2] <= ps[-1]:
            p_at[below] = ps[-1]  # a flat or empty fine end stays as it is
        else:
            slope = np.log(ps[-2] / ps[-1]) / np.log(xs[-2] / xs[-1])
            p_at[below] = ps[-1] * (sieves[below] / xs[-1]) ** slope
    if p_at[0] < 1.0 - 1e-9:
        hint = _unit_slip_hint(xs, ps * 100.0, sieves)
        raise InputError(
            f"{where}: only {100 * p_at[0]:.3g} % passes the top sieve ({sieves[0]} mm); "
            + (f"{hint}; if the table is right, raise sizes.top_mm to the feed top size"
               if hint else "raise sizes.top_mm to the feed top size"))
    p_at[0] = 1.0
    retained = np.append(p_at[:-1] - p_at[1:], p_at[-1])
    return retained


def looks_like_fractions(passing_percent) -> bool:
    """True if a cumulative % passing curve of more than one sieve has every value <= 1:
    almost surely fractions (0..1) written where percent (0..100) belongs, since a real
    distribution that fine passes its coarsest sieve almost entirely."""
    p = np.asarray(passing_percent, dtype=float)
    return p.size > 1 and bool(np.all(p <= 1.0))


#: How many times the grid's top size the coarsest size of a table must be for the table to
#: look like um read as mm (a coarsest size a few times the top is a grid too small).
UM_SLIP_RATIO = 10.0


def looks_like_micrometres(sizes_mm, sieves_mm) -> bool:
    """True if sizes meant in mm look like um: the coarsest lies more than
    :data:`UM_SLIP_RATIO` times above the grid's top size, but divided by 1000 inside the
    grid (a product's 2800 um read as mm on a 130 mm grid)."""
    top = float(np.max(sizes_mm))
    hi, lo = float(np.max(sieves_mm)), float(np.min(sieves_mm))
    return top > UM_SLIP_RATIO * hi and lo * (1 - 1e-9) <= top / 1000.0 <= hi * (1 + 1e-9)


def _unit_slip_hint(sizes_mm, passing_percent, sieves_mm) -> str:
    """The likely unit mistake behind a feed table that does not pass the top sieve."""
    hints = []
    if looks_like_fractions(passing_percent):
        hints.append("every % passing value is <= 1: were fractions (0..1) given for percent "
                     "(0..100)? multiply them by 100")
    if looks_like_micrometres(sizes_mm, sieves_mm):
        hints.append(f"the feed sizes look like um (top {float(np.max(sizes_mm)):g} vs the "
                     f"grid's {float(np.max(sieves_mm)):g} mm): were um given for mm? divide "
                     f"them by 1000")
    return "; ".join(hints)


def size_at_passing(sizes: "SizeClasses", passing, fraction: float):
    """Size (mm) at which a cumulative passing curve reaches ``fraction`` (e.g. P80).

    The project's one convention for P80 and the like (models, streams, reports).

    Linear interpolation in (log size, passing) between the sieves; continuous (and
    piecewise smooth) in the passing values, so usable in CasADi expressions.  If even
    the finest sieve passes more than ``fraction`` it returns the finest sieve; a curve
    that never brackets ``fraction`` (no product: all zeros, or NaN) gives 1 mm, a
    placeholder that callers must not report (SteadyState.p80_mm returns NaN then).
    """
    xs = np.log(sizes.sieves)
    result = 0.0
    for i in range(sizes.n - 1):
        hi, lo = passing[i], passing[i + 1]
        inside = ca.logic_and(lo <= fraction, hi > fraction)
        span = ca.fmax(hi - lo, 1e-15)
        value = xs[i + 1] + (fraction - lo) / span * (xs[i] - xs[i + 1])
        result = result + ca.if_else(inside, value, 0.0)
    finest = passing[sizes.n - 1] > fraction
    result = result + ca.if_else(finest, xs[-1], 0.0)
    return ca.exp(result)

def passing_at(sizes: "SizeClasses", passing, size_mm: float):
    """Cumulative passing (fraction) at ``size_mm`` from passing at the sieves.

    Linear in (log size, passing) between the bracketing sieves: a fixed linear
    combination of two entries, so it is smooth in the state (use it for product-size
    constraints, e.g. passing_at(product passing, 0.3) >= 0.8 is "P80 <= 0.3 mm").
    Works on numpy vectors and CasADi columns.
    """
    xs = sizes.sieves
    if not (xs[-1] <= size_mm <= xs[0]):
        raise InputError(f"size {size_mm} mm outside the sieve range [{xs[-1]:.4g}, {xs[0]:.4g}] mm")
    i = int(np.searchsorted(-xs, -size_mm, side="right")) - 1   # xs[i] >= size > xs[i+1]
    i = min(max(i, 0), sizes.n - 2)
    w = (np.log(size_mm) - np.log(xs[i + 1])) / (np.log(xs[i]) - np.log(xs[i + 1]))
    return w * passing[i] + (1.0 - w) * passing[i + 1]
