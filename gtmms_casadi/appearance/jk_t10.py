"""JK t10 appearance function with a t10-tn family, for ores known only by A and b.

Breakage index (Napier-Munn, Morrell, Morrison and Kojovic, 1996, *Mineral Comminution
Circuits: Their Operation and Optimisation*, JKMRC Monograph Series, ch. 4):

    t10 = A (1 - exp(-b Ecs))                                   (%, Ecs in kWh/t)

t_n is the percentage of the progeny passing 1/n of the parent size; t10 is t_n at n = 10.
The JKMRC describes the whole progeny distribution by a one-parameter family t_n(t10)
(Narayanan and Whiten, 1988, "Determination of comminution characteristics from single
particle breakage tests and its application to ball mill scale-up", Trans. IMM C 97,
C115-C124); JKSimMet stores it as t-values at n = 2, 4, 25, 50, 75 against t10, interpolated
from a table.

t-family used here (closed form), from the Swebrec distribution of Ouchterlony (2005),
"The Swebrec function: linking fragmentation by blasting and crushing", Mining Technology
(Trans. IMM A) 114(1), A29-A44, doi:10.1179/037178405X44539,

    P(x) = 1 / (1 + [ln(x_max/x) / ln(x_max/x50)]^c),

which fits blasted and crushed fragment distributions and, as Ouchterlony shows, reduces
the JKMRC one-family description of crusher breakage functions based on t10 to a minimum.
Setting x_max to the parent size (the progeny is never coarser than its parent) and pinning
the curve at t10 (which fixes x50) gives, at x = parent/n, our closed form

    t_n = t10 / (t10 + (1 - t10) (ln n / ln 10)^c)              (fractions)      (*)

written this way (not 1 / (1 + (1/t10 - 1) (...)^c)) so that it stays finite and smooth at
t10 = 0.  (*) gives exactly t10 at n = 10 and 1 at n = 1, decreases monotonically in n, is
smooth in t10 (hence in Ecs, A and b), and tends to 0 as n -> inf (logarithmically, the
Swebrec fine tail).  The undulation exponent c (``undulation``) belongs to the ore's
t-family; the default 2.0 is *our* choice, not a published fit (t10 = 10 % gives t2 = 55 %,
t4 = 23 %, t25 = 5.4 %, t50 = 3.7 %, t75 = 3.1 %, which looks like published JK t-family
charts to us, but was not checked against a table).  Calibrate it, or fit it to the ore's
tn table from the breakage test.

B(x) for other sizes, two ways (``progeny``):

* ``"swebrec"`` (default): (*) with n = parent/x, which is defined at every x.
* ``"tn_points"`` (the JKSimMet convention): only t2, t4, t10, t25, t50, t75 are taken from
  the family; B is interpolated linearly in ln(x/parent) between them (and from B = 1 at the
  parent size to t2), which is monotone and linear in the symbolic t-values for the numeric
  sieve sizes.  Below parent/75 B follows a power law, B = t75 (75 x / parent)^s, with
  s = ln(t50/t75) / ln(75/50) the log-log slope of the last segment: the fine end of
  breakage distributions is a power law in size (the Gaudin-Schuhmann form; Austin and
  Luckie, 1972, "Methods for determination of breakage distribution parameters", Powder
  Technol. 5, 215-222, use B ~ (x/y)^gamma there), so B -> 0 as x -> 0.

The abrasion parameter ta of Table 3 belongs to the low-energy (abrasion) breakage
mechanism, not to the impact appearance function, and is kept as data only.

Size effect and breakage threshold (optional).  The A-b model gives the same t10 to a 100 mm
rock and a 0.1 mm grain, and has no threshold: t10 ~ A b Ecs at small energy, so in a mill
model that counts breakage events by energy (many low-energy events) it chips every class
into fines.  Shi and Kojovic (2007), "Validation of a model for impact breakage incorporating
particle size effect", Int. J. Miner. Process. 82, 156-163, generalised it to

    t10 = M (1 - exp(-f_mat x k (Ecs - Emin)))

(x particle size, k the number of impacts, Emin a threshold energy).  With one impact
(k = 1) and f_mat x_ref = b at a reference size x_ref of the breakage test (A-b values are
fitted over 13-63 mm drop-weight particles), that is

    t10 = A (1 - exp(-b (x / x_ref) max(Ecs - Emin, 0)))                     (**)

which is the JK form at x = x_ref and Emin = 0.  Give ``reference_size_mm`` (x_ref) to use
(**) with the parent size as x, and ``threshold_kwh_t`` for Emin (smoothed positive part,
width 1e-4 kWh/t, so Emin may be calibrated).  Both may be CasADi symbols.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .. import validation as check
from ..backend import exp, is_casadi, log, smooth_positive, vector
from ..errors import InputError
from .base import CumulativeAppearance

#: The JKSimMet t-values: fraction passing parent/n for these n.
TN_POINTS = (2.0, 4.0, 10.0, 25.0, 50.0, 75.0)

PROGENY_MODES = ("swebrec", "tn_points")

#: Bounds of A*b accepted for numbers: far outside every measured ore, so a value outside
#: them is a unit mistake (A given as a fraction instead of %, b in kWh/t instead of t/kWh).
AXB_RANGE = (5.0, 1000.0)

#: Smoothing width of max(Ecs - Emin, 0) (kWh/t) in the threshold form (**).
THRESHOLD_SMOOTHING_KWH_T = 1e-4


@dataclass(frozen=True)
class JKBreakageParameters:
    """JK drop-weight/rotary-breakage parameters of one ore (Table 3 of GTMMS III).

    ``A`` maximum t10 (%), ``b`` (t/kWh), ``ta`` abrasion parameter (-), ``test`` the
    breakage test they come from, ``axb_reported`` the A*b printed in the table.
    """

    A: float
    b: float
    ta: float
    test: str
    axb_reported: float


#: GTMMS III Table 3, "Ore and waste characterization tests results (After [10])" (de Paiva
#: Bueno's LKAB KA2 Survey 2).  The blend was tested in the JK rotary breakage tester (RBT),
#: the components in the JK drop-weight tester; the paper notes the RBT gives slightly
#: different figures, which can be adjusted to align with the DWT.
TABLE_3 = {
    "blend": JKBreakageParameters(A=55.9, b=1.76, ta=0.38, test="JKRBT (Survey 2 blend)",
                                  axb_reported=98.0),
    "magnetite": JKBreakageParameters(A=68.0, b=1.67, ta=0.59, test="JKDWT",
                                      axb_reported=114.0),
    "silicate": JKBreakageParameters(A=69.0, b=0.66, ta=0.13, test="JKDWT",
                                     axb_reported=45.3),
}


def t10_percent(A, b, energy_kwh_t):
    """JK breakage index t10 = A (1 - exp(-b Ecs)) (%); A in %, b in t/kWh, Ecs in kWh/t."""
    return A * (1.0 - exp(-b * energy_kwh_t))


class SwebrecTFamily:
    """The t10-tn family (*) of the module docstring (Ouchterlony 2005, Swebrec form).

    ``undulation``: the Swebrec exponent c (> 0), a number or a CasADi symbol.
    """

    def __init__(self, undulation=2.0, *, checked: bool = True):
        if checked:
            check.positive(undulation, "undulation")
        self.undulation = undulation

    def __repr__(self) -> str:
        return f"SwebrecTFamily(undulation={self.undulation!r})"

    def _weight(self, n):
        """(ln n / ln 10)^c for numeric n > 1 (a number, or CasADi if c is)."""
        ratio = np.log(np.asarray(n, dtype=float)) / math.log(10.0)
        if is_casadi(self.undulation):
            return exp(self.undulation * log(ratio))
        return ratio ** self.undulation

    def tn(self, t10_fraction, n):
        """Fraction passing parent/n, for numeric n > 1 (scalar or 1-D array)."""
        w = self._weight(n)
        return t10_fraction / (t10_fraction + (1.0 - t10_fraction) * w)

    def coarser(self, t10_fraction, n):
        """1 - t_n, the fraction coarser than parent/n, in as few operations as t_n."""
        q = (1.0 - t10_fraction) * self._weight(n)
        return q / (t10_fraction + q)


class JKT10Appearance(CumulativeAppearance):
    """JK t10 appearance function: t10 = A (1 - exp(-b Ecs)) and a t10-tn family.

    Parameters
    ----------
    A: maximum t10 (%), in (0, 100]; a number or a CasADi symbol.
    b: t/kWh, > 0; a number or a CasADi symbol.
    family: the t10-tn family (default :class:`SwebrecTFamily` with c = 2).
    progeny: "swebrec" (the family at every size) or "tn_points" (JKSimMet: interpolation
        between t2..t75 and a power-law tail below parent/75); see the module docstring.

    The JK t10 does not depend on the parent size (the A-b model); ``parent_mm`` only sets
    the scale of the progeny sizes.
    """

    def __init__(self, A, b, family=None, progeny="swebrec", reference_size_mm=None,
                 threshold_kwh_t=0.0, *, checked: bool = True):
        if checked:
            _check_a_b(A, b)
        if progeny not in PROGENY_MODES:
            raise InputError(f"progeny must be one of {list(PROGENY_MODES)}, got {progeny!r}")
        if reference_size_mm is not None:
            if checked:
                check.positive(reference_size_mm, "reference_size_mm", "mm")
        if checked:
            check.non_negative(threshold_kwh_t, "threshold_kwh_t", "kWh/t")
        self.reference_size_mm = reference_size_mm
        self.threshold_kwh_t = threshold_kwh_t
        self.A = A
        self.b = b
        self.family = SwebrecTFamily(checked=checked) if family is None else family
        self.progeny = progeny

    @classmethod
    def from_table_3(cls, ore: str, **kwargs) -> "JKT10Appearance":
        """A and b of Table 3 for "blend", "magnetite" or "silicate"."""
        try:
            row = TABLE_3[ore]
        except KeyError:
            raise InputError(f"unknown ore {ore!r}; Table 3 has {sorted(TABLE_3)}") from None
        return cls(row.A, row.b, **kwargs)

    def __repr__(self) -> str:
        return (f"JKT10Appearance(A={self.A!r}, b={self.b!r}, family={self.family!r}, "
                f"progeny={self.progeny!r})")

    def t10_fraction(self, energy_kwh_t):
        """t10 as a fraction (not %) at specific energy ``energy_kwh_t`` (kWh/t), for a
        parent at the reference size (any parent, in the size-independent JK form)."""
        return self.t10_of_parent(None, energy_kwh_t)

    def t10_of_parent(self, parent_mm, energy_kwh_t):
        """t10 (fraction) of a parent of ``parent_mm`` (eq ** of the module docstring);
        ``parent_mm`` None means a parent at the reference size."""
        e = energy_kwh_t
        if not (isinstance(self.threshold_kwh_t, (int, float)) and self.threshold_kwh_t == 0.0):
            e = smooth_positive(energy_kwh_t - self.threshold_kwh_t, THRESHOLD_SMOOTHING_KWH_T)
        b = self.b
        if self.reference_size_mm is not None and parent_mm is not None:
            b = self.b * (float(parent_mm) / self.reference_size_mm)
        return t10_percent(self.A, b, e) / 100.0

    def tn_values(self, energy_kwh_t):
        """t2, t4, t10, t25, t50, t75 (fractions) at ``energy_kwh_t``, as a vector."""
        t10 = self.t10_fraction(energy_kwh_t)
        return vector([t10 if n == 10.0 else self.family.tn(t10, n) for n in TN_POINTS])

    def _check_domain(self, parent_mm, energy_kwh_t, where=""):
        if is_casadi(energy_kwh_t):
            return
        e = float(energy_kwh_t)
        if not (np.isfinite(e) and e >= 0.0):
            raise InputError(
                f"{where}specific energy must be a finite number >= 0 kWh/t for the JK t10 "
                f"appearance function; got {e} kWh/t (parent {parent_mm:.6g} mm)"
            )
        if self.progeny == "tn_points" and e == 0.0:
            # the tail slope is ln(t50/t75), undefined when every t-value is 0
            raise InputError(
                f"{where}specific energy must be > 0 kWh/t with progeny='tn_points' (the "
                f"fine tail slope needs t50, t75 > 0); got 0 (parent {parent_mm:.6g} mm)"
            )

    def _passing_below_parent(self, x_mm, parent_mm, energy_kwh_t):
        n = parent_mm / np.asarray(x_mm, dtype=float)
        t10 = self.t10_of_parent(parent_mm, energy_kwh_t)
        if self.progeny == "swebrec":
            return self.family.tn(t10, n)
        return _interpolate_tn_points(n, t10, self.family)

    def _coarser_below_parent(self, x_mm, parent_mm, energy_kwh_t):
        if self.progeny == "swebrec" and hasattr(self.family, "coarser"):
            n = parent_mm / np.asarray(x_mm, dtype=float)
            return self.family.coarser(self.t10_of_parent(parent_mm, energy_kwh_t), n)
        return 1.0 - self._passing_below_parent(x_mm, parent_mm, energy_kwh_t)


def _interpolate_tn_points(n, t10, family):
    """B at parent/n from t2..t75: linear in ln n between the points, power law below t75.

    ``n`` numbers > 1; the interpolation weights are numbers, so B is linear in the
    (possibly symbolic) t-values.
    """
    knots_n = (1.0,) + TN_POINTS
    tvals = [1.0] + [t10 if k == 10.0 else family.tn(t10, k) for k in TN_POINTS]
    log_knots = np.log(knots_n)
    log_n = np.log(n)
    # log-log slope of the last segment (t50 -> t75), carried on as the fine tail
    tail_slope = (log(tvals[5]) - log(tvals[6])) / (log_knots[6] - log_knots[5])
    items = []
    for ln_k in log_n:
        if ln_k >= log_knots[-1]:
            items.append(tvals[6] * exp(-tail_slope * (ln_k - log_knots[-1])))
            continue
        s = int(np.searchsorted(log_knots, ln_k, side="right")) - 1
        w = (ln_k - log_knots[s]) / (log_knots[s + 1] - log_knots[s])
        items.append((1.0 - w) * tvals[s] + w * tvals[s + 1])
    return vector(items)


def _check_a_b(A, b):
    """A in (0, 100] %, b > 0 t/kWh, and A*b inside :data:`AXB_RANGE` (numbers only)."""
    check.in_range(A, "A (maximum t10, %)", 0.0, 100.0, open_low=True)
    check.positive(b, "b (t/kWh)")
    if is_casadi(A, b):
        return
    axb = float(A) * float(b)
    lo, hi = AXB_RANGE
    if not lo <= axb <= hi:
        raise InputError(
            f"A*b = {axb:.6g} lies outside [{lo:g}, {hi:g}], far from any measured ore "
            f"(GTMMS III Table 3: 45.3 to 114); check units: A in % (e.g. 68, not 0.68), "
            f"b in t/kWh"
        )
