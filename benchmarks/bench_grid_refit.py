"""Grid convergence of the calibrated model: refit on each grid, compare the predictions.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_grid_refit.py [CONFIG SURVEY]
        [--classes 24,48] [--params NAME,...] [--start NAME=VALUE,...]
        [--grid-config N=FILE,...] [--write-config N=FILE] [--reference N]

``bench_grid.py`` holds the parameters and refines the grid; on the fitted LKAB case the
product's fines then move by up to 1.7 points between 48 and 96 classes (docs/model.md, "The
size grid and the breakage matrix").  A model is used calibrated, though: its breakage
normalisers are fitted on the grid it runs on.  This benchmark fits the same parameters to
the same survey on each grid (the survey's sigmas, ``--absolute-sigma``, 3 points of %
passing, as ``examples/lkab_ka2_fitted.toml`` was fitted), then solves each fitted model at
operating points away from the survey (feed rate, blend, speed) and prints how far the
predictions of consecutive grids differ, and how far each grid's differ from the reference
grid's (``--reference``, default the finest): power, hold-up, the P80 of every component and
the blend, and the largest change of product % passing at 0.1, 0.3, 1 and 3 mm over every
component and the blend, against the bar of issue 24 item 4: 0.5 points of % passing, and
0.5 % relative for P80, power and hold-up (``--bar-points``, ``--bar-relative``).  Two more
columns, not part of the bar, tell the product's change from the read-out's: the finer grid's
product read on the coarser grid's sieves, its largest change of % passing over all those
sieves and the change of its P80 read there (every % passing and P80 is read linearly in log
size between sieves, which on a coarser grid alone moves a P80).

A grid of ``N`` classes is the config's sieve series refined to ``N`` classes between its top
and bottom sizes (``bench_grid.with_grid``), or, with ``--grid-config N=FILE``, the grid of
that config file (it must have ``N`` classes; the shipped 24-class ``examples/lkab_ka2.toml``
has the ratio sqrt(2) and ends at 0.045 mm, not on the 38 um sieve that ``with_grid`` puts
the series on, so ``--grid-config 24=examples/lkab_ka2.toml`` is the shipped grid itself).
``--write-config N=FILE`` writes grid ``N``'s fitted config (the values and their provenance
written into that grid's config text, comments kept: ``FitResult.write_config``); it needs
``--grid-config`` for ``N`` (or the config's own grid to have ``N`` classes) and never
overwrites a file.

Defaults: the unfitted ``examples/lkab_ka2.toml`` and ``examples/surveys/lkab_ka2_paper.csv``,
the three parameters of the shipped fit, started from its values.  Nothing is written
without ``--write-config``.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_grid_refit.py --classes 24,48,96 \\
        --grid-config 24=examples/lkab_ka2.toml,48=examples/lkab_ka2_48.toml \\
        --write-config 48=examples/lkab_ka2_fitted_48.new.toml

is how ``examples/lkab_ka2_fitted_48.toml`` was made (docs/grid.md).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import itertools  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import tomllib  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_grid import with_grid  # noqa: E402

from estimation.calibration import Calibration  # noqa: E402
from estimation.survey import read_survey  # noqa: E402
from gtmms_casadi.config import parse_config  # noqa: E402
from gtmms_casadi.mill import MillModel  # noqa: E402
from gtmms_casadi.sizes import passing_at, size_at_passing  # noqa: E402
from gtmms_casadi.steady_state import SteadyStateSolver  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_CONFIG = ROOT / "examples" / "lkab_ka2.toml"
DEFAULT_SURVEY = ROOT / "examples" / "surveys" / "lkab_ka2_paper.csv"
DEFAULT_PARAMS = ("appearance.magnetite.e_top_kwh_t", "appearance.silicate.e_top_kwh_t",
                  "breakage.efficiency")
#: The shipped fit (examples/lkab_ka2_fitted.toml), the start of every refit.
DEFAULT_START = {"appearance.magnetite.e_top_kwh_t": 30.0731,
                 "appearance.silicate.e_top_kwh_t": 19.8281,
                 "breakage.efficiency": 0.868115}
SIZES_MM = (0.1, 0.3, 1.0, 3.0)
#: Operating points away from the survey: (label, overrides of MillModel.inputs).
POINTS = (("survey point", {}), ("feed 400 t/h", {"feed_rate": 400.0}),
          ("feed 500 t/h", {"feed_rate": 500.0}),
          ("silicate 10 %", {"blend": {"silicate": 0.10}}),
          ("silicate 18 %", {"blend": {"silicate": 0.18}}),
          ("speed 70 %", {"speed": 0.70}), ("speed 80 %", {"speed": 0.80}))


def grid_data(data: dict, source: str, classes: int, grid_configs: dict) -> tuple[dict, str]:
    """The config (parsed TOML) and its source path for a grid of ``classes`` classes: the
    file ``grid_configs[classes]`` if given, else ``data`` refined by ``with_grid``."""
    if classes in grid_configs:
        path = grid_configs[classes]
        return tomllib.loads(Path(path).read_text()), str(path)
    return with_grid(data, classes=classes), source


def refit(data: dict, source: str, survey, params, start, write: str | None = None) -> dict:
    """Fit ``params`` on the grid of ``data``; the fitted model and its estimate.  With
    ``write``, the fitted config is written there (``source``'s text, values rewritten)."""
    t0 = time.perf_counter()
    model = MillModel(parse_config(data, source))
    cal = Calibration(model, list(params))
    result = cal.fit(survey, weights={"passing_percent": 3.0}, start=start,
                     absolute_sigma=True)
    if write:
        result.write_config(write)
    fitted = MillModel(result.to_config())
    return {"n": model.sizes.n, "model": fitted, "estimate": result.values(),
            "standard_error": dict(zip(result.names, result.standard_error)),
            "chi_square": float(result.chi_square), "fit_s": time.perf_counter() - t0,
            "iterations": result.iterations, "status": result.status}


def predictions(model: MillModel, points=POINTS) -> list[dict]:
    """Steady state of ``model`` at each operating point (warm-started along the list):
    power (kW), hold-up (t), P80 (mm) of each component and the blend, and product % passing
    at ``SIZES_MM`` and at every sieve (rows: components, then the blend)."""
    solver = SteadyStateSolver(model)
    names = [*model.components, None]
    rows = []
    for label, overrides in points:
        ss = solver.solve(u=model.inputs(**overrides))
        passing = np.array([[float(model.passing_at(ss.passing_percent(c), x))
                             for x in SIZES_MM] for c in names])
        rows.append({"point": label, "power_kw": ss.power_kw, "holdup_t": ss.holdup_t(),
                     "p80_mm": np.array([ss.p80_mm(c) for c in names]), "passing": passing,
                     "curves": np.array([ss.passing_percent(c) for c in names]),
                     "sizes": model.sizes, "labels": [*model.components, "blend"]})
    return rows


def on_coarser_sieves(ra: dict, rb: dict) -> dict:
    """The finer grid's product read on the coarser grid's sieves (linear in log size, as
    every % passing and P80 is read): the largest |change of % passing| over those sieves,
    each component and the blend (where), and the relative change of each P80 read there
    against the coarser grid's own, the largest.  What remains of the P80 change when both
    are read on the same sieves is the product's, not the read-out's."""
    coarse, fine = (ra, rb) if ra["sizes"].n <= rb["sizes"].n else (rb, ra)
    sieves = coarse["sizes"].sieves
    inside = (sieves >= fine["sizes"].sieves[-1]) & (sieves <= fine["sizes"].sieves[0])
    d_max, where, p80 = -1.0, (0, 0.0), []
    for j, curve in enumerate(fine["curves"]):
        read = np.array([float(passing_at(fine["sizes"], curve, x)) for x in sieves[inside]])
        d = np.abs(read - coarse["curves"][j][inside])
        if d.max() > d_max:
            d_max, where = float(d.max()), (j, float(sieves[inside][int(np.argmax(d))]))
        full = coarse["curves"][j].copy()
        full[inside] = read
        p80.append(float(size_at_passing(coarse["sizes"], full / 100.0, 0.8)))
    d_p80 = np.array(p80) / coarse["p80_mm"] - 1.0
    pi = int(np.argmax(np.abs(d_p80)))
    return {"points": d_max, "where": where, "p80": float(d_p80[pi]), "p80_at": pi}


def changes(ra: dict, rb: dict) -> dict:
    """The changes of one operating point's predictions from ``ra`` to ``rb``: % passing
    (points, absolute), P80 of each component and the blend, power and hold-up (relative)."""
    d = np.abs(rb["passing"] - ra["passing"])
    ci, si = np.unravel_index(int(np.argmax(d)), d.shape)
    d_p80 = rb["p80_mm"] / ra["p80_mm"] - 1.0
    pi = int(np.argmax(np.abs(d_p80)))
    return {"points": float(d[ci, si]), "where": (ci, si), "p80": float(d_p80[pi]), "p80_at": pi,
            "power": rb["power_kw"] / ra["power_kw"] - 1.0,
            "holdup": rb["holdup_t"] / ra["holdup_t"] - 1.0}


def compare(a: dict, b: dict, bar_points: float = 0.5, bar_relative: float = 0.005) -> bool:
    """Print the change of every prediction from grid ``a`` to grid ``b``; True if within
    the bar at every operating point: |change of % passing| <= ``bar_points`` points at every
    size, component and the blend, and |relative change| <= ``bar_relative`` of the P80 of
    each component and the blend, of power and of hold-up."""
    print(f"\n{a['n']} -> {b['n']} classes (each refitted)")
    print("| operating point | power (kW) | hold-up (t) | blend P80 (mm) | largest P80 change "
          "| largest abs. change of % passing (where) | the same over all the coarser grid's "
          "sieves | largest P80 change, both read on the coarser sieves |")
    print("|---|---|---|---|---|---|---|---|")
    ok, worst = True, {"points": 0.0, "relative": 0.0}
    for ra, rb in zip(a["rows"], b["rows"]):
        c = changes(ra, rb)
        ci, si = c["where"]
        rel = max(abs(c["p80"]), abs(c["power"]), abs(c["holdup"]))
        worst = {"points": max(worst["points"], c["points"]),
                 "relative": max(worst["relative"], rel)}
        ok = ok and c["points"] <= bar_points and rel <= bar_relative
        print(f"| {ra['point']} | {ra['power_kw']:.0f} -> {rb['power_kw']:.0f} "
              f"({100 * c['power']:+.2f} %) | {ra['holdup_t']:.1f} -> {rb['holdup_t']:.1f} "
              f"({100 * c['holdup']:+.2f} %) | {ra['p80_mm'][-1]:.3f} -> "
              f"{rb['p80_mm'][-1]:.3f} | {100 * c['p80']:+.2f} % ({ra['labels'][c['p80_at']]}) | "
              f"{c['points']:.2f} points ({ra['labels'][ci]} at {SIZES_MM[si]:g} mm: "
              f"{ra['passing'][ci, si]:.2f} -> {rb['passing'][ci, si]:.2f}) | "
              + _read_out_cells(ra, rb))
    print(f"  largest: {worst['points']:.2f} points of % passing, "
          f"{100 * worst['relative']:.2f} % relative (P80, power, hold-up)")
    print(f"  {'within' if ok else 'NOT within'} the bar: {bar_points:g} points of % passing "
          f"and {100 * bar_relative:g} % relative")
    return ok


def _read_out_cells(ra: dict, rb: dict) -> str:
    """The two read-out columns of :func:`compare` (not part of the bar)."""
    r = on_coarser_sieves(ra, rb)
    j, x = r["where"]
    return (f"{r['points']:.2f} points ({ra['labels'][j]} at {x:.3g} mm) | "
            f"{100 * r['p80']:+.2f} % ({ra['labels'][r['p80_at']]}) |")


def _pairs(text: str, what: str) -> dict[int, str]:
    """``N=FILE,...`` as {N: FILE}; an entry not of that form is an error naming ``what``."""
    out = {}
    for item in (i for i in text.split(",") if i):
        n, sep, path = item.partition("=")
        if not sep or not n.strip().isdigit() or not path:
            raise SystemExit(f"bench_grid_refit: {what}: expected N=FILE, got {item!r}")
        out[int(n)] = path
    return out


def _check_outputs(args, grids: list[int], grid_configs: dict, write: dict) -> None:
    """--grid-config names grids of --classes with that many classes; --write-config names
    a grid whose config text has that grid, and a new file (never an input)."""
    inputs = {Path(p).resolve() for p in [args.config, args.survey, *grid_configs.values()]}
    for n, path in grid_configs.items():
        if n not in grids:
            raise SystemExit(f"bench_grid_refit: --grid-config {n}={path}: {n} is not in "
                             f"--classes {args.classes}")
        got = parse_config(tomllib.loads(Path(path).read_text()), path).size_classes.n
        if got != n:
            raise SystemExit(f"bench_grid_refit: --grid-config {n}={path}: that config has "
                             f"{got} classes, not {n}")
    own = parse_config(tomllib.loads(Path(args.config).read_text()), args.config).size_classes.n
    for n, path in write.items():
        if n not in grids:
            raise SystemExit(f"bench_grid_refit: --write-config {n}={path}: {n} is not in "
                             f"--classes {args.classes}")
        if n not in grid_configs and n != own:
            raise SystemExit(f"bench_grid_refit: --write-config {n}={path}: give the "
                             f"{n}-class grid's config file by --grid-config {n}=FILE (the "
                             f"written config is that file's text with the fitted values)")
        if Path(path).exists() or Path(path).resolve() in inputs:
            raise SystemExit(f"bench_grid_refit: --write-config {n}={path}: the file exists "
                             f"(never overwritten; give a new path)")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config", nargs="?", default=str(DEFAULT_CONFIG))
    ap.add_argument("survey", nargs="?", default=str(DEFAULT_SURVEY))
    ap.add_argument("--classes", default="24,48")
    ap.add_argument("--params", default=",".join(DEFAULT_PARAMS))
    ap.add_argument("--start", default=",".join(f"{k}={v}" for k, v in DEFAULT_START.items()),
                    help="NAME=VALUE,... start values of the fit ('' for the config's)")
    ap.add_argument("--grid-config", default="", metavar="N=FILE,...",
                    help="on grid N use that config file's grid (it must have N classes)")
    ap.add_argument("--write-config", default="", metavar="N=FILE,...",
                    help="write grid N's fitted config to FILE (a new file)")
    ap.add_argument("--reference", type=int, default=None,
                    help="compare every grid with this one (default: the finest)")
    ap.add_argument("--bar-points", type=float, default=0.5)
    ap.add_argument("--bar-relative", type=float, default=0.005)
    args = ap.parse_args(argv)
    data = tomllib.loads(Path(args.config).read_text())
    survey = read_survey(args.survey)
    params = [p for p in args.params.split(",") if p]
    start = {k: float(v) for k, v in (item.split("=") for item in args.start.split(",") if item)}
    classes = [int(c) for c in args.classes.split(",")]
    grid_configs = _pairs(args.grid_config, "--grid-config")
    write = _pairs(args.write_config, "--write-config")
    _check_outputs(args, classes, grid_configs, write)
    reference = max(classes) if args.reference is None else args.reference
    if reference not in classes:
        raise SystemExit(f"bench_grid_refit: --reference {reference} is not in --classes "
                         f"{args.classes}")
    grids = []
    print(f"=== {args.config} fitted to {args.survey} on each grid ({', '.join(params)})")
    print("| classes | grid | fit (s) | iterations | chi-square | " + " | ".join(params) + " |")
    print("|---|---|---|---|---|" + "---|" * len(params))
    for n in classes:
        d, src = grid_data(data, args.config, n, grid_configs)
        g = refit(d, src, survey, params, start, write.get(n))
        g["rows"] = predictions(g["model"])
        grids.append(g)
        cells = " | ".join(f"{g['estimate'][p]:.6g} +- {g['standard_error'][p]:.2g}"
                           for p in params)
        where = grid_configs.get(n, "refined")
        print(f"| {g['n']} | {where} | {g['fit_s']:.0f} | {g['iterations']} | "
              f"{g['chi_square']:.4f} | {cells} |", flush=True)
    consecutive = list(itertools.pairwise(grids))
    for a, b in consecutive:
        compare(a, b, args.bar_points, args.bar_relative)
    ref = grids[classes.index(reference)]
    print(f"\n=== every other grid against the {reference}-class one")
    for g in grids:
        if g is not ref and not any(a is g and b is ref for a, b in consecutive):
            compare(g, ref, args.bar_points, args.bar_relative)
    for n, path in write.items():
        print(f"fitted {n}-class config written: {path}")


if __name__ == "__main__":
    main()
