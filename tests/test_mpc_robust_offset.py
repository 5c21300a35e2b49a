"""Offset-free control with a controller model that is not the plant (issue 21 item 5): the
EKF's P80 output-bias state, the MPC's passing corrected by it, the controller model
calibrated to the plant's mill weight, and their scenario keys.  Small test mill."""

import numpy as np
import pytest
from reference_configs import small_mill

from estimation.inputs import hardness_parameter_index, model_inputs, with_hardness
from estimation.kalman import ExtendedKalmanFilter
from gtmms_casadi.config import parse_config
from gtmms_casadi.errors import ConfigError
from gtmms_casadi.mill import MillModel
from gtmms_casadi.simulation import Simulator
from gtmms_casadi.sizes import passing_at
from gtmms_casadi.steady_state import SteadyStateSolver
from ocp.closed_loop import ClosedLoop, _passing_near
from ocp.scenario import Scenario

SIG = {"power_kw": 2.0, "weight_t": 0.2, "p80_mm": 0.1}
SMALL = dict(name="small_offset", hours=0.25, sample_min=5, horizon_min=30,
             share_start=0.15, share_end=0.15, feed0_tph=40, feed_min_tph=5, feed_max_tph=80,
             feed_step_tph=4, max_filling=0.5, p80_max_mm=6.0, max_power_kw=170.0,
             baselines=[], sigmas=SIG)


@pytest.fixture(scope="module")
def small():
    m = MillModel(parse_config(small_mill()))
    return m, SteadyStateSolver(m).solve()


@pytest.mark.parametrize("kw, match", [
    ({"ekf_p80_bias_noise": -0.1}, r"scenario\.ekf_p80_bias_noise: must be >= 0 \(mm per "
                                   r"sqrt\(h\)\), got -0\.1"),
    ({"ekf_p80_bias_noise": "0.1"}, r"scenario\.ekf_p80_bias_noise: must be a number"),
    ({"controller_calibration": "power"}, r"scenario\.controller_calibration: must be one of "
                                          r"\['none', 'weight'\], got 'power'"),
    ({"ekf_hardness_p0": 0.0}, r"scenario\.ekf_hardness_p0: must be > 0, got 0\.0"),
])
def test_the_offset_free_keys_are_validated(kw, match):
    with pytest.raises(ConfigError, match=match):
        Scenario(**{**SMALL, **kw})


def test_the_ekf_p80_bias_takes_the_p80_offset_the_share_does_not(small):
    """The plant's P80 analyser reads the model's P80 + 0.8 mm (a product the model does
    not reproduce): with the P80 bias state the filter puts the offset into the bias and its
    share and hold-up stay with the weight and the power; without it the filter moves the
    share to explain the P80."""
    m, ss = small
    sim = Simulator(m, {"abstol": 1e-8, "reltol": 1e-8})
    wr = 15.0 / 40.0
    u = model_inputs(m, 40.0, 0.15, "hard", water_ratio=wr, speed=m.config.mill.speed_fraction)
    p = m.parameter_values()
    biased = ExtendedKalmanFilter(m, ss.x, 0.0, 5 / 60, component="hard", sigmas=SIG,
                                  p80_bias_noise=0.5, p0_b=0.5)
    plain = ExtendedKalmanFilter(m, ss.x, 0.0, 5 / 60, component="hard", sigmas=SIG)
    n = m.layout.state.size
    assert biased.P.shape[0] == n + 2 and biased.i_bias == n + 1
    assert plain.P.shape[0] == n + 1 and not plain.estimates_p80_bias
    x = ss.x.copy()
    for _ in range(12):
        x, _ = sim.step(x, u, p, 5 / 60)
        o = m.evaluate_outputs(x, u, p)
        y = [float(o["power_kw"]), float(np.sum(o["holdup_t"])),
             float(np.atleast_1d(o["p80_mm"])[-1]) + 0.8]
        es = biased.step(y, 40.0, 0.15)
        plain.step(y, 40.0, 0.15)
    assert es.extra["p80_bias_mm"] == biased.p80_bias
    assert biased.p80_bias == pytest.approx(0.8, abs=0.1)
    assert abs(biased.d) < 0.01                    # the share stays where it is
    assert abs(plain.d) > 5 * abs(biased.d)       # the plain filter moved it
    w = float(np.sum(m.evaluate_outputs(x, u, p)["holdup_t"]))
    w_b = float(np.sum(m.evaluate_outputs(biased.x, u, p)["holdup_t"]))
    assert abs(w_b - w) < 0.3


def test_the_passing_near_a_size_is_the_sieve_interpolation_at_ratio_one(small):
    m, ss = small
    u = m.inputs()
    product = np.asarray(m.evaluate_outputs(ss.x, u, m.parameter_values())["passing"])[-1]
    assert float(_passing_near(m.sizes, product, 6.0, 1.0)) == pytest.approx(
        float(passing_at(m.sizes, product, 6.0)), rel=1e-12)
    # a coarser product (P80 + b, b > 0) passes less at the spec size
    assert float(_passing_near(m.sizes, product, 6.0, 0.9)) < float(
        passing_at(m.sizes, product, 6.0))


def test_the_mpc_tightens_the_p80_limit_by_the_ekfs_bias(small):
    m, _ = small
    loop = ClosedLoop(m, Scenario(**{**SMALL, "ekf_p80_bias_noise": 0.2}))
    mpc = loop.build_mpc()
    est = loop._estimator(mpc.model, "ekf", 6, loop.x0, loop.feed0, 0.15)
    assert est.estimates_p80_bias
    loop._sigma_fn = {}
    applied = (40.0, 0.15, loop.speed, loop.water_ratio)
    assert loop._p80_bias_passing(mpc, est, applied) == pytest.approx(0.0, abs=1e-12)
    est.p80_bias = 0.5
    assert loop._p80_bias_passing(mpc, est, applied) < -0.01   # coarser: tightened
    assert est.p80_bias == 0.5                                 # left as it was
    res = loop.run("mpc")
    assert res.metrics["held_moves"] == 0


def test_the_controller_model_is_calibrated_to_the_plants_weight(small):
    """The plant's ore 10 % harder than the config's from the start (unmeasured): the
    calibration finds the factor at which the controller model's steady state holds the
    plant's mill weight - 1.1 - and the EKF starts there."""
    m, _ = small
    sc = Scenario(**{**SMALL, "hardness_profile": [[0.0, 1.1]],
                     "controller_calibration": "weight"})
    loop = ClosedLoop(m, sc)
    h = loop.calibrated_hardness(m)
    assert h == pytest.approx(1.1, abs=0.01)
    est = loop._estimator(m, "ekf", 6, loop.x0, loop.feed0, 0.15)
    assert est.hardness == h
    p = with_hardness(m.parameter_values(), hardness_parameter_index(m), h)
    u = loop.inputs(loop.feed0, 0.15)
    w_est = float(np.sum(m.evaluate_outputs(est.x, u, p)["holdup_t"]))
    w_plant = float(np.sum(m.evaluate_outputs(loop.x0, u, loop.p)["holdup_t"]))
    assert w_est == pytest.approx(w_plant, abs=0.02)


@pytest.mark.slow
def test_the_coarse_lkab_model_is_calibrated_to_the_full_ones_weight():
    """On LKAB the coarse:2:6 model holds 129.7 t at the start against the full model's
    143.7 t (it grinds the silicate faster): the factor on the silicate's E_top that makes
    its steady state hold the plant's weight is about 1.14."""
    from gtmms_casadi.config import load_config
    from ocp.closed_loop import controller_model_of
    from ocp.scenario import resolve_scenario

    cfg = load_config("examples/lkab_ka2.toml")
    plant = MillModel(cfg)
    sc = resolve_scenario("silicate_ramp", cfg).with_(
        controller_model="coarse:2:6", hardness_components=["silicate"],
        controller_calibration="weight", hours=0.25)
    loop = ClosedLoop(plant, sc)
    cm = controller_model_of(plant, sc.controller_model)
    h = loop.calibrated_hardness(cm)
    assert 1.10 < h < 1.20
    p = with_hardness(cm.parameter_values(), hardness_parameter_index(cm, ["silicate"]), h)
    w = SteadyStateSolver(cm).solve(loop.inputs(loop.feed0, sc.share_start, cm), p).holdup_t()
    w_plant = float(np.sum(plant.evaluate_outputs(loop.x0, loop.inputs(loop.feed0, 0.14),
                                                  loop.p)["holdup_t"]))
    assert w == pytest.approx(w_plant, rel=1e-4)
