"""Mill configurations: TOML files validated into plain dataclasses.

A configuration is data, not code.  Every key is checked at load time, in the
manner of IDAES's unit-model CONFIG: an unknown key, a missing value, a wrong type or a value
out of range raises :class:`~gtmms_casadi.errors.ConfigError` whose message starts with the
key path (``components.silicate.density_t_m3: must be > 0 ...``), and the CLI exits 2.  A
file that is not one (missing, a directory, empty, binary, not UTF-8) raises one that starts
with the file name (:func:`read_text_file`, shared with the survey reader); a UTF-8
byte-order mark is accepted.

The key path of a number is also its name as a model parameter where the model makes it a
CasADi symbol (``transport.silicate.transition_mm``, ``breakage.efficiency``, ...), so
calibration and optimisation address parameters by the names a user reads in the file.

Sections (see ``examples/lkab_ka2.toml`` for a commented example and docs/config.md):

``[model]`` name, segments (K); ``[sizes]`` top_mm and bottom_mm (sqrt(2) series) or
sieves_mm; ``[mill]`` dimensions and speed; ``[power]`` the power-draw sub-model;
``[breakage]`` rate sub-model ("energy", "austin", "constant") and its parameters;
``[energy]`` energy split and DEM energy distribution; ``[transport]`` rate of passage between
segments and ``[transport.<component>]`` internal classification; ``[discharge]`` grate
("grate"), fixed rates ("constant") or closed mill ("none"); ``[feed]`` rate, water and
blend; ``[components.<name>]`` density, stiffness, feed size distribution;
``[appearance.<name>]`` appearance function of each component; ``[initial]`` hold-up at t=0.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .config_reader import MAX_CLASSES, read_text_file  # noqa: F401  (public here too)
from .config_reader import PLAUSIBILITY_BOUNDS, plausible  # noqa: F401  (documented here)
from .config_reader import _as_number, _check_decreasing, _sieves, _Table
from .errors import ConfigError, InputError
from .sizes import SizeClasses

#: Speeds (fraction of critical) at which each power sub-model is defined over the whole
#: filling range the solvers admit, J in [0, 0.6] (``steady_state.MAX_FILLING``), as
#: (lowest, highest), both inclusive.  Morrell's fitted charge shape (power.py) stops
#: describing a crescent inside the mill (1 - 2 pi J / (2 pi - theta_T + theta_S) < 0) at
#: J = 0.6 below phi = 0.5575 (at J = 0.44 already at phi = 0.35), and its toe-angle branch
#: holds only below phi_c = 0.35 (3.364 - J), i.e. below phi = 0.9674 at J = 0.6: the limits
#: are those two numbers rounded inwards.  (Morrell's 1996 data span roughly 0.6-0.9 of
#: critical.)  Austin's (1990) equation is defined at every speed in (0, 1) (open ends).
#: ``tests/test_config_errors.py`` re-derives the Morrell limits from power.py.
MORRELL_SPEED_FRACTION_DOMAIN = (0.56, 0.96)
SPEED_FRACTION_DOMAIN = {"morrell": MORRELL_SPEED_FRACTION_DOMAIN, "austin": (0.0, 1.0)}
#: The filling up to which MORRELL_SPEED_FRACTION_DOMAIN keeps the charge shape defined.
SPEED_DOMAIN_FILLING = 0.6
#: The name of the bundled DEM energy table (LKAB KA2 only: GTMMS III Fig 4, an assumption).
BUNDLED_DEM_TABLES = ("lkab_ka2",)


def check_speed_fraction(value: float, power_model: str = "morrell",
                         key: str = "mill.speed_fraction") -> float:
    """Raise :class:`ConfigError` naming ``key`` if a speed (fraction of critical) is outside
    the domain of the power sub-model (:data:`SPEED_FRACTION_DOMAIN`); returns the value."""
    lo, hi = SPEED_FRACTION_DOMAIN[power_model]
    v = float(value)
    inside = (lo < v < hi) if power_model == "austin" else (lo <= v <= hi)
    if not (math.isfinite(v) and inside):
        if power_model == "morrell":
            why = (f"[{lo}, {hi}], the speeds (fraction of critical) at which Morrell's "
                   f"charge-shape and power relations (power.model = 'morrell') are defined: "
                   f"below {lo} the fitted charge no longer fits inside the mill at fillings "
                   f"up to J = {SPEED_DOMAIN_FILLING}, above {hi} it centrifuges")
        else:
            why = f"({lo}, {hi}), the speeds at which Austin's power equation is defined"
        raise ConfigError(key, f"{v:g} is outside {why}")
    return v


# ----------------------------------------------------------------------------- sections

@dataclass(frozen=True)
class MillGeometry:
    """Mill dimensions and operation (GTMMS III Table 2 for LKAB KA2)."""

    diameter_m: float
    length_m: float
    speed_fraction: float
    installed_power_kw: float
    porosity: float = 0.4
    ball_filling: float = 0.0
    ball_density_t_m3: float = 7.8
    ball_stiffness_gpa: float = 200.0 / (1.0 - 0.3)

    @property
    def volume_m3(self) -> float:
        """Internal volume of the cylindrical part pi D^2 L / 4 (m3)."""
        return math.pi * self.diameter_m**2 * self.length_m / 4.0


@dataclass(frozen=True)
class PowerConfig:
    model: str = "morrell"
    options: dict = field(default_factory=dict)
    #: slurry pool beyond the charge voids: "morrell" (Morrell's pool term) or "none"
    slurry_pool: str = "none"
    #: one cone end's length and the trunnion diameter inside liners (m), GTMMS III Table 2
    cone_length_m: float = 0.0
    trunnion_diameter_m: float = 0.0
    #: the mill's inside-liner dimensions (:class:`gtmms_casadi.power.MillDimensions`), the
    #: power model's keyword options (``k``; ``K``, ``A``) and the power model itself
    #: (:class:`gtmms_casadi.power.PowerModel`), made and checked with the config
    #: (:func:`_power_model_of`) so that the model's build checks nothing
    dimensions: object = None
    model_options: dict = field(default_factory=dict)
    power_model: object = field(default=None, repr=False, compare=False)


@dataclass(frozen=True)
class ComponentConfig:
    """One ore component (or grinding media) and its feed size distribution."""

    name: str
    density_t_m3: float
    stiffness_gpa: float | None
    feed_sizes_mm: np.ndarray | None
    feed_passing_percent: np.ndarray | None


@dataclass(frozen=True)
class AppearanceConfig:
    kind: str
    options: dict


@dataclass(frozen=True)
class ClassificationConfig:
    transition_mm: float
    bypass: float
    fine_mm: float | None = None


@dataclass(frozen=True)
class MillConfig:
    """A validated mill configuration (see the module docstring for the sections)."""

    name: str
    source: str
    segments: int
    sieves_mm: np.ndarray
    mill: MillGeometry
    power: PowerConfig
    breakage: dict
    energy: dict
    transport: dict
    classification: dict[str, ClassificationConfig]
    discharge: dict
    feed: dict
    components: dict[str, ComponentConfig]
    appearance: dict[str, AppearanceConfig]
    initial: dict
    #: how a continuous appearance function becomes the breakage matrix ("pivot" or "sieve")
    matrix_rule: str = "pivot"
    raw: dict = field(repr=False, default_factory=dict)
    #: the circuit around the mill (``[flowsheet]``, a
    #: :class:`~gtmms_casadi.units.flowsheet_config.FlowsheetGraph`), None for the mill alone
    flowsheet: object = None
    #: the plant's operating limits (``[limits]``, :func:`_limits`): the keys given, of
    #: max_filling, p80_max_mm (mm), max_power_kw (kW), feed_min_tph, feed_max_tph (t/h);
    #: empty without the section
    limits: dict = field(default_factory=dict)
    #: the size classes of ``sieves_mm`` (:class:`gtmms_casadi.sizes.SizeClasses`), made and
    #: checked with the config
    size_classes: object = field(default=None, repr=False, compare=False)

    @property
    def component_names(self) -> list[str]:
        return list(self.components)

    def with_values(self, values: dict[str, float]) -> "MillConfig":
        """A copy with values set by key path (``{"discharge.xm_mm": 5.0}``), re-validated.

        A circuit's other mills are addressed as their parameters are named
        (``flowsheet.units.<unit>.<key path in its definition>``, docs/circuits.md): the value
        goes into the unit's definition (a mill file's contents are taken inline for it);
        an entry of a list by its index (``flowsheet.units.ball_mill.rd_per_h.0``)."""
        import copy

        raw = copy.deepcopy(self.raw)
        for path, value in values.items():
            parts = self._unit_definition_path(raw, path.split("."))
            node = raw
            for p in parts[:-1]:
                if isinstance(node, dict) and isinstance(node.get(p), (dict, list)):
                    node = node[p]
                elif isinstance(node, list) and p.isdigit() and int(p) < len(node):
                    node = node[int(p)]
                else:
                    raise ConfigError(path, "no such table in the configuration")
            last = parts[-1]
            if isinstance(node, list):
                if not (last.isdigit() and int(last) < len(node)):
                    raise ConfigError(path, f"no entry {last} in a list of {len(node)}")
                node[int(last)] = value
            else:
                node[last] = value  # a new key is allowed: parsing below validates it
        return parse_config(raw, self.source)

    def _unit_definition_path(self, raw: dict, parts: list[str]) -> list[str]:
        """The raw key path of a value: inside a mill unit's own definition (``config``) when
        the path names one of its keys (a mill file is read into the raw copy for that)."""
        if len(parts) < 4 or parts[:2] != ["flowsheet", "units"] or parts[3] == "config":
            return parts
        unit = raw.get("flowsheet", {}).get("units", {}).get(parts[2])
        if not isinstance(unit, dict) or "config" not in unit:
            return parts
        if isinstance(unit["config"], str):
            path = Path(unit["config"])
            if not path.is_absolute():
                path = Path(self.source).parent / path
            unit["config"] = tomllib.loads(read_text_file(path, "mill file"))
        return parts[:3] + ["config"] + parts[3:]


def _check_grid_resolves_feed(sieves: np.ndarray, components: dict) -> None:
    """The grid must put at least 2 classes inside the size range each feed table names."""
    for c, comp in components.items():
        if comp.feed_sizes_mm is None:
            continue
        hi, lo = float(comp.feed_sizes_mm[0]), float(comp.feed_sizes_mm[-1])
        inside = int(np.sum((sieves <= hi * (1 + 1e-9)) & (sieves >= lo * (1 - 1e-9))))
        classes = max(inside - 1, 0)   # sieves inside the range bound inside - 1 classes
        if classes < 2:
            raise ConfigError("sizes", f"{classes} size class(es) between {hi:g} and {lo:g} mm, "
                                       f"the range of components.{c}.feed_sizes_mm; the grid "
                                       f"needs at least 2 there (lower sizes.ratio)")


def _mill(t: _Table) -> MillGeometry:
    g = MillGeometry(
        diameter_m=t.number("diameter_m", low=0.0, open_low=True, unit="m",
                            **plausible("mill.diameter_m")),
        length_m=t.number("length_m", low=0.0, open_low=True, unit="m",
                          **plausible("mill.length_m")),
        speed_fraction=t.number("speed_fraction", low=0.0, high=1.0, open_low=True,
                                open_high=True),
        installed_power_kw=t.number("installed_power_kw", low=0.0, open_low=True, unit="kW",
                                    **plausible("mill.installed_power_kw")),
        porosity=t.number("porosity", 0.4, low=0.0, high=1.0, open_low=True, open_high=True),
        ball_filling=t.number("ball_filling", 0.0, low=0.0, high=0.5),
        ball_density_t_m3=t.number("ball_density_t_m3", 7.8, low=0.0, open_low=True,
                                   unit="t/m3", **plausible("mill.ball_density_t_m3")),
        # steel: Y = 200 GPa, mu = 0.3 in eq 37
        ball_stiffness_gpa=t.number("ball_stiffness_gpa", 200.0 / 0.7, low=0.0, open_low=True,
                                    unit="GPa", **plausible("mill.ball_stiffness_gpa")),
    )
    t.finish()
    return g


def _power(t: _Table) -> PowerConfig:
    model = t.string("model", "morrell", choices={"morrell", "austin"})
    opts = {}
    for k in ("k", "austin_k", "austin_a"):
        if t.has(k):
            opts[k] = t.number(k, low=0.0, open_low=True, **plausible(f"power.{k}"))
    # the slurry pool (docs/model.md, "The slurry pool"): Morrell's C model has a term for it
    pool = t.string("slurry_pool", "morrell" if model == "morrell" else "none",
                    choices={"morrell", "none"})
    if pool == "morrell" and model != "morrell":
        raise ConfigError(t.key("slurry_pool"), f"'morrell' needs power.model = 'morrell' "
                                                f"(the {model} model has no pool term)")
    cone = t.number("cone_length_m", 0.0, low=0.0, unit="m",
                    **plausible("power.cone_length_m"))
    trunnion = t.number("trunnion_diameter_m", 0.0, low=0.0, unit="m",
                        **plausible("power.trunnion_diameter_m"))
    if model != "morrell" and cone > 0.0:
        raise ConfigError(t.key("cone_length_m"), f"the {model} power model has no cone term")
    t.finish()
    return PowerConfig(model, opts, pool, cone, trunnion)


def _check_trunnion(power: PowerConfig, mill: MillGeometry) -> None:
    """The trunnion opening lies inside the shell: trunnion_diameter_m < diameter_m."""
    if power.trunnion_diameter_m >= mill.diameter_m:
        raise ConfigError("power.trunnion_diameter_m",
                          f"{power.trunnion_diameter_m:g} m must be smaller than "
                          f"mill.diameter_m = {mill.diameter_m:g} m")


#: The [power] keys of each model's constants -> the power model's keyword (gtmms_casadi.power).
POWER_OPTION_KEYWORDS = {"morrell": {"k": "k"}, "austin": {"austin_k": "K", "austin_a": "A"}}


def _power_model_of(power: PowerConfig, mill: MillGeometry) -> PowerConfig:
    """``power`` with the mill's dimensions and the model's keyword options (Austin's model
    also takes the ball filling and density), all checked here, at reading."""
    import dataclasses

    from .power import MillDimensions, make_power_model

    names = POWER_OPTION_KEYWORDS[power.model]
    wrong = sorted(set(power.options) - set(names))
    if wrong:
        raise ConfigError(f"power.{wrong[0]}", f"does not apply to power.model = "
                                               f"{power.model!r} (its constants: {sorted(names)})")
    options = {names[k]: v for k, v in power.options.items()}
    if power.model == "austin":
        options.update(ball_filling=mill.ball_filling, ball_density_t_m3=mill.ball_density_t_m3)
    try:
        dims = MillDimensions(mill.diameter_m, mill.length_m, power.cone_length_m,
                              power.trunnion_diameter_m)
    except InputError as exc:
        raise ConfigError("power.trunnion_diameter_m", str(exc)) from None
    try:
        model = make_power_model(power.model, dims, **options)
    except InputError as exc:
        raise ConfigError(f"power.{sorted(power.options)[0]}" if power.options else "power",
                          str(exc)) from None
    return dataclasses.replace(power, dimensions=dims, model_options=options, power_model=model)


def _breakage(t: _Table, n: int) -> dict:
    rate = t.string("rate", "energy", choices={"energy", "austin", "constant"})
    out: dict[str, Any] = {"rate": rate}
    if rate == "energy":
        out["efficiency"] = t.number("efficiency", 1.0, low=0.0, open_low=True,
                                     **plausible("breakage.efficiency"))
    elif rate == "austin":
        out["a_per_h"] = t.number("a_per_h", low=0.0, open_low=True, unit="1/h",
                                  **plausible("breakage.a_per_h"))
        out["alpha"] = t.number("alpha", low=-10.0, **plausible("breakage.alpha"))
        out["mu_mm"] = t.number("mu_mm", low=0.0, open_low=True, unit="mm",
                                **plausible("breakage.mu_mm"))
        out["big_lambda"] = t.number("big_lambda", low=0.0, **plausible("breakage.big_lambda"))
    else:
        r = t.numbers("rates_per_h", low=0.0, unit="1/h", **plausible("breakage.rates_per_h"))
        if r.size == n - 1:
            r = np.append(r, 0.0)
        if r.size != n:
            raise ConfigError(t.key("rates_per_h"),
                              f"needs {n} values (or {n - 1} without the sink), got {r.size}")
        if r[-1] != 0.0:
            raise ConfigError(t.key("rates_per_h"), "the sink (last class) never breaks: its rate must be 0")
        out["rates_per_h"] = r
    t.finish()
    return out


def _energy(t: _Table, n_components: int, uses_dem: bool) -> dict:
    """``uses_dem``: the breakage rate or an appearance function reads the DEM energies."""
    if uses_dem and not t.has("dem_table"):
        raise ConfigError(t.key("dem_table"), (
            "missing value: the energy-based breakage rate and the 4D / JK t10 appearance "
            "functions read the specific energy per impact from a DEM table; give the CSV "
            "file of your mill's DEM (columns size_mm,specific_energy_kwh_t; a path relative "
            "to the configuration file) or the bundled table \"lkab_ka2\" (the LKAB KA2 "
            "mill of GTMMS III, shape read off its Fig 4 - an assumption for any other mill); "
            "see docs/config.md"))
    out = {
        "split": t.string("split", "stiffness" if n_components > 1 else "volumetric",
                          choices={"stiffness", "volumetric"}),
        # not read by a model that uses no DEM energies (constant rates, fixed matrices):
        # the bundled table then only fills the slot
        "dem_table": t.string("dem_table", BUNDLED_DEM_TABLES[0]),
        "scale": t.number("scale", 1.0, low=0.0, open_low=True, **plausible("energy.scale")),
        "fine_tail_turning_mm": t.number("fine_tail_turning_mm", 2.0, low=0.0, open_low=True,
                                         unit="mm", **plausible("energy.fine_tail_turning_mm")),
        "fine_tail_exponent": t.number("fine_tail_exponent", 1.0, low=0.0,
                                       **plausible("energy.fine_tail_exponent")),
        "fine_tail_width": t.number("fine_tail_width", 0.25, low=0.0, open_low=True,
                                    **plausible("energy.fine_tail_width")),
        "absorption": t.string("absorption", "area", choices={"area", "mass"}),
        "fine_capture": t.boolean("fine_capture", True),
    }
    t.finish()
    return out


def _transport(t: _Table, components: list[str]) -> tuple[dict, dict]:
    out = {
        "rate_per_h": t.number("rate_per_h", 20.0, low=0.0, open_low=True, unit="1/h",
                               **plausible("transport.rate_per_h")),
        "reference_holdup_t": t.number("reference_holdup_t", 20.0, low=0.0, open_low=True,
                                       unit="t", **plausible("transport.reference_holdup_t")),
        "exponent": t.number("exponent", 1.0, low=0.0, **plausible("transport.exponent")),
        "width_ln": t.number("width_ln", 0.1, low=0.0, **plausible("transport.width_ln")),
    }
    classes = {}
    for c in components:
        ct = t.table(c)
        if not ct.data:
            classes[c] = ClassificationConfig(transition_mm=1.0, bypass=1.0)
            continue
        transition = ct.number("transition_mm", low=0.0, open_low=True, unit="mm",
                               **plausible("transport.*.transition_mm"))
        fine = ct.number("fine_mm", None, low=0.0, open_low=True, unit="mm",
                         **plausible("transport.*.fine_mm")) \
            if ct.has("fine_mm") else None
        if fine is not None and fine >= transition:
            raise ConfigError(ct.key("fine_mm"), f"must be below {ct.key('transition_mm')} = "
                                                 f"{transition:g} mm, got {fine:g} mm")
        classes[c] = ClassificationConfig(
            transition_mm=transition,
            bypass=ct.number("bypass", low=0.0, high=1.0),
            fine_mm=fine,
        )
        ct.finish()
    t.finish(allowed_extra=set(components))
    return out, classes


def _discharge(t: _Table, n: int) -> dict:
    kind = t.string("kind", "grate", choices={"grate", "constant", "none"})
    out: dict[str, Any] = {"kind": kind}
    if kind == "grate":
        out["xg_mm"] = t.number("xg_mm", low=0.0, open_low=True, unit="mm",
                                **plausible("discharge.xg_mm"))
        out["xm_mm"] = t.number("xm_mm", low=0.0, open_low=True, unit="mm",
                                **plausible("discharge.xm_mm"))
        if out["xm_mm"] >= out["xg_mm"]:
            raise ConfigError(t.key("xm_mm"), f"must be below xg_mm ({out['xg_mm']} mm), got {out['xm_mm']}")
        out["open_area_fraction"] = t.number("open_area_fraction", low=0.0, high=1.0,
                                             open_low=True)
        out["radial_position"] = t.number("radial_position", low=0.0, high=1.0, open_low=True)
        out["flow_scale"] = t.number("flow_scale", 1.0, low=0.0, open_low=True,
                                     **plausible("discharge.flow_scale"))
        out["pebble_port_fraction"] = t.number("pebble_port_fraction", 0.0, low=0.0, high=1.0)
        if out["pebble_port_fraction"] > 0:
            out["xp_mm"] = t.number("xp_mm", low=0.0, open_low=True, unit="mm",
                                    **plausible("discharge.xp_mm"))
            if out["xp_mm"] <= out["xg_mm"]:
                raise ConfigError(t.key("xp_mm"), f"pebble ports must be coarser than the grate: "
                                                  f"must be above xg_mm ({out['xg_mm']} mm), got {out['xp_mm']}")
        else:
            out["xp_mm"] = t.number("xp_mm", out["xg_mm"], low=0.0, open_low=True, unit="mm",
                                    **plausible("discharge.xp_mm"))
        out["width_ln"] = t.number("width_ln", 0.1, low=0.0, **plausible("discharge.width_ln"))
        # what a slurry pool does to the grate flow (docs/model.md, "The slurry pool")
        out["pool"] = t.string("pool", "jsp", choices={"jsp", "none"})
    elif kind == "constant":
        r = t.numbers("rates_per_h", low=0.0, unit="1/h", **plausible("discharge.rates_per_h"))
        if r.size != n:
            raise ConfigError(t.key("rates_per_h"), f"needs {n} values (one per class), got {r.size}")
        out["rates_per_h"] = r
        out["water_rate_per_h"] = t.number("water_rate_per_h", float(r[-1]) if r[-1] > 0 else 1.0,
                                           low=0.0, open_low=True, unit="1/h",
                                           **plausible("discharge.water_rate_per_h"))
    t.finish()
    return out


def _feed(t: _Table, components: list[str]) -> dict:
    out = {
        "rate_tph": t.number("rate_tph", low=0.0, unit="t/h", **plausible("feed.rate_tph")),
        "water_tph": t.number("water_tph", 0.0, low=0.0, unit="t/h",
                               **plausible("feed.water_tph")),
    }
    bt = t.table("blend", required=len(components) > 1)
    blend = {}
    if not bt.data and len(components) == 1:
        blend = {components[0]: 1.0}
    else:
        unknown = [k for k in bt.data if k not in components]
        if unknown:
            raise ConfigError(bt.key(unknown[0]), f"no component of that name; the defined "
                                                  f"components (tables [components.<name>]) are "
                                                  f"{components}")
        missing = [c for c in components if c not in bt.data]
        if missing:
            raise ConfigError(bt.key(missing[0]), f"missing value: feed.blend needs the mass "
                                                  f"fraction of every component {components}")
        for c in components:
            blend[c] = bt.number(c, low=0.0, high=1.0)
        bt.finish()
        s = sum(blend.values())
        if abs(s - 1.0) > 1e-9:
            raise ConfigError(bt.path, f"fractions must sum to 1, they sum to {s!r}")
    out["blend"] = blend
    t.finish()
    return out


def _components(t: _Table, n_sieves: int) -> dict[str, ComponentConfig]:
    if not t.data:
        raise ConfigError("components", "at least one component is needed")
    out = {}
    reserved = {"total", "water", "media"} | ({"blend"} if len(t.data) > 1 else set())
    for name in t.data:
        if name in reserved:
            raise ConfigError(f"components.{name}", f"{name!r} is a reserved name in reports "
                              f"(reserved: {sorted(reserved)}); call the component otherwise")
        ct = t.table(name, required=True)
        sizes = passing = None
        if ct.has("feed_sizes_mm") or ct.has("feed_passing_percent"):
            sizes = ct.numbers("feed_sizes_mm", low=0.0, open_low=True, unit="mm",
                               **plausible("components.*.feed_sizes_mm"))
            passing = ct.numbers("feed_passing_percent", low=0.0, high=100.0)
            if sizes.size != passing.size:
                raise ConfigError(ct.key("feed_passing_percent"),
                                  f"needs one value per feed size ({sizes.size}), got {passing.size}")
            _check_decreasing(sizes, ct.key("feed_sizes_mm"))
            if np.any(np.diff(passing) > 0):
                i = int(np.flatnonzero(np.diff(passing) > 0)[0]) + 1
                raise ConfigError(ct.key("feed_passing_percent"),
                                  f"cumulative passing must not increase towards finer sizes (entry {i})")
        out[name] = ComponentConfig(
            name=name,
            density_t_m3=ct.number("density_t_m3", low=0.0, open_low=True, unit="t/m3",
                                   **plausible("components.*.density_t_m3")),
            stiffness_gpa=ct.number("stiffness_gpa", None, low=0.0, open_low=True, unit="GPa",
                                    **plausible("components.*.stiffness_gpa"))
            if ct.has("stiffness_gpa") else None,
            feed_sizes_mm=sizes,
            feed_passing_percent=passing,
        )
        ct.finish()
    t.finish(allowed_extra=set(t.data))
    return out


def feed_top_size_mm(component: ComponentConfig, sieves_mm) -> float | None:
    """Top size (mm) of a component's feed: the finest feed size with 100 % passing, or, if
    the coarsest one given has less, the model's next coarser sieve (above the table
    passing is 100 %: :func:`~gtmms_casadi.sizes.retained_from_table`); None without a feed
    table."""
    if component.feed_sizes_mm is None:
        return None
    sizes, passing = component.feed_sizes_mm, component.feed_passing_percent
    full = np.flatnonzero(passing >= 100.0 - 1e-9)
    if full.size:
        return float(sizes[full[-1]])
    above = np.asarray(sieves_mm)[np.asarray(sieves_mm) > sizes[0] * (1 + 1e-12)]
    return float(above.min()) if above.size else float(sizes[0])


def _check_x_top(name: str, opts: dict, component: ComponentConfig, sieves, key: str) -> None:
    """4D normaliser vs feed top size: with ``above_top = "extrapolate"`` every parent of the
    feed must lie at X = size / x_top <= 1, inside the breakage tests the 4D parameters were
    fitted to (self_similar needs nothing: it never evaluates eqs 31-32 beyond X = 1)."""
    top = feed_top_size_mm(component, sieves)
    if opts["above_top"] != "extrapolate" or top is None:
        return
    x_top = opts["x_top_mm"]
    if x_top < top * (1.0 - 1e-9):
        raise ConfigError(key, (
            f"{x_top:g} mm is below the feed's top size {top:g} mm "
            f"(components.{name}.feed_sizes_mm) with above_top = 'extrapolate' (4D normaliser "
            f"vs feed top size): eqs 31-32 would be evaluated at X = {top / x_top:.3g} > 1, "
            f"beyond the breakage tests they were fitted to, where their cubic in X makes P80 "
            f"exceed the parent so the coarsest rocks never break and the steady state fails; "
            f"set x_top_mm >= {top:g} or above_top = 'self_similar' (the default)"))


def _check_four_d_parameters(name: str, key: str) -> None:
    """A 4D parameter set is one of GTMMS III's Table 1 (``table1:<name>``), checked when
    the config is read (not when the model is built)."""
    from .appearance.four_d import TABLE_1

    if name.removeprefix("table1:") not in TABLE_1:
        raise ConfigError(key, f"unknown 4D parameter set {name!r}; Table 1 has "
                               f"{['table1:' + k for k in sorted(TABLE_1)]}")


def read_dem_table(name: str, source: str):
    """The DEM energy table ``energy.dem_table`` names: the bundled ``lkab_ka2`` or a CSV
    file (relative to the configuration file), read and validated when the config is read
    (:class:`gtmms_casadi.energy_distribution.DEMEnergyTable`; errors name the key)."""
    from .energy_distribution import DEMEnergyTable

    if name == "lkab_ka2":
        return DEMEnergyTable.lkab_ka2()
    path = Path(name)
    if not path.is_absolute():
        path = Path(source).parent / path
    try:
        return DEMEnergyTable.from_csv(path)
    except InputError as exc:
        raise ConfigError("energy.dem_table", str(exc)) from None


def _appearance(t: _Table, components: dict[str, ComponentConfig],
                sieves: np.ndarray) -> dict[str, AppearanceConfig]:
    out = {}
    for name in components:
        at = t.table(name, required=True)
        kind = at.string("kind", choices={"four_d", "jk_t10", "matrix"})
        opts: dict[str, Any] = {}
        if kind == "four_d":
            opts["parameters"] = at.string("parameters")
            _check_four_d_parameters(opts["parameters"], at.key("parameters"))
            opts["x_top_mm"] = at.number("x_top_mm", 63.0, low=0.0, open_low=True, unit="mm",
                                         **plausible("appearance.*.x_top_mm"))
            opts["e_top_kwh_t"] = at.number("e_top_kwh_t", 2.5, low=0.0, open_low=True,
                                            unit="kWh/t", **plausible("appearance.*.e_top_kwh_t"))
            opts["above_top"] = at.string("above_top", "self_similar",
                                          choices={"self_similar", "extrapolate"})
            # outside the fitted sizes (docs/model.md, "The 4D function outside its fitted
            # size range"): self-similar progeny below the smallest tested size
            opts["below_fit"] = at.string("below_fit", "self_similar",
                                          choices={"self_similar", "as_printed"})
            opts["fit_bottom_mm"] = at.number("fit_bottom_mm", 11.0, low=0.0, open_low=True,
                                              unit="mm", **plausible("appearance.*.fit_bottom_mm"))
            opts["above_top_blend_ln"] = at.number("above_top_blend_ln", 0.1, low=0.0, high=2.0)
            opts["below_fit_blend_ln"] = at.number("below_fit_blend_ln", math.log(2.0),
                                                   low=0.0, high=2.0)
            _check_x_top(name, opts, components[name], sieves, at.key("x_top_mm"))
        elif kind == "jk_t10":
            opts["A"] = at.number("A", low=0.0, high=100.0, open_low=True)
            opts["b"] = at.number("b", low=0.0, open_low=True, **plausible("appearance.*.b"))
            opts["progeny"] = at.string("progeny", "swebrec", choices={"swebrec", "tn_points"})
            # Shi & Kojovic (2007) size effect and threshold (jk_t10.py): optional
            opts["reference_size_mm"] = at.number("reference_size_mm", None, low=0.0,
                                                  open_low=True, unit="mm",
                                                  **plausible("appearance.*.reference_size_mm")) \
                if at.has("reference_size_mm") else None
            opts["threshold_kwh_t"] = at.number("threshold_kwh_t", 0.0, low=0.0, unit="kWh/t",
                                                **plausible("appearance.*.threshold_kwh_t"))
        else:
            opts["matrix"] = at.matrix("matrix")
            _check_fixed_matrix(opts["matrix"], sieves, at.key("matrix"))
        at.finish()
        out[name] = AppearanceConfig(kind, opts)
    t.finish(allowed_extra=set(components))
    extra = set(t.data) - set(components)
    if extra:
        raise ConfigError(t.key(sorted(extra)[0]), "no component of that name")
    return out


def _check_fixed_matrix(matrix, sieves: np.ndarray, key: str) -> None:
    """A fixed breakage matrix is n x n for the n size classes, lower triangular, its columns
    summing to 1 and the sink's the unit vector (:class:`gtmms_casadi.appearance.matrix.
    FixedMatrix`): checked here, not when the model is built."""
    from .appearance.matrix import FixedMatrix

    try:
        FixedMatrix(matrix).matrix(SizeClasses(sieves))
    except InputError as exc:
        raise ConfigError(key, str(exc)) from None


#: the plausibility bound of an initial hold-up value (t) and why
_HOLDUP = (PLAUSIBILITY_BOUNDS["initial.holdup_t"][0],
           "plausibility bound: " + PLAUSIBILITY_BOUNDS["initial.holdup_t"][1])


def _initial(t: _Table, components: list[str], segments: int, n: int) -> dict:
    out: dict[str, Any] = {"state": t.string("state", "empty", choices={"empty", "holdup"})}
    if out["state"] == "holdup":
        ht = t.table("holdup_t", required=True)
        hold = {}
        for c in components:
            v = ht.raw(c)
            key = ht.key(c)
            arr = np.asarray(v, dtype=object)
            if arr.ndim == 1:
                arr = arr[None, :]
            if arr.shape != (segments, n):
                raise ConfigError(key, f"needs {segments} segment(s) x {n} classes, got shape {arr.shape}")
            vals = np.array([[_as_number(x, f"{key}[{k}][{i}]", 0.0, _HOLDUP[0], False, False, "t",
                                          _HOLDUP[1])
                              for i, x in enumerate(row)] for k, row in enumerate(arr)])
            hold[c] = vals
        ht.finish()
        out["holdup_t"] = hold
        out["water_t"] = t.numbers("water_t", [0.0] * segments, low=0.0, unit="t", length=segments,
                                    **plausible("initial.water_t"))
    t.finish()
    return out


def parse_config(data: dict, source: str = "<dict>") -> MillConfig:
    """Validate a configuration given as a dict (the parsed TOML)."""
    root = _Table(data, "")
    mt = root.table("model")
    name = mt.string("name", Path(source).stem)
    segments = mt.integer("segments", 1, low=1)
    mt.finish()
    sieves, matrix_rule = _sieves(root.table("sizes", required=True))
    n = sieves.size
    components = _components(root.table("components", required=True), n)
    _check_grid_resolves_feed(sieves, components)
    names = list(components)
    mill = _mill(root.table("mill", required=True))
    power = _power(root.table("power"))
    _check_trunnion(power, mill)
    power = _power_model_of(power, mill)
    check_speed_fraction(mill.speed_fraction, power.model)
    breakage = _breakage(root.table("breakage"), n)
    appearance = _appearance(root.table("appearance"), components, sieves)
    uses_dem = breakage["rate"] == "energy" or any(a.kind != "matrix" for a in appearance.values())
    energy = _energy(root.table("energy"), len(names), uses_dem)
    energy["table"] = read_dem_table(energy["dem_table"], source)
    if energy["split"] == "stiffness":
        for c, comp in components.items():
            if comp.stiffness_gpa is None:
                raise ConfigError(f"components.{c}.stiffness_gpa",
                                  "missing value (energy.split = 'stiffness' needs it)")
    transport, classification = _transport(root.table("transport"), names)
    discharge = _discharge(root.table("discharge"), n)
    feed = _feed(root.table("feed", required=True), names)
    for c, comp in components.items():
        if comp.feed_sizes_mm is None and feed["blend"][c] > 0 and feed["rate_tph"] > 0:
            raise ConfigError(f"components.{c}.feed_sizes_mm",
                              "missing value (the component is in the feed blend)")
    initial = _initial(root.table("initial"), names, segments, n)
    flowsheet = _flowsheet(root, sieves, source, discharge, components)
    limits = _limits(root.table("limits"), sieves, mill, feed)
    root.finish(known=SECTIONS)
    return MillConfig(
        name=name, source=source, segments=segments, sieves_mm=sieves, mill=mill, power=power,
        breakage=breakage, energy=energy, transport=transport, classification=classification,
        discharge=discharge, feed=feed, components=components, appearance=appearance,
        initial=initial, matrix_rule=matrix_rule, raw=data, flowsheet=flowsheet,
        limits=limits, size_classes=SizeClasses(sieves),
    )


#: The highest filling limit ``[limits] max_filling`` may set: the filling the solvers admit
#: (``steady_state.MAX_FILLING``, not imported: the config is below the solvers).
LIMITS_MAX_FILLING = 0.6
#: The sections of a configuration (the list an unknown section's message gives).
SECTIONS = ("model", "sizes", "components", "mill", "power", "breakage", "appearance",
            "energy", "transport", "discharge", "feed", "initial", "flowsheet", "limits")


def _limits(t: _Table, sieves: np.ndarray, mill: MillGeometry, feed: dict) -> dict:
    """``[limits]``: the plant's operating limits, read by the closed-loop study
    (``gtmms mpc``, :func:`ocp.scenario.resolve_scenario`) when its scenario does not give
    them.  Each optional: ``max_filling`` (fraction of the mill volume, voids included, in
    (0, 0.6]), ``p80_max_mm`` (product P80 limit, mm, inside the size grid),
    ``max_power_kw`` (kW, at most the installed power), ``feed_min_tph`` < ``feed_max_tph``
    (fresh feed range, t/h, the configured feed rate inside it)."""
    out = {}
    if t.has("max_filling"):
        out["max_filling"] = t.number("max_filling", low=0.0, high=LIMITS_MAX_FILLING,
                                      open_low=True, unit="(fraction of the mill volume)")
    if t.has("p80_max_mm"):
        lo, hi = float(sieves[-1]), float(sieves[0])
        v = out["p80_max_mm"] = t.number("p80_max_mm", low=0.0, open_low=True, unit="mm")
        if not lo <= v <= hi:
            raise ConfigError(t.key("p80_max_mm"), f"{v:g} mm is outside the size grid "
                                                   f"[{lo:.4g}, {hi:.4g}] mm (the finest "
                                                   f"sieve to the top size)")
    if t.has("max_power_kw"):
        out["max_power_kw"] = t.number("max_power_kw", low=0.0, high=mill.installed_power_kw,
                                       open_low=True, unit="kW (mill.installed_power_kw)")
    for k in ("feed_min_tph", "feed_max_tph"):
        if t.has(k):
            out[k] = t.number(k, low=0.0, open_low=k == "feed_max_tph", unit="t/h",
                              **plausible(f"limits.{k}"))
    lo, hi = out.get("feed_min_tph"), out.get("feed_max_tph")
    if lo is not None and hi is not None and not lo < hi:
        raise ConfigError(t.key("feed_max_tph"), f"{hi:g} t/h must be above "
                                                 f"limits.feed_min_tph = {lo:g} t/h")
    rate = feed["rate_tph"]
    if (lo is not None and rate < lo) or (hi is not None and rate > hi):
        bad = "feed_min_tph" if lo is not None and rate < lo else "feed_max_tph"
        raise ConfigError(t.key(bad), f"the configured feed, feed.rate_tph = {rate:g} t/h, "
                                      f"is outside the feed limits [{lo if lo is not None else 0:g}"
                                      f", {hi if hi is not None else float('inf'):g}] t/h")
    t.finish(known={"max_filling", "p80_max_mm", "max_power_kw", "feed_min_tph",
                    "feed_max_tph"})
    return out


def _flowsheet(root: _Table, sieves: np.ndarray, source: str, discharge: dict,
               components: dict | None = None):
    """The ``[flowsheet]`` section (a circuit around this mill), or None; the mill units with
    definitions of their own are read here too (:func:`_read_unit_mill`) and must agree with
    this configuration's components."""
    if not root.has("flowsheet"):
        return None
    from .sizes import SizeClasses
    from .units.flowsheet_config import parse_flowsheet

    graph = parse_flowsheet(root.raw("flowsheet"), SizeClasses(sieves), source,
                            read_mill=_read_unit_mill, load_mill=_load_unit_mill)
    if discharge["kind"] == "none":
        raise ConfigError("discharge.kind", "a batch mill (kind = 'none') discharges nothing, "
                                            "so it cannot be the mill of a circuit "
                                            "([flowsheet]); use 'grate' or 'constant'")
    own = [n for n, u in graph.units.items() if u.kind == "gtmms_mill"
           and "config" not in u.parameters]
    for name, node in graph.units.items():
        if "config" in node.parameters and node.parameters["grid_mapping"] == "none":
            _check_unit_grid(name, node.parameters["config"], sieves, own[0] if own else None)
            if components is not None:
                _check_unit_components(name, node.parameters["config"], components)
    return graph


def _grid_text(sieves) -> str:
    return f"{len(sieves)} sieves, {sieves[0]:.4g} .. {sieves[-1]:.4g} mm"


def _check_unit_grid(unit: str, config: "MillConfig", sieves: np.ndarray, own) -> None:
    """Every mill of a circuit uses the circuit's size classes (its [sizes], those of the
    configuration's own mill ``own``); no mapping between grids is made."""
    theirs = config.sieves_mm
    if theirs.size == sieves.size and np.allclose(theirs, sieves, rtol=1e-9, atol=0.0):
        return
    mill = f"mill {own!r}" if own else "this configuration's mill"
    raise ConfigError(f"flowsheet.units.{unit}.config",
                      f"unit {unit!r}: its size classes ({_grid_text(theirs)}) are not the "
                      f"circuit's ({_grid_text(sieves)}, the [sizes] of {mill}): every mill of "
                      f"a circuit uses the same size classes: give the same [sizes], or map the "
                      f"unit's streams between the grids with grid_mapping = 'redistribute' on "
                      f"flowsheet.units.{unit}")


def _read_unit_mill(data: dict, source: str, key: str) -> "MillConfig":
    """A mill unit's own configuration: its errors name the unit's key; a definition that is
    itself a circuit is refused before it is read (no circuit inside a circuit)."""
    if isinstance(data, dict) and "flowsheet" in data:
        raise ConfigError(key, f"the mill definition ({source}) is itself a circuit "
                               f"([flowsheet]); a unit's mill is one mill")
    try:
        return parse_config(data, source)
    except ConfigError as exc:
        raise ConfigError(key, f"mill definition {source}: {exc}") from None


def _load_unit_mill(path, key: str) -> "MillConfig":
    """A mill unit's own configuration file (read as :func:`load_config` does)."""
    text = read_text_file(Path(path), "mill file")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(key, f"mill file {str(path)!r} is not valid TOML: {exc}") from None
    return _read_unit_mill(data, str(path), key)


def _check_unit_components(unit: str, config: "MillConfig", components: dict) -> None:
    """Every mill of a circuit holds the circuit's components: the same names in the same
    order and the same densities (the streams carry them by index)."""
    key = f"flowsheet.units.{unit}.config"
    mine, theirs = list(components), config.component_names
    if mine != theirs:
        raise ConfigError(key, f"unit {unit!r}: its components {theirs} are not the circuit's "
                               f"{mine} (every mill of a circuit holds the same components, "
                               f"in the same order)")
    for c in mine:
        a, b = components[c].density_t_m3, config.components[c].density_t_m3
        if abs(a - b) > 1e-9 * max(a, b):
            raise ConfigError(f"{key}.components.{c}.density_t_m3",
                              f"unit {unit!r}: density {b:g} t/m3 of {c} differs from the "
                              f"circuit's {a:g} t/m3")


def load_config(path) -> MillConfig:
    """Read and validate a TOML configuration file (UTF-8, with or without a byte-order
    mark)."""
    path = Path(path)
    text = read_text_file(path, "configuration file")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), f"not valid TOML: {exc}") from exc
    if not data:
        raise ConfigError(str(path), "the configuration file holds no settings (only comments "
                                     "and blank lines); see examples/lkab_ka2.toml and "
                                     "docs/config.md")
    return parse_config(data, str(path))
