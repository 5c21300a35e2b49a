"""Readers of the configuration's TOML: tables that name the key path of every mistake.

:class:`_Table` reads one TOML table, checks each value's type and range as it is read and,
when the section is finished, names any key that was not used (a typo).  The size grid's
reader (:func:`_sieves`) and :func:`read_text_file` (the text of a UTF-8 file, or an error
saying why not) live here too, so that every file format of the package (configurations,
flowsheets, surveys, sweeps) reads through the same code; :mod:`gtmms_casadi.config` builds
the mill's configuration with them.
"""

from __future__ import annotations

import codecs
import difflib
import functools
import math
import re
from pathlib import Path

import numpy as np

from .errors import ConfigError

_MISSING = object()


class _Table:
    """A TOML table being read: tracks which keys were used so unknown ones can be named."""

    def __init__(self, data: dict, path: str):
        if not isinstance(data, dict):
            raise ConfigError(path, f"must be a table, got {type(data).__name__}")
        self.data = data
        self.path = path
        self.used: set[str] = set()
        self.asked: set[str] = set()        # keys looked for with has(): allowed too

    def key(self, name: str) -> str:
        return f"{self.path}.{name}" if self.path else name

    def has(self, name: str) -> bool:
        self.asked.add(name)
        return name in self.data

    def raw(self, name: str, default=_MISSING):
        self.used.add(name)
        if name not in self.data:
            if default is _MISSING:
                raise ConfigError(self.key(name), "missing value" + self._misspelt(name))
            return default
        return self.data[name]

    def _misspelt(self, name: str) -> str:
        """A hint for a missing required key: the table's keys not read yet that are close to
        it (difflib, as a sweep's unknown key is matched: :data:`NEAR_CUTOFF`), e.g. ``diameter``
        for ``diameter_m``.  A key that is a key name of the package's readers
        (:func:`_key_names`: ``water_tph`` beside a missing ``rate_tph``, ``xm_mm`` beside
        ``xg_mm``) is left out: a sibling key, not a typo."""
        others = [k for k in self.data if isinstance(k, str) and k not in _key_names()
                  and k not in self.used | self.asked]
        near = difflib.get_close_matches(name, others, n=3, cutoff=NEAR_CUTOFF)
        if not near:
            return ""
        given = ", ".join(repr(k) for k in near)
        where = f"[{self.path}] has" if self.path else "the file has"
        return f"; {where} {given}: did you mean {name!r} there?"

    def table(self, name: str, required: bool = False) -> "_Table":
        value = self.raw(name, _MISSING if required else {})
        return _Table(value, self.key(name))

    def number(self, name: str, default=_MISSING, *, low=None, high=None, open_low=False,
               open_high=False, unit: str = "", why: str = "") -> float:
        """A number in the range; ``why`` says why the upper bound (a plausibility bound:
        the message then gives the whole range and the reason)."""
        value = self.raw(name, default)
        return _as_number(value, self.key(name), low, high, open_low, open_high, unit, why)

    def integer(self, name: str, default=_MISSING, *, low=None) -> int:
        value = self.raw(name, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(self.key(name), f"must be an integer, got {value!r}")
        if low is not None and value < low:
            raise ConfigError(self.key(name), f"must be >= {low}, got {value}")
        return value

    def string(self, name: str, default=_MISSING, choices=None) -> str:
        value = self.raw(name, default)
        if not isinstance(value, str):
            raise ConfigError(self.key(name), f"must be a string, got {value!r}")
        if choices is not None and value not in choices:
            raise ConfigError(self.key(name), f"must be one of {sorted(choices)}, got {value!r}")
        return value

    def boolean(self, name: str, default=_MISSING) -> bool:
        value = self.raw(name, default)
        if not isinstance(value, bool):
            raise ConfigError(self.key(name), f"must be true or false, got {value!r}")
        return value

    def numbers(self, name: str, default=_MISSING, *, low=None, high=None, open_low=False,
                unit: str = "", length: int | None = None, why: str = "") -> np.ndarray:
        value = self.raw(name, default)
        if value is None:
            return None
        key = self.key(name)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(key, f"must be a list of numbers, got {value!r}")
        out = np.array([_as_number(v, f"{key}[{i}]", low, high, open_low, False, unit, why)
                        for i, v in enumerate(value)], dtype=float)
        if length is not None and out.size != length:
            raise ConfigError(key, f"needs {length} values, got {out.size}")
        return out

    def matrix(self, name: str) -> np.ndarray:
        value = self.raw(name)
        key = self.key(name)
        if not isinstance(value, list) or not all(isinstance(r, list) for r in value):
            raise ConfigError(key, "must be a list of rows (lists of numbers)")
        rows = [[_as_number(v, f"{key}[{i}][{j}]", None, None, False, False, "")
                 for j, v in enumerate(r)] for i, r in enumerate(value)]
        if len({len(r) for r in rows}) != 1:
            raise ConfigError(key, "rows must all have the same length")
        return np.array(rows, dtype=float)

    def finish(self, allowed_extra: set[str] | None = None, known=()):
        """Raise for any key that was not read (a typo or an unsupported option).

        The message lists the keys allowed here: those read, those asked about
        (:meth:`has`), and ``known`` (every key of the table, also those this file does not
        use, e.g. the optional sections of a configuration)."""
        unknown = set(self.data) - self.used - (allowed_extra or set())
        if unknown:
            name = sorted(unknown)[0]
            allowed = sorted(self.used | self.asked | set(known))
            near = difflib.get_close_matches(name, allowed, n=3, cutoff=NEAR_CUTOFF) \
                if isinstance(name, str) else []
            hint = f"; did you mean {' or '.join(repr(k) for k in near)}?" if near else ""
            raise ConfigError(self.key(name), f"unknown key (allowed here: {allowed}){hint}")


#: How close (difflib ratio) a key of the file must be to a missing one to be named as its
#: likely misspelling; the cutoff of a sweep's unknown-key match (``sweep.keys``).
NEAR_CUTOFF = 0.6


#: A key name read by a table reader: ``t.number("diameter_m"``, ``ct.has("fine_mm"`` ...
_READ_KEY = re.compile(r"\.(?:number|numbers|integer|string|boolean|table|raw|has|matrix)"
                       r"\(\s*\"([A-Za-z_][A-Za-z0-9_]*)\"")


@functools.cache
def _key_names() -> frozenset[str]:
    """Every key name the package's readers read by a literal name (their source scanned
    once, on the first missing key: the error path only), so that a sibling key of the
    schema is not offered as a misspelling."""
    names = set()
    for path in Path(__file__).parent.rglob("*.py"):
        names.update(_READ_KEY.findall(path.read_text(encoding="utf-8")))
    return frozenset(names)


def _as_number(value, key, low, high, open_low, open_high, unit, why="") -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(key, f"must be a number, got {value!r}")
    try:
        v = float(value)
    except OverflowError:   # an integer beyond the float range (10**400)
        raise ConfigError(key, f"must be finite, got an integer of {len(str(abs(value)))} "
                               f"digits") from None
    if not math.isfinite(v):
        raise ConfigError(key, f"must be finite, got {v}")
    u = f" {unit}" if unit else ""
    if low is not None and (v <= low if open_low else v < low):
        raise ConfigError(key, f"must be {'>' if open_low else '>='} {low}{u}, got {v}")
    if high is not None and (v >= high if open_high else v > high):
        if why:
            lo = "(-inf" if low is None else f"{'(' if open_low else '['}{low:g}"
            raise ConfigError(key, f"must lie in {lo}, {high:g}{')' if open_high else ']'}{u} "
                                   f"({why}), got {v:g}")
        raise ConfigError(key, f"must be {'<' if open_high else '<='} {high}{u}, got {v}")
    return v


#: Plausibility bounds (upper limits) of the configuration's unbounded numbers, by key path
#: (``*`` a component's name): (highest value, why).  Not physical laws: generous limits
#: beyond any real tumbling mill, which catch a unit slip or a runaway number before it
#: overflows in the model (1e300 m gave an OverflowError in the volume pi D^2 L / 4, and
#: numpy overflow warnings further on).  docs/config.md lists them.
_WIDEST_MILL = "the largest tumbling mills are about 13 m across"
_LONGEST_MILL = "mill bodies are at most a few diameters long"
_COARSE_1M = (1000.0, "1 m, coarser than any mill feed")
_COARSE_5M = (5000.0, "5 m, coarser than any mill feed")
_PORT_1M = (1000.0, "1 m, wider than any grate or pebble port")
_LINE_FLOW = (1e5, "beyond any grinding line (thousands of t/h)")
_CHARGE = (1e5, "1e5 t, beyond the charge of any mill")
_WIDTH_LN = (10.0, "a width in ln size of order 1")
_BREAKAGE_RATE = (1e5, "a breakage rate above 1e5 1/h breaks a class in a fraction of a second")
_STIFFEST = (2000.0, "stiffer than diamond (about 1000 GPa)")
_MEDIA_DENSITY = (25.0, "denser than any metal used for media (steel 7.8 t/m3)")
_ENERGY = (1e4, "far above any specific breakage energy")
_FACTOR = (100.0, "a calibration factor of order 1")
_A_WEEK = (1e4, "1e4 min is a week")
PLAUSIBILITY_BOUNDS = {
    "mill.diameter_m": (20.0, _WIDEST_MILL),
    "mill.length_m": (30.0, _LONGEST_MILL),
    "mill.installed_power_kw": (1e5, "beyond any mill motor (a few tens of MW at most)"),
    "mill.ball_density_t_m3": _MEDIA_DENSITY,
    "mill.ball_stiffness_gpa": _STIFFEST,
    "power.cone_length_m": (20.0, _LONGEST_MILL),
    "power.trunnion_diameter_m": (20.0, _WIDEST_MILL),
    "power.k": (10.0, "Morrell's k (heat losses and the like) is 1.26"),
    "power.austin_k": (100.0, "Austin's fitted K is 10.6"),
    "power.austin_a": (100.0, "Austin's fitted A is 1.03"),
    "breakage.efficiency": (100.0, "a calibration factor of order 1 (the examples fit 0.3-1.5)"),
    "breakage.a_per_h": _BREAKAGE_RATE,
    "breakage.alpha": (10.0, "Austin's exponent is of order 1"),
    "breakage.mu_mm": _COARSE_1M,
    "breakage.big_lambda": (100.0, "Austin's Lambda is of order 1-10"),
    "breakage.rates_per_h": _BREAKAGE_RATE,
    "energy.scale": (1e4, ("a multiplier of the DEM energies: fits give order 1, and at "
                           "1e4 no ore breaks")),
    "energy.fine_tail_turning_mm": _COARSE_1M,
    "energy.fine_tail_exponent": (10.0, "a shape exponent of order 1"),
    "energy.fine_tail_width": _WIDTH_LN,
    "transport.rate_per_h": (1e4, "above 1e4 1/h the mill body empties in under a second"),
    "transport.reference_holdup_t": _CHARGE,
    "transport.exponent": (10.0, "a hold-up exponent of order 1"),
    "transport.width_ln": _WIDTH_LN,
    "transport.*.transition_mm": _COARSE_1M,
    "transport.*.fine_mm": _COARSE_1M,
    "discharge.xg_mm": _PORT_1M,
    "discharge.xm_mm": _PORT_1M,
    "discharge.xp_mm": _PORT_1M,
    "discharge.flow_scale": (100.0, "a calibration multiplier of order 1"),
    "discharge.width_ln": _WIDTH_LN,
    "discharge.rates_per_h": (1e5, ("a discharge rate above 1e5 1/h empties a class in a "
                                   "fraction of a second")),
    "discharge.water_rate_per_h": (1e5, ("a discharge rate above 1e5 1/h empties the water in "
                                        "a fraction of a second")),
    "feed.rate_tph": _LINE_FLOW,
    "feed.water_tph": _LINE_FLOW,
    "components.*.density_t_m3": (25.0, "denser than any mineral (gold 19.3 t/m3)"),
    "components.*.stiffness_gpa": _STIFFEST,
    "components.*.feed_sizes_mm": _COARSE_5M,
    "appearance.*.x_top_mm": _COARSE_5M,
    "appearance.*.e_top_kwh_t": _ENERGY,
    "appearance.*.fit_bottom_mm": _COARSE_5M,
    "appearance.*.b": (100.0, "the JK parameter b is of order 0.1-10 t/kWh"),
    "appearance.*.reference_size_mm": _COARSE_5M,
    "appearance.*.threshold_kwh_t": _ENERGY,
    "sizes.top_mm": _COARSE_5M,
    "sizes.bottom_mm": _COARSE_5M,
    "sizes.sieves_mm": _COARSE_5M,
    "sizes.ratio": (10.0, "a sieve ratio of order sqrt(2)"),
    "initial.holdup_t": _CHARGE,
    "initial.water_t": _CHARGE,
    "limits.feed_min_tph": _LINE_FLOW,
    "limits.feed_max_tph": _LINE_FLOW,
    # the flowsheet's units (gtmms_casadi/units/), by key name (``*`` the unit's name)
    "flowsheet.units.*.diameter_m": (20.0, _WIDEST_MILL),
    "flowsheet.units.*.length_m": (30.0, _LONGEST_MILL),
    "flowsheet.units.*.installed_power_kw": (1e5, "beyond any mill motor (a few tens of MW "
                                                  "at most)"),
    "flowsheet.units.*.ball_density_t_m3": _MEDIA_DENSITY,
    "flowsheet.units.*.rd_per_h": _BREAKAGE_RATE,
    "flowsheet.units.*.rd_sizes_mm": _COARSE_1M,
    "flowsheet.units.*.residence_min": _A_WEEK,
    "flowsheet.units.*.k1_mm": _COARSE_1M,
    "flowsheet.units.*.k2_mm": _COARSE_1M,
    "flowsheet.units.*.k3": (100.0, "the classification curve's shape exponent is of order 1 "
                                    "(the default 2.3)"),
    "flowsheet.units.*.cyclone_mm": (5000.0, "5 m, beyond the largest hydrocyclones (about "
                                             "1.4 m across)"),
    "flowsheet.units.*.liquid_density_t_m3": (25.0, "denser than any mineral"),
    "flowsheet.units.*.viscosity_cp": (1e4, "1e4 cP is a paste, not a cyclone feed"),
    "flowsheet.units.*.factor": _FACTOR,
    "flowsheet.units.*.d50c_mm": _COARSE_1M,
    "flowsheet.units.*.alpha": (100.0, "the sharpness of a screen's curve is of order 1-10"),
    "flowsheet.units.*.beta": (100.0, "a fish-hook parameter of order 1"),
    "flowsheet.units.*.area_m2": (1e4, "1e4 m2, a hectare of sump"),
    "flowsheet.units.*.water_addition_tph": _LINE_FLOW,
}


def plausible(key: str) -> dict:
    """``high`` and ``why`` of a key's plausibility bound (:data:`PLAUSIBILITY_BOUNDS`), as
    keyword arguments of :meth:`_Table.number`; ``key`` the generic path (``*`` for a
    component)."""
    high, why = PLAUSIBILITY_BOUNDS[key]
    return {"high": high, "why": f"plausibility bound: {why}"}


def unit_bound(name: str) -> dict:
    """:func:`plausible` of a flowsheet unit's key ``name`` (``flowsheet.units.*.NAME``)."""
    return plausible(f"flowsheet.units.*.{name}")


#: Most size classes a configuration may have: the breakage matrices grow as n^2 per
#: component and segment (96 classes build in seconds; 200 would take minutes).
MAX_CLASSES = 160


def _sieves(t: _Table) -> tuple[np.ndarray, str]:
    from .sizes import SizeClasses, sqrt2_series

    if t.has("sieves_mm"):
        if t.has("top_mm") or t.has("bottom_mm"):
            raise ConfigError(t.path, "give either sieves_mm or top_mm/bottom_mm, not both")
        s = t.numbers("sieves_mm", low=0.0, open_low=True, unit="mm",
                      **plausible("sizes.sieves_mm"))
        _check_decreasing(s, t.key("sieves_mm"))
    else:
        top = t.number("top_mm", low=0.0, open_low=True, unit="mm", **plausible("sizes.top_mm"))
        bottom = t.number("bottom_mm", 0.038, low=0.0, open_low=True, unit="mm",
                          **plausible("sizes.bottom_mm"))
        ratio = t.number("ratio", 2**0.5, low=1.0, open_low=True, **plausible("sizes.ratio"))
        if bottom >= top:
            raise ConfigError(t.key("bottom_mm"), f"must be below top_mm ({top}), got {bottom}")
        s = sqrt2_series(top, bottom, ratio)
    rule = t.string("breakage_matrix", "pivot", choices=("parent_mean", "pivot", "sieve"))
    t.finish()
    SizeClasses(s)  # final consistency check
    if s.size > MAX_CLASSES:
        raise ConfigError(t.path, f"{s.size} size classes is more than the limit of {MAX_CLASSES}; "
                                  f"raise sizes.ratio or bottom_mm")
    return s, rule


def _check_decreasing(sizes: np.ndarray, key: str) -> None:
    """At least 2 sizes, strictly decreasing; the message names the entry that breaks it."""
    head = "must hold at least 2 sizes, strictly decreasing (coarsest first)"
    if sizes.size < 2:
        raise ConfigError(key, f"{head}; got {sizes.size} size(s)")
    bad = np.flatnonzero(np.diff(sizes) >= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise ConfigError(key, f"{head}: {key}[{i}] = {sizes[i]:g} mm is not below "
                               f"{key}[{i - 1}] = {sizes[i - 1]:g} mm")


def read_text_file(path, what: str = "configuration file", error=None) -> str:
    """The text of a UTF-8 file (a leading byte-order mark is dropped).

    Every way of not being one raises ``error(message)`` (default: a :class:`ConfigError`
    at the file name), the message saying which: not found, a directory, unreadable, empty,
    binary (a NUL byte) or not UTF-8 (with the byte offset of the first bad byte).
    ``what`` names the file in the messages ("configuration file", "survey file").
    """
    path = Path(path)
    if error is None:
        def error(message):
            return ConfigError(str(path), message)
    if path.is_dir():
        raise error(f"is a directory, not a {what}")
    if not path.exists():
        raise error(f"{what} not found")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise error(f"cannot read the {what}: {exc.strerror or exc}") from None
    bom = len(codecs.BOM_UTF8) if data.startswith(codecs.BOM_UTF8) else 0
    if not data[bom:].strip():
        raise error(f"the {what} is empty" + (" (only white space)" if data[bom:] else ""))
    if data.startswith((b"\xff\xfe", b"\xfe\xff")):
        raise error(f"UTF-16 text (it starts with a UTF-16 byte-order mark); the {what} must "
                    f"be UTF-8 text: re-save it as UTF-8")
    nul = data.find(b"\x00")
    if nul >= 0:
        raise error(f"not a text file (a NUL byte at byte offset {nul}); the {what} must "
                    f"be UTF-8 text")
    try:
        return data[bom:].decode("utf-8")
    except UnicodeDecodeError as exc:
        at = bom + exc.start   # offset in the file, byte-order mark included
        line = data[:at].count(b"\n") + 1
        raise error(f"not UTF-8 text (byte 0x{data[at]:02x} at byte offset {at} on line {line} "
                    f"is not valid UTF-8); the {what} must be UTF-8 text: re-save it as "
                    f"UTF-8") from None


def check_cut_size(value_mm: float, sizes, key: str, unit_path: str) -> None:
    """Raise a ConfigError naming the unit if a cut size lies outside the size grid
    (``sizes``: the :class:`gtmms_casadi.sizes.SizeClasses` of the circuit).

    The grid spans the finest sieve to the top size (mm); a cut outside it cannot be resolved
    by the classes (everything would report to one product) and is almost always a unit
    mistake (um for mm).
    """
    lo, hi = float(sizes.sieves[-1]), float(sizes.sieves[0])
    if not (lo <= value_mm <= hi):
        unit = unit_path.rsplit(".", 1)[-1]
        raise ConfigError(key, f"cut size {value_mm:g} mm of unit {unit!r} is outside the size "
                               f"grid [{lo:.4g}, {hi:.4g}] mm (sizes: the finest sieve to the top "
                               f"size); a cut there cannot be resolved by the classes")
