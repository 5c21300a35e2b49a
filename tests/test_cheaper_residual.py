"""The 4D breakage matrix built with one exp per geometric run of sizes (issue 24 item 3):
the same numbers as one exp per size, fewer exps in the graph, finite at extreme m."""

import copy

import casadi as ca
import numpy as np
import pytest

from gtmms_casadi.appearance import four_d
from gtmms_casadi.appearance.four_d import FourDAppearance
from gtmms_casadi.backend import exp, fmin
from gtmms_casadi.config import load_config
from gtmms_casadi.mill import MillModel
from gtmms_casadi.sizes import SizeClasses
from jacobian_checks import assert_same_jacobian

NEW = FourDAppearance._coarser_below_parent


def _one_exp_per_size(self, x_mm, parent_mm, energy_kwh_t):
    """The form before issue 24: (x/P80)^m = exp(min(z, Z_CAP)) at every size."""
    log_p80, m = self._log_p80_and_m(parent_mm, energy_kwh_t)
    z = fmin(m * (np.log(np.asarray(x_mm, dtype=float)) - log_p80), four_d.Z_CAP)
    return exp(four_d.LN_0_2 * exp(z))


def _matrix_function(appearance, sizes, rule, impl=NEW):
    e = ca.SX.sym("e", sizes.n)
    saved = FourDAppearance._coarser_below_parent
    FourDAppearance._coarser_below_parent = impl
    try:
        b = appearance.matrix(sizes, e, rule=rule)
    finally:
        FourDAppearance._coarser_below_parent = saved
    return ca.Function("b", [e], [b, ca.jacobian(ca.vec(b), e)])


def _count(f, op):
    return sum(1 for i in range(f.n_instructions()) if f.instruction_id(i) == op)


@pytest.fixture(scope="module")
def lkab():
    return MillModel(load_config("examples/lkab_ka2_fitted.toml"))


@pytest.mark.parametrize("rule", ["pivot", "parent_mean", "sieve"])
def test_breakage_matrix_equals_one_exp_per_size_form(rule):
    """Both forms agree to 1e-12 (relative to the entry, and absolute 1e-15) with their
    derivatives, at energies from 0.01 to 20 kWh/t, on a sqrt-2 grid and an irregular one."""
    rng = np.random.default_rng(1)
    geometric = SizeClasses(200.0 * 2.0 ** (-0.5 * np.arange(22)))
    irregular = SizeClasses(np.array([150.0, 100.0, 75.0, 50.0, 40.0, 20.0, 10.0, 8.0, 6.0,
                                      4.0, 2.0, 1.0, 0.5, 0.3, 0.1]))
    for sizes in (geometric, irregular):
        for parameters in ("magnetite", "silicate"):
            app = FourDAppearance(parameters)
            new = _matrix_function(app, sizes, rule)
            old = _matrix_function(app, sizes, rule, impl=_one_exp_per_size)
            for _ in range(4):
                e = np.exp(rng.uniform(np.log(0.01), np.log(20.0), sizes.n))
                for a, b in zip(old(e), new(e)):
                    a, b = a.full(), b.full()
                    assert np.all(np.isfinite(b))
                    np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-15 * np.abs(a).max())


def test_fewer_exps_in_the_breakage_matrix():
    """The graph has one exp per size plus a few per column, not two per size (before: 2)."""
    sizes = SizeClasses(200.0 * 2.0 ** (-0.5 * np.arange(25)))
    e = ca.SX.sym("e", sizes.n)
    b = FourDAppearance("silicate").matrix(sizes, e, rule="pivot")
    f = ca.Function("b", [e], [b])
    n_sizes = sum(2 * (sizes.n - 1 - j) + 1 for j in range(sizes.n - 1))  # ends + mids
    assert _count(f, ca.OP_EXP) < 1.3 * n_sizes


def test_lkab_breakage_matrices_equal_the_one_exp_per_size_form(lkab):
    """On the LKAB fitted mill's own grid, rule and appearance functions both forms agree to
    1e-12 with their derivatives (the scratch comparison of dae and dae_jacobian at steady
    states of four configs gave 1.4e-15, issue 24 report)."""
    mill = lkab
    rng = np.random.default_rng(2)
    checked = 0
    for app in mill.appearance.values():
        if not isinstance(app, FourDAppearance):
            continue
        checked += 1
        app = copy.copy(app)   # its x_top and e_top are the model's parameter symbols
        app.x_top_mm, app.e_top_kwh_t = 63.0, 2.5
        new = _matrix_function(app, mill.sizes, mill.config.matrix_rule)
        old = _matrix_function(app, mill.sizes, mill.config.matrix_rule, impl=_one_exp_per_size)
        assert new.n_instructions() < old.n_instructions()
        for _ in range(3):
            e = np.exp(rng.uniform(np.log(0.05), np.log(10.0), mill.sizes.n))
            for a, b in zip(old(e), new(e)):
                a, b = a.full(), b.full()
                np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-15 * np.abs(a).max())
    assert checked == 2    # magnetite and silicate


@pytest.mark.parametrize("energy", [1e-14, 1e-9, 1e-6, 1e-3])
def test_extreme_m_stays_finite_and_equal(energy):
    """At tiny energies m reaches its cap e^30 (kappa < 0): the powers exp(z_a) q^k must not
    overflow (z_a up to ~1e14), values and derivatives stay finite and equal the numeric
    (one exp per size) matrix."""
    sizes = SizeClasses(200.0 * 2.0 ** (-0.5 * np.arange(22)))
    app = FourDAppearance("magnetite")
    assert app.shape_m(100.0, energy) > 10.0
    f = _matrix_function(app, sizes, "pivot")
    e = np.full(sizes.n, energy)
    b, jac = (v.full() for v in f(e))
    assert np.all(np.isfinite(b)) and np.all(np.isfinite(jac))
    np.testing.assert_allclose(b, app.matrix(sizes, e, rule="pivot"), rtol=1e-12, atol=1e-15)


def _ad_jacobian(model):
    """The dae_jacobian as before issue 24: d xdot / dz by AD over the whole graph."""
    sym = model._sym
    x, z, u, p = sym["x"], sym["z"], sym["u"], sym["p"]
    return ca.Function("ad", [x, z, u, p],
                       [model.system._assembled_xdot_x(), ca.jacobian(sym["xdot"], z),
                        ca.jacobian(sym["alg"], x), ca.jacobian(sym["alg"], z)])


@pytest.mark.parametrize("path, ratio", [("examples/lkab_ka2_fitted.toml", 0.75),
                                         ("examples/lkab_ka2_blend.toml", 0.95)])
def test_chain_rule_jacobian_equals_ad(path, ratio, lkab):
    """dae_jacobian's d xdot / dz by the chain rule through the rate scalars equals AD's to
    1e-12 of each row's largest entry (entries that are sums of cancelling terms differ in
    their last digits either way), with the same sparsity, at perturbed steady states; and
    its graph is smaller (LKAB fitted: by a quarter at least; before: the same graph)."""
    model = lkab if path.endswith("fitted.toml") else MillModel(load_config(path))
    ad, chain = _ad_jacobian(model), model.dae_jacobian
    assert chain.n_instructions() < ratio * ad.n_instructions()
    for k in range(4):
        assert chain.sparsity_out(k) == ad.sparsity_out(k)
    assert_same_jacobian(model, ad, chain, seed=3, spread=0.3, draws=3)


@pytest.mark.parametrize("config", ["examples/ball_mill_cyclone.toml",
                                    "examples/lkab_ka2_blend.toml"])
def test_the_breakage_matrix_built_once_per_component_gives_the_same_model(config, monkeypatch):
    """The breakage matrix is a CasADi Function of the energies built once per component and
    called per segment (MillBalance._breakage_matrix): the residual and Jacobian are the
    ones of the matrix built anew per segment (to rounding: 1e-13 of each row's largest
    entry; the same sparsity)."""
    import gtmms_casadi.mill_balance as mb
    from gtmms_casadi.config import load_config
    from gtmms_casadi.mill import MillModel

    def per_segment(self, ci, energy):
        return self.appearance[self.components[ci]].matrix(self.sizes, energy,
                                                           rule=self.config.matrix_rule)

    cfg = load_config(config)
    once = MillModel(cfg)
    assert once.mill._breakage_matrix_fns                  # the Functions were used
    monkeypatch.setattr(mb.MillBalance, "_breakage_matrix", per_segment)
    anew = MillModel(cfg)
    from gtmms_casadi.steady_state import SteadyStateSolver

    ss = SteadyStateSolver(once).solve()
    rng = np.random.default_rng(3)
    x = ss.x * (1.0 + 0.2 * rng.uniform(-1.0, 1.0, ss.x.size))
    u, p = ss.u, ss.p
    z = np.array(once.aggregates(x, u, p).full()).ravel()
    for a, b in zip(once.dae(x, z, u, p) + once.dae_jacobian(x, z, u, p),
                    anew.dae(x, z, u, p) + anew.dae_jacobian(x, z, u, p)):
        assert a.sparsity() == b.sparsity()
        a, b = np.array(a.full()), np.array(b.full())
        scale = np.maximum(np.max(np.abs(b), axis=1, keepdims=True), 1e-300)
        assert np.max(np.abs(a - b) / scale) <= 1e-13
