"""Grid convergence and segment count of the steady state (LKAB KA2 by default).

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_grid.py [CONFIG] [--classes 12,24,48,96]
        [--rules pivot,sieve] [--segments 3,6,8]
    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_grid.py [CONFIG] --scaling 24,48,96 [--reps 5]

For each breakage-matrix rule and each grid (the sieve ratio that gives the number of classes
between the config's top and bottom sizes) it builds the model and the solver, solves the
steady state cold from the built-in guess and prints build and solve times, IPOPT iterations,
the product % passing at 0.1, 0.3, 1, 3 and 10 mm of each component and the blend, net power
and hold-up; then the change between the two finest grids, against the issue's bar (1 %
relative, or 0.5 points of % passing).  Last, the steady state at several segment counts (the
mean residence time is set by the transport parameters, the count sets the axial mixing).

``--scaling 24,48,96`` instead times the cold solve (guess included) at each class count,
Newton (the default path) and IPOPT alone alternately, medians of wall and CPU time, and
prints the exponent e of the least-squares fit cost ~ n^e (issue 24, item 4).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import copy  # noqa: E402
import time  # noqa: E402
import tomllib  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from gtmms_casadi.config import parse_config  # noqa: E402
from gtmms_casadi.errors import SolverError  # noqa: E402
from gtmms_casadi.mill import MillModel  # noqa: E402
from gtmms_casadi.steady_state import SteadyStateSolver  # noqa: E402

SIZES_MM = (0.1, 0.3, 1.0, 3.0, 10.0)
DEFAULT_CONFIG = Path(__file__).resolve().parent.parent / "examples" / "lkab_ka2_fitted.toml"


def with_grid(data: dict, classes: int | None = None, rule: str | None = None,
              segments: int | None = None) -> dict:
    d = copy.deepcopy(data)
    if classes is not None:
        top, bottom = d["sizes"]["top_mm"], d["sizes"].get("bottom_mm", 0.038)
        # a hair below the exact ratio so that the series ends on the bottom sieve
        d["sizes"]["ratio"] = (top / bottom) ** (1.0 / (classes - 1) - 1e-9)
    if rule is not None:
        d["sizes"]["breakage_matrix"] = rule
    if segments is not None:
        d["model"]["segments"] = segments
    return d


def _cold_times(solver, reps: int) -> tuple[float, float]:
    """Median wall and CPU (process) time (s) of a cold solve, guess included."""
    wall, cpu = [], []
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.process_time()
        solver.solve()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return float(np.median(wall)), float(np.median(cpu))


def solve(data: dict, source: str, reps: int = 1, ipopt: bool = False) -> dict:
    """Build, solve cold; with ``reps`` > 1 the cold solve's median times (Newton, the
    default path; and IPOPT alone with ``ipopt``, the two alternating)."""
    t0 = time.perf_counter()
    model = MillModel(parse_config(data, source))
    t1 = time.perf_counter()
    solver = SteadyStateSolver(model)
    t2 = time.perf_counter()
    try:
        ss = solver.solve()
    except SolverError as exc:
        return {"n": model.sizes.n, "failed": f"{exc.status}: {exc.message}"}
    t3 = time.perf_counter()
    timing = {}
    if reps > 1:
        other = SteadyStateSolver(model, method="ipopt") if ipopt else None
        runs = {"newton": [], "ipopt": []}
        for _ in range(reps):
            runs["newton"].append(_cold_times(solver, 1))
            if other is not None:
                runs["ipopt"].append(_cold_times(other, 1))
        for name, rows in runs.items():
            if rows:
                timing[name] = (float(np.median([r[0] for r in rows])),
                                float(np.median([r[1] for r in rows])))
    names = [*model.components, None]
    passing = np.array([[float(model.passing_at(ss.passing_percent(c), x)) for x in SIZES_MM]
                        for c in names])
    return {"n": model.sizes.n, "model_s": t1 - t0, "solver_s": t2 - t1, "solve_s": t3 - t2,
            "iterations": ss.iterations, "passing": passing, "power_kw": ss.power_kw,
            "holdup_t": ss.holdup_t(), "components": [*model.components, "blend"],
            "p80": [ss.p80_mm(c) for c in names], "residual": ss.residual,
            "method": ss.method, "timing": timing,
            "jacobian": (solver.system.n, solver.system.nnz)}


def print_scaling(rows: list[dict]) -> None:
    """The cold solve's cost against the number of classes n: medians (wall and CPU) of
    Newton and IPOPT, and the exponent of a least-squares fit cost ~ n^e (log-log)."""
    ok = [r for r in rows if "failed" not in r and r.get("timing")]
    if len(ok) < 2:
        print("no scaling fit (fewer than two grids solved)")
        return
    print("\n| classes | Jacobian rows / non-zeros | Newton cold wall / CPU (s) | "
          "IPOPT cold wall / CPU (s) | path |")
    print("|---|---|---|---|---|")
    for r in ok:
        t = r["timing"]
        ip = " / ".join(f"{v:.3f}" for v in t["ipopt"]) if "ipopt" in t else "-"
        print(f"| {r['n']} | {r['jacobian'][0]} / {r['jacobian'][1]} | "
              f"{t['newton'][0]:.3f} / {t['newton'][1]:.3f} | {ip} | {r['method']} |")
    n = np.log([r["n"] for r in ok])
    for name in ("newton", "ipopt"):
        if not all(name in r["timing"] for r in ok):
            continue
        for k, what in ((0, "wall"), (1, "CPU")):
            e = np.polyfit(n, np.log([r["timing"][name][k] for r in ok]), 1)[0]
            print(f"EXPONENT {name} cold solve ~ n^{e:.2f} ({what} time, "
                  f"{', '.join(str(r['n']) for r in ok)} classes)")


def print_grid_table(rule: str, rows: list[dict]) -> None:
    comps = next((r["components"] for r in rows if "failed" not in r), [])
    head = " | ".join(f"{c} % passing {'/'.join(f'{x:g}' for x in SIZES_MM)} mm" for c in comps)
    print(f"\nrule {rule!r}")
    print(f"| classes | build model/solver (s) | cold solve (s) | iterations | {head} | "
          f"power (kW) | hold-up (t) |")
    print("|" + "---|" * (6 + len(comps)))
    for r in rows:
        if "failed" in r:
            print(f"| {r['n']} | no steady state: {r['failed']} |")
            continue
        cells = " | ".join(" / ".join(f"{v:.2f}" for v in r["passing"][j])
                           for j in range(len(comps)))
        print(f"| {r['n']} | {r['model_s']:.2f} / {r['solver_s']:.2f} | {r['solve_s']:.3f} | "
              f"{r['iterations']} | {cells} | {r['power_kw']:.1f} | {r['holdup_t']:.2f} |")
    a, b = rows[-2], rows[-1]
    if "failed" in a or "failed" in b:
        print("no comparison of the two finest grids (a solve failed)")
        return
    d_pass = np.abs(b["passing"] - a["passing"])
    rel_pass = d_pass / np.maximum(np.abs(a["passing"]), 1e-12)
    ok_pass = (d_pass <= 0.5) | (rel_pass <= 0.01)
    d_power = abs(b["power_kw"] / a["power_kw"] - 1.0)
    d_hold = abs(b["holdup_t"] / a["holdup_t"] - 1.0)
    print(f"change {a['n']} -> {b['n']} classes: largest |d % passing| "
          f"{d_pass.max():.2f} points, power {100 * d_power:.3f} %, hold-up "
          f"{100 * d_hold:.3f} %")
    worst = [(comps[j], SIZES_MM[i], a["passing"][j, i], b["passing"][j, i])
             for j in range(len(comps)) for i in range(len(SIZES_MM)) if not ok_pass[j, i]]
    verdict = "within" if not worst and d_power <= 0.01 and d_hold <= 0.01 else "NOT within"
    print(f"  {verdict} 1 % relative or 0.5 points of % passing")
    for c, x, va, vb in worst:
        print(f"  not within: {c} at {x:g} mm: {va:.2f} -> {vb:.2f} % passing")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config", nargs="?", default=str(DEFAULT_CONFIG))
    ap.add_argument("--classes", default="12,24,48,96")
    ap.add_argument("--rules", default="pivot,sieve")
    ap.add_argument("--segments", default="3,6,8")
    ap.add_argument("--scaling", default="",
                    help="only the cost of the cold solve at these class counts (e.g. "
                         "24,48,96): Newton and IPOPT alternately, and the fitted exponent")
    ap.add_argument("--reps", type=int, default=5, help="repetitions of each timed solve")
    ap.add_argument("--no-ipopt", action="store_true", help="time Newton only (--scaling)")
    args = ap.parse_args(argv)
    if args.scaling:
        data = tomllib.loads(Path(args.config).read_text())
        print(f"=== {args.config}: cold steady state (guess included) on refined grids, "
              f"{args.reps} repetitions, medians")
        print_scaling([solve(with_grid(data, int(n)), args.config, max(args.reps, 2),
                             not args.no_ipopt) for n in args.scaling.split(",")])
        return
    data = tomllib.loads(Path(args.config).read_text())
    classes = [int(v) for v in args.classes.split(",")]
    print(f"=== {args.config}: steady state on refined size grids (cold start each)")
    comps = None
    for rule in args.rules.split(","):
        rows = [solve(with_grid(data, n, rule), args.config) for n in classes]
        print_grid_table(rule, rows)
        comps = comps or next((r["components"] for r in rows if "failed" not in r), None)
    print("\n=== segment count (default grid): the mean residence time is the transport's, "
          "the count sets the axial mixing")
    print("| segments | hold-up (t) | power (kW) | P80 " + " / ".join(comps or [])
          + " (mm) |")
    print("|---|---|---|---|")
    for k in (int(v) for v in args.segments.split(",")):
        r = solve(with_grid(data, segments=k), args.config)
        if "failed" in r:
            print(f"| {k} | no steady state: {r['failed']} |")
            continue
        print(f"| {k} | {r['holdup_t']:.1f} | {r['power_kw']:.0f} | "
              + " / ".join(f"{v:.3f}" for v in r["p80"]) + " |")


if __name__ == "__main__":
    main()
