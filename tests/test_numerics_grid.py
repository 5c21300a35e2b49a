"""Numerics that hold on any size grid: the breakage matrix, grid convergence, segment
count, the structured Jacobian, the cold start over the operating envelope, grid limits."""

import itertools
import tomllib
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import quad

from gtmms_casadi.appearance import FourDAppearance
from gtmms_casadi.config import MAX_CLASSES, parse_config
from gtmms_casadi.errors import ConfigError, SolverError
from gtmms_casadi.mill import MillModel
from gtmms_casadi.sizes import SizeClasses
from gtmms_casadi.steady_state import SteadyStateSolver
from reference_configs import small_mill

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def geometric(top, bottom, n):
    """Sieve series of exactly n sieves from top to bottom."""
    return SizeClasses(top / (top / bottom) ** (np.arange(n) / (n - 1)))


def mean_log_reduction(b, pivots, j):
    """Mean of ln(parent / progeny) over the broken mass of parent class j (pivot sizes)."""
    return float(np.sum(b[:, j] * (np.log(pivots[j]) - np.log(pivots))))


# --- the breakage matrix ---------------------------------------------------------------

@pytest.mark.parametrize("energy", [0.3, 1.0, 3.0])
def test_pivot_rule_keeps_the_mean_size_reduction_of_an_event(energy):
    """Fragments are shared between the two nearest pivots linearly in ln x, which keeps
    their mean log size: the matrix's mean ln(parent / progeny) is the continuum one, the
    integral of B over ln x below the parent (by parts), up to Simpson's error on the
    pivot intervals (largest on a coarse grid where the 4D B is nearly a step)."""
    f = FourDAppearance("silicate", x_top_mm=96.3, e_top_kwh_t=13.9)
    for n, tolerance in ((12, 0.07), (24, 2e-3), (48, 1e-4), (96, 1e-5)):
        sizes = geometric(130.0, 0.038, n)
        for j in (1, 2):
            parent = sizes.representative[j]
            exact = quad(lambda v: float(f.cumulative(np.exp(v), parent, energy)),
                         np.log(sizes.representative[-1]), np.log(parent), limit=400,
                         points=[np.log(f.p80_mm(parent, energy))])[0]
            pivot = mean_log_reduction(f.matrix(sizes, energy), sizes.representative, j)
            assert pivot == pytest.approx(exact, rel=tolerance)


def test_pivot_matrix_conserves_mass_and_is_non_negative():
    f = FourDAppearance("magnetite", x_top_mm=80.0, e_top_kwh_t=6.5)
    for n in (5, 24, 96):
        sizes = geometric(130.0, 0.038, n)
        b = f.matrix(sizes, np.geomspace(0.05, 5.0, n))
        np.testing.assert_allclose(b.sum(axis=0), 1.0, atol=1e-13)
        assert b.min() >= -1e-15
        np.testing.assert_array_equal(np.triu(b, 1), 0.0)


def test_parent_mean_matrix_conserves_mass_is_lower_triangular_and_symbolic():
    """The opt-in rule "parent_mean" (parent averaged over its class): columns sum to 1,
    entries >= 0, no progeny coarser than the parent's class, and CasADi energies give the
    numeric matrix."""
    f = FourDAppearance("silicate", x_top_mm=96.3, e_top_kwh_t=19.8)
    for n in (5, 24, 48):
        sizes = geometric(130.0, 0.038, n)
        e = np.geomspace(0.08, 2.0, n)
        b = f.matrix(sizes, e, rule="parent_mean")
        np.testing.assert_allclose(b.sum(axis=0), 1.0, atol=1e-13)
        assert b.min() >= -1e-15
        np.testing.assert_array_equal(np.triu(b, 1), 0.0)
        sym = ca.SX.sym("e", n)
        fun = ca.Function("b", [sym], [f.matrix(sizes, sym, rule="parent_mean")])
        np.testing.assert_allclose(fun(e).full(), b, rtol=0, atol=1e-12)
    # equal energies and a parent far inside the fitted range: close to the pivot rule
    sizes = geometric(130.0, 0.038, 96)
    mean = f.matrix(sizes, np.full(96, 1.0), rule="parent_mean")
    pivot = f.matrix(sizes, np.full(96, 1.0), rule="pivot")
    j = int(np.argmin(np.abs(sizes.representative - 30.0)))
    assert mean_log_reduction(mean, sizes.representative, j) == pytest.approx(
        mean_log_reduction(pivot, sizes.representative, j), rel=0.02)


def test_above_x_top_the_4d_function_is_self_similar():
    f = FourDAppearance("magnetite", x_top_mm=80.0, e_top_kwh_t=6.5)
    legacy = FourDAppearance("magnetite", x_top_mm=80.0, e_top_kwh_t=6.5, above_top="extrapolate")
    for e in (0.1, 1.0):
        # beyond the C2 blend band (x_top e^0.1 = 88.4 mm) the progeny scale with the parent
        assert f.p80_mm(160.0, e) == pytest.approx(160.0 / 120.0 * f.p80_mm(120.0, e),
                                                   rel=1e-12)
        assert f.shape_m(160.0, e) == pytest.approx(f.shape_m(120.0, e), rel=1e-12)
        assert f.p80_mm(60.0, e) == legacy.p80_mm(60.0, e)     # the fitted range unchanged
    # extrapolated, eq 31's cubic makes the progeny of a 130 mm rock coarser than the rock
    assert legacy.p80_mm(130.0, 0.1) > 10 * 130.0 > f.p80_mm(130.0, 0.1)


# --- the steady state on refined grids -------------------------------------------------

def small_case(ratio, rule="pivot"):
    m = MillModel(parse_config(small_mill(sizes__ratio=ratio * (1 + 1e-12),
                                          sizes__breakage_matrix=rule)))
    ss = SteadyStateSolver(m).solve()
    passing = [float(m.passing_at(ss.passing_percent(c), x))
               for c in [*m.components, None] for x in (0.5, 2.0, 8.0, 32.0)]
    return np.array(passing), ss.power_kw, ss.holdup_t()


def test_small_mill_steady_state_converges_as_the_grid_is_refined():
    results = [small_case(2.0 ** (1 / k)) for k in (1, 2, 4, 8)]   # 9, 17, 33, 65 classes
    steps = [np.max(np.abs(b[0] - a[0])) for a, b in zip(results, results[1:])]
    assert steps[-1] <= 0.5 and steps[-1] < steps[0]            # points of % passing
    (_, p_a, h_a), (_, p_b, h_b) = results[-2:]
    assert p_b == pytest.approx(p_a, rel=0.01) and h_b == pytest.approx(h_a, rel=0.01)


# --- segments: a modelling choice with a meaning --------------------------------------

def tracer_mill(segments, discharge):
    """No breakage, a feed that passes the grate: the hold-up is feed x residence time."""
    cfg = small_mill(model__segments=segments,
                      components__soft__feed_sizes_mm=[1.0, 0.25],
                      components__soft__feed_passing_percent=[100.0, 40.0],
                      components__hard__feed_sizes_mm=[1.0, 0.25],
                      components__hard__feed_passing_percent=[100.0, 40.0],
                      discharge=discharge)
    cfg["breakage"] = {"rate": "constant", "rates_per_h": [0.0] * 9}
    return cfg


@pytest.mark.parametrize("discharge", [
    {"kind": "grate", "xg_mm": 20.0, "xm_mm": 2.0, "open_area_fraction": 0.04,
     "radial_position": 0.76},
    {"kind": "constant", "rates_per_h": [30.0] * 9, "water_rate_per_h": 30.0},
])
def test_mean_residence_time_does_not_depend_on_the_segment_count(discharge):
    tau = {}
    for k in (2, 3, 6, 8):
        m = MillModel(parse_config(tracer_mill(k, discharge)))
        ss = SteadyStateSolver(m).solve()
        tau[k] = ss.holdup_t() / ss.feed_rate_tph
        assert ss.mass_balance_relative_error() < 1e-9
    # equal up to the 1 kg smoothing of each segment total in the hold-up law
    assert max(tau.values()) == pytest.approx(min(tau.values()), rel=1e-5)


def test_segment_count_sets_axial_mixing():
    """Same mean residence time, narrower distribution with more tanks: the segments with
    c = 1 material hold equal shares, so the first segment's share is 1/(K - 1) of the body."""
    disc = {"kind": "constant", "rates_per_h": [30.0] * 9, "water_rate_per_h": 30.0}
    for k in (3, 6):
        m = MillModel(parse_config(tracer_mill(k, disc)))
        ss = SteadyStateSolver(m).solve()
        body = [ss.holdup_t(None, s) for s in range(k - 1)]
        np.testing.assert_allclose(body, body[0], rtol=1e-8)


# --- the structured Jacobian ----------------------------------------------------------

@pytest.mark.parametrize("changes", [{}, {"mill__ball_filling": 0.1},
                                     {"discharge": {"kind": "constant",
                                                    "rates_per_h": [5.0] * 9}}])
def test_structured_dae_jacobian_equals_automatic_differentiation(changes):
    m = MillModel(parse_config(small_mill(**changes)))
    x, z, u, p = (m._sym[k] for k in "xzup")
    xdot, alg = m._sym["xdot"], m._sym["alg"]
    ad = ca.Function("ad", [x, z, u, p], [ca.jacobian(xdot, x), ca.jacobian(xdot, z),
                                          ca.jacobian(alg, x), ca.jacobian(alg, z)])
    rng = np.random.default_rng(3)
    xs = rng.uniform(0.0, 2.0, x.numel())
    zs = np.abs(np.array(m.aggregates(xs, m.inputs(), m.parameter_values()).full()).ravel())
    zs = zs * rng.uniform(0.8, 1.2, zs.size)
    args = (xs, zs, m.inputs(), m.parameter_values())
    for mine, ref in zip(m.dae_jacobian(*args), ad(*args)):
        np.testing.assert_allclose(np.array(mine), np.array(ref), rtol=1e-12, atol=1e-12)


# --- cold start over the operating envelope, at every grid ----------------------------

ENVELOPE = list(itertools.product((0.5, 1.5), (0.05, 0.40), (0.65, 0.85))) + [(1.0, 0.14, 0.751)]
#: At 96 classes the feed stops at the nominal rate: since issue 12 the mill overloads near
#: 528 t/h at 40 % silicate, and each overload (60+ IPOPT iterations, then its diagnosis: a
#: bisection in feed of up to 12 solves) made this the suite's longest test (4.5 min at 96
#: classes); the overload message is checked at the coarser grids.
ENVELOPE_96 = list(itertools.product((0.5, 1.0), (0.05, 0.40), (0.65, 0.85)))


@pytest.mark.slow
@pytest.mark.parametrize("classes", [12, 24, 48, 96])
def test_lkab_cold_start_converges_over_the_envelope(classes):
    """Feed 50-150 % of nominal, silicate 5-40 %, speed 65-85 % of critical: the steady state
    converges from the built-in guess; the only failure allowed is an overloaded mill (the
    charge beyond the power model's domain), and it must say so."""
    data = tomllib.loads((EXAMPLES / "lkab_ka2_fitted.toml").read_text())
    top, bottom = data["sizes"]["top_mm"], data["sizes"]["bottom_mm"]
    data["sizes"]["ratio"] = (top / bottom) ** (1.0 / (classes - 1) - 1e-9)
    m = MillModel(parse_config(data, str(EXAMPLES / "lkab_ka2_fitted.toml")))
    assert m.sizes.n == classes
    solver = SteadyStateSolver(m)
    feed = m.config.feed["rate_tph"]
    for f, silicate, speed in (ENVELOPE if classes < 96 else ENVELOPE_96):
        u = m.inputs(feed_rate=f * feed, blend={"silicate": silicate}, speed=speed)
        try:
            ss = solver.solve(u)
        except SolverError as exc:
            assert "overload" in str(exc)
            continue
        assert ss.residual < 1e-8 and ss.mass_balance_relative_error() < 1e-9


# --- grid limits ------------------------------------------------------------------------

def test_grid_too_coarse_for_the_feed_names_sizes():
    # a ratio series no coarser than sizes.ratio's plausibility bound (10) always puts 2
    # classes in the feed's range, so the grid is given by its sieves
    cfg = small_mill()
    cfg["sizes"] = {"sieves_mm": [64.0, 1.0, 0.01]}
    with pytest.raises(ConfigError, match=r"^sizes: 1 size class\(es\) between 64 and 0.25 mm"):
        parse_config(cfg)


def test_grid_with_too_many_classes_names_sizes():
    ratio = (64.0 / 0.25) ** (1.0 / MAX_CLASSES)
    with pytest.raises(ConfigError, match=rf"^sizes: {MAX_CLASSES + 1} size classes is more"):
        parse_config(small_mill(sizes__ratio=ratio))


def test_unknown_matrix_rule_names_its_key():
    with pytest.raises(ConfigError, match="sizes.breakage_matrix"):
        parse_config(small_mill(sizes__breakage_matrix="midpoint"))
