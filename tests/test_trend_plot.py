"""The simulation's trend figure: every mill of a circuit drawn with its own limits."""

import numpy as np
import pytest

from gtmms_casadi.config import load_config
from gtmms_casadi.mill import MillModel
from gtmms_casadi.plotting import trends_figure
from gtmms_casadi.simulation import Simulator


def _lines(ax):
    return {line.get_label(): line for line in ax.get_lines()}


@pytest.fixture(scope="module")
def sabc_run():
    model = MillModel(load_config("examples/sabc_circuit.toml"))
    return model, Simulator(model).run(hours=0.5, points=11)


def test_every_mill_has_its_power_filling_and_installed_power(sabc_run):
    model, sim = sabc_run
    fig = trends_figure(sim)
    hold, power, filling, _flow, p80, fed = fig.axes
    lines = _lines(power)
    for unit in model.mill_units:
        installed = lines[f"{unit.name} installed"]
        assert np.allclose(installed.get_ydata(), unit.installed_power_kw)
        assert f"{unit.name} net power" in lines
        assert f"{unit.name} filling" in _lines(filling)
        assert f"{unit.name} fed" in _lines(fed)
    assert np.allclose(lines["sag installed"].get_ydata(), model.config.mill.installed_power_kw)
    # the config's [limits] are drawn where they apply
    assert np.allclose(_lines(filling)["limit 0.45 (sag)"].get_ydata(), 0.45)
    assert np.allclose(_lines(p80)["limit 0.07 mm"].get_ydata(), 0.07)
    # the ball mill's drawn power is the simulation's own trend, not the SAG's
    ball = sim.circuit_trends()["mills"]["ball_mill"]["power_kw"]
    assert np.allclose(lines["ball_mill net power"].get_ydata(), ball)
    assert not np.allclose(ball, sim.power_kw)


def test_one_mill_draws_its_limits_and_specific_energy():
    model = MillModel(load_config("examples/lkab_ka2.toml"))
    sim = Simulator(model).run(hours=0.5, points=11)
    fig = trends_figure(sim)
    hold, power, filling, _flow, p80, energy = fig.axes
    assert np.allclose(_lines(filling)["limit 0.38"].get_ydata(), 0.38)
    assert np.allclose(_lines(p80)["limit 0.6 mm"].get_ydata(), 0.6)
    assert np.allclose(_lines(energy)["net specific energy"].get_ydata(),
                       sim.outputs["specific_energy_kwh_t"])
