"""What a sweep's results say: distributions of the outputs and their sensitivities.

Outputs analysed (:func:`headline_outputs`): the optimise job's throughput (the optimal
fresh feed, t/h) or, for the steady job at a given feed, its specific energy (kWh/t) and
net power (kW) - on a circuit with several mills the circuit's (every mill's power, per
tonne of fresh feed), and each mill's power beside it; and the blend's product P80 (mm)
for both.  Distributions are over the
scenarios with status ``ok``; the share of the others is reported with them (a failed
steady state is an overloaded mill or no balance: an answer too).

Sensitivities of each output to each varied key:

* first-order Sobol indices S1 (the share of the output's variance explained by one key
  alone) and total indices ST, by SALib's Saltelli estimator when the sweep's sampling is
  ``sobol`` and every scenario of the design is in the results and ok (the estimator
  needs the design's row structure);
* otherwise S1 by SALib's RBD-FAST estimator on the rows that are there (it needs no
  particular design; Latin hypercube samples suit it), ST not estimated;
* a tornado swing: the mean output over the scenarios in the key's lowest fifth and in its
  highest fifth (by design coordinate), minus the overall mean; signed, in the output's
  unit, for every sampling (a grid's lowest and highest levels).  It is a mean over the
  ends: with fewer than :data:`MIN_END_SCENARIOS` solved scenarios at an end (a sweep of a
  few scenarios, ``--limit 2``) or with the same scenarios at a key's ends as at another's,
  it would be one scenario's output, the same for every key, and is not given (the note
  says why).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

#: Fraction of the scenarios at each end of a key's range for the tornado swing.
TORNADO_FRACTION = 0.2
#: Fewest solved scenarios at each end of a key's range for its tornado swing: from a single
#: scenario at each end (2 to 9 solved scenarios) every key's swing is that scenario's output
#: minus the mean, the same for all keys (2 scenarios: +-half their difference for each).
MIN_END_SCENARIOS = 2
#: Fewest solved scenarios for RBD-FAST indices (fewer: the tornado swing only).
RBD_MIN_ROWS = 60
#: Percentiles reported for each output.
PERCENTILES = (10, 50, 90)
#: Labels and units of the analysed output columns.
LABELS = {
    "feed_rate_tph": ("throughput", "t/h"),
    "specific_energy_kwh_t": ("specific energy", "kWh/t"),
    "power_kw": ("net power", "kW"),
    "p80_blend_mm": ("product P80 (blend)", "mm"),
    "filling": ("filling", "-"),
    "circulating_load": ("circulating load", "-"),
    "circuit_power_kw": ("circuit net power (every mill)", "kW"),
    "circuit_specific_energy_kwh_t": ("circuit specific energy (per t of fresh feed)",
                                      "kWh/t"),
}


@dataclass
class Sensitivity:
    """Sensitivity of one output to one varied key (module docstring)."""

    name: str
    s1: float
    s1_conf: float
    st: float
    swing_low: float
    swing_high: float
    #: why the swing is not given (nan), "" when it is
    swing_note: str = ""


def headline_outputs(job_kind: str, cols=()) -> list[str]:
    """The output columns a sweep's summary and plots show, most telling first; with the
    result columns ``cols`` of a circuit with several mills, the circuit's energy and power
    in place of the first mill's."""
    if job_kind == "optimise":
        return ["feed_rate_tph", "p80_blend_mm"]
    if "circuit_power_kw" in cols:
        return ["circuit_specific_energy_kwh_t", "p80_blend_mm", "circuit_power_kw"]
    return ["specific_energy_kwh_t", "p80_blend_mm", "power_kw"]


def mill_power_columns(cols) -> list[str]:
    """Each mill's power column of a circuit's results (``power_<mill>_kw``)."""
    return [c for c in cols if c.startswith("power_") and c.endswith("_kw")
            and c != "power_kw"]


def label(column: str) -> tuple[str, str]:
    """(label, unit) of an output column, a mill's power column included."""
    if column in LABELS:
        return LABELS[column]
    if column in mill_power_columns([column]):
        return f"net power of mill {column[len('power_'):-len('_kw')]}", "kW"
    raise KeyError(column)


def columns(table) -> dict:
    """A pyarrow Table as {column: numpy array} (strings as object arrays)."""
    out = {}
    for name in table.column_names:
        values = table.column(name).to_pylist()
        try:
            out[name] = np.array([np.nan if v is None else v for v in values], dtype=float)
        except (TypeError, ValueError):
            out[name] = np.array(values, dtype=object)
    return out


def status_counts(cols: dict) -> dict:
    statuses, counts = np.unique(cols["status"].astype(str), return_counts=True)
    return {str(s): int(c) for s, c in zip(statuses, counts)}


def percentiles(values: np.ndarray) -> dict:
    v = values[np.isfinite(values)]
    if v.size == 0:
        return {p: float("nan") for p in PERCENTILES}
    return {p: float(np.percentile(v, p)) for p in PERCENTILES}


def sensitivities(cols: dict, spec, unit: np.ndarray, output: str) -> tuple[list, str]:
    """(one :class:`Sensitivity` per varied key, the method's name) for ``output``;
    ``unit``: the design coordinates of the whole sample (rows by scenario id)."""
    ids = cols["scenario"].astype(int)
    y = cols[output]
    ok = (cols["status"].astype(str) == "ok") & np.isfinite(y)
    x = unit[ids[ok]]
    yo = y[ok]
    s1 = conf = st = np.full(len(spec.varied), np.nan)
    method = ("no index: a grid" if spec.sampling == "grid" else
              f"no index: fewer than {RBD_MIN_ROWS} solved scenarios")
    if yo.size >= 4 and np.ptp(yo) > 0:
        complete = ok.sum() == spec.scenarios and len(ids) == spec.scenarios
        if spec.sampling == "sobol" and complete:
            s1, conf, st = _sobol(spec, y[np.argsort(ids)])
            method = "Sobol indices (SALib, Saltelli)"
        elif spec.sampling != "grid" and yo.size >= RBD_MIN_ROWS:
            s1, conf = _rbd_fast(spec, x, yo)
            method = "first-order indices (SALib RBD-FAST)"
    names = [v.name for v in spec.varied]
    swings = _swings(x, yo, names)
    out = [Sensitivity(v.name, float(s1[j]), float(conf[j]), float(st[j]), *swings[j])
           for j, v in enumerate(spec.varied)]
    return out, method


def _swings(x: np.ndarray, y: np.ndarray, names: list[str]) -> list[tuple]:
    """(low, high, note) of each key's tornado swing (:func:`_swing`); a key whose ends hold
    the same scenarios as another key's (either way round) gets nan and a note: the swing
    cannot tell the two apart."""
    ends = [_ends(x[:, j]) for j in range(x.shape[1])] if y.size >= 2 else [None] * len(names)
    out = []
    for j, name in enumerate(names):
        low, high, note = _swing(x[:, j], y)
        if not note and ends[j] is not None:
            same = [names[k] for k in range(len(names)) if k != j and ends[k] is not None
                    and {ends[k][0], ends[k][1]} == {ends[j][0], ends[j][1]}]
            if same:
                low = high = float("nan")
                note = (f"not separable: the same scenarios at its ends as "
                        f"{', '.join(same)}")
        out.append((low, high, note))
    return out


def _ends(xj: np.ndarray) -> tuple[frozenset, frozenset]:
    """The rows in the key's lowest and highest fifth (by design coordinate)."""
    lo, hi = np.quantile(xj, [TORNADO_FRACTION, 1.0 - TORNADO_FRACTION])
    return frozenset(np.flatnonzero(xj <= lo)), frozenset(np.flatnonzero(xj >= hi))


def _sobol(spec, y):
    from SALib.analyze import sobol

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        si = sobol.analyze(spec.salib_problem(), y, calc_second_order=False,
                           seed=spec.seed, print_to_console=False)
    return np.asarray(si["S1"]), np.asarray(si["S1_conf"]), np.asarray(si["ST"])


def _rbd_fast(spec, x, y):
    from SALib.analyze import rbd_fast

    # harmonics: SALib's 10, fewer for small samples (its bias correction needs N >> 2 M)
    harmonics = int(min(10, max(2, y.size // 20)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        si = rbd_fast.analyze(spec.salib_problem(), x, y, M=harmonics, seed=spec.seed,
                              print_to_console=False)
    return np.asarray(si["S1"]), np.asarray(si["S1_conf"])


def _swing(xj: np.ndarray, y: np.ndarray) -> tuple[float, float, str]:
    """Mean of y at the key's low and high ends, minus the overall mean, and "" - or nan,
    nan and why not (fewer than 2 solved scenarios, no spread of the key, fewer than
    :data:`MIN_END_SCENARIOS` scenarios at an end)."""
    nan = float("nan")
    if y.size < 2:
        return nan, nan, f"not defined ({y.size} solved scenario(s))"
    lo, hi = np.quantile(xj, [TORNADO_FRACTION, 1.0 - TORNADO_FRACTION])
    mean = float(np.mean(y))
    low, high = y[xj <= lo], y[xj >= hi]
    if low.size == 0 or high.size == 0 or lo == hi:
        return nan, nan, "not defined (the key has no spread among the solved scenarios)"
    fewest = min(low.size, high.size)
    if fewest < MIN_END_SCENARIOS:
        need = int(np.ceil(MIN_END_SCENARIOS / TORNADO_FRACTION))
        return nan, nan, (f"not separable from the other keys' ({fewest} solved scenario "
                          f"at an end of its range, {y.size} in all; >= {MIN_END_SCENARIOS} "
                          f"needed: about {need} scenarios)")
    return float(np.mean(low)) - mean, float(np.mean(high)) - mean, ""


def summary_lines(cols: dict, spec, unit: np.ndarray) -> list[str]:
    """What ``gtmms sweep`` prints at the end (every number of docs/sweeps.md)."""
    n = len(cols["scenario"])
    counts = status_counts(cols)
    lines = [f"  {n} scenarios in the results: "
             + ", ".join(f"{s} {c}" for s, c in sorted(counts.items(), key=lambda t: -t[1]))]
    ok = cols["status"].astype(str) == "ok"
    heads = headline_outputs(spec.job["kind"], cols)
    mills = mill_power_columns(cols) if spec.job["kind"] != "optimise" else []
    for out in heads + mills:
        name, unit_name = label(out)
        q = percentiles(cols[out][ok])
        lines.append(f"  {name} [{unit_name}]: " + ", ".join(
            f"P{p} {v:.4g}" for p, v in q.items()))
    for out in heads[:2]:
        sens, method = sensitivities(cols, spec, unit, out)
        name, unit_name = label(out)
        lines.append(f"  sensitivity of {name} ({method}; swing {unit_name}, low / high "
                     f"fifth of each key):")
        for s in sorted(sens, key=lambda s: -_magnitude(s)):
            idx = "" if np.isnan(s.s1) else f"S1 {s.s1:6.3f}" + \
                ("" if np.isnan(s.st) else f", ST {s.st:6.3f}") + "; "
            lines.append(f"    {s.name:<40s} {idx}{_swing_words(s)}")
    return lines


def _swing_words(s: "Sensitivity") -> str:
    """The tornado swing as printed; where it is not given (:func:`_swing`) says why
    instead of printing nan."""
    if np.isnan(s.swing_low) or np.isnan(s.swing_high):
        return f"swing {s.swing_note or 'not defined'}"
    return f"swing {s.swing_low:+.4g} / {s.swing_high:+.4g}"


def _magnitude(s: Sensitivity) -> float:
    if np.isfinite(s.s1):
        return s.s1
    swing = np.nanmax(np.abs([s.swing_low, s.swing_high])) if np.isfinite(
        [s.swing_low, s.swing_high]).any() else 0.0
    return float(swing) * 1e-9   # ranked after indexed keys when indices exist
