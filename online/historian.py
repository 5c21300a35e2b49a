"""The historian: every online sample in an embedded SQLite database (issue 23 item 5).

WAL journal, ``synchronous = FULL``, one transaction committed per sample: a ``kill -9`` of
the client loses at most the sample in progress, and a reader (``gtmms history``) can read
while the client writes.  Tables:

``meta``     key, value (JSON): the config, scenario, tag file, mode, limits;
``samples``  one row per sample the client ran (:data:`COLUMNS`): the raw measurements
             (model units) with their OPC UA status, source timestamp and why one was not
             used; the set-points in force, the move and whether it was written; the
             estimates; the MPC step's status, iterations and solve time; the drift
             indicator; the timings of the cycle's parts (s): read, estimate, mpc, write,
             historian (the commit of the row before), predict (the EKF's prediction to this
             sample, done while waiting for it, off the cycle);
``events``   wall time, kind, message: connection lost and regained, hand-back, stop.

``gtmms history FILE --plot trends.png --csv FILE --parquet FILE`` (:func:`export`,
:func:`plot_history`).
"""

from __future__ import annotations

import json
import math
import sqlite3
import time
from pathlib import Path

from gtmms_casadi.errors import InputError

MEASURED = ("power_kw", "weight_t", "p80_mm")
MVS = ("feed_rate", "share", "speed", "water")
ESTIMATES = ("filling", "holdup_t", "share", "hardness", "p80_mm", "power_kw")

COLUMNS = (
    [("wall_time", "REAL"), ("sample", "INTEGER"), ("t_h", "REAL"), ("mode", "TEXT"),
     ("enabled", "INTEGER"), ("written", "INTEGER"), ("status", "TEXT"), ("reason", "TEXT"),
     ("handback", "INTEGER")]
    + [c for m in MEASURED for c in ((m, "REAL"), (f"{m}_status", "TEXT"),
                                     (f"{m}_source_ts", "REAL"), (f"{m}_flag", "TEXT"))]
    + [(f"in_{v}", "REAL") for v in MVS] + [(f"move_{v}", "REAL") for v in MVS]
    + [(f"est_{e}", "REAL") for e in ESTIMATES] + [("est_binding", "TEXT")]
    + [("step_status", "TEXT"), ("step_iterations", "INTEGER"), ("step_solve_s", "REAL"),
       ("step_applied", "INTEGER"), ("drift", "REAL"), ("drift_alarm", "INTEGER")]
    + [(f"time_{p}_s", "REAL") for p in ("read", "estimate", "mpc", "write", "historian",
                                         "predict")]
)
COLUMN_NAMES = tuple(c for c, _ in COLUMNS)


class Historian:
    """An open historian database (see the module docstring); ``append`` commits a sample."""

    def __init__(self, path, meta: dict | None = None):
        self.path = str(path)
        try:
            self.db = sqlite3.connect(self.path, isolation_level=None, timeout=30.0)
            self.db.execute("PRAGMA journal_mode=WAL")
            self.db.execute("PRAGMA synchronous=FULL")
            cols = ", ".join(f"{c} {t}" for c, t in COLUMNS)
            self.db.execute(f"CREATE TABLE IF NOT EXISTS samples (id INTEGER PRIMARY KEY, "
                            f"{cols})")
            self.db.execute("CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT)")
            self.db.execute("CREATE TABLE IF NOT EXISTS events (id INTEGER PRIMARY KEY, "
                            "wall_time REAL, kind TEXT, message TEXT)")
        except sqlite3.Error as exc:
            raise InputError(f"--historian {path}: cannot open as an SQLite database "
                             f"({exc})") from None
        self.last_commit_s = 0.0
        for k, v in (meta or {}).items():
            self.db.execute("INSERT OR REPLACE INTO meta VALUES (?, ?)", (k, json.dumps(v)))

    def append(self, row: dict) -> None:
        """One sample (keys of :data:`COLUMN_NAMES`; the others are refused), committed."""
        unknown = set(row) - set(COLUMN_NAMES)
        if unknown:
            raise KeyError(f"historian: unknown columns {sorted(unknown)}")
        t0 = time.perf_counter()
        row = {**row, "time_historian_s": self.last_commit_s}
        keys = list(row)
        vals = [_sql(row[k]) for k in keys]
        self.db.execute("BEGIN")
        self.db.execute(f"INSERT INTO samples ({', '.join(keys)}) VALUES "
                        f"({', '.join('?' * len(keys))})", vals)
        self.db.execute("COMMIT")
        self.last_commit_s = time.perf_counter() - t0

    def event(self, kind: str, message: str) -> None:
        self.db.execute("INSERT INTO events (wall_time, kind, message) VALUES (?, ?, ?)",
                        (time.time(), kind, message))

    def close(self) -> None:
        self.db.close()


def _sql(v):
    if isinstance(v, bool):
        return int(v)
    if isinstance(v, float) and not math.isfinite(v):
        return None if math.isnan(v) else v
    return v


def read_history(path) -> tuple[dict, dict, list]:
    """(columns as lists, meta, events) of a historian file (InputError if it is none)."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{path}: no such historian file")
    try:
        db = sqlite3.connect(f"file:{p}?mode=ro", uri=True)
        cur = db.execute("SELECT * FROM samples ORDER BY id")
        names = [d[0] for d in cur.description]
        rows = cur.fetchall()
        meta = {k: json.loads(v) for k, v in db.execute("SELECT key, value FROM meta")}
        events = db.execute("SELECT wall_time, kind, message FROM events ORDER BY id").fetchall()
        db.close()
    except sqlite3.Error as exc:
        raise InputError(f"{path}: not a gtmms historian ({exc})") from None
    cols = {n: [r[i] for r in rows] for i, n in enumerate(names)}
    return cols, meta, events


def export(cols: dict, path) -> None:
    """The samples to CSV or Parquet (by the suffix of ``path``), all-or-nothing
    (:func:`gtmms_casadi.outputs.atomic_path`: a failure leaves no half-written file)."""
    from gtmms_casadi.outputs import atomic_path

    p = Path(path)
    if p.suffix.lower() not in (".csv", ".parquet"):
        raise InputError(f"{path}: export to .csv or .parquet")
    with atomic_path(p) as tmp:
        if p.suffix.lower() == ".parquet":
            import pyarrow as pa
            import pyarrow.parquet as pq

            pq.write_table(pa.table({k: [_sql(v) for v in vals] for k, vals in cols.items()}),
                           tmp)
            return
        import csv

        names = list(cols)
        with open(tmp, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(names)
            for i in range(len(cols[names[0]]) if names else 0):
                w.writerow(["" if (v := _sql(cols[n][i])) is None else v for n in names])


def _nums(v):
    return [float("nan") if x is None else float(x) for x in v]


def plot_history(cols: dict, meta: dict, path, title: str = "") -> None:
    """The trends: feed (in force and advised) with its bounds, filling, power and P80
    (measured and estimated) with their limits, share and hardness estimates, drift; held
    samples marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lim = meta.get("limits", {})
    t = _nums(cols["t_h"])
    fig, ax = plt.subplots(3, 2, figsize=(11, 8), sharex=True)
    a = ax[0, 0]
    a.step(t, _nums(cols["in_feed_rate"]), where="post", label="in force")
    a.plot(t, _nums(cols["move_feed_rate"]), ".", ms=3, label="advised/written")
    held = [ti for ti, s in zip(t, cols["status"]) if s and "held" in s or s == "handed back"]
    if held:
        a.plot(held, [lim.get("feed_min_tph", 0)] * len(held), "rx", label="held")
    for k in ("feed_min_tph", "feed_max_tph"):
        if k in lim:
            a.axhline(lim[k], color="k", ls=":", lw=0.8)
    a.set_ylabel("feed (t/h)")
    a.legend(fontsize=7)
    panels = [(ax[0, 1], "est_filling", None, "max_filling", "filling (estimated)"),
              (ax[1, 0], "est_power_kw", "power_kw", "max_power_kw", "power (kW)"),
              (ax[1, 1], "est_p80_mm", "p80_mm", "p80_max_mm", "P80 (mm)"),
              (ax[2, 0], "est_share", None, None, "hard-ore share (estimated)")]
    for a, est, meas, limit, label in panels:
        if meas:     # the values the screen refused (flagged) are not drawn: a 1e12 kW spike
            flags = cols.get(f"{meas}_flag") or [""] * len(t)
            a.plot(t, [v if not f else float("nan") for v, f in zip(_nums(cols[meas]), flags)],
                   ".", ms=3, color="0.5", label="measured (used)")
        a.plot(t, _nums(cols[est]), label="estimated")
        if limit and lim.get(limit) is not None:
            a.axhline(lim[limit], color="r", ls="--", lw=0.8, label="limit")
        a.set_ylabel(label)
        a.legend(fontsize=7)
    a = ax[2, 1]
    a.plot(t, _nums(cols["drift"]), label="drift indicator")
    a.plot(t, _nums(cols["est_hardness"]), label="hardness (estimated)")
    a.axhline(1.0, color="r", ls="--", lw=0.8)
    a.set_ylabel("drift / hardness")
    a.legend(fontsize=7)
    for a in ax[-1]:
        a.set_xlabel("plant time (h)")
    fig.suptitle(title or "gtmms online: historian trends")
    fig.tight_layout()
    from gtmms_casadi.outputs import atomic_path

    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=110)
    finally:
        plt.close(fig)
