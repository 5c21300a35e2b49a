"""Speed of the one mill model, with baselines timed alternately (A B A B ...) in the same run.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_mill.py [CONFIG ...] [--reps N]

Prints, per configuration:

* build times (symbolic model, IPOPT steady-state NLP, IDAS simulator) and the Jacobian
  non-zeros of the lifted DAE (what IDAS and IPOPT factorise) vs the substituted ODE;
* the direct steady state, Newton (the default path) and IPOPT alone (``method="ipopt"``),
  cold start (guess included) and warm start (+2 % feed), vs time stepping from an empty
  mill (``Simulator.run``, one call over a 0.5 h output grid) until the balance residual
  max|dx/dt| / feed is as small, all timed alternately, wall and CPU (process) time, and
  the ratios;
* the simulation benchmarks (the start-up from empty and a feed step against scipy BDF at
  matched accuracy, and the gcc-compiled residual) are ``benchmarks/bench_simulate.py``.

Every comparison is timed alternately in this one process, min and median of the
repetitions printed, ratio of medians.  OpenBLAS is pinned to one thread, so ratios measure
the methods.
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

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from gtmms_casadi.config import load_config  # noqa: E402
from gtmms_casadi.mill import MillModel  # noqa: E402
from gtmms_casadi.simulation import Simulator  # noqa: E402
from gtmms_casadi.steady_state import SteadyStateSolver  # noqa: E402

CONFIGS = ["examples/lkab_ka2_fitted.toml", "examples/lkab_ka2_blend_fitted.toml"]
RESIDUAL_TARGET = 1e-8
ACCURACY_TARGET = 1e-8
#: quarter decades from 10x the target down: 1e-7, 5.6e-8, 3.2e-8, 1.8e-8, 1e-8, ...
LADDER = [float(f"{10 ** (-k / 4):.2g}") for k in range(28, 45)]
REFERENCE_TOL = {"abstol": 1e-12, "reltol": 1e-12}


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
def bench(path: str, reps: int):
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
    bench_steady(model, solver, sim, u, p, max(reps, 5))
    print("simulation (start-up from empty, feed step, against scipy, JIT): "
          "benchmarks/bench_simulate.py")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("configs", nargs="*", default=CONFIGS)
    ap.add_argument("--reps", type=int, default=5, help="repetitions of each side (>= 3)")
    args = ap.parse_args(argv)
    print(f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')}, casadi "
          f"{ca.__version__}, accuracy target {ACCURACY_TARGET:g}, repetitions {args.reps}")
    t0 = time.perf_counter()
    for c in args.configs:
        try:
            bench(c, max(args.reps, 3))
        except Exception as exc:  # a config that does not converge is reported, not hidden
            print(f"{c}: {type(exc).__name__}: {exc}")
    print(f"\nbenchmark wall time {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
