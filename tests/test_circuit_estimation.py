"""Estimation and analysis on a circuit with several mills (issue 22, item 4): the
sensitivities over both mills' parameters and outputs, the sweep over a secondary mill's
parameter and the feed rate, the reconciliation that treats every mill as a mill, and the
fit of a SAG and a ball mill parameter at once (tests/test_circuit_estimation_fit.py)."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from gtmms_casadi.config import load_config
from gtmms_casadi.errors import InputError
from gtmms_casadi.mill import MillModel
from gtmms_casadi.steady_state import SteadyStateSolver

ROOT = Path(__file__).resolve().parents[1]
SABC = ROOT / "examples" / "sabc_circuit.toml"
RD = "flowsheet.units.ball_mill.rd_per_h.1"
MILL_OUTPUTS = ["power_kw.sag", "power_kw.ball_mill", "filling.sag", "holdup_t.ball_mill",
                "specific_energy_kwh_t.ball_mill", "p80_mm.blend", "p80_mm.transfer"]


@pytest.fixture(scope="module")
def sabc():
    model = MillModel(load_config(SABC))
    solver = SteadyStateSolver(model)
    return model, solver, solver.solve()


def test_sensitivities_name_each_mill_and_stream(sabc):
    """Every mill's figures by its unit name, each stream's P80 and solids; before, only the
    primary mill's (``power_kw.ball_mill``: unknown output)."""
    _, _, ss = sabc
    s = ss.sensitivities(outputs=MILL_OUTPUTS + ["rate_tph.underflow"], wrt=[RD])
    assert s.outputs == MILL_OUTPUTS + ["rate_tph.underflow"]
    report = ss.report()
    assert s.output_values[0] == pytest.approx(report["mills"]["sag"]["power_kW"], rel=1e-9)
    assert s.output_values[1] == pytest.approx(report["mills"]["ball_mill"]["power_kW"],
                                               rel=1e-9)
    assert s.output_values[3] == pytest.approx(report["mills"]["ball_mill"]["holdup_t"],
                                               rel=1e-9)
    assert s.output_values[6] == pytest.approx(report["streams"]["transfer"]["p80_mm"]["blend"],
                                               rel=1e-6)
    assert s.unit("power_kw.ball_mill", RD) == "kW/(1/h)"
    # the ball mill's r/d* does not reach back to the SAG mill (no recycle between them)
    assert s.value("power_kw.sag", RD) == 0.0
    with pytest.raises(InputError, match=r"unknown output 'power_kw\.rod_mill'.*"
                                         r"power_kw\.ball_mill"):
        ss.sensitivities(outputs=["power_kw.rod_mill"], wrt=[RD])


def test_default_sensitivity_outputs_hold_every_mill(sabc):
    _, _, ss = sabc
    s = ss.sensitivities(wrt=["feed_rate"])
    assert {"power_kw", "filling", "power_kw.ball_mill", "filling.ball_mill"} <= set(s.outputs)


def test_sensitivities_over_both_mills_match_finite_differences(sabc):
    """One SAG parameter and one ball mill parameter against central differences of two
    re-solved steady states of the whole circuit."""
    model, solver, ss = sabc
    wrt = ["breakage.efficiency", RD]
    outputs = ["power_kw.sag", "power_kw.ball_mill", "filling.sag", "p80_mm.blend",
               "holdup_t.ball_mill"]
    s = ss.sensitivities(outputs=outputs, wrt=wrt)
    for j, name in enumerate(wrt):
        i = model.parameters.index(name)
        h = 1e-4 * abs(ss.p[i])
        ys = []
        for sign in (1.0, -1.0):
            p = ss.p.copy()
            p[i] += sign * h
            st = solver.solve(ss.u, p, guess=ss)
            ys.append(st.sensitivities(outputs=outputs, wrt=["feed_rate"]).output_values)
        fd = (ys[0] - ys[1]) / (2 * h)
        for k, out in enumerate(outputs):
            floor = 1e-2 * abs(s.output_values[k]) / abs(ss.p[i])
            assert s.jacobian[k, j] == pytest.approx(fd[k], rel=1e-5, abs=1e-5 * floor), \
                (out, name)
    # the ball mill's power falls with its own breakage rate, the SAG's with nothing of it
    assert s.value("power_kw.ball_mill", RD) < 0.0 and s.value("power_kw.sag", RD) == 0.0


def test_sweep_over_the_ball_mill_and_the_feed_rate(tmp_path):
    """A grid over a secondary mill's parameter and an input of the circuit, one model
    (no rebuild): each scenario a steady state of the whole circuit with each mill's
    columns."""
    from gtmms_casadi.cli import main

    sweep = tmp_path / "sweep.toml"
    sweep.write_text('[sweep]\nname = "ball mill r/d* and feed"\nsampling = "grid"\n\n'
                     '[job]\nkind = "steady"\n\n'
                     f'[[vary]]\nkey = "{RD}"\nvalues = [40.0, 80.0]\n\n'
                     '[[vary]]\nkey = "feed.rate_tph"\nvalues = [450.0, 500.0]\n')
    out = tmp_path / "out.csv"
    assert main(["sweep", str(SABC), str(sweep), "--out", str(out), "--workers", "1"]) == 0
    rows = list(csv.DictReader(out.open()))
    assert [r["status"] for r in rows] == ["ok"] * 4, [r["message"] for r in rows]
    by = {(float(r[RD]), float(r["feed.rate_tph"])): r for r in rows}
    assert set(by) == {(40.0, 450.0), (40.0, 500.0), (80.0, 450.0), (80.0, 500.0)}
    for rd in (40.0, 80.0):          # more feed: more SAG and ball mill power
        assert float(by[rd, 500.0]["power_sag_kw"]) > float(by[rd, 450.0]["power_sag_kw"])
        assert float(by[rd, 500.0]["power_ball_mill_kw"]) > \
            float(by[rd, 450.0]["power_ball_mill_kw"])
    # a faster-breaking ball mill: less returned by the cyclones, a finer product (at 450 t/h
    # the product's P80 is below the finest sieve, so it is compared at 500 t/h)
    assert float(by[80.0, 500.0]["p80_blend_mm"]) < float(by[40.0, 500.0]["p80_blend_mm"])
    for feed in (450.0, 500.0):
        assert float(by[80.0, feed]["circulating_load"]) < \
            float(by[40.0, feed]["circulating_load"])
        assert float(by[80.0, feed]["power_sag_kw"]) == pytest.approx(
            float(by[40.0, feed]["power_sag_kw"]), rel=1e-6)


def test_sweep_refuses_an_unknown_key_of_a_mill_unit(tmp_path, capsys):
    from gtmms_casadi.cli import main

    sweep = tmp_path / "sweep.toml"
    sweep.write_text('[sweep]\nsampling = "grid"\n\n[job]\nkind = "steady"\n\n'
                     '[[vary]]\nkey = "flowsheet.units.ball_mill.rd_per_h.7"\n'
                     'values = [40.0, 80.0]\n')
    assert main(["sweep", str(SABC), str(sweep), "--out", str(tmp_path / "o.csv"),
                 "--workers", "1"]) == 2
    err = capsys.readouterr().err
    assert "flowsheet.units.ball_mill.rd_per_h.7" in err
    # every key of that unit a sweep can vary is listed
    assert "unit 'ball_mill' has the parameters flowsheet.units.ball_mill.rd_per_h.0" in err
    assert "flowsheet.units.ball_mill.residence_min and the numbers" in err
    assert "flowsheet.units.ball_mill.diameter_m" in err


def test_sweep_keys_reach_into_a_mill_file():
    """A number of a mill defined in its own file is a sweep key by the name its parameters
    have (``flowsheet.units.pebble_mill.mill.ball_filling``: a structural key, the model
    rebuilt); before, only the mill file's model parameters were keys."""
    from gtmms_casadi.sweep.keys import config_leaves

    cfg = load_config(ROOT / "examples" / "lkab_ag_pebble_circuit.toml")
    leaves = config_leaves(cfg)
    assert leaves["flowsheet.units.pebble_mill.mill.ball_filling"] == 0.0
    assert "flowsheet.units.pebble_mill.breakage.efficiency" in leaves
    assert "flowsheet.units.pebble_mill.config" not in leaves
    inner = cfg.with_values({"flowsheet.units.pebble_mill.mill.ball_filling": 0.04})
    assert inner.flowsheet.units["pebble_mill"].parameters["config"].mill.ball_filling == 0.04


# ----------------------------------------------------------------------------- reconcile

SURVEYS = ROOT / "examples" / "surveys"


def test_reconcile_treats_every_mill_of_a_circuit_as_a_mill(sabc):
    """The perfect-mixing ball mill breaks: across it only the solids by component and the
    water balance.  Before, it was balanced by size like a classifier (only gtmms_mill units
    were mills), and the SABC survey (the ball mill's feed and discharge sized) failed the
    global test at chi-square 11234 on 37 dof with five false gross errors."""
    from estimation.reconcile import reconcile_survey
    from estimation.survey import read_survey

    model, _, _ = sabc
    clean = reconcile_survey(model, read_survey(SURVEYS / "sabc_synthetic.csv"))
    nodes = {n.name: n for n in clean.network.nodes}
    assert not nodes["ball_mill"].conserves_size and not nodes["sag"].conserves_size
    assert nodes["cyclones"].conserves_size and nodes["sump"].conserves_size
    assert clean.first["dof"] > 20 and clean.passes_global_test and not clean.gross_errors
    # each mill's power and hold-up are measurements of no balance: passed through
    assert any("power_kw.ball_mill" in n and "passed through" in n for n in clean.notes)


def test_reconcile_finds_the_gross_error_planted_in_a_sabc_survey(sabc):
    """The same survey with the cyclone feed's 0.125 mm point read 6 points high: found at
    that point (the sump and the cyclones balance it), the rest then passes."""
    from estimation.reconcile import reconcile_survey
    from estimation.survey import read_survey

    model, _, _ = sabc
    r = reconcile_survey(model, read_survey(SURVEYS / "sabc_gross_error.csv"))
    assert not r.first["chi_square"] <= r.first["chi_square_critical_95"]
    assert [g["label"] for g in r.gross_errors] == ["cyclone_feed.blend at 0.125 mm"]
    assert r.gross_errors[0]["estimated_error"] == pytest.approx(6.0, abs=1.5)
    assert r.passes_global_test


def test_reconcile_does_not_print_an_unobservable_composition_as_an_estimate(sabc):
    """Only the blend is sized in the SABC survey: the split of the underflow (and the SAG
    discharge, pebbles, ...) between magnetite and silicate is free along a line the
    balances allow.  Before, the summary printed it among the estimates ("underflow: mass
    fraction of magnetite 0.4615", where the model's steady state has 0.85); the transfer
    and overflow compositions are fixed by the component balances and stay estimates."""
    import io

    from estimation.reconcile import print_summary, reconcile_survey
    from estimation.survey import read_survey

    model, _, _ = sabc
    survey = read_survey(SURVEYS / "sabc_gross_error.csv")
    r = reconcile_survey(model, survey)
    by_label = {u["label"]: u for u in r.unmeasured}
    assert by_label["underflow: mass fraction of magnetite"]["determined"] is False
    assert by_label["sag_discharge: mass fraction of silicate"]["determined"] is False
    assert by_label["overflow: mass fraction of magnetite"]["determined"] is True
    assert by_label["transfer: mass fraction of magnetite"]["value"] == pytest.approx(0.86)
    assert by_label["underflow: solids (t/h)"]["determined"] is True
    out = io.StringIO()
    print_summary(r, survey, out=out, network=r.network)
    text = out.getvalue()
    estimated = next(line for line in text.splitlines() if "estimated, not measured" in line)
    assert "underflow: mass fraction" not in estimated
    assert "overflow: mass fraction of magnetite 0.86" in estimated
    free = next(line for line in text.splitlines() if "not determined by the data" in line)
    assert "underflow: mass fraction of magnetite" in free


def test_the_primary_mill_under_its_unit_name_is_told_its_key_path(sabc):
    """``flowsheet.units.sag.breakage.efficiency`` (the file's own mill under its unit name)
    is refused with the name it has (``breakage.efficiency``), in --params, --sensitivity
    and a sweep key."""
    from estimation.calibration import Calibration
    from gtmms_casadi.sweep.keys import resolve_keys
    from gtmms_casadi.sweep.spec import parse_sweep

    model, _, ss = sabc
    name = "flowsheet.units.sag.breakage.efficiency"
    told = r"'sag' is the circuit file's own mill .*its parameter is 'breakage\.efficiency'"
    with pytest.raises(InputError, match=told):
        Calibration(model, [name])
    with pytest.raises(InputError, match=told):
        ss.sensitivities(wrt=[name])
    spec = parse_sweep({"sweep": {"sampling": "grid"}, "job": {"kind": "steady"},
                        "vary": [{"key": name, "values": [0.9, 1.0]}]}, "s.toml")
    with pytest.raises(InputError, match=told):
        resolve_keys(spec, model)
