"""Benchmark: the condensed SQP controller (ocp.condensed) against FeedRateMPC (IPOPT).

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_mpc.py [CONFIG]
        [--scenario silicate_ramp] [--states 12] [--start-h 1.0] [--every 1]
        [--qp qpoases,daqp,...] [--skip-ipopt] [--closed-loop] [--rti] [--hours H]
        [--set KEY=VALUE ...] [--step-time [--tight T] [--variants A,B,...]]

1. Records controller inputs: the scenario's closed loop (plant, noisy measurements, EKF;
   ocp.closed_loop) with the condensed controller; from ``--start-h`` on, every ``--every``
   samples, ``--states`` of them: (x_hat, d_hat, u_prev, share bounds) as the controller
   received them.
2. Builds both controllers with the scenario's settings (ClosedLoop.build_mpc), primes each
   with a solve at the sample before the first recorded one (so every timed solve is warm,
   as in closed loop), then solves every recorded state with one and then the other:
   build times, wall time per step (median, max) and their ratio, first moves and their
   largest difference, objectives.
3. ``--qp``: the condensed controller with each QP solver on the same states.
4. ``--closed-loop``: the whole scenario with each controller (and ``--rti``: the condensed
   controller's real-time iteration), same seed: mean throughput, violation time, solve
   times.  ``--set`` overrides scenario fields (e.g. a variant whose limits the refitted
   LKAB model can meet: ``--set feed0_tph=340 --set p80_max_mm=1.1``).
5. ``--step-time``: the step time of the condensed controller over the states of the whole
   scenario loop (every sample, the first one cold as in the loop), for the controllers of
   ``--variants`` (:data:`STEP_TIME_VARIANTS`; default the options at the start of the
   third step-time session, without the linearised first QP, against today's), each with
   its own warm start, timed alternately state by state (the order swapped every state):
   p50, p95 and max of the converged steps in wall and CPU time, the SQP iterations,
   Jacobians and residuals evaluated, and the largest differences of the first moves and of
   the merits (objectives) where both converged.
   ``--tight T``: the same with ``tol_feed_tph = T`` for both (the moves' agreement at a
   tighter stopping test).  docs/mpc.md, "Step time".
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import numpy as np  # noqa: E402

from gtmms_casadi.config import load_config  # noqa: E402
from gtmms_casadi.mill import MillModel  # noqa: E402
from ocp.closed_loop import ClosedLoop, load_scenario  # noqa: E402
from ocp.condensed import QP_SOLVER_OPTIONS  # noqa: E402


class Recorder:
    """Wraps a controller and records the arguments of every step."""

    def __init__(self, mpc):
        self.mpc, self.calls = mpc, []
        self.model = mpc.model

    def step(self, x_hat, d_hat, u_prev, **kw):
        self.calls.append((np.array(x_hat, dtype=float), float(d_hat),
                           tuple(float(v) for v in u_prev), kw))
        return self.mpc.step(x_hat, d_hat, u_prev, **kw)

    def reset(self):
        self.mpc.reset()

    def describe(self):
        return self.mpc.describe()


def record_states(loop, sc, n, start_h, every):
    """Controller inputs of the scenario's closed loop with the condensed controller."""
    dt = sc.sample_min / 60.0
    first = int(round(start_h / dt))
    last = first + (n - 1) * every
    hours = (last + 2) * dt
    rec = Recorder(loop.build_mpc(controller="condensed"))
    loop.sc = sc.with_(hours=hours)
    try:
        loop.run("mpc", rec)
    finally:
        loop.sc = sc
    calls = rec.calls
    idx = list(range(first, last + 1, every))
    return [calls[i] for i in idx], calls[first - 1] if first > 0 else calls[0]


def solve(mpc, call):
    """(step, wall s) of a recorded call (the loop's raise_on_failure=False kept once)."""
    x, d, u_prev, kw = call
    kw = {k: v for k, v in kw.items() if k != "raise_on_failure"}
    t0 = time.perf_counter()
    r = mpc.step(x, d, u_prev, raise_on_failure=False, **kw)
    return r, time.perf_counter() - t0


def compare(loop, states, prime, skip_ipopt):
    t0 = time.perf_counter()
    cond = loop.build_mpc(controller="condensed")
    b_cond = time.perf_counter() - t0
    d = cond.describe()
    print(f"condensed: build {b_cond:.2f} s ({d['nlp_variables']} QP variables, "
          f"{d['nlp_constraints']} rows, QP solver {d['qp_solver']})", flush=True)
    ipopt = None
    if not skip_ipopt:
        t0 = time.perf_counter()
        ipopt = loop.build_mpc(controller="ipopt")
        b_ip = time.perf_counter() - t0
        print(f"FeedRateMPC: build {b_ip:.2f} s ({ipopt.n_variables} NLP variables, "
              f"{ipopt.n_constraints} constraints)", flush=True)
    # prime: the solve at the previous sample, so that the timed solves are warm
    solve(cond, prime)
    if ipopt is not None:
        r, t = solve(ipopt, prime)
        print(f"FeedRateMPC priming (cold) solve: {t:.2f} s, {r.iterations} iterations, "
              f"{r.status}", flush=True)
    rows = []
    print(f"{'state':>5} {'t_cond s':>8} {'it':>3} {'F1 cond':>9} {'obj cond':>12} | "
          f"{'t_ipopt s':>9} {'it':>3} {'F1 ipopt':>9} {'obj ipopt':>12} | {'dF1':>7} "
          f"{'dplan':>7}  status")
    for i, call in enumerate(states):
        rc, tc = solve(cond, call)
        row = {"tc": tc, "rc": rc}
        line = (f"{i:5d} {tc:8.3f} {rc.iterations:3d} {rc.feed_tph:9.3f} "
                f"{rc.objective:12.5f} | ")
        if ipopt is not None:
            ri, ti = solve(ipopt, call)
            row.update(ti=ti, ri=ri)
            dplan = np.max(np.abs(np.subtract(rc.predicted["feed_tph"],
                                              ri.predicted["feed_tph"])))
            line += (f"{ti:9.3f} {ri.iterations:3d} {ri.feed_tph:9.3f} {ri.objective:12.5f} | "
                     f"{rc.feed_tph - ri.feed_tph:7.3f} {dplan:7.3f}  {rc.status} / "
                     f"{ri.status}")
        else:
            line += f"{'-':>9} {'-':>3} {'-':>9} {'-':>12} |  {rc.status}"
        rows.append(row)
        print(line + (" soft" if rc.soft_violation else ""), flush=True)
    tc = np.array([r["tc"] for r in rows])
    print(f"condensed: median {np.median(tc):.3f} s, max {np.max(tc):.3f} s per step "
          f"over {tc.size} states")
    if ipopt is not None:
        ti = np.array([r["ti"] for r in rows])
        ok = [r for r in rows if r["ri"].success and r["rc"].success]
        dF = max(abs(r["rc"].feed_tph - r["ri"].feed_tph) for r in ok) if ok else np.nan
        dobj = (max(abs(r["rc"].objective - r["ri"].objective) / max(1.0, abs(r["ri"].objective))
                    for r in ok) if ok else np.nan)
        print(f"FeedRateMPC: median {np.median(ti):.3f} s, max {np.max(ti):.3f} s per step; "
              f"ratio of medians {np.median(ti) / np.median(tc):.1f}, of maxima "
              f"{np.max(ti) / np.max(tc):.1f}")
        print(f"first moves: max |difference| {dF:.4f} t/h over {len(ok)} states where both "
              f"converged; max relative objective difference {dobj:.2e}")
    return rows


def compare_qp(loop, states, prime, solvers):
    ref = None
    for name in solvers:
        try:
            mpc = loop.build_mpc(controller="condensed", options={"qp_solver": name})
        except Exception as exc:  # noqa: BLE001 - report and go on with the next solver
            print(f"QP {name:8s}: build failed: {str(exc).splitlines()[-1][:120]}")
            continue
        solve(mpc, prime)
        ts, qs, its, F1, fails = [], [], [], [], 0
        for call in states:
            try:
                r, t = solve(mpc, call)
            except Exception as exc:  # noqa: BLE001
                fails += 1
                print(f"   {name}: {str(exc).splitlines()[0][:120]}")
                continue
            ts.append(t)
            qs += mpc.last_info["qp_s"]
            its.append(r.iterations)
            F1.append(r.feed_tph)
            fails += not r.success
        if not ts:
            print(f"QP {name:8s}: every solve failed")
            continue
        F1 = np.array(F1)
        if ref is None and len(F1) == len(states):
            ref = F1
        dF = np.max(np.abs(F1 - ref)) if ref is not None and len(F1) == len(ref) else np.nan
        print(f"QP {name:8s}: step median {np.median(ts):.3f} s max {np.max(ts):.3f} s | QP "
              f"median {1e3 * np.median(qs):.2f} ms max {1e3 * np.max(qs):.2f} ms | SQP "
              f"iterations median {np.median(its):.0f} max {np.max(its)} | failures {fails} | "
              f"max |dF1| vs first {dF:.4f} t/h", flush=True)


def closed_loops(loop, sc, skip_ipopt, rti):
    runs = [("condensed SQP", lambda: loop.build_mpc(controller="condensed"))]
    if rti:
        runs.append(("condensed RTI", lambda: loop.build_mpc(controller="condensed", options={"rti": True})))
    if not skip_ipopt:
        runs.append(("FeedRateMPC (IPOPT)", lambda: loop.build_mpc(controller="ipopt")))
    # the step counts say what the solve times are of: with unconverged or held steps they
    # are not times of converged solves (docs/mpc.md, "Every step accounted for")
    print("| controller | mean throughput (t/h) | violation time (h) | max filling viol. | "
          "max P80 viol. (mm) | soft samples | failures | unconverged applied | held | "
          "deadline | iterations median / max | solve median (s) | solve max (s) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, build in runs:
        mpc = build()
        t0 = time.perf_counter()
        res = loop.run("mpc", mpc)
        m = res.metrics
        st = np.array(res.solve_times_s) if res.solve_times_s else np.array([np.nan])
        print(f"| {name} | {m['mean_throughput_tph']:.2f} | {m['violation_time_h']:.3f} | "
              f"{m['max_violation']['filling']:.4f} | {m['max_violation']['p80_mm']:.4f} | "
              f"{m['soft_constraint_samples']} | {m['solver_failures']} | "
              f"{m['unconverged_applied']} | {m['held_moves']} | {m['deadline_overruns']} | "
              f"{m['iterations']['median']} / {m['iterations']['max']} | "
              f"{np.median(st):.3f} | {np.max(st):.3f} |  (wall {time.perf_counter() - t0:.0f} s)",
              flush=True)


#: The controllers --step-time can compare (CondensedOptions overrides; ``--variants``
#: picks them, the first is the reference of the moves' differences): "no linear start"
#: the options before the linearised first QP (``linear_start``: the defaults of the third
#: step-time session's start), "session start" the options at the start of the second one
#: (commit 1faca79: Newton to 1e-9, the residual in CasADi's virtual machine), "before
#: (866eb9e)" those before the first one, "today" the defaults, "today+jit" the defaults
#: with the residual compiled by gcc, the "tight" ones with ``tol_feed_tph`` 0.001 (where the
#: moves of a stopping rule converge to).
STEP_TIME_VARIANTS = {"no linear start": {"linear_start": False},
                      "session start": {"newton_tol": 1e-9, "linear_start": False},
                      "before (866eb9e)": {"jacobian_reuse": None, "carry_correction": False,
                                           "newton_tol": 1e-9, "linear_start": False},
                      "today": {}, "today+jit": {"jit": True},
                      "no linear start tight": {"linear_start": False, "tol_feed_tph": 1e-3},
                      "today tight": {"tol_feed_tph": 1e-3}}
#: the default --variants
DEFAULT_VARIANTS = "no linear start,today"


def record_loop(loop, sc):
    """The controller inputs of every sample of the scenario's loop (condensed controller)."""
    rec = Recorder(loop.build_mpc(controller="condensed"))
    loop.run("mpc", rec)
    return rec.calls


def _timed_steps(ctl, calls):
    """Each controller of ``ctl`` (name -> controller) over the calls, alternately state by
    state (order swapped every state): per controller a list of (move, outcome, wall s,
    Jacobians, residuals, CPU s of the process: less inflated than wall time when other jobs
    share the cores, the merit at the move)."""
    out = {name: [] for name in ctl}
    for i, (x, d, u_prev, kw) in enumerate(calls):
        names = list(ctl) if i % 2 == 0 else list(ctl)[::-1]
        for name in names:
            mpc = ctl[name]
            st0 = dict(mpc.predictor.stats)
            c0 = time.process_time()
            r, t = solve(mpc, (x, d, u_prev, kw))
            cpu = time.process_time() - c0
            st = mpc.predictor.stats
            out[name].append((r.feed_tph, r.outcome, t, st["jacobians"] - st0["jacobians"],
                              st["residuals"] - st0["residuals"], cpu, r.objective))
    return out


def _residual_ms(mpc, call):
    """CPU ms of one implicit-Euler residual evaluation at the first recorded state (the mean
    of 500): how fast the machine runs the model at the moment."""
    core, pr = mpc.predictor.core, mpc.predictor
    xs = np.asarray(call[0], dtype=float) / pr.xsc
    v = pr.plan(call[2][0], call[2][1])[0]
    w = core.initial_w(xs, v)
    c0 = time.process_time()
    for _ in range(500):
        core.residual(w, xs, v)
    return (time.process_time() - c0) / 500 * 1e3


def compare_step_time(loop, calls, tight=None, variants=DEFAULT_VARIANTS):
    """The step-time comparison (module docstring, 5.): one line per controller."""
    extra = {} if tight is None else {"tol_feed_tph": tight}
    names = [n.strip() for n in variants.split(",") if n.strip()]
    unknown = [n for n in names if n not in STEP_TIME_VARIANTS]
    if unknown or not names:
        raise SystemExit(f"--variants: unknown {unknown}; known: {list(STEP_TIME_VARIANTS)}")
    ctl = {}
    for name in names:
        t0 = time.perf_counter()
        ctl[name] = loop.build_mpc(controller="condensed",
                                   options={**STEP_TIME_VARIANTS[name], **extra})
        jit = ctl[name].predictor.core.jit_libraries
        print(f"  {name}: build {time.perf_counter() - t0:.1f} s"
              + "".join(f"; {r['function']} compiled by gcc in {r['compile_s']:.1f} s"
                        + (" (cached)" if r["cached"] else "") for r in jit), flush=True)
    for mpc in ctl.values():
        mpc.reset()                     # the loop's first step is cold
    load = os.getloadavg()[0]
    ref_ms = _residual_ms(next(iter(ctl.values())), calls[0])
    res = _timed_steps(ctl, calls)
    ref = next(iter(res))
    print(f"step time over {len(calls)} states of the loop (tol_feed_tph "
          f"{tight if tight is not None else 'default'}; load average at the start {load:.2f}; "
          f"one step residual {ref_ms:.3f} ms CPU, a yardstick of the machine's speed):")
    for name, rows in res.items():
        conv = [r for r in rows if r[1].status == "converged"]
        t = np.array([r[2] for r in conv]) if conv else np.array([np.nan])
        cpu = np.array([r[5] for r in conv]) if conv else np.array([np.nan])
        its = np.array([r[1].iterations for r in conv], dtype=int)
        both = [(a, b) for a, b in zip(rows, res[ref])
                if a[1].status == "converged" and b[1].status == "converged"]
        dF = max(abs(a[0] - b[0]) for a, b in both) if both else np.nan
        dphi = max(abs(a[6] - b[6]) for a, b in both) if both else np.nan
        print(f"  {name:18s}: {len(conv)}/{len(rows)} converged; converged steps p50 "
              f"{np.median(t):.3f} s, p95 {np.percentile(t, 95):.3f} s, max {np.max(t):.3f} s "
              f"(CPU {np.median(cpu):.3f} / {np.percentile(cpu, 95):.3f} / {np.max(cpu):.3f} s); "
              f"SQP iterations median {np.median(its):.0f}, max {its.max()}, total "
              f"{its.sum()} (steps of 1/2/3/4/5+ iterations: "
              f"{'/'.join(str(int(np.sum(its == k))) for k in (1, 2, 3, 4))}/"
              f"{int(np.sum(its >= 5))}); Jacobians {sum(r[3] for r in rows)}, residuals "
              f"{sum(r[4] for r in rows)}; first moves vs {ref}: max |dF1| {dF:.2g} t/h, "
              f"merits max |dphi| {dphi:.2g}", flush=True)
    return res


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("config", nargs="?", default="examples/lkab_ka2.toml")
    ap.add_argument("--scenario", default="silicate_ramp")
    ap.add_argument("--states", type=int, default=12)
    ap.add_argument("--start-h", type=float, default=1.0)
    ap.add_argument("--every", type=int, default=1)
    ap.add_argument("--qp", default="", help="comma list of QP solvers to compare "
                    f"({','.join(QP_SOLVER_OPTIONS)})")
    ap.add_argument("--skip-ipopt", action="store_true")
    ap.add_argument("--skip-states", action="store_true", help="no state-by-state comparison")
    ap.add_argument("--closed-loop", action="store_true")
    ap.add_argument("--rti", action="store_true")
    ap.add_argument("--step-time", action="store_true",
                    help="step time over every state of the loop, against the former path")
    ap.add_argument("--tight", type=float, help="--step-time also with this tol_feed_tph")
    ap.add_argument("--variants", default=DEFAULT_VARIANTS,
                    help="--step-time: comma list of controllers, the first the reference "
                    f"({', '.join(STEP_TIME_VARIANTS)})")
    ap.add_argument("--hours", type=float, help="closed-loop length (default: the scenario's)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a scenario field, e.g. --set p80_max_mm=1.1 (repeatable)")
    a = ap.parse_args(argv)
    plant = MillModel(load_config(a.config))
    overrides = {}
    for item in a.set:
        key, _, value = item.partition("=")
        for kind in (int, float, str):
            try:
                overrides[key] = kind(value)
                break
            except ValueError:
                continue
    sc = load_scenario(a.scenario, **overrides)
    loop = ClosedLoop(plant, sc)
    print(f"{plant.config.name}: {plant.layout.state.size} states; scenario {sc.name}, sample "
          f"{sc.sample_min} min, horizon {sc.horizon_min} min; max filling "
          f"{sc.max_filling - sc.mpc_backoff_filling:.3f} (backed off), P80 <= {sc.p80_max_mm} mm "
          f"as passing >= {0.8 + sc.mpc_backoff_p80_passing:.2f}", flush=True)
    if not a.skip_states or a.qp:
        t0 = time.perf_counter()
        states, prime = record_states(loop, sc, a.states, a.start_h, a.every)
        print(f"recorded {len(states)} controller inputs from {a.start_h} h every {a.every} "
              f"sample(s) ({time.perf_counter() - t0:.0f} s)", flush=True)
        if not a.skip_states:
            compare(loop, states, prime, a.skip_ipopt)
        if a.qp:
            compare_qp(loop, states, prime, [s for s in a.qp.split(",") if s])
    if a.step_time:
        t0 = time.perf_counter()
        calls = record_loop(loop, sc)
        print(f"recorded the controller inputs of {len(calls)} samples "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)
        compare_step_time(loop, calls, variants=a.variants)
        if a.tight is not None:
            compare_step_time(loop, calls, a.tight, variants=a.variants)
    if a.closed_loop:
        if a.hours:
            loop.sc = sc.with_(hours=a.hours)
        closed_loops(loop, loop.sc, a.skip_ipopt, a.rti)


if __name__ == "__main__":
    main()
