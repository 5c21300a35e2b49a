"""A circuit's other mills' speeds as inputs: ``MillModel.inputs(unit_speeds=...)`` and the
sweep key ``flowsheet.units.<mill>.speed_fraction`` (an input: no model rebuilt per value,
where it was a structural key that built a model for every speed); and the sweep summary
of a circuit (its energy and power, each mill's power)."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from gtmms_casadi.config import load_config
from gtmms_casadi.errors import InputError
from gtmms_casadi.mill import MillModel
from gtmms_casadi.steady_state import SteadyStateSolver

ROOT = Path(__file__).resolve().parent.parent
SABC = ROOT / "examples" / "sabc_circuit.toml"
KEY = "flowsheet.units.ball_mill.speed_fraction"


@pytest.fixture(scope="module")
def sabc():
    return MillModel(load_config(SABC))


def test_unit_speeds_set_the_input_and_are_checked(sabc):
    L = sabc.layout.inputs
    u0 = sabc.inputs()
    assert L.get(u0, "unit_speed")[0] == pytest.approx(0.75)
    u = sabc.inputs(unit_speeds={"ball_mill": 0.7})
    assert L.get(u, "unit_speed")[0] == 0.7
    # everything else as the config's
    same = np.ones(L.size, dtype=bool)
    same[L.slice("unit_speed")] = False
    assert np.array_equal(u[same], u0[same])
    with pytest.raises(InputError, match=r"flowsheet\.units\.ball_mill\.speed_fraction: 0\.95 "
                                         r"is outside \(0\.4, 0\.9\)"):
        sabc.inputs(unit_speeds={"ball_mill": 0.95})
    with pytest.raises(InputError, match=r"'pebble' is not a mill of the circuit after the "
                                         r"first \(its mills: ball_mill\)"):
        sabc.inputs(unit_speeds={"pebble": 0.7})


def test_unit_speeds_on_one_mill_are_refused():
    m = MillModel(load_config(ROOT / "examples" / "lkab_ka2.toml"))
    with pytest.raises(InputError, match="the model is one mill"):
        m.inputs(unit_speeds={"ball_mill": 0.7})


def test_a_sweep_over_the_ball_mill_speed_is_an_input(sabc, tmp_path, capsys):
    from gtmms_casadi.cli import main
    from gtmms_casadi.sweep.keys import resolve_keys
    from gtmms_casadi.sweep.spec import parse_sweep

    spec = parse_sweep({"sweep": {"sampling": "grid"}, "job": {"kind": "steady"},
                        "vary": [{"key": KEY, "values": [0.65, 0.8]}]}, "s.toml")
    keymap = resolve_keys(spec, sabc)
    assert keymap.roles[KEY].role == "input" and keymap.roles[KEY].unit == "ball_mill"
    assert keymap.split({KEY: 0.65}) == ({}, {"unit_speeds": {"ball_mill": 0.65}}, {})
    sweep = tmp_path / "sweep.toml"
    sweep.write_text('[sweep]\nsampling = "grid"\n\n[job]\nkind = "steady"\n\n'
                     f'[[vary]]\nkey = "{KEY}"\nvalues = [0.65, 0.8]\n')
    out = tmp_path / "out.csv"
    assert main(["sweep", str(SABC), str(sweep), "--out", str(out), "--workers", "1"]) == 0
    rows = {float(r[KEY]): r for r in csv.DictReader(out.open())}
    # the circuit's summary: its energy and power (every mill), and each mill's power
    text = capsys.readouterr().out
    assert "circuit specific energy (per t of fresh feed) [kWh/t]" in text
    assert "net power of mill sag [kW]" in text and "net power of mill ball_mill [kW]" in text
    for r in rows.values():
        total = float(r["power_sag_kw"]) + float(r["power_ball_mill_kw"])
        assert float(r["circuit_power_kw"]) == pytest.approx(total, rel=1e-12)
        assert float(r["circuit_specific_energy_kwh_t"]) == pytest.approx(
            total / float(r["feed_rate_tph"]), rel=1e-12)
    assert [r["status"] for r in rows.values()] == ["ok", "ok"]
    # one model for both speeds, and the faster ball mill draws more power
    assert sum(float(r["build_s"]) > 0 for r in rows.values()) <= 1
    assert float(rows[0.8]["power_ball_mill_kw"]) > float(rows[0.65]["power_ball_mill_kw"])
    # the steady state at 0.8 is the one solved directly at that input
    ss = SteadyStateSolver(sabc).solve(sabc.inputs(unit_speeds={"ball_mill": 0.8}))
    assert float(rows[0.8]["power_ball_mill_kw"]) == pytest.approx(
        ss.report()["mills"]["ball_mill"]["power_kW"], rel=1e-6)


def test_a_unit_speed_outside_its_range_stops_the_sweep_before_work(tmp_path, capsys):
    from gtmms_casadi.cli import main

    sweep = tmp_path / "sweep.toml"
    sweep.write_text('[sweep]\nsampling = "grid"\n\n[job]\nkind = "steady"\n\n'
                     f'[[vary]]\nkey = "{KEY}"\nvalues = [0.7, 0.95]\n')
    assert main(["sweep", str(SABC), str(sweep), "--out", str(tmp_path / "o.csv"),
                 "--workers", "1"]) == 2
    err = capsys.readouterr().err
    assert "scenario 1" in err and f"{KEY}: 0.95 is outside (0.4, 0.9)" in err
