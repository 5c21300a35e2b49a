"""The model of a configuration: :class:`MillModel`, the name every job builds.

``MillModel(config)`` (and ``MillModel(config, torn_streams=...)``) is the
:class:`~gtmms_casadi.flowsheet_model.FlowsheetModel` of the configuration: a flowsheet of
units joined by streams, the GTMMS III mill of the configuration's sections its first unit
(:class:`~gtmms_casadi.gtmms_mill_model.GtmmsMillModel`, the population balance of
docs/model.md); a configuration without ``[flowsheet]`` is a flowsheet of that one mill.  It
exposes the CasADi Functions with named inputs and outputs that every job (steady state,
simulation, MPC, blend optimisation, calibration) calls:

``dae(x, z, u, p) -> (xdot, alg)``
    semi-explicit DAE: the shared sub-expressions (segment totals, component volumes, power
    absorption normalisers, power density, discharge rate, a circuit's streams into the units
    with a hold-up) are algebraic variables z with ``alg = z - aggregates(x, u, p) = 0``;
``aggregates(x, u, p) -> z``   the lifted variables in closed form;
``ode(x, u, p) -> xdot``       the same model with z substituted (for CVODES and shooting);
``outputs(x, u, p) -> ...``    product rate by class and component, passing, P80, hold-ups,
    filling, net power, specific energy, in-mill volumetric fractions, energy split and
    adjustment factors per segment (a circuit: every stream, per mill);
``rate_terms(x, u, p) -> ...`` the first mill's first-order rate constants at a state;
``dae_jacobian(x, z, u, p) -> (xdot_x, xdot_z, alg_x, alg_z)`` the DAE's Jacobian in (x, z)
    (built on first use).

The layout of x, z, u lives in :class:`gtmms_casadi.layout.MillLayout`; parameters are the
named symbols of :class:`gtmms_casadi.parameters.ParameterSet`.  How a configuration value
reaches the residual: docs/architecture.md.
"""

from __future__ import annotations

from .flowsheet_model import FlowsheetModel
from .mill_equations import VOLUME_GUARD_M3, WATER_DENSITY  # noqa: F401  (public here too)


class MillModel(FlowsheetModel):
    """The symbolic model of one configuration (see the module docstring and
    :class:`~gtmms_casadi.flowsheet_model.FlowsheetModel`)."""
