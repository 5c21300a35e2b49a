"""Command line: ``gtmms steady|simulate CONFIG ...`` (also ``python -m gtmms_casadi``).

Exit codes: 0 success; 2 bad input or configuration (the message names the key path or
parameter); 3 a solver that did not converge (the message carries its status).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

from .errors import InputError, SolverError
from .outputs import Output, atomic_path, check_outputs, write_text

EXIT_INPUT = 2
EXIT_SOLVER = 3
EXIT_INTERRUPTED = 130
EXIT_BROKEN_PIPE = 141    # as a program ended by SIGPIPE: its reader stopped reading


EXIT_CODES_HELP = ("exit codes: 0 success; 2 bad input (config, file, option: the message names "
                   "it); 3 a solver did not converge (the message says what happened); "
                   "130 interrupted (Ctrl-C); 141 the reader of the output stopped reading "
                   "(e.g. | head)")


def _blend_arg(values: list[str] | None, option: str = "--blend") -> dict | None:
    """Repeated ``--blend NAME=F`` (or ``NAME=F,NAME=F``) -> {name: fraction}, checked."""
    if not values:
        return None
    out = {}
    for item in (part for value in values for part in value.split(",") if part.strip()):
        if "=" not in item:
            raise InputError(f"{option} takes NAME=FRACTION, got {item!r}")
        name, frac = (t.strip() for t in item.split("=", 1))
        try:
            value = float(frac)
        except ValueError:
            raise InputError(f"{option} {name}: fraction must be a number, got {frac!r}") from None
        if not 0.0 <= value <= 1.0:
            raise InputError(f"{option} {name}={frac}: a blend fraction lies in [0, 1]")
        if name in out:
            raise InputError(f"{option}: {name} given twice")
        out[name] = value
    return out


def _checked_inputs(model, args):
    """The model's input vector from ``--feed-rate`` and ``--blend``, errors naming them."""
    if args.feed_rate is not None and not (args.feed_rate >= 0 and args.feed_rate < float("inf")):
        raise InputError(f"--feed-rate must be a finite number >= 0 t/h, got {args.feed_rate:g}")
    blend = _blend_arg(args.blend)
    if blend:
        unknown = sorted(set(blend) - set(model.components))
        if unknown:
            raise InputError(f"--blend: unknown component(s) {unknown}; the config defines "
                             f"{list(model.components)}")
        if sum(blend.values()) > 1.0 + 1e-9:
            raise InputError(f"--blend: the fractions given sum to {sum(blend.values()):g} > 1")
    return model.inputs(feed_rate=args.feed_rate, blend=blend)


def _json_ready(value):
    """NaN and infinities become null (JSON has no such numbers); numpy scalars become floats."""
    if isinstance(value, dict):
        return {k: _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if hasattr(value, "tolist") and not isinstance(value, (str, bytes)):
        return _json_ready(value.tolist())
    if isinstance(value, float) and value != value or value in (float("inf"), float("-inf")):
        return None
    return value


def _write_json(data: dict, target: str | None):
    """``data`` as JSON to ``target`` (``-``: standard output), all-or-nothing."""
    if target is None:
        return
    text = json.dumps(_json_ready(data), indent=2, allow_nan=False, default=float)
    if target == "-":
        sys.stdout.write(text + "\n")
    else:
        write_text(target, text + "\n")


def _save_plot(plot, target: str | None, *args, **kwargs):
    """``plot(*args, path, **kwargs)`` into a temporary file renamed onto ``target``."""
    if target is None:
        return
    with atomic_path(target) as tmp:
        plot(*args, tmp, **kwargs)


def check_command_outputs(args, *, inputs: list[str | None], toml: str | None = None):
    """Check ``--json``, ``--plot`` (and ``--write-config``) before any computation."""
    outputs = [Output("--json", getattr(args, "json", None), "json", stdout_ok=True),
               Output("--plot", getattr(args, "plot", None), "figure")]
    if toml is not None:
        outputs.append(Output(toml, getattr(args, toml.lstrip("-").replace("-", "_")), "toml"))
    check_outputs(outputs, inputs)


def _print_warnings(report: dict):
    for w in report.get("warnings", []):
        print(f"gtmms: warning: {w}", file=sys.stderr)


def _build_model(path: str):
    from .config import load_config
    from .mill import MillModel

    return MillModel(load_config(path))


def cmd_steady(args) -> int:
    from .plotting import plot_steady_state
    from .steady_state import SteadyStateSolver

    check_command_outputs(args, inputs=[args.config])
    model = _build_model(args.config)
    u = _checked_inputs(model, args)
    sens_wrt, sens_out = _sensitivity_args(model, args)
    solver = SteadyStateSolver(model)
    ss = solver.solve(u)
    report = ss.report()
    report["solver"]["build_s"] = solver.build_s
    sens = ss.sensitivities(outputs=sens_out, wrt=sens_wrt) if sens_wrt else None
    if sens is not None:
        report["sensitivities"] = sens.report()
    _write_json(report, args.json)
    if model.is_circuit:
        from .flowsheet_plotting import plot_flowsheet

        _save_plot(plot_flowsheet, args.plot, report)
    else:
        _save_plot(plot_steady_state, args.plot, ss)
    _print_warnings(report)
    if args.json != "-":
        p = report["product"]["p80_mm"]
        print(f"{model.config.name}")
        solver = report["solver"]
        method = solver.get("method", "")
        # the usual paths go without saying; a fallback or a rescue is printed
        usual = ("", "cold start", "warm start", "newton from the cold start",
                 "newton from the warm start")
        start = "" if method in usual else f"; {method}"
        word = "Newton" if solver.get("name") == "newton" else "IPOPT"
        print(f"  steady state ({report['status']}, {ss.iterations} {word} iterations, "
              f"{ss.wall_s:.2f} s{start})")
        print(f"  feed {ss.feed_rate_tph:.1f} t/h, net power {ss.power_kw:.0f} kW, "
              f"specific energy {report['specific_energy_kWh_per_t']:.2f} kWh/t, "
              f"filling {ss.filling:.3f}, hold-up {report['holdup_t']['total']:.1f} t")
        print("  product P80: " + ", ".join(
            f"{k} {v:.3g} mm" if v == v else f"{k}: no product" for k, v in p.items()))
        print("  in-mill volumetric fraction: " + ", ".join(
            f"{k} {v:.3f}" for k, v in report["volumetric_fraction_in_mill"].items()))
        print(f"  mass balance relative error {report['mass_balance_relative_error']:.2e}")
        if model.is_circuit:
            from .flowsheet_plotting import flowsheet_summary_lines

            back = report["flowsheet"]["circulating_streams"]
            if len(back) > 1:
                # one load per loop (printed below): their sum mixes loops of different mills
                load = f"recycles {', '.join(back)} (circulating loads below)"
            else:
                load = (f"circulating load {100 * report['circulating_load']:.1f} % "
                        f"({', '.join(back)} / fresh feed)" if back else
                        "open circuit (no recycle)")
            print(f"  circuit: {load}; streams:")
            for line in flowsheet_summary_lines(report):
                print(f"    {line}")
            for line in _mills_lines(report):
                print(f"  {line}")
        if sens is not None:
            print(f"  sensitivities (implicit function theorem, {sens.wall_s:.3f} s after a "
                  f"{sens.build_s:.2f} s build):")
            print(sens.table("    "))
        if args.plot:
            print(f"  plot: {args.plot}")
    return 0


def _mills_lines(report: dict) -> list[str]:
    """A circuit with several mills: each mill's power, filling, specific energy and share of
    the circuit's energy, the transfer size and the circulating loads (summary lines)."""
    if "mills" not in report:
        return []
    out = [f"mills (circuit {report['circuit_power_kW']:.0f} kW, "
           f"{report['circuit_specific_energy_kWh_per_t']:.2f} kWh/t of fresh feed):"]
    for name, r in report["mills"].items():
        out.append(f"  {name:<12} {r['kind']:<25} {r['power_kW']:7.0f} kW of "
                   f"{r['installed_power_kW']:.0f}, filling {r['filling_fraction']:.3f}, "
                   f"{r['specific_energy_kWh_per_t']:.2f} kWh/t of {r['solids_fed_tph']:.0f} "
                   f"t/h fed ({r['specific_energy_kWh_per_t_fresh_feed']:.2f} per t fresh), "
                   f"{100 * r['energy_share']:.1f} % of the energy")
    t = report.get("transfer")
    if t:
        out.append(f"transfer size T80 {t['t80_mm']:.3g} mm ({' + '.join(t['streams'])}, "
                   f"{t['rate_tph']:.0f} t/h)")
    if report.get("circulating_loads"):
        out.append("circulating loads: " + ", ".join(
            f"{n} {100 * v:.1f} %" for n, v in report["circulating_loads"].items()))
    return out


def _sensitivity_args(model, args):
    """``--sensitivity`` and ``--sensitivity-outputs`` as name lists, checked before the
    solve (an unknown name lists the valid ones)."""
    wrt = [n for v in (args.sensitivity or []) for n in v.split(",") if n.strip()]
    outs = [n for v in (args.sensitivity_outputs or []) for n in v.split(",") if n.strip()]
    if args.sensitivity is not None and not wrt:
        raise InputError("--sensitivity: name the inputs or parameters, e.g. "
                         "--sensitivity feed_rate,speed")
    if args.sensitivity_outputs is not None and not outs:
        # an empty list is no choice of outputs: taking the defaults would substitute silently
        raise InputError(f"--sensitivity-outputs: name the outputs, e.g. --sensitivity-outputs "
                         f"power_kw,p80_mm.blend (got {args.sensitivity_outputs!r}); leave the "
                         f"option out for the default outputs")
    if outs and not wrt:
        raise InputError("--sensitivity-outputs needs --sensitivity (the inputs or "
                         "parameters to differentiate by)")
    if not wrt:
        return None, None
    from .sensitivity import engine

    for option, kwargs in (("--sensitivity", {"wrt": wrt}),
                           ("--sensitivity-outputs", {"outputs": outs or None})):
        try:
            engine(model).check_names(**kwargs)
        except InputError as exc:
            raise InputError(f"{option}: {exc}") from None
    return wrt, outs or None


def _simulation_points(args) -> int:
    if not (args.hours > 0 and args.hours < float("inf")):
        raise InputError(f"--hours must be a finite number > 0 h, got {args.hours:g}")
    if args.points is None:
        return int(min(max(20 * args.hours, 20), 2000)) + 1  # 3-minute grid
    if args.points < 2:
        raise InputError(f"--points must be >= 2 (the start and the end), got {args.points}")
    return args.points


def cmd_simulate(args) -> int:
    from .plotting import plot_trends
    from .simulation import Simulator

    check_command_outputs(args, inputs=[args.config])
    points = _simulation_points(args)
    model = _build_model(args.config)
    u = _checked_inputs(model, args)
    sim = Simulator(model)
    t0 = time.perf_counter()
    try:
        res = sim.run(hours=args.hours, points=points, inputs=u, progress=args.json != "-")
    except SolverError as exc:
        _write_partial_trajectory(exc, args, sim, t0)
        raise
    _write_json(_simulation_report(res, sim, t0, completed=True), args.json)
    _save_plot(plot_trends, args.plot, res)
    if args.json != "-":
        print(f"{model.config.name}: simulated {args.hours:g} h from "
              f"{'an empty mill' if model.config.initial['state'] == 'empty' else 'the initial hold-up'}")
        p80 = res.p80_mm()[-1]
        size = f"P80 {p80:.3g} mm" if p80 == p80 else "no product (closed mill)"
        print(f"  final hold-up {res.holdup_t()[-1]:.1f} t, power {res.power_kw[-1]:.0f} kW, "
              f"product {res.product_tph()[-1]:.1f} t/h, {size}")
        print(f"  mass balance relative error {res.mass_balance_error():.2e}")
        for name, tr in res.circuit_trends().get("mills", {}).items():
            # a circuit with several mills: each mill's state at the end of the start-up
            print(f"  mill {name}: power {tr['power_kw'][-1]:.0f} kW, filling "
                  f"{tr['filling'][-1]:.3f}, hold-up {tr['holdup_t'][-1]:.1f} t, fed "
                  f"{tr['feed_tph'][-1]:.0f} t/h")
        for fb in res.integrator["fallbacks"]:
            print(f"  note: IDAS restarted {fb['t_start_h']:g}-{fb['t_end_h']:g} h with a short "
                  f"first step: {fb['reason']}")
        if args.plot:
            print(f"  plot: {args.plot}")
    return 0


def _simulation_report(res, sim, t0: float, completed: bool, failure: str | None = None):
    """``res.report()`` with the integrator's build and wall time (s) and whether the run
    reached the end (``completed``; when not, ``failure`` says why)."""
    report = res.report()
    report["integrator"] = {**report["integrator"], "build_s": sim.build_s,
                            "wall_s": time.perf_counter() - t0}
    report["completed"] = completed
    if failure is not None:
        report["failure"] = failure
    return report


def _write_partial_trajectory(exc: SolverError, args, sim, t0: float) -> None:
    """A failed simulation's trajectory up to its last good output point, to ``--json``
    (marked ``"completed": false`` with the failure), when the simulator kept one
    (``exc.partial``, a truncated result); the failure itself is reported by the caller.
    Writing it must not hide the failure: a partial that cannot be reported is skipped."""
    partial = getattr(exc, "partial", None)
    if partial is None or args.json is None:
        return
    try:
        report = _simulation_report(partial, sim, t0, completed=False, failure=str(exc))
        _write_json(report, args.json)
    except Exception as write_exc:   # noqa: BLE001 - the solver failure is the news
        print(f"gtmms: warning: the trajectory up to the failure was not written "
              f"({type(write_exc).__name__}: {write_exc})", file=sys.stderr)
        return
    if args.json != "-":
        t_h = getattr(partial, "t_h", None)
        until = f" up to t = {float(t_h[-1]):.4g} h" if t_h is not None and len(t_h) else ""
        print(f"gtmms: the trajectory{until} (incomplete: \"completed\": false) is in "
              f"{args.json}", file=sys.stderr)


class _Formatter(argparse.HelpFormatter):
    """Each option's default in its help, unless the help already says it."""

    def _get_help_string(self, action):
        text = action.help or ""
        if ("default" not in text and action.default not in (None, False, argparse.SUPPRESS)
                and action.option_strings):
            text += " (default: %(default)s)"
        return text


def subcommand(subparsers, name: str, help: str, description: str | None = None):
    """A ``gtmms`` subcommand parser with the shared formatter and the exit codes."""
    return subparsers.add_parser(name, help=help, description=description or help,
                                 formatter_class=_Formatter, epilog=EXIT_CODES_HELP)


def add_feed_arguments(p):
    p.add_argument("--feed-rate", type=float, metavar="T_PER_H",
                   help="fresh feed, t/h of solids (default: the config's feed.rate_tph)")
    p.add_argument("--blend", action="append", metavar="NAME=FRACTION",
                   help="mass fraction of one ore component in the feed; repeat for more "
                        "(--blend silicate=0.3 --blend magnetite=0.7); components not given "
                        "share the rest in the config's ratio (default: the config's "
                        "feed.blend)")


def add_output_arguments(p, plot_help: str):
    p.add_argument("--json", metavar="PATH|-",
                   help="write the results as JSON to PATH (.json) or - (standard output; "
                        "the summary is then not printed)")
    p.add_argument("--plot", metavar="FILE", help=plot_help + " (.png, .pdf or .svg)")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="gtmms", description="GTMMS III tumbling mill model (CasADi): steady state, "
        "simulation, optimisation, calibration and MPC of AG/SAG and ball mills",
        epilog=EXIT_CODES_HELP)
    ap.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
    s = subcommand(sub, "steady", "steady state solved directly with IPOPT",
                   "The mill's steady state at the config's (or the given) feed: one square "
                   "nonlinear system solved by IPOPT with exact sparse derivatives.")
    s.add_argument("config", metavar="CONFIG.toml",
                   help="mill or circuit ([flowsheet]) configuration")
    add_feed_arguments(s)
    s.add_argument("--sensitivity", action="append", metavar="NAME[,NAME...]",
                   help="exact derivatives of the outputs at the steady state with respect "
                        "to inputs (feed_rate, water, speed, blend.COMPONENT) and parameters "
                        "(config key paths, e.g. appearance.silicate.e_top_kwh_t; 'inputs' "
                        "or 'parameters' for all); comma-separated or repeated; a table in "
                        "the summary, 'sensitivities' in --json (docs/sensitivities.md)")
    s.add_argument("--sensitivity-outputs", action="append", metavar="NAME[,NAME...]",
                   help="outputs to differentiate (e.g. power_kw, p80_mm.blend, "
                        "holdup_t.silicate, passing_percent.blend@0.4; default: power, "
                        "specific energy, filling, hold-ups and P80s; on a circuit also "
                        "power_kw.<mill>, filling.<mill>, p80_mm.<stream>, "
                        "rate_tph.<stream>)")
    add_output_arguments(s, "product size distributions and mill contents by segment")
    s.set_defaults(func=cmd_steady)
    r = subcommand(sub, "simulate", "dynamic simulation with SUNDIALS IDAS",
                   "The mill's response over time from the config's initial state (e.g. an "
                   "empty mill) at constant inputs.")
    r.add_argument("config", metavar="CONFIG.toml",
                   help="mill or circuit ([flowsheet]) configuration")
    r.add_argument("--hours", type=float, required=True, metavar="H",
                   help="simulated time, hours")
    add_feed_arguments(r)
    r.add_argument("--points", type=int, metavar="N",
                   help="output grid points including the start (default: 20 per hour, "
                        "at least 21, at most 2001)")
    add_output_arguments(r, "trends of hold-up, power, filling, product rate and P80")
    r.set_defaults(func=cmd_simulate)
    # the jobs built on the model register their own commands (fit, optimise, mpc)
    import importlib

    for module in ("estimation.cli", "ocp.cli", "ocp.mpc_cli", "gtmms_casadi.sweep.cli",
                   "online.cli"):
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name not in (module, module.split(".")[0]):   # a missing package is
                raise                                               # no error; a bug in it is
            continue
        mod.register(sub)
    return ap


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("gtmms-casadi")
    except PackageNotFoundError:  # pragma: no cover - running from a source tree
        return "unknown"


def main(argv: list[str] | None = None) -> int:
    """Run one ``gtmms`` command; the exit code (see :data:`EXIT_CODES_HELP`)."""
    try:
        args = build_parser().parse_args(argv)
        return args.func(args)
    except InputError as exc:
        print(f"gtmms: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except SolverError as exc:
        print(f"gtmms: solver error: {exc}", file=sys.stderr)
        return EXIT_SOLVER
    except KeyboardInterrupt:
        print("gtmms: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        # the reader went away (``gtmms steady ... | head``): nothing more can be written;
        # point stdout at devnull so that the interpreter's final flush does not raise again
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_BROKEN_PIPE


if __name__ == "__main__":
    sys.exit(main())
