"""The wide-size-range 4D appearance function of GTMMS III (eqs 30-32 and 36, Table 1).

Source: "Evolution of a generic, dynamic and multicomponent tumbling mill model structure
incorporating a wide-range 4D appearance function" (the GTMMS III paper),
section 2.2.  The four dimensions are progeny size x, parent size X, specific energy E and
the cumulative fraction B:

    B(x)  = 1 - exp(ln(0.2) (x / P80)^m)                                      (eq 30)
    P80   = exp[(10 X^3 + alpha X^2 + beta X + 1) exp(gamma E^delta)] - 1      (eq 31, mm)
    m     = exp[lambda X^eta E^kappa / (1 + phi X^0.02 + psi E^0.1) - 5]       (eq 32)

with X = parent size / X_top and E = specific energy / E_top (dimensionless); the discrete
breakage matrix follows from eq 36 (see :mod:`gtmms_casadi.appearance.base`).  By
construction B(P80) = 1 - 0.2 = 0.8 at every parent size and energy: P80 is the 80 % passing
size of the progeny and m the Weibull-type shape.

Reading of eq 31 (ours, not the paper's text): the typesetting leaves open whether the
"- 1" is inside the outer exponent.  We read it *outside*, P80 = exp[...] - 1: with gamma < 0 this gives P80 -> 0 as the energy grows, where the
inside reading would tend to a floor of e^-1 mm with no physical reason; and at the
drop-weight test's top size and energy (63 mm, 2.5 kWh/t) it gives a t10 closer to the JK
t10 of the paper's Table 3 than the inside reading does (tests/test_appearance_four_d.py
checks this for both Table 1 ores).

X_top and E_top are the top size and top specific energy of the breakage tests the
parameters were fitted to (defaults 63 mm and 2.5 kWh/t, the standard JK drop-weight
test's); they are part of the parameter set, not a maximum over the mill state.  They and
alpha..psi may be CasADi symbols (calibration).

Outside the fitted sizes (docs/model.md, "The 4D function outside its fitted size range")
---------------------------------------------------------------------------------------
Table 1 was fitted to drop-weight tests "over the standard sizes from 11 mm upwards" (section
2.2) up to X_top; the paper gives no rule outside.  As printed, eq 31's P80 tends to
exp(exp(gamma E^delta)) - 1 (up to 1.72 mm) as the parent goes to 0, so below about 1 mm most
of the progeny would lie above the parent (the class would hardly break), and above X_top the
cubic 10 X^3 blows up.  By default both sides are self-similar: a parent outside
[fit_bottom, X_top] gets the progeny distribution relative to its size (B of x / parent) of
the parent X' at the nearest edge, at the same energy, P80(X) = X P80(X') / X', m(X) = m(X')
(the JK model's size-independent t10-tn family, Napier-Munn et al. 1996), with X' leaving X
C2-smoothly (:func:`c2_clamp_above`) over ln 2 below fit_bottom and 0.1 above X_top.  Inside
the fitted range eqs 30-32 are evaluated exactly as printed.

Domain
------
m needs 1 + phi X^0.02 + psi E^0.1 > 0 (with Table 1's negative phi and psi this fails at
very high energy, e.g. above about 120 kWh/t for silicate at 130 mm) and P80 needs
10 X^3 + alpha X^2 + beta X + 1 > 0 (true for both Table 1 sets at every X >= 0).  For
numbers, a parent size or energy that is not > 0 (or NaN), or a point outside this domain,
raises :class:`InputError` naming the parent size and energy.  For CasADi symbols nothing
can be checked when the graph is built: a non-positive energy gives NaN (fractional power
of a negative number), a denominator crossing zero makes m jump from its cap (1e13) to
about 0 (B goes from a step at P80 to 0.8 everywhere below the parent) - the caller keeps
the energies inside
(0, :meth:`FourDAppearance.max_energy_kwh_t`), e.g. as bounds in the NLP.

Numerics: (x/P80)^m is computed as exp(z), z = m (ln x - ln P80), with z capped at 7 by
fmin.  Above the cap exp(ln(0.2) e^z) < 1e-700, so B is exactly 1 in double precision on
both sides and the cap changes neither values nor derivatives; it keeps exp(z) finite when
m is large (small energies with kappa < 0).  For z -> -inf, B -> 0 without overflow.  The
exponent of m is capped at 30 (m <= 1e13) for the same reason: near the edge of the domain
(denominator -> 0+) m would overflow to inf and give 0 * inf = NaN at x = P80; with m that
large B is already a step at P80 (it differs from the uncapped B only for x within about
1e-12 of P80), so the cap changes nothing elsewhere.

In the symbolic model's graph (issue 24) (x/P80)^m is built along each run of sizes in
geometric progression as exp(z_a) q^k, q = exp(m dln x) (one exp per run, not per size), with
z_a capped at 600 in place of the cap at 7: the same values (exp(ln(0.2) w) is 0 for any
w > e^6.2) and finite derivatives at any m (:func:`_geometric_powers`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import casadi as ca
import numpy as np

from .. import validation as check
from ..backend import exp, fmax, fmin, is_casadi, log, power
from ..errors import InputError
from .base import CumulativeAppearance

#: Cap of z = m ln(x / P80) (see the module docstring): exp(ln(0.2) e^7) = exp(-1766) = 0.
Z_CAP = 7.0
#: How parents coarser than x_top are treated (see :class:`FourDAppearance`).
ABOVE_TOP_RULES = ("self_similar", "extrapolate")
#: How parents finer than the smallest tested size are treated (see :class:`FourDAppearance`).
BELOW_FIT_RULES = ("self_similar", "as_printed")
#: Smallest parent size of the breakage tests Table 1 was fitted to (mm): "JKDWT breakage
#: tests over the standard sizes from 11 mm upwards" (GTMMS III section 2.2).
FIT_BOTTOM_MM = 11.0
#: Width (natural-log units of parent size) of the C2 blend above x_top: eqs 31-32 are
#: evaluated up to x_top e^(w/2) (5 % above x_top) and the progeny are self-similar beyond.
ABOVE_TOP_BLEND_LN = 0.1
#: Width (ln units) of the C2 blend below the fitted bottom size: eqs 31-32 are evaluated
#: down to fit_bottom e^(-w/2) = fit_bottom / sqrt(2) and the progeny are self-similar below.
BELOW_FIT_BLEND_LN = math.log(2.0)
#: Cap of ln m (m <= e^30 = 1e13): B is a step at P80 long before (module docstring).
LOG_M_CAP = 30.0
LN_0_2 = math.log(0.2)


@dataclass(frozen=True)
class FourDParameters:
    """Fitted parameters of the wide-size-range 4D appearance function (eqs 31-32).

    ``alpha, beta`` (size) and ``gamma, delta`` (energy) shape P80 (eq 31); ``lambda_,
    eta`` (size) and ``kappa`` (energy) shape m (eq 32).  ``phi_4d`` and ``psi_4d`` are the
    coefficients of X^0.02 and E^0.1 in the denominator of m (the paper's phi and psi in
    eq 32 and Table 1); they are *not* the volumetric fraction phi or the stiffness ratio
    psi of the energy split (section 2.1), hence the suffix.  All dimensionless; any field
    may be a CasADi symbol.
    """

    alpha: float
    beta: float
    gamma: float
    delta: float
    lambda_: float
    eta: float
    kappa: float
    phi_4d: float
    psi_4d: float

    def __post_init__(self):
        for f in fields(self):
            check.finite(getattr(self, f.name), f"FourDParameters.{f.name}")


#: GTMMS III Table 1, "The 4D appearance function model parameters for silicate and
#: magnetite", fitted to JK drop-weight tests of the LKAB KA2 components (de Paiva Bueno,
#: standard sizes from 11 mm upwards; section 2.2).  The paper gives no blend set.
TABLE_1 = {
    "magnetite": FourDParameters(alpha=-21.63, beta=17.16, gamma=-1.34, delta=0.27,
                                 lambda_=1.17, eta=-0.04, kappa=-0.11,
                                 phi_4d=-0.55, psi_4d=-0.20),
    "silicate": FourDParameters(alpha=-21.80, beta=16.47, gamma=-1.05, delta=0.32,
                                lambda_=0.74, eta=-0.08, kappa=-0.20,
                                phi_4d=-0.55, psi_4d=-0.30),
}


def c2_clamp_above(u, width):
    """A C2 saturation of u at the edge u = 0 (ln-size units): the identity for u <= 0.

        g(u) = u                                     u <= 0
             = w q(u / w),  q(t) = t - t^3 + t^4 / 2   0 < u < w
             = w / 2                                 u >= w

    q(0) = 0, q'(0) = 1, q''(0) = 0 and q'(1) = q''(1) = 0, so g is twice continuously
    differentiable everywhere (IPOPT, IDAS), non-decreasing (q'(t) = (1 - t)^2 (1 + 2 t)) and
    exactly the identity on the side u <= 0.  ``width = 0`` gives min(u, 0) (a kink).
    Numbers or CasADi (u and width; a numeric width must be >= 0).
    """
    if not is_casadi(width) and float(width) == 0.0:
        return fmin(u, 0.0)
    t = fmin(fmax(u / width, 0.0), 1.0)
    return width * (t - t**3 + 0.5 * t**4) + fmin(u, 0.0)


def c2_clamp_below(u, width):
    """The mirror of :func:`c2_clamp_above`: the identity for u >= 0, saturating at -w/2."""
    return -c2_clamp_above(-u, width)


def _lookup_parameters(parameters) -> FourDParameters:
    if isinstance(parameters, FourDParameters):
        return parameters
    if isinstance(parameters, str):
        try:
            return TABLE_1[parameters]
        except KeyError:
            raise InputError(
                f"unknown 4D parameter set {parameters!r}; Table 1 has {sorted(TABLE_1)}"
            ) from None
    raise InputError(
        f"parameters must be a FourDParameters or one of {sorted(TABLE_1)}, got {parameters!r}"
    )


class FourDAppearance(CumulativeAppearance):
    """Wide-size-range 4D appearance function (GTMMS III eqs 30-32, 36).

    Parameters
    ----------
    parameters: a :class:`FourDParameters`, or "magnetite" / "silicate" for Table 1.
    x_top_mm: top size of the breakage tests (mm), default 63 (JK drop-weight test);
        a number > 0 or a CasADi symbol.
    e_top_kwh_t: top specific energy of the breakage tests (kWh/t), default 2.5;
        a number > 0 or a CasADi symbol.
    above_top: parents coarser than x_top: ``"self_similar"`` (default) breaks them like a
        parent at the top of the fitted range scaled up, P80(X) = X P80(X') / X' and
        m(X) = m(X'), with X' = X for X <= 1 and X' rising C2-smoothly to its cap
        e^(w/2) (w = ``above_top_blend_ln``, 0.1: 5 % above x_top), so eq 31's cubic is not
        extrapolated beyond the tests it was fitted to; ``"extrapolate"`` evaluates eqs
        31-32 at any X.  Extrapolated, the cubic 10 X^3 makes P80 grow as exp(exp(X^3)):
        for Table 1's magnetite at low energy P80 / X rises from 0.9 at X = 1 to ~80 at
        X = 1.6, so the coarsest rocks never break, their hold-up grows without bound as the
        size grid is refined, and no converged steady state exists.
    above_top_blend_ln: w above (>= 0); 0 is the plain clamp X' = min(X, 1) (before issue 12).
    below_fit: parents finer than ``fit_bottom_mm`` (the smallest size of the breakage tests,
        11 mm for Table 1): ``"self_similar"`` (default) gives them the relative progeny
        distribution (B as a function of x / parent) of a parent at the bottom of the fitted
        range, at the same energy, reached C2-smoothly over ``below_fit_blend_ln`` (ln 2:
        eqs 31-32 are used down to fit_bottom / sqrt(2)); ``"as_printed"`` evaluates eqs
        31-32 at any size.  As printed, P80 tends to exp(exp(gamma E^delta)) - 1 (up to
        1.72 mm) as the parent size goes to 0, whatever the parent, so below about 1 mm most
        of the progeny would be coarser than the parent (docs/model.md, "The 4D function
        outside its fitted size range").
    fit_bottom_mm: the smallest tested parent size (mm, a number > 0).  If it is not below
        x_top (a normaliser fitted far from the tests' sizes) the fitted range is empty: the
        lower rule lifts X' to fit_bottom, the upper one caps it, and every parent gets the
        relative progeny of X' = e^(w/2) (still continuous and C2).
    below_fit_blend_ln: the blend width below (>= 0; 0 is a plain clamp).
    """

    def __init__(self, parameters="magnetite", x_top_mm=63.0, e_top_kwh_t=2.5,
                 above_top: str = "self_similar", *, below_fit: str = "self_similar",
                 fit_bottom_mm: float = FIT_BOTTOM_MM,
                 above_top_blend_ln: float = ABOVE_TOP_BLEND_LN,
                 below_fit_blend_ln: float = BELOW_FIT_BLEND_LN, checked: bool = True):
        if above_top not in ABOVE_TOP_RULES:
            raise InputError(f"above_top must be one of {ABOVE_TOP_RULES}, got {above_top!r}")
        if below_fit not in BELOW_FIT_RULES:
            raise InputError(f"below_fit must be one of {BELOW_FIT_RULES}, got {below_fit!r}")
        self.above_top = above_top
        self.below_fit = below_fit
        self.parameters = _lookup_parameters(parameters)
        if checked:
            check.positive(x_top_mm, "x_top_mm", "mm")
            check.positive(e_top_kwh_t, "e_top_kwh_t", "kWh/t")
            check.positive(fit_bottom_mm, "fit_bottom_mm", "mm")
            check.non_negative(above_top_blend_ln, "above_top_blend_ln")
            check.non_negative(below_fit_blend_ln, "below_fit_blend_ln")
        if is_casadi(fit_bottom_mm, above_top_blend_ln, below_fit_blend_ln):
            raise InputError("fit_bottom_mm and the blend widths must be numbers")
        self.x_top_mm = x_top_mm
        self.e_top_kwh_t = e_top_kwh_t
        self.fit_bottom_mm = float(fit_bottom_mm)
        self.above_top_blend_ln = float(above_top_blend_ln)
        self.below_fit_blend_ln = float(below_fit_blend_ln)

    def __repr__(self) -> str:
        return (f"FourDAppearance({self.parameters!r}, x_top_mm={self.x_top_mm!r}, "
                f"e_top_kwh_t={self.e_top_kwh_t!r}, above_top={self.above_top!r}, "
                f"below_fit={self.below_fit!r})")

    # --- the three equations, on dimensionless size X and energy E ---------------------

    def _dimensionless(self, parent_mm, energy_kwh_t):
        return parent_mm / self.x_top_mm, energy_kwh_t / self.e_top_kwh_t

    def _p80_exponent(self, X, E):
        """u of eq 31, P80 = exp(u) - 1 (our reading)."""
        p = self.parameters
        size_polynomial = ((10.0 * X + p.alpha) * X + p.beta) * X + 1.0
        return size_polynomial * exp(p.gamma * power(E, p.delta))

    def _m_denominator(self, X, E):
        p = self.parameters
        return 1.0 + p.phi_4d * power(X, 0.02) + p.psi_4d * power(E, 0.1)

    def _m(self, X, E):
        p = self.parameters
        log_m = p.lambda_ * power(X, p.eta) * power(E, p.kappa) / self._m_denominator(X, E) - 5.0
        return exp(fmin(log_m, LOG_M_CAP))

    def _log_size_in_fit(self, parent_mm):
        """(ln X, ln X'): the parent's dimensionless size and the size at which eqs 31-32 are
        evaluated (X' = X inside [fit_bottom, x_top]; C2-saturated outside, by the rules).

        ``parent_mm`` are numbers (class pivots); X' is symbolic when x_top is.
        """
        parent = np.asarray(parent_mm, dtype=float)
        log_x = np.log(parent) - log(self.x_top_mm)
        log_in = log_x
        if self.below_fit == "self_similar":
            # ln(parent / fit_bottom) is a number: the blend acts in mm, whatever x_top
            u = np.log(parent / self.fit_bottom_mm)
            log_in = log_in + (c2_clamp_below(u, self.below_fit_blend_ln) - u)
        if self.above_top != "extrapolate":
            log_in = c2_clamp_above(log_in, self.above_top_blend_ln)
        return log_x, log_in

    def _log_p80_and_m(self, parent_mm, energy_kwh_t):
        """ln P80 (P80 in mm) and m of a parent, with the rules outside the fitted sizes.

        Outside, the progeny are self-similar: ln P80 = ln P80(X') + ln(X / X'), m = m(X').
        """
        _, E = self._dimensionless(parent_mm, energy_kwh_t)
        log_x, log_in = self._log_size_in_fit(parent_mm)
        if self.above_top == "extrapolate" and self.below_fit == "as_printed":
            X = parent_mm / self.x_top_mm
            return log(exp(self._p80_exponent(X, E)) - 1.0), self._m(X, E)
        X_in = exp(log_in)
        log_p80 = log(exp(self._p80_exponent(X_in, E)) - 1.0) + (log_x - log_in)
        return log_p80, self._m(X_in, E)

    def p80_mm(self, parent_mm, energy_kwh_t):
        """P80 of the progeny (mm), eq 31 read with the "- 1" outside the exponent."""
        return exp(self._log_p80_and_m(parent_mm, energy_kwh_t)[0])

    def shape_m(self, parent_mm, energy_kwh_t):
        """Shape parameter m of eq 30 (-), eq 32."""
        return self._log_p80_and_m(parent_mm, energy_kwh_t)[1]

    def max_energy_kwh_t(self, parent_mm: float) -> float:
        """Energy (kWh/t) at which the denominator of m reaches 0 for this parent size.

        The 4D function is defined for energies below this value (numbers only; ``inf``
        when the denominator stays positive at every energy).
        """
        p = self.parameters
        if is_casadi(p.phi_4d, p.psi_4d, self.x_top_mm, self.e_top_kwh_t):
            raise InputError("max_energy_kwh_t needs numeric parameters, x_top_mm and e_top_kwh_t")
        check.positive(parent_mm, "parent_mm", "mm")
        head = 1.0 + p.phi_4d * float(np.exp(self._log_size_in_fit(float(parent_mm))[1])) ** 0.02
        if head <= 0.0:
            return 0.0
        if p.psi_4d >= 0.0:
            return math.inf
        return float(self.e_top_kwh_t * (head / -p.psi_4d) ** 10.0)

    # --- domain and evaluation ----------------------------------------------------------

    def domain_margins(self, parent_mm, energy_kwh_t):
        """(denominator of m, P80 exponent u) per parent: both must stay > 0 in the domain.

        Elementwise over parents and energies; symbolic when the energies (or X_top, E_top)
        are, so a solver can check its answer without rebuilding matrices.
        """
        _, E = self._dimensionless(np.asarray(parent_mm, dtype=float), energy_kwh_t)
        X = exp(self._log_size_in_fit(parent_mm)[1])
        return self._m_denominator(X, E), self._p80_exponent(X, E)

    def _check_domain(self, parent_mm, energy_kwh_t, where=""):
        if is_casadi(energy_kwh_t):
            return
        e = float(energy_kwh_t)
        if not (np.isfinite(e) and e > 0.0):
            raise InputError(
                f"{where}specific energy must be a finite number > 0 kWh/t for the 4D "
                f"appearance function; got {e} kWh/t (parent {parent_mm:.6g} mm)"
            )
        _, E = self._dimensionless(parent_mm, e)
        X = exp(self._log_size_in_fit(parent_mm)[1])
        den = self._m_denominator(X, E)
        u = self._p80_exponent(X, E)
        at = f"parent {parent_mm:.6g} mm, energy {e:.6g} kWh/t"
        if not is_casadi(den) and not den > 0.0:
            raise InputError(
                f"{where}4D appearance function outside its domain at {at}: the denominator "
                f"1 + phi_4d X^0.02 + psi_4d E^0.1 of m is {float(den):.6g} (must be > 0; "
                f"X = parent/x_top, E = energy/e_top)"
            )
        if not is_casadi(u) and not (u > 0.0 and np.isfinite(u)):
            raise InputError(
                f"{where}4D appearance function outside its domain at {at}: P80 = exp(u) - 1 "
                f"needs a finite u > 0, got u = {float(u):.6g}"
            )

    def _coarser_below_parent(self, x_mm, parent_mm, energy_kwh_t):
        """1 - B = exp(ln(0.2) (x/P80)^m), eq 30 (fraction; x_mm in mm, numbers).

        Symbolic m or P80 (the model's graph): along a run of sizes in geometric progression
        (the pivots and sieves of a sqrt-2 series) (x/P80)^m = exp(z_a) q^k, q = exp(m dln x),
        one exp per run instead of one per size (:func:`_geometric_powers`), and no cap at
        Z_CAP: the powers stay <= e^600 (finite, with their derivatives) and
        exp(ln(0.2) w) is exactly 0 for every w > e^6.2 as for the capped e^Z_CAP.
        """
        # per-parent sub-expressions, shared by every progeny size of this parent
        log_p80, m = self._log_p80_and_m(parent_mm, energy_kwh_t)
        log_x = np.log(np.asarray(x_mm, dtype=float))
        if not is_casadi(log_p80, m):
            z = fmin(m * (log_x - log_p80), Z_CAP)
            return exp(LN_0_2 * exp(z))
        return exp(_geometric_powers(log_x, log_p80, m, scale=LN_0_2))

    def _passing_below_parent(self, x_mm, parent_mm, energy_kwh_t):
        return 1.0 - self._coarser_below_parent(x_mm, parent_mm, energy_kwh_t)


#: Cap of the exponent of the first size of a geometric run (:func:`_geometric_powers`):
#: e^600 = 4e260 stays finite with its derivatives (headroom 1e48 below the overflow).
RUN_ANCHOR_CAP = 600.0
#: A size is on a geometric run if its ln x is within this (ln units) of the run's first
#: ln x plus k steps: m times it bounds the change in z (1e-14 at m = 1).
RUN_STEP_TOL = 1e-14


def _geometric_runs(log_x: np.ndarray):
    """Split the indices of ``log_x`` (numbers) into runs [a, b) of equal decreasing steps.

    A run of length 1 is a single size.  Only decreasing steps are joined, so the powers
    q^k = exp(m dln x)^k of a run are <= 1 and never overflow.
    """
    runs, a, n = [], 0, log_x.size
    while a < n:
        b = a + 1
        step = log_x[b] - log_x[a] if b < n else 0.0
        # a run needs three sizes: a pair alone costs as many exps either way, and the
        # parent's own point (just below the parent) then joins no run it is not part of
        if step < 0.0 and b + 1 < n and abs(log_x[b + 1] - log_x[a] - 2 * step) <= RUN_STEP_TOL:
            b += 1
            while b < n and abs(log_x[b] - (log_x[a] + (b - a) * step)) <= RUN_STEP_TOL:
                b += 1
        runs.append((a, b))
        a = b
    return runs


def _geometric_powers(log_x: np.ndarray, log_p80, m, scale: float = 1.0):
    """scale exp(m (ln x - ln P80)) at each size (a CasADi column; eq 30's (x/P80)^m times
    ``scale``, ln 0.2 for eq 30: the product is taken once per run, not once per size).

    Along a run of equal steps h < 0 in ln x (:func:`_geometric_runs`) the powers are
    exp(z_a) q^k, q = exp(m h) <= 1, z_a the run's first (largest) exponent.  Overflow guard:
    z_a is capped at :data:`RUN_ANCHOR_CAP` (its exp and derivatives stay finite at any m
    <= e^30).  1 - B = exp(ln(0.2) w) is exactly 0 for w > e^6.2, so the anchor cap changes
    a value only if z_a > 600 and a later size of the run has z below 6.2, i.e.
    m |ln x_a - ln x_k| > 593 (a run spanning e^6 = 400x in size needs m > 100, where
    eq 30 is a step at P80 on the grid's scale).  Sizes off any run get their own exp.
    """
    items, ratios = [], {}       # q by step: runs of the same step (pivots, sieves) share it
    for a, b in _geometric_runs(log_x):
        e = scale * exp(fmin(m * (float(log_x[a]) - log_p80), RUN_ANCHOR_CAP))
        items.append(e)
        if b - a > 1:
            step = float(log_x[a + 1] - log_x[a])
            known = [h for h in ratios if abs(h - step) <= RUN_STEP_TOL / len(log_x)]
            if not known:
                ratios[step] = exp(m * step)
            q = ratios[known[0] if known else step]
            for _ in range(a + 1, b):
                e = e * q
                items.append(e)
    return ca.vertcat(*items)
