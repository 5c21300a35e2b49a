"""Exact sensitivities of steady-state outputs to inputs and parameters (implicit functions).

At a converged steady state the balances g(w, u, p) = [xdot; alg] = 0 hold in w = (x, z)
(hold-ups and water x, lifted aggregates z; :mod:`gtmms_casadi.steady_state`).  Where the
Jacobian g_w is non-singular the steady state is a smooth function w(theta) of every input
and parameter theta (implicit function theorem), and an output y(x, u, p) of the model has

    dy/dtheta = y_theta - y_w g_w^-1 g_theta,

exact up to rounding: one sparse LU of g_w (the model's own structured Jacobian,
:attr:`MillModel.dae_jacobian`, the one the steady-state Newton polish uses) and
min(#outputs, #wrt) back-solves: forward (g_w X = g_theta, then y_w X) when there are fewer
directions than outputs, adjoint (g_w^T lambda = y_w^T, then lambda^T g_theta) otherwise.
g_theta and y_theta, y_w come from CasADi's automatic differentiation of the model's
``dae`` and ``outputs`` Functions, built once per model and cached (:func:`engine`).

Directions theta (``wrt``), by name:

``feed_rate`` (t/h)
    solids feed, the water addition following at the point's water-to-solids ratio
    (what ``--feed-rate`` and ``gtmms optimise`` do, so the feed's % solids is kept);
``water`` (t/h)
    water addition at a fixed solids feed (the derivative at fixed water in the feed rate
    is ``d/dfeed_rate - (W/F) d/dwater``);
``speed`` (fraction of critical);
``blend.<component>`` (mass fraction; models with two or more ore components)
    the component's share rises and the other components give way in proportion to
    their shares at the point, so the blend still sums to 1 (what ``--blend NAME=F`` does
    with the config's ratio: the same at the config's blend);
any model parameter by its config key path (``model.parameters.names``, the names ``gtmms
fit --params`` takes, e.g. ``appearance.magnetite.e_top_kwh_t``), at fixed inputs;
``inputs`` and ``parameters`` stand for all of them.

Outputs (``outputs``), named as ``model.outputs`` and the report name them: every scalar
output of the model (``power_kw``, ``specific_energy_kwh_t``, ``filling``,
``charge_density_t_m3``, ``water_out_tph``, ``discharge_rate_per_h``, ...), ``holdup_t``
(ore, t) and ``holdup_t.<component>``, ``water_t`` (water hold-up), ``p80_mm.<component>``
and ``p80_mm.blend``, ``product_rate_tph.<component|blend>``,
``volumetric_fraction.<component>`` (the mill average of the report), and
``passing_percent.<component|blend>@<size mm>`` (product % passing a size); on a circuit
each mill by its unit name (:data:`MILL_OUTPUTS`: ``power_kw.<mill>``, ``filling.<mill>``,
``specific_energy_kwh_t.<mill>``, ``feed_tph.<mill>``, ``holdup_t.<mill>``) and each stream
(``p80_mm.<stream>``, ``rate_tph.<stream>``).  A few aliases
of the report's keys are accepted (``net_power_kw``, ``power_kW``, ``filling_fraction``,
``specific_energy_kWh_per_t``, ``p80_mm`` for the blend's).

P80.  The model's P80 interpolates the product's passing curve linearly in (log size,
passing) between the two sieves that bracket 80 % (:meth:`MillModel.size_at_passing`); it
is smooth in the state while the 80 % point stays between those sieves, and its derivative
here is the exact derivative of that interpolant.  It jumps when the 80 % point crosses a
sieve: :attr:`Sensitivities.notes` says so when the point lies within
:data:`P80_SIEVE_TOLERANCE` (in passing fraction) of a sieve (one-sided there), and when a
P80 sits at the finest sieve (derivative zero).  ``passing_percent.<stream>@<size>`` is
smooth everywhere (a fixed combination of two passing values).

Elasticities (theta / y) dy/dtheta are the relative sensitivities: "1 % more of theta gives
e % more of y"; NaN where y or theta is zero.

A singular g_w (a steady state that is not isolated, e.g. a closed mill whose hold-up is
set by its initial charge) raises :class:`SolverError`: the sensitivities are not defined.
"""

from __future__ import annotations

import re
import time
import weakref
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .errors import InputError, SolverError

#: Names that stand for groups of directions.
INPUT_GROUP, PARAMETER_GROUP = "inputs", "parameters"
#: A P80 whose 80 % point is this close (passing fraction) to a sieve is flagged in the notes.
P80_SIEVE_TOLERANCE = 1e-6

#: Widest line of :meth:`Sensitivities.table` (a terminal of 100 columns).
TABLE_WIDTH = 100

#: Units of the model's outputs by name (others by their name's ending: _kw, _tph, ...).
OUTPUT_UNITS = {
    "power_kw": "kW", "filling": "-", "charge_density_t_m3": "t/m3",
    "specific_energy_kwh_t": "kWh/t", "water_out_tph": "t/h", "discharge_rate_per_h": "1/h",
    "holdup_t": "t", "water_t": "t", "p80_mm": "mm", "product_rate_tph": "t/h",
    "volumetric_fraction": "-", "passing_percent": "%",
}
_SUFFIX_UNITS = (("_kwh_t", "kWh/t"), ("_kw", "kW"), ("_tph", "t/h"), ("_t_m3", "t/m3"),
                 ("_m3", "m3"), ("_mm", "mm"), ("_per_h", "1/h"), ("_t", "t"), ("_m", "m"))

#: Other names of outputs (the report's keys) -> the names used here.
OUTPUT_ALIASES = {
    "net_power_kw": "power_kw", "power_kW": "power_kw", "filling_fraction": "filling",
    "specific_energy_kWh_per_t": "specific_energy_kwh_t",
    "charge_density_t_per_m3": "charge_density_t_m3", "p80_mm": "p80_mm.blend",
}

#: The per-mill outputs of a circuit (``<name>.<mill>``) and the model output of each.
MILL_OUTPUTS = {"power_kw": "mill_power_kw", "filling": "mill_filling",
                "specific_energy_kwh_t": "mill_specific_energy_kwh_t",
                "feed_tph": "mill_feed_tph", "holdup_t": "mill_holdup_t"}

_PASSING = re.compile(r"^passing_percent\.([^@]+)@(.+)$")


def _unit_of(name: str) -> str:
    head = name.split(".")[0]
    if head in OUTPUT_UNITS:
        return OUTPUT_UNITS[head]
    for suffix, unit in _SUFFIX_UNITS:
        if head.endswith(suffix):
            return unit
    return "-"


def ratio_unit(out_unit: str, in_unit: str) -> str:
    """The unit of d(out)/d(in): ``kW/(t/h)``, ``mm/(mass fraction)``, ``-``."""
    def wrap(u):
        return f"({u})" if ("/" in u or " " in u) else u
    if in_unit in ("-", ""):
        return out_unit
    if out_unit in ("-", ""):
        return f"1/{wrap(in_unit)}"
    return f"{out_unit}/{wrap(in_unit)}"


@dataclass(frozen=True)
class Direction:
    """A direction theta in (u, p): the change of the input and parameter vectors per unit."""

    name: str
    unit: str
    kind: str               # "input" or "parameter"
    meaning: str
    value: float            # theta at the point
    vector: np.ndarray      # d(u, p)/d theta, length nu + np


# ----------------------------------------------------------------------------- engine

class SensitivityEngine:
    """The CasADi Functions of one model's sensitivities, built once (see :func:`engine`)."""

    def __init__(self, model):
        t0 = time.perf_counter()
        # a weak reference: the engine lives in a WeakKeyDictionary keyed by the model, and a
        # strong one back would keep every model (and its engine) alive for ever
        self._model = weakref.ref(model)
        L = model.layout
        self.nx, self.nz, self.nu = L.state.size, L.lifted.size, L.inputs.size
        self.np = len(model.parameters)
        x = ca.SX.sym("x", self.nx)
        u = ca.SX.sym("u", self.nu)
        p = ca.SX.sym("p", self.np)
        self._sym = (x, u, p)
        self._outputs = model.outputs(x=x, u=u, p=p)
        self._catalogue = self._output_catalogue()
        self._functions: dict = {}
        self._g_up_function = None
        self.build_s = time.perf_counter() - t0

    @property
    def model(self):
        return self._model()

    @property
    def _g_up(self) -> ca.Function:
        """g_theta: the input and parameter columns of the balance, by AD (built on first
        use, so that checking names stays cheap)."""
        if self._g_up_function is None:
            t0 = time.perf_counter()
            L = self.model.layout
            x, u, p = self._sym
            z = ca.SX.sym("z", L.lifted.size)
            xdot, alg = self.model.dae(x, z, u, p)
            self._g_up_function = ca.Function(
                "sensitivity_g_up", [x, z, u, p],
                [ca.jacobian(ca.vertcat(xdot, alg), ca.vertcat(u, p))])
            self.build_s += time.perf_counter() - t0
        return self._g_up_function

    def check_names(self, outputs=None, wrt=None) -> None:
        """Raise :class:`InputError` (listing the valid names) if a name is unknown."""
        m = self.model
        if wrt is not None:
            self.directions(_split(wrt), m.inputs(), m.parameter_values())
        if outputs is not None:
            self._resolve_outputs(outputs)

    def _resolve_outputs(self, outputs) -> tuple[list[str], list]:
        names, exprs = [], []
        for o in (default_outputs(self.model) if outputs is None else _split(outputs)):
            if not o.strip():
                continue
            key, expr = self.resolve_output(o)
            if key in names:
                raise InputError(f"output {key!r} asked twice")
            names.append(key)
            exprs.append(expr)
        if not names:
            raise InputError("sensitivities: name at least one output; valid outputs: "
                             + ", ".join(self._catalogue))
        return names, exprs

    # --- outputs
    def _output_catalogue(self) -> dict:
        """name -> SX expression of (x, u, p) for every fixed-name output."""
        m, o = self.model, self._outputs
        comps = list(m.components)
        kinds = m.output_kinds
        cat = {}
        for name in m.output_names:
            if kinds[name] == "scalar":
                cat[name] = o[name]
        if "holdup_t" in o:
            h = o["holdup_t"]
            cat["holdup_t"] = ca.sum1(ca.sum2(h))
            for ci, c in enumerate(comps):
                cat[f"holdup_t.{c}"] = ca.sum2(h[ci, :])
        if "water_t" in o:
            cat["water_t"] = ca.sum1(o["water_t"])
        if "p80_mm" in o:
            for j, c in enumerate(comps + ["blend"]):
                cat[f"p80_mm.{c}"] = o["p80_mm"][j]
        if "product_tph" in o:
            pr = o["product_tph"]
            for ci, c in enumerate(comps):
                cat[f"product_rate_tph.{c}"] = ca.sum2(pr[ci, :])
            cat["product_rate_tph.blend"] = ca.sum1(ca.sum2(pr))
        if "volumetric_fraction" in o:
            # the report's mill average: segment values weighted by the segment's ore volume
            x, _, _ = self._sym
            L = m.layout
            vol = [sum(ca.sum1(L.holdup(x, ci, k)) / m.density[ci] for ci in range(L.C))
                   for k in range(L.K)]
            total = sum(vol) + 1e-300
            phi = o["volumetric_fraction"]
            names = comps + (["media"] if m.has_balls else [])
            for j, c in enumerate(names):
                cat[f"volumetric_fraction.{c}"] = sum(phi[j, k] * vol[k] for k in range(L.K)) / total
        cat.update(self._mill_outputs())
        cat.update(self._stream_outputs())
        return cat

    def _mill_outputs(self) -> dict:
        """Each mill of a circuit by its unit name (the primary mill's too):
        ``power_kw.<mill>`` (net, kW), ``filling.<mill>`` (J, -), ``specific_energy_kwh_t.<mill>``
        (kWh/t of the solids it is fed), ``feed_tph.<mill>`` (solids fed, t/h) and
        ``holdup_t.<mill>`` (ore held, t; left out where a mill bears a component's name, which
        ``holdup_t.<component>`` already means)."""
        m, o = self.model, self._outputs
        if "mill_power_kw" not in o:
            return {}
        comps = set(m.components)
        cat = {}
        for j, mill in enumerate(m.mill_names):
            for head, key in MILL_OUTPUTS.items():
                if head == "holdup_t" and mill in comps:
                    continue
                cat[f"{head}.{mill}"] = o[key][j]
        return cat

    def _stream_outputs(self) -> dict:
        """``p80_mm.<stream>``: the P80 (mm) of the ore of each named stream of a circuit (the
        transfer size is ``p80_mm.<transfer stream>``), the project's P80 interpolant on the
        stream's passing at the sieves; ``rate_tph.<stream>``: its solids (t/h)."""
        m, o = self.model, self._outputs
        if not m.is_circuit or "stream_solids_tph" not in o:
            return {}
        C, taken = len(m.components), set(m.components) | {"blend"}
        cat = {}
        for k, name in enumerate(m.flowsheet.stream_names):
            rows = o["stream_solids_tph"][k * C:(k + 1) * C, :]
            retained = ca.sum1(rows).T
            total = ca.sum1(retained)
            cat[f"rate_tph.{name}"] = total
            if name in taken:
                continue
            # 0/0 guard of an empty stream, as the model's own P80 outputs have
            passing = m.sizes.passing_from_retained(retained + 1e-12 * ca.DM(m.feed_retained[0]))
            cat[f"p80_mm.{name}"] = m.size_at_passing(passing, 0.8)
        return cat

    def output_names(self) -> list[str]:
        """The fixed output names (``passing_percent.<stream>@<size>`` comes on top)."""
        return list(self._catalogue)

    def resolve_output(self, name: str) -> tuple[str, ca.SX]:
        """(canonical name, expression) of an output name; InputError listing the valid."""
        key = name.strip()
        if key.startswith("product."):           # the report's paths product.p80_mm.<c>, ...
            rest = key[len("product."):]
            key = "product_" + rest if rest.startswith("rate_tph") else rest
        key = OUTPUT_ALIASES.get(key, key)
        if key in self._catalogue:
            return key, self._catalogue[key]
        hit = _PASSING.match(key)
        if hit and "passing" in self._outputs:
            stream, size = hit.group(1), hit.group(2)
            comps = list(self.model.components)
            if stream not in comps + ["blend"]:
                raise InputError(f"output {name!r}: unknown stream {stream!r}; the model has "
                                 f"{', '.join(comps + ['blend'])}")
            try:
                size_mm = float(size)
            except ValueError:
                raise InputError(f"output {name!r}: the size after @ must be a number (mm), "
                                 f"got {size!r}") from None
            row = self._outputs["passing"][(comps + ["blend"]).index(stream), :].T
            try:
                expr = 100.0 * self.model.passing_at(row, size_mm)
            except InputError as exc:                          # outside the sieves
                raise InputError(f"output {name!r}: {exc}") from None
            return f"passing_percent.{stream}@{size_mm:g}", expr
        raise InputError(
            f"unknown output {name!r} for sensitivities; valid outputs: "
            f"{', '.join(self._catalogue)}, passing_percent.<component|blend>@<size mm> "
            f"(aliases: {', '.join(sorted(OUTPUT_ALIASES))})")

    def _output_function(self, names: tuple[str, ...], exprs: list) -> ca.Function:
        """y, y_x, y_(u,p) of the outputs ``names`` (built once per selection)."""
        f = self._functions.get(names)
        if f is None:
            t0 = time.perf_counter()
            x, u, p = self._sym
            y = ca.vertcat(*exprs)
            f = ca.Function("sensitivity_outputs", [x, u, p],
                            [y, ca.jacobian(y, x), ca.jacobian(y, ca.vertcat(u, p))])
            self._functions[names] = f
            self.build_s += time.perf_counter() - t0
        return f

    # --- directions
    def input_names(self) -> list[str]:
        comps = list(self.model.components)
        return ["feed_rate", "water", "speed"] + \
            ([f"blend.{c}" for c in comps] if len(comps) > 1 else [])

    def directions(self, names, u, p) -> list[Direction]:
        """The directions of ``names`` at inputs u and parameters p (InputError if unknown)."""
        m = self.model
        L = m.layout.inputs
        P = m.parameters
        items = []
        for item in names:
            item = item.strip()
            if item == INPUT_GROUP:
                items += self.input_names()
            elif item == PARAMETER_GROUP:
                items += list(P.names)
            elif item:
                items.append(item)
        if not items:
            raise InputError("sensitivities: name at least one input or parameter; " +
                             self.valid_wrt())
        seen = set()
        out = []
        comps = list(m.components)
        for name in items:
            if name in seen:
                raise InputError(f"sensitivity with respect to {name!r} asked twice")
            seen.add(name)
            vec = np.zeros(self.nu + self.np)
            if name == "feed_rate":
                F, W = float(L.get(u, "feed_rate")), float(L.get(u, "water"))
                vec[L.index("feed_rate")] = 1.0
                if F > 0:
                    vec[L.index("water")] = W / F
                out.append(Direction(name, "t/h", "input", "solids feed rate, the water at "
                                     f"the point's water-to-solids ratio ({W / F:.4g})"
                                     if F > 0 else "solids feed rate at fixed water", F, vec))
            elif name == "water":
                vec[L.index("water")] = 1.0
                out.append(Direction(name, "t/h", "input", "water addition at fixed solids "
                                     "feed", float(L.get(u, "water")), vec))
            elif name == "speed":
                vec[L.index("speed")] = 1.0
                out.append(Direction(name, "fraction of critical", "input", "mill speed",
                                     float(L.get(u, "speed")), vec))
            elif name.startswith("blend.") and name[6:] in comps and len(comps) > 1:
                c = comps.index(name[6:])
                b = np.asarray(L.get(u, "blend"), dtype=float)
                rest = np.delete(np.arange(len(comps)), c)
                share = b[rest]
                if share.sum() <= 0:
                    share = np.array([m.config.feed["blend"][comps[j]] for j in rest])
                share = share / share.sum() if share.sum() > 0 else \
                    np.full(len(rest), 1.0 / len(rest))
                start = L.index("blend", 0)
                vec[start + c] = 1.0
                vec[start + rest] = -share
                others = ", ".join(comps[j] for j in rest)
                how = "(the blend sums to 1)" if len(rest) == 1 else \
                    "in proportion to their shares"
                out.append(Direction(name, "mass fraction", "input",
                                     f"share of {comps[c]} in the feed, {others} giving way "
                                     f"{how}", float(b[c]), vec))
            elif name in P:
                i = P.index(name)
                vec[self.nu + i] = 1.0
                par = P[name]
                out.append(Direction(name, par.unit or "-", "parameter", par.description,
                                     float(p[i]), vec))
            else:
                raise InputError(f"unknown name {name!r} for a sensitivity"
                                 f"{unit_parameter_hint(m, name)}; " + self.valid_wrt())
        return out

    def valid_wrt(self) -> str:
        return (f"valid inputs: {', '.join(self.input_names())}; valid parameters: "
                f"{', '.join(self.model.parameters.names)} (or '{INPUT_GROUP}', "
                f"'{PARAMETER_GROUP}' for all)")

    # --- the computation
    def compute(self, ss, outputs=None, wrt=None) -> "Sensitivities":
        m = self.model
        if ss.model is not m:
            raise InputError("the steady state belongs to another model")
        if not ss.accepted_by:
            raise SolverError("sensitivities need a converged, accepted steady state; this "
                              f"one is not ({ss.status})", ss.status)
        dirs = self.directions(self.input_names() if wrt is None else _split(wrt), ss.u, ss.p)
        names, exprs = self._resolve_outputs(outputs)
        g_up_function = self._g_up                      # built once per model (timed apart)
        fy = self._output_function(tuple(names), exprs)
        t0 = time.perf_counter()
        D = np.column_stack([d.vector for d in dirs])                 # (nu + np, nwrt)
        y, y_x, y_up = (np.array(v.full()) if i == 0 else sp.csr_matrix(v.sparse())
                        for i, v in enumerate(fy(ss.x, ss.u, ss.p)))
        y = y.ravel()
        g_up = sp.csr_matrix(g_up_function(ss.x, ss.z, ss.u, ss.p).sparse())
        jx, jz, ax, az = (sp.csr_matrix(v.sparse()) for v in
                          m.dae_jacobian(ss.x, ss.z, ss.u, ss.p))
        g_w = sp.bmat([[jx, jz], [ax, az]], format="csc")
        if not (np.all(np.isfinite(g_w.data)) and np.all(np.isfinite(g_up.data))):
            raise SolverError("the balance's Jacobian at the steady state is not finite; "
                              "sensitivities are not defined there", "nonfinite_jacobian")
        try:
            lu = spla.splu(g_w)
        except RuntimeError as exc:
            raise SolverError(f"the balance's Jacobian at the steady state is singular ({exc})"
                              ": the steady state is not isolated (e.g. a closed mill set by "
                              "its initial charge), so its sensitivities are not defined",
                              "singular_jacobian") from None
        y_w = sp.hstack([y_x, sp.csr_matrix((len(names), self.nz))]).toarray()
        g_theta = g_up @ D                                             # (nw, nwrt)
        if len(dirs) <= len(names):
            mode = "forward"
            dw = lu.solve(np.asarray(g_theta, dtype=float))
            check = g_w @ dw - g_theta
            scale = np.abs(g_theta).max() if g_theta.size else 1.0
            jac = y_up @ D - y_w @ dw
        else:
            mode = "adjoint"
            lam = lu.solve(np.ascontiguousarray(y_w.T), trans="T")      # (nw, ny)
            check = g_w.T @ lam - y_w.T
            scale = np.abs(y_w).max() if y_w.size else 1.0
            jac = y_up @ D - (g_up.T @ lam).T @ D
        rel = float(np.max(np.abs(check)) / max(scale, 1e-300)) if check.size else 0.0
        notes = self._notes(ss, names)
        if not rel < 1e-8:
            notes.append(f"the sparse LU solve has a relative residual {rel:.2g}: g_w is "
                         "ill-conditioned at this point, the sensitivities may be inaccurate")
        return Sensitivities(
            outputs=names, wrt=[d.name for d in dirs], jacobian=np.asarray(jac, dtype=float),
            output_values=y, wrt_values=np.array([d.value for d in dirs]),
            output_units=[_unit_of(n) for n in names], wrt_units=[d.unit for d in dirs],
            wrt_kinds=[d.kind for d in dirs], wrt_meanings=[d.meaning for d in dirs],
            notes=notes, mode=mode, solve_residual=rel, wall_s=time.perf_counter() - t0,
            build_s=self.build_s)

    def _notes(self, ss, names) -> list[str]:
        """Where a P80's derivative is one-sided or zero (module docstring)."""
        m = self.model
        notes = []
        passing = np.atleast_2d(ss.outputs.get("passing", np.zeros((0, 0))))
        sieves = m.sizes.sieves
        streams = list(m.components) + ["blend"]
        for name in names:
            if not name.startswith("p80_mm.") or passing.size == 0:
                continue
            stream = name[len("p80_mm."):]
            if stream not in streams:          # a circuit stream's P80 (no notes kept for it)
                continue
            j = streams.index(stream)
            if float(np.sum(ss.product_tph(None if stream == "blend" else stream))) <= 1e-9:
                notes.append(f"{name}: no product, the P80 and its derivatives are not defined")
                continue
            row = passing[j]
            if row[-1] > 0.8:
                notes.append(f"{name}: the finest sieve ({sieves[-1]:.4g} mm) passes "
                             f"{100 * row[-1]:.1f} %, the P80 is clamped there and its "
                             "derivatives are zero")
                continue
            near = np.flatnonzero(np.abs(row - 0.8) < P80_SIEVE_TOLERANCE)
            if near.size:
                i = int(near[0])
                notes.append(f"{name}: the 80 % point lies on the {sieves[i]:.4g} mm sieve "
                             f"(passing {100 * row[i]:.6f} %), where the P80 interpolant has a "
                             "kink: its derivatives are one-sided (use passing_percent."
                             f"{stream}@<size> for a smooth measure)")
        return notes


def primary_mill_hint(model, name: str) -> str:
    """A hint for a name that puts the primary mill under its unit
    (``flowsheet.units.<primary>.breakage.efficiency``): that mill is the configuration's own
    sections, so its parameters are the file's own key paths (``breakage.efficiency``); the
    other mills' are ``flowsheet.units.<unit>.<key path>``.  Empty for any other name."""
    parts = name.split(".")
    if not (getattr(model, "is_circuit", False) and len(parts) > 3
            and parts[:2] == ["flowsheet", "units"] and parts[2] == model.mill_names[0]):
        return ""
    rest = ".".join(parts[3:])
    what = (f"its parameter is {rest!r}" if rest in model.parameters else
            "its parameters are the file's own key paths (e.g. breakage.efficiency)")
    return (f"; {parts[2]!r} is the circuit file's own mill (its top-level sections): {what}")


def unit_parameter_hint(model, name: str) -> str:
    """A hint for an unknown parameter name under ``flowsheet.units.<unit>.``: the primary
    mill put under its unit (:func:`primary_mill_hint`), a unit the circuit does not have
    (naming its units), or a key the unit has no parameter for (naming the unit's
    parameters, e.g. ``rd_per_h.0`` to ``rd_per_h.3``).  Empty for any other name."""
    hint = primary_mill_hint(model, name)
    parts = name.split(".")
    if hint or not (getattr(model, "is_circuit", False) and len(parts) >= 3
                    and parts[:2] == ["flowsheet", "units"]):
        return hint
    unit = parts[2]
    units = list(getattr(getattr(model.config, "flowsheet", None), "units", None) or {})
    if unit not in units:
        return f"; the circuit has no unit {unit!r} (its units: {', '.join(units)})"
    own = [n for n in model.parameters.names if n.startswith(f"flowsheet.units.{unit}.")]
    if not own:
        return f"; unit {unit!r} has no model parameters"
    return f"; unit {unit!r} has the parameters {', '.join(own)}"


def _split(names) -> list[str]:
    """A comma-separated string or a list of names -> list of names."""
    if isinstance(names, str):
        names = [names]
    return [part.strip() for item in names for part in str(item).split(",")]


_ENGINES: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def engine(model) -> SensitivityEngine:
    """The (cached) sensitivity engine of a model: built once per model."""
    e = _ENGINES.get(model)
    if e is None:
        e = SensitivityEngine(model)
        _ENGINES[model] = e
    return e


def default_outputs(model) -> list[str]:
    """Outputs when none are named: power, specific energy, filling, hold-ups, P80s."""
    comps = list(model.components)
    # a circuit with several mills: each mill's power and filling too (the primary mill's are
    # power_kw and filling already)
    others = [n for n in model.mill_names[1:]] if model.is_circuit else []
    return (["power_kw", "specific_energy_kwh_t", "filling", "holdup_t"]
            + ([f"holdup_t.{c}" for c in comps] if len(comps) > 1 else [])
            + [f"p80_mm.{c}" for c in comps] + (["p80_mm.blend"] if len(comps) > 1 else [])
            + [f"{q}.{n}" for n in others for q in ("power_kw", "filling")])


def steady_state_sensitivities(ss, outputs=None, wrt=None) -> "Sensitivities":
    """d outputs / d wrt at the steady state ``ss`` (module docstring; names as strings or
    lists; defaults: :func:`default_outputs` and every input)."""
    return engine(ss.model).compute(ss, outputs, wrt)


# ----------------------------------------------------------------------------- result

@dataclass
class Sensitivities:
    """The Jacobian d outputs / d wrt at one steady state, with names, values and units.

    ``jacobian[i, j]`` is d outputs[i] / d wrt[j] in ``unit(outputs[i], wrt[j])``;
    ``elasticities`` the same relative, (wrt / output) d output / d wrt.
    """

    outputs: list[str]
    wrt: list[str]
    jacobian: np.ndarray
    output_values: np.ndarray
    wrt_values: np.ndarray
    output_units: list[str]
    wrt_units: list[str]
    wrt_kinds: list[str]
    wrt_meanings: list[str]
    notes: list[str] = field(default_factory=list)
    mode: str = "forward"            # forward (g_w X = g_theta) or adjoint (g_w^T L = y_w^T)
    solve_residual: float = 0.0      # relative residual of the sparse LU solve
    wall_s: float = 0.0
    build_s: float = 0.0

    def _ij(self, output: str, wrt: str) -> tuple[int, int]:
        key = OUTPUT_ALIASES.get(output, output)
        if key not in self.outputs:
            raise InputError(f"output {output!r} not computed; computed: {', '.join(self.outputs)}")
        if wrt not in self.wrt:
            raise InputError(f"{wrt!r} not among the directions computed: {', '.join(self.wrt)}")
        return self.outputs.index(key), self.wrt.index(wrt)

    def value(self, output: str, wrt: str) -> float:
        """d output / d wrt, in :meth:`unit`."""
        i, j = self._ij(output, wrt)
        return float(self.jacobian[i, j])

    def __getitem__(self, key: tuple[str, str]) -> float:
        return self.value(*key)

    def unit(self, output: str, wrt: str) -> str:
        i, j = self._ij(output, wrt)
        return ratio_unit(self.output_units[i], self.wrt_units[j])

    def elasticity(self, output: str, wrt: str) -> float:
        i, j = self._ij(output, wrt)
        return float(self.elasticities[i, j])

    @property
    def elasticities(self) -> np.ndarray:
        with np.errstate(divide="ignore", invalid="ignore"):
            e = self.jacobian * self.wrt_values[None, :] / self.output_values[:, None]
        bad = (self.output_values[:, None] == 0) | (self.wrt_values[None, :] == 0)
        return np.where(bad | ~np.isfinite(e), np.nan, e)

    def as_dict(self) -> dict:
        """{output: {wrt: d output / d wrt}}."""
        return {o: {w: float(self.jacobian[i, j]) for j, w in enumerate(self.wrt)}
                for i, o in enumerate(self.outputs)}

    def report(self) -> dict:
        """JSON-ready: outputs and wrt (value, unit), derivative, unit and elasticity as
        nested {output: {wrt: ...}}, notes, method."""
        e = self.elasticities
        return {
            "method": "implicit function theorem at the steady state: dy/dtheta = y_theta - "
                      "y_w g_w^-1 g_theta (one sparse LU, " + self.mode + " solves)",
            "outputs": {o: {"value": float(v), "unit": u}
                        for o, v, u in zip(self.outputs, self.output_values, self.output_units)},
            "wrt": {w: {"value": float(v), "unit": u, "kind": k, "meaning": mean}
                    for w, v, u, k, mean in zip(self.wrt, self.wrt_values, self.wrt_units,
                                                 self.wrt_kinds, self.wrt_meanings)},
            "derivative": self.as_dict(),
            "unit": {o: {w: ratio_unit(uo, uw) for w, uw in zip(self.wrt, self.wrt_units)}
                     for o, uo in zip(self.outputs, self.output_units)},
            "elasticity": {o: {w: float(e[i, j]) for j, w in enumerate(self.wrt)}
                           for i, o in enumerate(self.outputs)},
            "notes": list(self.notes),
            "solve_relative_residual": self.solve_residual,
            "wall_s": self.wall_s,
            "build_s": self.build_s,
        }

    def table(self, indent: str = "  ", width: int = TABLE_WIDTH) -> str:
        """Two text tables: derivatives (output unit per input unit) and elasticities.

        The inputs are the columns; when they do not fit in ``width`` characters (e.g.
        ``--sensitivity parameters``: dozens of key paths) each table is printed in blocks of
        as many columns as fit, each block headed by the range of inputs it shows."""
        rows = [f"{o} [{u}]" for o, u in zip(self.outputs, self.output_units)]
        units = [f"[{u}]" for u in self.wrt_units]
        first = max(len(r) for r in rows + ["output"])
        widths = [max(len(w), len(u), 10) for w, u in zip(self.wrt, units)]
        blocks = _column_blocks(widths, width - len(indent) - first)
        e = self.elasticities
        derivative = [[f"{v:.5g}" for v in self.jacobian[i]] for i in range(len(rows))]
        elasticity = [["-" if v != v else f"{v:.4g}" for v in e[i]] for i in range(len(rows))]

        def block(cols, labels, cells, with_units):
            def line(label, values):
                return (indent + label.ljust(first) + "".join(
                    "  " + values[j].rjust(widths[j]) for j in cols)).rstrip()

            head = [] if len(blocks) == 1 else [
                f"{indent}(inputs {cols[0] + 1}-{cols[-1] + 1} of {len(widths)})"]
            head.append(line("output", self.wrt))
            if with_units:
                head.append(line("", units))
            return head + [line(r, c) for r, c in zip(labels, cells)]

        out = [indent + "d output / d input (output unit per input unit):"]
        for cols in blocks:
            out += block(cols, rows, derivative, True)
        out.append(indent + "elasticities (% change of the output per % change of the input):")
        for cols in blocks:
            out += block(cols, list(self.outputs), elasticity, False)
        out += [indent + "note: " + n for n in self.notes]
        return "\n".join(out)


def _column_blocks(widths: list[int], room: int) -> list[list[int]]:
    """Consecutive column indices, as many per block as fit in ``room`` characters (each
    column takes two spaces and its width; at least one column per block)."""
    blocks, current, used = [], [], 0
    for j, wd in enumerate(widths):
        if current and used + 2 + wd > room:
            blocks.append(current)
            current, used = [], 0
        current.append(j)
        used += 2 + wd
    return blocks + [current] if current else blocks
