"""Equation-oriented circuit solve vs sequential modular (substitution, Wegstein), LKAB KA2.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_circuit.py [CONFIG] [--repeats N]
        [--d50c 2.0,0.5] [--wegstein element|stream] [--max-iter 300] [--quick]

What it measures.  A circuit config ([flowsheet]: AG mill + trommel, the trommel oversize
returned to the mill) is solved three ways, all from the built-in cold guess, with solvers
built once per case and reused (build times printed separately):

* direct: ``SteadyStateSolver(MillModel(config)).solve()``, the mill and the trommel as one
  equation-oriented system (IPOPT on the circuit's DAE residual);
* SM: the sequential-modular solve the anchors (JKSimMet, MODSIM) use.  The recycle stream
  ``oversize`` is torn (``MillModel(config, torn_streams=("oversize",))``), the torn value
  starts at 0 (no recycle), each iteration solves the mill steady state at the torn value
  (warm start from the previous mill solve) and sets torn = ``torn_computed`` (direct
  substitution);
* Wegstein: the same iteration accelerated as in Wegstein (1958), "Accelerating convergence
  of iterative processes", Communications of the ACM 1(6), 9-13: x+ = q x + (1 - q) g(x),
  q = s / (s - 1), s the secant slope (g(x_k) - g(x_k-1)) / (x_k - x_k-1), q bounded to
  [-5, 0] as process simulators do (per element, or ``--wegstein stream``: one s per torn
  stream, the projection of the secant onto the step); the first step is direct
  substitution.

The same convergence criterion for all three: the scaled residual of the full (untorn)
circuit, ``max|solver._residual_scaled(w, u, p)|`` of the circuit's solver at w = [x; z], z the
circuit model's aggregates at the state x (the torn model has the same states; torn streams
only add inputs).  SM and Wegstein iterate until it is <= max(direct's residual, 1e-8) (or
``--max-iter`` mill solves); the time includes that check (one residual evaluation per
iteration).  The runs alternate in one process (direct, SM, Wegstein, direct, ...) and the
medians are printed with the ratios (SM time / direct time), with the largest relative
difference between the methods' answers in product P80, net power and circulating load (each
evaluated by the circuit model's outputs at the method's state).

Cases: the config as given, then the same config with finer trommel cuts (``--d50c``: the
trommel's d50c in mm; a finer cut sends more to the oversize, a bigger circulating load).
How to read it: "mill solves" is the number of IPOPT mill solves of SM (each warm-started,
2-3 IPOPT iterations); substitution on a recycle converges linearly, the residual falling per
pass by about the circulating load (the "residual per iteration" line), so the count grows
with the load, while the direct solve's IPOPT iteration count does not depend on it.  With q
bounded to [-5, 0] Wegstein cannot damp (s < 0 gives q = 0, plain substitution) and only
extrapolates where the secant slope is in (0, 1).  OpenBLAS is pinned to one thread.  Timings
on shared machines are noisy: read the medians and the ratios, not single runs.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import copy  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import tomllib  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from gtmms_casadi.config import parse_config  # noqa: E402
from gtmms_casadi.errors import SolverError  # noqa: E402
from gtmms_casadi.mill import MillModel  # noqa: E402
from gtmms_casadi.steady_state import SteadyStateSolver  # noqa: E402

DEFAULT_CONFIG = Path(__file__).resolve().parent.parent / "examples" / "lkab_ka2_circuit.toml"
RESIDUAL_FLOOR = 1e-8
Q_MIN, Q_MAX = -5.0, 0.0
METHODS = ("direct", "direct IPOPT", "SM", "Wegstein")


class Case:
    """The circuit model and solver, and the torn model and solver, of one config."""

    def __init__(self, data: dict, source: str, label: str):
        self.label = label
        t0 = time.perf_counter()
        cfg = parse_config(data, source)
        self.model = MillModel(cfg)
        t1 = time.perf_counter()
        self.solver = SteadyStateSolver(self.model)
        t2 = time.perf_counter()
        # the tear the graph analysis chooses (the returning stream: oversize, underflow)
        self.torn = tuple(cfg.flowsheet.tear_streams)
        self.torn_model = MillModel(cfg, torn_streams=self.torn)
        t3 = time.perf_counter()
        self.torn_solver = SteadyStateSolver(self.torn_model)
        t4 = time.perf_counter()
        self.ipopt_solver = SteadyStateSolver(self.model, method="ipopt")
        t5 = time.perf_counter()
        self.build = {"circuit model": t1 - t0, "circuit solver (Newton)": t2 - t1,
                      "torn model": t3 - t2, "torn solver": t4 - t3,
                      "circuit solver (IPOPT)": t5 - t4}
        self.u = self.model.inputs()
        self.p = self.model.parameter_values()
        self.torn_slice = self.torn_model.layout.inputs.slice("torn")
        u_t = self.torn_model.inputs()
        rest = np.delete(u_t, np.arange(u_t.size)[self.torn_slice])
        if not np.array_equal(rest, self.u):
            raise RuntimeError("the torn model's inputs other than 'torn' differ from the "
                               "circuit model's")
        self.u_torn = u_t
        self.n_torn = self.torn_slice.stop - self.torn_slice.start
        self.d50c = data["flowsheet"]["units"].get("trommel", {}).get("d50c_mm", float("nan"))

    def circuit_residual(self, x) -> float:
        z = np.array(self.model.aggregates(x, self.u, self.p).full()).ravel()
        w = np.concatenate([x, z])
        return float(np.max(np.abs(self.solver._residual_scaled(w, self.u, self.p))))

    def answer(self, x) -> dict:
        out = self.model.evaluate_outputs(x, self.u, self.p)
        load = out["circulating_load"]
        return {"p80_mm": float(np.ravel(out["p80_mm"])[-1]),
                # every mill's power where the circuit has several
                "power_kw": float(np.sum(np.ravel(out.get("mill_power_kw", out["power_kw"])))),
                "circulating_load": float(np.ravel(load)[0])}

    # ------------------------------------------------------------- the methods
    def direct(self, target=None, ipopt: bool = False) -> dict:
        """One cold solve of the whole circuit: Newton (the default path) or IPOPT alone."""
        t0, c0 = time.perf_counter(), time.process_time()
        ss = (self.ipopt_solver if ipopt else self.solver).solve()
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        return {"x": ss.x, "wall": wall, "cpu": cpu, "solves": 1, "ipopt": ss.iterations,
                "residual": self.circuit_residual(ss.x), "converged": True,
                "method": ss.method}

    def sequential(self, target: float, max_iter: int, wegstein: str | None = None) -> dict:
        """Sequential substitution on the torn stream (Wegstein-accelerated if ``wegstein``
        is "element" or "stream"), until the circuit residual is <= target."""
        t0, c0 = time.perf_counter(), time.process_time()
        u = self.u_torn.copy()
        torn = np.zeros(self.n_torn)
        guess, ipopt = None, 0
        x_prev = g_prev = None
        history = []
        converged = False
        for k in range(1, max_iter + 1):
            u[self.torn_slice] = torn
            ss = self.torn_solver.solve(u, guess=guess)
            guess = ss
            ipopt += ss.iterations
            g = np.asarray(ss.outputs["torn_computed"], dtype=float).ravel()
            r = self.circuit_residual(ss.x)
            change = float(np.max(np.abs(g - torn)))
            history.append((r, change))
            if r <= target:
                converged = True
                break
            if wegstein and x_prev is not None:
                dx, dg = torn - x_prev, g - g_prev
                if wegstein == "element":
                    ok = np.abs(dx) > 1e-14 * np.maximum(np.abs(torn), 1.0)
                    s = np.where(ok, dg / np.where(ok, dx, 1.0), 0.0)
                else:
                    dd = float(dx @ dx)
                    s = np.full_like(torn, float(dx @ dg) / dd if dd > 0.0 else 0.0)
                with np.errstate(divide="ignore", invalid="ignore"):
                    q = np.where(np.abs(s - 1.0) > 1e-12, s / (s - 1.0), Q_MIN)
                q = np.clip(np.nan_to_num(q, nan=0.0), Q_MIN, Q_MAX)
                new = q * torn + (1.0 - q) * g
            else:
                new = g
            x_prev, g_prev = torn, g
            torn = np.maximum(new, 0.0)   # a stream's flows stay >= 0
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        return {"x": ss.x, "wall": wall, "cpu": cpu, "solves": k, "ipopt": ipopt,
                "residual": r,
                "converged": converged, "history": history, "torn_change": change}


def rel_diff(a: dict, b: dict) -> float:
    return max(abs(a[k] - b[k]) / max(abs(b[k]), 1e-12) for k in b)


def run_case(case: Case, repeats: int, max_iter: int, wegstein: str) -> dict:
    print(f"\n=== {case.label}: trommel d50c {case.d50c:g} mm")
    print("build: " + ", ".join(f"{k} {v:.2f} s" for k, v in case.build.items()))
    runs = {m: [] for m in METHODS}
    for _ in range(repeats):
        d = case.direct()
        runs["direct"].append(d)
        runs["direct IPOPT"].append(case.direct(ipopt=True))
        target = max(d["residual"], RESIDUAL_FLOOR)
        runs["SM"].append(case.sequential(target, max_iter))
        runs["Wegstein"].append(case.sequential(target, max_iter, wegstein=wegstein))
    last = {m: runs[m][-1] for m in METHODS}
    answers = {m: case.answer(last[m]["x"]) for m in METHODS}
    med = {m: statistics.median(r["wall"] for r in runs[m]) for m in METHODS}
    cpu = {m: statistics.median(r["cpu"] for r in runs[m]) for m in METHODS}
    cl = answers["direct"]["circulating_load"]
    print(f"target residual max(direct's, {RESIDUAL_FLOOR:g}) = {target:.1e}; circulating "
          f"load {100 * cl:.2f} % of the fresh feed; alternating x{repeats}")
    print(f"direct: {last['direct']['method']}")
    print("| method | median wall (s) | median CPU (s) | all runs, wall (s) | mill solves | "
          "iterations | circuit residual | converged | P80 (mm) | power (kW) | "
          "circulating load (%) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for m in METHODS:
        r, a = last[m], answers[m]
        walls = " ".join(f"{x['wall']:.3f}" for x in runs[m])
        print(f"| {m} | {med[m]:.3f} | {cpu[m]:.3f} | {walls} | "
              f"{r['solves']} | {r['ipopt']} | {r['residual']:.1e} | "
              f"{'yes' if r['converged'] else 'NO'} | {a['p80_mm']:.5f} | {a['power_kw']:.2f} | "
              f"{100 * a['circulating_load']:.4f} |")
    for m in ("SM", "Wegstein"):
        h = last[m]["history"]
        if len(h) > 1 and h[-2][0] > 0.0:
            rate = (h[-1][0] / h[0][0]) ** (1.0 / (len(h) - 1))
            print(f"  {m}: residual per iteration x{rate:.3f} on average "
                  f"({h[0][0]:.1e} -> {h[-1][0]:.1e}); last torn change "
                  f"{last[m]['torn_change']:.1e} t/h")
    others = ("direct IPOPT", "SM", "Wegstein")
    diffs = {m: rel_diff(answers[m], answers["direct"]) for m in others}
    same = all(v <= 1e-6 for v in diffs.values())
    print("same answer (P80, power, circulating load): largest relative difference to "
          "direct: " + ", ".join(f"{m} {diffs[m]:.1e}" for m in others)
          + f" -> {'same' if same else 'NOT the same'} (bar 1e-6)")
    for what, t in (("wall", med), ("CPU", cpu)):
        print(f"RATIO ({what}) SM / direct {t['SM'] / t['direct']:.1f}, Wegstein / direct "
              f"{t['Wegstein'] / t['direct']:.1f}, direct IPOPT / direct "
              f"{t['direct IPOPT'] / t['direct']:.1f}, SM / Wegstein "
              f"{t['SM'] / t['Wegstein']:.2f}")
    return {"d50c": case.d50c, "cl": cl, "med": med, "last": last, "diffs": diffs}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config", nargs="?", default=str(DEFAULT_CONFIG))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--d50c", default="2.0,0.5",
                    help="extra cases: trommel d50c (mm), comma-separated (bigger recycles)")
    ap.add_argument("--wegstein", choices=("element", "stream"), default="element")
    ap.add_argument("--max-iter", type=int, default=300)
    ap.add_argument("--quick", action="store_true", help="one repeat, the config's case only")
    args = ap.parse_args(argv)
    if args.quick:
        args.repeats, args.d50c = 1, ""
    if "trommel" not in tomllib.loads(Path(args.config).read_text()).get("flowsheet", {}).get(
            "units", {}):
        args.d50c = ""          # the extra cases vary a trommel's cut
    t0 = time.perf_counter()
    import casadi as ca
    print(f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')}, casadi "
          f"{ca.__version__}, Wegstein per {args.wegstein}, q in [{Q_MIN:g}, {Q_MAX:g}]")
    data = tomllib.loads(Path(args.config).read_text())
    cases = [(data, "as configured")]
    for v in (s for s in args.d50c.split(",") if s.strip()):
        d = copy.deepcopy(data)
        d["flowsheet"]["units"]["trommel"]["d50c_mm"] = float(v)
        cases.append((d, f"d50c {float(v):g} mm"))
    rows = []
    for d, label in cases:
        try:
            case = Case(d, args.config, label)
            rows.append(run_case(case, args.repeats, args.max_iter, args.wegstein))
        except SolverError as exc:
            print(f"\n=== {label}: no steady state: {exc.status}: {exc}")
    print("\n=== iterations against the circulating load (medians)")
    print("| d50c (mm) | circulating load (%) | direct: iterations, s | SM: mill solves, s | "
          "Wegstein: mill solves, s | SM / direct | Wegstein / direct |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        L, M = r["last"], r["med"]
        print(f"| {r['d50c']:g} | {100 * r['cl']:.2f} | {L['direct']['ipopt']}, "
              f"{M['direct']:.3f} | {L['SM']['solves']}, {M['SM']:.3f} | "
              f"{L['Wegstein']['solves']}, {M['Wegstein']:.3f} | "
              f"{M['SM'] / M['direct']:.1f} | {M['Wegstein'] / M['direct']:.1f} |")
    print(f"\nbenchmark wall time {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
