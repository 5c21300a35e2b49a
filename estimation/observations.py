"""What a survey measures, as rows of the calibration's least-squares problem.

:class:`Observables` stacks every quantity a survey can measure as one CasADi function
Y(x, u, p) of the model (passing of product, contents and feed per component and blend,
power, hold-up, volumetric fraction); :func:`observation_set` turns a survey into the rows H
(interpolation to the survey's points), measured values and sigmas; the sigma rules
(:data:`DEFAULT_SIGMAS`, :func:`sigma_settings`, :func:`passing_sigma`,
:func:`scalar_sigma`) are shared by the fit (:mod:`estimation.calibration`) and the
reconciliation (:mod:`estimation.reconcile`).  See :mod:`estimation.calibration` for the
definitions and the defaults.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass

import casadi as ca
import numpy as np

from gtmms_casadi.errors import InputError
from gtmms_casadi.layout import VectorLayout
from gtmms_casadi.steady_state import SteadyState

from .survey import BLEND, StreamKey, Survey

#: Default standard deviations of the measurements (see the module docstring).
DEFAULT_SIGMAS = {
    "passing_percent": 1.0,      # % passing, absolute
    "power_fraction": 0.02,      # of the measured power
    "holdup_fraction": 0.05,     # of the measured hold-up
    "volumetric_fraction": 0.02,  # absolute
    "flow_fraction": 0.05,       # of a measured flow (reconciliation only)
}


# ----------------------------------------------------------------------------- observables

class Observables:
    """Every quantity a survey can measure, as one CasADi vector Y(x, u, p) of the model.

    Blocks (a :class:`~gtmms_casadi.layout.VectorLayout`; passing in %, rows = components,
    last row = blend): ``product`` (C+1, n), ``contents`` (C+1, n) of the whole mill,
    ``contents_segment`` (K, C+1, n), ``feed`` (C+1, n), ``power_kw``, ``holdup_t``,
    ``holdup_component_t`` (C), ``volumetric_fraction`` (C); a circuit adds
    ``circuit_stream`` (S, C+1, n) and, by mill (:attr:`MillModel.mill_names`, the primary
    first), ``mill_power_kw`` (M) and ``mill_holdup_t`` (M).
    """

    def __init__(self, model):
        self.model = model
        L, sizes = model.layout, model.sizes
        C, K, n = L.C, L.K, L.n
        self.streams = model.flowsheet.stream_names if model.is_circuit else []
        S = len(self.streams)
        x = ca.SX.sym("x", L.state.size)
        u = ca.SX.sym("u", L.inputs.size)
        p = ca.SX.sym("p", len(model.parameters))
        out = model.outputs(x=x, u=u, p=p)
        self.mills = list(model.mill_names) if "mill_power_kw" in out else []
        M = len(self.mills)
        self.layout = VectorLayout([
            ("product", (C + 1, n)), ("contents", (C + 1, n)),
            ("contents_segment", (K, C + 1, n)), ("feed", (C + 1, n)),
            ("power_kw", ()), ("holdup_t", ()), ("holdup_component_t", (C,)),
            ("volumetric_fraction", (C,)), *([("circuit_stream", (S, C + 1, n))] if S else []),
            *([("mill_power_kw", (M,)), ("mill_holdup_t", (M,))] if M else []),
        ])
        blend_in = u[L.inputs.slice("blend")]
        feed_ret = model.feed_retained
        # 0/0 guards as the model's own outputs use: an empty stream reads as the feed's shape
        nominal = np.array([model.config.feed["blend"][c] for c in model.components])
        guard = [1e-12 * feed_ret[c] for c in range(C)] + [1e-12 * (nominal @ feed_ret)]

        def pct(retained, row):
            return 100.0 * sizes.passing_from_retained(retained + guard[row])

        blocks = {"product": [100.0 * out["passing"][j, :].T for j in range(C + 1)]}
        whole = [sum(L.holdup(x, c, k) for k in range(K)) for c in range(C)]
        blocks["contents"] = [pct(whole[c], c) for c in range(C)] + [pct(sum(whole), C)]
        seg = []
        for k in range(K):
            hk = [L.holdup(x, c, k) for c in range(C)]
            seg += [pct(hk[c], c) for c in range(C)] + [pct(sum(hk), C)]
        blocks["contents_segment"] = seg
        feed_c = [ca.DM(100.0 * sizes.passing_from_retained(feed_ret[c] + guard[c]))
                  for c in range(C)]
        feed_blend = sum(blend_in[c] * ca.DM(feed_ret[c]) for c in range(C))
        blocks["feed"] = feed_c + [pct(feed_blend, C)]
        hold_c = [ca.sum1(w) for w in whole]
        vol = [hold_c[c] / model.density[c] for c in range(C)]
        vol_total = sum(vol)
        circuit = []
        for k in range(S):
            rows = [out["stream_solids_tph"][k * C + c, :].T for c in range(C)]
            circuit += [pct(rows[c], c) for c in range(C)] + [pct(sum(rows), C)]
        mills = [out["mill_power_kw"], out["mill_holdup_t"]] if M else []
        y = ca.vertcat(*[ca.vertcat(*blocks[b]) for b in
                         ("product", "contents", "contents_segment", "feed")],
                       out["power_kw"], sum(hold_c), *hold_c,
                       *[v / (vol_total + 1e-9) for v in vol], *circuit, *mills)
        assert y.numel() == self.layout.size
        self.function = ca.Function("observables", [x, u, p], [y], ["x", "u", "p"], ["y"])
        self.jac_x = ca.Function("dy_dx", [x, u, p], [ca.jacobian(y, x)])
        self.jac_p = ca.Function("dy_dp", [x, u, p], [ca.jacobian(y, p)])

    @classmethod
    def of(cls, model) -> "Observables":
        """The (cached) observables of a model: built once per model."""
        obs = _OBSERVABLES.get(model)
        if obs is None:
            obs = cls(model)
            _OBSERVABLES[model] = obs
        return obs

    def evaluate(self, x, u, p) -> np.ndarray:
        return np.array(self.function(x, u, p).full()).ravel()

    def _row_index(self, component: str) -> int:
        if component == BLEND:
            return self.model.layout.C
        return self.model.layout.component_index(component)

    def passing_row(self, key: StreamKey, size_mm: float) -> np.ndarray:
        """The row of H: % passing of ``key`` at ``size_mm`` as weights on Y."""
        n = self.model.layout.n
        j = self._row_index(key.component)
        if key.stream == "contents" and key.segment is not None:
            start = self.layout.index("contents_segment", key.segment - 1, j, 0)
        elif key.stream in self.streams:
            start = self.layout.index("circuit_stream", self.streams.index(key.stream), j, 0)
        else:
            start = self.layout.index(key.stream, j, 0)
        h = np.zeros(self.layout.size)
        # passing_at on the identity gives its interpolation weights on the sieve values
        h[start:start + n] = self.model.passing_at(np.eye(n), float(size_mm))
        return h

    def scalar_row(self, quantity: str) -> np.ndarray:
        h = np.zeros(self.layout.size)
        head, _, comp = quantity.partition(".")
        if quantity in ("power_kw", "holdup_t"):
            h[self.layout.index(quantity)] = 1.0
        elif head in ("power_kw", "holdup_t") and comp in self.mills and \
                comp not in self.model.components:
            h[self.layout.index(f"mill_{head}", self.mills.index(comp))] = 1.0
        elif head == "holdup_t":
            h[self.layout.index("holdup_component_t", self.model.layout.component_index(comp))] = 1.0
        elif head == "volumetric_fraction":
            h[self.layout.index("volumetric_fraction",
                                self.model.layout.component_index(comp))] = 1.0
        else:
            raise InputError(f"{quantity!r} is not a measured quantity")
        return h


_OBSERVABLES: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def model_observation(ss: SteadyState, key: StreamKey, size_mm: float) -> float:
    """% passing of stream ``key`` at ``size_mm`` in a steady state (the fit's definition)."""
    obs = Observables.of(ss.model)
    return float(obs.passing_row(key, size_mm) @ obs.evaluate(ss.x, ss.u, ss.p))


def model_scalar(ss: SteadyState, quantity: str) -> float:
    """A scalar measurement (``power_kw``, ``holdup_t[.c]``, ``volumetric_fraction.c``; in a
    circuit ``power_kw.<mill>``, ``holdup_t.<mill>``)."""
    obs = Observables.of(ss.model)
    return float(obs.scalar_row(quantity) @ obs.evaluate(ss.x, ss.u, ss.p))


# ----------------------------------------------------------------------------- data set

@dataclass
class ObservationSet:
    """A survey turned into rows: H (interpolation to the points), measured y, sigma."""

    H: np.ndarray
    measured: np.ndarray
    sigma: np.ndarray
    fitted: np.ndarray            # bool: in the objective (False for feed points)
    labels: list[dict]

    @property
    def n_fitted(self) -> int:
        return int(np.sum(self.fitted))


def survey_inputs(model, survey: Survey) -> tuple[np.ndarray, list[str]]:
    """The steady state's inputs u from the survey's scalars (the config's where silent)."""
    sc = survey.scalars
    notes = [f"{q} from the configuration (not in the survey)"
             for q in ("feed_rate_tph", "water_tph", "speed_fraction") if q not in sc]
    u = model.inputs(feed_rate=sc.get("feed_rate_tph"), blend=survey.blend(),
                     water=sc.get("water_tph"), speed=sc.get("speed_fraction"))
    return u, notes


def sigma_settings(survey: Survey, weights: dict | None = None) -> tuple[dict, dict]:
    """The sigma groups (:data:`DEFAULT_SIGMAS` with overrides) and the per stream/quantity
    overrides of ``weights`` (validated against the survey)."""
    w = dict(weights or {})
    groups = dict(DEFAULT_SIGMAS)
    for g in DEFAULT_SIGMAS:
        if g in w:
            groups[g] = float(w.pop(g))
    stream_labels = {s.key.label for s in survey.streams}
    for k in w:
        if k not in stream_labels and k not in survey.scalars:
            raise InputError(f"weights: {k!r} is neither a sigma group {list(DEFAULT_SIGMAS)} "
                             f"nor a stream or quantity of the survey")
    for k, v in {**groups, **w}.items():
        if not (math.isfinite(float(v)) and float(v) > 0):
            raise InputError(f"weights: sigma of {k} must be a number > 0, got {v}")
    return groups, w


def passing_sigma(label: str, groups: dict, overrides: dict) -> float:
    """Sigma (% passing) of the sized stream ``label``."""
    return float(overrides.get(label, groups["passing_percent"]))


def scalar_sigma(survey: Survey, q: str, groups: dict, overrides: dict) -> float:
    """Sigma of a measured scalar (``power_kw``, ``holdup_t[.c]``,
    ``volumetric_fraction.c``; for the reconciliation also ``product_rate_tph``,
    ``product_water_tph``): ``--sigma``, then the survey file, then the group default."""
    v = survey.scalars[q]
    head = q.partition(".")[0]
    if q in overrides:
        return float(overrides[q])
    if q in survey.sigmas:
        return survey.sigmas[q]
    if head in ("power_kw", "holdup_t", "product_rate_tph", "product_water_tph", "rate_tph",
                "water_tph"):
        if v <= 0:
            raise InputError(f"{survey.name}: {q} = {v} has no relative sigma; give its "
                             f"sigma in the survey's sigma column or with --sigma {q}=...")
        group = {"power_kw": "power_fraction", "holdup_t": "holdup_fraction"}.get(
            head, "flow_fraction")
        return groups[group] * v
    return groups["volumetric_fraction"]


def observation_set(model, survey: Survey, weights: dict | None = None) -> ObservationSet:
    """Rows of the least-squares problem for ``survey`` (sigmas: see the module docstring)."""
    survey.check_against(model)
    obs = Observables.of(model)
    groups, w = sigma_settings(survey, weights)
    H, y, sig, fit, labels = [], [], [], [], []
    for s in survey.streams:
        sigma = passing_sigma(s.key.label, groups, w)
        for x, v in zip(s.sizes_mm, s.passing_percent):
            H.append(obs.passing_row(s.key, x))
            y.append(v)
            sig.append(sigma)
            fit.append(s.key.stream != "feed")
            labels.append({"stream": s.key.label, "size_mm": float(x), "unit": "% passing"})
    for q, v in survey.scalars.items():
        head = q.partition(".")[0]
        if head not in ("power_kw", "holdup_t", "volumetric_fraction"):
            continue
        sigma = scalar_sigma(survey, q, groups, w)
        H.append(obs.scalar_row(q))
        y.append(v)
        sig.append(sigma)
        fit.append(True)
        unit = {"power_kw": "kW", "holdup_t": "t"}.get(head, "-")
        labels.append({"stream": q, "size_mm": None, "unit": unit})
    if not H:
        raise InputError(f"{survey.name}: the survey has no measurement to fit")
    return ObservationSet(np.array(H), np.array(y, float), np.array(sig, float),
                          np.array(fit, bool), labels)
