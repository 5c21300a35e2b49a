"""``gtmms sweep``: the sweep file, sampling, chunking, the store, and a real 2-worker run.

The model is the small two-component mill of reference_configs (a build takes ~0.3 s),
so the whole file runs in well under a minute on 2 cores; the end-to-end test starts a
real 2-worker Dask LocalCluster twice (a partial run, then ``--resume``).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from estimation.toml_writer import dump_toml
from gtmms_casadi.cli import main
from gtmms_casadi.config import parse_config
from gtmms_casadi.errors import ConfigError, InputError
from gtmms_casadi.mill import MillModel
from gtmms_casadi.sweep import keys as sweep_keys
from gtmms_casadi.sweep.order import chunk_scenarios, chunk_size
from gtmms_casadi.sweep.runner import SweepContext, clear_cache, run_chunk
from gtmms_casadi.sweep.spec import parse_sweep
from gtmms_casadi.sweep.store import ResultStore, read_done, read_table
from reference_configs import small_mill


def sweep_dict(*vary, sampling="lhs", scenarios=20, seed=7, job=None):
    data = {"sweep": {"sampling": sampling, "seed": seed}, "job": job or {"kind": "steady"},
            "vary": list(vary)}
    if scenarios is not None:
        data["sweep"]["scenarios"] = scenarios
    return data


HARD_SHARE = {"key": "feed.blend.hard", "distribution": "uniform", "low": 0.1, "high": 0.3}
HARD_ETOP = {"key": "appearance.hard.e_top_kwh_t", "distribution": "normal", "mean": 2.5,
             "sd": 0.3, "bounds": [1.8, 3.2]}
HARD_SG = {"key": "components.hard.density_t_m3", "values": [2.6, 2.8]}


@pytest.fixture(scope="module")
def model():
    return MillModel(parse_config(small_mill(), "small.toml"))


@pytest.fixture()
def config_file(tmp_path):
    path = tmp_path / "small.toml"
    path.write_text(dump_toml(small_mill()))
    return path


def write_sweep(tmp_path, data, name="sweep.toml"):
    path = tmp_path / name
    path.write_text(dump_toml(data))
    return path


# ----------------------------------------------------------------------------- bad input

@pytest.mark.parametrize("entry, where, words", [
    ({"key": "a.b", "distribution": "normal", "mean": 1.0, "sd": 0.0}, "vary[0].sd", "> 0"),
    ({"key": "a.b", "distribution": "normal", "mean": 1.0, "sd": -1.0}, "vary[0].sd", "> 0"),
    ({"key": "a.b", "distribution": "triangular", "low": 0.0, "mode": 2.0, "high": 1.0},
     "vary[0].mode", "[low, high]"),
    ({"key": "a.b", "distribution": "uniform", "low": 2.0, "high": 1.0}, "vary[0].high",
     "above low"),
    ({"key": "a.b", "distribution": "lognormal", "median": -1.0, "sigma": 0.1},
     "vary[0].median", "> 0"),
    ({"key": "a.b", "distribution": "normal", "mean": 0.0, "sd": 1.0, "bounds": [40, 50]},
     "vary[0].bounds", "no probability"),
    ({"key": "a.b", "distribution": "normal", "mean": 0.0, "sd": 1.0, "bounds": [1, 0]},
     "vary[0].bounds", "below high"),
    ({"key": "a.b", "distribution": "weibull", "low": 0.0}, "vary[0].distribution",
     "must be one of"),
    ({"key": "a.b", "distribution": "normal", "mean": 1.0}, "vary[0].sd", "missing"),
    ({"key": "a.b", "distribution": "uniform", "low": 0.0, "high": 1.0, "bounds": [0, 1]},
     "vary[0].bounds", "own parameters"),
    ({"key": "a.b", "values": [1.0], "grid": {"start": 0, "stop": 1, "num": 3}}, "vary[0]",
     "exactly one"),
    ({"keys": ["a.b", "c.d"], "values": [1.0, 2.0]}, "vary[0].name", "missing"),
])
def test_impossible_distribution_is_named(entry, where, words):
    with pytest.raises(ConfigError) as exc:
        parse_sweep(sweep_dict(entry))
    assert str(exc.value).startswith(where) and words in str(exc.value)


def test_sobol_scenarios_must_be_saltelli_size():
    with pytest.raises(ConfigError, match=r"sweep.scenarios.*N \(D \+ 2\).*give e.g. 64"):
        parse_sweep(sweep_dict(HARD_SHARE, HARD_ETOP, sampling="sobol", scenarios=50))


def test_unknown_key_lists_near_matches(model):
    spec = parse_sweep(sweep_dict({**HARD_ETOP, "key": "appearance.hard.e_top_kwht"}))
    with pytest.raises(ConfigError) as exc:
        sweep_keys.resolve_keys(spec, model)
    text = str(exc.value)
    assert text.startswith("vary[0].key") and "appearance.hard.e_top_kwht" in text
    assert "did you mean appearance.hard.e_top_kwh_t" in text


def test_key_roles(model):
    spec = parse_sweep(sweep_dict(HARD_SHARE, HARD_ETOP, HARD_SG))
    roles = {k: r.role for k, r in sweep_keys.resolve_keys(spec, model).roles.items()}
    assert roles == {"feed.blend.hard": "input", "appearance.hard.e_top_kwh_t": "parameter",
                     "components.hard.density_t_m3": "structural"}


def test_list_key_needs_scale(model):
    spec = parse_sweep(sweep_dict({"key": "components.hard.feed_sizes_mm",
                                   "values": [0.8, 1.0]}))
    with pytest.raises(ConfigError, match="scale = true"):
        sweep_keys.resolve_keys(spec, model)


def test_sample_outside_domain_names_key_and_scenario(model):
    entry = {"key": "transport.hard.bypass", "distribution": "uniform", "low": 0.5,
             "high": 1.5}
    spec = parse_sweep(sweep_dict(entry, scenarios=10))
    keymap = sweep_keys.resolve_keys(spec, model)
    with pytest.raises(InputError) as exc:
        sweep_keys.check_sample(keymap, spec.sample(), model)
    text = str(exc.value)
    assert "transport.hard.bypass" in text and "outside the config's domain" in text
    assert "of 10 scenarios" in text


def test_scaled_feed_beyond_top_sieve_is_outside_domain(model):
    entry = {"name": "feed_scale", "keys": ["components.hard.feed_sizes_mm"], "scale": True,
             "values": [1.0, 1.5]}
    spec = parse_sweep(sweep_dict(entry, scenarios=4))
    keymap = sweep_keys.resolve_keys(spec, model)
    with pytest.raises(InputError, match="feed_scale = 1.5.*top sieve"):
        sweep_keys.check_sample(keymap, spec.sample(), model)


def test_cli_bad_key_exits_2_before_work(tmp_path, config_file, capsys):
    sweep = write_sweep(tmp_path, sweep_dict({**HARD_SHARE, "key": "feed.blend.hardd"}))
    out = tmp_path / "r.parquet"
    assert main(["sweep", str(config_file), str(sweep), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "feed.blend.hardd" in err and "did you mean feed.blend.hard" in err
    assert not out.exists()


def test_unreachable_scheduler_exits_2_naming_it(tmp_path, config_file, capsys):
    sweep = write_sweep(tmp_path, sweep_dict(HARD_SHARE, scenarios=4))
    address = "tcp://127.0.0.1:9"   # the discard port: nothing listens there
    code = main(["sweep", str(config_file), str(sweep), "--out", str(tmp_path / "r.csv"),
                 "--scheduler", address, "--connect-timeout", "1"])
    assert code == 2
    assert f"--scheduler {address}: cannot reach the Dask scheduler" in capsys.readouterr().err
    assert not (tmp_path / "r.csv").exists()


def test_existing_out_needs_resume_or_overwrite(tmp_path, config_file, capsys):
    sweep = write_sweep(tmp_path, sweep_dict(HARD_SHARE, scenarios=4))
    out = tmp_path / "r.csv"
    out.write_text("x\n")
    assert main(["sweep", str(config_file), str(sweep), "--out", str(out)]) == 2
    assert "--resume continues" in capsys.readouterr().err


# ----------------------------------------------------------------------------- sampling

def test_lhs_one_point_per_stratum_and_quantiles():
    spec = parse_sweep(sweep_dict(HARD_SHARE, HARD_ETOP, scenarios=50))
    u = spec.unit_sample()
    for j in range(u.shape[1]):
        assert sorted(np.floor(u[:, j] * 50).astype(int)) == list(range(50))
    x = spec.sample()
    # uniform(0.1, 0.3): one value in each 1/50 of the range
    assert sorted(np.floor((x[:, 0] - 0.1) / 0.2 * 50).astype(int)) == list(range(50))


def test_levels_in_lhs_are_balanced():
    spec = parse_sweep(sweep_dict(HARD_SG, {"key": "a.b", "values": [1.0, 2.0, 3.0, 4.0, 5.0]},
                                  scenarios=20))
    x = spec.sample()
    assert list(np.unique(x[:, 0], return_counts=True)[1]) == [10, 10]
    assert list(np.unique(x[:, 1], return_counts=True)[1]) == [4] * 5


def test_sobol_seeded_and_reproducible():
    a = parse_sweep(sweep_dict(HARD_SHARE, HARD_ETOP, sampling="sobol", scenarios=64, seed=3))
    b = parse_sweep(sweep_dict(HARD_SHARE, HARD_ETOP, sampling="sobol", scenarios=64, seed=3))
    c = parse_sweep(sweep_dict(HARD_SHARE, HARD_ETOP, sampling="sobol", scenarios=64, seed=4))
    assert a.sample().shape == (64, 2)
    np.testing.assert_array_equal(a.sample(), b.sample())
    assert not np.allclose(a.sample(), c.sample())


def test_grid_is_the_full_product():
    spec = parse_sweep(sweep_dict(HARD_SG, {"key": "a.b", "grid": {"start": 0.0, "stop": 1.0,
                                                                   "num": 3}},
                                  sampling="grid", scenarios=None))
    x = spec.sample()
    assert spec.scenarios == 6 and len({tuple(r) for r in x}) == 6
    assert set(x[:, 1]) == {0.0, 0.5, 1.0}


@settings(max_examples=40, deadline=None)
@given(kind=st.sampled_from(["normal", "lognormal"]),
       centre=st.floats(0.5, 50.0), spread=st.floats(0.01, 2.0),
       lo_q=st.floats(0.01, 0.45), width=st.floats(0.1, 0.5), seed=st.integers(0, 2**31))
def test_truncated_samples_stay_inside_bounds(kind, centre, spread, lo_q, width, seed):
    from scipy import stats

    if kind == "normal":
        entry = {"distribution": "normal", "mean": centre, "sd": spread * centre}
        frozen = stats.norm(centre, spread * centre)
    else:
        entry = {"distribution": "lognormal", "median": centre, "sigma": spread}
        frozen = stats.lognorm(s=spread, scale=centre)
    lo, hi = frozen.ppf(lo_q), frozen.ppf(min(lo_q + width, 0.99))
    spec = parse_sweep(sweep_dict({"key": "a.b", **entry, "bounds": [float(lo), float(hi)]},
                                  scenarios=64, seed=seed))
    x = spec.sample()[:, 0]
    assert np.all(x >= lo) and np.all(x <= hi)


# ----------------------------------------------------------------------------- chunking

def test_chunks_partition_and_keep_structural_groups_apart():
    spec = parse_sweep(sweep_dict(HARD_SG, HARD_SHARE, HARD_ETOP, scenarios=60))
    u, x = spec.unit_sample(), spec.sample()
    pieces = chunk_scenarios(u, x, [0], 7)
    flat = np.concatenate(pieces)
    assert sorted(flat.tolist()) == list(range(60))
    assert all(len(p) <= 7 for p in pieces)
    assert all(len(set(x[p, 0])) == 1 for p in pieces)
    assert chunk_size(1000, 2) == 25 and chunk_size(10, 8) == 4


# ----------------------------------------------------------------------------- store, rows

def _context(model, spec):
    keymap = sweep_keys.resolve_keys(spec, model)
    return SweepContext(config_raw=model.config.raw, config_source="small.toml",
                        job=spec.job, keymap=keymap, components=tuple(model.components))


def test_failed_scenario_is_a_row_with_its_message(model, tmp_path):
    from gtmms_casadi.sweep.cli import columns_of

    entry = {"key": "feed.rate_tph", "values": [40.0, 4000.0]}
    spec = parse_sweep(sweep_dict(entry, scenarios=2, job={"kind": "steady",
                                                           "diagnose": False}))
    ctx = _context(model, spec)
    clear_cache()
    rows = run_chunk(ctx, [0, 1], [[40.0], [4000.0]])
    assert [r["status"] for r in rows] == ["ok", "failed"]
    assert "no steady state at 4000 t/h" in rows[1]["message"]
    store = ResultStore(str(tmp_path / "r.parquet"), columns_of(spec, ctx), ctx.token, rows)
    store.flush()
    table = read_table(str(tmp_path / "r.parquet")).to_pylist()
    assert [r["status"] for r in table] == ["ok", "failed"]
    assert table[1]["power_kw"] is None and table[1]["message"].startswith("no steady state")


def test_resume_rejects_another_sweep(model, tmp_path):
    spec = parse_sweep(sweep_dict(HARD_SHARE, scenarios=6))
    columns = [("scenario", "int"), ("feed.blend.hard", "float"), ("status", "str")]
    x = spec.sample()
    rows = [{"scenario": i, "feed.blend.hard": x[i, 0], "status": "ok"} for i in range(3)]
    path = str(tmp_path / "r.csv")
    ResultStore(path, columns, "fp", rows).flush()
    assert len(read_done(path, spec.names, x, "fp")) == 3
    other = parse_sweep(sweep_dict(HARD_SHARE, scenarios=6, seed=99)).sample()
    with pytest.raises(InputError, match="scenario 0 has feed.blend.hard"):
        read_done(path, spec.names, other, "fp")


def _csv_of_a_sweep(tmp_path, config_file, job=None, name="r.csv"):
    """(sweep file, CSV path) of three rows of a sweep run with ``job``, via the store as
    ``gtmms sweep`` writes it (no cluster needed)."""
    from gtmms_casadi.sweep.cli import columns_of, prepare

    sweep = write_sweep(tmp_path, sweep_dict(HARD_SHARE, scenarios=6, job=job),
                        name=f"sweep_{len(list(tmp_path.iterdir()))}.toml")
    _, spec, _, ctx, values, _ = prepare(str(config_file), str(sweep))
    rows = [{"scenario": i, "feed.blend.hard": values[i, 0], "status": "ok"} for i in range(3)]
    out = tmp_path / name
    ResultStore(str(out), columns_of(spec, ctx), ctx.token, rows, about=ctx.about()).flush()
    return sweep, out


def test_csv_resume_checks_the_fingerprint_file(tmp_path, config_file, capsys):
    """A CSV has no metadata: its fingerprint file beside it protects --resume as the
    Parquet metadata does; another job, another config or no fingerprint file is refused
    (exit 2) before any worker starts, naming the file and what differs."""
    from gtmms_casadi.sweep.store import fingerprint_path

    sweep, out = _csv_of_a_sweep(tmp_path, config_file)
    side = fingerprint_path(out)
    assert side.exists() and json.loads(side.read_text())["job"] == {"kind": "steady"}
    before = out.read_text()
    optimise, _ = _csv_of_a_sweep(tmp_path, config_file, job={"kind": "optimise"},
                                  name="other.csv")
    assert main(["sweep", str(config_file), str(optimise), "--out", str(out), "--resume"]) == 2
    err = capsys.readouterr().err
    assert f"--resume {out}" in err and "job kind = 'steady' there, 'optimise' now" in err
    changed = tmp_path / "changed.toml"
    changed.write_text(dump_toml(small_mill(feed__rate_tph=41.0)))
    assert main(["sweep", str(changed), str(sweep), "--out", str(out), "--resume"]) == 2
    err = capsys.readouterr().err
    assert "config file" in err and "the config's contents differ" in err
    side.unlink()                                    # a CSV from before the fingerprint file
    assert main(["sweep", str(config_file), str(sweep), "--out", str(out), "--resume"]) == 2
    err = capsys.readouterr().err
    assert "no fingerprint file" in err and "--overwrite" in err and "Traceback" not in err
    assert out.read_text() == before                 # refused: the results are untouched


def test_parquet_needs_no_fingerprint_file(tmp_path, config_file):
    _, out = _csv_of_a_sweep(tmp_path, config_file, name="r.parquet")
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith("r.")) == ["r.parquet"]


def test_interrupt_leaves_a_readable_file(model, tmp_path):
    from gtmms_casadi.sweep import cli as sweep_cli
    from gtmms_casadi.sweep.dispatch import progress_bar

    spec = parse_sweep(sweep_dict(HARD_SHARE, scenarios=6))
    columns = [("scenario", "int"), ("feed.blend.hard", "float"), ("status", "str")]
    path = str(tmp_path / "r.parquet")
    store = ResultStore(path, columns, "fp")
    x = spec.sample()

    def tasks_then_ctrl_c(client, ctx, tasks, on_rows):
        on_rows([{"scenario": i, "feed.blend.hard": x[i, 0], "status": "ok"} for i in (0, 1)])
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        sweep_cli._run(None, None, [], store, 6, 0, tasks_then_ctrl_c, progress_bar)
    assert [r["scenario"] for r in read_table(path).to_pylist()] == [0, 1]


# ----------------------------------------------------------------------------- end to end

def test_sweep_on_two_worker_cluster_matches_direct_steady(tmp_path, config_file, capsys):
    """20 scenarios on a real 2-worker LocalCluster (12, then --resume for the rest); every
    row ok; one row equals ``gtmms steady --json`` of a config holding its values."""
    sweep = write_sweep(tmp_path, sweep_dict(HARD_SG, HARD_SHARE, HARD_ETOP, scenarios=20))
    out = tmp_path / "results.parquet"
    base = ["sweep", str(config_file), str(sweep), "--out", str(out), "--workers", "2"]
    assert main(base + ["--limit", "12"]) == 0
    first = {r["scenario"]: r for r in read_table(str(out)).to_pylist()}
    assert sorted(first) == list(range(12))
    assert main(base + ["--resume", "--plot", str(tmp_path / "sweep.png")]) == 0
    printed = capsys.readouterr().out
    assert "8 of 20 scenarios to run" in printed and "12 already in" in printed
    rows = read_table(str(out)).to_pylist()
    assert [r["scenario"] for r in rows] == list(range(20))
    assert {r["status"] for r in rows} == {"ok"}, [r["message"] for r in rows]
    assert all(rows[i]["worker"] == first[i]["worker"] for i in range(12))   # not re-run
    assert len({rows[i]["worker"] for i in range(12, 20)}) <= 2   # the second cluster's
    assert (tmp_path / "sweep.png").stat().st_size > 0

    row = rows[13]
    cfg = small_mill()
    cfg["components"]["hard"]["density_t_m3"] = row["components.hard.density_t_m3"]
    cfg["appearance"]["hard"]["e_top_kwh_t"] = row["appearance.hard.e_top_kwh_t"]
    direct_cfg = tmp_path / "direct.toml"
    direct_cfg.write_text(dump_toml(cfg))
    assert main(["steady", str(direct_cfg), "--blend", f"hard={row['feed.blend.hard']!r}",
                 "--json", "-"]) == 0
    direct = json.loads(capsys.readouterr().out)
    for column, value in [("power_kw", direct["power_kW"]),
                          ("filling", direct["filling_fraction"]),
                          ("holdup_t", direct["holdup_t"]["total"]),
                          ("p80_blend_mm", direct["product"]["p80_mm"]["blend"]),
                          ("p80_hard_mm", direct["product"]["p80_mm"]["hard"]),
                          ("specific_energy_kwh_t", direct["specific_energy_kWh_per_t"])]:
        assert math.isclose(row[column], value, rel_tol=1e-6), column


def test_optimise_job_rows_fix_the_varied_share(model):
    """The optimise job: a varied blend share becomes degenerate blend bounds."""
    spec = parse_sweep(sweep_dict(
        {"key": "feed.blend.hard", "values": [0.15, 0.25]}, scenarios=2,
        job={"kind": "optimise", "p80_max_mm": 6.0}))
    ctx = _context(model, spec)
    rows = run_chunk(ctx, [0, 1], [[0.15], [0.25]])
    assert [r["status"] for r in rows] == ["ok", "ok"], [r["message"] for r in rows]
    for r, share in zip(rows, (0.15, 0.25)):
        assert math.isclose(r["blend_hard"], share, rel_tol=1e-9)
        assert r["p80_blend_mm"] <= 6.0 * (1 + 1e-6) and r["objective_value"] > 0


def test_optimise_job_bounds_and_varied_share_conflict(model):
    from gtmms_casadi.sweep.cli import _check_optimise_job

    spec = parse_sweep(sweep_dict(
        {"key": "feed.blend.hard", "values": [0.15, 0.25]}, scenarios=2,
        job={"kind": "optimise", "blend_bounds": {"hard": [0.1, 0.3]}}))
    with pytest.raises(InputError, match="job.blend_bounds: hard is varied"):
        _check_optimise_job(spec, sweep_keys.resolve_keys(spec, model), model)


def test_optimise_job_cannot_vary_the_feed_rate(model):
    spec = parse_sweep(sweep_dict({"key": "feed.rate_tph", "values": [30.0, 40.0]},
                                  scenarios=2, job={"kind": "optimise"}))
    with pytest.raises(ConfigError, match="decision of the optimise job"):
        sweep_keys.resolve_keys(spec, model)


def test_same_sweep_on_an_existing_scheduler(tmp_path, config_file, capsys):
    """``--scheduler ADDRESS``: the sweep on a cluster started elsewhere (here a 1-worker
    LocalCluster of the test)."""
    from distributed import LocalCluster

    sweep = write_sweep(tmp_path, sweep_dict(HARD_SHARE, scenarios=6))
    out = tmp_path / "r.csv"
    with LocalCluster(n_workers=1, threads_per_worker=1, dashboard_address=":0") as cluster:
        assert main(["sweep", str(config_file), str(sweep), "--out", str(out),
                     "--scheduler", cluster.scheduler_address]) == 0
    assert f"on 1 Dask workers at {cluster.scheduler_address}" in capsys.readouterr().out
    rows = read_table(str(out)).to_pylist()
    assert [r["status"] for r in rows] == ["ok"] * 6


@pytest.mark.parametrize("sampling, scenarios, method", [
    ("sobol", 512, "Saltelli"), ("lhs", 400, "RBD-FAST")])
def test_sensitivities_find_the_key_that_matters(sampling, scenarios, method):
    """y = 3 u0 + 0.1 u1 (design coordinates): the first key carries nearly all the
    variance, by SALib's Sobol (Saltelli) or RBD-FAST estimator."""
    from gtmms_casadi.sweep import analysis

    b = {"key": "b.c", "distribution": "uniform", "low": 0.0, "high": 1.0}
    spec = parse_sweep(sweep_dict({**b, "key": "a.b"}, b, sampling=sampling,
                                  scenarios=scenarios))
    u = spec.unit_sample()
    cols = {"scenario": np.arange(len(u)), "status": np.array(["ok"] * len(u), dtype=object),
            "power_kw": 3.0 * u[:, 0] + 0.1 * u[:, 1]}
    sens, name = analysis.sensitivities(cols, spec, u, "power_kw")
    assert method in name
    assert sens[0].s1 > 0.9 and abs(sens[1].s1) < 0.05
    assert sens[0].swing_low < 0 < sens[0].swing_high


def test_summary_with_one_solved_scenario_says_the_swing_is_not_defined():
    """One scenario solved of four: no tornado swing exists; the summary says so instead of
    printing "swing +nan / +nan"."""
    from gtmms_casadi.sweep import analysis

    b = {"key": "b.c", "distribution": "uniform", "low": 0.0, "high": 1.0}
    spec = parse_sweep(sweep_dict({**b, "key": "a.b"}, b, sampling="lhs", scenarios=4))
    u = spec.unit_sample()
    n = len(u)
    cols = {"scenario": np.arange(n),
            "status": np.array(["ok"] + ["failed"] * (n - 1), dtype=object)}
    for out in analysis.headline_outputs(spec.job["kind"]):
        cols[out] = np.array([1.0] + [np.nan] * (n - 1))
    text = "\n".join(analysis.summary_lines(cols, spec, u))
    assert "nan" not in text
    assert "swing not defined" in text
