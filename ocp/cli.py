"""``gtmms optimise CONFIG ...``: blend, feed rate and speed for the most throughput.

Registered by :func:`gtmms_casadi.cli.build_parser`; exit codes as there (2 bad input,
3 solver failure, including an infeasible specification, whose message names the
specification that cannot be met).
"""

from __future__ import annotations

import math
import sys

import numpy as np

from gtmms_casadi import cli as _cli
from gtmms_casadi.cli import (_save_plot, _write_json, add_output_arguments,
                              check_command_outputs, subcommand)
from gtmms_casadi.errors import InputError


def _number(text: str, what: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise InputError(f"{what}: must be a number, got {text!r}") from None
    if math.isnan(v):
        raise InputError(f"{what}: must be a number, got {text!r}")
    return v


def _range_arg(text: str | None, what: str, allow_open_high=False):
    """'LO:HI' -> (lo, hi); HI may be empty (unbounded) when allowed."""
    if text is None:
        return None
    if ":" not in text:
        raise InputError(f"{what} takes LO:HI, got {text!r}")
    lo, hi = text.split(":", 1)
    if allow_open_high and hi.strip() == "":
        return _number(lo, what), math.inf
    return _number(lo, what), _number(hi, what)


def _blend_bounds_arg(values: list[str] | None) -> dict:
    out = {}
    for item in (p for value in values or [] for p in value.split(",") if p.strip()):
        if "=" not in item:
            raise InputError(f"--blend-bounds takes NAME=LO:HI, got {item!r}")
        name, rng = item.split("=", 1)
        out[name.strip()] = _range_arg(rng, f"--blend-bounds {name}")
    return out


def _named_args(values: list[str] | None, option: str, parse) -> dict:
    """Repeated ``[NAME=]VALUE`` options -> {NAME or None: parse(VALUE)}; None stands for the
    circuit's only unit of the kind (the optimiser resolves it, or refuses naming the units).
    """
    out = {}
    for item in (p.strip() for value in values or [] for p in value.split(",") if p.strip()):
        name, _, text = item.rpartition("=")
        key = name.strip() or None
        if key in out:
            raise InputError(f"{option}: {key or 'the unnamed value'} given twice")
        out[key] = parse(text, f"{option} {key}" if key else option)
    return out


def _mill_values(values, option: str, parse):
    """``--power-max`` / ``--filling-max`` / ``--speed-bounds``: VALUE for the primary mill,
    NAME=VALUE for any mill of a circuit -> (the primary mill's value or None, {mill: v})."""
    named = _named_args(values, option, parse)
    return named.pop(None, None), named


def _passing_arg(text: str):
    if "=" not in text:
        raise InputError(f"--passing takes SIZE_MM=PERCENT, got {text!r}")
    size, pct = text.split("=", 1)
    return _number(size, "--passing size (mm)"), _number(pct, "--passing percent")


def _grid_arg(text: str, what: str) -> list[float]:
    """'a,b,c' or 'LO:HI:N' (N points, linear)."""
    if text.count(":") == 2:
        lo, hi, n = text.split(":")
        try:
            count = int(n)
        except ValueError:
            raise InputError(f"{what}: N in LO:HI:N must be an integer, got {n!r}") from None
        if count < 2:
            raise InputError(f"{what}: N in LO:HI:N must be >= 2, got {count}")
        return list(np.linspace(_number(lo, what), _number(hi, what), count))
    return [_number(v, what) for v in text.split(",") if v.strip()]


def _option_value(option: str, make, *values):
    """``make(*values)``, an InputError of it naming the command-line option it came from."""
    try:
        return make(*values)
    except InputError as exc:
        raise InputError(f"{option}: {exc}") from None


#: The circuit-unit options of ``gtmms optimise`` -> (args attribute, the unit they need).
CIRCUIT_UNIT_OPTIONS = {"--crusher-setting": ("crusher_setting", "crusher"),
                        "--screen-cut": ("screen_cut", "screen"),
                        "--water-bounds": ("water_bounds", "sump or mixer")}


def _check_single_mill_options(args, model) -> None:
    """A single mill (no [flowsheet]) has no crusher, screen or sump: an option that sets one
    is refused saying so (not as a circuit with 0 crushers)."""
    if model.is_circuit:
        return
    for option, (attr, unit) in CIRCUIT_UNIT_OPTIONS.items():
        if getattr(args, attr, None):
            raise InputError(f"{option}: {args.config} has no {unit}: it is a single mill "
                             f"(no [flowsheet]); {option} sets a unit of a circuit "
                             f"(docs/circuits.md)")


def spec_from_args(args):
    from .optimise import OptimisationSpec, ProductTarget

    if args.minimise and args.maximise:
        raise InputError("give either --maximise or --minimise, not both")
    if args.minimise:
        if args.minimise != "specific_energy":
            raise InputError(f"--minimise: only 'specific_energy', got {args.minimise!r}")
        objective = "specific_energy"
    else:
        objective = args.maximise or "throughput"
        if not (objective == "throughput" or objective.startswith("throughput:")):
            raise InputError(f"--maximise: 'throughput' or 'throughput:COMPONENT', got "
                             f"{objective!r} (use --minimise specific_energy)")
    product = []
    if args.p80_max is not None:
        product.append(_option_value("--p80-max", ProductTarget.p80, args.p80_max,
                                     args.product_of))
    if args.passing is not None:
        size, pct = _passing_arg(args.passing)
        product.append(_option_value("--passing", ProductTarget, size, pct, args.product_of))
    if args.product_of and not product:
        raise InputError("--product-of needs --p80-max or --passing")
    power_max, mill_power = _mill_values(args.power_max, "--power-max", _number)
    filling_max, mill_filling = _mill_values(args.filling_max, "--filling-max", _number)
    speed_bounds, mill_speeds = _mill_values(args.speed_bounds, "--speed-bounds", _range_arg)
    return OptimisationSpec(
        objective=objective, product=tuple(product), power_max_kw=power_max,
        filling_max=0.4 if filling_max is None else filling_max,
        blend_bounds=_blend_bounds_arg(args.blend_bounds),
        feed_bounds_tph=_range_arg(args.feed_bounds, "--feed-bounds", allow_open_high=True),
        speed_bounds=speed_bounds, mill_speed_bounds=mill_speeds,
        mill_power_max_kw=mill_power, mill_filling_max=mill_filling,
        crusher_setting_bounds=_named_args(args.crusher_setting, "--crusher-setting",
                                           _range_arg),
        screen_cut_bounds=_named_args(args.screen_cut, "--screen-cut", _range_arg),
        water_bounds=_named_args(args.water_bounds, "--water-bounds", _range_arg))


def _default_sweeps(args, spec, model):
    """What --plot shows when no sweep is given: P80 target and the widest-bounded share."""
    p80 = None
    if args.sweep_p80:
        p80 = _grid_arg(args.sweep_p80, "--sweep-p80")
    elif args.plot and spec.product and spec.product[0].kind == "p80":
        t = spec.product[0].size_mm
        p80 = list(np.round(np.geomspace(0.6 * t, 1.8 * t, 9), 4))
    share = None
    if args.sweep_share:
        if "=" not in args.sweep_share:
            raise InputError(f"--sweep-share takes NAME=LO:HI:N, got {args.sweep_share!r}")
        name, grid = args.sweep_share.split("=", 1)
        share = (name.strip(), _grid_arg(grid, "--sweep-share"))
    elif args.plot:
        widths = {c: hi - lo for c, (lo, hi) in spec.blend_bounds.items() if hi > lo}
        if widths:
            name = max(widths, key=widths.get)
            lo, hi = spec.blend_bounds[name]
            share = (name, list(np.linspace(lo, hi, 7)))
    return p80, share


def cmd_optimise(args) -> int:
    from .optimise import ThroughputOptimiser
    from .plotting import plot_trade_off

    check_command_outputs(args, inputs=[args.config])
    model = _cli._build_model(args.config)
    _check_single_mill_options(args, model)
    spec = spec_from_args(args)
    p80_grid, share = _default_sweeps(args, spec, model)
    if args.plot and not (p80_grid or share):
        raise InputError("--plot needs a trade-off: give --p80-max (or --sweep-p80) or "
                         "--sweep-share / a blend range in --blend-bounds")
    quiet = args.json == "-"
    opt = ThroughputOptimiser(model, spec=spec)   # the spec checked before the build
    n_sweep = len(p80_grid or []) + len(share[1] if share else [])
    if n_sweep and not quiet:
        print(f"gtmms: the trade-off runs {n_sweep} more optimisations after the optimum"
              + (" (for --plot)" if args.plot and not (args.sweep_p80 or args.sweep_share)
                 else ""), file=sys.stderr, flush=True)
    result = opt.solve(spec, progress=not quiet)
    trades = []
    if p80_grid:
        trades.append(opt.sweep(spec, p80_targets=p80_grid, start=result, progress=not quiet))
    if share:
        trades.append(opt.sweep(spec, share=share, start=result, progress=not quiet))
    report = result.report()
    report["solver"]["build_s"] = opt.build_s
    report["trade_off"] = [t.report() for t in trades]
    _write_json(report, args.json)
    if args.plot:
        _save_plot(plot_trade_off, args.plot, trades, title=model.config.name, optimum=result)
    if args.json != "-":
        print(model.config.name)
        print(result.summary())
        for t in trades:
            print(f"\n  trade-off: maximum {spec.objective} vs {t.variable}")
            print("\n".join("  " + line for line in t.table().splitlines()))
        if args.plot:
            print(f"\n  plot: {args.plot}")
    return 0


def register(subparsers):
    o = subcommand(
        subparsers, "optimise",
        "blend, feed rate, speeds and circuit settings for the most throughput (one IPOPT NLP)",
        "Maximise throughput (or minimise the circuit's specific energy) over blend fractions, "
        "feed rate, each mill's speed and a circuit's crusher setting, screen cut and sump "
        "water at steady state, subject to product size and each mill's net power and "
        "filling limits; the report names the active limits with their marginal values and "
        "the bottleneck mill. Fresh feed water keeps the "
        "configured water-to-solids ratio. --plot (and --sweep-*) re-optimise at each point "
        "of a trade-off after the optimum: 9 P80 targets and 7 shares by default.")
    o.add_argument("config", metavar="CONFIG.toml",
                   help="mill or circuit ([flowsheet]) configuration")
    o.add_argument("--maximise", metavar="throughput|throughput:NAME",
                   help="objective: fresh feed t/h, or the feed t/h of one component "
                        "(default: throughput)")
    o.add_argument("--minimise", metavar="specific_energy",
                   help="minimise net kWh/t instead of maximising throughput")
    prod = o.add_mutually_exclusive_group()
    prod.add_argument("--p80-max", type=float, metavar="MM", help="product P80 <= MM, mm")
    prod.add_argument("--passing", metavar="SIZE_MM=PERCENT",
                      help="product %% passing SIZE_MM (mm) >= PERCENT (%%)")
    o.add_argument("--product-of", metavar="NAME",
                   help="apply the product-size limit to one component (default: the blend)")
    o.add_argument("--power-max", action="append", metavar="[MILL=]KW",
                   help="net power limit, kW, of the config's mill, or MILL=KW of any mill "
                        "of a circuit; repeat per mill (default: each mill's installed power)")
    o.add_argument("--filling-max", action="append", metavar="[MILL=]F",
                   help="charge filling limit, fraction of mill volume, of the config's "
                        "mill, or MILL=F of any GTMMS mill of a circuit (default: 0.4)")
    o.add_argument("--blend-bounds", action="append", metavar="NAME=LO:HI",
                   help="availability of an ore source, mass fraction of the feed; repeat "
                        "per source; the sources not named then range over 0:1 (default: "
                        "the config's blend, fixed)")
    o.add_argument("--speed-bounds", action="append", metavar="[MILL=]LO:HI",
                   help="mill speed, fraction of critical, of the config's mill, or "
                        "MILL=LO:HI of any mill of a circuit; repeat per mill (default: "
                        "fixed at each mill's configured speed)")
    o.add_argument("--crusher-setting", action="append", metavar="[UNIT=]LO:HI",
                   help="a circuit's crusher setting, mm: Whiten's K1 of the crusher_whiten "
                        "unit, K2 moved with it (K2/K1 kept); UNIT may be left out when the "
                        "circuit has one crusher (default: the configured K1, fixed)")
    o.add_argument("--screen-cut", action="append", metavar="[UNIT=]LO:HI",
                   help="a circuit's screen cut size d50c, mm, of a screen_whiten unit "
                        "(default: the configured d50c, fixed)")
    o.add_argument("--water-bounds", action="append", metavar="[UNIT=]LO:HI",
                   help="water added at a circuit's sump or mixer, t/h (the cyclone feed "
                        "water; default: the configured addition, fixed)")
    o.add_argument("--feed-bounds", metavar="LO:HI",
                   help="fresh feed, t/h; HI may be empty (default: 10 %% of the config's "
                        "rate, unbounded above)")
    o.add_argument("--sweep-p80", metavar="LIST|LO:HI:N",
                   help="trade-off: P80 targets (mm) to re-optimise at (default with --plot "
                        "and --p80-max: 9 targets from 0.6 to 1.8 times it)")
    o.add_argument("--sweep-share", metavar="NAME=LO:HI:N",
                   help="trade-off: fixed shares of one component to re-optimise at "
                        "(default with --plot: 7 over the widest --blend-bounds range)")
    add_output_arguments(o, "trade-off of throughput against the swept P80 target or share")
    o.set_defaults(func=cmd_optimise)
