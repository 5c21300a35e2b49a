"""Steady states that answer truthfully (issue 25, items 2 and 3).

* Water fed without solids has no steady state in this model (the rate of passage between
  segments goes with the solids hold-up): refused as input, naming ``feed.rate_tph``; and
  any converged point that holds more than the mill's volume is no answer.
* A steady state that exists is found at transport exponents 4 and 6.54 (the cold start's
  damped sweeps oscillated for alpha > 3), and matches the end of a long simulation; the
  fallback from a short simulation is reported in ``method``; the overload message needs a
  load seen rising.
"""

from __future__ import annotations

import dataclasses
import re
import tomllib
from pathlib import Path

import numpy as np
import pytest

from gtmms_casadi import steady_state as st
from gtmms_casadi.acceptance import BEYOND_MILL_VOLUME, check_fits_in_mill
from gtmms_casadi.config import parse_config
from gtmms_casadi.errors import InputError, SolverError
from gtmms_casadi.mill import MillModel
from gtmms_casadi.plausibility import plausibility_warnings
from gtmms_casadi.simulation import Simulator
from gtmms_casadi.steady_state import SteadyStateSolver

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def _lkab_data(**changes) -> dict:
    data = tomllib.loads((EXAMPLES / "lkab_ka2.toml").read_text(encoding="utf-8"))
    for key, value in changes.items():
        section, name = key.split("__")
        data[section][name] = value
    return data


def _lkab(**changes) -> MillModel:
    return MillModel(parse_config(_lkab_data(**changes), str(EXAMPLES / "x.toml")))


@pytest.fixture(scope="module")
def lkab():
    model = MillModel(parse_config(_lkab_data(), str(EXAMPLES / "x.toml")))
    return model, SteadyStateSolver(model)


# ------------------------------------------------------------------ item 2: no feed

def test_water_without_solids_is_refused_naming_the_feed_rate(lkab):
    model, solver = lkab
    with pytest.raises(InputError, match=r"^feed\.rate_tph = 0 t/h with water 151 t/h "
                                         r"\(feed\.water_tph\): no steady state exists"):
        solver.solve(model.inputs(feed_rate=0.0, water=151.0))


def test_the_command_line_refuses_a_zero_feed_with_exit_2(tmp_path, capsys):
    from gtmms_casadi.cli import main

    text = (EXAMPLES / "lkab_ka2.toml").read_text(encoding="utf-8")
    assert "rate_tph = 453.0 " in text
    path = tmp_path / "nofeed.toml"
    path.write_text(text.replace("rate_tph = 453.0 ", "rate_tph = 0.0 "), encoding="utf-8")
    assert main(["steady", str(path)]) == 2
    assert "feed.rate_tph = 0 t/h" in capsys.readouterr().err


def test_a_point_beyond_the_mills_volume_is_no_answer(lkab):
    """1 t/h of ore with 151 t/h of water: IPOPT converges to ~490 m3 of water in the 165 m3
    mill (the water moves with the tiny charge); the acceptance rule refuses it."""
    model, solver = lkab
    with pytest.raises(SolverError) as info:
        solver.solve(model.inputs(feed_rate=1.0, water=151.0))
    assert info.value.status == BEYOND_MILL_VOLUME
    assert re.search(r"no steady state of .* at 1 t/h: the converged point holds \d+ m3 in "
                     r"a 165 m3 mill", str(info.value)), str(info.value)


def test_check_fits_in_mill():
    check_fits_in_mill(60.0, 5.0, 165.0)
    with pytest.raises(SolverError, match=r"holds 321,337 m3 in a 165 m3 mill \(charge "
                                          r"60 m3, slurry pool 321,277 m3\)"):
        check_fits_in_mill(60.0, 321277.0, 165.0, what="of X")
    with pytest.raises(SolverError):
        check_fits_in_mill(float("nan"), 0.0, 165.0)


def test_plausibility_numbers_are_formatted_sanely(lkab):
    """An (unaccepted) point with an all but empty charge once gave a void-fill ratio of 88
    digits; every number in a warning now has at most 3 significant figures or 3 decimals."""
    model, solver = lkab
    ss = solver.solve(model.inputs(feed_rate=1.0, water=151.0), raise_on_failure=False)
    ss = dataclasses.replace(ss, outputs={**ss.outputs, "filling": np.array(7.95e-85)})
    warnings = plausibility_warnings(ss)
    assert any("times the voids" in w for w in warnings)
    for w in warnings:
        for number in re.findall(r"\d[\d.]*", w):
            assert len(number.replace(".", "")) <= 5, (number, w)


# ------------------------------------------------------------------ item 3: exponents

@pytest.mark.parametrize("alpha", [4.0, 6.54])
def test_steep_transport_exponents_solve_and_match_a_long_simulation(alpha):
    """Both used to exit 3 ("the charge builds up at every feed rate tried down to 13.6
    t/h") while a 48 h simulation settles.  48 h is > 100 mean residence times (150 t at
    453 t/h: 0.33 h) and the simulation's own tolerances are 1e-9: its end state is the
    steady state to ~1e-6 of the hold-up, well inside the 1e-5 asserted."""
    model = _lkab(transport__exponent=alpha)
    ss = SteadyStateSolver(model).solve()
    assert ss.accepted_by == "Solve_Succeeded" and ss.method == "newton from the cold start"
    res = Simulator(model).run(hours=48.0, points=5)
    assert ss.holdup_t() == pytest.approx(float(res.holdup_t()[-1]), rel=1e-5)
    assert ss.filling == pytest.approx(float(res.filling[-1]), abs=1e-5)
    assert 0.37 < ss.filling < 0.38


def test_the_guess_damping_cancels_the_sweeps_gain():
    for alpha in (0.0, 0.5, 1.0):
        assert st.guess_damping(alpha) == 0.5
    for alpha in (2.0, 4.0, 6.54):
        d = st.guess_damping(alpha)
        assert (1 - d) - d * alpha == pytest.approx(0.0, abs=1e-12)


def test_the_fallback_from_a_simulation_is_reported(lkab):
    """The fallback (after a cold start that failed at every feed rate of the search): a
    2 h simulation's end state solves, and ``method`` says so in the report."""
    model = _lkab(transport__exponent=4.0)
    solver = SteadyStateSolver(model)
    ss, evidence = solver._start_from_simulation(model.inputs(), model.parameter_values(),
                                                 "Maximum_Iterations_Exceeded")
    assert evidence is None and ss.accepted_by == "Solve_Succeeded"
    assert ss.method == ("start from a 2 h simulation (the cold start failed: "
                         "Maximum_Iterations_Exceeded)")
    assert ss.report()["solver"]["method"] == ss.method
    assert ss.filling == pytest.approx(0.3733, abs=1e-4)


def test_no_overload_is_claimed_without_the_load_seen_rising(lkab):
    _, solver = lkab
    u = solver.model.inputs()
    ctx = dict(head="no steady state at 453 t/h", lowest=13.6, filling=0.271, u=u,
               tail="after 500 IPOPT iterations", residual=3.4e4)
    plain = solver._no_rate_message(ctx)
    assert "does not show an overload" in plain and "builds up" not in plain
    settled = solver._no_rate_message(ctx, {"hours": 8.0, "holdup_t": 150.0, "filling": 0.37,
                                            "rate_tph": 0.001})
    assert "not shown to be an overload" in settled and "overloads" not in settled
    rising = solver._no_rate_message(ctx, {"hours": 8.0, "holdup_t": 300.0, "filling": 0.59,
                                           "rate_tph": 40.0})
    assert "the mill overloads" in rising and "builds up" in rising


def test_a_genuine_overload_still_says_so():
    """1500 t/h into the LKAB mill at exponent 4: the bisection finds the largest feed rate
    with a steady state and its filling (the load rising with the feed)."""
    model = _lkab(transport__exponent=4.0)
    with pytest.raises(SolverError, match=r"^no steady state at 1500 t/h: the mill overloads "
                                          r"- at about \d+ t/h the filling reaches J = 0\.\d+"):
        SteadyStateSolver(model).solve(model.inputs(feed_rate=1500.0))


@pytest.mark.slow
def test_a_failing_cold_start_is_rescued_end_to_end(monkeypatch):
    """With the old damping (0.5 at every exponent) the cold start at exponent 4 fails at
    every rate of the search; the steady state comes from the simulation, and says so."""
    from gtmms_casadi import steady_state_guess

    # the guess lives in steady_state_guess (steady_state re-exports guess_damping)
    monkeypatch.setattr(steady_state_guess, "guess_damping", lambda alpha: 0.5)
    model = _lkab(transport__exponent=4.0)
    ss = SteadyStateSolver(model).solve()
    assert ss.method.startswith("start from a 2 h simulation (the cold start failed: ")
    assert ss.filling == pytest.approx(0.3733, abs=1e-4)


def test_the_simulations_failure_is_the_evidence(lkab):
    _, solver = lkab
    ctx = {"head": "no steady state at 453 t/h", "lowest": 13.6, "filling": 0.6,
           "u": solver.model.inputs(), "tail": "after 55 IPOPT iterations", "residual": 9.0}
    msg = solver._no_rate_message(ctx, {"failed": "the simulation of X stopped: ... - the "
                                                  "mill overloads: the charge builds up"})
    assert msg.startswith("no steady state at 453 t/h, nor at any feed rate tried down to "
                          "13.6 t/h (IPOPT did not converge from the cold start")
    assert msg.endswith("; and the simulation of X stopped: ... - the mill overloads: the "
                        "charge builds up")


@pytest.mark.slow
def test_ore_that_neither_breaks_nor_leaves_is_an_overload_shown_by_the_simulation():
    """Energies x 5000: nothing breaks, the coarse ore cannot pass the 30 mm grate, no feed
    rate solves; the fallback's simulation overloads and its account is the message."""
    data = _lkab_data(energy__scale=5000.0)
    model = MillModel(parse_config(data, str(EXAMPLES / "x.toml")))
    with pytest.raises(SolverError) as info:
        SteadyStateSolver(model).solve()
    msg = str(info.value)
    assert "nor at any feed rate tried down to" in msg
    assert re.search(r"; and the simulation of .* stopped: IDAS failed at t = .* the charge "
                     r"filling was J = 0\.\d+ and rising .* the mill overloads", msg), msg
