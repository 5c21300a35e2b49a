"""A mill of a circuit on size classes of its own (issue 22, item 1: "the same size classes
across the circuit, or a documented mapping"): the mass-conserving redistribution of
gtmms_casadi/grid_mapping.py, opted into per unit with grid_mapping = "redistribute"."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from gtmms_casadi.config import parse_config
from gtmms_casadi.errors import ConfigError
from gtmms_casadi.grid_mapping import redistribution_matrix
from gtmms_casadi.mill import MillModel

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
CIRCUIT = EXAMPLES / "lkab_ag_pebble_circuit.toml"


def test_the_map_conserves_mass_and_is_the_identity_on_equal_grids():
    fine = 100.0 / np.sqrt(2.0) ** np.arange(10)
    coarse = 100.0 / 2.0 ** np.arange(5)
    np.testing.assert_array_equal(redistribution_matrix(fine, fine), np.eye(10))
    for a, b in ((fine, coarse), (coarse, fine), (fine[2:], coarse), (coarse, fine[:7])):
        R = redistribution_matrix(a, b)
        assert R.shape == (b.size, a.size) and np.all(R >= 0.0)
        np.testing.assert_allclose(R.sum(axis=0), 1.0, rtol=0, atol=1e-15)
    # a coarse class is shared between the fine classes inside it by their ln-widths, and
    # collected again exactly (a refinement)
    down, up = redistribution_matrix(coarse, fine), redistribution_matrix(fine, coarse)
    np.testing.assert_allclose(down[:2, 0], [0.5, 0.5])
    np.testing.assert_allclose(up @ down, np.eye(5), atol=1e-15)
    # beyond the target's range: the top class takes the coarser, the sink the finer
    R = redistribution_matrix(fine, fine[2:8])
    assert R[0, 0] == 1.0 and R[0, 1] == 1.0 and R[-1, -1] == 1.0


def _circuit_on_two_grids(mapping: str | None) -> tuple[dict, str]:
    raw = tomllib.loads(CIRCUIT.read_text())
    unit = next(n for n, u in raw["flowsheet"]["units"].items() if "config" in u)
    mill = tomllib.loads((EXAMPLES / raw["flowsheet"]["units"][unit]["config"]).read_text())
    mill["sizes"] = {"top_mm": 130.0, "bottom_mm": 0.075}
    raw["flowsheet"]["units"][unit]["config"] = mill
    if mapping is not None:
        raw["flowsheet"]["units"][unit]["grid_mapping"] = mapping
    return raw, unit


def test_without_the_mapping_other_size_classes_are_refused_naming_the_option():
    raw, unit = _circuit_on_two_grids(None)
    with pytest.raises(ConfigError, match=rf"^flowsheet\.units\.{unit}\.config: .*grid_mapping "
                                          rf"= 'redistribute' on flowsheet\.units\.{unit}$"):
        parse_config(raw, str(CIRCUIT))
    raw, unit = _circuit_on_two_grids("nearest")
    with pytest.raises(ConfigError, match=rf"^flowsheet\.units\.{unit}\.grid_mapping: "):
        parse_config(raw, str(CIRCUIT))


def test_the_configurations_own_mill_takes_no_mapping():
    raw = tomllib.loads(CIRCUIT.read_text())
    own = next(n for n, u in raw["flowsheet"]["units"].items()
               if u["kind"] == "gtmms_mill" and "config" not in u)
    raw["flowsheet"]["units"][own]["grid_mapping"] = "redistribute"
    with pytest.raises(ConfigError, match=rf"^flowsheet\.units\.{own}\.grid_mapping: applies to "
                                          r"a mill with its own definition"):
        parse_config(raw, str(CIRCUIT))


def test_a_mill_on_its_own_grid_keeps_the_circuits_mass():
    raw, unit = _circuit_on_two_grids("redistribute")
    model = MillModel(parse_config(raw, str(CIRCUIT)))
    mapped = model.mill_units[0]
    assert mapped.name == unit and mapped.mapped
    assert mapped.model.sizes.n != model.sizes.n       # its balance on its own classes
    L, inner = model.layout, mapped.model.layout
    rng = np.random.default_rng(0)
    x = rng.uniform(0.001, 0.05, L.state.size)
    u, p = model.inputs(), model.parameter_values()
    z = np.array(model.aggregates(x, u, p).full()).ravel()
    xdot, alg = (np.array(v.full()).ravel() for v in model.dae(x, z, u, p))
    assert np.max(np.abs(alg)) == 0.0
    # breakage and both maps conserve mass: what the circuit holds changes by feed - product
    held = xdot[L.state.slice("holdup")].sum() \
        + xdot[L.state.slice(f"unit:{unit}")][inner.state.slice("holdup")].sum()
    if "sump_solids" in L.state:
        held += xdot[L.state.slice("sump_solids")].sum()
    fed = float(L.inputs.get(u, "feed_rate")) * float(
        (L.inputs.get(u, "blend")[:, None] * model.feed_retained).sum())
    product = float(model.evaluate_outputs(x, u, p)["product_tph"].sum())
    assert held == pytest.approx(fed - product, rel=1e-12)


def test_a_circuit_with_a_mill_on_its_own_grid_solves_and_conserves_mass():
    """The steady state of the AG + pebble mill circuit with the pebble mill on a coarser
    grid (cold start included: the guess reads the mapped mill's inlet in its own classes)."""
    from gtmms_casadi.steady_state import SteadyStateSolver

    raw, unit = _circuit_on_two_grids("redistribute")
    model = MillModel(parse_config(raw, str(CIRCUIT)))
    ss = SteadyStateSolver(model).solve()
    report = ss.report()
    assert report["mass_balance_relative_error"] < 1e-9
    # the product leaves at the fresh feed rate, and the mapped mill draws power
    assert abs(sum(ss.product_tph(c).sum() for c in model.components)
               - ss.feed_rate_tph) < 1e-6 * ss.feed_rate_tph
    # the coarser grid moves the pebble mill's power (1534 kW on the shared grid)
    assert 1000.0 < report["mills"][unit]["power_kW"] < report["mills"][unit]["installed_power_kW"]
