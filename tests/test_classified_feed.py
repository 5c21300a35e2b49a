"""A mill marked feed_classified = true takes no mill discharge without a classifier."""

import tomllib
from pathlib import Path

import pytest

from gtmms_casadi.config import parse_config
from gtmms_casadi.errors import ConfigError

SABC = Path("examples/sabc_circuit.toml")


def _sabc(**ball_mill):
    raw = tomllib.loads(SABC.read_text())
    raw["flowsheet"]["units"]["ball_mill"].update(ball_mill)
    return raw


def test_a_ball_mill_fed_by_its_cyclones_may_say_it_is_classified():
    cfg = parse_config(_sabc(feed_classified=True), str(SABC))
    assert cfg.flowsheet is not None


def test_a_mill_discharge_straight_into_a_classified_mill_is_refused_naming_the_stream():
    raw = _sabc(feed_classified=True)
    # the SAG discharge straight to the ball mill, the cyclone underflow to the screen: a
    # valid flowsheet, but the ball mill's feed passes no classifier
    for s in raw["flowsheet"]["streams"]:
        if s["name"] == "sag_discharge":
            s["to"] = "ball_mill.feed"
        if s["name"] == "underflow":
            s["to"] = "screen.feed"
    import copy

    plain = copy.deepcopy(raw)
    del plain["flowsheet"]["units"]["ball_mill"]["feed_classified"]
    parse_config(plain, str(SABC))                          # without the flag: accepted
    with pytest.raises(ConfigError, match=r"flowsheet\.units\.ball_mill\.feed_classified: .*"
                                          r"stream 'sag_discharge' brings it mill 'sag'"):
        parse_config(raw, str(SABC))


def test_feed_classified_must_be_a_boolean():
    with pytest.raises(ConfigError, match=r"feed_classified"):
        parse_config(_sabc(feed_classified="yes"), str(SABC))
