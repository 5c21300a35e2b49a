"""The closed-loop study over several noise draws: what holds beyond one seed.

    OPENBLAS_NUM_THREADS=1 python benchmarks/mpc_seeds.py [CONFIG] [--scenario NAME|FILE]
        [--seeds 1,2,3,4] [--hours H] [--variants scenario,nominal,...]
        [--baselines pi,pi_meeting_limits|none] [--json OUT.json]
    python benchmarks/mpc_seeds.py [CONFIG] --scenario NAME|FILE --combine A.json,B.json

Per seed, the baselines (the plain PI and the PI meeting the limits,
:meth:`ocp.closed_loop.ClosedLoop.pi_meeting_limits`) are run once, and then the MPC+EKF once
per *variant*: the scenario with some keys changed (:data:`VARIANTS`), so that what each part
of the controller buys is measured on the same noise draws.  Prints, per controller, the mean
and the worst over the seeds of the mean throughput and of the violation time, and how many
seeds met every limit; then each MPC variant's margin over the best PI that meets the limits,
seed by seed, and whether it met every limit and beat that PI on every seed.

With the PI meeting the limits among the baselines, also the best PI that meets the limits
on every seed with one tuning (:func:`one_pi_for_every_seed`: the largest of the seeds' own
back-offs, raised by the search's tolerance until every seed meets every limit), as an
operator would set it without knowing the draw: each MPC variant's mean over the seeds is
compared with that PI's mean (issue 21 item 4).  The per-seed PI is searched on its own
noise draw, which no operator can do: it bounds the PI from above.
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
from ocp.closed_loop import ClosedLoop, run_study  # noqa: E402
from ocp.scenario import resolve_scenario  # noqa: E402

#: The hardness study's paired tree over share and hardness (examples/scenarios/
#: hardness_ramp.toml before session 9).
_TREE = {"robust_share_offsets": [-0.04, 0.0, 0.04],
         "robust_hardness_offsets": [-0.03, 0.0, 0.03], "robust_tree": "paired"}

#: Named MPC variants: scenario keys changed from the scenario's own ("scenario": none).
#: Each states the keys it measures, so that it means the same whatever the file ships.
VARIANTS = {
    "scenario": {},
    # the nominal controller: no tree, the EKF without a hardness state (the rule on the
    # filtered covariance, as measured before session 9)
    "nominal": {"robust_share_offsets": None, "robust_hardness_offsets": None,
                "ekf_hardness_noise": 0.0, "backoff_covariance": "filtered"},
    # the nominal controller with the hand-tuned back-offs of silicate_ramp
    "nominal-fixed": {"robust_share_offsets": None, "robust_hardness_offsets": None,
                      "ekf_hardness_noise": 0.0, "backoff_rule": "fixed",
                      "mpc_backoff_filling": 0.01, "mpc_backoff_p80_passing": 0.01},
    # a tree over the share only (filtered covariance)
    "share-tree": {"robust_share_offsets": [-0.04, 0.0, 0.04],
                   "robust_hardness_offsets": None, "robust_tree": "product",
                   "ekf_hardness_noise": 0.0, "backoff_covariance": "filtered"},
    # the paired tree over share and hardness, the EKF without a hardness state (the tree
    # centred on 1; filtered covariance)
    "tree": {**_TREE, "ekf_hardness_noise": 0.0, "backoff_covariance": "filtered"},
    # the paired tree with the EKF's hardness estimate, the rule on the filtered covariance:
    # hardness_ramp.toml as shipped before session 9
    "tree-ekf-hardness": {**_TREE, "ekf_hardness_noise": 0.05,
                          "backoff_covariance": "filtered"},
    # the nominal controller acting on the EKF's hardness estimate (filtered covariance)
    "nominal-ekf-hardness": {"robust_share_offsets": None, "robust_hardness_offsets": None,
                             "ekf_hardness_noise": 0.05, "backoff_covariance": "filtered"},
    # the session-8 controller with the EKF's P80 output bias (docs/mpc.md: tried on the
    # hardness study, seeds 4 and 6)
    "p80-bias": {**_TREE, "ekf_hardness_noise": 0.05, "backoff_covariance": "filtered",
                 "ekf_p80_bias_noise": 0.05},
    # the session-8 controller with less hold-up process noise in the EKF
    "ekf-state-0.02": {**_TREE, "ekf_hardness_noise": 0.05, "backoff_covariance": "filtered",
                       "ekf_state_noise": 0.02},
    # the paired tree, the rule on the one-sample-ahead P_k+1|k
    "predicted": {**_TREE, "ekf_hardness_noise": 0.05, "backoff_covariance": "predicted",
                  "robust_offsets_rule": "fixed"},
    # the paired tree sized by the EKF (+-z sigma of share and hardness), the rule on P_k|k
    "spread": {**_TREE, "ekf_hardness_noise": 0.05, "backoff_covariance": "filtered",
               "robust_offsets_rule": "covariance"},
    # both from the one-sample-ahead prediction
    "predicted-spread": {**_TREE, "ekf_hardness_noise": 0.05,
                         "backoff_covariance": "predicted",
                         "robust_offsets_rule": "covariance"},
    # the tree, P_k+1|k, less hold-up process noise in the EKF
    "predicted-state-0.02": {**_TREE, "ekf_hardness_noise": 0.05,
                             "backoff_covariance": "predicted", "ekf_state_noise": 0.02},
    # no tree: the nominal controller on the EKF's hardness estimate, the rule on P_k+1|k
    "nominal-predicted": {"robust_share_offsets": None, "robust_hardness_offsets": None,
                          "ekf_hardness_noise": 0.05, "backoff_covariance": "predicted",
                          "robust_offsets_rule": "fixed"},
    # as nominal-predicted, the EKF without the hardness state (hardness_ramp.toml as
    # shipped since session 9)
    "nominal-predicted-no-hardness": {"robust_share_offsets": None,
                                      "robust_hardness_offsets": None,
                                      "ekf_hardness_noise": 0.0,
                                      "backoff_covariance": "predicted",
                                      "robust_offsets_rule": "fixed"},
    # the shipped hardness_ramp controller acting on the EKF's share estimate unfiltered
    # (the estimate the rule's covariance describes)
    "nominal-predicted-unfiltered": {"robust_share_offsets": None,
                                     "robust_hardness_offsets": None,
                                     "ekf_hardness_noise": 0.0,
                                     "backoff_covariance": "predicted",
                                     "robust_offsets_rule": "fixed",
                                     "disturbance_filter_min": 0.0},
    # any scenario: no fixed back-off, the covariance rule on P_k+1|k (the coarse-model
    # study, issue 21 item 5)
    "rule-predicted": {"backoff_rule": "covariance", "backoff_covariance": "predicted",
                       "mpc_backoff_filling": 0.0, "mpc_backoff_p80_passing": 0.0},
}

#: Trends summarised per MPC run in the JSON (median over the samples after the first).
SUMMARY_TRENDS = ("backoff_filling", "backoff_passing", "tree_share_spread",
                  "tree_hardness_spread")


def _trend_summary(tr: dict) -> dict:
    """Medians (after the first sample) of the covariance rule's tightening (filling,
    passing) and of the tree's spread (share, relative hardness)."""
    out = {}
    for k in SUMMARY_TRENDS:
        v = np.asarray(tr.get(k, [])[1:], dtype=float)
        v = v[np.isfinite(v)]
        out[f"median_{k}"] = float(np.median(v)) if v.size else None
    return out


def _seed_line(seed, wall, metrics) -> str:
    return f"seed {seed}: {wall:.0f} s; " + "; ".join(
        f"{n} {m['mean_throughput_tph']:.1f} t/h, {m['violation_time_h']:.2f} h"
        + (f" ({m['unconverged_applied']} unconverged applied, {m['held_moves']} held)"
           if "held_moves" in m and n.startswith("MPC") else "")
        for n, m in metrics.items())


def _table(rows: dict, title: str):
    print(f"\n{title}")
    print("| controller | mean t/h (mean over seeds) | worst t/h | violation h (mean) "
          "| worst violation h | seeds meeting limits |")
    print("|---|---|---|---|---|---|")
    for name, rs in rows.items():
        f = np.array([r["mean_throughput_tph"] for r in rs])
        v = np.array([r["violation_time_h"] for r in rs])
        ok = sum(r["meets_limits"] for r in rs)
        print(f"| {name} | {f.mean():.1f} | {f.min():.1f} | {v.mean():.2f} | {v.max():.2f} "
              f"| {ok} of {len(rs)} |")


def _margins(rows: dict, seeds: list) -> dict:
    """Each MPC variant's margin (%) over the PI meeting limits, seed by seed (None where
    that PI found no set-point)."""
    fair = {r["seed"]: r["mean_throughput_tph"] for r in rows.get("PI meeting limits", [])}
    out = {}
    for name, rs in rows.items():
        if not name.startswith("MPC"):
            continue
        out[name] = [None if r["seed"] not in fair else
                     100 * (r["mean_throughput_tph"] / fair[r["seed"]] - 1) for r in rs]
    return out


#: Name of the one-tuning PI baseline in the tables.
ONE_PI = "PI meeting limits on every seed (one back-off)"
#: Step (filling) by which its back-off is raised while a seed still violates a limit: the
#: per-seed search's tolerance (ClosedLoop.pi_meeting_limits).
ONE_PI_STEP = 0.0025


def one_pi_for_every_seed(plant, scenarios: dict, backoffs: dict) -> tuple[float, dict]:
    """(back-off, {seed: PI run metrics}) of the best PI with one weight set-point for every
    seed: from the largest per-seed back-off (``backoffs``, the per-seed searches'), raised
    by ONE_PI_STEP until the PI meets every limit on every seed (the filling's set-point
    stays above 0.10)."""
    backoff = max(backoffs.values())
    while True:
        runs = {seed: ClosedLoop(plant, sc).run("pi", pi_backoff=backoff).metrics
                for seed, sc in scenarios.items()}
        if all(m["meets_limits"] for m in runs.values()):
            return backoff, runs
        nxt = backoff + ONE_PI_STEP
        if next(iter(scenarios.values())).max_filling - nxt < 0.10:
            return backoff, runs
        backoff = nxt


def _one_pi_report(plant, scenarios, backoffs, rows) -> dict | None:
    """Runs :func:`one_pi_for_every_seed`, adds its rows and prints each MPC variant's mean
    over the seeds against it; the summary for the JSON (None without the searches)."""
    if not backoffs or len(backoffs) != len(scenarios):
        return None
    backoff, runs = one_pi_for_every_seed(plant, scenarios, backoffs)
    rows[ONE_PI] = [{"seed": seed, **m} for seed, m in runs.items()]
    pi_mean = float(np.mean([m["mean_throughput_tph"] for m in runs.values()]))
    pi_ok = all(m["meets_limits"] for m in runs.values())
    print(f"{ONE_PI}: back-off {backoff:.4f} (the seeds' own: "
          + ", ".join(f"{b:.4f}" for b in backoffs.values())
          + f"), {pi_mean:.1f} t/h mean over the seeds, meets every limit on every seed: "
          f"{'yes' if pi_ok else 'no'}")
    out = {"backoff_filling": backoff, "mean_throughput_tph": pi_mean,
           "meets_limits_on_every_seed": pi_ok, "mpc": {}}
    for name, rs in rows.items():
        if not name.startswith("MPC"):
            continue
        mean = float(np.mean([r["mean_throughput_tph"] for r in rs]))
        ok = all(r["meets_limits"] for r in rs)
        print(f"{name}: {mean:.1f} t/h mean over the seeds, {100 * (mean / pi_mean - 1):+.2f} % "
              f"against {ONE_PI}; zero violation on every seed: {'yes' if ok else 'no'}")
        out["mpc"][name] = {"mean_throughput_tph": mean, "margin_percent":
                            100 * (mean / pi_mean - 1), "zero_violation_every_seed": ok}
    return out


def _run_seeds(plant, args, seeds, variants, baselines):
    """(rows by controller, scenarios by seed, the per-seed PI back-offs) of the study."""
    rows: dict[str, list[dict]] = {}
    scenarios, backoffs = {}, {}
    for seed in seeds:
        t0 = time.perf_counter()
        sc = resolve_scenario(args.scenario, plant.config, hours=args.hours)
        sc = scenarios[seed] = sc.with_(seed=seed)
        metrics = {}
        if baselines:
            study = run_study(plant, sc, controllers=baselines)
            metrics.update(study["metrics"])
            found = (study.get("pi_search") or {}).get("backoff_filling")
            if found is not None:
                backoffs[seed] = float(found)
        for v in variants:
            st = run_study(plant, sc.with_(**VARIANTS[v]), controllers=("mpc",))
            metrics[f"MPC+EKF [{v}]"] = {**st["metrics"]["MPC+EKF"],
                                         **_trend_summary(st["trends"]["MPC+EKF"])}
        for name, m in metrics.items():
            rows.setdefault(name, []).append({"seed": seed, **m})
        print(_seed_line(seed, time.perf_counter() - t0, metrics), flush=True)
    return rows, scenarios, backoffs


def _combined(plant, args, paths):
    """(rows, scenarios, back-offs, seeds, variants) of earlier runs' JSON files (--combine):
    the same scenario, disjoint seeds (the rows of the one-tuning PI are recomputed)."""
    rows, backoffs, seeds, variants = {}, {}, [], {}
    for path in paths:
        with open(path) as fh:
            d = json.load(fh)
        if d["scenario"] != args.scenario:
            raise SystemExit(f"--combine: {path} is scenario {d['scenario']!r}, not "
                             f"{args.scenario!r}")
        seeds += d["seeds"]
        variants.update(d["variants"])
        backoffs.update({int(k): float(v) for k, v in d.get("pi_backoff_by_seed", {}).items()})
        for name, rs in d["runs"].items():
            if name != ONE_PI:
                rows.setdefault(name, []).extend(rs)
    if len(set(seeds)) != len(seeds):
        raise SystemExit(f"--combine: a seed appears twice ({sorted(seeds)})")
    base = resolve_scenario(args.scenario, plant.config, hours=args.hours)
    return rows, {s: base.with_(seed=s) for s in seeds}, backoffs, seeds, variants


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config", nargs="?", default="examples/lkab_ka2.toml")
    ap.add_argument("--scenario", default="silicate_ramp")
    ap.add_argument("--seeds", default="1,2,3,4")
    ap.add_argument("--hours", type=float)
    ap.add_argument("--variants", default="scenario",
                    help=f"comma-separated MPC variants, of {sorted(VARIANTS)}")
    ap.add_argument("--baselines", default="pi,pi_meeting_limits")
    ap.add_argument("--combine", help="comma-separated --json files of runs on other seeds "
                    "(the same scenario): their rows together, and the one-tuning PI over "
                    "all their seeds; no MPC run")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    plant = MillModel(load_config(args.config))
    if args.combine:
        rows, scenarios, backoffs, seeds, variant_keys = _combined(
            plant, args, [p for p in args.combine.split(",") if p.strip()])
        baselines = ("pi_meeting_limits",) if backoffs else ()
    else:
        seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
        variants = [v.strip() for v in args.variants.split(",") if v.strip()]
        unknown = [v for v in variants if v not in VARIANTS]
        if unknown:
            ap.error(f"--variants: unknown {unknown}; choose from {sorted(VARIANTS)}")
        baselines = () if args.baselines == "none" else tuple(args.baselines.split(","))
        variant_keys = {v: VARIANTS[v] for v in variants}
        rows, scenarios, backoffs = _run_seeds(plant, args, seeds, variants, baselines)
    one_pi = _one_pi_report(plant, scenarios, backoffs, rows) \
        if "pi_meeting_limits" in baselines else None
    _table(rows, f"{args.scenario}, seeds {seeds}")
    margins = _margins(rows, seeds)
    for name, ms in margins.items():
        ok = all(r["meets_limits"] for r in rows[name])
        beats = all(m is not None and m > 0 for m in ms)
        print(f"{name} over the PI meeting limits, by seed: " + ", ".join(
            "none" if m is None else f"{m:+.2f} %" for m in ms)
            + f"; zero violation on every seed: {'yes' if ok else 'no'}; beats it on every "
              f"seed: {'yes' if beats else 'no'}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"scenario": args.scenario, "seeds": seeds, "variants": variant_keys,
                       "runs": rows, "pi_backoff_by_seed": backoffs,
                       "mpc_margin_percent": margins, "one_pi_for_every_seed": one_pi},
                      fh, indent=2, default=float)
    return 0


if __name__ == "__main__":
    sys.exit(main())
