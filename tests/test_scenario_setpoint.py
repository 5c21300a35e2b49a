"""A tracking objective's set-point is checked against the mill and the scenario's limits
before any work (exit 2 naming scenario.setpoint), and a set-point given to an objective
that tracks none is refused rather than ignored."""

import pytest
from reference_configs import small_mill
from test_control_accounting import files  # noqa: F401  (the small mill's mpc files)

from gtmms_casadi.config import parse_config
from gtmms_casadi.errors import ConfigError
from gtmms_casadi.mill import MillModel
from ocp.closed_loop import ClosedLoop
from ocp.scenario import Scenario


@pytest.fixture(scope="module")
def plant():
    return MillModel(parse_config(small_mill()))


def scenario(**keys) -> Scenario:
    return Scenario(**{"hours": 0.5, "max_filling": 0.35, "p80_max_mm": 0.6,
                       "feed_min_tph": 5.0, "feed_max_tph": 80.0, **keys})


def test_setpoint_without_a_tracking_objective_is_refused():
    with pytest.raises(ConfigError, match=r"scenario.setpoint: 5 - objective 'throughput' "
                                          r"tracks no set-point"):
        scenario(setpoint=5.0)


@pytest.mark.parametrize("objective, value, words", [
    ("p80", 400.0, r"at most the P80 limit p80_max_mm, 0.6 mm \(um given for mm\?\)"),
    ("p80", 0.9, r"at most the P80 limit p80_max_mm, 0.6 mm$"),
    ("power", 1e7, r"at most the power limit .* kW \(W given for kW\?\)"),
    ("load", 1e9, r"full of its densest ore .* \(kg given for t\?\)"),
])
def test_implausible_setpoint_names_the_key_and_bound(plant, objective, value, words):
    with pytest.raises(ConfigError, match=r"scenario.setpoint: .*" + words):
        ClosedLoop(plant, scenario(objective=objective, setpoint=value))


def test_setpoint_at_the_power_limit_is_accepted(plant):
    installed = plant.config.mill.installed_power_kw
    loop = ClosedLoop(plant, scenario(objective="power", setpoint=installed))
    assert loop.max_power == installed


# ------------------------------------------------------- the mpc command's estimator options
@pytest.mark.parametrize("extra, words", [
    (["--mhe-horizon", "3"], "--mhe-horizon 3: the MHE's window; the estimator is 'ekf'"),
    (["--controller-model", "coarse:2:100"], "100 segments is finer than the plant's"),
    (["--controller-model", "coarse:1.05:1"], "more than the plant's"),
])
def test_mpc_refuses_options_it_would_ignore_or_a_finer_controller_model(files, capsys, extra,
                                                                         words):
    from gtmms_casadi.cli import main

    config, scenario, out = files
    rc = main(["mpc", str(config), "--scenario", str(scenario), "--json", str(out), *extra])
    assert rc == 2
    assert words in capsys.readouterr().err
    assert not out.exists()
