"""Messages a circuit user gets for a parameter name under ``flowsheet.units.`` that the
model does not have (issue 22, "Bad input and failure"): `fit --params` and `steady
--sensitivity` name the option, say whether the unit exists (listing the circuit's units)
or which parameters the unit has, instead of a bare list of every parameter."""

from pathlib import Path

import pytest

from estimation.calibration import Calibration
from gtmms_casadi.config import load_config
from gtmms_casadi.errors import InputError
from gtmms_casadi.mill import MillModel
from gtmms_casadi.sensitivity import engine, unit_parameter_hint

ROOT = Path(__file__).resolve().parents[1]
SABC = ROOT / "examples" / "sabc_circuit.toml"


@pytest.fixture(scope="module")
def model():
    return MillModel(load_config(SABC))


def test_hint_names_a_missing_unit_and_a_units_parameters(model):
    assert "the circuit has no unit 'rodmill' (its units: sag, screen, crusher" in \
        unit_parameter_hint(model, "flowsheet.units.rodmill.rd_per_h.1")
    hint = unit_parameter_hint(model, "flowsheet.units.ball_mill.rd_per_h.9")
    assert "unit 'ball_mill' has the parameters flowsheet.units.ball_mill.rd_per_h.0" in hint
    assert "flowsheet.units.ball_mill.rd_per_h.3" in hint
    assert "own mill" in unit_parameter_hint(model, "flowsheet.units.sag.breakage.efficiency")
    assert unit_parameter_hint(model, "breakage.effciency") == ""


def test_fit_params_names_the_option_and_the_unit(model):
    """Before: "unknown model parameter 'flowsheet.units.rodmill.rd_per_h.1'; the model's
    parameters are: ..." (no option, no word on the unit)."""
    with pytest.raises(InputError, match=r"^--params: unknown model parameter "
                                         r"'flowsheet\.units\.rodmill\.rd_per_h\.1'; the "
                                         r"circuit has no unit 'rodmill'"):
        Calibration(model, ["flowsheet.units.rodmill.rd_per_h.1"])
    with pytest.raises(InputError, match=r"^--params: .*unit 'ball_mill' has the parameters"):
        Calibration(model, ["flowsheet.units.ball_mill.nokey"])


def test_sensitivity_names_the_units_parameters(model):
    with pytest.raises(InputError, match=r"unknown name 'flowsheet\.units\.ball_mill\.rd_per_h"
                                         r"\.9' for a sensitivity; unit 'ball_mill' has the "
                                         r"parameters"):
        engine(model).check_names(wrt=["flowsheet.units.ball_mill.rd_per_h.9"])


def test_optimise_summary_says_a_p80_at_the_finest_sieve_is_a_bound():
    """The SABC optimum's product P80 printed 0.0449 mm (the finest sieve) as if it were a
    size; more than 80 % passes that sieve, so it is a bound."""
    from types import SimpleNamespace

    import numpy as np

    from ocp.optimisation_result import _p80_line

    sieves = np.array([1.0, 0.5, 0.0448799])
    p80 = {"magnetite": 0.0448799, "silicate": 0.0686, None: 0.0448799}
    ss = SimpleNamespace(model=SimpleNamespace(sizes=SimpleNamespace(sieves=sieves)),
                         components=["magnetite", "silicate"],
                         p80_mm=lambda c=None: p80[c])
    line = _p80_line(ss)
    assert line.startswith("  product P80: magnetite 0.0449 mm, silicate 0.0686 mm, "
                           "blend 0.0449 mm (magnetite, blend: at the finest sieve 0.0449 mm")
    assert "--passing 0.0449=PCT" in line
    p80.update({"magnetite": 0.05, None: 0.06})
    assert "finest sieve" not in _p80_line(ss)
