"""The Newton steady path (issue 24, item 1; gtmms_casadi.steady_newton): the default of
SteadyStateSolver.solve, the same answer as IPOPT, the fallback to IPOPT said in ``method``,
and a mill that cannot reach a steady state still refused in the mill's terms."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from gtmms_casadi import steady_newton, steady_state
from gtmms_casadi.config import load_config, parse_config
from gtmms_casadi.errors import InputError, SolverError
from gtmms_casadi.mill import MillModel
from gtmms_casadi.steady_state import SteadyStateSolver
from reference_configs import small_mill


def _w(ss) -> np.ndarray:
    return np.concatenate([ss.x, ss.z])


def _same_state(a, b, rel=1e-8):
    """Two steady states agree to solver tolerance: every hold-up and aggregate to ``rel``
    of itself, or of 1e-6 of the feed rate for the (near) empty classes."""
    floor = 1e-6 * max(a.feed_rate_tph, 1.0)
    wa, wb = _w(a), _w(b)
    return float(np.max(np.abs(wa - wb) / np.maximum(np.abs(wb), floor))) <= rel


@pytest.fixture(scope="module")
def small():
    model = MillModel(parse_config(small_mill()))
    return model, SteadyStateSolver(model), SteadyStateSolver(model, method="ipopt")


@pytest.mark.parametrize("path", ["examples/lkab_ka2_blend_fitted.toml",
                                  "examples/ball_mill_cyclone.toml"])
def test_newton_and_ipopt_agree_on_bundled_examples(path):
    model = MillModel(load_config(path))
    newton = SteadyStateSolver(model).solve()
    ipopt = SteadyStateSolver(model, method="ipopt").solve()
    assert newton.method == "newton from the cold start" and newton.solver_name == "newton"
    assert ipopt.method == "cold start" and ipopt.solver_name == "ipopt"
    assert newton.accepted_by == ipopt.accepted_by == "Solve_Succeeded"
    assert newton.residual <= steady_newton.NEWTON_TOL
    assert _same_state(newton, ipopt)
    assert newton.p80_mm() == pytest.approx(ipopt.p80_mm(), rel=1e-9)
    assert newton.report()["solver"]["name"] == "newton"


def test_newton_is_the_default_and_warm_starts(small):
    model, solver, ipopt = small
    assert solver.method == "newton" and solver._solver is None   # no IPOPT built
    cold = solver.solve()
    u = model.inputs(feed_rate=1.05 * cold.feed_rate_tph)
    warm = solver.solve(u, guess=cold)
    assert warm.method == "newton from the warm start"
    assert _same_state(warm, ipopt.solve(u))
    assert solver._solver is None        # still no IPOPT: nothing needed it


def test_ipopt_options_mean_ipopt_and_a_bad_method_is_an_input_error(small):
    model = small[0]
    assert SteadyStateSolver(model, {"ipopt.max_iter": 50}).method == "ipopt"
    with pytest.raises(InputError, match=r"steady-state method: 'broyden' is not one of "
                                         r"newton, ipopt"):
        SteadyStateSolver(model, method="broyden")


def test_a_newton_failure_falls_back_to_ipopt_and_says_so(small, monkeypatch):
    model, solver, ipopt = small
    real = steady_newton.newton_solve
    monkeypatch.setattr(steady_state, "newton_solve",
                        lambda *a, **k: real(*a, **{**k, "max_iterations": 1}))
    ss = solver.solve()
    assert ss.solver_name == "ipopt" and ss.accepted_by == "Solve_Succeeded"
    assert ss.method.startswith("ipopt from the cold start (newton failed: 1 iterations, "
                                "max scaled residual ")
    assert ss.method.endswith(" after 1 iterations)")
    assert ss.report()["solver"]["method"] == ss.method and ss.newton_iterations == 1
    assert _same_state(ss, ipopt.solve())


def test_a_start_newton_cannot_use_falls_back(small):
    """From a mill holding 1 % of its steady-state load, Newton's first step is no descent
    (its line search stalls); IPOPT from the same start answers, and ``method`` says so."""
    model, solver, ipopt = small
    ref = ipopt.solve()
    ss = solver.solve(guess=0.01 * ref.x)
    assert ss.method.startswith("ipopt from the warm start (newton failed: ")
    assert _same_state(ss, ref, rel=1e-7)


def test_an_overloaded_mill_is_refused_in_the_mills_terms(small):
    model, solver, _ = small
    with pytest.raises(SolverError, match=r"^no steady state at 200 t/h.*overload"):
        solver.solve(model.inputs(feed_rate=200.0))


def test_a_newton_point_beyond_the_filling_cap_is_not_an_answer(small):
    model, solver, _ = small
    ss = solver.solve()
    w = _w(ss)
    assert solver._beyond_caps(w, ss.u) == ""
    fuller = w.copy()
    fuller[:solver.nx] *= 3.0
    assert solver._beyond_caps(fuller, ss.u).startswith("at charge filling J = ")


def test_buffered_function_matches_the_plain_call():
    x = ca.SX.sym("x", 3)
    lower = ca.tril(ca.mtimes(x, x.T))        # structurally sparse output
    fn = ca.Function("f", [x], [ca.vertcat(x, 2 * x), lower])
    buffered = steady_newton.BufferedFunction(fn)
    v = np.array([1.0, 2.0, 3.0])
    a, b = buffered(v)
    assert np.array_equal(a, np.array(fn(v)[0]).ravel())
    assert np.array_equal(buffered.dense(b, 1), np.array(fn(v)[1]))
    a2, _ = buffered(2 * v)                   # the outputs are copies, not the buffers
    assert np.array_equal(a, np.array(fn(v)[0]).ravel()) and a2[0] == 2.0


def test_one_solver_shared_by_threads_gives_each_its_own_answer(small):
    """The buffered evaluations are shared by every solve of a solver (a sweep worker with
    several threads shares its cached solvers): calls are serialised, answers not mixed."""
    from concurrent.futures import ThreadPoolExecutor

    model, solver, ipopt = small
    feeds = [30.0, 34.0, 38.0, 32.0, 36.0, 31.0]
    with ThreadPoolExecutor(max_workers=3) as pool:
        got = list(pool.map(lambda f: solver.solve(model.inputs(feed_rate=f)), feeds))
    for f, ss in zip(feeds, got):
        assert ss.feed_rate_tph == f
        assert _same_state(ss, ipopt.solve(model.inputs(feed_rate=f)))
