import casadi as ca
import numpy as np
import pytest

from gtmms_casadi.energy_distribution import (DEMEnergyTable, absorption_weights,
                                              class_efficiency, fine_tail_factor, power_shares,
                                              specific_energy)
from gtmms_casadi.errors import InputError

from helpers import assert_jacobian_close, jacobian_vs_central_differences


@pytest.fixture
def table():
    return DEMEnergyTable(np.array([100.0, 10.0, 4.0]), np.array([0.1, 0.5, 1.0]))


def test_table_interpolates_log_log_and_is_flat_outside(table):
    # midway in log size between 100 and 10 mm, log energy midway between 0.1 and 0.5
    assert table.interpolate(np.sqrt(1000.0)) == pytest.approx(np.sqrt(0.05), rel=1e-12)
    assert table.interpolate(300.0) == pytest.approx(0.1)
    assert table.interpolate(1.0) == pytest.approx(1.0)


def test_table_accepts_ascending_rows_and_rejects_unsorted():
    t = DEMEnergyTable(np.array([4.0, 10.0, 100.0]), np.array([1.0, 0.5, 0.1]))
    np.testing.assert_array_equal(t.sizes_mm, [100.0, 10.0, 4.0])
    with pytest.raises(InputError, match="sorted"):
        DEMEnergyTable(np.array([10.0, 100.0, 4.0]), np.array([1.0, 0.5, 0.1]))
    with pytest.raises(InputError, match="must be > 0"):
        DEMEnergyTable(np.array([10.0, 4.0]), np.array([1.0, -0.5]))


def test_csv_round_trip_and_errors(tmp_path):
    p = tmp_path / "dem.csv"
    p.write_text("# comment\nsize_mm,specific_energy_kwh_t\n64,0.2\n8,0.6\n")
    t = DEMEnergyTable.from_csv(p)
    np.testing.assert_array_equal(t.energy_kwh_t, [0.2, 0.6])
    p.write_text("size,energy\n64,0.2\n8,0.6\n")
    with pytest.raises(InputError, match="header"):
        DEMEnergyTable.from_csv(p)
    p.write_text("size_mm,specific_energy_kwh_t\n64,abc\n8,0.6\n")
    with pytest.raises(InputError, match="line 2"):
        DEMEnergyTable.from_csv(p)
    with pytest.raises(InputError, match="not found"):
        DEMEnergyTable.from_csv(tmp_path / "missing.csv")


def test_shipped_lkab_table_loads():
    t = DEMEnergyTable.lkab_ka2()
    assert t.sizes_mm[-1] == pytest.approx(4.0)  # DEM resolves down to about 4 mm (Fig 4)
    assert np.all(np.diff(t.energy_kwh_t) > 0)   # rises towards the fine end


def test_fine_tail_limits():
    xt, q = 2.0, 1.5
    f_fine = fine_tail_factor(np.array([1e-3]), xt, q)
    assert f_fine[0] == pytest.approx((1e-3 / xt) ** q, rel=1e-6)
    assert fine_tail_factor(np.array([1e3]), xt, q)[0] == pytest.approx(1.0, abs=1e-10)
    assert fine_tail_factor(np.array([1.0]), xt, 0.0)[0] == 1.0  # q = 0: no tail
    # smaller width converges to the exact broken power law
    x = np.array([0.5, 1.0, 4.0, 8.0])
    exact = np.minimum(1.0, (x / xt) ** q)
    np.testing.assert_allclose(fine_tail_factor(x, xt, q, width=1e-3), exact, rtol=1e-6)


def test_specific_energy_peaks_near_turning_point(table):
    x = np.geomspace(0.05, 100.0, 200)
    e = specific_energy(x, table, turning_mm=2.0, exponent=1.0)
    peak = x[np.argmax(e)]
    assert 2.0 <= peak <= 5.0


def test_specific_energy_symbolic_matches_numpy_and_jacobian(table):
    x = np.array([50.0, 6.0, 2.0, 0.7, 0.1])
    p0 = np.array([2.0, 1.3, 1.1])  # turning_mm, exponent, scale

    def fn(p):
        return specific_energy(x, table, turning_mm=p[0], exponent=p[1], scale=p[2])

    s = ca.SX.sym("p", 3)
    f = ca.Function("f", [s], [fn(s)])
    np.testing.assert_allclose(np.array(f(p0)).ravel(), fn(p0), rtol=1e-12)
    exact, fd = jacobian_vs_central_differences(fn, p0)
    assert_jacobian_close(exact, fd)


def test_absorption_weights_and_shares():
    x = np.array([40.0, 10.0, 1.0])
    w = absorption_weights(x, 2.7, "area")
    np.testing.assert_allclose(w * x * 2.7, 1.0)
    m = np.array([3.0, 2.0, 1.0])
    s = power_shares(m, w)
    assert np.sum(s) == pytest.approx(1.0, rel=1e-9)
    np.testing.assert_allclose(s / s[0], (m / x) / (m[0] / x[0]), rtol=1e-12)
    assert np.all(power_shares(np.zeros(3), w) == 0.0)  # empty: finite, no 0/0
    np.testing.assert_array_equal(absorption_weights(x, 2.7, "mass"), 1.0)
    with pytest.raises(InputError, match="basis"):
        absorption_weights(x, 2.7, "volume")
    with pytest.raises(InputError, match="density_t_m3"):
        absorption_weights(x, -1.0)


def test_cleary_table_iv_efficiency_interpolation():
    # Cleary et al. (2008) Table IV, coarse feed: % energy / % mass by rock class (mid sizes, mm)
    sizes = np.array([np.sqrt(60 * 80), np.sqrt(40 * 60), np.sqrt(25 * 40)])
    eff = np.array([1.639, 2.221, 2.562])
    e = class_efficiency(np.array([100.0, sizes[1], 10.0]), sizes, eff)
    np.testing.assert_allclose(e, [1.639, 2.221, 2.562])
