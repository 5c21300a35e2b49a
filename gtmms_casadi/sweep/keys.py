"""What a varied config key path is to the model, and the scenarios checked against it.

A key path of the mill config (``appearance.silicate.e_top_kwh_t``) enters a scenario in
one of three ways, so that the model is rebuilt only where it must be:

* **parameter**: the key is a model parameter (an entry of the CasADi vector p, named by
  its key path: :class:`~gtmms_casadi.parameters.ParameterSet`) - 4D normalisers, JK A and
  b, transport and grate parameters, breakage efficiency, energy scale.  The scenario sets
  p; the model and its solver are built once per worker.
* **input**: ``feed.rate_tph``, ``feed.water_tph``, ``feed.blend.<component>``,
  ``mill.speed_fraction`` and, in a circuit, the speed of each mill after the first
  (``flowsheet.units.<mill>.speed_fraction`` of a perfect-mixing ball mill,
  ``flowsheet.units.<mill>.mill.speed_fraction`` of a GTMMS mill unit) are entries of the
  input vector u (``MillModel.inputs``: a blend share given for some components leaves the
  rest in their configured ratio; a feed rate without a water key keeps the configured
  water-to-solids ratio).  No rebuild either.
* **structural**: any other number (or list of numbers, with ``scale = true``) of the
  config - densities (SG), feed size tables, mill dimensions - is built into the model's
  constants.  A scenario with another structural value builds another model; the runner
  keeps the last few built per worker and the scenarios are grouped by their structural
  values (:mod:`.order`), so a list of a few levels costs a few builds per worker, while a
  continuous distribution on such a key costs one build per scenario (about 1.4 s for
  LKAB against 0.07 s for a solve).

:func:`resolve_keys` checks every key path against the config (an unknown one is an error
listing the nearest key paths that exist), and :func:`check_sample` every scenario against
the config's domain (the config's own validation, the parameters' ranges, the model's
pairwise checks and the inputs' rules), both before any work starts; an error names the
varied key, the value and the scenario.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass

import numpy as np

from ..config_reader import NEAR_CUTOFF
from ..errors import ConfigError, InputError
from ..sizes import retained_from_table
from .spec import SweepSpec, Varied

#: Config key paths that are entries of the model's input vector u, and the argument of
#: ``MillModel.inputs`` each one sets (the blend shares: ``feed.blend.<component>``).
INPUT_KEYS = {"feed.rate_tph": "feed_rate", "feed.water_tph": "water",
              "mill.speed_fraction": "speed"}
#: Inputs that the optimise job decides itself (a sweep cannot fix them).
OPTIMISE_DECISIONS = ("feed.rate_tph",)
#: How many near matches an unknown key's message lists.
NEAR_MATCHES = 5


@dataclass(frozen=True)
class KeyRole:
    """One config key path of a sweep: its role (parameter, input or structural) and the
    config's value (the base a ``scale = true`` entry multiplies)."""

    key: str
    role: str
    base: object
    #: the mill unit whose speed an input key sets ("" for the other keys)
    unit: str = ""


@dataclass(frozen=True)
class ScenarioMap:
    """Turns a scenario's values (by varied name) into model overrides; plain data, sent
    to the workers."""

    varied: tuple[Varied, ...]
    roles: dict

    def overrides(self, row) -> dict:
        """{key path: value} of one scenario (``row``: values in the varied order), with
        ``scale`` entries multiplied into the config's value."""
        out = {}
        for v, value in zip(self.varied, row):
            for key in v.keys:
                out[key] = _apply(self.roles[key].base, float(value), v.scale)
        return out

    def split(self, overrides: dict) -> tuple[dict, dict, dict]:
        """(parameter overrides, ``MillModel.inputs`` keyword arguments, structural
        overrides) of a scenario's {key path: value}."""
        params, inputs, structural = {}, {}, {}
        for key, value in overrides.items():
            role = self.roles[key].role
            if role == "parameter":
                params[key] = value
            elif role == "structural":
                structural[key] = value
            elif key.startswith("feed.blend."):
                inputs.setdefault("blend", {})[key.removeprefix("feed.blend.")] = value
            elif self.roles[key].unit:
                inputs.setdefault("unit_speeds", {})[self.roles[key].unit] = value
            else:
                inputs[INPUT_KEYS[key]] = value
        return params, inputs, structural

    @property
    def structural_keys(self) -> list[str]:
        return [k for k, r in self.roles.items() if r.role == "structural"]

    def structural_columns(self) -> list[int]:
        """Indices of the varied entries that set a structural key (grouped by order.py)."""
        return [j for j, v in enumerate(self.varied)
                if any(self.roles[k].role == "structural" for k in v.keys)]


def _apply(base, value: float, scale: bool):
    if not scale:
        if isinstance(base, int) and not isinstance(base, bool) and float(value).is_integer():
            return int(value)   # integer keys (e.g. model.segments) stay integers
        return value
    if isinstance(base, list):
        return [float(b) * value for b in base]
    return float(base) * value


# ----------------------------------------------------------------------------- keys

def numeric_leaves(raw: dict, prefix: str = "") -> dict:
    """{key path: value} of every number and list of numbers in a config dict."""
    out = {}
    for k, v in raw.items():
        path = f"{prefix}.{k}" if prefix else k
        if isinstance(v, dict):
            out.update(numeric_leaves(v, path))
        elif _is_number(v) or (isinstance(v, list) and v and all(_is_number(x) for x in v)):
            out[path] = v
    return out


def config_leaves(cfg) -> dict:
    """{key path: value} of every number (and list of numbers) of a configuration, the
    definitions of a circuit's other mills included by the names their parameters have
    (``flowsheet.units.<unit>.<key path in its definition>``: an inline ``config`` table's
    keys without ``config``, a mill file's keys as if inline), which
    :meth:`MillConfig.with_values` sets."""
    import tomllib
    from pathlib import Path

    from ..config_reader import read_text_file

    leaves = numeric_leaves(cfg.raw)
    units = cfg.raw.get("flowsheet", {}).get("units", {})
    for name, unit in units.items():
        ref = unit.get("config") if isinstance(unit, dict) else None
        if isinstance(ref, str):
            path = Path(ref) if Path(ref).is_absolute() else Path(cfg.source).parent / ref
            ref = tomllib.loads(read_text_file(path, "mill file"))
        if isinstance(ref, dict):
            prefix = f"flowsheet.units.{name}"
            leaves = {k: v for k, v in leaves.items() if not k.startswith(prefix + ".config.")}
            leaves.update(numeric_leaves(ref, prefix))
    return leaves


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def resolve_keys(spec: SweepSpec, model) -> ScenarioMap:
    """Every varied key path checked against the config of ``model`` and given its role
    (module docstring); :class:`ConfigError` at the sweep's ``vary[i]`` otherwise."""
    cfg = model.config
    leaves = config_leaves(cfg)
    params = model.parameters
    inputs = {**INPUT_KEYS, **{f"feed.blend.{c}": "blend" for c in model.components}}
    # the speed of each mill after the first: an entry of u too (``unit_speed``)
    unit_speeds = {u.speed_key: u for u in getattr(model, "mill_units", ())}
    roles = {}
    for v in spec.varied:
        for key in v.keys:
            unit = unit_speeds.get(key)
            roles[key] = (KeyRole(key=key, role="input", base=float(unit.speed_fraction),
                                  unit=unit.name) if unit is not None else
                          _role(key, v, cfg, leaves, params, inputs, spec.job["kind"], model))
    return ScenarioMap(varied=spec.varied, roles=roles)


def _role(key, v: Varied, cfg, leaves, params, inputs, job_kind, model=None) -> KeyRole:
    where = f"{v.where}.key" if len(v.keys) == 1 else f"{v.where}.keys"
    if key in params:
        role, base = "parameter", leaves.get(key, params[key].default)
    elif key in inputs:
        if job_kind == "optimise" and key in OPTIMISE_DECISIONS:
            raise ConfigError(where, f"{key} is a decision of the optimise job (it finds the "
                                     f"feed rate); vary it with kind = 'steady'")
        role, base = "input", _input_base(key, cfg)
    elif key in leaves:
        role, base = "structural", leaves[key]
    else:
        raise ConfigError(where, _unknown_key_message(key, cfg.raw, leaves, params, inputs)
                          + (_primary_hint(key, model) if model is not None else ""))
    if isinstance(base, list) and not v.scale:
        raise ConfigError(where, f"{key} is a list of {len(base)} numbers in the config; set "
                                 f"scale = true to multiply it by the sampled value")
    return KeyRole(key=key, role=role, base=base)


def _input_base(key: str, cfg) -> float:
    if key.startswith("feed.blend."):
        return float(cfg.feed["blend"][key.removeprefix("feed.blend.")])
    if key == "mill.speed_fraction":
        return float(cfg.mill.speed_fraction)
    return float(cfg.feed[key.removeprefix("feed.")])


def _unknown_key_message(key, raw, leaves, params, inputs) -> str:
    node = raw
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            node = None
            break
        node = node[part]
    if node is not None:
        kind = "a table" if isinstance(node, dict) else f"{node!r}, not a number"
        return f"{key} is {kind} in the config; a sweep varies numbers"
    candidates = sorted(set(leaves) | set(params.names) | set(inputs))
    near = difflib.get_close_matches(key, candidates, n=NEAR_MATCHES, cutoff=NEAR_CUTOFF)
    hint = (f"; did you mean {', '.join(near)}?" if near else
            f"; the config's numeric keys include {', '.join(candidates[:8])}, ...")
    return f"no such key in the config: {key}{hint}{_unit_keys(key, raw, leaves, params)}"


def _primary_hint(key: str, model) -> str:
    from ..sensitivity import primary_mill_hint

    return primary_mill_hint(model, key)


def _unit_keys(key: str, raw: dict, leaves, params) -> str:
    """Under ``flowsheet.units.<unit>.`` of a unit the circuit has: every key of that unit a
    sweep can vary (its parameters, then its other numbers), so that a mistyped key of a
    secondary mill or classifier is told what there is."""
    parts = key.split(".")
    units = raw.get("flowsheet", {}).get("units", {}) if isinstance(raw, dict) else {}
    if len(parts) < 4 or parts[:2] != ["flowsheet", "units"] or parts[2] not in units:
        return ""
    unit = units[parts[2]]
    if isinstance(unit, dict) and unit.get("kind") == "gtmms_mill" and "config" not in unit:
        return ""            # the file's own mill: its keys are the top-level ones (the hint)
    head = ".".join(parts[:3]) + "."
    own = [n for n in params.names if n.startswith(head)]
    other = [k for k in sorted(leaves) if k.startswith(head) and k not in own]
    if not own and not other:
        return f"; unit {parts[2]!r} has no number a sweep can vary"
    return (f"; unit {parts[2]!r} has the parameters {', '.join(own) or 'none'}"
            + (f" and the numbers {', '.join(other)}" if other else ""))


# ----------------------------------------------------------------------------- domain

def check_sample(keymap: ScenarioMap, values: np.ndarray, model) -> None:
    """Raise :class:`InputError` at the first scenario outside the config's domain.

    Each scenario's parameter and structural overrides go through the config's own
    validation (``MillConfig.with_values``: ranges, cross-checks), the feed tables onto the model's
    size grid where a structural key changes them, the parameters' ranges and the model's
    pairwise checks, and ``MillModel.inputs`` (blend shares, speed domain).  The message
    names the varied keys and values of the scenario, and how many scenarios fail.
    """
    bad = []
    for i, row in enumerate(values):
        why = scenario_problem(keymap, row, model)
        if why is not None:
            bad.append((i, row, why))
    if bad:
        i, row, why = bad[0]
        at = ", ".join(f"{v.name} = {x:.6g}" for v, x in zip(keymap.varied, row))
        raise InputError(f"sweep: scenario {i} ({at}) is outside the config's domain: {why}; "
                         f"{len(bad)} of {len(values)} scenarios are (narrow the distribution "
                         f"or give it bounds = [lo, hi])")


def scenario_problem(keymap: ScenarioMap, row, model) -> str | None:
    """Why one scenario is outside the config's domain, or None."""
    overrides = keymap.overrides(row)
    params, inputs, structural = keymap.split(overrides)
    try:
        # inputs are checked by MillModel.inputs (a partial blend is completed there)
        cfg = model.config.with_values({**params, **structural})
        if structural:
            _check_feed_tables(cfg)
        p = model.parameters.values(params)
        model.check_parameters(p)
        model.inputs(**inputs)
    except (ConfigError, InputError) as exc:
        return str(exc)
    return None


def _check_feed_tables(cfg) -> None:
    """The feed tables onto the size grid (what building the model does first)."""
    for c, comp in cfg.components.items():
        if comp.feed_sizes_mm is not None:
            retained_from_table(cfg.sieves_mm, comp.feed_sizes_mm, comp.feed_passing_percent,
                                where=f"components.{c}.feed_sizes_mm")
