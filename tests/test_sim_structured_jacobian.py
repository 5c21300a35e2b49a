"""IDAS's Jacobian is the model's structured one (MillModel.dae_jacobian), not CasADi's
automatic differentiation of the residual: equal to rounding at states along a start-up, on
one mill and on a circuit with sumps, and the trajectories equal those with CasADi's AD
Jacobian to integrator tolerance."""

import casadi as ca
import numpy as np
import pytest
from reference_configs import small_mill

from gtmms_casadi.config import load_config, parse_config
from gtmms_casadi.mill import MillModel
from gtmms_casadi.simulation import Simulator, _symbolic_dae

TOL = {"abstol": 1e-10, "reltol": 1e-10}
#: an option that changes how CasADi builds functions: the simulator then leaves the
#: Jacobian to CasADi's AD (its behaviour before the structured Jacobian)
AD_OPTIONS = {"common_options": {}}


@pytest.fixture(scope="module", params=["small_mill", "ball_mill_cyclone"])
def model(request):
    if request.param == "small_mill":
        return MillModel(parse_config(small_mill(feed__rate_tph=25.0)))
    return MillModel(load_config("examples/ball_mill_cyclone.toml"))


def _ad_jacobian(model):
    """CasADi's AD Jacobian of the simulator's normalised residual, in jacF's output order."""
    d = _symbolic_dae(model, "idas")
    x, z = d["x"], d["z"]
    blocks = [ca.jacobian(d["ode"], x), ca.jacobian(d["alg"], x), ca.jacobian(d["ode"], z),
              ca.jacobian(d["alg"], z)]
    return ca.Function("ad", [x, z, d["p"]], blocks)


def test_the_integrator_uses_the_structured_jacobian(model):
    sim = Simulator(model, TOL)
    assert sim.jacobian == "structured"
    assert Simulator(model, {**TOL, **AD_OPTIONS}).jacobian == "casadi_ad"


def test_structured_jacobian_equals_ad_along_a_start_up(model):
    sim = Simulator(model, TOL)
    run = sim.run(hours=2.0, points=5)
    jac = sim._idas.functions["jacF"]
    ad = _ad_jacobian(model)
    u, p = model.inputs(), model.parameter_values()
    for dt in (1.0, 3.5):
        par = np.concatenate([u, p, [dt]])
        for x in run.x[[0, 1, -1]]:
            z = np.array(model.aggregates(x, u, p).full()).ravel()
            ours = jac(np.zeros(0), x, z, par, np.zeros(0))
            theirs = ad(x, z, par)
            for a, b in zip(ours, theirs):
                a, b = np.array(ca.densify(a)), np.array(ca.densify(b))
                assert np.max(np.abs(a - b)) <= 1e-12 * max(1.0, np.max(np.abs(b)))


def test_trajectories_equal_those_with_the_ad_jacobian(model):
    t = np.linspace(0.0, 3.0, 13)
    ours = Simulator(model, TOL).run(t)
    theirs = Simulator(model, {**TOL, **AD_OPTIONS}).run(t)
    scale = np.max(np.abs(theirs.x))
    assert np.max(np.abs(ours.x - theirs.x)) / scale < 1e-8
    assert ours.mass_balance_error() < 1e-8
