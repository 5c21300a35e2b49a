"""What the throughput optimiser is asked for: the objective, product-size targets and limits
(:class:`OptimisationSpec`), and the error of a specification no operating point meets.

Split from :mod:`ocp.optimise` (the optimiser itself), which re-exports every name here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from gtmms_casadi.errors import InputError, SolverError
from gtmms_casadi.steady_state import MAX_FILLING

#: Default filling limit: well below the power peak near J ~ 0.5 (see :mod:`ocp.optimise`).
DEFAULT_FILLING_MAX = 0.4
#: Product-size constraint rows built into the NLP (unused rows are switched off).
PRODUCT_ROWS = 3

OBJECTIVES = ("throughput", "throughput:COMPONENT", "specific_energy")


class InfeasibleSpec(SolverError):
    """No steady state inside the bounds meets the specification.

    Attributes
    ----------
    violated: names of the specifications that cannot be met (e.g. ``"P80 blend <= 0.1 mm"``).
    best: the least-violation values reached, by name (engineering units).
    """

    def __init__(self, message: str, status: str = "", violated=(), best=None):
        super().__init__(message, status)
        self.violated = list(violated)
        self.best = dict(best or {})


# ============================================================================ specification
@dataclass(frozen=True)
class ProductTarget:
    """Product size specification: cumulative passing at ``size_mm`` >= ``percent``.

    ``component`` None means the blended product. ``kind`` "p80" when built by
    :meth:`p80` (P80 <= size_mm is passing at size_mm >= 80 %), "passing" otherwise.
    """

    size_mm: float
    percent: float
    component: str | None = None
    kind: str = "passing"

    def __post_init__(self):
        _check_positive(self.size_mm, "product size (mm)")
        if not (math.isfinite(self.percent) and 0.0 < self.percent < 100.0):
            raise InputError(f"product % passing must be in (0, 100), got {self.percent!r}")
        if self.kind not in ("p80", "passing"):
            raise InputError(f"product target kind must be 'p80' or 'passing', got {self.kind!r}")

    @classmethod
    def p80(cls, max_mm: float, component: str | None = None) -> "ProductTarget":
        """P80 <= ``max_mm`` (of the blend, or of one component)."""
        return cls(size_mm=max_mm, percent=80.0, component=component, kind="p80")

    @property
    def label(self) -> str:
        who = self.component or "blend"
        if self.kind == "p80":
            return f"P80 {who} <= {self.size_mm:g} mm"
        return f"passing {self.size_mm:g} mm {who} >= {self.percent:g} %"


@dataclass(frozen=True)
class OptimisationSpec:
    """What to optimise and the limits (units: t/h, kW, fraction of critical, mm, %).

    objective: "throughput" (fresh feed t/h), "throughput:NAME" (t/h of one component) or
        "specific_energy" (minimise net kWh/t).
    product: product-size targets (at most :data:`PRODUCT_ROWS`).
    power_max_kw: net power limit; None = the installed power of the configuration.
    filling_max: charge filling limit (fraction of mill volume), <= MAX_FILLING.
    blend_bounds: availability bounds {component: (lo, hi)} (mass fractions of the feed);
        empty (the default): the configuration's blend, fixed; otherwise the components not
        named range over (0, 1).
    feed_bounds_tph: (lo, hi) fresh feed; None = (10 % of the configured rate, unbounded).
    speed_bounds: (lo, hi) fraction of critical; None = fixed at the configured speed.

    A circuit with several mills, crushers, screens, sumps (docs/optimise.md, "A whole
    circuit"); each mapping is keyed by the unit's name in ``[flowsheet.units]`` (None: the
    circuit's only unit of that kind), and a unit not named keeps its configured value:

    mill_speed_bounds: {mill: (lo, hi)} speed of the other mills, fraction of critical (the
        input ``unit_speed``); the primary mill's name stands for ``speed_bounds``.
    mill_power_max_kw: {mill: kW} net power limit of a mill; default its installed power.
    mill_filling_max: {mill: J} charge filling limit of a GTMMS mill; default ``filling_max``.
    crusher_setting_bounds: {crusher: (lo, hi)} mm: Whiten's K1 of a ``crusher_whiten`` unit
        (about its closed-side setting), K2 moved with it (K2 / K1 kept as configured).
    screen_cut_bounds: {screen: (lo, hi)} mm: the corrected cut size d50c of a
        ``screen_whiten`` unit (the aperture's effective cut).
    water_bounds: {sump or mixer: (lo, hi)} t/h: the water added at a sump or mixer (the
        cyclone feed water of a ball-mill sump).
    """

    objective: str = "throughput"
    product: tuple[ProductTarget, ...] = ()
    power_max_kw: float | None = None
    filling_max: float = DEFAULT_FILLING_MAX
    blend_bounds: dict = field(default_factory=dict)
    feed_bounds_tph: tuple[float, float] | None = None
    speed_bounds: tuple[float, float] | None = None
    mill_speed_bounds: dict = field(default_factory=dict)
    mill_power_max_kw: dict = field(default_factory=dict)
    mill_filling_max: dict = field(default_factory=dict)
    crusher_setting_bounds: dict = field(default_factory=dict)
    screen_cut_bounds: dict = field(default_factory=dict)
    water_bounds: dict = field(default_factory=dict)

    def __post_init__(self):
        if isinstance(self.product, ProductTarget):
            object.__setattr__(self, "product", (self.product,))
        object.__setattr__(self, "product", tuple(self.product))
        if len(self.product) > PRODUCT_ROWS:
            raise InputError(f"at most {PRODUCT_ROWS} product targets, got {len(self.product)}")
        ok = self.objective in ("throughput", "specific_energy") or \
            (self.objective.startswith("throughput:") and len(self.objective) > 11)
        if not ok:
            raise InputError(f"objective must be one of {OBJECTIVES}, got {self.objective!r}")
        if self.power_max_kw is not None:
            _check_positive(self.power_max_kw, "power limit (kW)")
        if not (math.isfinite(self.filling_max) and 0.0 < self.filling_max <= MAX_FILLING):
            raise InputError(f"filling limit must be in (0, {MAX_FILLING}] (the model's domain), "
                             f"got {self.filling_max!r}")
        bounds = {}
        for name, pair in dict(self.blend_bounds).items():
            lo, hi = _pair(pair, f"blend bounds of {name}")
            if not (0.0 <= lo <= hi <= 1.0):
                raise InputError(f"blend bounds of {name}: need 0 <= lo <= hi <= 1, "
                                 f"got {lo:g}:{hi:g}")
            bounds[name] = (lo, hi)
        object.__setattr__(self, "blend_bounds", bounds)
        if self.feed_bounds_tph is not None:
            lo, hi = _pair(self.feed_bounds_tph, "feed rate bounds (t/h)", allow_inf_high=True)
            if not (0.0 < lo <= hi):
                raise InputError(f"feed rate bounds (t/h): need 0 < lo <= hi, got {lo:g}:{hi:g}")
            object.__setattr__(self, "feed_bounds_tph", (lo, hi))
        if self.speed_bounds is not None:
            lo, hi = _pair(self.speed_bounds, "speed bounds (fraction of critical)")
            if not (0.0 < lo <= hi < 1.0):
                raise InputError(f"speed bounds (fraction of critical): need 0 < lo <= hi < 1, "
                                 f"got {lo:g}:{hi:g}")
            object.__setattr__(self, "speed_bounds", (lo, hi))
        self._check_unit_settings()

    def _check_unit_settings(self):
        """The circuit's unit settings: pairs lo <= hi in their physical range, limits > 0
        (the names and the ranges of the model are checked by the optimiser)."""
        checks = {"mill_speed_bounds": ("mill speed bounds (--speed-bounds, fraction of "
                                        "critical)", 0.0, 1.0),
                  "crusher_setting_bounds": ("crusher setting bounds (--crusher-setting, mm)",
                                             0.0, math.inf),
                  "screen_cut_bounds": ("screen cut bounds (--screen-cut, mm)", 0.0, math.inf),
                  "water_bounds": ("water addition bounds (--water-bounds, t/h)", -1e-300,
                                   math.inf)}
        for name, (what, low, high) in checks.items():
            out = {}
            for unit, pair in dict(getattr(self, name)).items():
                lo, hi = _pair(pair, f"{what} of {unit or 'the unit'}")
                if not (low < lo <= hi < high):
                    bound = "0 <= lo" if low < 0 else "0 < lo"
                    raise InputError(f"{what} of {unit or 'the unit'}: need {bound} <= hi"
                                     + (f" < {high:g}" if math.isfinite(high) else "")
                                     + f", got {lo:g}:{hi:g}")
                out[unit] = (lo, hi)
            object.__setattr__(self, name, out)
        for unit, v in dict(self.mill_power_max_kw).items():
            _check_positive(v, f"power limit (--power-max, kW) of mill {unit}")
        for unit, v in dict(self.mill_filling_max).items():
            if not (isinstance(v, (int, float)) and math.isfinite(v)
                    and 0.0 < v <= MAX_FILLING):
                raise InputError(f"filling limit (--filling-max) of mill {unit} must be in "
                                 f"(0, {MAX_FILLING}] "
                                 f"(the model's domain), got {v!r}")
        object.__setattr__(self, "mill_power_max_kw", dict(self.mill_power_max_kw))
        object.__setattr__(self, "mill_filling_max", dict(self.mill_filling_max))

    def with_(self, **changes) -> "OptimisationSpec":
        """A copy with fields replaced (validated again)."""
        return replace(self, **changes)


def _check_positive(v, name):
    if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
        raise InputError(f"{name} must be a finite number > 0, got {v!r}")


def _pair(pair, name, allow_inf_high=False):
    try:
        lo, hi = (float(v) for v in pair)
    except (TypeError, ValueError):
        raise InputError(f"{name}: need a (lo, hi) pair of numbers, got {pair!r}") from None
    if not math.isfinite(lo) or math.isnan(hi) or (not allow_inf_high and not math.isfinite(hi)):
        raise InputError(f"{name}: bounds must be finite numbers, got {lo!r}:{hi!r}")
    return lo, hi


# ============================================================================ result


def _spec_dict(spec: OptimisationSpec) -> dict:
    return {
        "objective": spec.objective,
        "product": [{"label": t.label, "size_mm": t.size_mm, "percent": t.percent,
                     "component": t.component or "blend", "kind": t.kind} for t in spec.product],
        "power_max_kW": spec.power_max_kw,
        "filling_max": spec.filling_max,
        "blend_bounds": {k: list(v) for k, v in spec.blend_bounds.items()},
        "feed_bounds_tph": list(spec.feed_bounds_tph) if spec.feed_bounds_tph else None,
        "speed_bounds": list(spec.speed_bounds) if spec.speed_bounds else None,
        "mill_speed_bounds": {k: list(v) for k, v in spec.mill_speed_bounds.items()},
        "mill_power_max_kW": dict(spec.mill_power_max_kw),
        "mill_filling_max": dict(spec.mill_filling_max),
        "crusher_setting_bounds_mm": {k: list(v) for k, v in spec.crusher_setting_bounds.items()},
        "screen_cut_bounds_mm": {k: list(v) for k, v in spec.screen_cut_bounds.items()},
        "water_bounds_tph": {k: list(v) for k, v in spec.water_bounds.items()},
    }
