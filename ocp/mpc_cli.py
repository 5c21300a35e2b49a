"""``gtmms mpc CONFIG ...``: the closed-loop study (MPC + estimator against the PI baselines).

Registered by :func:`gtmms_casadi.cli.build_parser` (it imports this module and calls
:func:`register`).  Exit codes as the rest of the CLI: 2 bad input, 3 solver failure - here
also when any MPC move was held (a step failed or was not allowed to be applied) or an
estimator window failed.  Unconverged steps that were applied (real-time iterations, or
with ``--apply-unconverged`` SQPs cut by ``--deadline-s``, ``max_iter`` or a failed line
search) give a warning line on stderr with the counts (exit 0 if nothing was held).
"""

from __future__ import annotations

from pathlib import Path

#: The MHE window (samples) of ``--estimator mhe`` without ``--mhe-horizon`` (the same as
#: ``ocp.closed_loop.run_study``'s; not imported from there: the parser is built at start-up).
MHE_HORIZON_DEFAULT = 6


def _table(study: dict) -> str:
    rows = ["| controller | mean throughput (t/h) | specific energy (kWh/t) | meets limits "
            "| violation time (h) | max filling viol. | max P80 viol. (mm) | P80 RMS dev. (mm) "
            "| feed movement (t/h) | steps unconverged applied | moves held "
            "| deadline overruns |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, m in study["metrics"].items():
        mv = m["max_violation"]
        mpc = name.startswith("MPC")
        counts = (f"{m.get('unconverged_applied', 0)} | {m.get('held_moves', 0)} | "
                  f"{m.get('deadline_overruns', 0)}" if mpc else "- | - | -")
        rows.append(f"| {name} | {m['mean_throughput_tph']:.1f} | "
                    f"{m['mean_specific_energy_kwh_t']:.2f} | "
                    f"{'yes' if m['meets_limits'] else 'no'} | {m['violation_time_h']:.2f} "
                    f"| {mv['filling']:.4f} | {mv['p80_mm']:.3f} | "
                    f"{m['p80_rms_deviation_mm']:.3f} | {m['feed_movement_tph']:.0f} | "
                    f"{counts} |")
    for name, m in study["metrics"].items():
        if "tracking" in m:
            t = m["tracking"]
            rows.append(f"  {name} tracks {t['output']} at {t['setpoint']:g}: RMS error "
                        f"{t['rms_error']:.4g}, mean error {t['mean_error']:+.4g}")
    return "\n".join(rows)


def mpc_options(args) -> dict:
    """The controller's options from ``--deadline-s`` and ``--apply-unconverged``
    (InputError naming the option on a bad value)."""
    from gtmms_casadi.errors import InputError

    opts = {"accept_unconverged": bool(args.apply_unconverged)}
    if args.deadline_s is not None:
        d = args.deadline_s
        if not (d > 0 and d < float("inf")):
            raise InputError(f"--deadline-s: the MPC step's wall-time deadline must be a "
                             f"finite number of seconds > 0, got {d}")
        opts["time_limit_s"] = float(d)
    return opts


def _report_steps(study: dict) -> int:
    """The warning (unconverged steps applied) and error (moves held, failed solves) lines
    on stderr; the exit code (3 when a move was held or a solve failed, else 0)."""
    import sys

    applied = {n: m.get("unconverged_applied", 0) for n, m in study["metrics"].items()}
    est = {n: m.get("estimator_unconverged_applied", 0) for n, m in study["metrics"].items()}
    if any(applied.values()) or any(est.values()):
        parts = []
        for n, m in study["metrics"].items():
            if applied[n] or est[n]:
                counts = m.get("step_status_counts", {})
                detail = ", ".join(f"{k} {v}" for k, v in counts.items() if k != "converged")
                parts.append(f"{n}: {applied[n]} of {m.get('steps', 0)} MPC steps"
                             + (f" ({detail})" if detail else "")
                             + (f", {est[n]} estimator update(s) not converged (used)"
                                if est[n] else ""))
        print("gtmms: warning: unconverged steps were applied - " + "; ".join(parts)
              + " (see 'steps' in the JSON)", file=sys.stderr)
    held = sum(m.get("held_moves", 0) for m in study["metrics"].values())
    fails = sum(len(v) for v in study["failures"].values())
    if held or fails:
        print(f"gtmms: solver error: {held} MPC move(s) held (the step failed or was not "
              f"converged; the previous move was kept), {fails - held} estimator window(s) "
              "failed in the closed loop (see 'steps' and 'failures' in the JSON)",
              file=sys.stderr)
        return 3
    return 0


def _print_summary(study: dict, sc, name: str, plot) -> None:
    """The study's summary on stdout: the problem, the table, solve times and settings."""
    d = study["mpc"]
    st = study["solve_time_s"]
    print(f"{name}: scenario {sc.name}, {sc.hours} h, sample {sc.sample_min} min, "
          f"horizon {sc.horizon_min} min")
    print(f"  plant {study['plant_states']} states; MPC model {d['states']} states, "
          f"{d['nlp_variables']} NLP variables, {d['nlp_constraints']} constraints "
          f"({d['transcription']})")
    print(_table(study))
    print(f"  MPC solve time per step: median {st['median']:.2f} s, max {st['max']:.2f} s "
          f"over {st['n']} steps; {study['estimator'].upper()} update median "
          f"{study['estimator_time_s']['median']:.3f} s")
    if d.get("ipopt_options"):
        print("  IPOPT: " + ", ".join(
            f"{k.removeprefix('ipopt.')}={v}" for k, v in d["ipopt_options"].items()
            if k.split('.')[-1] in ("linear_solver", "mumps_pivot_order",
                                    "hessian_approximation", "tol")))
    else:
        opts = d.get("options", {})
        limit = opts.get("time_limit_s")
        print(f"  condensed SQP on the moves: QP {d.get('qp_solver')}, Hessian "
              f"{opts.get('hessian')}" + (", real-time iteration" if opts.get("rti") else "")
              + f"; deadline {'none' if limit is None else f'{limit:g} s'}, unconverged "
              f"steps {'applied' if opts.get('accept_unconverged') else 'held'}")
    _print_mills(study)
    search = study.get("pi_search")
    if search and search["backoff_filling"] is not None:
        print(f"  PI meeting limits: weight set-point at filling "
              f"{sc.max_filling - search['backoff_filling']:.4f} (back-off "
              f"{search['backoff_filling']:.4f}, {len(search['tried'])} PI runs searched)")
    elif search:
        print("  PI meeting limits: none - even the largest back-off tried violates a limit")
    if plot:
        print(f"  plot: {plot}")


def _print_mills(study: dict) -> None:
    """A circuit with several mills: per controller, each mill's largest filling and power
    against its limits (held by the MPC, or monitored)."""
    mills = study.get("mill_limits") or {}
    for name, tr in study["trends"].items() if mills else ():
        parts = []
        for mill, lim in mills.items():
            how = "" if lim["held_by_mpc"] else ", monitored"
            fill = max(tr[f"filling_{mill}"])
            f_lim = ("" if lim["max_filling"] is None else
                     f" (limit {lim['max_filling']:g})")
            parts.append(f"{mill} filling max {fill:.3f}{f_lim}, power max "
                         f"{max(tr[f'power_{mill}_kw']):.0f} kW (limit "
                         f"{lim['max_power_kw']:.0f}{how})")
        print(f"  {name} mills: " + "; ".join(parts))


def cmd_mpc(args) -> int:
    from gtmms_casadi.cli import _save_plot, _write_json, check_command_outputs
    from gtmms_casadi.config import load_config
    from gtmms_casadi.errors import InputError
    from gtmms_casadi.mill import MillModel

    from .closed_loop import run_study
    from .mpc_plotting import plot_closed_loop
    from .scenario import resolve_scenario

    options = mpc_options(args)          # checked before anything is built
    scenario_file = args.scenario if args.scenario and Path(args.scenario).suffix else None
    check_command_outputs(args, inputs=[args.config, scenario_file])
    config = load_config(args.config)
    # ---- the scenario: read in this one place (--scenario, and the options over it) ----
    baselines = None
    if args.baselines is not None:
        baselines = [b.strip() for b in args.baselines.split(",") if b.strip()]
        baselines = [] if baselines == ["none"] else baselines
    sc = resolve_scenario(args.scenario, config, hours=args.hours, sample_min=args.sample_min,
                          horizon_min=args.horizon_min, controller_model=args.controller_model,
                          controller=args.controller, baselines=baselines)
    # ---- end of the scenario ----
    if sc.controller == "ipopt" and options["accept_unconverged"]:
        raise InputError("--apply-unconverged: the IPOPT controller (--controller ipopt) "
                         "applies only the solves its acceptance rule accepts")
    if args.estimator not in ("ekf", "mhe"):
        raise InputError(f"--estimator: 'ekf' or 'mhe', got {args.estimator!r}")
    if args.mhe_horizon is not None and args.estimator != "mhe":
        raise InputError(f"--mhe-horizon {args.mhe_horizon}: the MHE's window; the "
                         f"estimator is {args.estimator!r} (add --estimator mhe)")
    mhe_horizon = MHE_HORIZON_DEFAULT if args.mhe_horizon is None else args.mhe_horizon
    if mhe_horizon < 1:
        raise InputError(f"--mhe-horizon must be >= 1 sample, got {mhe_horizon}")
    plant = MillModel(config)            # built only once every input has been checked
    quiet = args.json == "-"
    progress = not quiet
    study = run_study(plant, sc, progress=progress, estimator=args.estimator,
                      mhe_horizon=mhe_horizon, mpc_options=options)
    study.pop("_runs", None)
    study["mpc_options"] = options
    study["max_power_kw"] = (plant.config.mill.installed_power_kw if sc.max_power_kw is None
                             else sc.max_power_kw)
    _write_json(study, args.json)
    _save_plot(plot_closed_loop, args.plot, study,
               title=f"{plant.config.name}\nscenario {sc.name}")
    if not quiet:
        _print_summary(study, sc, plant.config.name, args.plot)
    return _report_steps(study)


def register(subparsers):
    from gtmms_casadi.cli import add_output_arguments, subcommand

    m = subcommand(subparsers, "mpc",
                   "closed-loop MPC (feed rate, ore share, mill speed, feed water) + "
                   "estimator study against PI baselines",
                   "Runs the scenario against the plant model (the config): the MPC with its "
                   "state estimator (the scenario chooses what it moves - feed rate, hard-ore "
                   "share, mill speed, feed water - and what it pursues), and the PI "
                   "baselines; prints and writes throughput, specific energy, limit "
                   "violations, tracking errors, solve times and every step's outcome. "
                   "Exit 3 when a move was held (a step failed or was not converged); a "
                   "warning when unconverged steps were applied.")
    m.add_argument("config", metavar="CONFIG.toml", help="plant (mill or circuit) configuration")
    m.add_argument("--scenario", default=None, metavar="NAME|FILE",
                   help="silicate_ramp, soft_ore_shortage, or a TOML/JSON scenario file "
                        "(examples/scenarios, docs/scenario.md); default: the silicate_ramp "
                        "disturbance. The limits come from a scenario file that sets them, "
                        "else from the config's [limits] (a config without them is refused)")
    m.add_argument("--hours", type=float, metavar="H",
                   help="closed-loop time, hours (default: the scenario's)")
    m.add_argument("--sample-min", type=float, metavar="MIN",
                   help="control sample, minutes (default: the scenario's)")
    m.add_argument("--horizon-min", type=float, metavar="MIN",
                   help="MPC prediction horizon, minutes (default: the scenario's)")
    m.add_argument("--controller", choices=("condensed", "condensed-rti", "ipopt"),
                   help="MPC solver: condensed SQP on the moves, its real-time iteration (one "
                        "QP per sample), or direct collocation with IPOPT (default: the "
                        "scenario's, condensed)")
    m.add_argument("--controller-model", metavar="full|coarse:RATIO:SEGMENTS",
                   help="the MPC/estimator model: the plant's (full) or a coarser grid of it "
                        "(default: the scenario's)")
    m.add_argument("--estimator", default="ekf", choices=("ekf", "mhe"),
                   help="state estimator: extended Kalman filter or moving-horizon estimation")
    m.add_argument("--mhe-horizon", type=int, metavar="N",
                   help=f"MHE window, samples (with --estimator mhe; default "
                        f"{MHE_HORIZON_DEFAULT})")
    m.add_argument("--baselines", metavar="LIST",
                   help="baseline controllers run beside the MPC: pi, pi_meeting_limits "
                        "(comma-separated) or none (default: the scenario's)")
    m.add_argument("--deadline-s", type=float, metavar="S",
                   help="wall-time deadline of one MPC step, s: no new SQP iteration after it "
                        "(IPOPT: max_wall_time); a step it cuts is counted as a deadline "
                        "overrun and held unless --apply-unconverged (default: none, every "
                        "step runs to convergence or its iteration limit)")
    m.add_argument("--apply-unconverged", action="store_true",
                   help="apply an SQP iterate stopped by the deadline, the iteration limit or "
                        "a failed line search (counted, with a warning) instead of holding "
                        "the previous move (default: held, exit 3)")
    add_output_arguments(m, "closed-loop trends with the limits, held and unconverged steps "
                            "marked")
    m.set_defaults(func=cmd_mpc)
