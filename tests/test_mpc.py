"""Feed-rate NMPC (ocp.mpc), PI baseline (ocp.pi) and the closed loop (ocp.closed_loop)."""

import numpy as np
import pytest

from gtmms_casadi.config import parse_config
from gtmms_casadi.errors import InputError
from gtmms_casadi.mill import MillModel
from gtmms_casadi.steady_state import SteadyStateSolver
from ocp.closed_loop import Scenario, compute_metrics, load_scenario, run_study
from ocp.mpc import FeedRateMPC, MPCSettings, coarse_config, model_inputs, share_blend
from ocp.pi import FOPDT, PIController, simc_tuning
from reference_configs import small_mill

# every limit within reach (P80 5.47 mm, 160.4 kW at the start; the power peaks near 161.7 kW
# as the load rises): the PI on weight runs over the filling and the P80 limits as the hard
# ore comes in, the MPC must not (tests/test_control_limits.py: each limit made to bind)
SMALL_SCENARIO = dict(name="small_ramp", hours=1.5, sample_min=5, horizon_min=30,
                      share_start=0.15, share_end=0.30, ramp_start_h=0.25, ramp_end_h=1.0,
                      feed0_tph=40, feed_min_tph=5, feed_max_tph=80, feed_step_tph=4,
                      max_filling=0.5, p80_max_mm=6.0, max_power_kw=161.0,
                      mpc_backoff_filling=0.01,
                      sigmas={"power_kw": 2.0, "weight_t": 0.2, "p80_mm": 0.1})


@pytest.fixture(scope="module")
def small():
    m = MillModel(parse_config(small_mill()))
    return m, SteadyStateSolver(m).solve()


def test_share_blend_sums_to_one_and_is_linear(small):
    m, _ = small
    for s in (0.0, 0.3, 1.0):
        b = share_blend(m, "hard", s)
        assert b.sum() == pytest.approx(1.0)
        assert b[m.layout.component_index("hard")] == pytest.approx(s)
    u = model_inputs(m, 40.0, 0.15, "hard", water_ratio=15 / 40, speed=0.75)
    assert np.allclose(u, m.inputs())


def test_mpc_respects_constraints_over_the_horizon_and_reports_slacks(small):
    m, ss = small
    s = MPCSettings(horizon_min=30, feed_max_tph=80, feed_step_tph=5, max_filling=0.5,
                    product_size_mm=8.0)
    mpc = FeedRateMPC(m, s, reference=ss)
    r = mpc.step(ss.x, 0.0, (40.0, 0.15))
    assert r.success and not r.soft_violation
    assert max(r.predicted["filling"]) <= 0.5 + 1e-6
    assert min(r.predicted["passing"]) >= 0.8 - 1e-6
    assert abs(r.feed_tph - 40.0) <= 5.0 + 1e-6          # rate limit
    moves = np.diff([40.0] + r.predicted["feed_tph"])
    assert np.max(np.abs(moves)) <= 5.0 + 1e-6
    assert r.feed_tph > 40.0                              # economic: pushes throughput
    # warm start reuses the shifted solution and needs fewer iterations
    r2 = mpc.step(ss.x, 0.0, (r.feed_tph, 0.15))
    assert r2.success and r2.iterations <= r.iterations


def test_infeasible_product_spec_gives_soft_constraint_report(small):
    m, ss = small
    s = MPCSettings(horizon_min=20, feed_max_tph=80, feed_step_tph=5, max_filling=0.5,
                    product_size_mm=0.5)     # far finer than this mill can grind
    mpc = FeedRateMPC(m, s, reference=ss)
    r = mpc.step(ss.x, 0.0, (40.0, 0.15))
    assert r.success
    assert r.soft_violation
    assert r.slack_max["product"] > 0.01
    assert r.slack_max["filling"] < 1e-6


def test_bad_settings_raise_input_error(small):
    m, ss = small
    with pytest.raises(InputError, match="whole number"):
        MPCSettings(sample_min=5, horizon_min=27)
    with pytest.raises(InputError, match="setpoint"):
        MPCSettings(objective="holdup")
    with pytest.raises(InputError, match="objective"):
        MPCSettings(objective="fastest")
    with pytest.raises(InputError, match="feed_min_tph"):
        MPCSettings(feed_min_tph=90, feed_max_tph=80)
    with pytest.raises(InputError, match="outside the sieve range"):
        FeedRateMPC(m, MPCSettings(product_size_mm=500.0), reference=ss)
    with pytest.raises(InputError, match="scenario.mode"):
        Scenario(mode="magic")
    with pytest.raises(InputError, match="neither a named scenario"):
        load_scenario("no_such_scenario")


def test_tracking_objective_reaches_holdup_setpoint(small):
    m, ss = small
    target = ss.holdup_t() * 1.05
    s = MPCSettings(horizon_min=30, objective="holdup", setpoint=target, feed_max_tph=80,
                    feed_step_tph=10, max_filling=0.6, product_size_mm=None)
    r = FeedRateMPC(m, s, reference=ss).step(ss.x, 0.0, (40.0, 0.15))
    assert r.success
    assert r.predicted["holdup_t"][-1] == pytest.approx(target, rel=0.02)


def test_coarse_controller_model_is_built_by_the_same_code():
    cfg = parse_config(small_mill())
    coarse = MillModel(coarse_config(cfg, segments=2))
    assert coarse.layout.K == 2 and coarse.components == cfg.component_names
    with pytest.raises(InputError, match="segments"):
        coarse_config(cfg, segments=0)


def test_pi_velocity_form_has_no_windup():
    pi = PIController(kc=2.0, tau_i_h=0.5, setpoint_t=100.0, sample_h=0.1, feed_max_tph=500,
                      feed_step_tph=1000.0, feed0_tph=400.0)
    for _ in range(50):                     # long saturation: weight far below set-point
        assert pi.step(50.0) <= 500.0
    assert pi.feed == 500.0
    # the error reverses: the feed leaves the bound at once (no integral to unwind)
    assert pi.step(120.0) < 500.0
    kc, ti = simc_tuning(FOPDT(gain=0.2, tau_h=0.6, theta_h=0.1))
    assert ti == pytest.approx(0.6)
    assert kc == pytest.approx(0.6 / (0.2 * (0.2 + 0.1)))


def test_metrics_of_known_trends():
    tr = {"feed_tph": [10.0, 12.0, 11.0], "filling": [0.3, 0.32, 0.29],
          "power_kw": [100.0, 100.0, 100.0], "p80_mm": [1.0, 1.1, 0.9]}
    m = compute_metrics(tr, 0.5, 0.3, 200.0, 1.0)
    assert m["mean_throughput_tph"] == pytest.approx(11.0)
    assert m["violation_time_h"] == pytest.approx(0.5)
    assert m["max_violation"]["filling"] == pytest.approx(0.02)
    assert m["max_violation"]["p80_mm"] == pytest.approx(0.1)
    assert m["feed_movement_tph"] == pytest.approx(3.0)
    assert m["p80_rms_deviation_mm"] == pytest.approx(np.sqrt(0.02 / 3))


@pytest.mark.slow
def test_closed_loop_mpc_meets_every_constraint_where_pi_does_not(small):
    m, _ = small
    study = run_study(m, Scenario(**SMALL_SCENARIO))
    mpc, pi = study["metrics"]["MPC+EKF"], study["metrics"]["PI"]
    assert mpc["solver_failures"] == 0
    assert mpc["violation_time_h"] == 0.0
    assert all(v == 0.0 for v in mpc["max_violation"].values())
    # the PI on weight lets the filling and the P80 run over as the lighter hard ore builds
    # up (so these limits are within reach here)
    assert pi["max_violation"]["filling"] > 0.01
    assert pi["max_violation"]["p80_mm"] > 0.01
    # every MPC step converged
    assert mpc["held_moves"] == 0 and mpc["unconverged_applied"] == 0
    assert study["solve_time_s"]["median"] > 0
    tr = study["trends"]["MPC+EKF"]
    # the estimator tracks the unmeasured share to within a few per cent at the end
    assert abs(tr["share_hat"][-1] - tr["share"][-1]) < 0.05


def test_closed_loop_blend_control_follows_the_availability_bound(small):
    m, _ = small
    sc = Scenario(**{**SMALL_SCENARIO, "mode": "availability", "hours": 1.0, "share_max": 0.6})
    study = run_study(m, sc, controllers=("mpc",))
    tr = study["trends"]["MPC+EKF"]
    assert study["metrics"]["MPC+EKF"]["solver_failures"] == 0
    share, lower = np.array(tr["share"]), np.array(tr["share_lower"])
    # the share recorded at t_k+1 was chosen at t_k against the availability at t_k
    assert np.all(share[1:] >= lower[:-1] - 1e-6)   # never more soft ore than there is
    assert np.all(share <= 0.6 + 1e-6)


def test_closed_loop_with_the_moving_horizon_estimator(small):
    m, _ = small
    sc = Scenario(**{**SMALL_SCENARIO, "hours": 1.0})
    study = run_study(m, sc, controllers=("mpc",), estimator="mhe", mhe_horizon=4)
    assert set(study["metrics"]) == {"MPC+MHE"} and study["estimator"] == "mhe"
    metrics = study["metrics"]["MPC+MHE"]
    assert metrics["solver_failures"] == 0
    assert metrics["violation_time_h"] == 0.0
    tr = study["trends"]["MPC+MHE"]
    assert abs(tr["share_hat"][-1] - tr["share"][-1]) < 0.05
    assert study["estimator_time_s"]["median"] > 0
    with pytest.raises(InputError, match="estimator"):
        run_study(m, sc, controllers=("mpc",), estimator="ukf")


def test_pi_meeting_limits_is_backed_off_until_no_violation_and_mpc_beats_it(small):
    """The fair baseline: the PI's weight set-point backed off (bisection) until its run
    meets every limit; the MPC must give more throughput at zero violation."""
    m, _ = small
    study = run_study(m, Scenario(**SMALL_SCENARIO))
    metrics = study["metrics"]
    plain, fair, mpc = metrics["PI"], metrics["PI meeting limits"], metrics["MPC+EKF"]
    assert not plain["meets_limits"] and plain["violation_time_h"] > 0
    assert fair["meets_limits"] and fair["violation_time_h"] == 0.0
    assert mpc["meets_limits"]
    search = study["pi_search"]
    tried = {t["backoff_filling"]: t["meets_limits"] for t in search["tried"]}
    best = search["backoff_filling"]
    assert best > SMALL_SCENARIO.get("pi_backoff_filling", 0.01) and tried[best]
    # bisection: a back-off just below the chosen one (within 0.0025) violates a limit
    assert any(not ok and best - 0.0025 <= b < best for b, ok in tried.items())
    assert study["pi_meeting_limits"]["setpoint_t"] < study["pi"]["setpoint_t"]
    assert mpc["mean_throughput_tph"] > fair["mean_throughput_tph"]


@pytest.mark.parametrize("limit", ["filling", "power", "product", "rate"])
def test_each_limit_binds_and_holds(small, limit):
    """Each limit set just beyond the current operating point is the active one: the
    economic MPC drives the prediction onto it and not past it (so a wrong sign or scale in
    any constraint fails here)."""
    m, ss = small
    settings = dict(horizon_min=30, feed_max_tph=80, feed_step_tph=10, max_filling=0.6,
                    product_size_mm=None)
    if limit == "filling":
        settings["max_filling"] = ss.filling + 0.01
    elif limit == "power":
        settings["max_power_kw"] = ss.power_kw + 0.3      # power rises slowly with load here
    elif limit == "product":
        settings["product_size_mm"] = ss.p80_mm() * 1.05
    else:
        settings.update(feed_step_tph=1.0, move_weight=0.0)
    s = MPCSettings(**settings)
    r = FeedRateMPC(m, s, reference=ss).step(ss.x, 0.0, (40.0, 0.15))
    assert r.success and not r.soft_violation
    p = r.predicted
    if limit == "filling":
        assert max(p["filling"]) == pytest.approx(s.max_filling, abs=1e-5)
    elif limit == "power":
        assert max(p["power_kw"]) == pytest.approx(s.max_power_kw, abs=1e-3)
        assert max(p["filling"]) < 0.6 - 0.01
    elif limit == "product":
        assert min(p["passing"]) == pytest.approx(0.8, abs=1e-5)
        assert max(p["filling"]) < 0.6 - 0.01
    else:
        moves = np.diff([40.0] + p["feed_tph"])
        assert moves[0] == pytest.approx(1.0, abs=1e-6)
        assert np.max(np.abs(moves)) <= 1.0 + 1e-6


def test_the_pi_search_reuses_the_pi_baseline_run_it_would_repeat(small, monkeypatch):
    """The back-off search starts at the scenario's back-off, the PI baseline's own: that
    trial is the baseline run (same set-point, gains, noise draw), taken over, not rerun;
    the search's outcome is the same as with the rerun."""
    from ocp.closed_loop import ClosedLoop

    m, _ = small
    sc = Scenario(**SMALL_SCENARIO)
    calls = []
    original = ClosedLoop.run

    def counted(self, controller="mpc", *args, **kwargs):
        calls.append((controller, kwargs.get("pi_backoff")))
        return original(self, controller, *args, **kwargs)

    monkeypatch.setattr(ClosedLoop, "run", counted)
    study = run_study(m, sc, controllers=("pi", "pi_meeting_limits"))
    first = study["pi_search"]["tried"][0]
    assert first["backoff_filling"] == sc.pi_backoff_filling
    assert ("pi", sc.pi_backoff_filling) not in calls          # not rerun
    assert first["mean_throughput_tph"] == study["metrics"]["PI"]["mean_throughput_tph"]
    loop = ClosedLoop(m, sc)
    rerun = loop.run("pi", pi_backoff=sc.pi_backoff_filling)
    assert rerun.metrics["mean_throughput_tph"] == first["mean_throughput_tph"]
    assert study["metrics"]["PI"]["meets_limits"] == first["meets_limits"]
