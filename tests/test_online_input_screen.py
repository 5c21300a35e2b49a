"""Implausible measurements and solver failures online (review of session 10, brief A item
1): a value outside what the mill can physically show is flagged and not used (the estimate
and the loop go on), a tag whose unit the first sample contradicts is refused naming the
unit and suggesting the right one, a SolverError in the MPC's move is a held sample."""

from __future__ import annotations

import subprocess
import time

import pytest

from gtmms_casadi.config import parse_config
from gtmms_casadi.errors import InputError, SolverError
from gtmms_casadi.mill import MillModel
from ocp.closed_loop import ClosedLoop, Scenario
from online.controller import OnlineController, Reading, Sample, physical_bounds
from online.plant import VirtualPlant
from online.tags import QUALITY_DEFAULTS, load_tags
from reference_configs import small_mill
from test_online_support import SMALL_SCENARIO, TAGS, gtmms, write_small


@pytest.fixture(scope="module")
def loop():
    return ClosedLoop(MillModel(parse_config(small_mill())), Scenario(**SMALL_SCENARIO))


def _sample(plant, **edit):
    m = plant.measure()
    now = time.time()
    r = {k: Reading(edit.get(k, m[k]), True, "Good", now)
         for k in ("power_kw", "weight_t", "p80_mm")}
    return Sample(plant.state.k, plant.state.t_h, r, dict(plant.setpoints), False, wall_ts=now)


def test_physical_bounds_come_from_the_config(loop):
    cfg = loop.plant.config
    b = physical_bounds(cfg)
    assert b["power_kw"][:2] == (0.0, 2.0 * cfg.mill.installed_power_kw)
    rho = max(c.density_t_m3 for c in cfg.components.values())
    assert b["weight_t"][1] == pytest.approx(cfg.mill.volume_m3 * (1 - cfg.mill.porosity) * rho)
    assert b["p80_mm"][1] == max(cfg.sieves_mm)


@pytest.mark.parametrize("name, value", [("power_kw", 1e12), ("power_kw", -5.0),
                                         ("weight_t", 1e6), ("p80_mm", 1e9)])
def test_a_spike_outside_the_physical_bounds_is_flagged_and_not_used(loop, name, value):
    plant = VirtualPlant(loop)
    ctrl = OnlineController(loop, mode="advisory", quality=QUALITY_DEFAULTS)
    ds = []
    for k in range(4):
        ds.append(ctrl.step(_sample(plant, **({name: value} if k == 2 else {}))))
        plant.advance()
    spike = ds[2]
    i = ("power_kw", "weight_t", "p80_mm").index(name)
    assert spike.flags[name].startswith("implausible") and not spike.used[i]
    assert sum(spike.used) == 2                       # the other two still used
    truth = plant.measure()["truth"]["filling"]
    for d in ds[2:]:       # the estimate not thrown by the spike, control goes on
        assert abs(d.estimates["filling"] - truth) < 0.05
        assert d.step["status"] == "converged"


def _tags(tmp_path, section, unit):
    text = open(TAGS).read()
    head = f"[measured.{section}]"
    a = text.index(head)
    b = text.index("unit =", a)
    e = text.index("\n", b)
    p = tmp_path / "T.toml"
    p.write_text(text[:b] + f'unit = "{unit}"' + text[e:])
    return load_tags(p)


@pytest.mark.parametrize("section, unit, right", [
    ("p80_mm", "mm", "um"),          # the analyser's um read as mm
    ("power_kw", "W", "kW"),         # kW read as W
    ("power_kw", "MW", "kW"),
    ("weight_t", "kg", "t")])
def test_a_unit_the_first_sample_contradicts_is_refused_naming_the_tag(
        loop, tmp_path, section, unit, right):
    tags = _tags(tmp_path, section, unit)
    plant = VirtualPlant(loop)
    ctrl = OnlineController(loop, mode="advisory", quality=tags.quality, tags=tags)
    s = _sample(plant)
    # the node's value in its true unit (um for P80, kW, t), converted by the wrong one
    node = plant.measure()[section] * (1000.0 if section == "p80_mm" else 1.0)
    s.measured[section] = Reading(tags.measured[section].to_model(node), True, "Good",
                                  s.wall_ts)
    with pytest.raises(InputError) as e:
        ctrl.step(s)
    msg = str(e.value)
    assert f"tags.measured.{section}.unit '{unit}'" in msg and f"'{right}'" in msg, msg


def test_the_right_units_pass_the_first_sample(loop):
    tags = load_tags(TAGS)
    plant = VirtualPlant(loop)
    ctrl = OnlineController(loop, mode="advisory", quality=tags.quality, tags=tags)
    d = ctrl.step(_sample(plant))
    assert all(d.used)


@pytest.mark.parametrize("where", ["mpc_move", "step"])
def test_a_solver_error_in_the_mpc_is_a_held_sample_and_the_loop_goes_on(loop, monkeypatch,
                                                                         where):
    plant = VirtualPlant(loop)
    ctrl = OnlineController(loop, mode="closed-loop", quality=QUALITY_DEFAULTS)
    calls = []

    def fails(*a, **kw):
        calls.append(1)
        raise SolverError("Newton matrix singular at filling 0.31")

    real = (loop, "mpc_move", loop.mpc_move) if where == "mpc_move" else \
        (ctrl.mpc, "step", ctrl.mpc.step)
    monkeypatch.setattr(real[0], real[1], fails)
    s = _sample(plant)
    s.enabled = True
    d = ctrl.step(s)
    assert calls and not d.write and d.status == "held"
    assert d.step["status"] == "solver_failed" and "solver_failed" in d.reason
    assert d.move == s.inputs                       # the set-points in force kept
    monkeypatch.setattr(real[0], real[1], real[2])
    plant.advance()
    s = _sample(plant)
    s.enabled = True
    d = ctrl.step(s)
    assert d.step["status"] == "converged" and d.write


def test_replay_with_a_wrong_unit_exits_2_naming_the_tag(tmp_path):
    cfg, sc = write_small(tmp_path)
    tags = tmp_path / "T.toml"
    text = open(TAGS).read().replace('unit = "um"', 'unit = "mm"')
    tags.write_text(text)
    loop = ClosedLoop(MillModel(parse_config(small_mill())), Scenario(**SMALL_SCENARIO))
    m = VirtualPlant(loop).measure()
    data = tmp_path / "d.csv"
    rows = ["t_h,ns=2;s=Plant.PV.Power,ns=2;s=Plant.PV.Weight,ns=2;s=Plant.PV.P80"]
    rows += [f"{k * 5 / 60:.6f},{m['power_kw'] + 0.1 * k},{m['weight_t']},"
             f"{1000 * m['p80_mm'] + k}" for k in range(3)]
    data.write_text("\n".join(rows) + "\n")
    r = subprocess.run(gtmms("replay", cfg, data, "--tags", tags, "--scenario", sc, "--out",
                             tmp_path / "o.csv"), capture_output=True, text=True, timeout=300,
                       cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert "tags.measured.p80_mm.unit 'mm'" in r.stderr and "'um'" in r.stderr, r.stderr
    assert not (tmp_path / "o.csv").exists()


@pytest.fixture
def procs(tmp_path):
    from test_online_support import Procs

    ps = Procs(tmp_path)
    yield ps
    ps.stop_all()


@pytest.mark.slow
def test_live_online_with_a_wrong_unit_exits_2_naming_the_tag_and_writes_no_set_point(
        tmp_path, procs):
    from test_online_support import read_plant_node

    cfg, sc = write_small(tmp_path)
    tags = tmp_path / "T.toml"
    tags.write_text(open(TAGS).read().replace('unit = "um"', 'unit = "mm"'))
    plant, url = procs.plant(cfg, sc, "--speed", 3000, "--sync", "--enable")
    feed0 = read_plant_node(url, "Plant.SP.FeedRate")
    online = procs.online(cfg, sc, url, "--mode", "closed-loop", "--hours", 0.5, tags=tags)
    assert online.wait_exit(300) == 2, online.text()
    assert "tags.measured.p80_mm.unit 'mm'" in online.text() and "'um'" in online.text()
    assert "Traceback" not in online.text()
    assert read_plant_node(url, "Plant.SP.FeedRate") == feed0
