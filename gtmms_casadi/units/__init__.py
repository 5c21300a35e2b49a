"""Unit models of a grinding circuit, one module each, and the registry of unit kinds.

A unit maps inlet :class:`~gtmms_casadi.units.stream.Stream` s to outlet streams with its own
parameters (docs/circuits.md).  Every unit module offers pure functions of numpy or CasADi
values and a ``parse_parameters(table, sizes)`` that validates its TOML table; the registry
below tells the flowsheet parser (:mod:`gtmms_casadi.units.flowsheet_config`) each kind's
ports.  Kinds are named by their published source, as JKSimMet and Met Dynamics do:

=====================  ===========================================  ====================
kind                   model                                        module
=====================  ===========================================  ====================
``screen_whiten``      screen / trommel, Whiten's efficiency curve  ``screen.py``
``hydrocyclone_plitt`` hydrocyclone, Plitt (1976; Flintoff et al.)  ``hydrocyclone.py``
``crusher_whiten``     crusher, Whiten (1972)                       ``crusher.py``
``mixer``              sump / junction (+ water)                    ``mixer.py``
``splitter``           fixed split fractions                        ``splitter.py``
``sump``               pump sump with a hold-up (perfect mixing)    ``sump.py``
``gtmms_mill``         the GTMMS III mill (this configuration's,    ``gtmms_mill.py``
                       or its own file / inline table)
``ball_mill_perfect_   Whiten's perfect-mixing ball mill (r/d*,     ``ball_mill_perfect_
mixing``               JKSimMet form)                                mixing.py``
=====================  ===========================================  ====================
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

from . import (ball_mill_perfect_mixing, crusher, gtmms_mill, hydrocyclone, mixer, screen,
               splitter, sump)
from .stream import Stream


@dataclass(frozen=True)
class UnitKind:
    """What the flowsheet parser needs to know of a unit kind."""

    kind: str
    title: str
    inlets: tuple[str, ...]
    outlets: Callable[[dict], tuple[str, ...]]
    parse: Callable
    #: inlet ports that take any number of streams (summed); the others take exactly one
    many_inlets: frozenset = field(default_factory=frozenset)
    #: False for a kind the parser knows but no unit model evaluates yet
    built: bool = True
    #: True for a unit with states of its own (mill, sump): the circuit model integrates it,
    #: its outlets are functions of its states (:mod:`gtmms_casadi.units.flowsheet`)
    holdup: bool = False
    #: evaluate(parameters, inlets, densities, checked) -> {outlet: Stream}: ``inlets`` maps
    #: each inlet port to its list of streams, ``densities`` the components' densities (t/m3);
    #: ``checked=False`` skips the checks of the parameters (read and validated with the
    #: configuration: the symbolic circuit's build), never those of the streams' numbers
    evaluate: Callable | None = None
    #: True for a kind whose ``parse`` takes the reader's context (the circuit file's path
    #: and the mill configuration reader: a mill unit with its own definition)
    takes_context: bool = False
    #: True for a mill (its power, filling and specific energy are reported per unit)
    mill: bool = False

    def __call__(self, parameters: dict, inlets: dict, densities=None, *,
                 checked: bool = True) -> dict:
        if self.holdup:
            raise NotImplementedError(f"unit kind {self.kind!r} has states of its own: the "
                                      f"circuit model integrates it (gtmms_casadi.mill."
                                      f"MillModel); it is not a function of its inlet streams")
        if not self.built or self.evaluate is None:
            raise NotImplementedError(f"unit kind {self.kind!r} is declared for the flowsheet "
                                      f"graph but has no unit model yet")
        return self.evaluate(parameters, inlets, densities, checked)


def _fixed(names: tuple[str, ...]) -> Callable[[dict], tuple[str, ...]]:
    return lambda parameters: names


def _one(inlets: dict, port: str = "feed") -> Stream:
    (stream,) = inlets[port]
    return stream


def _eval_screen(p, inlets, densities, checked=True):
    return screen.screen_whiten(_one(inlets), checked=checked, **p)


def _eval_cyclone(p, inlets, densities, checked=True):
    if densities is None:
        raise ValueError("hydrocyclone_plitt needs the components' densities")
    return hydrocyclone.hydrocyclone_plitt(_one(inlets), densities, checked=checked, **p)


def _eval_crusher(p, inlets, densities, checked=True):
    q = dict(p)
    q.pop("breakage")            # "broadbent_callcott", the crusher's default
    return crusher.crusher_whiten(_one(inlets), checked=checked, **q)


def _eval_mixer(p, inlets, densities, checked=True):
    return mixer.mixer(inlets["feed"], checked=checked, **p)


def _eval_splitter(p, inlets, densities, checked=True):
    return splitter.splitter(_one(inlets), p["fractions"], checked=checked)


KINDS: dict[str, UnitKind] = {
    screen.KIND: UnitKind(screen.KIND, "Screen (Whiten efficiency curve)", screen.INLETS,
                          _fixed(screen.OUTLETS), screen.parse_parameters,
                          evaluate=_eval_screen),
    hydrocyclone.KIND: UnitKind(hydrocyclone.KIND, "Hydrocyclone (Plitt)", hydrocyclone.INLETS,
                                _fixed(hydrocyclone.OUTLETS), hydrocyclone.parse_parameters,
                                evaluate=_eval_cyclone),
    crusher.KIND: UnitKind(crusher.KIND, "Crusher (Whiten)", crusher.INLETS,
                           _fixed(crusher.OUTLETS), crusher.parse_parameters,
                           evaluate=_eval_crusher),
    mixer.KIND: UnitKind(mixer.KIND, "Sump / mixer", mixer.INLETS, _fixed(mixer.OUTLETS),
                         mixer.parse_parameters, many_inlets=frozenset({"feed"}),
                         evaluate=_eval_mixer),
    splitter.KIND: UnitKind(splitter.KIND, "Splitter (fixed fractions)", splitter.INLETS,
                            splitter.outlets, splitter.parse_parameters,
                            evaluate=_eval_splitter),
    sump.KIND: UnitKind(sump.KIND, "Pump sump", sump.INLETS, _fixed(sump.OUTLETS),
                        sump.parse_parameters, many_inlets=frozenset({"feed"}), holdup=True),
    gtmms_mill.KIND: UnitKind(gtmms_mill.KIND, "GTMMS III mill", gtmms_mill.INLETS,
                              _fixed(gtmms_mill.OUTLETS), gtmms_mill.parse_parameters,
                              many_inlets=frozenset({"feed"}), holdup=True,
                              takes_context=True, mill=True),
    ball_mill_perfect_mixing.KIND: UnitKind(
        ball_mill_perfect_mixing.KIND, "Ball mill (Whiten perfect mixing)",
        ball_mill_perfect_mixing.INLETS, _fixed(ball_mill_perfect_mixing.OUTLETS),
        ball_mill_perfect_mixing.parse_parameters, many_inlets=frozenset({"feed"}),
        holdup=True, mill=True),
}

__all__ = ["KINDS", "Stream", "UnitKind", "ball_mill_perfect_mixing", "crusher", "gtmms_mill", "hydrocyclone", "mixer",
           "screen", "splitter", "sump"]
