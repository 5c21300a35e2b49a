"""The online commands' file checks and replay's time grid (review of session 10, brief A
items 2-4): an output that is one of the command's inputs, a wrong suffix, a missing folder,
a directory, two outputs to one file are refused (exit 2) before any work; replay matches
rows to the sample grid within GRID_TOLERANCE of the sample time and counts the rows it does
not use."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from online.historian import Historian
from online.replay import GRID_TOLERANCE, grid_samples
from online.tags import load_tags
from test_online_support import TAGS, gtmms

ROOT = Path(__file__).resolve().parents[1]


def _run(tmp, *args):
    return subprocess.run(gtmms(*args), capture_output=True, text=True, timeout=120, cwd=tmp)


@pytest.fixture
def files(tmp_path):
    cfg = tmp_path / "cfg.toml"
    shutil.copy(ROOT / "examples" / "lkab_ka2.toml", cfg)
    data = tmp_path / "data.csv"
    data.write_text("t_h,ns=2;s=Plant.PV.Power,ns=2;s=Plant.PV.Weight,ns=2;s=Plant.PV.P80\n"
                    "0,2198,143.7,448\n0.083333,2199,143.6,449\n")
    hist = tmp_path / "h.sqlite"
    h = Historian(hist, {"mode": "advisory", "scenario": "small_ramp", "config": str(cfg)})
    h.append({"sample": 0, "t_h": 0.0, "status": "advisory", "power_kw": 2198.0})
    h.close()
    return tmp_path, cfg, data, hist


def test_plant_and_replay_refuse_to_overwrite_their_inputs(files):
    tmp, cfg, data, _ = files
    before = cfg.read_bytes(), data.read_bytes()
    r = _run(tmp, "plant", cfg, "--serve", "opc.tcp://127.0.0.1:0", "--record", cfg)
    assert r.returncode == 2 and "is one of the command's inputs" in r.stderr, r.stderr
    r = _run(tmp, "replay", cfg, data, "--tags", TAGS, "--out", data)
    assert r.returncode == 2 and "is one of the command's inputs" in r.stderr, r.stderr
    assert (cfg.read_bytes(), data.read_bytes()) == before


@pytest.mark.parametrize("cmd, option, path, said", [
    ("history", "--plot", "t.txt", "must end in .png"),
    ("history", "--csv", "nodir/h.csv", "does not exist"),
    ("history", "--csv", "adir", "must end in"),
    ("history", "--parquet", "h.csv", "must end in .parquet"),
    ("replay", "--plot", "t.txt", "must end in .png"),
    ("replay", "--out", "nodir/o.csv", "does not exist"),
    ("replay", "--out", "adir.csv", "is a directory"),
    ("plant", "--record", "nodir/r.csv", "does not exist"),
    ("plant", "--record", "r.parquet", "must end in .csv"),
])
def test_online_outputs_are_checked_before_any_work(files, cmd, option, path, said):
    tmp, cfg, data, hist = files
    (tmp / "adir").mkdir()
    (tmp / "adir.csv").mkdir()
    head = {"history": [hist],
            "replay": [cfg, data, "--tags", TAGS] + ([] if option == "--out"
                                                      else ["--out", "o.csv"]),
            "plant": [cfg, "--serve", "opc.tcp://127.0.0.1:0"]}[cmd]
    r = _run(tmp, cmd, *head, option, path)
    assert r.returncode == 2, r.stderr
    assert option in r.stderr and said in r.stderr, r.stderr
    assert "Traceback" not in r.stderr


def test_history_names_a_directory_and_two_outputs_to_one_file(files):
    tmp, _, _, hist = files
    r = _run(tmp, "history", tmp)
    assert r.returncode == 2 and "is a directory" in r.stderr, r.stderr
    r = _run(tmp, "history", hist, "--csv", "h.csv", "--parquet", tmp / "h.csv")
    assert r.returncode == 2 and "name the same file" in r.stderr, r.stderr


def test_replay_grid_takes_rows_whose_time_was_rounded_and_counts_rows_not_used():
    tags = load_tags(TAGS)
    sample_h = 5 / 60
    times = [round(k * sample_h, 6) for k in range(13)]      # 0.166667 h = 600.0012 s
    cols = {t.key: [float(k) for k in range(13)] for t in tags.measured.values()}
    samples, unused = grid_samples(times, cols, tags, sample_h, 60.0, {})
    assert len(samples) == 13 and unused == 0
    for k, s in enumerate(samples):      # each grid time its own row, none 300 s old
        r = s.measured["power_kw"]
        assert r.value == float(k) and abs(s.wall_ts - r.source_ts) < 1.0
    # a row per minute: four of five between grid times are not used, and said so
    times = [k / 60 for k in range(11)]
    cols = {t.key: [1.0] * 11 for t in tags.measured.values()}
    samples, unused = grid_samples(times, cols, tags, sample_h, 60.0, {})
    assert len(samples) == 3 and unused == 8
    # beyond the tolerance a row is the next grid time's, not this one's
    late = (1 + 2 * GRID_TOLERANCE) * sample_h
    samples, _ = grid_samples([0.0, late], {k: [1.0, 2.0] for k in cols}, tags, sample_h,
                              600.0, {})
    assert samples[1].measured["power_kw"].value == 1.0


def test_online_refuses_a_historian_that_is_an_input_or_in_a_missing_folder(files):
    tmp, cfg, _, _ = files
    before = cfg.read_bytes()
    for path, said in ((cfg, "is one of the command's inputs"), ("nodir/h.sqlite",
                                                                 "does not exist"),
                       (tmp, "is a directory")):
        r = _run(tmp, "online", cfg, "--connect", "opc.tcp://127.0.0.1:9", "--tags", TAGS,
                 "--historian", path)
        assert r.returncode == 2 and "--historian" in r.stderr and said in r.stderr, r.stderr
    assert cfg.read_bytes() == before
