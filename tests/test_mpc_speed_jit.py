"""Step time of the condensed MPC (issue 21, item 3): the implicit-Euler residual compiled by
gcc (``CondensedOptions.jit``) evaluates to the same bits as CasADi's virtual machine, and
the controller's converged moves are the same with it; Newton's tolerance of 1e-8 (the
default since) gives the moves of 1e-9 to well below 1e-6 t/h."""

import shutil

import numpy as np
import pytest
from reference_configs import small_mill

from gtmms_casadi import jit
from gtmms_casadi.config import parse_config
from gtmms_casadi.errors import InputError
from gtmms_casadi.mill import MillModel
from gtmms_casadi.steady_state import SteadyStateSolver
from ocp.condensed import CondensedMPC, CondensedOptions
from ocp.mpc import MPCSettings

SETTINGS = {"horizon_min": 30, "feed_max_tph": 80, "feed_step_tph": 5, "max_filling": 0.5,
            "product_size_mm": 8.0}

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")


@pytest.fixture(scope="module")
def small():
    m = MillModel(parse_config(small_mill()))
    return m, SteadyStateSolver(m).solve()


@pytest.fixture(scope="module")
def jit_cache(tmp_path_factory):
    """A private library cache: the test compiles (not an earlier run's library)."""
    mp = pytest.MonkeyPatch()
    mp.setattr(jit, "JIT_CACHE_DIR", str(tmp_path_factory.mktemp("jit")))
    yield
    mp.undo()


def _mpc(small, **opts):
    m, ss = small
    return CondensedMPC(m, MPCSettings(**SETTINGS), reference=ss,
                        options=CondensedOptions(**opts))


def _chain(mpc, ss, shares):
    """Warm-started steps along a rising share (a disturbance the controller is told)."""
    out, u = [], (40.0, 0.15)
    for d in shares:
        r = mpc.step(ss.x, d, u)
        out.append(r)
        u = (r.feed_tph, 0.15)
    return out


def test_compiled_residual_is_the_same_arithmetic(small, jit_cache):
    _m, ss = small
    plain, compiled = _mpc(small).predictor, _mpc(small, jit=True).predictor
    assert [r["function"] for r in compiled.core.jit_libraries] == ["cmpc_step_residual"]
    assert compiled.core.jit_libraries[0]["cached"] is False        # compiled here
    assert plain.core.jit_libraries == []
    rng = np.random.default_rng(4)
    xs = ss.x / plain.xsc
    for feed, share in ((40.0, 0.15), (52.0, 0.3)):
        v = plain.plan(feed, share)[0]
        w = plain.core.initial_w(xs, v) * (1.0 + 0.1 * rng.standard_normal(plain.nw))
        a, b = plain.core.residual(w, xs, v), compiled.core.residual(w, xs, v)
        assert np.max(np.abs(a)) > 1e-3                               # not at a root
        assert np.max(np.abs(a - b)) <= 1e-14 * np.max(np.abs(a))


def test_moves_are_the_same_with_the_compiled_residual(small, jit_cache):
    _m, ss = small
    shares = [0.0, 0.01, 0.02, 0.03]
    plain = _chain(_mpc(small), ss, shares)
    compiled = _chain(_mpc(small, jit=True), ss, shares)
    for a, b in zip(plain, compiled):
        assert a.outcome.status == b.outcome.status == "converged"
        assert a.iterations == b.iterations
        assert abs(a.feed_tph - b.feed_tph) <= 1e-9


def test_newton_tolerance_1e8_gives_the_moves_of_1e9(small):
    _m, ss = small
    assert CondensedOptions().newton_tol == 1e-8
    shares = [0.0, 0.01, 0.02, 0.03]
    now = _chain(_mpc(small), ss, shares)
    tight = _chain(_mpc(small, newton_tol=1e-9), ss, shares)
    for a, b in zip(now, tight):
        assert a.outcome.status == b.outcome.status == "converged"
        assert abs(a.feed_tph - b.feed_tph) <= 1e-6


def test_jit_option_is_a_boolean():
    with pytest.raises(InputError, match="jit must be true or false"):
        CondensedOptions(jit="yes")
