"""Splitter (unit kind ``splitter``): fixed fractions of the feed to each outlet.

    f_k[c, i] = s_k f[c, i],   w_k = s_k w,   sum_k s_k = 1                            (S1)

The same fraction for every component, class and the water (a pipe split, a distributor, a
bleed), unlike a classifier.  The outlets are named by the fractions (``fractions = {a =
0.3, b = 0.7}``); the last outlet is written as the feed minus the others, so the split
conserves every component and class to rounding even when the fractions are CasADi symbols
(then only the first K - 1 fractions enter the equations).  Units: flow t/h.
"""

from __future__ import annotations

from typing import Mapping

from .. import validation as check
from ..backend import is_casadi
from ..errors import ConfigError, InputError
from .stream import Stream

KIND = "splitter"
INLETS = ("feed",)


def outlets(parameters: Mapping) -> tuple[str, ...]:
    """A splitter's outlets are the names of its fractions, in order."""
    return tuple(parameters["fractions"])


def splitter(feed: Stream, fractions: Mapping[str, object],
             *, checked: bool = True) -> dict[str, Stream]:
    """Split ``feed`` by ``fractions`` (outlet name -> fraction), eq (S1)."""
    names = list(fractions)
    if len(names) < 2:
        raise InputError(f"splitter: at least 2 outlets are needed, got {names}")
    values = [fractions[k] for k in names]
    numeric = [float(v) for v in values if not is_casadi(v)]
    if checked:
        check.fraction(numeric, "splitter fractions")
    if len(numeric) == len(values) and abs(sum(numeric) - 1.0) > 1e-9:
        raise InputError(f"splitter fractions must sum to 1, they sum to {sum(numeric)!r}")
    out = {}
    rest_solids, rest_water = list(feed.solids), feed.water
    for k, s in zip(names[:-1], values[:-1]):
        part = [s * f for f in feed.solids]
        out[k] = feed.with_flows(part, s * feed.water)
        rest_solids = [r - p for r, p in zip(rest_solids, part)]
        rest_water = rest_water - s * feed.water
    out[names[-1]] = feed.with_flows(rest_solids, rest_water)
    return out


def parse_parameters(t, sizes) -> dict:
    """``[flowsheet.units.<name>]`` of a ``splitter``: ``fractions`` (a table outlet ->
    fraction in [0, 1], at least 2, summing to 1)."""
    ft = t.table("fractions", required=True)
    if len(ft.data) < 2:
        raise ConfigError(ft.path, f"a splitter needs at least 2 outlets, got "
                                   f"{sorted(ft.data)}")
    import re

    for k in ft.data:
        if not re.match(r"^[A-Za-z][A-Za-z0-9_\-]*$", k):
            raise ConfigError(ft.key(k), f"outlet name {k!r} must start with a letter and "
                                         f"hold only letters, digits, '_' and '-'")
    fractions = {k: ft.number(k, low=0.0, high=1.0) for k in ft.data}
    ft.finish()
    total = sum(fractions.values())
    if abs(total - 1.0) > 1e-9:
        raise ConfigError(ft.path, f"fractions must sum to 1, they sum to {total!r}")
    return {"fractions": fractions}
