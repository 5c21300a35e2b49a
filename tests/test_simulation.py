"""The simulator: one integrator call per stretch of constant inputs, restarts only at input
changes, an empty-mill start without CVODES, the user's integrator options honoured."""

import numpy as np
import pytest
from reference_configs import small_mill

from gtmms_casadi.config import parse_config
from gtmms_casadi.errors import InputError, SolverError
from gtmms_casadi.mill import MillModel
from gtmms_casadi.simulation import InputProfile, Simulator, _stretches

TOL = {"abstol": 1e-10, "reltol": 1e-10}


@pytest.fixture(scope="module")
def model():
    return MillModel(parse_config(small_mill(feed__rate_tph=25.0)))


@pytest.fixture(scope="module")
def sim(model):
    return Simulator(model, TOL)


def rel(a, b) -> float:
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))) / np.max(np.abs(b)))


def test_one_call_grid_equals_interval_by_interval_steps(model, sim):
    t = np.linspace(0.0, 2.0, 9)
    res = sim.run(t)
    u, p = model.inputs(), model.parameter_values()
    x = model.initial_state()
    stepped = [x]
    for a, b in zip(t[:-1], t[1:]):
        x, _ = sim.step(x, u, p, b - a)
        stepped.append(x)
    assert rel(res.x, np.array(stepped)) < 1e-7
    assert res.holdup_t()[-1] > 1.0   # the mill filled from empty


def test_start_from_empty_does_not_build_cvodes(model):
    fresh = Simulator(model)
    res = fresh.run(hours=1.0, points=5)
    assert fresh._cvodes is None
    assert fresh.short_starts == 0
    assert np.all(np.diff(res.holdup_t()) > 0)
    assert res.mass_balance_error() < 1e-8


def test_mass_balance_of_start_up_with_default_tolerances(model):
    res = Simulator(model).run(hours=6.0, points=121)
    assert res.mass_balance_error() < 1e-8
    assert np.all(res.x >= 0.0)


def test_input_change_mid_interval_restarts_at_the_exact_time(model, sim):
    p = model.parameter_values()
    change = 0.37   # between the output times 0.25 and 0.5
    prof = InputProfile(model, steps=[(change, {"feed_rate": 35.0})])
    t = np.linspace(0.0, 1.0, 5)
    res = sim.run(t, inputs=prof)
    np.testing.assert_allclose(res.feed_rate_tph, [25.0, 25.0, 35.0, 35.0, 35.0])
    # the same simulation in two runs that meet at the change
    first = sim.run([0.0, 0.25, change], inputs=prof.at(0.0))
    second = sim.run([change, 0.5, 0.75, 1.0], inputs=prof.at(change), x0=first.final_state,
                     p=p)
    assert rel(res.x[1], first.x[1]) < 1e-9
    assert rel(res.x[2:], second.x[1:]) < 1e-8
    # the change taken at a grid time instead gives a clearly different trajectory
    late = sim.run(t, inputs=InputProfile(model, steps=[(0.5, {"feed_rate": 35.0})]))
    assert rel(late.x[2], res.x[2]) > 1e-4
    assert res.mass_balance_error() < 1e-8


def test_stretches_split_only_at_changes():
    t = np.linspace(0.0, 1.0, 5)
    parts = list(_stretches(t, [0.37, 0.75, 2.0]))
    assert [list(times) for times, _ in parts] == [[0.0, 0.25, 0.37], [0.37, 0.5, 0.75],
                                                    [0.75, 1.0]]
    assert [list(out) for _, out in parts] == [[True, False], [True, True], [True]]
    # a change within rounding of an output time is taken at that time
    parts = list(_stretches(t, [0.5 + 1e-14]))
    assert [list(times) for times, _ in parts] == [[0.0, 0.25, 0.5], [0.5, 0.75, 1.0]]


def test_step_from_a_loaded_mill_matches_run(model, sim):
    start = sim.run(hours=1.0, points=2).final_state
    u, p = model.inputs(feed_rate=30.0), model.parameter_values()
    x, q = sim.step(start, u, p, 0.25)
    res = sim.run([0.0, 0.25], inputs=u, x0=start, p=p)
    assert rel(x, res.final_state) < 1e-12
    np.testing.assert_allclose(q, res.cumulative_product_t[-1], rtol=1e-12)
    assert np.all(q > 0)


def test_user_options_reach_the_integrator(model, sim):
    with pytest.raises(InputError, match="'no_such_option'"):
        Simulator(model, {"no_such_option": 1})
    with pytest.raises(InputError, match="linear_solver.*'nosuch'"):
        Simulator(model, {"linear_solver": "nosuch"})
    with pytest.raises(InputError, match="abstol"):
        Simulator(model, {"abstol": "tight"})
    qr = Simulator(model, {**TOL, "linear_solver": "qr"})
    assert qr.options["linear_solver"] == "qr"
    assert sim.options["linear_solver"] == "csparse"
    t = np.linspace(0.0, 1.0, 3)
    assert rel(qr.run(t).x, sim.run(t).x) < 1e-7


def test_integrator_failure_is_a_solver_error_with_status(model, capsys):
    few = Simulator(model, {"max_num_steps": 50})
    with pytest.raises(SolverError) as err:
        few.run(hours=2.0, points=3)
    assert err.value.status == "IDA_TOO_MUCH_WORK"
    msg = str(err.value)
    assert "between t = 0 h and t = 2 h" in msg
    # the time IDAS reached, in hours of the simulation (its own message is in normalised
    # time), and what to change
    reached = err.value.stats["t_reached_h"]
    assert 0.0 < reached < 2.0 and f"failed at t = {reached:.4g} h" in msg
    assert "max_num_steps (now 50)" in msg
    assert "mxstep" in err.value.stats["said"]
    assert capsys.readouterr().err == ""     # carried by the error, not printed raw


def test_cvodes_on_request_gives_the_same_trajectory(model, sim):
    cv = Simulator(model, TOL, method="cvodes")
    start = sim.run(hours=0.5, points=2).final_state
    t = np.linspace(0.0, 1.0, 3)
    assert rel(cv.run(t, x0=start).x, sim.run(t, x0=start).x) < 1e-7
    with pytest.raises(InputError, match="method"):
        Simulator(model, method="rk4")


def test_bad_grids_are_input_errors(sim):
    with pytest.raises(InputError, match="strictly increasing"):
        sim.run([0.0, 1.0, 1.0])
    with pytest.raises(InputError, match="hours"):
        sim.run(hours=-1.0)
    with pytest.raises(InputError, match="step length"):
        sim.step(sim.model.initial_state(), sim.model.inputs(), sim.model.parameter_values(), 0)


def test_failed_consistent_start_falls_back_to_the_short_first_step(model, monkeypatch,
                                                                   capsys):
    import gtmms_casadi.simulation as simulation

    monkeypatch.setattr(simulation, "NEARLY_EMPTY_T", -1.0)   # try IDACalcIC even when empty
    fresh = Simulator(model, TOL)
    prof = InputProfile(model, steps=[(0.5, {"feed_rate": 30.0})])
    res = fresh.run(hours=1.0, points=3, inputs=prof)
    assert fresh.short_starts == 1
    # the fallback is recorded, with IDAS's reason, and the JSON report says so
    rep = res.report()["integrator"]
    assert rep["name"] == "idas"
    assert [(s["t_start_h"], s["t_end_h"], s["name"], s["start"]) for s in rep["stretches"]] \
        == [(0.0, 0.5, "idas", "short_first_step"), (0.5, 1.0, "idas", "calc_ic")]
    [fb] = rep["fallbacks"]
    assert (fb["t_start_h"], fb["t_end_h"], fb["from"], fb["to"]) == \
        (0.0, 0.5, "idas calc_ic", "idas short_first_step")
    assert fb["status"] == "IDA_CONV_FAIL" and "did not converge" in fb["reason"]
    assert "Newton" in fb["message"]
    assert fresh.fallbacks == [fb]
    assert "Newton" not in capsys.readouterr().err   # recorded, not printed raw
    monkeypatch.undo()
    again = Simulator(model, TOL).run(hours=1.0, points=3, inputs=prof)
    assert rel(res.x, again.x) < 1e-12
    assert again.integrator["fallbacks"] == []


def test_other_idas_errors_do_not_fall_back(model):
    """Only IDACalcIC failures fall back; the loaded-mill start's integration error is the
    error (a fallback would hide it)."""
    sim = Simulator(model, {"max_num_steps": 50})
    start = Simulator(model).run(hours=0.5, points=2).final_state
    with pytest.raises(SolverError, match="IDAS failed at t = .* h") as err:
        sim.run(hours=20.0, points=3, x0=start, inputs=model.inputs(feed_rate=80.0))
    assert err.value.status == "IDA_TOO_MUCH_WORK"
    assert sim.fallbacks == [] and sim.last_integration["start"] == "calc_ic"


def test_step_checks_hold_ups_as_run_does():
    from gtmms_casadi.simulation import _checked_nonnegative

    x = np.array([[10.0, -1e-8, 5.0]])
    np.testing.assert_array_equal(_checked_nonnegative(x, np.array([1.0]), 1e-9),
                                  [[10.0, 0.0, 5.0]])
    with pytest.raises(SolverError, match="negative hold-up") as err:
        _checked_nonnegative(np.array([[10.0, -1e-3, 5.0]]), np.array([1.0]), 1e-9)
    assert err.value.status == "negative_state"


def test_progress_bar_on_stderr_counts_simulated_hours(model, sim, capsys):
    prof = InputProfile(model, steps=[(0.5, {"feed_rate": 30.0})])
    quiet = sim.run(hours=1.0, points=5, inputs=prof)
    assert capsys.readouterr().err == ""
    loud = sim.run(hours=1.0, points=5, inputs=prof, progress=True)
    out = capsys.readouterr()
    assert "1.00/1.00 h" in out.err and "100%" in out.err and out.out == ""
    assert out.err.endswith("\n")          # the bar is closed: the line is ended
    np.testing.assert_array_equal(loud.x, quiet.x)   # the numbers do not depend on it


def test_jit_gives_the_same_trajectory_and_caches_the_library(model, sim, tmp_path,
                                                              monkeypatch):
    import shutil

    import gtmms_casadi.jit as jit

    if shutil.which("gcc") is None:
        pytest.skip("gcc not on this machine")
    monkeypatch.setattr(jit, "JIT_CACHE_DIR", str(tmp_path))
    first = Simulator(model, TOL, jit=True)
    assert [r["cached"] for r in first.jit_libraries] == [False, False]
    again = Simulator(model, TOL, jit=True)
    assert [r["cached"] for r in again.jit_libraries] == [True, True]
    t = np.linspace(0.0, 1.0, 3)
    assert rel(again.run(t).x, sim.run(t).x) < 1e-12


# ------------------------------------------------- the first step from a loaded mill
def _loaded(model):
    return Simulator(model).run(hours=2.0, points=2).final_state


def test_first_step_from_the_second_derivative(model, monkeypatch):
    """From a loaded mill after an input change the first step is set by implicit Euler's
    local error (longer than IDAS's own, so fewer of its first steps and Jacobians go to
    doubling h), recorded; the answer is the one IDAS gives when it picks its own."""
    from gtmms_casadi import simulation

    x0, p = _loaded(model), model.parameter_values()
    u = model.inputs(feed_rate=30.0)
    opts = {"abstol": 1e-7, "reltol": 1e-7}
    ours = Simulator(model, opts)
    x_ours, _ = ours.step(x0, u, p, 5.0 / 60.0)
    h0 = ours.last_integration["first_step_h"]
    stats_ours = dict(ours.last_stats)
    monkeypatch.setattr(simulation, "first_step", lambda *a, **k: None)
    idas = Simulator(model, opts)
    x_idas, _ = idas.step(x0, u, p, 5.0 / 60.0)
    assert idas.last_integration["first_step_h"] is None
    stats_idas = idas.last_stats
    assert h0 is not None and 0.0 < h0 <= 5.0 / 60.0
    assert stats_ours["hinused"] == pytest.approx(h0 / (5.0 / 60.0))
    assert stats_ours["hinused"] > 10.0 * stats_idas["hinused"]
    assert stats_ours["nlinsetups"] < stats_idas["nlinsetups"]
    exact, _ = Simulator(model, TOL).step(x0, u, p, 5.0 / 60.0)
    assert rel(x_ours, exact) < 1e-6 and rel(x_idas, exact) < 1e-6


def test_first_step_rounded_to_half_decades_and_within_the_first_output(model):
    from gtmms_casadi.simulation import first_step

    sim = Simulator(model, {"abstol": 1e-7, "reltol": 1e-7})
    daef = sim._idas.functions["daeF"]
    x0, p = _loaded(model), model.parameter_values()
    u = model.inputs(feed_rate=30.0)
    z0 = np.asarray(model.aggregates(x0, u, p)).ravel()
    h = first_step(daef, model, x0, z0, u, p, 0.1, 1.0, sim.options)
    assert h is not None
    assert 2.0 * np.log10(h) == pytest.approx(round(2.0 * np.log10(h)))
    # never beyond the first output time (normalised)
    assert first_step(daef, model, x0, z0, u, p, 0.1, 0.5 * h, sim.options) <= 0.5 * h
    bad = x0.copy()
    bad[0] = np.nan
    assert first_step(daef, model, bad, z0, u, p, 0.1, 1.0, sim.options) is None


def test_user_step0_is_honoured(model):
    sim = Simulator(model, {"step0": 1e-5})
    sim.step(_loaded(model), model.inputs(feed_rate=30.0), model.parameter_values(), 0.1)
    assert sim.last_integration["first_step_h"] is None
    assert sim.last_stats["hinused"] == pytest.approx(1e-5)
