"""Benchmark: the moving-horizon estimator (estimation.mhe) against the EKF (estimation.kalman)
on one recorded measurement sequence.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_mhe.py [CONFIG] [--samples 30]
        [--horizon 6] [--substeps 2] [--max-iter 3] [--scenario silicate_ramp]
        [--ramp-start-h 0.5] [--ramp-end-h 2.5] [--feed-step 0.05] [--feed-period 6]
        [--seed 6] [--noise 1] [--feed-from STUDY.json] [--no-ekf] [--json PATH]
        [--mhe-options JSON]

1. Records the plant (the config's full model, IDAS as in ocp.closed_loop): from the
   scenario's initial steady state (feed feed0, share share_start), ``--samples`` samples of
   ``sample_min``; the true hard share ramps from share_start to share_end between
   ``--ramp-start-h`` and ``--ramp-end-h`` (unmeasured: the planned share stays at
   share_start); the feed is square-waved +-``--feed-step`` (fraction of feed0) every
   ``--feed-period`` samples (excitation in place of the MPC's moves); or, with
   ``--feed-from``, the feed sequence of a closed-loop run (``gtmms mpc --json``) replayed
   with that run's scenario and seed, which reproduces the run's plant and measurement
   noise as the closed loop drew them (the estimators see the MPC's moves, open loop).
   Measurements = true power, weight, P80 + Gaussian noise with the scenario's sigmas times
   ``--noise`` (seed ``--seed``).
2. Builds the EKF and the MHE (the closed loop's settings: the estimator model is the plant
   model, prior = the initial steady state, d0 = 0, ``--horizon`` samples) and runs both on
   the same sequence (first measurement by ``update`` at the prior's time, then ``step``).
3. Prints build time (the MHE's also on a fresh MillModel, whose structured Jacobian it then
   builds first), update time (median, max; wall, and the process's CPU time, less inflated
   when other jobs share the cores), Gauss-Newton iterations, the MHE's implicit-Euler
   Jacobians and residuals evaluated over the run, and the estimate
   error against the plant's true state: total hold-up (t), hold-up of the hard component
   (t), share (fraction); RMS and max over all samples and over the last half.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import numpy as np  # noqa: E402

from gtmms_casadi.config import load_config  # noqa: E402
from gtmms_casadi.mill import MillModel  # noqa: E402
from gtmms_casadi.simulation import Simulator  # noqa: E402
from gtmms_casadi.steady_state import SteadyStateSolver  # noqa: E402
from estimation.kalman import ExtendedKalmanFilter, measurement_function, share_inputs  # noqa: E402
from estimation.mhe import MovingHorizonEstimator  # noqa: E402
from ocp.closed_loop import load_scenario  # noqa: E402


def record(model, sc, samples, feed_step, feed_period, seed, noise=1.0, feeds=None):
    """The plant's true states and noisy measurements (see the module docstring); ``feeds``:
    the feed rate of every sample (replayed) instead of the square wave."""
    comp = sc.component or model.components[-1]
    u_of = share_inputs(model, comp)
    p = model.parameter_values()
    feed0 = model.config.feed["rate_tph"] if sc.feed0_tph is None else sc.feed0_tph
    x = SteadyStateSolver(model).solve(np.array(u_of(feed0, sc.share_start).full()).ravel()).x
    sim = Simulator(model, {"abstol": 1e-7, "reltol": 1e-7})
    h = measurement_function(model, p)
    rng = np.random.default_rng(seed)
    sig = np.array([sc.sigmas[k] for k in ("power_kw", "weight_t", "p80_mm")])
    dt = sc.sample_min / 60.0
    rec = {"t_h": [], "x": [], "share": [], "feed": [], "y": [], "y_true": [], "dt": dt,
           "planned": sc.share_start, "x0": x.copy(), "component": comp}
    feed = feed0
    for k in range(samples + 1):
        t = k * dt
        share = sc.share_at(t)
        # measurement at t (of the state reached with the previous sample's inputs)
        u_meas = np.array(u_of(feed, share).full()).ravel()
        y = np.array(h(x, u_meas).full()).ravel()
        rec["t_h"].append(t)
        rec["x"].append(x.copy())
        rec["share"].append(share)
        rec["feed"].append(feed)           # the feed applied during the sample ending at t
        rec["y_true"].append(y)
        rec["y"].append(y + noise * sig * rng.standard_normal(3))
        if k == samples:
            break
        if feeds is not None:
            feed = float(feeds[k + 1])
        else:
            feed = feed0 * (1.0 + feed_step * (1 if (k // feed_period) % 2 == 0 else -1))
        x, _ = sim.step(x, np.array(u_of(feed, share).full()).ravel(), p, dt, t_h=t)
    return rec


def run_estimator(est, rec):
    """First measurement by update (the prior's time), then one step per sample."""
    planned = rec["planned"]
    xs, ds, ts, cpu, its, ok = [], [], [], [], [], []
    stats = getattr(getattr(est, "stepper", None), "stats", None)
    s0 = dict(stats) if stats is not None else {}
    est.update(rec["y"][0], rec["feed"][0], planned)
    xs.append(est.x.copy())
    ds.append(est.d)
    for k in range(1, len(rec["y"])):
        c0 = time.process_time()
        es = est.step(rec["y"][k], rec["feed"][k], planned)
        cpu.append(time.process_time() - c0)
        xs.append(es.x.copy())
        ds.append(es.d)
        ts.append(es.update_s)
        its.append(es.extra.get("iterations", 0))
        ok.append(es.extra.get("success", True))
    # the implicit-Euler core's counts over the run (the MHE's; none for the EKF)
    counts = ({k: stats[k] - s0.get(k, 0) for k in ("jacobians", "residuals",
                                                     "newton_iterations")}
              if stats is not None else {})
    return {"x": xs, "d": ds, "update_s": ts, "cpu_s": cpu, "iterations": its, "success": ok,
            "counts": counts}


def errors(model, rec, run, hard):
    L = model.layout
    ci = L.component_index(hard)
    tot = np.array([L.holdup_array(x).sum() - L.holdup_array(xt).sum()
                    for x, xt in zip(run["x"], rec["x"])])
    comp = np.array([L.holdup_array(x)[ci].sum() - L.holdup_array(xt)[ci].sum()
                     for x, xt in zip(run["x"], rec["x"])])
    share = np.array([rec["planned"] + d - s for d, s in zip(run["d"], rec["share"])])
    half = len(share) // 2

    def st(a):
        return {"rms": float(np.sqrt(np.mean(a ** 2))), "max": float(np.max(np.abs(a))),
                "rms_last_half": float(np.sqrt(np.mean(a[half:] ** 2))),
                "max_last_half": float(np.max(np.abs(a[half:])))}

    return {"holdup_total_t": st(tot), f"holdup_{hard}_t": st(comp), "share": st(share),
            "trace": {"holdup_total_t": tot.tolist(), "share": share.tolist()}}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config", nargs="?", default="examples/lkab_ka2.toml")
    ap.add_argument("--scenario", default="silicate_ramp")
    ap.add_argument("--samples", type=int, default=30)
    ap.add_argument("--horizon", type=int, default=6)
    ap.add_argument("--substeps", type=int, default=None)
    ap.add_argument("--max-iter", type=int, default=None)
    ap.add_argument("--mhe-options", default=None, metavar="JSON",
                    help='MHEOptions fields, e.g. \'{"jacobian_reuse": 0.01}\'')
    ap.add_argument("--ramp-start-h", type=float, default=0.5)
    ap.add_argument("--ramp-end-h", type=float, default=2.5)
    ap.add_argument("--feed-step", type=float, default=0.05)
    ap.add_argument("--feed-period", type=int, default=6)
    ap.add_argument("--seed", type=int, default=6)
    ap.add_argument("--feed-from", metavar="JSON", default=None,
                    help="replay the feed of a closed-loop run (gtmms mpc --json), with that "
                         "run's scenario ramp (the MPC's moves, open loop)")
    ap.add_argument("--noise", type=float, default=1.0,
                    help="measurement noise, multiple of the scenario's sigmas (0: noise-free)")
    ap.add_argument("--no-ekf", action="store_true")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)

    model = MillModel(load_config(a.config))
    feeds = None
    if a.feed_from:
        with open(a.feed_from) as fh:
            study = json.load(fh)
        run = next(name for name in study["trends"] if name.startswith("MPC"))
        feeds = study["trends"][run]["feed_tph"]
        sc = load_scenario(a.scenario).with_(**{k: v for k, v in study["scenario"].items()
                                                 if k != "name"})
        a.samples = min(a.samples, len(feeds) - 1)
        a.seed = sc.seed
        how = f"feed of {run} replayed from {a.feed_from}"
    else:
        sc = load_scenario(a.scenario, ramp_start_h=a.ramp_start_h, ramp_end_h=a.ramp_end_h,
                           seed=a.seed)
        how = f"feed +-{100 * a.feed_step:.0f} % every {a.feed_period} samples"
    t0 = time.perf_counter()
    rec = record(model, sc, a.samples, a.feed_step, a.feed_period, a.seed, a.noise, feeds)
    print(f"{model.config.name}: {model.layout.state.size} states; recorded {a.samples} samples "
          f"of {sc.sample_min} min (share {sc.share_start} -> {sc.share_end} over "
          f"{sc.ramp_start_h}-{sc.ramp_end_h} h, {how}) in {time.perf_counter() - t0:.1f} s",
          flush=True)
    kw = dict(component=rec["component"], sigmas=sc.sigmas)
    # the builds below find the model's structured Jacobian (MillModel.dae_jacobian) built
    # (by the steady state; in the closed loop also the MPC's): the MHE's cold build, on a
    # fresh MillModel, includes it
    fresh = MillModel(load_config(a.config))
    t0 = time.perf_counter()
    MovingHorizonEstimator(fresh, rec["x0"], 0.0, rec["dt"], horizon_samples=a.horizon, **kw)
    print(f"MHE build on a fresh MillModel (with its first dae_jacobian): "
          f"{time.perf_counter() - t0:.2f} s")
    out = {"config": model.config.name, "states": model.layout.state.size,
           "samples": a.samples, "horizon": a.horizon, "estimators": {}}
    runs = []
    if not a.no_ekf:
        t0 = time.perf_counter()
        ekf = ExtendedKalmanFilter(model, rec["x0"], 0.0, rec["dt"], **kw)
        runs.append(("EKF", ekf, time.perf_counter() - t0))
    opts = {}
    if a.substeps is not None:
        opts["substeps"] = a.substeps
    if a.max_iter is not None:
        opts["max_iter"] = a.max_iter
    if a.mhe_options:
        opts.update(json.loads(a.mhe_options))
    t0 = time.perf_counter()
    mhe = MovingHorizonEstimator(model, rec["x0"], 0.0, rec["dt"], horizon_samples=a.horizon,
                                 options=opts, **kw)
    runs.append((f"MHE (N={a.horizon})", mhe, time.perf_counter() - t0))
    print(f"| estimator | build (s) | update median (s) | update max (s) | CPU median / max "
          f"(s) | GN iterations (median/max) | Jacobians / residuals | hold-up total err RMS "
          f"/ max (t) | {rec['component']} hold-up err RMS / max (t) | share err RMS / max | "
          f"share err RMS, last half | failures |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, est, build in runs:
        r = run_estimator(est, rec)
        e = errors(model, rec, r, rec["component"])
        ts = np.array(r["update_s"])
        it = np.array(r["iterations"])
        fails = int(np.sum(~np.array(r["success"], dtype=bool)))
        ec = e[f"holdup_{rec['component']}_t"]
        cpu = np.array(r["cpu_s"])
        c = r["counts"]
        counts = f"{c['jacobians']} / {c['residuals']}" if c else "-"
        print(f"| {name} | {build:.2f} | {np.median(ts):.3f} | {np.max(ts):.3f} | "
              f"{np.median(cpu):.3f} / {np.max(cpu):.3f} | "
              f"{np.median(it):.0f}/{np.max(it)} | {counts} | "
              f"{e['holdup_total_t']['rms']:.2f} / {e['holdup_total_t']['max']:.2f} | "
              f"{ec['rms']:.2f} / {ec['max']:.2f} | "
              f"{e['share']['rms']:.4f} / {e['share']['max']:.4f} | "
              f"{e['share']['rms_last_half']:.4f} | {fails} |", flush=True)
        out["estimators"][name] = {"build_s": build, "update_s": r["update_s"],
                                   "update_median_s": float(np.median(ts)),
                                   "update_max_s": float(np.max(ts)),
                                   "cpu_s": r["cpu_s"], "counts": r["counts"],
                                   "iterations": r["iterations"], "failures": fails,
                                   "errors": e, "d": r["d"]}
    out["true_share"] = rec["share"]
    out["mhe"] = mhe.describe()
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(out, fh, indent=1, default=float)
        print(f"written {a.json}")


if __name__ == "__main__":
    main()
