"""The GTMMS III mill as a unit of a circuit (unit kind ``gtmms_mill``).

The mill is the configuration's own: its population balance, power, transport and grate
discharge are :class:`gtmms_casadi.mill.MillModel`'s terms (docs/model.md), built from the
sections at the top level of the circuit file.  As a unit it has

* one inlet, ``feed``, taking any number of streams: the fresh feed and the recycles (trommel
  oversize, cyclone underflow, crushed pebbles), summed by component and size class into the
  mill's first segment;
* one outlet, ``product``: the discharge of its last segment, the rate t_i m_i (t/h) of each
  class (grate classification times the Morrell-Stephenson discharge rate, or the configured
  constant rates) and the water at the water's rate;
* states of its own (the hold-ups by component, segment and class, and the water by
  segment), so the circuit model integrates it rather than calling it as a function.

Units: flow t/h, mass t.
"""

from __future__ import annotations

from .stream import Stream

KIND = "gtmms_mill"
INLETS = ("feed",)      # any number of streams, summed
OUTLETS = ("product",)


def discharge_stream(components, sizes, passage_rate_per_h, water_rate_per_h, holdup_t,
                     water_t) -> Stream:
    """The mill's ``product`` outlet: class rates (1/h, one vector per component) times the
    last segment's hold-ups (t), and the water rate (1/h) times its water (t); t/h."""
    return Stream(tuple(components), sizes,
                  tuple(t * m for t, m in zip(passage_rate_per_h, holdup_t)),
                  water_rate_per_h * water_t)


def fresh_feed_stream(components, sizes, feed_rate_tph, blend, feed_retained,
                      water_tph) -> Stream:
    """The circuit feed: the configured size distribution of each component (mass fraction
    retained per class) at the feed rate (t/h) and blend (mass fractions), with its water."""
    import casadi as ca

    return Stream(tuple(components), sizes,
                  tuple(feed_rate_tph * blend[c] * ca.DM(feed_retained[c])
                        for c in range(len(components))), water_tph)


def parse_parameters(t, sizes, context=None) -> dict:
    """``[flowsheet.units.<name>]`` of a mill of the GTMMS structure.

    Without ``config`` the unit is the configuration's own mill ([mill], [components],
    [breakage], ... at the top level of the circuit file); exactly one unit of a circuit is.
    ``config`` gives another mill its own definition: a path to a mill TOML file (relative to
    the circuit file) or an inline table holding a mill configuration's sections.  It is read
    and validated here (``context.read_mill(data, source, key)``, the configuration reader:
    errors name the file or the key path) and must not itself be a circuit.  Its [feed] is
    not used (the unit is fed by its streams); its components must be the circuit's (names,
    order and densities) and its size classes the circuit's (checked by the configuration
    reader, naming the unit, the configuration's own mill and both grids), unless
    ``grid_mapping = "redistribute"``: its inlet and discharge are then mapped between the
    grids by mass-conserving redistribution (:mod:`gtmms_casadi.grid_mapping`)."""
    from ..errors import ConfigError

    if not t.has("config"):
        if t.has("grid_mapping"):
            from ..errors import ConfigError

            raise ConfigError(t.key("grid_mapping"), "applies to a mill with its own definition "
                                                     "(config = ...); this configuration's own "
                                                     "mill is on the circuit's [sizes]")
        return {}
    if context is None or context.read_mill is None:
        raise ConfigError(t.key("config"), "a mill unit's own definition is read with a circuit "
                                           "configuration (a mill config with [flowsheet], "
                                           "gtmms_casadi.config), not from a flowsheet file alone")
    raw = t.raw("config")
    key = t.key("config")
    if isinstance(raw, str):
        from pathlib import Path

        path = Path(raw)
        if not path.is_absolute():
            path = Path(context.source).parent / path
        if not path.is_file():
            raise ConfigError(key, f"mill file {str(path)!r} of unit {t.path.rsplit('.', 1)[-1]!r} "
                                   f"does not exist (a path is relative to the circuit file)")
        config = context.load_mill(path, key)
    elif isinstance(raw, dict):
        config = context.read_mill(raw, f"{context.source}:{key}", key)
    else:
        raise ConfigError(key, f"must be the path of a mill TOML file or an inline table of a "
                               f"mill configuration's sections, got {raw!r}")
    if config.flowsheet is not None:
        raise ConfigError(key, f"the mill definition of unit {t.path.rsplit('.', 1)[-1]!r} is "
                               f"itself a circuit ([flowsheet]); a unit's mill is one mill")
    mapping = t.string("grid_mapping", "none", choices={"none", "redistribute"})
    return {"config": config, "grid_mapping": mapping}
