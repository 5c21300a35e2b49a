"""Flowsheet configuration: units and named streams (TOML) validated into a graph.

The ``[flowsheet]`` section (docs/circuits.md) names the units and connects them by streams:

.. code-block:: toml

    [sizes]                       # the circuit's size grid, as in a mill config
    top_mm = 130.0

    [flowsheet]
    name = "LKAB KA2 with its trommel"

    [flowsheet.units.trommel]
    kind = "screen_whiten"
    d50c_mm = 5.5
    alpha = 4.0

    [[flowsheet.streams]]
    name = "discharge"
    from = "mill.product"         # "<unit>.<outlet>", or "feed" for a circuit feed
    to = "trommel.feed"           # "<unit>.<inlet>", or "product" for a circuit product

Everything is checked at load time with the project's readers (:class:`gtmms_casadi.config_reader._Table`),
and every mistake is a :class:`~gtmms_casadi.errors.ConfigError` whose message starts with the
key path and names the stream or unit:

* a unit of unknown kind, a bad parameter, a cut size outside the size grid (names the unit);
* a dangling stream (no ``from`` or no ``to``, an end naming a unit or port that does not
  exist, or a stream from "feed" straight to "product");
* a stream with two sources (a list in ``from``, or the same name given twice with different
  sources);
* an outlet with no stream, a unit with no outlet connected at all, an outlet feeding two
  streams (use a splitter), an inlet receiving nothing, two streams into a one-stream inlet
  (use a mixer);
* a recycle with no way out: a strongly connected set of units from which no stream reaches a
  circuit product (mass would accumulate without bound), or units no circuit feed reaches;
* a recycle with no way out for water: units that water reaches (from a feed or a water
  addition) with no path of water-carrying streams to a product, e.g. a screen with
  ``water_to_oversize = 1`` whose oversize returns to the mill (named by that key);
* no circuit feed (no circuit product is a recycle with no way out, and named so).

The graph analysis also gives what a sequential-modular solve (and the benchmark against the
equation-oriented circuit) needs: the recycles (strongly connected components, Tarjan, R.
(1972), "Depth-first search and linear graph algorithms", SIAM J. Comput. 1(2), 146-160,
doi:10.1137/0201010 [title, journal, volume, issue (June 1972) and DOI confirmed; pages
confirmed only from secondary citations]), a minimum set of *tear streams* per recycle (the
fewest streams whose removal leaves it acyclic: exact search over subsets for the small
recycles of grinding circuits, a depth-first back-edge set beyond that), and the calculation
order of the units once the tears are cut (a topological order, ties broken in declaration
order).

``circulating`` (optional) lists the streams whose solids make the circulating load
(recycle / fresh feed); by default the streams into the mill from other units.  The circuit solve itself (the units'
equations stacked into one CasADi system) is :mod:`gtmms_casadi.units.flowsheet` and
:class:`gtmms_casadi.mill.MillModel`.
"""

from __future__ import annotations

import itertools
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..config_reader import _sieves, _Table, read_text_file
from ..errors import ConfigError
from ..sizes import SizeClasses
from . import KINDS

#: The reserved ends of a stream: a circuit feed has ``from = "feed"``, a circuit product
#: ``to = "product"``.
FEED = "feed"
PRODUCT = "product"
_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_\-]*$")
#: Stream names that survey columns already use (``feed.*``, ``product.*``, ``contents.*``).
RESERVED_STREAM_NAMES = ("feed", "product", "contents")
#: Above this many streams in one recycle the tear set is found by depth-first back edges
#: instead of an exact search over subsets.
EXACT_TEAR_LIMIT = 16


@dataclass(frozen=True)
class Port:
    """One end of a stream at a unit: ``unit.port``."""

    unit: str
    port: str

    def __str__(self) -> str:
        return f"{self.unit}.{self.port}"


@dataclass(frozen=True)
class UnitNode:
    name: str
    kind: str
    parameters: dict
    inlets: tuple[str, ...]
    outlets: tuple[str, ...]
    key: str
    built: bool = True


@dataclass(frozen=True)
class StreamEdge:
    """A named stream; ``source`` None is a circuit feed, ``target`` None a circuit product."""

    name: str
    source: Port | None
    target: Port | None
    key: str

    @property
    def is_feed(self) -> bool:
        return self.source is None

    @property
    def is_product(self) -> bool:
        return self.target is None


@dataclass(frozen=True)
class Recycle:
    """A strongly connected set of units with the streams that run inside it."""

    units: tuple[str, ...]
    streams: tuple[str, ...]
    tear_streams: tuple[str, ...]


@dataclass(frozen=True)
class FlowsheetGraph:
    """A validated flowsheet: units, streams, recycles, tear streams, calculation order."""

    name: str
    source: str
    sizes: SizeClasses
    units: dict[str, UnitNode]
    streams: dict[str, StreamEdge]
    recycles: tuple[Recycle, ...] = ()
    calculation_order: tuple[str, ...] = ()
    raw: dict = field(default_factory=dict, repr=False)

    @property
    def feeds(self) -> list[str]:
        return [s.name for s in self.streams.values() if s.is_feed]

    @property
    def products(self) -> list[str]:
        return [s.name for s in self.streams.values() if s.is_product]

    @property
    def tear_streams(self) -> list[str]:
        return [t for r in self.recycles for t in r.tear_streams]

    def inlet_streams(self, unit: str) -> dict[str, list[str]]:
        """Inlet port -> names of the streams that enter it."""
        out = {p: [] for p in self.units[unit].inlets}
        for s in self.streams.values():
            if s.target is not None and s.target.unit == unit:
                out[s.target.port].append(s.name)
        return out

    def outlet_streams(self, unit: str) -> dict[str, str]:
        """Outlet port -> the name of the stream that leaves it."""
        return {s.source.port: s.name for s in self.streams.values()
                if s.source is not None and s.source.unit == unit}


# ------------------------------------------------------------------ checks shared by units

# ------------------------------------------------------------------ parsing

def _units(t: _Table, sizes: SizeClasses, context=None,
           classified: set | None = None) -> dict[str, UnitNode]:
    """The units by name; the names of the mills marked ``feed_classified = true`` are added
    to ``classified``."""
    classified = set() if classified is None else classified
    if not t.data:
        raise ConfigError(t.path, "at least one unit is needed ([flowsheet.units.<name>] "
                                  "with a kind)")
    out = {}
    for name in t.data:
        key = t.key(name)
        if not _NAME.match(name) or name in (FEED, PRODUCT):
            raise ConfigError(key, f"unit name {name!r} must start with a letter and hold only "
                                   f"letters, digits, '_' and '-', and not be {FEED!r} or "
                                   f"{PRODUCT!r} (the reserved stream ends)")
        ut = t.table(name, required=True)
        kind = ut.string("kind")
        if kind not in KINDS:
            raise ConfigError(ut.key("kind"), f"unknown unit kind {kind!r} of unit {name!r}; "
                                              f"the kinds are {sorted(KINDS)}")
        spec = KINDS[kind]
        if kind in CLASSIFIED_FEED_KINDS and ut.boolean("feed_classified", False):
            # the circuit says this mill is fed through a classifier (a ball mill in closed
            # circuit with its cyclones): checked against the streams by _check_classified
            classified.add(name)
        parameters = spec.parse(ut, sizes, context) if spec.takes_context else \
            spec.parse(ut, sizes)
        ut.finish()
        out[name] = UnitNode(name, kind, parameters, spec.inlets, tuple(spec.outlets(parameters)),
                             key, spec.built)
    t.finish(allowed_extra=set(t.data))
    return out


def _end(value, key: str, stream: str, what: str, units: dict[str, UnitNode]) -> Port | None:
    """Parse ``from``/``to`` of a stream: a Port, or None for the reserved end."""
    reserved = FEED if what == "from" else PRODUCT
    if not isinstance(value, str):
        raise ConfigError(key, f"stream {stream!r}: must be a string '<unit>.<port>' or "
                               f"{reserved!r}, got {value!r}")
    if value == reserved:
        return None
    if value in (FEED, PRODUCT):
        raise ConfigError(key, f"stream {stream!r}: {value!r} cannot be its {what!r} end "
                               f"(a stream comes from {FEED!r} and goes to {PRODUCT!r})")
    unit, dot, port = value.partition(".")
    if not dot or not port:
        raise ConfigError(key, f"stream {stream!r} is dangling: {value!r} is not "
                               f"'<unit>.<port>' (or {reserved!r})")
    if unit not in units:
        raise ConfigError(key, f"stream {stream!r} is dangling: it names unit {unit!r}, which "
                               f"is not in flowsheet.units {sorted(units)}")
    ports = units[unit].outlets if what == "from" else units[unit].inlets
    if port not in ports:
        side = "outlet" if what == "from" else "inlet"
        raise ConfigError(key, f"stream {stream!r} is dangling: unit {unit!r} "
                               f"({units[unit].kind}) has no {side} {port!r}; its {side}s are "
                               f"{list(ports)}")
    return Port(unit, port)


def _streams(value, path: str, units: dict[str, UnitNode]) -> dict[str, StreamEdge]:
    if not isinstance(value, list) or not value:
        raise ConfigError(path, "must be an array of tables ([[flowsheet.streams]] with name, "
                                "from and to), at least one")
    out: dict[str, StreamEdge] = {}
    for k, entry in enumerate(value):
        st = _Table(entry, f"{path}[{k}]")
        name = st.string("name")
        if not _NAME.match(name):
            raise ConfigError(st.key("name"), f"stream name {name!r} must start with a letter "
                                              f"and hold only letters, digits, '_' and '-'")
        if name in RESERVED_STREAM_NAMES:
            raise ConfigError(st.key("name"), f"stream name {name!r} is reserved: survey "
                                              f"columns use {list(RESERVED_STREAM_NAMES)} for "
                                              f"the fresh feed, the circuit product and the "
                                              f"mill contents; name the stream otherwise "
                                              f"(e.g. 'fresh_feed', 'discharge')")
        where = f"{st.path} (stream {name!r})"
        if not st.has("from"):
            raise ConfigError(st.key("from"), f"stream {name!r} is dangling: it has no source "
                                              f"(give from = '<unit>.<outlet>', or "
                                              f"from = {FEED!r} for a circuit feed)")
        if not st.has("to"):
            raise ConfigError(st.key("to"), f"stream {name!r} is dangling: it has no "
                                            f"destination (give to = '<unit>.<inlet>', or "
                                            f"to = {PRODUCT!r} for a circuit product)")
        src_raw = st.raw("from")
        if isinstance(src_raw, list):
            if len(src_raw) > 1:
                raise ConfigError(st.key("from"), f"stream {name!r} has two sources "
                                                  f"{src_raw}: a stream leaves one outlet; "
                                                  f"join streams with a mixer")
            src_raw = src_raw[0] if src_raw else None
        source = _end(src_raw, st.key("from"), name, "from", units)
        target = _end(st.raw("to"), st.key("to"), name, "to", units)
        st.finish()
        if source is None and target is None:
            raise ConfigError(where, f"stream {name!r} is dangling: it runs from {FEED!r} to "
                                     f"{PRODUCT!r} and touches no unit")
        if name in out:
            first = out[name]
            if first.source != source:
                a = FEED if first.source is None else str(first.source)
                b = FEED if source is None else str(source)
                raise ConfigError(where, f"stream {name!r} has two sources: {a!r} "
                                         f"({first.key}) and {b!r}; a stream leaves one "
                                         f"outlet (name the second stream otherwise)")
            raise ConfigError(where, f"stream {name!r} is given twice (first at {first.key})")
        out[name] = StreamEdge(name, source, target, st.path)
    return out


def _check_ports(units: dict[str, UnitNode], streams: dict[str, StreamEdge]) -> None:
    from_port: dict[Port, list[str]] = {}
    to_port: dict[Port, list[str]] = {}
    for s in streams.values():
        if s.source is not None:
            from_port.setdefault(s.source, []).append(s.name)
        if s.target is not None:
            to_port.setdefault(s.target, []).append(s.name)
    for u in units.values():
        connected = [p for p in u.outlets if Port(u.name, p) in from_port]
        if not connected:
            raise ConfigError(u.key, f"unit {u.name!r} has no outlet: none of its outlets "
                                     f"{list(u.outlets)} is the source of a stream (material "
                                     f"would enter and never leave); add a stream "
                                     f"from = '{u.name}.{u.outlets[0]}'")
        for p in u.outlets:
            names = from_port.get(Port(u.name, p), [])
            if not names:
                raise ConfigError(u.key, f"outlet '{u.name}.{p}' has no stream: every outlet "
                                         f"needs one (to = {PRODUCT!r} makes it a circuit "
                                         f"product)")
            if len(names) > 1:
                raise ConfigError(streams[names[1]].key,
                                  f"outlet '{u.name}.{p}' is the source of two streams "
                                  f"{names}: an outlet feeds one stream; split it with a "
                                  f"splitter unit")
        many = KINDS[u.kind].many_inlets
        for p in u.inlets:
            names = to_port.get(Port(u.name, p), [])
            if not names:
                raise ConfigError(u.key, f"inlet '{u.name}.{p}' receives no stream; give it "
                                         f"one (from = {FEED!r} for a circuit feed)")
            if len(names) > 1 and p not in many:
                raise ConfigError(streams[names[1]].key,
                                  f"inlet '{u.name}.{p}' receives two streams {names} but "
                                  f"takes one; join them in a mixer unit first")


# ------------------------------------------------------------------ graph analysis

def _edges(units, streams):
    """Unit-level edges (source unit, target unit, stream name), in declaration order."""
    return [(s.source.unit, s.target.unit, s.name) for s in streams.values()
            if s.source is not None and s.target is not None]


def strongly_connected_components(nodes: list[str], edges) -> list[list[str]]:
    """Tarjan's strongly connected components (iterative), each in declaration order;
    components in reverse topological order of the condensation (Tarjan's own order)."""
    succ = {v: [] for v in nodes}
    for a, b, _ in edges:
        succ[a].append(b)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    out: list[list[str]] = []
    counter = 0
    order = {v: k for k, v in enumerate(nodes)}
    for root in nodes:
        if root in index:
            continue
        work = [(root, iter(succ[root]))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            v, it = work[-1]
            advanced = False
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(succ[w])))
                    advanced = True
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            if advanced:
                continue
            work.pop()
            if work:
                u = work[-1][0]
                low[u] = min(low[u], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                out.append(sorted(comp, key=order.__getitem__))
    return out


def _is_acyclic(nodes, edges) -> bool:
    indeg = {v: 0 for v in nodes}
    succ = {v: [] for v in nodes}
    for a, b, _ in edges:
        succ[a].append(b)
        indeg[b] += 1
    ready = [v for v in nodes if indeg[v] == 0]
    seen = 0
    while ready:
        v = ready.pop()
        seen += 1
        for w in succ[v]:
            indeg[w] -= 1
            if indeg[w] == 0:
                ready.append(w)
    return seen == len(nodes)


def minimum_tear_set(nodes: list[str], edges) -> tuple[str, ...]:
    """The fewest streams of a recycle whose removal leaves it acyclic (stream names).

    Exact (subsets by increasing size, first in declaration order) up to
    :data:`EXACT_TEAR_LIMIT` streams; beyond, the back edges of a depth-first search from the
    first unit (acyclic after removal, not always minimum).
    """
    if len(edges) <= EXACT_TEAR_LIMIT:
        for k in range(1, len(edges) + 1):
            for cut in itertools.combinations(range(len(edges)), k):
                kept = [e for i, e in enumerate(edges) if i not in cut]
                if _is_acyclic(nodes, kept):
                    return tuple(edges[i][2] for i in cut)
    succ = {v: [] for v in nodes}
    for a, b, s in edges:
        succ[a].append((b, s))
    state: dict[str, int] = {}
    tears: list[str] = []

    def visit(v):
        state[v] = 1
        for w, s in succ[v]:
            if state.get(w) == 1:
                tears.append(s)
            elif w not in state:
                visit(w)
        state[v] = 2
    for v in nodes:
        if v not in state:
            visit(v)
    return tuple(tears)


def _topological_order(nodes: list[str], edges) -> tuple[str, ...]:
    order = {v: k for k, v in enumerate(nodes)}
    indeg = {v: 0 for v in nodes}
    succ = {v: [] for v in nodes}
    for a, b, _ in edges:
        succ[a].append(b)
        indeg[b] += 1
    ready = sorted((v for v in nodes if indeg[v] == 0), key=order.__getitem__)
    out = []
    while ready:
        v = ready.pop(0)
        out.append(v)
        for w in succ[v]:
            indeg[w] -= 1
            if indeg[w] == 0:
                ready.append(w)
                ready.sort(key=order.__getitem__)
    return tuple(out)


def _carries_nothing(s: StreamEdge, units: dict[str, UnitNode]) -> bool:
    """A stream from a splitter outlet with fraction 0: it is no way out of a recycle."""
    if s.source is None or units[s.source.unit].kind != "splitter":
        return False
    return units[s.source.unit].parameters["fractions"][s.source.port] == 0.0


def _water_stopped_by(s: StreamEdge, units: dict[str, UnitNode]) -> str | None:
    """The key path of the unit parameter that leaves stream ``s`` without water, or None if
    it may carry water: a splitter outlet of fraction 0, a screen's undersize at
    ``water_to_oversize = 1`` (or its oversize at 0).  A hydrocyclone's water split follows
    from its operation (Plitt's Rf), not from a parameter, and is not judged here."""
    if s.source is None:
        return None
    unit = units[s.source.unit]
    if _carries_nothing(s, units):
        return f"{unit.key}.fractions.{s.source.port}"
    if unit.kind == "screen_whiten":
        w = unit.parameters.get("water_to_oversize")
        if (s.source.port == "undersize" and w == 1.0) or (s.source.port == "oversize"
                                                             and w == 0.0):
            return f"{unit.key}.water_to_oversize"
    return None


def _reachable(start, neighbours: dict) -> set:
    """``start`` and every unit reached from it along ``neighbours`` (a graph search)."""
    seen = set(start)
    todo = list(seen)
    while todo:
        for w in neighbours[todo.pop()]:
            if w not in seen:
                seen.add(w)
                todo.append(w)
    return seen


def _check_water_way_out(units: dict[str, UnitNode], streams: dict[str, StreamEdge]) -> None:
    """Every unit that water reaches (from the circuit feeds and the units that add water)
    must have a path of streams that carry water to a circuit product; a recycle whose only
    ways out carry no water (a trommel sending all its water to the oversize returned to the
    mill) would fill with water without bound.  A :class:`ConfigError` names the parameter
    that stops the water (:func:`_water_stopped_by`)."""
    wet = [s for s in streams.values() if _water_stopped_by(s, units) is None]
    succ = {v: [] for v in units}
    pred = {v: [] for v in units}
    for s in wet:
        if s.source is not None and s.target is not None:
            succ[s.source.unit].append(s.target.unit)
            pred[s.target.unit].append(s.source.unit)
    sources = {s.target.unit for s in streams.values() if s.is_feed} | {
        v for v, u in units.items() if float(u.parameters.get("water_addition_tph", 0.0)) > 0}
    sources = _reachable(sources, succ)
    out = _reachable({s.source.unit for s in wet if s.is_product}, pred)
    stuck = [v for v in units if v in sources and v not in out]
    if not stuck:
        return
    stopped = ((s, _water_stopped_by(s, units)) for s in streams.values()
               if s.source is not None and s.source.unit in sources)
    dry = [(s, key) for s, key in stopped if key is not None]
    loop = sorted(stuck, key=list(units).index)
    if dry:
        s, key = dry[0]
        raise ConfigError(key, (
            f"recycle with no way out for water: stream {s.name!r} from {s.source.unit!r} "
            f"carries no water at this setting, and no other stream takes the water of units "
            f"{loop} to a circuit product, so water would accumulate in the circuit without "
            f"bound (the solids have a way out, the water has none); let some water leave "
            f"with the product (for a screen, water_to_oversize < 1)"))
    raise ConfigError(units[loop[0]].key, f"recycle with no way out for water: no stream "
                                          f"takes the water of units {loop} to a circuit "
                                          f"product")


#: Unit kinds that may say ``feed_classified = true`` (mills).
CLASSIFIED_FEED_KINDS = ("gtmms_mill", "ball_mill_perfect_mixing")


def _check_classified(units: dict[str, UnitNode], streams: dict[str, StreamEdge],
                      classified: set) -> None:
    """A mill marked ``feed_classified = true`` takes no stream straight from another mill
    (through mixers and splitters, which classify nothing): its feed must pass a classifier
    (screen, cyclone) or come from outside the mills."""
    def mill_upstream(unit, seen):
        for s in streams.values():
            if s.is_feed or s.target is None or s.target.unit != unit:
                continue
            src = s.source.unit
            if units[src].kind in CLASSIFIED_FEED_KINDS:
                return s.name, src
            if units[src].kind in ("mixer", "splitter") and src not in seen:
                found = mill_upstream(src, seen | {src})
                if found:
                    return found
        return None

    for name in sorted(classified):
        found = mill_upstream(name, {name})
        if found:
            stream, src = found
            raise ConfigError(f"{units[name].key}.feed_classified",
                              f"unit {name!r} is fed through a classifier, but stream "
                              f"{stream!r} brings it mill {src!r}'s discharge with no "
                              f"classifier between (put a screen or cyclones on that stream, "
                              f"or drop feed_classified)")


def _analyse(units: dict[str, UnitNode], streams: dict[str, StreamEdge], path: str):
    nodes = list(units)
    edges = _edges(units, streams)
    flowing = [e for e in edges if not _carries_nothing(streams[e[2]], units)]
    if not any(s.is_feed for s in streams.values()):
        raise ConfigError(path, f"the circuit has no feed: give a stream from = {FEED!r}")
    comps = strongly_connected_components(nodes, edges)
    comp_of = {v: k for k, comp in enumerate(comps) for v in comp}

    def inside(comp):
        members = set(comp)
        return [e for e in edges if e[0] in members and e[1] in members]

    # which units reach a product, which are reached from a feed
    pred = {v: [] for v in nodes}
    succ = {v: [] for v in nodes}
    for a, b, _ in flowing:
        pred[b].append(a)
        succ[a].append(b)
    reach_out = _reachable({s.source.unit for s in streams.values()
                            if s.is_product and not _carries_nothing(s, units)}, pred)
    if len(reach_out) < len(nodes):
        # the first closed component (no edge leaves it) among those that cannot get out
        for comp in reversed(comps):
            if comp[0] in reach_out:
                continue
            members = set(comp)
            if all(b in members for a, b, _ in edges if a in members):
                names = [s for _, _, s in inside(comp)]
                key = streams[names[0]].key if names else units[comp[0]].key
                none = "" if any(s.is_product for s in streams.values()) else \
                    " (the circuit has no product stream at all)"
                empty = [s.name for s in streams.values() if s.source is not None
                         and s.source.unit in members and _carries_nothing(s, units)]
                if empty:
                    none += (f" (streams {empty} leave it, but their splitter fraction is "
                             f"0: they carry nothing)")
                raise ConfigError(key, (
                    f"recycle with no way out: units {comp} and streams {names} form a loop "
                    f"from which no stream reaches a circuit product{none}, so mass would "
                    f"accumulate without bound; give one of them an outlet that leads to "
                    f"to = {PRODUCT!r}"))
        stuck = [v for v in nodes if v not in reach_out]
        raise ConfigError(units[stuck[0]].key, f"unit {stuck[0]!r} has no path to a circuit "
                                               f"product (to = {PRODUCT!r})")
    reach_in = _reachable({s.target.unit for s in streams.values() if s.is_feed}, succ)
    missing = [v for v in nodes if v not in reach_in]
    if missing:
        comp = comps[comp_of[missing[0]]]
        names = [s for _, _, s in inside(comp)]
        raise ConfigError(units[missing[0]].key, (
            f"unit {missing[0]!r} receives nothing from the circuit feeds (units {comp}, "
            f"streams {names}: a loop with no way in); connect it to a stream from a feed"))
    # distance (in streams) from the circuit feeds: tears are tried on the streams that run
    # back towards the feed first, so the loop is cut where a plant engineer would (the
    # returning oversize, not the mill discharge)
    dist = {v: 0 for v in (s.target.unit for s in streams.values() if s.is_feed)}
    frontier = list(dist)
    while frontier:
        nxt = []
        for v in frontier:
            for w in succ[v]:
                if w not in dist:
                    dist[w] = dist[v] + 1
                    nxt.append(w)
        frontier = nxt
    recycles = []
    for comp in reversed(comps):           # feed side first
        es = sorted(inside(comp), key=lambda e: dist[e[1]] - dist[e[0]])
        if len(comp) == 1 and not es:
            continue
        declared = [e[2] for e in inside(comp)]
        recycles.append(Recycle(tuple(comp), tuple(declared),
                                minimum_tear_set(comp, es)))
    tears = {t for r in recycles for t in r.tear_streams}
    order = _topological_order(nodes, [e for e in edges if e[2] not in tears])
    return tuple(recycles), order


def parse_flowsheet(section: dict, sizes: SizeClasses, source: str = "<dict>",
                    path: str = "flowsheet", read_mill=None, load_mill=None) -> FlowsheetGraph:
    """Validate a ``[flowsheet]`` table (the parsed TOML dict) on the size grid ``sizes``.

    ``read_mill(data, source, key)`` and ``load_mill(path, key)`` (the configuration
    reader's, passed down so that this module does not import it) read the definition of a
    mill unit with its own configuration (:func:`gtmms_casadi.units.gtmms_mill.
    parse_parameters`)."""
    from types import SimpleNamespace

    ft = _Table(section, path)
    name = ft.string("name", Path(source).stem)
    context = SimpleNamespace(source=source, read_mill=read_mill, load_mill=load_mill)
    classified: set = set()
    units = _units(ft.table("units", required=True), sizes, context, classified)
    streams = _streams(ft.raw("streams"), ft.key("streams"), units)
    circulating = ft.raw("circulating", [])
    if not isinstance(circulating, list) or not all(isinstance(c, str) for c in circulating):
        raise ConfigError(ft.key("circulating"), f"must be a list of stream names (the "
                                                 f"recycle streams of the circulating load), "
                                                 f"got {circulating!r}")
    for c in circulating:
        if c not in streams:
            raise ConfigError(ft.key("circulating"), f"stream {c!r} is not in the flowsheet; "
                                                     f"its streams are {list(streams)}")
    ft.finish()
    _check_ports(units, streams)
    _check_classified(units, streams, classified)
    recycles, order = _analyse(units, streams, path)
    _check_water_way_out(units, streams)
    return FlowsheetGraph(name=name, source=source, sizes=sizes, units=units, streams=streams,
                          recycles=recycles, calculation_order=order, raw=section)


def parse_flowsheet_file_data(data: dict, source: str = "<dict>") -> FlowsheetGraph:
    """A flowsheet file's data: ``[sizes]`` (as in a mill config) and ``[flowsheet]``."""
    root = _Table(data, "")
    sieves, _rule = _sieves(root.table("sizes", required=True))
    graph = parse_flowsheet(root.raw("flowsheet"), SizeClasses(np.asarray(sieves)), source)
    root.finish()
    return graph


def load_flowsheet(path) -> FlowsheetGraph:
    """Read and validate a flowsheet TOML file (``[sizes]`` and ``[flowsheet]``)."""
    path = Path(path)
    text = read_text_file(path, "flowsheet file")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), f"not valid TOML: {exc}") from exc
    return parse_flowsheet_file_data(data, str(path))
