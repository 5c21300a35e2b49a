"""Every control step accounted for (issue 21, items 1-2): one status vocabulary
(estimation.outcome) for every MPC and estimator step, recorded by the closed loop, counted in
its metrics, shown by ``gtmms mpc`` (exit 3 on a held move, a warning on unconverged steps
applied)."""

import json

import numpy as np
import pytest

from estimation.outcome import STATUSES, StepOutcome, from_ipopt
from gtmms_casadi.cli import main
from gtmms_casadi.config import parse_config
from gtmms_casadi.errors import SolverError
from gtmms_casadi.mill import MillModel
from gtmms_casadi.steady_state import SteadyStateSolver
from ocp.closed_loop import ClosedLoop, Scenario, _ipopt_settings
from ocp.mpc import MPCSettings
from ocp.multistage import MultiStageMPC
from estimation.toml_writer import dump_toml
from reference_configs import small_mill

SCENARIO = dict(name="small_steps", hours=0.5, sample_min=5, horizon_min=30,
                share_start=0.15, share_end=0.30, ramp_start_h=0.1, ramp_end_h=0.5,
                feed0_tph=40, feed_min_tph=5, feed_max_tph=80, feed_step_tph=4,
                max_filling=0.5, p80_max_mm=8.0, mpc_backoff_filling=0.01,
                sigmas={"power_kw": 2.0, "weight_t": 0.2, "p80_mm": 0.1})


@pytest.fixture(scope="module")
def small():
    m = MillModel(parse_config(small_mill()))
    return m, SteadyStateSolver(m).solve()


def test_the_vocabulary_is_closed_and_maps_ipopt():
    with pytest.raises(ValueError, match="status"):
        StepOutcome("Solve_Succeeded", 3, 0.1, True)
    assert from_ipopt("Maximum_Iterations_Exceeded", False) == "iteration_limit"
    assert from_ipopt("Maximum_WallTime_Exceeded", False) == "deadline"
    assert from_ipopt("Solved_To_Acceptable_Level", False) == "solver_failed"
    assert from_ipopt("Infeasible_Problem_Detected", False) == "solver_failed"
    assert from_ipopt("Solve_Succeeded", True) == "converged"


def test_a_multistage_qp_failure_is_qp_failed_and_not_applied(small, monkeypatch):
    """The multi-stage SQP used to return success=True, status "QP_failed" (its copy of the
    SQP loop lacked the nominal one's QP-failure test)."""
    m, ss = small
    s = MPCSettings(horizon_min=30, feed_max_tph=80, feed_step_tph=5, max_filling=0.5,
                    product_size_mm=None)
    ms = MultiStageMPC(m, s, reference=ss, share_offsets=(-0.04, 0.0, 0.04),
                       options={"accept_unconverged": True})

    def failing(*args, **kw):
        raise SolverError("multi-stage MPC: the QP solver qpoases failed (test)", "QP_failed",
                          {})

    monkeypatch.setattr(ms, "_qp_solve", failing)
    r = ms.step(ss.x, 0.0, (40.0, 0.15), raise_on_failure=False)
    assert r.success is False
    assert r.outcome.status == "qp_failed" and not r.outcome.applied
    with pytest.raises(SolverError, match="QP"):
        ms.step(ss.x, 0.0, (40.0, 0.15))


def _loop(m, **options):
    loop = ClosedLoop(m, Scenario(**SCENARIO), mpc_options=options)
    return loop.run("mpc")


def test_a_deadline_that_cuts_every_step_is_counted_and_held(small):
    """time_limit_s far below one SQP iteration: every step that did not converge in its
    first QP is cut - a deadline overrun, held by default (the feed stays where it was)."""
    m, _ = small
    res = _loop(m, time_limit_s=1e-9)
    st = [r["status"] for r in res.steps]
    assert len(st) == 6 and set(st) <= set(STATUSES)
    cut = st.count("deadline")
    assert cut >= 4                                  # the cold first step among them
    assert res.metrics["deadline_overruns"] == cut
    assert res.metrics["held_moves"] == cut and res.metrics["unconverged_applied"] == 0
    assert all(r["held"] for r in res.steps if r["status"] == "deadline")
    feed = np.asarray(res.trends["feed_tph"])
    for k, r in enumerate(res.steps):
        if r["held"]:                                # the move in force is kept
            assert feed[k + 1] == feed[k]
    assert len(res.failures) == cut
    # allowed: applied, and counted as unconverged
    res = _loop(m, time_limit_s=1e-9, accept_unconverged=True)
    cut = res.metrics["deadline_overruns"]
    assert cut >= 4 and res.metrics["unconverged_applied"] == cut
    assert res.metrics["held_moves"] == 0 and res.failures == []


def test_an_iteration_limit_is_counted(small):
    m, _ = small
    res = _loop(m, max_iter=1)
    n = res.metrics["step_status_counts"].get("iteration_limit", 0)
    assert n >= 4 and res.metrics["held_moves"] == n
    assert res.metrics["iterations"]["max"] == 1
    assert all(r["estimator"]["status"] == "converged" for r in res.steps[1:])   # the EKF


def test_a_real_time_iteration_is_applied_and_counted_unconverged(small):
    m, _ = small
    loop = ClosedLoop(m, Scenario(**SCENARIO))
    res = loop.run("mpc", loop.build_mpc(controller="condensed-rti"))
    st = [r["status"] for r in res.steps]
    assert set(st) <= {"rti_step", "converged"} and "rti_step" in st
    assert res.metrics["unconverged_applied"] == st.count("rti_step")
    assert res.metrics["held_moves"] == 0


def test_the_mhe_reports_its_outcome(small):
    from estimation.mhe import MovingHorizonEstimator

    m, ss = small
    mhe = MovingHorizonEstimator(m, ss.x, 0.0, 5 / 60, horizon_samples=2, component="hard",
                                 options={"max_iter": 1})
    y = mhe.measure(ss.x, 40.0, 0.15) * np.array([1.05, 1.03, 1.02])
    es = mhe.step(y, 40.0, 0.15)
    assert es.outcome.status in ("iteration_limit", "converged")
    assert es.outcome.applied and es.outcome.iterations <= 1


@pytest.fixture
def files(tmp_path):
    config = tmp_path / "small.toml"
    config.write_text(dump_toml(small_mill()))
    scenario = tmp_path / "scenario.json"
    scenario.write_text(json.dumps({**SCENARIO, "hours": 0.25}))
    return config, scenario, tmp_path / "mpc.json"


def test_gtmms_mpc_exits_3_on_held_moves_and_warns_on_unconverged_ones(files, capsys):
    config, scenario, out = files
    args = ["mpc", str(config), "--scenario", str(scenario), "--baselines", "none",
            "--json", str(out), "--deadline-s", "1e-9"]
    assert main(args) == 3
    err = capsys.readouterr().err
    assert "move(s) held" in err
    study = json.loads(out.read_text())
    m = study["metrics"]["MPC+EKF"]
    assert m["held_moves"] == m["deadline_overruns"] >= 2
    assert [r["held"] for r in study["steps"]["MPC+EKF"]].count(True) == m["held_moves"]
    assert study["mpc"]["options"]["time_limit_s"] == 1e-9
    assert main(args + ["--apply-unconverged"]) == 0
    captured = capsys.readouterr()
    assert "gtmms: warning: unconverged steps were applied" in captured.err
    assert "deadline" in captured.err
    assert "| steps unconverged applied | moves held | deadline overruns |" in captured.out


@pytest.mark.parametrize("value", ["0", "-1", "nan", "inf"])
def test_gtmms_mpc_refuses_a_bad_deadline(files, capsys, value):
    config, scenario, out = files
    rc = main(["mpc", str(config), "--scenario", str(scenario), "--json", str(out),
               f"--deadline-s={value}"])
    assert rc == 2
    assert "--deadline-s" in capsys.readouterr().err
    assert not out.exists()


def test_the_ipopt_controller_takes_the_deadline_and_refuses_unconverged_moves():
    from gtmms_casadi.errors import InputError

    s = _ipopt_settings({"time_limit_s": 2.5}, {})
    assert s["ipopt_options"]["ipopt.max_wall_time"] == 2.5
    assert _ipopt_settings({"accept_unconverged": False}, {}) == {}
    with pytest.raises(InputError, match="accept_unconverged"):
        _ipopt_settings({"accept_unconverged": True}, {})
    with pytest.raises(InputError, match="max_iter"):
        _ipopt_settings({"max_iter": 3}, {})
