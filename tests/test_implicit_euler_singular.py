"""A singular Newton matrix in an implicit-Euler step (the shared core of the condensed MPC's
prediction and the MHE) is a SolverError in the mill's terms, which the controllers already
turn into a held move or a flagged estimate; before, SuperLU's RuntimeError ("Factor is
exactly singular") escaped as a traceback (the online controller fed an implausible
measurement)."""

import numpy as np
import pytest
from reference_configs import small_mill

from estimation.implicit_euler import ImplicitEulerStep
from estimation.kalman import share_inputs
from gtmms_casadi.config import parse_config
from gtmms_casadi.errors import SolverError
from gtmms_casadi.mill import MillModel
from gtmms_casadi.steady_state import SteadyStateSolver


def test_singular_newton_matrix_is_a_solver_error():
    m = MillModel(parse_config(small_mill()))
    u_of = share_inputs(m, "hard")
    p = m.parameter_values()
    ss = SteadyStateSolver(m).solve(np.array(u_of(40.0, 0.15).full()).ravel())
    z = np.asarray(m.aggregates(ss.x, np.array(u_of(40.0, 0.15).full()).ravel(), p)).ravel()
    step = ImplicitEulerStep(m, p, lambda v: u_of(v[0], v[1]), 2, np.maximum(ss.x, 1.0),
                             np.maximum(np.abs(z), 1.0), 5.0 / 60.0, newton_tol=1e-9,
                             newton_max_iter=20, who="condensed MPC")
    xp = ss.x / np.maximum(ss.x, 1.0)
    v = np.array([40.0, 0.15])
    w0 = step.initial_w(xp, v)
    assert step.solve(w0, xp, v).residual <= 1e-9          # the healthy step converges

    class Zero:                                              # every entry of dG/dw zero
        def __call__(self, *args):
            step._A.data[:] = 0.0
            step._G[:] = 1.0

    step._jg = Zero()
    with pytest.raises(SolverError, match="condensed MPC: the Newton matrix .* is singular") \
            as err:
        step.solve(w0, xp, v)
    assert err.value.status == "newton_failed"
