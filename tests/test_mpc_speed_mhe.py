"""MHE cost per sample (issue 21 item 3, brief U item 4): a trial window's implicit-Euler steps
start Newton from the factorised Jacobians of the window they are linearised about
(``MHEOptions.jacobian_reuse``) and the sensitivities accept an LU within
``sensitivity_tol`` of the solution: fewer Jacobians per update, the same estimates to well
inside their noise, every update converged as before."""

import numpy as np
import pytest
from reference_configs import small_mill

from estimation.kalman import measurement_function, share_inputs
from estimation.mhe import MHEOptions, MovingHorizonEstimator
from gtmms_casadi.config import parse_config
from gtmms_casadi.errors import InputError
from gtmms_casadi.mill import MillModel
from gtmms_casadi.simulation import Simulator
from gtmms_casadi.steady_state import SteadyStateSolver

DT = 5.0 / 60.0
PLANNED = 0.15
SIGMAS = {"power_kw": 2.0, "weight_t": 0.2, "p80_mm": 0.05}
#: the estimator before the reuse (benchmarks/bench_mhe.py --mhe-options)
BEFORE = {"jacobian_reuse": None, "sensitivity_tol": 1e-4}


@pytest.fixture(scope="module")
def setup():
    m = MillModel(parse_config(small_mill()))
    u_of = share_inputs(m, "hard")
    ss = SteadyStateSolver(m).solve(np.array(u_of(40.0, PLANNED).full()).ravel())
    p = m.parameter_values()
    sim = Simulator(m, {"abstol": 1e-8, "reltol": 1e-8})
    h = measurement_function(m, p)
    rng = np.random.default_rng(5)
    x, ys, feeds = ss.x.copy(), [], []
    for k in range(16):               # share steps to 0.27 at 0.5 h; feed square-waved
        feed = 40.0 * (1.05 if (k // 4) % 2 == 0 else 0.95)
        u = np.array(u_of(feed, PLANNED if k < 6 else 0.27).full()).ravel()
        x, _ = sim.step(x, u, p, DT)
        y = np.array(h(x, u).full()).ravel()
        ys.append(y + np.array([SIGMAS[k] for k in SIGMAS]) * rng.standard_normal(3))
        feeds.append(feed)
    return m, ss, ys, feeds


def _run(setup, options):
    m, ss, ys, feeds = setup
    mhe = MovingHorizonEstimator(m, ss.x, 0.0, DT, horizon_samples=6, component="hard",
                                 sigmas=SIGMAS, options=options)
    j0 = mhe.stepper.stats["jacobians"]
    steps = [mhe.step(y, F, PLANNED) for y, F in zip(ys, feeds)]
    return steps, mhe.stepper.stats["jacobians"] - j0


def test_mhe_reuse_gives_the_same_estimates_with_fewer_jacobians(setup):
    m = setup[0]
    now, jac_now = _run(setup, {})
    before, jac_before = _run(setup, BEFORE)
    assert jac_now < 0.8 * jac_before
    L = m.layout
    for a, b in zip(now, before):
        assert a.outcome.status == b.outcome.status
        assert a.extra["success"] and b.extra["success"]
        # the same estimate to far inside its noise (share sigma ~0.01, weight 0.2 t)
        assert a.d == pytest.approx(b.d, abs=1e-3)
        assert L.holdup_array(a.x).sum() == pytest.approx(L.holdup_array(b.x).sum(),
                                                          abs=0.01)


def test_mhe_reuse_options_are_checked():
    assert MHEOptions().jacobian_reuse is not None
    with pytest.raises(InputError, match="jacobian_reuse"):
        MHEOptions(jacobian_reuse=0.0)
    with pytest.raises(InputError, match="sensitivity_tol"):
        MHEOptions(sensitivity_tol=-1.0)
