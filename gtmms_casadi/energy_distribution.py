"""Distribution of mill energy over size classes (GTMMS III section 3.2; Cleary et al. 2008).

Two things are distributed:

1. **Specific energy per breakage event** E_i (kWh/t) by size class, from a DEM-derived
   table (GTMMS III Fig 4: the DEM resolves particles down to about 4 mm for a 130 mm top
   size).  Inside the table's range E is interpolated linearly in (log size, log energy);
   above the coarsest tabulated size it is held at the coarsest value.  Below the finest
   tabulated size the paper extends the curve by assumption: classes of 2-5 mm see the
   highest specific energy, and below a *turning point* (2 mm) the energy falls because fine
   particles travel in the slurry and are seldom caught in collisions; the shape of this fine
   tail is a fitting parameter.  Our form of that tail (the paper gives it only as a figure)
   is a plateau at the finest tabulated energy times a smooth fall-off

       f(x) = exp(-q * w * ln(1 + exp(ln(x_t / x) / w))),

   i.e. f = (x / x_t)^q well below the turning point x_t, f -> 1 well above it, with a
   smoothing width w (in ln units) so that E is differentiable in x_t and q, which
   calibration varies.  The fall-off is applied at every size; above 2 x_t it changes E by
   at most 1 - f(2 x_t) (1.5 % at the defaults).

2. **Share of power absorbed by each size class** of a component.  Cleary, Sinnott and Morrison (2008, "DEM prediction of particle flows in grinding processes")
   Tables IV and V: the ratio "% energy / % area" stays close to 1 across rock classes
   (0.79-1.31), while "% energy / % mass" rises from 0.37-0.56 for balls to 2.6-3.2 for the
   finest rock.  So by default a class absorbs power in proportion to its surface area,
   m_i / (rho x_i) for spheres; a mass basis and a per-size efficiency table (a DEM's
   "% energy / % mass" by size) are the alternatives.

The default LKAB KA2 table (`gtmms_casadi/data/lkab_ka2_dem_energy.csv`) is an assumption:
the paper shows the distribution only as a figure, so the file records a curve of the
described shape, with magnitudes to be calibrated (see its header).
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import validation as check
from .backend import exp, fabs, fmax, is_casadi, log, total
from .config_reader import read_text_file
from .errors import InputError

DATA_DIR = Path(__file__).parent / "data"

#: Default turning point of the fine tail (mm), GTMMS III section 3.2.
DEFAULT_TURNING_MM = 2.0
#: Default exponent q of the fine tail (assumption; a fitting parameter).
DEFAULT_TAIL_EXPONENT = 1.0
#: Default smoothing width of the fine tail (ln units).
DEFAULT_TAIL_WIDTH = 0.25


@dataclass(frozen=True)
class DEMEnergyTable:
    """Specific energy per breakage event vs size, from a DEM (sizes mm, energies kWh/t).

    Sizes must be strictly monotone (either direction) and positive; energies positive.
    Stored coarsest first.
    """

    sizes_mm: np.ndarray
    energy_kwh_t: np.ndarray
    source: str = ""

    def __post_init__(self):
        x = np.asarray(self.sizes_mm, dtype=float).ravel()
        e = np.asarray(self.energy_kwh_t, dtype=float).ravel()
        where = f" in {self.source}" if self.source else ""
        if x.size != e.size:
            raise InputError(f"DEM table{where}: {x.size} sizes but {e.size} energies")
        if x.size < 2:
            raise InputError(f"DEM table{where} needs at least 2 rows, got {x.size}")
        check.positive(x, f"DEM table size (mm){where}", "mm")
        check.positive(e, f"DEM table specific energy (kWh/t){where}", "kWh/t")
        if x[0] < x[-1]:
            x, e = x[::-1].copy(), e[::-1].copy()
        check.strictly_decreasing(x, f"DEM table sizes{where} (must be sorted, no repeats)")
        object.__setattr__(self, "sizes_mm", x)
        object.__setattr__(self, "energy_kwh_t", e)

    @classmethod
    def from_csv(cls, path) -> "DEMEnergyTable":
        """Read a CSV with columns ``size_mm, specific_energy_kwh_t`` (mm, kWh/t); '#' starts
        a comment.  UTF-8 (a byte-order mark is dropped); every mistake, the file's (not
        found, not UTF-8, ...) or a row's (wrong number of cells, not a number), raises an
        :class:`InputError` naming the file and, for a row, its line."""
        path = Path(path)
        text = read_text_file(path, "DEM energy table",
                              error=lambda message: InputError(f"{path}: {message}"))
        rows = [(lineno, [c.strip() for c in row]) for lineno, row in
                enumerate(csv.reader(io.StringIO(text, newline="")), start=1)
                if row and any(c.strip() for c in row) and not row[0].lstrip().startswith("#")]
        if not rows:
            raise InputError(f"{path}: no rows")
        hline, header = rows[0]
        if [h.lower() for h in _without_trailing_blanks(header)] != \
                ["size_mm", "specific_energy_kwh_t"]:
            raise InputError(f"{path}: line {hline}: header must be "
                             f"'size_mm,specific_energy_kwh_t', got {','.join(header)!r}")
        sizes, energies = [], []
        for lineno, row in rows[1:]:
            cells = _without_trailing_blanks(row)
            if len(cells) != 2:
                raise InputError(f"{path}: line {lineno}: {len(cells)} cell(s) "
                                 f"({','.join(row)!r}); a row is size_mm,specific_energy_kwh_t")
            try:
                sizes.append(float(cells[0]))
                energies.append(float(cells[1]))
            except ValueError:
                raise InputError(f"{path}: line {lineno}: not numeric: {','.join(row)!r}") \
                    from None
        return cls(np.array(sizes), np.array(energies), source=str(path))

    @classmethod
    def lkab_ka2(cls) -> "DEMEnergyTable":
        """The shipped LKAB KA2 table (an assumption of shape per GTMMS III Fig 4)."""
        return cls.from_csv(DATA_DIR / "lkab_ka2_dem_energy.csv")

    def interpolate(self, x_mm, *, checked: bool = True) -> np.ndarray:
        """E at sizes x (numbers): log-log linear inside the table, flat outside it."""
        x = np.asarray(x_mm, dtype=float)
        if checked:
            check.positive(x, "x_mm", "mm")
        lx = np.log(self.sizes_mm[::-1])
        le = np.log(self.energy_kwh_t[::-1])
        return np.exp(np.interp(np.log(x), lx, le))


def _without_trailing_blanks(cells: list[str]) -> list[str]:
    """A CSV row without the empty cells a spreadsheet leaves at its end."""
    out = list(cells)
    while out and not out[-1]:
        out.pop()
    return out


def fine_tail_factor(x_mm, turning_mm=DEFAULT_TURNING_MM, exponent=DEFAULT_TAIL_EXPONENT,
                     width=DEFAULT_TAIL_WIDTH, *, checked: bool = True):
    """Smooth fall-off of specific energy below the turning point (dimensionless, in (0, 1]).

    f(x) = exp(-q w ln(1 + exp(ln(x_t / x) / w))) ~ (x / x_t)^q for x << x_t, -> 1 for
    x >> x_t.  Our form of the paper's assumed tail (GTMMS III section 3.2, Fig 4).
    ``x_mm`` numbers; ``turning_mm`` and ``exponent`` may be CasADi symbols.
    """
    if checked:
        check.positive(x_mm, "x_mm", "mm")
        check.positive(turning_mm, "turning_mm", "mm")
        check.non_negative(exponent, "exponent")
        check.positive(width, "width")
    z = (log(turning_mm) - np.log(np.asarray(x_mm, dtype=float))) / width
    if not is_casadi(turning_mm, exponent, width):
        softplus = np.logaddexp(0.0, z)
    else:
        # log(1 + e^z) = max(z, 0) + log(1 + e^-|z|): the same function, no overflow
        softplus = fmax(z, 0.0) + log(1.0 + exp(-fabs(z)))
    return exp(-exponent * width * softplus)


def specific_energy(x_mm, table: DEMEnergyTable, turning_mm=DEFAULT_TURNING_MM,
                    exponent=DEFAULT_TAIL_EXPONENT, width=DEFAULT_TAIL_WIDTH, scale=1.0,
                    *, checked: bool = True):
    """Specific energy per breakage event at class sizes x (kWh/t).

    E(x) = scale * E_DEM(max(x, x_DEM,min)) * f(x): the DEM table (log-log interpolation),
    a plateau at its finest value below it (the 2-5 mm peak of GTMMS III section 3.2) and the
    fine tail :func:`fine_tail_factor`.  ``scale`` (dimensionless) multiplies the whole curve
    (a calibration handle for DEM magnitudes).  Returns numpy for numeric parameters, CasADi
    otherwise; ``x_mm`` are numbers (class representative sizes).
    """
    x = np.asarray(x_mm, dtype=float)
    if checked:
        check.positive(x, "x_mm", "mm")
        check.positive(scale, "scale")
    base = table.interpolate(np.maximum(x, table.sizes_mm[-1]), checked=checked)
    factor = fine_tail_factor(x, turning_mm, exponent, width, checked=checked)
    return scale * (base * factor)


def class_efficiency(x_mm, sizes_mm, efficiency):
    """Per-size power-absorption efficiency from a table (log-size interpolation, flat ends).

    ``efficiency`` is e.g. a DEM's "% energy / % mass" by size (Cleary et al. 2008, Tables IV-V);
    numbers only.
    """
    xs = np.asarray(sizes_mm, dtype=float)
    ef = np.asarray(efficiency, dtype=float)
    check.positive(xs, "efficiency table sizes", "mm")
    check.positive(ef, "efficiency table values")
    order = np.argsort(xs)
    if np.any(np.diff(xs[order]) <= 0):
        raise InputError("efficiency table sizes must not repeat")
    return np.interp(np.log(np.asarray(x_mm, dtype=float)), np.log(xs[order]), ef[order])


def absorption_weights(x_mm, density_t_m3, basis: str = "area", efficiency=None,
                       *, checked: bool = True):
    """Weight w_i per unit mass of class i, so that class i absorbs power in proportion
    to w_i m_i (1/t).

    basis ``"area"``: w_i = 1 / (rho x_i) (surface area of spheres per unit mass up to the
    factor 6, which cancels; Cleary et al. 2008 Tables IV-V, "% energy / % area" ~ 1);
    ``"mass"``: w_i = 1;  ``"table"``: w_i = efficiency_i (a per-size "% energy / % mass"
    vector, e.g. from :func:`class_efficiency`).
    """
    x = np.asarray(x_mm, dtype=float)
    if checked:
        check.positive(x, "x_mm", "mm")
        check.positive(density_t_m3, "density_t_m3", "t/m3")
    if basis == "area":
        return 1.0 / (density_t_m3 * x)
    if basis == "mass":
        return np.ones_like(x)
    if basis == "table":
        if efficiency is None:
            raise InputError("absorption basis 'table' needs an efficiency per class")
        ef = np.asarray(efficiency, dtype=float)
        if checked:
            check.positive(ef, "efficiency")
        if ef.shape != x.shape:
            raise InputError(f"efficiency needs {x.size} values, got {ef.size}")
        return ef
    raise InputError(f"absorption basis must be 'area', 'mass' or 'table', got {basis!r}")


def power_shares(holdup_t, weights, guard_t=1e-9):
    """Share of a component's power absorbed by each class: w_i m_i / sum_j w_j m_j.

    Sums to 1 for any hold-up with positive total; at an empty component (all m = 0) the
    guard ``guard_t`` (t, spread with the mean weight) keeps it finite, giving shares of 0.
    """
    wm = weights * holdup_t
    w_mean = float(np.mean(weights))
    return wm / (total(wm) + guard_t * w_mean)
