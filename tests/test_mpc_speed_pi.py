"""The PI set-point search's steady states (issue 21 item 3, brief U (b)): bisection on the
feed for a target filling (ocp.pi.feed_at_filling) with a cache shared across targets gives
the bisection's own answers with fewer steady-state solves."""

from types import SimpleNamespace

import pytest

from gtmms_casadi.errors import SolverError
from ocp.pi import feed_at_filling


def _solver(calls, no_steady_above=None):
    """A mill whose steady filling rises with the feed (0.36 at 453 t/h); no steady state
    above ``no_steady_above`` t/h (overload)."""

    def solve(feed, guess):
        calls.append(feed)
        if no_steady_above is not None and feed > no_steady_above:
            raise SolverError("no steady state", "overload", {})
        return SimpleNamespace(feed=feed, filling=0.36 * (feed / 453.0) ** 0.8)

    return solve


@pytest.mark.parametrize("overload", [None, 700.0])
def test_cached_bisection_gives_the_plain_answers_with_fewer_solves(overload):
    targets = [0.3500, 0.3375, 0.3425, 0.3450, 0.3437]
    plain, cached, cache = [], [], {}
    n_plain, n_cached = [], []
    for t in targets:
        a = feed_at_filling(_solver(n_plain, overload), t, 0.05 * 453, 2 * 453)
        b = feed_at_filling(_solver(n_cached, overload), t, 0.05 * 453, 2 * 453, cache=cache)
        assert abs(a.filling - t) < 1e-4
        plain.append(a.feed)
        cached.append(b.feed)
    assert cached == plain                      # the same points, bit for bit
    assert len(n_cached) < 0.7 * len(n_plain)


def test_no_steady_state_anywhere_is_none():
    calls = []
    assert feed_at_filling(_solver(calls, no_steady_above=0.0), 0.35, 10.0, 900.0,
                           max_iter=8) is None
    assert len(calls) == 8
