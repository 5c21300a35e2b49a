"""The flowsheet units' numbers have plausibility bounds like the mill's (docs/config.md):
1e300 anywhere is refused naming the key (exit 2), never an OverflowError, a silent run or a
solver failure."""

import tomllib
from pathlib import Path

import pytest

from gtmms_casadi.config import parse_config
from gtmms_casadi.errors import ConfigError

SABC = Path(__file__).resolve().parents[1] / "examples" / "sabc_circuit.toml"
KEYS = [("cyclones", "diameter_mm"), ("cyclones", "free_vortex_height_mm"),
        ("cyclones", "viscosity_cp"), ("ball_mill", "diameter_m"), ("ball_mill", "length_m"),
        ("ball_mill", "installed_power_kw"), ("ball_mill", "residence_min"),
        ("crusher", "k3"), ("sump", "residence_min"), ("sump", "area_m2"),
        ("sump", "water_addition_tph"), ("screen", "alpha")]


@pytest.mark.parametrize("unit, key", KEYS)
def test_huge_unit_value_is_refused_naming_the_key(unit, key):
    raw = tomllib.loads(SABC.read_text())
    raw["flowsheet"]["units"][unit][key] = 1e300
    with pytest.raises(ConfigError, match=rf"flowsheet.units.{unit}.{key}: .*plausibility "
                                          rf"bound"):
        parse_config(raw, SABC)


def test_the_shipped_circuit_is_inside_every_bound():
    parse_config(tomllib.loads(SABC.read_text()), SABC)
