"""Crusher by Whiten's model (unit kind ``crusher_whiten``): classification and breakage.

Whiten, W. J. (1972), "The simulation of crushing plants with models developed using multiple
spline regression", Journal of the South African Institute of Mining and Metallurgy 72(10),
257-264 [confirmed: author, title, journal, volume, issue and first page from the SAIMM
scan "v072n10p257" (8 pages, so 257-264; the last page is inferred from the page count);
a paper of the 10th APCOM symposium, no DOI]; in the form given by Napier-Munn, T. J.,
Morrell, S., Morrison, R. D. and Kojovic, T. (1996), "Mineral Comminution Circuits: Their
Operation and Optimisation", JKMRC, Brisbane [authors, title, year confirmed only from
secondary citations; "JKMRC Monograph Series in Mining and Mineral Processing 2" and the
chapter on crushers (written as chapter 6) not confirmed].

Inside the crusher a particle of size d is selected for breakage with probability C(d), the
classification function (the JK form, with K1, K2, K3 the parameters of Whiten's model):

    C(d) = 0                                   d <= K1
    C(d) = 1 - ((K2 - d) / (K2 - K1))^K3       K1 < d < K2                            (W1)
    C(d) = 1                                   d >= K2

K1 (mm): below it nothing is broken (it passes the closed-side gap unbroken); K2 (mm): above
it everything is broken (nothing coarser leaves the chamber); K3 the shape (2.3 is the usual
JK default [not confirmed: no source for the value 2.3 was found]).  K1 and K2 are related
to the closed-side setting (CSS), throughput and feed size by regressions fitted per machine
(so the SysCAD documentation above; we attributed this to Napier-Munn et al. (1996) without
checking it there); here K1, K2, K3 are given.  (The
form (W1) is confirmed as stated in the SysCAD documentation, "Crusher 2 Model Theory",
Whiten Crusher Method: C(x) = 1 - ((K2 - x)/(K2 - K1))^K3 for K1 < x < K2.  DPSIM's
"Generic Matrix Crusher" uses the same K1/K2/exponent structure with Broadbent and Callcott's
breakage function, as :func:`broadbent_callcott_matrix` does, and DPSIM's "Whiten Crusher"
credits its classification and breakage functions to Whiten, W. J., Walter, G. W. and White,
M. E. (1979), "A breakage function suitable for crusher models", 4th Tewkesbury Symposium,
Melbourne, pp. 19.1-19.3 [as cited by DPSIM; not checked further].  We did not see the
equations of Whiten's 1972 paper.)

Broken material goes by the breakage matrix B (b[i, j] the fraction of broken class j that
reports to class i, lower triangular, columns summing to 1: the project's convention,
:mod:`gtmms_casadi.appearance`) and is classified again.  With x the flow of material
presented to the classification, the balance of the crusher is x = f + B C x and the product
p = (I - C) x, so Whiten's steady-state product is

    p = (I - C) (I - B C)^-1 f                                                        (W2)

with C = diag(C(d_i)).  I - B C is lower triangular (B is), so (W2) is a forward recurrence,

    x_i = (f_i + sum_{j < i} b_ij c_j x_j) / (1 - b_ii c_i),     p_i = (1 - c_i) x_i,   (W3)

exact, O(n^2), and CasADi-friendly (no symbolic matrix inverse).  It needs b_ii c_i < 1:
a class that is always selected must not return all of its broken mass to itself.  Mass is
conserved exactly: sum_i p_i = sum_i f_i whenever the columns of B sum to 1 (1^T (I - C) x =
1^T x - 1^T C x = 1^T f).

Breakage function: any breakage matrix of the project can be passed (e.g. a JK t10 matrix from
:func:`gtmms_casadi.appearance.make_appearance`).  :func:`broadbent_callcott_matrix` builds the
classical parameter-free function of Broadbent, S. R. and Callcott, T. G. (1956), "A matrix
analysis of processes involving particle assemblies", Philosophical Transactions of the Royal
Society of London [authors' surnames, title, journal and year confirmed from DPSIM's
"Generic Matrix Crusher" reference; series A, volume 249, pages 99-123 and the initials not
confirmed]: B(x; y) = (1 - exp(-x / y)) / (1 - exp(-1)), the cumulative fraction of the
progeny of a size-y parent finer than x [this form is not confirmed against a published
statement].

Smoothness: (W1) has corners at K1 and K2 where a class's size crosses them; with
``smoothing`` > 0 the clip of (K2 - d) / (K2 - K1) to [0, 1] is rounded (backend smooth
min/max), so K1, K2 and K3 can be symbols of a calibration.  The sink class never breaks
(C = 0 there).

Units: size mm, flow t/h.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from .. import validation as check
from ..backend import fmax, fmin, is_casadi, smooth_max, smooth_min
from ..config_reader import check_cut_size, unit_bound
from ..errors import InputError
from ..sizes import SizeClasses
from .stream import Stream

KIND = "crusher_whiten"
INLETS = ("feed",)
OUTLETS = ("product",)

#: Floor of the clipped ratio u = (K2 - d) / (K2 - K1) before u^K3: keeps d(u^K3)/dK3 =
#: u^K3 ln u finite (0) at u = 0, where it is 0 * (-inf) otherwise.
_U_FLOOR = 1e-300

#: The JK default of the shape parameter K3 (the value 2.3 is not confirmed against a source).
DEFAULT_K3 = 2.3


def whiten_classification(d_mm, k1_mm, k2_mm, k3=DEFAULT_K3, smoothing=0.0,
                          *, checked: bool = True):
    """Whiten's crusher classification function C(d), eq (W1).

    Parameters
    ----------
    d_mm: sizes (mm, > 0), numpy vector or CasADi column.
    k1_mm: K1, size below which nothing breaks (mm, > 0).
    k2_mm: K2, size above which everything breaks (mm, > K1).
    k3: shape (> 0).
    smoothing: 0 for the exact clip; > 0 rounds the clip's corners over that width of the
        dimensionless ratio u (e.g. 1e-3).

    Returns
    -------
    C per size in [0, 1], non-decreasing in d.
    """
    if checked:
        check.positive(d_mm, "d_mm", "mm")
        check.positive(k1_mm, "k1_mm", "mm")
        check.positive(k2_mm, "k2_mm", "mm")
        check.positive(k3, "k3")
        check.non_negative(smoothing, "smoothing")
    if not is_casadi(k1_mm, k2_mm) and float(k2_mm) <= float(k1_mm):
        raise InputError(f"k2_mm ({float(k2_mm)} mm) must be above k1_mm ({float(k1_mm)} mm)")
    u = (k2_mm - d_mm) / (k2_mm - k1_mm)
    if not is_casadi(smoothing) and float(smoothing) == 0.0:
        u = fmin(fmax(u, _U_FLOOR), 1.0)
    else:
        u = smooth_min(smooth_max(u, 0.0, smoothing), 1.0, smoothing)
        u = fmax(u, _U_FLOOR)
    return 1.0 - u**k3


def broadbent_callcott_matrix(sizes: SizeClasses) -> np.ndarray:
    """Breakage matrix from Broadbent and Callcott's B(x; y) = (1 - e^(-x/y)) / (1 - e^(-1)).

    Parent class j breaks at its upper size y = upper[j]; b[i, j] = B(upper_i; y) -
    B(lower_i; y) for i > j (the sink takes B(lower_{n-2}; y)), b[j, j] = 1 - B(lower_j; y):
    every column sums to 1 exactly (it telescopes), the sink column is e_n.
    """
    n = sizes.n
    up, lo = sizes.upper, sizes.lower
    norm = 1.0 - np.exp(-1.0)
    b = np.zeros((n, n))
    for j in range(n - 1):
        y = up[j]

        def B(x):
            return (1.0 - np.exp(-np.asarray(x) / y)) / norm
        # passing at upper[j] (= 1), then at lower[j], ..., lower[n-1] = 0 (B(0) = 0), so
        # the differences are classes j .. n-1 and the sink collects all below x_n
        cum = np.append(1.0, B(lo[j:]))
        b[j:, j] = cum[:-1] - cum[1:]
    b[n - 1, n - 1] = 1.0
    return b


def _as_matrix_list(breakage, n_components: int, n: int, *, checked: bool = True) -> list:
    mats = list(breakage) if isinstance(breakage, (list, tuple)) else [breakage] * n_components
    if len(mats) != n_components:
        raise InputError(f"breakage needs one matrix or one per component ({n_components}), "
                         f"got {len(mats)}")
    out = []
    for k, b in enumerate(mats):
        if not is_casadi(b):
            b = np.asarray(b, dtype=float)
            if b.shape != (n, n):
                raise InputError(f"breakage matrix {k} needs shape ({n}, {n}), got {b.shape}")
            if np.any(np.abs(np.triu(b, 1)) > 0):
                raise InputError(f"breakage matrix {k} must be lower triangular (no progeny "
                                 f"coarser than the parent)")
            if checked:
                check.non_negative(b, f"breakage matrix {k}")
            sums = b.sum(axis=0)
            if np.any(np.abs(sums - 1.0) > 1e-12):
                j = int(np.flatnonzero(np.abs(sums - 1.0) > 1e-12)[0])
                raise InputError(f"breakage matrix {k}: column {j} sums to {sums[j]!r}, not 1 "
                                 f"(mass would not be conserved)")
        elif b.shape != (n, n):
            raise InputError(f"breakage matrix {k} needs shape ({n}, {n}), got {b.shape}")
        out.append(b)
    return out


def whiten_product(feed_by_class, classification, breakage):
    """Whiten's crusher product p = (I - C)(I - B C)^-1 f by the recurrence (W3).

    feed_by_class: f (t/h per class), numpy vector or CasADi column; classification: c per
    class (c of the sink should be 0); breakage: the n x n matrix B.  Numbers in, numbers out
    (vectorised numpy); any CasADi argument gives a CasADi column.
    """
    if not is_casadi(feed_by_class, classification, breakage):
        f = np.asarray(feed_by_class, dtype=float)
        c = np.asarray(classification, dtype=float)
        b = np.asarray(breakage, dtype=float)
        n = f.size
        x = np.zeros(n)
        bc = b * c[None, :]
        for i in range(n):
            denom = 1.0 - bc[i, i]
            if denom <= 0.0:
                raise InputError(f"class {i}: b_ii c_i = {bc[i, i]} >= 1, every broken "
                                 f"particle would return to its own class (I - B C singular)")
            x[i] = (f[i] + bc[i, :i] @ x[:i]) / denom
        return (1.0 - c) * x
    n = int(feed_by_class.numel()) if is_casadi(feed_by_class) else len(feed_by_class)
    f = feed_by_class if is_casadi(feed_by_class) else ca.DM(np.asarray(feed_by_class, float))
    c = classification if is_casadi(classification) else ca.DM(np.asarray(classification, float))
    numeric_b = not is_casadi(breakage)
    b = np.asarray(breakage, dtype=float) if numeric_b else breakage
    xs = []
    for i in range(n):
        acc = f[i]
        for j in range(i):
            bij = b[i, j]
            if numeric_b and bij == 0.0:
                continue            # keep the graph sparse where B is
            acc = acc + bij * c[j] * xs[j]
        xs.append(acc / (1.0 - b[i, i] * c[i]))
    x = ca.vertcat(*xs)
    return (1.0 - c) * x


def crusher_whiten(feed: Stream, *, k1_mm, k2_mm, k3=DEFAULT_K3, breakage=None,
                   smoothing=0.0, checked: bool = True) -> dict[str, Stream]:
    """Crush a stream by Whiten's model: {"product": Stream} (water passes through).

    breakage: one n x n matrix for every component, or a list with one per component;
    default :func:`broadbent_callcott_matrix` of the feed's size classes.  C is evaluated at
    each class's representative size and set to 0 in the sink.
    """
    n = feed.sizes.n
    if breakage is None:
        breakage = broadbent_callcott_matrix(feed.sizes)
    mats = _as_matrix_list(breakage, len(feed.components), n, checked=checked)
    c = whiten_classification(feed.sizes.representative, k1_mm, k2_mm, k3, smoothing,
                              checked=checked)
    c = c * feed.sizes.breaking          # the sink never breaks
    product = [whiten_product(f, c, b) for f, b in zip(feed.solids, mats)]
    return {"product": feed.with_flows(product, feed.water)}


# ------------------------------------------------------------------ flowsheet parameters

def parse_parameters(t, sizes) -> dict:
    """Validate ``[flowsheet.units.<name>]`` of a ``crusher_whiten`` unit.

    Keys: ``k1_mm`` and ``k2_mm`` (mm, K1 < K2, both inside the size grid), ``k3`` (> 0,
    default 2.3), ``breakage`` ("broadbent_callcott", the default; the project's appearance
    functions come with the circuit assembly), ``smoothing`` (>= 0, default 0).
    """
    from ..errors import ConfigError

    out = {
        "k1_mm": t.number("k1_mm", low=0.0, open_low=True, unit="mm",
                           **unit_bound("k1_mm")),
        "k2_mm": t.number("k2_mm", low=0.0, open_low=True, unit="mm",
                           **unit_bound("k2_mm")),
        "k3": t.number("k3", DEFAULT_K3, low=0.0, open_low=True, **unit_bound("k3")),
        "breakage": t.string("breakage", "broadbent_callcott", choices={"broadbent_callcott"}),
        "smoothing": t.number("smoothing", 0.0, low=0.0),
    }
    if out["k2_mm"] <= out["k1_mm"]:
        raise ConfigError(t.key("k2_mm"), f"must be above k1_mm ({out['k1_mm']:g} mm), got "
                                          f"{out['k2_mm']:g}")
    check_cut_size(out["k1_mm"], sizes, t.key("k1_mm"), t.path)
    check_cut_size(out["k2_mm"], sizes, t.key("k2_mm"), t.path)
    return out

