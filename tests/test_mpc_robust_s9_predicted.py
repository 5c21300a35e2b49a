"""The covariance rules from the EKF's one-sample-ahead prediction (issue 21, item 4):
``backoff_covariance = "predicted"`` (the limits tightened by z sigma of P_k+1|k instead of
P_k|k) and ``robust_offsets_rule = "covariance"`` (the tree's share and hardness offsets
+-z sigma of the estimate instead of fixed numbers).  Small test mill, short runs."""

import numpy as np
import pytest
from reference_configs import small_mill

from estimation.kalman import ExtendedKalmanFilter
from gtmms_casadi.config import parse_config
from gtmms_casadi.errors import InputError
from gtmms_casadi.mill import MillModel
from gtmms_casadi.steady_state import SteadyStateSolver
from ocp.closed_loop import ClosedLoop
from ocp.multistage import MultiStageMPC
from ocp.scenario import Scenario

SMALL = dict(name="small_s9", hours=0.25, sample_min=5, horizon_min=30,
             share_start=0.15, share_end=0.15, feed0_tph=40, feed_min_tph=5, feed_max_tph=80,
             feed_step_tph=4, max_filling=0.5, p80_max_mm=6.0, max_power_kw=170.0,
             baselines=[], sigmas={"power_kw": 2.0, "weight_t": 0.2, "p80_mm": 0.1},
             mpc_backoff_filling=0.0, mpc_backoff_p80_passing=0.0,
             backoff_rule="covariance")
TREE = {"robust_share_offsets": [-0.04, 0.0, 0.04],
        "robust_hardness_offsets": [-0.03, 0.0, 0.03], "robust_tree": "paired",
        "ekf_hardness_noise": 0.05}


@pytest.fixture(scope="module")
def small():
    m = MillModel(parse_config(small_mill()))
    return m, SteadyStateSolver(m).solve()


def _ekf(m, ss, **kw):
    return ExtendedKalmanFilter(m, ss.x, 0.0, 5 / 60, sigmas=SMALL["sigmas"], **kw)


def test_the_predicted_covariance_is_the_filters_own_prediction_step(small):
    m, ss = small
    ekf = _ekf(m, ss, hardness_noise=0.05)
    P0 = ekf.P.copy()
    P1 = ekf.predicted_covariance(40.0, 0.15)
    assert np.array_equal(ekf.P, P0)                   # the estimate is not moved
    P2 = ekf.predicted_covariance(40.0, 0.15, samples=2)
    ekf.predict(40.0, 0.15)
    assert np.allclose(ekf.P, P1, rtol=1e-10, atol=1e-14)
    n = ekf.nx
    # the share's and the hardness' random walks add q^2 T per sample
    assert P1[n, n] == pytest.approx(P0[n, n] + 0.1 ** 2 * 5 / 60)
    assert P1[n + 1, n + 1] == pytest.approx(P0[n + 1, n + 1] + 0.05 ** 2 * 5 / 60)
    assert P2[n, n] == pytest.approx(P0[n, n] + 2 * 0.1 ** 2 * 5 / 60)
    with pytest.raises(InputError, match="samples: an integer >= 1"):
        ekf.predicted_covariance(40.0, 0.15, samples=0)


@pytest.mark.parametrize("kw, match", [
    ({"backoff_covariance": "smoothed"}, r"scenario\.backoff_covariance: must be one of"),
    ({"robust_offsets_rule": "sigma"}, r"scenario\.robust_offsets_rule: must be one of"),
    ({"robust_offsets_rule": "covariance"}, r"scenario\.robust_offsets_rule: 'covariance' "
                                            r"sizes a scenario tree"),
    ({**TREE, "ekf_hardness_noise": 0.0, "robust_offsets_rule": "covariance"},
     r"scenario\.robust_offsets_rule: 'covariance' with hardness branches needs the EKF's "
     r"hardness state \(scenario\.ekf_hardness_noise > 0"),
])
def test_bad_rule_keys_are_named(kw, match):
    with pytest.raises(InputError, match=match):
        Scenario(**{**SMALL, **kw})


def test_the_rules_refuse_the_mhe_before_the_build(small, monkeypatch):
    from ocp import closed_loop

    m, _ = small
    built = []
    monkeypatch.setattr(closed_loop.ClosedLoop, "__init__",
                        lambda *a, **k: built.append(1) or None)
    sc = Scenario(**{**SMALL, **TREE, "backoff_rule": "fixed",
                     "ekf_hardness_noise": 0.05, "robust_offsets_rule": "covariance"})
    with pytest.raises(InputError, match=r"robust_offsets_rule 'covariance'.*'mhe'"):
        closed_loop.run_study(m, sc.with_(ekf_hardness_noise=0.0,
                                          robust_hardness_offsets=None, robust_tree="product"),
                              controllers=("mpc",), estimator="mhe")
    assert built == []


def test_spread_offsets_keeps_the_corners(small):
    m, ss = small
    ms = MultiStageMPC(m, reference=ss, share_offsets=[-0.04, 0.0, 0.04],
                       hardness_offsets=[-0.03, 0.0, 0.03], tree="paired")
    ms.spread_offsets(0.07, 0.012)
    assert ms.offsets.tolist() == pytest.approx([-0.07, 0.0, 0.07])
    assert ms.hardness_offsets.tolist() == pytest.approx([-0.012, 0.0, 0.012])
    ms.spread_offsets(0.01, 0.0)
    assert ms.offsets.tolist() == pytest.approx([-0.01, 0.0, 0.01])
    assert ms.offsets[ms.nominal] == 0.0 and ms.hardness_offsets[ms.nominal] == 0.0
    with pytest.raises(InputError, match="share_spread"):
        ms.spread_offsets(-0.01, 0.0)


def test_the_predicted_rule_tightens_more_and_the_tree_follows_the_estimate(small):
    """At the same estimate the one-sample-ahead rule tightens by z sigma of
    P_k+1|k = Phi P Phi^T + Q (not of P_k|k); in a closed loop the tree's spread is z sigma of the
    predicted share and hardness, recorded per sample, and every step converged."""
    m, _ = small
    sc = Scenario(**{**SMALL, **TREE, "backoff_covariance": "predicted",
                     "robust_offsets_rule": "covariance"})
    loop = ClosedLoop(m, sc)
    res = loop.run("mpc")
    assert res.metrics["held_moves"] == 0 and res.metrics["unconverged_applied"] == 0
    ss_, hs = (np.array(res.trends[k][1:]) for k in ("tree_share_spread",
                                                      "tree_hardness_spread"))
    assert np.all(np.isfinite(ss_)) and np.all(np.isfinite(hs))
    # at least z q sqrt(T): what the random walk adds in one sample
    assert np.all(ss_ >= 2.0 * 0.1 * np.sqrt(5 / 60) - 1e-12)
    assert np.all(hs >= 2.0 * 0.05 * np.sqrt(5 / 60) / 1.2 - 1e-12)
    mpc = loop.build_mpc()
    est = loop._estimator(mpc.model, "ekf", 6, loop.x0, loop.feed0, sc.share_start)
    loop._sigma_fn = {}
    applied = (40.0, 0.15, loop.speed, loop.water_ratio)
    pred = loop._covariance_backoff(mpc, est, applied)
    loop.sc = sc.with_(backoff_covariance="filtered")
    filt = loop._covariance_backoff(mpc, est, applied)
    assert pred[0] > 0 and filt[0] > 0 and not np.allclose(pred, filt)
    # z sigma with sigma^2 = g P_k+1|k g^T (the filter's own prediction step, the estimate
    # not moved)
    _, G = loop._outputs_at_estimate(mpc, est, applied)
    P1 = est.predicted_covariance(40.0, 0.15)
    assert pred[0] == pytest.approx(2.0 * np.sqrt(G[0] @ P1 @ G[0]))
    assert -pred[2] == pytest.approx(2.0 * np.sqrt(G[1] @ P1 @ G[1]))
    assert filt[0] == pytest.approx(2.0 * np.sqrt(G[0] @ est.P @ G[0]))
    loop.sc = sc
    loop._spread_tree(mpc, est, est.predicted_covariance(40.0, 0.15))
    n = est.nx
    assert mpc.offsets.max() == pytest.approx(2.0 * np.sqrt(P1[n, n]))
    assert mpc.hardness_offsets.max() == pytest.approx(2.0 * np.sqrt(P1[n + 1, n + 1])
                                                       / est.hardness)


def test_every_seed_study_variant_is_a_valid_hardness_study():
    """benchmarks/mpc_seeds.py's variants name scenario keys; each must give a valid
    scenario on the shipped hardness study (a typo or a dropped key fails here, not after
    minutes of closed loop), and the shipped file is the variant the docs call shipped."""
    import importlib.util
    from pathlib import Path

    from gtmms_casadi.config import load_config
    from ocp.scenario import resolve_scenario

    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("mpc_seeds",
                                                  root / "benchmarks" / "mpc_seeds.py")
    seeds = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(seeds)
    cfg = load_config(str(root / "examples" / "lkab_ka2.toml"))
    sc = resolve_scenario(str(root / "examples" / "scenarios" / "hardness_ramp.toml"), cfg)
    for name, keys in seeds.VARIANTS.items():
        assert sc.with_(**keys) is not None, name
    shipped = sc.with_(**seeds.VARIANTS["nominal-predicted-no-hardness"])
    assert shipped == sc
    assert sc.backoff_rule == "covariance" and sc.backoff_covariance == "predicted"
    assert sc.mpc_backoff_filling == 0.0 and sc.mpc_backoff_p80_passing == 0.0
