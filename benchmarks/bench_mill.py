"""Speed of the one mill model, with baselines timed alternately (A B A B ...) in the same run.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_mill.py [CONFIG ...] [--reps N] [--no-jit]

Prints, per configuration:

* build times (symbolic model, IPOPT steady-state NLP, IDAS simulator) and the Jacobian
  non-zeros of the lifted DAE (what IDAS and IPOPT factorise) vs the substituted ODE;
* the direct steady state, Newton (the default path) and IPOPT alone (``method="ipopt"``),
  cold start (guess included) and warm start (+2 % feed), vs time stepping from an empty
  mill (``Simulator.run``, one call over a 0.5 h output grid) until the balance residual
  max|dx/dt| / feed is as small, all timed alternately, wall and CPU (process) time, and
  the ratios;
* simulation: ``Simulator.run`` (IDAS on the lifted DAE, exact sparse Jacobian) vs scipy
  ``solve_ivp(method="BDF")`` with a finite-difference Jacobian on the same right-hand side
  (``model.ode``, evaluated by CasADi), on (a) the 6 h start-up from an empty mill and (b) a
  +10 % feed step from the steady state, each with 121 output times.  Each side runs at the
  loosest tolerance (abstol = reltol) of a quarter-decade ladder whose error against a
  tight-tolerance reference is at most ACCURACY_TARGET; error = max over output times and
  states of |x - x_ref| / max|x_ref(final)|.  The reference (our simulator at 1e-12) is
  cross-checked against scipy BDF at 1e-11;
* where each side spends its work (IDAS: residual, Jacobian, rest; scipy: right-hand sides
  and finite-difference Jacobians), and what gcc-compiled functions buy on the start-up
  (``Simulator(jit=True)``, and scipy on the same compiled right-hand side; libraries cached
  across runs by source hash, compile time printed as measured when compiled).

Every comparison is timed alternately in this one process, min and median of the
repetitions printed, ratio of medians.  OpenBLAS is pinned to one thread (threaded BLAS made
scipy's dense LU ~50x slower on these 2-core machines), so ratios measure the methods.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402
from scipy.integrate import solve_ivp  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from gtmms_casadi.config import load_config  # noqa: E402
from gtmms_casadi.mill import MillModel  # noqa: E402
from gtmms_casadi.jit import JIT_CACHE_DIR, JIT_FLAGS, compiled_function  # noqa: E402
from gtmms_casadi.simulation import Simulator  # noqa: E402
from gtmms_casadi.steady_state import SteadyStateSolver  # noqa: E402

CONFIGS = ["examples/lkab_ka2_fitted.toml", "examples/lkab_ka2_blend_fitted.toml"]
RESIDUAL_TARGET = 1e-8
ACCURACY_TARGET = 1e-8
#: quarter decades from 10x the target down: 1e-7, 5.6e-8, 3.2e-8, 1.8e-8, 1e-8, ...
LADDER = [float(f"{10 ** (-k / 4):.2g}") for k in range(28, 45)]
REFERENCE_TOL = {"abstol": 1e-12, "reltol": 1e-12}
HOURS, POINTS = 6.0, 121


def timed(fn, *a, **k):
    t0 = time.perf_counter()
    out = fn(*a, **k)
    return out, time.perf_counter() - t0


def alternate(fns: dict, reps: int) -> dict:
    """Wall times (s) of each callable, run A B A B ... reps times each."""
    times = {name: [] for name in fns}
    for _ in range(reps):
        for name, fn in fns.items():
            times[name].append(timed(fn)[1])
    return times


def stat(ts) -> str:
    return f"min {min(ts):.3f} s, median {statistics.median(ts):.3f} s"


def ratio(slow, fast) -> float:
    return statistics.median(slow) / statistics.median(fast)


def residual(model, x, u, p):
    F = max(float(model.layout.inputs.get(u, "feed_rate")), 1.0)
    return float(np.max(np.abs(np.array(model.ode(x, u, p).full())))) / F


def jacobian_nonzeros(model) -> tuple[int, int]:
    """Structural non-zeros of d(xdot, alg)/d(x, z) (lifted DAE) and dxdot/dx (ODE)."""
    dae = sum(model.dae.sparsity_jac(i, o).nnz() for i in (0, 1) for o in (0, 1))
    return dae, model.ode.sparsity_jac(0, 0).nnz()


# ----------------------------------------------------------------- steady state
def timed_cpu(fn):
    """(wall s, CPU s) of one call: the process time is less sensitive to other processes
    on a shared machine than the wall time."""
    t0, c0 = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - t0, time.process_time() - c0


def alternate_cpu(fns: dict, reps: int) -> dict:
    """{name: (wall times, CPU times)} of each callable, run A B A B ... reps times each."""
    times = {name: ([], []) for name in fns}
    for _ in range(reps):
        for name, fn in fns.items():
            wall, cpu = timed_cpu(fn)
            times[name][0].append(wall)
            times[name][1].append(cpu)
    return times


def stat_ms(ts) -> str:
    return f"median {1e3 * statistics.median(ts):.1f} ms (min {1e3 * min(ts):.1f})"


def bench_steady(model, solver, sim, u, p, reps):
    """The Newton path (the default) and IPOPT alone (method="ipopt"), cold (guess
    included) and warm (+2 % feed from the steady state), timed alternately with time
    stepping from an empty mill to the same residual; wall and CPU time."""
    ipopt = SteadyStateSolver(model, method="ipopt")
    ss = solver.solve(u, p)
    ref = ipopt.solve(u, p)
    diff = np.max(np.abs(np.concatenate([ss.x, ss.z]) - np.concatenate([ref.x, ref.z]))
                  / np.maximum(np.abs(np.concatenate([ref.x, ref.z])), 1e-6 * ss.feed_rate_tph))
    print(f"direct steady state: newton {ss.iterations} iterations ({ss.method}), residual "
          f"{residual(model, ss.x, u, p):.1e}; IPOPT {ref.iterations} iterations, residual "
          f"{residual(model, ref.x, u, p):.1e}; largest relative difference {diff:.1e}; power "
          f"{ss.power_kw:.0f} kW, J {ss.filling:.3f}")
    u_warm = model.inputs(feed_rate=1.02 * ss.feed_rate_tph)
    warm = solver.solve(u_warm, p, ss)
    print(f"warm start at +2 % feed: newton {warm.iterations} iterations ({warm.method})")
    # how long the mill must run from empty to reach the residual (0.5 h checks)
    scan = sim.run(np.arange(0.0, 300.25, 0.5), inputs=u, p=p)
    res = np.array([residual(model, x, u, p) for x in scan.x])
    hit = np.flatnonzero(res <= RESIDUAL_TARGET)
    grid = scan.t_h[:hit[0] + 1] if hit.size else None
    fns = {"newton cold": lambda: solver.solve(u, p),
           "ipopt cold": lambda: ipopt.solve(u, p),
           "newton warm": lambda: solver.solve(u_warm, p, ss),
           "ipopt warm": lambda: ipopt.solve(u_warm, p, ref)}
    if grid is not None:
        fns["stepping"] = lambda: sim.run(grid, inputs=u, p=p)
    times = alternate_cpu(fns, reps)
    for name, (wall, cpu) in times.items():
        print(f"  alternating x{reps}: {name}: wall {stat_ms(wall)}, CPU {stat_ms(cpu)}")
    for kind in ("cold", "warm"):
        print(f"RATIO IPOPT / newton, {kind}: wall "
              f"{ratio(times[f'ipopt {kind}'][0], times[f'newton {kind}'][0]):.1f}x, CPU "
              f"{ratio(times[f'ipopt {kind}'][1], times[f'newton {kind}'][1]):.1f}x")
    if grid is None:
        print(f"time stepping: residual {RESIDUAL_TARGET:g} not reached in 300 h "
              f"(best {res.min():.1e}); not reached")
        return ss
    run = sim.run(grid, inputs=u, p=p)
    dist = np.max(np.abs(run.final_state - ss.x)) / np.max(ss.x)
    print(f"time stepping from empty to residual {residual(model, run.final_state, u, p):.1e}"
          f" ({grid[-1]:.1f} simulated h, {grid.size} outputs): end state vs the steady "
          f"state {dist:.1e}")
    for name in ("newton cold", "ipopt cold"):
        print(f"RATIO time stepping / direct steady state ({name}): wall "
              f"{ratio(times['stepping'][0], times[name][0]):.1f}x, CPU "
              f"{ratio(times['stepping'][1], times[name][1]):.1f}x")
    return ss


# ----------------------------------------------------------------- simulation
def scipy_rhs(model, u, p, compiled=False):
    """model.ode at fixed inputs as one CasADi function (common sub-expressions shared),
    interpreted by CasADi's virtual machine or compiled by gcc like Simulator(jit=True)."""
    x = ca.SX.sym("x", model.layout.state.size)
    f = ca.Function("rhs", [x], [ca.cse(model.ode(x, u, p))])
    if compiled:
        f, _ = compiled_function(f)
    return lambda _t, y: f(y).full().ravel()


def scipy_run(rhs, t, x0, tol):
    r = solve_ivp(rhs, (t[0], t[-1]), x0, method="BDF", t_eval=t, rtol=tol, atol=tol)
    if not r.success:
        raise RuntimeError(f"scipy BDF failed: {r.message}")
    scipy_run.counts = (r.nfev, r.njev, r.nlu)
    return r.y.T


def error(X, ref):
    return float(np.max(np.abs(X - ref)) / np.max(np.abs(ref[-1])))


def loosest(run, ref):
    """(tol, error) of the loosest ladder tolerance reaching ACCURACY_TARGET."""
    for tol in LADDER:
        e = error(run(tol), ref)
        if e <= ACCURACY_TARGET:
            return tol, e
    return None, e


def bench_case(name, model, t, x0, u, p, reps, sims):
    """Our simulator vs scipy BDF (FD Jacobian) at matched accuracy on one case."""
    def ours(tol):
        if tol not in sims:
            sims[tol] = Simulator(model, {"abstol": tol, "reltol": tol})
        return sims[tol].run(t, inputs=u, x0=x0, p=p).x

    rhs = scipy_rhs(model, u, p)
    ref = Simulator(model, REFERENCE_TOL).run(t, inputs=u, x0=x0, p=p).x
    check = error(scipy_run(rhs, t, x0, 1e-11), ref)
    print(f"{name}: reference = our simulator at tol 1e-12; scipy BDF at 1e-11 differs by "
          f"{check:.1e}" + ("" if check <= 0.1 * ACCURACY_TARGET else
                            "  WARNING: reference not 10x tighter than the target"))
    tol_a, err_a = loosest(ours, ref)
    tol_b, err_b = loosest(lambda tol: scipy_run(rhs, t, x0, tol), ref)
    if tol_a is None or tol_b is None:
        print(f"  accuracy {ACCURACY_TARGET:g} not reached (ours {err_a:.1e}, scipy {err_b:.1e})")
        return None, None
    sim = sims[tol_a]
    times = alternate({"ours": lambda: sim.run(t, inputs=u, x0=x0, p=p),
                       "scipy": lambda: scipy_run(rhs, t, x0, tol_b)}, reps)
    print(f"  accuracy target {ACCURACY_TARGET:g}: ours at tol {tol_a:g} (error {err_a:.1e}), "
          f"scipy BDF at tol {tol_b:g} (error {err_b:.1e})")
    print(f"  alternating x{reps}: ours {stat(times['ours'])}; scipy {stat(times['scipy'])}")
    print(f"RATIO scipy BDF (FD Jacobian) / ours, {name}: "
          f"{ratio(times['scipy'], times['ours']):.1f}x")
    nfev, njev, nlu = scipy_run.counts
    print(f"  scipy: {nfev} right-hand sides + {njev} finite-difference Jacobians of "
          f"{len(x0)} right-hand sides each, {nlu} dense LU factorisations")
    r, wall = timed(sim.run, t, inputs=u, x0=x0, p=p)
    time_split(sim, wall)
    print(f"  mass balance error {r.mass_balance_error():.1e}")
    return tol_a, tol_b


def time_split(sim, wall):
    st = sim.last_stats
    parts = {k: st[f"t_wall_{k}"] for k in ("daeF", "jacF", "quadF")}
    rest = wall - sum(parts.values())
    print(f"  IDAS: {st['nsteps']} steps, {st['nfevals']} residuals "
          f"({1e3 * parts['daeF'] / max(st['nfevals'], 1):.3f} ms each), {st['nlinsetups']} "
          f"Jacobians + factorisations; time: residual {parts['daeF'] / wall:.0%}, Jacobian "
          f"{parts['jacF'] / wall:.0%}, quadrature {parts['quadF'] / wall:.0%}, linear "
          f"algebra + IDAS + Python {rest / wall:.0%}")


# ----------------------------------------------------------------- code generation
def bench_jit(model, t, x0, u, p, reps, tol_a, tol_b):
    """Simulator(jit=True) (residual and quadrature compiled by gcc) vs the interpreted one,
    and vs scipy BDF on the gcc-compiled right-hand side, on the start-up at the tolerances
    of case (a); all four timed alternately."""
    opts = {"abstol": tol_a, "reltol": tol_a}
    try:
        jit = Simulator(model, opts, jit=True)
        rhs_c = scipy_rhs(model, u, p, compiled=True)
    except Exception as exc:   # gcc missing or out of memory: a measurement, not a failure
        print(f"JIT: not measured, {exc}")
        return
    plain, rhs = Simulator(model, opts), scipy_rhs(model, u, p)
    compile_s = sum(r["compile_s"] for r in jit.jit_libraries)
    note = (f"libraries cached in {JIT_CACHE_DIR}, compile time as recorded"
            if all(r["cached"] for r in jit.jit_libraries) else "compiled now")
    diff = np.max(np.abs(jit.run(t, inputs=u, x0=x0, p=p).x
                         - plain.run(t, inputs=u, x0=x0, p=p).x))
    per_eval = {}

    def ours(sim, name):
        sim.run(t, inputs=u, x0=x0, p=p)
        per_eval[name] = sim.last_stats["t_wall_daeF"] / max(sim.last_stats["n_call_daeF"], 1)

    times = alternate({"vm": lambda: ours(plain, "vm"), "jit": lambda: ours(jit, "jit"),
                       "scipy": lambda: scipy_run(rhs, t, x0, tol_b),
                       "scipy_c": lambda: scipy_run(rhs_c, t, x0, tol_b)}, reps)
    gain = statistics.median(times["vm"]) - statistics.median(times["jit"])
    payback = f"{compile_s / gain:.0f} start-ups" if gain > 0 else "never"
    print(f"JIT (gcc {' '.join(JIT_FLAGS)}) of the residual and quadrature, Simulator(jit=True), "
          f"{note}: compile {compile_s:.1f} s; one residual {1e3 * per_eval['vm']:.3f} ms "
          f"interpreted, {1e3 * per_eval['jit']:.3f} ms compiled")
    print(f"  (a) alternating x{reps}: ours interpreted {stat(times['vm'])}; ours compiled "
          f"{stat(times['jit'])}; scipy interpreted {stat(times['scipy'])}; scipy compiled "
          f"{stat(times['scipy_c'])}")
    print(f"  compiled / interpreted: ours x{ratio(times['vm'], times['jit']):.2f} (states equal "
          f"to {diff:.0e} t), scipy x{ratio(times['scipy'], times['scipy_c']):.2f}; compile "
          f"time paid back after {payback}")
    print(f"RATIO scipy BDF / ours, (a), both on gcc-compiled functions: "
          f"{ratio(times['scipy_c'], times['jit']):.1f}x")


# ----------------------------------------------------------------- driver
def bench(path: str, reps: int, jit: bool):
    print(f"\n=== {path}")
    model, t_model = timed(lambda: MillModel(load_config(path)))
    L = model.layout
    print(f"model: {L.C} component(s) x {L.K} segments x {L.n} classes = {L.state.size} states, "
          f"{L.lifted.size} lifted variables, {len(model.parameters)} parameters")
    solver, t_nlp = timed(SteadyStateSolver, model)
    sim, t_sim = timed(Simulator, model)
    print(f"build: model {t_model:.2f} s, steady-state solver (Newton) {t_nlp:.2f} s, "
          f"IDAS simulator {t_sim:.2f} s (no substituted-ODE Jacobian built)")
    nnz_dae, nnz_ode = jacobian_nonzeros(model)
    print(f"Jacobian non-zeros: lifted DAE {nnz_dae} ({L.state.size + L.lifted.size} rows), "
          f"substituted ODE {nnz_ode} ({L.state.size} rows, "
          f"{nnz_ode / L.state.size ** 2:.1%} dense): {nnz_ode / nnz_dae:.1f}x")
    u, p = model.inputs(), model.parameter_values()
    ss = bench_steady(model, solver, sim, u, p, max(reps, 5))

    t = np.linspace(0.0, HOURS, POINTS)
    sims = {1e-9: sim}
    empty = model.initial_state()
    tol_a, tol_b = bench_case(f"(a) {HOURS:g} h start-up from empty, {POINTS} outputs", model, t,
                              empty, u, p, reps, sims)
    step_u = model.inputs(feed_rate=1.1 * ss.feed_rate_tph)
    bench_case(f"(b) +10 % feed step from the steady state, {HOURS:g} h, {POINTS} outputs",
               model, t, ss.x, step_u, p, reps, sims)
    if jit and tol_a is not None:
        bench_jit(model, t, empty, u, p, reps, tol_a, tol_b)
    else:
        print("JIT of the residual: not measured in this run (--no-jit)")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("configs", nargs="*", default=CONFIGS)
    ap.add_argument("--reps", type=int, default=5, help="repetitions of each side (>= 3)")
    ap.add_argument("--no-jit", action="store_true", help="skip the gcc measurement")
    args = ap.parse_args(argv)
    print(f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')}, casadi "
          f"{ca.__version__}, accuracy target {ACCURACY_TARGET:g}, repetitions {args.reps}")
    t0 = time.perf_counter()
    for c in args.configs:
        try:
            bench(c, max(args.reps, 3), not args.no_jit)
        except Exception as exc:  # a config that does not converge is reported, not hidden
            print(f"{c}: {type(exc).__name__}: {exc}")
    print(f"\nbenchmark wall time {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
