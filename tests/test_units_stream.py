"""Tests of gtmms_casadi.units.stream: the Stream description and its size helpers."""

import casadi as ca
import numpy as np
import pytest

from gtmms_casadi.errors import InputError
from gtmms_casadi.sizes import SizeClasses, size_at_passing
from gtmms_casadi.units.stream import Stream, check_compatible, split_by_partition

SIZES = SizeClasses.sqrt2(32.0, 0.5)
N = SIZES.n


def _stream(water=50.0):
    a = np.linspace(1.0, 8.0, N)
    b = np.linspace(4.0, 0.5, N)
    return Stream.from_matrix(["magnetite", "silicate"], SIZES, np.vstack([a, b]), water)


def test_totals_and_vector_roundtrip():
    s = _stream()
    assert s.solids_tph() == pytest.approx(s.solids_tph("magnetite") + s.solids_tph("silicate"))
    assert s.total_tph() == pytest.approx(s.solids_tph() + 50.0)
    back = Stream.from_vector(s.components, SIZES, s.vector())
    np.testing.assert_array_equal(back.vector(), s.vector())
    assert s.vector().size == 2 * N + 1


def test_passing_and_p80_follow_the_project_convention():
    s = _stream()
    np.testing.assert_allclose(s.passing(), SIZES.passing_from_retained(s.blend()))
    expected = float(size_at_passing(SIZES, s.passing(), 0.8))
    assert s.p80_mm() == pytest.approx(expected, rel=1e-14)
    # P80 lies between the sieves that bracket 80 % passing
    p = s.passing()
    i = int(np.flatnonzero(p > 0.8)[-1])
    assert SIZES.sieves[i + 1] <= s.p80_mm() <= SIZES.sieves[i]
    assert s.passing_at(s.p80_mm()) == pytest.approx(0.8, abs=1e-12)


def test_symbolic_stream_agrees_with_numbers():
    s = _stream()
    sym, v = Stream.symbolic("f", s.components, SIZES)
    f = ca.Function("f", [v], [sym.solids_tph(), sym.p80_mm("silicate"),
                               sym.passing_at(2.0), sym.solids_mass_fraction()])
    out = [float(o) for o in f(s.vector())]
    assert out[0] == pytest.approx(s.solids_tph(), rel=1e-14)
    assert out[1] == pytest.approx(s.p80_mm("silicate"), rel=1e-12)
    assert out[2] == pytest.approx(s.passing_at(2.0), rel=1e-12)
    assert out[3] == pytest.approx(s.solids_mass_fraction(), rel=1e-12)


def test_empty_stream_gives_nan_sizes_and_zero_fraction():
    z = Stream.zero(["a"], SIZES)
    assert np.isnan(z.p80_mm())
    assert np.all(np.isnan(z.passing_percent()))
    assert z.solids_mass_fraction() == 0.0


@pytest.mark.parametrize("make, match", [
    (lambda: Stream(("a",), SIZES, (np.ones(N - 1),)), "needs"),
    (lambda: Stream(("a",), SIZES, (-np.ones(N),)), ">= 0"),
    (lambda: Stream(("a", "a"), SIZES, (np.ones(N), np.ones(N))), "distinct"),
    (lambda: Stream(("a",), SIZES, (np.ones(N),), -1.0), "water"),
    (lambda: Stream(("a",), SIZES, (np.ones(N),), float("nan")), "finite"),
])
def test_bad_streams_raise(make, match):
    with pytest.raises(InputError, match=match):
        make()


def test_split_conserves_exactly_and_incompatible_streams_are_named():
    s = _stream()
    part = np.linspace(0.0, 1.0, N)
    a, b = split_by_partition(s, part, 0.3)
    for c in s.components:
        np.testing.assert_allclose(a.component(c) + b.component(c), s.component(c), rtol=0,
                                   atol=1e-12)
    assert a.water + b.water == pytest.approx(s.water, abs=1e-12)
    other = Stream.zero(["x"], SIZES)
    with pytest.raises(InputError, match="components"):
        check_compatible([s, other])


def test_from_matrix_takes_casadi_either_orientation():
    m = ca.SX.sym("m", 2, N)
    a = Stream.from_matrix(["magnetite", "silicate"], SIZES, m, 1.0)
    b = Stream.from_matrix(["magnetite", "silicate"], SIZES, m.T, 1.0)
    f = ca.Function("f", [m], [a.vector() - b.vector()])
    assert np.all(np.array(f(np.ones((2, N))).full()) == 0.0)
    with pytest.raises(InputError, match="shape"):
        Stream.from_matrix(["magnetite", "silicate"], SIZES, np.ones((3, N)))
