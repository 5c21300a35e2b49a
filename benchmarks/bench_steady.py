"""Speed of the steady state alone: Newton (the default path) vs IPOPT (``method="ipopt"``),
cold and warm, and vs time stepping, alternately in one run (issue 24, item 1).

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_steady.py [CONFIG ...] [--reps N]

The steady-state section of ``benchmarks/bench_mill.py`` (its :func:`bench_steady`) without
the simulation benchmarks, and where a cold Newton solve spends its time: the cold-start
guess, the residual and Jacobian evaluations, the factorisations.  Wall and CPU (process)
times, medians of the repetitions; on a shared machine read the CPU times and the ratios.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(__file__))
sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from bench_mill import alternate_cpu, bench_steady, stat_ms  # noqa: E402
from gtmms_casadi.config import load_config  # noqa: E402
from gtmms_casadi.mill import MillModel  # noqa: E402
from gtmms_casadi.simulation import Simulator  # noqa: E402
from gtmms_casadi.steady_newton import _factorise  # noqa: E402
from gtmms_casadi.steady_state import SteadyStateSolver  # noqa: E402

CONFIGS = ["examples/lkab_ka2_fitted.toml"]


def parts(model, solver, reps: int) -> None:
    """Where a cold Newton solve spends its time (CPU, medians): the guess, one residual,
    one Jacobian, one factorisation, the acceptance checks (outputs, domain); and one
    evaluation of IPOPT's constraint Jacobian as it is now and as CasADi differentiated it."""
    u, p = model.inputs(), model.parameter_values()
    ss = solver.solve(u, p)
    w = np.concatenate([ss.x, ss.z])
    jac = solver.system.matrix(w, u, p)
    fns = {"guess": lambda: solver.initial_guess(u, p),
           "residual": lambda: solver.system.values(w, u, p),
           "jacobian": lambda: solver.system.matrix(w, u, p),
           "factorisation": lambda: _factorise(jac),
           "outputs + domain": lambda: (model.evaluate_outputs(ss.x, u, p),
                                        model.check_domain(ss.x, u, p))}
    # IPOPT's constraint Jacobian: the structured one it is handed (SteadyStateSolver._nlpsol)
    # against CasADi's own differentiation of the same NLP (the IPOPT path before issue 24)
    scale = np.maximum(np.abs(w), solver.scale_floor(u))
    nlp_args = (w / scale, np.concatenate([u, p, scale]))
    jac_now = solver.solver.get_function("nlp_jac_g")
    before = ca.nlpsol("steady_state_before", "ipopt", solver._nlp[0], solver.options)
    jac_before = before.get_function("nlp_jac_g")
    fns["IPOPT's NLP Jacobian, structured"] = lambda: jac_now(*nlp_args)
    fns["IPOPT's NLP Jacobian, CasADi AD (before)"] = lambda: jac_before(*nlp_args)
    times = alternate_cpu(fns, reps)
    lu = _factorise(jac)
    print(f"one cold Newton solve: {ss.iterations} iterations; Jacobian {jac.shape[0]} rows, "
          f"{jac.nnz} non-zeros, L + U {lu.L.nnz + lu.U.nnz} (natural order)")
    for name, (_, cpu) in times.items():
        print(f"  {name}: CPU {stat_ms(cpu)}")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("configs", nargs="*", default=CONFIGS)
    ap.add_argument("--reps", type=int, default=11, help="repetitions of each side (>= 3)")
    args = ap.parse_args(argv)
    reps = max(args.reps, 3)
    for path in args.configs:
        print(f"\n=== {path}")
        t0 = time.perf_counter()
        model = MillModel(load_config(path))
        t1 = time.perf_counter()
        solver = SteadyStateSolver(model)
        t2 = time.perf_counter()
        print(f"build: model {t1 - t0:.2f} s, Newton solver {t2 - t1:.2f} s")
        bench_steady(model, solver, Simulator(model), model.inputs(),
                     model.parameter_values(), reps)
        parts(model, solver, reps)


if __name__ == "__main__":
    main()
