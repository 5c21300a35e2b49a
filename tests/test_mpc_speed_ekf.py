"""The EKF's state Jacobian from the model's structured DAE Jacobian (issue 21 item 3, brief U
(a)): A = Jx - Jz Az^-1 Ax and B_d equal the AD Jacobian of the substituted ODE it replaces,
with and without the hardness state, at a steady state and away from it."""

import casadi as ca
import numpy as np
import pytest
from reference_configs import small_mill

from estimation.inputs import with_hardness
from estimation.kalman import ExtendedKalmanFilter, share_inputs
from gtmms_casadi.config import parse_config
from gtmms_casadi.mill import MillModel
from gtmms_casadi.steady_state import SteadyStateSolver

DT = 5.0 / 60.0


@pytest.fixture(scope="module")
def setup():
    m = MillModel(parse_config(small_mill()))
    u_of = share_inputs(m, "hard")
    ss = SteadyStateSolver(m).solve(np.array(u_of(40.0, 0.15).full()).ravel())
    return m, ss


def _ad_reference(ekf, x, feed, share):
    """df/dx and df/dd by CasADi AD of MillModel.ode (the former EKF's Jacobian)."""
    m = ekf.model
    xs = ca.SX.sym("x", ekf.nx)
    sh, hs = ca.SX.sym("s"), ca.SX.sym("h")
    ph = with_hardness(ekf.p, ekf.hardness_index, hs)
    f = m.ode(xs, ekf._u4(feed, sh, ekf.speed, ekf.water_ratio), ph)
    dist = ca.vertcat(sh, hs) if ekf.estimates_hardness else sh
    fn = ca.Function("ref", [xs, sh, hs], [ca.jacobian(f, xs), ca.jacobian(f, dist)])
    return (np.array(v.full()) for v in fn(x, share, ekf.hardness))


@pytest.mark.parametrize("hardness_noise", [0.0, 0.02])
def test_ekf_state_jacobian_equals_ad_of_the_ode(setup, hardness_noise):
    m, ss = setup
    ekf = ExtendedKalmanFilter(m, ss.x, 0.0, DT, component="hard",
                               hardness_noise=hardness_noise)
    ekf.hardness = 1.07
    rng = np.random.default_rng(3)
    for x in (ss.x, ss.x * (1.0 + 0.2 * rng.standard_normal(ss.x.size))):
        x = np.maximum(x, 0.0)
        A, Bd = ekf._state_jacobians(x, 43.0, 0.22)
        A_ref, B_ref = _ad_reference(ekf, x, 43.0, 0.22)
        assert A.shape == (ekf.nx, ekf.nx)
        assert np.max(np.abs(A - A_ref)) <= 1e-9 * max(1.0, np.max(np.abs(A_ref)))
        assert np.max(np.abs(Bd - B_ref)) <= 1e-9 * max(1.0, np.max(np.abs(B_ref)))
        assert np.max(np.abs(A_ref)) > 0.0


def test_ekf_update_uses_the_measurement_jacobian_only(setup, monkeypatch):
    """update() does not evaluate the state Jacobian (the prediction's alone)."""
    m, ss = setup
    ekf = ExtendedKalmanFilter(m, ss.x, 0.0, DT, component="hard")
    y = ekf.measure(ss.x, 40.0, 0.15)

    def boom(*a, **k):
        raise AssertionError("state Jacobian evaluated in update()")

    monkeypatch.setattr(ekf, "_state_jacobians", boom)
    innovation, _ = ekf.update(y, 40.0, 0.15)
    assert np.max(np.abs(innovation)) < 1e-6


def test_ekf_shares_a_given_simulator_of_its_model(setup):
    from gtmms_casadi.errors import InputError
    from gtmms_casadi.simulation import Simulator

    m, ss = setup
    sim = Simulator(m, {"abstol": 1e-7, "reltol": 1e-7})
    ekf = ExtendedKalmanFilter(m, ss.x, 0.0, DT, component="hard", simulator=sim)
    assert ekf.simulator is sim
    with pytest.raises(InputError, match="simulator"):
        ExtendedKalmanFilter(m, ss.x, 0.0, DT, component="hard", simulator=sim,
                             integrator_options={"abstol": 1e-8})
    other = MillModel(parse_config(small_mill()))
    with pytest.raises(InputError, match="simulator"):
        ExtendedKalmanFilter(m, ss.x, 0.0, DT, component="hard",
                             simulator=Simulator(other))
