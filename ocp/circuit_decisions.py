"""What the throughput optimiser decides and limits on a whole circuit (docs/optimise.md).

A circuit (``[flowsheet]``) adds to the one-mill decisions (fresh feed, blend, the primary
mill's speed):

* the speed of every other mill, the model input ``unit_speed`` (fraction of critical);
* unit settings that are model parameters (:data:`gtmms_casadi.units.flowsheet.
  SYMBOLIC_UNIT_PARAMETERS`), made decision variables of the NLP: the NLP's parameter vector
  keeps every other model parameter, and these entries are replaced by decision variables:

  - the pebble crusher's setting: Whiten's K1 (mm) of a ``crusher_whiten`` unit, "about the
    closed-side setting"; K2 is moved with it, K2 = K1 (K2 / K1 as configured), since the JK
    regressions of K1 and K2 both rise in proportion to the closed-side setting at first
    order (Napier-Munn et al. 1996; our choice: one setting, not two free breakpoints);
  - a screen's corrected cut size d50c (mm) of a ``screen_whiten`` unit (its aperture);
  - the water added at a sump or mixer (t/h): the cyclone feed water of a ball-mill sump.

and to the one-mill limits, one net-power row per mill (default its installed power) and
one filling row per GTMMS mill (default the specification's filling limit, capped by the
model's domain at the mill's speed).  A perfect-mixing ball mill's filling is its ball
filling, a constant of the unit: it is reported, not constrained.

Powers and fillings are written in each mill's lifted totals (power density x solids volume)
where the mill has them, as for the one-mill NLP, so the Hessian stays sparse.

Each decision variable is scaled by its configured value (or its upper bound), so the NLP
sees numbers of order one.  Units: t/h, kW, mm, fraction of critical.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from gtmms_casadi.config import check_speed_fraction
from gtmms_casadi.errors import InputError
from gtmms_casadi.steady_state import DOMAIN_MARGIN, MAX_FILLING
from gtmms_casadi.units.ball_mill_perfect_mixing import SPEED_RANGE


@dataclass(frozen=True)
class ParameterDecision:
    """A unit setting that is a model parameter, as a decision variable of the NLP.

    kind: "crusher" | "screen" | "water"; unit: the unit's name; key: the model parameter
    (its key path) that the decision is; tied: parameters moved in proportion to it (the
    crusher's K2); option: the CLI option; ref: the scale of the decision (its config value).
    """

    kind: str
    unit: str
    key: str
    tied: tuple
    label: str
    unit_label: str
    option: str
    ref: float

    @property
    def name(self) -> str:
        return f"{self.unit} {self.label}"


#: unit kind -> (decision kind, parameter key, tied keys, label, unit, CLI option, spec field)
DECISION_KINDS = {
    "crusher_whiten": ("crusher", "k1_mm", ("k2_mm",), "setting (K1)", "mm",
                       "--crusher-setting", "crusher_setting_bounds"),
    "screen_whiten": ("screen", "d50c_mm", (), "cut size (d50c)", "mm", "--screen-cut",
                      "screen_cut_bounds"),
    "sump": ("water", "water_addition_tph", (), "water addition", "t/h", "--water-bounds",
             "water_bounds"),
    "mixer": ("water", "water_addition_tph", (), "water addition", "t/h", "--water-bounds",
              "water_bounds"),
}

#: decision kind -> its CLI option
DECISION_OPTIONS = {v[0]: v[5] for v in DECISION_KINDS.values()}


def parameter_decisions(model, p) -> list[ParameterDecision]:
    """The unit settings of the circuit that can be decided, in flowsheet order (none for a
    mill alone); ``p``: the numeric model parameters (the scale of each decision)."""
    if not model.is_circuit:
        return []
    names = model.parameters.names
    out = []
    for unit, node in model.flowsheet.graph.units.items():
        if node.kind not in DECISION_KINDS:
            continue
        kind, key, tied, label, unit_label, option, _ = DECISION_KINDS[node.kind]
        path = f"flowsheet.units.{unit}."
        value = float(p[names.index(path + key)])
        out.append(ParameterDecision(kind, unit, path + key, tuple(path + t for t in tied),
                                     label, unit_label, option, max(abs(value), 1.0)))
    return out


def decided_parameters(model, p_sym, theta_hat, decisions):
    """The model's parameter vector with the decided entries replaced: entry ``key`` by
    ref * theta_hat, each tied entry by that times its configured ratio to ``key``."""
    names = model.parameters.names
    rows = ca.vertsplit(p_sym)
    for j, d in enumerate(decisions):
        i = names.index(d.key)
        value = d.ref * theta_hat[j]
        for t in d.tied:
            k = names.index(t)
            rows[k] = value * p_sym[k] / p_sym[i]
        rows[i] = value
    return ca.vertcat(*rows)


def with_decisions(model, p, decisions, values) -> np.ndarray:
    """Numeric parameters ``p`` with the decisions at ``values`` (their units: mm, t/h)."""
    names = model.parameters.names
    out = np.array(p, dtype=float)
    for d, v in zip(decisions, values):
        i = names.index(d.key)
        for t in d.tied:
            k = names.index(t)
            out[k] = float(v) * p[k] / p[i]
        out[i] = float(v)
    return out


# ----------------------------------------------------------------------------- mill limits
@dataclass(frozen=True)
class MillRow:
    """One mill's power (and, for a GTMMS mill, filling) in the NLP."""

    name: str
    kind: str
    installed_kw: float
    has_filling: bool
    #: the index of the mill in ``unit_speed`` (None: the primary mill, input ``speed``)
    unit_index: int | None


def mill_rows(model) -> list[MillRow]:
    """The primary mill, then each other mill (:attr:`MillModel.mill_units`)."""
    rows = [MillRow(model.mill_names[0], "gtmms_mill",
                    float(model.config.mill.installed_power_kw), True, None)]
    for j, m in enumerate(model.mill_units):
        rows.append(MillRow(m.name, m.kind, float(m.installed_power_kw),
                            m.kind == "gtmms_mill", j))
    return rows


def mill_power_and_filling(model, z, outputs) -> tuple[list, list]:
    """Net power (kW) of every mill and filling of every GTMMS mill, as NLP expressions:
    in the lifted totals of a GTMMS mill (:meth:`MillModel.lifted_power_and_filling` on its
    lifted block), from the model's outputs ``mill_power_kw`` for a perfect-mixing mill."""
    L = model.layout
    power, filling = model.lifted_power_and_filling(z)
    powers, fillings = [power], [filling]
    for j, m in enumerate(model.mill_units):
        if m.kind == "gtmms_mill":
            p_j, f_j = m.model.lifted_power_and_filling(z[L.lifted.slice(f"unit:{m.name}")])
            powers.append(p_j)
            fillings.append(f_j)
        else:
            powers.append(outputs["mill_power_kw"][1 + j])
    return powers, fillings


def unit_filling_cap(unit, speed_lo: float, speed_hi: float) -> float:
    """The model's filling cap of another GTMMS mill over its speed bounds (the steady
    state's rule: MAX_FILLING, or less where its power model's domain ends sooner)."""
    speeds = np.linspace(speed_lo, speed_hi, 9 if speed_hi > speed_lo else 1)
    return float(min(min(MAX_FILLING, DOMAIN_MARGIN * unit.filling_limit(float(v)))
                     for v in speeds))


#: The speed range (fraction of critical, open) a ``ball_mill_perfect_mixing`` unit
#: accepts (its ``speed_fraction``); an optimiser's bounds on it are held to the same range
#: (not to Morrell's [0.56, 0.96] of a GTMMS mill's charge shape).
PERFECT_MIXING_SPEED_RANGE = SPEED_RANGE


def check_unit_speed_bounds(unit, lo: float, hi: float) -> None:
    """A mill unit's speed bounds (--speed-bounds MILL=LO:HI) inside the speeds its power
    model is defined for: a GTMMS mill's power model's domain, a perfect-mixing ball mill's
    configured range; InputError naming the option, the mill, the range and the value."""
    key = f"speed bounds of mill {unit.name} (--speed-bounds)"
    if unit.kind == "gtmms_mill":
        for v in (lo, hi):
            check_speed_fraction(v, unit.model.config.power.model, key=key)
        return
    a, b = PERFECT_MIXING_SPEED_RANGE
    for v in (lo, hi):
        if not (a < v < b):
            raise InputError(f"{key}: {v:g} is outside ({a:g}, {b:g}), the speeds (fraction "
                             f"of critical) of the {unit.kind} unit's power model (the range "
                             f"of flowsheet.units.{unit.name}.speed_fraction)")


def named_unit(mapping: dict, choices: list[str], what: str, option: str) -> dict:
    """``mapping`` with the key None replaced by the only unit of its kind; an unknown
    name is an InputError naming the option and the choices."""
    out = {}
    for name, value in mapping.items():
        if name is None:
            if len(choices) != 1:
                raise InputError(f"{option}: the circuit has {len(choices)} {what}s "
                                 f"({', '.join(choices) or 'none'}); name one as NAME=...")
            name = choices[0]
        if name not in choices:
            raise InputError(f"{option}: unknown {what} {name!r}; the circuit's {what}s are "
                             f"{choices or 'none'}")
        out[name] = value
    return out


def check_cut_range(model, d: ParameterDecision, lo: float, hi: float, p) -> None:
    """A crusher setting or screen cut must keep every cut inside the size grid (and the
    crusher's K2 = K1 x ratio too): InputError naming the option and the range allowed."""
    if d.kind == "water":
        return
    grid_lo, grid_hi = float(model.sizes.sieves[-1]), float(model.sizes.sieves[0])
    names = model.parameters.names
    ratio = max([float(p[names.index(t)] / p[names.index(d.key)]) for t in d.tied] + [1.0])
    top = grid_hi / ratio
    if not (grid_lo <= lo and hi <= top):
        extra = (f" (K2 = {ratio:.4g} K1 as configured must stay below the top size "
                 f"{grid_hi:g} mm)" if d.tied else "")
        raise InputError(f"{d.option} {d.unit}: {lo:g}:{hi:g} mm is outside the size grid: "
                         f"the allowed range is {grid_lo:.4g}:{top:.4g} mm{extra}")


def free_variables(model) -> np.ndarray:
    """Indices in (x, z) of the variables the NLP leaves without the bound >= 0: the
    streams into the units with a hold-up (``mill_feed``, ``sump_feed``, each other mill's
    inlet, the last C n + 1 entries of its lifted block) and the contents of the linear
    units (sumps, perfect-mixing mills).  Each is a linear function of non-negative
    quantities, so the bound is implied; kept, it pins the near-empty classes at the
    barrier's scale (docstring of ThroughputOptimiser._variable_bounds)."""
    L = model.layout
    nx = L.state.size
    rows = []
    for name in ("sump_solids", "sump_water"):
        if name in L.state:
            rows.extend(range(L.state.slice(name).start, L.state.slice(name).stop))
    for name in ("mill_feed", "mill_feed_water", "sump_feed", "sump_feed_water"):
        if name in L.lifted:
            sl = L.lifted.slice(name)
            rows.extend(range(nx + sl.start, nx + sl.stop))
    for m in model.mill_units:
        key = f"unit:{m.name}"
        if m.kind != "gtmms_mill":
            rows.extend(range(L.state.slice(key).start, L.state.slice(key).stop))
        sl = L.lifted.slice(key)
        rows.extend(range(nx + sl.stop - m.n_inlet, nx + sl.stop))
    return np.array(rows, dtype=int)
