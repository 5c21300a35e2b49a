"""``gtmms mpc`` on a circuit with several mills (issue 22 item 4): the SABC circuit of
examples/sabc_circuit.toml, the MPC moving the fresh feed; each mill's filling and power
recorded (trends ``filling_<mill>``, ``power_<mill>_kw``), held to its limits (the own mill's
by the MPC: the own mill's and, with the condensed controllers, the other mills' too), drawn in
the plot; ``mill_limits`` in a
scenario file validated like every scenario key (exit 2 naming the key, before a build)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from gtmms_casadi.config import load_config
from gtmms_casadi.errors import ConfigError
from ocp.scenario import resolve_scenario

ROOT = Path(__file__).resolve().parent.parent
SABC = ROOT / "examples" / "sabc_circuit.toml"
LKAB = ROOT / "examples" / "lkab_ka2.toml"
SCENARIO = ROOT / "examples" / "scenarios" / "sabc_feed.toml"


@pytest.fixture(scope="module")
def sabc():
    return load_config(SABC)


def _file(tmp_path, body: str) -> str:
    head = 'max_filling = 0.44\np80_max_mm = 0.065\nfeed_max_tph = 700.0\n'
    path = tmp_path / "sc.toml"
    path.write_text(head + body, encoding="utf-8")
    return str(path)


@pytest.mark.parametrize("body, match", [
    ("mill_limits = { ball_mil = { max_power_kw = 3000.0 } }",
     r"scenario\.mill_limits\.ball_mil: 'ball_mil' is not a mill of .*\['ball_mill'\]"),
    ("mill_limits = { sag = { max_power_kw = 3000.0 } }",
     r"scenario\.mill_limits\.sag: 'sag' is the configuration's own mill: its limits are "
     r"scenario\.max_filling and scenario\.max_power_kw"),
    ("mill_limits = { ball_mill = { max_power_kw = 9000.0 } }",
     r"scenario\.mill_limits\.ball_mill\.max_power_kw: 9000 kW is above the installed "
     r"power of mill 'ball_mill', 5500 kW"),
    ("mill_limits = { ball_mill = { max_power_kw = -1.0 } }",
     r"scenario\.mill_limits\.ball_mill\.max_power_kw: must be > 0 kW, got -1\.0"),
    ('mill_limits = { ball_mill = { max_power_kw = "3000" } }',
     r"scenario\.mill_limits\.ball_mill\.max_power_kw: must be > 0 kW, got '3000'"),
    ("mill_limits = { ball_mill = { max_filling = 0.9 } }",
     r"scenario\.mill_limits\.ball_mill\.max_filling: must be in \(0, 0\.6\]"),
    ("mill_limits = { ball_mill = { power = 3000.0 } }",
     r"scenario\.mill_limits\.ball_mill\.power: unknown limit; a mill's limits are "
     r"\['max_filling', 'max_power_kw'\]"),
    ("mill_limits = { ball_mill = 3000.0 }",
     r"scenario\.mill_limits\.ball_mill: must be a table of limits"),
    ("mill_limits = 3000.0", r"scenario\.mill_limits: must be a table"),
])
def test_mill_limits_are_validated_naming_the_key(tmp_path, sabc, body, match):
    with pytest.raises(ConfigError, match=match):
        resolve_scenario(_file(tmp_path, body), sabc)


def test_mill_limits_on_a_plant_with_one_mill_are_refused(tmp_path):
    with pytest.raises(ConfigError, match=r"scenario\.mill_limits: .*lkab_ka2\.toml is not a "
                                          r"circuit with several mills"):
        resolve_scenario(_file(tmp_path, "mill_limits = { ball_mill = { max_power_kw = "
                                         "3000.0 } }"), load_config(LKAB))


def test_the_bundled_circuit_scenario_resolves(sabc):
    sc = resolve_scenario(str(SCENARIO), sabc)
    assert sc.mill_limits == {"ball_mill": {"max_power_kw": 3750.0}}


@pytest.mark.slow
def test_gtmms_mpc_on_a_circuit_records_and_draws_every_mill(tmp_path, capsys):
    """End to end, three samples: each mill's filling and power are trends, the other
    mill's power limit (set below its power at the start: 3710 kW) is counted as a
    violation (the start is the plant's), the JSON says which limits the MPC holds (every
    one, the condensed controller), the plot has the mills' row."""
    from gtmms_casadi.cli import main

    body = SCENARIO.read_text(encoding="utf-8").replace(
        "max_power_kw = 3750.0", "max_power_kw = 3600.0")
    sc = tmp_path / "short.toml"
    sc.write_text(body, encoding="utf-8")
    out, png = tmp_path / "study.json", tmp_path / "study.png"
    code = main(["mpc", str(SABC), "--scenario", str(sc), "--hours", "0.25",
                 "--horizon-min", "15", "--baselines", "none", "--json", str(out),
                 "--plot", str(png)])
    printed = capsys.readouterr().out
    assert code == 0
    study = json.loads(out.read_text())
    assert study["mill_limits"] == {
        "sag": {"max_filling": 0.44, "max_power_kw": 4300.0, "held_by_mpc": True},
        "ball_mill": {"max_filling": None, "max_power_kw": 3600.0, "held_by_mpc": True}}
    tr = study["trends"]["MPC+EKF"]
    n = len(tr["t_h"])
    for key in ("filling_sag", "power_sag_kw", "filling_ball_mill", "power_ball_mill_kw"):
        assert len(tr[key]) == n, key
    # the configuration's own mill is the study's filling and power
    assert tr["filling_sag"] == tr["filling"]
    assert tr["power_sag_kw"] == tr["power_kw"]
    assert 3600.0 < tr["power_ball_mill_kw"][0] < 3800.0
    m = study["metrics"]["MPC+EKF"]
    assert m["max_violation"]["power_ball_mill_kw"] > 0.0
    assert m["violation_time_h"] > 0.0 and not m["meets_limits"]
    assert m["max_violation"]["filling_sag"] == m["max_violation"]["filling"]
    assert m["held_moves"] == 0
    assert "ball_mill filling max 0.350, power max" in printed
    assert "(limit 3600)" in printed and "monitored" not in printed
    assert png.stat().st_size > 10_000


@pytest.mark.slow
def test_the_mpc_holds_the_ball_mills_power_limit(tmp_path):
    """The ball mill's power limit binds (issue 22 item 4,
    examples/scenarios/sabc_ball_mill_power.toml, 1.5 h): from 450 t/h (ball mill 3634 kW)
    the MPC raises the feed (throughput; the SAG's filling limit 0.44 is near 520 t/h, where
    the ball mill would draw about 3718 kW) until the ball mill's 3660 kW; it comes within
    5 kW of the limit and never exceeds it by more than 2 kW (the EKF's estimate, plant
    noise), every step converged.  Before the ball mill's rows in the condensed QP its power
    reached 3709 kW within the hour (monitored only)."""
    from gtmms_casadi.cli import main

    sc = ROOT / "examples" / "scenarios" / "sabc_ball_mill_power.toml"
    out = tmp_path / "study.json"
    assert main(["mpc", str(SABC), "--scenario", str(sc), "--baselines", "none",
                 "--json", str(out)]) == 0
    study = json.loads(out.read_text())
    assert study["mill_limits"]["ball_mill"]["held_by_mpc"] is True
    power = study["trends"]["MPC+EKF"]["power_ball_mill_kw"]
    assert power[0] < 3640.0                       # the start is well below the limit
    assert max(power) <= 3660.0 + 2.0              # held
    assert max(power) >= 3660.0 - 5.0              # and binding
    m = study["metrics"]["MPC+EKF"]
    assert m["step_status_counts"] == {"converged": m["steps"]}
    assert m["max_violation"]["power_ball_mill_kw"] <= 2.0


def test_the_predictor_carries_the_other_mills_outputs(sabc):
    """The prediction's extra outputs are the circuit's own mill_power_kw / mill_filling of
    the ball mill (at its configured speed, not the zero the symbolic inputs left), and an
    unknown mill is refused naming it."""
    import numpy as np

    from gtmms_casadi.errors import InputError
    from gtmms_casadi.mill import MillModel
    from gtmms_casadi.steady_state import SteadyStateSolver
    from ocp.prediction import OUTPUTS, HorizonPredictor

    m = MillModel(sabc)
    ss = SteadyStateSolver(m).solve()
    kw = dict(sample_h=5 / 60, substeps=1, intervals=2, component=m.components[-1],
              water_ratio=sabc.feed["water_tph"] / sabc.feed["rate_tph"],
              speed=sabc.mill.speed_fraction, product_size_mm=None)
    xs = np.maximum(np.abs(ss.x), 1e-6)
    zs = np.maximum(np.abs(ss.z), 1e-6)
    pr = HorizonPredictor(m, m.parameter_values(), xs, zs, extra_outputs=("ball_mill",), **kw)
    assert pr.outputs == OUTPUTS + ("power_kw:ball_mill", "filling:ball_mill")
    feed = float(sabc.feed["rate_tph"])
    share = float(m._nominal_blend()[-1] / m._nominal_blend().sum())
    pred = pr.run(ss.x, feed, share)
    o = m.evaluate_outputs(ss.x, ss.u, m.parameter_values())
    assert pred.y.shape == (2, len(OUTPUTS) + 2) and pred.dy.shape[1] == len(OUTPUTS) + 2
    assert abs(pred.y[0, 6] - float(np.atleast_1d(o["mill_power_kw"])[1])) < 1.0
    assert abs(pred.y[0, 7] - float(np.atleast_1d(o["mill_filling"])[1])) < 1e-3
    with pytest.raises(InputError, match=r"extra_outputs: 'ball_mil' is not a mill"):
        HorizonPredictor(m, m.parameter_values(), xs, zs, extra_outputs=("ball_mil",), **kw)


def test_the_multistage_controller_holds_the_other_mills_limits_too(sabc):
    """The multi-stage tree (here over the share) holds the ball mill's power through its
    base controller's rows: from 450 t/h (3634 kW) against 3640 kW its plan's predicted
    ball-mill power stays at the limit (within 0.5 kW) and reaches it at the horizon's end."""
    import dataclasses

    from gtmms_casadi.mill import MillModel
    from ocp.closed_loop import ClosedLoop

    sc = resolve_scenario(str(ROOT / "examples" / "scenarios" / "sabc_ball_mill_power.toml"),
                          sabc)
    sc = dataclasses.replace(sc, robust_share_offsets=[-0.02, 0.0, 0.02],
                             mill_limits={"ball_mill": {"max_power_kw": 3640.0}})
    loop = ClosedLoop(MillModel(sabc), sc)
    mpc = loop.build_mpc()
    assert type(mpc).__name__ == "MultiStageMPC"
    assert mpc.base.settings.mill_limits == {"ball_mill": {"max_filling": None,
                                                           "max_power_kw": 3640.0}}
    st = mpc.step(loop.x0, 0.0, [450.0, sc.share_start, loop.speed, loop.water_ratio])
    assert st.success
    power = st.predicted["power_ball_mill_kw"]
    assert max(power) <= 3640.5 and max(power) >= 3639.0
    assert st.slack_max["mill_power:ball_mill"] < 0.5


def test_the_ipopt_controller_refuses_other_mills_limits(sabc):
    """The collocation controller holds the own mill only: MPCSettings.mill_limits with
    controller 'ipopt' is exit 2 naming the key (the closed loop does not pass them to it:
    they are monitored, held_by_mpc false)."""
    from gtmms_casadi.errors import InputError
    from gtmms_casadi.mill import MillModel
    from ocp.closed_loop import mill_limits_of
    from ocp.mpc import FeedRateMPC, MPCSettings

    m = MillModel(sabc)
    s = MPCSettings(mill_limits={"ball_mill": {"max_power_kw": 3660.0}}, max_filling=0.44)
    with pytest.raises(InputError, match=r"mill_limits \['ball_mill'\]: the collocation "
                                         r"controller \(controller 'ipopt'\)"):
        FeedRateMPC(m, s)
    sc = resolve_scenario(str(SCENARIO), sabc)
    lim = mill_limits_of(m, sc, 4300.0, held=False)
    assert lim["ball_mill"]["held_by_mpc"] is False and lim["sag"]["held_by_mpc"] is True
    with pytest.raises(InputError, match=r"mill_limits\.ball_mill\.max_power_kw"):
        MPCSettings(mill_limits={"ball_mill": {"max_power_kw": -1.0}})


def test_symbolic_model_inputs_keep_the_other_mills_speeds():
    """estimation.inputs.model_inputs gives the same u symbolically as numerically: the
    other mills' speeds at their definitions' values, not 0 (the EKF and the collocation
    MPC built their models of the ball mill at speed 0)."""
    import casadi as ca
    import numpy as np

    from estimation.inputs import model_inputs
    from gtmms_casadi.config import load_config
    from gtmms_casadi.mill import MillModel

    model = MillModel(load_config("examples/sabc_circuit.toml"))
    F = ca.SX.sym("F")
    sym = ca.Function("u", [F], [model_inputs(model, F, 0.14, "silicate", water_ratio=0.22,
                                               speed=0.75)])
    numeric = model_inputs(model, 450.0, 0.14, "silicate", water_ratio=0.22, speed=0.75)
    assert np.allclose(np.array(sym(450.0).full()).ravel(), numeric, rtol=0, atol=1e-12)
    speeds = model.layout.inputs.get(numeric, "unit_speed")
    assert np.all(np.asarray(speeds) > 0)
