"""A stream of a circuit: solids by ore component and size class, plus water.

A :class:`Stream` is what flows between units (docs/circuits.md): the solids flow f[c, i]
(t/h) of ore component c in size class i (the project's classes, coarsest first, the last one
the sink below the finest sieve: :class:`~gtmms_casadi.sizes.SizeClasses`) and the water flow
w (t/h).  The values may be numpy numbers or CasADi expressions (SX/MX/DM); every helper
works on both and returns the same kind, so one unit model serves tests, plots and the
symbolic circuit.

Storage: ``solids`` is a list with one size vector per component (a numpy 1-D array or a
CasADi column of length n), ``water`` a scalar.  :meth:`Stream.vector` flattens it
component-major (all classes of component 0, then component 1, ..., then water), the layout
the circuit assembly will give each stream's variables; :meth:`Stream.from_vector` reads it
back.

Size helpers reuse the project's conventions rather than re-deriving them:
``passing`` is :meth:`SizeClasses.passing_from_retained`, ``p80_mm``/``size_at_passing`` is
:func:`gtmms_casadi.sizes.size_at_passing` (linear in (log size, passing) between the
sieves) and ``passing_at`` is :func:`gtmms_casadi.sizes.passing_at`.

Units: size mm, flow t/h.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import casadi as ca
import numpy as np

from .. import validation as check
from ..backend import as_numpy, concat, is_casadi, length, total
from ..errors import InputError
from ..sizes import SizeClasses, passing_at, size_at_passing


#: Rounding admitted below 0 in a flow computed as a difference (feed - other outlets), relative
#: to the largest flow of the vector: no check ever clamps, but 1e-17 t/h is not an error.
FLOW_ROUNDING = 1e-12


def _check_flow(value, name: str) -> None:
    check.finite(value, name)
    arr = np.atleast_1d(np.asarray(value, dtype=float))
    scale = float(np.max(np.abs(arr))) if arr.size else 0.0
    bad = arr < -FLOW_ROUNDING * max(scale, 1.0)
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise InputError(f"{name} must be >= 0 t/h; entry {i} is {arr[i]}")


def _numeric_or_casadi(value):
    """A numpy float array for numbers, the CasADi object otherwise."""
    if is_casadi(value):
        return value
    return np.asarray(value, dtype=float)


@dataclass(frozen=True)
class Stream:
    """Solids by component and size class (t/h) and water (t/h) of one stream.

    Attributes
    ----------
    components: ore component names, in the order of ``solids``.
    sizes: the size classes (n classes, coarsest first, the last the sink).
    solids: one vector per component, length n, t/h (numpy or CasADi).
    water: water flow, t/h (number or CasADi scalar).
    """

    components: tuple[str, ...]
    sizes: SizeClasses
    solids: tuple
    water: object = 0.0

    def __post_init__(self):
        comps = tuple(self.components)
        if not comps:
            raise InputError("a stream needs at least one component")
        if len(set(comps)) != len(comps):
            raise InputError(f"stream components must be distinct, got {list(comps)}")
        solids = tuple(_numeric_or_casadi(s) for s in self.solids)
        if len(solids) != len(comps):
            raise InputError(f"solids needs one size vector per component ({len(comps)}), "
                             f"got {len(solids)}")
        n = self.sizes.n
        for c, s in zip(comps, solids):
            if length(s) != n:
                raise InputError(f"solids of component {c!r} needs {n} values (one per size "
                                 f"class), got {length(s)}")
            if is_casadi(s) and s.shape != (n, 1):
                raise InputError(f"solids of component {c!r} must be a CasADi column ({n} x 1), "
                                 f"got {s.shape[0]} x {s.shape[1]}")
            if not is_casadi(s):
                _check_flow(s, f"solids of component {c!r}")
        water = self.water if is_casadi(self.water) else float(self.water)
        if not is_casadi(water):
            _check_flow(water, "water")
        object.__setattr__(self, "components", comps)
        object.__setattr__(self, "solids", solids)
        object.__setattr__(self, "water", water)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_matrix(cls, components: Sequence[str], sizes: SizeClasses, solids_tph,
                    water_tph=0.0) -> "Stream":
        """From a (C x n) array (numpy) or CasADi matrix of solids flows (t/h)."""
        C = len(components)
        if is_casadi(solids_tph):
            m = solids_tph
            if m.shape == (sizes.n, C) and m.shape != (C, sizes.n):
                m = m.T
            if m.shape != (C, sizes.n):
                raise InputError(f"solids needs shape ({C}, {sizes.n}), got {m.shape}")
            rows = [m[c, :].T for c in range(C)]
        else:
            m = np.asarray(solids_tph, dtype=float)
            if m.ndim == 1 and C == 1:
                m = m[None, :]
            if m.shape != (C, sizes.n):
                raise InputError(f"solids needs shape ({C}, {sizes.n}), got {m.shape}")
            rows = [m[c] for c in range(C)]
        return cls(tuple(components), sizes, tuple(rows), water_tph)

    @classmethod
    def zero(cls, components: Sequence[str], sizes: SizeClasses) -> "Stream":
        """An empty stream (no solids, no water)."""
        return cls(tuple(components), sizes, tuple(np.zeros(sizes.n) for _ in components), 0.0)

    @classmethod
    def symbolic(cls, name: str, components: Sequence[str], sizes: SizeClasses,
                 sym=ca.SX) -> tuple["Stream", object]:
        """A stream of fresh CasADi symbols and the symbol vector (layout of :meth:`vector`)."""
        n, C = sizes.n, len(components)
        v = sym.sym(name, C * n + 1)
        return cls.from_vector(components, sizes, v), v

    @classmethod
    def from_vector(cls, components: Sequence[str], sizes: SizeClasses, v) -> "Stream":
        """Read a stream from its flat vector (component-major solids, then water)."""
        n, C = sizes.n, len(components)
        if length(v) != C * n + 1:
            raise InputError(f"a stream vector for {C} component(s) x {n} classes needs "
                             f"{C * n + 1} entries, got {length(v)}")
        if not is_casadi(v):
            v = np.asarray(v, dtype=float).ravel()
        rows = tuple(v[c * n:(c + 1) * n] for c in range(C))
        return cls(tuple(components), sizes, rows, v[C * n])

    def with_flows(self, solids: Sequence, water) -> "Stream":
        """A stream with the same components and classes and new flows."""
        return Stream(self.components, self.sizes, tuple(solids), water)

    # ------------------------------------------------------------------ values
    @property
    def n_classes(self) -> int:
        return self.sizes.n

    @property
    def is_symbolic(self) -> bool:
        return is_casadi(self.water, *self.solids)

    def vector(self):
        """Flat vector: solids of component 0 (n classes), ..., then water."""
        return concat(list(self.solids) + [self.water])

    def component(self, name: str):
        """Size vector (t/h) of one component."""
        try:
            return self.solids[self.components.index(name)]
        except ValueError:
            raise InputError(f"unknown component {name!r}; the stream has "
                             f"{list(self.components)}") from None

    def blend(self):
        """Solids of all components together, by size class (t/h)."""
        out = self.solids[0]
        for s in self.solids[1:]:
            out = out + s
        return out

    def solids_tph(self, component: str | None = None):
        """Total solids (t/h) of a component or of the blend."""
        return total(self.blend() if component is None else self.component(component))

    def total_tph(self):
        """Solids plus water (t/h)."""
        return self.solids_tph() + self.water

    def solids_mass_fraction(self, guard_tph: float = 1e-12):
        """Solids / (solids + water), written so that an empty stream gives 0, not 0/0."""
        s = self.solids_tph()
        return s / (s + self.water + guard_tph)

    def solids_volume_m3ph(self, densities_t_m3: Sequence[float], *, checked: bool = True):
        """Volume flow of solids (m3/h) with one density (t/m3) per component."""
        if len(densities_t_m3) != len(self.components):
            raise InputError(f"densities need one value per component "
                             f"({len(self.components)}), got {len(densities_t_m3)}")
        if checked:
            check.positive(list(densities_t_m3), "densities_t_m3", "t/m3")
        out = 0.0
        for s, rho in zip(self.solids, densities_t_m3):
            out = out + total(s) / rho
        return out

    # ------------------------------------------------------------------ sizes
    def passing(self, component: str | None = None):
        """Cumulative fraction passing each sieve (component or blend); total must be > 0."""
        f = self.blend() if component is None else self.component(component)
        return self.sizes.passing_from_retained(f)

    def passing_percent(self, component: str | None = None):
        """Cumulative % passing each sieve (numbers: NaN when the stream holds no solids)."""
        f = self.blend() if component is None else self.component(component)
        if not is_casadi(f) and float(np.sum(f)) <= 0.0:
            return np.full(self.sizes.n, np.nan)
        return 100.0 * self.passing(component)

    def size_at_passing(self, fraction: float, component: str | None = None):
        """Size (mm) at which the cumulative passing reaches ``fraction`` (P80: 0.8).

        The project's convention, :func:`gtmms_casadi.sizes.size_at_passing`: linear
        in (log size, passing) between the sieves.  Numbers give a float (NaN when the stream
        holds no solids); symbols a CasADi scalar.
        """
        check.in_range(fraction, "fraction", 0.0, 1.0, open_low=True, open_high=True)
        f = self.blend() if component is None else self.component(component)
        numeric = not is_casadi(f)
        if numeric and float(np.sum(f)) <= 0.0:
            return float("nan")
        value = size_at_passing(self.sizes, self.passing(component), fraction)
        return float(as_numpy(ca.DM(value)).ravel()[0]) if numeric else value

    def p80_mm(self, component: str | None = None):
        """P80 (mm) of a component or the blend (see :meth:`size_at_passing`)."""
        return self.size_at_passing(0.8, component)

    def passing_at(self, size_mm: float, component: str | None = None):
        """Cumulative fraction passing ``size_mm`` (the project's interpolation,
        :func:`gtmms_casadi.sizes.passing_at`: smooth in the flows)."""
        value = passing_at(self.sizes, self.passing(component), float(size_mm))
        return value if is_casadi(value) else float(value)

    def numeric(self) -> "Stream":
        """The same stream with CasADi DM values turned into numpy (symbols raise)."""
        values = (*self.solids, self.water)
        if any(isinstance(v, (ca.SX, ca.MX)) for v in values):
            raise InputError("numeric(): the stream holds CasADi symbols; evaluate it first")
        return Stream(self.components, self.sizes,
                      tuple(as_numpy(s).ravel() for s in self.solids),
                      float(np.ravel(as_numpy(self.water))[0]))


def check_compatible(streams: Sequence[Stream], where: str = "streams") -> None:
    """Raise unless all streams share components (same order) and size classes."""
    if not streams:
        raise InputError(f"{where}: at least one stream is needed")
    first = streams[0]
    for k, s in enumerate(streams[1:], start=1):
        if s.components != first.components:
            raise InputError(f"{where}: stream {k} has components {list(s.components)}, "
                             f"stream 0 has {list(first.components)}")
        if s.sizes.n != first.sizes.n or not np.allclose(s.sizes.sieves, first.sizes.sieves,
                                                        rtol=1e-12, atol=0.0):
            raise InputError(f"{where}: stream {k} is on a different size grid than stream 0")


def split_by_partition(feed: Stream, partition, water_fraction) -> tuple[Stream, Stream]:
    """Split a stream by a partition: (coarse, fine).

    ``partition`` is the fraction of each size class of the feed that reports to the first
    (coarse) outlet: one vector for every component, or a list with one per component;
    ``water_fraction`` the fraction of the feed water that goes with it.  The second outlet
    gets the rest, written as feed - first so that the split conserves every component and
    class to rounding (the unit tests check it to 1e-12).
    """
    parts = list(partition) if isinstance(partition, (list, tuple)) else \
        [partition] * len(feed.components)
    if len(parts) != len(feed.components):
        raise InputError(f"partition needs one vector or one per component "
                         f"({len(feed.components)}), got {len(parts)}")
    coarse = [p * f for p, f in zip(parts, feed.solids)]
    fine = [f - c for f, c in zip(feed.solids, coarse)]
    w_coarse = water_fraction * feed.water
    return (feed.with_flows(coarse, w_coarse),
            feed.with_flows(fine, feed.water - w_coarse))
