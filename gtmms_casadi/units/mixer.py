"""Sump or junction (unit kind ``mixer``): the sum of its inlet streams, plus water.

    f_out[c, i] = sum_s f_s[c, i],     w_out = sum_s w_s + w_add                    (M1)

w_add (t/h, >= 0) is water added at the sump (dilution water of a cyclone feed sump, mill
feed water).  No hold-up: a dynamic sump (a tank with a level) is a later unit.  Exact
conservation by construction.  Units: flow t/h.
"""

from __future__ import annotations

from typing import Sequence

from .. import validation as check
from ..config_reader import unit_bound
from ..errors import InputError
from .stream import Stream, check_compatible

KIND = "mixer"
INLETS = ("feed",)      # one port that takes any number of streams
OUTLETS = ("product",)


def mixer(inlets: Sequence[Stream], water_addition_tph=0.0,
          *, checked: bool = True) -> dict[str, Stream]:
    """Sum the inlet streams, eq (M1): {"product": Stream}."""
    inlets = list(inlets)
    if not inlets:
        raise InputError("mixer: at least one inlet stream is needed")
    check_compatible(inlets, "mixer inlets")
    if checked:
        check.non_negative(water_addition_tph, "water_addition_tph", "t/h")
    solids = list(inlets[0].solids)
    water = inlets[0].water
    for s in inlets[1:]:
        solids = [a + b for a, b in zip(solids, s.solids)]
        water = water + s.water
    return {"product": inlets[0].with_flows(solids, water + water_addition_tph)}


def parse_parameters(t, sizes) -> dict:
    """``[flowsheet.units.<name>]`` of a ``mixer``: ``water_addition_tph`` (t/h, default 0)."""
    return {"water_addition_tph": t.number("water_addition_tph", 0.0, low=0.0, unit="t/h",
                                              **unit_bound("water_addition_tph"))}
