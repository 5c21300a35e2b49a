"""Which mill of a circuit overloads is read where the circuit still has a steady state."""

import pytest

from gtmms_casadi.config import load_config
from gtmms_casadi.errors import SolverError
from gtmms_casadi.mill import MillModel
from gtmms_casadi.steady_state import SteadyStateSolver


@pytest.mark.slow
def test_the_ag_mill_is_named_when_the_pebble_circuit_overloads():
    """At 2000 t/h the failed solve's last iterate has both mills past their caps (the pebble
    mill the furthest: J 0.82 against the AG mill's 0.77), but near the largest feed with a
    steady state (~565 t/h) the AG mill is the one at its limit (J 0.53 of 0.6 against the
    pebble mill's 0.48): the message names the AG mill and the feed it was read at."""
    model = MillModel(load_config("examples/lkab_ag_pebble_circuit.toml"))
    solver = SteadyStateSolver(model)
    with pytest.raises(SolverError) as err:
        solver.solve(model.inputs(feed_rate=2000.0))
    msg = str(err.value)
    assert "the mill that overloads is 'ag_mill'" in msg
    assert "the largest feed rate found with a steady state: ag_mill J = " in msg
