"""Mass-balance reconciliation of measured streams over a network of nodes.

A **network** is a list of streams and of nodes; each node has input and output streams and
says whether it conserves size (a splitter, screen, cyclone, sump, mixer: mass balances by
size class) or breaks particles (a mill: only the mass of each component and the water
balance across it).  A stream carries

* its total solids ``T`` (t/h; for an *inventory*, such as the charge of a mill sampled at a
  crash stop, t) and the mass fraction ``w_c`` of each component (sum 1);
* optionally its water ``W`` (t/h);
* optionally the cumulative % passing ``P_col(x)`` of each sized *column*: a component or the
  ``blend`` (all the ore), at the size classes of the stream's size group (below);
* derived quantities that a survey may measure: the mass of a component ``T w_c`` and, given
  the densities, the volumetric fraction ``(w_c / rho_c) / sum_k (w_k / rho_k)``.

Constraints (all equalities are exact in the true, unmeasured values):

1. composition: ``sum_c w_c = 1`` in every stream (more than one component);
2. the blend is the sum of its components, by size: ``P_blend(x) = sum_c w_c P_c(x)`` at each
   size class of a stream in which the blend and every component are sized;
3. every node, every component: ``sum_in T w_c = sum_out T w_c``; the water
   ``sum_in W = sum_out W`` when one of the node's streams has its water measured;
4. a size-conserving node, every column sized in all its streams, every size class:
   ``sum_in T w_col P_col(x) = sum_out T w_col P_col(x)`` (``w_blend = 1``; the blend's balance
   is left out where every component is balanced, as it then follows);
5. derived quantities: ``m_c = T w_c``, ``v_c sum_k (w_k / rho_k) = w_c / rho_c``;
6. inequalities: ``0 <= P <= 100`` and cumulative passing monotone (non-increasing from the
   coarsest to the finest size: every size fraction >= 0, which with the two bounds is all
   that "sums to 100 %" asks of a cumulative distribution), ``0 <= w <= 1``, ``T, W >= 0``.

Size classes: streams joined by size-conserving nodes form one *size group*, whose size
classes are the union of the sizes measured in any of its streams (or the ``sizes_mm`` given
to :func:`reconcile`: then a size measured in no stream of a group, and a measurement at a
size not in the list, are errors).  A column's value at a class where it was not measured is
an unmeasured variable.

The problem (weighted least squares with bilinear constraints; Smith and Ichiyen 1973,
"Computer adjustment of metallurgical balances", CIM Bulletin 66 (736) 97-100; Hodouin and
Everell 1980, "A hierarchical procedure for adjustment and material balancing of mineral
processes data", Int. J. Miner. Process. 7, 91-116):

    min  sum_i ((xhat_i - x_i) / sigma_i)^2   over the measured xhat and the unmeasured u
    s.t. the constraints above,

solved at once for flows, fractions and size distributions by IPOPT with CasADi's exact
derivatives (not hierarchically, as Hodouin and Everell do to keep it small: these problems
have at most a few thousand unknowns).  A measurement given without a sigma is exact (kept
fixed).

Statistics (Narasimhan and Jordache 2000, *Data Reconciliation and Gross Error Detection*,
Gulf, sections 3.2-3.4 and 7.2-7.3), from the constraints linearised at the solution,
``A_m da + A_u du = 0``: the unmeasured variables are projected out (Crowe, Garcia Campos and
Hrymak 1983, AIChE J. 29, 881-888): ``B = Q A_m`` with ``Q A_u = 0``.  The number of degrees
of freedom (independent redundant constraints) is ``r = rank(B Sigma^1/2)``; the covariance of
the adjustments ``a = xhat - x`` is ``V = Sigma B^T (B Sigma B^T)^+ B Sigma``.

* Global test: ``gamma = sum (a_i / sigma_i)^2`` against chi-square with ``r`` dof (a gross
  error is likely when gamma exceeds the 95 % point).
* Measurement test (Mah and Tamhane 1982, AIChE J. 28, 828-830): the normalised adjustment
  ``z_i = a_i / sqrt(V_ii)`` is standard normal without a gross error; measurement ``i`` is
  flagged at the family-wise level ``1 - alpha`` when ``|z_i|`` exceeds the Sidak-corrected
  point ``Phi^-1(1 - beta / 2)``, ``beta = 1 - (1 - alpha)^(1 / n)``, ``n`` the number of
  redundant measurements (3.3 for 30 measurements at 95 %).  A measurement with ``V_ii = 0``
  is not redundant: it is not adjusted and cannot be tested.
* Measurements whose columns of ``B Sigma^1/2`` are parallel have the same ``|z|``: the
  balances cannot tell which of them is wrong (an *equivalence set*); a flag names the set.
* Serial elimination (Serth and Heenan 1986, AIChE J. 32, 733-742; Narasimhan and Jordache
  section 8.2): while the global test fails, the measurement with the largest ``|z|`` is
  treated as unmeasured and the data reconciled again; its gross error is estimated as the
  measured value minus the value the rest of the data reconcile it to.

Active inequalities (a passing at 0 or 100 %, two equal neighbours) with a non-zero
multiplier that hold an unmeasured value (the passing of a component at a size where it was not sieved, pressed against 0 % or
against its measured neighbour) are kept as equalities in the linearisation (the active
set); those between measured values only are not, so that a distribution measured at 100 %
at two sizes adds no degree of freedom.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from gtmms_casadi.errors import InputError, SolverError

BLEND = "blend"

#: a bound or inequality whose multiplier exceeds this (in units of the objective, a sum of
#: squared adjustments in sigmas) counts as active in the statistics
ACTIVE_MULTIPLIER = 1e-5

#: family-wise levels of the measurement test that the report flags
LEVELS = (0.95, 0.99)

IPOPT_OPTIONS = {
    "ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False,
    "ipopt.tol": 1e-10, "ipopt.acceptable_tol": 1e-8, "ipopt.max_iter": 500,
    "ipopt.bound_relax_factor": 0.0,
}


@dataclass(frozen=True)
class Node:
    """A node of the network: ``inputs`` and ``outputs`` are stream names;
    ``conserves_size`` False for a breaking node (a mill), where only the mass of each
    component (and the water) balances."""

    name: str
    inputs: tuple
    outputs: tuple
    conserves_size: bool = True
    conserves_water: bool = True


@dataclass(frozen=True)
class Measurement:
    """A measured value: ``key`` one of ``("total", stream)``, ``("fraction", stream, c)``,
    ``("water", stream)``, ``("amount", stream, c)``, ``("volume_fraction", stream, c)``,
    ``("passing", stream, column, size_mm)``; ``sigma`` None for an exact value (kept
    fixed); ``label`` how reports name it; ``unit``."""

    key: tuple
    value: float
    sigma: float | None
    label: str
    unit: str = ""


@dataclass
class Network:
    """Streams (names; ``inventories``: streams that are a mass in t, not a flow) and nodes
    over ``components``; ``densities`` {component: t/m3} for volumetric fractions."""

    components: list
    streams: list
    nodes: list = field(default_factory=list)
    inventories: set = field(default_factory=set)
    densities: dict | None = None

    def __post_init__(self):
        self.components = list(self.components)
        self.streams = list(self.streams)
        if not self.components:
            raise InputError("network: no components")
        if BLEND in self.components:
            raise InputError(f"network: {BLEND!r} is the name of all the ore, not a component")
        if len(set(self.streams)) != len(self.streams):
            raise InputError(f"network: a stream is named twice in {self.streams}")
        names = [n.name for n in self.nodes]
        if len(set(names)) != len(names):
            raise InputError(f"network: a node is named twice in {names}")
        seen_in, seen_out = {}, {}
        for n in self.nodes:
            if not n.inputs or not n.outputs:
                raise InputError(f"network: node {n.name!r} needs input and output streams")
            for s in (*n.inputs, *n.outputs):
                if s not in self.streams:
                    raise InputError(f"network: node {n.name!r}: unknown stream {s!r}")
                if s in self.inventories:
                    raise InputError(f"network: node {n.name!r}: {s!r} is an inventory, "
                                     f"not a flowing stream")
            for s in n.inputs:
                if s in seen_in:
                    raise InputError(f"network: stream {s!r} enters both {seen_in[s]!r} and "
                                     f"{n.name!r}")
                seen_in[s] = n.name
            for s in n.outputs:
                if s in seen_out:
                    raise InputError(f"network: stream {s!r} leaves both {seen_out[s]!r} and "
                                     f"{n.name!r}")
                seen_out[s] = n.name

    def size_groups(self) -> dict:
        """stream -> group id: streams joined by size-conserving nodes share size classes."""
        parent = {s: s for s in self.streams}

        def find(s):
            while parent[s] != s:
                parent[s] = parent[parent[s]]
                s = parent[s]
            return s

        for n in self.nodes:
            if n.conserves_size:
                ss = [*n.inputs, *n.outputs]
                for s in ss[1:]:
                    parent[find(s)] = find(ss[0])
        return {s: find(s) for s in self.streams}


def _unobservable_of(Au: np.ndarray, unknown_index: np.ndarray) -> set:
    """The unmeasured variables that the data do not determine: those a direction
    ``du`` with ``A_u du = 0`` moves (a non-zero row of the null space of ``A_u``), so
    that the balances hold along a line of values (Crowe et al. 1983's unobservable
    variables; e.g. the split of an unsieved stream between two components when only
    the blend was sized)."""
    from scipy.linalg import null_space

    if not Au.shape[1]:
        return set()
    N = null_space(Au, rcond=1e-10) if Au.shape[0] else np.eye(Au.shape[1])
    if not N.shape[1]:
        return set()
    moved = np.linalg.norm(N, axis=1) > 1e-6
    return {int(i) for i in unknown_index[moved]}


# ----------------------------------------------------------------------------- result

@dataclass
class Reconciliation:
    """The outcome of :func:`reconcile`.

    ``measurements``: one dict per measurement (label, key, unit, measured, reconciled, sigma
    (None: exact), adjustment, adjustment_sigmas = adjustment / sigma, normalised = the
    measurement-test statistic z (None when not redundant), redundant, flagged_95/99,
    eliminated (treated as a gross error in the final reconciliation)); ``unmeasured``: the
    flows and fractions that were not measured (label, key, value, ``determined``: False
    when the data leave it free along a line the balances allow, so that its value is one
    solution, not an estimate); ``chi_square``, ``dof``,
    ``p_value``, ``chi_square_critical`` (95 % point); ``z_critical`` {level: Sidak point};
    ``gross_errors``: the serial elimination, one dict per measurement treated as a gross
    error (label, z, equivalent labels, estimated error and in sigmas, chi-square before
    and after); ``first``: the statistics before any elimination; ``constraints``: counts
    by kind; ``values``: key -> reconciled value of every variable.
    """

    measurements: list
    unmeasured: list
    chi_square: float
    dof: int
    p_value: float
    chi_square_critical: float
    z_critical: dict
    gross_errors: list
    first: dict
    constraints: dict
    values: dict
    status: str
    iterations: int
    wall_s: float
    notes: list = field(default_factory=list)

    @property
    def passes_global_test(self) -> bool:
        return self.dof == 0 or self.chi_square <= self.chi_square_critical

    def measurement(self, label: str) -> dict:
        for m in self.measurements:
            if m["label"] == label:
                return m
        raise KeyError(label)

    def flagged(self, level: float = 0.95) -> list:
        """Measurements whose |z| exceeds the Sidak point at ``level`` before elimination,
        largest first (from :attr:`first`)."""
        return list(self.first["flagged"][f"{level:g}"])

    def report(self) -> dict:
        return {
            "status": self.status, "iterations": self.iterations, "wall_s": self.wall_s,
            "chi_square": self.chi_square, "dof": self.dof, "p_value": self.p_value,
            "chi_square_critical_95": self.chi_square_critical,
            "passes_global_test": self.passes_global_test,
            "z_critical": {f"{k:g}": v for k, v in self.z_critical.items()},
            "before_elimination": self.first,
            "gross_errors": self.gross_errors,
            "constraints": self.constraints,
            "measurements": self.measurements,
            "unmeasured": self.unmeasured,
            "notes": self.notes,
        }


# ----------------------------------------------------------------------------- problem

class _Problem:
    """The NLP of one network and one set of measurement keys (built once, solved with the
    weights as parameters so that serial elimination reuses it)."""

    def __init__(self, net: Network, meas: list, sizes_mm=None):
        self.net = net
        self.meas = meas
        C = net.components
        self.vars: dict = {}          # key -> index
        self.sym: list = []
        self.lb: list = []
        self.ub: list = []
        self.x0: list = []
        self.var_label: list = []
        self.g: list = []             # (expr, lower, upper, label, kind, equality)
        groups = net.size_groups()
        # ---- checks of the measurement keys, and the sized columns of each stream
        sized: dict = {s: {} for s in net.streams}       # stream -> column -> {size: value}
        kinds = {"total", "fraction", "water", "amount", "volume_fraction", "passing"}
        for m in meas:
            k = m.key
            if k[0] not in kinds:
                raise InputError(f"{m.label}: unknown measurement kind {k[0]!r}")
            if k[1] not in net.streams:
                raise InputError(f"{m.label}: unknown stream {k[1]!r}; the network has "
                                 f"{net.streams}")
            if k[0] in ("fraction", "amount", "volume_fraction") and k[2] not in C:
                raise InputError(f"{m.label}: unknown component {k[2]!r}; the network has {C}")
            if k[0] == "volume_fraction" and not net.densities:
                raise InputError(f"{m.label}: a volumetric fraction needs the densities")
            if k[0] == "water" and k[1] in net.inventories:
                raise InputError(f"{m.label}: {k[1]} is an inventory: no water flow")
            if k[0] == "passing":
                if k[2] not in C and k[2] != BLEND:
                    raise InputError(f"{m.label}: unknown column {k[2]!r}; components {C} "
                                     f"or {BLEND!r}")
                if not (m.sigma is not None and m.sigma > 0):
                    raise InputError(f"{m.label}: a % passing needs a sigma > 0")
                sized[k[1]].setdefault(k[2], {})[float(k[3])] = m.value
            if m.sigma is not None and not (math.isfinite(m.sigma) and m.sigma > 0):
                raise InputError(f"{m.label}: sigma must be a number > 0, got {m.sigma}")
            if not math.isfinite(m.value):
                raise InputError(f"{m.label}: value must be a finite number, got {m.value}")
        keys = [m.key for m in meas]
        if len(set(keys)) != len(keys):
            dup = next(k for k in keys if keys.count(k) > 1)
            raise InputError(f"measurement {dup} given twice")
        # ---- size classes per group
        self.grid: dict = {}
        for s in net.streams:
            g = groups[s]
            pts = {x for col in sized[s].values() for x in col}
            self.grid.setdefault(g, set()).update(pts)
        if sizes_mm is not None:
            grid = sorted({float(x) for x in sizes_mm}, reverse=True)
            for s in net.streams:
                for col, pts in sized[s].items():
                    for x in pts:
                        if not any(math.isclose(x, y, rel_tol=1e-9) for y in grid):
                            raise InputError(f"{s}.{col}: size {x:g} mm is not one of the "
                                             f"size classes {grid}")
            for g in self.grid:
                members = [s for s in net.streams if groups[s] == g]
                if not self.grid[g]:
                    continue
                for x in grid:
                    if not any(math.isclose(x, y, rel_tol=1e-9) for y in self.grid[g]):
                        raise InputError(
                            f"size class {x:g} mm is measured in no stream of "
                            f"{', '.join(members)}: it cannot be balanced; drop it from the "
                            f"size classes")
                self.grid[g] = set(grid)
        self.grid = {g: np.array(sorted(v, reverse=True)) for g, v in self.grid.items()}
        self.sizes_of = {s: self.grid[groups[s]] for s in net.streams}
        self.sized = sized
        ref = [m.value for m in meas if m.key[0] == "total" and m.value > 0]
        self.ref_flow = float(np.mean(ref)) if ref else 1.0
        frac0 = {c: [m.value for m in meas if m.key[0] == "fraction" and m.key[2] == c]
                 for c in C}
        self.w0 = np.array([np.mean(frac0[c]) if frac0[c] else 1.0 / len(C) for c in C])
        self.w0 = self.w0 / self.w0.sum()
        self._build()

    # --- variables
    def var(self, key, label, lb=-np.inf, ub=np.inf, x0=0.0):
        if key not in self.vars:
            self.vars[key] = len(self.sym)
            self.sym.append(ca.SX.sym("v%d" % len(self.sym)))
            self.lb.append(lb)
            self.ub.append(ub)
            self.x0.append(x0)
            self.var_label.append(label)
        return self.sym[self.vars[key]]

    def T(self, s):
        unit = "t" if s in self.net.inventories else "t/h"
        return self.var(("total", s), f"{s}: solids ({unit})", 0.0, np.inf, self.ref_flow)

    def w(self, s, c):
        C = self.net.components
        if len(C) == 1:
            return 1.0
        i = C.index(c)
        return self.var(("fraction", s, c), f"{s}: mass fraction of {c}", 0.0, 1.0, self.w0[i])

    def W(self, s):
        return self.var(("water", s), f"{s}: water (t/h)", 0.0, np.inf, 0.3 * self.ref_flow)

    def P(self, s, col, i):
        x = float(self.sizes_of[s][i])
        return self.var(("passing", s, col, x), f"{s}.{col} at {x:g} mm (% passing)", 0.0,
                        100.0, self._p0(s, col, x))

    def _p0(self, s, col, x):
        pts = self.sized[s].get(col) or {}
        if not pts:
            return 50.0
        xs = np.array(sorted(pts))
        ys = np.array([pts[v] for v in xs])
        return float(np.interp(np.log(x), np.log(xs), ys))

    def con(self, expr, label, kind, lo=0.0, hi=0.0):
        self.g.append((expr, lo, hi, label, kind))

    def _build(self):
        """The variables and constraints, in a fixed order (measured variables first), and the
        NLP."""
        self._add_measured()
        self._add_monotone()
        self._add_compositions()
        self.skipped = []
        self._add_blend_sums()
        for n in self.net.nodes:
            self._add_node_balance(n)
            if n.conserves_size:
                self._add_node_size_balance(n)
        self._compile()

    def _add_measured(self):
        """A variable per measurement, in their order; the derived ones (amounts, volumetric
        fractions) with their defining constraints."""
        net, C = self.net, self.net.components
        for m in self.meas:
            k, s = m.key, m.key[1]
            if k[0] == "total":
                self.T(s)
            elif k[0] == "fraction":
                self.w(s, k[2])
            elif k[0] == "water":
                self.W(s)
            elif k[0] == "amount":
                a = self.var(k, f"{s}: {k[2]} ({'t' if s in net.inventories else 't/h'})",
                             0.0, np.inf, m.value)
                self.con((a - self.T(s) * self.w(s, k[2])) / self.ref_flow,
                         f"{s}: {k[2]} = solids x mass fraction", "derived")
            elif k[0] == "volume_fraction":
                v = self.var(k, f"{s}: volumetric fraction of {k[2]}", 0.0, 1.0, m.value)
                rho = net.densities
                tot = sum(self.w(s, c) / rho[c] for c in C)
                self.con(v * tot - self.w(s, k[2]) / rho[k[2]],
                         f"{s}: volumetric fraction of {k[2]} from the mass fractions",
                         "derived")

    def _add_monotone(self):
        """Every grid point of every measured sized column, non-increasing towards the fines."""
        for s in self.net.streams:
            for col in self.sized[s]:
                n = len(self.sizes_of[s])
                for i in range(n):
                    self.P(s, col, i)
                for i in range(n - 1):
                    x0, x1 = self.sizes_of[s][i], self.sizes_of[s][i + 1]
                    self.con(self.P(s, col, i) - self.P(s, col, i + 1),
                             f"{s}.{col}: monotone between {x0:g} and {x1:g} mm",
                             "monotone", 0.0, np.inf)

    def _add_compositions(self):
        """Mass fractions sum to 1 (several components) in every stream with a measured
        fraction, in a node or sized."""
        net, C = self.net, self.net.components
        in_node = {s for n in net.nodes for s in (*n.inputs, *n.outputs)}
        if len(C) > 1:
            for s in net.streams:
                if any(("fraction", s, c) in self.vars for c in C) or s in in_node \
                        or self.sized[s]:
                    self.con(sum(self.w(s, c) for c in C) - 1.0,
                             f"{s}: mass fractions sum to 1", "composition")

    def _add_blend_sums(self):
        """Blend = sum of the components, by size, where every column is sized."""
        net, C = self.net, self.net.components
        for s in net.streams:
            cols = self.sized[s]
            if BLEND in cols and all(c in cols for c in C):
                for i, x in enumerate(self.sizes_of[s]):
                    self.con((self.P(s, BLEND, i)
                              - sum(self.w(s, c) * self.P(s, c, i) for c in C)) / 100.0,
                             f"{s}: blend vs components at {x:g} mm", "blend")
            elif cols and len(C) > 1:
                missing = [c for c in [*C, BLEND] if c not in cols]
                self.skipped.append(f"{s}: blend vs components not balanced "
                                    f"({', '.join(missing)} not sized)")

    def _add_node_balance(self, n: Node):
        """Node ``n``: solids by component in = out, and water where it is conserved and
        measured somewhere around the node."""
        C = self.net.components
        ins, outs = n.inputs, n.outputs
        scale = self.ref_flow
        for c in C:
            self.con((sum(self.T(s) * self.w(s, c) for s in ins)
                      - sum(self.T(s) * self.w(s, c) for s in outs)) / scale,
                     f"{n.name}: {c if len(C) > 1 else 'solids'} in = out", "node")
        if n.conserves_water and any(("water", s) in self.vars for s in (*ins, *outs)):
            self.con((sum(self.W(s) for s in ins) - sum(self.W(s) for s in outs)) / scale,
                     f"{n.name}: water in = out", "node")

    def _size_balanced_columns(self, n: Node) -> list:
        """The columns node ``n`` balances by size (sized in all its streams; the blend only
        when the components are not); the other sized columns are noted in ``skipped``."""
        C = self.net.components
        streams = (*n.inputs, *n.outputs)
        balanced = [col for col in [*C, BLEND]
                    if all(col in self.sized[s] for s in streams)]
        if all(c in balanced for c in C) and BLEND in balanced:
            balanced.remove(BLEND)
        for col in [*C, BLEND]:
            if col not in balanced and any(col in self.sized[s] for s in streams):
                self.skipped.append(f"{n.name}: {col} not balanced by size (not sized "
                                    f"in every stream of the node)")
        return balanced

    def _size_flow(self, s, col, i):
        """Flow of column ``col`` of stream ``s`` passing size class ``i`` (t/h x %)."""
        wc = 1.0 if col == BLEND else self.w(s, col)
        return self.T(s) * wc * self.P(s, col, i)

    def _add_node_size_balance(self, n: Node):
        """Node ``n`` (one that breaks no particles): in = out size class by size class."""
        ins, outs = n.inputs, n.outputs
        scale = self.ref_flow
        for col in self._size_balanced_columns(n):
            sizes = self.sizes_of[ins[0]]
            for i, x in enumerate(sizes):
                self.con((sum(self._size_flow(s, col, i) for s in ins)
                          - sum(self._size_flow(s, col, i) for s in outs))
                         / (100.0 * scale),
                         f"{n.name}: {col} in = out at {x:g} mm", "node by size")

    def _compile(self):
        """The constraint vectors and bounds, the weighted least-squares NLP and its solver."""
        self.x = ca.vertcat(*self.sym)
        self.n = len(self.sym)
        self.meas_index = np.array([self.vars[m.key] for m in self.meas], dtype=int)
        exprs = [e for e, *_ in self.g]
        self.g_expr = ca.vertcat(*[ca.SX(e) if not isinstance(e, ca.SX) else e for e in exprs])
        self.lbg = np.array([lo for _, lo, _, _, _ in self.g], float)
        self.ubg = np.array([hi for _, _, hi, _, _ in self.g], float)
        self.g_label = [lab for _, _, _, lab, _ in self.g]
        self.g_kind = [k for *_, k in self.g]
        self.eq = self.lbg == self.ubg
        mv = ca.SX.sym("m", len(self.meas))
        iw = ca.SX.sym("iw", len(self.meas))
        xm = self.x[self.meas_index.tolist()] if len(self.meas) else ca.SX(0, 1)
        f = ca.sumsqr(iw * (xm - mv))
        self.nlp = {"x": self.x, "f": f, "g": self.g_expr, "p": ca.vertcat(mv, iw)}
        self.g_fun = ca.Function("g", [self.x], [self.g_expr])
        self.jac_g = ca.Function("A", [self.x], [ca.jacobian(self.g_expr, self.x)])
        self.solver = ca.nlpsol("reconcile", "ipopt", self.nlp, dict(IPOPT_OPTIONS))

    def constraint_counts(self) -> dict:
        out = {}
        for k in self.g_kind:
            out[k] = out.get(k, 0) + 1
        return out


# ----------------------------------------------------------------------------- solve

def _sidak(alpha: float, n: int) -> float:
    from scipy.stats import norm

    if n <= 0:
        return float("nan")
    beta = 1.0 - (1.0 - alpha) ** (1.0 / n)
    return float(norm.ppf(1.0 - beta / 2.0))


class Reconciler:
    """Reconcile measurements over a network (module docstring); built once per network and
    set of measurement keys, then :meth:`solve`."""

    def __init__(self, net: Network, measurements: list, sizes_mm=None):
        self.net = net
        self.meas = list(measurements)
        if not self.meas:
            raise InputError("nothing to reconcile: no measurements")
        self.pb = _Problem(net, self.meas, sizes_mm)
        self._check_exact()

    # --- contradictions among exact values
    def _fixed_point(self):
        pb = self.pb
        lb, ub = np.array(pb.lb, float), np.array(pb.ub, float)
        x0 = np.array(pb.x0, float)
        for m, i in zip(self.meas, pb.meas_index):
            x0[i] = m.value
            if m.sigma is None:
                lb[i] = ub[i] = m.value
        return x0, lb, ub

    def _check_exact(self):
        """A constraint over exact values only that they violate: contradictory totals."""
        pb = self.pb
        x0, lb, ub = self._fixed_point()
        fixed = lb == ub
        sp = ca.jacobian(pb.g_expr, pb.x).sparsity()
        rows, cols = sp.get_triplet()
        depends = {}
        for r, c in zip(rows, cols):
            depends.setdefault(r, []).append(c)
        exact = {m.key: m.value for m in self.meas if m.sigma is None}
        for n in self.net.nodes:
            # solids in = out, every flow >= 0: with one side exact, the other side's exact
            # flows cannot exceed it (and must equal it when all are exact)
            for side, other in ((n.inputs, n.outputs), (n.outputs, n.inputs)):
                if not all(("total", s) in exact for s in side):
                    continue
                t_side = sum(exact[("total", s)] for s in side)
                known = [s for s in other if ("total", s) in exact]
                t_known = sum(exact[("total", s)] for s in known)
                tol = 1e-9 * max(1.0, abs(t_side))
                if t_known > t_side + tol or (len(known) == len(other)
                                             and abs(t_known - t_side) > tol):
                    vals = ", ".join(f"{s} {exact[('total', s)]:g}" for s in (*side, *known))
                    t_in, t_out = (t_side, t_known) if side is n.inputs else (t_known, t_side)
                    rel = "=" if len(known) == len(other) else ("<=" if side is n.outputs
                                                                else ">=")
                    raise InputError(
                        f"contradictory exact values: {n.name}: solids in ({t_in:g}) {rel} out "
                        f"({t_out:g}) does not hold with {vals} t/h (given without a sigma, "
                        f"so not adjusted); give one of them a sigma or correct it")
        g = np.array(pb.g_fun(x0).full()).ravel()
        for r in range(len(pb.g)):
            cs = depends.get(r, [])
            if cs and all(fixed[c] for c in cs):
                lo, hi = pb.lbg[r], pb.ubg[r]
                if g[r] < lo - 1e-9 or g[r] > hi + 1e-9:
                    vals = ", ".join(f"{pb.var_label[c]} = {x0[c]:g}" for c in sorted(set(cs)))
                    raise InputError(
                        f"contradictory exact values: {pb.g_label[r]} does not hold with "
                        f"{vals} (given without a sigma, so not adjusted); give one of them "
                        f"a sigma or correct it")

    def _solve_once(self, weights_on: np.ndarray, x_start=None):
        pb = self.pb
        x0, lb, ub = self._fixed_point()
        if x_start is not None:
            x0 = np.where(lb == ub, x0, x_start)
        mvals = np.array([m.value for m in self.meas])
        iw = np.array([0.0 if (m.sigma is None or not on) else 1.0 / m.sigma
                       for m, on in zip(self.meas, weights_on)])
        sol = pb.solver(x0=np.clip(x0, lb, ub), lbx=lb, ubx=ub, lbg=pb.lbg, ubg=pb.ubg,
                        p=np.concatenate([mvals, iw]))
        st = pb.solver.stats()
        status = st.get("return_status", "unknown")
        x = np.array(sol["x"].full()).ravel()
        self._lam = (np.array(sol["lam_x"].full()).ravel(), np.array(sol["lam_g"].full()).ravel())
        if status in ("Infeasible_Problem_Detected", "Restoration_Failed") or \
                status not in ("Solve_Succeeded", "Solved_To_Acceptable_Level"):
            g = np.array(pb.g_fun(x).full()).ravel()
            viol = np.maximum(pb.lbg - g, 0) + np.maximum(g - pb.ubg, 0)
            worst = [int(r) for r in np.argsort(-viol)[:3] if viol[r] > 1e-6]
            if status in ("Infeasible_Problem_Detected", "Restoration_Failed") or worst:
                what = "; ".join(f"{pb.g_label[r]} (off by {viol[r]:.3g})" for r in worst)
                raise InputError(
                    f"the survey cannot be balanced: {what or 'no point meets the balances'}: "
                    f"these cannot hold together with the bounds (0..100 % passing, monotone, "
                    f"fractions 0..1) and the exact values (IPOPT: {status})")
            raise SolverError(f"reconciliation did not converge ({status})", status, st)
        return x, status, int(st.get("iter_count", -1))

    def _statistics(self, x, weights_on):
        """Linearised statistics at ``x`` (module docstring)."""
        from scipy.linalg import null_space
        from scipy.stats import chi2

        pb = self.pb
        _, lb, ub = self._fixed_point()
        Afull = np.array(pb.jac_g(x).full())
        measured = np.zeros(pb.n, bool)
        sig = np.zeros(pb.n)
        for m, i, on in zip(self.meas, pb.meas_index, weights_on):
            if m.sigma is not None and on:
                measured[i] = True
                sig[i] = m.sigma
        fixed = lb == ub
        lam_x, lam_g = self._lam
        # strongly active bounds and inequalities (non-zero multiplier: the data press the
        # value against them; a value free inside a flat set has a zero multiplier)
        tol = ACTIVE_MULTIPLIER
        at_bound = (~measured) & (np.abs(lam_x) > tol)
        unknown = ~measured & ~fixed & ~at_bound
        # the equalities, and the active inequalities (monotone order) on an unmeasured value,
        # which hold it as a bound would
        active = ~pb.eq & (np.abs(lam_g) > tol)
        active &= np.any(Afull[:, unknown] != 0, axis=1)
        A = Afull[pb.eq | active]
        Am, Au = A[:, measured], A[:, unknown]
        if Au.shape[1]:
            Q = null_space(Au.T, rcond=1e-10).T if Au.size else np.eye(A.shape[0])
        else:
            Q = np.eye(A.shape[0])
        self._unobservable = _unobservable_of(Au, np.flatnonzero(unknown))
        B = Q @ Am * sig[measured]
        if B.size:
            U, S, Vt = np.linalg.svd(B, full_matrices=False)
            tol = max(B.shape) * np.finfo(float).eps * (S[0] if S.size else 0.0) * 1e3
            r = int(np.sum(S > max(tol, 1e-10)))
            Vr = Vt[:r].T
        else:
            r, Vr = 0, np.zeros((int(measured.sum()), 0))
        lev = np.sum(Vr**2, axis=1)       # V_ii / sigma_i^2
        mi = np.flatnonzero(measured)
        pos = {v: j for j, v in enumerate(mi)}
        e_all = np.zeros(len(self.meas))
        z = [None] * len(self.meas)
        red = [False] * len(self.meas)
        for k, (m, i, on) in enumerate(zip(self.meas, pb.meas_index, weights_on)):
            if i in pos:
                e_all[k] = (x[i] - m.value) / m.sigma
                j = pos[i]
                if lev[j] > 1e-10:
                    red[k] = True
                    z[k] = float(e_all[k] / math.sqrt(lev[j]))
        n_red = int(sum(red))
        gamma = float(np.sum(e_all**2))
        zc = {lv: _sidak(1.0 - lv, n_red) for lv in LEVELS}
        # equivalence sets: parallel rows of Vr (normalised)
        unit = np.zeros_like(Vr)
        ok = lev > 1e-10
        unit[ok] = Vr[ok] / np.sqrt(lev[ok])[:, None]

        def equivalent(k):
            j = pos[pb.meas_index[k]]
            out = []
            for k2, i2 in enumerate(pb.meas_index):
                if k2 != k and i2 in pos and red[k2]:
                    if abs(unit[j] @ unit[pos[i2]]) > 1 - 1e-7:
                        out.append(self.meas[k2].label)
            return out

        order = sorted((k for k in range(len(self.meas)) if red[k]),
                       key=lambda k: (-round(abs(z[k]), 9), -abs(e_all[k])))
        flagged = {f"{lv:g}": [self.meas[k].label for k in order if abs(z[k]) > zc[lv]]
                   for lv in LEVELS}
        return {
            "chi_square": gamma, "dof": r,
            "p_value": float(chi2.sf(gamma, r)) if r > 0 else float("nan"),
            "chi_square_critical_95": float(chi2.ppf(0.95, r)) if r > 0 else float("nan"),
            "n_redundant": n_red, "z_critical": {f"{k:g}": v for k, v in zc.items()},
            "flagged": flagged,
        }, z, red, e_all, order, equivalent, zc

    def solve(self, eliminate: bool = True, max_eliminations: int = 5,
              values=None) -> Reconciliation:
        """Reconcile; with ``eliminate`` run the serial elimination of gross errors
        (module docstring) while the global test fails (at most ``max_eliminations``).
        ``values``: new measured values in the order of the measurements (same keys and
        sigmas: another day's survey of the same layout reuses the NLP)."""
        t0 = time.perf_counter()
        if values is not None:
            values = np.asarray(values, float)
            if values.shape != (len(self.meas),):
                raise InputError(f"values: need {len(self.meas)} numbers, got {values.shape}")
            self.meas = [Measurement(m.key, float(v), m.sigma, m.label, m.unit)
                         for m, v in zip(self.meas, values)]
            self._check_exact()
        on = np.ones(len(self.meas), bool)
        x, status, iters = self._solve_once(on)
        stats, z, red, e_all, order, equivalent, zc = self._statistics(x, on)
        first = dict(stats)
        first["largest"] = [
            {"label": self.meas[k].label, "normalised": z[k],
             "adjustment_sigmas": float(e_all[k]), "equivalent": equivalent(k)}
            for k in order[:15]]
        z_first = list(z)
        x_first = x.copy()
        for row, k in zip(first["largest"], order[:15]):
            row["reconciled"] = float(x[self.pb.meas_index[k]])
        gross = []
        while eliminate and len(gross) < max_eliminations and stats["dof"] > 0 and \
                stats["chi_square"] > stats["chi_square_critical_95"] and order and \
                abs(z[order[0]]) > zc[LEVELS[0]]:
            k = order[0]
            before = stats["chi_square"]
            on[k] = False
            x_new, status, it = self._solve_once(on, x_start=x)
            iters += it
            x = x_new
            m = self.meas[k]
            est = m.value - x[self.pb.meas_index[k]]
            gross.append({"label": m.label, "normalised": z[k], "equivalent": equivalent(k),
                          "measured": m.value, "reconciled_without_it": float(x[self.pb.meas_index[k]]),
                          "estimated_error": float(est), "estimated_error_sigmas": float(est / m.sigma),
                          "chi_square_before": before})
            stats, z, red, e_all, order, equivalent, zc = self._statistics(x, on)
            gross[-1]["chi_square_after"] = stats["chi_square"]
            gross[-1]["dof_after"] = stats["dof"]
        rows = []
        for k, m in enumerate(self.meas):
            v = float(x[self.pb.meas_index[k]])
            rows.append({
                "label": m.label, "key": list(m.key), "unit": m.unit, "measured": m.value,
                "reconciled": v, "sigma": m.sigma, "adjustment": v - m.value,
                "adjustment_sigmas": None if m.sigma is None else (v - m.value) / m.sigma,
                "reconciled_before_elimination": float(x_first[self.pb.meas_index[k]]),
                "normalised": z_first[k], "redundant": z_first[k] is not None,
                **{f"flagged_{round(100 * lv)}": m.label in first["flagged"][f"{lv:g}"]
                   for lv in LEVELS},
                "eliminated": not on[k]})
        measured_keys = {m.key for m in self.meas}
        unobservable = getattr(self, "_unobservable", set())
        unmeasured = [{"label": self.pb.var_label[i], "key": list(key), "value": float(x[i]),
                       "determined": i not in unobservable}
                      for key, i in self.pb.vars.items()
                      if key not in measured_keys and key[0] != "passing"]
        values = {key: float(x[i]) for key, i in self.pb.vars.items()}
        notes = list(self.pb.skipped)
        return Reconciliation(
            measurements=rows, unmeasured=unmeasured, chi_square=stats["chi_square"],
            dof=stats["dof"], p_value=stats["p_value"],
            chi_square_critical=stats["chi_square_critical_95"],
            z_critical={lv: zc[lv] for lv in LEVELS}, gross_errors=gross, first=first,
            constraints=self.pb.constraint_counts(), values=values, status=status,
            iterations=iters, wall_s=time.perf_counter() - t0, notes=notes)


def reconcile(net: Network, measurements: list, sizes_mm=None, eliminate: bool = True,
              max_eliminations: int = 5) -> Reconciliation:
    """Reconcile ``measurements`` (a list of :class:`Measurement`) over ``net``."""
    return Reconciler(net, measurements, sizes_mm).solve(eliminate, max_eliminations)
