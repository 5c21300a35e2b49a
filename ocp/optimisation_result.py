"""What the throughput optimiser answers: the optimum with every constraint's value, limit and
marginal value (:class:`OptimisationResult`), and trade-offs against a varied specification
(:class:`TradeOff`).

Split from :mod:`ocp.optimise` (the optimiser itself), which re-exports every name here.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gtmms_casadi.steady_state import SteadyState

from .optimisation_spec import OptimisationSpec, _spec_dict

#: |IPOPT multiplier| (scaled rows and decisions) under which an active limit's marginal
#: value is barrier noise: a flat direction (the real ones of the examples are above 1e-3).
FLAT_MULTIPLIER = 1e-7


@dataclass
class ConstraintReport:
    """One specification or bound at the optimum, with its marginal value.

    marginal: change of the optimal objective per unit rise of the limit (``marginal_unit``),
    e.g. t/h per kW of power limit; zero for a constraint that does not limit the optimum.
    """

    name: str
    kind: str            # "power", "filling", "product", "blend", "feed", "speed"
    sense: str           # "<=" or ">="
    value: float
    limit: float
    unit: str
    active: bool
    multiplier: float    # IPOPT's multiplier of the scaled row (minimisation form)
    marginal: float
    marginal_unit: str
    #: the mill a power, filling or speed limit belongs to (a circuit); the unit of a setting
    mill: str | None = None
    unit_name: str | None = None

    def as_dict(self) -> dict:
        return {k: (float(v) if isinstance(v, (np.floating, float)) else v)
                for k, v in self.__dict__.items()}


@dataclass
class OptimisationResult:
    """A converged optimum: decisions, constraints with marginal values, the steady state."""

    spec: OptimisationSpec
    status: str
    iterations: int
    wall_s: float
    objective: str
    objective_value: float
    objective_unit: str
    feed_rate_tph: float
    blend: dict
    speed_fraction: float
    water_tph: float
    constraints: list
    steady_state: SteadyState
    _w: np.ndarray = field(repr=False, default=None)
    _scale: np.ndarray = field(repr=False, default=None)
    #: max scaled constraint violation of IPOPT's point, and the clause of the acceptance
    #: rule (:mod:`gtmms_casadi.acceptance`) that accepted it
    max_residual: float = float("nan")
    accepted_by: str = ""
    #: the blend bounds in force {component: (lo, hi)}, mass fractions (lo == hi: fixed)
    blend_bounds: dict = field(default_factory=dict)
    #: every mill's speed at the optimum (fraction of critical), the primary mill first
    mill_speeds: dict = field(default_factory=dict)
    #: a circuit's unit settings at the optimum {name: {unit, kind, parameter, value, ...}}
    settings: dict = field(default_factory=dict)

    @property
    def bottleneck(self) -> dict | None:
        """The mill whose active limit is worth most per 1 % of the limit, or None
        (:func:`bottleneck`)."""
        return bottleneck(self.constraints)

    @property
    def active(self) -> list:
        """The active constraints (those that limit the optimum)."""
        return [c for c in self.constraints if c.active]

    def constraint(self, kind: str, name: str | None = None) -> ConstraintReport:
        for c in self.constraints:
            if c.kind == kind and (name is None or c.name == name):
                return c
        raise KeyError(f"no constraint of kind {kind!r}" + (f" named {name!r}" if name else ""))

    def report(self) -> dict:
        """JSON-ready: optimum, constraints and marginal values, the full steady state."""
        return {
            "status": self.status,
            "solver": {"name": "ipopt", "iterations": self.iterations, "wall_s": self.wall_s,
                       "max_residual": self.max_residual, "accepted_by": self.accepted_by},
            "objective": {"name": self.objective, "value": self.objective_value,
                          "unit": self.objective_unit},
            "optimum": {"feed_rate_tph": self.feed_rate_tph, "blend": dict(self.blend),
                        "speed_fraction": self.speed_fraction, "water_tph": self.water_tph},
            "blend_bounds_in_force": {c: list(v) for c, v in self.blend_bounds.items()},
            "active_constraints": [c.name for c in self.active],
            "constraints": [c.as_dict() for c in self.constraints],
            "mills": self._mills_report(),
            **self._circuit_totals(),
            "settings": {k: dict(v) for k, v in self.settings.items()},
            "bottleneck": self.bottleneck,
            # what binds besides the fixed decisions (the bottleneck's context, or what sets
            # the optimum when no mill limit binds)
            "optimum_set_by": [c.name for c in self.active if "fixed" not in c.name],
            "spec": _spec_dict(self.spec),
            "steady_state": self.steady_state.report(),
        }

    def summary(self) -> str:
        """Engineering summary lines (what the CLI prints)."""
        ss = self.steady_state
        lines = [f"  optimum ({self.status}, {self.iterations} IPOPT iterations, "
                 f"{self.wall_s:.2f} s): {self.objective} = {self.objective_value:.4g} "
                 f"{self.objective_unit}",
                 f"  feed {self.feed_rate_tph:.1f} t/h, blend "
                 + ", ".join(f"{k} {100 * v:.1f} %" for k, v in self.blend.items())
                 + f", speed {100 * self.speed_fraction:.1f} % of critical, "
                 f"water {self.water_tph:.1f} t/h",
                 *self._blend_bounds_lines(),
                 f"  {self._primary_prefix()}net power {ss.power_kw:.0f} kW, specific energy "
                 f"{float(ss.outputs['specific_energy_kwh_t']):.2f} kWh/t, filling "
                 f"{ss.filling:.3f}, hold-up {ss.holdup_t():.1f} t",
                 _p80_line(ss),
                 *self._mill_lines(),
                 *self._circuit_lines(),
                 "  constraints (marginal value of the limit):"]
        for c in self.constraints:
            flag = "ACTIVE" if c.active else "      "
            # an inactive limit's marginal value is zero (IPOPT leaves ~1e-10 of barrier noise);
            # so is an active one's at that noise level (a flat direction: a fixed ball-mill
            # speed, a sump water that changes nothing), printed as 0, not as +2e-09
            if not c.active:
                value = "-"
            elif abs(c.multiplier) < FLAT_MULTIPLIER:
                value = f"0 {c.marginal_unit} (flat)"
            else:
                value = f"{c.marginal:+.4g} {c.marginal_unit}"
            lines.append(f"    {flag} {c.name:<34s} {c.value:10.4g} {c.sense} {c.limit:<10.4g} "
                         f"{c.unit:<10s} {value}")
        return "\n".join(lines)


    def _mills_report(self) -> dict:
        """Each mill at the optimum: speed, power and filling with their limits."""
        powers, fillings = mill_figures(self.steady_state)
        limits = {(c.kind, c.mill): c for c in self.constraints if c.mill}
        out = {}
        for k, (name, speed) in enumerate(self.mill_speeds.items()):
            power, filling = limits.get(("power", name)), limits.get(("filling", name))
            out[name] = {"speed_fraction": speed, "power_kW": powers[k],
                         "power_limit_kW": power.limit if power else None,
                         "filling": fillings[k],
                         "filling_limit": filling.limit if filling else None}
        return out

    def _circuit_totals(self) -> dict:
        """A circuit with several mills: every mill's net power (kW) and their sum over the
        fresh feed (kWh/t), as `gtmms steady --json` writes them; empty otherwise."""
        if len(self.mill_speeds) < 2:
            return {}
        total = float(sum(r["power_kW"] for r in self._mills_report().values()))
        return {"circuit_power_kW": total,
                "circuit_specific_energy_kWh_per_t": total / self.feed_rate_tph}

    def _primary_prefix(self) -> str:
        """'<primary mill>: ' on a circuit with several mills (whose summary line of power,
        specific energy and filling is that mill's alone), else ''."""
        if len(self.mill_speeds) < 2:
            return ""
        return f"{next(iter(self.mill_speeds))}: "

    def _mill_lines(self) -> list[str]:
        """A circuit with several mills: each mill's figures, the bottleneck, the settings."""
        if len(self.mill_speeds) < 2:
            return []
        mills = self._mills_report()
        totals = self._circuit_totals()
        # the circuit's figures: the line above is the primary mill's alone (a minimised
        # specific energy is the circuit's, every mill's power over the fresh feed)
        lines = [f"  mills (circuit {totals['circuit_power_kW']:.0f} kW, "
                 f"{totals['circuit_specific_energy_kWh_per_t']:.2f} kWh/t of fresh feed):"]
        for name, r in mills.items():
            fill = (f"filling {r['filling']:.3f} of {r['filling_limit']:.3g}"
                    if r["filling_limit"] is not None
                    else f"filling {r['filling']:.3f} (its ball filling)")
            lines.append(f"    {name:<12s} speed {100 * r['speed_fraction']:.1f} % of critical, "
                         f"{r['power_kW']:.0f} of {r['power_limit_kW']:.0f} kW, {fill}")
        for name, v in self.settings.items():
            lines.append(f"  setting: {name} = {v['value']:.4g} {v['unit_of_value']}")
        b = self.bottleneck
        if b is None:
            binding = ", ".join(c.name for c in self.active if "fixed" not in c.name)
            lines.append("  bottleneck: no mill limit binds (the optimum is set by "
                         f"{binding or 'the fixed decisions'})")
        else:
            lines.append(f"  bottleneck: {b['mill']} ({b['limit']} at its limit "
                         f"{b['limit_value']:.4g}: {b['marginal']:+.4g} {b['marginal_unit']}, "
                         f"{b['per_percent_of_limit']:.3g} {self.objective_unit} per 1 % of "
                         f"the limit)")
        return lines

    def _blend_bounds_lines(self) -> list[str]:
        """The blend bounds the optimum was found within: fixed, or each share's range."""
        bounds = self.blend_bounds
        if not bounds:
            return []
        if all(lo == hi for lo, hi in bounds.values()):
            return ["  blend bounds: the config's blend, fixed ("
                    + ", ".join(f"{c} {100 * lo:.1f} %" for c, (lo, _) in bounds.items())
                    + "; --blend-bounds frees it)"]
        return ["  blend bounds: " + ", ".join(
            f"{c} {100 * lo:.1f} % (fixed)" if lo == hi else f"{c} {100 * lo:.4g}-{100 * hi:.4g} %"
            for c, (lo, hi) in bounds.items())]

    def _circuit_lines(self) -> list[str]:
        """A circuit's circulating load and streams at the optimum (none for a mill alone)."""
        ss = self.steady_state
        if not ss.model.is_circuit:
            return []
        from gtmms_casadi.flowsheet_plotting import flowsheet_summary_lines

        report = ss.report()
        return ([f"  circuit: circulating load {100 * report['circulating_load']:.1f} %; "
                 f"streams:"] + [f"    {line}" for line in flowsheet_summary_lines(report)])


@dataclass
class TradeOffPoint:
    """One point of a trade-off: status "optimal" (with result), "infeasible" or "failed"."""

    value: float
    result: OptimisationResult | None
    status: str
    reason: str | None

    @property
    def infeasible(self) -> str | None:
        return self.reason if self.status == "infeasible" else None


@dataclass
class TradeOff:
    """A sequence of optima against one varied specification."""

    variable: str
    unit: str
    spec: OptimisationSpec
    points: list

    def rows(self) -> list[dict]:
        out = []
        for pt in self.points:
            row = {self.variable: pt.value}
            if pt.result is None:
                row.update({"feasible": False, "status": pt.status, "reason": pt.reason})
            else:
                res, ss = pt.result, pt.result.steady_state
                row.update({"feasible": True, "status": "optimal",
                            "objective": res.objective_value,
                            "feed_rate_tph": res.feed_rate_tph,
                            **{f"blend_{c}": v for c, v in res.blend.items()},
                            "speed_fraction": res.speed_fraction, "power_kW": ss.power_kw,
                            "filling": ss.filling, "p80_blend_mm": ss.p80_mm(),
                            "active": [c.name for c in res.active]})
            out.append(row)
        return out

    def table(self) -> str:
        """Plain-text table (markdown pipe format)."""
        comps = None
        for pt in self.points:
            if pt.result is not None:
                comps = list(pt.result.blend)
                break
        comps = comps or []
        share = self.unit == "fraction"
        head = [f"{self.variable} [{'%' if share else self.unit}]", "feed [t/h]", *[f"{c} [%]" for c in comps],
                "speed [% crit]", "power [kW]", "filling", "P80 blend [mm]", "active"]
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for pt in self.points:
            shown = f"{100 * pt.value:.4g}" if share else f"{pt.value:.4g}"
            if pt.result is None:
                why = (pt.reason or "").split(": cannot meet ")[-1].split(" within")[0]
                cells = [shown, pt.status, *[""] * len(comps), "", "", "", "",
                         f"cannot meet {why}" if pt.status == "infeasible" else why[:60]]
            else:
                r, ss = pt.result, pt.result.steady_state
                cells = [shown, f"{r.feed_rate_tph:.1f}",
                         *[f"{100 * r.blend[c]:.1f}" for c in comps],
                         f"{100 * r.speed_fraction:.1f}", f"{ss.power_kw:.0f}",
                         f"{ss.filling:.3f}", f"{ss.p80_mm():.3f}",
                         ", ".join(c.name for c in r.active if c.kind != "blend"
                                   or "fixed" not in c.name)]
            lines.append("| " + " | ".join(cells) + " |")
        return "\n".join(lines)

    def report(self) -> dict:
        return {"variable": self.variable, "unit": self.unit, "points": self.rows()}


def mill_figures(ss) -> tuple[list[float], list[float]]:
    """Every mill's net power (kW) and filling at a steady state, the primary mill first."""
    o = ss.outputs
    if "mill_power_kw" in o:
        return ([float(v) for v in np.atleast_1d(o["mill_power_kw"])],
                [float(v) for v in np.atleast_1d(o["mill_filling"])])
    return [float(ss.power_kw)], [float(ss.filling)]


def bottleneck(constraints) -> dict | None:
    """The mill whose active power or filling limit is worth most per 1 % of the limit
    (module docstring); None when no mill limit binds."""
    best = None
    for c in constraints:
        if not (c.active and c.kind in ("power", "filling") and c.mill):
            continue
        per_percent = abs(c.marginal) * (c.limit * (100.0 if c.kind == "filling" else 1.0)) \
            / 100.0
        if best is None or per_percent > best["per_percent_of_limit"]:
            best = {"mill": c.mill, "limit": c.name, "kind": c.kind, "value": c.value,
                    "limit_value": c.limit, "marginal": c.marginal,
                    "marginal_unit": c.marginal_unit, "per_percent_of_limit": per_percent}
    return best


def _p80_line(ss) -> str:
    """The product P80s (mm); a P80 at the finest sieve is said to be a bound (more than
    80 % passes that sieve: the interpolation stops there), with the product limit that
    does mean something there (a passing at that size)."""
    finest = float(ss.model.sizes.sieves[-1])
    values = [(c, ss.p80_mm(c)) for c in ss.components] + [("blend", ss.p80_mm())]
    line = "  product P80: " + ", ".join(f"{c} {v:.3g} mm" for c, v in values)
    floor = [c for c, v in values if v <= finest * (1.0 + 1e-6)]
    if floor:
        line += (f" ({', '.join(floor)}: at the finest sieve {finest:.3g} mm, more than 80 % "
                 f"passes it, so the figure is a bound; a product limit there is a passing, "
                 f"--passing {finest:.3g}=PCT)")
    return line
