"""``gtmms replay CONFIG DATA --tags TAGS.toml``: the soft sensor over recorded data (item 6).

DATA: a plant historian's export, CSV or Parquet, with a time column (``time``, ``t_h``,
``timestamp`` or the first column: hours as numbers, or ISO 8601 date-times) and one column
per tag (the tag's ``column``, default its node id; the measured tags and the set-points in
force).  The rows are put on the scenario's sample grid from the first time on: each grid
time takes, per tag, the last row at or before it - "at" within :data:`GRID_TOLERANCE` of the
sample time, so that times rounded in the export (hours to 6 decimals: 0.166667 h is 600.0012
s) still fall on their grid time - no older than ``max_age_s`` (older: stale, not used); the
rows no grid time takes (several between two grid times) are counted and said; empty cells and non-numbers are missing, NaN is NaN - the online screen
(:class:`online.controller.Screen`) decides, so gaps, irregular sampling and bad values are
handled as online.  The estimator and the MPC (advisory: nothing is applied) run per grid
sample; the rows (the historian's columns) go to ``--out`` (.csv or .parquet), the trends to
``--plot``.
"""

from __future__ import annotations

import bisect
import csv
import math
from datetime import datetime
from pathlib import Path

from gtmms_casadi.errors import InputError

from .controller import OnlineController, Reading, Sample

TIME_COLUMNS = ("time", "t_h", "timestamp")
#: a row up to this fraction of the sample time after a grid time is taken as at it (2 %: 6 s
#: at 5 min, far above the rounding of an export - 1.8 ms for hours to 6 decimals, 0.5 s for
#: times to the second - and far below a sample)
GRID_TOLERANCE = 0.02


def _read_table(path) -> dict:
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{path}: no such data file")
    if p.suffix == ".parquet":
        import pyarrow.parquet as pq

        try:
            return pq.read_table(p).to_pydict()
        except Exception as exc:            # pyarrow's errors are of several kinds
            raise InputError(f"{path}: not a readable Parquet file ({exc})") from None
    if p.suffix != ".csv":
        raise InputError(f"{path}: DATA must be .csv or .parquet")
    with open(p, newline="") as fh:
        rows = list(csv.reader(fh))
    if len(rows) < 2:
        raise InputError(f"{path}: no data rows")
    head = rows[0]
    return {h: [r[i] if i < len(r) else "" for r in rows[1:]] for i, h in enumerate(head)}


def _hours(values, path, col) -> list[float]:
    """The time column in hours from its first value."""
    out = []
    t0 = None
    for i, v in enumerate(values):
        if isinstance(v, datetime):
            ts = v.timestamp() / 3600.0
        else:
            try:
                ts = float(v)
            except (TypeError, ValueError):
                try:
                    ts = datetime.fromisoformat(str(v)).timestamp() / 3600.0
                except ValueError:
                    raise InputError(f"{path}: column {col!r} row {i + 2}: {v!r} is neither "
                                     "hours nor an ISO 8601 time") from None
        out.append(ts)
        t0 = ts if t0 is None else t0
    if any(b < a for a, b in zip(out, out[1:])):
        raise InputError(f"{path}: column {col!r} is not in time order")
    return [t - out[0] for t in out]


def _number(v):
    if v is None or v == "":
        return None
    try:
        return float(v)
    except (TypeError, ValueError):
        return None


def load_records(path, tags) -> tuple[list, dict]:
    """(times h, {column: values}) of the tags' columns (InputError naming a missing one)."""
    table = _read_table(path)
    tcol = next((c for c in TIME_COLUMNS if c in table), next(iter(table)))
    cols = {}
    for sec in ("measured", "setpoints"):
        for tag in getattr(tags, sec).values():
            c = tag.export_column
            if c not in table:
                if sec == "measured":
                    raise InputError(f"{path}: no column {c!r} for {tag.key} (its column or "
                                     f"node id); columns: {sorted(table)}")
                continue
            cols[tag.key] = [_number(v) for v in table[c]]
    return _hours(table[tcol], path, tcol), cols


def grid_samples(times, cols, tags, sample_h: float, max_age_s: float, defaults: dict):
    """(the Samples on the grid, the number of rows no grid time takes) (module docstring);
    wall_ts is the grid time in s so that the screen's age test reads the data's own time."""
    tol_h = GRID_TOLERANCE * sample_h
    n = int(math.floor(times[-1] / sample_h + GRID_TOLERANCE)) + 1
    out = []
    taken = set()
    last_inputs = dict(defaults)
    for k in range(n):
        t = k * sample_h
        i = bisect.bisect_right(times, t + tol_h) - 1
        taken.add(i)
        measured = {}
        for name, tag in tags.measured.items():
            v = cols[tag.key][i] if i >= 0 else None
            age_ts = times[i] * 3600.0 if i >= 0 else None
            value = tag.to_model(v) if v is not None else None
            measured[name] = Reading(value, True, "Good", age_ts)
        for name, tag in tags.setpoints.items():
            vals = cols.get(tag.key)
            if vals is not None and i >= 0 and vals[i] is not None and math.isfinite(vals[i]):
                last_inputs[name] = tag.to_model(vals[i])
        out.append(Sample(k=k, t_h=t, measured=measured, inputs=dict(last_inputs),
                          enabled=False, wall_ts=t * 3600.0))
    return out, len(times) - len(taken - {-1})


def replay(loop, tags, data, *, out, plot=None, estimator="ekf") -> dict:
    """Run the soft sensor (and the advisory MPC) over ``data``; write ``out`` (and
    ``plot``); {"samples", "gaps", "flagged", "why" (flag kind -> count), "rows",
    "unused_rows" (rows no grid time takes)}."""
    from .client import history_row
    from .historian import COLUMN_NAMES, export, plot_history

    if Path(out).suffix not in (".csv", ".parquet"):
        raise InputError(f"--out {out}: .csv or .parquet")
    times, cols = load_records(data, tags)
    tol = {n: t.frozen_tolerance for n, t in tags.measured.items()}
    ctrl = OnlineController(loop, mode="advisory", quality=tags.quality, estimator=estimator,
                            tolerances=tol, tags=tags)
    defaults = {"feed_rate": loop.feed0, "share": loop.sc.share_start, "speed": loop.speed,
                "water": loop.water_ratio}
    samples, unused = grid_samples(times, cols, tags, loop.dt_h, tags.quality["max_age_s"],
                                   defaults)
    rows = {c: [] for c in COLUMN_NAMES}
    gaps = flagged = 0
    why = {}
    for s in samples:
        d = ctrl.step(s)
        gaps += not any(d.used)
        flagged += sum(1 for u in d.used if not u)
        for f in d.flags.values():
            if f:
                kind = f.split(" (")[0].split(":")[0]
                why[kind] = why.get(kind, 0) + 1
        row = history_row(d, s, "replay", False)
        for c in COLUMN_NAMES:
            rows[c].append(row.get(c))
    export(rows, out)
    if plot:
        sc = loop.sc
        meta = {"limits": {"feed_min_tph": sc.feed_min_tph, "feed_max_tph": sc.feed_max_tph,
                           "max_filling": sc.max_filling, "max_power_kw": loop.max_power,
                           "p80_max_mm": sc.p80_max_mm}}
        plot_history(rows, meta, plot, title=f"replay of {Path(data).name}")
    return {"samples": len(samples), "gaps": gaps, "flagged": flagged, "why": why,
            "rows": len(times), "unused_rows": unused}
