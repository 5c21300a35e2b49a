"""Fail safe, never silent (issue 23 items 3, 8): Bad-quality, NaN and frozen measurements
are not used, a plant server killed and restarted mid-run is reconnected to, a solve that
ends after the plant's next sample is not written; the historian has a row for every sample
and no set-point left the limits."""

from __future__ import annotations

import signal
import sqlite3

import numpy as np
import pytest

from test_online_support import Procs, n_rows, read_plant_node, rows, write_small

pytestmark = pytest.mark.slow


@pytest.fixture
def procs(tmp_path):
    ps = Procs(tmp_path)
    yield ps
    ps.stop_all()


def _within_limits(path):
    rec = np.genfromtxt(path, delimiter=",", names=True)
    f = rec["feed_tph"]
    assert f.min() >= 5 - 1e-9 and f.max() <= 80 + 1e-9
    assert np.max(np.abs(np.diff(f))) <= 4 + 1e-9
    return rec


def test_bad_nan_and_frozen_measurements_are_not_used_and_control_goes_on(tmp_path, procs):
    cfg, sc = write_small(tmp_path)
    plant, url = procs.plant(cfg, sc, "--speed", 3000, "--sync", "--enable",
                             "--record", tmp_path / "plant.csv",
                             "--fault", "power:bad:0.2-0.45", "--fault", "weight:nan:0.5-0.6",
                             "--fault", "p80:frozen:0.1-1.1")
    online = procs.online(cfg, sc, url, "--mode", "closed-loop", "--hours", 1.0)
    assert online.wait_exit(600) == 0, online.text()
    h = rows(tmp_path / "hist.sqlite", "sample, t_h, power_kw_flag, weight_t_flag, p80_mm_flag, "
                                       "written, status, est_filling, power_kw_status")
    assert [r[0] for r in h] == list(range(13))
    by_t = {round(r[1], 4): r for r in h}
    assert by_t[0.25][2] == "status BadSensorFailure" and by_t[0.25][8] == "BadSensorFailure"
    assert by_t[0.5][3] == "NaN"
    # frozen from 0.1 h (the value of 0.1667 h held): flagged once it is unchanged over 6
    # samples (0.6667 h on)
    assert by_t[0.5833][4] == "" and by_t[0.6667][4].startswith("frozen")
    assert all(r[4].startswith("frozen") for r in h if r[1] > 0.66)
    # the estimator ran on what was left and the MPC kept moving the feed
    assert all(r[5] == 1 and r[6] == "closed loop" for r in h)
    assert all(0.1 < r[7] < 0.6 for r in h)
    _within_limits(tmp_path / "plant.csv")


def test_no_usable_weight_or_power_holds_then_hands_control_back(tmp_path, procs):
    cfg, sc = write_small(tmp_path)
    plant, url = procs.plant(cfg, sc, "--speed", 3000, "--sync", "--enable",
                             "--record", tmp_path / "plant.csv",
                             "--fault", "power:bad:0.3-2", "--fault", "weight:bad:0.3-2")
    online = procs.online(cfg, sc, url, "--mode", "closed-loop", "--hours", 1.0)
    assert online.wait_exit(600) == 0, online.text()
    h = rows(tmp_path / "hist.sqlite", "t_h, status, written, handback, reason")
    st = [r[1] for r in h]
    i = st.index("held")
    assert abs(h[i][0] - 1 / 3) < 1e-6
    assert st[i:i + 3] == ["held", "held", "handed back"]
    assert h[i + 2][3] == 1 and "3 held samples" in h[i + 2][4]
    assert all(s.startswith("standby") for s in st[i + 3:])       # the operator's now
    assert not any(r[2] for r in h[i:])
    assert read_plant_node(url, "Plant.Control.Enable") is False
    assert "held samples" in read_plant_node(url, "Plant.APC.Reason")
    rec = _within_limits(tmp_path / "plant.csv")
    assert np.all(rec["feed_tph"][i + 1:] == rec["feed_tph"][i])   # held: nothing moved


def test_the_plant_killed_and_restarted_is_reconnected_to_without_a_crash(tmp_path, procs):
    cfg, sc = write_small(tmp_path, hours=24.0)
    from test_online_support import free_port

    port = free_port()
    plant, url = procs.plant(cfg, sc, "--speed", 600, "--enable", "--record",
                             tmp_path / "plant1.csv", port=port)
    online = procs.online(cfg, sc, url, "--mode", "closed-loop", "--timeout-s", 1)
    hist = tmp_path / "hist.sqlite"
    online.wait_for(lambda: n_rows(hist) >= 4, 300, "four samples")
    plant.signal(signal.SIGKILL)
    plant.p.wait(30)
    online.wait_for(lambda: "connection lost" in online.err.read_text(), 120, "lost")
    plant2, _ = procs.plant(cfg, sc, "--speed", 600, "--enable", "--record",
                            tmp_path / "plant2.csv", name="plant2", port=port)
    online.wait_for(lambda: "reconnected" in online.err.read_text(), 120, "reconnected")
    n = n_rows(hist)
    online.wait_for(lambda: n_rows(hist) >= n + 4, 300, "four more samples")
    online.signal(signal.SIGINT)
    assert online.wait_exit(120) == 130, online.text()
    db = sqlite3.connect(hist)
    events = db.execute("SELECT kind, message FROM events ORDER BY id").fetchall()
    kinds = [k for k, _ in events]
    assert kinds[0] == "connected" and "lost" in kinds, events
    assert kinds.index("connected", 1) > kinds.index("lost"), events
    t_re = db.execute("SELECT wall_time FROM events WHERE kind = 'connected' ORDER BY id "
                      "DESC").fetchone()[0]
    # the restarted plant counts its samples from 0: the client says its clock went back
    # when it reads a sample number below the last one it saw (if the new plant had already
    # run past it by the reconnection, there is no backward step to report)
    t_lost = db.execute("SELECT wall_time FROM events WHERE kind = 'lost'").fetchone()[0]
    last_before = db.execute("SELECT MAX(sample) FROM samples WHERE wall_time < ?",
                             (t_lost,)).fetchone()[0]
    first_after = db.execute("SELECT MIN(sample) FROM samples WHERE wall_time > ?",
                             (t_re,)).fetchone()[0]
    if first_after < last_before:
        assert "clock" in kinds, (last_before, first_after, events)
    elif first_after > last_before + 1:      # (the row of the sample in flight may be lost)
        assert "clock" not in kinds, (last_before, first_after, events)
    after = db.execute("SELECT written, power_kw_source_ts, weight_t_source_ts, "
                       "p80_mm_source_ts FROM samples WHERE wall_time > ?", (t_re,)).fetchall()
    assert after and any(r[0] for r in after), (after, events)
    # nothing written until every measurement was newer than the reconnection
    assert all(min(r[1:]) > t_re for r in after if r[0]), (t_re, after)
    for f in ("plant1.csv", "plant2.csv"):
        _within_limits(tmp_path / f)


def test_a_solve_past_the_sample_is_held_not_written_and_every_sample_is_recorded(
        tmp_path, procs):
    cfg, sc = write_small(tmp_path, hours=24.0)
    plant, url = procs.plant(cfg, sc, "--speed", 150, "--enable", "--record",
                             tmp_path / "plant.csv")
    # a sample lasts 2 s of wall time; the client's 4th solve is made 5 s longer
    online = procs.online(cfg, sc, url, "--mode", "closed-loop", "--samples", 6,
                          "--delay-solve", "3:5")
    assert online.wait_exit(600) == 0, online.text()
    h = rows(tmp_path / "hist.sqlite", "sample, status, written")
    ks = [r[0] for r in h]
    assert ks == list(range(ks[0], ks[0] + len(ks)))              # no sample missing
    cycles = [r for r in h if r[1] != "missed"]
    assert cycles[3][1] == "held (late)" and cycles[3][2] == 0
    assert all(r[1] == "closed loop" and r[2] == 1 for r in cycles[:3])
    assert any(r[1] == "missed" for r in h)                       # the plant moved on
    assert h[-1][1] == "closed loop"
    _within_limits(tmp_path / "plant.csv")
