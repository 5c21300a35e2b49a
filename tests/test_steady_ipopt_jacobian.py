"""The IPOPT path's constraint Jacobian is the model's structured one, handed to nlpsol
through its function cache (SteadyStateSolver._nlpsol): the same matrix as CasADi's own
differentiation of the NLP, on one mill and on a circuit with several mills (their filling
rows too), at a point away from the steady state."""

from __future__ import annotations

from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from gtmms_casadi.config import load_config
from gtmms_casadi.mill import MillModel
from gtmms_casadi.steady_state import SteadyStateSolver

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("name", ["lkab_ka2.toml", "sabc_circuit.toml"])
def test_nlp_jacobian_is_the_structured_one(name):
    m = MillModel(load_config(ROOT / "examples" / name))
    s = SteadyStateSolver(m)
    u, p = m.inputs(), m.parameter_values()
    ss = s.solve(u, p)
    w = np.concatenate([ss.x, ss.z])
    w = w * (1.0 + 0.05 * np.sin(np.arange(w.size)))      # off the steady state
    scale = np.maximum(np.abs(w), s.scale_floor(u))
    args = (w / scale, np.concatenate([u, p, scale]))
    given = s.solver.get_function("nlp_jac_g")(*args)
    ad = ca.nlpsol("ad", "ipopt", s._nlp[0], s.options).get_function("nlp_jac_g")(*args)
    np.testing.assert_allclose(np.array(given[0]), np.array(ad[0]), rtol=0, atol=1e-12)
    jg, ja = np.array(given[1].full()), np.array(ad[1].full())
    assert jg.shape == ja.shape == (s._n_balance + 1 + len(s._capped_units), w.size)
    assert np.max(np.abs(jg - ja)) <= 1e-10 * max(1.0, np.max(np.abs(ja)))
