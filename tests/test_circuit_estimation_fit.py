"""``gtmms fit`` on a circuit with several mills (issue 22, item 4): a SAG and a ball mill
parameter fitted at once to a synthetic SABC survey (each mill's power and hold-up, the
circuit's streams), the fitted values written back to their own units' tables; a mill
defined in its own file gets a new fitted copy, never its input rewritten."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pytest
import tomlkit

from gtmms_casadi.config import load_config
from gtmms_casadi.errors import InputError
from gtmms_casadi.mill import MillModel
from gtmms_casadi.steady_state import SteadyStateSolver

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
SABC = EXAMPLES / "sabc_circuit.toml"
AG_PEBBLE = EXAMPLES / "lkab_ag_pebble_circuit.toml"
RD = "flowsheet.units.ball_mill.rd_per_h.1"
TRUE = {"breakage.efficiency": 0.9, RD: 70.0}


@pytest.fixture(scope="module")
def sabc_survey(tmp_path_factory):
    """A noise-free SYNTHETIC survey of the SABC circuit at the true values."""
    from estimation.survey import iso_sieves_within, write_survey
    from estimation.synthesize import synthetic_survey

    model = MillModel(load_config(SABC))
    ss = SteadyStateSolver(model).solve(model.inputs(), model.parameter_values(TRUE))
    survey = synthetic_survey(ss, sizes_mm=iso_sieves_within(model),
                              streams=("sag_discharge", "transfer", "cyclone_feed", "underflow",
                                       "overflow"), components=("blend",),
                              name="sabc_exact.csv", notes=["SYNTHETIC, noise-free"])
    path = tmp_path_factory.mktemp("survey") / "sabc_exact.csv"
    write_survey(survey, path)
    return model, ss, survey, path


def test_synthetic_circuit_survey_measures_each_mill(sabc_survey):
    _, ss, survey, _ = sabc_survey
    mills = ss.report()["mills"]
    assert survey.scalars["power_kw.ball_mill"] == pytest.approx(mills["ball_mill"]["power_kW"])
    assert survey.scalars["holdup_t.sag"] == pytest.approx(mills["sag"]["holdup_t"])
    assert "power_kw" not in survey.scalars       # the primary mill's is power_kw.sag
    assert {s.key.label for s in survey.streams} == {
        "sag_discharge.blend", "transfer.blend", "cyclone_feed.blend", "underflow.blend",
        "overflow.blend"}


@pytest.mark.slow
def test_fit_recovers_a_sag_and_a_ball_mill_parameter_and_writes_each_to_its_unit(
        sabc_survey, tmp_path):
    """From 10 % and 14 % off, both true values to 1e-5; before, ``power_kw.ball_mill`` was
    an unknown survey quantity and --write-config could not write ``rd_per_h.1`` (an entry of
    a list: "the configuration holds a value there")."""
    from gtmms_casadi.cli import main

    _, _, _, survey = sabc_survey
    out, report = tmp_path / "fitted.toml", tmp_path / "fit.json"
    code = main(["fit", str(SABC), str(survey), "--params", f"breakage.efficiency,{RD}",
                 "--write-config", str(out), "--json", str(report)])
    assert code == 0
    fit = json.loads(report.read_text())
    for name, value in TRUE.items():
        assert fit["parameters"][name]["estimate"] == pytest.approx(value, rel=1e-5), name
    assert fit["chi_square"] < 1e-8
    assert set(fit["steady_state_at_estimate"]["mills"]) == {"sag", "ball_mill"}
    raw = tomllib.loads(out.read_text())
    assert raw["breakage"]["efficiency"] == pytest.approx(0.9, rel=1e-5)
    rd = raw["flowsheet"]["units"]["ball_mill"]["rd_per_h"]
    assert rd[1] == pytest.approx(70.0, rel=1e-5) and rd[0] == 15.0 and rd[2] == 120.0
    assert "[1] fitted to sabc_exact.csv" in out.read_text()
    cfg = load_config(out)                      # reads back as a valid circuit
    assert cfg.flowsheet.units["ball_mill"].parameters["rd_per_h"][1] == rd[1]


def test_a_mill_in_its_own_file_gets_a_fitted_copy(tmp_path):
    """A value of the pebble mill (its own file) goes into a new copy of that file beside
    the fitted circuit, which names it; the input mill file is not touched.  Before, the
    value was written into a new [flowsheet.units.pebble_mill.breakage] table of the
    circuit file, which the config does not read."""
    from estimation.toml_writer import fitted_texts

    mill_file = EXAMPLES / "lkab_pebble_mill.toml"
    before = mill_file.read_text()
    cfg = load_config(AG_PEBBLE)
    target = tmp_path / "sub" / "fitted.toml"
    target.parent.mkdir()
    texts = fitted_texts(cfg, {"flowsheet.units.pebble_mill.breakage.efficiency":
                               (0.8, "fitted P"),
                               "flowsheet.units.trommel.d50c_mm": (6.0, "fitted T"),
                               "breakage.efficiency": (0.95, "fitted A")}, target)
    copy = tmp_path / "sub" / "fitted.pebble_mill.toml"
    assert list(texts) == [target, copy]
    for path, text in texts.items():
        path.write_text(text)
    assert mill_file.read_text() == before
    raw = tomllib.loads(target.read_text())
    assert raw["flowsheet"]["units"]["pebble_mill"]["config"] == copy.name
    assert "breakage" not in raw["flowsheet"]["units"]["pebble_mill"]
    fitted = load_config(target)
    inner = fitted.flowsheet.units["pebble_mill"].parameters["config"]
    assert inner.breakage["efficiency"] == 0.8
    assert fitted.flowsheet.units["trommel"].parameters["d50c_mm"] == 6.0
    assert fitted.breakage["efficiency"] == 0.95


def test_an_inline_mill_definition_is_written_in_its_table(tmp_path):
    from estimation.toml_writer import fitted_texts

    doc = tomlkit.parse(AG_PEBBLE.read_text())
    doc["flowsheet"]["units"]["pebble_mill"]["config"] = tomllib.loads(
        (EXAMPLES / "lkab_pebble_mill.toml").read_text())
    source = tmp_path / "inline.toml"
    source.write_text(tomlkit.dumps(doc))
    target = tmp_path / "fitted.toml"
    texts = fitted_texts(load_config(source), {
        "flowsheet.units.pebble_mill.breakage.efficiency": (0.8, "fitted P")}, target)
    assert list(texts) == [target]
    target.write_text(texts[target])
    raw = tomllib.loads(target.read_text())
    assert raw["flowsheet"]["units"]["pebble_mill"]["config"]["breakage"]["efficiency"] == 0.8
    inner = load_config(target).flowsheet.units["pebble_mill"].parameters["config"]
    assert inner.breakage["efficiency"] == 0.8


def test_relative_paths_are_kept_readable_from_another_folder(tmp_path):
    """A fitted circuit written in another folder still names its mill file."""
    from estimation.toml_writer import fitted_texts

    target = tmp_path / "elsewhere.toml"
    texts = fitted_texts(load_config(AG_PEBBLE), {"breakage.efficiency": (0.95, "fitted")},
                         target)
    target.write_text(texts[target])
    assert load_config(target).flowsheet.units["pebble_mill"].parameters["config"] is not None


def test_survey_quantities_of_a_mill_are_checked_against_the_circuit(sabc_survey):
    from estimation.survey import parse_survey

    model = sabc_survey[0]
    bad = parse_survey("quantity,value,sigma\nfeed_rate_tph,500,\npower_kw.rod_mill,3000,\n",
                       "bad.csv")
    with pytest.raises(InputError, match=r"bad\.csv: power_kw\.rod_mill: unknown mill "
                                         r"'rod_mill'.*\['sag', 'ball_mill'\]"):
        bad.check_against(model)
    bad = parse_survey("quantity,value,sigma\nfeed_rate_tph,500,\nholdup_t.rod_mill,30,\n",
                       "bad.csv")
    with pytest.raises(InputError, match=r"unknown component\(s\) or mill\(s\) \['rod_mill'\]"):
        bad.check_against(model)


def test_the_fit_keeps_every_gtmms_mill_inside_its_filling_cap():
    """The fit's NLP bounds the filling of each GTMMS mill of the circuit (the AG mill and
    the pebble mill), as the steady state does; before, only the primary mill's."""
    import casadi as ca

    from estimation.calibration import (
        filling_caps,
        mill_fillings,
        mills_at_filling_limit,
    )

    model = MillModel(load_config(AG_PEBBLE))
    steady = SteadyStateSolver(model)
    z = ca.SX.sym("z", model.layout.lifted.size)
    assert len(mill_fillings(model, z)) == 2
    u = model.inputs()
    caps = filling_caps(steady, u)
    assert len(caps) == 2 and all(0 < c <= 0.6 for c in caps)
    ss = steady.solve(u)
    assert mills_at_filling_limit(steady, ss) == []
    mills = ss.report()["mills"]
    assert 0.6 * float(mill_fillings(model, ss.z)[1]) == pytest.approx(
        mills["pebble_mill"]["filling_fraction"], rel=1e-6)
    low = [0.99 * mills["ag_mill"]["filling_fraction"], caps[1]]
    steady.filling_cap = lambda u: low[0]          # a cap the AG mill now sits above
    assert mills_at_filling_limit(steady, ss) == [None]
