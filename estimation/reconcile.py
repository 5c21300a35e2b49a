"""Survey reconciliation: ``gtmms reconcile CONFIG SURVEY.csv``.

A survey as a network (:mod:`estimation.network`).  A circuit config (``[flowsheet]``) gives
one node per unit and its streams (:func:`_network_layout`: screens, cyclones, sumps and
mixers conserve every size class; every mill - the file's own, each other ``gtmms_mill``
unit and each ``ball_mill_perfect_mixing`` unit, :attr:`MillModel.mill_names` - and a crusher
break particles and conserve only solids by component and water; a sump or mixer with
dilution water does not balance water).  The crash-stop contents (``contents``,
``holdup_t``, ``volumetric_fraction``) are the primary mill's; each mill's ``power_kw.<mill>``
and ``holdup_t.<mill>`` enter no balance and pass through.
The mill alone is one breaking node ``mill`` from the stream ``feed`` to the stream
``product`` (the discharge), and the inventories ``contents`` (the whole mill, as emptied at
a crash stop) and ``contents.K`` (segment K) attached to no node.  What balances, and so
what can be adjusted (for the mill alone; a circuit adds the balances of its units):

* across the mill, the solids of each component and the water (at steady state), **not** the
  size classes (breakage moves mass between them): so the product's composition is the
  feed's, and the product's flows the feed's.  These are redundant only if the survey
  measures the discharge (``product_rate_tph``, ``product_water_tph``) or gives the inputs
  a sigma;
* in every sized stream, the blend is the sum of its components size by size:
  ``P_blend(x) = sum_c w_c P_c(x)``, with ``w_c`` the feed blend in the feed and (by the
  mill's balance) in the product, and in the contents the in-mill composition, estimated
  from the data and tied to ``holdup_t``, ``holdup_t.<c>`` and
  ``volumetric_fraction.<c>`` (through the densities of the configuration); in a segment,
  a free composition.  This is where a mill survey is reconciled by size;
* composition sums to 1, ``holdup_t = sum_c holdup_t.<c>``; every distribution within
  0..100 % and monotone.

Exact values (not adjusted): the inputs ``feed_rate_tph``, ``water_tph``, ``blend.<c>`` when
the survey gives them without a sigma (as the fit takes them), and the configuration's blend
where the survey gives none.  A blend fraction given a sigma (in the file or by ``--sigma``)
makes the blend a measurement: fractions given without one share the largest given sigma,
fractions not given are unmeasured.  Sigmas of the measurements are the fit's
(:mod:`estimation.calibration`: ``--sigma``, then the file, then the defaults; a measured
discharge flow 5 % of its value, group ``flow_fraction``).  ``power_kw`` and
``speed_fraction`` enter no balance and are passed through.

The reconciled survey (``--out``) has the same columns, sizes and sigmas as the input, with
the reconciled values; notes at the top say it was reconciled and which measurements were
treated as gross errors.  ``gtmms fit`` reads it as it reads any survey.
"""

from __future__ import annotations

import datetime
import sys

import numpy as np

from gtmms_casadi.errors import InputError

from .network import BLEND, Measurement, Network, Node, Reconciler
from .survey import SizeData, Survey

#: Unit kinds that break particles (by size only the solids of each component and the water
#: balance across them); the mills are known to the model by name (``MillModel.mill_names``).
BREAKING_KINDS = ("gtmms_mill", "ball_mill_perfect_mixing", "crusher_whiten")


def _stream_name(key) -> str:
    if key.stream == "contents" and key.segment is not None:
        return f"contents.{key.segment}"
    return key.stream


def survey_network(model, survey: Survey, weights: dict | None = None):
    """(network, measurements, notes) of ``survey`` on ``model`` (a MillModel: components,
    densities, sieve range)."""
    from .observations import passing_sigma, sigma_settings

    survey.check_against(model)
    _check_size_table(survey)
    groups, over = sigma_settings(survey, weights)
    sc = survey.scalars
    C = list(model.components)
    notes = []
    feed, product, streams, nodes = _network_layout(model, survey)
    meas: list[Measurement] = _input_measurements(model, survey, over, feed, notes)
    inventories = set()
    meas += _flow_measurements(survey, groups, over, product)
    per_mill = survey.mill_quantities(model)
    contents_q = [q for q in sc if q.partition(".")[0] in ("holdup_t", "volumetric_fraction")
                  and q not in per_mill]
    if contents_q or any(_stream_name(s.key) == "contents" for s in survey.streams):
        streams.append("contents")
        inventories.add("contents")
    meas += _contents_measurements(survey, contents_q, groups, over)
    for s in survey.streams:
        name = _network_stream(s.key, feed, product)
        if name not in streams:
            streams.append(name)
            if name.startswith("contents"):
                inventories.add(name)
        sig = passing_sigma(s.key.label, groups, over)
        for x, v in zip(s.sizes_mm, s.passing_percent):
            meas.append(Measurement(("passing", name, s.key.component, float(x)), float(v), sig,
                                    f"{s.key.label} at {x:g} mm", "% passing"))
    passed = [q for q in sc if q in ("power_kw", "speed_fraction") or q in per_mill]
    if passed:
        notes.append(f"{', '.join(passed)}: in no balance, passed through unchanged")
    # a one-component model may call its component "blend" (all the ore): in the network
    # the component gets another name, the survey's "blend" columns stay the blend
    net_C = ["ore"] if C == [BLEND] else C
    net = Network(components=net_C, streams=streams, nodes=nodes, inventories=inventories,
                  densities={c: float(d) for c, d in zip(net_C, model.density)})
    return net, meas, notes


def _check_size_table(survey: Survey):
    """Every row of the survey's size table measured in some stream (else it cannot be
    balanced)."""
    if survey.table_sizes_mm is not None:
        have = {float(x) for s in survey.streams for x in s.sizes_mm}
        for x in survey.table_sizes_mm:
            if float(x) not in have:
                raise InputError(f"{survey.name}: size {x:g} mm is measured in no stream (an "
                                 f"empty row of the size table): it cannot be balanced; drop "
                                 f"the row")


def _input_sigma(survey: Survey, over: dict, q: str):
    """Sigma of the input ``q``: ``--sigma``, then the file; None (exact) if neither."""
    if q in over:
        return float(over[q])
    return survey.sigmas.get(q)


def _input_measurements(model, survey: Survey, over: dict, feed: str, notes: list) -> list:
    """The fresh feed's rate, water and blend (exact unless given a sigma); what is not
    measured goes to ``notes``."""
    sc = survey.scalars
    meas = []
    if "feed_rate_tph" in sc:
        meas.append(Measurement(("total", feed), sc["feed_rate_tph"],
                                _input_sigma(survey, over, "feed_rate_tph"), "feed_rate_tph",
                                "t/h"))
    else:
        notes.append("feed_rate_tph not in the survey: the feed rate is not measured")
    if "water_tph" in sc:
        meas.append(Measurement(("water", feed), sc["water_tph"],
                                _input_sigma(survey, over, "water_tph"), "water_tph", "t/h"))
    if len(model.components) > 1:
        meas += _blend_measurements(model, survey, over, feed, notes)
    return meas


def _blend_measurements(model, survey: Survey, over: dict, feed: str, notes: list) -> list:
    """The feed's mass fractions: the survey's, or the configuration's where it gives not all
    of them and none with a sigma."""
    from .observations import survey_inputs

    sc = survey.scalars
    C = list(model.components)
    meas = []
    given = {c: sc[f"blend.{c}"] for c in C if f"blend.{c}" in sc}
    with_sigma = any(_input_sigma(survey, over, f"blend.{c}") is not None for c in given)
    if with_sigma or len(given) == len(C):
        # a blend assayed with a sigma: the fractions given without one share it
        sigmas = [_input_sigma(survey, over, f"blend.{c}") for c in given]
        shared = max((x for x in sigmas if x is not None), default=None)
        for (c, v), sg in zip(given.items(), sigmas):
            meas.append(Measurement(("fraction", feed, c), v,
                                    shared if sg is None else sg, f"blend.{c}", "-"))
    else:
        u, _ = survey_inputs(model, survey)
        blend = model.layout.inputs.get(u, "blend")
        for c, v in zip(C, blend):
            meas.append(Measurement(("fraction", feed, c), float(v), None,
                                    f"blend.{c}", "-"))
        if len(given) < len(C):
            notes.append("blend fractions not in the survey taken from the configuration "
                         "(as the fit takes them)")
    return meas


def _flow_measurements(survey: Survey, groups: dict, over: dict, product) -> list:
    """The measured flows: the product's solids and water, then each named stream's."""
    from .observations import scalar_sigma

    sc = survey.scalars
    meas = []
    for q, kind in (("product_rate_tph", "total"), ("product_water_tph", "water")):
        if q in sc:
            meas.append(Measurement((kind, _product(product, q)), sc[q],
                                    scalar_sigma(survey, q, groups, over), q, "t/h"))
    for q, name in survey.stream_flows().items():
        kind = "total" if q.startswith("rate_tph.") else "water"
        meas.append(Measurement((kind, name), sc[q], scalar_sigma(survey, q, groups, over), q,
                                "t/h"))
    return meas


def _contents_measurements(survey: Survey, contents_q: list, groups: dict, over: dict) -> list:
    """The mill contents' hold-ups (total, by component) and volumetric fractions."""
    from .observations import scalar_sigma

    sc = survey.scalars
    meas = []
    for q in contents_q:
        head, _, c = q.partition(".")
        sig = scalar_sigma(survey, q, groups, over)
        if head == "holdup_t" and not c:
            meas.append(Measurement(("total", "contents"), sc[q], sig, q, "t"))
        elif head == "holdup_t":
            meas.append(Measurement(("amount", "contents", c), sc[q], sig, q, "t"))
        else:
            meas.append(Measurement(("volume_fraction", "contents", c), sc[q], sig, q, "-"))
    return meas


def _network_stream(key, feed: str, product) -> str:
    """The network's name of a sized survey stream (its ``feed``/``product`` the circuit's)."""
    name = _stream_name(key)
    if name == "feed":
        return feed
    if name == "product":
        return _product(product, key.label)
    return name


def _network_layout(model, survey: Survey):
    """(fresh feed stream, product stream or None, streams, nodes) of the balance: the mill
    alone (feed -> mill -> product), or a circuit's flowsheet, every unit a node (the mill
    and a crusher break particles: only mass by component and water balance there; a sump or
    mixer with dilution water does not balance water, the water added being unmeasured).
    Every mill of the circuit breaks (the model's :attr:`~MillModel.mill_names`: the file's own
    mill, the other ``gtmms_mill`` units and the perfect-mixing ball mills), whatever its
    kind."""
    if not model.is_circuit:
        return "feed", "product", ["feed", "product"], [
            Node("mill", ("feed",), ("product",), conserves_size=False)]
    fs = model.flowsheet
    g = fs.graph
    breaking = set(model.mill_names) | {n for n, unit in g.units.items()
                                        if unit.kind in BREAKING_KINDS}
    nodes = []
    for name, unit in g.units.items():
        inputs = tuple(n for names in g.inlet_streams(name).values() for n in names)
        outputs = tuple(g.outlet_streams(name).values())
        nodes.append(Node(name, inputs, outputs, conserves_size=name not in breaking,
                          conserves_water=unit.parameters.get("water_addition_tph", 0.0) == 0))
    products = g.products
    return fs.feed, (products[0] if len(products) == 1 else None), list(fs.stream_names), nodes


def _product(product: str | None, what: str) -> str:
    if product is None:
        raise InputError(f"{what}: the circuit has several product streams; name the stream "
                         f"(e.g. rate_tph.<stream>, <stream>.blend)")
    return product


def reconcile_survey(model, survey: Survey, weights: dict | None = None,
                     eliminate: bool = True):
    """Reconcile ``survey`` (see the module docstring); returns the
    :class:`~estimation.network.Reconciliation` with ``notes`` extended."""
    net, meas, notes = survey_network(model, survey, weights)
    result = Reconciler(net, meas).solve(eliminate=eliminate)
    result.notes = notes + result.notes
    result.network = net
    result.survey_name = survey.name
    return result


def reconciled_survey(survey: Survey, result, source: str | None = None) -> Survey:
    """``survey`` with the reconciled values (same columns, sizes, sigmas, notes first)."""
    by_label = {m["label"]: m for m in result.measurements}
    scalars = {}
    for q, v in survey.scalars.items():
        m = by_label.get(q)
        scalars[q] = float(m["reconciled"]) if m is not None and m["sigma"] is not None else v
    streams = []
    for s in survey.streams:
        vals = []
        for x, v in zip(s.sizes_mm, s.passing_percent):
            m = by_label[f"{s.key.label} at {x:g} mm"]
            vals.append(m["reconciled"])
        # IPOPT's point honours the bounds and the monotone order to its tolerance; make both
        # exact so that the file reads back
        vals = np.minimum.accumulate(np.clip(np.array(vals), 0.0, 100.0))
        streams.append(SizeData(s.key, s.sizes_mm.copy(), vals))
    gross = ", ".join(f"{g['label']} (measured {g['measured']:.6g}, reconciled "
                      f"{g['reconciled_without_it']:.6g})" for g in result.gross_errors)
    notes = list(survey.notes) + [
        f"RECONCILED by gtmms reconcile from {source or survey.name} on "
        f"{datetime.date.today()}: chi-square {result.first['chi_square']:.4g} on "
        f"{result.first['dof']} dof before, {result.chi_square:.4g} on {result.dof} after "
        f"elimination",
        "gross errors (treated as unmeasured, written as reconciled from the rest): "
        + (gross or "none"),
    ]
    return Survey(name=survey.name, streams=streams, scalars=scalars,
                  sigmas=dict(survey.sigmas), notes=notes)


# ----------------------------------------------------------------------------- reporting

def print_summary(result, survey: Survey, out=None, network=None):
    out = out or sys.stdout
    p = lambda *a: print(*a, file=out)  # noqa: E731
    f = result.first
    cons = ", ".join(f"{v} {k}" for k, v in result.constraints.items())
    n_meas = sum(1 for m in result.measurements if m["sigma"] is not None)
    nodes = network.nodes if network is not None else [Node("mill", ("feed",), ("product",),
                                                            conserves_size=False)]
    if len(nodes) == 1:
        p(f"{survey.name}: reconciled over the mill (feed -> product; breaking node: solids by "
          f"component and water balance, sizes do not)")
    else:
        breaking = [n.name for n in nodes if not n.conserves_size]
        no_water = [n.name for n in nodes if not n.conserves_water]
        p(f"{survey.name}: reconciled over the circuit's {len(nodes)} units (by size at "
          f"{', '.join(n.name for n in nodes if n.conserves_size)}; solids by component and "
          f"water only at {', '.join(breaking)}"
          + (f"; water not balanced at {', '.join(no_water)} (water added)" if no_water else "")
          + ")")
    p(f"  constraints: {cons}")
    p(f"  {n_meas} measurements with sigmas, {f['n_redundant']} redundant; IPOPT "
      f"{result.status}, {result.iterations} iterations, {result.wall_s:.2f} s")
    if f["dof"] == 0:
        p("  global test: 0 degrees of freedom: nothing is redundant, nothing adjusted")
    else:
        verdict = "passes" if f["chi_square"] <= f["chi_square_critical_95"] else \
            "FAILS (gross error likely)"
        p(f"  global test: chi-square {f['chi_square']:.4g} on {f['dof']} dof (p = "
          f"{f['p_value']:.3g}; 95 % point {f['chi_square_critical_95']:.4g}): {verdict}")
        zc = f["z_critical"]
        p(f"  measurement test (normalised adjustment, Sidak over {f['n_redundant']}): "
          f"|z| > {zc['0.95']:.2f} at 95 %, {zc['0.99']:.2f} at 99 %")
        p("  largest normalised adjustments (reconciled - measured; a set in brackets cannot "
          "be told apart by the balances):")
        shown, groups = set(), 0
        for row in f["largest"]:
            if row["label"] in shown or groups == 5:
                continue
            groups += 1
            members = [row] + [r for r in f["largest"] if r["label"] in row["equivalent"]]
            shown.update(r["label"] for r in members)
            for j, r in enumerate(members):
                m = result.measurement(r["label"])
                flag = " GROSS ERROR (99 %)" if m["flagged_99"] else \
                    (" GROSS ERROR (95 %)" if m["flagged_95"] else "")
                lead = "  [ " if len(members) > 1 and j == 0 else \
                    ("    " if len(members) > 1 else "  ")
                p(f"  {lead}{r['label']}: {m['measured']:.5g} -> {r['reconciled']:.5g} "
                  f"{m['unit']} ({r['adjustment_sigmas']:+.2f} sigma, z "
                  f"{r['normalised']:+.2f}){flag}")
            missing = [e for e in row["equivalent"] if e not in shown]
            if missing:
                p(f"      also: {', '.join(missing)}")
            if len(members) > 1:
                p("    ]")
    for g in result.gross_errors:
        eq = f" (or {', '.join(g['equivalent'])})" if g["equivalent"] else ""
        p(f"  gross error: {g['label']}{eq}: measured {g['measured']:.5g}, the rest of the "
          f"data say {g['reconciled_without_it']:.5g} (error {g['estimated_error']:+.4g} = "
          f"{g['estimated_error_sigmas']:+.2f} sigma); chi-square {g['chi_square_before']:.4g}"
          f" -> {g['chi_square_after']:.4g} on {g['dof_after']} dof")
    if result.gross_errors:
        p(f"  after elimination: chi-square {result.chi_square:.4g} on {result.dof} dof "
          f"(95 % point {result.chi_square_critical:.4g}): "
          + ("passes" if result.passes_global_test else "still fails"))
    est = [u for u in result.unmeasured if u["key"][0] in ("fraction", "total", "water")]
    known = [u for u in est if u.get("determined", True)]
    free = [u for u in est if not u.get("determined", True)]
    if known:
        p("  estimated, not measured: " + "; ".join(f"{u['label']} {u['value']:.4g}"
                                                   for u in known))
    if free:
        # the balances hold along a line of these values: a number printed would read as
        # an estimate the data do not support
        p("  not determined by the data (unmeasured, and the balances leave them free; "
          "measure them to estimate them): " + "; ".join(u["label"] for u in free))
    for n in result.notes:
        p(f"  note: {n}")


def plot_reconciliation(result, survey: Survey, path, dpi: int = 120):
    """Measured (markers) and reconciled (line) distributions per sized stream, gross errors
    circled."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    streams = survey.streams
    rows = []
    for s in streams:
        if _stream_name(s.key) not in rows:
            rows.append(_stream_name(s.key))
    comps = sorted({s.key.component for s in streams}, key=lambda c: (c == BLEND, c))
    fig, axes = plt.subplots(len(rows), len(comps), figsize=(4.2 * len(comps), 3.3 * len(rows)),
                             squeeze=False, sharex=True, sharey=True)
    gross = {g["label"] for g in result.gross_errors}
    for i, st in enumerate(rows):
        for j, c in enumerate(comps):
            ax = axes[i, j]
            ax.set_xscale("log")
            ax.set_ylim(0, 102)
            ax.grid(True, which="both", alpha=0.3)
            ax.set_title(f"{st}: {c}", fontsize=9)
            data = [s for s in streams if _stream_name(s.key) == st and s.key.component == c]
            if not data:
                ax.text(0.5, 0.5, "not measured", transform=ax.transAxes, ha="center",
                        color="grey")
                continue
            s = data[0]
            labels = [f"{s.key.label} at {x:g} mm" for x in s.sizes_mm]
            rec = [result.measurement(lb)["reconciled"] for lb in labels]
            ax.plot(s.sizes_mm, s.passing_percent, "o", color="tab:red", ms=4, label="measured")
            ax.plot(s.sizes_mm, rec, "-", color="tab:blue", lw=1.2, label="reconciled")
            for x, y, lb in zip(s.sizes_mm, s.passing_percent, labels):
                if lb in gross:
                    ax.plot([x], [y], "o", ms=12, mfc="none", mec="k", mew=1.5)
            if i == len(rows) - 1:
                ax.set_xlabel("Size [mm]")
            if j == 0:
                ax.set_ylabel("Cumulative passing [%]")
    from gtmms_casadi.plotting import log_size_ticks

    sizes = [x for s in streams for x in s.sizes_mm]
    low, high = min(sizes) * 0.8, max(sizes) * 1.25
    for ax in axes.ravel():
        ax.set_xlim(low, high)
        log_size_ticks(ax, low, high)      # plain labels: 0.1, 0.3, 1 mm
    axes[0, 0].legend(fontsize=8, loc="upper left")
    fig.suptitle(f"{survey.name}:\nchi-square {result.first['chi_square']:.3g} on "
                 f"{result.first['dof']} dof; gross errors circled", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return fig


# ----------------------------------------------------------------------------- command

def cmd_reconcile(args) -> int:
    from gtmms_casadi.cli import _save_plot, _write_json
    from gtmms_casadi.config import load_config
    from gtmms_casadi.mill import MillModel
    from gtmms_casadi.outputs import Output, check_outputs, write_text

    from .options import _float, _pairs
    from .survey import format_survey, read_survey

    if args.out is not None and not args.out.lower().endswith(".csv"):
        raise InputError(f"--out {args.out}: the file name must end in .csv")
    # every output checked before any work (folder, extension, not an input, not each other)
    check_outputs([Output("--out", args.out, "table"), Output("--json", args.json, "json", True),
                   Output("--plot", args.plot, "figure")], [args.config, args.survey])
    config = load_config(args.config)
    survey = read_survey(args.survey)
    model = MillModel(config)
    weights = {k: _float(v, f"--sigma {k}") for k, v in _pairs(args.sigma, "--sigma").items()}
    result = reconcile_survey(model, survey, weights, eliminate=not args.keep_all)
    report = {"survey": survey.name, "config": config.name, **result.report()}
    _write_json(report, args.json)
    if args.out:
        write_text(args.out, format_survey(reconciled_survey(survey, result, args.survey)))
    if args.plot:
        _save_plot(plot_reconciliation, args.plot, result, survey)
    if args.json != "-":
        print_summary(result, survey, network=getattr(result, "network", None))
        if args.out:
            print(f"  reconciled survey: {args.out}")
        if args.plot:
            print(f"  plot: {args.plot}")
    return 0


def register(subparsers) -> None:
    from gtmms_casadi.cli import add_output_arguments, subcommand

    r = subcommand(
        subparsers, "reconcile",
        "adjust a survey to the nearest mass-balanced set; flag gross errors",
        "Weighted least squares of the survey's flows, compositions and size distributions "
        "subject to the mass balances of the plant the config describes: the mill alone "
        "(feed -> mill -> product), or a circuit ([flowsheet]) with every unit a node "
        "(screens, cyclones, sumps and mixers balance size class by size class; every mill "
        "(gtmms_mill and ball_mill_perfect_mixing units) and a crusher break particles, so "
        "only solids by component and water balance there; "
        "water added at a sump or mixer is unmeasured); in every stream the blend is the sum "
        "of its components size by size, every distribution 0..100 % and monotone. Solved by "
        "IPOPT; adjustments in sigmas, the global chi-square test and the measurement test "
        "(Sidak-corrected normalised adjustments), serial elimination of gross errors. "
        "Survey columns may name any stream of the circuit (e.g. overflow.blend). "
        "See docs/calibration.md.")
    r.add_argument("config", metavar="CONFIG.toml",
                   help="mill or circuit ([flowsheet]) configuration: the balances' "
                        "network, components, densities, sieve range")
    r.add_argument("survey", metavar="SURVEY.csv", help="plant survey (docs/calibration.md)")
    r.add_argument("--sigma", action="append", metavar="KEY=SIGMA",
                   help="standard deviation of a measurement, as for gtmms fit (group "
                        "passing_percent, holdup_fraction, volumetric_fraction, "
                        "flow_fraction, or a stream/quantity of the survey; an input such as "
                        "feed_rate_tph or blend.silicate given a sigma is adjusted too); "
                        "repeatable")
    r.add_argument("--keep-all", action="store_true",
                   help="no serial elimination: reconcile with every measurement")
    r.add_argument("--out", metavar="RECONCILED.csv",
                   help="write the reconciled survey (the format gtmms fit reads; never one "
                        "of the inputs)")
    add_output_arguments(r, "measured and reconciled size distributions")
    r.set_defaults(func=cmd_reconcile)
