"""Write a SYNTHETIC survey (generated from the model, never measured) as a survey CSV.

    python -m estimation.synthesize CONFIG OUT.csv [--set NAME=VALUE ...] [--feed-rate T]
        [--blend NAME=FRACTION ...] [--water T] [--contents SEGMENT ...] [--noise] [--seed N]
        [--gross STREAM@SIZE=ERROR ...] [--streams STREAM ...] [--components NAME ...]
        [--flows STREAM ...]

The 'true' mill is CONFIG with the ``--set`` parameter values; its steady state is sampled at
the ISO 565 test sieves inside the model's size range (product, and the contents of the
given segments, per component and blend) together with power, hold-up and the in-mill
volumetric fraction.  ``--noise`` adds independent Gaussian noise (1 % passing, 2 % of the
power, 5 % of the hold-up, 0.01 volumetric fraction, 3 % of a stream's flow; see
:func:`synthetic_survey`).  The file's comments record the command, the
true values and the seed, and call the survey SYNTHETIC.

A circuit (``[flowsheet]``): ``--streams`` names the sized streams (any stream of the
circuit; default ``product``, the circuit product), ``--components`` the sized columns
(default every component and ``blend``), ``--flows`` the streams whose solids and water
flows are measured (``rate_tph.<stream>``, ``water_tph.<stream>``); a circuit with several
mills has each mill's power and hold-up (``power_kw.<mill>``, ``holdup_t.<mill>``) in place
of the primary mill's ``power_kw`` and ``holdup_t``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gtmms_casadi.errors import InputError

from .calibration import model_observation, model_scalar
from .survey import BLEND, SizeData, StreamKey, Survey, _number, iso_sieves_within, write_survey


#: Default noise of ``--noise`` (standard deviations; flow_fraction of a measured flow).
NOISE = {"passing_percent": 1.0, "power_fraction": 0.02, "holdup_fraction": 0.05,
         "volumetric_fraction": 0.01, "flow_fraction": 0.03}


def default_scalars(model) -> tuple[str, ...]:
    """The measured scalars of a synthetic survey: power, hold-up and volumetric fraction;
    with several mills each mill's power and hold-up (``mill_power_kw``, ``mill_holdup_t``)
    in place of the primary mill's."""
    if model.is_circuit and len(model.mill_names) > 1:
        return ("mill_power_kw", "mill_holdup_t", "volumetric_fraction")
    return ("power_kw", "holdup_t", "volumetric_fraction")


def synthetic_survey(ss, *, sizes_mm=None, streams=("product",), components=None,
                     contents_segments=(), scalars=None,
                     noise: dict | None = None, seed: int | None = None,
                     name: str = "synthetic survey", notes=(),
                     gross: dict | None = None, flows=()) -> Survey:
    """A survey generated from a steady state ``ss`` (a SteadyState): SYNTHETIC, not measured.

    ``sizes_mm``: the sizes (default: the model's sieves); ``streams``: "feed", "product",
    "contents"; ``components``: the component columns (default every component and
    "blend"); ``contents_segments``: 1-based segments whose contents are sized;
    ``scalars``: which measurements to include ("power_kw", "holdup_t",
    "volumetric_fraction": all components but the last, whose fraction is 1 minus theirs;
    in a circuit "mill_power_kw", "mill_holdup_t": ``power_kw.<mill>``, ``holdup_t.<mill>``
    of every mill; default :func:`default_scalars`); ``flows``: circuit streams whose
    solids and water flows (t/h) are written (``rate_tph.<stream>``,
    ``water_tph.<stream>``).  The inputs (feed rate, water, speed, blend) are always written.

    ``noise``: None (exact data) or standard deviations (:data:`NOISE`: {"passing_percent":
    1.0, "power_fraction": 0.02, "holdup_fraction": 0.05, "volumetric_fraction": 0.01,
    "flow_fraction": 0.03}); noise is
    independent and Gaussian on each reported number (the calibration's error model), drawn
    with ``numpy.random.default_rng(seed)``.  Points whose exact % passing lies within three
    standard deviations of 0 or 100 are left out of a noisy survey (noise there would leave
    the 0..100 range, and such points carry little information), as are points closer than
    four standard deviations to the previous kept size (noise would break the monotone
    order); the sigmas of the scalars are written to the scalar table.

    ``gross``: planted gross errors {(stream label, size_mm): error in % passing} added to
    the (noisy) value at that point, e.g. ``{("product.blend", 0.25): 6.0}``; the point must
    be in the survey and the result must stay monotone and within 0..100.
    """
    model = ss.model
    rng = np.random.default_rng(seed)
    sig = dict(noise or {})
    comps = list(model.components) + [BLEND] if components is None else list(components)
    sizes = model.sizes.sieves if sizes_mm is None else np.sort(np.asarray(sizes_mm, float))[::-1]
    sieves = model.sizes.sieves
    if np.any(sizes > sieves[0] * (1 + 1e-12)) or np.any(sizes < sieves[-1] * (1 - 1e-12)):
        raise InputError(f"sizes_mm must lie inside the model's sieve range "
                         f"[{sieves[-1]:.4g}, {sieves[0]:.4g}] mm")
    keys = []
    for st in streams:
        keys += [StreamKey(st, c) for c in comps]
    for k in contents_segments:
        keys += [StreamKey("contents", c, int(k)) for c in comps]
    out_streams = []
    s_pass = sig.get("passing_percent")
    for key in keys:
        exact = np.array([model_observation(ss, key, x) for x in sizes])
        if s_pass:
            keep = _informative(exact, s_pass)
            vals = exact[keep] + rng.normal(0.0, s_pass, keep.sum())
            xs = sizes[keep]
        else:
            vals, xs = exact, sizes
        if xs.size:
            out_streams.append(SizeData(key, xs.copy(), vals))
    for (label, x), err in (gross or {}).items():
        hit = [s for s in out_streams if s.key.label == label]
        idx = np.flatnonzero(np.isclose(hit[0].sizes_mm, x, rtol=1e-9)) if hit else []
        if not len(idx):
            raise InputError(f"gross error at {label} {x:g} mm: no such point in the survey "
                             f"(points: {[(s.key.label, list(s.sizes_mm)) for s in out_streams]})")
        hit[0].passing_percent[idx[0]] += float(err)
    sc, sigmas = _scalars(ss, default_scalars(model) if scalars is None else scalars, sig)
    sigmas.update(_flows(ss, flows, sig, sc))
    for q, s in sigmas.items():
        sc[q] = float(sc[q] + rng.normal(0.0, s))
    return Survey(name=name, streams=out_streams, scalars=sc, sigmas=sigmas, notes=list(notes))


def _scalars(ss, scalars, sig: dict) -> tuple[dict, dict]:
    """The inputs and the measured scalars of a synthetic survey (exact), and the sigmas of
    the measured ones (with noise)."""
    model = ss.model
    L = model.layout
    sc: dict[str, float] = {
        "feed_rate_tph": ss.feed_rate_tph,
        "water_tph": float(L.inputs.get(ss.u, "water")),
        "speed_fraction": float(L.inputs.get(ss.u, "speed")),
    }
    if len(model.components) > 1:
        for c, v in zip(model.components, L.inputs.get(ss.u, "blend")):
            sc[f"blend.{c}"] = float(v)
    wanted = [q for q in ("power_kw", "holdup_t") if q in scalars]
    for head in ("power_kw", "holdup_t"):
        if f"mill_{head}" in scalars:
            if not model.is_circuit:
                raise InputError(f"scalars: mill_{head} needs a circuit ([flowsheet])")
            wanted += [f"{head}.{mill}" for mill in model.mill_names]
    sigmas = {}
    group = {"power_kw": "power_fraction", "holdup_t": "holdup_fraction"}
    exact = {"power_kw": ss.power_kw, "holdup_t": ss.holdup_t()}   # the report's own numbers
    for q in wanted:
        sc[q] = exact[q] if q in exact else model_scalar(ss, q)
        if sig.get(group[q.partition(".")[0]]):
            sigmas[q] = sig[group[q.partition(".")[0]]] * sc[q]
    if "volumetric_fraction" in scalars and len(model.components) > 1:
        # the last component's fraction is 1 - the others': not an independent measurement
        for c in model.components[:-1]:
            q = f"volumetric_fraction.{c}"
            sc[q] = model_scalar(ss, q)
            if sig.get("volumetric_fraction"):
                sigmas[q] = sig["volumetric_fraction"]
    return sc, sigmas


def _flows(ss, flows, sig: dict, sc: dict) -> dict:
    """The solids and water flows (t/h) of the circuit streams ``flows`` into ``sc``; their
    sigmas (``flow_fraction`` of the value) where there is noise."""
    model = ss.model
    if flows and not model.is_circuit:
        raise InputError("--flows: named streams need a circuit ([flowsheet])")
    names = model.flowsheet.stream_names if flows else []
    C = len(model.components)
    solids = np.atleast_2d(ss.outputs.get("stream_solids_tph", np.zeros((0, 0))))
    water = np.atleast_1d(ss.outputs.get("stream_water_tph", np.zeros(0)))
    sigmas = {}
    for name in flows:
        if name not in names:
            raise InputError(f"--flows: unknown stream {name!r}; the circuit's streams are {names}")
        k = names.index(name)
        for q, v in ((f"rate_tph.{name}", float(solids[k * C:(k + 1) * C].sum())),
                     (f"water_tph.{name}", float(water[k]))):
            sc[q] = v
            if sig.get("flow_fraction"):
                sigmas[q] = sig["flow_fraction"] * v
    return sigmas


def _informative(exact: np.ndarray, sigma: float) -> np.ndarray:
    """Points kept in a noisy synthetic survey: exact passing at least 3 sigma inside 0..100
    and at least 4 sigma below the previous kept point (chosen from the exact values, so
    the choice does not depend on the noise and biases nothing; noise then breaks the
    monotone order of two neighbours with probability ~0.2 %)."""
    keep = np.zeros(exact.size, dtype=bool)
    last = np.inf
    for i, v in enumerate(exact):
        if 3 * sigma < v < 100 - 3 * sigma and last - v >= 4 * sigma:
            keep[i] = True
            last = v
    return keep




def _check_streams(model, streams, components=None) -> None:
    """``--streams``: product, feed or a stream of the circuit; ``--components``: the model's
    components or blend (InputError naming it)."""
    allowed = ["product", "feed"] + (list(model.flowsheet.stream_names) if model.is_circuit
                                     else [])
    for st in streams:
        if st not in allowed:
            raise InputError(f"--streams: unknown stream {st!r}; allowed: {allowed}")
    names = list(model.components) + [BLEND]
    for c in components or ():
        if c not in names:
            raise InputError(f"--components: unknown column {c!r}; allowed: {names}")


def _parser():
    """The command line of :func:`main`."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m estimation.synthesize",
                                 description="write a SYNTHETIC survey from a model steady state")
    ap.add_argument("config")
    ap.add_argument("out")
    ap.add_argument("--set", nargs="+", default=[], metavar="NAME=VALUE",
                    help="model parameters (config key paths) of the 'true' mill")
    ap.add_argument("--feed-rate", type=float)
    ap.add_argument("--blend", nargs="+", default=[], metavar="NAME=FRACTION",
                    help="feed blend of the survey (default: the config's)")
    ap.add_argument("--water", type=float, help="water addition, t/h (default: the config's "
                    "ratio to the feed)")
    ap.add_argument("--gross", nargs="+", default=[], metavar="STREAM@SIZE=ERROR",
                    help="plant a gross error: add ERROR %% passing to the point of STREAM "
                         "(e.g. product.blend) at SIZE mm, e.g. product.blend@0.25=6")
    ap.add_argument("--contents", nargs="*", type=int, default=[], metavar="SEGMENT",
                    help="also size the mill contents of these segments (1 = feed end)")
    ap.add_argument("--streams", nargs="+", default=["product"], metavar="STREAM",
                    help="sized streams: product, feed, or any stream of a circuit "
                         "(default: product)")
    ap.add_argument("--components", nargs="+", default=None, metavar="NAME",
                    help="sized columns: components and/or blend (default: all and blend)")
    ap.add_argument("--flows", nargs="+", default=[], metavar="STREAM",
                    help="circuit streams whose solids and water flows are measured")
    ap.add_argument("--noise", action="store_true",
                    help="add Gaussian noise: 1 %% passing, 2 %% power, 5 %% hold-up, 0.01 "
                         "volumetric fraction, 3 %% of a measured flow")
    ap.add_argument("--seed", type=int, default=1)
    return ap


def main(argv=None) -> int:
    """``python -m estimation.synthesize CONFIG OUT.csv [--set NAME=VALUE ...] [--noise]``:
    write a SYNTHETIC survey from the steady state of CONFIG (parameters overridden by
    ``--set``)."""
    import datetime
    import sys

    from gtmms_casadi.config import load_config
    from gtmms_casadi.errors import SolverError
    from gtmms_casadi.mill import MillModel
    from gtmms_casadi.steady_state import SteadyStateSolver

    args = _parser().parse_args(argv)
    try:
        values = {}
        for item in args.set:
            k, _, v = item.partition("=")
            values[k] = _number(v, f"--set {k}: ")
        blend = {}
        for item in args.blend:
            k, _, v = item.partition("=")
            blend[k] = _number(v, f"--blend {k}: ")
        gross = {}
        for item in args.gross:
            where, _, v = item.partition("=")
            label, _, x = where.partition("@")
            gross[(label, _number(x, f"--gross {where}: size: "))] = _number(v, f"--gross {where}: ")
        model = MillModel(load_config(args.config))
        p = model.parameter_values(values)
        ss = SteadyStateSolver(model).solve(model.inputs(feed_rate=args.feed_rate,
                                                         blend=blend or None, water=args.water), p)
        noise = dict(NOISE) if args.noise else None
        settings = ", ".join(f"{k} = {v:g}" for k, v in values.items()) or "the config's values"
        notes = [f"SYNTHETIC survey: generated from the model, NOT measured ({datetime.date.today()})",
                 f"command: python -m estimation.synthesize {' '.join(argv or sys.argv[1:])}",
                 f"config {args.config}; true parameters: {settings}",
                 "noise: " + ("Gaussian, seed %d: %s" % (args.seed, noise) if noise else "none")]
        if gross:
            notes.append("PLANTED gross error(s): " + ", ".join(
                f"{lab} at {x:g} mm {e:+g} % passing" for (lab, x), e in gross.items()))
        _check_streams(model, args.streams, args.components)
        sv = synthetic_survey(ss, sizes_mm=iso_sieves_within(model), streams=args.streams,
                              components=args.components, contents_segments=args.contents,
                              noise=noise, seed=args.seed, name=Path(args.out).name,
                              notes=notes, gross=gross, flows=args.flows)
        write_survey(sv, args.out)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except SolverError as exc:
        print(f"solver error: {exc}", file=sys.stderr)
        return 3
    print(f"wrote {args.out}: {sv.n_points()} size points in {len(sv.streams)} streams, "
          f"{len(sv.scalars)} scalars (feed {ss.feed_rate_tph:g} t/h, power {ss.power_kw:.0f} kW, "
          f"hold-up {ss.holdup_t():.1f} t)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
