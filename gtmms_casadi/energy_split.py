"""Energy split between ore components (GTMMS III, section 2.1).

The grinding energy of a mill segment is shared between its components (magnetite,
silicate, grinding media, ...).  Two sub-models:

* **volumetric**: S_c = phi_c, each component takes its volumetric share (the classical rule);
* **stiffness** (probability-based, GTMMS III eqs 5-18, in N-component form):
  a collision between components c and d happens with probability phi_c phi_d (eqs 6-8);
  collisions of like particles give all their energy to that component, and a c-d collision
  gives component c the share k_d / (k_c + k_d) (eqs 3-4, 13-16; the softer component takes
  more).  Summed over collision partners

      S_c = phi_c^2 + sum_{d != c} 2 phi_c phi_d k_d / (k_c + k_d),

  which for two components is eqs 17-18 and sums to (sum_c phi_c)^2 = 1.

The adjustment factor A_c = S_c / phi_c (eqs 21, 28-29) multiplies the energy a component
sees relative to the volumetric rule.  Dividing out phi_c symbolically gives

      A_c = phi_c + sum_{d != c} 2 phi_d k_d / (k_c + k_d),

the N-component form of eqs 22-23, finite at phi_c = 0 (its limit there is
2 sum_d phi_d k_d / (k_c + k_d), e.g. eq 24 for the soft component).

``phi`` is the volumetric fraction *in the mill contents* of the segment (it depends on the
hold-up, so in the mill model the split is a symbolic function of the state).

Stiffness k = Y / (1 - mu) from Young's modulus Y and Poisson's ratio mu (eq 37, after
Tavares and King); the paper takes k_m = 230 GPa, k_s = 350 GPa.

Grinding media (steel balls) are one more component with its own stiffness: it takes its
share of the energy in the split and never breaks (the mill model gives it no breakage).

All functions take vectors over components (numpy 1-D arrays or CasADi columns) and return
the same kind.
"""

from __future__ import annotations

from . import validation as check
from .backend import is_casadi, length, vector
from .errors import InputError


def stiffness_from_youngs_modulus(youngs_modulus_gpa, poisson_ratio):
    """Particle stiffness k = Y / (1 - mu) (GPa), GTMMS III eq 37 (after Tavares and King).

    Parameters
    ----------
    youngs_modulus_gpa: Young's modulus Y (GPa), > 0.
    poisson_ratio: Poisson's ratio mu, in [0, 0.5) for a stable isotropic solid.
    """
    check.positive(youngs_modulus_gpa, "youngs_modulus_gpa", "GPa")
    check.in_range(poisson_ratio, "poisson_ratio", 0.0, 0.5, open_high=True)
    return youngs_modulus_gpa / (1.0 - poisson_ratio)


def _check(phi, stiffness=None, *, checked: bool = True):
    if not is_casadi(phi):
        if checked:
            check.fractions_sum_to_one(phi, "phi (volumetric fractions)", tol=1e-9)
    if stiffness is not None:
        if checked:
            check.positive(stiffness, "stiffness", "GPa")
        if length(phi) != length(stiffness):
            raise InputError(
                f"phi and stiffness must have one entry per component; got {length(phi)} "
                f"and {length(stiffness)}"
            )


def relative_stiffness(stiffness, *, checked: bool = True):
    """psi[c][d] = k_d / (k_c + k_d): share of a c-d collision's energy taken by c (eqs 13-16).

    Returns a nested list (components x components) of numbers or CasADi scalars;
    psi[c][c] = 1/2 and psi[c][d] + psi[d][c] = 1.
    """
    if checked:
        check.positive(stiffness, "stiffness", "GPa")
    n = length(stiffness)
    return [[stiffness[d] / (stiffness[c] + stiffness[d]) for d in range(n)] for c in range(n)]


def collision_probabilities(phi):
    """Probability of each collision pair type, P[c][d] (GTMMS III eqs 6-8).

    P[c][c] = phi_c^2 (like particles) and, for c != d, P[c][d] = 2 phi_c phi_d (either order),
    so the entries with c <= d sum to 1.  Returned as a nested list.
    """
    _check(phi)
    n = length(phi)
    return [[phi[c] * phi[c] if c == d else 2.0 * phi[c] * phi[d] for d in range(n)]
            for c in range(n)]


def volumetric_split(phi, *, checked: bool = True):
    """Energy split by volumetric ratio alone: S_c = phi_c (GTMMS III eq 26)."""
    _check(phi, checked=checked)
    return phi


def stiffness_split(phi, stiffness, *, checked: bool = True):
    """Probability-based energy split ratio S_c (GTMMS III eqs 17-18, N-component form).

    Parameters
    ----------
    phi: volumetric fraction of each component in the mill contents (sums to 1).
    stiffness: stiffness of each component (GPa, > 0); only ratios matter.

    Returns
    -------
    S: share of the segment's grinding energy taken by each component (sums to 1).
    """
    _check(phi, stiffness, checked=checked)
    n = length(phi)
    psi = relative_stiffness(stiffness, checked=checked)
    shares = []
    for c in range(n):
        s = phi[c] * phi[c]
        for d in range(n):
            if d != c:
                s = s + 2.0 * phi[c] * phi[d] * psi[c][d]
        shares.append(s)
    return vector(shares)


def adjustment_factors(phi, stiffness, *, checked: bool = True):
    """Energy split adjustment factor A_c = S_c / phi_c in closed form (eqs 22-23, 28-29).

    A_c = phi_c + sum_{d != c} 2 phi_d k_d / (k_c + k_d): finite at phi_c = 0, equal to 1 for
    every component when all stiffnesses are equal, > 1 for the softest component.
    """
    _check(phi, stiffness, checked=checked)
    n = length(phi)
    psi = relative_stiffness(stiffness, checked=checked)
    factors = []
    for c in range(n):
        a = phi[c]
        for d in range(n):
            if d != c:
                a = a + 2.0 * phi[d] * psi[c][d]
        factors.append(a)
    return vector(factors)


def split(kind: str, phi, stiffness=None, *, checked: bool = True):
    """Energy split ratios and adjustment factors by sub-model name.

    kind: ``"volumetric"`` (S = phi, A = 1) or ``"stiffness"`` (eqs 17-18, 22-23).
    Returns (S, A) as vectors over components.
    """
    if kind == "volumetric":
        s = volumetric_split(phi, checked=checked)
        return s, 0.0 * s + 1.0
    if kind == "stiffness":
        if stiffness is None:
            raise InputError("the stiffness energy split needs a stiffness (GPa) per component")
        return (stiffness_split(phi, stiffness, checked=checked),
                adjustment_factors(phi, stiffness, checked=checked))
    raise InputError(f"energy split kind must be 'volumetric' or 'stiffness', got {kind!r}")
