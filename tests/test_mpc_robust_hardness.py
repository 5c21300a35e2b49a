"""Robust to ore hardness (issue 21, item 4): the scenario's hardness profile, the plant that
applies it, the multi-stage tree over share and hardness, the EKF's hardness state and the
covariance rule of the back-offs.  Small test mill, short runs."""

import numpy as np
import pytest
from reference_configs import small_mill

from estimation.inputs import hardness_parameter_index, model_inputs, with_hardness
from estimation.kalman import ExtendedKalmanFilter
from gtmms_casadi.config import parse_config
from gtmms_casadi.errors import InputError
from gtmms_casadi.mill import MillModel
from gtmms_casadi.simulation import Simulator
from gtmms_casadi.steady_state import SteadyStateSolver
from ocp.closed_loop import ClosedLoop
from ocp.condensed import CondensedMPC
from ocp.mpc import MPCSettings
from ocp.multistage import MultiStageMPC, _branches
from ocp.scenario import Scenario, check_against_plant

SMALL = dict(name="small_hardness", hours=0.5, sample_min=5, horizon_min=30,
             share_start=0.15, share_end=0.15, feed0_tph=40, feed_min_tph=5, feed_max_tph=80,
             feed_step_tph=4, max_filling=0.5, p80_max_mm=6.0, max_power_kw=170.0,
             baselines=[], sigmas={"power_kw": 2.0, "weight_t": 0.2, "p80_mm": 0.1})
STEP = [[0.0, 1.0], [0.1, 1.0], [0.1, 1.1]]


@pytest.fixture(scope="module")
def small():
    m = MillModel(parse_config(small_mill()))
    return m, SteadyStateSolver(m).solve(), (40.0, 0.15)


def test_the_hardness_profile_steps_and_ramps():
    sc = Scenario(**{**SMALL, "hardness_profile": [[0.0, 1.0], [0.5, 1.0], [0.5, 1.1],
                                                   [1.0, 1.1], [1.5, 0.9]]})
    assert sc.hardness_at(0.0) == 1.0 and sc.hardness_at(0.49) == 1.0
    assert sc.hardness_at(0.5) == pytest.approx(1.1)          # a step at its time
    assert sc.hardness_at(1.25) == pytest.approx(1.0)         # half-way down the ramp
    assert sc.hardness_at(9.0) == pytest.approx(0.9)          # held after the last point
    assert Scenario(**SMALL).hardness_at(3.0) == 1.0          # no profile: the model's own


@pytest.mark.parametrize("kw, match", [
    ({"hardness_profile": [[0.0, 3.0]]}, r"scenario\.hardness_profile\[0\]: hardness factor "
                                         r"must be in \[0\.5, 2\].*got 3"),
    ({"hardness_profile": [[1.0, 1.0], [0.5, 1.1]]}, r"hardness_profile\[1\]: time 0\.5 h"),
    ({"hardness_profile": [[0.0]]}, r"hardness_profile\[0\]: must be a point \[t_h, factor\]"),
    ({"hardness_profile": [["0", 1.0]]}, r"hardness_profile\[0\]: must be a point"),
    ({"hardness_profile": 1.05}, r"scenario\.hardness_profile: must be a list"),
    ({"robust_hardness_offsets": [0.7]}, r"robust_hardness_offsets\[0\]: must be a number "
                                         r"in \[-0\.5, 0\.5\]"),
    ({"robust_hardness_offsets": [0.0, 0.03], "robust_share_offsets": [0.0],
      "robust_tree": "paired"}, r"scenario\.robust_tree: 'paired' pairs"),
    ({"robust_tree": "all"}, r"scenario\.robust_tree: must be one of"),
    ({"backoff_rule": "sometimes"}, r"scenario\.backoff_rule: must be one of"),
    ({"backoff_sigmas": -1.0}, r"scenario\.backoff_sigmas: must be >= 0"),
    ({"ekf_hardness_noise": -0.1}, r"scenario\.ekf_hardness_noise: must be >= 0"),
])
def test_bad_hardness_keys_are_named(kw, match):
    with pytest.raises(InputError, match=match):
        Scenario(**{**SMALL, **kw})


def test_an_unknown_hardness_component_is_refused_against_the_plant():
    cfg = parse_config(small_mill())
    sc = Scenario(**{**SMALL, "hardness_components": ["granite"]})
    with pytest.raises(InputError, match=r"scenario\.hardness_components\[0\]: 'granite' is "
                                         r"not a component"):
        check_against_plant(sc, cfg)


def test_the_plant_applies_the_hardness_the_controller_does_not_know(small):
    m, _, _ = small
    idx = hardness_parameter_index(m)
    assert len(idx) == 2                                      # both components' E_top
    loop = ClosedLoop(m, Scenario(**{**SMALL, "hours": 0.25, "hardness_profile": STEP}))
    p0 = m.parameter_values()
    assert np.allclose(loop.p_at(0.05), p0)
    p = loop.p_at(0.2)
    assert np.allclose(p[idx], 1.1 * p0[idx])                 # harder ore: larger E_top
    assert np.allclose(np.delete(p, idx), np.delete(p0, idx))
    mpc = loop.build_mpc()
    assert np.allclose(mpc.p, p0)                             # the controller's model
    res = loop.run("mpc", mpc)
    soft = ClosedLoop(m, Scenario(**{**SMALL, "hours": 0.25})).run("mpc")
    assert res.trends["hardness"][-1] == pytest.approx(1.1)
    w_hard, w_soft = np.array(res.trends["weight_t"]), np.array(soft.trends["weight_t"])
    assert w_hard[1] == pytest.approx(w_soft[1], rel=1e-6)    # before the step
    assert not np.allclose(w_hard[3:], w_soft[3:], rtol=1e-6)  # the plant saw it
    # the same inputs on harder ore break less: the plant's load rises faster
    u = loop.inputs(40.0, 0.15)
    x_soft = loop.plant_step(loop.x0, u, 0.0, "test", loop.p_at(0.0))
    x_hard = loop.plant_step(loop.x0, u, 0.2, "test", loop.p_at(0.2))
    assert np.sum(x_hard) > np.sum(x_soft) + 1e-3


def test_the_tree_branches_are_every_pair_or_the_corners():
    assert len(_branches((-0.04, 0.0, 0.04), (-0.03, 0.0, 0.03), "product")) == 9
    assert _branches((-0.04, 0.0, 0.04), (-0.03, 0.0, 0.03), "paired") == [
        (-0.04, -0.03), (0.0, 0.0), (0.04, 0.03)]
    with pytest.raises(InputError, match="include \\(0, 0\\)"):
        _branches((-0.04, 0.04), (0.0,), "product")
    with pytest.raises(InputError, match="paired"):
        _branches((0.0,), (0.0, 0.03), "paired")


def test_hardness_branches_predict_with_their_own_parameters(small):
    m, ss, u0 = small
    s = MPCSettings(horizon_min=30, feed_max_tph=80, feed_step_tph=4, max_filling=0.5,
                    product_size_mm=8.0, share_component="hard")
    ms = MultiStageMPC(m, s, reference=ss, share_offsets=(0.0,),
                       hardness_offsets=(-0.1, 0.0, 0.1))
    r = ms.step(ss.x, 0.0, u0)
    assert r.success and not r.soft_violation
    scen = r.predicted["scenarios"]
    keys = sorted(scen, key=lambda k: float(k.split("x")[-1]))
    assert [k.split("x")[-1] for k in keys] == ["0.900", "1.000", "1.100"]
    first = [scen[k]["feed_tph"][0] for k in keys]
    assert max(first) - min(first) < 1e-9                     # one first move
    # the same first move: harder ore (larger E_top) fills the mill more after one sample
    fill = [scen[k]["filling"][0] for k in keys]
    assert fill[0] < fill[1] < fill[2]
    for k in keys:
        assert max(scen[k]["filling"]) <= 0.5 + 1e-6          # each held to the limit
    # the tree follows the estimate: centred on 1.05, its branches are 0.945, 1.05, 1.155
    ms.step(ss.x, 0.0, u0, hardness=1.05)
    assert [ms.branch_factor(i) for i in range(3)] == [0.945, 1.05, 1.155]
    assert {0.945, 1.05, 1.155} <= set(ms._predictors)
    with pytest.raises(InputError, match="hardness"):
        ms.step(ss.x, 0.0, u0, hardness=5.0)


def test_one_scenario_on_a_hardness_estimate_of_one_is_the_nominal_controller(small):
    m, ss, u0 = small
    s = MPCSettings(horizon_min=30, feed_max_tph=80, feed_step_tph=4, max_filling=0.5,
                    product_size_mm=8.0, share_component="hard")
    nominal = CondensedMPC(m, s, reference=ss).step(ss.x, 0.0, u0)
    one = MultiStageMPC(m, s, reference=ss, share_offsets=(0.0,), hardness_offsets=(0.0,))
    r = one.step(ss.x, 0.0, u0, hardness=1.0)
    assert r.feed_tph == pytest.approx(nominal.feed_tph, abs=0.05)


def test_the_ekf_estimates_the_hardness_as_a_slow_state(small):
    """The plant's ore 10 % harder than the model's: the EKF with a hardness state moves
    its estimate toward it from the measurements; without it the filter is as before."""
    m, ss, _ = small
    idx = hardness_parameter_index(m)
    p_true = with_hardness(m.parameter_values(), idx, 1.1)
    sim = Simulator(m, {"abstol": 1e-8, "reltol": 1e-8})
    wr = 15.0 / 40.0
    u = model_inputs(m, 40.0, 0.15, "hard", water_ratio=wr, speed=m.config.mill.speed_fraction)
    ekf = ExtendedKalmanFilter(m, ss.x, 0.0, 5 / 60, component="hard", hardness_noise=0.05,
                               sigmas={"power_kw": 2.0, "weight_t": 0.2, "p80_mm": 0.1})
    plain = ExtendedKalmanFilter(m, ss.x, 0.0, 5 / 60, component="hard",
                                 sigmas={"power_kw": 2.0, "weight_t": 0.2, "p80_mm": 0.1})
    assert ekf.P.shape[0] == m.layout.state.size + 2
    assert plain.P.shape[0] == m.layout.state.size + 1 and plain.hardness == 1.0
    x = ss.x.copy()
    for _ in range(12):
        x, _ = sim.step(x, u, p_true, 5 / 60)
        o = m.evaluate_outputs(x, u, p_true)
        y = [float(o["power_kw"]), float(np.sum(o["holdup_t"])),
             float(np.atleast_1d(o["p80_mm"])[-1])]
        es = ekf.step(y, 40.0, 0.15)
        plain.step(y, 40.0, 0.15)
    assert es.extra["hardness"] == ekf.hardness
    assert ekf.hardness > 1.03                                # moved toward 1.1
    # and knows more than the random walk alone would leave it (0.03 at the start)
    assert es.extra["sigma_hardness"] < 0.9 * np.sqrt(0.03 ** 2 + 12 * 0.05 ** 2 * 5 / 60)
    assert plain.hardness == 1.0


def test_the_covariance_rule_tightens_by_z_standard_deviations(small):
    m, _, _ = small
    sc = Scenario(**{**SMALL, "hours": 0.25, "backoff_rule": "covariance",
                     "mpc_backoff_filling": 0.0, "mpc_backoff_p80_passing": 0.0})
    loop = ClosedLoop(m, sc)
    res = loop.run("mpc")
    bf = np.array(res.trends["backoff_filling"][1:])
    bp = np.array(res.trends["backoff_passing"][1:])
    assert np.all(np.isfinite(bf)) and np.all(bf > 0) and np.all(bp >= 0)
    assert res.metrics["held_moves"] == 0
    # the tightening is z sigma: z doubled doubles it, at the same estimate
    mpc = loop.build_mpc()
    est = loop._estimator(mpc.model, "ekf", 6, loop.x0, loop.feed0, sc.share_start)
    loop._sigma_fn = {}
    applied = (40.0, 0.15, loop.speed, loop.water_ratio)
    b2 = loop._covariance_backoff(mpc, est, applied)
    loop.sc = sc.with_(backoff_sigmas=4.0)
    b4 = loop._covariance_backoff(mpc, est, applied)
    assert b2[0] > 0 and b2[2] < 0 and b2[1] == 0.0
    assert np.allclose(b4, 2.0 * b2)
    # sigma^2 = g P g^T: with P the identity it is |g|^2
    est.P = np.eye(est.P.shape[0])
    g = np.array(loop._sigma_fn[id(mpc.model)](est.x, 40.0, float(np.clip(0.15 + est.d, 0, 1)),
                                                loop.speed, loop.water_ratio, 1.0, 0.0)[1]
                 .full())
    b = loop._covariance_backoff(mpc, est, applied)
    assert b[0] == pytest.approx(4.0 * np.linalg.norm(g[0, :est.P.shape[0]]))


@pytest.mark.slow
def test_under_a_hardness_step_the_rule_and_the_tree_hold_the_limits():
    """The small mill's ore 10 % harder from 0.5 h, unmeasured, its limits binding
    (tests/test_mpc.py's scenario): without back-offs the nominal MPC runs over the filling
    and power limits; the tree over share and hardness cuts the violation; the covariance
    rule (no back-off tuned) holds every limit, with the tree and without."""
    from test_mpc import SMALL_SCENARIO

    m = MillModel(parse_config(small_mill()))
    base = {**SMALL_SCENARIO, "baselines": [], "mpc_backoff_filling": 0.0,
            "mpc_backoff_p80_passing": 0.0,
            "hardness_profile": [[0.0, 1.0], [0.5, 1.0], [0.5, 1.1]]}
    tree = {"robust_share_offsets": [-0.04, 0.0, 0.04],
            "robust_hardness_offsets": [-0.1, 0.0, 0.1], "robust_tree": "paired"}
    runs = {}
    for name, kw in {"nominal": {}, "tree": tree,
                     "nominal_cov": {"backoff_rule": "covariance"},
                     "tree_cov": {**tree, "backoff_rule": "covariance"}}.items():
        res = ClosedLoop(m, Scenario(**{**base, **kw})).run("mpc")
        assert res.metrics["held_moves"] == 0 and res.metrics["unconverged_applied"] == 0
        runs[name] = res.metrics
    assert runs["nominal"]["violation_time_h"] > 0.25
    assert 0 < runs["tree"]["violation_time_h"] < runs["nominal"]["violation_time_h"]
    assert runs["tree"]["max_violation"]["filling"] < runs["nominal"]["max_violation"]["filling"]
    assert runs["nominal_cov"]["violation_time_h"] == 0.0
    assert runs["tree_cov"]["violation_time_h"] == 0.0
    # what the robustness costs: at most a few per cent of the feed
    assert runs["tree_cov"]["mean_throughput_tph"] > 0.95 * runs["nominal"]["mean_throughput_tph"]


def test_the_hardness_state_and_the_rule_refuse_the_mhe_before_the_build(small, monkeypatch):
    from ocp import closed_loop

    m, _, _ = small
    built = []
    monkeypatch.setattr(closed_loop.ClosedLoop, "__init__",
                        lambda *a, **k: built.append(1) or None)
    for kw in ({"ekf_hardness_noise": 0.05}, {"backoff_rule": "covariance"}):
        with pytest.raises(InputError, match=r"need the EKF.*'mhe'"):
            closed_loop.run_study(m, Scenario(**{**SMALL, **kw}), controllers=("mpc",),
                                  estimator="mhe")
    assert built == []
