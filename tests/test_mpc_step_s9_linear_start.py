"""Step time of the condensed MPC (issue 21, item 3): the linearised first QP
(``CondensedOptions.linear_start``).  The previous sample's prediction, linearised to the new
state and disturbance estimates and moves (:meth:`HorizonPredictor.linearised`), is a first
order prediction; the SQP that starts from its QP's moves converges by the same rule to the
same merit with fewer SQP iterations and residuals."""

import numpy as np
import pytest
from reference_configs import small_mill

from gtmms_casadi.config import parse_config
from gtmms_casadi.errors import InputError
from gtmms_casadi.mill import MillModel
from gtmms_casadi.steady_state import SteadyStateSolver
from ocp.closed_loop import ClosedLoop, Scenario
from ocp.condensed import CondensedMPC, CondensedOptions
from ocp.mpc import MPCSettings

SETTINGS = {"horizon_min": 30, "feed_max_tph": 80, "feed_step_tph": 5, "max_filling": 0.5,
            "product_size_mm": 8.0, "substeps": 2}
# the closed loop of tests/test_condensed_mpc.py (the P80 limit binds)
SCENARIO = {"name": "small_ramp", "hours": 0.5, "sample_min": 5, "horizon_min": 30,
            "share_start": 0.15, "share_end": 0.20, "ramp_start_h": 0.1, "ramp_end_h": 0.5,
            "feed0_tph": 40, "feed_min_tph": 5, "feed_max_tph": 80, "feed_step_tph": 4,
            "max_filling": 0.5, "p80_max_mm": 5.6, "mpc_backoff_filling": 0.01,
            "mpc_backoff_p80_passing": 0.0,
            "sigmas": {"power_kw": 0.5, "weight_t": 0.05, "p80_mm": 0.01}}


@pytest.fixture(scope="module")
def small():
    m = MillModel(parse_config(small_mill()))
    return m, SteadyStateSolver(m).solve()


def test_linearised_prediction_is_first_order(small):
    m, ss = small
    # LUs at the steps' solutions (exact_sensitivities): the tangents are then exact to
    # first order
    pr = CondensedMPC(m, MPCSettings(**SETTINGS), reference=ss,
                      options={"exact_sensitivities": True}).predictor
    N, M = pr.N, pr.M
    feed = np.linspace(41.0, 44.0, N)
    prev = pr.run(ss.x, feed, 0.17)
    # one sample later: the state the prediction reached, corrected by an "estimate"
    x1 = prev.w[M - 1, :pr.nx] * pr.xsc
    direction = np.where(np.arange(pr.nx) % 2 == 0, 1.0, -1.0) * x1
    shifted = np.concatenate([feed[1:], feed[-1:]])
    errors, changes = [], []
    for eps in (0.02, 0.01):
        x0 = x1 + eps * direction
        plan = pr.plan(shifted + 50 * eps, 0.17 + eps)
        lin = pr.linearised(prev, x0, plan)
        true = pr.run(x0, None, None, plan=plan)
        scale = np.max(np.abs(true.y), axis=0)
        # the samples the previous prediction covers (the last one is its last sample's
        # step repeated: a linearisation about a step from another state)
        errors.append(np.max(np.abs(lin.y - true.y)[:N - 1] / scale))
        # the zeroth-order prediction: the previous one shifted by a sample
        changes.append(np.max(np.abs(prev.y[1:] - true.y[:N - 1]) / scale))
    # first order: much closer than the shifted prediction, the error quadratic in the change
    assert errors[0] < 0.1 * changes[0] and errors[1] < 0.1 * changes[1]
    assert errors[1] < 0.35 * errors[0]
    # the sensitivities are the previous ones shifted by a sample
    assert np.array_equal(lin.dy[:N - 1, :, :N - 1], prev.dy[1:, :, 1:])
    assert not np.any(lin.dy[:N - 1, :, N - 1])
    # without the steps' data (no sensitivities) there is nothing to linearise
    assert pr.linearised(pr.run(ss.x, feed, 0.17, sensitivities=False), x1, plan) is None


class _Recorder:
    """The closed loop's controller, recording each step's arguments."""

    def __init__(self, mpc):
        self.mpc, self.calls, self.model = mpc, [], mpc.model

    def step(self, x_hat, d_hat, u_prev, **kw):
        self.calls.append((np.array(x_hat, dtype=float), float(d_hat), tuple(u_prev), kw))
        return self.mpc.step(x_hat, d_hat, u_prev, **kw)

    def reset(self):
        self.mpc.reset()

    def describe(self):
        return self.mpc.describe()


def test_linear_start_converges_to_the_same_merit_with_less_work(small):
    m, _ = small
    loop = ClosedLoop(m, Scenario(**SCENARIO))
    rec = _Recorder(loop.build_mpc(controller="condensed",
                                   options={"linear_start": False}))
    loop.run("mpc", rec)
    out = {}
    for flag in (False, True):
        mpc = loop.build_mpc(controller="condensed", options={"linear_start": flag})
        stats0 = dict(mpc.predictor.stats)
        rows = []
        for x, d, u_prev, kw in rec.calls:
            r = mpc.step(x, d, u_prev, **kw)
            rows.append((r.outcome.status, r.iterations, r.feed_tph, r.objective,
                         mpc.last_info["linear_start_qps"]))
        out[flag] = rows, mpc.predictor.stats["residuals"] - stats0["residuals"]
    (old, res_old), (new, res_new) = out[False], out[True]
    assert [r[0] for r in old] == [r[0] for r in new] == ["converged"] * len(rec.calls)
    # the first step is cold (nothing to linearise), every later one starts from the QP
    assert [r[4] for r in new] == [0] + [1] * (len(rec.calls) - 1)
    assert all(r[4] == 0 for r in old)
    # the same merits to the convergence rule's tolerance (tol_decrease 1e-4), the first
    # moves within its move tolerance (tol_feed_tph 0.05 t/h)
    o = CondensedOptions()
    assert max(abs(a[3] - b[3]) for a, b in zip(old, new)) <= o.tol_decrease
    assert max(abs(a[2] - b[2]) for a, b in zip(old, new)) <= o.tol_feed_tph
    # less work: fewer SQP iterations (predictions) and residuals
    assert sum(r[1] for r in new) < sum(r[1] for r in old)
    assert res_new < res_old


def test_linear_start_option_is_checked():
    with pytest.raises(InputError, match="linear_start"):
        CondensedOptions(linear_start="yes")
