"""Throughput optimisation of a whole circuit (examples/sabc_circuit.toml, issue 22 item 5):
the optimum converges (Solve_Succeeded, not IPOPT's acceptable level), a grid of directly
solved steady states over fresh feed and SAG speed does not beat it, the marginal values of
the active limits (each mill's power and filling, the product size, a unit setting at its
bound) match re-solved optima with the limit moved, the bottleneck is named, and the unit
settings' options are validated (exit 2 naming the option and the range)."""

from pathlib import Path

import numpy as np
import pytest

from gtmms_casadi.cli import main
from gtmms_casadi.config import load_config
from gtmms_casadi.errors import InputError, SolverError
from gtmms_casadi.mill import MillModel
from gtmms_casadi.steady_state import SteadyStateSolver
from ocp import OptimisationSpec, ProductTarget, ThroughputOptimiser
from ocp.circuit_decisions import free_variables

ROOT = Path(__file__).resolve().parents[1]
SABC = ROOT / "examples" / "sabc_circuit.toml"

pytestmark = pytest.mark.slow        # one build of the circuit NLP (~10 s) for the module

SPEEDS = (0.70, 0.80)                # SAG speed range of the grid and the optimum


@pytest.fixture(scope="module")
def model():
    return MillModel(load_config(SABC))


@pytest.fixture(scope="module")
def opt(model):
    return ThroughputOptimiser(model)


@pytest.fixture(scope="module")
def base(opt):
    """The configured circuit: the SAG mill's filling binds."""
    return opt.solve(OptimisationSpec())


@pytest.fixture(scope="module")
def free(opt, base):
    """SAG speed free (0.70-0.80): the SAG speed goes to its upper bound."""
    return opt.solve(OptimisationSpec(speed_bounds=SPEEDS), start=base)


def test_the_configured_circuit_converges_and_names_its_bottleneck(base):
    """Before the bounds of the lifted streams and the linear units' contents were dropped,
    IPOPT stalled at a scaled residual of 1.4e-8 (the empty 92-130 mm class of the screen
    undersize pinned at the barrier's scale) and stopped at the acceptable level: exit 3."""
    assert base.status == "Solve_Succeeded"
    assert base.max_residual < 1e-9
    filling = base.constraint("filling", "filling sag")
    assert filling.active and filling.marginal > 0
    assert not base.constraint("power", "net power sag").active
    assert not base.constraint("power", "net power ball_mill").active
    b = base.bottleneck
    assert b["mill"] == "sag" and b["kind"] == "filling"
    report = base.report()
    assert report["bottleneck"]["mill"] == "sag"
    assert report["optimum_set_by"] == ["filling sag"]
    assert set(report["mills"]) == {"sag", "ball_mill"}
    assert report["mills"]["ball_mill"]["filling_limit"] is None     # its ball filling
    assert "bottleneck: sag" in base.summary()


def test_free_variables_are_the_streams_and_linear_contents(model):
    L = model.layout
    nx = L.state.size
    rows = set(free_variables(model).tolist())
    assert set(range(L.state.slice("sump_solids").start,
                     L.state.slice("sump_water").stop)) <= rows
    assert set(range(nx + L.lifted.slice("mill_feed").start,
                     nx + L.lifted.slice("mill_feed_water").stop)) <= rows
    assert not rows & set(range(L.state.slice("holdup").start, L.state.slice("water").stop))
    assert L.lifted.slice("power_density").start + nx not in rows


def test_grid_of_steady_states_does_not_beat_the_optimum(model, free):
    """Feed x SAG speed grid, each steady state solved directly: no point inside every
    limit (each mill's power, the SAG filling <= 0.4) carries more feed than the optimum,
    and the best one is within the feed step of it.  A grid point without a steady state
    fails the test (the grid stays below the overload)."""
    assert free.constraint("speed", "sag speed upper bound").active
    solver = SteadyStateSolver(model)
    step = 2.0
    feeds = np.arange(free.feed_rate_tph - 12.0, free.feed_rate_tph + 6.0, step)
    ratio = model.config.feed["water_tph"] / model.config.feed["rate_tph"]
    limits = [model.config.mill.installed_power_kw] + \
        [m.installed_power_kw for m in model.mill_units]
    best = 0.0
    for speed in np.linspace(*SPEEDS, 3):
        guess = None
        for F in feeds:
            u = model.inputs(feed_rate=F, water=ratio * F, speed=speed)
            try:
                ss = solver.solve(u, guess=guess)
            except SolverError as exc:
                pytest.fail(f"grid point speed {speed:g}, feed {F:g} t/h: {exc}")
            guess = ss
            powers = np.atleast_1d(ss.outputs["mill_power_kw"])
            if ss.filling <= 0.4 and np.all(powers <= limits):
                assert F <= free.feed_rate_tph * (1 + 1e-6), (speed, F)
                best = max(best, F)
    assert best >= free.feed_rate_tph - step


def _relaxed(opt, spec, start, **changes):
    return opt.solve(spec.with_(**changes), start=start)


def test_filling_marginal_matches_a_re_solve(opt, base):
    """t/h per % filling of the SAG mill's limit against the optimum at 0.402."""
    c = base.constraint("filling", "filling sag")
    res = _relaxed(opt, base.spec, base, mill_filling_max={"sag": 0.402})
    fd = (res.objective_value - base.objective_value) / 0.2     # per percentage point
    assert c.marginal == pytest.approx(fd, rel=0.05)


def test_power_and_setting_marginals_match_re_solves(opt, base):
    """With the SAG power limited below its free optimum the power binds (t/h per kW); the
    crusher setting at its lower bound is worth its lam_x (t/h per mm)."""
    spec = OptimisationSpec(mill_power_max_kw={"sag": 2700.0},
                            crusher_setting_bounds={None: (8.0, 16.0)})
    res = opt.solve(spec, start=base)
    power = res.constraint("power", "net power sag")
    assert power.active and not res.constraint("filling", "filling sag").active
    assert res.bottleneck["mill"] == "sag" and res.bottleneck["kind"] == "power"
    more = _relaxed(opt, spec, res, mill_power_max_kw={"sag": 2710.0})
    assert power.marginal == pytest.approx((more.objective_value - res.objective_value) / 10.0,
                                           rel=0.05)
    crusher = res.constraint("crusher")
    assert crusher.active and crusher.sense in ("<=", ">=")
    assert res.settings["crusher setting (K1)"]["value"] == pytest.approx(crusher.limit)
    delta = -0.2 if crusher.sense == ">=" else 0.2                  # mm, the bound moved
    bounds = (8.0 + delta, 16.0) if crusher.sense == ">=" else (8.0, 16.0 + delta)
    moved = _relaxed(opt, spec, res, crusher_setting_bounds={None: bounds})
    fd = (moved.objective_value - res.objective_value) / delta     # per mm of the bound
    assert crusher.marginal == pytest.approx(fd, rel=0.05)


def test_product_size_marginal_matches_a_re_solve(opt, base):
    """A product passing target that binds: t/h per % passing at 45 um."""
    spec = OptimisationSpec(product=(ProductTarget(0.045, 92.0),))
    res = opt.solve(spec, start=base)
    c = res.constraint("product")
    assert c.active and c.marginal < 0
    assert res.bottleneck is None or res.bottleneck["mill"] in ("sag", "ball_mill")
    looser = _relaxed(opt, spec, res, product=(ProductTarget(0.045, 91.8),))
    fd = (looser.objective_value - res.objective_value) / -0.2
    assert c.marginal == pytest.approx(fd, rel=0.05)


@pytest.mark.parametrize("kwargs, match", [
    ({"crusher_setting_bounds": {None: (0.01, 16.0)}}, r"--crusher-setting crusher: .*"
                                                       r"allowed range is 0\.04488"),
    ({"crusher_setting_bounds": {None: (6.0, 60.0)}}, r"K2 = 4 K1"),
    ({"screen_cut_bounds": {"grate": (8.0, 20.0)}}, r"--screen-cut: unknown screen 'grate'"),
    ({"mill_speed_bounds": {"ball_mill": (0.2, 0.8)}}, r"speed bounds of mill ball_mill"),
    # the primary mill's bounds named by its mill (was "speed_bounds (--speed-bounds): 0.3")
    ({"speed_bounds": (0.3, 0.8)}, r"speed bounds of mill sag \(--speed-bounds\): 0\.3 is "),
    ({"mill_speed_bounds": {"sag": (0.3, 0.8)}}, r"speed bounds of mill sag \(--speed-bounds"),
    # the perfect-mixing ball mill's own range (0.4, 0.9), not Morrell's [0.56, 0.96]: 0.95
    # passed before, though the unit's config refuses it
    ({"mill_speed_bounds": {"ball_mill": (0.8, 0.95)}},
     r"speed bounds of mill ball_mill \(--speed-bounds\): 0\.95 is outside \(0\.4, 0\.9\)"),
    ({"mill_filling_max": {"ball_mill": 0.3}}, r"ball filling, a constant"),
    ({"mill_power_max_kw": {"rod_mill": 100.0}}, r"--power-max: unknown mill 'rod_mill'"),
])
def test_bad_unit_settings_name_the_option(opt, kwargs, match):
    with pytest.raises(InputError, match=match):
        opt.solve(OptimisationSpec(**kwargs))


def test_bad_setting_pairs_in_the_spec():
    with pytest.raises(InputError, match=r"water addition bounds \(--water-bounds"):
        OptimisationSpec(water_bounds={"sump": (500.0, 100.0)})
    with pytest.raises(InputError, match=r"filling limit \(--filling-max\) of mill sag"):
        OptimisationSpec(mill_filling_max={"sag": 0.9})


def test_cli_unit_setting_errors_exit_2(capsys):
    rc = main(["optimise", str(SABC), "--screen-cut", "8:200"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "--screen-cut screen" in err and "allowed range" in err and "8:200" in err


def test_cli_options_make_the_circuit_spec():
    """[NAME=]VALUE options: the config's own mill without a name, any unit by its name."""
    from gtmms_casadi.cli import build_parser
    from ocp.cli import spec_from_args

    args = build_parser().parse_args([
        "optimise", str(SABC), "--power-max", "4000", "--power-max", "ball_mill=5000",
        "--filling-max", "sag=0.38", "--speed-bounds", "0.7:0.8",
        "--speed-bounds", "ball_mill=0.65:0.8", "--crusher-setting", "6:16",
        "--screen-cut", "screen=8:20", "--water-bounds", "sump=300:700"])
    spec = spec_from_args(args)
    assert spec.power_max_kw == 4000.0 and spec.mill_power_max_kw == {"ball_mill": 5000.0}
    assert spec.mill_filling_max == {"sag": 0.38} and spec.filling_max == 0.4
    assert spec.speed_bounds == (0.7, 0.8)
    assert spec.mill_speed_bounds == {"ball_mill": (0.65, 0.8)}
    assert spec.crusher_setting_bounds == {None: (6.0, 16.0)}
    assert spec.screen_cut_bounds == {"screen": (8.0, 20.0)}
    assert spec.water_bounds == {"sump": (300.0, 700.0)}
    twice = build_parser().parse_args(["optimise", str(SABC), "--screen-cut", "8:20",
                                       "--screen-cut", "9:20"])
    with pytest.raises(InputError, match="--screen-cut: the unnamed value given twice"):
        spec_from_args(twice)


def test_the_result_names_the_unit_left_unnamed(opt, base):
    """`--crusher-setting 8:12` (no UNIT=): the JSON's spec wrote the key as "null" (the
    spec's None) instead of the circuit's only crusher."""
    res = opt.solve(OptimisationSpec(crusher_setting_bounds={None: (8.0, 12.0)}), start=base)
    spec = res.report()["spec"]
    assert spec["crusher_setting_bounds_mm"] == {"crusher": [8.0, 12.0]}
    assert res.spec.crusher_setting_bounds == {"crusher": (8.0, 12.0)}


@pytest.mark.parametrize("target, option", [(ProductTarget.p80(0.01), "--p80-max"),
                                            (ProductTarget(500.0, 80.0), "--passing")])
def test_a_product_size_outside_the_grid_names_the_option(opt, target, option):
    """The message was "size 0.01 mm outside the sieve range ...", naming no option."""
    with pytest.raises(InputError, match=rf"\({option}\): size .* outside the sieve range "
                                         r"\[0\.04488, 130\] mm"):
        opt.solve(OptimisationSpec(product=(target,)))


def test_a_fixed_blends_marginal_matches_a_re_solve(opt, base):
    """The blend fixed (the default): a point more magnetite, a point less silicate.  The
    shares' bound multipliers are determined only up to a common shift (the shares sum to
    1); reported alone they said -4.1 t/h per % magnetite where the re-solves give about
    +9 t/h (silicate is the competent ore).  Now each share's marginal takes the point
    from the others."""
    b0 = base.blend["magnetite"]
    c_mag = base.constraint("blend", "magnetite share fixed")
    c_sil = base.constraint("blend", "silicate share fixed")
    h = 0.005

    def at(bm):
        spec = base.spec.with_(blend_bounds={"magnetite": (bm, bm),
                                             "silicate": (1.0 - bm, 1.0 - bm)})
        return opt.solve(spec, start=base).feed_rate_tph

    fd = (at(b0 + h) - at(b0 - h)) / (2 * 100 * h)      # t/h per % magnetite
    assert fd > 0
    assert c_mag.marginal == pytest.approx(fd, rel=0.05)
    assert c_sil.marginal == pytest.approx(-fd, rel=0.05)


def test_an_unmeetable_ball_mill_power_limit_names_its_fixed_speed(opt, base):
    """The perfect-mixing ball mill draws the power of its ball charge (3471 kW even at
    50 t/h): a 3000 kW limit at its fixed speed cannot be met by any feed.  The message
    said so without the way out (its speed)."""
    from ocp import InfeasibleSpec

    with pytest.raises(InfeasibleSpec, match=r"net power of ball_mill <= 3000 kW.*the speed "
                                             r"of ball_mill is fixed at 75\.0 % of critical "
                                             r"\(--speed-bounds ball_mill=LO:HI"):
        opt.solve(OptimisationSpec(mill_power_max_kw={"ball_mill": 3000.0}), start=base)


def test_the_summary_tells_the_primary_mills_figures_from_the_circuits(base):
    """`--minimise specific_energy` printed "specific_energy = 14 kWh/t" (the circuit's)
    above "net power 2834 kW, specific energy 6.12 kWh/t" (the SAG mill's alone), with no
    word of which is which and no circuit total."""
    rep = base.report()
    total = sum(r["power_kW"] for r in rep["mills"].values())
    assert rep["circuit_power_kW"] == pytest.approx(total)
    assert rep["circuit_specific_energy_kWh_per_t"] == pytest.approx(total / base.feed_rate_tph)
    text = base.summary()
    assert "\n  sag: net power " in text
    assert f"  mills (circuit {total:.0f} kW, {total / base.feed_rate_tph:.2f} kWh/t of fresh " \
           f"feed):" in text


def test_a_flat_directions_marginal_prints_as_zero(base):
    """The ball mill's fixed speed changes no throughput (its r/d* do not depend on its
    power): the summary printed its barrier noise, "-1.316e-09 t/h per % of critical
    speed", as a marginal value."""
    c = base.constraint("speed", "ball_mill speed fixed")
    assert c.active and abs(c.multiplier) < 1e-7
    line = next(x for x in base.summary().splitlines() if "ball_mill speed fixed" in x)
    assert line.endswith("0 t/h per % of critical speed (flat)")
    sag = next(x for x in base.summary().splitlines() if "filling sag" in x and "ACTIVE" in x)
    assert "(flat)" not in sag and "+" in sag
