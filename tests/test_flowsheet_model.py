"""The flowsheet model (issue 22, item 2): the GTMMS mill is the first unit of a flowsheet,
and every number of a configuration is validated when it is read, never in the build."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import gtmms_casadi.validation as validation
from gtmms_casadi.config import load_config, parse_config
from gtmms_casadi.errors import ConfigError
from gtmms_casadi.flowsheet_model import FlowsheetModel
from gtmms_casadi.gtmms_mill_model import GtmmsMillModel
from gtmms_casadi.mill import MillModel
from gtmms_casadi.mill_units import GtmmsMillUnit

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
CHECKS = ("finite", "positive", "non_negative", "in_range", "fraction",
          "fractions_sum_to_one", "strictly_decreasing")


@pytest.mark.parametrize("name", [
    "reference/reid_batch.toml",      # one mill, constant rates
    "lkab_ka2_blend.toml",            # grate, 4D appearance, stiffness split, slurry pool
    "ball_mill_cyclone.toml",         # a circuit: cyclones and a sump
    "sabc_circuit.toml",              # screen, crusher, cyclones, sump, Whiten's ball mill
])
def test_no_check_runs_during_the_build(name, monkeypatch):
    config = load_config(EXAMPLES / name)     # every number is checked here ...
    calls = []
    for check in CHECKS:
        original = getattr(validation, check)

        def record(value, *args, _check=check, _original=original, **kwargs):
            calls.append((_check, args[0] if args else ""))
            return _original(value, *args, **kwargs)

        monkeypatch.setattr(validation, check, record)
    MillModel(config)                         # ... and none again in the symbolic build
    assert calls == []


def test_the_check_of_the_build_sees_a_check():
    # the recorder above must see a sub-model's check when one is called with checked=True
    from gtmms_casadi import discharge

    with pytest.raises(Exception, match="open_area_fraction"):
        discharge.grate_open_area_m2(6.0, 1.5)
    assert discharge.grate_open_area_m2(6.0, 1.5, checked=False) > 0


def _small_mill(**power) -> dict:
    data = {
        "sizes": {"sieves_mm": [10.0, 5.0, 2.0, 1.0]},
        "components": {"ore": {"density_t_m3": 3.0, "feed_sizes_mm": [10.0, 5.0, 2.0, 1.0],
                               "feed_passing_percent": [100.0, 50.0, 20.0, 10.0]}},
        "mill": {"diameter_m": 4.0, "length_m": 3.0, "speed_fraction": 0.7,
                 "installed_power_kw": 1000.0},
        "breakage": {"rate": "constant", "rates_per_h": [1.0, 1.0, 1.0, 0.0]},
        "appearance": {"ore": {"kind": "matrix", "matrix": [[0, 0, 0, 0], [0.5, 0, 0, 0],
                                                            [0.3, 0.6, 0, 0],
                                                            [0.2, 0.4, 1.0, 1.0]]}},
        "discharge": {"kind": "constant", "rates_per_h": [1.0, 1.0, 1.0, 1.0],
                      "water_rate_per_h": 1.0},
        "feed": {"rate_tph": 10.0, "water_tph": 5.0, "blend": {"ore": 1.0}},
    }
    if power:
        data["power"] = power
    return data


def test_a_power_constant_of_another_model_is_refused_when_read():
    # it was refused only when the model was built, naming no key path
    parse_config(_small_mill(model="austin", austin_k=9.0))
    with pytest.raises(ConfigError, match=r"^power\.k: does not apply to power\.model = "
                                          r"'austin'"):
        parse_config(_small_mill(model="austin", k=1.2))


def test_a_fixed_breakage_matrix_is_checked_when_read():
    # a sink that breaks was refused only when the model was built
    data = _small_mill()
    data["appearance"]["ore"]["matrix"][3][3] = 0.0
    with pytest.raises(ConfigError, match=r"^appearance\.ore\.matrix: .*the sink does not break"):
        parse_config(data)
    data["appearance"]["ore"]["matrix"] = [[0, 0], [1, 1]]
    with pytest.raises(ConfigError, match=r"^appearance\.ore\.matrix: the fixed breakage matrix "
                                          r"is 2 x 2, but the size classes have n = 4"):
        parse_config(data)


def test_mills_on_other_size_classes_are_refused_naming_both_mills_and_grids():
    import tomllib

    raw = tomllib.loads((EXAMPLES / "lkab_ag_pebble_circuit.toml").read_text())
    unit = next(n for n, u in raw["flowsheet"]["units"].items() if "config" in u)
    own = next(n for n, u in raw["flowsheet"]["units"].items()
               if u.get("kind") == "gtmms_mill" and "config" not in u)
    mill = tomllib.loads((EXAMPLES / raw["flowsheet"]["units"][unit]["config"]).read_text())
    mill["sizes"] = {"top_mm": 130.0, "bottom_mm": 0.075}
    raw["flowsheet"]["units"][unit]["config"] = mill
    with pytest.raises(ConfigError) as err:
        parse_config(raw, str(EXAMPLES / "lkab_ag_pebble_circuit.toml"))
    msg = str(err.value)
    assert msg.startswith(f"flowsheet.units.{unit}.config: unit {unit!r}: its size classes (")
    assert f"mill {own!r}" in msg and "(22 sieves, 130 .. 0.08977 mm)" in msg
    assert msg.count(" sieves, ") == 2


def test_a_one_mill_config_is_a_flowsheet_of_one_unit():
    model = MillModel(parse_config(_small_mill()))
    assert isinstance(model, FlowsheetModel) and isinstance(model.mill, GtmmsMillModel)
    assert not model.is_circuit and model.mill_units == [] and model.mills == []
    # its Functions and layout are the mill's own
    assert model.dae is model.mill.dae and model.layout is model.mill.layout
    assert model.parameters is model.mill.parameters


def test_the_circuits_own_mill_is_its_first_unit():
    model = MillModel(load_config(EXAMPLES / "ball_mill_cyclone.toml"))
    first = model.mills[0]
    assert isinstance(first, GtmmsMillUnit) and first.model is model.mill
    assert model.mill.feed_lifted and model.mill_names[0] == first.name
    # the first unit's blocks lead the circuit's vectors, in its own layout
    own, L = model.mill.layout, model.layout
    for name, block in own.lifted.blocks.items():
        assert L.lifted.blocks[name].slice == block.slice
    for name, block in own.state.blocks.items():
        assert L.state.blocks[name].slice == block.slice
    # the circuit's balance of the first mill is the unit model's own at the same numbers
    rng = np.random.default_rng(1)
    x = rng.uniform(0.5, 2.0, L.state.size)
    u, p = model.inputs(), model.parameter_values()
    z = np.array(model.aggregates(x, u, p).full()).ravel()
    xdot = np.array(model.dae(x, z, u, p)[0].full()).ravel()
    x1, u1, p1 = model.first_mill_numeric(x, u, p)
    own_xdot = np.array(model.mill.dae(x1, z[:own.lifted.size], u1, p1)[0].full()).ravel()
    np.testing.assert_array_equal(xdot[:own.state.size], own_xdot)
