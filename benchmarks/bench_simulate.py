"""Speed of the simulator: the 6 h start-up from empty, and against scipy at matched accuracy.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_simulate.py [CONFIG ...] [--reps N]
        [--no-jit] [--no-scipy] [--accuracy TARGET]

Default configs: examples/lkab_ka2_fitted.toml (one mill) and examples/sabc_circuit.toml
(SAG mill, pebble crusher, ball mill, sumps, cyclones).  Prints, per configuration:

* build: the model, the simulator (IDAS on the lifted DAE; its Jacobian the model's
  structured one, ``Simulator.jacobian``), wall and CPU (``time.process_time``) seconds;
* the start-up from empty, as ``gtmms simulate`` runs it (``Simulator.run(hours=6,
  points=121)`` from ``model.initial_state()``: every mill and sump empty unless the config's
  [initial] says otherwise, the hold-up at t = 0 printed), repeated; min and median wall and
  CPU, IDAS's steps, residuals and Jacobians, and where the time goes;
* for a config that is not a circuit (and without --no-scipy): ``Simulator.run`` vs scipy
  ``solve_ivp(method="BDF")`` with a finite-difference Jacobian on the same right-hand side
  (``model.ode`` at the inputs, common sub-expressions shared, evaluated by CasADi), on
  (a) the 6 h start-up from empty and (b) a +10 % feed step from the steady state, each with
  121 output times.  Each side runs at the loosest tolerance (abstol = reltol) of a
  quarter-decade ladder whose error against a tight-tolerance reference is at most
  ACCURACY_TARGET; error = max over output times and states of |x - x_ref| /
  max|x_ref(final)|.  The reference (our simulator at 1e-12) is cross-checked against scipy
  BDF at 1e-11.  Then what gcc-compiled functions buy on (a) (``Simulator(jit=True)``, and
  scipy on the same compiled right-hand side; libraries cached across runs by source hash,
  compile time printed as measured when compiled).

This is the simulation part of benchmarks/bench_mill.py, moved here with CPU times added
and the circuit's start-up (issue 22 item 6: <= 5 s).  Every comparison is timed
alternately in this one process (A B A B ...), min and median of the repetitions printed,
ratios of medians, of wall and of CPU time.  OpenBLAS is pinned to one thread (threaded
BLAS made scipy's dense LU ~50x slower on 2-core machines), so ratios measure the methods.
On a loaded machine wall times are inflated; the CPU times are the better measure there.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from contextlib import contextmanager  # noqa: E402

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402
from scipy.integrate import solve_ivp  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from gtmms_casadi import simulation  # noqa: E402
from gtmms_casadi.config import load_config  # noqa: E402
from gtmms_casadi.jit import JIT_CACHE_DIR, JIT_FLAGS, compiled_function  # noqa: E402
from gtmms_casadi.mill import MillModel  # noqa: E402
from gtmms_casadi.simulation import Simulator  # noqa: E402
from gtmms_casadi.steady_state import SteadyStateSolver  # noqa: E402

CONFIGS = ["examples/lkab_ka2_fitted.toml", "examples/sabc_circuit.toml"]
ACCURACY_TARGET = 1e-8


def ladder(target: float) -> list[float]:
    """Quarter decades from 10x the target down to 1e-3 of it: for 1e-8, 1e-7, 5.6e-8,
    3.2e-8, 1.8e-8, 1e-8, ..., 1e-11."""
    k0 = round(-4 * np.log10(target)) - 4
    return [float(f"{10 ** (-k / 4):.2g}") for k in range(k0, k0 + 17)]


LADDER = ladder(ACCURACY_TARGET)
REFERENCE_TOL = {"abstol": 1e-12, "reltol": 1e-12}
HOURS, POINTS = 6.0, 121


def timed(fn, *a, **k):
    """(result, wall s, CPU s) of one call."""
    w0, c0 = time.perf_counter(), time.process_time()
    out = fn(*a, **k)
    return out, time.perf_counter() - w0, time.process_time() - c0


def alternate(fns: dict, reps: int) -> dict:
    """{name: (wall times, CPU times)} (s) of each callable, run A B A B ... reps times."""
    times = {name: ([], []) for name in fns}
    for _ in range(reps):
        for name, fn in fns.items():
            _, w, c = timed(fn)
            times[name][0].append(w)
            times[name][1].append(c)
    return times


def stat(ts) -> str:
    wall, cpu = ts
    return (f"wall min {min(wall):.3f} / median {statistics.median(wall):.3f} s, "
            f"CPU min {min(cpu):.3f} / median {statistics.median(cpu):.3f} s")


def ratios(slow, fast) -> str:
    w = statistics.median(slow[0]) / statistics.median(fast[0])
    c = statistics.median(slow[1]) / statistics.median(fast[1])
    return f"{w:.1f}x wall, {c:.1f}x CPU"


def time_split(sim, cpu: float) -> str:
    """IDAS's counts and where the CPU time of its last run went."""
    st = sim.last_stats
    parts = {k: st[f"t_proc_{k}"] for k in ("daeF", "jacF", "quadF")}
    rest = cpu - sum(parts.values())
    return (f"IDAS: {st['nsteps']} steps, {st['nfevals']} residuals "
            f"({1e3 * parts['daeF'] / max(st['nfevals'], 1):.3f} ms CPU each), "
            f"{st['nlinsetups']} Jacobians + factorisations, {st['netfails']} error-test "
            f"failures; CPU: residual {parts['daeF'] / cpu:.0%}, Jacobian "
            f"{parts['jacF'] / cpu:.0%}, quadrature {parts['quadF'] / cpu:.0%}, linear "
            f"algebra + IDAS + Python {rest / cpu:.0%}")


# ----------------------------------------------------------------- the start-up
def bench_startup(model, sim, reps: int):
    """The 6 h start-up from the config's initial state, as ``gtmms simulate`` runs it."""
    times = alternate({"run": lambda: sim.run(hours=HOURS, points=POINTS)}, reps)
    r, _, cpu = timed(sim.run, hours=HOURS, points=POINTS)
    print(f"start-up from the config's initial state ({float(r.solids_held_t()[0].sum()):.3g} t "
          f"of solids in the mills and sumps at t = 0, {float(np.sum(r.x[0])):.3g} t of "
          f"solids and water), {HOURS:g} h, {POINTS} outputs")
    print(f"  x{reps}: {stat(times['run'])}")
    print(f"  {time_split(sim, cpu)}")
    print(f"  mass balance error {r.mass_balance_error():.1e}, hold-up at {HOURS:g} h "
          f"{float(r.holdup_t()[-1]):.4g} t (mill), fallbacks {len(r.integrator['fallbacks'])}")
    return times


# ----------------------------------------------------------------- control-sample restarts
RESTART_TOL = {"abstol": 1e-7, "reltol": 1e-7}   # the closed loop's plant (ocp/closed_loop.py)
RESTART_SAMPLE_H, RESTART_SAMPLES = 5.0 / 60.0, 12


@contextmanager
def idas_own_first_step():
    """The simulator as before issue 24's first step: IDAS picks its own from a loaded mill."""
    saved = simulation.first_step
    simulation.first_step = lambda *a, **k: None
    try:
        yield
    finally:
        simulation.first_step = saved


def bench_restart(model, reps: int):
    """What a closed loop's plant runs: 12 five-minute samples from the steady state, the
    feed moved +-3 % every sample (an IDAS restart each), at the plant's tolerance; the
    first step from the second derivative (today) against IDAS's own, timed alternately,
    both checked against the same samples at 1e-11."""
    u, p = model.inputs(), model.parameter_values()
    ss = SteadyStateSolver(model).solve(u, p)
    feeds = [ss.feed_rate_tph * (1.03 if k % 2 == 0 else 0.97) for k in range(RESTART_SAMPLES)]
    inputs = [model.inputs(feed_rate=f) for f in feeds]

    def samples(sim):
        x, n_jac, n_res = ss.x, 0, 0
        for uk in inputs:
            x, _ = sim.step(x, uk, p, RESTART_SAMPLE_H)
            n_jac += sim.last_stats["nlinsetups"]
            n_res += sim.last_stats["nfevals"]
        return x, n_jac, n_res

    today, before = Simulator(model, RESTART_TOL), Simulator(model, RESTART_TOL)
    exact, _, _ = samples(Simulator(model, {"abstol": 1e-11, "reltol": 1e-11}))

    def run_before():
        with idas_own_first_step():
            return samples(before)

    (x_t, jac_t, res_t), (x_b, jac_b, res_b) = samples(today), run_before()
    times = alternate({"today": lambda: samples(today), "before": run_before}, reps)
    scale = float(np.max(np.abs(exact)))
    print(f"restarts: {RESTART_SAMPLES} samples of {60 * RESTART_SAMPLE_H:g} min from the steady "
          f"state, feed +-3 % each, tol {RESTART_TOL['abstol']:g}")
    print(f"  x{reps} first step from d2x/dt2 (today): {stat(times['today'])}; {jac_t} Jacobians, "
          f"{res_t} residuals; error {np.max(np.abs(x_t - exact)) / scale:.1e}")
    print(f"  x{reps} IDAS's own first step:           {stat(times['before'])}; {jac_b} Jacobians, "
          f"{res_b} residuals; error {np.max(np.abs(x_b - exact)) / scale:.1e}")
    print(f"RATIO IDAS's own first step / today, restarts: "
          f"{ratios(times['before'], times['today'])}")


# ----------------------------------------------------------------- against scipy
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
    e = float("nan")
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
    print(f"  alternating x{reps}: ours {stat(times['ours'])}")
    print(f"                  scipy {stat(times['scipy'])}")
    print(f"RATIO scipy BDF (FD Jacobian) / ours, {name}: "
          f"{ratios(times['scipy'], times['ours'])}")
    nfev, njev, nlu = scipy_run.counts
    print(f"  scipy: {nfev} right-hand sides + {njev} finite-difference Jacobians of "
          f"{len(x0)} right-hand sides each, {nlu} dense LU factorisations")
    r, _, cpu = timed(sim.run, t, inputs=u, x0=x0, p=p)
    print(f"  {time_split(sim, cpu)}")
    print(f"  mass balance error {r.mass_balance_error():.1e}")
    return tol_a, tol_b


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
        per_eval[name] = sim.last_stats["t_proc_daeF"] / max(sim.last_stats["n_call_daeF"], 1)

    times = alternate({"vm": lambda: ours(plain, "vm"), "jit": lambda: ours(jit, "jit"),
                       "scipy": lambda: scipy_run(rhs, t, x0, tol_b),
                       "scipy_c": lambda: scipy_run(rhs_c, t, x0, tol_b)}, reps)
    gain = statistics.median(times["vm"][0]) - statistics.median(times["jit"][0])
    payback = f"{compile_s / gain:.0f} start-ups" if gain > 0 else "never"
    print(f"JIT (gcc {' '.join(JIT_FLAGS)}) of the residual and quadrature, Simulator(jit=True), "
          f"{note}: compile {compile_s:.1f} s; one residual {1e3 * per_eval['vm']:.3f} ms CPU "
          f"interpreted, {1e3 * per_eval['jit']:.3f} ms compiled")
    for key, label in (("vm", "ours interpreted"), ("jit", "ours compiled"),
                       ("scipy", "scipy interpreted"), ("scipy_c", "scipy compiled")):
        print(f"  (a) x{reps} {label}: {stat(times[key])}")
    print(f"  compiled / interpreted: ours {ratios(times['vm'], times['jit'])} (states equal "
          f"to {diff:.0e} t), scipy {ratios(times['scipy'], times['scipy_c'])}; compile "
          f"time paid back after {payback}")
    print(f"RATIO scipy BDF / ours, (a), both on gcc-compiled functions: "
          f"{ratios(times['scipy_c'], times['jit'])}")


def bench_scipy(model, sim, reps: int, jit: bool):
    """Cases (a) and (b) against scipy, then the compiled comparison on (a)."""
    u, p = model.inputs(), model.parameter_values()
    t = np.linspace(0.0, HOURS, POINTS)
    sims = {float(sim.options["abstol"]): sim}
    empty = model.initial_state()
    tol_a, tol_b = bench_case(f"(a) {HOURS:g} h start-up from empty, {POINTS} outputs", model,
                              t, empty, u, p, reps, sims)
    ss = SteadyStateSolver(model).solve(u, p)
    step_u = model.inputs(feed_rate=1.1 * ss.feed_rate_tph)
    bench_case(f"(b) +10 % feed step from the steady state, {HOURS:g} h, {POINTS} outputs",
               model, t, ss.x, step_u, p, reps, sims)
    if jit and tol_a is not None:
        bench_jit(model, t, empty, u, p, reps, tol_a, tol_b)
    else:
        print("JIT of the residual: not measured in this run")


# ----------------------------------------------------------------- driver
def bench(path: str, reps: int, jit: bool, scipy: bool):
    print(f"\n=== {path}")
    model, w_model, c_model = timed(lambda: MillModel(load_config(path)))
    L = model.layout
    sim, w_sim, c_sim = timed(Simulator, model)
    print(f"model: {L.state.size} states, {L.lifted.size} lifted variables; build: model "
          f"{w_model:.2f} s wall / {c_model:.2f} s CPU, simulator {w_sim:.2f} s wall / "
          f"{c_sim:.2f} s CPU (IDAS, Jacobian: {sim.jacobian})")
    times = bench_startup(model, sim, reps)
    total = c_model + c_sim + statistics.median(times["run"][1])
    print(f"START-UP {path}: build + simulate {total:.2f} s CPU "
          f"(model {c_model:.2f} + simulator {c_sim:.2f} + run "
          f"{statistics.median(times['run'][1]):.2f}); run alone median "
          f"{statistics.median(times['run'][0]):.2f} s wall")
    bench_restart(model, reps)
    if scipy and not model.is_circuit:
        bench_scipy(model, sim, reps, jit)


def set_accuracy(target: float) -> None:
    """The accuracy target of the comparison with scipy, and its tolerance ladder."""
    global ACCURACY_TARGET, LADDER
    ACCURACY_TARGET, LADDER = target, ladder(target)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("configs", nargs="*", default=CONFIGS)
    ap.add_argument("--reps", type=int, default=5, help="repetitions of each side (>= 3)")
    ap.add_argument("--no-jit", action="store_true", help="skip the gcc measurement")
    ap.add_argument("--no-scipy", action="store_true",
                    help="only the start-up, no comparison with scipy")
    ap.add_argument("--accuracy", type=float, default=ACCURACY_TARGET,
                    help=f"the matched accuracy of the scipy comparison (default "
                         f"{ACCURACY_TARGET:g}: error relative to the largest final state)")
    args = ap.parse_args(argv)
    if not 1e-10 <= args.accuracy <= 1e-2:
        ap.error(f"--accuracy {args.accuracy:g}: between 1e-10 and 1e-2")
    set_accuracy(args.accuracy)
    print(f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')}, casadi "
          f"{ca.__version__}, accuracy target {ACCURACY_TARGET:g}, repetitions {args.reps}, "
          f"load average {os.getloadavg()[0]:.1f}")
    t0 = time.perf_counter()
    for c in args.configs:
        try:
            bench(c, max(args.reps, 3), not args.no_jit, not args.no_scipy)
        except Exception as exc:  # a config that does not converge is reported, not hidden
            print(f"{c}: {type(exc).__name__}: {exc}")
    print(f"\nbenchmark wall time {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
