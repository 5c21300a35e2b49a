"""Mass-conserving maps between two size grids: a mill of a circuit on size classes of its own.

A mill unit whose definition has other size classes than the circuit's (``grid_mapping =
"redistribute"`` on its unit, docs/circuits.md) takes its inlet stream from the circuit's
grid to its own, and its discharge back, by

    f_to = R f_from,    R[j, i] = |I_i  ^  J_j| / |I_i|                                 (G1)

with |.| the length in ln(size): I_i the interval of class i of the grid the mass comes
from, J_j that of class j of the grid it goes to.  The classes' intervals are
[s_{i+1}, s_i] (sieves s coarsest first); the sink's is [s_{n-1} / r, s_{n-1}], one class of
the grid's finest sieve ratio r = s_{n-2} / s_{n-1} below its last sieve (the interval whose
geometric mean is :attr:`gtmms_casadi.sizes.SizeClasses.representative` of the sink).  The
target's top class reaches up to infinity and its sink down to 0, so the target's intervals
cover every size: every column of R sums to 1 and the map conserves the mass of every
component exactly.  Inside a class the mass is taken as uniform in ln(size) (our choice: the
simplest that is exact for equal grids, R = I, and for a grid that is a refinement of the
other); the map from a coarse grid to a fine one spreads each class over its sub-classes by
that rule, so detail the coarse grid does not hold is not made up, and the map back
(:func:`redistribution_matrix` of the reverse pair) collects it again exactly (for a
refinement, R_back R_forward = I).

Units: sizes mm; flows t/h.
"""

from __future__ import annotations

import numpy as np


def class_intervals_ln(sieves_mm) -> np.ndarray:
    """(n, 2) array of [ln lower, ln upper] of each class of the grid (the sink's lower end
    one finest ratio below the last sieve, see the module docstring)."""
    s = np.asarray(sieves_mm, dtype=float)
    ln = np.log(s)
    lower = np.append(ln[1:], ln[-1] - (ln[-2] - ln[-1]))
    return np.column_stack([lower, ln])


def redistribution_matrix(from_sieves_mm, to_sieves_mm) -> np.ndarray:
    """R (n_to x n_from) of eq (G1): the mass of each class of the ``from`` grid shared
    between the classes of the ``to`` grid by their overlap in ln(size); columns sum to 1."""
    src = class_intervals_ln(from_sieves_mm)
    dst = class_intervals_ln(to_sieves_mm)
    dst[0, 1] = np.inf          # the top class takes everything coarser
    dst[-1, 0] = -np.inf        # the sink everything finer
    lo = np.maximum(dst[:, None, 0], src[None, :, 0])
    hi = np.minimum(dst[:, None, 1], src[None, :, 1])
    overlap = np.clip(hi - lo, 0.0, None)
    R = overlap / (src[:, 1] - src[:, 0])[None, :]
    # rounding only: the target's intervals partition the line
    return R / R.sum(axis=0, keepdims=True)
