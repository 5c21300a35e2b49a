"""The online controller's decisions without the network (issue 23 item 3): a move outside
the limits or rate limits is refused and held (never clamped), a set-point in force that
reads Bad holds the sample, advisory mode never writes, hand-back after max_held."""

from __future__ import annotations

import time

import pytest

from gtmms_casadi.config import parse_config
from gtmms_casadi.mill import MillModel
from ocp.closed_loop import ClosedLoop, Scenario
from online.controller import OnlineController, Reading, Sample
from online.plant import VirtualPlant
from online.tags import QUALITY_DEFAULTS
from reference_configs import small_mill
from test_online_support import SMALL_SCENARIO


@pytest.fixture(scope="module")
def loop():
    return ClosedLoop(MillModel(parse_config(small_mill())), Scenario(**SMALL_SCENARIO))


def _sample(plant, enabled=True, **kw):
    m = plant.measure()
    now = time.time()
    r = {k: Reading(m[k], True, "Good", now) for k in ("power_kw", "weight_t", "p80_mm")}
    return Sample(plant.state.k, plant.state.t_h, r, dict(plant.setpoints), enabled,
                  wall_ts=now, **kw)


def test_a_move_outside_the_limits_is_refused_not_clamped(loop, monkeypatch):
    ctrl = OnlineController(loop, mode="closed-loop", quality=QUALITY_DEFAULTS)
    plant = VirtualPlant(loop)
    inputs = dict(plant.setpoints)
    assert "rate limit 4" in ctrl.check_move({**inputs, "feed_rate": 45.0}, inputs)
    assert "outside [5, 80]" in ctrl.check_move({**inputs, "feed_rate": 81.0},
                                                     {**inputs, "feed_rate": 79.0})
    assert ctrl.check_move({**inputs, "feed_rate": 43.0}, inputs) == ""
    real = loop.mpc_move

    def too_far(mpc, est, t, applied, *a, **kw):       # an MPC that asks for too much
        moves, soft, note = real(mpc, est, t, applied, *a, **kw)
        return (applied[0] + 10.0, *moves[1:]), soft, note

    monkeypatch.setattr(loop, "mpc_move", too_far)
    d = ctrl.step(_sample(plant))
    assert not d.write and d.status == "held" and "move refused" in d.reason
    assert d.move["feed_rate"] == plant.setpoints["feed_rate"]     # the one in force


def test_bad_set_point_readback_holds_and_advisory_never_writes(loop):
    plant = VirtualPlant(loop)
    ctrl = OnlineController(loop, mode="closed-loop", quality=QUALITY_DEFAULTS)
    d = ctrl.step(_sample(plant, bad_inputs=["tags.setpoints.feed_rate reads None (Bad)"]))
    assert not d.write and "set-point in force unreadable" in d.reason
    adv = OnlineController(loop, mode="advisory", quality=QUALITY_DEFAULTS)
    plant2 = VirtualPlant(loop)
    for _ in range(3):
        d = adv.step(_sample(plant2))
        assert not d.write and d.status == "advisory"
        plant2.advance()


def test_hand_back_after_max_held_held_samples(loop):
    plant = VirtualPlant(loop)
    ctrl = OnlineController(loop, mode="closed-loop", quality={**QUALITY_DEFAULTS,
                                                               "max_held": 2})
    ds = []
    for _ in range(3):
        s = _sample(plant)
        s.measured["power_kw"] = Reading(None, False, "BadSensorFailure", None)
        s.measured["weight_t"] = Reading(float("nan"), True, "Good", None)
        ds.append(ctrl.step(s))
        plant.advance()
    assert [d.status for d in ds] == ["held", "handed back", "held"]
    assert ds[1].handback and "2 held samples in a row" in ds[1].reason
