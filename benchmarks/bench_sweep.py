"""Sweep scaling: scenarios per second on 1 and 2 Dask workers, and a 100-worker projection.

    python benchmarks/bench_sweep.py           # the LKAB ore-variability sweep, 200 scenarios
    python benchmarks/bench_sweep.py --scenarios 40 --repeats 1    # a quick check

One embedded LocalCluster of 2 worker processes (one thread each, BLAS pinned to one
thread in the driver and the workers); every worker builds its models before the clock
starts (``client.run``: every structural group of the sweep, so no build is timed).  Then
the same scenarios are run with the tasks restricted to one worker and on both, alternately
(1, 2, 1, 2, ...), so that a change of the machine's load hits both; the median of each is
reported.  Chunks and warm starts are the sweep's own (:mod:`gtmms_casadi.sweep.order`,
:func:`gtmms_casadi.sweep.runner.run_chunk`).

``--methods``: only the scenarios per second of one process with the steady state by Newton
(the default), by IPOPT alone (``method="ipopt"``) and by the IPOPT path before issue 24
(its NLP Jacobian by CasADi's AD: the baseline of the issue's 3x), alternately, rows counted
by status.

Also measured: the per-scenario cost in-process (``run_chunk`` without Dask) and of a single
warm-started steady-state solve (from the neighbour's solution, median), so the Dask
overhead per scenario shows; and the scheduler's cost per task (no-op tasks).  The
projection for 100 workers states its assumptions in what it prints.  The figures depend on
the machine's load: take them on a quiet machine.
"""

from __future__ import annotations

import os

for _k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_k] = "1"   # before numpy is imported, here and in the spawned workers

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def _noop(i):
    return i


def _warm_all(ctx, groups):
    """On a worker: build the engine of every structural group (what a sweep builds)."""
    from gtmms_casadi.sweep.runner import warm_up

    return sum(warm_up(ctx, g) for g in groups)


_NOTED = set()


def _run(client, ctx, tasks, workers) -> float:
    """Wall time (s) of every task on ``workers`` (None: all); failures noted once."""
    from distributed import wait

    from gtmms_casadi.sweep.runner import run_chunk

    t0 = time.perf_counter()
    futures = [client.submit(run_chunk, ctx, ids, rows, coords, pure=False, workers=workers)
               for ids, rows, coords in tasks]
    wait(futures)
    wall = time.perf_counter() - t0
    rows = [r for f in futures for r in f.result()]
    bad = [r for r in rows if r["status"] != "ok"]
    if bad and len(bad) not in _NOTED:
        _NOTED.add(len(bad))
        print(f"  note: {len(bad)} scenario(s) without a steady state (rows of status "
              f"{bad[0]['status']}), timed like the others")
    return wall


def _scheduler_overhead(client, n: int = 300) -> float:
    """Seconds of scheduler and transport per task (no-op tasks on all workers)."""
    from distributed import wait

    t0 = time.perf_counter()
    wait([client.submit(_noop, i, pure=False) for i in range(n)])
    return (time.perf_counter() - t0) / n


def _in_process(ctx, tasks) -> tuple[float, float]:
    """(mean wall per scenario of run_chunk without Dask, median warm solve s)."""
    from gtmms_casadi.sweep.runner import _engine, run_chunk

    rows = [r for ids, values, coords in tasks[:4] for r in run_chunk(ctx, ids, values, coords)]
    per_scenario = statistics.mean(r["wall_s"] for r in rows)
    warm = []
    ids, values, _ = tasks[0]
    keymap = ctx.keymap
    prev = None
    for row in values:
        params, inputs, structural = keymap.split(keymap.overrides(row))
        engine, _ = _engine(ctx, structural)
        p, u = engine.model.parameter_values(params), engine.model.inputs(**inputs)
        if prev is not None:
            t0 = time.perf_counter()
            try:
                engine.solver.solve(u, p, guess=prev, diagnose=False)
                warm.append(time.perf_counter() - t0)
            except Exception:   # noqa: BLE001 - a failed warm start is not a timing
                pass
        prev = engine.solver.solve(u, p, diagnose=False)
    return per_scenario, statistics.median(warm) if warm else float("nan")


class _BaselineIpopt:
    """Factory of the baseline of issue 24's sweep target: the IPOPT path as the issue found
    it, with the NLP's constraint Jacobian left to CasADi (forward sweeps through the
    residual's call, ~7 ms on LKAB) instead of the structured one that
    :meth:`SteadyStateSolver._nlpsol` now hands to IPOPT (~2 ms); the same NLP, options and
    iterates otherwise."""

    @staticmethod
    def build(model):
        import casadi as ca

        from gtmms_casadi.steady_state import SteadyStateSolver

        class BaselineIpopt(SteadyStateSolver):
            def _nlpsol(self, name, options):
                self._nlp = self._nlp or self._build_nlp()
                return ca.nlpsol(name, "ipopt", self._nlp[0], options)

        return BaselineIpopt(model, method="ipopt")


def _methods_in_process(ctx, tasks, repeats: int) -> None:
    """Scenarios per second of one process (one worker, no Dask) with the steady state by
    Newton (the default path of SteadyStateSolver, what the sweep builds), by IPOPT alone
    (method="ipopt": today's IPOPT path) and by the IPOPT path before issue 24
    (:class:`_BaselineIpopt`), alternately; the scenarios without a steady state counted for
    each (the same rows, the same statuses).  The ratio of issue 24's target is Newton
    against that baseline."""
    from collections import Counter

    from gtmms_casadi.steady_state import SteadyStateSolver
    from gtmms_casadi.sweep import runner
    from gtmms_casadi.sweep.runner import _ENGINES, run_chunk

    # every structural group's engine kept (the worker's cache holds CACHE_SIZE = 3, and a
    # sweep of 4 groups would rebuild a model, ~5 s, at each change of group: a build
    # timed, and the swapped solvers lost)
    runner.CACHE_SIZE = max(runner.CACHE_SIZE, 1000)
    for ids, values, coords in tasks:      # every engine built before the clock starts
        run_chunk(ctx, ids, values, coords)
    names = ("newton", "ipopt", "baseline ipopt")
    solvers = {key: {"newton": e.solver, "ipopt": SteadyStateSolver(e.model, method="ipopt"),
                     "baseline ipopt": _BaselineIpopt.build(e.model)}
               for key, e in _ENGINES.items()}
    n = sum(len(ids) for ids, _, _ in tasks)
    walls, cpus, statuses = {k: [] for k in names}, {k: [] for k in names}, {}
    for _ in range(repeats):
        for name in names:
            for key, e in _ENGINES.items():
                e.solver = solvers[key][name]
            t0, c0 = time.perf_counter(), time.process_time()
            rows = [r for ids, values, coords in tasks for r in run_chunk(ctx, ids, values, coords)]
            walls[name].append(time.perf_counter() - t0)
            cpus[name].append(time.process_time() - c0)
            statuses[name] = Counter(r["status"] for r in rows)
    for key, e in _ENGINES.items():
        e.solver = solvers[key]["newton"]
    for name in names:
        print(f"  in-process, steady state by {name}: {n / statistics.median(walls[name]):.2f} "
              f"scenarios/s wall, {n / statistics.median(cpus[name]):.2f} per CPU s (runs: "
              f"{', '.join(f'{w:.2f} s' for w in walls[name])}); rows by status: "
              f"{dict(statuses[name])}")
    for base in ("baseline ipopt", "ipopt"):
        print(f"RATIO scenarios/s per worker, newton / {base}: wall "
              f"{statistics.median(walls[base]) / statistics.median(walls['newton']):.2f}x, CPU "
              f"{statistics.median(cpus[base]) / statistics.median(cpus['newton']):.2f}x")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=str(ROOT / "examples" / "lkab_ka2.toml"))
    ap.add_argument("--sweep", default=str(ROOT / "examples" / "sweeps" /
                                           "lkab_ore_variability.toml"))
    ap.add_argument("--scenarios", type=int, default=200,
                    help="the first N scenarios of the sweep's sample")
    ap.add_argument("--repeats", type=int, default=3, help="alternating 1- and 2-worker runs")
    ap.add_argument("--chunk", type=int, default=None,
                    help="scenarios per task (default: what gtmms sweep chooses for 2 workers)")
    ap.add_argument("--methods", action="store_true",
                    help="only the in-process comparison of the steady state by Newton (the "
                         "default), by IPOPT alone and by the IPOPT path before issue 24, "
                         "alternately (no Dask)")
    args = ap.parse_args(argv)

    from distributed import Client, LocalCluster

    from gtmms_casadi.sweep.cli import prepare
    from gtmms_casadi.sweep.dispatch import WORKER_ENV
    from gtmms_casadi.sweep.order import chunk_scenarios, chunk_size
    from gtmms_casadi.sweep.runner import unit_rows

    model, spec, keymap, ctx, values, unit = prepare(args.config, args.sweep)
    sel = np.arange(min(args.scenarios, spec.scenarios))
    size = args.chunk or chunk_size(len(sel), 2)
    pieces = chunk_scenarios(unit[sel], values[sel], keymap.structural_columns(), size)
    tasks = [(sel[p].tolist(), unit_rows(values[sel[p]]), unit_rows(unit[sel[p]]))
             for p in pieces]
    groups = sorted({json.dumps(keymap.split(keymap.overrides(r))[2], sort_keys=True)
                     for r in values[sel]})
    groups = [json.loads(g) for g in groups]
    n = len(sel)
    print(f"{spec.name}: {n} scenarios ({spec.job['kind']}), {len(tasks)} tasks of up to "
          f"{size}, {len(groups)} structural group(s), model {model.config.name}")
    if args.methods:
        _methods_in_process(ctx, tasks, args.repeats)
        return 0

    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                           dashboard_address=None, silence_logs=50, env=dict(WORKER_ENV))
    client = Client(cluster)
    try:
        t0 = time.perf_counter()
        builds = client.run(_warm_all, ctx, groups)
        print(f"  worker start-up builds: {', '.join(f'{b:.2f} s' for b in builds.values())} "
              f"({len(groups)} model(s) each; {time.perf_counter() - t0:.1f} s wall)")
        first = sorted(client.scheduler_info()["workers"])[:1]
        walls = {1: [], 2: []}
        for _ in range(args.repeats):
            for w in (1, 2):
                walls[w].append(_run(client, ctx, tasks, first if w == 1 else None))
        overhead = _scheduler_overhead(client)
    finally:
        client.close()
        cluster.close()

    per_scenario, warm = _in_process(ctx, tasks)
    r1, r2 = n / statistics.median(walls[1]), n / statistics.median(walls[2])
    print(f"  1 worker : {r1:7.2f} scenarios/s  (runs: "
          f"{', '.join(f'{w:.2f} s' for w in walls[1])})")
    print(f"  2 workers: {r2:7.2f} scenarios/s  (runs: "
          f"{', '.join(f'{w:.2f} s' for w in walls[2])})  speed-up {r2 / r1:.2f}x")
    pairs = [a / b for a, b in zip(walls[1], walls[2])]
    print(f"  speed-up of each 1-then-2 pair: {', '.join(f'{x:.2f}x' for x in pairs)}; of the "
          f"best runs: {min(walls[1]) / min(walls[2]):.2f}x (pairs that disagree: the "
          f"machine's load changed)")
    print(f"  per scenario on 1 worker {1 / r1 * 1e3:.1f} ms; in-process (run_chunk, no Dask) "
          f"{per_scenario * 1e3:.1f} ms; a single warm-started solve {warm * 1e3:.1f} ms "
          f"(median)")
    print(f"  scheduler cost per task (no-op tasks): {overhead * 1e3:.2f} ms")
    eff = r2 / (2 * r1)
    compute = 100 * r1 * eff
    bound = size / overhead
    print(f"  projection, 100 workers: {min(compute, bound):.0f} scenarios/s "
          f"({n / min(compute, bound):.1f} s for these {n}, "
          f"{spec.scenarios / min(compute, bound):.1f} s for the sweep's {spec.scenarios})")
    print("    assumes: each worker a core like these, the per-scenario cost constant, the "
          f"2-worker efficiency ({eff:.2f}) held at 100, and one central scheduler handling "
          f"tasks one at a time at the measured cost per task ({size} scenarios per "
          f"task: at most {bound:.0f} scenarios/s); excludes worker start-up and the model "
          f"builds ({statistics.mean(builds.values()):.1f} s per worker, once)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
