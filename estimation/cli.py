"""``gtmms fit CONFIG SURVEY.csv [SURVEY2.csv ...] --params NAME[,NAME...]``: calibrate to
one survey or to several at once (shared parameters, one steady state per survey).

Registered into the ``gtmms`` command by :func:`register` (called by
``gtmms_casadi.cli.build_parser``), which also registers ``gtmms reconcile``
(:mod:`estimation.reconcile`).  Exit codes as the rest of ``gtmms``: 2 bad input
(config, survey, parameter names, bounds), 3 the calibration NLP (or the steady state at
the start values) did not converge.
"""

from __future__ import annotations

import sys


from .options import _float, _pairs  # noqa: F401 (used here and by estimation.reconcile)


def _bounds(items) -> dict:
    from gtmms_casadi.errors import InputError

    out = {}
    for name, text in _pairs(items, "--bounds").items():
        if ":" not in text:
            raise InputError(f"--bounds {name}: give LOWER:UPPER (either may be empty), got {text!r}")
        lo, hi = text.split(":", 1)
        out[name] = (None if not lo else _float(lo, f"--bounds {name}"),
                     None if not hi else _float(hi, f"--bounds {name}"))
    return out


#: A fit whose chi-square lies beyond this quantile of the chi-square distribution (over
#: its degrees of freedom) misfits the survey by more than its sigmas allow: for 1 dof a
#: reduced chi-square of 10.8, for 10 dof 2.96, for 100 dof 1.45.
CHI_SQUARE_QUANTILE = 0.999


def untrustworthy(result) -> list[str]:
    """Why a fit should not be written as a config (empty when it can be).

    A fit is refused when it is not converged, when any parameter ended at a bound of its
    search range (the estimate is the bound, not a fit), when a standard error is NaN or
    infinite (the Fisher information is singular: the surveys do not determine every
    parameter, so there is no interval to write as provenance), or when the chi-square
    exceeds the :data:`CHI_SQUARE_QUANTILE` point of the chi-square distribution with the
    fit's degrees of freedom.

    Converged means: the exact Hessian's IPOPT ended with ``Solve_Succeeded``, or the
    quasi-Newton estimate passed the Gauss-Newton certificate of
    :data:`estimation.calibration.OPTIMALITY_GAP_TOL` whatever IPOPT's own status
    (``Solve_Succeeded``, ``Solved_To_Acceptable_Level`` or ``Maximum_Iterations_Exceeded``:
    the certificate measures the returned estimate, not IPOPT's last point).  An exact-Hessian
    ``Solved_To_Acceptable_Level`` is not written.
    """
    import numpy as np
    from scipy.stats import chi2

    from .calibration import OPTIMALITY_GAP_TOL

    reasons = []
    certified = (getattr(result, "hessian", "exact") == "quasi-newton"
                 and getattr(result, "optimality_gap", float("nan")) <= OPTIMALITY_GAP_TOL)
    if result.status != "Solve_Succeeded" and not certified:
        ipopt = getattr(result, "ipopt_status", "") or result.status
        reasons.append(f"IPOPT ended with {ipopt}, not Solve_Succeeded, and no Gauss-Newton "
                       f"certificate was passed")
    for name, flag in zip(result.names, result.at_bound):
        if flag:
            reasons.append(f"{name} ended at a bound of its search range")
    se = np.asarray(getattr(result, "standard_error", np.zeros(len(result.names))), float)
    for name, value in zip(result.names, se):
        if not np.isfinite(value):
            reasons.append(f"the standard error of {name} is {value} (the Fisher information "
                           f"is singular: the surveys do not determine the parameters)")
    if result.dof > 0:
        limit = chi2.ppf(CHI_SQUARE_QUANTILE, result.dof) / result.dof
        if result.reduced_chi_square > limit:
            reasons.append(f"reduced chi-square {result.reduced_chi_square:.3g} exceeds "
                           f"{limit:.3g} (the {100 * CHI_SQUARE_QUANTILE:g} % point for "
                           f"{result.dof} dof): the model misfits the survey beyond its sigmas")
    return reasons


def cmd_fit(args) -> int:
    from gtmms_casadi.cli import _save_plot, _write_json, check_command_outputs
    from gtmms_casadi.config import load_config
    from gtmms_casadi.errors import InputError
    from gtmms_casadi.mill import MillModel

    from .calibration import Calibration, config_with_survey_feed
    from .survey import read_survey

    check_command_outputs(args, inputs=[args.config, *args.survey], toml="--write-config")
    config = load_config(args.config)
    surveys = [read_survey(path) for path in args.survey]
    names = [s.name for s in surveys]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise InputError(f"survey {dup} given twice (two files of the same name cannot be "
                         f"told apart in the results: rename one)")
    configs = [config_with_survey_feed(config, s) if args.feed_from_survey else config
               for s in surveys]
    built = {}                     # one model per distinct config (a survey without a feed
    for c in configs:              # keeps the config's)
        if id(c) not in built:
            built[id(c)] = MillModel(c)
    models = [built[id(c)] for c in configs]
    model = models[0]
    params = [p.strip() for p in ",".join(args.params).split(",") if p.strip()]
    weights = {k: _float(v, f"--sigma {k}") for k, v in _pairs(args.sigma, "--sigma").items()}
    start = {k: _float(v, f"--start {k}") for k, v in _pairs(args.start, "--start").items()}
    cal = Calibration(model, params, hessian=args.hessian)
    common = dict(bounds=_bounds(args.bounds), weights=weights, start=start,
                  absolute_sigma=args.absolute_sigma, progress=args.json != "-")
    if len(surveys) == 1:
        result = cal.fit(surveys[0], **common)
    else:
        result = cal.fit_many(surveys, models=models, **common)
    report = result.report()
    refused = untrustworthy(result)
    report["trustworthy"] = not refused
    report["untrustworthy_because"] = refused
    _write_json(report, args.json)
    if args.plot:
        from .plotting import plot_fit

        _save_plot(plot_fit, args.plot, result)
    written = bool(args.write_config) and (not refused or args.force)
    if written:
        _write_fitted(result, args, config)
    if args.json != "-":
        _print_summary(result, args, written)
    if args.write_config and refused:
        why = "; ".join(refused)
        if args.force:
            print(f"gtmms: warning: fitted config written under --force although {why}",
                  file=sys.stderr)
        else:
            print(f"gtmms: error: {args.write_config} not written: {why}. Check the survey, "
                  "the sigmas and the search ranges, or give --force to write it anyway",
                  file=sys.stderr)
            return 3
    return 0


def mill_files(config) -> list[str]:
    """The mill files a circuit's units name (``flowsheet.units.<unit>.config``), as paths."""
    from pathlib import Path

    out = []
    for unit in config.raw.get("flowsheet", {}).get("units", {}).values():
        ref = unit.get("config") if isinstance(unit, dict) else None
        if isinstance(ref, str):
            path = Path(ref)
            out.append(str(path if path.is_absolute() else Path(config.source).parent / path))
    return out


def _write_fitted(result, args, config) -> None:
    """The fitted config at --write-config and, for a circuit's mill defined in its own file,
    the fitted copy of that file beside it (each all-or-nothing; none of them an input)."""
    from gtmms_casadi.outputs import Output, check_outputs, write_text

    texts = result.fitted_texts(args.write_config)
    extra = [Output("--write-config (mill file)", str(p), "toml") for p in list(texts)[1:]]
    check_outputs(extra, [args.config, *args.survey, *mill_files(config)])
    for path, text in texts.items():
        write_text(path, text)
    args.fitted_files = [str(p) for p in texts]


def _print_summary(result, args, written: bool):
    ci = result.confidence_interval()
    sig = "absolute sigmas (s^2 = 1)" if result.absolute_sigma else \
        f"sigmas scaled by the reduced chi-square (s^2 = {result.scale:.3g})"
    print(f"{result.model.config.name}: fit to {result.survey_names}")
    steps = (f", then {result.gauss_newton_steps} Gauss-Newton steps"
             if result.hessian == "quasi-newton" else "")
    print(f"  {result.status}: IPOPT {result.ipopt_status} after "
          f"{result.ipopt_iterations} iterations{steps}, {result.wall_s:.2f} s; max residual "
          f"{result.max_residual:.1e} at the estimate")
    print(f"  {result.dof + len(result.names)} fitted points, chi-square "
          f"{result.chi_square:.4g}, reduced {result.reduced_chi_square:.3g} "
          f"({result.dof} dof)")
    if result.optimality_gap == result.optimality_gap:      # not NaN
        print(f"  {result.hessian} Hessian; one more Gauss-Newton step could lower the "
              f"chi-square by {result.optimality_gap:.2g}"
              + (f" ({result.gauss_newton_steps} taken)" if result.gauss_newton_steps else ""))
    else:
        print(f"  {result.hessian} Hessian; no Gauss-Newton measure (the filling limit is "
              f"active at the estimate)")
    w = max(len(n) for n in result.names)
    print(f"  {'parameter':<{w}}  {'start':>10} {'estimate':>10} {'std err':>9} "
          f"{'95 % interval':>23}")
    for i, n in enumerate(result.names):
        flag = "  AT BOUND" if result.at_bound[i] else ""
        print(f"  {n:<{w}}  {result.start[i]:>10.4g} {result.estimate[i]:>10.4g} "
              f"{result.standard_error[i]:>9.3g}   [{ci[i, 0]:>9.4g}, {ci[i, 1]:>9.4g}]{flag}")
    print(f"  covariance from the Fisher information, {sig}")
    if len(result.names) > 1:
        print("  correlation:")
        for i, n in enumerate(result.names):
            print(f"    {n:<{w}} " + " ".join(f"{v:6.2f}" for v in result.correlation[i]))
    worst = sorted((r for r in result.residuals if r["fitted_in_objective"]),
                   key=lambda r: -abs(r["weighted_residual"]))[:5]
    print("  largest weighted residuals (model - survey) / sigma:")
    for r in worst:
        at = f" at {r['size_mm']:g} mm" if r["size_mm"] is not None else ""
        if "survey" in r:
            at += f" ({r['survey']})"
        print(f"    {r['stream']}{at}: survey {r['measured']:.4g}, model {r['fitted']:.4g} "
              f"{r['unit']} -> {r['weighted_residual']:+.2f}")
    parts = result.parts or [None]
    for part in parts:
        ss = result.steady_state if part is None else part.steady_state
        head = "at the estimate" if part is None else \
            (f"{part.survey.name} ({part.n_fitted} points, chi-square {part.chi_square:.4g}) "
             f"at the estimate")
        print(f"  {head}: power {ss.power_kw:.0f} kW, hold-up {ss.holdup_t():.1f} t, "
              f"P80 " + ", ".join(f"{c} {ss.p80_mm(c):.3g}" for c in ss.components)
              + f", blend {ss.p80_mm():.3g} mm")
        mills = _mill_figures(ss)
        if len(mills) > 1:
            print("    mills: " + "; ".join(
                f"{name} {m['power_kW']:.0f} kW, J {m['filling_fraction']:.3f}, hold-up "
                f"{m['holdup_t']:.1f} t" for name, m in mills.items()))
    for note in result.notes:
        print(f"  note: {note}")
    if args.plot:
        print(f"  plot: {args.plot}")
    if written:
        print(f"  fitted config: {args.write_config}")
        for extra in getattr(args, "fitted_files", [])[1:]:
            print(f"  fitted mill file: {extra} (named by the fitted config)")


def _mill_figures(ss) -> dict:
    """Each mill's power, filling and hold-up at a steady state of a circuit (empty for a
    mill alone): the steady state's report ``mills``."""
    if not ss.model.is_circuit:
        return {}
    return ss.report().get("mills", {})


def register(subparsers) -> None:
    """Add ``fit`` to the ``gtmms`` command's subparsers."""
    from gtmms_casadi.cli import add_output_arguments, subcommand

    f = subcommand(
        subparsers, "fit",
        "calibrate model parameters to one or more surveys (weighted least squares, IPOPT)",
        "Weighted least squares of the survey's size distributions and scalars over the "
        "chosen parameters, with the steady state as equality constraints of one IPOPT "
        "NLP; standard errors and correlations from the Fisher information. Several "
        "surveys are fitted at once: one steady state per survey at its own inputs, the "
        "parameters shared. "
        "--write-config refuses a fit that is not trustworthy (not converged, "
        "a parameter at a bound, or a chi-square beyond the 99.9 % point of its "
        "distribution) unless --force; the config is then not written and the exit code "
        "is 3.")
    f.add_argument("config", metavar="CONFIG.toml",
                   help="mill or circuit ([flowsheet]) configuration (start values)")
    f.add_argument("survey", metavar="SURVEY.csv", nargs="+",
                   help="plant survey (docs/calibration.md); several: one joint fit of the "
                        "shared parameters, each survey at its own inputs (feed rate, blend, "
                        "water, speed; with --feed-from-survey its own feed)")
    f.add_argument("--params", required=True, action="append", metavar="NAME[,NAME...]",
                   help="parameters to fit, config key paths (e.g. "
                        "transport.silicate.bypass); comma-separated or repeated")
    f.add_argument("--bounds", action="append", metavar="NAME=LO:HI",
                   help="search range of a parameter, in its config unit (default: start/10 "
                        "to start*10 within the parameter's allowed range); repeatable")
    f.add_argument("--start", action="append", metavar="NAME=VALUE",
                   help="start value of a parameter (default: the config's); repeatable")
    f.add_argument("--sigma", action="append", metavar="KEY=SIGMA",
                   help="standard deviation of a measurement: passing_percent (%% points), "
                        "power_fraction, holdup_fraction (fractions of the value), "
                        "volumetric_fraction, or a stream/quantity name of the survey "
                        "(default: the survey's own sigmas, else docs/calibration.md); "
                        "repeatable")
    f.add_argument("--absolute-sigma", action="store_true",
                   help="trust the sigmas as measurement errors (covariance not scaled by "
                        "the reduced chi-square)")
    f.add_argument("--feed-from-survey", action="store_true",
                   help="use the survey's feed.<component> distributions as the model's feed")
    add_output_arguments(f, "measured and fitted size distributions and residuals")
    f.add_argument("--write-config", metavar="FITTED.toml",
                   help="write the config with the fitted values and their provenance "
                        "(comments kept; never one of the inputs); on a circuit each value "
                        "goes to its own unit's table, a value of a mill defined in its own "
                        "file into a new copy FITTED.<unit>.toml beside it")
    f.add_argument("--force", action="store_true",
                   help="write --write-config even when the fit is not trustworthy")
    f.add_argument("--hessian", choices=("auto", "exact", "quasi-newton"), default="auto",
                   help="Hessian of the fit's NLP: quasi-newton (limited-memory, then "
                        "Gauss-Newton steps with exact sensitivities until one more step could "
                        "lower the chi-square by at most 1e-12), exact (second derivatives of "
                        "the model: slow to build on fine grids), auto (quasi-newton, then "
                        "exact if that does not converge; the default)")
    f.set_defaults(func=cmd_fit)

    from .reconcile import register as register_reconcile

    register_reconcile(subparsers)


if __name__ == "__main__":  # pragma: no cover
    from gtmms_casadi.cli import main

    sys.exit(main(["fit", *sys.argv[1:]]))
